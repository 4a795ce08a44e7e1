"""Process utilities: starting children, signalling them, ending them in order, lowering priority.

Every child of the swarm is started in its own session and process group
(:func:`spawn`), so a Ctrl-C in a terminal reaches only the launcher, which
ends its children in order and by process group: SIGINT, then SIGTERM, then
SIGKILL, each after a timeout (:func:`stop_processes`). A child that must
not outlive its parent arms :func:`die_with_parent` at start-up.
"""

from __future__ import annotations

import contextlib
import importlib.util
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any, Protocol

#: Seconds each stage of :func:`stop_processes` waits (after SIGINT, SIGTERM, SIGKILL).
STOP_TIMEOUTS = (5.0, 3.0, 2.0)
#: The environment variable that names a child's parent, for :func:`die_with_parent` (set by :func:`child_env`).
LIFELINE_ENV = "RD2OC_LIFELINE"
#: The signal a child armed with :func:`die_with_parent` gets when its parent dies. Not SIGTERM: a
#: parent asking its child to stop sends SIGINT or SIGTERM, and the child must tell the two apart.
LIFELINE_SIGNAL = signal.SIGHUP
#: ``prctl`` option: the signal this process gets when its parent dies (linux/prctl.h).
_PR_SET_PDEATHSIG = 1


def quiet_gc() -> None:
    """Make the cyclic garbage collector's pauses short for a process about to run ticks.

    Everything built during start-up (modules, the scenario, the samples,
    zenoh's objects) is collected once and then frozen out of the
    collector's generations (:func:`gc.freeze`), so a collection during the
    ticks walks only what the ticks made, and a process that must answer
    within a tick is not held up by a collection of the oldest generation.
    """
    import gc

    gc.collect()
    gc.freeze()


# ----------------------------------------------------------- child processes
def _repo_root() -> Path:
    return Path(__file__).resolve().parents[2]


def child_env(extra: dict[str, str] | None = None) -> dict[str, str]:
    """The environment of a child process.

    Unbuffered Python output (logs arrive as they are written); one BLAS /
    OpenMP thread per process unless the caller's environment says otherwise
    (many small processes on few cores: pools of spinning threads in each
    would only fight over the cores); and the repository root on
    ``PYTHONPATH`` when the ``agent`` and ``world`` packages are not
    installed (running from a checkout); and :data:`LIFELINE_ENV` naming
    this process, so that a child that calls :func:`die_with_parent` ends
    when this process dies.
    """
    env = dict(os.environ)
    env["PYTHONUNBUFFERED"] = "1"
    env[LIFELINE_ENV] = str(os.getpid())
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


def die_with_parent() -> bool:
    """Have the kernel send :data:`LIFELINE_SIGNAL` to this process when its parent dies, if the parent asked.

    The parent asks by naming itself in :data:`LIFELINE_ENV` (every child
    started with :func:`child_env` does). The signal then comes however the
    parent dies, SIGKILL included: ``prctl(PR_SET_PDEATHSIG)``, which a
    fork clears, so a forked child calls this again with the variable
    naming its own parent. Its default action ends the process; a process
    that handles it ends at once, without waiting for anyone. If the parent
    died before the signal was armed, this process sends it to itself. A
    variable naming another live process (this one was started through
    some other program) arms nothing.

    The kernel sends it when the *thread* that started this process exits:
    start children from a thread that lives as long as the parent (every
    process here starts them from its main thread).

    Returns
    -------
    bool
        Whether the parent-death signal is armed.
    """
    value = os.environ.get(LIFELINE_ENV, "")
    if not value.isdigit():
        return False
    parent = int(value)
    if os.getppid() != parent:
        if not _pid_exists(parent):
            os.kill(os.getpid(), LIFELINE_SIGNAL)
        return False
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(LIFELINE_SIGNAL), 0, 0, 0) != 0:
            return False
    except (OSError, AttributeError):
        return False
    if os.getppid() != parent:  # it died between the check and prctl
        os.kill(os.getpid(), LIFELINE_SIGNAL)
    return True


def _pid_exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def python_module(module: str, *args: str) -> list[str]:
    """The command line running ``python -m module args...`` with this interpreter."""
    return [sys.executable, "-m", module, *args]


class ChildProcess(Protocol):
    """What the launcher's helpers use of a child: :class:`subprocess.Popen` or
    :class:`~rd2oc_swarm.runtime.starter.ForkedAgent`."""

    pid: int
    returncode: int | None

    def poll(self) -> int | None: ...

    def wait(self, timeout: float | None = None) -> int: ...

    def send_signal(self, sig: int) -> None: ...


def spawn(
    cmd: Sequence[str], log_path: str | os.PathLike | None, env: dict[str, str] | None = None
) -> subprocess.Popen:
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
        out = open(log_path, "ab")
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


def stop_processes(
    procs: Iterable[ChildProcess], timeouts: Sequence[float] = STOP_TIMEOUTS, first: int = signal.SIGINT
) -> dict[int, int | None]:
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


def agent_command(
    swarm: str,
    agent_id: int,
    connect: Sequence[str],
    config_file: str | None = None,
    zenoh_set: Sequence[tuple[str, str]] = (),
    extra: Sequence[str] = (),
) -> list[str]:
    """``python -m agent --swarm S --id I --connect EP ...``."""
    cmd = python_module("agent", "--swarm", swarm, "--id", str(agent_id))
    for ep in connect:
        cmd += ["--connect", ep]
    if config_file:
        cmd += ["--zenoh-config", str(config_file)]
    for key, value in zenoh_set:
        cmd += ["--zenoh-set", f"{key}={value}"]
    return cmd + list(extra)


def exit_text(code: int) -> str:
    """An exit code in words: ``exit code 3``, ``killed by SIGKILL (exit code -9)``."""
    if code < 0:
        try:
            name = signal.Signals(-code).name
        except ValueError:
            name = f"signal {-code}"
        return f"killed by {name} (exit code {code})"
    return f"exit code {code}"


# ----------------------------------------------------------- priority
def nice_own_session(nice: int) -> bool:
    """Give this process's scheduling group the nice value ``nice``, when the group is its own.

    Only a process that leads its session (``os.getsid(0) == os.getpid()``)
    changes it: one started from a shell leaves the shell's session alone.

    Returns
    -------
    bool
        Whether it was set (False: not its own session, no autogroup in this
        kernel, or not allowed).
    """
    if os.getsid(0) != os.getpid():
        return False
    try:
        with open("/proc/self/autogroup", "w", encoding="ascii") as f:
            f.write(str(nice))
    except OSError:
        return False
    return True


def lower_priority(nice: int, new_session: bool = False) -> None:
    """Add ``nice`` to this process's nice value and, for a session of its own, to the session's.

    Parameters
    ----------
    nice : int
        0-19.
    new_session : bool
        First start a session of its own (``os.setsid``): for a child that
        must yield to every other process, not only to those of its
        parent's session. It then no longer gets the signals sent to its
        parent's process group.
    """
    if new_session:
        with contextlib.suppress(OSError):  # already a process group leader
            os.setsid()
    with contextlib.suppress(OSError):
        os.nice(nice)
    nice_own_session(nice)
