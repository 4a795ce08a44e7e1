"""Starting, watching and ending the swarm's processes; the admin requests of the CLI.

The router and the world are started with :func:`spawn`: a fresh
interpreter through ``subprocess``, in its own session and process group
(``start_new_session=True``). The agents are started the same way with
``--agent-start exec``; by default (``fork``) they are forked from one
:class:`AgentStarter` (``python -m agent.starter``), a process that imported
an agent's code once and never opens a zenoh session, so no process that
holds a session is ever forked (``shared/notes/zenoh.md``: such a fork
hangs). A forked agent also gets its own session and process group, its log,
and the command line ``spawn`` would have run; the launcher watches it
through :class:`ForkedAgent`, which answers like the ``subprocess.Popen``
of a spawned one. A Ctrl-C in the terminal therefore reaches only the
launcher, which then ends the children in order and by process group:
SIGINT, then SIGTERM, then SIGKILL, each after a timeout
(:func:`stop_processes`). Children write their output to log files in the
run folder's ``logs/``.

:func:`launch` is ``rd2oc-swarm launch``: router, world, ``N`` agents (or
any subset of these pieces, for one host of a swarm that spans several:
:attr:`LaunchOptions.pieces`), readiness by a status reply from the world
(never a bare sleep), then supervision until the world ends the run (or,
without a world here, until this launcher's agents have ended).
:func:`admin_request` is the client side of ``status``, ``add``, ``kill``
and ``stop``.
"""

from __future__ import annotations

import contextlib
import errno
import importlib.util
import json
import os
import signal
import argparse
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .argtypes import non_negative_int, positive_int, seconds  # noqa: F401  (seconds: re-exported for the CLIs)
from typing import Any, Protocol

#: The pieces ``rd2oc-swarm launch`` can start (``--pieces``), in the order it starts them.
PIECES = ("router", "world", "agents")
#: The launcher's router endpoint when none is given (``bus.DEFAULT_ENDPOINT``, without importing zenoh).
DEFAULT_LISTEN = "tcp/127.0.0.1:7447"
#: Seconds each stage of :func:`stop_processes` waits (after SIGINT, SIGTERM, SIGKILL).
STOP_TIMEOUTS = (5.0, 3.0, 2.0)
#: Zenoh settings the world and the agents apply before the user's ``--zenoh-set``:
#: zenoh's shared-memory transport maps a 16 MB pool (or two) into every process that
#: sends or receives a message above 3 kB, while the swarm's messages are a few kB, so
#: it is off (``--zenoh-set transport/shared_memory/enabled=true`` turns it back on).
NO_SHM = (("transport/shared_memory/enabled", "false"),)
#: Nice value added to agents started on the world's host (by ``launch`` with the world, or by the
#: world on ``add``): on a host shared by many agents the world, the one clock, gets the CPU first.
AGENT_NICE = 5
#: How ``rd2oc-swarm launch`` starts its agents (``--agent-start``): forked from an
#: :class:`AgentStarter` (the default), or each a fresh interpreter through :func:`spawn`.
AGENT_STARTS = ("fork", "exec")
#: The exit code of a forked agent that ended after its starter died: its real code went to
#: whoever reaped it, not to the launcher.
UNKNOWN_EXIT = 255


def quiet_gc() -> None:
    """Make the cyclic garbage collector's pauses short for a process about to run ticks.

    Everything built during start-up (modules, the scenario, the samples,
    zenoh's objects) is collected once and then frozen out of the
    collector's generations (:func:`gc.freeze`), so a collection during the
    ticks walks only what the ticks made. Without it, collections of the
    oldest generation in the middle of a run took tens of milliseconds here
    (measured with ``gc.callbacks``) in processes that must answer within a
    tick.
    """
    import gc

    gc.collect()
    gc.freeze()


# ----------------------------------------------------------- child processes
def _repo_root() -> Path:
    return Path(__file__).resolve().parent.parent


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a child process.

    Unbuffered Python output (logs arrive as they are written); one BLAS /
    OpenMP thread per process unless the caller's environment says otherwise
    (many small processes on few cores: pools of spinning threads in each
    would only fight over the cores); and the repository root on
    ``PYTHONPATH`` when the ``agent`` and ``world`` packages are not
    installed (running from a checkout).
    """
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    for var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(var, "1")
    if importlib.util.find_spec("agent") is None or importlib.util.find_spec("world") is None:
        root = str(_repo_root())
        parts = [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p]
        if root not in parts:
            env["PYTHONPATH"] = os.pathsep.join([root, *parts])
    if extra:
        env.update(extra)
    return env


def python_module(module: str, *args: str) -> list[str]:
    """The command line running ``python -m module args...`` with this interpreter."""
    return [sys.executable, "-m", module, *args]


class ChildProcess(Protocol):
    """What the launcher's helpers use of a child: :class:`subprocess.Popen` or :class:`ForkedAgent`."""

    pid: int
    returncode: int | None

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def send_signal(self, sig: int) -> None: ...


