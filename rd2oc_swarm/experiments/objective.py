"""``rd2oc-swarm experiment objective``: Proposition 1's fourth-order objective error.

``E(x; x_k) = V(x) - 1/2 sum_j pi_j |Log_{x_k}(x) - eta_j|^2`` (eq.
``Ek_definition``), ``V(x) = 1/2 sum_j pi_j dist_g(x, q_j)^2``,
``eta_j = Log_{x_k}(q_j)``: the gap between the true running cost and the
quadratic surrogate the LQR minimizes. Proposition 1 bounds it by
``C4 kappa alpha (|xi| + sigma_tar)^4``, ``xi = Log_{x_k}(x)``,
``sigma_tar = max_j |eta_j|``.

Each trial draws a base point ``x_k`` (uniform by area), a target cluster
shape (as in the bias experiment: offset, asymmetric, weights Dirichlet(1),
``alpha = sum pi_j = 1``) and a direction for ``xi`` with ``|xi| / s``
uniform in [0.3, 1]; the whole configuration is scaled by ``s`` over a log
grid (``xi = s xi_hat``, ``eta_j = s w_j``), so ``|xi| + sigma_tar`` is
proportional to ``s``. The order is the slope of an OLS fit of ``log10 |E|``
on ``log10 (|xi| + sigma_tar)`` over the pairs with
``kappa (|xi| + sigma_tar)^2 <= KAPPA_L2_MAX`` (the common normal
neighbourhood where the expansion's remainder is small), with a t-based 95 %
interval; ``C4_estimate`` is the largest ``|E| / (kappa alpha (|xi| +
sigma_tar)^4)`` seen there. Default ellipsoid, and the unit sphere as a check.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..manifolds import Sphere
from ..manifolds.base import Manifold
from ..scenario import DEFAULT_SCENARIO, named_scenario
from .bias import _cluster_shape
from .common import (
    add_common_arguments,
    local_slopes,
    loglog_fit,
    positive_int,
    pyplot,
    run_experiment,
    save_figure,
)

NAME = "objective"
#: Fit where ``kappa (|xi| + sigma_tar)^2`` is at most this.
KAPPA_L2_MAX = 0.1
#: Scale grid (``|xi| + sigma_tar`` is between about 1.3 s and 2 s).
S_MIN, S_MAX = 0.005, 0.4
#: Errors below this are round-off of ``V`` (about 1e-16 of it), not curvature.
FLOOR = 1e-14
THEORY_ORDER = 4.0
LABELS = {"ellipsoid": "default ellipsoid", "sphere": "unit sphere (check)"}


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options (``--trials``, ``--grid``) after the common ones."""
    add_common_arguments(parser)
    parser.add_argument(
        "--trials",
        type=positive_int,
        metavar="N",
        help="trials on the ellipsoid (default 40, quick 6); the sphere gets half as many",
    )
    parser.add_argument("--grid", type=positive_int, metavar="N", help="scales per trial (default 20, quick 8)")


def objective_error(manifold: Manifold, x_k: np.ndarray, xi: np.ndarray, eta: np.ndarray, pi: np.ndarray) -> float:
    """``E(x; x_k)`` for ``x = Exp_{x_k}(xi)`` and samples ``q_j = Exp_{x_k}(eta_j)``.

    Parameters
    ----------
    manifold : Manifold
    x_k : ndarray, shape=[n]
    xi : ndarray, shape=[n]
        Tangent at ``x_k``.
    eta : ndarray, shape=[m, n]
        Tangent at ``x_k``.
    pi : ndarray, shape=[m]

    Returns
    -------
    float
    """
    x = manifold.exp(x_k, xi)
    q = manifold.exp(x_k, eta)
    xi_c = manifold.log(x_k, x)
    eta_c = manifold.log(x_k, q)
    v = 0.5 * float(pi @ manifold.dist(x, q) ** 2)
    surrogate = 0.5 * float(pi @ np.sum((xi_c - eta_c) ** 2, axis=1))
    return v - surrogate


def _measure(manifold: Manifold, trials: int, scales: np.ndarray, rng: np.random.Generator):
    err = np.empty((trials, scales.shape[0]))
    size = np.empty_like(err)
    for t in range(trials):
        x_k = manifold.random_uniform(1, rng)[0]
        basis = manifold.tangent_basis(x_k)
        w, pi = _cluster_shape(rng)
        angle = rng.uniform(0.0, 2.0 * math.pi)
        xi_hat = rng.uniform(0.3, 1.0) * np.array([math.cos(angle), math.sin(angle)])
        for g, s in enumerate(scales):
            xi = (s * xi_hat) @ basis
            eta = (s * w) @ basis
            err[t, g] = abs(objective_error(manifold, x_k, xi, eta, pi))
            size[t, g] = s * (np.linalg.norm(xi_hat) + np.max(np.linalg.norm(w, axis=1)))
    return err, size


