"""The experiments' shared pieces: the team loop against the simulator, the fit, the output, the dispatcher."""

import argparse
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm import experiments, sim
from rd2oc_swarm.experiments import common
from rd2oc_swarm.scenario import named_scenario


def test_closed_loop_reproduces_the_simulator():
    sc = common.small_scenario(named_scenario("paper"), agents=3, samples=120, capacity=100, steps=25)
    ref = sim.run(sc)
    got = common.closed_loop(sc, record_beliefs=True)
    np.testing.assert_array_equal(got.positions, ref.positions)
    np.testing.assert_array_equal(got.velocities, ref.velocities)
    np.testing.assert_array_equal(got.coverage, ref.coverage)
    np.testing.assert_array_equal(got.beliefs[-1], ref.final_weights)


@settings(max_examples=30, deadline=None)
@given(slope=st.floats(-5, 5), intercept=st.floats(-3, 3), n=st.integers(3, 30))
def test_loglog_fit_recovers_an_exact_power_law(slope, intercept, n):
    x = np.geomspace(0.01, 10.0, n)
    fit = common.loglog_fit(x, 10**intercept * x**slope)
    assert fit.slope == pytest.approx(slope, abs=1e-9)
    assert fit.intercept == pytest.approx(intercept, abs=1e-9)
    assert fit.slope_ci[0] <= fit.slope <= fit.slope_ci[1]


def test_loglog_fit_interval_covers_a_noisy_slope():
    rng = np.random.default_rng(1)
    x = np.geomspace(0.01, 1.0, 200)
    y = x**3 * np.exp(0.1 * rng.standard_normal(x.shape))
    fit = common.loglog_fit(x, y)
    assert fit.slope_ci[0] < 3.0 < fit.slope_ci[1]


@pytest.mark.parametrize(
    "x, y, match",
    [
        ([1, 2], [1, 2], "at least 3"),
        ([1, 2, -3], [1, 2, 3], "positive"),
        ([1, 1, 1], [1, 2, 3], "all x are equal"),
        ([1, 2, 3], [1, 2], "differ"),
    ],
)
def test_loglog_fit_rejects_bad_input(x, y, match):
    with pytest.raises(ValueError, match=match):
        common.loglog_fit(x, y)


def test_finite_or_none_makes_json():
    obj = {"a": np.float64(np.nan), "b": [np.int64(3), np.inf, 1.5], "c": np.array([1.0, -np.inf]), "d": np.bool_(True)}
    out = common.finite_or_none(obj)
    assert json.loads(json.dumps(out, allow_nan=False)) == {"a": None, "b": [3, None, 1.5], "c": [1.0, None], "d": True}


def test_default_out_names_the_experiment():
    assert common.default_out("bias").name.startswith("experiment-bias-")


def test_common_options():
    p = argparse.ArgumentParser()
    common.add_common_arguments(p)
    a = p.parse_args(["--quick", "--seed", "7", "--out", "x"])
    assert (a.quick, a.seed, a.out) == (True, 7, "x")
    with pytest.raises(SystemExit):
        p.parse_args(["--seed", "-1"])


def test_dispatcher_lists_every_experiment(capsys):
    assert experiments.main(["--help"]) == 0
    text = capsys.readouterr().out
    for name in experiments.EXPERIMENTS:
        mod = experiments.module(name)
        assert callable(mod.main) and callable(mod.add_arguments) and name in text


def test_dispatcher_rejects_an_unknown_name(capsys):
    assert experiments.main(["nope"]) == 2
    assert "unknown experiment 'nope'" in capsys.readouterr().err
    assert experiments.main([]) == 2