def spawn(cmd: Sequence[str], log_path: str | os.PathLike | None, env: dict[str, str] | None = None) -> subprocess.Popen:
    """Start ``cmd`` in its own process group, output appended to ``log_path``.

    Parameters
    ----------
    cmd : Sequence[str]
    log_path : path or None
        Log file (stdout and stderr together); None: inherit the caller's.
    env : dict or None
        Environment (default: :func:`child_env`).

    Returns
    -------
    subprocess.Popen
        Its ``pid`` is also its process group id.
    """
    out: Any = None
    if log_path is not None:
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        out = open(log_path, "ab")  # noqa: SIM115 -- the child holds it; closed below
    try:
        return subprocess.Popen(
            list(cmd),
            stdin=subprocess.DEVNULL,
            stdout=out,
            stderr=subprocess.STDOUT if out is not None else None,
            env=child_env() if env is None else env,
            start_new_session=True,
            close_fds=True,
        )
    finally:
        if out is not None:
            out.close()


def signal_group(proc: ChildProcess, sig: int) -> bool:
    """Send ``sig`` to ``proc``'s process group if it has not been reaped; True if sent."""
    if proc.poll() is not None:
        return False
    try:
        os.killpg(proc.pid, sig)
    except ProcessLookupError:
        return False
    except PermissionError:
        with contextlib.suppress(ProcessLookupError):
            proc.send_signal(sig)
    return True


def stop_processes(procs: Iterable[ChildProcess], timeouts: Sequence[float] = STOP_TIMEOUTS,
                   first: int = signal.SIGINT) -> dict[int, int | None]:
    """End every process of ``procs``: ``first`` (SIGINT), then SIGTERM, then SIGKILL.

    All of them get each signal at once; the next signal goes only to those
    still running after that stage's timeout. Signals go to each process
    group (so a child's own children go too), only to processes not yet
    reaped (so a reused pid is never hit).

    Returns
    -------
    dict
        pid -> exit code (None if even SIGKILL did not end it in time).
    """
    procs = list(procs)
    sigs = [first, signal.SIGTERM, signal.SIGKILL]
    for sig, timeout in zip(sigs, timeouts):
        running = [p for p in procs if p.poll() is None]
        if not running:
            break
        for p in running:
            signal_group(p, sig)
        wait_all(running, timeout)
    return {p.pid: p.poll() for p in procs}


def wait_all(procs: Iterable[ChildProcess], timeout: float) -> bool:
    """Wait until every process has exited, up to ``timeout`` seconds; True if they all did."""
    deadline = time.monotonic() + timeout
    for p in procs:
        left = deadline - time.monotonic()
        try:
            p.wait(timeout=max(left, 0.0))
        except subprocess.TimeoutExpired:
            return False
    return True


def pid_runs(pid: int, *words: str) -> bool:
    """Whether process ``pid`` exists and its command line holds every one of ``words``.

    Used before signalling a process this one did not start (an agent the
    world spawned, or a forked agent whose starter died), so that a reused
    pid is never signalled. The command line is read both as its arguments
    (NUL-separated) and split on whitespace: a forked agent's is one string
    (``setproctitle``). A zombie does not run.
    """
    if pid <= 0:
        return False
    try:
        raw = Path(f"/proc/{pid}/cmdline").read_bytes()
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    if state == "Z":
        return False
    text = raw.decode(errors="replace")
    args = set(text.split("\0")) | set(text.split())
    return all(w in args for w in words)


def stop_foreign(pids: dict[int, Sequence[str]], timeouts: Sequence[float] = STOP_TIMEOUTS) -> list[int]:
    """End processes this one did not start (pid -> words its command line must hold).

    SIGINT, SIGTERM, SIGKILL as :func:`stop_processes`, each only while the
    pid still runs the expected command. Returns the pids still running.
    """
    left = dict(pids)
    for sig, timeout in zip((signal.SIGINT, signal.SIGTERM, signal.SIGKILL), timeouts):
        left = {p: w for p, w in left.items() if pid_runs(p, *w)}
        if not left:
            return []
        for p in left:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(p, sig)
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline and any(pid_runs(p, *w) for p, w in left.items()):
            time.sleep(0.05)
    return [p for p, w in left.items() if pid_runs(p, *w)]


def agent_command(swarm: str, agent_id: int, connect: Sequence[str], config_file: str | None = None,
                  zenoh_set: Sequence[tuple[str, str]] = (), extra: Sequence[str] = ()) -> list[str]:
    """``python -m agent --swarm S --id I --connect EP ...``."""
    cmd = python_module("agent", "--swarm", swarm, "--id", str(agent_id))
    for ep in connect:
        cmd += ["--connect", ep]
    if config_file:
        cmd += ["--zenoh-config", str(config_file)]
    for key, value in zenoh_set:
        cmd += ["--zenoh-set", f"{key}={value}"]
    return cmd + list(extra)


# ----------------------------------------------------------- forked agents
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

    def __init__(self, log_path: str | os.PathLike, env: dict[str, str] | None = None,
                 cmd: Sequence[str] | None = None) -> None:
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

    def terminate(self) -> None:
        self.send_signal(signal.SIGTERM)

    def kill(self) -> None:
        self.send_signal(signal.SIGKILL)


def exit_text(code: int) -> str:
    """An exit code in words: ``exit code 3``, ``killed by SIGKILL (exit code -9)``."""
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"killed by {name} (exit code {code})"
    return f"exit code {code}"


# ----------------------------------------------------------- scenario options
def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """``--scenario/--config``, ``--agents``, ``--samples``, ``--steps``, ``--seed`` (as ``simulate``)."""
    from .scenario import DEFAULT_SCENARIO

    group = p.add_mutually_exclusive_group()
    group.add_argument("--scenario", metavar="NAME", help=f"a named scenario (default: {DEFAULT_SCENARIO})")
    group.add_argument("--config", metavar="FILE", help="a TOML scenario file (see docs/scenarios.md)")
    p.add_argument("--agents", type=positive_int, metavar="N", help="team size")
    p.add_argument("--samples", type=positive_int, metavar="N", help="target samples")
    p.add_argument("--steps", type=positive_int, metavar="K", help="ticks to run")
    p.add_argument("--seed", type=non_negative_int, metavar="S", help="random seed")


