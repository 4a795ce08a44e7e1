"""The distributed swarm's run journal: appended every tick, read back even when cut short.

The world writes ``ticks.msgpack`` in its run folder: a stream of msgpack
maps, one per record, each written whole and flushed before the next tick
starts, so a crash (even SIGKILL) loses at most the tick in flight:

- a ``header`` record first: the scenario (``Scenario.source``), the target
  samples and weights, the mode, the swarm name, the run's id;
- one ``tick`` record per tick ``k``: the ids present, their ``x_k`` and
  ``v_k``, the ``u_k`` applied (``None`` on the final tick), who missed, who
  heard whom, joins and leaves, the coverage progress after tick ``k``'s
  consumption and the entries of the team belief that changed, and each
  control's delta and report (``controls``: what a world resumed from the
  journal needs, :mod:`world.resume`);
- an ``end`` record when the world ends the run (``complete`` False when it
  ended early; :meth:`JournalWriter.resume` goes on from before such a one).

Arrays travel as ``{"dtype", "shape", "data"}`` maps (little-endian float64
or int64), as on the wire. A truncated last record (the tick in flight when
the process died) is ignored; a corrupt record ends the journal there.

:func:`assemble` turns a journal into the arrays of ``trajectory.npz`` (the
same names as :func:`rd2oc_swarm.sim.run_arrays`, plus ``ids`` and
``present``) and :func:`finalize` writes ``metrics.json``,
``trajectory.npz`` and ``trajectories.png`` from it; :func:`load_any` reads a
finished run folder or, when those files are missing, rebuilds them in memory
from the journal, so ``rd2oc-swarm plot`` works on a run cut short.
"""

from __future__ import annotations

import fcntl
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, BinaryIO

import msgpack
import numpy as np

from ..errors import ConfigError

if TYPE_CHECKING:
    from ..coverage.ground_cost import GroundCost

JOURNAL = "ticks.msgpack"
#: Version of the journal's record layout.
JOURNAL_SCHEMA = 1

_DTYPES = {"<f8": np.float64, "<i8": np.int64, "|b1": np.bool_}


# ------------------------------------------------------------------ arrays
def pack_array(arr: np.ndarray, dtype: str = "<f8") -> dict[str, Any]:
    """An array as a msgpack-able ``{"dtype", "shape", "data"}`` map."""
    a = np.ascontiguousarray(arr, dtype=_DTYPES[dtype])
    return {"dtype": dtype, "shape": list(a.shape), "data": a.tobytes()}


def unpack_array(obj: Any, name: str = "array") -> np.ndarray:
    """The array of a :func:`pack_array` map (a fresh, writeable copy).

    Raises
    ------
    ConfigError
        If ``obj`` is not such a map or its bytes do not match its shape.
    """
    if not isinstance(obj, dict) or set(obj) != {"dtype", "shape", "data"}:
        raise ConfigError(f"journal: {name}: expected a map with keys dtype, shape, data")
    dtype, shape, data = obj["dtype"], obj["shape"], obj["data"]
    if dtype not in _DTYPES or not isinstance(shape, list) or not isinstance(data, bytes):
        raise ConfigError(f"journal: {name}: bad dtype, shape or data")
    if not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0 for s in shape):
        raise ConfigError(f"journal: {name}: bad shape {shape!r:.60}")
    size = int(np.prod(shape, dtype=np.int64)) * np.dtype(_DTYPES[dtype]).itemsize
    if len(data) != size:
        raise ConfigError(f"journal: {name}: {len(data)} bytes for shape {shape} of {dtype}")
    return np.frombuffer(data, dtype=_DTYPES[dtype]).reshape(shape).copy()


