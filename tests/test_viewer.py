"""The viewer (issue 17): what it draws against the run database, its recordings read back, the
database-to-.rrd conversion, and that it costs the team nothing (a killed viewer changes nothing)."""

from __future__ import annotations

import importlib.util
import json
import math
import os
import signal
from pathlib import Path

import numpy as np
import pytest

from common.scenario import config
from common.wire.messages import Plan
from orchestration.engine import run_in_memory
from orchestration.rundb import RunDatabase, deterministic_contents, open_existing
from orchestration.viewer import node as vn
from orchestration.viewer.node import ListSink, ViewerNode, active_plan, position_ellipse, weight_colour

T = 30
SEED_TABLES = ("truth", "measurements", "estimates", "centralized", "events")


def scenario(**over) -> config.Scenario:
    base = {"time": {"T": T}, "deterioration": {"every": 10}, "reconfig": {"strategy": "greedy"}}
    for k, v in over.items():
        base.setdefault(k, {}).update(v)
    return config.load("paper-n5", base)


@pytest.fixture(scope="module")
def watched(tmp_path_factory):
    """An in-memory run with a viewer drawing into a ListSink, and its database."""
    path = tmp_path_factory.mktemp("watched") / "run.sqlite"
    sc = scenario()
    sink = ListSink()
    viewer = ViewerNode(sc, sink)
    run = run_in_memory(sc, path, observers=(viewer,))
    run.db.close()
    return sc, sink, viewer, path


def rows(path, q):
    db = open_existing(path)
    try:
        return db.conn.execute(q).fetchall()
    finally:
        db.conn.close()


# --- pure ----------------------------------------------------------------------------------------
def test_position_ellipse_is_the_rotated_sigma_ellipse():
    theta, a, b = 0.6, 3.0, 0.5  # standard deviations along the rotated axes
    R = np.array([[math.cos(theta), -math.sin(theta)], [math.sin(theta), math.cos(theta)]])
    P = np.eye(4)
    P[:2, :2] = R @ np.diag([b ** 2, a ** 2]) @ R.T  # eigh orders the eigenvalues ascending
    half, angle = position_ellipse(P, sigmas=2.0)
    assert np.allclose(half, [2 * b, 2 * a])
    assert math.isclose(math.remainder(angle - theta, math.pi), 0.0, abs_tol=1e-12)  # an axis: up to pi


def test_link_colours_and_the_plan_in_force():
    assert weight_colour(0.0) == (70, 110, 230) and weight_colour(0.5) == (250, 200, 20) == weight_colour(0.9)
    A, W = np.zeros((2, 2), bool), np.eye(2)
    plans = {0: Plan(0, 0, A, W), 1: Plan(1, 11, A, W), 2: Plan(2, 21, A, W)}
    assert [active_plan(plans, k).ver for k in (0, 10, 11, 20, 21, 99)] == [0, 0, 1, 1, 2, 2]


def test_the_viewer_logic_imports_neither_zenoh_nor_rerun():
    import subprocess
    import sys

    code = ("import sys, orchestration.viewer.node, orchestration.viewer.replay, orchestration.viewer.launch\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] in ('zenoh', 'rerun', 'cvxpy')))")
    assert subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True).stdout.strip() == "[]"


