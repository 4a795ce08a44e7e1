"""Target distributions as weighted reference samples on a manifold.

A :class:`Target` is what D2OC covers: samples ``q_j`` on the manifold with
initial weights ``beta0_j`` summing to 1. This module builds them (area-uniform,
wrapped Gaussian mixtures), and reads and writes them as ``.npy`` or ``.csv``.
"""

from __future__ import annotations

import csv
import io
import math
import os
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .._arrays import as_float_array, check_shape
from ..errors import ShapeError, TargetFileError
from ..manifolds.base import Manifold

#: Tolerance on ``|sum(weights) - 1|`` accepted by :class:`Target`.
WEIGHT_SUM_TOL = 1e-9

#: Default distance off the manifold accepted by :func:`load_target` (length units).
LOAD_ATOL = 1e-6


@dataclass(frozen=True, eq=False)
class Target:
    """Reference samples and their initial weights.

    Parameters
    ----------
    samples : array_like, shape=[N, n]
        Points on the manifold, finite; ``N >= 1``.
    weights : array_like, shape=[N]
        ``beta0``: finite, >= 0, summing to 1 within ``WEIGHT_SUM_TOL``
        (stored rescaled to sum to 1 to round-off).
    name : str
    description : str
    manifold : Manifold or None
        When given, ``samples`` are checked to lie on it
        (:meth:`Manifold.check_point` with its default tolerance).

    Attributes
    ----------
    samples : ndarray, shape=[N, n]
        Read-only.
    weights : ndarray, shape=[N]
        Read-only.
    """

    samples: np.ndarray
    weights: np.ndarray
    name: str = "target"
    description: str = ""
    manifold: Manifold | None = field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        samples = as_float_array(self.samples, "samples")
        if samples.ndim != 2 or samples.shape[0] == 0:
            raise ShapeError(f"samples: expected shape (N, n) with N >= 1, got {samples.shape}")
        if self.manifold is not None:
            samples = self.manifold.check_point(samples, "samples")
        weights = check_shape(as_float_array(self.weights, "weights"), (samples.shape[0],), "weights")
        if np.any(weights < 0):
            bad = int(np.flatnonzero(weights < 0)[0])
            raise ValueError(f"weights: expected weights >= 0, got {float(weights[bad])!r} at index {bad}")
        total = float(weights.sum())
        if abs(total - 1.0) > WEIGHT_SUM_TOL:
            raise ValueError(f"weights: expected weights summing to 1 (within {WEIGHT_SUM_TOL:g}), got sum {total!r}")
        if not isinstance(self.name, str) or not isinstance(self.description, str):
            raise TypeError("name, description: expected strings")
        samples = samples.copy()
        weights = weights / total
        samples.flags.writeable = False
        weights.flags.writeable = False
        object.__setattr__(self, "samples", samples)
        object.__setattr__(self, "weights", weights)

    @property
    def n_samples(self) -> int:
        """``N``."""
        return int(self.samples.shape[0])

    @property
    def beta0(self) -> np.ndarray:
        """The initial weights (the same array as :attr:`weights`), shape=[N]."""
        return self.weights


def _check_count(n: object, name: str = "n") -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1:
        raise ValueError(f"{name}: expected a positive integer, got {n!r}")
    return int(n)


def uniform_target(manifold: Manifold, n: int, rng: np.random.Generator, name: str = "uniform") -> Target:
    """``n`` area-uniform samples (:meth:`Manifold.random_uniform`), equal weights ``1/n``.

    Parameters
    ----------
    manifold : Manifold
    n : int
        Number of samples, >= 1.
    rng : numpy.random.Generator

    Returns
    -------
    Target
    """
    n = _check_count(n)
    samples = manifold.random_uniform(n, rng)
    return Target(samples, np.full(n, 1.0 / n), name, f"{n} area-uniform samples on {manifold!r}", manifold)


def _largest_remainder(weights: np.ndarray, n: int) -> np.ndarray:
    """Integer counts summing to ``n``, proportional to ``weights`` (Hamilton's method)."""
    exact = weights / weights.sum() * n
    counts = np.floor(exact).astype(np.int64)
    short = n - int(counts.sum())
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[:short]] += 1
    return counts


