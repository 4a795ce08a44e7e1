"""``python -m benchmarks.agent_tick``: its timed phases are the agent's own handling, and bad sizes are usage errors."""

from __future__ import annotations

import json

import pytest

from benchmarks import agent_tick


def test_the_timed_replay_sends_exactly_the_controls_of_handle():
    timed_figures, timed = agent_tick.replay("paper", 5, 12)
    reference_figures, reference = agent_tick.replay("paper", 5, 12, timed=False)
    assert len(timed) == 5 * 13
    assert timed == reference
    assert timed_figures["inbox_entries"] == reference_figures["inbox_entries"]


def test_the_figures_add_up(capsys):
    assert agent_tick.main(["--agents", "3,6", "--steps", "8", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [r["agents"] for r in out["rows"]] == [3, 6]
    for r in out["rows"]:
        assert r["ticks"] == 9
        assert set(r["phase_us"]) == set(agent_tick.PHASES)
        assert all(v >= 0 for v in r["phase_us"].values())
        assert r["handle_us"] == pytest.approx(sum(r["phase_us"].values()))
        # everyone in range of everyone here: an inbox holds at most one part per other agent after tick 1
        assert 0 < r["inbox_parts"] <= r["agents"] - 1
        assert r["state_bytes_p50"] <= r["state_bytes_max"]


def test_the_table_has_a_line_per_size(capsys):
    assert agent_tick.main(["--agents", "2,4", "--steps", "3", "--evict", "1"]) == 0
    lines = capsys.readouterr().out.splitlines()
    assert "evict 1 MB" in lines[0]
    assert [line.split()[0] for line in lines[2:]] == ["2", "4"]


@pytest.mark.parametrize(
    ("args", "flag"),
    [(["--agents", "0"], "--agents"), (["--agents", "4,x"], "--agents"), (["--evict", "-1"], "--evict"),
     (["--steps", "0"], "--steps")],
)  # fmt: skip
def test_bad_options_are_usage_errors(args, flag, capsys):
    with pytest.raises(SystemExit) as exc:
        agent_tick.main(args)
    assert exc.value.code == 2
    assert flag in capsys.readouterr().err


def test_an_unknown_scenario_is_one_line_and_exit_2(capsys):
    assert agent_tick.main(["--scenario", "nope", "--agents", "2", "--steps", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("python -m benchmarks.agent_tick: error:") and err.count("\n") == 1
