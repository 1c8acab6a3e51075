"""A realtime run replayed in memory from its record (issue 18): the network as the fates say.

A realtime run's database holds the fate of every consensus value (``fates``: per epoch, receiver
and sender, one token per round, :mod:`robot_agent.rounds`), the plan version every robot held at
every epoch (``estimates.plan_ver``), every plan, the truth and every measurement. :func:`replay`
runs the same robot nodes in memory, in lockstep, on those measurements (a :class:`RecordedTarget`
publishes them epoch by epoch), with the recorded plans (published before the first epoch, each
robot adopting at epoch k the version it held there: no base station runs), and each robot's
rounds combine exactly the neighbour values the recorded run combined, each in the round it was
used in (its own, or a later one when it came late; the others replaced by the robot's own value,
the rounds of an epoch cut short not run). The estimates then equal the realtime run's
(the same additions in the same order: to the last bit in practice, to 1e-9 in the tests): what a
realtime run reports comes from what its network delivered, and nothing else.

    python -m orchestration.fates RUN.sqlite [--out REPLAY.sqlite]

prints the largest difference between the recorded and the replayed estimates (exit code 0); a
run cut short (interrupted, or still being recorded) is replayed up to its last epoch with every
robot's estimate, and the line names the epochs left out at the end (at most :data:`CUT_TAIL`:
their truth, but not every estimate). A
replay runs every robot through every epoch from the prior, so a run that lost or restarted a
robot (a kill, a death, a restart: its record has a gap, or a rejoin from a teammate's estimate)
or a lockstep run (no fates) is a run database it cannot reproduce: one line saying why, exit
code 1 (:class:`NotReplayable`; an interrupt, Ctrl-C, too). Bad input, a missing file, one that
is not a run database or an ``--out`` that exists, is one line and exit code 2; an ``--out`` that
cannot be written (a full or read-only disk) is one line and exit code 3. A replay that ends short
or is interrupted leaves no ``--out`` behind.
"""

from __future__ import annotations

import contextlib
import json
import sqlite3
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from common.errors import ConfigError, StorageError, TrackingError
from common.scenario.config import Scenario
from common.transport.base import InMemoryBus, NodeHost, Outgoing
from common.transport.cli import OneLineParser
from common.wire.keys import Keys
from common.wire.messages import Control, Heartbeat, Measurement, Plan, Truth
from orchestration.recorder import RecorderNode
from orchestration.rundb import RunDatabase, loads, meta_json, open_existing, run_database, unreadable
from robot_agent.node import RobotNode, robot_counters


class NotReplayable(TrackingError):
    """A run database whose run a replay cannot reproduce (the command line's exit code 1)."""


#: the fault actions (``orchestration.faults``; ``died``: a death, ``orchestration.deaths``) after
#: which a robot's record cannot be replayed: it stopped, or started again from a teammate's estimate
_LOSSES = {"kill": "killed", "died": "died", "restart": "restarted"}


def lost_robots(meta: dict) -> list[str]:
    """The robots a run lost or restarted, from the faults its launcher recorded (``meta``'s
    ``faults``): ``robot 2 killed at epoch 20``, ...; none for a run without faults."""
    records = meta_json(meta, "faults", [])
    return [f"robot {r['robot']} {_LOSSES[r['action']]} at epoch {r.get('epoch')}" for r in records
            if isinstance(r, dict) and r.get("action") in _LOSSES
            and isinstance(r.get("robot"), int) and r["robot"] >= 0]


def _gaps(missing: dict[int, list[int]], epochs: int) -> str:
    """``robot 2 has no estimate from epoch 20 on`` (or ``at epochs 20-25``) for each robot of ``missing``."""
    out = []
    for i, ks in sorted(missing.items()):
        first, last = ks[0], ks[-1]
        if len(ks) == 1:
            out.append(f"robot {i} has no estimate at epoch {first}")
        elif len(ks) != last - first + 1:
            out.append(f"robot {i} has no estimate at {len(ks)} epochs from epoch {first}")
        elif last == epochs - 1:
            out.append(f"robot {i} has no estimate from epoch {first} on")
        else:
            out.append(f"robot {i} has no estimate at epochs {first}-{last}")
    return "; ".join(out)


