"""Wire codec: every :mod:`common.wire.messages` message to msgpack bytes and back, with validation.

Wire format (schema version 5)
------------------------------
A message is one msgpack *map*::

    {"t": <type tag>, "v": <schema version>, <field>: <value>, ...}

with exactly the message type's fields (no more, no fewer). The exception is :class:`Consensus`,
fifteen of every sixteen messages of a run: it is written in a compact *array* form, the
fields in schema order after the tag and version, its arrays as bare float64 bytes (the shapes
follow from ``q``: s entries, ``omega`` and ``d_omega`` s x s)::

    ["cons", 4, plan_ver, k, l, sender, receiver, omega, q, sent_at, d_omega, d_q, indicator]

which is smaller and several times faster than the map (BENCHMARKS.md, issue 3); the map form
of a Consensus is still accepted. The arrays are written from and read into the message's flat
``value`` with one ``struct`` call, without numpy (see ``Consensus``). Scalars are msgpack ints, floats,
bools and strings; a float field always travels as a msgpack float64. An array travels as a
two-element list ``[shape, data]``: ``shape`` a list of positive ints and ``data`` the raw
little-endian float64 bytes (uint8 0/1 for boolean arrays). So decoding returns the sender's
arrays bit for bit, and a run over Zenoh equals a run in memory exactly.

Decoding is strict: anything that does not fit the schema (not msgpack, not a map, unknown
tag or version, missing or extra fields, wrong types, wrong shapes, NaN or inf, negative
indices) raises :class:`DecodeError` with a message that says what and where. Decoding is a
pure function and never raises anything else.

This module is the only place that knows the wire layout; it imports msgpack and numpy only.
Why it is long: the layout of every message type and the checks that reject what does not fit
it are one schema, read and changed together; splitting them would put a field's encoding and
its validation in two files.
"""

from __future__ import annotations

import functools
import math
import struct
from collections.abc import Callable
from typing import Any

import msgpack
import numpy as np

from common.wire.messages import (
    Consensus,
    Control,
    EpochAck,
    EventReport,
    Heartbeat,
    Measurement,
    Plan,
    Truth,
)

#: 2: Consensus carries the hybrid fusion rule's d_omega, d_q and indicator (nil under the paper's rule)
#: 3: Consensus is written in the compact array form (the map form is still read)
#: 4: Plan carries its signature (common.wire.signing)
#: 5: Measurement carries its stamp, Heartbeat its rounds, fates and epoch time (slotted realtime rounds)
SCHEMA_VERSION = 5

#: the lengths a plan's signature may have on the wire: unsigned, or Ed25519
_SIGNATURE_SIZES = (0, 64)

#: the largest int a message may carry: epochs, labels and plan versions are 64-bit signed integers
#: on the wire's other side (SQLite, the plan signature), and msgpack would carry up to 2^64 - 1
INT_MAX = 2 ** 63 - 1
_F64 = np.dtype("<f8")
_isfinite = math.isfinite
_FLOAT_ONLY = {float}
_U8 = np.dtype("u1")


class DecodeError(ValueError):
    """Bytes that are not a valid message of the current schema."""


class EncodeError(ValueError):
    """An object that cannot be put on the wire (not a message, or a field of the wrong kind)."""


