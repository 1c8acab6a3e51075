"""Every bad input, as a user gives it on the command line: one line on stderr naming it, exit
code 2, no traceback, nothing left running; a network problem within seconds. And a run whose
database cannot be written (a full file system, a file size limit): the nodes stopped, the
database consistent, a summary of what was recorded, exit code 3."""

from __future__ import annotations

import json
import os
import resource
import socket
import sqlite3
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import pytest

from common.errors import UsageError
from common.scenario import config
from orchestration import preflight
from orchestration.cluster import ClusterOptions
from orchestration.preflight import free_port
from tests.conftest import silent_listener, small_tmpfs

ROOT = Path(__file__).resolve().parents[1]
NODES = ("robot_agent", "base_station", "target_sim", "orchestration.router")
#: s: a network problem is reported within this, Python's start-up and imports included: about
#: 2.5 s here for a --connect nobody answers (2 s of it its retries), twice that on a slow, loaded
#: machine; still less than the 10 s a Zenoh session gets to open, and far from the 90 s barrier
NETWORK_LIMIT = 8.0


def _leftovers(tag: str) -> list[str]:
    """Node processes still running whose command line names ``tag`` (a run folder)."""
    out = subprocess.run(["pgrep", "-af", tag], capture_output=True, text=True).stdout
    return [line for line in out.splitlines() if "pgrep" not in line and any(p in line for p in NODES)]


@dataclass
class Outcome:
    code: int
    stdout: str
    stderr: str
    seconds: float


