"""A recorded run database into the viewer: every past run can be watched.

The run database's rows become the messages the viewer would have seen (truth, measurements,
heartbeats per epoch; plans at the epoch they were decided; events; deaths from the ``deaths``
table), in epoch order, and go through the same :class:`~orchestration.viewer.node.ViewerNode` as a
live run's, so a recording made live and one made afterwards draw the same entities.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common.scenario.config import Scenario
from common.wire.messages import EventReport, Heartbeat, Measurement, Plan, Truth
from orchestration.rundb import loads, open_existing
from orchestration.viewer.node import Sink, ViewerNode


def scenario_of(db) -> Scenario:
    meta = db.meta()
    data = json.loads(meta["scenario"])  # not a table: from_dict says so
    return Scenario.from_dict(data, name=data.get("name", "recorded") if isinstance(data, dict) else "recorded")


def read_run(db_path: str | Path) -> tuple[Scenario, dict]:
    """The run's scenario and the messages of the run database at ``db_path``, per kind and epoch:
    read whole before anything is drawn, so that a database this version cannot read (another
    version's layout) fails before a recording is begun."""
    db = open_existing(db_path)
    try:
        scenario = scenario_of(db)
        c = db.conn
        truth = {k: Truth(k, loads(st), np.array([px, py, pz], float))
                 for k, st, px, py, pz in c.execute("SELECT k, state, px, py, pz FROM truth ORDER BY k")}
        meas: dict[int, list] = {}
        for k, i, sensed, z, R in c.execute("SELECT k, robot, sensed, z, R FROM measurements ORDER BY k, robot"):
            meas.setdefault(k, []).append(Measurement(k, i, loads(z) if sensed else None, loads(R)))
        hbs: dict[int, list] = {}
        for k, i, st, P, tr_R, sensed, ver, px, py, pz, missing in c.execute(
                "SELECT k, robot, state, P, trace_R, sensed, plan_ver, px, py, pz, missing FROM estimates "
                "ORDER BY k, robot"):
            P = loads(P)
            hbs.setdefault(k, []).append(Heartbeat(k, i, float(tr_R), np.zeros_like(P), loads(st), P,
                                                   np.array([px, py, pz], float), int(ver), bool(sensed),
                                                   int(missing or 0)))
        plans: dict[int, list] = {}
        for p in db.plans():
            if p["ver"] == 0:
                continue  # the initial plan: the node knows it from the scenario
            plans.setdefault(max(p["epoch"], 0), []).append(Plan(
                p["ver"], p["activate_at"], loads(p["adjacency"]).astype(bool), loads(p["weights"]),
                loads(p["positions"]), p["strategy"] or "", p["robot"], p["epoch"]))
        events: dict[int, list] = {}
        for e in db.events():
            events.setdefault(e["k"], []).append(EventReport(
                e["k"], e["robot"], e["trace_R_before"], e["trace_R_after"], e["strategy"], e["status"],
                e["plan_ver"], float("nan") if e["objective"] is None else e["objective"], e["solve_time"] or 0.0,
                e["message"] or ""))
        deaths: dict[int, list] = {}
        for d in db.deaths():
            deaths.setdefault(int(d["epoch"]), []).append(d)
    finally:
        db.conn.close()
    return scenario, {"truth": truth, "meas": meas, "hbs": hbs, "plans": plans, "events": events, "deaths": deaths}


def draw(scenario: Scenario, rows: dict, sink: Sink) -> ViewerNode:
    """The messages of :func:`read_run` through a viewer node drawing into ``sink``, in epoch order; closes it."""
    node = ViewerNode(scenario, sink)
    truth, meas, hbs, plans, events, deaths = (rows[k] for k in ("truth", "meas", "hbs", "plans", "events", "deaths"))
    last = max([*truth, *meas, *hbs, *plans, *events, *deaths], default=-1)
    for k in range(last + 1):
        if k in truth:
            node.on_message("truth", truth[k], 0.0)
        for d in deaths.get(k, []):
            how = d["signal"] or ("liveliness lost" if d["exit_code"] is None else f"exit code {d['exit_code']}")
            node.note(f"{d['node']} (pid {d['pid']}) died ({how}): {d['action']}", "ERROR", at=k)
        for m in meas.get(k, []):
            node.on_message("meas", m, 0.0)
        for hb in hbs.get(k, []):
            node.on_message("heartbeat", hb, 0.0)
        for e in events.get(k, []):
            node.on_message("event", e, 0.0)
        for p in plans.get(k, []):
            node.on_message("plan", p, 0.0)
    node.close()
    return node


def replay(db_path: str | Path, sink: Sink) -> ViewerNode:
    """Feed the run database at ``db_path`` through a viewer node drawing into ``sink``; closes it."""
    return draw(*read_run(db_path), sink)


def rrd_sink(db_path: str | Path, rrd_path: str | Path, scenario):
    """The sink that records the run database at ``db_path`` into ``rrd_path`` (rerun is imported
    here: without the viewer extra, an ImportError before anything is written)."""
    from orchestration.viewer.rerun_sink import RerunSink

    return RerunSink(scenario.team.n, rrd=rrd_path, name=f"run {Path(db_path).parent.name}")

