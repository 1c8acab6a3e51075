#!/usr/bin/env python3
"""Run a tracking scenario: by default a local Zenoh cluster, or everything in memory.

    python run_cluster.py                      # the default paper scenario on a local cluster
    python run_cluster.py --in-memory          # the same scenario, every node in this process
    python run_cluster.py --scenario my.toml --strategy tccg --seed 3 --out runs/x
    python run_cluster.py --mode realtime --rate-hz 10 --delay-ms 20 --jitter-ms 5 --loss 0.05
    python run_cluster.py --connect tcp/10.0.0.1:7447 --no-spawn   # nodes started on other hosts
    python run_cluster.py --view               # watch it in Rerun's native viewer (--view web: a browser)
    python run_cluster.py --rrd runs/x.rrd     # record it for replay, no viewer (in memory too)

The local cluster is one router, the target, the base station and n robots, each its own OS
process with its own Zenoh session; this process records the run (see orchestration/cluster.py).

Exit codes: 0 the run completed (node deaths survived included; a viewer that failed is a note,
not a failure); 1 the run failed (a stall, a time
limit, interrupted, a node's death with --on-death abort);
2 bad input (an option, the scenario, a file, a port, an unreachable --connect, a team too big
for this machine without --force, too low a ulimit -n), reported on one line before anything
starts; 3 the run could not go on (the target died and was not restarted, the router died, the
nodes lost this launcher, or the run database could not be written): what was recorded is kept
and summarized, the reason on one line.
"""

from __future__ import annotations

import argparse
import itertools
import json
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

from common.errors import ConfigError, StorageError, TrackingError, UsageError
from common.scenario import config
from common.scenario.flags import add_scenario_args, check_exact, scenario_from_args
from common.transport import wakeup
from common.transport.cli import OneLineParser, connect_arg, log_level_arg, say
from orchestration import preflight
from orchestration.processes import Interrupted, on_signals, restore_signals

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_STOPPED = 0, 1, 2, 3


def _fault_file(path: str | None) -> tuple[list[str], list[str]]:
    """The fault lines of ``--faults-file`` and where each came from ("PATH, line N"): the
    launcher's preflight checks them with the ``--fault`` lines and names a bad one by its line."""
    if not path:
        return [], []
    lines = preflight.read_numbered_lines(path, "--faults-file")
    return [line for _, line in lines], [f"{path}, line {no}" for no, _ in lines]


def default_out() -> Path:
    """A new folder runs/<time>, made here; runs/<time>-2, -3, ... when a run that started in the
    same second has it (mkdir is the claim: of two runs racing for a name, one gets the next)."""
    stamp = time.strftime("%Y%m%d-%H%M%S")
    runs = preflight.writable_folder("runs", "--out")
    for k in itertools.count(1):
        out = runs / (stamp if k == 1 else f"{stamp}-{k}")
        try:
            out.mkdir()
            return out
        except FileExistsError:
            continue
        except OSError as exc:
            raise UsageError("--out", f"cannot create {out}: {exc.strerror or exc}") from None


def out_folder(args: argparse.Namespace) -> Path:
    """The run's folder, checked, once every other option is: the one --out names, refused when it
    holds an earlier run unless --overwrite (which removes that run's files), else a new runs/<time>."""
    if not args.out:
        return preflight.check_out(default_out())
    out = preflight.check_out(args.out)
    inputs = (args.scenario_json, args.scenario, args.faults_file, args.zenoh_config)
    preflight.check_earlier_run(out, args.overwrite, keep=[i for i in inputs if i and Path(i).exists()])
    return out


#: the options only a Zenoh cluster reads (``--in-memory`` refuses them rather than ignore them)
CLUSTER_ONLY = ("port", "connect", "zenoh_config", "no_spawn", "prefix", "pin_cpus", "cpu_latency", "settle",
                "stall_timeout", "garbage", "node_log_level", "fault", "faults_file", "on_death",
                "max_restarts", "no_auth", "tls", "keep_credentials")


