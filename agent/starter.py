"""The agent starter: one process that imports an agent's code once and forks each agent from it.

``python -m agent.starter`` (started by ``rd2oc-swarm launch``, see
:class:`rd2oc_swarm.runtime.starter.AgentStarter`)

A fresh interpreter per agent spends most of its start-up importing numpy,
zenoh and this project. The starter imports :mod:`agent.agent` (and so
everything an agent needs) once, then forks one child per agent, which runs
:func:`agent.agent.main` with the arguments it was given. The starter never
opens a zenoh session and starts no thread (it forks: a fork of a process
that holds a session hangs), so every child opens
its own session in a process that has none.

Protocol: one JSON object per line on stdin, one JSON answer per line on
stdout; stdout carries nothing else (anything the starter or an import
prints goes to its stderr).

- at start, once the imports are done: ``{"ready": PID}``;
- ``{"start": [ARG, ...], "log": PATH}`` forks an agent that runs
  ``agent.agent.main([ARG, ...])``, its stdout and stderr appended to
  ``PATH``; answer ``{"pid": N}`` once the child runs in its own session
  and process group under its own command line (see below);
- ``{"reap": PID}`` reaps an exited child whose exit was reported; answer
  ``{"reaped": PID}``;
- when a child exits, ``{"exit": PID, "code": RC}`` (``RC`` negative: the
  signal that ended it, as :attr:`subprocess.Popen.returncode`), once. The
  child stays a zombie until it is reaped, so its pid is not reused while
  the launcher may still signal it;
- a request that is not valid gets ``{"error": "..."}`` naming what is
  wrong, and the starter goes on serving;
- stdin closed (the launcher is done): the starter reaps every child as it
  exits, then exits 0.

Each child, before it runs the agent: its own session and process group
(``os.setsid``, as :func:`rd2oc_swarm.runtime.processes.spawn`'s
``start_new_session``), stdin from ``/dev/null``, stdout and stderr
appended to the log, the starter's pipes closed, the signal dispositions
and mask the starter itself started with (what a fresh interpreter has), and
the command line that :func:`rd2oc_swarm.runtime.processes.agent_command` would have
run (``setproctitle``), so ``ps`` and ``/proc/<pid>/cmdline`` show
``... -m agent --swarm S --id I ...``. It exits with ``main``'s return code
(an exception: its traceback in the log, exit code 1).
"""

from __future__ import annotations

import contextlib
import gc
import json
import os
import select
import signal
import sys
import traceback
from collections.abc import Sequence
from typing import Any

#: What every child restores before it runs the agent: the dispositions and mask of a fresh interpreter.
_SIGNALS = {s: signal.getsignal(s) for s in signal.valid_signals() if s not in (signal.SIGKILL, signal.SIGSTOP)}
_MASK = signal.pthread_sigmask(signal.SIG_BLOCK, [])

import setproctitle  # noqa: E402

import agent.agent  # noqa: E402  -- the whole point: imported once, before any fork
from rd2oc_swarm.runtime.processes import LIFELINE_ENV, die_with_parent, python_module  # noqa: E402

#: Seconds :func:`select.select` waits for a request before the starter looks for exited children.
POLL_S = 0.05
#: The longest request line read; a longer one is refused.
MAX_LINE = 1 << 20
#: Seconds the starter waits for a new child to be set up before it answers with its pid anyway.
CHILD_SETUP_S = 5.0


class RequestError(ValueError):
    """A request line that the starter refuses (the message is sent back as ``{"error": ...}``)."""