# ------------------------------------------------------------------ writer
class JournalWriter:
    """Appends records to ``<run_dir>/ticks.msgpack``, flushing each one.

    Parameters
    ----------
    run_dir : path
        An existing folder without a journal.
    header : dict
        The header record's fields (``kind`` and ``schema`` are added).

    Raises
    ------
    ConfigError
        If the folder already holds a journal.
    """

    def __init__(self, run_dir: str | Path, header: dict[str, Any] | None) -> None:
        self.path = Path(run_dir) / JOURNAL
        if header is None:  # see resume()
            self._file: BinaryIO | None = None
            return
        try:
            self._file = open(self.path, "xb")  # noqa: SIM115 -- closed by close()
        except FileExistsError:
            raise ConfigError(f"{self.path}: exists already; a run folder holds one run") from None
        _lock(self._file, self.path)
        self.append({"kind": "header", "schema": JOURNAL_SCHEMA, **header})

    @classmethod
    def resume(cls, run_dir: str | Path) -> tuple[JournalWriter, Journal]:
        """Go on appending to a run's journal: what it holds, and a writer after its last whole tick record.

        A cut last record (the tick in flight when the writer died) is cut
        off, and so is the end record of a run that did not complete (its
        world ended early: ``journal.end`` still shows it).

        Raises
        ------
        ConfigError
            As :func:`read_journal`; if the run completed; or if the file
            cannot be opened for writing.
        """
        journal, whole = _read(Path(run_dir) / JOURNAL)
        if _completed(journal):
            raise ConfigError(f"{run_dir}: the run completed; nothing to resume")
        writer = cls(run_dir, None)
        try:
            f = open(writer.path, "r+b")  # noqa: SIM115 -- closed by close()
        except OSError as exc:
            raise ConfigError(f"{writer.path}: cannot append: {exc}") from None
        _lock(f, writer.path)
        journal, whole = _read(writer.path)  # again, now that no other writer can append
        f.truncate(whole)
        f.seek(whole)
        writer._file = f
        return writer, journal

    def append(self, record: dict[str, Any]) -> None:
        """Write one record and flush it to the operating system."""
        if self._file is None:
            raise ValueError(f"{self.path}: journal is closed")
        self._file.write(msgpack.packb(record, use_bin_type=True))
        self._file.flush()

    def fileno(self) -> int:
        """The journal file's descriptor (for a child forked while it is open, to close it)."""
        if self._file is None:
            raise ValueError(f"{self.path}: journal is closed")
        return self._file.fileno()

    def close(self) -> None:
        """Flush to disk (fsync) and close; idempotent."""
        if self._file is not None:
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._file = None

    def __enter__(self) -> JournalWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ------------------------------------------------------------------ reader
@dataclass
class Journal:
    """What :func:`read_journal` found.

    Attributes
    ----------
    header : dict
    ticks : list of dict
        The ``tick`` records, in order.
    end : dict or None
        The ``end`` record, if the run finished normally.
    damaged : bool
        True if a corrupt record stopped the reading early.
    """

    header: dict[str, Any]
    ticks: list[dict[str, Any]] = field(default_factory=list)
    end: dict[str, Any] | None = None
    damaged: bool = False


class JournalFollower:
    """The records of a journal that is still being written, as they are completed.

    Each :meth:`read` takes only the bytes added since the last one (at most
    ``chunk`` of them; None: all there are) and returns the records they
    complete; a record still being written comes with a later call. For the
    readers that follow a running swarm (the finalizer's prefetch, ``bench
    stall``); :func:`read_journal` reads a journal whole.

    Parameters
    ----------
    run_dir : path
        The run folder (its journal may not exist yet).
    chunk : int or None
        Most bytes one :meth:`read` takes.

    Attributes
    ----------
    bytes_read : int
        Bytes the last :meth:`read` took (0: nothing new).
    """

    def __init__(self, run_dir: str | Path, chunk: int | None = 1 << 20) -> None:
        self.path = Path(run_dir) / JOURNAL
        self._chunk = -1 if chunk is None else chunk
        self._file: BinaryIO | None = None
        self._unpacker = msgpack.Unpacker(raw=False, strict_map_key=True, max_buffer_size=1 << 30)
        self.bytes_read = 0

    def read(self) -> list[Any] | None:
        """The records completed since the last call (possibly none); None while there is no journal."""
        if self._file is None:
            try:
                self._file = open(self.path, "rb")  # noqa: SIM115 -- kept open between calls, closed by close()
            except FileNotFoundError:
                self.bytes_read = 0
                return None
        data = self._file.read(self._chunk)
        self.bytes_read = len(data)
        if data:
            self._unpacker.feed(data)
        return list(self._unpacker)

    def close(self) -> None:
        """Close the journal file; idempotent."""
        if self._file is not None:
            self._file.close()
            self._file = None

    def __enter__(self) -> JournalFollower:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _lock(f: BinaryIO, path: Path) -> None:
    """Hold ``f`` as the journal's only writer (released when it is closed, or its process dies).

    Raises
    ------
    ConfigError
        If another process writes it.
    """
    try:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.close()
        raise ConfigError(f"{path}: a live world still writes this run; end it first") from None


