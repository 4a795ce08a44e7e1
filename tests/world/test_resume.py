"""A world that dies and is resumed from its journal goes on as if it had not died (in process)."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm import sim
from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.runs.runlog import JournalWriter, read_journal
from world.resume import resume_core

from .helpers import drive, small


@settings(max_examples=12, deadline=None)
@given(
    kind=st.sampled_from(["paper", "sphere"]),
    seed=st.integers(0, 2**10),
    dies=st.dictionaries(st.integers(0, 20), st.integers(0, 4), min_size=1, max_size=3),
)
def test_a_resumed_lockstep_run_is_the_simulation(tmp_path_factory, kind, seed, dies):
    """The world dies at random ticks, after sending 0 to 4 of that tick's states."""
    sc = small(kind, agents=4, samples=60, steps=20, seed=seed)
    run_dir = tmp_path_factory.mktemp("run")
    core, results, agents = drive(sc, journal_dir=run_dir, world_dies=dies.get)
    ref = sim.run(sc)
    journal = read_journal(run_dir)
    assert [r["tick"] for r in journal.ticks] == list(range(sc.steps + 1))  # one journal, each tick once
    assert journal.end is not None and not journal.damaged
    np.testing.assert_array_equal(np.stack([r.x for r in results]), ref.positions)
    np.testing.assert_array_equal([r.coverage for r in results], ref.coverage)
    np.testing.assert_array_equal([r.delta_entries for r in results[:-1]], ref.delta_entries)  # the same deltas
    np.testing.assert_array_equal(core.team_belief, ref.final_weights)
    assert sum(a.repeated for a in agents.values()) == sum(dies.values())  # those answer the tick again


def test_a_finished_run_does_not_resume(tmp_path):
    sc = small("sphere", agents=2, samples=30, steps=3)
    drive(sc, journal_dir=tmp_path)
    with pytest.raises(ConfigError, match="the run completed"):
        resume_core(sc, read_journal(tmp_path))


def test_a_cut_last_record_is_cut_off_when_the_journal_goes_on(tmp_path):
    sc = small("sphere", agents=2, samples=30, steps=3)
    drive(sc, journal_dir=tmp_path)
    path = tmp_path / "ticks.msgpack"
    whole = read_journal(tmp_path)
    raw = path.read_bytes()
    path.write_bytes(raw[: len(raw) - 5])  # the end record, cut
    writer, journal = JournalWriter.resume(tmp_path)
    assert len(journal.ticks) == len(whole.ticks) and journal.end is None
    writer.append({"kind": "end", "tick": 3, "reason": "steps", "complete": True, "wall": 0.0})
    writer.close()
    again = read_journal(tmp_path)
    assert not again.damaged and again.end is not None and len(again.ticks) == len(whole.ticks)


def test_a_journal_a_live_writer_holds_is_not_resumed(tmp_path):
    sc = small("sphere", agents=2, samples=30, steps=3)
    from world.core import WorldCore
    from world.recorder import header_record

    live = JournalWriter(tmp_path, header_record(WorldCore(sc), "s", "lockstep"))
    with pytest.raises(ConfigError, match="a live world still writes this run"):
        JournalWriter.resume(tmp_path)
    live.close()  # its process ended: the lock goes with it
    writer, journal = JournalWriter.resume(tmp_path)
    assert journal.ticks == [] and journal.end is None
    writer.close()