#: epochs at the end of a record that may lack some robots' estimates because the run was cut
#: short there (the epoch in progress, and the one before whose last heartbeats were on their way)
CUT_TAIL = 2


@dataclass
class Record:
    """What a replay needs of a realtime run's database."""

    scenario: Scenario  # the run's (realtime) scenario
    epochs: int
    truth: dict  # k -> Truth
    measurements: dict  # k -> robot -> (z or None, R)
    plans: list  # Plan, ver > 0
    scripts: dict  # robot -> k -> (plan_ver, rounds, fates {sender: letters})
    #: epochs at the end with the truth but not every robot's estimate (the epoch in progress when the run
    #: was interrupted, or is still being recorded), left out of the replay
    cut: int = 0


def load_record(path: str | Path) -> Record:
    """The record of the realtime run in ``path``; :class:`NotReplayable` saying why there is none
    to replay (a lockstep run, a robot lost or restarted, an epoch incomplete)."""
    db = open_existing(path)
    try:
        meta = db.meta()
        scenario = Scenario.from_dict(json.loads(meta["scenario"]))
        if scenario.run.mode != "realtime" or not db.has_table("fates"):
            raise NotReplayable("not a realtime run's database (no consensus fates to replay)")
        lost = lost_robots(meta)
        if lost:
            raise NotReplayable(f"the run lost or restarted a node ({'; '.join(lost)}), which a replay cannot "
                                "reproduce (it runs every robot through every epoch)")
        n, L = scenario.team.n, scenario.team.L
        truth = {}
        for k, state, px, py, pz in db.conn.execute("SELECT k, state, px, py, pz FROM truth ORDER BY k"):
            truth[k] = Truth(k, loads(state), np.array([px, py, pz]))
        meas: dict = {}
        for k, i, sensed, z, R in db.conn.execute("SELECT k, robot, sensed, z, R FROM measurements"):
            meas.setdefault(k, {})[i] = (loads(z) if sensed else None, loads(R))
        plans = [Plan(p["ver"], p["activate_at"], loads(p["adjacency"]).astype(bool), loads(p["weights"]),
                      loads(p["positions"]), p["strategy"], p["robot"], p["epoch"]) for p in db.plans() if p["ver"] > 0]
        rounds = {(r["k"], r["robot"]): r["rounds"] for r in db.rounds()}
        fates = db.fates()
        scripts: dict = {i: {} for i in range(n)}
        for k, i, ver in db.conn.execute("SELECT k, robot, plan_ver FROM estimates ORDER BY k, robot"):
            if (k, i) not in rounds:
                raise NotReplayable(f"robot {i}'s rounds of epoch {k} are not recorded")
            scripts[i][k] = (ver, rounds[(k, i)], fates.get((k, i), {}))
        # the epochs the team recorded. When the run was cut short (Ctrl-C, a database still being
        # written), the epochs in progress have their truth and some robots' estimates, or none:
        # left out (at most CUT_TAIL of them; a robot missing from more is a gap, below)
        epochs = 1 + max((k for per_robot in scripts.values() for k in per_robot), default=-1)
        # a run that ended cleanly (every epoch's truth, no failure) was not cut short: a robot
        # missing from its last epochs is a gap like any other
        recorded = 1 + max(truth, default=-1)  # the epochs with a truth
        ended = recorded == scenario.time.T and not meta_json(meta, "failures", [])
        tail = 0
        while (not ended and tail < CUT_TAIL and epochs - tail > 0
               and any(epochs - 1 - tail not in scripts[i] for i in range(n))):
            tail += 1
        epochs -= tail
        if epochs == 0:
            raise NotReplayable("no tracker estimate recorded: nothing to replay")
        cut = max(0, recorded - epochs)
        gaps: dict[int, list[int]] = {}  # robot -> the epochs without its estimate
        for k in range(epochs):
            if k not in truth or len(meas.get(k, {})) != n:
                raise NotReplayable(f"epoch {k} has no {'truth' if k not in truth else 'measurements'} recorded "
                                    "(the target was lost there), which a replay cannot reproduce")
            for i in range(n):
                if k not in scripts[i]:
                    gaps.setdefault(i, []).append(k)
        if gaps:  # a robot frozen, or lost by a launcher that did not record it (--no-spawn)
            raise NotReplayable(f"{_gaps(gaps, epochs)}: the run lost, froze or restarted it, which a replay "
                                "cannot reproduce (it runs every robot through every epoch)")
        if any(len(f) != L for per_k in fates.values() for f in per_k.values()):
            raise NotReplayable(f"fates of another length than L = {L}")
        return Record(scenario, epochs, truth, meas, plans, scripts, cut)
    finally:
        db.conn.close()


