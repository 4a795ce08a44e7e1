"""argparse value types and option groups shared by every command line of the project."""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from .scenario import Scenario


def _integer(text: str, minimum: int, what: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}")
    return value


def positive_int(text: str) -> int:
    """An integer >= 1."""
    return _integer(text, 1, "a positive integer")


def non_negative_int(text: str) -> int:
    """An integer >= 0 (seeds)."""
    return _integer(text, 0, "a non-negative integer")


def seconds(text: str) -> float:
    """A positive, finite number of seconds."""
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected seconds, got {text!r}") from None
    if not (0 < value and math.isfinite(value)):
        raise argparse.ArgumentTypeError(f"expected a positive number of seconds, got {text!r}")
    return value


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


def scenario_from_args(args: argparse.Namespace) -> Scenario:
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


def add_mode_arguments(p: argparse.ArgumentParser) -> None:
    """``--lockstep`` (the default) or ``--realtime``: the world's clock, as ``args.mode``."""
    mode = p.add_mutually_exclusive_group()
    mode.add_argument("--lockstep", dest="mode", action="store_const", const="lockstep",
                      help="every tick waits for every agent (default; reproduces simulate)")  # fmt: skip
    mode.add_argument("--realtime", dest="mode", action="store_const", const="realtime",
                      help="ticks follow the wall clock, every dt")  # fmt: skip
    p.set_defaults(mode="lockstep")
