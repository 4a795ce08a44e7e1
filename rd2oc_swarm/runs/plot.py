"""Figures drawn from a run's arrays: the paper's Fig. 1 view.

matplotlib is imported here only, with the non-interactive Agg backend, so
nothing else in the package (the agent processes in particular) pays for it.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _surface_mesh(manifold: dict[str, Any], n: int = 40) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    if manifold["kind"] == "ellipsoid":
        a, b, c = manifold["axes"]
    else:
        a = b = c = manifold["radius"]
    u, w = np.meshgrid(np.linspace(0, 2 * np.pi, n), np.linspace(0, np.pi, n // 2))
    return a * np.cos(u) * np.sin(w), b * np.sin(u) * np.sin(w), c * np.cos(w)


def plot_trajectories(arrays: dict[str, np.ndarray], metrics: dict[str, Any], path: str | Path) -> Path:
    """Draw the surface, the target samples, the start crosses and every trajectory.

    Parameters
    ----------
    arrays : dict
        ``positions`` (steps + 1, agents, n) and ``samples`` (N, n).
    metrics : dict
        Needs ``manifold`` (the scenario's manifold spec); ``scenario``,
        ``coverage_progress``, ``w2`` and ``w2_static`` go in the title.
    path : path
        The PNG to write.
    """
    plt = _pyplot()
    positions = np.asarray(arrays["positions"])
    samples = np.asarray(arrays["samples"])
    manifold = metrics["manifold"]
    flat = manifold["kind"] == "euclidean"
    fig = plt.figure(figsize=(7.5, 6.5), dpi=130)
    ax = fig.add_subplot(111) if flat else fig.add_subplot(111, projection="3d")
    if not flat:
        X, Y, Z = _surface_mesh(manifold)
        ax.plot_wireframe(X, Y, Z, color="0.8", linewidth=0.3, rstride=1, cstride=1)
    coords = (lambda p: (p[..., 0], p[..., 1])) if flat else (lambda p: (p[..., 0], p[..., 1], p[..., 2]))
    depth = {} if flat else {"depthshade": False}
    ax.scatter(*coords(samples), s=3, color="tab:blue", alpha=0.5, label="target samples", **depth)
    colours = plt.cm.tab10(np.linspace(0, 1, max(positions.shape[1], 2)))
    for i in range(positions.shape[1]):
        ax.plot(*coords(positions[:, i]), color=colours[i % len(colours)], linewidth=0.9)
    ax.scatter(*coords(positions[0]), marker="x", s=40, color="black", label="start")
    ax.scatter(*coords(positions[-1]), marker="o", s=14, color="tab:red", label="end")
    if flat:
        ax.set_aspect("equal")
        ax.set_xlabel("x")
        ax.set_ylabel("y")
    else:
        ax.set_box_aspect(np.ptp(np.concatenate([samples, positions.reshape(-1, 3)]), axis=0))
        ax.set_xlabel("x")
        ax.set_ylabel("y")
        ax.set_zlabel("z")
    title = f"R-D²OC: {metrics.get('scenario', '')} — {positions.shape[1]} agents, {positions.shape[0] - 1} steps"
    figures = [
        f"{label} {metrics[key]:.3g}"
        for key, label in (("coverage_progress", "coverage"), ("w2", "W2"), ("w2_static", "W2 static"))
        if isinstance(metrics.get(key), (int, float))
    ]
    ax.set_title(title + ("\n" + ", ".join(figures) if figures else ""), fontsize=9)
    ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path)
    plt.close(fig)
    return path
