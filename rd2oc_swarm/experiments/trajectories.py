"""``rd2oc-swarm experiment trajectories``: the paper's Fig. 1 at publication quality, and an animation.

One run of the default (``paper``) scenario (``--quick``: a smaller team and
target) drawn as ``trajectories.png``: the ellipsoid as a light surface with
a sparse grid, the target samples coloured by the mode of the mixture they
were drawn near, every agent's path in its own colour, black crosses at the
starts, circles at the ends; two views, from opposite sides. The title gives
coverage progress and W2 (the time-averaged agent measure against the target,
as ``rd2oc-swarm simulate`` reports it) beside W2 of agents that stay at their
starts.

``trajectories.gif`` shows the run tick by tick (paths so far, current
positions, target samples fading as their mass is consumed), written with
matplotlib's ``PillowWriter`` when pillow is installed; without pillow the
animation is skipped with a message and ``animation`` is ``null`` in
``results.json``.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..coverage.ground_cost import GroundCost
from ..coverage.metrics import w2_static
from ..scenario import DEFAULT_SCENARIO, Scenario, named_scenario
from .common import (
    TeamRun,
    add_common_arguments,
    closed_loop,
    positive_int,
    pyplot,
    run_experiment,
    run_w2,
    save_figure,
    scenario_summary,
    small_scenario,
)

NAME = "trajectories"
VIEWS = ((22, -55), (22, 125))
MODE_COLOURS = ("#9ecae1", "#a1d99b", "#fdae6b", "#bcbddc", "#fa9fb5", "#c7e9c0", "#fdd0a2", "#d9d9d9")


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The experiment's options (``--frames``, ``--no-animation``) after the common ones."""
    add_common_arguments(parser)
    parser.add_argument("--frames", type=positive_int, metavar="N", help="animation frames (default 60, quick 8)")
    parser.add_argument("--no-animation", action="store_true", help="skip trajectories.gif")


def _scenario(quick: bool, seed: int) -> Scenario:
    sc = named_scenario(DEFAULT_SCENARIO).with_overrides(seed=seed)
    if quick:
        sc = small_scenario(sc, agents=4, samples=200, capacity=300, steps=90)
    return sc


def _modes(sc: Scenario, run: TeamRun) -> np.ndarray:
    """Index of the nearest mixture centre (chord) of every sample; zeros for other targets, shape=[N]."""
    samples = run.target.samples
    if sc.target.get("kind") != "mixture":
        return np.zeros(samples.shape[0], dtype=int)
    centres = run.manifold.project(np.asarray(sc.target["centres"], dtype=float))
    return np.argmin(np.linalg.norm(samples[:, None, :] - centres[None], axis=-1), axis=1)


def _surface(ax: Any, axes: tuple[float, float, float]) -> None:
    """A light ellipsoid with 5 parallels and 6 meridians, drawn under everything else (zorder 0-1)."""
    ax.computed_zorder = False
    a, b, c = axes
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, 61), np.linspace(0, np.pi, 31))
    ax.plot_surface(
        a * np.cos(u) * np.sin(w),
        b * np.sin(u) * np.sin(w),
        c * np.cos(w),
        color="#e8edf3",
        alpha=0.35,
        linewidth=0,
        shade=False,
        rstride=1,
        cstride=1,
        zorder=0,
    )
    t = np.linspace(0, 2 * np.pi, 121)
    for lat in np.linspace(-60, 60, 5) * np.pi / 180:  # parallels
        ax.plot(
            a * np.cos(t) * np.cos(lat),
            b * np.sin(t) * np.cos(lat),
            np.full_like(t, c * np.sin(lat)),
            color="0.75",
            lw=0.35,
            zorder=1,
        )
    s = np.linspace(0, np.pi, 61)
    for lon in np.arange(0, 180, 30) * np.pi / 180:  # meridians (full great ellipses)
        for sign in (1, -1):
            ax.plot(
                sign * a * np.cos(lon) * np.sin(s),
                sign * b * np.sin(lon) * np.sin(s),
                c * np.cos(s),
                color="0.75",
                lw=0.35,
                zorder=1,
            )


