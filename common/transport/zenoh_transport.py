"""The Zenoh transport: one Zenoh session per process, behind the :class:`common.transport.base.Transport` seam.

Threads
-------
Zenoh runs subscriber callbacks on its own threads. Those callbacks only decode, validate and
enqueue (a malformed payload is logged, counted in ``stats.malformed`` and dropped); they never
call node logic. :meth:`ZenohTransport.poll`, in the caller's thread, moves queued messages
through the optional link emulation and dispatches them to the handlers.

With ``channel=True`` one subscription, the node's hot one (a robot's links, the heartbeats at
the base station and the target), is served without a Python callback thread: zenoh pushes its
samples into a FIFO channel that ``poll`` drains and decodes in the caller's thread, which saves
a thread (and GIL) hand-off per message (measured in BENCHMARKS.md, issue 3). Each message
reaches the handler as the message decoded (a Consensus too: one path for every node, in memory
and over Zenoh). zenoh's ``recv`` has no timeout, so while
``poll`` is blocked on the channel the other subscriptions' callbacks and a ticker thread wake it
with an empty session-local put on a key of the hot subscription (``_wake`` in place of its
first wildcard chunk); such a put never leaves the process, and none is made while ``poll``
runs, so wake-ups never pile up in the channel. The ticker wakes it every ``_TICK`` seconds, at
the end of ``poll``'s timeout, and when the first message held back by link emulation is due
(a held message used to wait for the next tick: a 1 ms emulated delay made lockstep 15 times
slower). The shells use the channel only in lockstep mode; realtime keeps the callbacks.

Validation
----------
Beyond the codec's schema checks, a message must fit the key it arrived on (see
:func:`check_key`): a :class:`Consensus` on ``{p}/link/{i}/{j}`` must say sender i and receiver
j, a :class:`Measurement` on ``{p}/target/meas/{i}`` must be for robot i, and so on. So a node
never sees a message of the wrong type on one of its keys.

Link emulation
--------------
Linux netem is not available here, so per-link delay and loss are applied on the receiving
side, in the application: a ``link`` object with ``decide(key, msg) -> float | None`` returns a
delay in seconds (0 to deliver at once) or None to drop; the transport holds delayed messages
until arrival + delay and counts ``stats.delayed`` and ``stats.dropped``. ``decide`` runs in the
caller's thread, so it may use its own random generator.

Publishing
----------
One publisher per key, declared on first use and cached, with ``CongestionControl.BLOCK``: in
lockstep a dropped measurement, ack or consensus message would stall or change the run, so no
protocol message is ever dropped by congestion control.

Why it is long: :class:`ZenohTransport` is one object owning one session, its callbacks, its
queue and hot channel, its held (delayed) messages and its publishers; their locking and
shutdown order are one piece.
"""

from __future__ import annotations

import atexit
import heapq
import itertools
import json
import logging
import os
import queue
import threading
import time
import weakref
from collections.abc import Callable
from typing import Any

import zenoh

from common.transport import placement
from common.transport.base import Handler, LivelinessHandler, TransportStats
from common.transport.cli import ZenohOptions, zenoh_words
from common.wire import codec
from common.wire.keys import DEFAULT_PREFIX, message_rule, wake_key

log = logging.getLogger(__name__)

_MAX_WAIT = 0.1  # longest single blocking wait inside poll, so a stop flag is seen promptly
_LOG_FIRST = 20  # malformed messages logged per key before logging only every _LOG_EVERY-th
_LOG_EVERY = 1000
_LOG_TOTAL = 60  # malformed messages logged in all (a fuzz burst hits every key) before only the counts are kept
_TICK = 0.05  # the channel's longest blocking wait (s): stop flags, deadlines and signals are seen this often
_CHANNEL_CAPACITY = 4096
_STAY_MAX = 256  # hot messages one poll(stay=True) dispatches at most before it returns
_NEVER = float("inf")


