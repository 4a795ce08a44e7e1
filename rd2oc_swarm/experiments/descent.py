"""``rd2oc-swarm experiment descent``: Theorem 2's local descent from closed-loop runs (Fig. 2(b)).

Every step ``k`` of a closed-loop run of the controller (Stage A,
:func:`~rd2oc_swarm.control.rd2oc.stage_a`, and the update,
:func:`~rd2oc_swarm.control.rd2oc.update`) gives, for the target ``q_bar`` of
that step, held fixed over the step and instantiated, as the paper says, as
the tangent-space target ``q_tilde_R^k = Exp_{x_k}(eta_lin)`` of Stage A:
``Psi(x) = 1/2 dist_g(x, q_bar)^2``, ``r_k = Log_{x_k}(q_bar)``,
``sigma_k = max_j |Log_{x_k}(q_j)|`` (the step's target spread),
``rho_k = max(|r_k|, sigma_k)``, ``<r_k, v_k>`` and
``Delta Psi_k = Psi(x_{k+1}) - Psi(x_k)``.

Runs (three sources)
--------------------
Theorem 2 is conditional on Assumption 2, the alignment
``<r_k, v_k> >= c1 |r_k|^2 - c2 kappa rho_k^3`` at each replanning step: a
*tracking* condition (the velocity points at the target, with a speed that
grows with the distance). The sources are kept apart so that the steps where
it is met and the steps where it is not can both be seen.

- ``tracking`` (the theorem's setting; ``c1``, ``rho_star`` and the headline
  shares come from it): one agent tracks a target that the receding horizon
  re-instantiates ahead of it at every step, as a D2OC agent's local measure
  slides along the mass it consumes. The target is a cluster of
  ``CLUSTER_SIZE`` samples (offsets ``CLUSTER_SD``-Gaussian in a frame
  carried with the motion) whose centre moves along a geodesic at a constant
  speed ``s``, stratified over the runs in [``S_MIN``, ``S_MAX``]. The agent
  starts from rest at the centre and runs ``TRACK_STEPS`` steps.
  Its *tracking phase* starts at the first step with ``|v_k| >= s``: before
  it the agent, started from rest, has not yet reached the speed of what it
  tracks, so ``<r_k, v_k>`` is still growing from 0 (the *start-up*
  transient, excluded and counted: ``startup_steps``).
- ``approach``: one agent from rest toward a fixed cluster (the same kind)
  whose centre is at a geodesic distance stratified in [``D_MIN``,
  ``D_MAX``], ``FIXED_STEPS`` steps: the paper's "fixed target" literally. The
  default gains are underdamped (damping ratio 0.46), so after the start-up
  the agent overshoots and swings back: Assumption 2 fails there.
- ``team``: the default scenario's team (Stages A, B, C), every active step
  of every agent.

Steps whose target has a sample beyond the exact Log, or whose ``Psi``
cannot be evaluated exactly, are left out and counted (``skipped``). All
runs use the default (``paper``) scenario's manifold and control parameters
(``dt``, horizon ``T``, ``w_f``, ``alpha = 1/capacity``), which fix the LQR
gains ``K_0 = [k_p I, k_v I]``.

Estimates
---------
The constants (``c1``, ``c2``, ``C7``, ``rho_star``) and the shares come from
:mod:`rd2oc_swarm.experiments.descent_estimates`, whose docstring defines them.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..control.lqr import LQRSolution, cached_solution
from ..control.rd2oc import StageAResult, alpha_for, stage_a, update
from ..coverage.targets import Target
from ..errors import LogUnavailableError
from ..manifolds.base import Manifold
from ..scenario import DEFAULT_SCENARIO, Scenario, named_scenario
from .common import (
    add_common_arguments,
    closed_loop,
    positive_int,
    pyplot,
    run_experiment,
    save_figure,
    scenario_summary,
    small_scenario,
)
from .descent_estimates import ALIGN_SHARE, BIN_PASS, GAMMA, alignment_constants, analyse, steps_table

NAME = "descent"
#: Target clusters (both single-agent sources): size and tangent standard deviation (length units).
CLUSTER_SIZE = 8
CLUSTER_SD = 0.1
#: Tracking runs: target speed range (length units/s) and steps per run.
S_MIN, S_MAX = 0.1, 2.0
TRACK_STEPS = 150
#: Approach runs: start distance range (length units) and steps per run.
D_MIN, D_MAX = 0.3, 2.8
FIXED_STEPS = 80
#: Horizons of the ``c1_by_horizon`` sweep.
HORIZONS = (5, 7, 10, 15, 20)
PAPER = {"c1": 1.40, "C7": 0.70, "rho_star": 4.1}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options (``--runs``) after the common ones."""
    add_common_arguments(parser)
    parser.add_argument(
        "--runs",
        type=positive_int,
        metavar="N",
        help="runs of each single-agent source, tracking and approach (default 24, quick 8)",
    )


