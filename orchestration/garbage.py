"""Malformed payloads for every key the nodes subscribe to (the malformed-messages test and
``run_cluster.py --garbage``). Pure: returns (key, bytes) pairs, publishes nothing.

Every payload must be rejected by the receiving transport (codec or key check), so injecting
them into a run must not change its result.
"""

from __future__ import annotations

import numpy as np

from common.maths.graphs import line_graph
from common.wire import codec
from common.wire.keys import Keys
from common.wire.messages import Consensus, Control, EpochAck, Heartbeat, Measurement, Plan, Truth


def _arr(a) -> list:
    a = np.ascontiguousarray(a, dtype="<f8")
    return [list(a.shape), a.tobytes()]


def _variants(wire: dict, array_field: str | None, int_field: str) -> list[bytes]:
    nan = None
    if array_field is not None:
        shape, data = wire[array_field]
        vals = np.frombuffer(data, dtype="<f8").copy()
        vals[0] = np.nan
        nan = [shape, vals.tobytes()]
    out = [
        codec.pack({**wire, "v": codec.SCHEMA_VERSION + 1}),  # unknown version
        codec.pack({**wire, int_field: "seven"}),  # wrong type
        codec.pack({**wire, int_field: -5}),  # negative index
        codec.pack({k: v for k, v in wire.items() if k != int_field}),  # missing field
        codec.pack({**wire, "surplus": 1}),  # extra field
    ]
    if array_field is not None:
        shape = wire[array_field][0]
        out.append(codec.pack({**wire, array_field: nan}))  # NaN matrix
        out.append(codec.pack({**wire, array_field: _arr(np.ones([d + 1 for d in shape]))}))  # wrong shape
    return out


def payloads(keys: Keys, n: int, s: int = 4, seed: int = 0) -> list[tuple[str, bytes]]:
    """Garbage on every node-facing key of a team of ``n``: bytes, types, shapes, NaN, versions."""
    rng = np.random.default_rng(seed)
    common = [rng.bytes(17), b"", b"\xc1", codec.pack([1, 2, 3]), codec.pack({"t": "nope", "v": 1})]
    eye = np.eye(s)
    out: list[tuple[str, bytes]] = []

    def add(key: str, wire: dict, array_field: str | None, int_field: str, wrong: object) -> None:
        for data in common + _variants(wire, array_field, int_field):
            out.append((key, data))
        out.append((key, codec.encode(wrong)))  # a valid message of the wrong type for this key

    ack = EpochAck(k=0, plan_ver=0)
    add(keys.truth, codec.to_wire(Truth(0, np.zeros(s), np.zeros(3))), "position", "k", ack)
    for i in range(n):
        m = Measurement(0, i, np.zeros(s), eye)
        add(keys.measurement(i), codec.to_wire(m), "R", "robot", ack)
        # a well-formed measurement for somebody else
        out.append((keys.measurement(i), codec.encode(Measurement(0, (i + 1) % n, None, eye))))
        hb = Heartbeat(0, i, 1.0, eye, np.zeros(s), eye, np.zeros(3), 0, True)
        add(keys.heartbeat(i), codec.to_wire(hb), "P", "robot", ack)
        for j in range(n):
            if i == j:
                continue
            c = Consensus.of_arrays(0, 0, 0, j, i, eye, np.zeros(s))
            add(keys.link(j, i), codec.to_wire(c), "omega", "l", ack)
            spoof = (j + 1) % n if (j + 1) % n != i else (j + 2) % n
            if spoof != i:  # a consensus message whose sender is not the key's
                out.append((keys.link(j, i), codec.encode(Consensus.of_arrays(0, 0, 0, spoof, i, eye, np.zeros(s)))))
    plan = Plan(0, 0, line_graph(n), np.full((n, n), 1.0 / n))
    add(keys.plan, codec.to_wire(plan), "weights", "ver", ack)
    add(keys.ack, codec.to_wire(ack), None, "k", Control("go"))
    add(keys.control, codec.to_wire(Control("go")), None, "robot", ack)
    return out


def round_epochs(T: int, rounds: int):
    """The epochs ``--garbage ROUNDS`` puts its set at, in order, as they are asked for: evenly
    spread over 0..T-1, ``int(T (g + 1) / (rounds + 1))`` for round g, rounds on one epoch as one
    (``rounds`` <= T, :func:`orchestration.preflight.check_cluster_options`). Made all at once,
    a large ROUNDS held the launcher before its first epoch (``--garbage 100000000``: 44 s)."""
    last = None
    for g in range(rounds):
        k = int(T * (g + 1) / (rounds + 1))
        if k != last:
            yield k
            last = k