# --- configuration --------------------------------------------------------------------------
def make_config(opts: ZenohOptions) -> zenoh.Config:
    """A Zenoh config from options: file first, then mode, endpoints and scouting on top."""
    conf = zenoh.Config.from_file(opts.config_file) if opts.config_file else zenoh.Config()
    conf.insert_json5("mode", json.dumps(opts.mode))
    connect = opts.effective_connect()
    listen = opts.effective_listen()
    if connect or not opts.config_file:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if listen or not opts.config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("scouting/multicast/enabled", json.dumps(bool(opts.multicast_scouting)))
    return conf


def session_lease(opts: ZenohOptions) -> float:
    """Seconds of the session lease ``opts`` gives (``transport/link/tx/lease``; zenoh's default
    10 s): a peer not heard from for that long is dropped by the router."""
    try:
        return float(json.loads(make_config(opts).get_json("transport/link/tx/lease"))) / 1000.0
    except Exception:  # a config zenoh reads differently: its default
        return 10.0


#: Zenoh's runtimes with one worker thread each (``ZENOH_RUNTIME``, read when a process opens its
#: first session). By default every session starts two rx, two app and two acceptor workers;
#: a cluster is ten or more such processes on a few cores, where each extra thread is extra
#: context switches (BENCHMARKS.md, issue 3). A ``ZENOH_RUNTIME`` set in the environment wins.
SMALL_RUNTIME = ("(app: (worker_threads: 1), tx: (worker_threads: 1), rx: (worker_threads: 1), "
                 "net: (worker_threads: 1), acc: (worker_threads: 1))")


def tune_runtime() -> None:
    """Use :data:`SMALL_RUNTIME` unless the environment says otherwise (before the first session)."""
    os.environ.setdefault("ZENOH_RUNTIME", SMALL_RUNTIME)


#: zenoh's threads that a ``put`` wakes up (by their names under ``ZENOH_RUNTIME``): they run
#: with the SCHED_BATCH policy, which never preempts a running thread on wake-up. A put wakes
#: the session's tx thread; as a normal thread it would preempt the very thread that called put
#: (both on the same CPU when pinned, common.transport.placement), and that thread, mid-round, then waits
#: behind everything else runnable on its CPU before it can go on. As batch threads they run as
#: soon as the caller blocks for the next message, a few microseconds later (BENCHMARKS.md,
#: issue 3). rx threads stay normal: a message that arrives should wake its node at once.
#: ``RT_SCHED_BATCH=0`` in the environment turns it off.
#: Zenoh may start a thread only once its link to the router is up, after ``open`` has
#: returned, so the transport looks again whenever it declares a publisher.
BATCH_THREADS = ("tx-", "app-")


def batch_sender_threads() -> int:
    """Give this process's zenoh tx and app threads the SCHED_BATCH policy (Linux; a no-op
    elsewhere or with ``RT_SCHED_BATCH=0``). Returns how many threads it changed."""
    if os.environ.get("RT_SCHED_BATCH", "1") == "0" or not hasattr(os, "SCHED_BATCH"):
        return 0
    changed = 0
    for tid, name in placement.threads():
        try:
            if name.startswith(BATCH_THREADS) and os.sched_getscheduler(tid) != os.SCHED_BATCH:
                os.sched_setscheduler(tid, os.SCHED_BATCH, os.sched_param(0))
                changed += 1
        except OSError:  # the thread is gone, or the system refuses: leave it
            continue
    return changed


class Abandoned(ConnectionError):
    """:func:`open_session` stopped retrying because its ``give_up`` said why (a node whose
    launcher is gone does not wait out ``--open-timeout`` for a router that will never come)."""


