"""``rd2oc-swarm experiment timing``: the Riccati solve and the whole step against the paper's 0.49 ms.

The paper reports an average per-agent Riccati solve time of 0.49 ms against
the replanning interval ``dt = 0.1 s``. Measured here, on this machine, with
the default (``paper``) scenario's parameters (``alpha = 1/capacity``,
``dt``, horizon ``T``, ``w_f``, ``d = 2``):

- one Riccati solve (eq. ``riccati``), two ways
  (:func:`rd2oc_swarm.control.lqr.bench`): the reference recursion on the
  full ``2d x 2d`` matrices with ``numpy.linalg.solve``, and the fast path
  (the scalar 2x2 recursion expanded with ``kron(., I_d)``), validation and
  result construction included; both against the horizon ``T`` as well;
- one agent's whole step (:func:`bench_step`):
  Stage A with every Log it needs, the cached gains, the paper's update and
  Stage B, on the scenario's ellipsoid with its sample count. With the gains
  cached (they depend only on ``alpha, dt, T, w_f, d``) a step solves no
  Riccati recursion at all.

Each figure is a median over ``repeats`` calls, measured in ``rounds``
rounds; the headline is the median of the round medians, and the spread of
the rounds is reported. Wall-clock times: on a loaded machine they vary
between runs (``load_average`` is recorded).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from types import SimpleNamespace
from typing import Any

import numpy as np

from .._arrays import check_positive_int
from ..control.controller import AgentController
from ..control.lqr import bench as riccati_bench
from ..control.rd2oc import alpha_for, update
from ..manifolds.base import Manifold
from ..scenario import DEFAULT_SCENARIO, named_scenario
from .common import (
    add_common_arguments,
    loglog_fit,
    positive_int,
    pyplot,
    run_experiment,
    save_figure,
)

NAME = "timing"
PAPER_RICCATI_MS = 0.49
PAPER_DT_S = 0.1


def bench_step(
    manifold: Manifold,
    n_samples: int,
    horizon: int,
    dt: float,
    repeats: int,
    *,
    capacity: int = 300,
    w_f: float = 20.0,
    seed: int = 0,
) -> dict[str, Any]:
    """Median wall time of one agent's whole step: plan + update + consume.

    One agent on a target of ``n_samples`` area-uniform samples (uniform
    weights), ``alpha = 1/capacity``, starting at rest on a sample; a fresh
    controller replaces one that is done. Stage A's Logs, the cached LQR
    gains, the update and Stage B are all inside the timed step; input
    checks are off (the hot path). Prints nothing.

    Returns
    -------
    dict
        ``manifold, n_samples, horizon, dt, repeats, capacity, alpha, w_f``;
        median wall-clock microseconds ``step_us``, ``plan_us``,
        ``update_us``, ``consume_us``; ``p90_step_us``; ``cpu_step_us``, the
        median of the step's thread CPU time (less sensitive to other
        processes on a loaded machine); ``mean_taken`` (samples in the local
        measure per step) and ``far_steps`` (steps that used the far rule).
    """
    n_samples = check_positive_int(n_samples, "n_samples")
    repeats = check_positive_int(repeats, "repeats")
    rng = np.random.default_rng(seed)

    samples = manifold.random_uniform(n_samples, rng)
    target = SimpleNamespace(samples=samples, weights=np.full(n_samples, 1.0 / n_samples))

    alpha = 1.0 / capacity

    def fresh() -> tuple[AgentController, np.ndarray, np.ndarray]:
        ctl = AgentController(0, manifold, target, alpha, dt, horizon, w_f, capacity)
        x0 = target.samples[int(rng.integers(n_samples))].copy()
        return ctl, x0, np.zeros_like(x0)

    ctl, x, v = fresh()
    ctl.plan(x, v, check=False)  # warm the caches
    ctl, x, v = fresh()
    plan_ns, upd_ns, cons_ns, step_ns, cpu_ns, taken = [], [], [], [], [], []
    far_steps = 0
    clock, cpu = time.perf_counter_ns, time.thread_time_ns
    for _ in range(repeats):
        if ctl.done:
            ctl, x, v = fresh()
        c0 = cpu()
        t0 = clock()
        res = ctl.plan(x, v, check=False)
        t1 = clock()
        x, v = update(manifold, x, v, res.u, dt, check=False)
        t2 = clock()
        ctl.consume(x, check=False)
        t3 = clock()
        cpu_ns.append(cpu() - c0)
        plan_ns.append(t1 - t0)
        upd_ns.append(t2 - t1)
        cons_ns.append(t3 - t2)
        step_ns.append(t3 - t0)
        taken.append(res.indices.shape[0])
        far_steps += bool(np.any(res.far))
    med = lambda a: statistics.median(a) / 1e3
    return {
        "manifold": repr(manifold),
        "n_samples": n_samples,
        "horizon": horizon,
        "dt": dt,
        "repeats": repeats,
        "capacity": capacity,
        "alpha": alpha,
        "w_f": w_f,
        "step_us": med(step_ns),
        "p90_step_us": float(np.percentile(step_ns, 90)) / 1e3,
        "cpu_step_us": med(cpu_ns),
        "plan_us": med(plan_ns),
        "update_us": med(upd_ns),
        "consume_us": med(cons_ns),
        "mean_taken": float(np.mean(taken)),
        "far_steps": far_steps,
    }


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options (``--repeats``, ``--rounds``) after the common ones."""
    add_common_arguments(parser)
    parser.add_argument(
        "--repeats", type=positive_int, metavar="N", help="calls timed per figure (default 2000, quick 200)"
    )
    parser.add_argument("--rounds", type=positive_int, metavar="N", help="rounds of each figure (default 3, quick 1)")