# --- the node against the run database (no Rerun) ------------------------------------------------
def test_every_epoch_is_drawn_with_the_values_of_the_run_database(watched):
    sc, sink, viewer, path = watched
    n = sc.team.n
    assert viewer.epochs_drawn == T and viewer.stats["late"] == 0
    assert {p for _, p, _, _ in sink.calls} == vn.entity_paths(n, planned=True)
    assert sink.epochs(vn.TARGET) == [k for (k,) in rows(path, "SELECT k FROM truth ORDER BY k")]
    for i in range(n):
        db = rows(path, f"SELECT k, trace_P, trace_R FROM estimates WHERE robot = {i} ORDER BY k")
        assert [(k, f["value"]) for k, p, _, f in sink.calls if p == vn.robot_p(i)] == [(k, p) for k, p, _ in db]
        assert [f["value"] for k, p, _, f in sink.calls if p == vn.robot_r(i)] == [r for _, _, r in db]
    central = rows(path, "SELECT k, trace_P, err FROM centralized ORDER BY k")  # the recorder's own filter
    assert [(k, f["value"]) for k, p, _, f in sink.calls if p == vn.CENTRAL_P] == [(k, tr) for k, tr, _ in central]
    assert np.allclose([f["value"] for _, p, _, f in sink.calls if p == vn.CENTRAL_ERR], [e for *_, e in central])
    worst = rows(path, "SELECT k, MAX(err) FROM estimates GROUP BY k ORDER BY k")
    assert np.allclose([f["value"] for _, p, _, f in sink.calls if p == vn.MAX_ERR], [e for _, e in worst])


def test_links_follow_the_plans_and_events_are_logged(watched):
    sc, sink, viewer, path = watched
    db = open_existing(path)
    plans, events = db.plans(), db.events()
    db.conn.close()
    assert len(plans) == 3 and len(events) == 2
    links = {k: f for k, p, _, f in sink.calls if p == vn.LINKS}
    for plan in plans:
        k = plan["activate_at"]
        A = np.array(json.loads(plan["adjacency"]), bool)
        assert len(links[k]["strips"]) == int(np.triu(A, 1).sum())  # every link of the plan in force
        W = np.array(json.loads(plan["weights"]))
        assert sorted(links[k]["labels"]) == sorted(f"{W[i, j]:.2f}" for i, j in zip(*np.nonzero(np.triu(A, 1))))
    first_moves = plans[1]["activate_at"]
    assert min(sink.epochs(vn.PLANNED)) == first_moves  # planned positions from the first plan that has them
    texts = [f["text"] for _, p, _, f in sink.calls if p == vn.EVENTS]
    assert sum("deteriorated" in t for t in texts) == len(events)
    assert [t for t in texts if "plan v" in t and "active from" in t][-1].startswith(f"epoch {plans[2]['epoch']}")


def test_the_viewer_changes_nothing_in_the_run(tmp_path, watched):
    run_in_memory(scenario(), tmp_path / "plain.sqlite").db.close()
    assert deterministic_contents(tmp_path / "plain.sqlite") == deterministic_contents(watched[3])


def test_a_late_viewer_draws_from_where_it_joined_without_a_centralized_filter():
    sc = scenario()
    sink = ListSink()

    class Late(ViewerNode):  # what a viewer started at epoch 12 receives
        def on_message(self, key, msg, now):
            return [] if getattr(msg, "k", 99) < 12 else super().on_message(key, msg, now)

    viewer = Late(sc, sink)
    run_in_memory(sc, observers=(viewer,))
    assert sink.epochs(vn.TARGET) == list(range(12, T))
    assert vn.CENTRAL_P not in {p for _, p, _, _ in sink.calls}
    assert any("joined at epoch 12" in f["text"] for _, p, _, f in sink.calls if p == vn.EVENTS)


def test_a_message_that_does_not_fit_the_team_is_counted_and_dropped(watched, caplog):
    """A plan for 4 robots, a heartbeat with a 1-value state, a measurement with a 1 x 1 R (each
    well-formed on the wire: a fuzzer, a forgery, or the viewer given another run's scenario, the
    default n = 6 beside a team of 5): counted, logged, dropped; every epoch is drawn. Each ended
    the viewer when its epoch was drawn (IndexError: index 4 is out of bounds for axis 1 with
    size 4, live and again at its close)."""
    from common.maths.graphs import line_graph, metropolis_weights
    from common.wire.messages import Heartbeat, Measurement
    from orchestration.viewer.replay import draw, read_run

    sc, rows = read_run(watched[3])
    four = line_graph(4)
    rows["plans"].setdefault(2, []).append(Plan(99, 3, four, metropolis_weights(four)))
    rows["hbs"][4][1] = Heartbeat(4, 1, 1.0, np.eye(1), np.zeros(1), np.eye(1), np.zeros(3), 0, False)
    rows["meas"][5][1] = Measurement(5, 1, np.zeros(1), np.eye(1))
    sink = ListSink()
    with caplog.at_level("WARNING", logger="orchestration.viewer.node"):
        viewer = draw(sc, rows, sink)
    assert sink.epochs(vn.TARGET) == list(range(T)) and viewer.epochs_drawn == T
    assert viewer.stats["malformed"] == 3 and 99 not in viewer.plans
    assert "Plan for 4 robots; the scenario has 5 (is --scenario-json the run's?)" in caplog.text, caplog.text
    viewer.add_plan(Plan(100, 3, four, metropolis_weights(four)))  # a late joiner's query for the plan in force
    assert viewer.stats["malformed"] == 4 and 100 not in viewer.plans


