"""The transport seam: what node logic needs from a network, and an in-memory implementation.

Node logic (robot, base station, target, recorder) is written *sans I/O*: a node says which key
expressions it listens to, and each handler returns the messages it wants published. A
:class:`NodeHost` binds a node to a :class:`Transport`; the transport decides how messages travel.

Two transports implement the seam:

* :class:`InMemoryBus` / :class:`InMemoryTransport` here: one process, one FIFO queue,
  deterministic delivery order; used by tests and fast experiments.
* ``common.transport.zenoh_transport.ZenohTransport``: one Zenoh session per process.

Contract of a transport
-----------------------
* ``publish(key, msg)`` sends a message object (a :mod:`common.wire.messages` dataclass).
* ``subscribe(keyexpr, handler, hot=False)`` registers ``handler(key, msg)``. Handlers are
  never called from a foreign thread: incoming messages are queued and dispatched by ``poll``
  in the caller's thread (the zenoh callback thread only decodes and enqueues). ``hot`` marks
  the node's busiest subscription, which a transport may serve on a faster path.
* ``declare_liveliness(key)`` holds a liveliness token until ``close``;
  ``watch_liveliness(keyexpr, handler)`` calls ``handler(key, alive)`` on changes.
* ``poll(timeout)`` dispatches what has arrived, waiting at most ``timeout`` seconds for the
  first message; returns how many were dispatched.
* ``now()`` is the transport's clock in seconds (virtual in memory, monotonic over a network).
* A transport that emulates link loss (``ZenohTransport`` with a link emulator) calls its
  ``on_lost(key, msg)``, when set, for each message the emulation drops; :class:`NodeHost` sets it
  to a node's ``on_lost(key, msg, now)`` when the node ``hears_losses`` (a lockstep robot: its
  rounds then stop waiting for that value). :class:`InMemoryTransport` emulates loss the same way
  when it is given a link emulator before its node subscribes (in virtual time a held message is
  delivered at once: lockstep's estimates do not depend on delays).
* ``serve(key, msg)`` answers queries on ``key`` with ``msg`` from now on (the latest one served);
  ``query(selector, timeout)`` asks every server of a matching key and returns the (key, message)
  replies that came within ``timeout`` seconds ([] if nobody serves). In memory a query is
  answered at once, from what the bus's endpoints serve.

A node may also serve and ask (a late joiner's question for the current plan, a restarted base
station's question for the plans the robots hold): ``served(now)`` lists the (key, message)
pairs it serves now and ``queries(now)`` the (selector, timeout) questions it asks now; its
:class:`NodeHost` puts them to the transport when it starts and after every tick, and hands the
replies to ``on_message`` as it does any message (:meth:`NodeHost.deliver`).

A process frozen (SIGSTOP, a stop fault) past its session's lease finds, as it thaws, that the
router closed its session: its liveliness subscriptions report every token gone at once (and,
if the session reconnects, back again), although nobody left. A :class:`NodeHost` given
``frozen_gap`` (the node shells' hosts; never an in-memory run) therefore notices when its own
loop did not turn for longer than that (:meth:`NodeHost.tick` not called, wall time) and *holds*
the liveliness changes that come from then on for ``settle`` seconds instead of handing them to
the node: :meth:`NodeHost.holding` tells its shell, which checks the launcher's token first (gone:
the session was cut, the process exits without the node acting), and :meth:`NodeHost.settle`
then hands the node only the net changes (a token gone and back is no change). After a
stand-still that may have cut the session (``cut_after``: half its lease), what the node puts
during the hold (it goes on handling messages and ticks) is held too, and put by
:meth:`NodeHost.settle` before those changes: put while the cut session reconnects, it was lost.
"""

from __future__ import annotations

import collections
import logging
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from typing import Any, Protocol

from common.wire.keys import key_matches

log = logging.getLogger(__name__)

Handler = Callable[[str, Any], None]
LivelinessHandler = Callable[[str, bool], None]
Outgoing = list[tuple[str, Any]]


