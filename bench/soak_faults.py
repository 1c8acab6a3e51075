#!/usr/bin/env python3
"""Soak (issue 7): a long realtime run with a random fault every 30 s; no record lost, no crash.

    python bench/soak_faults.py --minutes 10 --out runs/soak

Every 30 s one fault is drawn (seeded) from: kill + restart a robot, stop + continue a robot,
kill + restart the base station, drop + restore a link, a partition + heal, an extra delay on a
link, a deterioration, malformed payloads, fuzzed payloads, a rogue team member. Faults that
come in pairs are undone 10 s later (stop: 5 s). The run uses the same schedule machinery as
``run_cluster.py --fault``.

Checks: the run completes without a failure (a node that dies by itself is one); every epoch has
its truth and every robot's measurement; every robot has a heartbeat row at every epoch except
in the windows where it was killed or frozen (up to 15 s after it came back); numbers printed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from common.scenario import config  # noqa: E402
from orchestration.cluster import ClusterOptions, run_cluster  # noqa: E402
from orchestration.rundb import open_existing  # noqa: E402


def schedule(minutes: float, n: int, seed: int,
             every: float = 30.0) -> tuple[list[str], list[tuple[int, float, float]]]:
    rng = np.random.default_rng(seed)
    lines: list[str] = []
    windows: list[tuple[int, float, float]] = []  # (robot, from s, to s) without heartbeats expected
    kinds = ["kill_robot", "stop_robot", "kill_base", "drop", "partition", "delay", "deteriorate", "garbage",
             "fuzz", "rogue"]
    t = every
    while t < minutes * 60 - 20:
        kind = kinds[int(rng.integers(len(kinds)))]
        r = int(rng.integers(n))
        j = (r + 1 + int(rng.integers(n - 1))) % n
        if kind == "kill_robot":
            lines += [f"at={t}s kill robot {r}", f"at={t + 10}s restart robot {r}"]
            windows.append((r, t, t + 25))
        elif kind == "stop_robot":
            lines += [f"at={t}s stop robot {r}", f"at={t + 5}s cont robot {r}"]
            windows.append((r, t, t + 20))
        elif kind == "kill_base":
            lines += [f"at={t}s kill base", f"at={t + 10}s restart base"]
        elif kind == "drop":
            lines += [f"at={t}s drop {r}-{j}", f"at={t + 10}s restore {r}-{j}"]
        elif kind == "partition":
            cut = 1 + int(rng.integers(n - 1))
            a = ",".join(str(i) for i in range(cut))
            b = ",".join(str(i) for i in range(cut, n))
            lines += [f"at={t}s partition {a}/{b}", f"at={t + 10}s heal"]
        elif kind == "delay":
            lines += [f"at={t}s delay {r}-{j} 30", f"at={t + 10}s restore {r}-{j}"]
        elif kind == "deteriorate":
            lines.append(f"at={t}s deteriorate {r} 1.0")
        elif kind == "garbage":
            lines.append(f"at={t}s garbage")
        elif kind == "fuzz":
            lines.append(f"at={t}s fuzz 50")
        else:
            lines.append(f"at={t}s rogue {r}")
        t += every
    return lines, windows


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--n", type=int, default=5)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--out", default=f"runs/soak-{time.strftime('%Y%m%d-%H%M%S')}")
    args = p.parse_args()
    T = int(args.minutes * 60 * args.rate_hz)
    scenario = config.load(f"paper-n{args.n}" if args.n in (5, 6, 7) else "paper",
                           {"team": {"n": args.n, "L": 8}, "time": {"T": T},
                            "run": {"mode": "realtime", "rate_hz": args.rate_hz, "round_timeout": 0.02,
                                    "seed": args.seed}})
    lines, windows = schedule(args.minutes, args.n, args.seed)
    out = Path(args.out)
    print(f"soak: {args.minutes} min, n = {args.n}, {T} epochs at {args.rate_hz} Hz, {len(lines)} fault lines -> {out}")
    t0 = time.monotonic()
    res = run_cluster(scenario, ClusterOptions(out=out, faults=tuple(lines), stall_timeout=60.0))
    wall = time.monotonic() - t0
    db = open_existing(res.db_path)
    truth = {k for (k,) in db.conn.execute("SELECT k FROM truth")}
    meas = db.conn.execute("SELECT COUNT(*) FROM measurements").fetchone()[0]
    rows = db.conn.execute("SELECT k, robot FROM estimates").fetchall()
    have = set(rows)
    expected_missing_ok = set()
    for r, a, b in windows:
        for k in range(int(a * args.rate_hz) - 5, int(b * args.rate_hz) + 5):
            expected_missing_ok.add((k, r))
    lost = [(k, i) for k in range(T) for i in range(args.n) if (k, i) not in have and (k, i) not in expected_missing_ok]
    err = np.array([e for (e,) in db.conn.execute("SELECT err FROM estimates WHERE err IS NOT NULL")])
    recorder_stats = json.loads(db.meta()["recorder_stats"]) if "recorder_stats" in db.meta() else {}
    faults = res.faults
    det = [f["detected_s"] for f in faults if f["action"] == "kill" and f["robot"] >= 0 and f["detected_s"]]
    act = [f["active_s"] for f in faults if f["action"] == "kill" and f["robot"] >= 0 and f["active_s"]]
    summary = {
        "ok": res.ok, "failures": res.failures, "wall_s": round(wall, 1), "epochs_recorded": res.epochs,
        "truth_epochs": len(truth), "T": T, "measurement_rows": meas, "expected_measurement_rows": T * args.n,
        "heartbeat_rows": len(rows), "heartbeat_rows_lost_outside_fault_windows": len(lost),
        "faults_applied": len(faults), "fault_lines": lines,
        "robot_kill_detect_s": [round(x, 3) for x in det], "repair_active_s": [round(x, 3) for x in act],
        "max_err_m": float(err.max()) if err.size else None,
        "median_err_m": float(np.median(err)) if err.size else None,
        "recorder": recorder_stats,
        "exit_codes": {k: v["exit_code"] for k, v in res.processes.items()},
        "malformed_dropped": sum(v for k, v in res.counters.items() if k.startswith("malformed_")),
    }
    (out / "soak.json").write_text(json.dumps(summary, indent=1))
    print(json.dumps({k: v for k, v in summary.items() if k != "fault_lines"}, indent=1))
    ok = res.ok and len(truth) == T and meas == T * args.n and not lost
    print("SOAK", "PASSED" if ok else "FAILED")
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
