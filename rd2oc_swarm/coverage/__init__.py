"""Stage C and the coverage side of D2OC: target samples, ledgers, metrics.

The W2 metrics (which need scipy and POT) load on first use, so that an agent
process, which needs only the ledger, and the world, which needs only the
coverage progress, import neither.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from .delta import Delta, Versions
from .ledger import Ledger
from .progress import coverage_progress
from .targets import (
    Target,
    load_target,
    save_target,
    uniform_target,
    wrapped_gaussian_mixture,
)

if TYPE_CHECKING:
    from .metrics import GroundCost, W2Result, w2, w2_result, w2_static

_LAZY = {"GroundCost", "W2Result", "w2", "w2_pair", "w2_result", "w2_static"}

__all__ = [
    "Delta",
    "GroundCost",
    "Ledger",
    "Target",
    "Versions",
    "W2Result",
    "coverage_progress",
    "load_target",
    "save_target",
    "uniform_target",
    "w2",
    "w2_pair",
    "w2_result",
    "w2_static",
    "wrapped_gaussian_mixture",
]


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(".metrics", __name__), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
