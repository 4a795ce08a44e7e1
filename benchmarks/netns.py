"""``python -m benchmarks.netns``: the swarm on loopback against the swarm across network namespaces.

The same lockstep swarm (default ``paper``, 8 agents x 100 ticks, seed 0)
runs three ways, each in fresh network namespaces (:mod:`benchmarks.namespaces`,
so no other traffic shares the interfaces counted):

``loopback``
    one ``rd2oc-swarm launch`` (router, world, agents) in one namespace: the
    swarm as it runs on one machine;
``loopback-3-routers``
    the deployment's layout on one loopback: three launchers in one
    namespace, a router each (``--pieces router,world`` and two
    ``--pieces router,agents`` whose routers join the first), with the
    per-host router configs of ``deploy/hosts/``;
``netns``
    the same three launchers in three namespaces, the agent hosts joined to
    the world's by veth pairs: the deployment across hosts.

For each: the world's tick durations (differences of the ``wall`` times in
its journal ``ticks.msgpack``; p50, p90, p99) and the bandwidth per agent,
bytes per tick per agent on one hop, from the kernel's interface counters
(``/sys/class/net/<if>/statistics/{rx,tx}_bytes`` read inside the
namespace) between the first status reply at tick >= 1 and the end of the
run (setup messages excluded, the final tick and the good-byes included):
on ``netns`` the rx + tx bytes of the world side's veth ends (every message
between the world's host and an agent host crosses one veth once); on the
loopback runs the tx bytes of ``lo`` divided by the hops each message makes
on it (2: sender, router, receiver; 3 with a router per host). Also the
largest position difference from the ``loopback`` run (lockstep with a seed
reproduces ``simulate``, so it should be 0).

Then the startup of a larger swarm (default 32 agents): from starting the
launchers (all at once) to the first status reply listing every agent alive,
on ``loopback`` and across namespaces (agents split over the two agent
hosts); the run is then stopped. ``--delay-ms MS`` adds a ``netns`` run with
``tc qdisc ... netem delay`` on the world side's veth ends, when the kernel
has ``sch_netem`` (otherwise it is skipped and the reason printed).

The benchmark watches through a unix socket the world host's router also
listens on (a filesystem path is reachable from every namespace). Needs
root and iproute2; it exits 1 with the reason where namespaces cannot be
made. ``--json`` prints one JSON line instead of the table.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rd2oc_swarm.argtypes import non_negative_int, positive_int, seconds
from rd2oc_swarm.runtime.options import format_ids
from rd2oc_swarm.runtime.processes import child_env

from .launch_figures import percentiles
from .namespaces import NetnsError, Star, ip, unavailable_reason
from .swarm import BenchError, scenario_args
from .watch import StatusWatcher

ROOT = Path(__file__).resolve().parents[1]
HUB_CONFIG = ROOT / "deploy" / "hosts" / "router-world-host.json5"
LEAF_CONFIG = ROOT / "deploy" / "hosts" / "router-agent-host.json5"
PORT = 7447
ARMS = ("loopback", "loopback-3-routers", "netns")


# ------------------------------------------------------------------ one swarm in namespaces
class _Launcher:
    def __init__(self, name: str, cmd: Sequence[str], log: Path) -> None:
        self.name = name
        self.log = log
        with open(log, "wb") as out:
            self.proc = subprocess.Popen(list(cmd), stdin=subprocess.DEVNULL, stdout=out, stderr=subprocess.STDOUT,
                                         start_new_session=True, env=child_env())  # fmt: skip

    def tail(self) -> str:
        with contextlib.suppress(OSError):
            return self.log.read_text(errors="replace")[-2000:]
        return ""


class SwarmRun:
    """One swarm laid out as ``kind`` (see the module docstring) in a fresh :class:`Star`, and its observer.

    Parameters
    ----------
    kind : str
        One of :data:`ARMS`.
    base : Path
        An empty folder for the run folders and launcher logs.
    scenario_args : Sequence[str]
        Scenario options, the same for every launcher.
    agents : int
        Team size (ids ``0 .. agents-1``; halves on the two agent hosts).
    launch_args : Sequence[str]
        Further options for the launchers that start the world.
    """

    def __init__(
        self, kind: str, base: Path, scenario_args: Sequence[str], agents: int, launch_args: Sequence[str] = ()
    ) -> None:
        if kind not in ARMS:
            raise ValueError(f"kind: expected one of {ARMS}, got {kind!r}")
        self.kind = kind
        self.base = base
        self.agents = agents
        self.swarm = f"bn{os.getpid()}{kind.replace('-', '')[:6]}"
        self.run_dir = base / "world"
        self.sockdir = tempfile.mkdtemp(prefix="r2o")
        self.observer = f"unixsock-stream/{self.sockdir}/hub.sock"
        self.star = Star(2 if kind == "netns" else 0).open()
        self.launchers: list[_Launcher] = []
        self.watch = StatusWatcher(self.observer, self.swarm, open_wait_s=60.0, timeout=1.0)
        self.scenario_args = list(scenario_args)
        self._launch_args = list(launch_args)

    # ------------------------------------------------------------ starting
    def _cli(self, *args: str) -> list[str]:
        return [sys.executable, "-m", "rd2oc_swarm.cli", "launch", "--swarm", self.swarm, *self.scenario_args, *args]

    def start(self) -> float:
        """Start the launchers (all at once); the monotonic time just before the first."""
        half = self.agents // 2
        shares = [list(range(0, half)), list(range(half, self.agents))]
        star = self.star
        plans: list[tuple[str, str, list[str]]] = []
        if self.kind == "loopback":
            plans.append(("all", star.hub, self._cli(
                "--listen", f"tcp/127.0.0.1:{PORT}", "--listen", self.observer, "--out", str(self.run_dir), "--no-plot",
                *self._launch_args)))  # fmt: skip
        else:
            plans.append(("world", star.hub, self._cli(
                "--pieces", "router,world", "--router-config", str(HUB_CONFIG), "--listen", f"tcp/0.0.0.0:{PORT}",
                "--listen", self.observer, "--out", str(self.run_dir), "--no-plot", *self._launch_args)))  # fmt: skip
            for i, ids in enumerate(shares):
                if self.kind == "netns":
                    ns, listen, hub = star.leaves[i], f"tcp/127.0.0.1:{PORT}", f"tcp/{star.links[i].hub_addr}:{PORT}"
                else:
                    ns, listen, hub = star.hub, f"tcp/127.0.0.1:{PORT + 1 + i}", f"tcp/127.0.0.1:{PORT}"
                plans.append((f"agents{i}", ns, self._cli(
                    "--pieces", "router,agents", "--ids", format_ids(ids), "--router-config", str(LEAF_CONFIG),
                    "--listen", listen, "--router-connect", hub, "--out", str(self.base / f"agents{i}"))))  # fmt: skip
        t0 = time.monotonic()
        for name, ns, cmd in plans:
            self.launchers.append(_Launcher(name, star.command(ns, cmd), self.base / f"launch-{name}.log"))
        return t0

    # ------------------------------------------------------------ watching
    def status(self) -> dict[str, Any] | None:
        return self.watch.status()

    def _failed(self) -> str | None:
        for x in self.launchers:
            if x.proc.poll() not in (None, 0):
                return f"{self.kind}: launcher {x.name} exited with {x.proc.returncode}:\n{x.tail()}"
        return None

    def wait_status(
        self, pred: Callable[[dict[str, Any]], bool], timeout: float, what: str, or_ended: bool = False
    ) -> dict[str, Any] | None:
        """Poll the world's status every 50 ms until ``pred``; :class:`BenchError` after ``timeout`` s.

        With ``or_ended``, None once every launcher has exited 0 (the run ended first).
        """
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            problem = self._failed()
            if problem:
                raise BenchError(problem)
            if or_ended and all(x.proc.poll() == 0 for x in self.launchers):
                return None
            s = self.status()
            if s is not None and pred(s):
                return s
            time.sleep(0.05)
        raise BenchError(f"{self.kind}: timed out after {timeout:g} s waiting for {what}")

    def wait_ready_lines(self, timeout: float) -> None:
        """Wait until every launcher has printed its ready line; :class:`BenchError` otherwise."""
        deadline = time.monotonic() + timeout
        while not all(" ready: " in x.tail() or "router ready on" in x.tail() for x in self.launchers):
            problem = self._failed()
            if problem:
                raise BenchError(problem)
            if time.monotonic() > deadline:
                raise BenchError(f"{self.kind}: no ready line from every launcher within {timeout:g} s")
            time.sleep(0.05)

    def wait_exit(self, timeout: float) -> None:
        """Wait for every launcher to exit 0; :class:`BenchError` otherwise."""
        deadline = time.monotonic() + timeout
        for x in self.launchers:
            try:
                x.proc.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                raise BenchError(
                    f"{self.kind}: launcher {x.name} still running after {timeout:g} s:\n{x.tail()}"
                ) from None
        problem = self._failed()
        if problem:
            raise BenchError(problem)

    def stop(self) -> None:
        """Ask the world to end the run."""
        from rd2oc_swarm.runtime.admin import ask
        from rd2oc_swarm.wire import messages

        ask(self.watch.session, self.swarm, "stop", messages.StopRequest(swarm=self.swarm), messages.StopReply, 5.0)

    def counted_bytes(self) -> int:
        """The bytes counted for bandwidth (see the module docstring), summed, before dividing by hops."""
        if self.kind == "netns":
            return sum(sum(self.star.counters(self.star.hub, link.hub_if)) for link in self.star.links)
        return self.star.counters(self.star.hub, "lo")[1]

    @property
    def hops(self) -> int:
        """Times each message crosses the counted interfaces."""
        return {"loopback": 2, "loopback-3-routers": 3, "netns": 1}[self.kind]

    def add_delay(self, ms: float) -> None:
        """netem delay on the world side's veth ends; :class:`NetnsError` where the kernel lacks it."""
        for link in self.star.links:
            done = subprocess.run(self.star.command(self.star.hub, ["tc", "qdisc", "add", "dev", link.hub_if, "root",
                                                                     "netem", "delay", f"{ms:g}ms"]),
                                  capture_output=True, text=True, timeout=20)  # fmt: skip
            if done.returncode != 0:
                raise NetnsError(f"tc qdisc ... netem: {done.stderr.strip() or done.returncode}")

    # ------------------------------------------------------------ ending
    def close(self) -> None:
        """End the launchers (SIGINT to their groups, SIGKILL after 60 s), then the namespaces."""
        self.watch.close()
        for x in self.launchers:
            if x.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(x.proc.pid, signal.SIGINT)
        for x in self.launchers:
            try:
                x.proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(x.proc.pid, signal.SIGKILL)
                x.proc.wait()
        self.star.close()
        shutil.rmtree(self.sockdir, ignore_errors=True)