def check_in_memory(args: argparse.Namespace, parser: argparse.ArgumentParser, scenario: config.Scenario) -> None:
    """UsageError for what the in-memory engine would silently ignore: a cluster's option given
    (a value other than its default), or a realtime scenario."""
    given = [f"--{d.replace('_', '-')}" for d in CLUSTER_ONLY if getattr(args, d) != parser.get_default(d)]
    if given:
        raise UsageError(", ".join(given), "only a Zenoh cluster uses " + ("it" if len(given) == 1 else "them")
                         + "; --in-memory runs without (leave --in-memory out to run a cluster)")
    if scenario.run.mode != "lockstep":  # named as the user gave it: the flag, or the scenario's field
        source = "--mode" if args.mode else f"run.mode (of {args.scenario_json or args.scenario})"
        raise UsageError(source, f"is {scenario.run.mode!r}: the in-memory engine runs lockstep only; a recorded "
                                "realtime run is replayed with python -m orchestration.fates RUN.sqlite")
    if not args.force:
        preflight.check_memory(scenario, in_memory=True)


def run_memory(args: argparse.Namespace, scenario: config.Scenario) -> int:
    from tqdm import tqdm

    from orchestration.engine import run_in_memory

    preflight.check_earlier_rrd(args.rrd, args.overwrite)
    preflight.check_rrd(args.rrd)
    preflight.check_links(args.link, scenario.team.n)
    out = out_folder(args)
    db_path = out / "run.sqlite"
    observers, notes = _memory_viewer(args, scenario)
    previous = on_signals()
    try:
        with tqdm(total=scenario.time.T, unit="epoch", desc=f"{scenario.name} in memory",
                  disable=args.quiet or None) as bar:
            run = run_in_memory(scenario, db_path, on_epoch=lambda k: bar.update(1),
                                observers=observers, links=tuple(args.link))
    except StorageError as exc:
        return _stopped(str(exc), db_path)
    except Interrupted as exc:  # the signals stay ignored (interrupt) until this process has exited
        previous = {}
        return _stopped(str(exc), db_path, EXIT_FAILED, record_in=out)
    finally:
        restore_signals(previous)
    summary = run.summary()
    (out / "summary.json").write_text(json.dumps(summary.as_dict(), indent=2))  # before any of it is printed
    # the exact scenario run (resolved), as a cluster run leaves it: --scenario-json of a rerun
    (out / "scenario.json").write_text(json.dumps(run.scenario.to_dict(), indent=1))
    run.db.close()
    say(f"engine: in memory   strategy: {scenario.reconfig.strategy}   seed: {scenario.run.seed}   "
        f"wall time: {run.wall_time:.2f} s ({scenario.time.T / run.wall_time:.0f} epochs/s)")
    say(summary.format())
    for note in notes + run.notes:  # a viewer that failed: the run is not failed for it (as over Zenoh)
        say(note, file=sys.stderr)
    say(f"run database: {db_path.resolve()}")
    return 0


def _memory_viewer(args: argparse.Namespace, scenario: config.Scenario) -> tuple[tuple, list[str]]:
    """The viewer node of an in-memory run (issue 17), in this process: ``--rrd`` and/or ``--view``;
    and a note when it could not start (a recording whose start cannot be written): the run goes
    on without it."""
    if not (args.view or args.rrd):
        return (), []
    from orchestration.viewer import rerun_sink
    from orchestration.viewer.node import ViewerNode

    connect = None
    if args.view:
        from orchestration.preflight import free_port

        grpc_port, web_port = free_port(), free_port()
        proc = rerun_sink.start_viewer(args.view, grpc_port, web_port)
        connect = rerun_sink.grpc_url(grpc_port)
        if args.view == "web":
            say(f"web viewer: {rerun_sink.web_url(web_port, grpc_port)} (process group {proc.pid}; it stays up "
                f"after the run; stop it with: {rerun_sink.stop_command(proc.pid)})", file=sys.stderr)
    try:
        sink = rerun_sink.RerunSink(scenario.team.n, rrd=args.rrd, connect=connect, name=f"{scenario.name} (in memory)")
    except rerun_sink.RecordingError as exc:
        return (), [f"viewer failed at the start: {exc}; the run goes on without it"]
    return (ViewerNode(scenario, sink),), []