def wrapped_gaussian_mixture(
    manifold: Manifold,
    centres: object,
    sigmas: object,
    rng: np.random.Generator,
    *,
    counts: object | None = None,
    weights: object | None = None,
    n: int | None = None,
    name: str = "wrapped-gaussian-mixture",
) -> Target:
    """Samples of a mixture of wrapped (tangent-space) Gaussians, equal weights.

    Component ``k`` draws ``z ~ N(0, sigma_k^2 I_d)`` in the orthonormal basis
    ``e`` of ``T_{c_k}M`` given by :meth:`Manifold.tangent_basis`, and maps
    it to ``Exp_{c_k}(sum_i z_i e_i)``: the push-forward of the isotropic
    tangent Gaussian by the exponential map (a Gaussian in geodesic normal
    coordinates around ``c_k``). Nothing is truncated: on a compact surface a
    long tangent vector wraps around. Every sample gets weight ``1/N``, so the
    samples' density is the mixture's.

    Parameters
    ----------
    manifold : Manifold
    centres : array_like, shape=[K, n]
        Component centres, on the manifold.
    sigmas : array_like, shape=[K]
        Standard deviations in length units, > 0.
    rng : numpy.random.Generator
    counts : array_like of int, shape=[K], optional
        Exact number of samples per component (>= 0, at least one sample in
        all). Give either ``counts``, or ``weights`` and ``n``.
    weights : array_like, shape=[K], optional
        Mixture weights (>= 0, not all 0); the ``n`` samples are split by
        largest-remainder rounding of ``n * weights / sum(weights)``, so the
        counts are deterministic.
    n : int, optional
        Total number of samples, with ``weights``.
    name : str

    Returns
    -------
    Target
        Samples ordered by component.
    """
    c = manifold.check_point(centres, "centres")
    if c.ndim != 2:
        raise ShapeError(f"centres: expected shape (K, {manifold.ambient_dim}), got {c.shape}")
    k = c.shape[0]
    s = check_shape(as_float_array(sigmas, "sigmas"), (k,), "sigmas")
    if np.any(s <= 0):
        raise ValueError(f"sigmas: expected standard deviations > 0, got {s.tolist()}")
    if (counts is None) == (weights is None):
        raise ValueError("counts, weights: give exactly one of counts (per component) or weights (with n)")
    if counts is not None:
        if n is not None:
            raise ValueError("n: give n only with weights (counts already fix the total)")
        cnt = np.asarray(counts)
        check_shape(cnt, (k,), "counts")
        if cnt.dtype.kind not in "iu" or np.any(cnt < 0) or cnt.sum() < 1:
            raise ValueError(f"counts: expected non-negative integers with a positive sum, got {cnt.tolist()}")
        cnt = cnt.astype(np.int64)
    else:
        total = _check_count(n)
        w = check_shape(as_float_array(weights, "weights"), (k,), "weights")
        if np.any(w < 0) or w.sum() <= 0:
            raise ValueError(f"weights: expected non-negative mixture weights with a positive sum, got {w.tolist()}")
        cnt = _largest_remainder(w, total)
    basis = manifold.tangent_basis(c)  # (K, d, n)
    parts = []
    for j in range(k):
        if cnt[j] == 0:
            continue
        z = rng.normal(0.0, s[j], size=(int(cnt[j]), manifold.dim))
        v = z @ basis[j]
        parts.append(manifold.exp(np.broadcast_to(c[j], v.shape), v, check=False))
    samples = np.concatenate(parts, axis=0)
    total = samples.shape[0]
    desc = f"{total} samples of {k} wrapped Gaussians on {manifold!r} (counts {cnt.tolist()}, sigmas {s.tolist()})"
    return Target(samples, np.full(total, 1.0 / total), name, desc, manifold)


# -------------------------------------------------------------------- files
def _coordinate_names(n: int) -> list[str]:
    return ["x", "y", "z"][:n] if n <= 3 else [f"x{i}" for i in range(n)]