def _rounds(fn, rounds: int) -> list[dict[str, Any]]:
    return [fn() for _ in range(rounds)]


def _median_of(rows: list[dict[str, Any]], key: str) -> dict[str, Any]:
    vals = np.array([r[key] for r in rows], dtype=float)
    return {"median_us": float(np.median(vals)), "rounds_us": vals.tolist()}


def _machine() -> dict[str, Any]:
    import numpy

    try:
        load = list(os.getloadavg())
    except OSError:  # pragma: no cover - not on every platform
        load = None
    return {
        "platform": platform.platform(),
        "processor": platform.processor() or platform.machine(),
        "python": platform.python_version(),
        "numpy": numpy.__version__,
        "cpu_count": os.cpu_count(),
        "load_average": load,
    }


def _figure(res: dict[str, Any], path: Path) -> str:
    plt = pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11, 4.3))
    bars = [
        ("Riccati solve\nfull matrix", res["riccati"]["full_matrix"]["median_us"], "tab:orange"),
        ("Riccati solve\nfast path", res["riccati"]["fast"]["median_us"], "tab:blue"),
        ("agent step\n(median)", res["step"]["step"]["median_us"], "tab:green"),
        ("agent step\n(90th pct.)", res["step"]["p90_step"]["median_us"], "tab:olive"),
        ("paper: Riccati\nsolve", PAPER_RICCATI_MS * 1e3, "0.6"),
    ]
    names = [b[0] for b in bars]
    vals_ms = np.array([b[1] for b in bars]) / 1e3
    ax.bar(range(len(bars)), vals_ms, color=[b[2] for b in bars])
    for i, v in enumerate(vals_ms):
        ax.text(i, v * 1.15, f"{v:.3g} ms", ha="center", va="bottom", fontsize=8)
    ax.axhline(
        PAPER_DT_S * 1e3, color="k", ls="--", lw=1, label=f"replanning interval $\\Delta t$ = {PAPER_DT_S * 1e3:g} ms"
    )
    ax.set_yscale("log")
    ax.set_ylim(min(vals_ms) / 3, PAPER_DT_S * 1e3 * 3)
    ax.set_xticks(range(len(bars)), names, fontsize=7.5)
    ax.set_ylabel("wall time per call (ms, log scale)")
    sc = res["scenario"]
    ax.set_title(f"T = {sc['horizon']}, d = 2, dt = {sc['dt']} s, {sc['samples']} samples, this machine")
    ax.legend(loc="upper left")
    ax.grid(True, axis="y", which="both", alpha=0.25)

    sweep = res["horizon_sweep"]
    ts = np.array(sweep["T"], dtype=float)
    for key, colour, label in (
        ("full_matrix_us", "tab:orange", "full-matrix reference"),
        ("fast_us", "tab:blue", "fast path"),
    ):
        y = np.array(sweep[key]) / 1e3
        fit = sweep["fits"][key]
        bx.loglog(ts, y, "o", color=colour, label=f"{label}")
        m = ts >= sweep["fit_from_T"]
        xs = np.geomspace(ts[m].min(), ts.max(), 20)
        bx.loglog(
            xs,
            10 ** fit["intercept"] * xs ** fit["slope"] / 1e3,
            "-",
            color=colour,
            lw=1.2,
            label=f"{label}: fitted slope {fit['slope']:.2f} (T >= {sweep['fit_from_T']})",
        )
    bx.axhline(PAPER_RICCATI_MS, color="0.5", ls=":", lw=1.2, label="paper: 0.49 ms")
    bx.set_xlabel("LQR horizon T (steps)")
    bx.set_ylabel("Riccati solve time (ms)")
    bx.set_title("Riccati solve against the horizon (theory: $O(T\\,d^3)$)")
    bx.grid(True, which="both", alpha=0.25)
    bx.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    return save_figure(fig, path)


