"""The figures of `python -m benchmarks.swarm` computed from a run's arrays (no processes)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from benchmarks.launch_figures import MISSED_TICKS, format_table, median_run, miss_figures
from benchmarks.procstat import machine_cpu


def _run(misses: np.ndarray) -> dict:
    present = np.ones_like(misses, dtype=bool)
    return {"metrics": {"misses": int(misses[:-1].sum())}, "present": present, "misses": misses}


def test_missed_ticks_name_each_tick_with_its_count_of_agents():
    misses = np.zeros((11, 4), dtype=bool)  # ticks 0..10, the last one final
    misses[3, [0, 2]] = True
    misses[7, :] = True
    misses[10, 1] = True  # the final tick expects no control: not a miss
    m = miss_figures(_run(misses))
    assert m["missed_ticks"] == [[3, 2], [7, 4]]
    assert m["misses"] == 6 and m["agent_ticks"] == 40 and m["missed_pct"] == 15.0
    assert m["ticks_with_miss_pct"] == 20.0


def test_missed_ticks_are_capped_and_empty_without_misses():
    assert miss_figures(_run(np.zeros((5, 2), dtype=bool)))["missed_ticks"] == []
    many = np.ones((MISSED_TICKS + 10, 1), dtype=bool)
    got = miss_figures(_run(many))["missed_ticks"]
    assert len(got) == MISSED_TICKS and got[0] == [0, 1] and got[-1] == [MISSED_TICKS - 1, 1]


def test_machine_cpu_counts_steal_inside_busy_inside_total():
    busy, total, steal = machine_cpu()
    assert 0.0 <= steal <= busy <= total and total > 0.0


def test_the_table_warns_when_the_host_starved_the_machine():
    host = {"cpus": 2, "loadavg_before": [0, 0, 0], "loadavg_after": [1, 1, 1], "bench_cpu_s": 1.0}
    calm = format_table({"host": {**host, "steal_pct": 0.4, "starved": False}})
    starved = format_table({"host": {**host, "steal_pct": 21.7, "starved": True}})
    assert "steal 0.4 %" in calm and "warning" not in calm
    assert "steal 21.7 %" in starved and "warning: the host took more than 5 %" in starved


@given(st.lists(st.one_of(st.none(), st.floats(min_value=0.0, max_value=100.0)), min_size=1, max_size=9))
def test_median_run_is_the_middle_run_and_the_worse_middle_one_for_an_even_count(shares):
    k = median_run(shares)
    worst = float("inf")
    rank = [worst if v is None else v for v in shares]
    n = len(shares)
    assert 0 <= k < n
    # the upper median: at least n // 2 + 1 runs are no worse, and at least n - n // 2 no better
    assert sum(r <= rank[k] for r in rank) >= n // 2 + 1
    assert sum(r >= rank[k] for r in rank) >= n - n // 2


def test_median_run_ranks_a_run_without_a_share_as_the_worst_and_refuses_no_runs():
    assert median_run([None, 0.5, 0.2]) == 1
    assert median_run([3.0, None]) == 1
    assert median_run([0.0, 1.4]) == 1  # two runs: the worse one decides
    with pytest.raises(ValueError, match="no runs"):
        median_run([])