def test_deaths_are_logged_and_every_epoch_still_drawn():
    sc = scenario(deterioration={"every": 100})
    sink = ListSink()
    viewer = ViewerNode(sc, sink)
    run_in_memory(sc, deaths={8: [2]}, observers=(viewer,))
    assert sink.epochs(vn.TARGET) == list(range(T))
    died = [(k, f["text"]) for k, p, _, f in sink.calls if p == vn.EVENTS and "died" in f["text"]]
    assert len(died) == 1 and "robot 2" in died[0][1] and died[0][0] >= 8
    assert all(2 not in [int(lbl[1:]) for lbl in f["labels"]]
               for k, p, _, f in sink.calls if p == vn.ROBOT and k > died[0][0])


# --- Rerun recordings ----------------------------------------------------------------------------
needs_rerun = pytest.mark.skipif(importlib.util.find_spec("rerun") is None,
                                 reason="the view extra is not installed: pip install -e '.[view]'")


def read_rrd(path):
    from orchestration.viewer.rerun_sink import read_rrd

    return read_rrd(path)


def temporal(data: dict) -> dict:
    """The recording without its text log and its Rerun-side row ids: entity -> epoch -> rows."""
    return {p: v for p, v in data.items() if p != vn.EVENTS}


def assert_recording_is_the_run(rrd, db_path, n: int):
    from orchestration.viewer.rerun_sink import verify

    v = verify(rrd)
    assert v.returncode == 0, v.stdout + v.stderr
    data = read_rrd(rrd)
    assert set(data) == vn.entity_paths(n, planned=True)
    truth_k = [k for (k,) in rows(db_path, "SELECT k FROM truth ORDER BY k")]
    for p in data:
        if p not in (vn.EVENTS, vn.PLANNED):
            assert sorted(data[p]) == truth_k, p  # one row per epoch, every epoch of the database
    for i in range(n):
        db = rows(db_path, f"SELECT k, trace_P FROM estimates WHERE robot = {i} ORDER BY k")
        assert [(k, data[vn.robot_p(i)][k][0]["Scalars:scalars"][0]) for k, _ in db] == db
    central = rows(db_path, "SELECT k, trace_P FROM centralized ORDER BY k")
    assert [(k, data[vn.CENTRAL_P][k][0]["Scalars:scalars"][0]) for k, _ in central] == central
    return data


@pytest.fixture(scope="module")
def memory_rrd(tmp_path_factory):
    from orchestration.viewer.rerun_sink import RerunSink

    out = tmp_path_factory.mktemp("rrd")
    sc = scenario()
    run = run_in_memory(sc, out / "run.sqlite", observers=(ViewerNode(sc, RerunSink(sc.team.n, rrd=out / "live.rrd")),))
    run.db.close()
    return out


@needs_rerun
def test_an_in_memory_run_recorded_to_rrd_is_the_run(memory_rrd):
    assert_recording_is_the_run(memory_rrd / "live.rrd", memory_rrd / "run.sqlite", 5)


