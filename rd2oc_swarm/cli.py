"""The ``rd2oc-swarm`` command line.

Each subcommand imports what it needs only when it runs, so ``--help`` and the
light commands start fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence


def _bench(args: argparse.Namespace, rest: list[str]) -> int:
    if args.what == "geometry":
        from .bench import geometry

        return geometry.main(rest)
    raise AssertionError(args.what)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="rd2oc-swarm", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    bench = sub.add_parser("bench", help="run a benchmark and print its figures", add_help=False)
    bench.add_argument("what", choices=["geometry"], help="which benchmark")
    bench.set_defaults(handler=_bench, passthrough=True)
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
