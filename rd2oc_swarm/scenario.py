"""Scenarios: everything that defines one run, from a name or a TOML file.

A scenario is a plain nested mapping (the TOML file's layout) validated into
a frozen :class:`Scenario`. Named scenarios are written in the same form, so
they go through the same checks as a user's file. Every field, its unit and
its default are documented in ``docs/scenarios.md``.
"""

from __future__ import annotations

import copy
import math
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .control.rd2oc import ALPHA_CONVENTIONS, DEFAULT_ALPHA_CONVENTION
from .errors import ConfigError

#: The named scenarios. ``paper`` mirrors the paper's Section VI: a triaxial
#: ellipsoid, agents starting tightly clustered, a multi-modal target.
SCENARIOS: dict[str, dict[str, Any]] = {
    "paper": {
        "description": "Paper Sec. VI: 3-D ellipsoid (3, 2, 1.5), 8 agents from a tight cluster, 4-mode target",
        "seed": 0,
        "manifold": {"kind": "ellipsoid", "axes": [3.0, 2.0, 1.5]},
        "target": {
            "kind": "mixture",
            "samples": 800,
            "centres": [[1.0, 1.0, 1.0], [-1.0, 1.0, -0.6], [0.3, -1.0, 0.8], [-1.0, -0.8, -0.6]],
            "sigmas": [0.35, 0.3, 0.3, 0.35],
        },
        "agents": {"count": 8, "start": [3.0, 0.0, 0.0], "spread": 0.2, "capacity": 2400, "alpha_convention": "agent"},
        "control": {"dt": 0.1, "horizon": 10, "w_f": 3000.0},
        "comm": {"range": 1.5},
    },
    "sphere": {
        "description": "Unit sphere, 6 agents from a tight cluster, 3-mode target",
        "seed": 0,
        "manifold": {"kind": "sphere", "radius": 1.0},
        "target": {
            "kind": "mixture",
            "samples": 600,
            "centres": [[1.0, 0.0, 0.3], [-0.5, 0.8, -0.2], [0.0, -0.7, -0.7]],
            "sigmas": [0.2, 0.2, 0.25],
        },
        "agents": {"count": 6, "start": [0.0, 0.0, 1.0], "spread": 0.1, "capacity": 1800, "alpha_convention": "agent"},
        "control": {"dt": 0.1, "horizon": 10, "w_f": 2000.0},
        "comm": {"range": 0.6},
    },
    "flat": {
        "description": "Euclidean D2OC in the plane: the flat special case",
        "seed": 0,
        "manifold": {"kind": "euclidean", "dim": 2},
        "target": {
            "kind": "mixture",
            "samples": 600,
            "centres": [[2.0, 2.0], [-2.0, 1.0], [0.0, -2.0]],
            "sigmas": [0.5, 0.5, 0.6],
        },
        "agents": {"count": 6, "start": [0.0, 0.0], "spread": 0.2, "capacity": 1800, "alpha_convention": "agent"},
        "control": {"dt": 0.1, "horizon": 10, "w_f": 2000.0},
        "comm": {"range": 2.0},
    },
}

DEFAULT_SCENARIO = "paper"

_DEFAULTS: dict[str, Any] = {
    "name": None,
    "description": "",
    "seed": 0,
    "manifold": {},
    "target": {"kind": "uniform", "samples": 500},
    "agents": {"count": 4, "spread": 0.05, "capacity": 200, "alpha_convention": DEFAULT_ALPHA_CONVENTION},
    "control": {"dt": 0.1, "horizon": 10, "w_f": 20.0},
    "comm": {"range": 1.0},
    "run": {},
}

_KEYS: dict[str, tuple[str, ...]] = {
    "": ("name", "description", "seed", "manifold", "target", "agents", "control", "comm", "run"),
    "manifold": ("kind", "axes", "radius", "dim"),
    "target": ("kind", "samples", "centres", "sigmas", "weights", "path"),
    "agents": ("count", "start", "spread", "capacity", "alpha_convention", "capacities"),
    "control": ("dt", "horizon", "w_f"),
    "comm": ("range",),
    "run": ("steps",),
}


