"""The wire codec: exact round trips, and strict rejection of everything malformed."""

from __future__ import annotations

import collections
import dataclasses

import msgpack
import numpy as np
import pytest

from common.maths.graphs import line_graph
from common.wire import codec
from common.wire.codec import DecodeError, EncodeError
from common.wire.messages import (
    MESSAGE_TYPES,
    Consensus,
    Control,
    EpochAck,
    EventReport,
    Heartbeat,
    Measurement,
    Plan,
    Truth,
)


def _spd(rng: np.random.Generator, s: int) -> np.ndarray:
    a = rng.standard_normal((s, s))
    return a @ a.T + s * np.eye(s)


def sample_messages(seed: int = 0) -> list:
    """One or more instances of every message type, with awkward floats (tiny, huge, -0.0)."""
    rng = np.random.default_rng(seed)
    s = 4
    x = rng.standard_normal(s) * 1e-300
    x[0] = -0.0
    om = _spd(rng, s) * 1e200
    adj = line_graph(5)
    adj[0, 4] = adj[4, 0] = True
    w = rng.random((5, 5))
    return [
        Truth(k=0, x=rng.standard_normal(4), position=np.array([1.0, 2.0, 0.0])),
        Measurement(k=3, robot=2, z=rng.standard_normal(4), R=_spd(rng, 4), plan_ver=1),
        Measurement(k=4, robot=0, z=None, R=_spd(rng, 4)),
        Measurement(k=4, robot=1, z=rng.standard_normal(2), R=_spd(rng, 2), plan_ver=-1),
        Consensus.of_arrays(plan_ver=0, k=7, l=3, sender=1, receiver=2, omega=om, q=x, sent_at=12.25),
        Consensus.of_arrays(plan_ver=-1, k=0, l=0, sender=0, receiver=1, omega=np.eye(1), q=np.zeros(1)),
        Heartbeat(k=9, robot=4, trace_R=3.5, omega0=_spd(rng, s), x=rng.standard_normal(s),
                  P=_spd(rng, s), pose=rng.standard_normal(3), plan_ver=2, sensed=True, missing=3),
        Heartbeat(k=0, robot=0, trace_R=0.0, omega0=np.eye(s), x=np.zeros(s), P=np.eye(s),
                  pose=np.zeros(3), plan_ver=0, sensed=False),
        Plan(ver=1, activate_at=12, adjacency=adj, weights=w, positions=rng.random((5, 3)),
             strategy="greedy", robot=3, epoch=10),
        Plan(ver=0, activate_at=0, adjacency=line_graph(3), weights=np.full((3, 3), 1 / 3)),
        EpochAck(k=5, plan_ver=2),
        EpochAck(k=0, plan_ver=-1),
        EventReport(k=10, robot=3, trace_R_before=1.0, trace_R_after=7.5, strategy="tccg",
                    status="optimal", plan_ver=2, objective=0.125, solve_time=0.5, message="ok"),
        EventReport(k=11, robot=0, trace_R_before=1.0, trace_R_after=2.0, strategy="accg",
                    status="infeasible", plan_ver=-1, objective=float("inf"), solve_time=0.0),
        Control(command="go"),
        Control(command="deteriorate", robot=2, value=4.0,
                args={"scale": 2.5, "tags": ["a", 1, None, True], "nested": {"x": b"\x00"}}),
        # hybrid fusion rule: prior pair, measurement pair and the sensed indicator
        Consensus.of_arrays(plan_ver=1, k=8, l=2, sender=3, receiver=4, omega=om, q=x, d_omega=_spd(rng, s) * 1e-300,
                  d_q=-x, indicator=np.array([0.0, 0.25, -0.0, 1e-300, 0.5])),
        Consensus.of_arrays(plan_ver=0, k=8, l=0, sender=0, receiver=1, omega=np.eye(s), q=np.zeros(s),
                  d_omega=np.zeros((s, s)), d_q=np.zeros(s), indicator=np.zeros(2)),
    ]


def field_names(cls) -> list[str]:
    """A message type's fields: the dataclass's, or Consensus.FIELDS (a plain class with slots)."""
    return list(cls.FIELDS) if cls is Consensus else [f.name for f in dataclasses.fields(cls)]