def scenario_from_args(args: argparse.Namespace):
    """The :class:`~rd2oc_swarm.scenario.Scenario` named by :func:`add_scenario_arguments`' options.

    Raises
    ------
    ConfigError
    """
    from .scenario import DEFAULT_SCENARIO, load_scenario, named_scenario

    if args.config is not None:
        scenario = load_scenario(args.config)
    else:
        scenario = named_scenario(args.scenario or DEFAULT_SCENARIO)
    return scenario.with_overrides(agents=args.agents, samples=args.samples, steps=args.steps, seed=args.seed)


def scenario_argv(args: argparse.Namespace) -> list[str]:
    """The options of :func:`add_scenario_arguments` back as a command line (for a child process)."""
    out: list[str] = []
    if args.config is not None:
        out += ["--config", str(Path(args.config).resolve())]
    elif args.scenario is not None:
        out += ["--scenario", args.scenario]
    for name in ("agents", "samples", "steps", "seed"):
        value = getattr(args, name)
        if value is not None:
            out += [f"--{name}", str(value)]
    return out


# ----------------------------------------------------------- endpoints
def client_endpoint(listen: str) -> str:
    """Where a client on this host connects to reach a router listening on ``listen``.

    ``tcp/0.0.0.0:P`` and ``tcp/[::]:P`` become ``tcp/127.0.0.1:P`` and
    ``tcp/[::1]:P``; anything else is returned as is.
    """
    proto, _, addr = listen.partition("/")
    host, sep, port = addr.rpartition(":")
    if sep and host in ("0.0.0.0", "[::]"):
        host = "127.0.0.1" if host == "0.0.0.0" else "[::1]"
        return f"{proto}/{host}:{port}"
    return listen


def _tcp_address(endpoint: str) -> tuple[str, int] | None:
    """``(host, port)`` of a ``tcp/HOST:PORT`` endpoint (IPv4 or a name; no options), else None."""
    if not endpoint.startswith("tcp/") or "#" in endpoint or "?" in endpoint:
        return None
    host, sep, port = endpoint[4:].rpartition(":")
    if not sep or not host or "[" in host or not port.isdigit() or not 0 < int(port) < 65536:
        return None
    return host, int(port)


def tcp_endpoint_taken(endpoint: str) -> bool:
    """Whether a ``tcp/HOST:PORT`` endpoint cannot be bound now (something listens there); False for others."""
    address = _tcp_address(endpoint)
    if address is None:
        return False
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            s.bind(address)
        except OSError as exc:
            return exc.errno == errno.EADDRINUSE
    return False