class Transport(Protocol):
    def publish(self, key: str, msg: Any) -> None: ...

    def subscribe(self, keyexpr: str, handler: Handler, hot: bool = False) -> None:
        """``hot``: the node's busiest key (a transport may serve it on a faster path)."""

    def declare_liveliness(self, key: str) -> None: ...

    def watch_liveliness(self, keyexpr: str, handler: LivelinessHandler) -> None: ...

    def poll(self, timeout: float | None = 0.0, stay: bool = False) -> int:
        """Dispatch what has arrived, waiting up to ``timeout`` for the first message; ``stay``:
        a transport may go on with its hot subscription's messages for a while (see ZenohTransport)."""

    def now(self) -> float: ...

    def serve(self, key: str, msg: Any) -> None:
        """Answer queries on ``key`` with ``msg`` from now on (replaces what was served there)."""

    def query(self, selector: str, timeout: float = 1.0) -> list[tuple[str, Any]]:
        """The (key, message) replies of every server on ``selector`` within ``timeout`` s."""

    def close(self) -> None: ...


class Node(Protocol):
    """Sans-I/O node logic: handlers take the time and return messages to publish."""

    def subscriptions(self) -> list[str]: ...

    def on_message(self, key: str, msg: Any, now: float) -> Outgoing: ...

    def on_tick(self, now: float) -> Outgoing: ...