def compute(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    """Time, draw ``timing.png``; returns the results."""
    quick = args.quick
    repeats = args.repeats or (200 if quick else 2000)
    rounds = args.rounds or (1 if quick else 3)
    sc = named_scenario(DEFAULT_SCENARIO)
    manifold = sc.build_manifold()
    alpha = alpha_for(sc.alpha_convention, sc.capacities, 0)
    samples = int(sc.target["samples"])
    ric = _rounds(
        lambda: riccati_bench(T=sc.horizon, d=manifold.dim, repeats=repeats, alpha=alpha, dt=sc.dt, w_f=sc.w_f), rounds
    )
    step = _rounds(
        lambda: bench_step(
            manifold, samples, sc.horizon, sc.dt, repeats, capacity=round(1 / alpha), w_f=sc.w_f, seed=args.seed
        ),
        rounds,
    )
    horizons = [5, 10, 20, 40] if quick else [5, 10, 20, 40, 80, 160, 320, 640]
    sweep_rows = [
        riccati_bench(T=t, d=manifold.dim, repeats=max(50, repeats // 4), alpha=alpha, dt=sc.dt, w_f=sc.w_f)
        for t in horizons
    ]
    fit_from = 10 if quick else 40
    ts = np.array(horizons, dtype=float)
    fits = {}
    for key in ("full_matrix_us", "fast_us"):
        y = np.array([r[key] for r in sweep_rows])
        m = ts >= fit_from
        fits[key] = loglog_fit(ts[m], y[m]).as_dict()
    riccati = {"full_matrix": _median_of(ric, "full_matrix_us"), "fast": _median_of(ric, "fast_us")}
    step_res = {k: _median_of(step, f"{k}_us") for k in ("step", "p90_step", "cpu_step", "plan", "update", "consume")}
    paper_us = PAPER_RICCATI_MS * 1e3
    res = {
        "scenario": {
            "name": sc.name,
            "horizon": sc.horizon,
            "dt": sc.dt,
            "w_f": sc.w_f,
            "alpha": alpha,
            "samples": samples,
            "manifold": repr(manifold),
        },
        "repeats": repeats,
        "rounds": rounds,
        "riccati": riccati,
        "step": step_res,
        "step_details": {
            "mean_taken": float(np.mean([s["mean_taken"] for s in step])),
            "far_steps": int(sum(s["far_steps"] for s in step)),
        },
        "riccati_full_matrix_ms": riccati["full_matrix"]["median_us"] / 1e3,
        "riccati_fast_ms": riccati["fast"]["median_us"] / 1e3,
        "step_ms": step_res["step"]["median_us"] / 1e3,
        "paper_riccati_ms": PAPER_RICCATI_MS,
        "dt_ms": sc.dt * 1e3,
        "ratio_to_paper": {
            "riccati_full_matrix": riccati["full_matrix"]["median_us"] / paper_us,
            "riccati_fast": riccati["fast"]["median_us"] / paper_us,
            "step": step_res["step"]["median_us"] / paper_us,
        },
        "share_of_dt": {
            "riccati_fast": riccati["fast"]["median_us"] / (sc.dt * 1e6),
            "step": step_res["step"]["median_us"] / (sc.dt * 1e6),
        },
        "horizon_sweep": {
            "T": horizons,
            "full_matrix_us": [r["full_matrix_us"] for r in sweep_rows],
            "fast_us": [r["fast_us"] for r in sweep_rows],
            "fit_from_T": fit_from,
            "fits": fits,
        },
        "machine": _machine(),
    }
    res["figures"] = [_figure(res, folder / "timing.png")]
    return res


def _summary(r: dict[str, Any]) -> str:
    return (
        f"Riccati solve {r['riccati_full_matrix_ms']:.3f} ms (full matrix), {r['riccati_fast_ms']:.4f} ms (fast); "
        f"whole step {r['step_ms']:.3f} ms; paper 0.49 ms against dt = {r['dt_ms']:g} ms"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``rd2oc-swarm experiment timing``; returns the exit code."""
    return run_experiment(NAME, argv, add_arguments, compute, _summary, __doc__.splitlines()[0])