def parse_request(line: bytes) -> dict[str, Any]:
    """Validate one request line.

    Parameters
    ----------
    line : bytes
        One line, without its newline.

    Returns
    -------
    dict
        ``{"start": [str, ...], "log": str}`` or ``{"reap": int}``.

    Raises
    ------
    RequestError
        Naming what is wrong.
    """
    try:
        req = json.loads(line)
    except (ValueError, UnicodeDecodeError) as exc:
        raise RequestError(f"request is not JSON: {exc}") from None
    if not isinstance(req, dict):
        raise RequestError(f"request must be a JSON object, got {type(req).__name__}")
    if "start" in req:
        unknown = sorted(set(req) - {"start", "log"})
        if unknown:
            raise RequestError(f"start: unknown key(s) {', '.join(map(repr, unknown))}; expected 'start' and 'log'")
        argv, log = req["start"], req.get("log")
        if not isinstance(argv, list) or not all(isinstance(a, str) and "\0" not in a for a in argv):
            raise RequestError("start: 'start' must be a list of strings (the agent's arguments) without NUL bytes")
        if not isinstance(log, str) or not log or "\0" in log:
            raise RequestError("start: 'log' must be the path of the agent's log file (a non-empty string)")
        return {"start": argv, "log": log}
    if "reap" in req:
        unknown = sorted(set(req) - {"reap"})
        if unknown:
            raise RequestError(f"reap: unknown key(s) {', '.join(map(repr, unknown))}; expected only 'reap'")
        pid = req["reap"]
        if not isinstance(pid, int) or isinstance(pid, bool) or pid <= 0:
            raise RequestError(f"reap: 'reap' must be a positive pid, got {pid!r}")
        return {"reap": pid}
    keys = ", ".join(map(repr, sorted(req))) or "none"
    raise RequestError(f"unknown request (keys {keys}): expected {{'start': [...], 'log': PATH}} or {{'reap': PID}}")


def exit_code(info: Any) -> int:
    """The :attr:`subprocess.Popen.returncode` of an :func:`os.waitid` result: negative for a signal."""
    return info.si_status if info.si_code == os.CLD_EXITED else -info.si_status


class Starter:
    """The starter's state: its pipes, its children, what it reported.

    Parameters
    ----------
    requests, answers : int
        File descriptors of the request and answer pipes.
    """

    def __init__(self, requests: int, answers: int) -> None:
        self.requests = requests
        self.answers = answers
        self.comm = _read_comm()
        self.running: set[int] = set()  # started, exit not reported
        self.exited: set[int] = set()  # exit reported, not reaped
        self._buffer = b""
        self._skipping = False  # inside a line that is too long

    # ------------------------------------------------------------ answers
    def send(self, answer: dict[str, Any]) -> None:
        data = (json.dumps(answer) + "\n").encode()
        while data:
            data = data[os.write(self.answers, data) :]

    # ------------------------------------------------------------ requests
    def read_lines(self) -> list[bytes] | None:
        """The whole lines available on the request pipe now; None once it is closed."""
        chunk = os.read(self.requests, 65536)
        if not chunk:
            return None
        self._buffer += chunk
        *lines, self._buffer = self._buffer.split(b"\n")
        out: list[bytes] = []
        for line in lines:
            if self._skipping:  # the end of a line already refused
                self._skipping = False
            elif len(line) > MAX_LINE:
                self.send({"error": f"request line longer than {MAX_LINE} bytes: refused"})
            else:
                out.append(line)
        if len(self._buffer) > MAX_LINE:
            self._buffer = b""
            if not self._skipping:
                self._skipping = True
                self.send({"error": f"request line longer than {MAX_LINE} bytes: refused"})
        return out

    def handle(self, line: bytes) -> None:
        if not line.strip():
            return
        try:
            req = parse_request(line)
            if "start" in req:
                self.send({"pid": self.start(req["start"], req["log"])})
            else:
                self.send({"reaped": self.reap(req["reap"])})
        except RequestError as exc:
            self.send({"error": str(exc)})

    def start(self, argv: Sequence[str], log: str) -> int:
        """Fork one agent; its pid once it is set up (see the module docstring).

        Raises
        ------
        RequestError
            The log cannot be opened, or the fork failed.
        """
        try:
            log_fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        except OSError as exc:
            raise RequestError(f"start: cannot open the log {log!r}: {exc.strerror}") from None
        ready_r, ready_w = os.pipe()
        try:
            pid = os.fork()
        except OSError as exc:
            for fd in (log_fd, ready_r, ready_w):
                os.close(fd)
            raise RequestError(f"start: fork failed: {exc.strerror}") from None
        if pid == 0:  # the child: never returns into the starter's loop
            os.close(ready_r)
            _run_child(list(argv), log_fd, ready_w, (self.requests, self.answers), self.comm)
        os.close(log_fd)
        os.close(ready_w)
        # the child closes its end once it runs in its own session under its own command line (or exits)
        try:
            if select.select([ready_r], [], [], CHILD_SETUP_S)[0]:
                os.read(ready_r, 1)
        finally:
            os.close(ready_r)
        self.running.add(pid)
        return pid

    def reap(self, pid: int) -> int:
        if pid not in self.exited:
            raise RequestError(f"reap: pid {pid} is not a child of this starter whose exit was reported")
        os.waitpid(pid, 0)
        self.exited.discard(pid)
        return pid

    # ------------------------------------------------------------ children
    def report_exits(self) -> None:
        """Send ``{"exit": ...}`` for every child that exited since the last call, leaving it a zombie."""
        for pid in sorted(self.running):
            try:
                info = os.waitid(os.P_PID, pid, os.WEXITED | os.WNOHANG | os.WNOWAIT)
            except ChildProcessError:  # not ours any more: nothing can be reported or reaped
                self.running.discard(pid)
                print(f"rd2oc-starter: child {pid} vanished", file=sys.stderr, flush=True)
                continue
            if info is None or info.si_pid == 0:
                continue
            self.running.discard(pid)
            self.exited.add(pid)
            self.send({"exit": pid, "code": exit_code(info)})

    def reap_all(self) -> None:
        """Reap every child as it exits, until none is left."""
        while True:
            try:
                os.waitpid(-1, 0)
            except ChildProcessError:
                return
            except InterruptedError:  # pragma: no cover -- PEP 475 retries; kept for clarity
                continue

    def serve(self) -> int:
        """Serve requests until the request pipe closes; then reap the children and return 0."""
        while True:
            readable, _, _ = select.select([self.requests], [], [], POLL_S)
            try:
                if readable:
                    lines = self.read_lines()
                    if lines is None:
                        break
                    for line in lines:
                        self.handle(line)
                self.report_exits()
            except BrokenPipeError:  # nobody reads the answers: the launcher is gone
                break
        self.reap_all()
        return 0


