"""Scenario parsing: named scenarios, TOML files, and named errors for bad fields."""

import copy

import pytest

from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.scenario import (
    SCENARIOS,
    load_scenario,
    named_scenario,
    parse_scenario,
)


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_named_scenario_validates(name):
    sc = named_scenario(name)
    assert sc.name == name
    assert sc.steps == max(sc.capacities) and len(sc.capacities) == sc.agents


def test_unknown_scenario_lists_the_known_ones():
    with pytest.raises(ConfigError, match="unknown name 'nope'; known: flat, paper, sphere"):
        named_scenario("nope")


def test_toml_file_round_trip(tmp_path):
    f = tmp_path / "mine.toml"
    f.write_text(
        """
seed = 3
[manifold]
kind = "ellipsoid"
axes = [2.0, 1.5, 1.0]
[target]
kind = "uniform"
samples = 50
[agents]
count = 3
start = [2.0, 0.0, 0.0]
capacity = 10
alpha_convention = "agent"
[control]
dt = 0.05
horizon = 5
w_f = 1.0
[comm]
range = 0.5
[run]
steps = 7
"""
    )
    sc = load_scenario(f)
    assert (sc.name, sc.seed, sc.agents, sc.steps, sc.dt, sc.horizon) == ("mine", 3, 3, 7, 0.05, 5)
    assert sc.manifold == {"kind": "ellipsoid", "axes": (2.0, 1.5, 1.0)}
    assert sc.capacities == (10, 10, 10) and sc.alpha_convention == "agent"


def test_overrides_are_validated_again():
    sc = named_scenario("paper").with_overrides(agents=3, samples=40, steps=5, seed=9)
    assert (sc.agents, sc.target["samples"], sc.steps, sc.seed) == (3, 40, 5, 9)
    assert len(sc.capacities) == 3


BAD = [
    ({"control": {"dt": 0.0}}, r"control\.dt: expected a number > 0, got 0\.0"),
    ({"control": {"dt": -1}}, r"control\.dt"),
    ({"control": {"horizon": 0}}, r"control\.horizon: expected an integer >= 1, got 0"),
    ({"control": {"horizon": 2.5}}, r"control\.horizon: expected an integer"),
    ({"manifold": {"kind": "ellipsoid", "axes": [3, -2, 1]}}, r"manifold\.axes\[1\]: expected a number > 0"),
    ({"manifold": {"kind": "ellipsoid", "axes": [3, 2]}}, r"manifold\.axes: expected three"),
    ({"manifold": {"kind": "torus"}}, r"manifold\.kind"),
    ({"agents": {"capacity": -5}}, r"agents\.capacity: expected an integer >= 1, got -5"),
    ({"agents": {"alpha_convention": "both"}}, r"agents\.alpha_convention"),
    ({"agents": {"colour": "red"}}, r"unknown key 'agents\.colour'"),
    ({"speed": 3}, r"unknown key 'speed'"),
    ({"comm": {"range": "far"}}, r"comm\.range: expected a finite number"),
    ({"target": {"kind": "mixture", "samples": 10, "centres": [[1, 0, 0]], "sigmas": [0.1, 0.2]}}, r"target\.sigmas"),
    ({"target": {"kind": "file"}}, r"target\.path"),
    ({"control": "fast"}, r"\[control\] must be a table"),
]


@pytest.mark.parametrize("change,message", BAD)
def test_bad_fields_are_named(change, message):
    raw = copy.deepcopy(SCENARIOS["paper"])
    for key, value in change.items():
        if isinstance(value, dict) and isinstance(raw.get(key), dict):
            raw[key].update(value)
        else:
            raw[key] = value
    with pytest.raises(ConfigError, match=message):
        parse_scenario(raw)


def test_unreadable_files_are_reported(tmp_path):
    with pytest.raises(ConfigError, match="file not found"):
        load_scenario(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[control\ndt = 1")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load_scenario(bad)
