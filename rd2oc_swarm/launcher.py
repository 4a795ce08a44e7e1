"""Starting, watching and ending the swarm's processes; the admin requests of the CLI.

Every child (router, world, agents) is started with :func:`spawn`: a fresh
interpreter through ``subprocess`` (never a fork of a process that holds a
zenoh session), in its own session and process group
(``start_new_session=True``), so a Ctrl-C in the terminal reaches only the
launcher, which then ends the children in order and by process group:
SIGINT, then SIGTERM, then SIGKILL, each after a timeout
(:func:`stop_processes`). Children write their output to log files in the
run folder's ``logs/``.

:func:`launch` is ``rd2oc-swarm launch``: router, world, ``N`` agents,
readiness by a status reply from the world (never a bare sleep), then
supervision until the world ends the run. :func:`admin_request` is the
client side of ``status``, ``add``, ``kill`` and ``stop``.
"""

from __future__ import annotations

import contextlib
import importlib.util
import json
import os
import signal
import argparse
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

from .argtypes import non_negative_int, positive_int, seconds  # noqa: F401  (seconds: re-exported for the CLIs)
from typing import Any

#: Seconds each stage of :func:`stop_processes` waits (after SIGINT, SIGTERM, SIGKILL).
STOP_TIMEOUTS = (5.0, 3.0, 2.0)
#: Zenoh settings the world and the agents apply before the user's ``--zenoh-set``:
#: zenoh's shared-memory transport maps a 16 MB pool (or two) into every process that
#: sends or receives a message above 3 kB, while the swarm's messages are a few kB, so
#: it is off (``--zenoh-set transport/shared_memory/enabled=true`` turns it back on).
NO_SHM = (("transport/shared_memory/enabled", "false"),)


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


def signal_group(proc: subprocess.Popen, sig: int) -> bool:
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


def stop_processes(procs: Iterable[subprocess.Popen], timeouts: Sequence[float] = STOP_TIMEOUTS,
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


def wait_all(procs: Iterable[subprocess.Popen], timeout: float) -> bool:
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
    world spawned), so that a reused pid is never signalled.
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
    args = raw.decode(errors="replace").split("\0")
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


# ----------------------------------------------------------- launch
@dataclass
class LaunchOptions:
    """What ``rd2oc-swarm launch`` was asked (see :func:`launch`).

    Attributes
    ----------
    scenario_args : list of str
        Passed to the world as is: ``--scenario``/``--config`` and overrides.
    agents : int
        Agents to start (the scenario's team size after overrides).
    swarm : str
    listen : str
        The router's endpoint.
    run_dir : Path
    mode : str
        ``lockstep`` or ``realtime``.
    zenoh_config : str or None
    zenoh_set : list of (key, value)
    ready_timeout : float
        Seconds to wait for the world and every agent.
    quiet : bool
    world_args : list of str
        Further options for the world.
    """

    scenario_args: list[str]
    agents: int
    swarm: str
    listen: str
    run_dir: Path
    mode: str = "lockstep"
    zenoh_config: str | None = None
    zenoh_set: list[tuple[str, str]] = field(default_factory=list)
    ready_timeout: float = 60.0
    quiet: bool = False
    world_args: list[str] = field(default_factory=list)


class _Stop:
    """Set by SIGINT / SIGTERM while the launcher supervises."""

    def __init__(self) -> None:
        self.signal: int | None = None

    def __call__(self, signum: int, frame: object) -> None:
        self.signal = signum


def _zenoh_args(connect: str, opts: LaunchOptions) -> list[str]:
    args = ["--connect", connect]
    if opts.zenoh_config:
        args += ["--zenoh-config", opts.zenoh_config]
    for key, value in opts.zenoh_set:
        args += ["--zenoh-set", f"{key}={value}"]
    return args