def check_resumable(journal: Journal, where: str) -> None:
    """Refuse a run a world cannot go on with: it completed, or its last tick was final.

    Raises
    ------
    ConfigError
        Naming ``where`` (the run folder) and the reason.
    """
    if _completed(journal):
        raise ConfigError(f"{where}: the run completed (its journal has an end record); nothing to resume")
    if journal.ticks and journal.ticks[-1].get("u") is None:
        raise ConfigError(f"{where}: the run ended with a final tick; nothing to resume")


def _completed(journal: Journal) -> bool:
    return journal.end is not None and bool(journal.end.get("complete"))


def last_team(journal: Journal) -> list[int]:
    """The agents taking part at the journal's last tick: present, not left during it, never killed."""
    if not journal.ticks:
        return []
    last = journal.ticks[-1]
    killed = {ev["id"] for rec in journal.ticks for ev in rec["events"] if ev["event"] == "kill"}
    return sorted(set(last["ids"]) - set(last["left"]) - killed)


def read_journal(run_dir: str | Path) -> Journal:
    """Read ``<run_dir>/ticks.msgpack``.

    Raises
    ------
    ConfigError
        If there is no journal, or its first record is not a header.
    """
    return _read(Path(run_dir) / JOURNAL)[0]


def _read(path: Path) -> tuple[Journal, int]:
    """:func:`read_journal` of the file ``path``, and the byte offset after its last whole header or tick record."""
    try:
        f = open(path, "rb")  # noqa: SIM115
    except FileNotFoundError:
        raise ConfigError(f"{path.parent}: no {JOURNAL}") from None
    except OSError as exc:
        raise ConfigError(f"{path}: unreadable: {exc}") from None
    journal: Journal | None = None
    whole = 0
    with f:
        unpacker = msgpack.Unpacker(f, raw=False, strict_map_key=True, max_buffer_size=1 << 30)
        try:
            for record in unpacker:
                kind = record.get("kind") if isinstance(record, dict) else None
                if journal is None:
                    if kind != "header":
                        raise ConfigError(f"{path}: the first record is not a header")
                    journal = Journal(header=record)
                elif kind == "tick":
                    journal.ticks.append(record)
                elif kind == "end":
                    journal.end = record
                    continue  # after the ticks: a resumed run goes on from before it
                else:
                    journal.damaged = True
                    break
                whole = unpacker.tell()
        except (msgpack.exceptions.UnpackException, ValueError) as exc:
            if isinstance(exc, ConfigError):
                raise
            if journal is None:
                raise ConfigError(f"{path}: unreadable journal: {exc}") from None
            journal.damaged = True
    if journal is None:
        raise ConfigError(f"{path}: empty journal")
    return journal, whole