def wire_names(cls) -> list[str]:
    """A message type's fields on the wire: Consensus's value travels as its arrays."""
    if cls is not Consensus:
        return field_names(cls)
    return ["plan_ver", "k", "l", "sender", "receiver", "omega", "q", "sent_at", "d_omega", "d_q", "indicator"]


def arr(msg, name):
    return msg.arrays()[name]


# --- round trips ------------------------------------------------------------------------------
@pytest.mark.parametrize("msg", sample_messages(), ids=lambda m: type(m).__name__)
def test_round_trip_is_exact(msg):
    back = codec.decode(codec.encode(msg))
    assert codec.messages_equal(msg, back)
    for name in field_names(type(back)):
        v = getattr(back, name)
        if isinstance(v, np.ndarray):
            assert v.flags.writeable
            assert v.dtype == (bool if name == "adjacency" else np.float64)


def test_every_message_type_has_a_sample():
    assert {type(m) for m in sample_messages()} == set(MESSAGE_TYPES)


def test_schemas_match_the_dataclasses():
    for cls in MESSAGE_TYPES:
        tag, fields = codec._SCHEMAS[cls]
        assert [name for name, _, _ in fields] == wire_names(cls), cls
    assert set(wire_names(Consensus)) == set(Consensus.FIELDS) - {"s", "value"} | set(Consensus.ARRAYS)


def test_nan_objective_of_an_event_report_round_trips():
    msg = EventReport(k=1, robot=0, trace_R_before=1.0, trace_R_after=2.0, strategy="tccg",
                      status="error", plan_ver=-1, objective=float("nan"), solve_time=0.1)
    back = codec.decode(codec.encode(msg))
    assert np.isnan(back.objective) and back.status == "error"


def test_round_trip_random_values_bit_for_bit():
    rng = np.random.default_rng(1)
    for _ in range(200):
        s = int(rng.integers(1, 7))
        bits = rng.integers(0, 2**63, size=s * s + s, dtype=np.uint64)
        vals = bits.view(np.float64)
        vals = np.where(np.isfinite(vals), vals, 1.0)
        msg = Consensus.of_arrays(plan_ver=int(rng.integers(0, 9)), k=int(rng.integers(0, 10**9)),
                        l=int(rng.integers(0, 20)), sender=0, receiver=1,
                        omega=vals[: s * s].reshape(s, s), q=vals[s * s:], sent_at=float(rng.random()))
        back = codec.decode(codec.encode(msg))
        assert (arr(back, "omega").tobytes() == vals[: s * s].tobytes()
                and arr(back, "q").tobytes() == vals[s * s:].tobytes())
        assert back.s == s and codec.messages_equal(back, msg)


def test_encoder_accepts_numpy_scalars_and_other_dtypes():
    msg = Consensus.of_arrays(plan_ver=np.int64(1), k=np.int32(2), l=np.int64(0), sender=np.int64(3),
                    receiver=np.int64(4), omega=np.eye(2, dtype=np.float32), q=np.arange(2),
                    sent_at=np.float64(1.5))
    back = codec.decode(codec.encode(msg))
    assert type(back.k) is int and back.k == 2 and type(back.sent_at) is float
    assert arr(back, "omega").dtype == np.float64 and np.array_equal(arr(back, "omega"), np.eye(2))


def test_encoder_rejects_non_messages_and_mistyped_fields():
    with pytest.raises(EncodeError):
        codec.encode({"t": "cons"})
    with pytest.raises(EncodeError):
        codec.encode(EpochAck(k=1.5, plan_ver=0))
    with pytest.raises(EncodeError):
        codec.encode(Heartbeat(k=0, robot=0, trace_R=1.0, omega0=np.eye(2), x=np.zeros(2), P=np.eye(2),
                               pose=np.zeros(3), plan_ver=0, sensed=1))
    with pytest.raises(EncodeError):
        codec.encode(Control(command="go", args={1: 2}))