def _clean_axes(ax: Any, sc: Scenario, zoom: float = 1.25) -> None:
    """Equal scales, no grid, light transparent panes, zoomed in."""
    ax.set_box_aspect(_axes_of(sc), zoom=zoom)
    ax.grid(False)
    for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
        axis.pane.fill = False
        axis.pane.set_edgecolor("0.85")


def _axes_of(sc: Scenario) -> tuple[float, float, float]:
    if sc.manifold["kind"] == "ellipsoid":
        return tuple(sc.manifold["axes"])
    r = sc.manifold["radius"]
    return (r, r, r)


def _agent_colours(plt: Any, n: int) -> np.ndarray:
    return plt.cm.tab10(np.arange(n) % 10) if n <= 10 else plt.cm.turbo(np.linspace(0.05, 0.95, n))


def _static_figure(sc: Scenario, run: TeamRun, modes: np.ndarray, figures: dict[str, float], path: Path) -> str:
    plt = pyplot()
    fig = plt.figure(figsize=(11, 5.0))
    pos, samples = run.positions, run.target.samples
    colours = _agent_colours(plt, pos.shape[1])
    for p, (elev, azim) in enumerate(VIEWS):
        ax = fig.add_subplot(1, 2, p + 1, projection="3d")
        _surface(ax, _axes_of(sc))
        for m in np.unique(modes):
            sel = modes == m
            ax.scatter(
                *samples[sel].T,
                s=4,
                color=MODE_COLOURS[m % len(MODE_COLOURS)],
                alpha=0.9,
                depthshade=False,
                zorder=2,
                label=f"target samples, mode {m + 1}" if p == 0 else None,
            )
        for i in range(pos.shape[1]):
            ax.plot(
                *pos[:, i].T, color=colours[i], lw=1.0, zorder=3, label=f"agent {i + 1}" if p == 0 and i < 10 else None
            )
        ax.scatter(
            *pos[0].T,
            marker="x",
            s=30,
            color="black",
            linewidths=1.2,
            depthshade=False,
            zorder=4,
            label="starts" if p == 0 else None,
        )
        ax.scatter(
            *pos[-1].T,
            marker="o",
            s=22,
            facecolor=colours,
            edgecolor="black",
            linewidths=0.6,
            depthshade=False,
            zorder=5,
            label="ends" if p == 0 else None,
        )
        ax.view_init(elev=elev, azim=azim)
        _clean_axes(ax, sc)
        ax.set_xlabel("x (length units)", fontsize=8, labelpad=2)
        ax.set_ylabel("y (length units)", fontsize=8, labelpad=2)
        ax.set_zlabel("z (length units)", fontsize=8, labelpad=0)
        ax.tick_params(labelsize=7, pad=0)
        ax.set_title(f"view from azimuth {azim}°, elevation {elev}°", fontsize=9)
    handles, labels = fig.axes[0].get_legend_handles_labels()
    fig.legend(
        handles, labels, loc="lower center", ncol=min(8, len(labels)), fontsize=7.5, markerscale=2, frameon=False
    )
    fig.suptitle(
        f"R-D²OC on {sc.manifold['kind']} {_axes_of(sc)}: {pos.shape[1]} agents, {run.ticks} steps "
        f"(dt = {sc.dt} s), {samples.shape[0]} target samples\n"
        f"coverage {figures['coverage_progress']:.1%}, W2 {figures['w2']:.3f} (agents left at their starts: "
        f"{figures['w2_static']:.3f}) length units",
        fontsize=10,
    )
    fig.subplots_adjust(left=0.0, right=0.97, top=0.85, bottom=0.1, wspace=0.0)
    return save_figure(fig, path)


