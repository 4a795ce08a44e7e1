"""Stage C on the wire: the wire forms of a ledger delta and of a report, and their checks.

A ledger delta has one wire form, :class:`WireDelta`, whether it is one
agent's (in a control) or several agents' joined (a state's inbox): the
world relays by joining the bytes it received (:func:`join_wire`). Arrays
travel as raw little-endian bytes: int64 for ids, versions, indices and the
part table, float64 for values. The decoders raise
:class:`~rd2oc_swarm.errors.ProtocolError`, and only it.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from msgspec import Struct

from ..coverage.delta import MAX_VERSION, Delta, Versions, check_delta
from ..errors import LedgerError, ProtocolError
from .keys import MAX_AGENT_ID

#: Most agents a status reply may list, a report name, or an add or kill request name.
MAX_AGENTS = 65_536

_I8, _F8 = np.dtype("<i8"), np.dtype("<f8")


class WireVersions(Struct, kw_only=True, frozen=True):
    """A :class:`~rd2oc_swarm.coverage.delta.Versions` on the wire: two int64 arrays of one length."""

    ids: bytes = b""
    versions: bytes = b""


class WireDelta(Struct, kw_only=True, frozen=True):
    """A :class:`~rd2oc_swarm.coverage.delta.Delta` on the wire.

    ``parts``: int64, 5 per part (agent, version, since, complete, count);
    ``idx``: int64 sample indices; ``val``: float64 values; ``stamp``: int64.
    """

    parts: bytes = b""
    idx: bytes = b""
    val: bytes = b""
    stamp: bytes = b""


EMPTY_DELTA = WireDelta()


def wire_delta(delta: Delta) -> WireDelta:
    """``delta`` as its wire form."""
    return WireDelta(
        parts=delta.parts.astype(_I8, copy=False).tobytes(),
        idx=delta.indices.astype(_I8, copy=False).tobytes(),
        val=delta.values.astype(_F8, copy=False).tobytes(),
        stamp=delta.stamps.astype(_I8, copy=False).tobytes(),
    )


def join_wire(deltas: Sequence[WireDelta]) -> WireDelta:
    """Several wire deltas as one (an inbox): the bytes of each field joined, in order."""
    if not deltas:
        return EMPTY_DELTA
    if len(deltas) == 1:
        return deltas[0]
    return WireDelta(
        parts=b"".join([d.parts for d in deltas]),
        idx=b"".join([d.idx for d in deltas]),
        val=b"".join([d.val for d in deltas]),
        stamp=b"".join([d.stamp for d in deltas]),
    )


def wire_versions(versions: Versions | None) -> WireVersions:
    if versions is None:
        return WireVersions()
    return WireVersions(
        ids=versions.ids.astype(_I8, copy=False).tobytes(), versions=versions.versions.astype(_I8, copy=False).tobytes()
    )


def _array(raw: bytes, dtype: np.dtype, name: str) -> np.ndarray:
    if len(raw) % 8:
        raise ProtocolError(f"{name}: {len(raw)} bytes, not a whole number of {dtype.name}")
    return np.frombuffer(raw, dtype=dtype)


def _ints(raw: bytes, name: str) -> np.ndarray:
    return _array(raw, _I8, name)


def _floats(raw: bytes, name: str, length: int | None = None) -> np.ndarray:
    arr = _array(raw, _F8, name)
    if length is not None and arr.shape[0] != length:
        raise ProtocolError(f"{name}: expected {length} float64, got {arr.shape[0]}")
    if not np.isfinite(arr).all():
        raise ProtocolError(f"{name}[{int(np.flatnonzero(~np.isfinite(arr))[0])}]: not finite")
    return arr


def delta_from_wire(w: WireDelta, n_samples: int, one_sender: bool, name: str) -> Delta:
    """The ledger delta a wire delta holds, held to :func:`~rd2oc_swarm.coverage.delta.check_delta`.

    Raises
    ------
    ProtocolError
    """
    parts = _ints(w.parts, f"{name}.parts")
    if parts.shape[0] % 5:
        raise ProtocolError(f"{name}.parts: {parts.shape[0]} int64, not 5 per part")
    delta = Delta(
        parts.reshape(-1, 5),
        _ints(w.idx, f"{name}.idx"),
        _array(w.val, _F8, f"{name}.val"),
        _ints(w.stamp, f"{name}.stamp"),
    )
    try:
        check_delta(delta, n_samples, one_sender=one_sender, where=name)
    except LedgerError as exc:
        raise ProtocolError(str(exc)) from None
    return delta


def versions_from_wire(w: WireVersions, name: str) -> Versions:
    """The versions a wire report holds: ids strictly increasing agent ids, versions in range.

    Raises
    ------
    ProtocolError
    """
    ids, versions = _ints(w.ids, f"{name}.ids"), _ints(w.versions, f"{name}.versions")
    if ids.shape != versions.shape:
        raise ProtocolError(f"{name}: {ids.shape[0]} ids but {versions.shape[0]} versions")
    if ids.shape[0] > MAX_AGENTS:
        raise ProtocolError(f"{name}: {ids.shape[0]} agents, at most {MAX_AGENTS}")
    if ids.shape[0]:
        if ids[0] < 0 or ids[-1] > MAX_AGENT_ID or not (ids[1:] > ids[:-1]).all():
            raise ProtocolError(f"{name}.ids: expected strictly increasing agent ids in [0, {MAX_AGENT_ID}]")
        if versions.min() < 0 or versions.max() > MAX_VERSION:
            raise ProtocolError(f"{name}.versions: expected versions in [0, {MAX_VERSION}]")
    return Versions(ids, versions)
