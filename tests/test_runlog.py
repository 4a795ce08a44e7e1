"""The swarm's run journal: written per tick, read back whole or cut short."""

from __future__ import annotations

import json

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.runs.records import load_run
from rd2oc_swarm.runs.runlog import (
    JOURNAL,
    JournalWriter,
    assemble,
    finalize,
    load_any,
    pack_array,
    read_journal,
    unpack_array,
)
from rd2oc_swarm.sim import run, run_arrays, run_metrics

from .world.helpers import drive, small

N_DIM = 2


def _header():
    return {
        "swarm": "s",
        "mode": "lockstep",
        "scenario": {},
        "samples": pack_array(np.zeros((3, N_DIM))),
        "beta0": pack_array(np.full(3, 1 / 3)),
    }


def _tick(k, ids, joins=()):
    m = len(ids)
    return {
        "kind": "tick", "tick": k, "ids": list(ids), "x": pack_array(np.full((m, N_DIM), float(k))),
        "v": pack_array(np.ones((m, N_DIM))), "u": pack_array(np.full((m, N_DIM), 0.5)), "missed": [],
        "events": [{"event": "join", "id": i, "alpha": 0.1} for i in joins], "coverage": 0.01 * k,
        "belief_idx": pack_array(np.array([0]), "<i8"), "belief_val": pack_array(np.array([1 / 3 - 0.01 * k])),
        "delta_entries": 1.0,
    }  # fmt: skip


@settings(max_examples=40, deadline=None)
@given(shape=st.lists(st.integers(0, 4), min_size=0, max_size=3), dtype=st.sampled_from(["<f8", "<i8"]))
def test_arrays_round_trip(shape, dtype):
    a = np.arange(int(np.prod(shape)), dtype=float).reshape(shape)
    np.testing.assert_array_equal(unpack_array(pack_array(a, dtype)), a)


def test_unpack_array_refuses_bytes_that_do_not_fit_the_shape():
    bad = pack_array(np.zeros(3))
    bad["shape"] = [4]
    with pytest.raises(ConfigError, match="24 bytes for shape"):
        unpack_array(bad)


def test_a_journal_reads_back_what_was_written(tmp_path):
    with JournalWriter(tmp_path, _header()) as j:
        for k in range(4):
            j.append(_tick(k, [0, 1], joins=[0, 1] if k == 0 else []))
        j.append({"kind": "end", "tick": 3, "wall": 1.0})
    journal = read_journal(tmp_path)
    assert [t["tick"] for t in journal.ticks] == [0, 1, 2, 3]
    assert journal.end["tick"] == 3 and not journal.damaged


def test_a_folder_holds_one_journal(tmp_path):
    JournalWriter(tmp_path, _header()).close()
    with pytest.raises(ConfigError, match="exists already"):
        JournalWriter(tmp_path, _header())


@settings(max_examples=30, deadline=None)
@given(cut=st.integers(1, 10_000))
def test_a_journal_cut_anywhere_in_its_last_record_keeps_every_whole_record(tmp_path_factory, cut):
    d = tmp_path_factory.mktemp("j")
    with JournalWriter(d, _header()) as j:
        for k in range(3):
            j.append(_tick(k, [0]))
    whole = (d / JOURNAL).read_bytes()
    last = len(msgpack.packb(_tick(2, [0]), use_bin_type=True))
    keep = len(whole) - 1 - (cut % (last - 1))  # somewhere inside the last record
    (d / JOURNAL).write_bytes(whole[:keep])
    journal = read_journal(d)
    assert [t["tick"] for t in journal.ticks] == [0, 1]
    assert journal.end is None


def test_a_corrupt_record_ends_the_journal_there(tmp_path):
    with JournalWriter(tmp_path, _header()) as j:
        j.append(_tick(0, [0]))
    with open(tmp_path / JOURNAL, "ab") as f:
        f.write(b"\xc1" + msgpack.packb(_tick(1, [0])))
    journal = read_journal(tmp_path)
    assert len(journal.ticks) == 1 and journal.damaged


