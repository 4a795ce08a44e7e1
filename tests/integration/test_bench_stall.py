"""``python -m benchmarks.stall`` end to end: a tiny realtime swarm stopped for 300 ms, its JSON, nothing left.

The benchmark runs as a child in its own process group; whatever happens,
every process named in the run folder's ``pids.json`` is continued and
ended by pid afterwards. The checks are on what a stop of every process
must leave behind whatever the machine's speed (a tick that long, an
overrun), never on how many controls came late.
"""

from __future__ import annotations

import json

import pytest

from .harness import run_benchmark

AGENTS, STEPS, AT, FREEZE_MS = 3, 30, 8, 300


@pytest.mark.integration
@pytest.mark.timeout(120)
def test_a_stop_of_every_process_shows_as_one_long_tick_and_an_overrun(tmp_path):
    runs = tmp_path / "runs"
    code, out, err, left = run_benchmark(
        [
            "-m",
            "benchmarks.stall",
            "--agents",
            str(AGENTS),
            "--steps",
            str(STEPS),
            "--samples",
            "120",
            "--at",
            str(AT),
            "--freeze",
            str(FREEZE_MS),
            "--interval",
            "0.2",
            "--keep",
            str(runs),
            "--json",
        ],
        runs,
        100,
    )
    assert code == 0, err[-3000:]
    assert not left, f"processes left running: {left}"
    r = json.loads(out.strip().splitlines()[-1])
    assert (r["agents"], r["steps"], r["count"], r["freeze_ms"]) == (AGENTS, STEPS, 1, FREEZE_MS)
    assert r["stopped_ms"]["min"] >= FREEZE_MS and r["stopped_ms"]["total"] >= FREEZE_MS
    assert AT <= r["first_tick"] <= r["last_tick"] < STEPS
    assert r["max_tick_gap_s"] >= FREEZE_MS / 1e3  # the world was stopped inside one tick
    m, s = r["misses"], r["stall"]
    assert m["overruns"] >= 1  # it woke more than half a dt past that tick's end
    assert s["misses_before"] + s["misses_inside"] + s["misses_after"] == m["misses"]
    assert s["stretch_ticks"] == [r["first_tick"], r["last_tick"] + 2]
    assert m["complete"] is True and r["leftover_pids"] == []
