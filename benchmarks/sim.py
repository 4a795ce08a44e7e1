"""``python -m benchmarks.sim``: how the in-process simulator and its metrics grow with agents and samples.

For each ``(agents, samples)`` pair (default: 4, 8, 16, 32 agents at the
scenario's samples, then 8 agents at 400, 1600 and 3200 samples) it runs
:func:`rd2oc_swarm.sim.run` on the named scenario (default ``paper``, seed
0) and times it and :func:`rd2oc_swarm.sim.run_metrics` (W2 by exact
optimal transport) separately; it prints the ticks run, coverage progress,
W2 against W2 of agents left at their starts, the method's time per agent
and tick, and the mean ledger entries per delta. ``--json`` prints one JSON
line.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Sequence

from rd2oc_swarm.errors import ConfigError
from rd2oc_swarm.scenario import DEFAULT_SCENARIO, named_scenario

DEFAULT_CASES = ((4, None), (8, None), (16, None), (32, None), (8, 400), (8, 1600), (8, 3200))


def _case(text: str) -> tuple[int, int | None]:
    try:
        agents, sep, samples = text.partition("x")
        out = (int(agents), int(samples) if sep else None)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected AGENTS or AGENTSxSAMPLES (e.g. 8x1600), got {text!r}") from None
    if out[0] < 1 or (out[1] is not None and out[1] < 1):
        raise argparse.ArgumentTypeError(f"expected positive counts, got {text!r}")
    return out


def measure(scenario_name: str, agents: int, samples: int | None, seed: int) -> dict:
    """One row: run the scenario in process, then its metrics, each timed."""
    from rd2oc_swarm.sim import run, run_metrics

    sc = named_scenario(scenario_name).with_overrides(agents=agents, samples=samples, seed=seed)
    t0 = time.perf_counter()
    result = run(sc)
    t1 = time.perf_counter()
    metrics = run_metrics(result)
    t2 = time.perf_counter()
    ticks = int(result.controls.shape[0])
    return {
        "agents": agents,
        "samples": int(result.samples.shape[0]),
        "ticks": ticks,
        "run_s": t1 - t0,
        "metrics_s": t2 - t1,
        "ms_per_agent_tick": 1e3 * (t1 - t0) / max(ticks * agents, 1),
        "coverage_progress": metrics["coverage_progress"],
        "w2": metrics["w2"],
        "w2_static": metrics["w2_static"],
        "mean_delta_entries": metrics["mean_delta_entries"],
    }


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.sim", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME", help="named scenario (default paper)")
    parser.add_argument("--seed", type=int, default=0, metavar="S", help="seed (default 0)")
    parser.add_argument(
        "--case",
        type=_case,
        action="append",
        metavar="AxS",
        help="agents, or agents x samples (e.g. 8x1600), repeatable (default: the table in README)",
    )
    parser.add_argument("--json", action="store_true", help="one JSON line")
    args = parser.parse_args(argv)
    try:
        named_scenario(args.scenario)
        rows = [measure(args.scenario, a, s, args.seed) for a, s in (args.case or DEFAULT_CASES)]
    except (ConfigError, ValueError) as exc:
        print(f"python -m benchmarks.sim: error: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps({"scenario": args.scenario, "seed": args.seed, "rows": rows}))
        return 0
    print(f"in-process simulator: {args.scenario}, seed {args.seed}")
    print(
        "| agents | samples | ticks run | `sim.run` | metrics (W2 by exact OT) | ms per agent-tick | coverage | W2 / W2 static | entries per delta |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for r in rows:
        print(
            f"| {r['agents']} | {r['samples']} | {r['ticks']} | {r['run_s']:.1f} s | {r['metrics_s']:.1f} s | "
            f"{r['ms_per_agent_tick']:.2f} | {r['coverage_progress']:.3f} | {r['w2']:.3f} / {r['w2_static']:.3f} | "
            f"{r['mean_delta_entries']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
