"""The flat inbox: exact round trips against the per-delta wire form, and only ProtocolError on bad input."""

from __future__ import annotations

import copy

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

import rd2oc_swarm.coverage.inbox as inbox_module
from rd2oc_swarm.coverage.inbox import (
    _check_fast,
    _check_values,
    _structure,
    decode_inbox,
    inbox_from_wire,
    inbox_to_wire,
)
from rd2oc_swarm.coverage.ledger import Ledger, LedgerDelta
from rd2oc_swarm.errors import ProtocolError

N = 12
SETTINGS = settings(max_examples=120, deadline=None, suppress_health_check=[HealthCheck.too_slow])


@st.composite
def heard(draw: st.DrawFn, n: int = N, per: int = 4, least: int = 1) -> tuple[list[int], list[LedgerDelta]]:
    """What an agent hears in a tick: deltas of a few agents that consumed (``least`` to ``per`` of
    ``n`` samples at a time) and gossiped."""
    n_agents = draw(st.integers(1, 5))
    ledgers = [Ledger(i, np.full(n, 1.0 / n)) for i in range(n_agents)]
    for _ in range(draw(st.integers(0, 12))):
        i = draw(st.integers(0, n_agents - 1))
        if draw(st.booleans()):
            idx = draw(st.lists(st.integers(0, n - 1), min_size=least, max_size=per, unique=True))
            ledgers[i].record(np.array(sorted(idx)), np.full(len(idx), 1e-3))
        else:
            j = draw(st.integers(0, n_agents - 1))
            ledgers[j].merge(ledgers[i].delta(ledgers[j].versions() if draw(st.booleans()) else None))
    senders = sorted(draw(st.lists(st.integers(0, n_agents - 1), unique=True)))
    deltas = []
    for s in senders:
        mode = draw(st.sampled_from(["all", "for", "alone"]))
        if mode == "all":
            d = ledgers[s].delta()
        elif mode == "for":
            d = ledgers[s].delta_for([ledgers[k].versions() for k in range(n_agents) if k != s])
        else:
            d = ledgers[s].delta_for([])
        deltas.append(d)
    return senders, deltas


def through_msgpack(obj: dict) -> dict:
    return msgpack.unpackb(msgpack.packb(obj, use_bin_type=True), raw=False)


@SETTINGS
@given(h=heard())
def test_round_trip_gives_each_senders_delta_exactly(h):
    senders, deltas = h
    out = inbox_from_wire(through_msgpack(inbox_to_wire(senders, deltas, N)), N, 64)
    assert [s for s, _ in out] == senders
    for (s, got), want in zip(out, deltas):
        assert got.origin == s
        assert got.to_wire() == want.to_wire()
        assert got.sender_versions == want.sender_versions
        assert got.n_entries == want.n_entries


@SETTINGS
@given(h=heard(), owner=st.integers(0, 4))
def test_decoded_inbox_merges_and_reports_as_the_deltas_do(h, owner):
    """The tables the decoder fills in give the same merge and the same next delta."""
    senders, deltas = h
    decoded = [d for _, d in inbox_from_wire(through_msgpack(inbox_to_wire(senders, deltas, N)), N, 64)]
    a, b = Ledger(owner, np.full(N, 1.0 / N)), Ledger(owner, np.full(N, 1.0 / N))
    a.record(np.array([0]), np.array([1e-3]))
    b.record(np.array([0]), np.array([1e-3]))
    assert a.merge_many(decoded) == b.merge_many(deltas)
    assert a.belief().tobytes() == b.belief().tobytes()
    assert a.versions() == b.versions()
    assert a.delta_for_heard(decoded).to_wire() == b.delta_for_heard(deltas).to_wire()


def valid_wire() -> dict:
    led = Ledger(2, np.full(N, 1.0 / N))
    led.record(np.array([1, 5]), np.array([1e-3, 2e-3]))
    other = Ledger(4, np.full(N, 1.0 / N))
    other.record(np.array([3]), np.array([1e-3]))
    other.merge(led.delta())
    return through_msgpack(inbox_to_wire([2, 4], [led.delta(), other.delta()], N))


leaf = st.none() | st.booleans() | st.integers(-(2**64), 2**64) | st.floats() | st.binary(max_size=40) | st.text(max_size=5)