# ------------------------------------------------------------------ arrays of a run
def assemble(journal: Journal) -> dict[str, np.ndarray]:
    """The run's arrays from its journal.

    Agents are the ids present at some tick, in increasing order (column
    ``a`` of every array is ``ids[a]``). Where an agent was absent (before it
    joined, after it left) ``present`` is False, its position repeats the
    nearest present one (so plots and ``w2_static`` see its start and its
    last position) and its velocity and control are zero.

    Returns
    -------
    dict of ndarray
        ``positions``, ``velocities`` (T + 1, A, n), ``controls`` (T, A, n),
        ``samples`` (N, n), ``beta0`` (N,), ``final_weights`` (N,),
        ``coverage`` (T + 1,), ``alphas`` (A,), ``ids`` (A,) int64,
        ``present`` (T + 1, A) bool, ``misses`` (T + 1, A) bool,
        ``control_latency`` (T + 1, A) seconds from the world sending the
        state to receiving the control in time (NaN where none came in time,
        and for journals written before the world recorded it),
        ``delta_entries`` (T,); ``T + 1`` is the number of tick records.

    Raises
    ------
    ConfigError
        If the journal has no tick.
    """
    ticks = journal.ticks
    if not ticks:
        raise ConfigError("journal: no tick recorded")
    samples = unpack_array(journal.header["samples"], "samples")
    beta0 = unpack_array(journal.header["beta0"], "beta0")
    n = samples.shape[1]
    alpha_of: dict[int, float] = {}
    for rec in ticks:
        for ev in rec.get("events", []):
            if ev.get("event") == "join":
                alpha_of.setdefault(int(ev["id"]), float(ev["alpha"]))
    ids = sorted({int(i) for rec in ticks for i in rec["ids"]})
    col = {i: a for a, i in enumerate(ids)}
    t1, na = len(ticks), len(ids)
    positions = np.full((t1, na, n), np.nan)
    velocities = np.zeros((t1, na, n))
    controls = np.zeros((t1, na, n))
    present = np.zeros((t1, na), dtype=bool)
    misses = np.zeros((t1, na), dtype=bool)
    latency = np.full((t1, na), np.nan)
    coverage = np.empty(t1)
    delta_entries = np.zeros(t1)
    belief = beta0.copy()
    for k, rec in enumerate(ticks):
        cols = np.array([col[int(i)] for i in rec["ids"]], dtype=np.intp)
        if cols.size:
            positions[k, cols] = unpack_array(rec["x"], "x")
            velocities[k, cols] = unpack_array(rec["v"], "v")
            if rec.get("u") is not None:
                controls[k, cols] = unpack_array(rec["u"], "u")
            present[k, cols] = True
            if rec.get("latency") is not None:
                latency[k, cols] = unpack_array(rec["latency"], "latency")
        for i in rec.get("missed", []):
            if int(i) in col:
                misses[k, col[int(i)]] = True
        coverage[k] = float(rec["coverage"])
        delta_entries[k] = float(rec.get("delta_entries", 0.0))
        changed = unpack_array(rec["belief_idx"], "belief_idx")
        belief[changed] = unpack_array(rec["belief_val"], "belief_val")
    for a in range(na):
        seen = np.flatnonzero(present[:, a])
        first, last = seen[0], seen[-1]
        positions[:first, a] = positions[first, a]
        positions[last + 1 :, a] = positions[last, a]
        gaps = np.flatnonzero(~present[first : last + 1, a]) + first
        for k in gaps:  # absent in between (hung agent): it stayed where it was
            positions[k, a] = positions[k - 1, a]
    return {
        "positions": positions,
        "velocities": velocities,
        "controls": controls[:-1],
        "samples": samples,
        "beta0": beta0,
        "final_weights": belief,
        "coverage": coverage,
        "alphas": np.array([alpha_of.get(i, np.nan) for i in ids]),
        "ids": np.array(ids, dtype=np.int64),
        "present": present,
        "misses": misses,
        "control_latency": latency,
        "delta_entries": delta_entries[:-1],
    }


