"""``experiment descent``: Theorem 2's descent, on real files and on constructed steps."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from rd2oc_swarm.experiments import descent
from rd2oc_swarm.experiments import descent_estimates as estimates

from .helpers import all_finite, run_quick

DT = 0.1


def test_quick_run_meets_the_acceptance(tmp_path):
    r, out = run_quick("descent", tmp_path)
    assert (out / "descent.png").is_file()
    keys = (
        "c1",
        "c2",
        "C7",
        "rho_star",
        "fraction_bound_holds",
        "fraction_aligned",
        "fraction_bound_holds_given_alignment",
        "fraction_bound_holds_all_steps",
    )
    assert not all_finite({k: r[k] for k in keys})
    # The acceptance, on the steps the theorem covers (the tracking phase inside rho*).
    assert r["c1"] > 0
    assert r["fraction_bound_holds"] >= 0.95
    assert r["C7"] == pytest.approx(r["c1"] / 2)
    assert r["c2"] >= 0
    for k in keys[4:]:
        assert 0.0 <= r[k] <= 1.0
    lo, hi = r["rho_range_covered"]
    assert lo < r["rho_star"] <= hi
    assert sum(b["steps"] for b in r["bins"]) == r["steps_covered"]
    if r["rho_star_censored"]:
        assert r["steps_inside_rho_star"] == r["steps_covered"]
        assert r["fraction_aligned"] >= estimates.ALIGN_SHARE
    src = r["sources"]
    assert sum(src[name]["steps"] for name in estimates.SOURCES) == r["steps"]
    for name in estimates.SOURCES:
        assert 0 <= src[name]["aligned_bound_fails_within_one_step"] <= src[name]["aligned_bound_fails"]
    t = src["tracking"]
    assert t["startup_steps"] + t["spread_condition_fails"] + t["covered_steps"] == t["steps"]
    assert t["covered_steps"] == r["steps_covered"]
    assert t["share_excluded"] == pytest.approx(1 - t["covered_steps"] / t["steps"])
    # The default scenario's gains are what the runs used.
    c = r["control"]
    assert c["horizon"] == 10 and c["dt"] == DT and c["gain_ratio"] == pytest.approx(c["k_p"] / c["k_v"])
    sweep = r["c1_by_horizon"]["horizons"]
    assert sorted(int(h) for h in sweep) == sorted(descent.HORIZONS)
    for h in sweep.values():
        assert h["gain_ratio"] == pytest.approx(h["k_p"] / h["k_v"])


def _steps(rv, r2, sigma, dpsi, source=0, tracking=True):
    n = len(rv)
    rows = [(source, 0, k, rv[k], r2[k], sigma[k], dpsi[k], 1.0, tracking) for k in range(n)]
    return estimates.steps_table(rows)


def _join(*tables):
    return {c: np.concatenate([t[c] for t in tables]) for c in estimates.COLUMNS}


def test_steps_on_a_tracked_target_give_its_alignment_and_the_bound():
    # <r, v> = 2 |r|^2 and Delta Psi = -dt <r, v>: c1 = 2 (c2 = 0) and every step descends by the bound.
    r2 = np.geomspace(1e-3, 4.0, 60)
    res = estimates.analyse(_steps(2.0 * r2, r2, 1.5 * np.sqrt(r2), -DT * 2.0 * r2), DT, 5, kappa=1.0)
    assert res["c1"] == pytest.approx(2.0) and res["c2"] == 0.0
    assert res["C7"] == pytest.approx(1.0)
    assert res["fraction_bound_holds"] == 1.0 and res["fraction_aligned"] == 1.0
    assert res["rho_star_censored"] is True


def test_only_tracking_phase_steps_meeting_the_spread_condition_are_covered():
    r2 = np.geomspace(1e-2, 1.0, 40)
    good = _steps(r2, r2, np.sqrt(r2), -DT * r2)
    startup = _steps(np.zeros(40), r2, np.sqrt(r2), np.zeros(40), tracking=False)
    spread = _steps(-r2, r2, 3.0 * np.sqrt(r2), DT * r2)  # sigma > GAMMA |r|
    other = _steps(-r2, r2, np.sqrt(r2), DT * r2, source=2, tracking=False)
    res = estimates.analyse(_join(good, startup, spread, other), DT, 4, kappa=1.0)
    assert res["steps_covered"] == 40
    assert res["c1"] == pytest.approx(1.0)
    assert res["fraction_bound_holds"] == 1.0
    assert res["sources"]["tracking"]["startup_steps"] == 40
    assert res["sources"]["tracking"]["spread_condition_fails"] == 40
    assert res["sources"]["team"]["fraction_bound_holds"] == 0.0
    assert res["sources"]["team"]["fraction_receding"] == 1.0
    # Every recorded step inside rho*, whatever its source or phase: only the 40 good ones descend.
    inside = 120 + np.count_nonzero(3.0 * np.sqrt(r2) <= res["rho_star"])
    assert res["fraction_bound_holds_all_steps"] == pytest.approx(40 / inside)


def test_rho_star_is_where_the_bound_first_stops_holding():
    r2 = np.geomspace(1e-2, 9.0, 100)
    dpsi = -DT * 2.0 * r2
    dpsi[np.sqrt(r2) > 2.0] = +0.01  # beyond rho = 2 the objective grows though the velocity is aligned
    res = estimates.analyse(_steps(2.0 * r2, r2, np.sqrt(r2), dpsi), DT, 10, kappa=0.0)
    assert res["rho_star_censored"] is False
    assert res["rho_star"] <= 2.0 + 1e-9
    assert res["fraction_bound_holds"] == 1.0
    for b in res["bins"]:
        if b["rho_hi"] <= res["rho_star"]:
            assert b["fraction_bound_holds"] >= estimates.BIN_PASS


def test_no_covered_step_is_an_error():
    with pytest.raises(ValueError, match="target-spread"):
        estimates.analyse(_steps([1.0], [1e-4], [1.0], [-1.0]), DT, 1, kappa=1.0)
    with pytest.raises(ValueError, match="tracking-phase"):
        estimates.analyse(_steps([1.0], [1.0], [1.0], [-1.0], tracking=False), DT, 1, kappa=1.0)


finite = st.floats(-100, 100, allow_nan=False)


@settings(max_examples=60, deadline=None)
@given(arrays(float, st.integers(1, 200), elements=finite), st.floats(0.05, 1.0))
def test_largest_constant_is_the_largest_met_on_the_share(values, share):
    c = estimates.largest_constant(values, share)
    assert np.mean(values >= c) >= share - 1e-12
    above = values[values > c]
    if above.size:
        assert np.mean(values >= above.min()) < share


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 2**32 - 1), st.floats(-2.0, 2.0), st.floats(0.0, 3.0), st.floats(0.05, 0.5))
def test_lower_quantile_line_leaves_its_share_below(seed, a, b, tau):
    rng = np.random.default_rng(seed)
    n = 80
    x = rng.uniform(0, 2, n)
    y = a - b * x + rng.standard_normal(n)
    a_fit, b_fit = estimates.lower_quantile_line(x, y, tau)
    assert b_fit >= 0
    resid = y - (a_fit - b_fit * x)
    # The tau quantile fit with two parameters: at most tau n points below, (1 - tau) n above (up to the 2 on it).
    assert np.count_nonzero(resid < -1e-6) <= math.ceil(tau * n)
    assert np.count_nonzero(resid > 1e-6) <= math.ceil((1 - tau) * n)


def test_an_increasing_lower_tail_needs_no_curvature_term():
    x = np.linspace(0, 1, 50)
    y = 1.0 + 2.0 * x  # alignment improving with size: the slope constraint binds, c2 = 0
    a_fit, b_fit = estimates.lower_quantile_line(x, y, 0.05)
    assert b_fit == pytest.approx(0.0, abs=1e-9)
    assert a_fit == pytest.approx(np.quantile(y, 0.05), abs=0.05)
