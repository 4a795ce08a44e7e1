"""Watching a swarm from outside its processes: a free port, the world's status (for benchmarks and tests)."""

from __future__ import annotations

import contextlib
import socket
from typing import Any

from rd2oc_swarm.runtime.admin import AdminError, query_status


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A ``tcp/host:port`` endpoint on a port free right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


class StatusWatcher:
    """An observer's view of a swarm: a client session to ``endpoint``, opened on first use, and the status.

    For tests and benchmarks that watch a swarm from outside its processes.

    Parameters
    ----------
    endpoint : str
        A router endpoint the swarm's world is reachable through.
    swarm : str
    open_wait_s : float
        How long the first use retries opening the session.
    timeout : float
        Seconds each status query waits for the world.
    """

    def __init__(self, endpoint: str, swarm: str, open_wait_s: float = 20.0, timeout: float = 1.0) -> None:
        self.endpoint = endpoint
        self.swarm = swarm
        self.open_wait_s = open_wait_s
        self.timeout = timeout
        self._session: Any = None

    @property
    def session(self) -> Any:
        """The client session (opened now if it is not yet)."""
        if self._session is None:
            from rd2oc_swarm.wire import bus

            self._session = bus.open_with_retry(
                bus.zenoh_config("client", connect=[self.endpoint]), wait_s=self.open_wait_s
            )
        return self._session

    def status(self) -> dict[str, Any] | None:
        """:func:`query_status`, or None when no valid reply came (or no session could be opened yet).

        Each call that finds no session tries to open one for at most a
        second, so a caller polling a short run that already ended is not
        held for ``open_wait_s``.
        """
        from rd2oc_swarm.wire import bus

        if self._session is None:
            try:
                self._session = bus.open_with_retry(
                    bus.zenoh_config("client", connect=[self.endpoint]), wait_s=min(self.open_wait_s, 1.0)
                )
            except bus.BusError:
                return None
        try:
            return query_status(self._session, self.swarm, timeout=self.timeout)
        except AdminError:
            return None

    def close(self) -> None:
        """Close the session, if open."""
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None
