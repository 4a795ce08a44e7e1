"""``rd2oc-swarm experiment ablation``: what the geometry and the sharing are worth.

Three methods on the default (``paper``) scenario's ellipsoid and target,
same starts, same Stage A/B selection, same gains, same number of ticks:

- ``rd2oc``: R-D²OC as :func:`rd2oc_swarm.sim.run` runs it (Stages A, B, C;
  the tangent-space target and the paper's intrinsic update);
- ``euclidean``: curvature-blind Euclidean D²OC. Stage A selects the same
  local measure (the geodesic ranking of the method), but the target is the
  weighted centroid ``c = sum_j pi_j q_j / sum_j pi_j`` of the samples in
  ambient coordinates (a point inside the ellipsoid), the command is the same
  LQR law in ambient ``R^3``, ``u = k_p (c - x) - k_v v``, and the state is
  integrated in ``R^3`` and projected back: ``x' = proj(x + dt v + dt^2/2 u)``
  (the closest point of the surface), ``v' = P_{x'}(v + dt u)`` (the tangent
  part at ``x'``). Stages B and C as in ``rd2oc``;
- ``no_stage_c``: R-D²OC without Stage C: no agent hears any other, so each
  covers the whole target alone from its own belief.

For each seed (the scenario's target and starts are redrawn), W2 of the
time-averaged agent measure ``x_1 .. x_t`` (as ``rd2oc-swarm simulate``
reports it) at a few checkpoints ``t`` (W2 is the costly part; one ground
cost per seed is shared by the three methods), and coverage progress of the
team's merged belief at every tick. A method whose team is done before the
last checkpoint keeps its final measure and coverage from then on. Mean and
spread (standard deviation, min, max) over the seeds.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..control.controller import AgentController
from ..control.rd2oc import StageAResult
from ..coverage.ground_cost import GroundCost
from ..coverage.metrics import w2_static
from ..coverage.targets import Target
from ..manifolds.base import Manifold
from ..scenario import DEFAULT_SCENARIO, Scenario, named_scenario
from .common import (
    TeamRun,
    add_common_arguments,
    closed_loop,
    positive_int,
    pyplot,
    run_experiment,
    run_w2,
    save_figure,
    scenario_summary,
    small_scenario,
)

NAME = "ablation"
VARIANTS = ("rd2oc", "euclidean", "no_stage_c")
LABELS = {
    "rd2oc": "R-D²OC",
    "euclidean": "Euclidean D²OC (curvature-blind, projected)",
    "no_stage_c": "R-D²OC without Stage C",
}
COLOURS = {"rd2oc": "tab:blue", "euclidean": "tab:red", "no_stage_c": "tab:green"}
#: Ticks run by every method (the default scenario's R-D²OC team is done after about 425).
FULL_TICKS = 450
FULL_CHECKPOINTS = (25, 50, 100, 150, 200, 300, 450)
QUICK_TICKS = 80
QUICK_CHECKPOINTS = (20, 40, 80)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options (``--seeds``) after the common ones."""
    add_common_arguments(parser)
    parser.add_argument("--seeds", type=positive_int, metavar="N", help="seeds S, S+1, ... (default 3, quick 1)")


# ================================================================ the Euclidean variant
def euclidean_control(
    manifold: Manifold,
    x: np.ndarray,
    v: np.ndarray,
    plans: list[StageAResult],
    controllers: list[AgentController],
    target: Target,
) -> np.ndarray:
    """``u_i = k_p (c_i - x_i) - k_v v_i``, ``c_i`` the ambient weighted centroid of agent i's local measure.

    Parameters
    ----------
    x, v : ndarray, shape=[agents, n]
    plans : list of StageAResult
        Each agent's Stage A at ``x_i`` (only its selection is used).
    controllers : list of AgentController
        For the gains.
    target : Target
        The samples.

    Returns
    -------
    ndarray, shape=[agents, n]
        Ambient vectors (not tangent in general).
    """
    u = np.empty_like(x)
    for i, (p, c) in enumerate(zip(plans, controllers)):
        k_p, k_v = c.lqr.first_gain_scalars
        if p.braking:
            u[i] = -k_v * v[i]
            continue
        centroid = p.pi @ target.samples[p.indices] / p.pi.sum()
        u[i] = k_p * (centroid - x[i]) - k_v * v[i]
    return u