def _run(argv: list[str], timeout: float = 60.0, **kw) -> Outcome:
    t0 = time.monotonic()
    res = subprocess.run([sys.executable, *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout,
                         env=dict(os.environ, PYTHONPATH=str(ROOT)), **kw)
    return Outcome(res.returncode, res.stdout, res.stderr, time.monotonic() - t0)


def _assert_one_line(o: Outcome, names: str) -> None:
    assert "Traceback" not in o.stderr + o.stdout, o.stderr
    lines = o.stderr.strip().splitlines()
    assert len(lines) == 1, o.stderr
    assert names in lines[0], lines[0]


# --- files a case needs ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict:
    d = tmp_path_factory.mktemp("bad")
    (d / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (d / "folder").mkdir()
    (d / "broken.json").write_text('{"team": {"n": 5')
    (d / "broken.toml").write_text('{mode: "client"\n')
    (d / "list.json").write_text("[1, 2, 3]")
    (d / "a-file").write_text("not a folder")
    (d / "has-db-folder" / "run.sqlite").mkdir(parents=True)
    (d / "has-run").mkdir()
    (d / "has-run" / "run.sqlite").write_bytes(b"")
    (d / "has-logs" / "logs").mkdir(parents=True)
    (d / "logs-a-file").mkdir()
    (d / "logs-a-file" / "logs").write_text("a file of the user's")
    (d / "scenario-json-folder" / "scenario.json").mkdir(parents=True)
    (d / "has-logs" / "logs" / "base_0.log").write_text("a line of an earlier run\n")
    (d / "zenoh.json5").write_text("{mode: 'client'}")
    (d / "typo-faults.txt").write_text("# a schedule\nat=45 kill robot 1  # past T = 40\nat=50 kil robot 1\n")
    (d / "cross-faults.txt").write_text("at=100 kill target\n\n# then\nat=120 kill robot 1\n")
    (d / "events.toml").write_text("[deterioration]\nevents = [[10, 2]]\n")  # without mode = "list"
    good = config.load("paper-n5", {"time": {"T": 5}})
    (d / "good.json").write_text(json.dumps(good.to_dict()))
    return {"dir": d, "out": str(d / "out")}


def _launcher_cases(f: dict) -> dict[str, tuple[list[str], str]]:
    """name -> (run_cluster.py arguments, what the one line must name)."""
    d = f["dir"]
    out = ["--out", f["out"]]
    return {
        # the reading's own words, not wrapped in "not valid TOML: ..." (a ValueError caught too widely)
        "scenario binary": (["--scenario", str(d / "binary.toml"), *out],
                            f"bad configuration: scenario: {d / 'binary.toml'}: not a text file"),
        "scenario directory": (["--scenario", str(d / "folder"), *out], "scenario"),
        "scenario-json missing": (["--scenario-json", str(d / "nope.json"), *out], "--scenario-json"),
        "scenario-json broken": (["--scenario-json", str(d / "broken.json"), *out], "--scenario-json"),
        "scenario-json not an object": (["--scenario-json", str(d / "list.json"), *out], "--scenario-json"),
        "scenario-json with a scenario flag": (["--scenario-json", str(d / "good.json"), "--delay-ms", "20", *out],
                                               "--delay-ms"),
        "scenario-json with --scenario": (["--scenario-json", str(d / "good.json"), "--scenario", "paper", *out],
                                          "--scenario"),
        "faults-file missing": (["--faults-file", str(d / "nope.txt"), *out], "--faults-file"),
        # a bad line was blamed on --fault, with neither the file nor the line
        "faults-file with a typo": (["--faults-file", str(d / "typo-faults.txt"), *out],
                                    f"--faults-file: {d / 'typo-faults.txt'}, line 3: 'at=50 kil robot 1'"),
        "faults-file past T": (["--T", "40", "--faults-file", str(d / "typo-faults.txt"), *out],
                               f"--faults-file: {d / 'typo-faults.txt'}, line 2: "),
        # a line wrong only with an earlier one (after an epoch-timed kill of the target) was named --fault
        "faults-file across lines": (["--fault", "at=5s stop base", "--faults-file", str(d / "cross-faults.txt"), *out],
                                     f"--faults-file: {d / 'cross-faults.txt'}, line 4: 'at=120 kill robot 1'"),
        # read only by --on-death restart: it was silently unread
        "max-restarts without restart": (["--max-restarts", "3", *out],
                                         "--max-restarts: only read with --on-death restart"),
        "max-restarts with its default, in memory": (["--in-memory", "--max-restarts", "5", *out],
                                                     "--max-restarts"),
        # a scenario value another field's value leaves unread: refused, not silently ignored
        "events without mode list": (["--scenario", str(d / "events.toml"), *out],
                                     'deterioration.events: only read with deterioration.mode = "list" '
                                     '(mode is "random")'),
        "ge-p without gilbert_elliott": (["--ge-p", "0.1", *out], "link.ge_p: only read with link.loss_model"),
        "ge-r without gilbert_elliott, in memory": (["--in-memory", "--ge-r", "0.2", *out], "link.ge_r"),
        "distance-scale without a distance model": (["--distance-scale", "2", *out], "link.distance_scale"),
        "out is a file": (["--out", str(d / "a-file")], "--out"),
        "out below a file": (["--out", str(d / "a-file" / "run")], "--out"),
        "out unwritable": (["--out", "/proc/no-such-folder/run"], "--out"),
        "out holds a folder run.sqlite": (["--out", str(d / "has-db-folder")], "--out"),
        # a bare "[Errno 17] File exists", exit 1, even with --overwrite
        "out holds a file logs": (["--out", str(d / "logs-a-file"), "--overwrite"],
                                  f"--out: {d / 'logs-a-file' / 'logs'} is not a directory"),
        # the in-memory run was made and recorded, then "[Errno 21] Is a directory", exit 1
        "out holds a folder scenario.json, in memory": (["--in-memory", "--out", str(d / "scenario-json-folder")],
                                                        f"--out: {d / 'scenario-json-folder' / 'scenario.json'} is "
                                                        "a directory"),
        "out is a file, in memory": (["--in-memory", "--out", str(d / "a-file")], "--out"),
        "out holds a run": (["--out", str(d / "has-run")], "--out"),
        "out holds a run, in memory": (["--in-memory", "--out", str(d / "has-run")], "--out"),
        "out holds node logs": (["--out", str(d / "has-logs")], "--out"),
        "rrd is a directory": (["--rrd", str(d / "folder"), *out], "--rrd"),
        "rrd is a directory, in memory": (["--in-memory", "--rrd", str(d / "folder"), *out], "--rrd"),
        "rrd below a file": (["--rrd", str(d / "a-file" / "x.rrd"), *out], "--rrd"),
        "rrd below a file, in memory": (["--in-memory", "--rrd", str(d / "a-file" / "x.rrd"), *out], "--rrd"),
        "rrd unwritable, in memory": (["--in-memory", "--rrd", "/proc/no-such-folder/x.rrd", *out], "--rrd"),
        "fault, in memory": (["--in-memory", "--fault", "at=2 kill robot 1", *out], "--fault"),
        "faults-file and on-death, in memory": (["--in-memory", "--faults-file", str(d / "good.json"),
                                                 "--on-death", "restart", *out], "--faults-file, --on-death"),
        "garbage, in memory": (["--in-memory", "--garbage", "3", *out], "--garbage"),
        "realtime, in memory": (["--in-memory", "--mode", "realtime", *out], "--mode"),
        "port out of range": (["--port", "99999", *out], "--port"),
        "connect unparsable": (["--connect", "tcp/127.0.0.1", *out], "--connect"),
        "link robot out of range": (["--n", "6", "--link", "0-9=5", *out], "--link"),
        "link bad numbers": (["--link", "0-1=fast", *out], "--link"),
        "node log level": (["--node-log-level", "BOGUS", *out], "--node-log-level"),
        "settle negative": (["--settle", "-1", *out], "--settle"),
        "zenoh-config with auth": (["--zenoh-config", str(d / "zenoh.json5"), *out], "--zenoh-config"),
        "zenoh-config missing": (["--no-auth", "--zenoh-config", str(d / "nope.json5"), *out], "--zenoh-config"),
        "zenoh-config broken": (["--no-auth", "--zenoh-config", str(d / "broken.json"), *out], "--zenoh-config"),
        "n beyond memory": (["--n", "100000", *out], "--force"),  # 6.6 TB: refused on any machine
        "n not a number": (["--n", "many", *out], "--n"),
        "T too large": (["--T", str(2 ** 63), *out], "time.T"),
        "fault line": (["--fault", "at=5 explode robot 1", *out], "--fault"),
        "fault robot out of range": (["--n", "6", "--fault", "at=5s kill robot 9", *out], "[0, 5]"),
        # faults that could never fire
        "fault at a negative epoch": (["--fault", "at=-5 kill robot 1", *out], "--fault: 'at=-5 kill robot 1'"),
        "fault at a negative time": (["--fault", "at=-1s kill base", *out], "--fault: 'at=-1s kill base'"),
        "fault at an epoch beyond T": (["--T", "5", "--fault", "at=500 kill robot 1", *out], "time.T = 5"),
        "fault at epoch T": (["--T", "5", "--fault", "at=5 kill robot 1", *out], "epoch 5 is never reached"),
        "fault after the target's kill": (["--T", "150", "--fault", "at=110 kill target", "--fault",
                                           "at=111 restart target", *out], "'at=<N>s restart target'"),
        "node fault without the nodes": (["--no-spawn", "--connect", "tcp/127.0.0.1:1", "--fault", "at=2s stop base",
                                          *out], "cannot stop one"),
        "no-spawn without a router to share": (["--no-spawn", *out], "--connect"),
        # what acts only on the processes the launcher starts, with none started
        "no-spawn restart": (["--no-spawn", "--connect", "tcp/127.0.0.1:1", "--on-death", "restart", *out],
                             "--on-death: restarts the nodes it started"),
        "no-spawn pinned": (["--no-spawn", "--connect", "tcp/127.0.0.1:1", "--pin-cpus", "on", *out], "--pin-cpus"),
        "no-spawn link": (["--no-spawn", "--connect", "tcp/127.0.0.1:1", "--link", "0-1=40", *out],
                          "--link: is handed to the robots the launcher starts"),
        "no-spawn, own router with credentials": (["--no-spawn", "--port", "24999", *out], "--no-auth"),
        "no-spawn, own router with tls": (["--no-spawn", "--port", "24999", "--no-auth", "--tls", *out],
                                          "--tls: with --no-spawn the launcher's own router would use certificates"),
    }


def _node_cases(f: dict) -> dict[str, tuple[list[str], str]]:
    d = f["dir"]
    sj = ["--scenario-json", str(d / "good.json")]
    return {
        "robot id out of range": (["-m", "robot_agent", *sj, "--id", "9"], "--id"),
        "robot scenario-json missing": (["-m", "robot_agent", "--scenario-json", str(d / "nope.json"), "--id", "0"],
                                        "--scenario-json"),
        # the launcher names the flag; the robot's own shell did not
        "robot link out of range": (["-m", "robot_agent", *sj, "--id", "0", "--link", "0-9=5"],
                                    "--link: link spec '0-9=5'"),
        "robot connect unparsable": (["-m", "robot_agent", *sj, "--id", "0", "--connect", "garbage"], "--connect"),
        "robot self-link": (["-m", "robot_agent", *sj, "--id", "0", "--link", "0-0=3,1"], "--link: "),
        "robot open timeout": (["-m", "robot_agent", *sj, "--id", "0", "--open-timeout", "-1"], "--open-timeout"),
        # accepted: the node then exited 3 saying its parent (pid -5) was gone
        "robot parent pid": (["-m", "robot_agent", *sj, "--id", "0", "--parent-pid", "-5"],
                             "--parent-pid: '-5' is not a process id"),
        # accepted, then a session that never opened: port 0 is a listener's any free port
        "robot connect to port 0": (["-m", "robot_agent", *sj, "--id", "0", "--connect", "tcp/127.0.0.1:0"],
                                    "port 0 (any free port) is for listening"),
        "robot usage": (["-m", "robot_agent", *sj, "--id", "x"], "python -m robot_agent"),
        # a team no host holds: refused before the node allocates (a base station of n = 100 000
        # reached 19.5 GB and took 52 s to fail; a robot's was numpy's traceback)
        "robot team too large": (["-m", "robot_agent", "--n", "10000000000", "--id", "0"],
                                 "team.n: a team of 10000000000 robots does not fit"),
        "base team too large": (["-m", "base_station", "--n", "10000000000"], "a base node holds the team's n x n"),
        "target team too large": (["-m", "target_sim", "--n", "10000000000"], "a target node holds a random stream"),
        # the exact scenario and a flag that would be silently ignored beside it, as the launcher refuses them
        # (a router nobody runs, so a node that starts exits at once: code 1)
        "robot scenario-json with a scenario flag": (["-m", "robot_agent", *sj, "--id", "0", "--n", "9",
                                                      "--connect", "tcp/127.0.0.1:1", "--open-timeout", "1"],
                                                     "--n: cannot be combined with --scenario-json"),
        "base scenario-json with --scenario": (["-m", "base_station", *sj, "--scenario", "paper-n7", "--T", "9",
                                                "--connect", "tcp/127.0.0.1:1", "--open-timeout", "1"],
                                               "--scenario, --T: cannot be combined with --scenario-json"),
        "base scenario-json broken": (["-m", "base_station", "--scenario-json", str(d / "broken.json")],
                                      "--scenario-json"),
        "base log level": (["-m", "base_station", *sj, "--log-level", "LOUD"], "--log-level"),
        "target scenario directory": (["-m", "target_sim", "--scenario", str(d / "folder")], "scenario"),
        "target zenoh-config broken": (["-m", "target_sim", *sj, "--zenoh-config", str(d / "broken.json")],
                                       "zenoh configuration"),
        "router listen unparsable": (["-m", "orchestration.router", "--listen", "tcp/:x"], "--listen"),
        # zenoh's TOML parser speaks in a Rust debug form: its message only
        "robot zenoh-config toml broken": (["-m", "robot_agent", *sj, "--id", "0", "--zenoh-config",
                                            str(d / "broken.toml")], "TOML parsing error: invalid key-value pair"),
    }


@pytest.fixture(scope="module")
def busy_port():
    """A port someone listens on (for the port-in-use case)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        yield s.getsockname()[1]


NETWORK_CASES = ("port in use", "connect to nowhere")


@pytest.fixture(scope="module")
def outcomes(files, busy_port) -> dict[str, Outcome]:
    """Every case run once, three at a time (each is mostly Python's start-up)."""
    out = ["--out", files["out"]]
    cases = {k: (["run_cluster.py", "--quiet", *a], n) for k, (a, n) in _launcher_cases(files).items()}
    cases.update(_node_cases(files))
    cases["port in use"] = (["run_cluster.py", "--quiet", "--port", str(busy_port), *out], "--port")
    cases["connect to nowhere"] = (["run_cluster.py", "--quiet", "--connect", f"tcp/127.0.0.1:{free_port()}", *out],
                                   "--connect")
    # the timed ones alone first (their NETWORK_LIMIT includes Python's start-up), then the rest
    done = {name: _run(cases.pop(name)[0]) for name in NETWORK_CASES}
    with ThreadPoolExecutor(3) as pool:
        futures = {name: pool.submit(_run, argv) for name, (argv, _) in cases.items()}
        done.update({name: fut.result() for name, fut in futures.items()})
    return done


LAUNCHER_CASES = list(_launcher_cases({"dir": Path("."), "out": "."}))
NODE_CASES = list(_node_cases({"dir": Path(".")}))


@pytest.mark.parametrize("case", LAUNCHER_CASES)
def test_launcher_bad_input_is_one_line_and_exit_2(case, files, outcomes):
    _, names = _launcher_cases(files)[case]
    o = outcomes[case]
    assert o.code == 2, (o.code, o.stderr)
    _assert_one_line(o, names)
    assert _leftovers(str(files["dir"])) == []


@pytest.mark.parametrize("case", NODE_CASES)
def test_node_shell_bad_input_is_one_line_and_exit_2(case, files, outcomes):
    _, names = _node_cases(files)[case]
    o = outcomes[case]
    assert o.code == 2, (o.code, o.stderr)
    _assert_one_line(o, names)


def test_nothing_started_for_a_bad_input(files, outcomes):
    """No run folder was ever begun: every case stopped before a process or a file was made."""
    assert not Path(files["out"]).exists() or not (Path(files["out"]) / "logs").exists()
    assert _leftovers(str(files["dir"])) == []


# --- the network: within seconds, not 90 ------------------------------------------------------------
@pytest.mark.zenoh
def test_port_in_use_is_reported_at_once(outcomes, files):
    o = outcomes["port in use"]
    assert o.code == 2, o.stderr
    _assert_one_line(o, "--port")
    assert "not free" in o.stderr
    assert o.seconds < NETWORK_LIMIT


@pytest.mark.zenoh
def test_connect_to_nowhere_is_reported_within_seconds(outcomes, files):
    o = outcomes["connect to nowhere"]
    assert o.code == 2, o.stderr
    _assert_one_line(o, "--connect")
    assert "no router answers" in o.stderr
    assert o.seconds < NETWORK_LIMIT
    assert _leftovers(str(files["dir"])) == []


def test_a_router_process_that_exits_is_reported_as_soon_as_it_has():
    """The launcher's own router that cannot listen: no wait for the listen timeout."""
    proc = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(0.3); raise SystemExit(1)"])
    try:
        t0 = time.monotonic()
        why = preflight.reach([f"tcp/127.0.0.1:{free_port()}"], 30.0, proc)
        assert why == "the router exited with code 1"
        assert time.monotonic() - t0 < 3.0
    finally:
        proc.wait()
    with socket.socket() as s:  # one that listens is reached at once
        s.bind(("127.0.0.1", 0))
        s.listen()
        assert preflight.reach([f"tcp/127.0.0.1:{s.getsockname()[1]}"], 1.0) is None
    assert preflight.reach(["udp/127.0.0.1:7447"], 1.0) is None  # nothing a TCP probe can tell


def test_out_on_a_read_only_file_system(tmp_path):
    ro = tmp_path / "ro"
    ro.mkdir()
    if os.geteuid() == 0:  # root writes through permissions: a read-only mount is what refuses it
        res = subprocess.run(["mount", "-t", "tmpfs", "-o", "ro,size=64k", "tmpfs", str(ro)], capture_output=True)
        if res.returncode != 0:
            pytest.skip(f"cannot mount a read-only tmpfs here: {res.stderr.decode().strip()}")
    else:
        ro.chmod(0o555)
    try:
        o = _run(["run_cluster.py", "--quiet", "--in-memory", "--T", "5", "--out", str(ro / "run")])
        assert o.code == 2, o.stderr
        _assert_one_line(o, "--out")
        assert "Read-only file system" in o.stderr or "Permission denied" in o.stderr
    finally:
        if os.geteuid() == 0:
            subprocess.run(["umount", str(ro)], capture_output=True)


# --- limits ------------------------------------------------------------------------------------------
def test_memory_estimate_refuses_a_team_this_machine_cannot_hold():
    """processes x measured RSS against MemAvailable; --force (opts.force) skips the check."""
    scen = config.load("paper-n6")
    processes, mb = preflight.memory_estimate(scen)
    assert processes == 6 + 4  # robots, target, base station, router, launcher
    assert mb == 6 * preflight.ROBOT_RSS_MB + preflight.TARGET_RSS_MB + preflight.BASE_RSS_MB \
        + preflight.ROUTER_RSS_MB + preflight.LAUNCHER_RSS_MB
    tccg = scen.replace(reconfig={"strategy": "tccg"})
    assert preflight.memory_estimate(tccg)[1] == mb + preflight.CVXPY_RSS_MB
    preflight.check_memory(scen, available_mb=2 * mb)  # fits
    with pytest.raises(UsageError, match="--force") as exc:
        preflight.check_memory(scen, available_mb=mb)  # over 90 % of it
    assert exc.value.field == "team.n"
    big = scen.replace(team={"n": 100_000})
    with pytest.raises(UsageError):
        preflight.check_memory(big, available_mb=24 * 1024)  # 6.6 TB against 24 GB
    opts = ClusterOptions(out=Path("unused"), force=True)
    preflight.check_cluster_options(big, opts)  # forced: no memory check (and nothing else wrong)
    with pytest.raises(UsageError, match="team.n"):
        preflight.check_cluster_options(big, ClusterOptions(out=Path("unused")))


def test_in_memory_a_team_this_machine_cannot_hold_is_refused_before_anything_starts(tmp_path, monkeypatch, capsys):
    """Every robot of the in-memory engine holds the team's n x n weights: about 9 n^3 bytes in
    one process. --n 100000 --in-memory went to the engine unchecked (a 9 GB adjacency matrix,
    then a MemoryError traceback or a machine out of memory); --force, no longer cluster-only,
    skips the check as on a cluster."""
    import run_cluster

    scen = config.load("paper-n6")
    mb = preflight.memory_estimate(scen, in_memory=True)[1]
    assert preflight.memory_estimate(scen.replace(team={"n": 400}), in_memory=True)[1] > 500  # 638 MB measured
    preflight.check_memory(scen, available_mb=2 * mb, in_memory=True)
    with pytest.raises(UsageError, match="--force") as exc:
        preflight.check_memory(scen, available_mb=mb, in_memory=True)
    assert exc.value.field == "team.n" and "in this process" in str(exc.value)
    out = tmp_path / "run"
    assert run_cluster.main(["--in-memory", "--n", "100000", "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("bad option: team.n: 100000 robots") and "--force" in err[0], err
    assert not out.exists()
    checked = []
    monkeypatch.setattr(preflight, "check_memory", lambda *a, **k: checked.append(a))
    monkeypatch.setattr(run_cluster, "run_memory", lambda args, scenario: 0)
    assert run_cluster.main(["--in-memory", "--force", "--out", str(out), "--quiet"]) == 0
    assert checked == []


def test_mem_available_is_read_from_proc_meminfo(tmp_path):
    f = tmp_path / "meminfo"
    f.write_text("MemTotal:       24683520 kB\nMemFree:        2000000 kB\nMemAvailable:   20480000 kB\n")
    assert preflight.mem_available_mb(f) == 20000.0
    f.write_text("MemTotal: 1 kB\n")
    assert preflight.mem_available_mb(f) is None


# --- a run whose database cannot be written ------------------------------------------------------
def _check_stopped_run(o: Outcome, db_path: Path, n: int, tag: str) -> int:
    assert o.code == 3, (o.code, o.stdout[-2000:], o.stderr[-2000:])
    assert "Traceback" not in o.stderr + o.stdout
    lines = o.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("run stopped: the run database could not be written"), o.stderr
    conn = sqlite3.connect(db_path)
    try:
        assert conn.execute("PRAGMA integrity_check").fetchall() == [("ok",)]
        epochs = conn.execute("SELECT COUNT(*) FROM truth").fetchone()[0]
        ks = [k for (k,) in conn.execute("SELECT k FROM truth ORDER BY k")]
        assert ks == list(range(epochs))  # a prefix of the run, no hole
        # every recorded epoch whole: each tracker's estimate and measurement, the centralized filter
        assert conn.execute("SELECT COUNT(*) FROM estimates").fetchone()[0] == n * epochs
        assert conn.execute("SELECT COUNT(*) FROM measurements").fetchone()[0] == n * epochs
        assert conn.execute("SELECT COUNT(*) FROM centralized").fetchone()[0] == epochs
    finally:
        conn.close()
    assert epochs >= 1
    assert f"recorded before the stop: {epochs} epochs" in o.stdout
    assert f"epochs: {epochs}   trackers: {n}" in o.stdout  # the summary of what was recorded
    assert _leftovers(tag) == []
    return epochs


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_too_few_open_files_is_one_line_before_anything_starts(tmp_path):
    """`ulimit -n 20` (soft and hard) for the launcher: zenoh panicked opening its session (a Rust
    backtrace, then a Python traceback, exit 1); at 32 the router could not take every node's
    session and the launcher waited out the 90 s startup barrier. Now one line, exit 2, nothing
    started; a soft limit below the need is raised to it where the hard limit allows, and the run goes on."""
    def limit(n: int, hard: int | None = None):
        return lambda: resource.setrlimit(resource.RLIMIT_NOFILE, (n, n if hard is None else hard))

    for n in (20, 32):
        out = tmp_path / f"run{n}"
        o = _run(["run_cluster.py", "--quiet", "--n", "4", "--T", "20", "--out", str(out)], timeout=60,
                 preexec_fn=limit(n))
        assert o.code == 2, o.stdout + o.stderr
        _assert_one_line(o, "ulimit -n")
        assert f"{n} open files" in o.stderr, o.stderr
        assert not (out / "run.sqlite").exists() and _leftovers(str(out)) == []
    out = tmp_path / "raised"
    o = _run(["run_cluster.py", "--quiet", "--n", "3", "--T", "20", "--out", str(out)], timeout=60,
             preexec_fn=limit(20, resource.getrlimit(resource.RLIMIT_NOFILE)[1]))
    assert o.code == 0, o.stdout + o.stderr


def test_the_open_file_need_is_the_own_routers(monkeypatch):
    """With --connect no process of the launcher holds a socket per robot: a hard limit of 1024
    refused n >= 481 for a run against a router of one's own that worked."""
    monkeypatch.setattr(resource, "getrlimit", lambda which: (1024, 1024))
    preflight.check_open_files(2000, own_router=False)
    with pytest.raises(preflight.UsageError, match="1024 open files per process are too few for a team of 2000"):
        preflight.check_open_files(2000)


@pytest.mark.zenoh
@pytest.mark.timeout(120)
def test_a_launcher_that_cannot_start_a_thread_fails_the_run_on_one_line_with_its_record(tmp_path):
    """A launcher at its thread or memory limit (`ulimit -v 1000000` on this 2-core machine):
    zenoh cannot start the threads of the launcher's session. That was a traceback
    (RuntimeError: can't start new thread), exit 1, and a run database left with a hot journal and
    no record of how the run ended. Now the run fails on one line naming the limits to look at,
    its record written, nothing left running. The error is raised where zenoh raised it, in the
    launcher's process only (a real limit is inherited by the nodes, and where it bites first
    depends on the host's cores)."""
    out = tmp_path / "run"
    code = ("import sys\n"
            "from common.transport import zenoh_transport\n"
            "real = zenoh_transport.ZenohTransport.__init__\n"
            "def init(self, opts, name='', **kw):\n"
            "    if name == 'launcher':\n"
            "        raise RuntimeError(\"can't start new thread\")\n"
            "    real(self, opts, name=name, **kw)\n"
            "zenoh_transport.ZenohTransport.__init__ = init\n"
            "import run_cluster\n"
            "sys.exit(run_cluster.main(sys.argv[1:]))\n")
    o = _run(["-c", code, "--quiet", "--n", "3", "--T", "20", "--out", str(out)], timeout=60)
    assert o.code == 1, o.stdout + o.stderr
    assert "Traceback" not in o.stderr + o.stdout, o.stderr
    assert "run FAILED" in o.stderr and "ulimit -v" in o.stderr, o.stderr
    assert _leftovers(str(out)) == [] and not (out / "run.sqlite-journal").exists()
    with sqlite3.connect(out / "run.sqlite") as c:
        failures = json.loads(dict(c.execute("SELECT key, value FROM meta").fetchall())["failures"])
    assert any("could not start a thread" in f for f in failures), failures


def test_file_size_limit_mid_run_in_memory(tmp_path):
    """RLIMIT_FSIZE in the child (portable, no root): SQLite's write fails mid-run."""
    out = tmp_path / "run"

    def limit() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (300_000, 300_000))

    o = _run(["run_cluster.py", "--in-memory", "--quiet", "--scenario", "paper-n5", "--T", "2000",
              "--out", str(out)], preexec_fn=limit)
    epochs = _check_stopped_run(o, out / "run.sqlite", 5, str(tmp_path))
    assert epochs < 2000


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.timeout(120)
def test_full_disk_mid_run_on_zenoh_stops_the_nodes_and_keeps_the_database(tmp_path):
    """A real full file system: a 512 KiB tmpfs (root only; skipped where mount is refused)."""
    pytest.importorskip("zenoh")
    with small_tmpfs(tmp_path / "disk", "512k") as disk:
        out = disk / "run"
        o = _run(["run_cluster.py", "--quiet", "--scenario", "paper-n5", "--T", "100000", "--out", str(out)],
                 timeout=100)
        assert "disk is full" in o.stderr, o.stderr
        epochs = _check_stopped_run(o, out / "run.sqlite", 5, str(tmp_path))
        assert epochs < 100000


# --- the other command lines: the study, resolve, the viewer, faults -----------------------------
def test_config_errors_survive_pickling():
    """A study worker's ConfigError crosses the process pool pickled: it must come back as itself
    (its field, its reason, its message), not as a TypeError that breaks the pool."""
    import pickle

    from common.errors import ConfigError

    for cls in (ConfigError, UsageError):
        exc = pickle.loads(pickle.dumps(cls("team.n", "must be an integer >= 2, got 1")))
        assert type(exc) is cls
        assert (exc.field, exc.reason, str(exc)) == ("team.n", "must be an integer >= 2, got 1",
                                                     "team.n: must be an integer >= 2, got 1")


def test_a_config_error_in_a_pool_worker_comes_back_as_itself(tmp_path):
    """Not BrokenProcessPool: the worker's own error, for the study to report."""
    from common.errors import ConfigError
    from orchestration import study_runs

    cfg = study_runs.StudyConfig(sizes=(4,), sequences=1, T=10, every=5, strategies=("none",), kinds=("random",))
    with pytest.raises(ConfigError, match="paper-n4"):
        study_runs.run_all(cfg, tmp_path / "s", workers=2, progress=False)


def _study_cases(d: Path) -> dict[str, tuple[list[str], tuple[str, ...]]]:
    """name -> (orchestration.study arguments, what the one line must name); each has its own
    --out, which must not exist afterwards (nothing ran, nothing was written)."""
    def study(name, *args):
        return ["-m", "orchestration.study", "--quiet", "--out", str(d / name), *args]

    return {
        "sizes 1, pool": (study("sizes1", "--smoke", "--sizes", "1"), ("--sizes", "5, 6, 7, 10, 20")),
        "sizes 4, pool": (study("sizes4", "--smoke", "--sizes", "4"), ("--sizes", "5, 6, 7, 10, 20")),
        "sizes 4, one worker": (study("sizes4w", "--smoke", "--sizes", "4", "--workers", "1"), ("--sizes",)),
        "journal sizes 10": (study("journal10", "--journal", "--smoke", "--sizes", "10"), ("--sizes", "5, 6, 7")),
        "sequences 0": (study("seq0", "--smoke", "--sequences", "0"), ("--sequences",)),
        # an extra 0 or two: the job list used to be built until memory ran out (2.4e9 runs here)
        "sequences past a study": (study("seqbig", "--sequences", "100000000"),
                                   ("--sequences", "2400000000 runs", "give at most 4166")),
        "T 0": (study("T0", "--smoke", "--T", "0"), ("--T",)),
        "every 0": (study("every0", "--smoke", "--every", "0"), ("--every",)),
        "workers 0": (study("workers0", "--smoke", "--workers", "0"), ("--workers",)),
        "T without an event": (study("T40", "--smoke", "--T", "40", "--every", "50"), ("--T", "--every")),
        "every with journal": (study("jevery", "--journal", "--smoke", "--every", "5"), ("--every", "--journal")),
        "strategies without none": (study("nonone", "--smoke", "--strategies", "greedy", "tccg"),
                                    ("--strategies", "add none")),
        # a second rule that is the first: the report used to get no comparison, silently
        "compare-fusion the default rule": (study("cfdefault", "--smoke", "--compare-fusion", "paper"),
                                            ("--compare-fusion", "paper is already the rule of the tables")),
        "compare-fusion the same rule": (study("cfsame", "--smoke", "--fusion", "hybrid", "--compare-fusion", "hybrid"),
                                         ("--compare-fusion", "hybrid is already the rule of the tables")),
    }


STUDY_CASES = list(_study_cases(Path(".")))


@pytest.fixture(scope="module")
def study_outcomes(tmp_path_factory) -> tuple[Path, dict[str, Outcome]]:
    d = tmp_path_factory.mktemp("study")
    with ThreadPoolExecutor(2) as pool:
        futures = {name: pool.submit(_run, argv, 120) for name, (argv, _) in _study_cases(d).items()}
        return d, {name: fut.result() for name, fut in futures.items()}


@pytest.mark.parametrize("case", STUDY_CASES)
def test_study_bad_input_is_one_line_and_exit_2(case, study_outcomes):
    d, outcomes = study_outcomes
    argv, names = _study_cases(d)[case]
    o = outcomes[case]
    assert o.code == 2, (o.code, o.stderr[-3000:])
    for name in names:
        _assert_one_line(o, name)
    assert not Path(argv[argv.index("--out") + 1]).exists()  # nothing ran, nothing written


def test_study_out_on_a_file_is_one_line_and_the_file_is_kept(tmp_path):
    f = tmp_path / "a-file"
    f.write_text("mine")
    o = _run(["-m", "orchestration.study", "--smoke", "--quiet", "--out", str(f)])
    assert o.code == 2, o.stderr
    _assert_one_line(o, "--out")
    assert f.read_text() == "mine"


@pytest.mark.timeout(90)
def test_study_scheduler_nobody_listens_on_is_one_line_at_once(tmp_path):
    """A refused connection is known at once: not after Dask's connect timeout (30 s)."""
    pytest.importorskip("distributed")
    address = f"tcp://127.0.0.1:{free_port()}"
    t0 = time.monotonic()
    o = _run(["-m", "orchestration.study", "--smoke", "--quiet", "--out", str(tmp_path / "s"), "--scheduler", address],
             timeout=80)
    assert time.monotonic() - t0 < 15, "waited for a connect timeout"
    assert o.code == 2, o.stderr
    _assert_one_line(o, "--scheduler")
    assert f"cannot reach the Dask scheduler at {address}" in o.stderr
    assert not (tmp_path / "s").exists()


@pytest.mark.timeout(60)
def test_study_scheduler_on_a_port_that_accepts_and_never_answers_is_refused_after_the_timeout(monkeypatch):
    """Another service's port (it accepts, and says nothing): Dask's own timeout bounds the
    connection, not the handshake, and used to hang for as long as the peer kept the socket."""
    pytest.importorskip("distributed")

    from common.errors import UsageError
    from orchestration import study_runs

    monkeypatch.setattr(study_runs, "SCHEDULER_TIMEOUT", 1.0)
    with silent_listener() as (port, accepted):
        address = f"tcp://127.0.0.1:{port}"
        t0 = time.monotonic()
        with pytest.raises(UsageError) as err:
            study_runs._client(address)
        assert time.monotonic() - t0 < 10, "waited for the peer instead of the timeout"
        assert accepted, "the test's server never saw the client"
        assert err.value.field == "--scheduler"
        assert f"nothing at {address} answered as a Dask scheduler within 1 s" in str(err.value)


@pytest.mark.parametrize("args, names", [(["--scenario", "nonexist"], "scenario"), (["--n", "1"], "team.n"),
                                         (["--T", "x"], "--T")])
def test_resolve_bad_input_is_one_line_and_exit_2(args, names):
    o = _run(["-m", "orchestration.resolve", *args])
    assert o.code == 2, o.stderr
    _assert_one_line(o, names)
    assert o.stdout == ""


def _not_run_databases(d: Path) -> dict[str, Path]:
    (d / "text.sqlite").write_text("hello, not a database\n")
    (d / "empty.sqlite").write_bytes(b"")
    conn = sqlite3.connect(d / "other.sqlite")
    conn.execute("CREATE TABLE x (a)")
    conn.commit()
    conn.close()
    return {name: d / f"{name}.sqlite" for name in ("text", "empty", "other")}


@pytest.mark.parametrize("name", ["text", "empty", "other"])
def test_viewer_view_of_a_file_that_is_no_run_database_is_one_line(tmp_path, name):
    pytest.importorskip("rerun")
    path = _not_run_databases(tmp_path)[name]
    before = path.read_bytes()
    o = _run(["-m", "orchestration.viewer", "view", str(path)])
    assert o.code == 2, o.stderr
    _assert_one_line(o, str(path))
    assert "not a run database" in o.stderr
    assert path.read_bytes() == before and not path.with_suffix(".rrd").exists()


def test_a_recording_path_that_is_a_run_database_is_refused_and_the_database_kept(tmp_path, capsys):
    """``viewer view RUN --out RUN/run.sqlite`` (or ``run_cluster.py --rrd`` onto another run's
    database, even with --overwrite, which replaces recordings): one line naming the option, exit
    code 2, the database as it was. The recording was written over the run database."""
    import run_cluster
    from orchestration.engine import run_in_memory
    from orchestration.viewer.__main__ import main as viewer

    run = tmp_path / "run"
    run_in_memory(config.load("paper-n5", {"time": {"T": 3}}), db_path=run / "run.sqlite", sign=False).db.close()
    db = run / "run.sqlite"
    before = db.read_bytes()
    new = ["--in-memory", "--quiet", "--T", "3", "--out", str(tmp_path / "new"), "--rrd", str(db)]
    for argv, main in ((["view", str(run), "--out", str(db)], viewer), (new, run_cluster.main),
                       (new + ["--overwrite"], run_cluster.main)):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert ("--out" if main is viewer else "--rrd") in err and "SQLite database" in err, err
        assert db.read_bytes() == before


def test_a_recording_path_that_is_another_file_is_refused_and_the_file_kept(tmp_path, capsys):
    """``viewer view RUN --out RUN/summary.json`` (a slip of the shell's completion), ``viewer live
    --rrd`` onto it, ``run_cluster.py --rrd`` onto it with --overwrite (which replaces recordings):
    one line naming the option, exit code 2, the file as it was. view and live wrote their
    recording over it without a word."""
    import run_cluster
    from orchestration.engine import run_in_memory
    from orchestration.viewer.__main__ import main as viewer

    run = tmp_path / "run"
    run_in_memory(config.load("paper-n5", {"time": {"T": 3}}), db_path=run / "run.sqlite", sign=False).db.close()
    summary = run / "summary.json"
    summary.write_text('{"epochs": 3}')
    new = ["--in-memory", "--quiet", "--T", "3", "--out", str(tmp_path / "new"), "--rrd", str(summary), "--overwrite"]
    for argv, main, flag in ((["view", str(run), "--out", str(summary)], viewer, "--out"),
                             (["live", "--rrd", str(summary)], viewer, "--rrd"), (new, run_cluster.main, "--rrd")):
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and "Traceback" not in err, err
        assert flag in err and "is not a Rerun recording" in err, err
        assert summary.read_text() == '{"epochs": 3}'


def _ended_run(d: Path) -> Path:
    """A run folder as a run leaves it: cluster.json (its launcher's pid, now gone; the operator's
    config in zenoh/, which the launcher removed at the end)."""
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()
    (d / "cluster.json").write_text(json.dumps({
        "launcher_pid": gone.pid, "n": 6, "prefix": "rt", "endpoints": [f"tcp/127.0.0.1:{free_port()}"],
        "mode": "lockstep", "processes": {"robot/1": {"pid": None}}, "credentials": None,
        "operator_config": str(d / "zenoh" / "operator.json5")}))
    return d


def test_faults_against_a_run_that_has_ended_is_one_line(tmp_path):
    run = _ended_run(tmp_path)
    o = _run(["-m", "orchestration.faults", "--run", str(run), "kill", "robot", "1"])
    assert o.code == 2, o.stderr
    _assert_one_line(o, f"no running cluster in {run}: its launcher")
    # its pid taken by another process since: the credentials, removed at the end, tell
    state = json.loads((run / "cluster.json").read_text())
    (run / "cluster.json").write_text(json.dumps({**state, "launcher_pid": os.getpid()}))
    o = _run(["-m", "orchestration.faults", "--run", str(run), "kill", "robot", "1"])
    assert o.code == 2, o.stderr
    _assert_one_line(o, "the operator's credentials")


def _fault_cli(argv: list[str], capsys) -> tuple[int, str]:
    """``orchestration.faults`` in this process: its exit code and its stderr (argparse's errors
    exit through SystemExit)."""
    from orchestration import faults

    try:
        code = faults.main(argv)
    except SystemExit as exc:
        code = exc.code
    out, err = capsys.readouterr()
    assert len(err.strip().splitlines()) == 1 and out == "", (out, err)
    return code, err.strip()


def test_faults_on_a_cluster_json_without_its_fields_is_one_line(tmp_path, capsys):
    """Not ``KeyError: 'n'`` (a fault line) or ``KeyError: 'processes'`` (status)."""
    for content, names in (("{}", "has no 'n'"), ("[]", "not an object"), ('{"n": "6", "prefix": "rt", '
                           '"endpoints": [], "processes": {}}', "'n' is not an integer")):
        (tmp_path / "cluster.json").write_text(content)
        code, err = _fault_cli(["--run", str(tmp_path), "kill", "robot", "1"], capsys)
        assert code == 2 and err.startswith(f"no running cluster in {tmp_path}: its cluster.json") and names in err
    (tmp_path / "cluster.json").write_text("{}")
    code, err = _fault_cli(["--run", str(tmp_path), "status"], capsys)
    assert code == 2 and "its cluster.json has no 'processes'" in err, err


def _live_run(d: Path) -> Path:
    """A run folder whose launcher is alive (this process), its router nowhere."""
    (d / "cluster.json").write_text(json.dumps({
        "launcher_pid": os.getpid(), "n": 6, "prefix": "rt", "endpoints": [f"tcp/127.0.0.1:{free_port()}"],
        "processes": {"robot/1": {"pid": None}}}))
    return d


def test_faults_timeout_must_be_a_finite_number_of_seconds_above_0(tmp_path, capsys):
    """Not "no answer from the launcher ... within -1.0 s" with no request sent."""
    run = _live_run(tmp_path)
    for timeout in ("-1", "0", "nan", "inf"):
        code, err = _fault_cli(["--run", str(run), "--timeout", timeout, "kill", "robot", "1"], capsys)
        assert code == 2 and "--timeout: must be a finite number of seconds > 0" in err, err


def test_faults_refuses_at_a_request_is_applied_when_sent(tmp_path, capsys):
    """``at=`` used to be accepted and ignored (the fault applied at once, answered ok)."""
    run = _live_run(tmp_path)
    for line in ("at=5 kill robot 1", "at=2s partition 0,1/2,3,4,5"):
        code, err = _fault_cli(["--run", str(run), *line.split()], capsys)
        assert code == 2 and err.startswith(repr(line)), err
        assert "applied when it is sent" in err and "--fault" in err, err
    code, err = _fault_cli(["--run", str(run), "kill", "robot", "²"], capsys)  # was a ValueError traceback
    assert code == 2 and err == "'kill robot ²': robot '²' is not a label in [0, 5]", err


def test_faults_status_of_a_run_that_has_ended_says_so(tmp_path, capsys):
    """Not exit 0 and every process "not running" (pids an ended run names may be others' by now):
    one line, nothing on stdout."""
    run = _ended_run(tmp_path)
    code, err = _fault_cli(["--run", str(run), "status"], capsys)
    assert code == 2 and err.startswith(f"no running cluster in {run}: its launcher") and "has ended" in err, err
