"""Events from zenoh's callback threads to a process's main loop (the world's, an agent's).

A ``queue.SimpleQueue`` (put and get in C, no Python-level lock) with a
bound: beyond it an event is dropped and counted, never blocking a callback
thread.
"""

from __future__ import annotations

import queue
import threading
from typing import Any


class EventQueue:
    """A bounded hand-over queue that counts what it drops (see the module docstring)."""

    def __init__(self) -> None:
        self._q: queue.SimpleQueue = queue.SimpleQueue()
        self._lock = threading.Lock()
        self._dropped = 0

    def put(self, event: Any, limit: int) -> bool:
        """Queue ``event`` unless ``limit`` events are queued already (then count it dropped); True if queued.

        Callbacks of several subscribers may both pass the check at once: the
        bound holds to within their number.
        """
        if self._q.qsize() >= limit:
            with self._lock:
                self._dropped += 1
            return False
        self._q.put(event)
        return True

    def get(self, timeout: float) -> Any:
        """The oldest event, waiting up to ``timeout`` seconds; ``queue.Empty`` if none came."""
        return self._q.get(timeout=timeout)

    def get_nowait(self) -> Any:
        """The oldest event; ``queue.Empty`` if there is none."""
        return self._q.get_nowait()

    def qsize(self) -> int:
        return self._q.qsize()

    @property
    def dropped(self) -> int:
        """Events dropped so far because the queue was full."""
        return self._dropped
