"""The whole method in one process: the embedded default.

One tick ``k`` of the method, the same in every mode (in-process here, and the
distributed swarm, whose world and agents run the same calls):

1. each agent merges what its neighbours shared at tick ``k - 1``
   (:meth:`AgentController.incoming`, Stage C), their deltas joined in
   increasing sender id;
2. each agent consumes mass at its position ``x_k`` (Stage B; not at k = 0,
   where nothing has moved yet);
3. each agent plans ``u_k`` from ``(x_k, v_k)`` (Stage A);
4. each agent emits its ledger delta (:meth:`AgentController.outgoing`,
   against the least versions the agents it heard reported) and its report
   (:meth:`AgentController.held`); the world delivers the delta at tick
   ``k + 1`` to every agent within communication range at tick ``k``
   (geodesic distance between positions ``x_k``), with the least of the
   reports of all it hears (:class:`Radio`);
5. the world moves every agent by the paper's update (eq. ``position_update``).

After the last tick the agents consume once more at their final positions, so
an agent of capacity ``M`` consumes ``M`` times, once after each move.

A run ends after ``scenario.steps`` ticks, or earlier at the first tick where
every agent is done (its capacity spent, or no mass left in its belief), as
the authors' code stops an agent whose believed remaining mass is 0.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from .control.controller import AgentController
from .control.rd2oc import alpha_for, update
from .coverage.delta import Delta, ReportTable, join
from .coverage.progress import coverage_progress
from .coverage.targets import (
    Target,
    load_target,
    uniform_target,
    wrapped_gaussian_mixture,
)
from .errors import ConfigError
from .manifolds.base import Manifold
from .scenario import Scenario

if TYPE_CHECKING:
    from .coverage.ground_cost import GroundCost


@dataclass
class SimResult:
    """What one in-process run produced. Lengths in manifold units, times in s.

    Attributes
    ----------
    scenario : Scenario
    positions : ndarray, shape=[steps + 1, agents, n]
        Ambient positions ``x_k``, ``k = 0..steps``, where ``steps`` is the
        number of ticks run (fewer than ``scenario.steps`` if every agent
        was done earlier).
    velocities : ndarray, shape=[steps + 1, agents, n]
        Ambient tangent velocities ``v_k``.
    controls : ndarray, shape=[steps, agents, n]
        Covariant accelerations ``u_k`` applied over ``[t_k, t_k + dt]``.
    samples : ndarray, shape=[N, n]
        Target samples.
    beta0 : ndarray, shape=[N]
        Initial weights (sum 1).
    final_weights : ndarray, shape=[N]
        The team's merged belief at the end: element-wise minimum of the
        agents' beliefs.
    coverage : ndarray, shape=[steps + 1]
        Coverage progress of the merged belief after each tick's consumption.
    alphas : ndarray, shape=[agents]
        Mass each agent transports per step.
    delta_entries : ndarray, shape=[steps]
        Mean ledger-delta entries per agent message, per tick.
    wall_seconds : float
    """

    scenario: Scenario
    positions: np.ndarray
    velocities: np.ndarray
    controls: np.ndarray
    samples: np.ndarray
    beta0: np.ndarray
    final_weights: np.ndarray
    coverage: np.ndarray
    alphas: np.ndarray
    delta_entries: np.ndarray
    wall_seconds: float


def build_target(scenario: Scenario, manifold: Manifold, rng: np.random.Generator) -> Target:
    """The scenario's reference samples, drawn with ``rng``."""
    spec = scenario.target
    if spec["kind"] == "uniform":
        return uniform_target(manifold, spec["samples"], rng)
    if spec["kind"] == "file":
        return load_target(spec["path"], manifold)
    centres = np.asarray(spec["centres"], dtype=float)
    if manifold.ambient_dim == 3 and manifold.curvature_bound() > 0:
        centres = manifold.project(centres)
    return wrapped_gaussian_mixture(
        manifold, centres, np.asarray(spec["sigmas"]), rng, weights=np.asarray(spec["weights"]), n=spec["samples"]
    )