def projected_move(manifold: Manifold, x: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float):
    """Ambient double integrator, then the closest surface point and the tangent part of the velocity.

    Returns
    -------
    x_next, v_next : ndarray, shape=[agents, n]
    """
    x_next = manifold.project(x + dt * v + (0.5 * dt * dt) * u)
    return x_next, manifold.to_tangent(x_next, v + dt * u, check=False)


def run_variant(scenario: Scenario, variant: str) -> TeamRun:
    """One team run of ``variant`` (one of :data:`VARIANTS`)."""
    if variant == "rd2oc":
        return closed_loop(scenario)
    if variant == "euclidean":
        return closed_loop(scenario, control=euclidean_control, move=projected_move)
    if variant == "no_stage_c":
        return closed_loop(scenario, share=False)
    raise ValueError(f"variant: expected one of {', '.join(VARIANTS)}, got {variant!r}")


# ================================================================ measurement
def _coverage_to(run: TeamRun, ticks: int) -> np.ndarray:
    """Coverage at ticks 0..ticks, the last value held after the run ended, shape=[ticks + 1]."""
    out = np.empty(ticks + 1)
    n = min(run.coverage.shape[0], ticks + 1)
    out[:n] = run.coverage[:n]
    out[n:] = run.coverage[n - 1]
    return out


def _first_tick(coverage: np.ndarray, level: float) -> int | None:
    hit = np.flatnonzero(coverage >= level)
    return int(hit[0]) if hit.size else None


def _stats(values: np.ndarray) -> dict[str, Any]:
    """Mean, sd (ddof 1; 0 for one seed), min, max along axis 0."""
    v = np.asarray(values, dtype=float)
    return {
        "mean": v.mean(axis=0),
        "sd": v.std(axis=0, ddof=1) if v.shape[0] > 1 else np.zeros(v.shape[1:]),
        "min": v.min(axis=0),
        "max": v.max(axis=0),
    }


def _figure(res: dict[str, Any], path: Path) -> str:
    plt = pyplot()
    fig, (ax, bx) = plt.subplots(1, 2, figsize=(11.5, 4.4))
    dt = res["dt"]
    t_ck = np.array(res["checkpoints"]) * dt
    t_all = np.arange(res["ticks"] + 1) * dt
    n_seeds = len(res["seeds"])
    spread = "min-max over seeds" if n_seeds > 1 else "one seed"
    for v in VARIANTS:
        w = res["w2"][v]
        ax.plot(t_ck, w["mean"], "o-", color=COLOURS[v], label=LABELS[v], ms=4)
        ax.fill_between(t_ck, w["min"], w["max"], color=COLOURS[v], alpha=0.18, lw=0)
        c = res["coverage"][v]
        bx.plot(t_all, np.asarray(c["mean"]) * 100, "-", color=COLOURS[v], label=LABELS[v])
        bx.fill_between(
            t_all, np.asarray(c["min"]) * 100, np.asarray(c["max"]) * 100, color=COLOURS[v], alpha=0.18, lw=0
        )
    ax.axhline(res["w2_static"]["mean"], color="0.4", ls="--", lw=1, label="agents left at their starts")
    ax.set_xlabel("time t (s)")
    ax.set_ylabel("W2, agents' time average up to t vs target (length units)")
    ax.set_title(f"W2 over time: mean of {n_seeds} seed(s), band {spread}")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="lower left", fontsize=7.5)
    bx.set_xlabel("time t (s)")
    bx.set_ylabel("coverage progress (% of target mass)")
    bx.set_ylim(0, 102)
    bx.set_title(f"coverage progress: mean, band {spread}")
    bx.grid(True, alpha=0.3)
    bx.legend(loc="lower right", fontsize=7.5)
    sc = res["scenario"]
    fig.suptitle(
        f"Ablation on {sc['manifold']['kind']} {tuple(sc['manifold']['axes'])}: {sc['agents']} agents, "
        f"{sc['samples']} samples, {res['ticks']} ticks of dt = {dt} s",
        fontsize=10,
    )
    fig.tight_layout()
    return save_figure(fig, path)


