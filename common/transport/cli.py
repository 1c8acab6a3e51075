"""Command-line flags shared by every process shell, and clean shutdown on SIGINT/SIGTERM.

This module does not import zenoh: it only turns flags into a :class:`ZenohOptions` value that
:func:`common.transport.zenoh_transport.make_config` turns into a Zenoh configuration. So a launcher can
build the flags of its children without opening a session.

Flags (every shell)::

    --zenoh-mode {client,peer,router}   Zenoh mode (default: client; the router shell: router)
    --connect ENDPOINT            repeatable; default tcp/127.0.0.1:7447 for a client
    --listen ENDPOINT             repeatable; default tcp/127.0.0.1:7447 for the router
    --zenoh-config FILE           a Zenoh JSON5 config file; the flags above override it
    --prefix PREFIX               the run's key prefix (default rt)
    --multicast-scouting          allow multicast scouting (off by default)
    --open-timeout SECONDS        how long to retry reaching the router at start (default 10)
    --log-level LEVEL
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import logging
import os
import re
import signal
import sys
import threading
from collections.abc import Sequence
from dataclasses import dataclass

from common.wire.keys import DEFAULT_PREFIX, check_prefix, is_utf8

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
MODES = ("client", "peer", "router")
#: Zenoh's link protocols addressed as ``host:port`` (the others take a path or a device name)
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic", "ws")
OTHER_PROTOCOLS = ("unixsock-stream", "unixpipe", "serial", "vsock")
LOG_LEVELS = ("CRITICAL", "ERROR", "WARNING", "INFO", "DEBUG")


def check_endpoint(text: str, connect: bool = False) -> str:
    """``text`` if it is a Zenoh endpoint ``<protocol>/<address>[?<metadata>][#<config>]`` whose
    address fits its protocol (``host:port``, port 0-65535, for the IP ones; 1-65535 to
    ``connect`` to: port 0 means any free port, which only a listener can take); else ValueError.

    Zenoh itself checks only the ``<protocol>/`` part when a config is built, so a typo such as
    ``tcp/127.0.0.1`` or ``tcp/host:99999`` would otherwise surface as a session that never
    opens."""
    form = "expected <protocol>/<host>:<port>, e.g. tcp/127.0.0.1:7447"
    proto, slash, rest = str(text).partition("/")
    address = rest.split("?", 1)[0].split("#", 1)[0]
    if not slash or not address:
        raise ValueError(f"endpoint {text!r}: {form}")
    if not is_utf8(text):
        raise ValueError(f"endpoint {text!r}: must be valid UTF-8 text")
    if proto in OTHER_PROTOCOLS:
        return text
    if proto not in IP_PROTOCOLS:
        raise ValueError(f"endpoint {text!r}: unknown protocol {proto!r} (known: "
                         f"{', '.join(IP_PROTOCOLS + OTHER_PROTOCOLS)})")
    host, colon, port = address.rpartition(":")
    if not colon or not host or host in ("[", "[]"):
        raise ValueError(f"endpoint {text!r}: {form}")
    if not (port.isdigit() and 0 <= int(port) <= 65535):
        raise ValueError(f"endpoint {text!r}: port {port!r} is not a number in 0-65535")
    if connect and int(port) == 0:
        raise ValueError(f"endpoint {text!r}: port 0 (any free port) is for listening; a router to connect to "
                         "listens on a port in 1-65535")
    return text


def check_log_level(level: str) -> str:
    """The upper-case logging level name, or ValueError naming the known ones."""
    name = str(level).upper()
    if name not in LOG_LEVELS:
        raise ValueError(f"log level {level!r}: expected one of {', '.join(LOG_LEVELS)}")
    return name


def zenoh_words(exc: Exception) -> str:
    """Zenoh's config error on one line: its message and position, without the Rust source path."""
    text = str(exc).strip()
    where = re.search(r"-->\s*(\d+:\d+)", text)
    said = [line.strip()[2:] for line in text.splitlines() if line.strip().startswith("= ")]
    words = said[0] if said else (text.splitlines()[0] if text else type(exc).__name__)
    words = re.sub(r"\s+at\s+\S+\.rs:\d+\.?$", "", words)
    # a parser's Rust debug form (a TOML file: 'TOML parsing error: Error { message: "...", ... }'): its message
    debug = re.search(r'Error \{ message: "((?:[^"\\]|\\.)*)"', words)
    if debug:
        head = words[:debug.start()].rstrip(": ")
        words = f"{head}: {debug.group(1)}" if head else debug.group(1)
    return words + (f" (at line:column {where.group(1)})" if where else "")


def log_level_arg(text: str) -> str:
    """argparse ``type`` of a log level flag."""
    try:
        return check_log_level(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def endpoint_arg(text: str) -> str:
    """argparse ``type`` of ``--listen``."""
    try:
        return check_endpoint(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def connect_arg(text: str) -> str:
    """argparse ``type`` of ``--connect``: an endpoint with a port to connect to."""
    try:
        return check_endpoint(text, connect=True)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def say(*values, file=None) -> None:
    """print(), flushed, for what a command line reports (the launcher, ``orchestration.summary``):
    a reader that has gone (stdout or stderr a pipe its reader closed, ``run_cluster.py | head -1``)
    ends the report, never the run. That stream goes to /dev/null from then on (so the
    interpreter's flush at exit has nothing to complain about) and the exit code stays the run's
    own; every file of the run is written before it is reported."""
    stream = sys.stdout if file is None else file
    try:
        print(*values, file=stream, flush=True)
    except BrokenPipeError:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, stream.fileno())
        os.close(devnull)


class OneLineParser(argparse.ArgumentParser):
    """An argparse parser whose errors are one line on stderr (``prog: error: ...``), exit code 2,
    instead of the usage block followed by the error."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


@dataclass(frozen=True)
class ZenohOptions:
    """How a process reaches the Zenoh network (see the module docstring for the flags)."""

    mode: str = "client"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    config_file: str | None = None
    prefix: str = DEFAULT_PREFIX
    multicast_scouting: bool = False
    open_timeout: float = 10.0

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"zenoh mode {self.mode!r}: expected one of {MODES}")
        if not self.open_timeout >= 0:  # NaN too: its deadline would never come
            raise ValueError(f"--open-timeout: must be a number of seconds >= 0, got {self.open_timeout!r}")
        for endpoint in self.connect:
            check_endpoint(endpoint, connect=True)
        for endpoint in self.listen:
            check_endpoint(endpoint)
        try:
            check_prefix(self.prefix)
        except ValueError as exc:
            raise ValueError(f"--prefix: {exc}") from None

    def effective_connect(self) -> tuple[str, ...]:
        """Connect endpoints, with the local default router for a client given nothing else."""
        if self.connect or self.config_file or self.mode != "client":
            return self.connect
        return (DEFAULT_ENDPOINT,)

    def effective_listen(self) -> tuple[str, ...]:
        if self.listen or self.config_file or self.mode != "router":
            return self.listen
        return (DEFAULT_ENDPOINT,)

    def to_argv(self) -> list[str]:
        """The flags that reproduce these options (for a launcher starting a child shell)."""
        argv = ["--zenoh-mode", self.mode, "--prefix", self.prefix, "--open-timeout", repr(self.open_timeout)]
        for e in self.connect:
            argv += ["--connect", e]
        for e in self.listen:
            argv += ["--listen", e]
        if self.config_file:
            argv += ["--zenoh-config", self.config_file]
        if self.multicast_scouting:
            argv.append("--multicast-scouting")
        return argv


def add_zenoh_args(parser: argparse.ArgumentParser, mode: str = "client") -> argparse.ArgumentParser:
    g = parser.add_argument_group("zenoh")
    g.add_argument("--zenoh-mode", dest="zenoh_mode", choices=MODES, default=mode,
                   help=f"Zenoh mode (default {mode})")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=connect_arg,
                   help=f"endpoint to connect to, repeatable (client default {DEFAULT_ENDPOINT})")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", type=endpoint_arg,
                   help=f"endpoint to listen on, repeatable (router default {DEFAULT_ENDPOINT})")
    g.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="Zenoh JSON5 config file; --connect/--listen/--zenoh-mode override it")
    g.add_argument("--prefix", default=DEFAULT_PREFIX, help=f"key prefix of the run (default {DEFAULT_PREFIX})")
    g.add_argument("--multicast-scouting", action="store_true", help="enable multicast scouting (off by default)")
    g.add_argument("--open-timeout", type=float, default=10.0, metavar="SECONDS",
                   help="retry reaching the router this long at start (default 10)")
    parser.add_argument("--log-level", default="WARNING", type=log_level_arg,
                        help=f"logging level: {', '.join(LOG_LEVELS)} (default WARNING)")
    return parser


def zenoh_options(args: argparse.Namespace) -> ZenohOptions:
    return ZenohOptions(mode=args.zenoh_mode, connect=tuple(args.connect), listen=tuple(args.listen),
                        config_file=args.zenoh_config, prefix=args.prefix,
                        multicast_scouting=args.multicast_scouting, open_timeout=args.open_timeout)


def setup_logging(level: str = "WARNING", name: str = "") -> None:
    """Log to stderr (stdout is for humans only; no tool parses it)."""
    fmt = f"%(asctime)s {name + ' ' if name else ''}%(levelname)s %(name)s: %(message)s"
    logging.basicConfig(level=getattr(logging, check_log_level(level)), format=fmt,
                        stream=sys.stderr)


class StopFlag:
    """Turns SIGINT and SIGTERM into a flag the node loop checks (so sessions close cleanly).

    A second signal while stopping raises :class:`KeyboardInterrupt` in the main thread, so a
    stuck loop can still be interrupted.
    """

    def __init__(self, signals: Sequence[int] = (signal.SIGINT, signal.SIGTERM)):
        self._event = threading.Event()
        self.signum: int | None = None
        if threading.current_thread() is threading.main_thread():
            for s in signals:
                signal.signal(s, self._handle)

    def _handle(self, signum, frame) -> None:
        if self._event.is_set():
            raise KeyboardInterrupt
        self.signum = signum
        self._event.set()

    def set(self) -> None:
        self._event.set()

    def is_set(self) -> bool:
        return self._event.is_set()

    __bool__ = is_set

    def wait(self, timeout: float | None = None) -> bool:
        return self._event.wait(timeout)


@contextlib.contextmanager
def profiled(name: str):
    """A developer aid for every process shell: with ``RT_PROFILE_DIR`` set, cProfile what runs
    inside and write ``<RT_PROFILE_DIR>/<name>.prof`` at the end (an exception included)."""
    folder = os.environ.get("RT_PROFILE_DIR")
    if not folder:
        yield
        return
    import cProfile

    prof = cProfile.Profile()
    prof.enable()
    try:
        yield
    finally:
        prof.disable()
        prof.dump_stats(os.path.join(folder, f"{name}.prof"))


CLOSE_WATCHDOG = 3.0  # seconds a session close may take before its stacks are dumped (close_watchdog)
#: the signal that ends a process whose close hung 1 s past CLOSE_WATCHDOG: the launcher tells
#: it from a failure (the run's work was done; orchestration.processes.stop_all notes it)
CLOSE_HUNG_SIGNAL = signal.SIGALRM


@contextlib.contextmanager
def close_watchdog(seconds: float = CLOSE_WATCHDOG):
    """Around a zenoh session's close, which once took more than 5 s on a loaded CI machine and
    must never keep the process: at ``seconds`` faulthandler (C, without the GIL) dumps every
    thread's stack to the log, and 1 s later the kernel ends the process with
    :data:`CLOSE_HUNG_SIGNAL` (a real-time timer whose default action, not a Python handler).
    It used to exit with code 1 (faulthandler's own exit), which the launcher took for a failure
    of the run. Main thread only. Where faulthandler cannot start its thread (a process at its
    memory or thread limit: ``ulimit -v``) the stacks are not dumped, and the timer still ends a
    hung close."""
    try:
        faulthandler.dump_traceback_later(seconds, exit=False)
    except RuntimeError as exc:  # "unable to start watchdog thread": the close is guarded all the same
        logging.getLogger(__name__).warning("no stack dump if the close hangs: %s", exc)
    previous = signal.signal(CLOSE_HUNG_SIGNAL, signal.SIG_DFL)
    signal.setitimer(signal.ITIMER_REAL, seconds + 1.0)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0.0)
        signal.signal(CLOSE_HUNG_SIGNAL, previous)
        faulthandler.cancel_dump_traceback_later()