@needs_rerun
def test_a_run_database_turned_into_rrd_draws_what_the_live_viewer_drew(memory_rrd):
    from orchestration.viewer.__main__ import main

    assert main(["view", str(memory_rrd), "--out", str(memory_rrd / "replay.rrd")]) == 0
    replayed = assert_recording_is_the_run(memory_rrd / "replay.rrd", memory_rrd / "run.sqlite", 5)
    assert temporal(replayed) == temporal(read_rrd(memory_rrd / "live.rrd"))  # value for value


@needs_rerun
def test_view_says_what_is_wrong_in_one_line(tmp_path, capsys):
    from orchestration.viewer.__main__ import main

    assert main(["view", str(tmp_path)]) == 2
    assert "no run database" in capsys.readouterr().err
    with pytest.raises(SystemExit) as bad:  # it was a traceback (ValueError), as live's is not
        main(["view", str(tmp_path), "--log-level", "LOUD"])
    err = capsys.readouterr().err
    assert bad.value.code == 2 and err.count("\n") == 1 and "argument --log-level: log level 'LOUD'" in err, err
    RunDatabase(tmp_path / "run.sqlite").close()  # a database without a scenario: a bad input too
    assert main(["view", str(tmp_path)]) == 2  # it said ('scenario')
    assert "not a run database this version can read (no 'scenario' recorded)" in capsys.readouterr().err


@needs_rerun
def test_view_of_a_database_it_cannot_read_begins_no_recording(tmp_path, capsys, watched):
    """An older run database (its estimates without the ``missing`` column): refused on one line,
    no run.rrd left next to it, an earlier recording at --out as it was. A recording of the
    blueprint alone (130 kB) was left, or written over the earlier one."""
    import shutil
    import sqlite3

    from orchestration.viewer.__main__ import main

    old = tmp_path / "old"
    old.mkdir()
    shutil.copy(watched[3], old / "run.sqlite")
    with sqlite3.connect(old / "run.sqlite") as conn:
        conn.execute("ALTER TABLE estimates DROP COLUMN missing")
    conn.close()
    earlier = tmp_path / "earlier.rrd"
    earlier.write_bytes(b"RRF2 an earlier recording")
    for argv in (["view", str(old)], ["view", str(old), "--out", str(earlier)]):
        assert main(argv) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "not a run database this version can read" in err, err
    assert not (old / "run.rrd").exists()
    assert earlier.read_bytes() == b"RRF2 an earlier recording"


@needs_rerun
def test_view_interrupted_by_ctrl_c_is_one_line_and_leaves_no_recording(tmp_path, capsys, monkeypatch, watched):
    """Ctrl-C during ``viewer view``: one line, exit code 1, the incomplete recording removed. It
    was a KeyboardInterrupt traceback and a recording cut at the epoch it was drawing."""
    from orchestration.viewer.__main__ import main

    draw_epoch = ViewerNode._draw_epoch

    def interrupted(self, k):
        if k == 5:
            raise KeyboardInterrupt
        return draw_epoch(self, k)

    monkeypatch.setattr(ViewerNode, "_draw_epoch", interrupted)
    out = tmp_path / "cut.rrd"
    try:
        assert main(["view", str(watched[3]), "--out", str(out)]) == 1
    except KeyboardInterrupt:  # not out of the test session
        pytest.fail("the interrupt escaped the command line (a traceback)")
    assert capsys.readouterr().err == f"viewer: interrupted; the incomplete recording {out} removed\n"
    assert not out.exists()


@needs_rerun
def test_view_interrupted_while_it_reads_keeps_an_earlier_recording(tmp_path, capsys, monkeypatch, watched):
    """Ctrl-C before the recording begins (the database still being read): the earlier recording
    at --out was never touched, so it stays; the interrupt's cleanup used to remove it."""
    from orchestration.viewer import replay
    from orchestration.viewer.__main__ import main

    def interrupted(db_path):
        raise KeyboardInterrupt

    monkeypatch.setattr(replay, "read_run", interrupted)
    earlier = tmp_path / "earlier.rrd"
    earlier.write_bytes(b"RRF2 an earlier recording")
    assert main(["view", str(watched[3]), "--out", str(earlier)]) == 1
    assert capsys.readouterr().err == f"viewer: interrupted while reading {watched[3]}; nothing written\n"
    assert earlier.read_bytes() == b"RRF2 an earlier recording"


