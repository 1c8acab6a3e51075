"""The consensus hot path in one process: codec, combine and one robot's rounds, without a network.

For a Consensus message with s = 4: encode and decode in the compact form the codec writes
against the map form it still reads (the baseline, measured in the same run), the flat value
(``Consensus.value``, what the robots combine) against its arrays, ``consensus.combine`` on flat
values against the same sum on arrays (tests/reference.py), and one tracker's rounds on a line
graph (two neighbours) through ``RobotNode`` with the messages built, encoded and decoded as
over Zenoh.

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

from common.maths import consensus  # noqa: E402
from common.scenario import config  # noqa: E402
from common.wire import codec  # noqa: E402
from common.wire.messages import Consensus, Measurement  # noqa: E402
from robot_agent.node import RobotNode  # noqa: E402
from tests.reference import combine_pair  # noqa: E402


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


def node_rounds(L: int = 15, epochs: int = 200) -> float:
    """µs per round of robot 3 of a 7-robot line: its two neighbours' messages decoded from bytes
    and handed to ``RobotNode.on_message``, its own two encoded, as the Zenoh transport does."""
    sc = config.load(overrides={"team": {"n": 7, "L": L}, "time": {"T": 10 ** 6}, "deterioration": {"mode": "none"}})
    node = RobotNode(3, sc)
    s = sc.prior.P0_matrix.shape[0]
    m = sc.sensing.H_matrix.shape[0]
    rng = np.random.default_rng(0)
    R = np.eye(m) * 0.1
    value = tuple(np.eye(s).ravel().tolist()) + (0.0,) * s

    def epoch(k: int) -> None:
        for _key, msg in node.on_message("rt/target/meas/3", Measurement(k, 3, rng.standard_normal(m), R, 0), 0.0):
            codec.encode(msg)
        for l in range(L):
            for j in (2, 4):
                wire = codec.encode(Consensus(0, k, l, j, 3, s, value, 0.0))
                for _key, msg in node.on_message(f"rt/link/{j}/3", codec.decode(wire), 0.0):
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
    msg = Consensus.of_arrays(1, 5, 3, 2, 3, om, q, 12.5)
    compact = codec.encode(msg)
    mapped = codec.pack(codec.to_wire(msg))
    assert codec.messages_equal(codec.decode(compact), msg) and codec.messages_equal(codec.decode(mapped), msg)
    n, r = args.number, args.repeat
    value = msg.value
    other = Consensus(1, 5, 3, 2, 3, 4, tuple(list(value)), 12.5)  # equal, not the same tuple
    flip = [msg, other]

    def first_neighbour() -> bytes:  # a value the codec has not packed just before
        flip.reverse()
        return codec.encode(flip[0])

    w = np.zeros(7)
    w[[2, 3, 4]] = [0.3, 0.4, 0.3]
    terms = consensus.weight_terms(w)
    layout = consensus.Layout((consensus.MATRIX, 4), (consensus.VECTOR, 4))
    received = {2: (om, q), 4: (om, q)}
    received_flat = {2: value, 4: value}
    cases = [
        ("encode, compact form, next neighbours (bytes reused)", lambda: codec.encode(msg)),
        ("encode, compact form, first neighbour (packs the value)", first_neighbour),
        ("encode, map form (baseline)", lambda: codec.pack(codec.to_wire(msg))),
        ("decode, compact form (to the flat value)", lambda: codec.decode(compact)),
        ("decode, map form (baseline, through arrays)", lambda: codec.decode(mapped)),
        ("build a Consensus", lambda: Consensus(1, 5, 3, 2, 3, 4, value, 12.5)),
        ("combine on arrays (baseline, tests/reference.py)", lambda: combine_pair(3, w, (om, q), received)),
        ("combine on flat values (robots)", lambda: consensus.combine(3, terms, value, received_flat, layout)),
    ]
    rows = [(name, best_us(fn, n, r), cold_us(fn)) for name, fn in cases]
    rows.append(("one robot round, 2 neighbours (node + codec)", node_rounds(), float("nan")))
    print(f"| step (s = 4) | warm µs | cold µs | bytes compact / map: {len(compact)} / {len(mapped)} |")
    print("|---|---:|---:|---|")
    for name, us, cold in rows:
        print(f"| {name} | {us:.2f} | {cold:.1f} | |")
    by = [(us, cold) for _, us, cold in rows]
    print(f"\ncompact / map: encode {by[1][0] / by[2][0]:.2f} warm, decode {by[3][0] / by[4][0]:.2f} warm")
    print(f"flat / arrays, cold: combine {by[7][1] / by[6][1]:.2f}; "
          f"next / first neighbour's encode, cold: {by[0][1] / by[1][1]:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