# --- field kinds ----------------------------------------------------------------------------
# A schema is a tuple of (field name, kind, argument). Kinds:
#   "int"   argument: the smallest allowed value
#   "float" finite float
#   "float~" any float, inf and NaN included (an infeasible solver result's objective)
#   "bool"
#   "str"
#   "arr"   argument: ndim (float64 array, finite)
#   "arr?"  argument: ndim, or None on the wire (nil)
#   "barr"  argument: ndim (boolean array)
#   "dict"  a map with string keys
#   "sig"   a signature: bytes, empty or 64 long
_SCHEMAS: dict[type, tuple[str, tuple[tuple[str, str, Any], ...]]] = {
    Truth: ("truth", (("k", "int", 0), ("x", "arr", 1), ("position", "arr", 1))),
    Measurement: ("meas", (
        ("k", "int", 0), ("robot", "int", 0), ("z", "arr?", 1), ("R", "arr", 2),
        ("plan_ver", "int", -1), ("stamp", "float", None),
    )),
    Consensus: ("cons", (
        ("plan_ver", "int", -1), ("k", "int", 0), ("l", "int", 0), ("sender", "int", 0),
        ("receiver", "int", 0), ("omega", "arr", 2), ("q", "arr", 1), ("sent_at", "float", None),
        ("d_omega", "arr?", 2), ("d_q", "arr?", 1), ("indicator", "arr?", 1),
    )),
    Heartbeat: ("hb", (
        ("k", "int", 0), ("robot", "int", 0), ("trace_R", "float", None), ("omega0", "arr", 2),
        ("x", "arr", 1), ("P", "arr", 2), ("pose", "arr", 1), ("plan_ver", "int", -1),
        ("sensed", "bool", None), ("missing", "int", 0), ("rounds", "int", -1), ("fates", "str", None),
        ("epoch_time", "float", None),
    )),
    Plan: ("plan", (
        ("ver", "int", 0), ("activate_at", "int", 0), ("adjacency", "barr", 2),
        ("weights", "arr", 2), ("positions", "arr?", 2), ("strategy", "str", None),
        ("robot", "int", -1), ("epoch", "int", -1), ("signature", "sig", None),
    )),
    EpochAck: ("ack", (("k", "int", 0), ("plan_ver", "int", -1))),
    EventReport: ("event", (
        ("k", "int", 0), ("robot", "int", 0), ("trace_R_before", "float", None),
        ("trace_R_after", "float", None), ("strategy", "str", None), ("status", "str", None),
        ("plan_ver", "int", -1), ("objective", "float~", None), ("solve_time", "float", None),
        ("message", "str", None),
    )),
    Control: ("ctl", (
        ("command", "str", None), ("robot", "int", -1), ("value", "float", None),
        ("args", "dict", None),
    )),
}
_BY_TAG = {tag: (cls, fields) for cls, (tag, fields) in _SCHEMAS.items()}
_FIELD_NAMES = {tag: frozenset(name for name, _, _ in fields) | {"t", "v"}
                for tag, (_, fields) in _BY_TAG.items()}


# --- encoding -------------------------------------------------------------------------------
def _enc_array(a: Any, name: str) -> list:
    arr = np.asarray(a)
    if arr.dtype.kind not in "fiub":
        raise EncodeError(f"field {name!r}: array of dtype {arr.dtype} is not numeric")
    arr = np.ascontiguousarray(arr, dtype=_F64)
    return [list(arr.shape), arr.tobytes()]


def _enc_bool_array(a: Any, name: str) -> list:
    arr = np.ascontiguousarray(np.asarray(a, dtype=bool), dtype=_U8)
    return [list(arr.shape), arr.tobytes()]


def _enc_value(value: Any, kind: str, name: str) -> Any:
    if kind == "int":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise EncodeError(f"field {name!r}: expected an int, got {type(value).__name__}")
        return int(value)
    if kind == "float" or kind == "float~":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, float, np.integer, np.floating)):
            raise EncodeError(f"field {name!r}: expected a float, got {type(value).__name__}")
        return float(value)
    if kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise EncodeError(f"field {name!r}: expected a bool, got {type(value).__name__}")
        return bool(value)
    if kind == "str":
        if not isinstance(value, str):
            raise EncodeError(f"field {name!r}: expected a str, got {type(value).__name__}")
        return value
    if kind == "arr":
        return _enc_array(value, name)
    if kind == "arr?":
        return None if value is None else _enc_array(value, name)
    if kind == "barr":
        return _enc_bool_array(value, name)
    if kind == "dict":
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise EncodeError(f"field {name!r}: expected a dict with str keys")
        return value
    if kind == "sig":
        if type(value) is not bytes or len(value) not in _SIGNATURE_SIZES:
            raise EncodeError(f"field {name!r}: expected bytes of length 0 or 64")
        return value
    raise AssertionError(kind)  # pragma: no cover