def launch(opts: LaunchOptions, out: Callable[[str], None] = print, err: Callable[[str], None] | None = None) -> int:
    """Run a whole swarm: router, world, ``opts.agents`` agents; supervise; end everything.

    The run folder is printed first. Readiness is the world's status reply
    listing every agent alive. While the run goes on, an agent that exits
    with a non-zero code is reported (and not restarted). The run ends when
    the world exits (after its last tick, or a ``stop`` request), or on
    SIGINT/SIGTERM to the launcher, which asks the world to finish (SIGINT:
    it runs a final tick and writes the run folder), then ends what is
    left: agents, then the router, each by SIGINT, SIGTERM, SIGKILL.

    Returns
    -------
    int
        0 if the world finished the run and wrote the run folder; 1 if a
        process failed to start or the world failed; 130 after a signal.
    """
    from . import bus
    from .protocol import encode_status_request  # noqa: F401 -- fail early if the protocol is broken

    err = err or (lambda s: print(s, file=sys.stderr, flush=True))
    run_dir = opts.run_dir
    logs = run_dir / "logs"
    logs.mkdir(parents=True, exist_ok=True)
    out(f"run folder: {run_dir}")
    stop = _Stop()
    old = {s: signal.signal(s, stop) for s in (signal.SIGINT, signal.SIGTERM)}
    router = world = None
    agents: dict[int, subprocess.Popen] = {}
    foreign: dict[int, int] = {}
    reported: set[int] = set()
    session = None
    code = 1
    try:
        router_cmd = python_module("rd2oc_swarm.router", "--listen", opts.listen)
        if opts.zenoh_config:
            router_cmd += ["--zenoh-config", opts.zenoh_config]
        router = spawn(router_cmd, logs / "router.log")
        connect = client_endpoint(opts.listen)
        if not _wait_router(router, logs / "router.log", opts.ready_timeout, stop):
            err(f"launch: the router did not start on {opts.listen} (see {logs / 'router.log'})")
            return 1 if stop.signal is None else 130
        zargs = _zenoh_args(connect, opts)
        world_cmd = python_module(
            "world", "--swarm", opts.swarm, "--out", str(run_dir), f"--{opts.mode}",
            *opts.scenario_args, *zargs, *opts.world_args,
        )  # fmt: skip
        world = spawn(world_cmd, logs / "world.log")
        for i in range(opts.agents):
            agents[i] = spawn(agent_command(opts.swarm, i, [connect], opts.zenoh_config, opts.zenoh_set),
                              logs / f"agent-{i}.log")
        _write_pids(run_dir, router, world, agents)
        conf = bus.zenoh_config("client", connect=[connect], config_file=opts.zenoh_config, overrides=opts.zenoh_set)
        session = bus.open_with_retry(conf, wait_s=5.0)
        status = _wait_ready(session, opts, world, agents, stop, err, reported)
        if status is None:
            code = 130 if stop.signal is not None else 1
            return code
        out(f"swarm {opts.swarm!r} ready: {opts.agents} agents, {opts.mode}, router {opts.listen}, world pid {world.pid}")
        code = _supervise(session, opts, world, agents, foreign, reported, stop, out, err)
        return code
    finally:
        if session is not None:
            with contextlib.suppress(Exception):
                session.close()
        _shutdown(world, agents, foreign, router, err, graceful=code == 0)
        for s, h in old.items():
            signal.signal(s, h)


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


def _write_pids(run_dir: Path, router: subprocess.Popen, world: subprocess.Popen, agents: dict[int, subprocess.Popen]) -> None:
    from .records import write_json

    write_json(run_dir / "pids.json", {
        "launcher": os.getpid(), "router": router.pid, "world": world.pid,
        "agents": {str(i): p.pid for i, p in agents.items()},
    })  # fmt: skip


def _wait_ready(session: Any, opts: LaunchOptions, world: subprocess.Popen, agents: dict[int, subprocess.Popen],
                stop: _Stop, err: Callable[[str], None], reported: set[int]) -> dict[str, Any] | None:
    """Wait for a status reply listing every agent still running as alive (or the run started)."""
    deadline = time.monotonic() + opts.ready_timeout
    while time.monotonic() < deadline and stop.signal is None:
        if world.poll() is not None:
            err(f"launch: the world exited with code {world.returncode} before the swarm was ready "
                f"(see {opts.run_dir / 'logs' / 'world.log'})")
            return None
        for i, p in agents.items():
            if i not in reported and p.poll() is not None:
                reported.add(i)
                err(f"launch: agent {i} (pid {p.pid}) exited with code {p.returncode} before joining; not restarted")
        try:
            status = query_status(session, opts.swarm, timeout=1.0)
        except AdminError:
            time.sleep(0.1)
            continue
        alive = {a["id"] for a in status["agents"] if a["alive"]}
        if set(agents) - reported <= alive or status.get("phase") in ("running", "finishing", "finished"):
            return status
        time.sleep(0.1)
    if stop.signal is None:
        err(f"launch: the swarm was not ready within {opts.ready_timeout:g} s (see {opts.run_dir / 'logs'})")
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


def _supervise(session: Any, opts: LaunchOptions, world: subprocess.Popen, agents: dict[int, subprocess.Popen],
               foreign: dict[int, int], reported: set[int], stop: _Stop,
               out: Callable[[str], None], err: Callable[[str], None]) -> int:
    next_status = time.monotonic()
    foreign_alive: dict[int, bool] = {}
    while True:
        if stop.signal is not None:
            err(f"launch: {signal.Signals(stop.signal).name}: stopping the swarm")
            return 130
        for i, p in agents.items():
            if i not in reported and p.poll() is not None:
                reported.add(i)
                if p.returncode != 0:
                    err(f"launch: agent {i} (pid {p.pid}) crashed: exit code {p.returncode}; not restarted")
        if world.poll() is not None:
            rc = world.returncode
            if rc == 0 and (opts.run_dir / "metrics.json").is_file():
                out(_summary(opts.run_dir))
                return 0
            err(f"launch: the world exited with code {rc} (see {opts.run_dir / 'logs' / 'world.log'})")
            return 1
        if time.monotonic() >= next_status:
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
        time.sleep(0.1)


def _shutdown(world: subprocess.Popen | None, agents: dict[int, subprocess.Popen], foreign: dict[int, int],
              router: subprocess.Popen | None, err: Callable[[str], None], graceful: bool) -> None:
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
    if router is not None:
        stop_processes([router])
    still = [p.pid for p in [world, router, *agents.values()] if p is not None and p.poll() is None]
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