class RecordedTarget:
    """The target of a replay: the recorded truth and measurements of epoch k, published on the
    launcher's ``go`` (k = 0) and once every robot's heartbeat of k - 1 is in; ``end`` after the last."""

    def __init__(self, record: Record, keys: Keys):
        self.record = record
        self.keys = keys
        self.n = record.scenario.team.n
        self.k = -1
        self._hb: set[int] = set()

    def subscriptions(self) -> list[str]:
        return [self.keys.control, self.keys.all_heartbeats]

    def on_message(self, key: str, msg, now: float) -> Outgoing:
        if isinstance(msg, Control) and msg.command == "go" and self.k < 0:
            return self._next()
        if isinstance(msg, Heartbeat) and msg.k == self.k:
            self._hb.add(msg.robot)
            if len(self._hb) == self.n:
                return self._next()
        return []

    def on_tick(self, now: float) -> Outgoing:
        return []

    def _next(self) -> Outgoing:
        self.k += 1
        self._hb = set()
        k = self.k
        if k >= self.record.epochs:
            return [(self.keys.control, Control("end", value=float(k - 1)))]
        out: Outgoing = [(self.keys.truth, self.record.truth[k])]
        for i, (z, R) in sorted(self.record.measurements[k].items()):
            out.append((self.keys.measurement(i), Measurement(k, i, z, R)))
        return out


@dataclass
class Replay:
    record: Record
    db: RunDatabase
    robots: list
    wall_time: float


def replay(path: str | Path, out: str | Path = ":memory:", record: Record | None = None) -> Replay:
    """Replay the realtime run recorded in ``path`` in memory; its record goes to ``out``.
    ``record``: :func:`load_record` of ``path`` already (the command line reads it first)."""
    t0 = time.perf_counter()
    record = record if record is not None else load_record(path)
    scenario = record.scenario.replace(run={"mode": "lockstep"})
    keys = Keys()
    bus = InMemoryBus()
    db = RunDatabase(out)
    recorder = RecorderNode(scenario, db, keys)
    robots = [RobotNode(i, scenario, keys, replay=record.scripts[i]) for i in range(scenario.team.n)]
    hosts = [NodeHost(recorder, bus.endpoint()), NodeHost(RecordedTarget(record, keys), bus.endpoint())]
    hosts += [NodeHost(r, bus.endpoint()) for r in robots]
    for host in hosts:
        host.start()
    ctl = bus.endpoint()
    for plan in record.plans:  # every plan before the first epoch: each robot adopts the recorded one
        ctl.publish(keys.plan, plan)
    bus.run_until_idle()
    ctl.publish(keys.control, Control("go"))
    while not bus.idle and db.failure is None:
        bus.run_until_idle(max_messages=2000)
    if db.failure is None:
        recorder.close(robot_counters(robots))
        db.set_meta("replay_of", str(path))
        db.commit()
    if db.failure is not None:  # a full disk, a file size limit: the rows written were rolled back
        db.conn.close()
        raise StorageError(f"the replay's database {out} could not be written: "
                           f"{db.failure.removesuffix(f' ({db.path})')}")
    if recorder.epochs_written != record.epochs:
        db.conn.close()  # the command line removes the file it was writing
        raise NotReplayable(f"replay stalled after {recorder.epochs_written} of {record.epochs} epochs")
    return Replay(record, db, robots, time.perf_counter() - t0)


def largest_difference(recorded: RunDatabase, replayed: RunDatabase, epochs: int | None = None) -> float:
    """The largest absolute difference between two runs' estimates (states and covariances), over
    their first ``epochs`` epochs (None: all; a replay leaves out the epochs a run was cut short in)."""
    def rows(db):
        query = "SELECT k, robot, state, P FROM estimates"
        return {(k, i): (loads(x), loads(P)) for k, i, x, P in db.conn.execute(query)
                if epochs is None or k < epochs}

    a, b = rows(recorded), rows(replayed)
    if a.keys() != b.keys():
        raise TrackingError(f"the runs have different (epoch, robot) rows: {sorted(a.keys() ^ b.keys())[:5]}")
    return max((float(max(np.max(np.abs(a[key][0] - b[key][0])), np.max(np.abs(a[key][1] - b[key][1]))))
                for key in a), default=0.0)


