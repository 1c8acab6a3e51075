"""The consensus hot path in one process: codec, combine and one robot's rounds, without a network.

For a Consensus message with s = 4: encode and decode in the compact form the codec writes
against the map form it still reads (the baseline, measured in the same run), and one
tracker's rounds on a line graph (two neighbours) through ``RobotNode`` with the messages
built, encoded and decoded as over Zenoh. Microseconds per call, best of ``--repeat``.

    python bench/bench_codec.py
"""

from __future__ import annotations

import argparse
import sys
import timeit
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

import numpy as np  # noqa: E402

from common import codec, config, consensus  # noqa: E402
from common.messages import Consensus, Measurement  # noqa: E402
from robot_agent.node import RobotNode  # noqa: E402


def best_us(fn, number: int, repeat: int) -> float:
    return min(timeit.repeat(fn, number=number, repeat=repeat)) / number * 1e6


def node_rounds(L: int = 15, epochs: int = 200) -> float:
    """µs per round of robot 3 of a 7-robot line: its two neighbours' messages decoded from bytes,
    its own two encoded, as the Zenoh transport does."""
    sc = config.load(overrides={"team": {"n": 7, "L": L}, "time": {"T": 10 ** 6}, "deterioration": {"mode": "none"}})
    node = RobotNode(3, sc)
    s = sc.prior.P0_matrix.shape[0]
    m = sc.sensing.H_matrix.shape[0]
    rng = np.random.default_rng(0)
    R = np.eye(m) * 0.1

    def epoch(k: int) -> None:
        for key, msg in node.on_message("rt/target/meas/3", Measurement(k, 3, rng.standard_normal(m), R, 0), 0.0):
            codec.encode(msg)
        for l in range(L):
            for j in (2, 4):
                wire = codec.encode(Consensus(0, k, l, j, 3, np.eye(s), np.zeros(s), 0.0))
                for key, msg in node.on_message(f"rt/link/{j}/3", codec.decode(wire), 0.0):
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
    rows = [
        ("encode, compact form", best_us(lambda: codec.encode(msg), n, r)),
        ("encode, map form (baseline)", best_us(lambda: codec.pack(codec.to_wire(msg)), n, r)),
        ("decode, compact form", best_us(lambda: codec.decode(compact), n, r)),
        ("decode, map form (baseline)", best_us(lambda: codec.decode(mapped), n, r)),
        ("build a Consensus", best_us(lambda: Consensus(1, 5, 3, 2, 3, om, q, 12.5), n, r)),
    ]
    w = np.zeros(7)
    w[[2, 3, 4]] = [0.3, 0.4, 0.3]
    terms = consensus.weight_terms(w)
    received = {2: (om, q), 4: (om, q)}
    rows += [
        ("combine (weights row)", best_us(lambda: consensus.combine(3, w, (om, q), received), n, r)),
        ("combine_terms (terms of the epoch)", best_us(lambda: consensus.combine_terms(3, terms, (om, q), received), n, r)),
        ("one robot round, 2 neighbours (node + codec)", node_rounds()),
    ]
    print(f"| step (s = 4) | µs | bytes compact / map: {len(compact)} / {len(mapped)} |")
    print("|---|---:|---|")
    for name, us in rows:
        print(f"| {name} | {us:.2f} | |")
    enc, enc_map, dec, dec_map = rows[0][1], rows[1][1], rows[2][1], rows[3][1]
    print(f"\ncompact / map: encode {enc / enc_map:.2f}, decode {dec / dec_map:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
