"""The launcher's side of the agent starter (``python -m agent.starter``) and the agents it forks.

A fresh interpreter per agent spends most of its start-up importing numpy,
zenoh and this project; the starter imports an agent's code once and forks
each agent from it. It never opens a zenoh session, so no process that holds
a session is ever forked (such a fork hangs).
"""

from __future__ import annotations

import contextlib
import json
import os
import subprocess
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .processes import child_env, exit_text, pid_runs, python_module, stop_processes

#: The exit code of a forked agent that ended after its starter died: its real code went to
#: whoever reaped it, not to the launcher.
UNKNOWN_EXIT = 255


class StarterError(RuntimeError):
    """The agent starter refused a request, did not answer, or is gone."""


class AgentStarter:
    """``python -m agent.starter`` as a child of the launcher, and the agents it forks.

    Started as :func:`spawn` starts a child (own session and process group,
    :func:`child_env`), with its stderr appended to ``log_path`` and pipes on
    its stdin (requests) and stdout (answers); the protocol is in
    :mod:`agent.starter`. A thread of this process reads the answers and the
    exit reports; requests are sent one at a time, each waiting for its
    answer.

    Parameters
    ----------
    log_path : path
        The starter's own log (``logs/starter.log``).
    env : dict or None
        Its environment, which its agents inherit (default: :func:`child_env`).
    cmd : Sequence[str] or None
        The command (default ``python -m agent.starter``).

    Raises
    ------
    OSError
        The process could not be started.
    """

    def __init__(
        self, log_path: str | os.PathLike, env: dict[str, str] | None = None, cmd: Sequence[str] | None = None
    ) -> None:
        self.log_path = Path(log_path)
        self.log_path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.log_path, "ab") as log:
            self.proc = subprocess.Popen(
                list(cmd) if cmd is not None else python_module("agent.starter"),
                stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log,
                env=child_env() if env is None else env, start_new_session=True, close_fds=True,
                text=True, encoding="utf-8", errors="replace",
            )  # fmt: skip
        self.pid = self.proc.pid
        self._cond = threading.Condition()
        self._ready = False
        self._eof = False
        self._broken: str | None = None
        self._exits: dict[int, int] = {}
        self._answers: deque[dict[str, Any]] = deque()
        self._request_lock = threading.Lock()
        self._reader = threading.Thread(target=self._read, name="agent-starter", daemon=True)
        self._reader.start()

    # ------------------------------------------------------------ reader thread
    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            try:
                msg = json.loads(line)
            except ValueError:
                msg = None
            with self._cond:
                if not isinstance(msg, dict):
                    self._broken = f"the agent starter wrote a line that is not a JSON object: {line[:200]!r}"
                elif "ready" in msg:
                    self._ready = True
                elif isinstance(msg.get("exit"), int) and isinstance(msg.get("code"), int):
                    self._exits[msg["exit"]] = msg["code"]
                else:
                    self._answers.append(msg)
                self._cond.notify_all()
        with self._cond:
            self._eof = True
            self._cond.notify_all()

    # ------------------------------------------------------------ state
    @property
    def gone(self) -> bool:
        """Whether the starter can no longer report its agents' exits (its answers ended)."""
        with self._cond:
            return self._eof

    def poll(self) -> int | None:
        """The starter's exit code, None while it runs."""
        return self.proc.poll()

    def exit_code(self, pid: int) -> int | None:
        """The exit code the starter reported for its child ``pid`` (None: not reported)."""
        with self._cond:
            return self._exits.get(pid)

    def wait_event(self, timeout: float) -> None:
        """Wait up to ``timeout`` seconds for the next line from the starter (or its end)."""
        with self._cond:
            self._cond.wait(timeout)

    def failure(self) -> str:
        """Why the starter is not ready or not usable, in words (for an error line)."""
        rc = self.proc.poll()
        if rc is None and self.gone:  # its answers closed: it is exiting, give its exit status a moment
            with contextlib.suppress(subprocess.TimeoutExpired):
                rc = self.proc.wait(timeout=2.0)
        if rc is not None:
            return f"(pid {self.pid}) exited: {exit_text(rc)}"
        if self._broken is not None:
            return f"(pid {self.pid}) is unusable: {self._broken}"
        if self.gone:
            return f"(pid {self.pid}) closed its answers"
        return f"(pid {self.pid}) did not report ready"

    def wait_ready(self, timeout: float, stop: Callable[[], bool] = lambda: False) -> bool:
        """Wait for the starter's ready line, up to ``timeout`` seconds or until ``stop()``; True if ready."""
        deadline = time.monotonic() + timeout
        with self._cond:
            while not self._ready:
                if self._eof or self._broken is not None or stop() or time.monotonic() >= deadline:
                    return False
                self._cond.wait(0.05)
            return True

    # ------------------------------------------------------------ requests
    def request(self, message: dict[str, Any], timeout: float = 15.0) -> dict[str, Any]:
        """Send one request and return its answer.

        Raises
        ------
        StarterError
            The starter answered with an error (its message), did not answer
            within ``timeout`` seconds (it is then no longer used), or is gone.
        """
        assert self.proc.stdin is not None
        with self._request_lock:
            if self._broken is not None:
                raise StarterError(self._broken)
            if self.gone:
                raise StarterError(f"the agent starter {self.failure()}")
            try:
                self.proc.stdin.write(json.dumps(message) + "\n")
                self.proc.stdin.flush()
            except (BrokenPipeError, ValueError, OSError):
                raise StarterError(f"the agent starter (pid {self.pid}) no longer reads requests") from None
            deadline = time.monotonic() + timeout
            with self._cond:
                while not self._answers:
                    if self._eof:
                        raise StarterError(f"the agent starter {self.failure()}")
                    if self._broken is not None:
                        raise StarterError(self._broken)
                    left = deadline - time.monotonic()
                    if left <= 0:
                        self._broken = f"the agent starter (pid {self.pid}) did not answer within {timeout:g} s"
                        raise StarterError(self._broken)
                    self._cond.wait(min(left, 0.05))
                answer = self._answers.popleft()
        if "error" in answer:
            raise StarterError(str(answer["error"]))
        return answer

    def start(self, argv: Sequence[str], log_path: str | os.PathLike) -> ForkedAgent:
        """Fork an agent running ``python -m agent ARGV...``, output appended to ``log_path``.

        Raises
        ------
        StarterError
        """
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        argv = list(argv)
        answer = self.request({"start": argv, "log": str(Path(log_path).resolve())})
        pid = answer.get("pid")
        if not isinstance(pid, int) or pid <= 0:
            raise StarterError(f"the agent starter answered a start with {answer!r}, not a pid")
        words = ("agent", "--id", argv[argv.index("--id") + 1]) if "--id" in argv[:-1] else ("agent",)
        return ForkedAgent(self, pid, python_module("agent", *argv), words)

    def reap(self, pid: int) -> None:
        """Let the starter reap its exited child ``pid`` (after which the pid may be reused)."""
        with contextlib.suppress(StarterError):
            self.request({"reap": pid})

    def close(self, timeout: float = 5.0) -> int | None:
        """Close the starter's requests (it exits once its children have), then end it if it lingers.

        Returns
        -------
        int or None
            Its exit code (None: still running even after SIGKILL).
        """
        with self._request_lock:
            with contextlib.suppress(OSError, ValueError):
                assert self.proc.stdin is not None
                self.proc.stdin.close()
        with contextlib.suppress(subprocess.TimeoutExpired):
            self.proc.wait(timeout=timeout)
        if self.proc.poll() is None:
            stop_processes([self.proc])
        self._reader.join(timeout=1.0)
        return self.proc.poll()