def initial_states(scenario: Scenario, manifold: Manifold, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Agents clustered around ``scenario.start`` (tangent Gaussian), at rest.

    Returns
    -------
    x : ndarray, shape=[agents, n]
    v : ndarray, shape=[agents, n]
    """
    start = np.asarray(scenario.start, dtype=float)
    centre = manifold.project(start)
    basis = manifold.tangent_basis(centre)
    coeffs = scenario.spread * rng.standard_normal((scenario.agents, manifold.dim))
    x = manifold.exp(centre, coeffs @ basis)
    return x, np.zeros_like(x)


def neighbours(manifold: Manifold, x: np.ndarray, comm_range: float) -> np.ndarray:
    """Which agents hear which: geodesic distance ``<= comm_range``.

    Parameters
    ----------
    x : ndarray, shape=[agents, n]

    Returns
    -------
    ndarray of bool, shape=[agents, agents]
        Symmetric, False on the diagonal.
    """
    n = x.shape[0]
    chord = np.linalg.norm(x[:, None, :] - x[None, :, :], axis=-1)
    i, j = np.nonzero(np.triu(chord <= comm_range, k=1))
    heard = np.zeros((n, n), dtype=bool)
    if i.size:
        d = manifold.dist(x[i], x[j], check=False, strict=False)
        close = d <= comm_range  # NaN (beyond log_radius > range) compares False
        heard[i[close], j[close]] = True
        heard |= heard.T
    return heard


class Radio:
    """Stage C's exchange in process: who sent what, and what each agent hears next tick.

    Each tick, every agent sends :meth:`AgentController.outgoing` against the
    least versions reported, at the previous tick, by the agents within range
    now (those that will hear it), with its :meth:`AgentController.held` as
    its own report; an agent hears, at the next tick, the deltas of the
    agents within range now, joined into one inbox (in increasing sender
    id). The world process does the same over the network (:mod:`world.core`).

    Parameters
    ----------
    n_agents : int
    """

    def __init__(self, n_agents: int) -> None:
        self.inboxes: list[Delta] = [Delta.empty()] * n_agents
        self.reports = ReportTable()

    def exchange(self, controllers: list[AgentController], heard: np.ndarray) -> list[Delta]:
        """Every agent's delta for this tick, and each one's inbox for the next (``heard[i, j]``: j hears i).

        Parameters
        ----------
        controllers : list of AgentController
        heard : ndarray of bool, shape=[m, m]
            Symmetric: who is within range of whom now.
        """
        listeners = [np.flatnonzero(row).tolist() for row in heard]
        since = [self.reports.least(s) if s else None for s in listeners]
        out = [c.outgoing(since[i]) for i, c in enumerate(controllers)]
        for i, c in enumerate(controllers):
            self.reports.set(i, c.held())
        self.inboxes = [join([out[j] for j in s]) for s in listeners]
        return out


def make_controllers(scenario: Scenario, manifold: Manifold, target: Target) -> list[AgentController]:
    """One :class:`AgentController` per agent, with the scenario's alpha convention."""
    return [
        AgentController(
            agent_id=i,
            manifold=manifold,
            target=target,
            alpha=alpha_for(scenario.alpha_convention, scenario.capacities, i),
            dt=scenario.dt,
            horizon=scenario.horizon,
            w_f=scenario.w_f,
            capacity=scenario.capacities[i],
        )
        for i in range(scenario.agents)
    ]


def check_runnable(scenario: Scenario, manifold: Manifold) -> None:
    """Checks that need the manifold: the communication range must be resolvable."""
    if scenario.comm_range >= manifold.log_radius:
        raise ConfigError(
            f"comm.range: must be below the manifold's exact-Log radius {manifold.log_radius:.4g}, "
            f"got {scenario.comm_range:g}"
        )


def team_belief(controllers: list[AgentController]) -> np.ndarray:
    """The team's merged belief: every agent's own consumption taken off ``beta0``.

    This is what any agent would believe after hearing everyone (the merge of
    all ledgers, where each agent's own record of itself is the newest);
    mass consumed twice from the same sample counts once (clipped at 0).

    Returns
    -------
    ndarray, shape=[N]
    """
    return belief_from_rows(controllers[0].ledger.beta0, [c.ledger.consumed(c.agent_id) for c in controllers])


def belief_from_rows(beta0: np.ndarray, consumed: list[np.ndarray]) -> np.ndarray:
    """:func:`team_belief` from the agents' own rows: ``beta0`` less their sum, clipped at 0.

    Parameters
    ----------
    beta0 : ndarray, shape=[N]
    consumed : list of ndarray, shape=[N] each, not empty
        Each agent's own row (mass it consumed per sample), in increasing agent id.

    Returns
    -------
    ndarray, shape=[N]
    """
    return np.clip(beta0 - np.sum(consumed, axis=0), 0.0, None)


def run(scenario: Scenario, progress: Callable[[int, int], None] | None = None) -> SimResult:
    """Run ``scenario`` in process, deterministically for its seed.

    Parameters
    ----------
    scenario : Scenario
    progress : callable, optional
        Called as ``progress(k, steps)`` after each tick.
    """
    t0 = time.perf_counter()
    manifold = scenario.build_manifold()
    check_runnable(scenario, manifold)
    rng = np.random.default_rng(scenario.seed)
    target = build_target(scenario, manifold, rng)
    x, v = initial_states(scenario, manifold, rng)
    controllers = make_controllers(scenario, manifold, target)

    steps, n_agents, n = scenario.steps, scenario.agents, manifold.ambient_dim
    positions = np.empty((steps + 1, n_agents, n))
    velocities = np.empty((steps + 1, n_agents, n))
    controls = np.empty((steps, n_agents, n))
    coverage = np.empty(steps + 1)
    delta_entries = np.empty(steps)
    positions[0], velocities[0] = x, v
    radio = Radio(n_agents)
    for k in range(steps + 1):
        for i, c in enumerate(controllers):
            c.incoming(radio.inboxes[i], check=False)  # deltas made in this process by outgoing()
            if k > 0:
                c.consume(x[i], check=False)
        coverage[k] = coverage_progress(team_belief(controllers), target.weights)
        if k == steps or all(c.done for c in controllers):
            break
        u = np.stack([c.plan(x[i], v[i], check=False).u for i, c in enumerate(controllers)])
        outgoing = radio.exchange(controllers, neighbours(manifold, x, scenario.comm_range))
        delta_entries[k] = np.mean([d.n_entries for d in outgoing])
        x, v = update(manifold, x, v, u, scenario.dt)
        positions[k + 1], velocities[k + 1], controls[k] = x, v, u
        if progress is not None:
            progress(k + 1, steps)

    return SimResult(
        scenario=scenario,
        positions=positions[: k + 1],
        velocities=velocities[: k + 1],
        controls=controls[:k],
        samples=target.samples,
        beta0=target.weights,
        final_weights=team_belief(controllers),
        coverage=coverage[: k + 1],
        alphas=np.array([c.alpha for c in controllers]),
        delta_entries=delta_entries[:k],
        wall_seconds=time.perf_counter() - t0,
    )


def run_metrics(result: SimResult, ground: GroundCost | None = None) -> dict:
    """The figures of a run, as written to ``metrics.json``.

    ``w2`` compares the time-averaged agent measure, every position reached
    after a move (``x_1 .. x_steps`` of every agent) weighted by that agent's
    ``alpha`` and normalized to mass 1, with the target; ``w2_static`` does
    the same for agents that never leave their starts.

    Parameters
    ----------
    result : SimResult
    ground : GroundCost, optional
        The W2 ground cost, already (partly) computed for this run's manifold
        and samples (the world's finalizer prefetches one while the ticks
        run); the figures are the same with or without it.

    Raises
    ------
    ValueError
        If ``ground`` was built for another manifold or other samples.
    """
    from .coverage.metrics import w2_pair

    sc = result.scenario
    manifold = sc.build_manifold()
    if ground is not None:
        if repr(ground.manifold) != repr(manifold) or not np.array_equal(ground.samples, result.samples):
            raise ValueError(
                f"ground: built for {ground.manifold!r} and {ground.n_samples} samples, "
                f"not for this run's {manifold!r} and {result.samples.shape[0]} samples"
            )
        manifold = ground.manifold
    visited = result.positions[1:].reshape(-1, manifold.ambient_dim)
    weights = np.broadcast_to(result.alphas, result.positions[1:].shape[:2]).reshape(-1)
    w2, w2_static = w2_pair(
        manifold, visited, weights, result.positions[0], result.samples, result.beta0, ground=ground
    )
    return {
        "scenario": sc.name,
        "description": sc.description,
        "manifold": sc.manifold,
        "seed": sc.seed,
        "agents": sc.agents,
        "samples": int(result.samples.shape[0]),
        "steps": int(result.controls.shape[0]),
        "max_steps": sc.steps,
        "dt": sc.dt,
        "horizon": sc.horizon,
        "w_f": sc.w_f,
        "comm_range": sc.comm_range,
        "capacities": list(sc.capacities),
        "alpha_convention": sc.alpha_convention,
        "alphas": result.alphas.tolist(),
        "coverage_progress": float(result.coverage[-1]),
        "w2": float(w2),
        "w2_static": float(w2_static),
        "mean_delta_entries": float(np.mean(result.delta_entries)) if result.delta_entries.size else 0.0,
        "wall_seconds": result.wall_seconds,
        "config": sc.source,
    }


def run_arrays(result: SimResult) -> dict[str, np.ndarray]:
    """The arrays of a run, as written to ``trajectory.npz``."""
    return {
        "positions": result.positions,
        "velocities": result.velocities,
        "controls": result.controls,
        "samples": result.samples,
        "beta0": result.beta0,
        "final_weights": result.final_weights,
        "coverage": result.coverage,
        "alphas": result.alphas,
    }