# --- malformed input ---------------------------------------------------------------------------
def _cons_wire(**over):
    w = codec.to_wire(Consensus.of_arrays(plan_ver=0, k=1, l=0, sender=0, receiver=1, omega=np.eye(4), q=np.zeros(4)))
    w.update(over)
    return w


_COMPACT = ("t", "v") + tuple(name for name, _, _ in codec._SCHEMAS[Consensus][1])  # the schema's order


def _cons_compact(**over):
    """The compact (array) form of a valid Consensus, with fields replaced by raw wire values."""
    w = msgpack.unpackb(codec.encode(Consensus.of_arrays(plan_ver=0, k=1, l=0, sender=0, receiver=1, omega=np.eye(4),
                                               q=np.zeros(4))), raw=False)
    for name, value in over.items():
        w[_COMPACT.index(name)] = value
    return codec.pack(w)


def _plan_wire(adj=None, weights=None, **over):
    adj = line_graph(3) if adj is None else adj
    weights = np.full(adj.shape, 1 / 3) if weights is None else weights
    w = codec.to_wire(Plan(ver=1, activate_at=2, adjacency=adj, weights=weights))
    w.update(over)
    return w


def _arr(a):
    a = np.ascontiguousarray(a, dtype="<f8")
    return [list(a.shape), a.tobytes()]


NAN_OMEGA = np.eye(4)
NAN_OMEGA[1, 2] = np.nan
INF_Q = np.array([0.0, np.inf, 0.0, 0.0])
ASYM = line_graph(3)
ASYM[0, 1] = False
LOOP = line_graph(3)
LOOP[1, 1] = True

