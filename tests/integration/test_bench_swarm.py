"""``python -m benchmarks.swarm``: a tiny configuration end to end, its JSON, nothing left running.

The smoke test runs the real benchmark (3 agents x 20 ticks, lockstep and
realtime) as a child in its own process group; whatever happens, every
process named in the run folders' ``pids.json`` is ended by pid afterwards.
It checks the figures' consistency, never their size (no timed assertions).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from benchmarks.launch_figures import format_table, percentiles
from benchmarks.swarm import main
from rd2oc_swarm.runtime.processes import pid_runs
from rd2oc_swarm.scenario import named_scenario

from .harness import run_benchmark

AGENTS, STEPS = 3, 20


def _check_launch(s: dict, agents: int, steps: int, probed: bool) -> None:
    assert 0 < s["ready_s"] < s["wall_s"]
    assert 0 < s["ticks"]["loop_s"] < s["wall_s"]
    assert s["ticks"]["ticks"] == s["ticks"]["tick_ms"]["n"] == steps + 1
    m = s["misses"]
    assert m["agents_present"] == agents and m["agent_ticks"] == agents * steps
    assert 0 <= m["misses"] <= m["agent_ticks"] and 0.0 <= m["missed_pct"] <= 100.0
    assert sum(n for _, n in m["missed_ticks"]) == m["misses"]  # (a short run: fewer ticks with misses than listed)
    assert m["complete"] is True and m["rejected_messages"] == 0
    lat = s["latency"]  # the journal's: every agent-tick with an on-time control, the final tick included
    assert 0 < lat["recorded"] <= m["agent_ticks_with_final"] - m["misses"]
    assert 0 <= lat["latency_ms"]["p50"] <= lat["latency_ms"]["p99"] <= lat["latency_ms"]["max"]
    p = s["probe"]
    c = s["cpu"]
    if probed:
        lat = p["latency_ms"]
        assert 0 < lat["p50"] <= lat["p90"] <= lat["p99"] <= lat["max"]
        assert 0 < p["controls_seen"] <= m["agent_ticks_with_final"]
        assert 0.0 <= p["within_dt_pct"] <= 100.0 and p["state_kb_mean"] > 0 and p["control_kb_mean"] > 0
        assert c["window"] == "probe"
    else:  # the timed lockstep launches: no observer sharing the cores; the CPU window from the journal
        assert p is None
        assert c["window"] == "ready line + journal's loop"
        assert c["window_s"] <= s["ticks"]["loop_s"] * (1 + 1e-9)
    assert c["window_s"] > 0 and c["world_s"] >= 0 and c["agents_s"] >= 0 and c["swarm_cores_used"] >= 0
    assert 0.0 <= c["steal_pct"] <= c["machine_busy_pct"] <= 100.0
    mem = s["memory"]
    assert mem["agents"]["sampled"] == agents
    rss = mem["agents"]["rss_mb"]
    assert 0 < rss["min"] <= rss["median"] <= rss["max"] <= mem["agents"]["hwm_mb"]["max"]
    for role in ("world", "router", "launcher"):
        assert 0 < mem[role]["rss_mb"] <= mem[role]["hwm_mb"]
    assert s["leftover_pids"] == []
    words = {s["pids"]["router"]: ("rd2oc_swarm.runtime.router",), s["pids"]["world"]: ("world",)}
    words.update({pid: ("agent", "--id", i) for i, pid in s["pids"]["agents"].items()})
    assert not [pid for pid, w in words.items() if pid_runs(pid, *w)]


@pytest.mark.integration
@pytest.mark.timeout(180)
def test_tiny_benchmark_prints_consistent_json(tmp_path):
    runs = tmp_path / "runs"
    code, out, err, left = run_benchmark(
        ["-m", "benchmarks.swarm", "--lockstep-agents", str(AGENTS), "--lockstep-steps", str(STEPS),
         "--realtime-agents", str(AGENTS), "--realtime-steps", str(STEPS), "--samples", "120", "--interval", "0.2",
         "--repeat", "1", "--realtime-repeat", "2", "--probe", "--keep", str(runs), "--json"], runs, 160)  # fmt: skip
    assert code == 0, err[-3000:]
    assert not left, f"processes left running: {left}"
    result = json.loads(out.strip().splitlines()[-1])

    lo = result["lockstep"]
    assert (lo["agents"], lo["steps"], lo["repeat"]) == (AGENTS, STEPS, 1)
    assert len(lo["simulate_wall_s"]) == len(lo["launch_wall_s"]) == 1
    assert 0 < lo["simulate_loop_s"][0] < lo["simulate_wall_s"][0]
    assert lo["ratio_wall"] == pytest.approx(lo["launch_wall_s"][0] / lo["simulate_wall_s"][0])
    assert lo["goal_met"] == (lo["ratio_wall"] <= lo["goal_ratio"])
    diff = lo["max_abs_position_diff"][0]
    assert diff is not None and diff >= 0  # None: the two runs' trajectories had different shapes
    if lo["launch_misses"] == [0]:
        assert diff <= 1e-9
    _check_launch(lo["last_launch"], AGENTS, STEPS, probed=False)

    assert 0.0 <= result["host"]["steal_pct"] <= 100.0
    assert result["host"]["starved"] == (result["host"]["steal_pct"] > 5.0)
    assert [r["agents"] for r in result["realtime"]] == [AGENTS]
    rt = result["realtime"][0]
    assert (rt["agents"], rt["steps"], rt["repeat"]) == (AGENTS, STEPS, 2)
    assert rt["dt"] == named_scenario("paper").dt
    shares = [b["missed_pct"] for b in rt["runs"]]
    assert len(shares) == 2 and rt["missed_pct_median"] == max(shares)  # two runs: the worse one decides
    assert rt["misses"]["missed_pct"] == rt["runs"][rt["median_run"]]["missed_pct"] == rt["missed_pct_median"]
    assert rt["goal_met"] == (rt["missed_pct_median"] < rt["goal_missed_pct"])
    assert rt["runs_meeting_goal"] == sum(v < rt["goal_missed_pct"] for v in shares)
    for b in rt["runs"]:
        assert b["starved"] == (b["steal_pct"] > 5.0)
        assert sum(n for _, n in b["missed_ticks"]) == b["misses"]  # (a short run: fewer ticks with misses than listed)
        assert b["first_missed_tick"] == (b["missed_ticks"][0][0] if b["missed_ticks"] else None)
        assert 0 <= b["latency_p50_ms"] <= b["latency_p99_ms"]
        c = b["per_agent_tick_ms"]
        assert c["swarm"] == pytest.approx(c["agents"] + c["world"] + c["router"])
        assert c["agents"] > 0 and c["world"] > 0 and b["overruns"] >= 0
        assert b["tick_ms"]["p50"] <= b["tick_ms"]["p90"] <= b["tick_ms"]["p99"] <= b["tick_ms"]["max"]
    assert rt["agent_goal_met_all_runs"] == all(b["agent_hwm_mb_max"] <= 60.0 for b in rt["runs"])
    assert rt["runs"][rt["median_run"]]["agent_hwm_mb_max"] == rt["memory"]["agents"]["hwm_mb"]["max"]
    _check_launch(rt, AGENTS, STEPS, probed=True)
    assert sorted(p.name for p in runs.iterdir() if p.name.startswith("realtime")) == [
        f"realtime-{AGENTS}-0",
        f"realtime-{AGENTS}-1",
    ]
    table = format_table(result)  # the same figures as text: a line per size, every run, the median one in detail
    assert any(line.split()[:2] == [str(AGENTS), f"{rt['missed_pct_median']:.2f}"] for line in table.splitlines())
    assert "run 1: missed" in table and "run 2: missed" in table
    assert f"the median run (run {rt['median_run'] + 1}) in detail" in table
    assert f"({rt['runs_meeting_goal']} of 2 runs under it)" in table


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--repeat", "0"], "--repeat: expected a positive integer"),
        (["--realtime-repeat", "0"], "--realtime-repeat: expected a positive integer"),
        (["--realtime-agents", "-1"], "--realtime-agents: expected a positive integer"),
        (["--realtime-agents", "8,0"], "--realtime-agents: expected a positive integer, got 0"),
        (["--samples", "0"], "--samples: expected a positive integer"),
        (["--interval", "0"], "--interval: expected a positive number"),
        (["--timeout", "inf"], "--timeout: expected a positive number"),
    ],
)
def test_bad_arguments_exit_2_and_name_the_option(argv, match, capsys):
    assert main(argv) == 2
    assert match in capsys.readouterr().err


def test_keep_folder_must_be_empty(tmp_path, capsys):
    (tmp_path / "something").write_text("x")
    assert main(["--keep", str(tmp_path)]) == 2
    assert "--keep" in capsys.readouterr().err


@given(st.lists(st.floats(min_value=-1e6, max_value=1e6), min_size=1, max_size=200))
def test_percentiles_are_ordered_and_bounded(values):
    p = percentiles(np.array(values))
    assert min(values) <= p["p50"] <= p["p90"] <= p["p99"] <= p["max"] == max(values)
    assert p["n"] == len(values)


def test_percentiles_of_nothing_is_none():
    assert percentiles(np.array([])) is None