def free_tcp_endpoint(host: str = "127.0.0.1") -> str:
    """A ``tcp/host:port`` endpoint on a port free right now (for tests and parallel runs)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind((host, 0))
        return f"tcp/{host}:{s.getsockname()[1]}"


# ----------------------------------------------------------- admin client
class AdminError(RuntimeError):
    """An admin request got no valid answer (no world listening, or an error reply)."""


def admin_request(session: Any, swarm: str, verb: str, payload: bytes, timeout: float = 3.0) -> bytes:
    """Ask the world's ``rd2oc/<swarm>/admin/<verb>`` queryable; the first reply's payload.

    Raises
    ------
    AdminError
        No reply within ``timeout`` seconds, or an error reply (its message).
    """
    from .keys import admin_key
    from .protocol import decode_error
    from .errors import ProtocolError

    key = admin_key(swarm, verb)
    for reply in session.get(key, payload=payload, timeout=timeout):
        if reply.ok is not None:
            return reply.ok.payload.to_bytes()
        raw = reply.err.payload.to_bytes()
        try:
            message = decode_error(raw, swarm)
        except ProtocolError:
            message = raw[:200].decode(errors="replace")
        raise AdminError(f"{verb}: the world refused: {message}")
    raise AdminError(f"{verb}: no world of swarm {swarm!r} answered within {timeout:g} s")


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
            from . import bus

            self._session = bus.open_with_retry(bus.zenoh_config("client", connect=[self.endpoint]),
                                                wait_s=self.open_wait_s)
        return self._session

    def status(self) -> dict[str, Any] | None:
        """:func:`query_status`, or None when no valid reply came."""
        try:
            return query_status(self.session, self.swarm, timeout=self.timeout)
        except AdminError:
            return None

    def close(self) -> None:
        """Close the session, if open."""
        if self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
            self._session = None


def query_status(session: Any, swarm: str, timeout: float = 3.0) -> dict[str, Any]:
    """The world's status reply as a dict (validated; extra fields kept).

    Raises
    ------
    AdminError
        No valid reply.
    """
    import msgpack

    from .errors import ProtocolError
    from .protocol import decode_status_reply, encode_status_request

    raw = admin_request(session, swarm, "status", encode_status_request(swarm), timeout)
    try:
        reply = decode_status_reply(raw, swarm)
    except ProtocolError as exc:
        raise AdminError(f"status: invalid reply: {exc}") from None
    out = reply.as_dict()
    extra = msgpack.unpackb(raw, raw=False)
    for key, value in extra.items():
        if key not in out and _plain(value):
            out[key] = value
    return out


def _plain(value: Any, depth: int = 0) -> bool:
    """JSON-able: None, bool, int, float, str, and lists / string-keyed maps of them."""
    if depth > 8:
        return False
    if value is None or isinstance(value, (bool, int, float, str)):
        return True
    if isinstance(value, list):
        return all(_plain(v, depth + 1) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _plain(v, depth + 1) for k, v in value.items())
    return False


# ----------------------------------------------------------- pieces and ids
def parse_pieces(text: str) -> frozenset[str]:
    """``--pieces``: a comma-separated subset of :data:`PIECES`, e.g. ``router,agents`` (argparse type)."""
    names = [t.strip() for t in text.split(",")]
    if not all(names):
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of {', '.join(PIECES)}, got {text!r}")
    for name in names:
        if name not in PIECES:
            raise argparse.ArgumentTypeError(f"unknown piece {name!r} in {text!r}: expected some of {', '.join(PIECES)}")
    if len(set(names)) != len(names):
        raise argparse.ArgumentTypeError(f"a piece is named twice in {text!r}")
    return frozenset(names)


def parse_ids(text: str) -> list[int]:
    """``--ids``: agent ids as ``A-B`` (inclusive), ``3,4,7``, or both (``0-3,7``); sorted (argparse type)."""
    from .keys import MAX_AGENT_ID

    ids: list[int] = []
    for part in text.split(","):
        lo, sep, hi = part.strip().partition("-")
        if not lo.isdigit() or (sep and not hi.isdigit()):
            raise argparse.ArgumentTypeError(f"expected agent ids like 0-3, 3,4,7 or 0-3,7, got {text!r}")
        a, b = int(lo), int(hi) if sep else int(lo)
        if a > b:
            raise argparse.ArgumentTypeError(f"empty id range {part.strip()!r} in {text!r}: write the smaller id first")
        if b > MAX_AGENT_ID:
            raise argparse.ArgumentTypeError(f"agent id {b} in {text!r} is above the largest id, {MAX_AGENT_ID}")
        ids += range(a, b + 1)
    twice = sorted({i for i in ids if ids.count(i) > 1})
    if twice:
        raise argparse.ArgumentTypeError(f"agent id {twice[0]} is given twice in {text!r}")
    return sorted(ids)


def format_ids(ids: Iterable[int]) -> str:
    """Ids as :func:`parse_ids` reads them, runs compressed: ``[0, 1, 2, 5]`` -> ``"0-2,5"``."""
    ids = sorted(ids)
    runs: list[str] = []
    start = prev = None
    for i in [*ids, None]:
        if start is not None and (i is None or i != prev + 1):
            runs.append(str(start) if start == prev else f"{start}-{prev}")
            start = None
        if i is not None and start is None:
            start = i
        prev = i
    return ",".join(runs)


def router_listen(listen: Sequence[str], config_file: str | None) -> list[str]:
    """The endpoints a launcher's router listens on: ``listen`` if given, else the file's, else the default.

    Raises
    ------
    ConfigError
        If ``config_file`` cannot be read as a zenoh configuration.
    """
    import zenoh

    from . import bus

    if listen:
        return list(listen)
    if config_file is not None:
        conf = bus.zenoh_config("router", config_file=config_file, default_listen=())
        # zenoh's own default (tcp/[::]:7447 for a router) is not the file's choice
        if conf.get_json("listen/endpoints") != zenoh.Config().get_json("listen/endpoints"):
            given = bus.endpoints(conf)
            if given:
                return given
    return [bus.DEFAULT_ENDPOINT]


# ----------------------------------------------------------- launch
@dataclass
class LaunchOptions:
    """What ``rd2oc-swarm launch`` was asked (see :func:`launch`).

    Attributes
    ----------
    scenario_args : list of str
        Passed to the world as is: ``--scenario``/``--config`` and overrides.
    agents : int
        The scenario's team size after overrides (the default agent ids are ``0 .. agents-1``).
    swarm : str
    listen : list of str
        The router's endpoints (a string is taken as one); this host's world
        and agents connect to the first (:func:`client_endpoint`). Only with
        the router piece.
    run_dir : Path
    mode : str
        ``lockstep`` or ``realtime``.
    zenoh_config : str or None
        Zenoh configuration of the world, the agents and the launcher's own
        session (and of the router, unless ``router_config`` is given).
    zenoh_set : list of (key, value)
    ready_timeout : float
        Seconds to wait for the world and every agent.
    quiet : bool
    world_args : list of str
        Further options for the world.
    pieces : frozenset of str
        What this launcher starts: a subset of :data:`PIECES` (default all three).
    agent_ids : list of int or None
        The agents this launcher starts (None: ``0 .. agents-1``).
    connect : list of str
        Without the router piece: the router (on another host, or started
        separately) that the world and agents connect to.
    router_connect : list of str
        Routers on other hosts that this launcher's router connects to.
    router_config : str or None
        The router's own zenoh configuration file.
    agent_args : list of str
        Further options for every agent (e.g. ``--world-timeout 60``).
    key_file : str or None
        The swarm's master key (secure profile): passed to the world; each
        agent started here gets its own key file, ``<run_dir>/keys/agent-<i>.key``
        (mode 0600, removed when the launcher ends). None: unsigned messages.
    agent_start : str
        ``fork`` (default): the agents are forked from an :class:`AgentStarter`
        started first; ``exec``: each is a fresh interpreter (:func:`spawn`).
    """

    scenario_args: list[str]
    agents: int
    swarm: str
    listen: list[str]
    run_dir: Path
    mode: str = "lockstep"
    zenoh_config: str | None = None
    zenoh_set: list[tuple[str, str]] = field(default_factory=list)
    ready_timeout: float = 60.0
    quiet: bool = False
    world_args: list[str] = field(default_factory=list)
    pieces: frozenset[str] = frozenset(PIECES)
    agent_ids: list[int] | None = None
    connect: list[str] = field(default_factory=list)
    router_connect: list[str] = field(default_factory=list)
    router_config: str | None = None
    agent_args: list[str] = field(default_factory=list)
    key_file: str | None = None
    agent_start: str = "fork"

    def __post_init__(self) -> None:
        if isinstance(self.listen, str):
            self.listen = [self.listen]
        self.pieces = frozenset(self.pieces)

    @property
    def ids(self) -> list[int]:
        """The ids of the agents this launcher starts (none without the agents piece)."""
        if "agents" not in self.pieces:
            return []
        return list(range(self.agents)) if self.agent_ids is None else list(self.agent_ids)

    @property
    def client_connect(self) -> list[str]:
        """Where this launcher's world, agents and own session connect."""
        if "router" in self.pieces:
            return [client_endpoint(self.listen[0] if self.listen else DEFAULT_LISTEN)]
        return list(self.connect)

    def check(self) -> None:
        """Refuse combinations that cannot work, naming the options.

        Raises
        ------
        ConfigError
        """
        from .errors import ConfigError

        unknown = sorted(set(self.pieces) - set(PIECES))
        if not self.pieces or unknown:
            raise ConfigError(f"--pieces: expected some of {', '.join(PIECES)}, got {', '.join(sorted(self.pieces)) or 'none'}")
        named = ",".join(p for p in PIECES if p in self.pieces)
        if "router" in self.pieces:
            if self.connect:
                raise ConfigError(
                    f"--connect is for a launcher that starts no router (--pieces {named} starts one, and this "
                    "host's processes connect to it at --listen); to join it to other hosts' routers use --router-connect"
                )
        else:
            if not self.connect:
                served = " and ".join(p for p in ("world", "agents") if p in self.pieces)
                raise ConfigError(f"--pieces {named} starts no router: give --connect EP, the router the {served} join")
            for option, given in (("--listen", self.listen), ("--router-connect", self.router_connect),
                                  ("--router-config", self.router_config)):  # fmt: skip
                if given:
                    raise ConfigError(f"{option} configures this launcher's router, but --pieces {named} starts none "
                                      "(add router to --pieces, or drop the option)")  # fmt: skip
        if "agents" not in self.pieces:
            if self.agent_ids is not None:
                raise ConfigError(f"--ids names the agents to start, but --pieces {named} starts none")
            if self.agent_args:
                raise ConfigError(f"{self.agent_args[0]} is an agents' option, but --pieces {named} starts no agents")
        elif not self.ids:
            raise ConfigError("--ids: no agent to start")
        if self.agent_start not in AGENT_STARTS:
            raise ConfigError(f"--agent-start: expected one of {', '.join(AGENT_STARTS)}, got {self.agent_start!r}")



