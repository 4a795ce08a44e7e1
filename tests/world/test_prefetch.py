"""The finalizer's head start on W2: it follows a journal as it grows, and changes no figure."""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest

from rd2oc_swarm.coverage.ground_cost import GroundCost
from rd2oc_swarm.runs.runlog import JOURNAL, assemble, finalize, read_journal
from world.prefetch import Prefetcher, idle_policy_for_this_thread

from .helpers import drive, small


def _journal(tmp_path, name="run", kind="paper"):
    run_dir = tmp_path / name
    run_dir.mkdir()
    drive(small(kind, agents=3, samples=60, steps=12, seed=4), journal_dir=run_dir)
    return run_dir


def _visited_bins(run_dir):
    """The W2 bins of the run's visited positions, as a fresh ground makes them."""
    arrays = assemble(read_journal(run_dir))
    g = GroundCost(_manifold(run_dir), arrays["samples"])
    return np.unique(g.node_index(arrays["positions"][1:].reshape(-1, arrays["positions"].shape[-1])))


def _manifold(run_dir):
    from rd2oc_swarm.scenario import parse_scenario

    return parse_scenario(read_journal(run_dir).header["scenario"], origin="journal").build_manifold()


def _wait(pred, timeout=30.0):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(0.02)
    return False


@pytest.mark.timeout(60)
def test_it_follows_a_journal_written_in_pieces_and_the_metrics_do_not_change(tmp_path):
    """The journal's bytes arrive in two parts cut inside a record; the prefetcher reads both
    parts, prefetches every visited bin, and finalize() with its ground writes the same files."""
    done = _journal(tmp_path, "done")
    data = (done / JOURNAL).read_bytes()
    growing = tmp_path / "growing"
    growing.mkdir()
    cut = len(data) // 2 + 7
    (growing / JOURNAL).write_bytes(data[:cut])
    pre = Prefetcher(growing)
    pre.start()
    assert _wait(lambda: pre.ground is not None and pre.bins_seen > 0 and pre.bins_done == pre.bins_seen)
    part = pre.bins_seen
    with open(growing / JOURNAL, "ab") as f:
        f.write(data[cut:])
    bins = _visited_bins(done)
    assert _wait(lambda: pre.bins_done == bins.size)
    assert pre.stop() and pre.error is None
    assert 0 < part < bins.size == pre.bins_seen
    assert pre.ground._prefetched[bins].all()
    want = finalize(done, {"x": 1}, figure=False)
    got = finalize(growing, {"x": 1}, figure=False, ground=pre.ground)
    assert json.dumps(got, default=str) == json.dumps(want, default=str)


@pytest.mark.timeout(30)
def test_no_journal_yet_and_a_bad_header_end_the_head_start_quietly(tmp_path):
    pre = Prefetcher(tmp_path)
    pre.start()
    assert pre.stop(timeout=5) and pre.ground is None and pre.error is None
    import msgpack

    (tmp_path / JOURNAL).write_bytes(msgpack.packb({"kind": "header", "scenario": {"manifold": "nonsense"}}))
    pre = Prefetcher(tmp_path)
    pre.start()
    assert _wait(lambda: pre.error is not None)
    assert pre.stop(timeout=5) and pre.ground is None
    assert "ConfigError" in pre.error


def test_a_ground_for_another_run_is_refused(tmp_path):
    a, b = _journal(tmp_path, "a"), _journal(tmp_path, "b", kind="sphere")
    pre = Prefetcher(b)
    pre.start()
    assert _wait(lambda: pre.ground is not None)
    assert pre.stop()
    with pytest.raises(ValueError, match="ground: built for"):
        finalize(a, figure=False, ground=pre.ground)


@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="no SCHED_IDLE here")
def test_the_idle_policy_is_the_calling_threads_only():
    seen = {}

    def body():
        seen["set"] = idle_policy_for_this_thread()
        seen["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    assert seen["set"] and seen["policy"] == os.SCHED_IDLE
    assert os.sched_getscheduler(0) != os.SCHED_IDLE


@pytest.mark.timeout(30)
def test_stop_gives_up_on_a_batch_that_gets_no_cpu(tmp_path, monkeypatch):
    """stop(timeout) returns False while a batch is still in hand: the finalizer then goes on
    without the ground instead of waiting for a thread that gets no CPU."""
    run_dir = _journal(tmp_path)
    inside, release = threading.Event(), threading.Event()

    def stuck(self, node_ids):
        inside.set()
        release.wait(20)
        return 0

    monkeypatch.setattr(GroundCost, "prefetch", stuck)
    pre = Prefetcher(run_dir)
    pre.start()
    assert inside.wait(10)
    t0 = time.monotonic()
    assert pre.stop(timeout=0.2) is False
    assert time.monotonic() - t0 < 5
    release.set()
    assert pre.stop(timeout=10)