def to_wire(msg: Any) -> dict:
    """The msgpack-ready map of a message (exposed for tests that build malformed variants)."""
    try:
        tag, fields = _SCHEMAS[type(msg)]
    except KeyError:
        raise EncodeError(f"{type(msg).__name__} is not a wire message type") from None
    out: dict[str, Any] = {"t": tag, "v": SCHEMA_VERSION}
    source = _consensus_fields(msg) if type(msg) is Consensus else msg
    for name, kind, _ in fields:
        value = source[name] if type(source) is dict else getattr(source, name)
        out[name] = _enc_value(value, kind, name)
    return out


def _consensus_fields(m: Consensus) -> dict:
    """A Consensus's wire fields by name: its scalars and its value as arrays (the map form)."""
    try:
        arrays = m.arrays()
    except (TypeError, ValueError) as exc:
        raise EncodeError(f"field 'value': {exc}") from None
    return {"plan_ver": m.plan_ver, "k": m.k, "l": m.l, "sender": m.sender, "receiver": m.receiver,
            "sent_at": m.sent_at, **arrays}


def pack(wire: Any) -> bytes:
    """msgpack bytes of any plain value (tests use it to publish hand-made malformed messages)."""
    return msgpack.packb(wire, use_bin_type=True)




def _int_field(v: Any, name: str) -> int:
    if type(v) is int:
        return v
    if isinstance(v, (bool, np.bool_)) or not isinstance(v, (int, np.integer)):
        raise EncodeError(f"field {name!r}: expected an int, got {type(v).__name__}")
    return int(v)


@functools.lru_cache(maxsize=64)  # bounded: a flood of odd sizes must not grow it
def _floats(count: int) -> struct.Struct:
    """The little-endian float64 struct of ``count`` floats."""
    return struct.Struct(f"<{count}d")


#: the value packed last, ``(value, s, wire parts)``: a robot sends the same value to each of its
#: neighbours, so all but the first of a round's messages reuse the bytes. Holding the tuple keeps
#: its identity from being reused; one slot replaced whole, so threads may share it.
_last_packed: tuple = (None, 0, ())


def _pack_value(value: Any, s: Any) -> tuple:
    """The compact form's five array fields of a Consensus value, checked: (omega, q, d_omega, d_q,
    indicator) as float64 bytes, the last three None under the paper's rule."""
    global _last_packed
    last = _last_packed
    if last[0] is value and last[1] == s:
        return last[2]
    if type(s) is not int or s < 1:
        raise EncodeError(f"field 's': expected an int >= 1, got {s!r}"[:200])
    pair = s * s + s
    count = len(value) if type(value) is tuple else -1
    if count != pair and count <= 2 * pair:
        raise EncodeError(f"field 'value': expected a tuple of s * s + s floats (or more, hybrid rule) for s = {s}, "
                          f"got {type(value).__name__} of length {len(value) if hasattr(value, '__len__') else '?'}")
    if set(map(type, value)) != _FLOAT_ONLY:  # struct would take ints and bools as well
        raise EncodeError("field 'value': every entry must be a float")
    b = _floats(count).pack(*value)
    m, p = 8 * s * s, 8 * pair
    if count == pair:
        parts = (b[:m], b[m:], None, None, None)
    else:
        parts = (b[:m], b[m:p], b[p:p + m], b[p + m:2 * p], b[2 * p:])
    _last_packed = (value, s, parts)
    return parts