def _analyse(name: str, manifold: Manifold, scales: np.ndarray, err: np.ndarray, size: np.ndarray) -> dict[str, Any]:
    kappa = float(manifold.curvature_bound())
    l_max = math.sqrt(KAPPA_L2_MAX / kappa)
    above = err > FLOOR
    in_range = (size <= l_max) & above
    fit = loglog_fit(size[in_range], err[in_range])
    median_err = np.median(err, axis=0)
    median_size = np.median(size, axis=0)
    return {
        "manifold": repr(manifold),
        "kappa": kappa,
        "trials": int(err.shape[0]),
        "scale_grid": scales,
        "size_fit_max": l_max,
        "fit_rule": f"kappa * (|xi| + sigma_tar)^2 <= {KAPPA_L2_MAX} and |E| > {FLOOR:g}",
        "order": fit.slope,
        "order_ci95": list(fit.slope_ci),
        "fit": fit.as_dict(),
        "fitted_range": list(fit.x_range),
        "n": fit.n,
        "left_out_below_floor": int(np.count_nonzero(~above)),
        "C4_estimate": float(np.max(err[in_range] / (kappa * size[in_range] ** 4))),
        "median_error": median_err,
        "local_order_of_median": local_slopes(median_size, median_err),
        "_fit": fit,
        "_err": err,
        "_size": size,
        "_label": name,
    }


def _figure(blocks: list[dict[str, Any]], path: Path) -> str:
    plt = pyplot()
    fig, axes = plt.subplots(1, len(blocks), figsize=(5.2 * len(blocks), 4.2), squeeze=False)
    for ax, b in zip(axes[0], blocks):
        err, size, fit = b["_err"], b["_size"], b["_fit"]
        ax.loglog(size.ravel(), err.ravel(), ".", color="0.65", ms=3, label=f"trials ({b['trials']} configurations)")
        xs = np.geomspace(*fit.x_range, 50)
        lo, hi = fit.slope_ci
        ax.loglog(
            xs,
            fit.predict(xs),
            "-",
            color="tab:red",
            lw=2,
            label=f"OLS fit: order {fit.slope:.2f} (95% CI {lo:.2f}-{hi:.2f})",
        )
        ref_x = np.geomspace(size.min(), size.max(), 50)
        bound = b["C4_estimate"] * b["kappa"] * ref_x**4
        ax.loglog(
            ref_x,
            bound,
            "--",
            color="k",
            lw=1,
            label=rf"$C_4\kappa\alpha(|\xi|+\sigma)^4$, $C_4$ = {b['C4_estimate']:.3g}",
        )
        ax.axvspan(
            size.min() * 0.9,
            b["size_fit_max"],
            color="tab:green",
            alpha=0.08,
            label=rf"fitted range ($\kappa(|\xi|+\sigma)^2\leq{KAPPA_L2_MAX}$)",
        )
        ax.set_xlabel(r"$|\xi|+\sigma^{\mathrm{tar}}_k$ (length units)")
        ax.set_ylabel(r"$|E(x;x_k)|$ (length units$^2$, $\alpha$ = 1)")
        ax.set_title(f"{LABELS[b['_label']]}: {b['manifold']}, $\\kappa$ = {b['kappa']:.3g}")
        ax.grid(True, which="both", alpha=0.25)
        ax.legend(loc="upper left")
    fig.suptitle("Proposition 1: local objective error against displacement plus target spread (theory: order 4)")
    fig.tight_layout()
    return save_figure(fig, path)


def compute(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    """Measure, fit, draw ``objective.png``; returns the results."""
    trials = args.trials or (6 if args.quick else 40)
    grid = args.grid or (8 if args.quick else 20)
    if grid < 4:
        raise ValueError(f"--grid: expected at least 4 grid points, got {grid}")
    scales = np.geomspace(S_MIN, S_MAX, grid)
    rng = np.random.default_rng(args.seed)
    manifolds = [
        ("ellipsoid", named_scenario(DEFAULT_SCENARIO).build_manifold(), trials),
        ("sphere", Sphere(1.0), max(1, trials // 2)),
    ]
    blocks = [_analyse(name, m, scales, *_measure(m, n, scales, rng)) for name, m, n in manifolds]
    figure = _figure(blocks, folder / "objective.png")
    out = {name: {k: v for k, v in b.items() if not k.startswith("_")} for (name, _, _), b in zip(manifolds, blocks)}
    e = out["ellipsoid"]
    return {
        "order": e["order"],
        "order_ci95": e["order_ci95"],
        "intercept": e["fit"]["intercept"],
        "fitted_range": e["fitted_range"],
        "n": e["n"],
        "C4_estimate": e["C4_estimate"],
        "theory_order": THEORY_ORDER,
        "ellipsoid": e,
        "sphere": out["sphere"],
        "figures": [figure],
    }


def _summary(r: dict[str, Any]) -> str:
    lo, hi = r["order_ci95"]
    return (
        f"objective error order {r['order']:.3f} (95% CI {lo:.3f}-{hi:.3f}, n {r['n']}) on the ellipsoid; "
        f"sphere {r['sphere']['order']:.3f}; theory 4"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``rd2oc-swarm experiment objective``; returns the exit code."""
    return run_experiment(NAME, argv, add_arguments, compute, _summary, __doc__.splitlines()[0])