@SETTINGS
@given(data=st.data())
def test_any_mutation_gives_a_protocol_error_or_a_valid_inbox(data):
    obj = valid_wire()
    key = data.draw(st.sampled_from(sorted(obj)))
    if isinstance(obj[key], dict) and data.draw(st.booleans()):
        sub = data.draw(st.sampled_from(sorted(obj[key])))
        if sub == "data" and data.draw(st.booleans()):
            raw = bytearray(obj[key]["data"])
            if raw:
                pos = data.draw(st.integers(0, len(raw) - 1))
                raw[pos] = data.draw(st.integers(0, 255))
            obj[key]["data"] = bytes(raw) if data.draw(st.booleans()) else bytes(raw[: len(raw) // 2])
        else:
            obj[key][sub] = data.draw(leaf | st.lists(st.integers(-3, 2**33), max_size=3))
    else:
        obj[key] = data.draw(leaf)
    try:
        out = inbox_from_wire(obj, N, 64)
    except ProtocolError:
        return
    for _, d in out:  # whatever got through is a delta a ledger can take
        assert d.n_samples == N
        copy.deepcopy(Ledger(9, np.full(N, 1.0 / N))).merge(d)


# values that sit on or next to the bounds of the rules (ids, versions, counts, indices, stamps, masses)
edge_int = st.sampled_from([-(2**62), -2, -1, 0, 1, 2, 3, N - 1, N, N + 1, 2**31 - 1, 2**32 - 1, 2**32, 2**53,
                            2**53 + 1, 2**62]) | st.integers(-3, 40)
edge_float = st.sampled_from([0.0, -0.0, -1e-300, 1e-3, float("inf"), float("-inf"), float("nan")]) | st.floats()
ROWS = {"senders": 3, "held": 2, "parts": 5, "idx": 0, "val": 0, "stamp": 0}


@st.composite
def value_mutated(draw: st.DrawFn) -> dict:
    """A valid inbox map (any ``heard``) with up to three values replaced: by values near the rules'
    bounds, or by a value the inbox holds somewhere (a stamp set to its part's ``since``, say), give or take one."""
    senders, deltas = draw(heard())
    obj = inbox_to_wire(senders, deltas, N)
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(sorted(ROWS)))
        arr = np.frombuffer(obj[key]["data"], dtype=obj[key]["dtype"]).copy()
        if arr.size == 0:
            continue
        if key == "val":
            arr[draw(st.integers(0, arr.size - 1))] = draw(edge_float)
        else:
            j = draw(st.integers(0, arr.size - 1))
            kind = draw(st.sampled_from(["edge", "neighbour", "anywhere"]))
            if kind == "edge":
                value = draw(edge_int)
            else:
                if kind == "neighbour":  # the "strictly increasing" rules
                    pool = [int(arr[i]) for i in (j - 1, j + 1) if 0 <= i < arr.size]
                else:  # e.g. a stamp set to its part's since
                    pool = [int(v) for k in ROWS if k != "val" for v in np.frombuffer(obj[k]["data"], obj[k]["dtype"])]
                value = draw(st.sampled_from(pool or [0])) + draw(st.sampled_from([-1, 0, 0, 1]))
            arr = arr.astype(np.int64)  # (held and idx may travel as int32: widen to take any value)
            arr[j] = value
            obj[key]["dtype"] = "<i8"
        obj[key]["data"] = arr.tobytes()
    return obj


@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(obj=value_mutated())
def test_the_c_check_gives_the_verdict_and_tables_of_the_numpy_rules(obj):
    """``_check_fast`` (C) accepts exactly what ``_check_values`` (numpy, the reference) accepts, with the same tables."""
    n, senders, held, parts, idx, val, stamp = _structure(obj, N, 64)
    fast = _check_fast(n, obj["senders"]["data"], held, obj["parts"]["data"], idx, obj["val"]["data"],
                       obj["stamp"]["data"], senders.shape[1], parts.shape[1])
    try:
        ref = _check_values(n, senders, held, parts, idx, val, stamp)
    except ProtocolError:
        ref = None
    assert (fast is None) == (ref is None)
    if ref is not None:
        assert fast[0].tolist() == ref[0].tolist() and fast[1].tolist() == ref[1].tolist()


def set_value(obj: dict, key: str, row: int, col: int, value: float) -> dict:
    """``obj`` with ``obj[key][row, col] = value`` (widened to int64 / float64)."""
    dtype = "<f8" if key == "val" else "<i8"
    arr = np.frombuffer(obj[key]["data"], obj[key]["dtype"]).astype(dtype).reshape(obj[key]["shape"])
    arr[(row, col) if arr.ndim == 2 else col] = value
    obj[key]["dtype"], obj[key]["data"] = dtype, arr.tobytes()
    return obj


# valid_wire(): senders [[2, 4], [1, 2], [1, 2]], held [[2, 2, 4], [1, 1, 1]],
# parts [[2, 2, 4], [1, 1, 1], [0, 0, 0], [1, 1, 1], [2, 2, 1]], idx [1, 5, 1, 5, 3], stamp [1, 1, 1, 1, 1]
ONE_RULE_BROKEN = [
    ("senders", 0, 1, 2, r"senders must be strictly increasing"),
    ("senders", 0, 1, 2**32, r"senders\[0, 1\]: not an agent id"),
    ("senders", 1, 0, 2, r"held counts \(senders\[1\]\) add up to 4, but there are 3"),
    ("held", 0, 2, 2, r"held\[0, 2\]: expected strictly increasing agent ids"),
    ("held", 1, 0, 2**53 + 1, r"held\[1, 0\]: expected a version in"),
    ("parts", 0, 2, 2, r"parts\[0, 2\]: expected strictly increasing agent ids"),
    ("parts", 2, 0, -1, r"parts\[2, 0\]: since not in"),
    ("parts", 3, 1, 2, r"parts\[3, 1\]: complete 2 exceeds version 1"),
    ("parts", 4, 0, 1, r"entry counts \(parts\[4\]\) add up to 4, but there are 5"),
    ("idx", 0, 1, 1, r"idx\[1\]: 1 is not a sample index in \[0, 12\) increasing within its part"),
    ("idx", 0, 4, N, r"idx\[4\]: 12 is not a sample index"),
    ("val", 0, 3, -1e-300, r"val\[3\]: expected finite consumed mass >= 0"),
    ("val", 0, 0, float("inf"), r"val\[0\]: expected finite consumed mass >= 0, got inf"),
    ("stamp", 0, 2, 0, r"stamp\[2\]: 0 is not in \(since, version\] = \(0, 1\]"),
    ("stamp", 0, 4, 2, r"stamp\[4\]: 2 is not in"),
]


@pytest.mark.parametrize(("key", "row", "col", "value", "message"), ONE_RULE_BROKEN)
def test_each_rule_is_kept_by_both_checks(key, row, col, value, message):
    obj = set_value(valid_wire(), key, row, col, value)
    n, senders, held, parts, idx, _, _ = _structure(obj, N, 64)
    assert _check_fast(n, obj["senders"]["data"], held, obj["parts"]["data"], idx, obj["val"]["data"],
                       obj["stamp"]["data"], senders.shape[1], parts.shape[1]) is None
    with pytest.raises(ProtocolError, match=message):
        decode_inbox(obj, N, 64)


@SETTINGS
@given(h=heard())
def test_the_reference_rules_alone_decode_the_same_inbox(h, monkeypatch_module):
    """Where the C check is not used (a big-endian host), the numpy rules give the same Inbox."""
    senders, deltas = h
    obj = through_msgpack(inbox_to_wire(senders, deltas, N))
    fast = decode_inbox(copy.deepcopy(obj), N, 64)
    monkeypatch_module.setattr(inbox_module, "FAST_CHECK", False)
    try:
        slow = decode_inbox(obj, N, 64)
    finally:
        monkeypatch_module.undo()
    for name in ("senders", "held", "held_ptr", "parts", "part_ptr", "indices", "values", "stamps"):
        a, b = getattr(fast, name), getattr(slow, name)
        assert a.dtype == b.dtype and a.tolist() == b.tolist(), name


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


def test_a_rejected_value_is_named_by_the_reference_rules():
    obj = valid_wire()
    val = np.frombuffer(obj["val"]["data"], "<f8").copy()
    val[0] = float("nan")
    obj["val"]["data"] = val.tobytes()
    with pytest.raises(ProtocolError, match=r"inbox.val\[0\]: expected finite consumed mass >= 0, got nan"):
        decode_inbox(obj, N, 64)


def test_counts_that_add_up_only_around_int64_are_refused():
    """Four part counts of 2**62 add up to 0 parts in int64 arithmetic: both checks must refuse them."""
    obj = through_msgpack(inbox_to_wire([0, 1, 2, 3], [Ledger(i, np.full(N, 1.0 / N)).delta() for i in range(4)], N))
    table = np.frombuffer(obj["senders"]["data"], "<i8").reshape(3, 4).copy()
    assert table[2].tolist() == [0, 0, 0, 0] and obj["parts"]["shape"] == [5, 0]
    table[2] = 2**62
    obj["senders"]["data"] = table.tobytes()
    with pytest.raises(ProtocolError, match=r"entry counts \(senders\[2\]\)\[0\] is more than the 0 there are"):
        decode_inbox(obj, N, 64)
    n, senders, held, parts, idx, _, _ = _structure(obj, N, 64)
    assert _check_fast(n, obj["senders"]["data"], held, obj["parts"]["data"], idx, obj["val"]["data"],
                       obj["stamp"]["data"], senders.shape[1], parts.shape[1]) is None


def test_the_receiver_checks_the_number_of_samples_and_senders():
    with pytest.raises(ProtocolError, match=f"inbox.n: the inbox is for {N} samples, this ledger has 7"):
        inbox_from_wire(valid_wire(), 7, 64)
    with pytest.raises(ProtocolError, match=r"inbox.senders.shape: expected a length in \[0, 1\]"):
        inbox_from_wire(valid_wire(), N, 1)
    assert inbox_from_wire(through_msgpack(inbox_to_wire([], [], 0)), N, 64) == []


def test_mismatched_senders_and_deltas_are_a_caller_error():
    with pytest.raises(ValueError, match="2 senders but 1 deltas"):
        inbox_to_wire([1, 2], [Ledger(1, np.ones(3)).delta()], 3)


def ledger_state(led: Ledger) -> tuple:
    rows = tuple((q, led.consumed(q).tobytes(), led.stamps(q).tobytes()) for q in led.known_agents)
    return rows, tuple(sorted(led.versions().items())), led.belief().tobytes()


@SETTINGS
@given(batches=st.lists(heard(), min_size=1, max_size=3), owner=st.integers(0, 4), data=st.data())
def test_merging_flat_inboxes_is_merging_their_deltas(batches, owner, data):
    """merge_flat and delta_for_reports on decoded inboxes give exactly merge_many and delta_for_heard
    on their deltas, for a ledger that already holds some of it."""
    _check_flat_merges(batches, owner, data, N)


BIG = 900


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
@given(batches=st.lists(heard(n=BIG, per=300, least=100), min_size=1, max_size=2), owner=st.integers(0, 4),
       data=st.data())
def test_merging_big_flat_inboxes_is_merging_their_deltas(batches, owner, data):
    """The same with inboxes of hundreds of entries (merge_flat's vectorized and per-column paths)."""
    _check_flat_merges(batches, owner, data, BIG)


def _check_flat_merges(batches, owner, data, N):
    boxes = [decode_inbox(through_msgpack(inbox_to_wire(s, d, N)), N, 64) for s, d in batches]
    a, b = Ledger(owner, np.full(N, 1.0 / N)), Ledger(owner, np.full(N, 1.0 / N))
    for led in (a, b):
        led.record(np.array([0]), np.array([1e-3]))
    if data.draw(st.booleans(), label="b holds the first batch already"):
        for led in (a, b):
            led.merge_many(batches[0][1])
    for box, (_, deltas) in zip(boxes, batches):
        a.merge_flat(box.parts, box.indices, box.values, box.stamps)
        b.merge_many(deltas)
        assert ledger_state(a) == ledger_state(b)
    reports = [r for box in boxes[-1:] for r in box.reports()]
    heard_last = batches[-1][1]
    assert a.delta_for_reports(reports).to_wire() == b.delta_for_heard(heard_last).to_wire()


@SETTINGS
@given(h=heard())
def test_an_inboxs_reports_are_its_senders_versions(h):
    senders, deltas = h
    box = decode_inbox(through_msgpack(inbox_to_wire(senders, deltas, N)), N, 64)
    assert len(box) == len(senders)
    for (ids, versions), d in zip(box.reports(), deltas):
        assert dict(zip(ids.tolist(), versions.tolist())) == dict(d.sender_versions)


def test_a_sender_without_held_reports_what_its_parts_are_complete_to():
    from rd2oc_swarm.coverage.ledger import AgentDelta

    d = LedgerDelta(N, {3: AgentDelta(2, 0, 2, np.array([1, 4]), np.array([1e-3, 2e-3]), np.array([1, 2])),
                        5: AgentDelta(1, 0, 0, np.array([2]), np.array([1e-3]), np.array([1]))})
    box = decode_inbox(through_msgpack(inbox_to_wire([7], [d], N)), N, 64)
    ((ids, versions),) = box.reports()
    assert dict(zip(ids.tolist(), versions.tolist())) == dict(d.sender_versions) == {3: 2, 5: 0}


def test_held_travels_as_int32_unless_a_version_needs_int64():
    from rd2oc_swarm.coverage.ledger import AgentDelta

    for version, dtype in ((5, "<i4"), (2**40, "<i8")):
        d = LedgerDelta(N, {3: AgentDelta(version, 0, 0, np.array([1]), np.array([1e-3]), np.array([version]))},
                        origin=3, held={3: version})
        wire = through_msgpack(inbox_to_wire([3], [d], N))
        assert wire["held"]["dtype"] == dtype
        ((_, got),) = inbox_from_wire(wire, N, 64)
        assert got.to_wire() == d.to_wire()


def _concatenated(senders: list[int], deltas: list[LedgerDelta], n_samples: int) -> dict:
    """The inbox as the arrays of every delta concatenated: the layout the module docstring defines."""
    from rd2oc_swarm.coverage.inbox import flat_parts

    pieces = [flat_parts(d) for d in deltas]
    table = np.array([senders, [p[0].shape[1] for p in pieces], [p[1].shape[1] for p in pieces]],
                     dtype=np.int64).reshape(3, -1)
    if pieces:
        held = np.concatenate([p[0] for p in pieces], axis=1)
        parts = np.concatenate([p[1] for p in pieces], axis=1)
        idx, val, stamp = (np.concatenate([p[k] for p in pieces]) for k in (2, 3, 4))
    else:
        held, parts = np.zeros((2, 0), np.int64), np.zeros((5, 0), np.int64)
        idx, val, stamp = np.zeros(0), np.zeros(0), np.zeros(0)

    def arr(a: np.ndarray, dtype: str) -> dict:
        return {"dtype": dtype, "shape": list(a.shape), "data": np.ascontiguousarray(a, dtype=dtype).tobytes()}

    return {"n": n_samples, "senders": arr(table, "<i8"),
            "held": arr(held, "<i4" if held.size == 0 or int(held.max()) <= 2**31 - 1 else "<i8"),
            "parts": arr(parts, "<i8"), "idx": arr(idx, "<i4"), "val": arr(val, "<f8"), "stamp": arr(stamp, "<i8")}


@SETTINGS
@given(h=heard(), big=st.booleans(), reuse=st.booleans())
def test_the_joined_bytes_are_the_concatenated_arrays(h, big, reuse):
    """inbox_to_wire joins per-delta bytes; the result is byte for byte the arrays concatenated,
    for int32 and int64 held, and for deltas already encoded into another inbox (their cache)."""
    from rd2oc_swarm.coverage.ledger import AgentDelta

    senders, deltas = h
    if big and senders:  # one sender's version needs int64: the whole inbox's held goes as int64
        q = senders[-1]
        deltas[-1] = LedgerDelta(N, dict(deltas[-1].agents), origin=q, held={**deltas[-1].held, q: 2**40})
        deltas[-1] = LedgerDelta(N, {**deltas[-1].agents, q: AgentDelta(2**40, 0, 0, np.array([1]), np.array([1e-3]),
                                                                        np.array([2**40]))}, origin=q, held=deltas[-1].held)
    if reuse and deltas:
        inbox_to_wire(senders[:1], deltas[:1], N)
    assert inbox_to_wire(senders, deltas, N) == _concatenated(senders, deltas, N)