def open_session(opts: ZenohOptions, give_up: Callable[[], str | None] | None = None) -> zenoh.Session:
    """Open a session, retrying for ``opts.open_timeout`` seconds while the router is not up yet;
    ``give_up()``, asked before each retry, ends the wait with :class:`Abandoned` when it returns a reason."""
    tune_runtime()
    try:  # a config that cannot be built is wrong input, not a router that is not up yet
        make_config(opts)
    except zenoh.ZError as exc:
        raise ValueError(f"zenoh configuration{f' {opts.config_file}' if opts.config_file else ''}: "
                         f"{zenoh_words(exc)}") from None
    deadline = time.monotonic() + opts.open_timeout
    delay = 0.02
    while True:
        try:
            session = zenoh.open(_bounded(make_config(opts), deadline, opts.open_timeout))
            batch_sender_threads()  # its runtimes' threads exist once it is open
            return session
        except zenoh.ZError as exc:
            why = give_up() if give_up is not None else None
            if why is not None:
                raise Abandoned(f"stopped waiting for the router: {why}") from exc
            if time.monotonic() + delay > deadline:
                raise ConnectionError(
                    f"could not open a zenoh session ({opts.mode}, connect={list(opts.effective_connect())}, "
                    f"listen={list(opts.effective_listen())}) within {opts.open_timeout} s: "
                    f"{zenoh_words(exc)}") from exc
            time.sleep(delay)
            delay = min(delay * 2, 0.5)


#: ms the handshake of one attempt to open a session is given at least, however near the deadline
#: (the session keeps it for its reconnections: a router restarted, authentication on a loaded host)
MIN_HANDSHAKE_MS = 1000


def _bounded(conf: zenoh.Config, deadline: float, open_timeout: float) -> zenoh.Config:
    """``conf`` with its handshake timeout (``transport/unicast/open_timeout``, zenoh's default
    10 s) cut to the time left before ``deadline`` when the ``open_timeout`` asked for is shorter
    than it (at least MIN_HANDSHAKE_MS): a port that accepts TCP and never answers as a router held
    ``--open-timeout 1`` for 10.7 s, which then said "within 1.0 s". A longer open timeout (the
    default 10 s) leaves the config as it is."""
    try:
        given = float(json.loads(conf.get_json("transport/unicast/open_timeout")))
    except Exception:  # a config zenoh reads differently: left as it is
        return conf
    left = max(MIN_HANDSHAKE_MS, int(1000 * (deadline - time.monotonic())))
    if 1000 * open_timeout < given and left < given:
        conf.insert_json5("transport/unicast/open_timeout", json.dumps(left))
    return conf


# --- key / message consistency ----------------------------------------------------------------
def check_key(key: str, msg: Any, prefix: str = DEFAULT_PREFIX) -> None:
    """Raise :class:`codec.DecodeError` if ``msg`` does not belong on ``key`` of the key layout.

    Keys outside the run prefix, or not in the layout of :mod:`common.wire.keys`, are not checked.
    """
    expected, ids = message_rule(key, prefix)  # the key layout's parse (common.wire.keys), cached there
    if expected is None:
        return
    if type(msg) is not expected:
        raise codec.DecodeError(f"{type(msg).__name__} on key {key!r}, expected {expected.__name__}")
    for name, value in ids:
        if value is None or getattr(msg, name) != value:
            raise codec.DecodeError(f"{name}={getattr(msg, name)} does not match key {key!r}")


# --- the transport --------------------------------------------------------------------------
_OPEN: weakref.WeakSet[ZenohTransport] = weakref.WeakSet()


@atexit.register
def _close_all() -> None:
    """A session left open with a callback subscriber hangs the interpreter at exit: close them."""
    for t in list(_OPEN):
        try:
            t.close()
        except Exception:  # pragma: no cover - best effort at exit
            pass


