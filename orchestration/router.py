"""The Zenoh router shell: a Python session in router mode (zenohd is not installable here).

    python -m orchestration.router --listen tcp/127.0.0.1:7447

Every node is a client of it. It runs until SIGINT or SIGTERM, then closes its session and exits 0.
"""

from __future__ import annotations

import argparse
import logging
import os
import sys
from dataclasses import replace

from common.transport.cli import (
    OneLineParser,
    StopFlag,
    ZenohOptions,
    add_zenoh_args,
    close_watchdog,
    setup_logging,
    zenoh_options,
)

log = logging.getLogger("router")


def main(opts: ZenohOptions, stop: StopFlag | None = None, exit_with_parent: bool = False,
         parent_pid: int | None = None) -> int:
    """Run the router until a signal, or, with ``parent_pid`` (or ``exit_with_parent``: the
    parent it has now), until this process's parent is no longer that process: a launcher killed
    with SIGKILL leaves no router behind, even one killed while the router was still starting
    (the launcher passes its pid, so a parent gone before this process read it is seen too)."""
    from common.transport.zenoh_transport import Abandoned, open_session  # zenoh only once we run

    stop = stop or StopFlag()
    parent = parent_pid if parent_pid is not None else os.getppid() if exit_with_parent else None
    if parent is not None and os.getppid() != parent:
        log.warning("router: the launcher (pid %d) is gone before the router started; not starting", parent)
        return 0
    try:  # a signal while it retries to listen (its port taken) ends the retries, as a node's (common.transport.shell)
        session = open_session(opts, give_up=lambda: "stopped by a signal" if stop.is_set() else None)
    except Abandoned as exc:
        log.warning("router: %s; exiting", exc)
        return 0
    try:
        log.info("router %s listening on %s", session.info.zid(), list(opts.effective_listen()))
        while not stop.wait(0.2):
            if parent is not None and os.getppid() != parent:
                log.warning("router: the launcher (pid %d) is gone; stopping", parent)
                break
    finally:
        with close_watchdog():  # a close that hangs must not keep us
            session.close()
    log.info("router stopped")
    return 0


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = OneLineParser(prog="python -m orchestration.router", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    add_zenoh_args(parser, mode="router")
    parser.add_argument("--exit-with-parent", action="store_true",
                        help="stop when the process that started this router exits")
    parser.add_argument("--parent-pid", type=int, default=None, metavar="PID",
                        help="stop when this process's parent is no longer PID (the launcher passes its own: "
                             "a launcher gone while the router starts is seen too)")
    return parser.parse_args(argv)


if __name__ == "__main__":
    args = parse_args()
    setup_logging(args.log_level, "router")
    try:
        opts = zenoh_options(args)
        if opts.mode != "router":
            opts = replace(opts, mode="router")
        code = main(opts, exit_with_parent=args.exit_with_parent, parent_pid=args.parent_pid)
    except ValueError as exc:  # options or a Zenoh config that Zenoh refuses
        print(f"router: bad configuration: {exc}", file=sys.stderr)
        code = 2
    except ConnectionError as exc:  # could not listen (the port is taken) within --open-timeout
        print(f"router: {' '.join(str(exc).split())}", file=sys.stderr)
        code = 1
    sys.exit(code)
