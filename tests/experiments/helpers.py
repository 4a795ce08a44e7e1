"""Running an experiment with ``--quick`` into a temporary folder and reading what it wrote."""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

from rd2oc_swarm import experiments

PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
GIF_MAGIC = (b"GIF87a", b"GIF89a")


def run_quick(name: str, tmp_path: Path, *extra: str, seed: int = 0) -> tuple[dict[str, Any], Path]:
    """``rd2oc-swarm experiment NAME --quick --seed S --out tmp/out``: its results.json and folder."""
    out = tmp_path / "out"
    rc = experiments.main([name, "--quick", "--seed", str(seed), "--out", str(out), *extra])
    assert rc == 0
    results = json.loads((out / "results.json").read_text(encoding="utf-8"))
    assert results["experiment"] == name and results["quick"] is True and results["seed"] == seed
    for figure in results["figures"]:
        head = (out / figure).read_bytes()[:8]
        assert head == PNG_MAGIC or head[:6] in GIF_MAGIC, figure
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")], "staging folder left behind"
    return results, out


def all_finite(obj: Any, path: str = "") -> list[str]:
    """Paths of the numbers in ``obj`` that are not finite (JSON null counts as not finite)."""
    bad = []
    if isinstance(obj, dict):
        for k, v in obj.items():
            bad += all_finite(v, f"{path}.{k}")
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            bad += all_finite(v, f"{path}[{i}]")
    elif isinstance(obj, float) and not math.isfinite(obj):
        bad.append(path)
    elif obj is None:
        bad.append(path)
    return bad