def _encode_consensus(m: Consensus) -> bytes:
    """The compact form of a Consensus (thousands per second; see the module docstring)."""
    om_b, q_b, d_om, d_q, ind = _pack_value(m.value, m.s)
    sa = m.sent_at
    if type(sa) is not float:
        if isinstance(sa, (bool, np.bool_)) or not isinstance(sa, (int, float, np.integer, np.floating)):
            raise EncodeError(f"field 'sent_at': expected a float, got {type(sa).__name__}")
        try:
            sa = float(sa)
        except OverflowError as exc:
            raise EncodeError(f"field 'sent_at': {exc}") from exc
    pv, k, l, snd, rcv = m.plan_ver, m.k, m.l, m.sender, m.receiver
    if not (type(pv) is int and type(k) is int and type(l) is int and type(snd) is int and type(rcv) is int):
        pv, k, l = _int_field(pv, "plan_ver"), _int_field(k, "k"), _int_field(l, "l")
        snd, rcv = _int_field(snd, "sender"), _int_field(rcv, "receiver")
    try:
        return msgpack.packb(["cons", SCHEMA_VERSION, pv, k, l, snd, rcv, om_b, q_b, sa, d_om, d_q, ind],
                             use_bin_type=True)
    except (OverflowError, TypeError, ValueError) as exc:  # an int beyond 64 bits, say
        raise EncodeError(f"Consensus: cannot encode: {exc}") from exc


def encode(msg: Any) -> bytes:
    """Bytes of a message. Raises :class:`EncodeError` for a non-message or a mistyped field."""
    if type(msg) is Consensus:
        return _encode_consensus(msg)
    try:
        return msgpack.packb(to_wire(msg), use_bin_type=True)
    except EncodeError:
        raise
    except (TypeError, ValueError, OverflowError) as exc:
        raise EncodeError(f"{type(msg).__name__}: cannot encode: {exc}") from exc


# --- decoding -------------------------------------------------------------------------------
def _dec_array(value: Any, ndim: int, name: str, dtype: np.dtype) -> np.ndarray:
    if type(value) is not list or len(value) != 2:
        raise DecodeError(f"field {name!r}: expected an array [shape, bytes]")
    shape, data = value
    if type(shape) is not list or len(shape) != ndim:
        raise DecodeError(f"field {name!r}: expected a {ndim}-d shape, got {shape!r}"[:200])
    size = 1
    for d in shape:
        if type(d) is not int or d < 1:
            raise DecodeError(f"field {name!r}: shape {shape!r} must be positive ints"[:200])
        size *= d
    if type(data) is not bytes:
        raise DecodeError(f"field {name!r}: array data must be bytes, got {type(data).__name__}")
    if len(data) != size * dtype.itemsize:
        raise DecodeError(f"field {name!r}: {len(data)} bytes do not fit shape {tuple(shape)}")
    arr = np.frombuffer(data, dtype=dtype).reshape(shape)
    if dtype is _U8:
        if arr.max() > 1:
            raise DecodeError(f"field {name!r}: boolean array holds values other than 0 and 1")
        return arr.astype(bool)
    arr = arr.astype(np.float64)  # native-endian, writeable copy
    if not np.isfinite(arr).all():
        raise DecodeError(f"field {name!r}: array holds NaN or inf")
    return arr


def _dec_value(value: Any, kind: str, arg: Any, name: str) -> Any:
    if kind == "int":
        if type(value) is not int:
            raise DecodeError(f"field {name!r}: expected an int, got {type(value).__name__}")
        if value < arg:
            raise DecodeError(f"field {name!r}: {value} is below the minimum {arg}")
        if value > INT_MAX:  # a run database or a signature could not hold it
            raise DecodeError(f"field {name!r}: {value} is above the largest 64-bit signed integer")
        return value
    if kind == "float" or kind == "float~":
        if type(value) is not float:
            raise DecodeError(f"field {name!r}: expected a float, got {type(value).__name__}")
        if kind == "float" and not math.isfinite(value):
            raise DecodeError(f"field {name!r}: {value} is not finite")
        return value
    if kind == "bool":
        if type(value) is not bool:
            raise DecodeError(f"field {name!r}: expected a bool, got {type(value).__name__}")
        return value
    if kind == "str":
        if type(value) is not str:
            raise DecodeError(f"field {name!r}: expected a str, got {type(value).__name__}")
        return value
    if kind == "arr":
        return _dec_array(value, arg, name, _F64)
    if kind == "arr?":
        return None if value is None else _dec_array(value, arg, name, _F64)
    if kind == "barr":
        return _dec_array(value, arg, name, _U8)
    if kind == "dict":
        if type(value) is not dict:
            raise DecodeError(f"field {name!r}: expected a map, got {type(value).__name__}")
        _check_plain(value, name, 0)
        return value
    if kind == "sig":
        if type(value) is not bytes:
            raise DecodeError(f"field {name!r}: expected bytes, got {type(value).__name__}")
        if len(value) not in _SIGNATURE_SIZES:
            raise DecodeError(f"field {name!r}: {len(value)} bytes, expected 0 (unsigned) or 64 (Ed25519)")
        return value
    raise AssertionError(kind)  # pragma: no cover