@dataclass(frozen=True)
class Scenario:
    """One run's definition. Lengths are in the manifold's units, times in seconds.

    Attributes
    ----------
    name, description : str
    seed : int
        Seeds the target sampling and the start cluster.
    manifold : dict
        ``{"kind": "ellipsoid", "axes": (a, b, c)}``, ``{"kind": "sphere",
        "radius": r}`` or ``{"kind": "euclidean", "dim": d}``.
    target : dict
        ``kind`` ``mixture`` (``samples``, ``centres``, ``sigmas``, optional
        ``weights``), ``uniform`` (``samples``) or ``file`` (``path``).
    agents : int
        Team size ``n``.
    start : tuple of float
        Ambient point, projected onto the manifold: the start cluster's centre.
    spread : float
        Standard deviation of the start cluster in the tangent plane.
    capacities : tuple of int
        ``M_i``: control steps each agent can run.
    alpha_convention : str
        ``team`` (``alpha = 1 / sum M_i``) or ``agent`` (``alpha_i = 1 / M_i``).
    dt : float
        Control interval, s.
    horizon : int
        LQR horizon ``T`` in steps.
    w_f : float
        Terminal weight of the LQR.
    comm_range : float
        Communication range, geodesic distance on the manifold.
    steps : int
        Ticks to run (default: the largest capacity).
    """

    name: str
    description: str
    seed: int
    manifold: dict
    target: dict
    agents: int
    start: tuple
    spread: float
    capacities: tuple
    alpha_convention: str
    dt: float
    horizon: int
    w_f: float
    comm_range: float
    steps: int
    source: dict = field(repr=False, compare=False, default_factory=dict)

    def build_manifold(self):
        """The :class:`~rd2oc_swarm.manifolds.Manifold` this scenario runs on."""
        from . import manifolds

        kind = self.manifold["kind"]
        if kind == "ellipsoid":
            return manifolds.Ellipsoid(*self.manifold["axes"])
        if kind == "sphere":
            return manifolds.Sphere(self.manifold["radius"])
        return manifolds.Euclidean(self.manifold["dim"])

    def with_overrides(self, **changes: Any) -> Scenario:
        """A new scenario with some fields replaced, validated again.

        Accepted names: ``agents``, ``samples``, ``steps``, ``seed``.
        """
        raw = copy.deepcopy(self.source)
        for key, value in changes.items():
            if value is None:
                continue
            if key == "agents":
                raw.setdefault("agents", {})["count"] = value
                raw["agents"].pop("capacities", None)
            elif key == "samples":
                raw.setdefault("target", {})["samples"] = value
            elif key == "steps":
                raw.setdefault("run", {})["steps"] = value
            elif key == "seed":
                raw["seed"] = value
            else:
                raise ConfigError(f"override: unknown field {key!r}")
        return parse_scenario(raw, origin=f"{self.name} with overrides")


