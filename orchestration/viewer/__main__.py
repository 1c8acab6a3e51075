"""Watch a run in Rerun.

    python -m orchestration.viewer live --connect tcp/10.0.0.1:7447 --scenario-json runs/x/scenario.json
    python -m orchestration.viewer live ... --view web            # a web viewer; prints its URL and how to stop it
    python -m orchestration.viewer live ... --rrd runs/x/live.rrd  # record only (--view native: draw too)
    python -m orchestration.viewer view runs/20261216-061500      # a recorded run into runs/.../run.rrd
    python -m orchestration.viewer view runs/x --out x.rrd --open # ... and open it in the native viewer

``live`` is a Zenoh client like the robots (same --connect / --zenoh-config flags; with the
launcher's credentials it is the read-only user ``viewer``). It joins a running cluster at any
time and draws from then on; nobody waits for it. ``run_cluster.py --view`` / ``--rrd`` start
it for you. It runs at a lower priority (nice 10) than the team. Rerun's usage analytics are
off in everything this starts.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sqlite3
import sys
import time
from pathlib import Path

from common.errors import ConfigError, UsageError
from common.transport.cli import (
    OneLineParser,
    StopFlag,
    add_zenoh_args,
    close_watchdog,
    log_level_arg,
    profiled,
    setup_logging,
    zenoh_options,
)

log = logging.getLogger("orchestration.viewer")

EXIT_OK, EXIT_FAILED, EXIT_USAGE = 0, 1, 2
VIEWERS = ("native", "web", "none")
DRAIN_EVERY = 0.02  # s between the viewer's looks at what has arrived


def live(args: argparse.Namespace) -> int:
    from common.transport.shell import scenario_from_shell_args
    from common.wire.keys import Keys
    from orchestration.viewer import rerun_sink

    stop = StopFlag()
    try:
        scenario = scenario_from_shell_args(args)
    except (ConfigError, ValueError) as exc:
        print(f"viewer: bad configuration: {exc}", file=sys.stderr)
        return EXIT_USAGE
    if args.view is None:  # --rrd alone records only, as run_cluster.py's --rrd does
        args.view = "none" if args.rrd else "native"
    problem = rerun_sink.no_display(args.view)
    if problem:
        print(f"viewer: {problem}", file=sys.stderr)
        return EXIT_USAGE
    if args.view == "none" and not args.rrd:
        print("viewer: --view none needs --rrd PATH (else nothing would be drawn)", file=sys.stderr)
        return EXIT_USAGE
    from orchestration import preflight

    try:  # before a viewer starts or a recording is begun
        if args.zenoh_config:
            preflight.check_zenoh_config(args.zenoh_config)
        preflight.check_rrd(args.rrd)
        if args.info:  # written once the viewer runs: a directory there was a traceback, the viewer left up
            if Path(args.info).is_dir():
                raise UsageError("--info", f"{args.info} is a directory; give the path of the JSON file to write")
            preflight.writable_folder(Path(args.info).parent, "--info")
    except UsageError as exc:
        print(f"viewer: bad option: {exc}", file=sys.stderr)
        return EXIT_USAGE
    rerun_sink.analytics_off()
    if args.nice:
        os.nice(args.nice)  # an observer: on a busy host the team's processes go first
    opts = zenoh_options(args)
    keys = Keys(opts.prefix)
    info: dict = {"pid": os.getpid()}
    from common.transport.zenoh_transport import ZenohTransport

    try:  # first: a cluster it cannot join starts no viewer and leaves no recording
        transport = ZenohTransport(opts, name="viewer")
    except (ConnectionError, ValueError) as exc:
        hint = ("" if args.zenoh_config else "; a launcher's router with credentials needs --zenoh-config "
                "<out>/zenoh/viewer.json5 (kept after the run with --keep-credentials)")
        print(f"viewer: {' '.join(str(exc).split())}{hint}", file=sys.stderr)
        return EXIT_FAILED
    try:
        node, info = _start_drawing(args, scenario, keys, info)
    except BaseException:
        transport.close()
        raise
    return _draw(args, node, transport, keys, info, stop)


def _start_drawing(args: argparse.Namespace, scenario, keys, info: dict):
    """The viewer process (unless --view none) and the node that draws into it and/or the recording."""
    from orchestration.viewer import rerun_sink
    from orchestration.viewer.node import ViewerNode

    connect = None
    if args.view != "none":
        from orchestration.preflight import free_port

        grpc_port = args.grpc_port or free_port()
        web_port = args.web_port or (free_port() if args.view == "web" else None)
        logs = Path(args.info).parent / "logs" if args.info else None  # the launcher's run folder
        proc = rerun_sink.start_viewer(args.view, grpc_port, web_port,
                                       logs / "rerun-viewer.log" if logs and logs.is_dir() else None)
        connect = rerun_sink.grpc_url(grpc_port)
        info.update(viewer_pid=proc.pid, grpc=connect)
        if args.view == "web":
            info["url"] = rerun_sink.web_url(web_port, grpc_port)
            # the words of run_cluster.py --view web: the page outlives this process, which the user must know
            print(f"web viewer: {info['url']} (process group {proc.pid}; it stays up after this viewer exits; "
                  f"stop it with: {rerun_sink.stop_command(proc.pid)})", flush=True)
    sink = rerun_sink.RerunSink(scenario.team.n, rrd=args.rrd, connect=connect, wall_clock=True,
                                name=f"{scenario.name} (live)")
    node = ViewerNode(scenario, sink, keys)
    if args.info:
        _write_info(Path(args.info), info)
    return node, info


def _draw(args: argparse.Namespace, node, transport, keys, info: dict, stop) -> int:
    """Draw what the cluster publishes until a signal or (--exit-with-launcher) the launcher's end."""
    from common.transport.base import NodeHost, Presence

    launcher = Presence()  # the launcher's token: .gone once it was seen and has vanished

    def on_launcher(key: str, alive: bool) -> None:
        launcher.update("launcher", alive)

    from orchestration.viewer.rerun_sink import RecordingError

    code = EXIT_OK
    failure = None
    try:
        host = NodeHost(node, transport)
        if args.exit_with_launcher:
            transport.watch_liveliness(keys.all_launchers, on_launcher)
        for _, plan in transport.query(keys.plan, timeout=1.0):  # a late joiner: the plan in force
            node.add_plan(plan)
        transport.declare_liveliness(keys.viewer_up)  # the launcher may wait for this (bounded)
        while not stop.wait(DRAIN_EVERY):  # woken per batch, not per message (a tenth of the CPU time)
            transport.poll(0.0)
            host.tick()
            if launcher.gone:
                log.warning("viewer: the launcher is gone; exiting")
                break
    except Exception as exc:
        log.exception("viewer failed")
        code, failure = EXIT_FAILED, " ".join(str(exc).split()) or "an error without a message (see above)"
    finally:
        with close_watchdog():  # a zenoh close that hangs must not keep the viewer
            transport.close()
        try:
            node.close()  # draws what is left and flushes the recording
        except RecordingError as exc:  # a full disk: what was written stays, cut where the writer stopped
            code, failure = EXIT_FAILED, failure or str(exc)
            info["recording_error"] = exc.reason
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    info.update(epochs_drawn=node.epochs_drawn, cpu_s=round(r.ru_utime + r.ru_stime, 3), **node.stats)
    print(f"viewer: {node.epochs_drawn} epochs drawn, {info['cpu_s']:.2f} s CPU, {node.stats}", flush=True)
    if failure is not None:
        info["error"] = failure
        print(f"viewer: {failure}", flush=True)  # the log's last line: the launcher notes it
    if args.info:
        _write_info(Path(args.info), info)
    return code