class _Stop:
    """Set by SIGINT / SIGTERM while the launcher supervises."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, frame: object) -> None:
        self.signal = signum


def _zenoh_args(connect: Sequence[str], opts: LaunchOptions) -> list[str]:
    args: list[str] = []
    for ep in connect:
        args += ["--connect", ep]
    if opts.zenoh_config:
        args += ["--zenoh-config", opts.zenoh_config]
    for key, value in opts.zenoh_set:
        args += ["--zenoh-set", f"{key}={value}"]
    return args


def router_command(opts: LaunchOptions) -> list[str]:
    """``python -m rd2oc_swarm.router`` with the launcher's router options."""
    cmd = python_module("rd2oc_swarm.router")
    for ep in opts.listen or [DEFAULT_LISTEN]:
        cmd += ["--listen", ep]
    for ep in opts.router_connect:
        cmd += ["--connect", ep]
    config = opts.router_config or opts.zenoh_config
    if config:
        cmd += ["--zenoh-config", config]
    return cmd


def launch(opts: LaunchOptions, out: Callable[[str], None] = print, err: Callable[[str], None] | None = None) -> int:
    """Run a swarm, or this host's pieces of it; supervise; end everything it started.

    With every piece (the default): router, world, ``opts.agents`` agents.
    With some (``opts.pieces``), only those: the world and agents connect to
    this launcher's router, or without one to ``opts.connect``. The run
    folder is printed first. Readiness is the world's status reply listing
    every agent this launcher started alive (a launcher with only a router
    is ready once the router listens). While the run goes on, an agent that
    exits with a non-zero code is reported (and not restarted). The run ends
    when the world exits (after its last tick, or a ``stop`` request); a
    launcher without the world ends when all its agents have ended (the
    world's final tick ends them), one with only a router when it is
    signalled. On SIGINT/SIGTERM the launcher asks its world (if any) to
    finish (SIGINT: it runs a final tick and writes the run folder), then
    ends what is left of its own children: agents, then the router, each by
    SIGINT, SIGTERM, SIGKILL.

    With ``opts.agent_start`` ``fork`` the :class:`AgentStarter` is started
    before anything else (its imports overlap the router's and the world's
    start) and forks the agents once it is ready; if it does not get ready
    (bounded by ``opts.ready_timeout``) the agents are started with
    :func:`spawn` instead, with a warning. If it dies once it has started
    agents, the launcher says so and ends the run (the agents, orphans by
    then, are signalled only while :func:`pid_runs` finds them).

    Returns
    -------
    int
        0 if the world finished the run and wrote the run folder (without a
        world here: every agent started here exited 0); 1 if a process
        failed to start, the world, the router or the agent starter failed,
        or (without a world) an agent failed; 130 after a signal.

    Raises
    ------
    ConfigError
        From :meth:`LaunchOptions.check`.
    """
    from . import auth, bus
    from .protocol import encode_status_request  # noqa: F401 -- fail early if the protocol is broken

    opts.check()
    err = err or (lambda s: print(s, file=sys.stderr, flush=True))
    run_dir = opts.run_dir
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    out(f"run folder: {run_dir}")
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    router = world = None
    starter: AgentStarter | None = None
    agents: dict[int, ChildProcess] = {}
    foreign: dict[int, int] = {}
    reported: set[int] = set()
    session = None
    code = 1
    connect = opts.client_connect
    try:
        listen = opts.listen or [DEFAULT_LISTEN]
        taken = [ep for ep in listen if tcp_endpoint_taken(ep)] if "router" in opts.pieces else []
        if taken:
            err(f"launch: the router's endpoint {taken[0]} is in use (another router or swarm?); "
                "choose another with --listen")  # fmt: skip
            return 1
        if opts.agent_start == "fork" and opts.ids:
            try:
                starter = AgentStarter(logs / "starter.log")
            except OSError as exc:
                err(f"launch: warning: cannot start the agent starter ({exc}); starting the agents with exec")
        zargs = _zenoh_args(connect, opts)
        world_cmd = python_module(
            "world", "--swarm", opts.swarm, "--out", str(run_dir), f"--{opts.mode}",
            *opts.scenario_args, *zargs, *opts.world_args, *(["--key-file", opts.key_file] if opts.key_file else []),
        )  # fmt: skip
        if "router" in opts.pieces:
            router = spawn(router_command(opts), logs / "router.log")
            # The world starts with the router when no other process can hold the router's endpoints (so the
            # world, which retries its session, cannot reach a stranger's router): their start-ups overlap.
            if "world" in opts.pieces and opts.router_config is None and all(_tcp_address(ep) for ep in listen):
                world = spawn(world_cmd, logs / "world.log")
            if not _wait_router(router, logs / "router.log", opts.ready_timeout, stop):
                err(f"launch: the router did not start on {' '.join(listen)} (see {logs / 'router.log'})")
                return 1 if stop.signal is None else 130
        if "world" in opts.pieces and world is None:
            world = spawn(world_cmd, logs / "world.log")
        keyring = None if opts.key_file is None else auth.Keyring(auth.read_master(opts.key_file), opts.swarm)
        if starter is not None and not starter.wait_ready(opts.ready_timeout, lambda: stop.signal is not None):
            if stop.signal is not None:
                return 130
            err(f"launch: warning: the agent starter {starter.failure()} (see {logs / 'starter.log'}); "
                "starting the agents with exec")
            starter.close(timeout=1.0)
            starter = None
        for i in opts.ids:
            key_args = []
            if keyring is not None:
                key_args = ["--key-file", str(keyring.write_agent_file(run_dir / "keys" / f"agent-{i}.key", i))]
            cmd = agent_command(opts.swarm, i, connect, opts.zenoh_config, opts.zenoh_set, [*opts.agent_args, *key_args])
            if starter is not None:
                try:
                    agents[i] = starter.start(cmd[len(python_module("agent")):], logs / f"agent-{i}.log")
                    continue
                except StarterError as exc:
                    if starter.gone or starter.poll() is not None:
                        _write_pids(run_dir, router, world, agents, starter)
                        err(f"launch: the agent starter died while starting agent {i}: {exc} "
                            f"(see {logs / 'starter.log'}); ending the run")
                        return 1
                    err(f"launch: warning: the agent starter could not start agent {i}: {exc}; starting it with exec")
            agents[i] = spawn(cmd, logs / f"agent-{i}.log")
        _write_pids(run_dir, router, world, agents, starter)
        if world is None and not agents:
            joined = f", connecting to {', '.join(opts.router_connect)}" if opts.router_connect else ""
            out(f"router ready on {' '.join(opts.listen or [DEFAULT_LISTEN])}{joined}; no world or agents here")
            code = _supervise(None, opts, None, router, {}, foreign, reported, stop, out, err, None)
            return code
        conf = bus.zenoh_config("client", connect=connect, config_file=opts.zenoh_config, overrides=opts.zenoh_set)
        try:
            session = bus.open_with_retry(conf, wait_s=5.0 if router is not None else opts.ready_timeout)
        except bus.BusError as exc:
            err(f"launch: cannot reach the router at {' '.join(connect)}: {exc}")
            return 1
        status = _wait_ready(session, opts, world, agents, stop, err, reported, starter)
        if status is None:
            code = 130 if stop.signal is not None else 1
            return code
        out(_ready_line(opts, status, world, connect))
        code = _supervise(session, opts, world, router, agents, foreign, reported, stop, out, err, starter)
        return code
    finally:
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
        _shutdown(world, agents, foreign, router, err, graceful=code == 0, starter=starter)
        if opts.key_file is not None:  # the run folder keeps no key once the agents are gone
            for i in agents:
                (run_dir / "keys" / f"agent-{i}.key").unlink(missing_ok=True)
            with contextlib.suppress(OSError):  # left if the world still holds keys there
                (run_dir / "keys").rmdir()
        for s, h in old.items():
            signal.signal(s, h)