_PLAIN_SCALARS = (type(None), bool, int, str, bytes)


def _check_plain(value: Any, name: str, depth: int) -> None:
    """Control args: plain data only (no msgpack extension types, no NaN), nested at most 8 deep."""
    if depth > 8:
        raise DecodeError(f"field {name!r}: nested too deeply")
    t = type(value)
    if t in _PLAIN_SCALARS:
        return
    if t is float:
        if not math.isfinite(value):
            raise DecodeError(f"field {name!r}: {value} is not finite")
        return
    if t is list:
        for v in value:
            _check_plain(v, name, depth + 1)
        return
    if t is dict:
        for k, v in value.items():
            if type(k) is not str:
                raise DecodeError(f"field {name!r}: map keys must be str")
            _check_plain(v, name, depth + 1)
        return
    raise DecodeError(f"field {name!r}: {t.__name__} is not plain data")


def _square(name: str, a: np.ndarray) -> int:
    if a.shape[0] != a.shape[1]:
        raise DecodeError(f"field {name!r}: shape {a.shape} is not square")
    return a.shape[0]


def _check_truth(f: dict) -> None:
    if f["position"].shape != (3,):
        raise DecodeError(f"field 'position': shape {f['position'].shape}, expected (3,)")


def _check_measurement(f: dict) -> None:
    m = _square("R", f["R"])
    if f["z"] is not None and f["z"].shape != (m,):
        raise DecodeError(f"field 'z': shape {f['z'].shape} does not match R {f['R'].shape}")


def _check_consensus(f: dict) -> None:
    s = _square("omega", f["omega"])
    if f["q"].shape != (s,):
        raise DecodeError(f"field 'q': shape {f['q'].shape} does not match omega {f['omega'].shape}")
    if f["sender"] == f["receiver"]:
        raise DecodeError(f"sender and receiver are both {f['sender']}")
    # hybrid rule: the measurement pair travels whole, with the indicator, or not at all
    present = [f[name] is not None for name in ("d_omega", "d_q", "indicator")]
    if any(present) and not all(present):
        raise DecodeError("fields 'd_omega', 'd_q', 'indicator': all three or none")
    if all(present):
        if f["d_omega"].shape != (s, s):
            raise DecodeError(f"field 'd_omega': shape {f['d_omega'].shape} does not match omega {f['omega'].shape}")
        if f["d_q"].shape != (s,):
            raise DecodeError(f"field 'd_q': shape {f['d_q'].shape} does not match omega {f['omega'].shape}")
        if f["receiver"] >= f["indicator"].shape[0] or f["sender"] >= f["indicator"].shape[0]:
            raise DecodeError(f"field 'indicator': length {f['indicator'].shape[0]} is smaller than the team")


def _check_heartbeat(f: dict) -> None:
    s = _square("omega0", f["omega0"])
    if f["x"].shape != (s,):
        raise DecodeError(f"field 'x': shape {f['x'].shape} does not match omega0 {f['omega0'].shape}")
    if f["P"].shape != (s, s):
        raise DecodeError(f"field 'P': shape {f['P'].shape} does not match omega0 {f['omega0'].shape}")
    if f["pose"].shape != (3,):
        raise DecodeError(f"field 'pose': shape {f['pose'].shape}, expected (3,)")
    fates = f["fates"]
    if len(fates) > _MAX_FATES or not _FATE_CHARS.issuperset(fates):
        raise DecodeError(f"field 'fates': not a list of round fates ({len(fates)} characters)")