def test_view_without_the_viewer_extra_keeps_an_earlier_recording(tmp_path, capsys, monkeypatch, watched):
    """rerun missing (the viewer extra not installed): one line saying to install it, and the
    earlier recording at --out as it was; the drawing's cleanup used to remove it."""
    import sys

    from orchestration.viewer.__main__ import main

    # import rerun: ImportError (the sink imports it when it is made; its module stays as it is, for
    # a second copy of it would leave later tests patching one class while the run uses the other)
    monkeypatch.setitem(sys.modules, "rerun", None)
    earlier = tmp_path / "earlier.rrd"
    earlier.write_bytes(b"RRF2 an earlier recording")
    assert main(["view", str(watched[3]), "--out", str(earlier)]) == 1
    assert "install the viewer extra" in capsys.readouterr().err
    assert earlier.read_bytes() == b"RRF2 an earlier recording"


@needs_rerun
def test_a_drawing_bug_is_its_traceback_not_a_bad_database_and_leaves_no_recording(tmp_path, monkeypatch, watched):
    """An error while drawing (a bug of ours, not the database's): its own exception, and the
    recording cut where it struck removed; it was 'not a run database this version can read (...)',
    exit code 2, beside a partial recording."""
    from orchestration.viewer.__main__ import main

    draw_epoch = ViewerNode._draw_epoch

    def broken(self, k):
        if k == 3:
            raise ValueError("a drawing bug")
        return draw_epoch(self, k)

    monkeypatch.setattr(ViewerNode, "_draw_epoch", broken)
    out = tmp_path / "cut.rrd"
    with pytest.raises(ValueError, match="a drawing bug"):
        main(["view", str(watched[3]), "--out", str(out)])
    assert not out.exists()


@needs_rerun
@pytest.mark.timeout(120)
def test_the_stop_command_printed_for_the_web_viewer_stops_all_of_it(tmp_path):
    """The web viewer outlives the run; the line that gives its URL says how to stop it, and that
    command stops every process of it (``rerun`` is a wrapper whose child serves the web page)."""
    import re
    import socket
    import subprocess
    import sys
    import time

    root = Path(__file__).resolve().parents[1]
    o = subprocess.run([sys.executable, "run_cluster.py", "--in-memory", "--view", "web", "--T", "5", "--quiet",
                        "--out", str(tmp_path / "run")], cwd=root, capture_output=True, text=True, timeout=100,
                       env=dict(os.environ, PYTHONPATH=str(root)))
    assert o.returncode == 0, o.stderr
    line = next(line for line in o.stderr.splitlines() if line.startswith("web viewer:"))
    port = int(re.search(r"http://127\.0\.0\.1:(\d+)/", line).group(1))
    group = int(re.search(r"(?:pid|process group) (\d+)", line).group(1))
    try:
        stop = re.search(r"stop it with: (kill [^)]*)\)", line)
        subprocess.run(stop.group(1) if stop else f"kill {group}", shell=True, check=True)
        deadline = time.monotonic() + 5
        while time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) != 0:
                    break  # nobody serves the web viewer any more
            time.sleep(0.1)
        else:
            pytest.fail(f"the web viewer still serves on port {port} after: {stop.group(1) if stop else 'kill'}")
    finally:
        try:
            os.killpg(group, signal.SIGKILL)  # whatever is left of it
        except ProcessLookupError:
            pass


# --- over Zenoh: a viewer process next to the cluster --------------------------------------------
def _cluster(out, sc, on_epoch=None):
    from orchestration.cluster import ClusterOptions, run_cluster

    result = run_cluster(sc, ClusterOptions(out=out, pin_cpus="on", view="none", rrd=str(out / "live.rrd")),
                         on_epoch=on_epoch)
    assert result.ok, "\n".join(result.failures) + (out / "logs" / "viewer.log").read_text(errors="replace")
    return result