class ForkedAgent:
    """An agent forked by an :class:`AgentStarter`, with the part of :class:`subprocess.Popen` the launcher uses.

    Its exit comes from the starter's report (the starter keeps the exited
    child a zombie until :meth:`poll` sets :attr:`returncode` and asks it to
    reap, so a pid is never signalled after it could be reused: the thread
    that polls is the one that signals). If the starter is gone, the agent
    (now an orphan) counts as running while :func:`pid_runs` finds it with
    ``words`` on its command line; once it is gone its code is
    :data:`UNKNOWN_EXIT`.

    Parameters
    ----------
    starter : AgentStarter
    pid : int
    args : list of str
        The command line it shows (as :attr:`subprocess.Popen.args`).
    words : tuple of str
        What its command line holds (for :func:`pid_runs`).
    """

    def __init__(self, starter: AgentStarter, pid: int, args: list[str], words: tuple[str, ...]) -> None:
        self.starter = starter
        self.pid = pid
        self.args = args
        self.words = words
        self.returncode: int | None = None

    def poll(self) -> int | None:
        """The exit code (negative: the signal that ended it), None while it runs."""
        if self.returncode is not None:
            return self.returncode
        gone = self.starter.gone  # read first: every exit the starter reported before it went is known by then
        code = self.starter.exit_code(self.pid)
        if code is not None:
            self.returncode = code
            self.starter.reap(self.pid)
        elif gone and not pid_runs(self.pid, *self.words):
            self.returncode = UNKNOWN_EXIT
        return self.returncode

    def wait(self, timeout: float | None = None) -> int:
        """Wait for the agent to exit; its exit code.

        Raises
        ------
        subprocess.TimeoutExpired
            Still running after ``timeout`` seconds.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        while self.poll() is None:
            left = 0.05 if deadline is None else deadline - time.monotonic()
            if left <= 0:
                raise subprocess.TimeoutExpired(self.args, timeout)
            self.starter.wait_event(min(left, 0.05))
        return self.returncode  # type: ignore[return-value]  # poll() set it

    def send_signal(self, sig: int) -> None:
        """Send ``sig`` to the agent if it has not exited."""
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)
