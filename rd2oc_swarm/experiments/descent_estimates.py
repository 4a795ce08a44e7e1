"""The estimates of ``rd2oc-swarm experiment descent`` from its step records: pure functions, no runs.

:mod:`rd2oc_swarm.experiments.descent` records the steps (its docstring
defines ``r_k``, ``sigma_k``, ``rho_k``, ``Delta Psi_k`` and the three
sources); :func:`analyse` turns a table of them into the constants.

Estimates
---------
The steps *the theorem covers* are the tracking phase's steps that meet
Assumption 2's spread condition ``sigma_k <= GAMMA |r_k|`` (eq.
``target_spread_alignment``).

- ``c2``: the ``1 - ALIGN_SHARE`` quantile regression line of the alignment
  ratio ``<r_k, v_k>/|r_k|^2`` on ``kappa rho_k^3/|r_k|^2`` over the covered
  steps, slope ``-c2`` constrained to ``c2 >= 0`` (``kappa`` the manifold's
  curvature bound): how much the lower tail of the alignment degrades with
  curvature times size. 0 when it does not.
- ``c1``: given ``c2``, the largest constant for which eq. ``lqr_alignment``
  holds on at least ``ALIGN_SHARE`` of the covered steps; ``C7 = c1 / 2``.
  With ``c2 > 0``, ``c1`` is the alignment as ``rho -> 0``; ``c1_c2_zero``
  is the same constant for ``c2 = 0``, and ``rho_star_theory =
  c1 / (4 c2 kappa max(1, GAMMA)^3)`` the proof's sufficient radius (eq.
  ``smallness_conditions``). A step is *aligned* when it satisfies eq.
  ``lqr_alignment`` with ``(c1, c2)``, and satisfies the *bound* when
  ``Delta Psi_k <= -C7 dt |r_k|^2`` (eq. ``descent``).
- ``rho_star``: the covered steps in equal-count bins of ``rho_k``; the bins
  are read upwards from the smallest ``rho``, and ``rho_star`` is the upper
  edge of the last bin before the first one in which the bound holds on fewer
  than ``BIN_PASS`` of the steps (the smallest covered ``rho_k`` if the
  first bin fails). If no bin fails, ``rho_star`` is the
  largest ``rho_k`` covered and ``rho_star_censored`` is true (on the default
  ellipsoid the exact Log, so the data, end at ``log_radius = pi``).
- ``fraction_bound_holds``: the share of the covered steps with
  ``rho_k <= rho_star`` that satisfy the bound. Beside it:
  ``fraction_aligned`` (the same steps meeting eq. ``lqr_alignment``),
  ``fraction_bound_holds_given_alignment``, ``fraction_bound_holds_all_steps``
  (every recorded step of every source with ``rho_k <= rho_star``, no
  condition at all) and the same shares per source (``sources``), where
  ``fraction_receding`` is the share with ``<r_k, v_k> < 0`` and
  ``aligned_bound_fails`` counts the aligned steps inside ``rho_star`` that
  miss the bound, ``..._within_one_step`` those of them with
  ``|r_k| < |v_k| dt`` (the step passes over its target: ``dt`` is beyond the
  theorem's ``Delta t^*`` for them).
- ``c1_by_horizon``: ``c1`` from tracking runs with the LQR of other
  horizons, beside their gain ratio ``k_p/k_v``: in steady tracking of a
  target moving at velocity ``w`` the double integrator's LQR settles at
  ``v = w``, ``r = (k_v/k_p) w``, so the alignment ratio tends to ``k_p/k_v``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import numpy as np

#: Target-spread condition of Assumption 2: ``sigma_k <= GAMMA |r_k|``.
GAMMA = 2.0
#: ``c1``: the alignment holds on at least this share of the covered steps.
ALIGN_SHARE = 0.95
#: A rho bin "holds" when the bound holds on at least this share of its covered steps.
BIN_PASS = 0.95
SOURCES = ("tracking", "approach", "team")
#: Columns of a step record.
COLUMNS = ("source", "run", "k", "rv", "r2", "sigma", "dpsi", "speed", "tracking")


def steps_table(rows: Sequence[tuple]) -> dict[str, np.ndarray]:
    """Step records (tuples in :data:`COLUMNS` order) as columns, each shape=[steps]."""
    table = np.array(rows, dtype=float).reshape(-1, len(COLUMNS))
    out = {name: table[:, j] for j, name in enumerate(COLUMNS)}
    for name in ("source", "run", "k"):
        out[name] = out[name].astype(np.int64)
    out["tracking"] = out["tracking"].astype(bool)
    return out


def lower_quantile_line(x: np.ndarray, y: np.ndarray, tau: float) -> tuple[float, float]:
    """``(a, b)`` minimizing the ``tau`` pinball loss of ``y - (a - b x)`` with ``b >= 0``.

    Parameters
    ----------
    x, y : ndarray, shape=[n]
    tau : float
        Quantile level in (0, 1).

    Returns
    -------
    a, b : float
        The ``tau`` quantile regression line ``a - b x``.
    """
    from scipy import sparse
    from scipy.optimize import linprog

    n = x.shape[0]
    # variables: a (free), b >= 0, over_i >= 0, under_i >= 0 with y_i - (a - b x_i) = over_i - under_i;
    # a point above the line costs tau per unit, one below 1 - tau.
    cost = np.concatenate([[0.0, 0.0], np.full(n, tau), np.full(n, 1.0 - tau)])
    eye = sparse.identity(n, format="csr")
    a_eq = sparse.hstack([sparse.csr_matrix(np.c_[np.ones(n), -x]), eye, -eye], format="csr")
    bounds = [(None, None), (0.0, None)] + [(0.0, None)] * (2 * n)
    res = linprog(cost, A_eq=a_eq, b_eq=y, bounds=bounds, method="highs")
    if not res.success:
        raise ValueError(f"descent: the quantile regression of the alignment failed: {res.message}")
    return float(res.x[0]), float(res.x[1])


def largest_constant(values: np.ndarray, share: float) -> float:
    """The largest ``c`` with ``values >= c`` on at least ``share`` of the entries.

    Parameters
    ----------
    values : ndarray, shape=[n]
        ``n >= 1``.
    share : float
        In (0, 1].
    """
    ordered = np.sort(values)
    need = math.ceil(share * ordered.shape[0] - 1e-12)
    return float(ordered[ordered.shape[0] - need])


def alignment_constants(rv: np.ndarray, r2: np.ndarray, rho: np.ndarray, kappa: float) -> tuple[float, float]:
    """``(c1, c2)`` of eq. ``lqr_alignment`` from covered steps (module docstring).

    Parameters
    ----------
    rv, r2, rho : ndarray, shape=[n]
        ``<r_k, v_k>``, ``|r_k|^2`` (``> 0``) and ``rho_k``.
    kappa : float
        Curvature bound.
    """
    _, c2 = lower_quantile_line(kappa * rho**3 / r2, rv / r2, 1.0 - ALIGN_SHARE)
    c2 = 0.0 if c2 < 1e-9 else c2
    return largest_constant(alignment_margin(rv, r2, rho, kappa, c2), ALIGN_SHARE), c2


def alignment_margin(rv: np.ndarray, r2: np.ndarray, rho: np.ndarray, kappa: float, c2: float) -> np.ndarray:
    """``(<r_k, v_k> + c2 kappa rho_k^3) / |r_k|^2``: eq. ``lqr_alignment`` holds with ``c1`` where this is ``>= c1``.

    Parameters
    ----------
    rv, r2, rho : ndarray, shape=[n]
    kappa, c2 : float

    Returns
    -------
    ndarray, shape=[n]
    """
    return (rv + c2 * kappa * rho**3) / r2


def _bins(rho: np.ndarray, bound: np.ndarray, aligned: np.ndarray, n_bins: int) -> list[dict[str, Any]]:
    """Equal-count bins of ``rho`` with the shares of bound-holding and aligned steps in each."""
    edges = np.quantile(rho, np.linspace(0.0, 1.0, n_bins + 1))
    bins = []
    for b in range(n_bins):
        lo, hi = float(edges[b]), float(edges[b + 1])
        m = (rho >= lo) & ((rho <= hi) if b == n_bins - 1 else (rho < hi))
        bins.append(
            {
                "rho_lo": lo,
                "rho_hi": hi,
                "steps": int(np.count_nonzero(m)),
                "fraction_bound_holds": float(bound[m].mean()) if m.any() else None,
                "fraction_aligned": float(aligned[m].mean()) if m.any() else None,
            }
        )
    return bins


def _rho_star(bins: list[dict[str, Any]], rho_max: float) -> tuple[float, bool]:
    """``(rho_star, censored)``: the upper edge of the last bin before the first failing one."""
    star = None
    for b in bins:
        f = b["fraction_bound_holds"]
        if f is not None and f < BIN_PASS:
            return (b["rho_lo"] if star is None else star), False
        if f is not None:
            star = b["rho_hi"]
    return rho_max, True


def _share(mask: np.ndarray, within: np.ndarray) -> float | None:
    return float(mask[within].mean()) if within.any() else None


def _shares(inside: np.ndarray, aligned: np.ndarray, bound: np.ndarray) -> dict[str, Any]:
    return {
        "steps_inside_rho_star": int(np.count_nonzero(inside)),
        "fraction_bound_holds": _share(bound, inside),
        "fraction_aligned": _share(aligned, inside),
        "fraction_bound_holds_given_alignment": _share(bound, inside & aligned),
    }


def analyse(steps: dict[str, np.ndarray], dt: float, n_bins: int, kappa: float) -> dict[str, Any]:
    """``c1``, ``c2``, ``C7``, ``rho_star`` and the shares (module docstring) from step records.

    Parameters
    ----------
    steps : dict of ndarray, each shape=[n]
        The columns :data:`COLUMNS` (:func:`steps_table`).
    dt : float
    n_bins : int
    kappa : float
        Curvature bound of the manifold.

    Returns
    -------
    dict

    Raises
    ------
    ValueError
        No tracking-phase step meets the spread condition.
    """
    source, rv, r2, sigma, dpsi = (steps[c] for c in ("source", "rv", "r2", "sigma", "dpsi"))
    r = np.sqrt(r2)
    rho = np.maximum(r, sigma)
    spread_ok = sigma <= GAMMA * r
    covered = steps["tracking"] & (source == 0) & spread_ok
    if not covered.any():
        raise ValueError("descent: no tracking-phase step meets the target-spread condition; nothing to fit")
    c1, c2 = alignment_constants(rv[covered], r2[covered], rho[covered], kappa)
    c7 = c1 / 2.0
    aligned = alignment_margin(rv, r2, rho, kappa, c2) >= c1
    bound = dpsi <= -c7 * dt * r2
    bins = _bins(rho[covered], bound[covered], aligned[covered], n_bins)
    rho_star, censored = _rho_star(bins, float(rho[covered].max()))
    inside = rho <= rho_star
    tracking = source == 0
    within_one_step = r < steps["speed"] * dt
    per_source = {}
    for s, name in enumerate(SOURCES):
        m = source == s
        missed = m & inside & aligned & ~bound
        per_source[name] = {
            "steps": int(np.count_nonzero(m)),
            "rho_range": [float(rho[m].min()), float(rho[m].max())] if m.any() else None,
            "fraction_spread_condition": _share(spread_ok, m),
            "fraction_receding": _share(rv < 0, m),
            **_shares(m & inside, aligned, bound),
            "aligned_bound_fails": int(np.count_nonzero(missed)),
            "aligned_bound_fails_within_one_step": int(np.count_nonzero(missed & within_one_step)),
        }
    per_source["tracking"].update(
        {
            "startup_steps": int(np.count_nonzero(tracking & ~steps["tracking"])),
            "spread_condition_fails": int(np.count_nonzero(tracking & steps["tracking"] & ~spread_ok)),
            "covered_steps": int(np.count_nonzero(covered)),
            "share_excluded": float(1.0 - np.count_nonzero(covered) / np.count_nonzero(tracking)),
        }
    )
    theory = c1 / (4.0 * c2 * kappa * max(1.0, GAMMA) ** 3) if c2 > 0 and kappa > 0 else None
    ratio = rv[covered] / r2[covered]
    return {
        "c1": c1,
        "c2": c2,
        "C7": c7,
        "rho_star": rho_star,
        "rho_star_censored": censored,
        "rho_star_theory": theory,
        "c1_c2_zero": largest_constant(rv[covered] / r2[covered], ALIGN_SHARE),
        **_shares(covered & inside, aligned, bound),
        "fraction_bound_holds_all_steps": _share(bound, inside),
        "steps": int(source.shape[0]),
        "steps_covered": int(np.count_nonzero(covered)),
        "alignment_ratio_quantiles": {
            f"q{int(q * 100):02d}": float(np.quantile(ratio, q)) for q in (0.01, 0.05, 0.25, 0.5, 0.75, 0.95)
        },
        "rho_range_covered": [float(rho[covered].min()), float(rho[covered].max())],
        "bins": bins,
        "sources": per_source,
        "_arrays": {
            "rho": rho,
            "r2": r2,
            "rate": -dpsi / dt,
            "bound": bound,
            "aligned": aligned,
            "covered": covered,
            "source": source,
            "tracking": steps["tracking"],
        },
    }