class ZenohTransport:
    """A :class:`common.transport.base.Transport` over one Zenoh session (a client of a router by default).

    Parameters
    ----------
    opts : how to reach the network (ignored when ``session`` is given).
    session : an already open session to use; the transport then closes it on :meth:`close`
        only if ``own_session`` is true.
    name : for log messages.
    link : optional link emulation, ``decide(key, msg) -> delay seconds | None (drop)``.
    validate_keys : check that each message fits its key (:func:`check_key`).
    channel : serve the first ``subscribe(..., hot=True)`` through a FIFO channel drained by
        ``poll`` (see the module docstring).
    log_malformed : malformed messages logged in all before only the counts are kept (and one
        in ``_LOG_EVERY`` per key); the launcher, whose log is the user's terminal, logs fewer.
    give_up : while the session cannot be opened yet, asked before each retry (:func:`open_session`).
    """

    def __init__(self, opts: ZenohOptions | None = None, *, session: zenoh.Session | None = None,
                 own_session: bool = True, name: str = "node", link: Any = None,
                 validate_keys: bool = True, channel: bool = False, log_malformed: int = _LOG_TOTAL,
                 give_up: Callable[[], str | None] | None = None):
        self.opts = opts or ZenohOptions()
        self.name = name
        self.link = link
        self.validate_keys = validate_keys
        self.stats = TransportStats()
        self.malformed_log: list[tuple[str, str]] = []  # the last (key, reason) pairs, bounded
        self._lock = threading.Lock()
        self._queue: queue.SimpleQueue = queue.SimpleQueue()
        self._held: list[tuple[float, int, Handler, str, Any]] = []  # heap of delayed messages
        self._seq = itertools.count()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self._subscribers: list[Any] = []
        self._handlers_of: dict[str, list[Handler]] = {}  # callback subscriptions by key expression
        self._tokens: dict[str, zenoh.LivelinessToken] = {}
        self._queryables: dict[str, Any] = {}
        self._replies: dict[str, bytes] = {}
        self._malformed_per_key: dict[str, int] = {}
        self._malformed_logged = 0  # log lines of malformed messages so far (at most about log_malformed)
        self._log_malformed = log_malformed
        self._closed = False
        self._channel_wanted = channel
        self._channel: Any = None  # the hot subscription's FIFO handler
        self._channel_handler: Handler | None = None
        self._wake_key: str | None = None
        self._sleeping = False  # poll is blocked (or about to block) on the channel
        self._tick_due = False  # the ticker ticked since poll began (ends a poll(stay=True))
        self._ticker: threading.Thread | None = None
        # poll -> ticker: wake poll by _wake_by (its timeout's end, the first held message's due
        # time); _ticker_at is when the ticker wakes by itself (-inf while it is awake)
        self._tick_cond = threading.Condition()
        #: link emulation's losses, told to whoever asks (NodeHost: a node's ``on_lost``)
        self.on_lost: Handler | None = None
        self._wake_by = _NEVER
        self._ticker_at = -_NEVER
        if session is None:
            self.session = open_session(self.opts, give_up)
            self._own_session = True
        else:
            self.session = session
            self._own_session = own_session
        _OPEN.add(self)

    # --- context manager -------------------------------------------------------------------
    def __enter__(self) -> ZenohTransport:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # --- Transport protocol ------------------------------------------------------------------
    def now(self) -> float:
        return time.monotonic()

    def publish(self, key: str, msg: Any) -> None:
        self.publish_raw(key, codec.encode(msg))

    def publish_raw(self, key: str, data: bytes) -> None:
        """Put bytes on a key as they are (tests use it to send garbage)."""
        if self._closed:
            raise RuntimeError(f"{self.name}: transport is closed")
        pub = self._publishers.get(key)
        if pub is None:
            pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            self._publishers[key] = pub
            batch_sender_threads()  # a tx thread started since the session opened
        pub.put(data)
        self.stats.published += 1

    def subscribe(self, keyexpr: str, handler: Handler, hot: bool = False) -> None:
        wake = wake_key(keyexpr)
        if hot and self._channel_wanted and self._channel is None and wake is not None:
            sub = self.session.declare_subscriber(keyexpr, zenoh.handlers.FifoChannel(_CHANNEL_CAPACITY))
            self._subscribers.append(sub)
            self._channel, self._channel_handler, self._wake_key = sub.handler, handler, wake
            self._ticker = threading.Thread(target=self._tick_loop, name=f"{self.name}-ticker", daemon=True)
            self._ticker.start()
            return
        handlers = self._handlers_of.get(keyexpr)
        if handlers is not None:
            # the same key expression again (two nodes on one transport, as the launcher's
            # recorder and fault monitor): one subscriber, each message decoded once for all
            handlers.append(handler)
            return
        handlers = [handler]
        enqueue = self._enqueue
        message_of = self._message_of

        def on_sample(sample: zenoh.Sample) -> None:
            # zenoh thread: decode, validate, enqueue; nothing else
            if self._closed:
                return
            key = str(sample.key_expr)
            msg = message_of(key, sample.payload.to_bytes())
            if msg is not None:
                arrival = time.monotonic()
                for h in handlers:
                    enqueue((0, h, key, msg, arrival))

        self._subscribers.append(self.session.declare_subscriber(keyexpr, on_sample))
        self._handlers_of[keyexpr] = handlers  # only once zenoh has taken the subscriber

    def declare_liveliness(self, key: str) -> None:
        if key not in self._tokens:
            self._tokens[key] = self.session.liveliness().declare_token(key)

    def watch_liveliness(self, keyexpr: str, handler: LivelinessHandler) -> None:
        enqueue = self._enqueue

        def on_sample(sample: zenoh.Sample) -> None:
            if self._closed:
                return
            enqueue((1, handler, str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT, 0.0))

        self._subscribers.append(
            self.session.liveliness().declare_subscriber(keyexpr, on_sample, history=True))

    def poll(self, timeout: float | None = 0.0, stay: bool = False) -> int:
        """Dispatch what has arrived (and delayed messages now due), waiting up to ``timeout``
        seconds for the first one (None: until one arrives). Returns how many were dispatched.

        ``stay`` (hot channel only): go on dispatching the hot subscription's messages as they
        come instead of returning after the first; return once a message of another
        subscription was dispatched, or the ticker has ticked since this call began (every
        ``_TICK``: so within about ``_TICK`` while messages keep coming, ``timeout`` being about
        the wait for the first one only), or after ``_STAY_MAX`` messages. A node shell then
        does its own periodic work (deadlines, commands) every ``_TICK`` or so instead of after
        every message of its rounds."""
        if self._closed:
            return 0
        if self._channel is not None:
            return self._poll_channel(timeout, stay)
        end = None if timeout is None else time.monotonic() + max(0.0, timeout)
        done = 0
        while True:
            while True:
                try:
                    item = self._queue.get_nowait()
                except queue.Empty:
                    break
                done += self._admit(item)
            done += self._release_due()
            if done or self._closed:
                return done
            now = time.monotonic()
            wait = _MAX_WAIT if end is None else min(_MAX_WAIT, end - now)
            if self._held:
                wait = min(wait, self._held[0][0] - now)
            if wait <= 0:
                if end is not None and now >= end:
                    return done
                continue
            try:
                item = self._queue.get(timeout=wait)
            except queue.Empty:
                continue
            done += self._admit(item)

    def _poll_channel(self, timeout: float | None, stay: bool = False) -> int:
        """:meth:`poll` with a hot channel: dispatch what the callbacks queued, else take the
        next sample of the channel, blocking for it (a cold message wakes it, and the ticker at
        the timeout's end, when a held message is due, and every ``_TICK``). A blocking
        ``recv`` on a channel that holds samples returns at once, so while it waits for
        messages it makes no ``try_recv`` that comes back empty; only a poll whose time is up
        drains the channel with ``try_recv``. Runs once per message or so, so it makes no call
        it does not need (the time is read while nothing was dispatched, or messages are held)."""
        channel, pending, take = self._channel, self._queue, self._take
        end = None
        done = 0
        self._tick_due = False
        while True:
            cold = 0
            while not pending.empty():  # only this thread takes from it
                cold += self._admit(pending.get_nowait())
            if self._held:
                cold += self._release_due()
            done += cold
            if self._closed or cold or (done and (not stay or done >= _STAY_MAX or self._tick_due)):
                return done
            if timeout is not None and not done:
                now = time.monotonic()
                if end is None:
                    end = now + max(0.0, timeout)
                if now >= end:
                    # nothing dispatched and the time is up: what the channel holds already, all of it
                    sample = channel.try_recv()
                    while sample is not None:
                        done += take(sample)
                        sample = channel.try_recv()
                    return done
            # Block on the channel. Callbacks and the ticker wake it only while _sleeping is set,
            # so wake-ups never pile up in the channel; the queue and the time are checked again
            # after setting it, so an item queued (or a time come) since the checks above is
            # never left waiting for a tick.
            wake_by = self._held[0][0] if self._held else _NEVER
            if end is not None and not done and end < wake_by:
                wake_by = end
            if wake_by != _NEVER and wake_by != self._wake_by:  # the same time asked again: no lock
                self._wake_at(wake_by)
            self._sleeping = True
            if not pending.empty() or (wake_by != _NEVER and time.monotonic() >= wake_by):
                self._sleeping = False
                continue
            try:
                sample = channel.recv()
            except Exception:  # the subscriber is gone (closing)
                return done
            finally:
                self._sleeping = False
            done += take(sample)  # a wake-up counts 0; the loop's test then ends a stay that is due

    def _take(self, sample: zenoh.Sample) -> int:
        """Decode, check and dispatch one sample of the hot channel (a wake-up is skipped)."""
        key = str(sample.key_expr)
        data = sample.payload.to_bytes()
        if not data and key == self._wake_key:
            return 0
        msg = self._message_of(key, data)
        if msg is None:
            return 0
        if self.link is None:  # a robot's rounds in lockstep: straight to the node
            self.stats.delivered += 1
            self._channel_handler(key, msg)
            return 1
        return self._admit((0, self._channel_handler, key, msg, time.monotonic()))

    def _enqueue(self, item: tuple) -> None:
        """From a callback thread: queue a message for ``poll`` and wake a ``poll`` blocked on the channel."""
        self._queue.put(item)
        if self._sleeping:
            self._wake()

    def _wake(self) -> None:
        try:
            self.session.put(self._wake_key, b"", allowed_destination=zenoh.Locality.SESSION_LOCAL)
        except Exception:  # closing
            pass

    def _wake_at(self, t: float) -> None:
        """Have the ticker wake a poll blocked on the channel at time ``t`` (monotonic)."""
        with self._tick_cond:
            self._wake_by = t
            if t < self._ticker_at:  # the ticker sleeps beyond t: it sets out again
                self._tick_cond.notify()

    def _tick_loop(self) -> None:
        cond = self._tick_cond
        next_tick = time.monotonic() + _TICK
        while not self._closed:
            with cond:
                now = time.monotonic()
                target = min(next_tick, self._wake_by)
                if target > now:
                    self._ticker_at = target
                    cond.wait(target - now)
                    self._ticker_at = -_NEVER
                    now = time.monotonic()
                due = self._wake_by <= now
                if due:
                    self._wake_by = _NEVER  # poll asks again before it blocks again
            if now >= next_tick:
                next_tick = now + _TICK
                self._tick_due = True  # a poll(stay=True) returns at its next message
                due = True
            if due and self._sleeping and not self._closed:
                self._wake()

    def close(self) -> None:
        """Undeclare everything and close the session; safe to call twice."""
        if self._closed:
            return
        self._closed = True
        _OPEN.discard(self)
        entities = (list(self._subscribers) + list(self._queryables.values())
                    + list(self._tokens.values()) + list(self._publishers.values()))
        self._subscribers.clear()
        self._queryables.clear()
        self._tokens.clear()
        self._publishers.clear()
        channel, self._channel = self._channel, None
        if channel is not None:  # empty it, so that no zenoh thread stays blocked on a full channel
            try:
                while channel.try_recv() is not None:
                    pass
            except Exception:
                pass
        for e in entities:
            try:
                e.undeclare()
            except Exception as exc:  # the session may already be gone
                log.debug("%s: undeclare failed: %s", self.name, exc)
        del channel
        if self._ticker is not None and self._ticker is not threading.current_thread():
            with self._tick_cond:
                self._tick_cond.notify()
            self._ticker.join(timeout=2 * _TICK)
        if self._own_session:
            try:
                self.session.close()
            except Exception as exc:
                log.debug("%s: session close failed: %s", self.name, exc)

    @property
    def closed(self) -> bool:
        return self._closed

    # --- plan queries (a late joiner asks for the current plan) --------------------------------
    def serve(self, key: str, msg: Any) -> None:
        """Answer queries on ``key`` with ``msg`` from now on (replaces the previous answer).

        The reply bytes are prepared here, in the caller's thread; the queryable callback only
        sends them, so node logic never runs on a zenoh thread.
        """
        self._replies[key] = codec.encode(msg)
        if key in self._queryables:
            return

        def on_query(query: zenoh.Query) -> None:
            data = self._replies.get(key)
            if data is not None and not self._closed:
                try:
                    query.reply(key, data)
                except Exception as exc:
                    log.debug("%s: reply on %s failed: %s", self.name, key, exc)

        self._queryables[key] = self.session.declare_queryable(key, on_query)

    def query(self, selector: str, timeout: float = 1.0) -> list[tuple[str, Any]]:
        """Ask every queryable on ``selector``; returns the valid (key, message) replies."""
        out = []
        for reply in self.session.get(selector, timeout=timeout):
            sample = reply.ok
            if sample is None:
                continue
            key = str(sample.key_expr)
            msg = self._message_of(key, sample.payload.to_bytes())
            if msg is not None:
                out.append((key, msg))
        return out

    # --- internals ------------------------------------------------------------------------------
    def _message_of(self, key: str, data: bytes) -> Any:
        """The message in ``data`` if it is valid and fits ``key``; else None, counted and logged
        as malformed. Never raises (it runs on zenoh's threads too)."""
        try:
            msg = codec.decode(data)
            if self.validate_keys:
                check_key(key, msg, self.opts.prefix)
            return msg
        except codec.DecodeError as exc:
            self._count_malformed(key, str(exc))
        except Exception as exc:  # never let anything escape into zenoh's thread
            self._count_malformed(key, f"{type(exc).__name__}: {exc}")
        return None

    def _count_malformed(self, key: str, reason: str) -> None:
        with self._lock:
            self.stats.malformed += 1
            self.stats.by_reason["malformed"] += 1
            n = self._malformed_per_key.get(key, 0) + 1
            self._malformed_per_key[key] = n
            self.malformed_log.append((key, reason))
            del self.malformed_log[:-100]
            say = n % _LOG_EVERY == 0 or (n <= _LOG_FIRST and self._malformed_logged < self._log_malformed)
            if say:  # counted under the lock: callbacks of several subscriptions run on their own threads
                self._malformed_logged += 1
            last = say and self._malformed_logged == self._log_malformed
        if say:
            log.warning("%s: dropped malformed message #%d on %s: %s", self.name, n, key, reason)
            if last:
                log.warning("%s: %d malformed messages logged; more are counted (the run's malformed_* "
                            "counters), one in %d per key logged", self.name, self._log_malformed, _LOG_EVERY)

    def _admit(self, item: tuple) -> int:
        kind, handler, key, payload, arrival = item
        if kind == 1:  # liveliness change
            handler(key, payload)
            return 1
        if self.link is not None:
            delay = self.link.decide(key, payload)
            if delay is None:
                self.stats.dropped += 1
                if self.on_lost is None:
                    return 0
                self.on_lost(key, payload)
                return 1
            if delay > 0:
                self.stats.delayed += 1
                heapq.heappush(self._held, (arrival + delay, next(self._seq), handler, key, payload))
                return 0
        self.stats.delivered += 1
        handler(key, payload)
        return 1

    def _release_due(self) -> int:
        done = 0
        now = time.monotonic()
        while self._held and self._held[0][0] <= now:
            _, _, handler, key, msg = heapq.heappop(self._held)
            self.stats.delivered += 1
            handler(key, msg)
            done += 1
        return done

    def malformed_by_key(self) -> dict[str, int]:
        with self._lock:
            return dict(self._malformed_per_key)