MALFORMED = {
    # not msgpack / not a map
    "empty": b"",
    "truncated": codec.encode(EpochAck(k=1, plan_ver=0))[:-1],
    "trailing-bytes": codec.encode(EpochAck(k=1, plan_ver=0)) + b"\x00",
    "reserved-byte": b"\xc1",
    "list": codec.pack([1, 2, 3]),
    "int": codec.pack(7),
    "string": codec.pack("cons"),
    "int-keys": msgpack.packb({1: 2}),
    # unknown tag / version
    "no-tag": codec.pack({"v": 1, "k": 1, "plan_ver": 0}),
    "unknown-tag": codec.pack({"t": "bogus", "v": 1}),
    "tag-not-str": codec.pack({"t": [1], "v": 1}),
    "unknown-version": codec.pack(_cons_wire(v=codec.SCHEMA_VERSION + 1)),
    "previous-version": codec.pack(_cons_wire(v=codec.SCHEMA_VERSION - 1)),
    "version-missing": codec.pack({k: v for k, v in _cons_wire().items() if k != "v"}),
    "version-bool": codec.pack(_cons_wire(v=True)),
    # missing / extra fields
    "missing-field": codec.pack({k: v for k, v in _cons_wire().items() if k != "q"}),
    "extra-field": codec.pack(_cons_wire(extra=1)),
    "renamed-field": codec.pack({("Q" if k == "q" else k): v for k, v in _cons_wire().items()}),
    # wrong types
    "int-as-float": codec.pack(_cons_wire(k=1.0)),
    "int-as-bool": codec.pack(_cons_wire(k=True)),
    "int-as-str": codec.pack(_cons_wire(k="1")),
    "float-as-str": codec.pack(_cons_wire(sent_at="now")),
    "float-nan": codec.pack(_cons_wire(sent_at=float("nan"))),
    "float-inf": codec.pack(_cons_wire(sent_at=float("inf"))),
    "bool-as-int": codec.pack({**codec.to_wire(sample_messages()[6]), "sensed": 1}),
    "str-as-bytes": codec.pack({**codec.to_wire(Control(command="go")), "command": b"go"}),
    "args-not-map": codec.pack({**codec.to_wire(Control(command="go")), "args": [1]}),
    "args-nan": codec.pack({**codec.to_wire(Control(command="go")), "args": {"a": [float("nan")]}}),
    "args-ext": codec.pack({**codec.to_wire(Control(command="go")), "args": {"a": msgpack.ExtType(5, b"x")}}),
    "array-as-list": codec.pack(_cons_wire(q=[0.0, 0.0, 0.0, 0.0])),
    "array-data-str": codec.pack(_cons_wire(q=[[4], "abcdefgh" * 4])),
    "array-one-element": codec.pack(_cons_wire(q=[[4]])),
    "array-none": codec.pack(_cons_wire(omega=None)),
    # negative indices
    "negative-k": codec.pack(_cons_wire(k=-1)),
    "negative-round": codec.pack(_cons_wire(l=-3)),
    "negative-sender": codec.pack(_cons_wire(sender=-1)),
    "plan-ver-below-sentinel": codec.pack(_cons_wire(plan_ver=-2)),
    "negative-robot": codec.pack(codec.to_wire(Measurement(k=0, robot=0, z=None, R=np.eye(2))) | {"robot": -1}),
    "sender-is-receiver": codec.pack(_cons_wire(receiver=0)),
    # wrong shapes
    "omega-not-square": codec.pack(_cons_wire(omega=_arr(np.ones((4, 3))))),
    "omega-1d": codec.pack(_cons_wire(omega=_arr(np.ones(16)))),
    "q-wrong-length": codec.pack(_cons_wire(q=_arr(np.ones(3)))),
    "q-2d": codec.pack(_cons_wire(q=_arr(np.ones((4, 1))))),
    "shape-zero": codec.pack(_cons_wire(q=[[0], b""], omega=[[0, 0], b""])),
    "shape-negative": codec.pack(_cons_wire(q=[[-4], b""])),
    "shape-float": codec.pack(_cons_wire(q=[[4.0], bytes(32)])),
    "bytes-too-short": codec.pack(_cons_wire(q=[[4], bytes(31)])),
    "bytes-too-long": codec.pack(_cons_wire(q=[[4], bytes(40)])),
    "shape-huge": codec.pack(_cons_wire(q=[[2**62], bytes(32)])),
    "z-mismatch-R": codec.pack(codec.to_wire(Measurement(k=0, robot=0, z=np.zeros(3), R=np.eye(2)))),
    "heartbeat-P-shape": codec.pack({**codec.to_wire(sample_messages()[6]), "P": _arr(np.eye(3))}),
    "truth-position-2d": codec.pack(codec.to_wire(Truth(k=0, x=np.zeros(4), position=np.zeros(2)))),
    "plan-adjacency-not-square": codec.pack(_plan_wire(adjacency=[[3, 2], bytes(6)])),
    "plan-adjacency-asymmetric": codec.pack(_plan_wire(adj=ASYM)),
    "plan-adjacency-self-loop": codec.pack(_plan_wire(adj=LOOP)),
    "plan-adjacency-not-bool": codec.pack(_plan_wire(adjacency=[[3, 3], bytes([0, 2, 0, 2, 0, 0, 0, 0, 0])])),
    "plan-weights-shape": codec.pack(_plan_wire(weights=np.eye(4))),
    "plan-positions-shape": codec.pack(_plan_wire(positions=_arr(np.zeros((3, 2))))),
    "plan-robot-out-of-team": codec.pack(_plan_wire(robot=3)),
    # NaN / inf in arrays
    "omega-nan": codec.pack(_cons_wire(omega=_arr(NAN_OMEGA))),
    "q-inf": codec.pack(_cons_wire(q=_arr(INF_Q))),
    "weights-nan": codec.pack(_plan_wire(weights=np.full((3, 3), np.nan))),
    # hybrid fusion fields of a consensus message
    "hybrid-d-omega-only": codec.pack(_cons_wire(d_omega=_arr(np.eye(4)))),
    "hybrid-no-indicator": codec.pack(_cons_wire(d_omega=_arr(np.eye(4)), d_q=_arr(np.zeros(4)))),
    "hybrid-d-omega-shape": codec.pack(_cons_wire(d_omega=_arr(np.eye(3)), d_q=_arr(np.zeros(4)),
                                                  indicator=_arr(np.zeros(2)))),
    "hybrid-d-q-shape": codec.pack(_cons_wire(d_omega=_arr(np.eye(4)), d_q=_arr(np.zeros(3)),
                                              indicator=_arr(np.zeros(2)))),
    "hybrid-indicator-short": codec.pack(_cons_wire(d_omega=_arr(np.eye(4)), d_q=_arr(np.zeros(4)),
                                                    indicator=_arr(np.zeros(1)))),
    "hybrid-indicator-2d": codec.pack(_cons_wire(d_omega=_arr(np.eye(4)), d_q=_arr(np.zeros(4)),
                                                 indicator=_arr(np.zeros((2, 1))))),
    "hybrid-d-q-nan": codec.pack(_cons_wire(d_omega=_arr(np.eye(4)), d_q=_arr(np.full(4, np.nan)),
                                            indicator=_arr(np.zeros(2)))),
    # the compact (array) form of a consensus message
    "compact-short": codec.pack(["cons", codec.SCHEMA_VERSION, 0, 1]),
    "compact-long": codec.pack(msgpack.unpackb(_cons_compact(), raw=False) + [0]),
    "compact-unknown-version": _cons_compact(v=codec.SCHEMA_VERSION + 1),
    "compact-version-bool": _cons_compact(v=True),
    "compact-int-as-bool": _cons_compact(k=True),
    "compact-int-as-float": _cons_compact(l=0.0),
    "compact-negative-round": _cons_compact(l=-1),
    "compact-plan-ver-below-sentinel": _cons_compact(plan_ver=-2),
    "compact-sender-is-receiver": _cons_compact(receiver=0),
    "compact-float-nan": _cons_compact(sent_at=float("nan")),
    "compact-float-as-int": _cons_compact(sent_at=0),
    "compact-omega-nan": _cons_compact(omega=NAN_OMEGA.tobytes()),
    "compact-q-inf": _cons_compact(q=INF_Q.tobytes()),
    "compact-omega-size": _cons_compact(omega=np.eye(3).tobytes()),
    "compact-q-odd-bytes": _cons_compact(q=bytes(31)),
    "compact-q-empty": _cons_compact(q=b"", omega=b""),
    "compact-q-list": _cons_compact(q=[0.0, 0.0, 0.0, 0.0]),
    "compact-omega-str": _cons_compact(omega="x" * 128),
    "compact-hybrid-partial": _cons_compact(d_omega=np.eye(4).tobytes()),
    "compact-hybrid-d-q-size": _cons_compact(d_omega=np.eye(4).tobytes(), d_q=bytes(24), indicator=bytes(16)),
    "compact-hybrid-indicator-short": _cons_compact(d_omega=np.eye(4).tobytes(), d_q=bytes(32), indicator=bytes(8)),
    "compact-hybrid-nan": _cons_compact(d_omega=np.full((4, 4), np.nan).tobytes(), d_q=bytes(32),
                                        indicator=bytes(16)),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_is_rejected_with_decode_error(name):
    with pytest.raises(DecodeError) as info:
        codec.decode(MALFORMED[name])
    assert str(info.value)  # a message that says what is wrong


def test_decode_error_is_a_value_error_and_names_the_field():
    assert issubclass(DecodeError, ValueError)
    with pytest.raises(DecodeError, match="'omega'.*NaN"):
        codec.decode(MALFORMED["omega-nan"])
    with pytest.raises(DecodeError, match=f"unknown schema version {codec.SCHEMA_VERSION + 1}"):
        codec.decode(MALFORMED["unknown-version"])
    with pytest.raises(DecodeError, match="not msgpack"):
        codec.decode(b"")


def test_decode_rejects_non_bytes():
    with pytest.raises(DecodeError):
        codec.decode("not bytes")  # type: ignore[arg-type]


def test_fuzz_random_bytes_and_mutations_raise_only_decode_error():
    rng = np.random.default_rng(20240601)
    seeds = [codec.encode(m) for m in sample_messages()]
    outcomes = {"ok": 0, "rejected": 0}

    def attempt(data: bytes) -> None:
        try:
            msg = codec.decode(data)
        except DecodeError:
            outcomes["rejected"] += 1
            return
        outcomes["ok"] += 1
        assert type(msg) in MESSAGE_TYPES
        # whatever decodes must re-encode to a message that decodes the same
        assert codec.messages_equal(codec.decode(codec.encode(msg)), msg)

    for _ in range(3000):  # random bytes
        attempt(rng.bytes(int(rng.integers(0, 64))))
    for _ in range(6000):  # mutations of valid messages
        data = bytearray(seeds[int(rng.integers(len(seeds)))])
        op = int(rng.integers(4))
        if op == 0:  # flip bytes
            for _ in range(int(rng.integers(1, 4))):
                data[int(rng.integers(len(data)))] = int(rng.integers(256))
        elif op == 1:  # truncate
            del data[int(rng.integers(len(data))):]
        elif op == 2:  # insert
            pos = int(rng.integers(len(data) + 1))
            data[pos:pos] = rng.bytes(int(rng.integers(1, 9)))
        else:  # delete a slice
            a = int(rng.integers(len(data)))
            del data[a:a + int(rng.integers(1, 9))]
        attempt(bytes(data))
    assert outcomes["rejected"] > 0


def test_decode_is_fast_enough_for_the_consensus_hot_path():
    import time

    data = codec.encode(sample_messages()[4])
    t0 = time.perf_counter()
    for _ in range(5000):
        codec.decode(data)
    per_msg = (time.perf_counter() - t0) / 5000
    assert per_msg < 200e-6  # thousands per second with a wide margin for slow CI


def test_consensus_compact_form_agrees_with_the_map_form():
    rng = np.random.default_rng(5)
    for i in range(200):
        s = int(rng.integers(1, 6))
        n = int(rng.integers(2, 9))
        hybrid = i % 2 == 1
        msg = Consensus.of_arrays(plan_ver=int(rng.integers(-1, 5)), k=int(rng.integers(0, 1000)),
                        l=int(rng.integers(0, 20)), sender=0, receiver=int(rng.integers(1, n)),
                        omega=rng.standard_normal((s, s)), q=rng.standard_normal(s), sent_at=float(rng.random()),
                        d_omega=rng.standard_normal((s, s)) if hybrid else None,
                        d_q=rng.standard_normal(s) if hybrid else None,
                        indicator=rng.random(n) if hybrid else None)
        compact = codec.encode(msg)
        mapped = codec.pack(codec.to_wire(msg))
        assert type(msgpack.unpackb(compact, raw=False)) is list and len(compact) < len(mapped)
        for data in (compact, mapped):  # both forms decode to the sender's message, bit for bit
            got = codec.decode(data)
            assert codec.messages_equal(got, msg)
            assert arr(got, "omega").flags.writeable and arr(got, "q").flags.writeable
            assert arr(got, "omega").shape == (s, s) and arr(got, "q").shape == (s,)
            assert (arr(got, "indicator") is not None) == hybrid


def test_consensus_value_is_its_arrays_flat_and_encodes_alike():
    rng = np.random.default_rng(11)
    for _ in range(100):
        s = int(rng.integers(1, 7))
        om, q = _spd(rng, s), rng.standard_normal(s)
        arrays = Consensus.of_arrays(2, 9, 4, 1, 0, om, q, 0.25)
        assert arrays.s == s and arrays.value == tuple(om.ravel().tolist() + q.tolist())
        flat = Consensus(2, 9, 4, 1, 0, s, arrays.value, 0.25)
        assert arr(flat, "omega").tobytes() == om.tobytes() and arr(flat, "q").tobytes() == q.tobytes()
        assert codec.encode(flat) == codec.encode(arrays)  # the same bytes on the wire
        back = codec.decode(codec.encode(flat))
        assert back.value == arrays.value and codec.messages_equal(back, arrays)
        n = int(rng.integers(2, 6))
        d_om, d_q, ind = _spd(rng, s), rng.standard_normal(s), rng.random(n)
        hybrid = Consensus.of_arrays(2, 9, 4, 1, 0, om, q, 0.25, d_om, d_q, ind)
        assert hybrid.value == arrays.value + tuple(d_om.ravel().tolist() + d_q.tolist() + ind.tolist())
        got = codec.decode(codec.encode(hybrid)).arrays()
        assert [got[name].tobytes() for name in Consensus.ARRAYS] == [a.tobytes() for a in (om, q, d_om, d_q, ind)]


def test_consensus_encoder_refuses_what_is_not_a_value():
    for s, value in [(1, (1.0, 2.0, 3.0)), (2, (1.0,) * 5 + ("x",)), (1, [1.0, 2.0]), (1, ()), (2, (True,) * 6),
                     (2, (1,) * 6), (2, (1.0,) * 7), (2, (1.0,) * 12), (0, ()), (1.0, (1.0, 2.0)), (None, (1.0, 0.0))]:
        with pytest.raises(EncodeError, match="value|'s'"):  # 3 floats fit no pair of s = 1; ints are not floats
            codec.encode(Consensus(0, 0, 0, 0, 1, s, value))
    with pytest.raises(ValueError, match="all three"):
        Consensus.of_arrays(0, 0, 0, 0, 1, np.eye(1), np.zeros(1), d_omega=np.eye(1))
    with pytest.raises(ValueError, match="q"):
        Consensus.of_arrays(0, 0, 0, 0, 1, np.eye(2), np.float64(1.0))
    for odd in (Consensus(0, 0, 0, 0, 1, 1, (1.0, 2.0, 3.0)), Consensus(0, 0, 0, 0, 1, None, 7)):
        assert repr(odd).startswith("Consensus(plan_ver=0")  # never raises, whatever it holds


def test_consensus_of_any_state_size_round_trips_flat():
    for s in (1, 2, 129, 130):
        om, q = np.arange(s * s, dtype=float).reshape(s, s), -np.arange(s, dtype=float)
        back = codec.decode(codec.encode(Consensus.of_arrays(0, 1, 2, 0, 1, om, q)))
        assert arr(back, "omega").tobytes() == om.tobytes() and arr(back, "q").tobytes() == q.tobytes()
        assert codec.encode(back) == codec.encode(Consensus.of_arrays(0, 1, 2, 0, 1, om, q))


def test_consensus_decoder_finiteness_check_is_exact():
    # finite entries whose sum overflows are still finite: accepted; any NaN or inf is refused
    big = np.full((2, 2), 1.5e308)
    back = codec.decode(codec.encode(Consensus.of_arrays(0, 0, 0, 0, 1, big, np.array([1.7e308, 1.7e308]))))
    assert arr(back, "omega").tobytes() == big.tobytes()
    for bad in (np.nan, np.inf, -np.inf):
        q = np.array([1.0, bad])
        wire = codec.encode(Consensus.of_arrays(0, 0, 0, 0, 1, np.eye(2), np.zeros(2)))
        w = msgpack.unpackb(wire, raw=False)
        w[8] = q.tobytes()
        with pytest.raises(DecodeError, match="finite|NaN|nan|inf"):
            codec.decode(msgpack.packb(w, use_bin_type=True))


def test_consensus_of_arrays_checks_shapes():
    # the compact form carries no shapes, so arrays that do not fit q are refused when the message is built
    with pytest.raises(ValueError, match="omega"):
        Consensus.of_arrays(plan_ver=0, k=0, l=0, sender=0, receiver=1, omega=np.eye(3), q=np.zeros(4))
    with pytest.raises(ValueError, match="d_q"):
        Consensus.of_arrays(plan_ver=0, k=0, l=0, sender=0, receiver=1, omega=np.eye(2), q=np.zeros(2),
                            d_omega=np.eye(2), d_q=np.zeros(3), indicator=np.ones(2))
    with pytest.raises(ValueError, match="all three"):
        Consensus.of_arrays(plan_ver=0, k=0, l=0, sender=0, receiver=1, omega=np.eye(2), q=np.zeros(2),
                            d_omega=np.eye(2))
    with pytest.raises(ValueError, match="not numeric"):
        Consensus.of_arrays(plan_ver=0, k=0, l=0, sender=0, receiver=1, omega=np.array([["a"]]), q=np.zeros(1))
    for over in ({"k": 2 ** 64}, {"plan_ver": -2 ** 63 - 1}, {"sent_at": 10 ** 400}):  # beyond msgpack and float64
        fields = dict(plan_ver=0, k=0, l=0, sender=0, receiver=1, omega=np.eye(2), q=np.zeros(2), sent_at=0.0)
        with pytest.raises(EncodeError):
            codec.encode(Consensus.of_arrays(**{**fields, **over}))


def _verdict(fn, data):
    try:
        return fn(data)
    except DecodeError as exc:
        return f"DecodeError: {exc}"


def _by_map_decoder(data: bytes):
    """The strict map decoder's verdict on a compact Consensus (the independent path)."""
    w = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    return codec.from_wire(codec._compact_to_map(w))


def _agree(data: bytes) -> str:
    """The compact decoder's fast path and the map decoder agree on ``data``."""
    full = _verdict(codec.decode, data)
    try:
        w = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception:
        assert isinstance(full, str)
        return "rejected"
    if not (type(w) is list and w and w[0] == "cons"):
        return "rejected" if isinstance(full, str) else "other"
    ref = _verdict(_by_map_decoder, data)
    if isinstance(full, str):
        assert isinstance(ref, str)  # rejected alike
        return "rejected"
    assert type(full) is Consensus and codec.messages_equal(full, ref)
    return "hybrid" if len(full.value) > full.s * full.s + full.s else "paper"


def test_compact_decoder_agrees_with_the_map_decoder_on_valid_malformed_and_fuzzed_bytes():
    rng = np.random.default_rng(77)
    seen = collections.Counter()
    for msg in sample_messages():
        seen[_agree(codec.encode(msg))] += 1
    for data in MALFORMED.values():
        assert _agree(data) == "rejected"
    seeds = [codec.encode(m) for m in sample_messages() if type(m) is Consensus]
    assert seeds
    for _ in range(3000):  # mutations of consensus messages: whatever the one decoder says, the other says
        data = bytearray(seeds[int(rng.integers(len(seeds)))])
        for _ in range(int(rng.integers(1, 4))):
            data[int(rng.integers(len(data)))] = int(rng.integers(256))
        seen[_agree(bytes(data))] += 1
    for s in (1, 4, 130):  # any state size; finite entries whose sum overflows are finite
        om = np.full((s, s), 1.5e308)
        seen[_agree(codec.encode(Consensus.of_arrays(3, 7, 2, 1, 0, om, np.full(s, 1.7e308), 0.5)))] += 1
    assert seen["paper"] >= 4 and seen["hybrid"] >= 1 and seen["rejected"] >= 100
    with pytest.raises(DecodeError, match="expected bytes"):
        codec.decode("not bytes")


@pytest.mark.parametrize("big", [2 ** 63, 2 ** 64 - 1])
def test_an_int_beyond_64_bit_signed_is_refused_in_every_message_and_in_the_compact_consensus(big):
    """msgpack carries integers up to 2^64 - 1, which no epoch, label or plan version can be: a
    fuzzed heartbeat naming plan version 2^64 - 1 was decoded, and the recorder's write of its
    epoch failed in SQLite (OverflowError), losing every robot's estimate of that epoch."""
    hb = Heartbeat(3, 1, 1.0, np.eye(4), np.zeros(4), np.eye(4), np.zeros(3), 2, True)
    wire = codec.to_wire(hb)
    for field in ("k", "plan_ver"):
        bad = dict(wire, **{field: big})
        with pytest.raises(DecodeError, match=f"field '{field}': {big} is above the largest 64-bit signed integer"):
            codec.decode(codec.pack(bad))
    assert codec.decode(codec.pack(dict(wire, plan_ver=2 ** 63 - 1))).plan_ver == 2 ** 63 - 1
    cons = Consensus.of_arrays(2, 5, 1, 0, 1, np.eye(4), np.ones(4), 0.5)
    compact = msgpack.unpackb(codec.encode(cons), raw=False)
    for idx in (2, 3):  # plan_ver, k
        bad = list(compact)
        bad[idx] = big
        with pytest.raises(DecodeError, match="above the largest 64-bit signed integer"):
            codec.decode(msgpack.packb(bad, use_bin_type=True))