class NodeHost:
    """Binds a sans-I/O node to a transport: routes messages in and publishes what comes out."""

    def __init__(self, node: Node, transport: Transport, liveliness_key: str | None = None,
                 watch: str | None = None, frozen_gap: float | None = None, settle: float = 1.0,
                 cut_after: float | None = None):
        self.node = node
        self.transport = transport
        self._served: dict[str, Any] = {}  # key -> the message served there last
        # frozen_gap (wall seconds, None: off): a loop that did not turn for longer was frozen; the
        # liveliness changes that follow are held for settle s (module doc)
        self.frozen_gap, self.settle_s = frozen_gap, settle
        # a stand-still at least cut_after s long (half the session's lease) may have cut the session:
        # what the node puts during that hold is held too (None: never)
        self.cut_after = cut_after
        self._hold_output = False
        self._turn_at = time.monotonic()  # the last tick (wall, monotonic)
        self._hold_until: float | None = None  # holding liveliness changes until then
        self._hold_from = self._held_last = 0.0  # when the hold began, when its last change came
        self._held: dict[str, bool] = {}  # key -> its latest state while holding, in order of its latest change
        self._told: dict[str, bool] = {}  # key -> the state the node was last told
        self._outbox: list[tuple[str, Any]] = []  # what the node put while holding, in order
        self.frozen_for = 0.0  # the longest stand-still seen (seconds)
        hot = node.hot_subscription() if hasattr(node, "hot_subscription") else None
        for keyexpr in node.subscriptions():
            transport.subscribe(keyexpr, self.deliver, hot=keyexpr == hot)
        if watch is None and hasattr(node, "liveliness_watch"):
            watch = node.liveliness_watch()  # the tokens a node wants to follow (teammates' deaths)
        if watch is not None and hasattr(node, "on_liveliness"):
            transport.watch_liveliness(watch, self._liveliness)
        if liveliness_key is not None:
            transport.declare_liveliness(liveliness_key)
        if getattr(node, "hears_losses", False) and hasattr(transport, "on_lost"):
            transport.on_lost = self._lost

    def _lost(self, key: str, msg: Any) -> None:
        self._publish_all(self.node.on_lost(key, msg, self.transport.now()))  # type: ignore[attr-defined]

    def _publish_all(self, out: Iterable[tuple[str, Any]] | None) -> None:
        if self._hold_until is not None and self._hold_output:
            # after a stand-still that may have cut the session (cut_after), it may still be
            # reconnecting: what the node puts now would be lost (a target thawed past its lease
            # emitted its next epoch at once, whose measurements reached no robot and whose truth no
            # recorder), so it is held with the liveliness changes and put when the hold is over
            # (:meth:`settle`), in order. A shorter one holds nothing back: its session is whole,
            # and a second's delay would make a lockstep neighbour's values miss their timeout
            self._outbox.extend(out or ())
            return
        for key, msg in out or ():
            self.transport.publish(key, msg)

    def _liveliness(self, key: str, alive: bool) -> None:
        if self.frozen_gap is not None:
            self._check_gap(time.monotonic())
            if self._hold_until is not None:
                self._held.pop(key, None)  # ordered by its latest change
                self._held[key] = alive
                self._held_last = t = time.monotonic()
                # a burst still coming (the reconnected session's tokens) is held whole
                self._hold_until = max(self._hold_until, t + self.settle_s / 4)
                return
            self._told[key] = alive
        self._publish_all(self.node.on_liveliness(key, alive, self.transport.now()))  # type: ignore[attr-defined]
        if self.frozen_gap is not None:
            self._turn_at = time.monotonic()  # a long handling (a repair, then a solve) is no stand-still

    def _check_gap(self, t: float) -> None:
        """Start holding when the loop has not turned for more than ``frozen_gap`` s by ``t``."""
        gap = t - self._turn_at
        if gap > self.frozen_gap:  # type: ignore[operator]
            self._turn_at = t  # the hold starts once per stand-still
            self.frozen_for = max(self.frozen_for, gap)
            if self._hold_until is None:
                log.warning("this process did not run for %.1f s (frozen?): liveliness changes are held for "
                            "%.1f s, its launcher's token checked first", gap, self.settle_s)
            self._hold_from = self._held_last = t
            self._hold_until = t + self.settle_s
            self._hold_output = self.cut_after is not None and gap >= self.cut_after

    @property
    def holding(self) -> bool:
        """Liveliness changes are being held (the loop stood still less than ``settle`` s ago);
        once False, :meth:`settle` hands over what was held."""
        return self._hold_until is not None and time.monotonic() < self._hold_until

    @property
    def held(self) -> int:
        """The liveliness changes held and not yet handed to the node."""
        return len(self._held)

    @property
    def unsent(self) -> int:
        """The messages the node put during a hold, not yet put (dropped if the process exits now)."""
        return len(self._outbox)

    def settle(self) -> None:
        """Once the hold is over, hand the node the net liveliness changes it held (a token that
        went and came back while held: nothing); the shell calls it after it checked the launcher."""
        if self._hold_until is None or time.monotonic() < self._hold_until:
            return
        held, self._held, self._hold_until = self._held, {}, None
        outbox, self._outbox = self._outbox, []
        changes = [(k, alive) for k, alive in held.items() if self._told.get(k) != alive]
        log.warning("hold over: %d tokens changed while held (the last %.3f s after the hold began), %d of them "
                    "net changes handed to the node%s; %d messages it put meanwhile sent", len(held),
                    self._held_last - self._hold_from, len(changes),
                    "".join(f"; {k} {'back' if a else 'gone'}" for k, a in changes), len(outbox))
        self._publish_all(outbox)
        for key, alive in changes:
            self._told[key] = alive
            self._publish_all(self.node.on_liveliness(key, alive, self.transport.now()))  # type: ignore[attr-defined]
        self._turn_at = time.monotonic()  # the node's handling of them is no stand-still

    def start(self) -> None:
        """Let the node ask its first questions, serve what it serves and publish what it
        publishes before any message arrives."""
        self.ask()
        self.serve()
        if hasattr(self.node, "on_start"):
            self._publish_all(self.node.on_start(self.transport.now()))  # type: ignore[attr-defined]

    def wake_in(self, cap: float) -> float | None:
        """Seconds until the node's next timed action (``node.wake_at()``, an absolute time, None
        for none), at most ``cap``; None for a node that does not say (then poll at a fixed pace)."""
        if not hasattr(self.node, "wake_at"):
            return None
        at = self.node.wake_at()  # type: ignore[attr-defined]
        return cap if at is None else min(cap, max(0.0, at - self.transport.now()))

    def tick(self) -> None:
        watch = self.frozen_gap is not None
        if watch and time.monotonic() - self._turn_at > self.frozen_gap:
            self._check_gap(time.monotonic())
        self._publish_all(self.node.on_tick(self.transport.now()))
        self.ask()
        self.serve()
        if watch:
            self._turn_at = time.monotonic()  # the node's own work is no stand-still of the loop

    def deliver(self, key: str, msg: Any) -> None:
        """Hand the node a message (from its subscriptions, or a reply to one of its questions).
        Watching for a stand-still (``frozen_gap``), the first message after a freeze finds it,
        and a long handling (a base station's solve) is none."""
        watch = self.frozen_gap is not None
        if watch and time.monotonic() - self._turn_at > self.frozen_gap:
            self._check_gap(time.monotonic())
        self._publish_all(self.node.on_message(key, msg, self.transport.now()))
        if watch:
            self._turn_at = time.monotonic()

    # --- serving and asking (the node's optional ``served`` and ``queries``) ------------------
    def ask(self) -> None:
        """Put the node's questions of now to the transport and deliver the replies. A question
        that fails (over a network: nobody reachable yet) is logged; the node may ask again."""
        if not hasattr(self.node, "queries"):
            return
        for selector, timeout in self.node.queries(self.transport.now()):  # type: ignore[attr-defined]
            try:
                replies = self.transport.query(selector, timeout)
            except Exception as exc:  # over zenoh: no router or server yet; its errors have no common type
                log.info("query %s failed: %s", selector, exc)
                continue
            for key, msg in replies:
                self.deliver(key, msg)

    def serve(self) -> None:
        """Serve what the node serves now; a key is served again only when its message changed."""
        if not hasattr(self.node, "served"):
            return
        for key, msg in self.node.served(self.transport.now()):  # type: ignore[attr-defined]
            if self._served.get(key) is not msg:
                self.transport.serve(key, msg)
                self._served[key] = msg