# ------------------------------------------------------------------ measurements
def _journal(run_dir: Path) -> tuple[np.ndarray, dict[str, Any], np.ndarray]:
    from rd2oc_swarm.runs.records import load_run
    from rd2oc_swarm.runs.runlog import read_journal

    walls = np.array([float(t["wall"]) for t in read_journal(run_dir).ticks])
    metrics, arrays = load_run(run_dir)
    return walls, metrics, arrays["positions"]


def tick_run(
    kind: str, base: Path, scenario_args: Sequence[str], agents: int, timeout: float, delay_ms: float | None = None
) -> dict[str, Any]:
    """One lockstep run laid out as ``kind``: tick durations, bandwidth per agent, positions."""
    base.mkdir(parents=True)
    run = SwarmRun(kind, base, scenario_args, agents, launch_args=["--tick-timeout", "20"])
    try:
        if delay_ms is not None:
            run.add_delay(delay_ms)
        t0 = run.start()
        start_bytes = run.counted_bytes()
        first = run.wait_status(lambda s: s["tick"] >= 1, timeout, "the first tick", or_ended=True)
        if first is None:  # a short run can end before the world's first status reply: count from the start
            c0, k0 = start_bytes, 0
        else:
            c0, k0 = run.counted_bytes(), first["tick"]
        run.wait_exit(timeout)
        c1 = run.counted_bytes()
        wall = time.monotonic() - t0
    finally:
        run.close()
    walls, metrics, positions = _journal(run.run_dir)
    ticks = int(walls.size) - k0
    durations = np.diff(np.concatenate([[0.0], walls])) * 1e3
    return {
        "kind": kind,
        "tick_ms": percentiles(durations),
        "ticks": int(walls.size),
        "loop_s": float(walls[-1]),
        "wall_s": wall,
        "bytes_counted": c1 - c0,
        "ticks_counted": ticks,
        "hops": run.hops,
        "interface": "veth (world side, rx+tx)" if kind == "netns" else "lo (tx)",
        "bytes_per_agent_tick": (c1 - c0) / run.hops / max(ticks, 1) / agents,
        "misses": int(metrics["misses"]),
        "complete": bool(metrics["complete"]),
        "delay_ms": delay_ms,
        "positions": positions,
    }


