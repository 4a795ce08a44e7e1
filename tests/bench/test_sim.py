"""``python -m benchmarks.sim``: its rows are the simulator's own figures, and bad cases are usage errors."""

from __future__ import annotations

import json

import pytest

from benchmarks import sim as bench_sim
from rd2oc_swarm import sim
from rd2oc_swarm.scenario import named_scenario


def test_a_row_reports_the_run_it_timed(capsys):
    assert bench_sim.main(["--scenario", "sphere", "--case", "3x40", "--json"]) == 0
    (row,) = json.loads(capsys.readouterr().out)["rows"]
    sc = named_scenario("sphere").with_overrides(agents=3, samples=40, seed=0)
    metrics = sim.run_metrics(sim.run(sc))
    assert (row["agents"], row["samples"]) == (3, 40)
    assert row["ticks"] == metrics["steps"]
    for key in ("coverage_progress", "w2", "w2_static", "mean_delta_entries"):
        assert row[key] == pytest.approx(metrics[key], rel=1e-12, abs=1e-15)
    assert row["run_s"] > 0 and row["metrics_s"] > 0


@pytest.mark.parametrize("case", ["0", "3x0", "ax3", "3x"])
def test_bad_cases_are_usage_errors(case, capsys):
    with pytest.raises(SystemExit) as exc:
        bench_sim.main(["--case", case])
    assert exc.value.code == 2
    assert "--case" in capsys.readouterr().err
