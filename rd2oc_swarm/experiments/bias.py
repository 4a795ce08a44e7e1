"""``rd2oc-swarm experiment bias``: Theorem 1's cubic bias of the tangent-space target (Fig. 2(a)).

For random base points ``x0`` and random, asymmetric target clusters
``q_j = Exp_{x0}(eta_j)`` with spread ``rho_max = max_j |eta_j|``, the distance
``dist_g(q_tilde_R, q_bar_R)`` between the tangent-space target
``q_tilde_R = Exp_{x0}(eta_lin)``, ``eta_lin = sum_j pi_j Log_{x0}(q_j) / sum_j pi_j``,
and the Riemannian barycenter ``q_bar_R`` (eq. ``barycenter``, solved to
``BARYCENTER_TOL``), against ``rho_max``, on the default ellipsoid (the
``paper`` scenario's) and on the unit sphere as a check.

Clusters
--------
Each trial draws a base point uniformly by area, a cluster shape in the
tangent plane and weights, then scales the shape (``eta_j = rho * w_j``,
``max_j |w_j| = 1``) over a log grid of ``rho``. The shape is an offset
``c`` (``|c|`` uniform in [0.3, 0.8]: the agent is beside its target, as in
Stage A) plus a Gaussian cloud of 4 to 10 points, weights Dirichlet(1). It is
asymmetric on purpose: on the sphere the bias of a cluster symmetric about
``x0``'s geodesics vanishes by symmetry.

The fit
-------
Ordinary least squares of ``log10 bias`` on ``log10 rho`` over every
(trial, rho) pair with ``kappa rho^2 <= KAPPA_RHO2_MAX``, ``kappa`` the
manifold's curvature bound: there the Hessian of the Frechet energy is
``alpha I + O(kappa alpha rho^2)`` (the paper's remark after Assumption 1),
so it is within about 10 % of ``alpha I`` and Assumption 1 holds with
``lambda_min ~ alpha``. Pairs whose bias is below ``FLOOR`` (round-off of the
geometry) would be left out and counted; the grid is chosen so that none is.
The 95 % interval is t-based; the pooled fit's interval also carries the
spread of the constant between trials, so the slope with one intercept per
trial (``slope_within_trials``), the slopes of single trials and the slope of
the whole grid are reported beside it.

A second protocol, ``independent``: every point its own random cluster
(shape as above, spread log-uniform over the grid's range), fitted the same
way. There ``rho_max`` is only a proxy for the geometry that sets each
cluster's bias, and the scatter of that proxy flattens the fitted slope
(regression dilution) -- one way a measured slope falls below 3.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..manifolds import Sphere, riemannian_barycenter
from ..manifolds.base import Manifold
from ..scenario import DEFAULT_SCENARIO, named_scenario
from .common import (
    add_common_arguments,
    local_slopes,
    loglog_fit,
    positive_int,
    pyplot,
    run_experiment,
    save_figure,
)

NAME = "bias"
#: Fit where ``kappa rho^2`` is at most this (Hess F within ~10 % of alpha I).
KAPPA_RHO2_MAX = 0.1
#: Spread grid, length units: 0.01 .. 0.5, 1.7 decades.
RHO_MIN, RHO_MAX = 0.01, 0.5
#: Barycenter tolerance (step length, length units).
BARYCENTER_TOL = 1e-14
#: Biases below this are round-off, not curvature.
FLOOR = 1e-12
THEORY_SLOPE = 3.0
LABELS = {"ellipsoid": "default ellipsoid", "sphere": "unit sphere (check)"}
PAPER_SLOPE = 2.73


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options (``--trials``, ``--grid``) after the common ones."""
    add_common_arguments(parser)
    parser.add_argument(
        "--trials",
        type=positive_int,
        metavar="N",
        help="trials on the ellipsoid (default 40, quick 6); the sphere gets half as many",
    )
    parser.add_argument("--grid", type=positive_int, metavar="N", help="spread values per trial (default 20, quick 8)")
    parser.add_argument(
        "--independent",
        type=positive_int,
        metavar="N",
        help="independent clusters of the second protocol (default 200, quick 40)",
    )


