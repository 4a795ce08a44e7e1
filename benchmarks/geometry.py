"""Benchmark of the ellipsoid geometry: ``python -m benchmarks.geometry``.

Prints microseconds per point of :class:`~rd2oc_swarm.manifolds.ellipsoid.Ellipsoid`'s
``log``, ``exp``, ``transport`` (``x, y, w``: a log and a transport) and
``exp_transport`` (validated, as called by default; ``log`` and
``exp_transport`` also with ``check=False``, the hot-loop form) at batch
sizes 1, 10 and 1000, for a spheroid and the
triaxial (3, 2, 1), beside geographiclib's pure-Python ``Geodesic.Inverse``
and ``Geodesic.Direct`` (per call) on the same spheroid pairs, timed in the
same run; then the cold import time and peak memory of
``rd2oc_swarm.manifolds`` in a fresh interpreter, beside ``numpy`` alone.

Pairs: ``x`` area-uniform, ``y = Exp_x(v)`` with ``|v|`` uniform in
``[0, max_frac] * log_radius`` (default 0.9). Each figure is the best of
``--repeat`` runs (wall clock), so other load on the machine only ever makes
figures worse.
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Sequence

import numpy as np

SPHEROID = (1.0, 1.0, 0.99)
TRIAXIAL = (3.0, 2.0, 1.0)
BATCHES = (1, 10, 1000)

_IMPORT_PROBE = """
import resource, sys, time
t = time.perf_counter()
import {module}
dt = time.perf_counter() - t
print(dt, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0)
"""


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m benchmarks.geometry",
        description="Time Ellipsoid log/exp/transport against geographiclib; cold import time.",
    )
    p.add_argument("--json", action="store_true", help="print the figures as JSON instead of a table")
    p.add_argument("--repeat", type=int, default=5, help="runs per figure, best kept (default 5)")
    p.add_argument("--pairs", type=int, default=1000, help="pairs per shape, at least the largest batch (default 1000)")
    p.add_argument(
        "--max-frac", type=float, default=0.9, help="geodesic lengths up to this fraction of log_radius (default 0.9)"
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--batches", type=int, nargs="+", default=list(BATCHES), help="batch sizes (default 1 10 1000)")
    p.add_argument("--no-import", action="store_true", help="skip the cold-import measurement")
    return p


def _best(fn: Callable[[], object], repeat: int) -> float:
    best = math.inf
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def _pairs(M, n: int, max_frac: float, rng: np.random.Generator):
    x = M.random_uniform(n, rng)
    basis = M.tangent_basis(x)
    ang = rng.uniform(0.0, 2.0 * math.pi, n)
    dirs = np.cos(ang)[:, None] * basis[:, 0] + np.sin(ang)[:, None] * basis[:, 1]
    v = rng.uniform(0.0, max_frac, n)[:, None] * M.log_radius * dirs
    ang = rng.uniform(0.0, 2.0 * math.pi, n)
    w = np.cos(ang)[:, None] * basis[:, 0] + np.sin(ang)[:, None] * basis[:, 1]
    return x, v, w, M.exp(x, v)


def _time_ops(M, x, v, w, y, batches: Sequence[int], repeat: int) -> dict[str, dict[int, float]]:
    """Microseconds per point of each op at each batch size (over the first max(batches) pairs)."""
    calls = {
        "log": lambda s: M.log(x[s], y[s]),
        "exp": lambda s: M.exp(x[s], v[s]),
        "transport": lambda s: M.transport(x[s], y[s], w[s]),
        "exp_transport": lambda s: M.exp_transport(x[s], v[s], w[s]),
        "log, check=False": lambda s: M.log(x[s], y[s], check=False),
        "exp_transport, check=False": lambda s: M.exp_transport(x[s], v[s], w[s], check=False),
    }
    n = len(x)
    out: dict[str, dict[int, float]] = {}
    for op, call in calls.items():
        out[op] = {}
        for b in batches:
            if b == 1:
                chunks = [i for i in range(min(n, 200))]  # single points: x[i] has shape (3,)
            else:
                chunks = [slice(i, i + b) for i in range(0, n - b + 1, b)][: max(1, 2000 // b)]
            points = len(chunks) * b

            def run(chunks=chunks, call=call):
                for s in chunks:
                    call(s)

            out[op][b] = _best(run, repeat) / points * 1e6
    return out


def _geographiclib(axes, x, y, v, repeat: int) -> dict[str, float] | None:
    try:
        from geographiclib.geodesic import Geodesic
    except ImportError:
        return None
    a, c = axes[0], axes[2]
    g = Geodesic(a, (a - c) / a)

    def latlon(p):
        lon = np.degrees(np.arctan2(p[:, 1], p[:, 0]))
        lat = np.degrees(np.arctan2(a * a * p[:, 2], c * c * np.hypot(p[:, 0], p[:, 1])))
        return lat, lon

    lat1, lon1 = latlon(x)
    lat2, lon2 = latlon(y)
    k = min(len(x), 300)
    inv = [(float(lat1[i]), float(lon1[i]), float(lat2[i]), float(lon2[i])) for i in range(k)]
    azi = [g.Inverse(*args)["azi1"] for args in inv]
    s12 = np.linalg.norm(v[:k], axis=1)
    direct = [(inv[i][0], inv[i][1], float(azi[i]), float(s12[i])) for i in range(k)]

    def run_inverse():
        for args in inv:
            g.Inverse(*args)

    def run_direct():
        for args in direct:
            g.Direct(*args)

    return {
        "Inverse": _best(run_inverse, repeat) / k * 1e6,
        "Direct": _best(run_direct, repeat) / k * 1e6,
    }


def _cold_import(module: str, repeat: int) -> dict[str, float]:
    """Best import time (s) and peak RSS (MiB) of ``module`` in fresh interpreters."""
    best_t, rss = math.inf, math.nan
    for _ in range(repeat):
        out = subprocess.run(
            [sys.executable, "-c", _IMPORT_PROBE.format(module=module)],
            capture_output=True,
            text=True,
            check=True,
        ).stdout.split()
        t = float(out[0])
        if t < best_t:
            best_t, rss = t, float(out[1])
    return {"seconds": best_t, "max_rss_mib": rss}


def run(args: argparse.Namespace) -> dict:
    from rd2oc_swarm.manifolds.ellipsoid import Ellipsoid

    batches = sorted(set(args.batches))
    n = max(args.pairs, max(batches))
    rng = np.random.default_rng(args.seed)
    result: dict = {
        "settings": {
            "pairs": n,
            "max_frac": args.max_frac,
            "repeat": args.repeat,
            "seed": args.seed,
            "batches": batches,
            "unit": "microseconds per point (per call for geographiclib)",
        },
        "shapes": {},
    }
    for axes in (SPHEROID, TRIAXIAL):
        M = Ellipsoid(*axes)
        x, v, w, y = _pairs(M, n, args.max_frac, rng)
        entry = {
            "axes": list(axes),
            "log_radius": M.log_radius,
            "ops": {
                op: {str(b): t for b, t in d.items()}
                for op, d in _time_ops(M, x, v, w, y, batches, args.repeat).items()
            },
        }
        if axes[0] == axes[1]:
            entry["geographiclib"] = _geographiclib(axes, x, y, v, args.repeat)
        result["shapes"][repr(M)] = entry
    if not args.no_import:
        result["cold_import"] = {
            "numpy": _cold_import("numpy", args.repeat),
            "rd2oc_swarm.manifolds": _cold_import("rd2oc_swarm.manifolds", args.repeat),
        }
    return result


def _print_table(result: dict) -> None:
    s = result["settings"]
    batches = s["batches"]
    print(
        f"Ellipsoid geometry, {s['unit']}; best of {s['repeat']}; "
        f"|v| uniform in [0, {s['max_frac']:g}] x log_radius, {s['pairs']} pairs, seed {s['seed']}"
    )
    head = "".join(f"{'batch ' + str(b):>12}" for b in batches)
    for name, entry in result["shapes"].items():
        print(f"\n{name}  (log_radius {entry['log_radius']:.4f})")
        print(f"  {'op':<28}{head}")
        for op, d in entry["ops"].items():
            print(f"  {op:<28}" + "".join(f"{d[str(b)]:>12.2f}" for b in batches))
        gl = entry.get("geographiclib")
        if gl:
            for k, t in gl.items():
                print(f"  {'geographiclib ' + k + ' (pure Python, per call)':<52}{t:>9.2f}")
    ci = result.get("cold_import")
    if ci:
        print("\ncold import in a fresh interpreter (best time, peak RSS):")
        for mod, d in ci.items():
            print(f"  import {mod:<24}{d['seconds'] * 1e3:>8.1f} ms{d['max_rss_mib']:>8.1f} MiB")


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; ``argv`` as after ``python -m benchmarks.geometry``. Returns 0."""
    p = _parser()
    args = p.parse_args(list(argv) if argv is not None else None)
    if args.repeat < 1:
        p.error(f"--repeat: expected a positive integer, got {args.repeat}")
    if any(b < 1 for b in args.batches):
        p.error(f"--batches: expected positive integers, got {args.batches}")
    if not 0.0 < args.max_frac < 1.0:
        p.error(f"--max-frac: expected a number in (0, 1), got {args.max_frac}")
    if args.pairs < 1:
        p.error(f"--pairs: expected a positive integer, got {args.pairs}")
    result = run(args)
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        _print_table(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
