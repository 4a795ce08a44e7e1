"""What the experiments share: options, the output folder, fits, figures and the team loop.

Every experiment is a module with ``add_arguments(parser)``, ``compute(args,
folder) -> dict`` and ``main(argv) -> int``; :func:`run_experiment` does the
rest the same way for all of them:

- options ``--quick`` (a small version, seconds), ``--seed S`` and
  ``--out DIR`` (default ``runs/experiment-<name>-<time>``), checked before
  any work starts: ``DIR`` must not exist or be empty
  (:func:`rd2oc_swarm.runs.records.check_out_dir`);
- the folder is built under a temporary name beside ``DIR`` and renamed into
  place at the end, so a failed or interrupted experiment leaves nothing
  half-written at ``DIR``; ``results.json`` is written with
  :func:`rd2oc_swarm.runs.records.write_json` (non-finite floats become ``null``).

The team loop :func:`closed_loop` is the simulator's tick
(:func:`rd2oc_swarm.sim.run`) with three hooks, so that the ablation can swap
the control law, the integrator and the sharing, and the descent experiment can
see every agent's Stage A result.
"""

from __future__ import annotations

import argparse
import copy
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .. import sim
from ..argtypes import non_negative_int, positive_int  # noqa: F401  (positive_int: used by the experiments)
from ..control.controller import AgentController
from ..control.rd2oc import StageAResult, update
from ..coverage.progress import coverage_progress
from ..coverage.targets import Target
from ..errors import ConfigError, Rd2ocError
from ..manifolds.base import Manifold
from ..runs.records import check_out_dir, write_json
from ..scenario import Scenario, parse_scenario

RESULTS = "results.json"

#: Confidence level of every fitted interval.
CONFIDENCE = 0.95


# ================================================================ options
def add_common_arguments(parser: argparse.ArgumentParser) -> None:
    """``--quick``, ``--seed S`` and ``--out DIR``, the options of every experiment."""
    parser.add_argument("--quick", action="store_true", help="a small version that runs in seconds (used by the tests)")
    parser.add_argument("--seed", type=non_negative_int, default=0, metavar="S", help="random seed (default 0)")
    parser.add_argument(
        "--out", metavar="DIR", help="output folder (must not exist or be empty; default runs/experiment-<name>-<time>)"
    )


def default_out(name: str) -> Path:
    """``runs/experiment-<name>-<YYYYmmdd-HHMMSS>``."""
    return Path("runs") / f"experiment-{name}-{time.strftime('%Y%m%d-%H%M%S')}"


def build_parser(name: str, description: str, add_arguments: Callable[[argparse.ArgumentParser], None]):
    """The parser of ``rd2oc-swarm experiment <name>``: the common options, then the module's."""
    parser = argparse.ArgumentParser(prog=f"rd2oc-swarm experiment {name}", description=description.replace("``", ""))
    add_arguments(parser)
    return parser