def run_zenoh(args: argparse.Namespace, scenario: config.Scenario) -> int:
    from tqdm import tqdm

    from orchestration.cluster import ClusterOptions, run_cluster
    from orchestration.rundb import open_existing
    from orchestration.summary import death_lines, failed_text, fault_lines, not_applied_line, summarize

    file_faults, file_origins = _fault_file(args.faults_file)
    # out: settled (and made) once the other options are checked, below
    opts = ClusterOptions(out=Path(args.out or "runs"), port=args.port, connect=tuple(args.connect),
                          zenoh_config=args.zenoh_config, spawn=not args.no_spawn, prefix=args.prefix,
                          link_specs=tuple(args.link),
                          settle=args.settle, garbage_rounds=args.garbage, log_level=args.node_log_level,
                          stall_timeout=args.stall_timeout, auth=not args.no_auth, tls=args.tls,
                          faults=tuple(args.fault) + tuple(file_faults),
                          fault_origins=("",) * len(args.fault) + tuple(file_origins),
                          pin_cpus=args.pin_cpus, cpu_latency=args.cpu_latency, on_death=args.on_death,
                          **({} if args.max_restarts is None else {"max_restarts": args.max_restarts}),
                          keep_credentials=args.keep_credentials, force=args.force,
                          view=args.view or ("none" if args.rrd else None), rrd=args.rrd)
    preflight.check_earlier_rrd(args.rrd, args.overwrite)
    preflight.check_cluster_options(scenario, opts)  # run_cluster checks again; here: before the bar
    if opts.connect:  # and before --overwrite removes an earlier run: a refused run must leave it
        preflight.check_connect(opts.connect, opts.connect_timeout)
        preflight.check_router(opts.connect, opts.prefix, opts.zenoh_config, opts.spawn, opts.python)
    out = out_folder(args)
    opts = replace(opts, out=out, router_checked=True)
    with tqdm(total=scenario.time.T, unit="epoch", desc=f"{scenario.name} on zenoh ({scenario.run.mode})",
              disable=args.quiet or None) as bar:
        result = run_cluster(scenario, opts, on_epoch=lambda k: bar.update(1))
    # a run that failed before its first epoch has no rate (nor a run time worth the name)
    ran = (f"run time: {result.run_time:.2f} s ({result.epoch_rate:.1f} epochs/s)" if result.epochs
           else "no epoch ran")
    started = "" if opts.spawn else ", started elsewhere"
    say(f"engine: zenoh ({scenario.team.n + 2} node processes{started})   mode: {scenario.run.mode}   "
        f"strategy: {scenario.reconfig.strategy}   seed: {scenario.run.seed}   "
        f"{ran}, wall {result.wall_time:.1f} s")
    if result.cpu_latency:
        say(f"CPU wake-up latency request: {result.cpu_latency['why']}")
    c = result.counters
    if c:
        malformed = sum(v for k, v in c.items() if k.startswith("malformed_"))
        say(f"messages: {c.get('messages_published', 0)} published, link emulation: "
            f"{c.get('link_delayed', 0)} delayed, {c.get('link_lost', 0)} lost"
            f"{f' ({d} to distance alone)' if (d := c.get('link_lost_distance')) else ''}; "
            f"values replaced by the robot's own: {c.get('robot_missing', 0)}; malformed dropped: {malformed}")
    if result.epochs and result.storage_error is None:
        db = open_existing(result.db_path)
        # an interrupted run may hold truth but no estimate yet: nothing to summarize
        summary = summarize(db) if db.has_estimates() else None
        db.close()
        if summary is not None:
            record = summary.as_dict()
            record["deaths"] = _deaths_of(result.db_path)
            record["ended_early"] = result.ended_early
            record["faults_not_applied"] = result.faults_not_applied
            record["failures"] = result.failures  # empty when the run went well (result.ok)
            (out / "summary.json").write_text(json.dumps(record, indent=2))
            say(summary.format())
    for line in fault_lines(result.faults):  # (deaths and their restarts are listed below)
        say(line)
    for rec in result.faults_not_applied:
        say(not_applied_line(rec))
    for line in death_lines(_deaths_of(result.db_path)):
        say(line)
    for note in result.notes:
        if not note.startswith(("robot/", "base/", "target/")):  # deaths are listed above
            say(note)
    for note in result.viewer.get("notes", []):
        say(note, file=sys.stderr)
    if result.viewer.get("url"):
        from orchestration.viewer.rerun_sink import stop_command

        say(f"web viewer (still serving; stop it with: {stop_command(result.viewer['viewer_pid'])}): "
            f"{result.viewer['url']}")
    say(f"run database: {result.db_path}"  # nodes started elsewhere (--no-spawn) log there
        + (f"   node logs: {result.db_path.parent / 'logs'}" if opts.spawn else ""))
    if result.storage_error is not None:
        return _stopped(f"the run database could not be written: {result.storage_error}", result.db_path)
    if not result.ok:
        say(failed_text(result.failures), file=sys.stderr)
        return 1
    if result.ended_early:
        say(f"run ended early: {result.ended_early}", file=sys.stderr)
        return EXIT_STOPPED
    return 0