# ================================================================ records
def _record(
    manifold: Manifold, x: np.ndarray, v: np.ndarray, x_next: np.ndarray, plan: StageAResult
) -> tuple[float, float, float, float, float] | None:
    """``(<r, v>, |r|^2, sigma, Delta Psi, |v|)`` of one step toward ``q_tilde``; None where not exact."""
    if plan.braking or bool(np.any(plan.far)):
        return None
    try:
        q_bar = plan.q_tilde
    except (LogUnavailableError, ValueError):
        return None
    r = manifold.log(x, q_bar, check=False, strict=False)
    d_next = float(manifold.dist(x_next, q_bar, check=False, strict=False))
    if not (np.all(np.isfinite(r)) and math.isfinite(d_next)):
        return None
    r2 = float(r @ r)
    if r2 == 0.0:
        return None
    return float(r @ v), r2, float(plan.rho_max), 0.5 * d_next * d_next - 0.5 * r2, float(math.sqrt(v @ v))


def _frame(manifold: Manifold, c: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Orthonormal tangent frame at ``c`` whose first vector is ``w/|w|``, shape=[dim, n]."""
    vectors = [w / np.linalg.norm(w)]
    for b in manifold.tangent_basis(c, check=False):
        for e in vectors:
            b = b - (b @ e) * e
        nb = np.linalg.norm(b)
        if nb > 1e-8 and len(vectors) < manifold.dim:
            vectors.append(b / nb)
    return np.array(vectors)


def _cluster(manifold: Manifold, centre: np.ndarray, offsets: np.ndarray, frame: np.ndarray) -> np.ndarray:
    """``Exp_centre(offsets @ frame)``, shape=[size, n]."""
    tangents = offsets @ frame
    return manifold.exp(np.broadcast_to(centre, tangents.shape), tangents, check=False)


def _tracking_runs(
    manifold: Manifold, scenario: Scenario, lqr: LQRSolution, runs: int, steps: int, rng: np.random.Generator
) -> tuple[list[tuple], int]:
    """Step records of ``runs`` tracking runs (columns :data:`~rd2oc_swarm.experiments.descent_estimates.COLUMNS`); and the skipped count."""
    alpha = alpha_for(scenario.alpha_convention, scenario.capacities, 0)
    beta = np.full(CLUSTER_SIZE, alpha / CLUSTER_SIZE)
    rows, skipped = [], 0
    for run in range(runs):
        s = S_MIN + (S_MAX - S_MIN) * (run + rng.uniform()) / runs  # stratified target speeds
        centre = manifold.random_uniform(1, rng)[0]
        basis = manifold.tangent_basis(centre, check=False)
        w = s * (rng.standard_normal(manifold.dim) @ basis)
        w *= s / np.linalg.norm(w)
        offsets = CLUSTER_SD * rng.standard_normal((CLUSTER_SIZE, manifold.dim))
        x, v = centre.copy(), np.zeros(manifold.ambient_dim)
        tracking = False
        for k in range(steps):
            tracking = tracking or float(np.linalg.norm(v)) >= s
            q = _cluster(manifold, centre, offsets, _frame(manifold, centre, w))
            plan = stage_a(manifold, x, v, q, beta, alpha, lqr, check=False)
            x_next, v_next = update(manifold, x, v, plan.u, scenario.dt, check=False)
            rec = _record(manifold, x, v, x_next, plan)
            if rec is None:
                skipped += 1
            else:
                rows.append((0, run, k, *rec[:4], rec[4], tracking))
            x, v = x_next, v_next
            centre, w = manifold.exp_transport(centre, w * scenario.dt, w, check=False)
            w *= s / np.linalg.norm(w)
    return rows, skipped


def _approach_runs(
    manifold: Manifold, scenario: Scenario, lqr: LQRSolution, runs: int, steps: int, rng: np.random.Generator
) -> tuple[list[tuple], int]:
    """Step records of ``runs`` runs from rest toward fixed clusters; and the skipped count."""
    alpha = alpha_for(scenario.alpha_convention, scenario.capacities, 0)
    beta = np.full(CLUSTER_SIZE, alpha / CLUSTER_SIZE)
    rows, skipped = [], 0
    for run in range(runs):
        goal = D_MIN + (D_MAX - D_MIN) * (run + rng.uniform()) / runs  # stratified start distances
        while True:
            centre, x = manifold.random_uniform(2, rng)
            try:
                d = float(manifold.dist(centre, x))
            except LogUnavailableError:
                continue
            if abs(d - goal) < 0.1:
                break
        basis = manifold.tangent_basis(centre, check=False)
        q = _cluster(manifold, centre, CLUSTER_SD * rng.standard_normal((CLUSTER_SIZE, manifold.dim)), basis)
        v = np.zeros(manifold.ambient_dim)
        for k in range(steps):
            plan = stage_a(manifold, x, v, q, beta, alpha, lqr, check=False)
            x_next, v_next = update(manifold, x, v, plan.u, scenario.dt, check=False)
            rec = _record(manifold, x, v, x_next, plan)
            if rec is None:
                skipped += 1
            else:
                rows.append((1, run, k, *rec[:4], rec[4], False))
            x, v = x_next, v_next
    return rows, skipped


def _team_run(scenario: Scenario):
    """Step records of every active step of every agent of a team run; the skipped count; the run."""
    rows: list[tuple] = []
    skipped = [0]

    def on_step(
        k: int, x: np.ndarray, v: np.ndarray, plans: list[StageAResult], x_next: np.ndarray, target: Target
    ) -> None:
        manifold = plans[0].manifold
        for i, p in enumerate(plans):
            if p.braking:
                continue
            rec = _record(manifold, x[i], v[i], x_next[i], p)
            if rec is None:
                skipped[0] += 1
            else:
                rows.append((2, i, k, *rec[:4], rec[4], False))

    run = closed_loop(scenario, on_step=on_step)
    return rows, skipped[0], run


# ================================================================ figure
_COLOURS = {"tracking": "tab:blue", "startup": "0.6", "approach": "tab:orange", "team": "tab:purple"}


def _groups(a: dict[str, np.ndarray]) -> list[tuple[str, np.ndarray, str, float, int]]:
    """``(label, mask, colour, alpha, z-order)`` of the point groups drawn, back to front."""
    tracking = a["source"] == 0
    return [
        ("team (default scenario)", a["source"] == 2, _COLOURS["team"], 0.35, 1),
        ("approach: fixed target from rest", a["source"] == 1, _COLOURS["approach"], 0.45, 2),
        ("tracking: start-up / spread cond. fails", tracking & ~a["covered"], _COLOURS["startup"], 0.5, 3),
        ("tracking phase (covered)", a["covered"], _COLOURS["tracking"], 0.6, 4),
    ]


def _figure(res: dict[str, Any], path: Path) -> str:
    plt = pyplot()
    a = res["_arrays"]
    rho, rate, r2 = a["rho"], a["rate"], a["r2"]
    c1, c7, star = res["c1"], res["C7"], res["rho_star"]
    censored = ", censored: end of data" if res["rho_star_censored"] else ""
    fig, (ax, nx, bx) = plt.subplots(1, 3, figsize=(17.0, 6.2), gridspec_kw={"width_ratios": [1.3, 1.1, 0.9]})

    for label, m, colour, alpha, z in _groups(a):
        down, up = m & (rate > 0), m & (rate <= 0)
        ax.loglog(
            rho[down] ** 2,
            rate[down],
            "o",
            ms=2.2,
            color=colour,
            alpha=alpha,
            mec="none",
            zorder=z,
            label=f"{label}: descent ({np.count_nonzero(down)})",
        )
        if up.any():
            ax.loglog(
                rho[up] ** 2,
                np.maximum(-rate[up], 1e-12),
                "x",
                ms=2.6,
                color=colour,
                alpha=alpha,
                zorder=z,
                label=f"{label}: ascent, $|$rate$|$ ({np.count_nonzero(up)})",
            )
    xs = np.geomspace(max(float((rho**2).min()), 1e-6), float((rho**2).max()), 60)
    ax.loglog(
        xs,
        c7 * xs,
        "k-",
        lw=1.8,
        zorder=6,
        label=rf"bound $C_7\rho^2$, $C_7=c_1/2$ = {c7:.3f} (the test is $C_7|r_k|^2$, see (b))",
    )
    ax.loglog(xs, c1 * xs, "k:", lw=1.2, zorder=6, label=rf"$c_1\rho^2$, $c_1$ = {c1:.3f} ($c_2$ = {res['c2']:.3f})")
    ax.axvspan(
        xs[0], star**2, color="tab:green", alpha=0.08, zorder=0, label=rf"$\rho_k\leq\rho^*$ = {star:.2f}{censored}"
    )
    ax.set_xlabel(r"$\rho_k^2=\max(|r_k|,\sigma_k)^2$ (length units$^2$)")
    ax.set_ylabel(r"descent rate $-\Delta\Psi_k/\Delta t$ (length units$^2$/s)")
    ax.set_title(
        rf"(a) descent rate against $\rho_k^2$ ($c_1$ = {c1:.2f}, paper 1.40; "
        rf"$\rho^*$ {star:.2f}, paper 4.1)"
    )
    ax.grid(True, which="both", alpha=0.25)
    ax.set_ylim(bottom=max(float(np.quantile(np.abs(rate[rate != 0]), 0.01)), 1e-8))
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=6.5, markerscale=2)

    norm = rate / r2
    for label, m, colour, alpha, z in _groups(a):
        nx.semilogx(
            rho[m],
            norm[m],
            "o",
            ms=2.0,
            color=colour,
            alpha=alpha,
            mec="none",
            zorder=z,
            label=f"{label} ({np.count_nonzero(m)})",
        )
    nx.axhline(c7, color="k", lw=1.6, zorder=6, label=rf"bound: $C_7$ = {c7:.3f}")
    nx.axhline(c1, color="k", ls=":", lw=1.2, zorder=6, label=rf"$c_1$ = {c1:.3f} (alignment as $\rho\to 0$)")
    nx.axhline(0.0, color="0.3", lw=0.6, zorder=5)
    nx.axvspan(float(rho.min()), star, color="tab:green", alpha=0.08, zorder=0, label=r"$\rho_k\leq\rho^*$")
    nx.set_yscale("symlog", linthresh=1.0)
    lo, hi = np.quantile(norm, [0.005, 0.995])
    nx.set_ylim(min(float(lo), -1.0) * 1.2, max(float(hi), 2.0 * c1) * 1.2)
    nx.set_xlabel(r"$\rho_k$ (length units)")
    nx.set_ylabel(r"$-\Delta\Psi_k/(\Delta t\,|r_k|^2)$ (1/s), symlog")
    nx.set_title(
        "(b) descent rate per unit $|r_k|^2$: the bound holds above the $C_7$ line (0.5-99.5 % of steps shown)",
        fontsize=8.5,
    )
    nx.grid(True, which="both", alpha=0.25)
    nx.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2, fontsize=6.5, markerscale=2)

    bins = res["bins"]
    centres = np.array([math.sqrt(b["rho_lo"] * b["rho_hi"]) if b["rho_lo"] > 0 else b["rho_hi"] / 2 for b in bins])
    for key, colour, label in (
        ("fraction_bound_holds", "tab:blue", "bound holds"),
        ("fraction_aligned", "tab:cyan", "aligned (Assumption 2)"),
    ):
        vals = np.array([np.nan if b[key] is None else b[key] for b in bins])
        bx.semilogx(centres, vals, "o-", color=colour, ms=4, label=f"tracking phase: {label}")
    bx.axhline(BIN_PASS, color="k", ls="--", lw=1, label=f"{BIN_PASS:.0%}")
    bx.axvline(star, color="tab:green", lw=1.2, label=r"$\rho^*$")
    for name, colour in (("approach", _COLOURS["approach"]), ("team", _COLOURS["team"])):
        s = res["sources"][name]
        if s["fraction_bound_holds"] is not None:
            bx.axhline(
                s["fraction_bound_holds"],
                color=colour,
                ls=":",
                lw=1.4,
                label=f"{name}: bound holds, all steps inside $\\rho^*$ ({s['fraction_bound_holds']:.0%})",
            )
    bx.set_ylim(0, 1.05)
    bx.set_xlabel(r"$\rho_k$ (length units), equal-count bins of the tracking phase")
    bx.set_ylabel("share of steps")
    bx.set_title(
        f"(c) inside $\\rho^*$: bound on {res['fraction_bound_holds']:.1%} of covered steps, "
        f"aligned {res['fraction_aligned']:.1%}",
        fontsize=8.5,
    )
    bx.grid(True, which="both", alpha=0.25)
    bx.legend(loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=1, fontsize=6.5)
    fig.tight_layout()
    return save_figure(fig, path)


# ================================================================ main
def _lqr(scenario: Scenario, manifold: Manifold, horizon: int) -> LQRSolution:
    alpha = alpha_for(scenario.alpha_convention, scenario.capacities, 0)
    return cached_solution(alpha, scenario.dt, horizon, scenario.w_f, manifold.dim)


def _c1_by_horizon(base: Scenario, manifold: Manifold, runs: int, steps: int, seed: int, kappa: float) -> dict:
    """``c1`` (and the median alignment ratio) of tracking runs under the LQR of each of :data:`HORIZONS`."""
    out = {}
    for horizon in HORIZONS:
        lqr = _lqr(base, manifold, horizon)
        rows, _ = _tracking_runs(manifold, base, lqr, runs, steps, np.random.default_rng((seed, 2)))
        t = steps_table(rows)
        r = np.sqrt(t["r2"])
        cov = t["tracking"] & (t["sigma"] <= GAMMA * r)
        k_p, k_v = lqr.first_gain_scalars
        entry: dict[str, Any] = {
            "k_p": k_p,
            "k_v": k_v,
            "gain_ratio": k_p / k_v,
            "damping_ratio": k_v / (2.0 * math.sqrt(k_p)),
            "covered_steps": int(cov.sum()),
        }
        if cov.any():
            c1, c2 = alignment_constants(t["rv"][cov], t["r2"][cov], np.maximum(r, t["sigma"])[cov], kappa)
            entry.update({"c1": c1, "c2": c2, "median_alignment_ratio": float(np.median(t["rv"][cov] / t["r2"][cov]))})
        out[str(horizon)] = entry
    return out


def compute(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    """Run the three sources, analyse, draw ``descent.png``; returns the results."""
    quick = args.quick
    runs = args.runs or (8 if quick else 24)
    track_steps = 100 if quick else TRACK_STEPS
    fixed_steps = 40 if quick else FIXED_STEPS
    base = named_scenario(DEFAULT_SCENARIO).with_overrides(seed=args.seed)
    manifold = base.build_manifold()
    kappa = float(manifold.curvature_bound())
    lqr = _lqr(base, manifold, base.horizon)
    tracking, tracking_skipped = _tracking_runs(
        manifold, base, lqr, runs, track_steps, np.random.default_rng((args.seed, 0))
    )
    approach, approach_skipped = _approach_runs(
        manifold, base, lqr, runs, fixed_steps, np.random.default_rng((args.seed, 1))
    )
    team_scenario = base
    if quick:
        team_scenario = small_scenario(base, agents=3, samples=150, capacity=base.capacities[0], steps=60)
    team, team_skipped, team_run = _team_run(team_scenario)
    res = analyse(steps_table(tracking + approach + team), base.dt, 5 if quick else 10, kappa)
    src = res["sources"]
    src["tracking"].update(
        {
            "runs": runs,
            "steps_per_run": track_steps,
            "skipped": tracking_skipped,
            "target_speed": [S_MIN, S_MAX],
            "cluster_size": CLUSTER_SIZE,
            "cluster_sd": CLUSTER_SD,
        }
    )
    src["approach"].update(
        {
            "runs": runs,
            "steps_per_run": fixed_steps,
            "skipped": approach_skipped,
            "start_distance": [D_MIN, D_MAX],
            "cluster_size": CLUSTER_SIZE,
            "cluster_sd": CLUSTER_SD,
        }
    )
    src["team"].update({"skipped": team_skipped, "ticks": team_run.ticks, "scenario": scenario_summary(team_scenario)})
    k_p, k_v = lqr.first_gain_scalars
    sweep_runs = max(2, runs // 2)
    by_horizon = _c1_by_horizon(base, manifold, sweep_runs, track_steps, args.seed, kappa)
    figure = _figure(res, folder / "descent.png")
    out = {k: v for k, v in res.items() if not k.startswith("_")}
    return {
        **out,
        "kappa": kappa,
        "gamma": GAMMA,
        "align_share": ALIGN_SHARE,
        "bin_pass": BIN_PASS,
        "control": {
            "dt": base.dt,
            "horizon": base.horizon,
            "w_f": base.w_f,
            "alpha": alpha_for(base.alpha_convention, base.capacities, 0),
            "k_p": k_p,
            "k_v": k_v,
            "gain_ratio": k_p / k_v,
            "damping_ratio": k_v / (2.0 * math.sqrt(k_p)),
        },
        "c1_by_horizon": {"runs": sweep_runs, "steps_per_run": track_steps, "horizons": by_horizon},
        "paper": PAPER,
        "figures": [figure],
    }


def _summary(r: dict[str, Any]) -> str:
    star = f"{r['rho_star']:.2f}" + (" (censored)" if r["rho_star_censored"] else "")
    s = r["sources"]
    return (
        f"descent c1 {r['c1']:.3f} c2 {r['c2']:.3f} C7 {r['C7']:.3f} rho* {star}: bound holds on "
        f"{r['fraction_bound_holds']:.3f} of the covered tracking steps inside rho* "
        f"(aligned {r['fraction_aligned']:.3f}; {s['tracking']['share_excluded']:.3f} of tracking steps excluded); "
        f"all steps {r['fraction_bound_holds_all_steps']:.3f}, "
        f"approach {s['approach']['fraction_bound_holds']:.3f}, "
        f"team {s['team']['fraction_bound_holds']:.3f}; paper c1 1.40, rho* 4.1"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``rd2oc-swarm experiment descent``; returns the exit code."""
    return run_experiment(NAME, argv, add_arguments, compute, _summary, __doc__.splitlines()[0])
