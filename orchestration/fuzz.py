"""Random and mutated payloads for every key of the layout (issue 7's fuzzing). Pure: returns
(key, bytes) pairs from a seeded generator and publishes nothing.

Each payload starts from a valid message of the key's type and is mutated one of several ways:
random bytes, a truncation, flipped bytes, a field replaced by a value of a random kind (ints at
the edges, floats NaN/inf, strings, nested containers, huge arrays headers), a field dropped, or
the message tag swapped. Some mutations leave a valid message (a receiver must cope with those
too: out-of-range labels, stale epochs, unknown commands).
"""

from __future__ import annotations

import numpy as np

from common.maths.graphs import line_graph, metropolis_weights
from common.wire import codec
from common.wire.keys import Keys
from common.wire.messages import Consensus, Control, EpochAck, EventReport, Heartbeat, Measurement, Plan, Truth


def templates(keys: Keys, n: int, s: int = 4) -> list[tuple[str, object]]:
    """One valid message for every key of a team of ``n``."""
    eye = np.eye(s)
    adj = line_graph(n)
    out: list[tuple[str, object]] = [(keys.truth, Truth(3, np.zeros(s), np.zeros(3)))]
    for i in range(n):
        out.append((keys.measurement(i), Measurement(3, i, np.ones(s), eye, 0)))
        out.append((keys.heartbeat(i), Heartbeat(3, i, 1.0, eye, np.zeros(s), eye, np.zeros(3), 0, True)))
        out.append((keys.robot_plan(i), Plan(1, 2, adj, metropolis_weights(adj))))
        for j in range(n):
            if i != j:
                out.append((keys.link(i, j), Consensus.of_arrays(0, 3, 0, i, j, eye, np.zeros(s))))
    out += [(keys.plan, Plan(1, 2, adj, metropolis_weights(adj))), (keys.ack, EpochAck(3, 0)),
            (keys.event, EventReport(3, 0, 1.0, 2.0, "greedy", "optimal", 1, 0.5, 0.01, "")),
            (keys.control, Control("go"))]
    return out


_ODD_VALUES = [0, -1, 1, 2 ** 31, -(2 ** 63), 2 ** 64 - 1, 1e308, -0.0, float("nan"), float("inf"), True, None, "",
               "x" * 300, b"\x00" * 7, [], {}, [[3], b"\x00" * 24], [[2, 2], b"\x00" * 8], [[10 ** 9], b""],
               [[-1, 4], b""], {"a": [1, {"b": None}]}]


def mutate(data: bytes, rng: np.random.Generator) -> bytes:
    """One mutation of an encoded message."""
    how = int(rng.integers(7))
    if how == 0:
        return rng.bytes(int(rng.integers(0, 64)))
    if how == 1:
        return data[: int(rng.integers(0, len(data)))]
    if how == 2:
        b = bytearray(data)
        for _ in range(int(rng.integers(1, 6))):
            b[int(rng.integers(len(b)))] = int(rng.integers(256))
        return bytes(b)
    import msgpack  # the wire format itself, to mutate fields

    wire = msgpack.unpackb(data, raw=False)
    if type(wire) is list:  # the compact form of a consensus message: tag, version, then the fields
        if how in (3, 4):
            i = int(rng.integers(2, len(wire)))
            if how == 3:
                wire[i] = _ODD_VALUES[int(rng.integers(len(_ODD_VALUES)))]
            else:
                del wire[i]
        elif how == 5:
            wire[0] = ["truth", "meas", "cons", "hb", "plan", "ack", "event", "ctl", "?"][int(rng.integers(9))]
        else:
            wire[1] = int(rng.integers(-2, 5))
        try:
            return codec.pack(wire)
        except Exception:
            return rng.bytes(16)
    fields = [k for k in wire if k not in ("t", "v")]
    if how in (3, 4) and fields:
        name = fields[int(rng.integers(len(fields)))]
        if how == 3:
            wire[name] = _ODD_VALUES[int(rng.integers(len(_ODD_VALUES)))]
        else:
            del wire[name]
    elif how == 5:
        wire["t"] = ["truth", "meas", "cons", "hb", "plan", "ack", "event", "ctl", "?"][int(rng.integers(9))]
    else:
        wire["v"] = int(rng.integers(-2, 5))
    try:
        return codec.pack(wire)
    except Exception:  # a value msgpack cannot carry: send random bytes instead
        return rng.bytes(16)


def payloads(keys: Keys, n: int, per_key: int, s: int = 4, seed: int = 0) -> list[tuple[str, bytes]]:
    """``per_key`` mutated payloads on every key of :func:`templates`."""
    rng = np.random.default_rng(seed)
    out = []
    for key, msg in templates(keys, n, s):
        data = codec.encode(msg)
        out += [(key, mutate(data, rng)) for _ in range(per_key)]
    return out