def named_scenario(name: str) -> Scenario:
    """One of :data:`SCENARIOS`, validated.

    Raises
    ------
    ConfigError
        For an unknown name (the message lists the known ones).
    """
    if name not in SCENARIOS:
        raise ConfigError(f"scenario: unknown name {name!r}; known: {', '.join(sorted(SCENARIOS))}")
    raw = copy.deepcopy(SCENARIOS[name])
    raw.setdefault("name", name)
    return parse_scenario(raw, origin=f"scenario {name!r}")


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a TOML scenario file.

    Relative target ``path`` entries are resolved against the file's folder.

    Raises
    ------
    ConfigError
        If the file is missing, is not valid TOML, or any field is invalid.
    """
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"config: file not found: {path}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"config: cannot read {path}: {exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config: {path} is not valid TOML: {exc}") from None
    raw.setdefault("name", path.stem)
    target = raw.get("target")
    if isinstance(target, dict) and isinstance(target.get("path"), str):
        target["path"] = str((path.parent / target["path"]).resolve())
    return parse_scenario(raw, origin=str(path))


def parse_scenario(raw: Mapping[str, Any], origin: str = "config") -> Scenario:
    """Validate a nested mapping (TOML layout) into a :class:`Scenario`.

    Raises
    ------
    ConfigError
        Naming the first invalid or unknown field, e.g. ``control.dt``.
    """
    if not isinstance(raw, Mapping):
        raise ConfigError(f"{origin}: expected a table of sections, got {type(raw).__name__}")
    _check_keys(raw, "", origin)
    for section in ("manifold", "target", "agents", "control", "comm", "run"):
        if section in raw and not isinstance(raw[section], Mapping):
            raise ConfigError(f"{origin}: [{section}] must be a table, got {type(raw[section]).__name__}")
        _check_keys(raw.get(section, {}), section, origin)

    def get(section: str, key: str) -> Any:
        table = raw.get(section, {}) if section else raw
        default = _DEFAULTS[section].get(key) if section else _DEFAULTS.get(key)
        return table.get(key, default)

    manifold = _parse_manifold(raw.get("manifold", {}), origin)
    n_amb = 3 if manifold["kind"] != "euclidean" else manifold["dim"]
    target = _parse_target(raw.get("target", _DEFAULTS["target"]), n_amb, origin)

    agents = _int(get("agents", "count"), "agents.count", origin, minimum=1)
    start = get("agents", "start")
    if start is None:
        start = [1.0] + [0.0] * (n_amb - 1) if manifold["kind"] != "euclidean" else [0.0] * n_amb
    start = _vector(start, n_amb, "agents.start", origin)
    if manifold["kind"] != "euclidean" and not np.any(start):
        raise ConfigError(f"{origin}: agents.start: the origin has no projection onto the surface")
    spread = _float(get("agents", "spread"), "agents.spread", origin, minimum=0.0)
    capacities = get("agents", "capacities")
    if capacities is None:
        cap = _int(get("agents", "capacity"), "agents.capacity", origin, minimum=1)
        capacities = (cap,) * agents
    else:
        if not isinstance(capacities, list) or len(capacities) != agents:
            raise ConfigError(f"{origin}: agents.capacities: expected a list of {agents} positive integers")
        capacities = tuple(_int(c, f"agents.capacities[{i}]", origin, minimum=1) for i, c in enumerate(capacities))
    convention = get("agents", "alpha_convention")
    if convention not in ALPHA_CONVENTIONS:
        raise ConfigError(
            f"{origin}: agents.alpha_convention: expected one of {', '.join(ALPHA_CONVENTIONS)}, got {convention!r}"
        )
    dt = _float(get("control", "dt"), "control.dt", origin, minimum=0.0, strict=True)
    horizon = _int(get("control", "horizon"), "control.horizon", origin, minimum=1)
    w_f = _float(get("control", "w_f"), "control.w_f", origin, minimum=0.0)
    comm_range = _float(get("comm", "range"), "comm.range", origin, minimum=0.0)
    steps = get("run", "steps")
    steps = max(capacities) if steps is None else _int(steps, "run.steps", origin, minimum=1)
    seed = _int(raw.get("seed", 0), "seed", origin, minimum=0)
    name = raw.get("name") or "custom"
    if not isinstance(name, str):
        raise ConfigError(f"{origin}: name: expected a string, got {type(name).__name__}")
    description = raw.get("description", "")
    if not isinstance(description, str):
        raise ConfigError(f"{origin}: description: expected a string, got {type(description).__name__}")
    return Scenario(
        name=name,
        description=description,
        seed=seed,
        manifold=manifold,
        target=target,
        agents=agents,
        start=tuple(start.tolist()),
        spread=spread,
        capacities=capacities,
        alpha_convention=convention,
        dt=dt,
        horizon=horizon,
        w_f=w_f,
        comm_range=comm_range,
        steps=steps,
        source=copy.deepcopy(dict(raw)),
    )


# --------------------------------------------------------------- field checks
def _check_keys(table: Mapping[str, Any], section: str, origin: str) -> None:
    allowed = _KEYS[section]
    for key in table:
        if key not in allowed:
            where = f"{section}.{key}" if section else key
            raise ConfigError(f"{origin}: unknown key {where!r}; expected one of {', '.join(allowed)}")


def _parse_manifold(table: Mapping[str, Any], origin: str) -> dict:
    kind = table.get("kind")
    if kind == "ellipsoid":
        axes = table.get("axes")
        if not isinstance(axes, list) or len(axes) != 3:
            raise ConfigError(f"{origin}: manifold.axes: expected three positive numbers [a, b, c], got {axes!r}")
        axes = tuple(_float(a, f"manifold.axes[{i}]", origin, minimum=0.0, strict=True) for i, a in enumerate(axes))
        return {"kind": kind, "axes": axes}
    if kind == "sphere":
        return {
            "kind": kind,
            "radius": _float(table.get("radius", 1.0), "manifold.radius", origin, minimum=0.0, strict=True),
        }
    if kind == "euclidean":
        return {"kind": kind, "dim": _int(table.get("dim", 2), "manifold.dim", origin, minimum=1)}
    raise ConfigError(f"{origin}: manifold.kind: expected ellipsoid, sphere or euclidean, got {kind!r}")


def _parse_target(table: Mapping[str, Any], n_amb: int, origin: str) -> dict:
    kind = table.get("kind", "uniform")
    if kind == "file":
        path = table.get("path")
        if not isinstance(path, str) or not path:
            raise ConfigError(f"{origin}: target.path: expected a file name for kind = 'file', got {path!r}")
        return {"kind": kind, "path": path}
    samples = _int(table.get("samples", 500), "target.samples", origin, minimum=1)
    if kind == "uniform":
        return {"kind": kind, "samples": samples}
    if kind != "mixture":
        raise ConfigError(f"{origin}: target.kind: expected mixture, uniform or file, got {kind!r}")
    centres = table.get("centres")
    if not isinstance(centres, list) or not centres:
        raise ConfigError(f"{origin}: target.centres: expected a non-empty list of points, got {centres!r}")
    centres = [tuple(_vector(c, n_amb, f"target.centres[{i}]", origin).tolist()) for i, c in enumerate(centres)]
    sigmas = table.get("sigmas")
    if not isinstance(sigmas, list) or len(sigmas) != len(centres):
        raise ConfigError(f"{origin}: target.sigmas: expected {len(centres)} positive numbers, one per centre")
    sigmas = tuple(_float(s, f"target.sigmas[{i}]", origin, minimum=0.0, strict=True) for i, s in enumerate(sigmas))
    weights = table.get("weights")
    if weights is None:
        weights = (1.0 / len(centres),) * len(centres)
    else:
        if not isinstance(weights, list) or len(weights) != len(centres):
            raise ConfigError(f"{origin}: target.weights: expected {len(centres)} non-negative numbers")
        weights = tuple(_float(w, f"target.weights[{i}]", origin, minimum=0.0) for i, w in enumerate(weights))
        if sum(weights) <= 0:
            raise ConfigError(f"{origin}: target.weights: not all zero")
    return {"kind": kind, "samples": samples, "centres": tuple(centres), "sigmas": sigmas, "weights": weights}


def _float(value: Any, name: str, origin: str, minimum: float | None = None, strict: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ConfigError(f"{origin}: {name}: expected a finite number, got {value!r}")
    if minimum is not None and (value <= minimum if strict else value < minimum):
        rel = ">" if strict else ">="
        raise ConfigError(f"{origin}: {name}: expected a number {rel} {minimum:g}, got {value!r}")
    return float(value)


def _int(value: Any, name: str, origin: str, minimum: int | None = None) -> int:
    if isinstance(value, bool) or not isinstance(value, int):
        raise ConfigError(f"{origin}: {name}: expected an integer, got {value!r}")
    if minimum is not None and value < minimum:
        raise ConfigError(f"{origin}: {name}: expected an integer >= {minimum}, got {value!r}")
    return value


def _vector(value: Any, n: int, name: str, origin: str) -> np.ndarray:
    if not isinstance(value, (list, tuple)) or len(value) != n:
        raise ConfigError(f"{origin}: {name}: expected a list of {n} numbers, got {value!r}")
    return np.array([_float(v, f"{name}[{i}]", origin) for i, v in enumerate(value)])