def _cluster_shape(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Tangent coefficients ``w`` (m, 2) with ``max |w_j| = 1`` and weights (m,) summing to 1."""
    m = int(rng.integers(4, 11))
    angle = rng.uniform(0.0, 2.0 * math.pi)
    offset = rng.uniform(0.3, 0.8) * np.array([math.cos(angle), math.sin(angle)])
    w = offset + 0.5 * rng.standard_normal((m, 2)) * rng.uniform(0.3, 1.0, size=2)
    w /= np.max(np.linalg.norm(w, axis=1))
    return w, rng.dirichlet(np.ones(m))


def bias_curve(
    manifold: Manifold, x0: np.ndarray, w: np.ndarray, pi: np.ndarray, rhos: np.ndarray, tol: float = BARYCENTER_TOL
) -> np.ndarray:
    """``dist_g(q_tilde_R, q_bar_R)`` for the cluster ``Exp_{x0}(rho w_j)``, for each ``rho``.

    Parameters
    ----------
    manifold : Manifold
    x0 : ndarray, shape=[n]
    w : ndarray, shape=[m, dim]
        Cluster shape in the coordinates of ``manifold.tangent_basis(x0)``.
    pi : ndarray, shape=[m]
        Weights.
    rhos : ndarray, shape=[g]
        Spreads.
    tol : float
        Barycenter tolerance.

    Returns
    -------
    ndarray, shape=[g]
    """
    basis = manifold.tangent_basis(x0)
    out = np.empty(rhos.shape[0])
    for g, rho in enumerate(rhos):
        q = manifold.exp(x0, (rho * w) @ basis)
        eta = manifold.log(x0, q)
        eta_lin = pi @ eta / pi.sum()
        q_tilde = manifold.exp(x0, eta_lin)
        q_bar = riemannian_barycenter(manifold, q, pi, x0=q_tilde, tol=tol, max_iter=500)
        out[g] = float(manifold.dist(q_tilde, q_bar))
    return out


def _measure(manifold: Manifold, trials: int, rhos: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Bias curves of ``trials`` scaled clusters, shape=[trials, grid]."""
    bias = np.empty((trials, rhos.shape[0]))
    for t in range(trials):
        x0 = manifold.random_uniform(1, rng)[0]
        w, pi = _cluster_shape(rng)
        bias[t] = bias_curve(manifold, x0, w, pi, rhos)
    return bias


def _independent(manifold: Manifold, count: int, rho_fit_max: float, rng: np.random.Generator) -> dict[str, Any]:
    """The second protocol: one random cluster per point, spread log-uniform in [RHO_MIN, rho_fit_max]."""
    rho = np.exp(rng.uniform(math.log(RHO_MIN), math.log(rho_fit_max), count))
    bias = np.array(
        [
            bias_curve(manifold, manifold.random_uniform(1, rng)[0], *_cluster_shape(rng), rho[i : i + 1])[0]
            for i in range(count)
        ]
    )
    keep = bias > FLOOR
    fit = loglog_fit(rho[keep], bias[keep])
    return {"slope": fit.slope, "slope_ci95": list(fit.slope_ci), "n": fit.n, "fitted_range": list(fit.x_range)}


def _analyse(name: str, manifold: Manifold, rhos: np.ndarray, bias: np.ndarray) -> dict[str, Any]:
    kappa = float(manifold.curvature_bound())
    rho_fit_max = math.sqrt(KAPPA_RHO2_MAX / kappa)
    rho_all = np.broadcast_to(rhos, bias.shape)
    above = bias > FLOOR
    in_range = (rho_all <= rho_fit_max * (1 + 1e-12)) & above
    fit = loglog_fit(rho_all[in_range], bias[in_range])
    full = loglog_fit(rho_all[above], bias[above])
    per_trial = []
    cols = rhos <= rho_fit_max * (1 + 1e-12)
    for t in range(bias.shape[0]):
        m = cols & above[t]
        if np.count_nonzero(m) >= 3:
            per_trial.append(loglog_fit(rhos[m], bias[t, m]).slope)
    per_trial = np.array(per_trial)
    within = _within_trial_fit(np.log10(rho_all), np.log10(np.where(above, bias, 1.0)), in_range)
    median = np.median(bias, axis=0)
    # C6 in dist <= C6 kappa alpha / lambda_min rho^3 with lambda_min ~ alpha in the fitted range.
    c6 = float(np.max(bias[in_range] / (kappa * rho_all[in_range] ** 3)))
    return {
        "manifold": repr(manifold),
        "kappa": kappa,
        "trials": int(bias.shape[0]),
        "rho_grid": rhos,
        "rho_fit_max": rho_fit_max,
        "fit_rule": f"kappa * rho^2 <= {KAPPA_RHO2_MAX} and bias > {FLOOR:g}",
        "slope": fit.slope,
        "intercept": fit.intercept,
        "fit": fit.as_dict(),
        "fitted_range": [fit.x_range[0], fit.x_range[1]],
        "n": fit.n,
        "left_out_below_floor": int(np.count_nonzero(~above)),
        "slope_within_trials": within["slope"],
        "slope_within_trials_ci95": within["slope_ci95"],
        "slope_full_grid": full.slope,
        "slope_full_grid_ci95": list(full.slope_ci),
        "per_trial_slope_median": float(np.median(per_trial)) if per_trial.size else None,
        "per_trial_slope_quartiles": np.quantile(per_trial, [0.25, 0.75]).tolist() if per_trial.size else None,
        "median_bias": median,
        "local_slope_of_median": local_slopes(rhos, median),
        "C6_estimate": c6,
        "_fit": fit,
        "_bias": bias,
        "_label": name,
    }


def _within_trial_fit(lx: np.ndarray, ly: np.ndarray, mask: np.ndarray) -> dict[str, Any]:
    """Slope with one intercept per trial (rows of ``lx``, ``ly``): OLS on the within-trial deviations."""
    from scipy import stats

    dx, dy, groups = [], [], 0
    for t in range(lx.shape[0]):
        m = mask[t]
        if np.count_nonzero(m) >= 2:
            dx.append(lx[t, m] - lx[t, m].mean())
            dy.append(ly[t, m] - ly[t, m].mean())
            groups += 1
    dx, dy = np.concatenate(dx), np.concatenate(dy)
    sxx = float(dx @ dx)
    slope = float(dx @ dy) / sxx
    dof = dx.shape[0] - groups - 1
    resid = dy - slope * dx
    se = math.sqrt(float(resid @ resid) / dof / sxx)
    t = float(stats.t.ppf(0.975, dof))
    return {"slope": slope, "slope_ci95": [slope - t * se, slope + t * se]}


def _figure(blocks: list[dict[str, Any]], path: Path) -> str:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(blocks), figsize=(5.2 * len(blocks), 4.2), squeeze=False)
    for ax, b in zip(axes[0], blocks):
        rhos = np.asarray(b["rho_grid"])
        bias = b["_bias"]
        fit = b["_fit"]
        ax.loglog(
            np.broadcast_to(rhos, bias.shape).ravel(),
            bias.ravel(),
            ".",
            color="0.65",
            ms=3,
            label=f"trials ({b['trials']} clusters)",
        )
        ax.loglog(rhos, b["median_bias"], "o", color="tab:blue", ms=4, label="median over trials")
        xs = np.geomspace(*fit.x_range, 50)
        lo, hi = fit.slope_ci
        ax.loglog(
            xs,
            fit.predict(xs),
            "-",
            color="tab:red",
            lw=2,
            label=f"OLS fit: slope {fit.slope:.2f} (95% CI {lo:.2f}-{hi:.2f})",
        )
        ref = b["median_bias"][0] * (rhos / rhos[0]) ** THEORY_SLOPE
        ax.loglog(rhos, ref, "--", color="k", lw=1, label="slope 3 (Theorem 1)")
        ax.axvspan(
            rhos[0] * 0.9,
            b["rho_fit_max"],
            color="tab:green",
            alpha=0.08,
            label=rf"fitted range ($\kappa\rho^2\leq{KAPPA_RHO2_MAX}$)",
        )
        ax.set_xlabel(r"target spread $\rho_{\max}=\max_j|\mathrm{Log}_{x_0}q_j|$ (length units)")
        ax.set_ylabel(r"bias $\mathrm{dist}_g(\tilde q_R,\bar q_R)$ (length units)")
        ax.set_title(f"{LABELS[b['_label']]}: {b['manifold']}, $\\kappa$ = {b['kappa']:.3g}")
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(loc="upper left")
    fig.suptitle("Theorem 1: tangent-space target bias against target spread (paper's slope 2.73)")
    fig.tight_layout()
    return save_figure(fig, path)