def _write_info(path: Path, info: dict) -> None:
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(info))
    tmp.replace(path)


def view(args: argparse.Namespace) -> int:
    from orchestration.rundb import run_database, unreadable
    from orchestration.viewer import replay, rerun_sink

    if args.open:  # before anything is written: the native viewer needs a display
        problem = rerun_sink.no_display("native", "--open", "leave --open out and watch the recording where "
                                                            "there is a display (rerun PATH)")
        if problem:
            print(f"viewer: bad option: {problem}", file=sys.stderr)
            return EXIT_USAGE
    db = run_database(Path(args.run))
    if not db.exists():
        print(f"viewer: {db}: no run database there", file=sys.stderr)
        return EXIT_USAGE
    out = Path(args.out) if args.out else db.with_suffix(".rrd")
    from orchestration.preflight import check_rrd

    try:
        check_rrd(out, "--out")
    except UsageError as exc:  # without --out, the user gave no path: say which one it was, and the way out
        hint = "" if args.out else f" ({out} is where the recording goes without --out; give --out another path)"
        print(f"viewer: bad option: {exc}{hint}", file=sys.stderr)
        return EXIT_USAGE
    t0 = time.perf_counter()
    try:  # the whole database first: nothing is written at --out until it is read
        run = replay.read_run(db)
    except (KeyError, ValueError, TypeError, ConfigError, sqlite3.DatabaseError) as exc:
        # a bad input, like a missing file: not SQLite, no run tables, no scenario, another version's
        # (TypeError: a NULL where a run database has a number, as summary's)
        print(f"viewer: {db}: {unreadable(db, exc)}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"viewer: interrupted while reading {db}; nothing written", file=sys.stderr)
        return EXIT_FAILED
    try:  # rerun is imported here: without the viewer extra, an earlier recording at --out stays as it was
        sink = replay.rrd_sink(db, out, run[0])
    except KeyboardInterrupt:
        print("viewer: interrupted before the recording began", file=sys.stderr)
        return EXIT_FAILED
    try:
        node = replay.draw(*run, sink)
    except KeyboardInterrupt:  # Ctrl-C: a recording cut anywhere is no recording of the run
        out.unlink(missing_ok=True)
        print(f"viewer: interrupted; the incomplete recording {out} removed", file=sys.stderr)
        return EXIT_FAILED
    except BaseException:  # a bug of the drawing: its traceback, and no recording cut where it struck
        out.unlink(missing_ok=True)
        raise
    print(f"{out}: {node.epochs_drawn} epochs in {time.perf_counter() - t0:.1f} s")
    if args.open:
        import subprocess

        subprocess.Popen([rerun_sink.rerun_executable(), "--bind", "127.0.0.1", str(out)],  # its server: loopback
                         env=rerun_sink.analytics_off(dict(os.environ)), start_new_session=True,
                         stdin=subprocess.DEVNULL)
    return EXIT_OK


def main(argv: list[str] | None = None) -> int:
    from common.transport.shell import add_scenario_source_args

    p = OneLineParser(prog="python -m orchestration.viewer", description=__doc__,
                      formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)
    lv = sub.add_parser("live", help="join a running cluster and draw it")
    add_scenario_source_args(lv)
    add_zenoh_args(lv)
    lv.add_argument("--view", choices=VIEWERS, default=None,
                    help="native viewer (the default without --rrd), web viewer (prints its URL; it stays up) or none "
                         "(the default with --rrd: record only)")
    lv.add_argument("--rrd", default=None, metavar="PATH",
                    help="also record to this .rrd file (an earlier recording there is replaced, never another file)")
    lv.add_argument("--grpc-port", type=int, default=None, help="the viewer's gRPC port (default: a free one)")
    lv.add_argument("--web-port", type=int, default=None, help="the web viewer's HTTP port (default: a free one)")
    lv.add_argument("--info", default=None, metavar="FILE", help="write pid and viewer URL here (JSON)")
    lv.add_argument("--nice", type=int, default=10,
                    help="lower this process's priority by this much (default 10; 0: as the team's)")
    lv.add_argument("--exit-with-launcher", action="store_true",
                    help="exit when the cluster launcher's liveliness token vanishes")
    vw = sub.add_parser("view", help="turn a recorded run database into an .rrd")
    vw.add_argument("run", help="a run folder (with run.sqlite) or a run database")
    vw.add_argument("--out", default=None, help="the .rrd to write (default: next to the database; its folder is "
                                                "created, as run_cluster.py's --rrd's; an existing recording is "
                                                "replaced; any other file, such as run.sqlite, is refused)")
    vw.add_argument("--open", action="store_true", help="open it in the native viewer")
    vw.add_argument("--log-level", default="WARNING", type=log_level_arg,
                    help="logging level: CRITICAL, ERROR, WARNING, INFO, DEBUG (default WARNING)")
    args = p.parse_args(argv)
    setup_logging(args.log_level, "viewer")
    try:
        with profiled(f"viewer_{args.command}"):  # RT_PROFILE_DIR: a developer aid, as in the node shells
            return live(args) if args.command == "live" else view(args)
    except RuntimeError as exc:  # rerun not installed
        print(f"viewer: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except ImportError as exc:
        print(f"viewer: {exc}; install the viewer extra: pip install -e '.[view]'", file=sys.stderr)
        return EXIT_FAILED


if __name__ == "__main__":
    sys.exit(main())
