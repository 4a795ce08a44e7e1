"""The world's command line: ``python -m world`` / ``rd2oc-world`` (see :mod:`world.world`)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
from collections.abc import Sequence
from pathlib import Path

from rd2oc_swarm.argtypes import add_mode_arguments, add_scenario_arguments, scenario_from_args, seconds
from rd2oc_swarm.errors import ConfigError, Rd2ocError
from rd2oc_swarm.runs.runlog import JournalWriter
from rd2oc_swarm.runtime.processes import LIFELINE_SIGNAL, die_with_parent
from rd2oc_swarm.scenario import parse_scenario
from rd2oc_swarm.wire import auth, bus, keys
from rd2oc_swarm.wire.bus import NO_SHM

from .faults import Drops
from .world import World


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="rd2oc-world", description="The world of a distributed R-D2OC swarm: clock, physics, radio, records."
    )
    p.add_argument("--swarm", default="default", help="swarm name, [A-Za-z0-9_-]{1,64} (default: default)")
    p.add_argument(
        "--out",
        required=True,
        metavar="DIR",
        help="run folder (must not exist, or hold nothing but logs/, keys/ and pids.json)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="go on with the run in --out from its journal (its world died); the scenario, mode and swarm "
        "are the journal's, the scenario options are ignored",
    )
    add_mode_arguments(p)
    add_scenario_arguments(p)
    p.add_argument(
        "--tick-timeout",
        type=seconds,
        default=1.0,
        metavar="S",
        help="lockstep: seconds a tick waits for controls (default 1, below the agents' 2 s lease)",
    )
    p.add_argument(
        "--start-timeout",
        type=seconds,
        default=60.0,
        metavar="S",
        help="seconds to wait for the scenario's agents before tick 0 (default 60)",
    )
    p.add_argument(
        "--idle-timeout",
        type=seconds,
        default=60.0,
        metavar="S",
        help="seconds with no agent before the run ends (default 60)",
    )
    p.add_argument(
        "--lease-ms",
        type=int,
        default=bus.AGENT_LEASE_MS,
        metavar="MS",
        help=f"the world's link lease, ms (default {bus.AGENT_LEASE_MS})",
    )
    p.add_argument("--no-plot", action="store_true", help="skip trajectories.png")
    p.add_argument("--no-spawn", action="store_true", help="add requests place agents but start no process")
    p.add_argument(
        "--key-file",
        metavar="FILE",
        default=None,
        help="the swarm's master key (rd2oc-swarm keys new FILE): sign every message and accept only "
        "signed ones (default: unsigned)",
    )
    bus.add_zenoh_arguments(p)
    return p


def _prepare_run_dir(out: str) -> Path:
    path = Path(out)
    if path.exists():
        if not path.is_dir():
            raise ConfigError(f"--out: {path} exists and is not a folder")
        if any(c.name not in ("logs", "pids.json", "keys") for c in path.iterdir()):
            raise ConfigError(f"--out: {path} is not empty; choose a new folder")
    path.mkdir(parents=True, exist_ok=True)
    (path / "logs").mkdir(exist_ok=True)
    return path


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``python -m world`` / ``rd2oc-world``; returns the exit code."""
    die_with_parent()
    args = build_parser().parse_args(argv)
    user_set = list(args.zenoh_set or ())
    args.zenoh_set = [*NO_SHM, *user_set]  # the user's --zenoh-set comes last and wins
    try:
        keys.validate_swarm(args.swarm, "--swarm")
        resumed = None
        if args.resume:
            resumed = JournalWriter.resume(args.out)
            header = resumed[1].header
            if header.get("swarm") != args.swarm:
                raise ConfigError(
                    f"--resume: the run in {args.out} is of swarm {header.get('swarm')!r}, not {args.swarm!r}"
                )
            scenario = parse_scenario(header["scenario"], origin=f"{args.out}: journal header")
            args.mode = header["mode"]
            run_dir = Path(args.out)
        else:
            scenario = scenario_from_args(args)
            run_dir = _prepare_run_dir(args.out)
        conf = bus.config_from_args(args, "client", lease_ms=args.lease_ms)
        connect = args.connect or (
            bus.endpoints(conf, "connect/endpoints") if args.zenoh_config else [bus.DEFAULT_ENDPOINT]
        )
        keyring = None if args.key_file is None else auth.Keyring(auth.read_master(args.key_file), args.swarm)
        world = World(
            scenario, args.swarm, run_dir, conf, mode=args.mode, agent_connect=connect,
            zenoh_config=args.zenoh_config, zenoh_set=user_set, tick_timeout=args.tick_timeout,
            start_timeout=args.start_timeout, idle_timeout=args.idle_timeout, figure=not args.no_plot,
            spawn_agents=not args.no_spawn, keyring=keyring,
            use_finalizer=True, drops=Drops.from_env(os.environ), resumed=resumed,
        )  # fmt: skip
    except (Rd2ocError, ValueError) as exc:
        print(f"rd2oc-world: error: {exc}", file=sys.stderr)
        return 2

    parent = os.getppid()

    def on_signal(signum: int, frame: object) -> None:
        name = signal.Signals(signum).name
        if signum == LIFELINE_SIGNAL:  # the parent died (die_with_parent): no one is left to wait for the files
            world.orphaned = True
            world.abort = True
            world.stop_requested = f"{name}: its parent (pid {parent}) died"
        elif world.stop_requested is None:
            world.stop_requested = name
        else:
            world.abort = True

    for s in (signal.SIGINT, signal.SIGTERM, LIFELINE_SIGNAL):
        signal.signal(s, on_signal)
    try:
        return world.run()
    except bus.BusError as exc:
        print(f"rd2oc-world: error: {exc}", file=sys.stderr)
        return 3