def _stopped(reason: str, db_path: Path, code: int = EXIT_STOPPED, record_in: Path | None = None) -> int:
    """A run that could not go on: what the database holds (it is consistent: every write since
    the last commit was rolled back), then the reason on one line; exit code 3 (1: interrupted).
    ``record_in`` (an in-memory run interrupted): its folder then says so as an interrupted cluster
    run's does (the meta's failures, summary.json with them, scenario.json)."""
    from orchestration.rundb import open_existing
    from orchestration.summary import summarize

    try:
        db = open_existing(db_path)
        try:
            if record_in is not None:
                db.set_meta("failures", [reason])
                db.set_meta("engine", "in-memory")
                db.commit()
                meta = db.meta()
                if "scenario" in meta:
                    (record_in / "scenario.json").write_text(json.dumps(json.loads(meta["scenario"]), indent=1))
            epochs = db.conn.execute("SELECT COUNT(*) FROM truth").fetchone()[0]
            robots = db.conn.execute("SELECT COUNT(*) FROM estimates").fetchone()[0]
            if robots:
                summary = summarize(db)
                if record_in is not None:
                    (record_in / "summary.json").write_text(json.dumps({**summary.as_dict(), "failures": [reason]},
                                                                       indent=2))
                say(summary.format())
        finally:
            db.conn.close()
        say(f"recorded before the stop: {epochs} epochs, {robots} tracker estimates in {db_path.resolve()}")
    except Exception as exc:  # the summary is a courtesy; the reason below is what matters
        say(f"nothing readable was recorded in {db_path.resolve()}: {exc}")
    say(f"run {'stopped' if code == EXIT_STOPPED else 'failed'}: {reason}", file=sys.stderr)
    return code


def _deaths_of(db_path) -> list[dict]:
    from orchestration.rundb import open_existing

    try:
        db = open_existing(db_path)
    except FileNotFoundError:
        return []
    try:
        return db.deaths()
    finally:
        db.conn.close()


