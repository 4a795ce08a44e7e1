"""The paper's results as commands: ``rd2oc-swarm experiment NAME [--quick] [--seed S] [--out DIR]``.

Each experiment is a module with ``add_arguments(parser)`` and
``main(argv) -> int``; it writes ``results.json`` and its figures into one
folder (``docs/experiments.md`` lists them, with the exact commands).
Modules are imported only when their experiment runs.
"""

from __future__ import annotations

import importlib
import sys
from collections.abc import Sequence

#: Experiment name -> (module, one-line description).
EXPERIMENTS: dict[str, tuple[str, str]] = {
    "bias": ("bias", "Theorem 1: tangent-space target bias against target spread (Fig. 2(a))"),
    "descent": ("descent", "Theorem 2: closed-loop descent rate against rho^2, c1, C7, rho* (Fig. 2(b))"),
    "objective": ("objective", "Proposition 1: objective approximation error against |xi| + sigma_tar"),
    "timing": ("timing", "Riccati solve and whole-step time against the paper's 0.49 ms"),
    "trajectories": ("trajectories", "Fig. 1 at publication quality, and an animation"),
    "ablation": ("ablation", "R-D2OC against curvature-blind Euclidean D2OC and no Stage C"),
}


def module(name: str):
    """The module of experiment ``name``.

    Raises
    ------
    KeyError
        For an unknown name.
    """
    if name not in EXPERIMENTS:
        raise KeyError(name)
    return importlib.import_module(f"{__name__}.{EXPERIMENTS[name][0]}")


def _usage() -> str:
    lines = ["usage: rd2oc-swarm experiment NAME [--quick] [--seed S] [--out DIR] [options]", "", "experiments:"]
    lines += [f"  {name:<13} {desc}" for name, (_, desc) in EXPERIMENTS.items()]
    lines += ["", "rd2oc-swarm experiment NAME --help lists an experiment's options."]
    return "\n".join(lines)


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``argv[0]`` with the rest of ``argv``; returns the exit code (2 for an unknown name)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    name, rest = argv[0], argv[1:]
    if name not in EXPERIMENTS:
        print(
            f"rd2oc-swarm experiment: error: unknown experiment {name!r}; known: {', '.join(EXPERIMENTS)}",
            file=sys.stderr,
        )
        return 2
    return int(module(name).main(rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
