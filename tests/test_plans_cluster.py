"""Plans over Zenoh (issue 14): forged plans put with every credential of a run change nothing, and
realtime plans take effect at their activation epoch on every robot (or are counted late)."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("zenoh")

from common.maths.graphs import complete_graph  # noqa: E402
from common.scenario import config  # noqa: E402
from common.transport.cli import ZenohOptions  # noqa: E402
from common.wire import signing
from common.wire.keys import Keys  # noqa: E402
from common.wire.messages import Plan  # noqa: E402
from orchestration.cluster import ClusterOptions, run_cluster  # noqa: E402
from orchestration.rundb import open_existing  # noqa: E402
from orchestration.summary import summarize  # noqa: E402
from tests.cluster_runs import sees_remote_subscriber  # noqa: E402

pytestmark = [pytest.mark.zenoh, pytest.mark.slow, pytest.mark.timeout(240)]

N = 4
FORGERS = ("launcher", "operator", "robot/1", "target/0", "base/0")


def _scenario(mode: str, events, synthesize: bool, T: int = 60) -> config.Scenario:
    return config.load("paper-n5", {"time": {"T": T}, "team": {"n": N},
                                    "deterioration": {"mode": "list", "events": events},
                                    "reconfig": {"strategy": "greedy"}, "formation": {"synthesize": synthesize},
                                    "run": {"mode": mode, "rate_hz": 10.0, "lockstep_timeout": 2.0}})


def _run(out: Path, scenario: config.Scenario, on_epoch=None, **opts):
    result = run_cluster(scenario, ClusterOptions(out=out, **opts), on_epoch=on_epoch)
    if not result.ok:
        logs = "\n".join(f"--- {p.name}\n{p.read_text(errors='replace')[-3000:]}"
                         for p in sorted((out / "logs").glob("*.log")))
        pytest.fail("cluster run failed:\n" + "\n".join(result.failures) + "\n" + logs)
    left = subprocess.run(["pgrep", "-af", str(out)], capture_output=True, text=True).stdout
    assert not [line for line in left.splitlines() if "pgrep" not in line]
    return result


def _forge(out: Path, next_ver: int, activate_at: int) -> None:
    """What somebody holding any one of the run's credential files could try: a well-formed plan
    of the next version (before the base station issues it) and one of version 888, unsigned,
    and one of version 889 signed with a key of their own."""
    from common.transport.zenoh_transport import ZenohTransport

    state = json.loads((out / "cluster.json").read_text())
    keys = Keys(state["prefix"])
    configs = state["credentials"]["node_configs"]
    adj = complete_graph(N).astype(bool)
    own_key = signing.new_signer()

    def forged(ver: int, who: str) -> Plan:
        return Plan(ver, activate_at, adj, np.full((N, N), 1.0 / N), None, f"forged by {who}", 0, activate_at - 1)

    sessions = [(who, ZenohTransport(ZenohOptions(connect=tuple(state["endpoints"]), config_file=configs[who],
                                                  prefix=state["prefix"], open_timeout=5.0), name=f"forger-{who}"))
                for who in FORGERS]
    try:
        # each session first learns of the plan's subscribers (the robots', the recorder's) from
        # the router, else its puts might never leave it (tests.cluster_runs.sees_remote_subscriber):
        # the base station's user must reach them, and the others' puts must reach the router
        # for its ACL to drop them. Not the operator's: the ACL shows it no subscriber but the
        # launcher's on the fault requests, so its puts never leave its session.
        end = time.monotonic() + 10.0
        for who, t in sessions:
            if who != "operator":
                assert sees_remote_subscriber(t.session, keys.plan, max(0.0, end - time.monotonic())), who
        for who, t in sessions:
            t.publish(keys.plan, forged(next_ver, who))
            t.publish(keys.plan, forged(888, who))
            t.publish(keys.plan, own_key(forged(889, who)))
        time.sleep(1.0)  # (the puts leave before the sessions close)
    finally:
        for _, t in sessions:
            t.close()


def test_forged_plans_put_with_every_run_credential_change_nothing(tmp_path):
    out = tmp_path / "forged"
    scen = _scenario("lockstep", [[10, 1], [40, 2]], synthesize=False)
    done = []

    def on_epoch(k: int) -> None:
        if k == 20 and not done:
            done.append(k)
            _forge(out, next_ver=2, activate_at=25)

    res = _run(out, scen, on_epoch)
    assert done
    db = open_existing(res.db_path)
    try:
        plans = db.plans()
        assert [p["ver"] for p in plans] == [0, 1, 2]  # the genuine ones, none overwritten
        assert not [p for p in plans if p["strategy"].startswith("forged")]
        assert plans[2]["epoch"] == 40 and plans[2]["activate_at"] == 41  # issued after the forgeries
        active = {p["ver"]: p["activate_at"] for p in plans}
        rows = db.conn.execute("SELECT k, robot, plan_ver FROM estimates").fetchall()
        assert len(rows) == 60 * N
        for k, robot, ver in rows:  # every robot ran exactly the genuine plans, each from its epoch on
            assert ver == max(v for v, at in active.items() if at <= k), (k, robot, ver)
        recorder = db.meta()["recorder_stats"]
        recorder = json.loads(recorder) if isinstance(recorder, str) else recorder
        # the base station's zenoh user: signature checked (a put just after a session opens may
        # still be lost on a loaded host: DESIGN.md, "joining is the risky moment")
        assert 1 <= recorder["forged_plans"] <= 3
    finally:
        db.conn.close()
    for i in range(N):
        # only the three put with the base station's zenoh user reached a robot (the router's ACL
        # dropped the others), and the signature check dropped all three
        assert 1 <= res.stats[f"robot/{i}"]["node"]["forged_plan"] <= 3, res.stats[f"robot/{i}"]["node"]
    assert not (out / "zenoh").exists()  # credentials and signing key removed with the run
    assert (out / "cluster.json").exists()


def test_realtime_plans_take_effect_at_their_activation_epoch_on_every_robot(tmp_path):
    out = tmp_path / "realtime"
    # the formation synthesis makes the base station take a few epochs' time per plan
    scen = _scenario("realtime", [[10, 1], [25, 2], [40, 3]], synthesize=True)
    res = _run(out, scen, keep_credentials=True)
    key = out / "zenoh" / "plan-signing.key"
    assert key.exists() and stat.S_IMODE(os.stat(key).st_mode) == 0o600  # kept on request
    argv = json.loads((out / "cluster.json").read_text())["processes"]
    assert argv["base/0"]["argv"][argv["base/0"]["argv"].index("--plan-key") + 1] == str(key)
    assert all("--plan-pubkey" in argv[f"robot/{i}"]["argv"] for i in range(N))
    db = open_existing(res.db_path)
    try:
        plans = [p for p in db.plans() if p["ver"] > 0]
        assert [p["epoch"] for p in plans] == [10, 25, 40]
        late = {i: 0 for i in range(N)}
        report = []
        for p in plans:
            assert p["activate_at"] > p["epoch"] + 1  # realtime: chosen when the plan was ready
            for i in range(N):
                (first,) = db.conn.execute("SELECT MIN(k) FROM estimates WHERE robot = ? AND plan_ver >= ?",
                                           (i, p["ver"])).fetchone()
                assert first is not None and first >= p["activate_at"]
                late[i] += first > p["activate_at"]
                report.append((p["ver"], i, p["activate_at"], first))
        summary = summarize(db)
        counters = db.counters()
    finally:
        db.conn.close()
    print("plan, robot, activate_at, first epoch under it:", report)
    for i in range(N):  # a plan took effect after its epoch exactly when the robot counted it late
        assert res.stats[f"robot/{i}"]["node"]["late_plans"] == late[i], (i, report)
    assert summary.late_plans == sum(late.values()) == counters["robot_late_plans"]
    assert sorted(summary.plan_effect_delay) == [p["ver"] for p in plans]
    # on time, with a slow machine's margin: at most one robot-plan of the 12 late (none here, idle)
    assert sum(late.values()) <= 1, report
