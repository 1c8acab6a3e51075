"""The consensus hot path in one process: codec, combine and one robot's rounds, without a network.

For a Consensus message with s = 4: encode and decode in the compact form the codec writes
against the map form it still reads (the baseline, measured in the same run), the flat pair
(``Consensus.info``, what the robots send) against arrays, ``decode_flat`` (a round as its
fields, what a robot's hot channel hands over) against ``decode``, ``combine_flat`` against
``combine_terms``, and one tracker's rounds on a line graph (two neighbours) through
``RobotNode`` with the messages built, encoded and decoded as over Zenoh, its neighbours'
rounds as fields against as messages.

Two columns, microseconds per call: **warm**, best of ``--repeat`` loops (the classic
micro-benchmark), and **cold**, the median of single calls each made right after touching
200 000 random cache lines of an 8 MB buffer (what a node's code meets when its process wakes
up for a message in a busy cluster: inside a running robot, the codec and combine take about
the cold figures, not the warm ones; BENCHMARKS.md, issue 3).

    python bench/bench_codec.py
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common.wire import codec  # noqa: E402

from common.scenario import config

from common.maths import consensus
from common.wire.messages import Consensus, Measurement  # noqa: E402
from robot_agent.node import RobotNode  # noqa: E402


def best_us(fn, number: int, repeat: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


_JUNK = np.ones(1 << 20)  # 8 MB
_LINES = np.random.default_rng(0).integers(0, _JUNK.size, 200_000)


def _thrash() -> None:
    _JUNK[_LINES] += 1.0


def cold_us(fn, calls: int = 300) -> float:
    """Median µs of ``fn`` called once right after evicting the caches (the eviction not timed)."""
    times = []
    for _ in range(calls):
        _thrash()
        t = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times) * 1e6


def node_rounds(L: int = 15, epochs: int = 200, flat: bool = True) -> float:
    """µs per round of robot 3 of a 7-robot line: its two neighbours' messages decoded from bytes,
    its own two encoded, as the Zenoh transport does (``flat``: the neighbours' rounds as fields,
    ``codec.decode_flat`` and ``RobotNode.on_consensus_flat``, as the hot channel hands them over;
    else as messages, the baseline)."""
    sc = config.load(overrides={"team": {"n": 7, "L": L}, "time": {"T": 10 ** 6}, "deterioration": {"mode": "none"}})
    node = RobotNode(3, sc)
    s = sc.prior.P0_matrix.shape[0]
    m = sc.sensing.H_matrix.shape[0]
    rng = np.random.default_rng(0)
    R = np.eye(m) * 0.1
    info = consensus.to_flat(np.eye(s), np.zeros(s))

    def epoch(k: int) -> None:
        for key, msg in node.on_message("rt/target/meas/3", Measurement(k, 3, rng.standard_normal(m), R, 0), 0.0):
            codec.encode(msg)
        for l in range(L):
            for j in (2, 4):
                wire = codec.encode(Consensus(0, k, l, j, 3, None, None, 0.0, info=info))
                if flat:
                    out = node.on_consensus_flat(codec.decode_flat(wire), 0.0)
                else:
                    out = node.on_message(f"rt/link/{j}/3", codec.decode(wire), 0.0)
                for key, msg in out:
                    codec.encode(msg)

    for k in range(20):
        epoch(k)
    t = timeit.timeit(lambda: [epoch(k) for k in range(20, 20 + epochs)], number=1)
    return t / (epochs * L) * 1e6


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--number", type=int, default=20000)
    ap.add_argument("--repeat", type=int, default=5)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(1)
    om, q = rng.standard_normal((4, 4)), rng.standard_normal(4)
    msg = Consensus(1, 5, 3, 2, 3, om, q, 12.5)
    compact = codec.encode(msg)
    mapped = codec.pack(codec.to_wire(msg))
    assert codec.messages_equal(codec.decode(compact), msg) and codec.messages_equal(codec.decode(mapped), msg)
    n, r = args.number, args.repeat
    flat = Consensus(1, 5, 3, 2, 3, None, None, 12.5, info=msg.info)
    assert codec.encode(flat) == compact
    w = np.zeros(7)
    w[[2, 3, 4]] = [0.3, 0.4, 0.3]
    terms = consensus.weight_terms(w)
    received = {2: (om, q), 4: (om, q)}
    info = msg.info
    received_flat = {2: info, 4: info}
    other = Consensus(1, 5, 3, 2, 3, None, None, 12.5, info=tuple(list(msg.info)))  # equal, not the same tuple
    flip = [flat, other]

    def first_neighbour() -> bytes:  # a pair the codec has not packed just before
        flip.reverse()
        return codec.encode(flip[0])

    cases = [
        ("encode, compact form, flat pair, next neighbours (bytes reused)", lambda: codec.encode(flat)),
        ("encode, compact form, flat pair, first neighbour (packs it)", first_neighbour),
        ("encode, compact form, from arrays", lambda: codec.encode(msg)),
        ("encode, map form (baseline)", lambda: codec.pack(codec.to_wire(msg))),
        ("decode, compact form (to the flat pair)", lambda: codec.decode(compact)),
        ("decode_flat, compact form (to its fields, robots)", lambda: codec.decode_flat(compact)),
        ("decode, map form (baseline, to arrays)", lambda: codec.decode(mapped)),
        ("build a Consensus", lambda: Consensus(1, 5, 3, 2, 3, None, None, 12.5, info=info)),
        ("combine (weights row, arrays)", lambda: consensus.combine(3, w, (om, q), received)),
        ("combine_terms (terms of the epoch, arrays)", lambda: consensus.combine_terms(3, terms, (om, q), received)),
        ("combine_flat (terms of the epoch, flat pairs)",
         lambda: consensus.combine_flat(3, terms, info, received_flat, 4)),
    ]
    rows = [(name, best_us(fn, n, r), cold_us(fn)) for name, fn in cases]
    rows.append(("one robot round, 2 neighbours (node + codec), rounds as messages", node_rounds(flat=False),
                 float("nan")))
    rows.append(("one robot round, 2 neighbours (node + codec), rounds as fields (robots)", node_rounds(),
                 float("nan")))
    print(f"| step (s = 4) | warm µs | cold µs | bytes compact / map: {len(compact)} / {len(mapped)} |")
    print("|---|---:|---:|---|")
    for name, us, cold in rows:
        print(f"| {name} | {us:.2f} | {cold:.1f} | |")
    by = {name: (us, cold) for name, us, cold in rows}
    name = {key: label for key, label in zip(
        ("enc_next", "enc_first", "enc_arrays", "enc_map", "dec", "dec_flat", "dec_map", "build", "comb", "terms",
         "comb_flat"), (c[0] for c in cases))}
    print(f"\ncompact / map: encode {by[name['enc_first']][0] / by[name['enc_map']][0]:.2f} warm, "
          f"decode {by[name['dec']][0] / by[name['dec_map']][0]:.2f} warm")
    print(f"flat / arrays, cold: encode {by[name['enc_first']][1] / by[name['enc_arrays']][1]:.2f}, "
          f"combine {by[name['comb_flat']][1] / by[name['terms']][1]:.2f}")
    print(f"decode_flat / decode, cold: {by[name['dec_flat']][1] / by[name['dec']][1]:.2f}; "
          f"next / first neighbour's encode, cold: {by[name['enc_next']][1] / by[name['enc_first']][1]:.2f}; "
          f"a round as fields / as messages: {rows[-1][1] / rows[-2][1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