# ================================================================ output
def finite_or_none(obj: Any) -> Any:
    """``obj`` with numpy types made plain and every non-finite float replaced by ``None``."""
    if isinstance(obj, dict):
        return {str(k): finite_or_none(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [finite_or_none(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return finite_or_none(obj.tolist())
    if isinstance(obj, (np.bool_, bool)):
        return bool(obj)
    if isinstance(obj, (np.integer, int)):
        return int(obj)
    if isinstance(obj, (np.floating, float)):
        value = float(obj)
        return value if math.isfinite(value) else None
    return obj


def run_experiment(
    name: str,
    argv: Sequence[str] | None,
    add_arguments: Callable[[argparse.ArgumentParser], None],
    compute: Callable[[argparse.Namespace, Path], dict[str, Any]],
    summary: Callable[[dict[str, Any]], str],
    description: str,
) -> int:
    """Parse ``argv``, check ``--out``, run ``compute`` in a staging folder, move it into place.

    ``compute(args, folder)`` writes its figures into ``folder`` and returns
    the results, written to ``results.json`` together with ``experiment``,
    ``quick``, ``seed`` and ``wall_seconds``. Prints ``summary(results)``
    and the folder. Returns 0, or 2 after printing the error for invalid
    options or input (:class:`~rd2oc_swarm.errors.Rd2ocError`,
    :class:`ValueError`).
    """
    parser = build_parser(name, description, add_arguments)
    args = parser.parse_args(argv)
    try:
        out = check_out_dir(args.out or default_out(name))
    except ConfigError as exc:
        print(f"rd2oc-swarm experiment {name}: error: {exc}", file=sys.stderr)
        return 2
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    t0 = time.perf_counter()
    try:
        results = compute(args, staging)
        results = {
            "experiment": name,
            "quick": bool(args.quick),
            "seed": int(args.seed),
            **results,
            "wall_seconds": time.perf_counter() - t0,
        }
        write_json(staging / RESULTS, finite_or_none(results))
        if out.exists():
            out.rmdir()
        os.replace(staging, out)
    except (Rd2ocError, ValueError) as exc:
        shutil.rmtree(staging, ignore_errors=True)
        print(f"rd2oc-swarm experiment {name}: error: {exc}", file=sys.stderr)
        return 2
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    print(summary(results))
    print(f"results written to {out}")
    return 0


# ================================================================ fits
@dataclass(frozen=True)
class LogLogFit:
    """OLS fit of ``log10 y = intercept + slope log10 x``, with t-based intervals.

    Attributes
    ----------
    slope, intercept : float
    slope_ci, intercept_ci : tuple of float
        ``CONFIDENCE`` intervals from the t distribution with ``n - 2`` degrees of freedom.
    slope_se : float
        Standard error of the slope.
    r2 : float
    n : int
        Points in the fit.
    x_range : tuple of float
        Smallest and largest ``x`` fitted.
    """

    slope: float
    intercept: float
    slope_ci: tuple[float, float]
    intercept_ci: tuple[float, float]
    slope_se: float
    r2: float
    n: int
    x_range: tuple[float, float]

    def as_dict(self) -> dict[str, Any]:
        """The fit as JSON-ready values."""
        return {
            "slope": self.slope,
            "intercept": self.intercept,
            "slope_ci95": list(self.slope_ci),
            "intercept_ci95": list(self.intercept_ci),
            "slope_se": self.slope_se,
            "r2": self.r2,
            "n": self.n,
            "x_range": list(self.x_range),
        }

    def predict(self, x: np.ndarray) -> np.ndarray:
        """``10**intercept * x**slope``, shape=[...] as ``x``."""
        return 10.0**self.intercept * np.asarray(x, dtype=float) ** self.slope


def loglog_fit(x: object, y: object, level: float = CONFIDENCE) -> LogLogFit:
    """Ordinary least squares on ``(log10 x, log10 y)``.

    Parameters
    ----------
    x, y : array_like, shape=[n]
        Positive, finite; ``n >= 3`` with at least two distinct ``x``.
    level : float
        Confidence level of the intervals.

    Raises
    ------
    ValueError
        Too few points, non-positive or non-finite values.
    """
    from scipy import stats

    x = np.asarray(x, dtype=float).ravel()
    y = np.asarray(y, dtype=float).ravel()
    if x.shape != y.shape:
        raise ValueError(f"loglog_fit: x and y differ in length: {x.shape[0]} and {y.shape[0]}")
    if x.shape[0] < 3:
        raise ValueError(f"loglog_fit: expected at least 3 points, got {x.shape[0]}")
    if not (np.all(np.isfinite(x)) and np.all(np.isfinite(y)) and np.all(x > 0) and np.all(y > 0)):
        raise ValueError("loglog_fit: expected positive finite x and y")
    lx, ly = np.log10(x), np.log10(y)
    n = lx.shape[0]
    mx, my = lx.mean(), ly.mean()
    sxx = float(np.sum((lx - mx) ** 2))
    if sxx == 0.0:
        raise ValueError("loglog_fit: all x are equal")
    slope = float(np.sum((lx - mx) * (ly - my)) / sxx)
    intercept = float(my - slope * mx)
    resid = ly - intercept - slope * lx
    dof = n - 2
    s2 = float(np.sum(resid**2)) / dof
    se_slope = math.sqrt(s2 / sxx)
    se_int = math.sqrt(s2 * (1.0 / n + mx * mx / sxx))
    t = float(stats.t.ppf(0.5 + level / 2.0, dof))
    syy = float(np.sum((ly - my) ** 2))
    r2 = 1.0 - float(np.sum(resid**2)) / syy if syy > 0 else 1.0
    return LogLogFit(
        slope,
        intercept,
        (slope - t * se_slope, slope + t * se_slope),
        (intercept - t * se_int, intercept + t * se_int),
        se_slope,
        r2,
        n,
        (float(x.min()), float(x.max())),
    )


def local_slopes(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Slopes of ``log y`` against ``log x`` between consecutive points, shape=[n - 1]."""
    lx, ly = np.log10(np.asarray(x, float)), np.log10(np.asarray(y, float))
    return np.diff(ly) / np.diff(lx)


# ================================================================ figures
def pyplot():
    """matplotlib's pyplot on the non-interactive Agg backend."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"font.size": 9, "axes.titlesize": 10, "legend.fontsize": 8, "savefig.dpi": 150})
    return plt


def save_figure(fig: Any, path: Path) -> str:
    """Save and close ``fig``; returns the file name (what results.json lists)."""
    fig.savefig(path, bbox_inches="tight")
    fig.clf()
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path.name


# ================================================================ team loop
Control = Callable[[Manifold, np.ndarray, np.ndarray, list[StageAResult], list[AgentController], Target], np.ndarray]
Move = Callable[[Manifold, np.ndarray, np.ndarray, np.ndarray, float], tuple[np.ndarray, np.ndarray]]
OnStep = Callable[[int, np.ndarray, np.ndarray, list[StageAResult], np.ndarray, Target], None]


def rd2oc_control(
    manifold: Manifold,
    x: np.ndarray,
    v: np.ndarray,
    plans: list[StageAResult],
    controllers: list[AgentController],
    target: Target,
) -> np.ndarray:
    """R-D²OC's command: each agent's Stage A ``u``, shape=[agents, n]."""
    return np.stack([p.u for p in plans])


def rd2oc_move(manifold: Manifold, x: np.ndarray, v: np.ndarray, u: np.ndarray, dt: float):
    """The paper's update (eq. ``position_update``) for all agents."""
    return update(manifold, x, v, u, dt, check=False)


@dataclass
class TeamRun:
    """What :func:`closed_loop` recorded.

    Attributes
    ----------
    manifold : Manifold
    target : Target
    positions : ndarray, shape=[ticks + 1, agents, n]
    velocities : ndarray, shape=[ticks + 1, agents, n]
    coverage : ndarray, shape=[ticks + 1]
        Coverage progress of the team's merged belief after each tick's consumption.
    alphas : ndarray, shape=[agents]
    wall_seconds : float
    beliefs : ndarray, shape=[ticks + 1, N], or None
        The team's merged belief after each tick's consumption, when asked for.
    """

    manifold: Manifold
    target: Target
    positions: np.ndarray
    velocities: np.ndarray
    coverage: np.ndarray
    alphas: np.ndarray
    wall_seconds: float
    beliefs: np.ndarray | None = None

    @property
    def ticks(self) -> int:
        """Ticks run (moves made)."""
        return self.positions.shape[0] - 1


def closed_loop(
    scenario: Scenario,
    *,
    control: Control = rd2oc_control,
    move: Move = rd2oc_move,
    share: bool = True,
    on_step: OnStep | None = None,
    record_beliefs: bool = False,
) -> TeamRun:
    """The simulator's tick (:func:`rd2oc_swarm.sim.run`) with the control law, integrator and sharing as hooks.

    With the defaults it reproduces :func:`rd2oc_swarm.sim.run` position for
    position (the tests check it): the same target, starts, controllers,
    tick order (Stage C merge, Stage B, Stage A, share, move), stopping rule
    and final consumption.

    Parameters
    ----------
    scenario : Scenario
    control : callable
        ``control(manifold, x, v, plans, controllers, target) -> u``, shape=[agents, n]:
        the command from every agent's Stage A result.
    move : callable
        ``move(manifold, x, v, u, dt) -> (x_next, v_next)``.
    share : bool
        Stage C on (deltas delivered to agents in range) or off (no exchange at all).
    on_step : callable, optional
        ``on_step(k, x, v, plans, x_next, target)`` after each move.
    record_beliefs : bool
        Keep the team's merged belief of every tick (:attr:`TeamRun.beliefs`).
    """
    t0 = time.perf_counter()
    manifold = scenario.build_manifold()
    sim.check_runnable(scenario, manifold)
    rng = np.random.default_rng(scenario.seed)
    target = sim.build_target(scenario, manifold, rng)
    x, v = sim.initial_states(scenario, manifold, rng)
    controllers = sim.make_controllers(scenario, manifold, target)
    steps, n_agents, n = scenario.steps, scenario.agents, manifold.ambient_dim
    positions = np.empty((steps + 1, n_agents, n))
    velocities = np.empty((steps + 1, n_agents, n))
    coverage = np.empty(steps + 1)
    beliefs = np.empty((steps + 1, target.samples.shape[0])) if record_beliefs else None
    positions[0], velocities[0] = x, v
    radio = sim.Radio(n_agents)
    k = 0
    for k in range(steps + 1):
        for i, c in enumerate(controllers):
            c.incoming(radio.inboxes[i], check=False)
            if k > 0:
                c.consume(x[i], check=False)
        belief = sim.team_belief(controllers)
        coverage[k] = coverage_progress(belief, target.weights)
        if beliefs is not None:
            beliefs[k] = belief
        if k == steps or all(c.done for c in controllers):
            break
        plans = [c.plan(x[i], v[i], check=False) for i, c in enumerate(controllers)]
        u = control(manifold, x, v, plans, controllers, target)
        if share:
            radio.exchange(controllers, sim.neighbours(manifold, x, scenario.comm_range))
        x_next, v_next = move(manifold, x, v, u, scenario.dt)
        if on_step is not None:
            on_step(k, x, v, plans, x_next, target)
        x, v = x_next, v_next
        positions[k + 1], velocities[k + 1] = x, v
    return TeamRun(
        manifold=manifold,
        target=target,
        positions=positions[: k + 1],
        velocities=velocities[: k + 1],
        coverage=coverage[: k + 1],
        alphas=np.array([c.alpha for c in controllers]),
        wall_seconds=time.perf_counter() - t0,
        beliefs=None if beliefs is None else beliefs[: k + 1],
    )


def small_scenario(
    scenario: Scenario, *, agents: int, samples: int, capacity: int, steps: int, seed: int | None = None
) -> Scenario:
    """``scenario`` with fewer agents and samples, another capacity and step count (for ``--quick``).

    Control parameters other than ``alpha = 1/capacity`` are kept.
    """
    raw = copy.deepcopy(scenario.source)
    raw.setdefault("agents", {})
    raw["agents"]["count"] = agents
    raw["agents"]["capacity"] = capacity
    raw["agents"].pop("capacities", None)
    raw.setdefault("target", {})["samples"] = samples
    raw.setdefault("run", {})["steps"] = steps
    if seed is not None:
        raw["seed"] = seed
    return parse_scenario(raw, origin=f"{scenario.name} (small)")


def scenario_summary(scenario: Scenario) -> dict[str, Any]:
    """The fields of a scenario an experiment's results should name."""
    return {
        "name": scenario.name,
        "manifold": scenario.manifold,
        "agents": scenario.agents,
        "samples": scenario.target.get("samples"),
        "capacity": list(scenario.capacities)[0] if len(set(scenario.capacities)) == 1 else list(scenario.capacities),
        "alpha_convention": scenario.alpha_convention,
        "dt": scenario.dt,
        "horizon": scenario.horizon,
        "w_f": scenario.w_f,
        "comm_range": scenario.comm_range,
        "steps": scenario.steps,
        "seed": scenario.seed,
    }


def run_w2(run: TeamRun, ticks: int | None = None, ground: Any = None) -> float:
    """W2 of the time-averaged measure of ``x_1 .. x_ticks`` (all agents, weight ``alpha_i``) to the target.

    The measure :func:`rd2oc_swarm.sim.run_metrics` uses, cut at ``ticks``
    (default: all). ``ground`` is a :class:`~rd2oc_swarm.coverage.ground_cost.GroundCost`
    for ``run``'s manifold and samples, reused across calls.
    """
    from ..coverage.metrics import w2

    ticks = run.ticks if ticks is None else min(int(ticks), run.ticks)
    if ticks < 1:
        raise ValueError(f"ticks: expected at least 1 move, got {ticks}")
    manifold = run.manifold if ground is None else ground.manifold  # equal manifolds, the ground's instance
    visited = run.positions[1 : ticks + 1].reshape(-1, manifold.ambient_dim)
    weights = np.broadcast_to(run.alphas, (ticks, run.alphas.shape[0])).reshape(-1)
    return float(w2(manifold, visited, weights, run.target.samples, run.target.weights, ground=ground))