def _ready_line(opts: LaunchOptions, status: dict[str, Any], world: subprocess.Popen | None,
                connect: Sequence[str]) -> str:
    """``swarm 'NAME' ready: 8 agents, lockstep, router tcp/127.0.0.1:7447, world pid 12345`` (or this host's share)."""
    if "agents" not in opts.pieces:
        team = "no agents here"
    elif opts.agent_ids is None:
        team = f"{len(opts.ids)} agents"
    else:
        team = f"{len(opts.ids)} agents (ids {format_ids(opts.ids)})"
    if "router" in opts.pieces:
        via = f"router {opts.listen[0] if opts.listen else DEFAULT_LISTEN}"
        if opts.router_connect:
            via += f" joined to {', '.join(opts.router_connect)}"
    else:
        via = f"via router {', '.join(connect)}"
    if world is not None:
        who = f"world pid {world.pid}"
    elif status.get("world_pid") is None:
        who = "the run has ended already"
    else:
        who = f"world pid {status['world_pid']} (not started here)"
    return f"swarm {opts.swarm!r} ready: {team}, {status.get('mode', opts.mode)}, {via}, {who}"


def _wait_router(router: subprocess.Popen, log_path: Path, timeout: float, stop: _Stop) -> bool:
    """Wait for the router's ready line in its log (see :mod:`rd2oc_swarm.router`)."""
    from .router import READY_PREFIX

    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and stop.signal is None:
        if router.poll() is not None:
            return False
        with contextlib.suppress(OSError):
            with open(log_path, "rb") as f:
                if any(line.startswith(READY_PREFIX.encode()) for line in f):
                    return True
        time.sleep(0.05)
    return False


