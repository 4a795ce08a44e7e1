"""``rd2oc-swarm launch``: start this host's pieces of a swarm, wait until it is ready, supervise, end everything.

One :class:`Supervisor` owns one launch: the children it started (router,
world, the agent starter and its agents), the session it watches the world
through, and the signal it was stopped by. Its children get
:func:`~rd2oc_swarm.runtime.processes.child_env` with a lifeline to this
process (:func:`~rd2oc_swarm.runtime.processes.die_with_parent`): if the
launcher dies, even by SIGKILL, every one of them gets
:data:`~rd2oc_swarm.runtime.processes.LIFELINE_SIGNAL` (SIGHUP) from the
kernel and ends, and so do their own children.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from .admin import AdminError, query_status
from .options import (
    DEFAULT_LISTEN,
    LaunchOptions,
    format_ids,
    tcp_address,
    tcp_endpoint_taken,
)
from .processes import (
    ChildProcess,
    agent_command,
    exit_text,
    pid_runs,
    python_module,
    spawn,
    stop_foreign,
    stop_processes,
    wait_all,
)
from .starter import AgentStarter, StarterError

#: Exit codes of :meth:`Supervisor.run`.
EXIT_OK, EXIT_FAILED, EXIT_SIGNAL = 0, 1, 130
#: How many times one launch starts the world again after it died by a signal.
MAX_RESUMES = 3


class Supervisor:
    """One run of ``rd2oc-swarm launch`` (see :meth:`run`).

    Parameters
    ----------
    opts : LaunchOptions
    out, err : callable
        Where the launcher's own lines go (default: stdout, stderr).
    """

    def __init__(
        self, opts: LaunchOptions, out: Callable[[str], None] = print, err: Callable[[str], None] | None = None
    ) -> None:
        self.opts = opts
        self.out = out
        self.err = err or (lambda s: print(s, file=sys.stderr, flush=True))
        self.logs = opts.run_dir / "logs"
        self.router: subprocess.Popen | None = None
        self.world: subprocess.Popen | None = None
        self.resumes = 0  # worlds started again after one died
        self.starter: AgentStarter | None = None
        self.agents: dict[int, ChildProcess] = {}
        self.foreign: dict[int, int] = {}  # agents the world started: id -> pid
        self.reported: set[int] = set()  # agents whose exit was noted
        self.session: Any = None
        self.stop_signal: int | None = None

    # ------------------------------------------------------------------ public
    def run(self) -> int:
        """Start, wait for readiness, supervise until the run ends, end every child.

        With every piece (the default): router, world, ``opts.agents``
        agents; with some (``opts.pieces``), only those, the world and agents
        connecting to this launcher's router, or without one to
        ``opts.connect``. The run folder is printed first. Readiness is the
        world's status reply listing every agent started here alive (a
        launcher with only a router is ready once the router listens). The
        run ends when the world exits (after its last tick, or a ``stop``
        request); a launcher without the world ends when all its agents have
        ended, one with only a router when it is signalled. On SIGINT or
        SIGTERM the world gets the same signal (it runs a final tick and
        writes the run folder), then what is left of the children ends:
        agents, then the router, each by SIGINT, SIGTERM, SIGKILL.

        Returns
        -------
        int
            0 if the world finished the run and wrote the run folder (without
            a world here: every agent started here exited 0); 1 if a process
            failed to start or failed; 130 after a signal.

        Raises
        ------
        ConfigError
            From :meth:`LaunchOptions.check`.
        """
        self.opts.check()
        self.logs.mkdir(parents=True, exist_ok=True)
        self.out(f"run folder: {self.opts.run_dir}")
        old = {s: signal.signal(s, self._on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
        code = EXIT_FAILED
        try:
            code = self._run()
            return code
        finally:
            if self.session is not None:
                with contextlib.suppress(Exception):
                    self.session.close()
            self._shutdown(graceful=code == EXIT_OK)
            self._remove_keys()
            for s, h in old.items():
                signal.signal(s, h)

    # ------------------------------------------------------------------ stages
    def _on_signal(self, signum: int, frame: object) -> None:
        self.stop_signal = signum

    def _stopped(self) -> bool:
        return self.stop_signal is not None

    def _failed(self) -> int:
        return EXIT_SIGNAL if self._stopped() else EXIT_FAILED

    def _run(self) -> int:
        opts = self.opts
        listen = opts.listen or [DEFAULT_LISTEN]
        taken = [ep for ep in listen if tcp_endpoint_taken(ep)] if "router" in opts.pieces else []
        if taken:
            self.err(f"launch: the router's endpoint {taken[0]} is in use (another router or swarm?); "
                     "choose another with --listen")  # fmt: skip
            return EXIT_FAILED
        if opts.ids:
            try:
                self.starter = AgentStarter(self.logs / "starter.log")
            except OSError as exc:
                self.err(f"launch: cannot start the agent starter: {exc}")
                return EXIT_FAILED
        if "router" in opts.pieces:
            self.router = spawn(opts.router_command(), self.logs / "router.log")
            # The world starts with the router when no other process can hold the router's endpoints (so the
            # world, which retries its session, cannot reach a stranger's router): their start-ups overlap.
            if "world" in opts.pieces and opts.router_config is None and all(tcp_address(ep) for ep in listen):
                self._start_world(resume=opts.resume)
            if not self._wait_router():
                self.err(f"launch: the router did not start on {' '.join(listen)} (see {self.logs / 'router.log'})")
                return self._failed()
        if "world" in opts.pieces and self.world is None:
            self._start_world(resume=opts.resume)
        if self.starter is not None:
            code = self._start_agents()
            if code is not None:
                return code
        self._write_pids()
        if self.world is None and not self.agents:
            joined = f", connecting to {', '.join(opts.router_connect)}" if opts.router_connect else ""
            self.out(f"router ready on {' '.join(listen)}{joined}; no world or agents here")
            return self._supervise()
        from ..wire import bus

        conf = bus.zenoh_config(
            "client", connect=opts.client_connect, config_file=opts.zenoh_config, overrides=opts.zenoh_set
        )
        try:
            self.session = bus.open_with_retry(conf, wait_s=5.0 if self.router is not None else opts.ready_timeout)
        except bus.BusError as exc:
            self.err(f"launch: cannot reach the router at {' '.join(opts.client_connect)}: {exc}")
            return EXIT_FAILED
        status = self._wait_ready()
        if status is None:
            return self._failed()
        self.out(self._ready_line(status))
        return self._supervise()

    def _start_world(self, resume: bool = False) -> None:
        """Start the world; ``resume``: a new one for the run in the run folder, from its journal."""
        opts = self.opts
        cmd = python_module(
            "world", "--swarm", opts.swarm, "--out", str(opts.run_dir), f"--{opts.mode}", *opts.scenario_args,
            *opts.zenoh_args(opts.client_connect), *opts.world_args,
            *(["--key-file", opts.key_file] if opts.key_file else []), *(["--resume"] if resume else []),
        )  # fmt: skip
        self.world = spawn(cmd, self.logs / "world.log")  # appended to: both halves of a resumed run

    def _start_agents(self) -> int | None:
        """Fork every agent of this launcher from the starter; an exit code if that fails, else None."""
        from ..wire import auth

        opts = self.opts
        assert self.starter is not None
        if not self.starter.wait_ready(opts.ready_timeout, self._stopped):
            if self._stopped():
                return EXIT_SIGNAL
            self.err(f"launch: the agent starter {self.starter.failure()} (see {self.logs / 'starter.log'})")
            return EXIT_FAILED
        keyring = None if opts.key_file is None else auth.Keyring(auth.read_master(opts.key_file), opts.swarm)
        for i in opts.ids:
            key_args = []
            if keyring is not None:
                key_args = ["--key-file", str(keyring.write_agent_file(opts.run_dir / "keys" / f"agent-{i}.key", i))]
            cmd = agent_command(
                opts.swarm, i, opts.client_connect, opts.zenoh_config, opts.zenoh_set, [*opts.agent_args, *key_args]
            )
            try:
                self.agents[i] = self.starter.start(cmd[len(python_module("agent")) :], self.logs / f"agent-{i}.log")
            except StarterError as exc:
                self._write_pids()
                self.err(f"launch: the agent starter could not start agent {i}: {exc} "
                         f"(see {self.logs / 'starter.log'}); ending the run")  # fmt: skip
                return EXIT_FAILED
        return None

    def _wait_router(self) -> bool:
        """Wait for the router's ready line in its log (see :mod:`rd2oc_swarm.runtime.router`)."""
        from .router import READY_PREFIX

        assert self.router is not None
        log_path = self.logs / "router.log"
        deadline = time.monotonic() + self.opts.ready_timeout
        while time.monotonic() < deadline and not self._stopped():
            if self.router.poll() is not None:
                return False
            with contextlib.suppress(OSError), open(log_path, "rb") as f:
                if any(line.startswith(READY_PREFIX.encode()) for line in f):
                    return True
            time.sleep(0.05)
        return False

    def _write_pids(self) -> None:
        from ..runs.records import write_json

        write_json(self.opts.run_dir / "pids.json", {
            "launcher": os.getpid(), "router": self.router.pid if self.router else None,
            "world": self.world.pid if self.world else None,
            "agents": {str(i): p.pid for i, p in self.agents.items()},
            "starter": self.starter.pid if self.starter else None,
        })  # fmt: skip

    def _note_agent_exits(self, joined: bool) -> None:
        """Say which agents started here exited with a non-zero code (each once); ``joined``: after the ready line."""
        for i, p in self.agents.items():
            if i not in self.reported and p.poll() is not None:
                self.reported.add(i)
                if p.returncode == 0:  # it got its final state (or lost the world)
                    continue
                what = "crashed: exit code" if joined else "exited with code"
                when = "" if joined else " before joining"
                self.err(f"launch: agent {i} (pid {p.pid}) {what} {p.returncode}{when}; not restarted")

    def _wait_ready(self) -> dict[str, Any] | None:
        """Wait for a status reply listing every agent started here and still running as alive.

        With the world here, a run already started (some agents elsewhere,
        or late) also counts as ready; without it, a run that is ending
        does. A run that ended before any reply (a short one: the world
        exited 0 with its run folder written, or, without the world here,
        every agent exited 0 after the final tick) counts too: the reply is
        then a stand-in with ``phase`` ``finished`` and no agents.
        """
        opts, world = self.opts, self.world
        finished = {"phase": "finished", "mode": opts.mode, "world_pid": world.pid if world else None, "agents": []}
        deadline = time.monotonic() + opts.ready_timeout
        answered = False
        while time.monotonic() < deadline and not self._stopped():
            if world is not None and world.poll() is not None:
                if world.returncode == 0 and (opts.run_dir / "metrics.json").is_file():
                    return finished
                self.err(f"launch: the world exited with code {world.returncode} before the swarm was ready "
                         f"(see {self.logs / 'world.log'})")  # fmt: skip
                return None
            if self.starter is not None and self.starter.poll() is not None:
                self.err(self._starter_died("before the swarm was ready"))
                return None
            self._note_agent_exits(joined=False)
            if world is None and self.agents and len(self.reported) == len(self.agents):
                if all(p.returncode == 0 for p in self.agents.values()):
                    return finished
                self.err(f"launch: every agent started here exited before the swarm was ready (see {self.logs})")
                return None
            try:
                status = query_status(self.session, opts.swarm, timeout=1.0)
            except AdminError:
                time.sleep(0.1)
                continue
            answered = True
            alive = {a["id"] for a in status["agents"] if a["alive"]}
            ending = ("running", "finishing", "finished") if world is not None else ("finishing", "finished")
            if set(self.agents) - self.reported <= alive or status.get("phase") in ending:
                return status
            time.sleep(0.1)
        if not self._stopped():
            why = "" if answered or world is not None else f": no world of swarm {opts.swarm!r} answered"
            self.err(f"launch: the swarm was not ready within {opts.ready_timeout:g} s{why} (see {self.logs})")
        return None

    def _ready_line(self, status: dict[str, Any]) -> str:
        """``swarm 'NAME' ready: 8 agents, lockstep, router tcp/127.0.0.1:7447, world pid 12345`` (or this host's share)."""
        opts = self.opts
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
            via = f"via router {', '.join(opts.client_connect)}"
        if self.world is not None:
            who = f"world pid {self.world.pid}"
        elif status.get("world_pid") is None:
            who = "the run has ended already"
        else:
            who = f"world pid {status['world_pid']} (not started here)"
        return f"swarm {opts.swarm!r} ready: {team}, {status.get('mode', opts.mode)}, {via}, {who}"

    def _supervise(self) -> int:
        opts, world = self.opts, self.world
        next_status = time.monotonic()
        foreign_alive: dict[int, bool] = {}
        while True:
            if self.stop_signal is not None:
                name = signal.Signals(self.stop_signal).name
                self.err(f"launch: {name}: stopping the swarm" if world is not None
                         else f"launch: {name}: stopping what this launcher started")  # fmt: skip
                return EXIT_SIGNAL
            if self.starter is not None and self.starter.poll() is not None:  # first: its agents' exits are unknown now
                self.err(self._starter_died("while its agents ran"))
                return EXIT_FAILED
            self._note_agent_exits(joined=True)
            if world is not None:
                if world.poll() is not None:
                    if world.returncode == 0 and (opts.run_dir / "metrics.json").is_file():
                        self.out(_summary(opts.run_dir))
                        return EXIT_OK
                    if (
                        world.returncode < 0 and self.resumes < MAX_RESUMES
                    ):  # killed by a signal: it did not end the run
                        self.resumes += 1
                        self.err(f"launch: the world (pid {world.pid}) died: {exit_text(world.returncode)}; "
                                 f"resuming the run from its journal ({self.resumes} of {MAX_RESUMES})")  # fmt: skip
                        self._start_world(resume=True)
                        world = self.world
                        self._write_pids()
                        continue
                    self.err(f"launch: the world exited with code {world.returncode} (see {self.logs / 'world.log'})")
                    return EXIT_FAILED
            elif self.agents and all(p.poll() is not None for p in self.agents.values()):
                codes = {i: p.returncode for i, p in self.agents.items()}
                failed = sorted(i for i, c in codes.items() if c != 0)
                self.out(f"agents {format_ids(codes)} ended"
                         + (f"; failed: {format_ids(failed)}" if failed else ", all with exit code 0")
                         + f" (logs in {self.logs})")  # fmt: skip
                return EXIT_FAILED if failed else EXIT_OK
            if self.router is not None and self.router.poll() is not None:
                self.err(
                    f"launch: the router exited with code {self.router.returncode} (see {self.logs / 'router.log'})"
                )
                return EXIT_FAILED
            if world is not None and time.monotonic() >= next_status:
                next_status = time.monotonic() + 1.0
                self._watch_foreign(foreign_alive)
            if world is not None:  # wakes as soon as the world exits: the end of a run is noticed at once
                with contextlib.suppress(subprocess.TimeoutExpired):
                    world.wait(timeout=0.1)
            else:
                time.sleep(0.1)

    def _watch_foreign(self, alive_before: dict[int, bool]) -> None:
        """Note the agents the world started (for the shutdown), and say when one leaves."""
        try:
            status = query_status(self.session, self.opts.swarm, timeout=0.5)
        except AdminError:
            return
        for a in status["agents"]:
            i = a["id"]
            if i in self.agents or not a["pid"]:
                continue
            self.foreign[i] = a["pid"]
            if alive_before.get(i) and not a["alive"]:
                gone = "" if pid_runs(a["pid"], "agent") else " (its process is gone)"
                self.err(f"launch: agent {i} (pid {a['pid']}, started by the world) left{gone}")
            alive_before[i] = a["alive"]

    def _starter_died(self, when: str) -> str:
        assert self.starter is not None
        rc = self.starter.poll()
        return (
            f"launch: the agent starter (pid {self.starter.pid}) died {when}: "
            f"{exit_text(rc if rc is not None else 0)}; ending the run (see {self.starter.log_path})"
        )

    # ------------------------------------------------------------------ the end
    def _shutdown(self, graceful: bool) -> None:
        world = self.world
        if world is not None and world.poll() is None:
            # The world runs a final tick (the agents exit after it), writes the run folder and exits;
            # it gets the signal this launcher got, so its journal names that one.
            first = self.stop_signal if self.stop_signal is not None else signal.SIGINT
            stop_processes([world], timeouts=(60.0, 5.0, 2.0), first=first)
            graceful = True
        live = [p for p in self.agents.values() if p.poll() is None]
        if live and not (graceful and wait_all(live, 5.0)):
            stop_processes(live)
        left = stop_foreign({pid: ("agent", "--id", str(i)) for i, pid in self.foreign.items()})
        for pid in left:
            self.err(f"launch: agent process {pid} did not end")
        if self.starter is not None:
            self.starter.close()
        if self.router is not None:
            stop_processes([self.router])
        procs = [world, self.router, *self.agents.values(), self.starter.proc if self.starter is not None else None]
        still = [p.pid for p in procs if p is not None and p.poll() is None]
        if still:
            self.err(f"launch: processes still running: {still}")

    def _remove_keys(self) -> None:
        """The run folder keeps no key once the agents are gone."""
        if self.opts.key_file is None:
            return
        keys = self.opts.run_dir / "keys"
        for i in self.agents:
            (keys / f"agent-{i}.key").unlink(missing_ok=True)
        with contextlib.suppress(OSError):  # left if the world still holds keys there
            keys.rmdir()


def launch(opts: LaunchOptions, out: Callable[[str], None] = print, err: Callable[[str], None] | None = None) -> int:
    """``Supervisor(opts, out, err).run()``: see :meth:`Supervisor.run`.

    Raises
    ------
    ConfigError
    """
    return Supervisor(opts, out, err).run()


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
