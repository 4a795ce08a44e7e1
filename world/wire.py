"""State messages for many receivers: the world's fast path to :func:`rd2oc_swarm.protocol.encode_state`.

One agent's delta goes to every agent in range, so a tick's state messages
repeat the same deltas many times. :func:`encode_state` flattens each delta
once (:func:`rd2oc_swarm.coverage.inbox.flat_parts` keeps the arrays on the
delta), builds each receiver's inbox from those arrays, and splices it into
the protocol's own encoding of the state without its inbox, which skips
re-validating what the world built itself. The bytes are exactly those of
``protocol.encode_state`` (a unit test checks it); the protocol module stays
the one definition of the layout.
"""

from __future__ import annotations

from collections.abc import Sequence

import msgpack
import numpy as np

from rd2oc_swarm import protocol
from rd2oc_swarm.coverage.inbox import inbox_to_wire
from rd2oc_swarm.protocol import InboxEntry

_EMPTY_INBOX = msgpack.packb("inbox") + msgpack.packb(protocol.encode_inbox(()), use_bin_type=True)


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
    wire = inbox_to_wire([e.sender for e in inbox], [e.delta for e in inbox], inbox[0].delta.n_samples)
    packed = msgpack.packb("inbox") + msgpack.packb(wire, use_bin_type=True)
    return b"".join([base[:at], packed, base[at + len(_EMPTY_INBOX):]])