@dataclass
class TransportStats:
    published: int = 0
    delivered: int = 0
    malformed: int = 0
    dropped: int = 0  # lost by link emulation
    delayed: int = 0  # held back by link emulation
    by_reason: dict = field(default_factory=collections.Counter)


class InMemoryBus:
    """A deterministic in-process message bus shared by every :class:`InMemoryTransport`.

    Deliveries are queued in one FIFO in publish order and dispatched by :meth:`run_until_idle`
    (or any endpoint's ``poll``). With ``roundtrip=True`` every message goes through the wire
    codec on the way, which proves it is encodable and costs about as much as a real network.
    """

    def __init__(self, roundtrip: bool = False):
        self._subs: list[tuple[str, Handler]] = []
        self._route_cache: dict[str, list[Handler]] = {}
        self._live_watch: list[tuple[str, LivelinessHandler]] = []
        self._alive: set[str] = set()
        self._served: dict[str, tuple[InMemoryTransport, Any]] = {}  # key -> (server, message or bytes)
        self._queue: collections.deque = collections.deque()
        self.roundtrip = roundtrip
        self.clock = 0.0
        self.stats = TransportStats()
        if roundtrip:
            from common.wire import codec  # local import: the codec is optional for the bus

            self._codec = codec

    def endpoint(self) -> InMemoryTransport:
        return InMemoryTransport(self)

    def _handlers(self, key: str) -> list[Handler]:
        handlers = self._route_cache.get(key)
        if handlers is None:
            handlers = [h for keyexpr, h in self._subs if key_matches(keyexpr, key)]
            self._route_cache[key] = handlers
        return handlers

    def _publish(self, key: str, msg: Any) -> None:
        self.stats.published += 1
        handlers = self._handlers(key)
        if self.roundtrip:
            data = self._codec.encode(msg)
            if handlers:
                msg = self._codec.decode(data)
        for handler in handlers:
            self._queue.append((handler, key, msg))

    def _set_alive(self, key: str, alive: bool) -> None:
        if alive == (key in self._alive):
            return
        (self._alive.add if alive else self._alive.discard)(key)
        for keyexpr, handler in self._live_watch:
            if key_matches(keyexpr, key):
                self._queue.append((lambda k, m, h=handler: h(k, m), key, alive))

    def run_until_idle(self, max_messages: int | None = None) -> int:
        done = 0
        while self._queue and (max_messages is None or done < max_messages):
            handler, key, msg = self._queue.popleft()
            handler(key, msg)
            done += 1
        self.stats.delivered += done
        return done

    @property
    def idle(self) -> bool:
        return not self._queue

    def _serve(self, server: InMemoryTransport, key: str, msg: Any) -> None:
        self._served[key] = (server, self._codec.encode(msg) if self.roundtrip else msg)

    def _query(self, selector: str) -> list[tuple[str, Any]]:
        """What every open endpoint serves on a key ``selector`` matches, in the order first served."""
        out = []
        for key, (server, msg) in self._served.items():
            if not server.closed and key_matches(selector, key):
                out.append((key, self._codec.decode(msg) if self.roundtrip else msg))
        return out