def _remove_new(out: str) -> None:
    """The incomplete replay database ``out`` (a file this command created: ``--out`` is refused
    when it exists) and its journal, so that the same command can run again."""
    if out != ":memory:":
        for p in (Path(out), Path(f"{out}-journal")):
            if p.is_file():
                with contextlib.suppress(OSError):  # a read-only disk: there is nothing of it there
                    p.unlink()


def main(argv: list[str] | None = None) -> int:
    ap = OneLineParser(prog="python -m orchestration.fates",
                       description="Replay a realtime run in memory from its consensus fates.")
    ap.add_argument("db", type=Path, help="the realtime run's run.sqlite, or its run folder")
    ap.add_argument("--out", default=":memory:", help="the replay's run database, a new file (default: in memory)")
    args = ap.parse_args(argv)
    args.db = run_database(args.db)
    if not args.db.is_file():
        print(f"replay: {args.db}: no run database there", file=sys.stderr)
        return 2
    if args.out != ":memory:" and Path(args.out).exists():
        print(f"replay: bad option: --out: {args.out} exists; give the path of a new file", file=sys.stderr)
        return 2
    # a path through a file is bad input, not a storage failure (it was exit 3, 'cannot be created: File exists')
    not_folder = next((p for p in Path(args.out).parents if p.exists() and not p.is_dir()), None)
    if args.out != ":memory:" and not_folder is not None:
        print(f"replay: bad option: --out: {not_folder} is not a directory; give the path of a new file",
              file=sys.stderr)
        return 2
    try:  # the record first: what goes wrong here is the input's, and nothing is written yet
        record = load_record(args.db)
    except NotReplayable as exc:  # a run database, of a run a replay cannot reproduce
        print(f"replay: {args.db}: cannot be replayed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"replay: interrupted while reading {args.db}; nothing written", file=sys.stderr)
        return 1
    except (ConfigError, sqlite3.DatabaseError, KeyError, ValueError) as exc:
        # not a run database, one without its scenario, a stored scenario that no longer loads, ...
        print(f"replay: {args.db}: {unreadable(args.db, exc)}", file=sys.stderr)
        return 2
    except (TrackingError, OSError) as exc:
        print(f"replay: {args.db}: {exc}", file=sys.stderr)
        return 2
    try:
        rep = replay(args.db, args.out, record)
    except NotReplayable as exc:  # the replay stalled
        _remove_new(args.out)
        print(f"replay: {args.db}: cannot be replayed: {exc}", file=sys.stderr)
        return 1
    except StorageError as exc:  # --out cannot take the replay (full, read-only, a size limit)
        _remove_new(args.out)
        print(f"replay: --out: {exc}", file=sys.stderr)
        return 3
    except KeyboardInterrupt:  # Ctrl-C: as a replay that ends short, no --out left to refuse the next one
        _remove_new(args.out)
        print("replay: interrupted" + ("" if args.out == ":memory:" else f"; the incomplete {args.out} removed"),
              file=sys.stderr)
        return 1
    except BaseException:  # a bug of the replay, not the input's: its traceback, and no --out left behind
        _remove_new(args.out)
        raise
    recorded = open_existing(args.db)
    try:
        diff = largest_difference(recorded, rep.db, rep.record.epochs)
    finally:
        recorded.conn.close()
    first, cut = rep.record.epochs, rep.record.cut
    left_out = ""
    if cut:
        which = f"epoch {first} has" if cut == 1 else f"epochs {first}-{first + cut - 1} have"
        left_out = (f" ({which} the truth but not every robot's estimate: the run was cut short there, or is "
                    "still being recorded)")
    print(f"replayed {rep.record.epochs} epochs of {rep.record.scenario.team.n} robots in {rep.wall_time:.2f} s; "
          f"largest difference from the recorded estimates: {diff:.3g}{left_out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