def assert_same_tables(a, b):
    ca, cb = deterministic_contents(a), deterministic_contents(b)
    for name in SEED_TABLES:
        assert ca[name] == cb[name], name
    key = slice(0, 5)  # ver, activate_at, epoch, robot, strategy
    assert [r[key] for r in ca["plans"]] == [r[key] for r in cb["plans"]]


@needs_rerun
@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_a_zenoh_run_recorded_by_the_viewer_process_is_the_run(tmp_path, memory_rrd):
    result = _cluster(tmp_path, scenario())
    assert result.viewer["up"] and result.viewer["exit_code"] == 0 and not result.viewer["notes"]
    assert_recording_is_the_run(tmp_path / "live.rrd", result.db_path, 5)
    assert_same_tables(result.db_path, memory_rrd / "run.sqlite")


@needs_rerun
@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(180)
def test_killing_the_viewer_mid_run_changes_nothing_in_the_run_database(tmp_path, memory_rrd):
    killed = {}

    def on_epoch(k):
        if k == T // 3 and not killed:
            pid = json.loads((tmp_path / "viewer.json").read_text())["pid"]
            os.killpg(pid, signal.SIGKILL)
            killed["at"] = k

    result = _cluster(tmp_path, scenario(), on_epoch)
    assert killed and result.epochs == T
    assert "exited during the run" in result.viewer["notes"][0]
    assert_same_tables(result.db_path, memory_rrd / "run.sqlite")


@pytest.mark.zenoh
@pytest.mark.timeout(60)
def test_the_viewer_user_reads_everything_and_puts_nothing(tmp_path):
    import subprocess
    import sys
    import time

    from common.transport.cli import ZenohOptions
    from common.transport.zenoh_transport import ZenohTransport
    from common.wire.messages import Control
    from orchestration import security
    from orchestration.preflight import free_port
    from tests.cluster_runs import sees_remote_subscriber

    creds = security.make_credentials(tmp_path, "rt", 2)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = subprocess.Popen([sys.executable, "-m", "orchestration.router", "--listen", endpoint, "--zenoh-config",
                               str(creds.router_config)], stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT,
                              start_new_session=True)
    try:
        def session(name):
            return ZenohTransport(ZenohOptions(connect=(endpoint,), config_file=str(creds.node_configs[name]),
                                               open_timeout=20.0), name=name)

        with session("viewer") as viewer, session("launcher") as launcher:
            got = {"viewer": [], "launcher": []}
            viewer.subscribe("rt/ctl", lambda k, m: got["viewer"].append(m.command))
            launcher.subscribe("rt/ctl", lambda k, m: got["launcher"].append(m.command))
            # each session knows of the other's subscriber before it puts: else its put might
            # never leave it (tests.cluster_runs.sees_remote_subscriber), and the viewer's would
            # pass the test without the router's ACL ever seeing it
            end = time.monotonic() + 10.0
            assert sees_remote_subscriber(launcher.session, "rt/ctl", end - time.monotonic())
            assert sees_remote_subscriber(viewer.session, "rt/ctl", max(0.0, end - time.monotonic()))
            launcher.publish("rt/ctl", Control("from-launcher"))
            viewer.publish("rt/ctl", Control("from-viewer"))  # the router drops it
            end = time.monotonic() + 10.0
            while time.monotonic() < end and "from-launcher" not in got["viewer"]:
                viewer.poll(0.05), launcher.poll(0.05)
            end = time.monotonic() + 1.0  # time for the viewer's put (made after it) to come, were it let through
            while time.monotonic() < end:
                viewer.poll(0.05), launcher.poll(0.05)
        assert "from-launcher" in got["viewer"]  # (its own put it sees locally, inside its session)
        assert got["launcher"] == ["from-launcher"]  # never the viewer's: the router dropped it
    finally:
        os.killpg(router.pid, signal.SIGTERM)
        router.wait(10)


