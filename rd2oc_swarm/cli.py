"""The ``rd2oc-swarm`` command line.

Each subcommand imports what it needs only when it runs, so ``--help`` and the
light commands start fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path


def _experiment(args: argparse.Namespace, rest: list[str]) -> int:
    from . import experiments

    return experiments.main(([args.name] if args.name else []) + rest)


def _router(args: argparse.Namespace, rest: list[str]) -> int:
    from .runtime import router

    return router.run(args)


def _keys(args: argparse.Namespace, rest: list[str]) -> int:
    from .errors import Rd2ocError
    from .wire import auth
    from .wire.keys import validate_agent_id, validate_swarm

    command = f"keys {args.action}"
    try:
        if args.action == "new":
            path = auth.write_master(args.file)
            print(f"master key written to {path} (mode 0600): give it to the world only", file=sys.stderr)
            return 0
        swarm = validate_swarm(args.swarm, "--swarm")
        agent_id = validate_agent_id(args.id, "--id")
        master = auth.read_master(args.master)
        text = auth.format_agent_key(auth.agent_key(master, swarm, agent_id), swarm, agent_id)
        if args.out is None:
            sys.stdout.write(text)
        else:
            path = auth.write_key_file(args.out, text)
            print(f"agent {agent_id}'s key of swarm {swarm!r} written to {path} (mode 0600)", file=sys.stderr)
    except (Rd2ocError, ValueError) as exc:
        return _fail(command, exc)
    return 0


def _agent_id_arg(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an agent id (integer), got {text!r}") from None


def _add_keys_command(sub: argparse._SubParsersAction) -> None:
    keys = sub.add_parser("keys", help="message keys of the secure profile: a swarm's master, an agent's key")
    actions = keys.add_subparsers(dest="action", required=True, metavar="ACTION")
    new = actions.add_parser("new", help="write a new master key file (mode 0600; never overwrites one)")
    new.add_argument("file", metavar="FILE", help="where to write it (must not exist)")
    agent = actions.add_parser("agent", help="derive one agent's key file from the master (for the agent's host)")
    agent.add_argument("--master", required=True, metavar="FILE", help="the swarm's master key file")
    agent.add_argument("--swarm", default="default", metavar="NAME", help="swarm name (default: default)")
    agent.add_argument("--id", required=True, type=_agent_id_arg, metavar="I", help="the agent's id")
    agent.add_argument(
        "--out",
        metavar="FILE",
        default=None,
        help="write the key file here (mode 0600; must not exist); default: print it to stdout",
    )
    keys.set_defaults(handler=_keys)


def _fail(command: str, exc: Exception) -> int:
    print(f"rd2oc-swarm {command}: error: {exc}", file=sys.stderr)
    return 2


def _default_out(prefix: str, name: str) -> str:
    import time

    return str(Path("runs") / f"{prefix}-{name}-{time.strftime('%Y%m%d-%H%M%S')}")


class _Progress:
    """A one-line progress bar on stderr, drawn only on a terminal."""

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and sys.stderr.isatty()
        self.last = -1

    def __call__(self, k: int, total: int) -> None:
        if not self.enabled:
            return
        pct = int(100 * k / total)
        if pct != self.last:
            self.last = pct
            bar = "#" * (pct // 4)
            sys.stderr.write(f"\r[{bar:<25}] {pct:3d}% tick {k}/{total}")
            if k == total:
                sys.stderr.write("\n")
            sys.stderr.flush()


def _simulate(args: argparse.Namespace, rest: list[str]) -> int:
    from .argtypes import scenario_from_args
    from .errors import Rd2ocError
    from .runs.records import check_out_dir, write_run
    from .sim import run, run_arrays, run_metrics

    try:
        scenario = scenario_from_args(args)
        out = check_out_dir(args.out or _default_out("simulate", scenario.name))
        result = run(scenario, progress=_Progress(not args.quiet))
        metrics = run_metrics(result)
        write_run(out, metrics, run_arrays(result), figure=not args.no_plot)
    except (Rd2ocError, ValueError) as exc:
        return _fail("simulate", exc)
    print(f"run written to {out}")
    print(
        f"coverage_progress {metrics['coverage_progress']:.4f}  w2 {metrics['w2']:.4f}  "
        f"w2_static {metrics['w2_static']:.4f}  wall {metrics['wall_seconds']:.2f} s"
    )
    return 0


def _plot(args: argparse.Namespace, rest: list[str]) -> int:
    from .errors import Rd2ocError
    from .runs.plot import plot_trajectories
    from .runs.records import FIGURE
    from .runs.runlog import load_any

    try:
        metrics, arrays = load_any(args.run_dir)
        path = plot_trajectories(arrays, metrics, Path(args.run_dir) / FIGURE)
    except (Rd2ocError, ValueError, KeyError) as exc:
        return _fail("plot", exc)
    print(f"figure written to {path}")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rd2oc-swarm",
        description="Riemannian Density-Driven Optimal Control: simulate a swarm in process, or run it "
        "as separate processes over Zenoh.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    from . import cli_swarm
    from .argtypes import add_scenario_arguments
    from .runtime import router

    sim = sub.add_parser("simulate", help="run the whole method in one process and record it")
    add_scenario_arguments(sim)
    sim.add_argument("--out", metavar="DIR", help="run folder (must not exist or be empty)")
    sim.add_argument("--no-plot", action="store_true", help="skip trajectories.png")
    sim.add_argument("--quiet", action="store_true", help="no progress bar")
    sim.set_defaults(handler=_simulate)

    plot = sub.add_parser("plot", help="redraw a run folder's figure from its files")
    plot.add_argument("run_dir", metavar="DIR")
    plot.set_defaults(handler=_plot)

    exp = sub.add_parser(
        "experiment", help="regenerate one of the paper's results (experiment NAME --help)", add_help=False
    )
    exp.add_argument(
        "name", nargs="?", metavar="NAME", help="bias, descent, objective, timing, trajectories or ablation"
    )
    exp.set_defaults(handler=_experiment, passthrough=True)

    rt = sub.add_parser("router", help="run a zenoh router for swarms (a Python session in router mode)")
    router.add_arguments(rt)
    rt.set_defaults(handler=_router)
    cli_swarm.add_swarm_commands(sub)
    _add_keys_command(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``rd2oc-swarm`` console script; returns the exit code."""
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if rest and not getattr(args, "passthrough", False):
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    return int(args.handler(args, rest) or 0)


if __name__ == "__main__":
    sys.exit(main())
