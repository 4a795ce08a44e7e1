"""``bench stall``'s pieces without processes: the journal's tick counter, the figures, the arguments."""

from __future__ import annotations

import re
import tempfile
from pathlib import Path

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from benchmarks.stall import AFTER_TICKS, TickCounter, main, stall_figures
from rd2oc_swarm.runs.runlog import JOURNAL


@settings(max_examples=60, deadline=None)
@given(kinds=st.lists(st.sampled_from(["header", "tick", "end"]), max_size=30), data=st.data())
def test_tick_counter_counts_whole_tick_records_as_the_journal_grows_in_any_pieces(kinds, data):
    blob = [msgpack.packb({"kind": k, "tick": i, "x": list(range(i % 7))}) for i, k in enumerate(kinds)]
    stream = b"".join(blob)
    ends = np.cumsum([len(b) for b in blob])
    cuts = sorted(data.draw(st.lists(st.integers(0, len(stream)), max_size=8)))
    with tempfile.TemporaryDirectory() as tmp:
        run_dir = Path(tmp)
        counter = TickCounter(run_dir)
        assert counter.count() == 0  # no journal yet
        written = 0
        with open(run_dir / JOURNAL, "wb") as f:
            for cut in [*cuts, len(stream)]:
                f.write(stream[written:cut])
                f.flush()
                written = max(written, cut)
                whole = sum(1 for e, k in zip(ends, kinds) if e <= written and k == "tick")
                assert counter.count() == whole
        counter.close()


def test_stall_figures_split_the_misses_around_the_stretch_and_take_latency_outside_it():
    ticks, agents = 20, 3
    misses = np.zeros((ticks + 1, agents), dtype=bool)
    misses[2, 0] = True  # before
    misses[8, :] = True  # inside: first 7, last 9, plus AFTER_TICKS
    misses[9 + AFTER_TICKS, 1] = True  # still inside
    misses[15, 2] = True  # after
    misses[ticks, :] = True  # the final tick: never counted
    latency = np.full((ticks + 1, agents), 0.010)
    latency[7 : 9 + AFTER_TICKS + 1] = 0.5  # inside: left out of the percentiles
    latency[3, 1] = np.nan
    f = stall_figures({"misses": misses, "latency": latency}, first=7, last=9)
    assert f["stretch_ticks"] == [7, 9 + AFTER_TICKS]
    assert (f["misses_before"], f["misses_inside"], f["misses_after"]) == (1, 4, 1)
    assert f["last_missed_tick"] == 15
    assert f["latency_outside_ms"]["max"] == pytest.approx(10.0)
    assert f["latency_outside_ms"]["n"] == (ticks - (9 + AFTER_TICKS - 7 + 1)) * agents - 1


def test_stall_figures_without_misses_or_latency():
    f = stall_figures({"misses": np.zeros((6, 2), dtype=bool), "latency": None}, first=1, last=2)
    assert f["last_missed_tick"] is None and f["latency_outside_ms"] is None
    assert f["misses_before"] == f["misses_inside"] == f["misses_after"] == 0


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["--agents", "0"], "--agents: expected a positive integer"),
        (["--steps", "20", "--at", "20"], r"--at: expected a tick in \[0, 20\)"),
        (["--freeze", "0"], "--freeze: expected a positive number of ms"),
        (["--period", "nan"], "--period: expected a positive number of ms"),
        (["--count", "3", "--freeze", "100", "--period", "100"], "--period: expected more than --freeze"),
        (["--timeout", "-1"], "--timeout: expected a positive number of seconds"),
    ],
)
def test_bad_arguments_exit_2_and_name_the_option(argv, match, capsys):
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert "python -m benchmarks.stall: error:" in err
    assert re.search(match, err), err
