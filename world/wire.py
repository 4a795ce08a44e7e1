"""State messages for many receivers: the world's fast path to :func:`rd2oc_swarm.protocol.encode_state`.

One agent's delta goes to every agent in range, so a tick's state messages
repeat the same inbox entries many times. :func:`encode_state` packs each
entry ``{"from", "delta"}`` once (cached on its :class:`~world.core.RelayDelta`)
and splices the packed entries into the protocol's own encoding of the state
without its inbox. The bytes are exactly those of
``protocol.encode_state`` (a unit test checks it); the protocol module stays
the one definition of the layout.
"""

from __future__ import annotations

from collections.abc import Sequence

import msgpack
import numpy as np

from rd2oc_swarm import protocol
from rd2oc_swarm.protocol import InboxEntry

from .core import RelayDelta

_EMPTY_INBOX = msgpack.packb("inbox") + msgpack.packb([])
_PACKER = msgpack.Packer(use_bin_type=True)


def _entry_bytes(entry: InboxEntry) -> bytes:
    delta = entry.delta
    if isinstance(delta, RelayDelta):
        cached = delta.__dict__.get("_entry")
        if cached is not None and cached[0] == entry.sender:
            return cached[1]
    packed = msgpack.packb({"from": entry.sender, "delta": delta.to_wire()}, use_bin_type=True)
    if isinstance(delta, RelayDelta):
        object.__setattr__(delta, "_entry", (entry.sender, packed))
    return packed


def encode_state(swarm: str, agent_id: int, tick: int, t: float, x: np.ndarray, v: np.ndarray,
                 inbox: Sequence[InboxEntry], final: bool) -> bytes:
    """The payload of a state message, as :func:`rd2oc_swarm.protocol.encode_state` makes it.

    Parameters
    ----------
    x, v : ndarray, shape=[n]
    inbox : sequence of InboxEntry
        In increasing sender id, one per sender (the world builds it so).
    """
    base = protocol.encode_state(protocol.StateMsg(swarm=swarm, id=agent_id, tick=tick, t=t, x=x, v=v, inbox=(),
                                                   final=final))
    if not inbox:
        return base
    at = base.rfind(_EMPTY_INBOX)  # the arrays come before the inbox, the final flag after it
    if at < 0:  # the protocol's layout changed: take the slow, certain path
        return protocol.encode_state(protocol.StateMsg(swarm=swarm, id=agent_id, tick=tick, t=t, x=x, v=v,
                                                       inbox=tuple(inbox), final=final))
    cut = at + len(_EMPTY_INBOX)
    return b"".join([base[: cut - 1], _PACKER.pack_array_header(len(inbox)), *map(_entry_bytes, inbox), base[cut:]])
