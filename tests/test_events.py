"""The callbacks' hand-over queue."""

from __future__ import annotations

import queue
import threading

import pytest

from rd2oc_swarm.runtime.events import EventQueue


def test_events_come_out_in_order_and_beyond_the_limit_are_counted():
    q = EventQueue()
    assert [q.put(k, 3) for k in range(5)] == [True, True, True, False, False]
    assert q.qsize() == 3 and q.dropped == 2
    assert [q.get_nowait(), q.get(timeout=0.1), q.get_nowait()] == [0, 1, 2]
    with pytest.raises(queue.Empty):
        q.get(timeout=0.01)
    assert q.put(9, 3) and q.get_nowait() == 9 and q.dropped == 2


def test_drops_from_many_threads_are_all_counted():
    q = EventQueue()
    q.put("full", 1)

    def spam() -> None:
        for _ in range(1000):
            q.put("x", 1)

    threads = [threading.Thread(target=spam) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert q.dropped == 4000 and q.qsize() == 1