def compute(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    """Measure, fit, draw ``bias.png``; returns the results."""
    trials = args.trials or (6 if args.quick else 40)
    grid = args.grid or (8 if args.quick else 20)
    if grid < 4:
        raise ValueError(f"--grid: expected at least 4 grid points, got {grid}")
    rhos = np.geomspace(RHO_MIN, RHO_MAX, grid)
    rng = np.random.default_rng(args.seed)
    scenario = named_scenario(DEFAULT_SCENARIO)
    manifolds = [("ellipsoid", scenario.build_manifold(), trials), ("sphere", Sphere(1.0), max(1, trials // 2))]
    blocks = []
    independent = args.independent or (40 if args.quick else 200)
    for name, manifold, n in manifolds:
        block = _analyse(name, manifold, rhos, _measure(manifold, n, rhos, rng))
        block["independent"] = _independent(
            manifold, independent if name == "ellipsoid" else max(10, independent // 2), block["rho_fit_max"], rng
        )
        blocks.append(block)
    figure = _figure(blocks, folder / "bias.png")
    out = {name: {k: v for k, v in b.items() if not k.startswith("_")} for (name, _, _), b in zip(manifolds, blocks)}
    main_block = out["ellipsoid"]
    return {
        "slope": main_block["slope"],
        "intercept": main_block["intercept"],
        "slope_ci95": main_block["fit"]["slope_ci95"],
        "fitted_range": main_block["fitted_range"],
        "n": main_block["n"],
        "theory_slope": THEORY_SLOPE,
        "paper_slope": PAPER_SLOPE,
        "barycenter_tol": BARYCENTER_TOL,
        "ellipsoid": out["ellipsoid"],
        "sphere": out["sphere"],
        "figures": [figure],
    }


def _summary(r: dict[str, Any]) -> str:
    lo, hi = r["slope_ci95"]
    return (
        f"bias slope {r['slope']:.3f} (95% CI {lo:.3f}-{hi:.3f}, n {r['n']}, rho {r['fitted_range'][0]:.3g}-"
        f"{r['fitted_range'][1]:.3g}) on the ellipsoid; sphere {r['sphere']['slope']:.3f}; "
        f"theory 3, paper {PAPER_SLOPE}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``rd2oc-swarm experiment bias``; returns the exit code."""
    return run_experiment(NAME, argv, add_arguments, compute, _summary, __doc__.splitlines()[0])
