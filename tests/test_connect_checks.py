"""What the launcher checks on a ``--connect`` router before it starts anything
(:func:`orchestration.preflight.check_router`): a Zenoh session opens there, and the run's prefix
is not another run's. Two runs on one prefix used to record each other's messages and both
exit 0; a port that accepts TCP but is no Zenoh router used to start every node, then fail
with exit 1 after 15 s and leave a folder holding a "run"."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("zenoh")

from common.transport.cli import ZenohOptions  # noqa: E402
from orchestration.preflight import free_port  # noqa: E402
from tests.cluster_runs import leftover_nodes  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
ENV = dict(os.environ, PYTHONPATH=str(ROOT))


@pytest.fixture
def router(tmp_path):
    """A router of this test's own on a free loopback port: its endpoint."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open(tmp_path / "router.log", "wb") as log:
        proc = subprocess.Popen([sys.executable, "-m", "orchestration.router", "--listen", endpoint], cwd=ROOT,
                                env=ENV, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    try:
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(10)


def _launch(out: Path, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "run_cluster.py", "--quiet", "--T", "20", "--out", str(out), *extra],
                          cwd=ROOT, env=ENV, capture_output=True, text=True, timeout=120)


def _one_line(res: subprocess.CompletedProcess, flag: str) -> str:
    assert res.returncode == 2, (res.returncode, res.stderr)
    assert "Traceback" not in res.stderr + res.stdout
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"bad option: {flag}: "), res.stderr
    return lines[0]


@pytest.mark.timeout(120)
def test_a_prefix_another_runs_node_is_alive_under_is_refused_before_anything_starts(router, tmp_path):
    from common.transport.zenoh_transport import ZenohTransport

    other = ZenohTransport(ZenohOptions(connect=(router,), open_timeout=20), name="other-run")
    try:
        other.declare_liveliness("rt/alive/robot/0")  # another run's robot 0, on the default prefix
        time.sleep(0.3)
        out = tmp_path / "second"
        line = _one_line(_launch(out, "--connect", router), "--prefix")
        assert f"'rt' is in use at {router}: robot/0 is alive there" in line
        assert leftover_nodes(str(out)) == [] and not (out / "run.sqlite").exists()
        # refused before --overwrite removes anything: the earlier run in that folder stays
        earlier = tmp_path / "earlier"
        earlier.mkdir()
        (earlier / "run.sqlite").write_bytes(b"an earlier run")
        (earlier / "summary.json").write_text("{}")
        _one_line(_launch(earlier, "--connect", router, "--overwrite"), "--prefix")
        assert (earlier / "run.sqlite").read_bytes() == b"an earlier run" and (earlier / "summary.json").exists()
        # with a prefix of its own the same run goes ahead, on the same router
        res = _launch(tmp_path / "own", "--connect", router, "--prefix", "mine")
        assert res.returncode == 0, res.stderr
    finally:
        other.close()


@pytest.mark.timeout(120)
def test_with_nodes_started_elsewhere_only_another_launcher_on_the_prefix_is_refused(router, tmp_path):
    from common.transport.zenoh_transport import ZenohTransport
    from orchestration import preflight

    other = ZenohTransport(ZenohOptions(connect=(router,), open_timeout=20), name="other-run")
    try:
        other.declare_liveliness("rt/alive/robot/0")  # this run's own robot, started by hand: expected
        time.sleep(0.3)
        preflight.check_router((router,), "rt", None, spawn=False, python=sys.executable)
        other.declare_liveliness("rt/alive/launcher/0")  # another launcher: refused
        time.sleep(0.3)
        with pytest.raises(preflight.UsageError) as err:
            preflight.check_router((router,), "rt", None, spawn=False, python=sys.executable)
        assert err.value.field == "--prefix" and "launcher/0 is alive there" in str(err.value)
    finally:
        other.close()


@pytest.mark.timeout(60)
def test_a_port_that_accepts_connections_but_is_no_zenoh_router_is_bad_input_before_any_node(tmp_path):
    port = free_port()
    web = subprocess.Popen([sys.executable, "-m", "http.server", str(port), "--bind", "127.0.0.1"], cwd=tmp_path,
                           stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while time.monotonic() < deadline:
            try:
                import socket

                socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
                break
            except OSError:
                time.sleep(0.1)
        out = tmp_path / "run"
        t0 = time.monotonic()
        line = _one_line(_launch(out, "--connect", f"tcp/127.0.0.1:{port}"), "--connect")
        assert time.monotonic() - t0 < 40
        assert ("accepts connections, but no Zenoh session opened there within 10 s (is it a Zenoh router? does it "
                "need credentials: --zenoh-config?)") in line
        assert leftover_nodes(str(out)) == [] and not (out / "run.sqlite").exists()
    finally:
        web.terminate()
        web.wait(10)


@pytest.mark.timeout(120)
def test_a_launcher_waiting_for_nodes_started_elsewhere_says_whom_it_waits_for(router, tmp_path, monkeypatch, caplog):
    """It said nothing for the 90 s of its start-up barrier."""
    from common.scenario import config
    from orchestration import cluster

    monkeypatch.setattr(cluster, "STARTUP_WAITING", 0.5)
    with caplog.at_level("WARNING", logger="orchestration.cluster"):
        res = cluster.run_cluster(config.load("paper-n5", {"time": {"T": 5}}),
                                  cluster.ClusterOptions(out=tmp_path / "run", connect=(router,), spawn=False,
                                                         startup_timeout=3.0))
    assert not res.ok and res.failures[0].startswith("startup barrier: missing base/0, robot/0, ")
    waiting = [r.getMessage() for r in caplog.records if "still waiting for" in r.getMessage()]
    assert len(waiting) == 1
    assert waiting[0].startswith(f"start-up: still waiting for base/0, robot/0, robot/1, robot/2, robot/3, robot/4, "
                                 f"target/0 at {router} (started elsewhere")


@pytest.mark.timeout(60)
def test_a_relative_zenoh_config_is_read_from_where_the_user_is(router, tmp_path, monkeypatch):
    """The probe runs in the repository; the path the user gave is theirs (README: paths are taken
    relative to the folder you run in)."""
    from orchestration import preflight

    (tmp_path / "mine.json5").write_text('{mode: "client"}')
    monkeypatch.chdir(tmp_path)
    preflight.check_router((router,), "rt", "mine.json5", spawn=True, python=sys.executable)


def test_an_endpoint_that_is_not_utf8_is_refused_naming_the_flag():
    """argv bytes that are not UTF-8 arrive as surrogates: the launcher said only "bad option:
    encoding with 'idna' codec failed (...)", naming no flag, and a node shell or the router
    "zenoh configuration: Json5Err(...)"; the endpoint check refuses it, for every process."""
    from common.errors import UsageError
    from orchestration import preflight

    bad = b"tcp/h\xc3:7447".decode("utf-8", "surrogateescape")
    with pytest.raises(UsageError) as exc:
        preflight.check_connect([bad])
    assert str(exc.value).startswith("--connect: endpoint ") and "must be valid UTF-8" in str(exc.value), exc.value
    with pytest.raises(ValueError, match="must be valid UTF-8"):
        ZenohOptions(connect=(bad,))