def startup_run(kind: str, base: Path, scenario_args: Sequence[str], agents: int, timeout: float) -> dict[str, Any]:
    """Start ``agents`` agents laid out as ``kind``: seconds until the world lists them all alive."""
    base.mkdir(parents=True)
    run = SwarmRun(kind, base, scenario_args, agents)
    try:
        t0 = run.start()
        status = run.wait_status(lambda s: sum(a["alive"] for a in s["agents"]) >= agents, timeout,
                                 f"{agents} agents alive")  # fmt: skip
        ready = time.monotonic() - t0
        run.wait_ready_lines(timeout)  # a launcher that is not ready yet would take the stop for a failure
        run.stop()
        run.wait_exit(timeout)
    finally:
        run.close()
    return {"kind": kind, "agents": agents, "ready_s": ready, "tick_at_ready": int(status["tick"])}


# ------------------------------------------------------------------ output
def format_table(result: dict[str, Any]) -> str:
    """The figures as a small text table."""
    cfg = result["config"]
    lines = [
        f"lockstep: {cfg['scenario']}, {cfg['agents']} agents x {cfg['steps']} ticks, seed {cfg['seed']} "
        f"({result['host']['cpus']} CPUs, load {result['host']['loadavg_before']})",
        f"{'layout':<22} {'tick p50 / p90 / p99 (ms)':>27} {'bytes/agent/tick':>17}  {'counted on':<26} {'max |dx| vs loopback':>21}",
    ]
    for r in result["ticks"]:
        t = r["tick_ms"]
        name = r["kind"] + (f" +{r['delay_ms']:g} ms" if r.get("delay_ms") is not None else "")
        lines.append(
            f"{name:<22} {t['p50']:>8.2f} / {t['p90']:>6.2f} / {t['p99']:>6.2f} {r['bytes_per_agent_tick']:>17.0f}  "
            f"{r['interface'] + ' / ' + str(r['hops']):<26} {r['max_abs_dx_vs_loopback']:>21.3g}"
        )
    for note in result.get("skipped", []):
        lines.append(f"skipped: {note}")
    if result.get("startup"):
        lines.append(
            f"startup of {result['config']['startup_agents']} agents (launchers started -> world lists all alive):"
        )
        for r in result["startup"]:
            lines.append(f"  {r['kind']:<20} {r['ready_s']:.1f} s")
    return "\n".join(lines)


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.netns", description=__doc__.splitlines()[0])
    add = p.add_argument
    add("--scenario", default="paper", metavar="NAME", help="named scenario (default paper)")
    add("--seed", type=non_negative_int, default=0, metavar="S", help="seed (default 0)")
    add("--samples", type=positive_int, default=None, metavar="N", help="override the scenario's target samples")
    add("--agents", type=positive_int, default=8, metavar="N", help="agents of the lockstep runs (default 8)")
    add("--steps", type=positive_int, default=100, metavar="K", help="ticks of the lockstep runs (default 100)")
    add("--startup-agents", type=positive_int, default=32, metavar="N", help="agents of the startup runs (default 32)")
    add("--no-startup", action="store_true", help="skip the startup runs")
    add("--delay-ms", type=seconds, default=None, metavar="MS", help="also a netns run with this netem delay per veth")
    add("--timeout", type=seconds, default=300.0, metavar="S", help="seconds each wait may take (default 300)")
    add("--json", action="store_true", help="one JSON line instead of the table")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code (0 done, 1 a run failed or no namespaces here, 2 bad arguments)."""
    args = _parser().parse_args(argv)
    if args.agents < 2 or args.startup_agents < 2:
        print("python -m benchmarks.netns: error: --agents and --startup-agents: at least 2 (one per agent host)",
              file=sys.stderr)  # fmt: skip
        return 2
    reason = unavailable_reason()
    if reason is not None:
        print(f"python -m benchmarks.netns: cannot run here: {reason}", file=sys.stderr)
        return 1
    from rd2oc_swarm.scenario import named_scenario

    try:
        named_scenario(args.scenario)
    except ValueError as exc:
        print(f"python -m benchmarks.netns: error: {exc}", file=sys.stderr)
        return 2
    result: dict[str, Any] = {
        "config": {"scenario": args.scenario, "agents": args.agents, "steps": args.steps, "seed": args.seed,
                   "samples": args.samples, "startup_agents": None if args.no_startup else args.startup_agents},
        "host": {"cpus": os.cpu_count(), "loadavg_before": [round(v, 2) for v in os.getloadavg()],
                 "kernel": os.uname().release, "ip": ip("-V", check=False).stdout.strip()},
        "ticks": [], "startup": [], "skipped": [],
    }  # fmt: skip
    with tempfile.TemporaryDirectory(prefix="rd2oc-bench-netns-") as tmp:
        base = Path(tmp)
        try:
            plan: list[tuple[str, float | None]] = [(k, None) for k in ARMS]
            if args.delay_ms is not None:
                plan.append(("netns", args.delay_ms))
            ticks_args = scenario_args(args.scenario, args.agents, args.steps, args.seed, args.samples)
            for n, (kind, delay) in enumerate(plan):
                try:
                    result["ticks"].append(
                        tick_run(kind, base / f"ticks-{n}", ticks_args, args.agents, args.timeout, delay)
                    )
                except NetnsError as exc:
                    if delay is None:
                        raise
                    result["skipped"].append(f"netns with {delay:g} ms delay: {exc}")
            ref = result["ticks"][0]["positions"]
            for r in result["ticks"]:
                pos = r.pop("positions")
                r["max_abs_dx_vs_loopback"] = float(np.abs(pos - ref).max()) if pos.shape == ref.shape else float("nan")
            if not args.no_startup:
                start_args = scenario_args(args.scenario, args.startup_agents, 100000, args.seed, args.samples)
                for kind in ("loopback", "netns"):
                    result["startup"].append(startup_run(kind, base / f"startup-{kind}", start_args, args.startup_agents,
                                                         args.timeout))  # fmt: skip
        except (BenchError, NetnsError) as exc:
            print(f"python -m benchmarks.netns: {exc}", file=sys.stderr)
            return 1
    result["host"]["loadavg_after"] = [round(v, 2) for v in os.getloadavg()]
    print(json.dumps(result) if args.json else format_table(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