def main(argv: list[str] | None = None) -> int:
    p = OneLineParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_scenario_args(p)
    p.add_argument("--in-memory", action="store_true", help="run every node in this process (deterministic)")
    p.add_argument("--out", help="output folder for the run database, summary and node logs (default: a new "
                                 "runs/<time>); refused when it holds an earlier run, unless --overwrite")
    p.add_argument("--overwrite", action="store_true",
                   help="let --out be a folder that holds an earlier run: that run's files (run.sqlite and its "
                        "journal, summary.json, scenario.json, cluster.json, viewer.json, run.rrd, zenoh/, the node "
                        "logs in logs/) are removed first; other files stay; and let --rrd replace a recording")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.add_argument("-v", "--verbose", action="store_true")
    w = p.add_argument_group("watching (issue 17; needs the view extra: pip install -e '.[view]')")
    w.add_argument("--view", nargs="?", const="native", choices=["native", "web"], default=None,
                   help="watch the run in Rerun: the native viewer (default) or 'web' (prints the URL)")
    w.add_argument("--rrd", default=None, metavar="PATH",
                   help="record the run for replay to this .rrd file (its folder is created, as --out's); "
                        "refused when the file exists, unless --overwrite and it is a recording")
    z = p.add_argument_group("zenoh cluster")
    z.add_argument("--port", type=int, default=None, help="router port on 127.0.0.1 (default: a free one below 32768)")
    z.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=connect_arg,
                   help="use this (external) router instead of starting one; repeatable")
    z.add_argument("--zenoh-config", default=None, metavar="FILE", help="Zenoh JSON5 config for every node")
    z.add_argument("--no-spawn", action="store_true",
                   help="start no nodes here: they run elsewhere (other hosts) against the same router")
    z.add_argument("--prefix", default="rt", help="key prefix of this run (default rt)")
    z.add_argument("--pin-cpus", choices=["auto", "on", "off"], default="auto",
                   help="pin each local process to one CPU, neighbours together (auto: only when there are "
                        "more processes than CPUs, where it is faster; see common/transport/placement.py)")
    z.add_argument("--cpu-latency", choices=wakeup.MODES, default="auto",
                   help="hold this host's CPUs out of deep idle states while the run lasts (Linux PM QoS, "
                        "/dev/cpu_dma_latency; root only): wake-ups answer in tens of microseconds instead of "
                        "hundreds, at the cost of power (auto: where permitted; see common/transport/wakeup.py)")
    z.add_argument("--link", action="append", default=[], metavar="I-J=DELAY_MS[,JITTER_MS[,LOSS]]",
                   help="emulated quality of one link (repeatable); others use --delay-ms/--jitter-ms/--loss")
    z.add_argument("--settle", type=float, default=0.5, help="seconds between the startup barrier and 'go'")
    z.add_argument("--stall-timeout", type=float, default=60.0, help="fail after this long without a new epoch")
    z.add_argument("--garbage", type=int, default=0, metavar="ROUNDS",
                   help="publish malformed messages on every node key ROUNDS times during the run, at most once "
                        "an epoch (a test)")
    z.add_argument("--scenario-json", default=None, metavar="FILE",
                   help="the exact scenario as JSON (as written to <out>/scenario.json); not with --scenario or a "
                        "scenario flag (put the values in the file)")
    z.add_argument("--node-log-level", default="WARNING", type=log_level_arg, help="log level of the node processes")
    z.add_argument("--force", action="store_true",
                   help="start the team even when its estimated memory exceeds what this machine has available "
                        "(in memory too)")
    f = p.add_argument_group("faults and security (issue 7)")
    f.add_argument("--fault", action="append", default=[], metavar="LINE",
                   help="a fault to inject, e.g. 'at=5s kill robot 3', 'at=40 restart base'; without at= it is "
                        "applied as the run starts, before epoch 0 (recorded at epoch -1) (repeatable; "
                        "see python -m orchestration.faults --help)")
    f.add_argument("--faults-file", default=None, metavar="FILE", help="fault lines, one per line (# comments)")
    f.add_argument("--on-death", choices=["continue", "restart", "abort"], default="continue",
                   help="what a node process that exits on its own (a crash, a kill from outside) leads to: the "
                        "team goes on without it (default), it is started again (rejoin, recover, resume), or "
                        "the run fails")
    f.add_argument("--max-restarts", type=int, default=None, metavar="N",
                   help="with --on-death restart: at most N restarts of one node per minute (default 5)")
    f.add_argument("--no-auth", action="store_true",
                   help="no per-run credentials and ACL on the launcher's router (on by default)")
    f.add_argument("--tls", action="store_true", help="TLS on the launcher's router (throwaway CA)")
    f.add_argument("--keep-credentials", action="store_true",
                   help="keep <out>/zenoh (the run's passwords, configs and plan-signing key) after the run; "
                        "by default it is removed when the run ends")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING,
                        format="%(asctime)s %(name)s %(levelname)s %(message)s")
    try:
        if getattr(args, "scenario_json", None) is not None:  # given empty: refused by load_json, not ignored
            try:  # the file is the exact scenario: a flag beside it would be silently ignored
                check_exact(args)
            except UsageError as exc:
                say(f"bad option: {exc}", file=sys.stderr)
                return EXIT_USAGE
            scenario = config.load_json(args.scenario_json, "--scenario-json")
        else:
            scenario = scenario_from_args(args)
    except ConfigError as exc:
        say(f"bad configuration: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.view == "native":
        from orchestration.viewer.rerun_sink import no_display

        if no_display(args.view):
            say(f"bad option: {no_display(args.view)}", file=sys.stderr)
            return EXIT_USAGE
    try:
        if args.in_memory:
            check_in_memory(args, p, scenario)
            return run_memory(args, scenario)
        if args.max_restarts is not None and args.on_death != "restart":  # refused, not silently unread
            raise UsageError("--max-restarts", f"only read with --on-death restart (this run is --on-death "
                                               f"{args.on_death})")
        return run_zenoh(args, scenario)
    except UsageError as exc:
        say(f"bad option: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except ConfigError as exc:
        say(f"bad configuration: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except StorageError as exc:  # the database could not even be created
        say(f"run stopped: {exc}", file=sys.stderr)
        return EXIT_STOPPED
    except TrackingError as exc:
        say(f"run failed: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except ConnectionError as exc:  # this process's session (the router listens, yet refuses it)
        say(f"run failed: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_FAILED
    except ValueError as exc:  # a fault line that does not parse
        say(f"bad option: {exc}", file=sys.stderr)
        return EXIT_USAGE
    except OSError as exc:  # a file the launcher writes besides the database (cluster.json, logs)
        say(f"run failed: {exc}", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