def compute(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    """Run every method for every seed, measure, draw ``ablation.png``; returns the results."""
    quick = args.quick
    n_seeds = args.seeds or (1 if quick else 3)
    ticks = QUICK_TICKS if quick else FULL_TICKS
    checkpoints = QUICK_CHECKPOINTS if quick else FULL_CHECKPOINTS
    seeds = [args.seed + s for s in range(n_seeds)]
    w2 = {v: [] for v in VARIANTS}
    cov = {v: [] for v in VARIANTS}
    ends = {v: [] for v in VARIANTS}
    walls = {v: [] for v in VARIANTS}
    statics = []
    scenario = None
    for seed in seeds:
        base = named_scenario(DEFAULT_SCENARIO).with_overrides(seed=seed, steps=ticks)
        scenario = small_scenario(base, agents=4, samples=200, capacity=300, steps=ticks) if quick else base
        ground = None
        for v in VARIANTS:
            run = run_variant(scenario, v)
            if ground is None:
                ground = GroundCost(run.manifold, run.target.samples, n_helpers=128 if quick else 512)
                statics.append(
                    w2_static(run.manifold, run.positions[0], run.target.samples, run.target.weights, ground=ground)
                )
            w2[v].append([run_w2(run, t, ground=ground) for t in checkpoints])
            cov[v].append(_coverage_to(run, ticks))
            ends[v].append(run.ticks)
            walls[v].append(run.wall_seconds)
    table = {}
    final_ref = np.array(w2["rd2oc"])[:, -1]
    for v in VARIANTS:
        c = np.array(cov[v])
        diff = np.array(w2[v])[:, -1] - final_ref
        t90 = [_first_tick(row, 0.90) for row in c]
        t99 = [_first_tick(row, 0.99) for row in c]
        table[v] = {
            "label": LABELS[v],
            "w2_final_mean": float(np.mean(np.array(w2[v])[:, -1])),
            "w2_final_sd": float(np.std(np.array(w2[v])[:, -1], ddof=1)) if n_seeds > 1 else 0.0,
            "coverage_final_mean": float(c[:, -1].mean()),
            "coverage_final_sd": float(c[:, -1].std(ddof=1)) if n_seeds > 1 else 0.0,
            "w2_final_minus_rd2oc_per_seed": diff.tolist(),
            "w2_final_minus_rd2oc_mean": float(diff.mean()),
            "ticks_to_90pct": t90,
            "ticks_to_99pct": t99,
            "ticks_run": ends[v],
            "run_seconds_mean": float(np.mean(walls[v])),
        }
    res = {
        "variants": list(VARIANTS),
        "seeds": seeds,
        "ticks": ticks,
        "checkpoints": list(checkpoints),
        "dt": scenario.dt,
        "scenario": scenario_summary(scenario),
        "w2": {v: _stats(np.array(w2[v])) for v in VARIANTS},
        "w2_per_seed": {v: w2[v] for v in VARIANTS},
        "coverage": {v: _stats(np.array(cov[v])) for v in VARIANTS},
        "w2_static": {"mean": float(np.mean(statics)), "per_seed": statics},
        "table": table,
    }
    res["figures"] = [_figure(res, folder / "ablation.png")]
    return res


def _summary(r: dict[str, Any]) -> str:
    parts = [
        f"{v}: W2 {t['w2_final_mean']:.3f}±{t['w2_final_sd']:.3f}, coverage {t['coverage_final_mean']:.3f}"
        for v, t in r["table"].items()
    ]
    return f"ablation after {r['ticks']} ticks, {len(r['seeds'])} seed(s): " + "; ".join(parts)


def main(argv: Sequence[str] | None = None) -> int:
    """``rd2oc-swarm experiment ablation``; returns the exit code."""
    return run_experiment(NAME, argv, add_arguments, compute, _summary, __doc__.splitlines()[0])