#: a heartbeat's fates (robot_agent.rounds.format_fates): "j:0,1,R,1,-;..." and at most this long
_FATE_CHARS = frozenset("0123456789:;,R-")
_MAX_FATES = 1 << 16


def _check_plan(f: dict) -> None:
    adj = f["adjacency"]
    n = _square("adjacency", adj)
    if not np.array_equal(adj, adj.T):
        raise DecodeError("field 'adjacency': not symmetric")
    if adj.diagonal().any():
        raise DecodeError("field 'adjacency': self loops on the diagonal")
    if f["weights"].shape != (n, n):
        raise DecodeError(f"field 'weights': shape {f['weights'].shape} does not match adjacency {adj.shape}")
    if f["positions"] is not None and f["positions"].shape != (n, 3):
        raise DecodeError(f"field 'positions': shape {f['positions'].shape}, expected ({n}, 3)")
    if f["robot"] >= n:
        raise DecodeError(f"field 'robot': {f['robot']} is not a robot of a team of {n}")


_CHECKS: dict[str, Callable[[dict], None]] = {
    "truth": _check_truth,
    "meas": _check_measurement,
    "cons": _check_consensus,
    "hb": _check_heartbeat,
    "plan": _check_plan,
}


def _decode_consensus(w: list) -> Consensus:
    """A Consensus from its compact form. Every check of the map form is made here too; the
    common case takes a few microseconds and no numpy (the arrays come out as the flat
    ``value``), and anything unusual is reworded by the map decoder."""
    if len(w) == 13:
        _, v, pv, k, l, snd, rcv, om, q, sa, d_om, d_q, ind = w
        if (type(v) is int and v == SCHEMA_VERSION and type(pv) is int and type(k) is int and type(l) is int
                and type(snd) is int and type(rcv) is int and pv >= -1 and k >= 0 and l >= 0 and snd >= 0
                and rcv >= 0 and snd != rcv and pv <= INT_MAX and k <= INT_MAX and l <= INT_MAX
                and snd <= INT_MAX and rcv <= INT_MAX
                and type(sa) is float and math.isfinite(sa)
                and type(om) is bytes and type(q) is bytes):
            nq = len(q)
            s = nq >> 3
            if s >= 1 and nq == 8 * s and len(om) == 8 * s * s:
                data = None
                if d_om is None and d_q is None and ind is None:
                    data = om + q
                elif (type(d_om) is bytes and type(d_q) is bytes and type(ind) is bytes
                        and len(d_om) == 8 * s * s and len(d_q) == nq and len(ind) >= 8 and len(ind) % 8 == 0
                        and len(ind) > 8 * max(snd, rcv)):
                    data = om + q + d_om + d_q + ind
                if data is not None:
                    value = _floats(len(data) >> 3).unpack(data)
                    # the sum of finite floats is finite unless it overflows: then look at each
                    if _isfinite(sum(value)) or all(map(_isfinite, value)):
                        return Consensus(pv, k, l, snd, rcv, s, value, sa)
    return from_wire(_compact_to_map(w))