def _is_number(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _read_csv(path: Path, n: int) -> np.ndarray:
    """Rows of a CSV as a float array of n or n + 1 columns (header optional)."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise TargetFileError(f"{path}: cannot read ({exc})") from None
    rows = [
        (line_no, row)
        for line_no, row in enumerate(csv.reader(io.StringIO(text)), start=1)
        if any(t.strip() for t in row)
    ]
    if not rows:
        raise TargetFileError(f"{path}: no samples (empty file)")
    names = _coordinate_names(n)
    order = None
    first_line, first = rows[0]
    if not all(_is_number(t) for t in first):
        header = [t.strip().lower() for t in first]
        allowed = (sorted(names), sorted(names + ["weight"]))
        if sorted(header) not in allowed:
            raise TargetFileError(
                f"{path}: line {first_line}: header {first} is not the columns {','.join(names)}[,weight] (in any order)"
            )
        order = [header.index(c) for c in names + (["weight"] if "weight" in header else [])]
        rows = rows[1:]
        if not rows:
            raise TargetFileError(f"{path}: no samples (header only)")
    width = len(order) if order is not None else len(rows[0][1])
    data = np.empty((len(rows), width))
    for r, (line_no, row) in enumerate(rows):
        if len(row) != width:
            raise TargetFileError(f"{path}: row {r} (line {line_no}): {len(row)} columns, expected {width}")
        try:
            values = [float(t) for t in row]
        except ValueError:
            raise TargetFileError(f"{path}: row {r} (line {line_no}): not a number in {row}") from None
        data[r] = values if order is None else [values[i] for i in order]
    return data


def _read_npy(path: Path) -> np.ndarray:
    try:
        arr = np.load(path, allow_pickle=False)
    except (OSError, ValueError, EOFError) as exc:
        raise TargetFileError(f"{path}: cannot read as .npy ({exc})") from None
    if arr.dtype.kind not in "fiu":
        raise TargetFileError(f"{path}: expected a numeric array, got dtype {arr.dtype}")
    if arr.ndim != 2:
        raise TargetFileError(f"{path}: expected a 2-D array (N, n) or (N, n + 1), got shape {arr.shape}")
    if arr.shape[0] == 0:
        raise TargetFileError(f"{path}: no samples (empty array)")
    return arr.astype(np.float64)


def load_target(
    path: str | os.PathLike, manifold: Manifold, atol: float = LOAD_ATOL, name: str | None = None
) -> Target:
    """Read target samples from ``.npy`` or ``.csv``.

    ``.npy``: a numeric array of shape ``(N, n)``, or ``(N, n + 1)`` with the
    weights in the last column (``n = manifold.ambient_dim``). ``.csv``: one
    sample a row, columns ``x,y,z[,weight]`` (``x,y`` in 2-D, ``x0..`` above
    3-D); a header naming them (any order) is optional.

    Each point is checked against the manifold by its distance to
    ``manifold.project(point)``: farther than ``atol`` is an error; within
    it the projected point is used. Missing weights mean equal weights;
    weights are normalized to sum to 1.

    Parameters
    ----------
    path : str or os.PathLike
    manifold : Manifold
    atol : float
        Distance off the manifold accepted, in length units.
    name : str, optional
        Defaults to the file's stem.

    Returns
    -------
    Target

    Raises
    ------
    TargetFileError
        Unreadable or empty file, unknown suffix, wrong column count,
        NaN or infinity (naming the row), a point off the manifold by more
        than ``atol`` (naming the row and the distance), negative or all-zero
        weights.
    """
    path = Path(path)
    n = manifold.ambient_dim
    suffix = path.suffix.lower()
    if suffix == ".npy":
        data = _read_npy(path)
    elif suffix == ".csv":
        data = _read_csv(path, n)
    else:
        raise TargetFileError(f"{path}: unknown target format {path.suffix!r} (expected .npy or .csv)")
    if data.shape[1] not in (n, n + 1):
        raise TargetFileError(f"{path}: {data.shape[1]} columns, expected {n} (points) or {n + 1} (points and weight)")
    bad_rows = np.flatnonzero(~np.all(np.isfinite(data), axis=1))
    if bad_rows.size:
        r = int(bad_rows[0])
        raise TargetFileError(f"{path}: row {r}: NaN or infinity in {data[r].tolist()}")
    points = data[:, :n]
    try:
        projected = manifold.project(points)
    except ValueError as exc:
        raise TargetFileError(f"{path}: a point has no projection onto {manifold!r} ({exc})") from None
    off = np.linalg.norm(points - projected, axis=1)
    if np.any(off > atol):
        r = int(np.flatnonzero(off > atol)[0])
        raise TargetFileError(
            f"{path}: row {r}: point {points[r].tolist()} is {off[r]:.3g} off {manifold!r} (tolerance {atol:g})"
        )
    if data.shape[1] == n + 1:
        weights = data[:, n]
        if np.any(weights < 0):
            r = int(np.flatnonzero(weights < 0)[0])
            raise TargetFileError(f"{path}: row {r}: negative weight {weights[r]!r}")
        total = float(weights.sum())
        if total <= 0 or not math.isfinite(total):
            raise TargetFileError(f"{path}: weights sum to {total!r}; expected a positive finite sum")
        weights = weights / total
    else:
        weights = np.full(points.shape[0], 1.0 / points.shape[0])
    return Target(projected, weights, path.stem if name is None else name, f"loaded from {path}", manifold)


def save_target(path: str | os.PathLike, target: Target) -> None:
    """Write ``target`` as ``.npy`` (points and weight columns) or ``.csv`` (with a header).

    The file is written to a temporary file in the same folder and moved into
    place with :func:`os.replace`, so readers never see a partial file.
    Floats are written with 17 significant digits: :func:`load_target` reads
    back the same samples and weights.

    Parameters
    ----------
    path : str or os.PathLike
        Ending in ``.npy`` or ``.csv``.
    target : Target
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix not in (".npy", ".csv"):
        raise TargetFileError(f"{path}: unknown target format {path.suffix!r} (expected .npy or .csv)")
    table = np.column_stack([target.samples, target.weights])
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as fh:
            if suffix == ".npy":
                np.save(fh, table)
            else:
                header = ",".join(_coordinate_names(target.samples.shape[1]) + ["weight"])
                np.savetxt(fh, table, delimiter=",", fmt="%.17g", header=header, comments="")
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise
