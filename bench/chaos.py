#!/usr/bin/env python3
"""Chaos (issue 14): a long realtime run with ``--on-death restart`` while a random node is
killed from outside, by pid, every 10-30 s; the team must survive every death.

    python bench/chaos.py --minutes 10 --out runs/chaos            # then a run without faults
    python bench/chaos.py --minutes 1 --baseline none --out /tmp/chaos   # a quick look

The victims are drawn (seeded): a robot (any of them), the base station or the target, each kind
with probability 1/3. Each kill is a
plain ``os.kill(pid, SIGKILL)`` of the pid the launcher wrote into ``<out>/cluster.json``, the
way a user's script, the OOM killer or a segfault ends a process: the launcher is not told.

Reported (and written to ``<out>/chaos.json``):

* deaths: how many, and whether the launcher recorded each kill (same pid) and restarted it;
* detection: from the kill to the launcher's first notice (liveliness token or waitpid), and to
  the base station's repair plan for a robot (median, max); a robot's repair plan held by every
  survivor; restart and rejoin times;
* epochs: the truth of every epoch (the target restarted with the same random streams), and the
  estimates recorded against the estimates expected (n x T); "nothing lost": every robot has an
  estimate at every epoch outside the windows in which it was dead or starting again;
* events: deterioration events reconfigured (optimal or feasible) against events;
* max position error of the team against a run without faults (same scenario, ``--baseline``
  realtime: a second run as long as the first; memory: the in-memory lockstep run).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def scenario_args(args) -> list[str]:
    T = int(args.minutes * 60 * args.rate_hz)
    return ["--n", str(args.n), "--T", str(T), "--L", str(args.L), "--strategy", args.strategy,
            "--seed", str(args.seed), "--mode", "realtime", "--rate-hz", str(args.rate_hz),
            "--round-timeout", str(args.round_timeout)]


def launch(out: Path, extra: list[str]) -> subprocess.Popen:
    # --overwrite: a second chaos run into the same --out replaces the first
    return subprocess.Popen([sys.executable, "run_cluster.py", "--out", str(out), "--overwrite", "--quiet", *extra],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)


def chaos(args, out: Path) -> tuple[subprocess.Popen, list[dict], str, str]:
    rng = random.Random(args.seed)
    proc = launch(out, scenario_args(args) + ["--on-death", "restart", "--max-restarts", "10"])
    kills: list[dict] = []
    try:
        while not (out / "cluster.json").exists():
            if proc.poll() is not None:
                break
            time.sleep(0.1)
        t_start = time.monotonic()
        end = t_start + args.minutes * 60 - 15  # no kill in the last seconds: let the last one heal
        next_kill = t_start + rng.uniform(args.min_gap, args.max_gap)
        while proc.poll() is None and time.monotonic() < end:
            if time.monotonic() < next_kill:
                time.sleep(0.1)
                continue
            role = rng.choice(("robot", "base", "target"))  # each kind as often: a third of kills hit the target
            node = f"robot/{rng.randrange(args.n)}" if role == "robot" else f"{role}/0"
            try:
                pid = json.loads((out / "cluster.json").read_text())["processes"][node]["pid"]
                os.kill(pid, signal.SIGKILL)
                kills.append({"node": node, "pid": pid, "wall": time.time(), "t": time.monotonic() - t_start})
                print(f"{time.monotonic() - t_start:7.1f} s  killed {node} (pid {pid})", flush=True)
            except (OSError, ValueError, KeyError) as exc:
                print(f"could not kill {node}: {exc}", flush=True)
            next_kill = time.monotonic() + rng.uniform(args.min_gap, args.max_gap)
        stdout, stderr = proc.communicate(timeout=args.minutes * 60 + 300)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    return proc, kills, stdout, stderr


def _rows(c: sqlite3.Connection, sql: str) -> list[dict]:
    cur = c.execute(sql)
    cols = [d[0] for d in cur.description]
    return [dict(zip(cols, r)) for r in cur.fetchall()]


def stats(values: list[float]) -> dict:
    v = [x for x in values if x is not None]
    if not v:
        return {"count": 0}
    return {"count": len(v), "median_ms": round(1e3 * float(np.median(v)), 1), "max_ms": round(1e3 * max(v), 1)}


def analyse(db_path: Path, kills: list[dict], n: int, T: int) -> dict:
    c = sqlite3.connect(db_path)
    deaths = {d["pid"]: d for d in _rows(c, "SELECT * FROM deaths")}
    est = _rows(c, "SELECT k, robot, err FROM estimates")
    truth_k = [k for (k,) in c.execute("SELECT k FROM truth ORDER BY k")]
    events = _rows(c, "SELECT k, robot, strategy, status FROM events WHERE strategy != 'repair'")
    by_robot: dict[int, set[int]] = {i: set() for i in range(n)}
    for r in est:
        by_robot[r["robot"]].add(r["k"])
    # the windows in which a robot was dead or starting again: from the epoch of its death to the
    # first epoch it recorded after that
    outside_missing = 0
    outage_epochs = 0
    for d in deaths.values():
        if not d["node"].startswith("robot/"):
            continue
        i = int(d["node"].split("/")[1])
        back = min([k for k in by_robot[i] if k > d["epoch"]], default=T)
        outage_epochs += back - d["epoch"]
    for i in range(n):
        windows = [(d["epoch"] - 1, min([k for k in by_robot[i] if k > d["epoch"]], default=T))
                   for d in deaths.values() if d["node"] == f"robot/{i}"]
        for k in range(T):
            if k not in by_robot[i] and not any(a <= k <= b for a, b in windows):
                outside_missing += 1
    matched = [(k, deaths.get(k["pid"])) for k in kills]
    detect = [d["wall_time"] - k["wall"] for k, d in matched if d is not None]
    robot_deaths = [(k, d) for k, d in matched if d is not None and k["node"].startswith("robot/")]
    errs = [r["err"] for r in est if r["err"] is not None]
    return {
        "kills": len(kills),
        "deaths_recorded": sum(d is not None for _, d in matched),
        "restarted": sum(d is not None and d["restarted_pid"] is not None for _, d in matched),
        "by_node": {role: sum(1 for k in kills if k["node"].startswith(role)) for role in ("robot", "base", "target")},
        "kill_to_notice": stats(detect),
        "robot_kill_to_repair_plan": stats([d["wall_time"] - k["wall"] + d["detected_time"] for k, d in robot_deaths
                                            if d["detected_time"] is not None]),
        "robot_repair_held_by_all_after_notice": stats([d["repair_active_time"] for _, d in robot_deaths]),
        "restart_backoff_s": sorted({d["restart_after_time"] for _, d in matched if d is not None
                                     and d["restart_after_time"] is not None}),
        "robot_rejoin_plan_after_restart": stats([d["rejoin_plan_time"] for _, d in robot_deaths]),
        "robot_rejoin_held_by_all_after_restart": stats([d["rejoin_active_time"] for _, d in robot_deaths]),
        "truth_epochs": len(truth_k), "T": T, "truth_complete": truth_k == list(range(T)),
        "estimates_recorded": len(est), "estimates_expected": n * T,
        "robot_epochs_in_outages": outage_epochs,
        "missing_outside_outages": outside_missing,
        "events": len(events),
        "events_reconfigured": sum(e["status"] in ("optimal", "feasible") for e in events),
        "event_statuses": {s: sum(e["status"] == s for e in events) for s in sorted({e["status"] for e in events})},
        "max_error_m": round(max(errs), 3) if errs else None,
        "p99_error_m": round(float(np.percentile(errs, 99)), 3) if errs else None,
    }


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--minutes", type=float, default=10.0)
    p.add_argument("--n", type=int, default=6)
    p.add_argument("--L", type=int, default=4)
    p.add_argument("--rate-hz", type=float, default=10.0)
    p.add_argument("--round-timeout", type=float, default=0.02)
    p.add_argument("--strategy", default="greedy")
    p.add_argument("--seed", type=int, default=14)
    p.add_argument("--min-gap", type=float, default=10.0, help="seconds between kills, at least")
    p.add_argument("--max-gap", type=float, default=30.0, help="seconds between kills, at most")
    p.add_argument("--baseline", choices=["realtime", "memory", "none"], default="realtime")
    p.add_argument("--out", default="runs/chaos")
    args = p.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    T = int(args.minutes * 60 * args.rate_hz)
    t0 = time.monotonic()
    proc, kills, stdout, stderr = chaos(args, out / "chaos")
    wall = time.monotonic() - t0
    report = {"machine": f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f} at the end",
              "date": time.strftime("%Y-%m-%d %H:%M"), "args": vars(args), "exit_code": proc.returncode,
              "wall_s": round(wall, 1), "kills_list": kills}
    report.update(analyse(out / "chaos" / "run.sqlite", kills, args.n, T))
    if "Traceback" in stderr:
        report["traceback"] = stderr[-2000:]
    if args.baseline == "realtime":
        base = launch(out / "baseline", scenario_args(args))
        base.communicate(timeout=args.minutes * 60 + 300)
        b = analyse(out / "baseline" / "run.sqlite", [], args.n, T)
        report["baseline"] = {"exit_code": base.returncode, "max_error_m": b["max_error_m"],
                              "p99_error_m": b["p99_error_m"], "events": b["events"],
                              "events_reconfigured": b["events_reconfigured"]}
    elif args.baseline == "memory":
        from common.scenario import config
        from orchestration.engine import run_in_memory

        sc = json.loads((out / "chaos" / "scenario.json").read_text())
        sc["run"]["mode"] = "lockstep"
        run = run_in_memory(config.Scenario.from_dict(sc))
        errs = run.db.per_epoch("err")
        report["baseline"] = {"engine": "in-memory lockstep", "max_error_m": round(float(np.nanmax(errs)), 3),
                              "p99_error_m": round(float(np.nanpercentile(errs, 99)), 3)}
    (out / "chaos.json").write_text(json.dumps(report, indent=1))
    print(json.dumps({k: v for k, v in report.items() if k != "kills_list"}, indent=1))
    ok = (proc.returncode == 0 and report["deaths_recorded"] == report["kills"] and report["truth_complete"]
          and report["missing_outside_outages"] == 0 and "traceback" not in report)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