def _compact_to_map(w: list) -> dict:
    """The map form of a compact Consensus that the fast path declined, so that the map decoder
    says what is wrong (byte counts that fit no shape are reported here)."""
    if len(w) != 13:
        raise DecodeError(f"cons: the compact form has 13 elements, got {len(w)}")
    out: dict[str, Any] = {"t": "cons", "v": w[1]}
    out.update(zip((name for name, _, _ in _SCHEMAS[Consensus][1]), w[2:]))
    q = out["q"]
    if type(q) is not bytes:
        raise DecodeError(f"field 'q': expected float64 bytes, got {type(q).__name__}")
    s = len(q) // 8
    for name in ("q", "d_q", "indicator", "omega", "d_omega"):
        data = out[name]
        if type(data) is not bytes:
            continue  # nil or a wrong type: the map decoder words it
        if name in ("omega", "d_omega"):
            if s == 0 or len(data) != 8 * s * s:
                raise DecodeError(f"field {name!r}: {len(data)} bytes are not a {s} x {s} float64 matrix "
                                  f"(q has {s} entries)")
            out[name] = [[s, s], data]
        else:
            if not data or len(data) % 8:
                raise DecodeError(f"field {name!r}: {len(data)} bytes are not a float64 vector")
            out[name] = [[len(data) // 8], data]
    return out


def from_wire(wire: Any) -> Any:
    """The message of a decoded msgpack value; raises :class:`DecodeError` if it does not fit."""
    if type(wire) is list and wire and wire[0] == "cons":
        return _decode_consensus(wire)
    if type(wire) is not dict:
        raise DecodeError(f"message is a msgpack {type(wire).__name__}, expected a map")
    tag = wire.get("t")
    try:
        cls, fields = _BY_TAG[tag]
    except (KeyError, TypeError):
        raise DecodeError(f"unknown message type tag {tag!r}"[:200]) from None
    version = wire.get("v")
    if type(version) is not int or version != SCHEMA_VERSION:
        raise DecodeError(f"{tag}: unknown schema version {version!r} (this codec speaks {SCHEMA_VERSION})"[:200])
    if len(wire) != len(fields) + 2:
        names = _FIELD_NAMES[tag]
        extra = sorted(str(k) for k in wire if k not in names)
        missing = sorted(n for n in names if n not in wire)
        raise DecodeError(f"{tag}: missing fields {missing}, extra fields {extra}"[:300])
    values: dict[str, Any] = {}
    for name, kind, arg in fields:
        try:
            value = wire[name]
        except KeyError:
            raise DecodeError(f"{tag}: missing field {name!r}") from None
        values[name] = _dec_value(value, kind, arg, name)
    check = _CHECKS.get(tag)
    if check is not None:
        check(values)
    if cls is Consensus:
        return Consensus.of_arrays(**values)
    return cls(**values)


def decode(data: bytes) -> Any:
    """The message encoded in ``data``. Raises :class:`DecodeError` (and nothing else) if malformed."""
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise DecodeError(f"expected bytes, got {type(data).__name__}")
    try:
        w = msgpack.unpackb(data, raw=False, strict_map_key=True, use_list=True)
    except Exception as exc:  # msgpack raises several unrelated types for bad input
        raise DecodeError(f"not msgpack: {type(exc).__name__}: {exc}"[:200]) from None
    try:
        if type(w) is list and w and w[0] == "cons":
            return _decode_consensus(w)
        return from_wire(w)
    except DecodeError:
        raise
    except Exception as exc:  # defensive: a schema check must never leak another type
        raise DecodeError(f"malformed message: {type(exc).__name__}: {exc}"[:200]) from None


def messages_equal(a: Any, b: Any) -> bool:
    """Whether two messages are equal field by field, arrays bit for bit (same dtype and shape)."""
    if type(a) is not type(b) or type(a) not in _SCHEMAS:
        return False
    names = Consensus.FIELDS if type(a) is Consensus else [name for name, _, _ in _SCHEMAS[type(a)][1]]
    for name in names:
        x, y = getattr(a, name), getattr(b, name)
        if isinstance(x, np.ndarray) or isinstance(y, np.ndarray):
            if not (isinstance(x, np.ndarray) and isinstance(y, np.ndarray)):
                return False
            if x.dtype != y.dtype or x.shape != y.shape or x.tobytes() != y.tobytes():
                return False
        elif type(x) is not type(y):
            return False
        elif type(x) is float:
            if struct.pack("<d", x) != struct.pack("<d", y):  # bit for bit: NaN == NaN, 0.0 != -0.0
                return False
        elif type(x) is tuple and x and set(map(type, x)) == set(map(type, y)) == _FLOAT_ONLY:
            if len(x) != len(y) or _floats(len(x)).pack(*x) != _floats(len(y)).pack(*y):  # a value, bit for bit
                return False
        elif x != y:
            return False
    return True