def journal_metrics(
    journal: Journal, arrays: dict[str, np.ndarray], extra: dict[str, Any] | None = None, ground: GroundCost | None = None
) -> dict[str, Any]:
    """The figures of ``metrics.json`` for a swarm run.

    The same keys and computations as :func:`rd2oc_swarm.sim.run_metrics`
    (``w2`` counts only positions where the agent was present, which is every
    position when nobody joined late or left), plus the swarm's own: ``swarm``,
    ``mode``, ``ticks`` (ticks recorded), ``complete`` (the run reached its
    last tick), ``misses``, ``ids``, and whatever ``extra`` holds (the world
    adds ``rejected_messages``). ``ground``: as for :func:`~rd2oc_swarm.sim.run_metrics`.
    """
    from ..coverage.metrics import w2
    from ..scenario import parse_scenario
    from ..sim import SimResult, run_metrics

    header = journal.header
    scenario = parse_scenario(header["scenario"], origin="journal")
    wall = float(journal.end["wall"]) if journal.end else float(journal.ticks[-1].get("wall", 0.0))
    result = SimResult(
        scenario=scenario,
        positions=arrays["positions"],
        velocities=arrays["velocities"],
        controls=arrays["controls"],
        samples=arrays["samples"],
        beta0=arrays["beta0"],
        final_weights=arrays["final_weights"],
        coverage=arrays["coverage"],
        alphas=arrays["alphas"],
        delta_entries=arrays["delta_entries"],
        wall_seconds=wall,
    )
    metrics = run_metrics(result, ground=ground)
    present = arrays["present"][1:]
    if not present.all() and present.any():
        # A ground of its own, as without a prefetched one (a ground used before may have raised its margin).
        manifold = scenario.build_manifold()
        visited = arrays["positions"][1:][present]
        weights = np.broadcast_to(arrays["alphas"], present.shape)[present]
        metrics["w2"] = float(w2(manifold, visited, weights, arrays["samples"], arrays["beta0"]))
    metrics.update(
        {
            "agents": int(arrays["ids"].shape[0]),
            "steps": int(arrays["positions"].shape[0] - 1),
            "swarm": header.get("swarm"),
            "mode": header.get("mode"),
            "ticks": len(journal.ticks),
            "complete": journal.end is not None and bool(journal.end.get("complete", True)),
            "misses": int(arrays["misses"].sum()),
            "ids": arrays["ids"].tolist(),
            "alphas": arrays["alphas"].tolist(),
        }
    )
    if journal.end is not None:
        metrics["end_reason"] = journal.end.get("reason")
    if extra:
        metrics.update(extra)
    return metrics


def finalize(
    run_dir: str | Path, extra: dict[str, Any] | None = None, figure: bool = True, ground: GroundCost | None = None
) -> dict[str, Any]:
    """Write ``metrics.json``, ``trajectory.npz`` and ``trajectories.png`` from the journal.

    Each file is written under a temporary name and renamed into place, so a
    reader never sees half a file. Works on a journal cut short (the figures
    then describe the ticks it holds; ``complete`` is False). ``ground``: the
    W2 ground cost computed ahead for this run (see
    :func:`~rd2oc_swarm.sim.run_metrics`; the same figures without it).

    Returns
    -------
    dict
        The metrics written.
    """
    from .records import FIGURE, METRICS, TRAJECTORY, write_json

    run_dir = Path(run_dir)
    journal = read_journal(run_dir)
    arrays = assemble(journal)
    metrics = journal_metrics(journal, arrays, extra, ground=ground)
    tmp = run_dir / f".{TRAJECTORY}.tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, run_dir / TRAJECTORY)
    write_json(run_dir / METRICS, metrics)
    if figure:
        from .plot import plot_trajectories

        tmp_png = run_dir / f".{FIGURE}.tmp.png"
        plot_trajectories(arrays, metrics, tmp_png)
        os.replace(tmp_png, run_dir / FIGURE)
    return metrics


def load_any(run_dir: str | Path) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    """A run folder's metrics and arrays, from its final files or, failing that, its journal.

    A folder written by ``simulate`` or by a swarm run that finished holds
    ``metrics.json`` and ``trajectory.npz`` (read with
    :func:`rd2oc_swarm.runs.records.load_run`). A swarm run cut short (world
    killed) holds only ``ticks.msgpack``: its metrics and arrays are rebuilt
    in memory, without writing anything.

    Raises
    ------
    ConfigError
        If the folder holds neither.
    """
    from .records import METRICS, TRAJECTORY, load_run

    run_dir = Path(run_dir)
    if (run_dir / METRICS).is_file() and (run_dir / TRAJECTORY).is_file():
        return load_run(run_dir)
    if not (run_dir / JOURNAL).is_file():
        if not run_dir.is_dir():
            raise ConfigError(f"run folder not found: {run_dir}")
        raise ConfigError(f"{run_dir}: neither {METRICS} and {TRAJECTORY} nor {JOURNAL}")
    journal = read_journal(run_dir)
    arrays = assemble(journal)
    return journal_metrics(journal, arrays), arrays
