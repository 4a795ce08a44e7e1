"""The swarm's subcommands of ``rd2oc-swarm``: launch, status, add, kill, stop.

:func:`add_swarm_commands` adds them to the main parser's subparsers; each
sets ``handler`` to a function ``(args, rest) -> int`` (the exit code), as
the other subcommands do. ``launch`` runs the whole swarm as child processes,
or with ``--pieces`` one host's share of it
(:class:`rd2oc_swarm.runtime.supervisor.Supervisor`); the others talk to a running swarm's
world over zenoh, from any terminal. docs/swarm.md and docs/deploy.md are
the user's guides.

Exit codes: 0 success; 1 no world answered, or it refused the request; 2 bad
arguments; ``launch``: 1 if a process failed, 130 after Ctrl-C (the run
folder is still written).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any

DEFAULT_SWARM = "default"


def _fail(command: str, exc: Exception | str) -> int:
    print(f"rd2oc-swarm {command}: error: {exc}", file=sys.stderr)
    return 2


def _swarm_arg(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--swarm",
        default=DEFAULT_SWARM,
        metavar="NAME",
        help=f"swarm name, [A-Za-z0-9_-]{{1,64}} (default: {DEFAULT_SWARM})",
    )


def _client_args(p: argparse.ArgumentParser) -> None:
    from .argtypes import seconds
    from .wire.bus import add_zenoh_arguments

    _swarm_arg(p)
    add_zenoh_arguments(p)
    p.add_argument(
        "--timeout", type=seconds, default=3.0, metavar="S", help="seconds to wait for the world's answer (default 3)"
    )


def _point(text: str) -> list[float]:
    try:
        values = [float(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated numbers like 1,0,0, got {text!r}") from None
    if not values or not all(v == v and abs(v) != float("inf") for v in values):
        raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
    return values


def _agent_id(text: str) -> int:
    from .wire.keys import MAX_AGENT_ID

    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an agent id (integer), got {text!r}") from None
    if not 0 <= value <= MAX_AGENT_ID:
        raise argparse.ArgumentTypeError(f"expected an agent id in [0, {MAX_AGENT_ID}], got {text!r}")
    return value


# ----------------------------------------------------------------- launch
def _agent_args(args: argparse.Namespace) -> list[str]:
    """The options this launcher passes to each agent it starts."""
    return [] if args.world_timeout is None else ["--world-timeout", str(args.world_timeout)]


def _launch(args: argparse.Namespace, rest: list[str]) -> int:
    from .argtypes import scenario_argv, scenario_from_args
    from .errors import Rd2ocError
    from .runs.records import check_out_dir
    from .runtime.options import PIECES, LaunchOptions, router_listen
    from .runtime.supervisor import launch
    from .wire.keys import validate_swarm

    pieces = args.pieces or frozenset(PIECES)
    try:
        validate_swarm(args.swarm, "--swarm")
        if args.resume is not None:
            scenario = _resumed(args)
        else:
            scenario = scenario_from_args(args)
        scenario.build_manifold()
        if "router" in pieces:
            listen = router_listen(args.listen or [], args.router_config or args.zenoh_config)
        else:
            listen = list(args.listen or [])
        world_args = ["--tick-timeout", str(args.tick_timeout)]
        if args.no_plot:
            world_args.append("--no-plot")
        share = "" if pieces == set(PIECES) else "-" + "+".join(p for p in PIECES if p in pieces)
        out = args.out or str(Path("runs") / f"launch-{scenario.name}{share}-{time.strftime('%Y%m%d-%H%M%S')}")
        run_dir = Path(args.resume).resolve() if args.resume is not None else check_out_dir(out).resolve()
        opts = LaunchOptions(
            scenario_args=scenario_argv(args),
            agents=scenario.agents,
            swarm=args.swarm,
            listen=listen,
            run_dir=run_dir,
            mode=args.mode,
            zenoh_config=args.zenoh_config,
            zenoh_set=list(args.zenoh_set or ()),
            ready_timeout=args.ready_timeout,
            world_args=world_args,
            pieces=pieces,
            agent_ids=args.ids,
            connect=list(args.connect or ()),
            router_connect=list(args.router_connect or ()),
            router_config=args.router_config,
            agent_args=_agent_args(args),
            key_file=None if args.key_file is None else str(Path(args.key_file).resolve()),
            resume=args.resume is not None,
        )
        opts.check()
        from .wire.auth import read_master
        from .wire.bus import zenoh_config

        # refuse bad zenoh files (a missing TLS file included) and a bad master key before starting anything
        zenoh_config("client", config_file=opts.zenoh_config, overrides=opts.zenoh_set)
        if "router" in opts.pieces and (opts.router_config or opts.zenoh_config):
            zenoh_config("router", config_file=opts.router_config or opts.zenoh_config)
        if opts.key_file is not None:
            read_master(opts.key_file)
        opts.run_dir.mkdir(parents=True, exist_ok=True)
    except (Rd2ocError, ValueError) as exc:
        return _fail("launch", exc)
    return launch(opts, out=lambda s: print(s, flush=True))


def _resumed(args: argparse.Namespace) -> Any:
    """``launch --resume DIR``: the run's scenario, mode and swarm from its journal; its team of the last tick.

    Raises
    ------
    ConfigError
    """
    from .errors import ConfigError
    from .runs.runlog import check_resumable, last_team, read_journal
    from .scenario import parse_scenario

    if args.out is not None:
        raise ConfigError("--resume DIR goes on in DIR: leave --out out")
    journal = read_journal(args.resume)
    check_resumable(journal, f"--resume {args.resume}")
    header = journal.header
    args.swarm, args.mode = header["swarm"], header["mode"]
    if args.ids is None:
        args.ids = last_team(journal) or None
    return parse_scenario(header["scenario"], origin=f"{args.resume}: journal header")


# ----------------------------------------------------------------- clients
def _session(args: argparse.Namespace):
    from .wire.bus import config_from_args, open_session

    return open_session(config_from_args(args, "client"), wait_s=min(args.timeout, 2.0))


def _client(command: str, args: argparse.Namespace, work) -> int:
    from .errors import Rd2ocError
    from .runtime.admin import AdminError
    from .wire.bus import BusError
    from .wire.keys import validate_swarm

    try:
        validate_swarm(args.swarm, "--swarm")
        with _session(args) as session:
            return work(session)
    except AdminError as exc:  # its message starts with the verb: "status: no world of swarm ..."
        print(f"rd2oc-swarm {exc}", file=sys.stderr)
        return 1
    except BusError as exc:
        print(f"rd2oc-swarm {command}: {exc}", file=sys.stderr)
        return 1
    except (Rd2ocError, ValueError) as exc:
        return _fail(command, exc)


def _status(args: argparse.Namespace, rest: list[str]) -> int:
    from .runtime.admin import dumps_status, query_status, status_text

    def work(session: Any) -> int:
        status = query_status(session, args.swarm, args.timeout)
        print(dumps_status(status) if args.json else status_text(status))
        return 0

    return _client("status", args, work)


def _add(args: argparse.Namespace, rest: list[str]) -> int:
    from .runtime.admin import ask
    from .wire import messages

    def work(session: Any) -> int:
        reply = ask(session, args.swarm, "add", messages.AddRequest(swarm=args.swarm, count=args.count, at=args.at),
                    messages.AddReply, args.timeout)  # fmt: skip
        print("added agents " + " ".join(str(i) for i in reply.ids))
        return 0

    return _client("add", args, work)


def _kill(args: argparse.Namespace, rest: list[str]) -> int:
    from .runtime.admin import ask
    from .wire import messages

    def work(session: Any) -> int:
        reply = ask(session, args.swarm, "kill", messages.KillRequest(swarm=args.swarm, ids=list(args.ids)),
                    messages.KillReply, args.timeout)  # fmt: skip
        if reply.killed:
            print("killed agents " + " ".join(str(i) for i in reply.killed))
        if reply.unknown:
            print("unknown agents " + " ".join(str(i) for i in reply.unknown), file=sys.stderr)
        return 0 if not reply.unknown else 1

    return _client("kill", args, work)


def _stop(args: argparse.Namespace, rest: list[str]) -> int:
    from .runtime.admin import AdminError, ask, query_status
    from .wire import messages

    def work(session: Any) -> int:
        ask(session, args.swarm, "stop", messages.StopRequest(swarm=args.swarm), messages.StopReply, args.timeout)
        print(f"swarm {args.swarm!r} stopping")
        if args.wait is None:
            return 0
        deadline = time.monotonic() + args.wait
        while time.monotonic() < deadline:
            try:
                query_status(session, args.swarm, timeout=0.5)
            except AdminError:
                print(f"swarm {args.swarm!r} stopped")
                return 0
            time.sleep(0.2)
        print(f"rd2oc-swarm stop: the world still answers after {args.wait:g} s", file=sys.stderr)
        return 1

    return _client("stop", args, work)


# ----------------------------------------------------------------- parser
def add_swarm_commands(subparsers: Any) -> None:
    """Add ``launch``, ``status``, ``add``, ``kill`` and ``stop`` to ``rd2oc-swarm``'s subparsers.

    Parameters
    ----------
    subparsers : argparse._SubParsersAction
        What ``ArgumentParser.add_subparsers`` returned.
    """
    from .argtypes import add_mode_arguments, add_scenario_arguments, seconds
    from .runtime.options import parse_ids, parse_pieces
    from .wire.bus import DEFAULT_ENDPOINT, parse_override

    p = subparsers.add_parser(
        "launch", help="run a distributed swarm (router, world, N agents as processes), or one host's share of it"
    )
    add_scenario_arguments(p)
    _swarm_arg(p)
    hosts = p.add_argument_group("pieces (one host's share of a swarm spanning several; docs/deploy.md)")
    hosts.add_argument(
        "--pieces",
        type=parse_pieces,
        default=None,
        metavar="LIST",
        help="what to start here: a comma-separated subset of router,world,agents (default: all three)",
    )
    hosts.add_argument(
        "--ids",
        type=parse_ids,
        default=None,
        metavar="IDS",
        help="the agent ids to start here: A-B, 3,4,7 or 0-3,7 (default: 0 .. agents-1)",
    )
    hosts.add_argument(
        "--connect",
        action="append",
        default=None,
        metavar="EP",
        help="without the router piece: the router the world and agents connect to, repeatable",
    )
    hosts.add_argument(
        "--router-connect",
        action="append",
        default=None,
        metavar="EP",
        help="the routers of other hosts that this launcher's router connects to, repeatable",
    )
    hosts.add_argument(
        "--router-config",
        default=None,
        metavar="FILE",
        help="zenoh JSON5 configuration of the router (default: --zenoh-config), e.g. deploy/hosts/*.json5",
    )
    hosts.add_argument(
        "--world-timeout",
        type=seconds,
        default=None,
        metavar="S",
        help="agents: seconds to wait for a world that went away (a network cut) before exiting (default 10)",
    )
    p.add_argument(
        "--listen",
        action="append",
        default=None,
        metavar="EP",
        help=f"the router's endpoint, repeatable; this host's processes connect to the first "
        f"(default: the router config's, else {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--zenoh-config",
        default=None,
        metavar="FILE",
        help="zenoh JSON5 configuration for every process (the router's too, unless --router-config)",
    )
    p.add_argument(
        "--zenoh-set",
        action="append",
        default=None,
        type=parse_override,
        metavar="KEY=JSON5",
        help="set one zenoh option in the world and agents, repeatable",
    )
    p.add_argument("--out", metavar="DIR", help="run folder (must not exist or be empty)")
    p.add_argument(
        "--resume",
        metavar="DIR",
        default=None,
        help="go on with the run in DIR, whose world died (its journal gives the scenario, mode and swarm; "
        "new agent processes for its team)",
    )
    add_mode_arguments(p)
    p.add_argument(
        "--tick-timeout",
        type=seconds,
        default=1.0,
        metavar="S",
        help="lockstep: seconds a tick waits for an agent (default 1; keep it below the agents' 2 s lease so a hung agent is counted as missing before it is dropped)",
    )
    p.add_argument(
        "--ready-timeout",
        type=seconds,
        default=60.0,
        metavar="S",
        help="seconds to wait for the world and every agent to be up (default 60)",
    )
    p.add_argument("--no-plot", action="store_true", help="skip trajectories.png")
    p.add_argument(
        "--key-file",
        metavar="FILE",
        default=None,
        help="secure profile: the swarm's master key (rd2oc-swarm keys new FILE); the world signs with it, "
        "each agent gets its own key file in the run folder's keys/ (default: unsigned messages)",
    )
    p.set_defaults(handler=_launch)

    p = subparsers.add_parser("status", help="ask a running swarm's world for its status")
    _client_args(p)
    p.add_argument("--json", action="store_true", help="one JSON object on one line")
    p.set_defaults(handler=_status)

    p = subparsers.add_parser("add", help="add agents to a running swarm")
    _client_args(p)
    p.add_argument("--count", type=int, default=1, metavar="K", help="agents to add (default 1)")
    p.add_argument(
        "--at",
        type=_point,
        default=None,
        metavar="X,Y,Z",
        help="where they start (projected onto the manifold; default: near the scenario's start)",
    )
    p.set_defaults(handler=_add)

    p = subparsers.add_parser("kill", help="remove agents from a running swarm")
    _client_args(p)
    p.add_argument("ids", type=_agent_id, nargs="+", metavar="ID", help="agent ids")
    p.set_defaults(handler=_kill)

    p = subparsers.add_parser(
        "stop", help="end a running swarm (the world runs a final tick and writes the run folder)"
    )
    _client_args(p)
    p.add_argument(
        "--wait", type=seconds, default=None, metavar="S", help="also wait until the world has exited, up to S seconds"
    )
    p.set_defaults(handler=_stop)


def main(argv: list[str] | None = None) -> int:
    """Run one swarm subcommand on its own (until ``rd2oc-swarm`` has them): ``python -m rd2oc_swarm.cli_swarm``."""
    parser = argparse.ArgumentParser(prog="rd2oc-swarm")
    add_swarm_commands(parser.add_subparsers(dest="command", required=True, metavar="COMMAND"))
    args = parser.parse_args(argv)
    return int(args.handler(args, []) or 0)


if __name__ == "__main__":
    sys.exit(main())