@needs_rerun
@pytest.mark.timeout(60)
def test_the_web_viewer_of_viewer_live_says_how_to_stop_it(capsys):
    """``viewer live --view web`` by hand starts a web viewer that stays up after it exits (as
    run_cluster.py's): its line says so and gives the command that stops it. It gave the URL
    alone, and the page served on after the viewer had gone, with nothing to say how to stop it."""
    import argparse
    import re
    import subprocess

    from orchestration.viewer.__main__ import _start_drawing

    args = argparse.Namespace(view="web", grpc_port=None, web_port=None, info=None, rrd=None)
    node, info = _start_drawing(args, scenario(), None, {})
    try:
        node.sink.close()  # this viewer has gone; the web viewer serves on
        line = capsys.readouterr().out
        stop = re.search(r"stop it with: (kill -- -(\d+))\)", line)
        assert line.startswith("web viewer: http://127.0.0.1:") and "stays up" in line and stop, line
        assert int(stop.group(2)) == info["viewer_pid"]
        subprocess.run(stop.group(1), shell=True, check=True)
    finally:
        try:
            os.killpg(info["viewer_pid"], signal.SIGKILL)
        except ProcessLookupError:
            pass


@needs_rerun
@pytest.mark.timeout(60)
def test_live_with_rrd_alone_records_only_and_needs_no_display(tmp_path, capsys, monkeypatch):
    """``viewer live --rrd PATH`` records without a viewer, as ``run_cluster.py --rrd`` does; without
    --rrd the native viewer is the default, refused at once where there is no display."""
    from orchestration.preflight import free_port
    from orchestration.viewer.__main__ import main

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    dead = ["--connect", f"tcp/127.0.0.1:{free_port()}", "--open-timeout", "1", "--nice", "0"]
    assert main(["live", *dead]) == 2
    assert "no display" in capsys.readouterr().err
    code = main(["live", *dead, "--rrd", str(tmp_path / "live.rrd")])
    err = capsys.readouterr().err
    assert "no display" not in err and "--view" not in err, err
    assert code == 1 and "127.0.0.1" in err, (code, err)  # it went on to the network, where nobody listens
    assert "--zenoh-config" in err  # the hint: a launcher's router wants the viewer's credentials
    assert not (tmp_path / "live.rrd").exists()  # a cluster it cannot join leaves no recording


@needs_rerun
def test_live_and_view_refuse_bad_paths_in_one_line(tmp_path, capsys):
    """A --zenoh-config that is gone (the launcher removes its credentials at the run's end), an
    --rrd or an --out that is a directory: one line, exit code 2, before anything starts."""
    from orchestration.viewer.__main__ import main

    gone = str(tmp_path / "zenoh" / "viewer.json5")
    assert main(["live", "--view", "none", "--rrd", str(tmp_path / "x.rrd"), "--zenoh-config", gone]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--zenoh-config" in err and "Traceback" not in err, err
    assert main(["live", "--rrd", str(tmp_path)]) == 2
    assert "--rrd" in capsys.readouterr().err
    for info in (tmp_path, tmp_path / "x.rrd" / "info.json"):  # a directory; in a folder that is a file
        (tmp_path / "x.rrd").write_bytes(b"RRF2")
        assert main(["live", "--view", "none", "--rrd", str(tmp_path / "y.rrd"), "--info", str(info),
                     "--connect", "tcp/127.0.0.1:1", "--open-timeout", "0.5"]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "bad option: --info:" in err, err
    RunDatabase(tmp_path / "run.sqlite").close()
    assert main(["view", str(tmp_path), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "--out" in err and "directory" in err, err
    (tmp_path / "run.rrd").mkdir()  # the default recording's path, not given (a read-only run folder likewise)
    assert main(["view", str(tmp_path)]) == 2
    err = capsys.readouterr().err  # it said "bad option: --out: ..." alone, to a user who gave no --out
    assert err.count("\n") == 1 and "is where the recording goes without --out; give --out another path" in err, err