def _read_comm() -> str:
    try:
        with open("/proc/self/comm", encoding="utf-8") as f:
            return f.read().strip()
    except OSError:
        return "python"


def _run_child(argv: list[str], log_fd: int, ready_w: int, pipes: Sequence[int], comm: str) -> None:
    """The forked child: set itself up as :func:`rd2oc_swarm.runtime.processes.spawn` would, run the agent, exit."""
    rc = 1
    try:
        os.setsid()
        null = os.open(os.devnull, os.O_RDONLY)
        os.dup2(null, 0)
        os.close(null)
        os.dup2(log_fd, 1)
        os.dup2(log_fd, 2)
        os.close(log_fd)
        for fd in pipes:
            os.close(fd)
        for s, handler in _SIGNALS.items():
            if handler is not None:
                with contextlib.suppress(OSError, ValueError):
                    signal.signal(s, handler)
        signal.pthread_sigmask(signal.SIG_SETMASK, _MASK)
        cmd = python_module("agent", *argv)
        setproctitle.setproctitle(" ".join(cmd))
        setproctitle.setthreadtitle(comm)  # /proc/<pid>/comm as a spawned interpreter's, not the title's head
        sys.argv = [os.path.join(os.path.dirname(agent.agent.__file__), "__main__.py"), *argv]
        os.environ[LIFELINE_ENV] = str(os.getppid())  # agent.agent.main arms it: the agent ends with the starter
        os.close(ready_w)
        ready_w = -1
        rc = agent.agent.main(argv)
    except SystemExit as exc:  # argparse on bad arguments
        code = exc.code
        if code is None or isinstance(code, int):
            rc = code or 0
        else:
            print(code, file=sys.stderr)
            rc = 1
    except BaseException:
        traceback.print_exc()
        rc = 1
    finally:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(Exception):
                stream.flush()
        if ready_w >= 0:
            with contextlib.suppress(OSError):
                os.close(ready_w)
        os._exit(rc if isinstance(rc, int) and 0 <= rc <= 255 else 1)


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m agent.starter``; returns the exit code (0 once stdin closed)."""
    die_with_parent()
    if argv:
        print(f"rd2oc-starter: error: takes no arguments, got {' '.join(argv)}", file=sys.stderr)
        return 2
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)  # an inherited SIG_IGN would reap children unasked
    requests, answers = os.dup(0), os.dup(1)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.close(null)
    os.dup2(2, 1)  # whatever the starter or an import prints goes to its log, never into the answers
    gc.collect()
    gc.freeze()  # the imports' objects stay out of the children's collections: fewer copied pages
    starter = Starter(requests, answers)
    try:
        starter.send({"ready": os.getpid()})
    except BrokenPipeError:
        return 1
    try:
        return starter.serve()
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