def test_no_journal_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="no ticks.msgpack"):
        read_journal(tmp_path)
    with pytest.raises(ConfigError, match="neither metrics.json"):
        load_any(tmp_path)


def test_assemble_marks_who_was_present_and_fills_the_gaps(tmp_path):
    with JournalWriter(tmp_path, _header()) as j:
        j.append(_tick(0, [0], joins=[0]))
        j.append(_tick(1, [0, 5], joins=[5]))
        j.append(_tick(2, [0, 5]))
        j.append(_tick(3, [0]))
    arrays = assemble(read_journal(tmp_path))
    assert arrays["ids"].tolist() == [0, 5]
    assert arrays["present"].tolist() == [[True, False], [True, True], [True, True], [True, False]]
    pos = arrays["positions"]
    assert pos.shape == (4, 2, N_DIM) and arrays["controls"].shape == (3, 2, N_DIM)
    np.testing.assert_array_equal(pos[0, 1], pos[1, 1])  # before it joined: its first position
    np.testing.assert_array_equal(pos[3, 1], pos[2, 1])  # after it left: its last
    np.testing.assert_array_equal(arrays["velocities"][0, 1], 0.0)
    np.testing.assert_allclose(arrays["final_weights"], [1 / 3 - 0.03, 1 / 3, 1 / 3])
    np.testing.assert_allclose(arrays["alphas"], [0.1, 0.1])
    assert arrays["control_latency"].shape == (4, 2) and np.isnan(arrays["control_latency"]).all()  # none recorded


def test_control_latency_lands_in_each_agents_column_and_nan_where_absent(tmp_path):
    with JournalWriter(tmp_path, _header()) as j:
        j.append(_tick(0, [3], joins=[3]))
        rec = _tick(1, [1, 3], joins=[1])
        rec["latency"] = pack_array(np.array([0.012, np.nan]))  # agent 3 missed tick 1
        j.append(rec)
    lat = assemble(read_journal(tmp_path))["control_latency"]
    assert lat.shape == (2, 2)  # ids [1, 3]
    assert np.isnan(lat[0]).all() and lat[1, 0] == 0.012 and np.isnan(lat[1, 1])


@pytest.mark.parametrize("name", ["sphere", "paper"])
def test_final_files_of_a_swarm_run_match_simulate(tmp_path, name):
    sc = small(name, agents=3, samples=80, steps=20, seed=2)
    drive(sc, journal_dir=tmp_path)
    metrics = finalize(tmp_path, {"rejected_messages": 0}, figure=False)
    ref = run(sc)
    expect = run_metrics(ref)
    for key in ("coverage_progress", "w2", "w2_static", "agents", "steps", "samples", "alphas", "scenario", "seed"):
        assert metrics[key] == pytest.approx(expect[key], abs=1e-12), key
    assert metrics["complete"] and metrics["misses"] == 0 and metrics["ticks"] == sc.steps + 1
    saved, arrays = load_run(tmp_path)
    assert saved == json.loads(json.dumps(metrics))
    for key, value in run_arrays(ref).items():  # lockstep with every agent answering: sim.run's arrays exactly
        np.testing.assert_array_equal(arrays[key], value, err_msg=key)


def test_a_run_cut_short_loads_and_plots(tmp_path):
    sc = small("sphere", agents=3, samples=60, steps=12)
    drive(sc, journal_dir=tmp_path)
    whole = (tmp_path / JOURNAL).read_bytes()
    (tmp_path / JOURNAL).write_bytes(whole[: len(whole) * 2 // 3])
    metrics, arrays = load_any(tmp_path)
    assert not metrics["complete"]
    assert 1 <= metrics["ticks"] < sc.steps + 1
    assert arrays["positions"].shape == (metrics["ticks"], 3, 3)
    from rd2oc_swarm.runs.plot import plot_trajectories

    out = plot_trajectories(arrays, metrics, tmp_path / "cut.png")
    assert out.stat().st_size > 0
