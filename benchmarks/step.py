"""``python -m benchmarks.step``: one agent's whole step on the default scenario.

Prints the median time of one agent's step (Stage A with every Log it needs,
the LQR with cached gains, the paper's update, Stage B) beside one solve of
the Riccati recursion (the paper reports 0.49 ms for that alone), measured in
the same run. ``--json`` prints one JSON line.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence

from rd2oc_swarm.control.lqr import bench as riccati_bench
from rd2oc_swarm.control.rd2oc import alpha_for
from rd2oc_swarm.experiments.timing import bench_step
from rd2oc_swarm.scenario import DEFAULT_SCENARIO, named_scenario


def main(argv: Sequence[str] | None = None) -> int:
    """Run the benchmark; returns the exit code."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.step", description=__doc__.splitlines()[0])
    parser.add_argument("--scenario", default=DEFAULT_SCENARIO, metavar="NAME", help="scenario whose parameters to use")
    parser.add_argument("--repeats", type=int, default=2000, metavar="N", help="steps timed (default 2000)")
    parser.add_argument("--samples", type=int, default=None, metavar="N", help="override the scenario's sample count")
    parser.add_argument("--json", action="store_true", help="one JSON line")
    args = parser.parse_args(argv)
    try:
        sc = named_scenario(args.scenario)
    except ValueError as exc:
        print(f"python -m benchmarks.step: error: {exc}", file=sys.stderr)
        return 2
    manifold = sc.build_manifold()
    samples = args.samples or sc.target.get("samples", 1000)
    alpha = alpha_for(sc.alpha_convention, sc.capacities, 0)
    step = bench_step(
        manifold, samples, sc.horizon, sc.dt, args.repeats, capacity=round(1 / alpha), w_f=sc.w_f, seed=sc.seed
    )
    ric = riccati_bench(T=sc.horizon, d=manifold.dim, repeats=200, alpha=alpha, dt=sc.dt, w_f=sc.w_f)
    result = {
        "scenario": sc.name,
        "manifold": step["manifold"],
        "samples": samples,
        "horizon": sc.horizon,
        "dt": sc.dt,
        "step_us_median": step["step_us"],
        "step_us_p90": step["p90_step_us"],
        "plan_us": step["plan_us"],
        "update_us": step["update_us"],
        "consume_us": step["consume_us"],
        "riccati_full_matrix_us": ric["full_matrix_us"],
        "riccati_fast_us": ric["fast_us"],
        "paper_riccati_us": 490.0,
    }
    if args.json:
        print(json.dumps(result))
    else:
        for key, value in result.items():
            print(f"{key:>24}: {value:.1f}" if isinstance(value, float) else f"{key:>24}: {value}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