def _write_pids(run_dir: Path, router: subprocess.Popen | None, world: subprocess.Popen | None,
                agents: dict[int, ChildProcess], starter: AgentStarter | None = None) -> None:
    from .records import write_json

    write_json(run_dir / "pids.json", {
        "launcher": os.getpid(), "router": router.pid if router else None, "world": world.pid if world else None,
        "agents": {str(i): p.pid for i, p in agents.items()}, "starter": starter.pid if starter else None,
    })  # fmt: skip


def _wait_ready(session: Any, opts: LaunchOptions, world: subprocess.Popen | None,
                agents: dict[int, ChildProcess], stop: _Stop, err: Callable[[str], None],
                reported: set[int], starter: AgentStarter | None = None) -> dict[str, Any] | None:
    """Wait for a status reply listing every agent started here and still running as alive.

    With the world here, a run already started (some agents elsewhere, or
    late) also counts as ready; without it, a run that is ending does. A run
    that ended before any reply (a short one: the world exited 0 with its
    run folder written, or, without the world here, every agent exited 0
    after the final tick) counts too: the reply is then a stand-in with
    ``phase`` ``finished`` and no agents.
    """
    finished = {"phase": "finished", "mode": opts.mode, "world_pid": world.pid if world else None, "agents": []}
    deadline = time.monotonic() + opts.ready_timeout
    answered = False
    while time.monotonic() < deadline and stop.signal is None:
        if world is not None and world.poll() is not None:
            if world.returncode == 0 and (opts.run_dir / "metrics.json").is_file():
                return finished
            err(f"launch: the world exited with code {world.returncode} before the swarm was ready "
                f"(see {opts.run_dir / 'logs' / 'world.log'})")
            return None
        if starter is not None and starter.poll() is not None:
            err(_starter_died(starter, "before the swarm was ready"))
            return None
        for i, p in agents.items():
            if i not in reported and p.poll() is not None:
                reported.add(i)
                if p.returncode != 0:  # exit 0: it got its final state (or lost the world), it did join
                    err(f"launch: agent {i} (pid {p.pid}) exited with code {p.returncode} before joining; not restarted")
        if world is None and agents and len(reported) == len(agents):
            if all(p.returncode == 0 for p in agents.values()):
                return finished
            err(f"launch: every agent started here exited before the swarm was ready (see {opts.run_dir / 'logs'})")
            return None
        try:
            status = query_status(session, opts.swarm, timeout=1.0)
        except AdminError:
            time.sleep(0.1)
            continue
        answered = True
        alive = {a["id"] for a in status["agents"] if a["alive"]}
        ending = ("running", "finishing", "finished") if world is not None else ("finishing", "finished")
        if set(agents) - reported <= alive or status.get("phase") in ending:
            return status
        time.sleep(0.1)
    if stop.signal is None:
        why = "" if answered or world is not None else f": no world of swarm {opts.swarm!r} answered"
        err(f"launch: the swarm was not ready within {opts.ready_timeout:g} s{why} (see {opts.run_dir / 'logs'})")
    return None