class InMemoryTransport:
    """One node's endpoint on an :class:`InMemoryBus`. ``link``: a link emulator
    (``common.transport.linkemu``) for the subscriptions made from then on: a message it loses is
    not delivered but handed to ``on_lost`` (delays are not emulated: virtual time)."""

    def __init__(self, bus: InMemoryBus, link: Any = None):
        self.bus = bus
        self._tokens: list[str] = []
        self._subs: list[tuple] = []
        self._watches: list[tuple] = []
        self.closed = False
        self.link = link
        self.on_lost: Handler | None = None

    def publish(self, key: str, msg: Any) -> None:
        if not self.closed:
            self.bus._publish(key, msg)

    def subscribe(self, keyexpr: str, handler: Handler, hot: bool = False) -> None:
        if self.link is not None:
            handler = self._through_link(handler)
        entry = (keyexpr, handler)
        self._subs.append(entry)
        self.bus._subs.append(entry)
        self.bus._route_cache.clear()

    def _through_link(self, handler: Handler) -> Handler:
        link = self.link

        def deliver(key: str, msg: Any) -> None:
            if link.decide(key, msg) is not None:
                handler(key, msg)
                return
            if self.on_lost is not None:  # the emulator counts it (link.lost)
                self.on_lost(key, msg)

        return deliver

    def declare_liveliness(self, key: str) -> None:
        self._tokens.append(key)
        self.bus._set_alive(key, True)

    def watch_liveliness(self, keyexpr: str, handler: LivelinessHandler) -> None:
        self._watches.append((keyexpr, handler))
        self.bus._live_watch.append(self._watches[-1])
        for key in sorted(self.bus._alive):
            if key_matches(keyexpr, key):
                self.bus._queue.append((lambda k, m, h=handler: h(k, m), key, True))

    def poll(self, timeout: float | None = 0.0, stay: bool = False) -> int:
        return self.bus.run_until_idle()

    def serve(self, key: str, msg: Any) -> None:
        if not self.closed:
            self.bus._serve(self, key, msg)

    def query(self, selector: str, timeout: float = 1.0) -> list[tuple[str, Any]]:
        """Answered at once (``timeout`` is for networks): what the bus's open endpoints serve."""
        return [] if self.closed else self.bus._query(selector)

    def now(self) -> float:
        return self.bus.clock

    def close(self) -> None:
        """Leave the bus as a process that dies does: tokens vanish, nothing more is delivered to
        this endpoint (messages already queued for it included) and nothing more leaves it."""
        self.closed = True
        for key in self._tokens:
            self.bus._set_alive(key, False)
        self._tokens.clear()
        self.bus._live_watch = [w for w in self.bus._live_watch if not any(w is v for v in self._watches)]
        if self._subs:
            mine = {id(e) for e in self._subs}
            self.bus._subs = [e for e in self.bus._subs if id(e) not in mine]
            self.bus._route_cache.clear()
            handlers = {id(e[1]) for e in self._subs}
            self.bus._queue = collections.deque(item for item in self.bus._queue if id(item[0]) not in handlers)
            self._subs.clear()


class Presence:
    """Which peers' liveliness tokens were seen, and which of those have vanished since.

    A token that vanishes before it was ever seen (a node that died during start-up, or a
    subscription that joined late) is not a departure. ``update`` says what a change means:
    ``"left"`` (seen, now gone), ``"returned"`` (gone, now back), ``"joined"`` (alive, not gone
    before) or None (nothing to act on: gone again, or gone without being seen).
    """

    def __init__(self) -> None:
        self.seen: set = set()
        self.gone: set = set()

    def update(self, name, alive: bool) -> str | None:
        if alive:
            self.seen.add(name)
            if name in self.gone:
                self.gone.discard(name)
                return "returned"
            return "joined"
        if name not in self.seen or name in self.gone:
            return None
        self.gone.add(name)
        return "left"