def _animation(sc: Scenario, run: TeamRun, modes: np.ndarray, frames: int, path: Path) -> tuple[str | None, str]:
    try:
        import PIL  # noqa: F401
    except ImportError:
        return None, "pillow is not installed: animation skipped (pip install pillow to get trajectories.gif)"
    from matplotlib.animation import FuncAnimation, PillowWriter

    plt = pyplot()
    pos, samples, beliefs = run.positions, run.target.samples, run.beliefs
    beta0 = run.target.weights
    colours = _agent_colours(plt, pos.shape[1])
    ticks = np.unique(np.linspace(0, run.ticks, max(2, frames)).round().astype(int))
    fig = plt.figure(figsize=(6.2, 5.2), dpi=100)
    ax = fig.add_subplot(111, projection="3d")
    _surface(ax, _axes_of(sc))
    base = np.array([plt.matplotlib.colors.to_rgba(MODE_COLOURS[m % len(MODE_COLOURS)]) for m in modes])
    dots = ax.scatter(*samples.T, s=5, c=base, depthshade=False, zorder=2)
    lines = [ax.plot([], [], [], color=colours[i], lw=1.0, zorder=3)[0] for i in range(pos.shape[1])]
    ax.scatter(*pos[0].T, marker="x", s=25, color="black", depthshade=False, zorder=4)
    heads = ax.scatter(
        *pos[0].T, marker="o", s=22, facecolor=colours, edgecolor="black", linewidths=0.5, depthshade=False, zorder=5
    )
    ax.view_init(*VIEWS[0])
    _clean_axes(ax, sc, zoom=1.0)
    fig.subplots_adjust(left=0.0, right=0.9, top=0.95, bottom=0.04)
    ax.set_xlabel("x (length units)", fontsize=8)
    ax.set_ylabel("y (length units)", fontsize=8)
    ax.set_zlabel("z (length units)", fontsize=8)
    ax.tick_params(labelsize=6)
    title = ax.set_title("", fontsize=9)

    def draw(k: int):
        for i, line in enumerate(lines):
            line.set_data(pos[: k + 1, i, 0], pos[: k + 1, i, 1])
            line.set_3d_properties(pos[: k + 1, i, 2])
        heads._offsets3d = tuple(pos[k].T)
        rgba = base.copy()
        rgba[:, 3] = 0.1 + 0.9 * np.clip(beliefs[k] / np.where(beta0 > 0, beta0, 1.0), 0.0, 1.0)
        dots.set_facecolors(rgba)
        dots.set_edgecolors(rgba)
        title.set_text(f"t = {k * sc.dt:.1f} s (step {k}), coverage {run.coverage[k]:.0%}")
        return [*lines, heads, dots, title]

    anim = FuncAnimation(fig, draw, frames=ticks, blit=False)
    anim.save(path, writer=PillowWriter(fps=12), dpi=fig.dpi)
    plt.close(fig)
    return path.name, f"{len(ticks)} frames"


def compute(args: argparse.Namespace, folder: Path) -> dict[str, Any]:
    """Run, measure, draw ``trajectories.png`` and ``trajectories.gif``; returns the results."""
    sc = _scenario(args.quick, args.seed)
    run = closed_loop(sc, record_beliefs=True)
    ground = GroundCost(run.manifold, run.target.samples)
    figures = {
        "coverage_progress": float(run.coverage[-1]),
        "w2": run_w2(run, ground=ground),
        "w2_static": float(
            w2_static(run.manifold, run.positions[0], run.target.samples, run.target.weights, ground=ground)
        ),
    }
    modes = _modes(sc, run)
    files = [_static_figure(sc, run, modes, figures, folder / "trajectories.png")]
    animation, note = None, "skipped (--no-animation)"
    if not args.no_animation:
        frames = args.frames or (8 if args.quick else 60)
        animation, note = _animation(sc, run, modes, frames, folder / "trajectories.gif")
        if animation is None:
            print(note)
        else:
            files.append(animation)
    np.savez_compressed(
        folder / "trajectory.npz",
        positions=run.positions,
        samples=run.target.samples,
        beta0=run.target.weights,
        coverage=run.coverage,
        alphas=run.alphas,
    )
    return {
        **figures,
        "ticks": run.ticks,
        "run_seconds": run.wall_seconds,
        "scenario": scenario_summary(sc),
        "animation": animation,
        "animation_note": note,
        "figures": files,
        "arrays": "trajectory.npz",
    }


def _summary(r: dict[str, Any]) -> str:
    return (
        f"trajectories: {r['ticks']} steps, coverage {r['coverage_progress']:.4f}, W2 {r['w2']:.4f} "
        f"(static {r['w2_static']:.4f}); animation: {r['animation'] or r['animation_note']}"
    )


def main(argv: Sequence[str] | None = None) -> int:
    """``rd2oc-swarm experiment trajectories``; returns the exit code."""
    return run_experiment(NAME, argv, add_arguments, compute, _summary, __doc__.splitlines()[0])
