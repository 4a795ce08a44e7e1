"""Run folders: what a run writes, and reading it back.

A run folder holds

- ``metrics.json``: the run's figures and its scenario;
- ``trajectory.npz``: ``positions`` and ``velocities`` (steps + 1, agents, n),
  ``controls`` (steps, agents, n), ``samples`` (N, n), ``beta0`` (N,),
  ``final_weights`` (N,), ``coverage`` (steps + 1,);
- ``trajectories.png``: the paper's Fig. 1 view.

:func:`write_run` builds the folder under a temporary name beside the
destination and renames it into place at the end, so an interrupted or failed
run leaves nothing half-written at ``--out``.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError

METRICS = "metrics.json"
TRAJECTORY = "trajectory.npz"
FIGURE = "trajectories.png"


def check_out_dir(out: str | Path) -> Path:
    """Validate ``--out`` before a run starts: it must not exist, or be an empty folder.

    Raises
    ------
    ConfigError
        If ``out`` is a file, a non-empty folder, or its parent cannot be created.
    """
    out = Path(out)
    if out.exists():
        if not out.is_dir():
            raise ConfigError(f"--out: {out} exists and is not a folder")
        if any(out.iterdir()):
            raise ConfigError(f"--out: {out} exists and is not empty; choose a new folder")
    for parent in out.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ConfigError(f"--out: cannot create {out}: {parent} is not a folder")
            break
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        os.rmdir(tempfile.mkdtemp(prefix=f".{out.name}.probe-", dir=out.parent))  # can a folder be made there?
    except OSError as exc:
        raise ConfigError(f"--out: cannot create {out}: {exc.strerror or exc}") from None
    return out


def write_json(path: Path, obj: Any) -> None:
    """Write ``obj`` as JSON atomically (temporary file, then rename)."""
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(obj, indent=2, sort_keys=True, default=_jsonable) + "\n", encoding="utf-8")
    os.replace(tmp, path)


def write_run(out: str | Path, metrics: dict[str, Any], arrays: dict[str, np.ndarray], figure: bool = True) -> Path:
    """Write a complete run folder at ``out`` (see the module docstring).

    Parameters
    ----------
    out : path
        Must not exist, or be empty (:func:`check_out_dir`).
    metrics : dict
        JSON-serializable figures; numpy scalars and arrays are converted.
    arrays : dict of ndarray
        Saved in ``trajectory.npz``.
    figure : bool
        Also draw ``trajectories.png``.
    """
    out = check_out_dir(out)
    staging = Path(tempfile.mkdtemp(prefix=f".{out.name}.partial-", dir=out.parent))
    try:
        np.savez_compressed(staging / TRAJECTORY, **arrays)
        write_json(staging / METRICS, metrics)
        if figure:
            from .plot import plot_trajectories

            plot_trajectories(arrays, metrics, staging / FIGURE)
        if out.exists():
            out.rmdir()
        os.replace(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        raise
    return out


def load_run(run_dir: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """Read a run folder's ``metrics.json`` and ``trajectory.npz``.

    Raises
    ------
    ConfigError
        If the folder or its files are missing or unreadable.
    """
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise ConfigError(f"run folder not found: {run_dir}")
    try:
        metrics = json.loads((run_dir / METRICS).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{run_dir}: no {METRICS}") from None
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{run_dir / METRICS}: unreadable: {exc}") from None
    try:
        with np.load(run_dir / TRAJECTORY) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise ConfigError(f"{run_dir}: no {TRAJECTORY}") from None
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{run_dir / TRAJECTORY}: unreadable: {exc}") from None
    return metrics, arrays


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, tuple):
        return list(obj)
    raise TypeError(f"not JSON serializable: {type(obj).__name__}")