def _summary(run_dir: Path) -> str:
    """One line on a finished run, from its ``metrics.json``."""
    try:
        m = json.loads((run_dir / "metrics.json").read_text(encoding="utf-8"))
        return (
            f"run finished: {m['ticks']} ticks, {m['agents']} agents, coverage_progress {m['coverage_progress']:.4f}, "
            f"w2 {m['w2']:.4f}, w2_static {m['w2_static']:.4f}, misses {m['misses']}; written to {run_dir}"
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        return f"run finished; written to {run_dir} (metrics unreadable: {exc})"


def _supervise(session: Any, opts: LaunchOptions, world: subprocess.Popen | None, router: subprocess.Popen | None,
               agents: dict[int, ChildProcess], foreign: dict[int, int], reported: set[int], stop: _Stop,
               out: Callable[[str], None], err: Callable[[str], None], starter: AgentStarter | None = None) -> int:
    next_status = time.monotonic()
    foreign_alive: dict[int, bool] = {}
    while True:
        if stop.signal is not None:
            err(f"launch: {signal.Signals(stop.signal).name}: stopping the swarm" if world is not None
                else f"launch: {signal.Signals(stop.signal).name}: stopping what this launcher started")  # fmt: skip
            return 130
        if starter is not None and starter.poll() is not None:  # before the agents: their exits are unknown now
            err(_starter_died(starter, "while its agents ran"))
            return 1
        for i, p in agents.items():
            if i not in reported and p.poll() is not None:
                reported.add(i)
                if p.returncode != 0:
                    err(f"launch: agent {i} (pid {p.pid}) crashed: exit code {p.returncode}; not restarted")
        if world is not None:
            if world.poll() is not None:
                rc = world.returncode
                if rc == 0 and (opts.run_dir / "metrics.json").is_file():
                    out(_summary(opts.run_dir))
                    return 0
                err(f"launch: the world exited with code {rc} (see {opts.run_dir / 'logs' / 'world.log'})")
                return 1
        elif agents and all(p.poll() is not None for p in agents.values()):
            codes = {i: p.returncode for i, p in agents.items()}
            failed = sorted(i for i, c in codes.items() if c != 0)
            out(f"agents {format_ids(codes)} ended" + (f"; failed: {format_ids(failed)}" if failed else ", all with exit code 0")
                + f" (logs in {opts.run_dir / 'logs'})")  # fmt: skip
            return 1 if failed else 0
        if router is not None and router.poll() is not None:
            err(f"launch: the router exited with code {router.returncode} (see {opts.run_dir / 'logs' / 'router.log'})")
            return 1
        if world is not None and time.monotonic() >= next_status:
            next_status = time.monotonic() + 1.0
            try:
                status = query_status(session, opts.swarm, timeout=0.5)
                for a in status["agents"]:
                    i = a["id"]
                    if i in agents or not a["pid"]:
                        continue
                    foreign[i] = a["pid"]
                    if foreign_alive.get(i) and not a["alive"]:
                        gone = "" if pid_runs(a["pid"], "agent") else " (its process is gone)"
                        err(f"launch: agent {i} (pid {a['pid']}, started by the world) left{gone}")
                    foreign_alive[i] = a["alive"]
            except AdminError:
                pass
        if world is not None:  # (wakes as soon as the world exits: the end of a run is noticed at once)
            with contextlib.suppress(subprocess.TimeoutExpired):
                world.wait(timeout=0.1)
        else:
            time.sleep(0.1)


def _starter_died(starter: AgentStarter, when: str) -> str:
    rc = starter.poll()
    return (f"launch: the agent starter (pid {starter.pid}) died {when}: {exit_text(rc if rc is not None else 0)}; "
            f"ending the run (see {starter.log_path})")


def _shutdown(world: subprocess.Popen | None, agents: dict[int, ChildProcess], foreign: dict[int, int],
              router: subprocess.Popen | None, err: Callable[[str], None], graceful: bool,
              starter: AgentStarter | None = None) -> None:
    if world is not None and world.poll() is None:
        # SIGINT: the world runs a final tick (the agents exit after it), writes the run folder and exits.
        stop_processes([world], timeouts=(60.0, 5.0, 2.0))
        graceful = True
    live = [p for p in agents.values() if p.poll() is None]
    if live and not (graceful and wait_all(live, 5.0)):
        stop_processes(live)
    left = stop_foreign({pid: ("agent", "--id", str(i)) for i, pid in foreign.items()})
    for pid in left:
        err(f"launch: agent process {pid} did not end")
    if starter is not None:
        starter.close()
    if router is not None:
        stop_processes([router])
    procs: list[ChildProcess | None] = [world, router, *agents.values(), starter.proc if starter is not None else None]
    still = [p.pid for p in procs if p is not None and p.poll() is None]
    if still:
        err(f"launch: processes still running: {still}")


def status_text(status: dict[str, Any]) -> str:
    """A human-readable status: one header line, then one line per agent."""
    steps = status.get("steps")
    lines = [
        f"swarm {status['swarm']}  tick {status['tick']}{'/' + str(steps) if steps is not None else ''}  "
        f"mode {status['mode']}  phase {status.get('phase', '?')}  "
        f"rejected {status['rejected_messages']}  misses {status['misses']}",
        f"world pid {status['world_pid']}  run folder {status.get('run_dir')}",
        f"{'id':>6} {'pid':>8} {'alive':>5} {'misses':>6}  x",
    ]
    for a in status["agents"]:
        x = "-" if a["x"] is None else "(" + ", ".join(f"{c:.3f}" for c in a["x"]) + ")"
        lines.append(f"{a['id']:>6} {a['pid']:>8} {'yes' if a['alive'] else 'no':>5} {a['misses']:>6}  {x}")
    return "\n".join(lines)


def dumps_status(status: dict[str, Any]) -> str:
    """The JSON form of ``rd2oc-swarm status --json``: one object on one line."""
    return json.dumps(status, sort_keys=True)
