"""The in-memory engine: a whole scenario with every node in one process.

Deterministic for a seed: one FIFO bus, lockstep epochs, no clock. The nodes are exactly the
ones that run in separate processes over Zenoh. A realtime run is not run here but replayed, from
its run database's record of what its network delivered: :func:`orchestration.fates.replay`.
"""

from __future__ import annotations

import logging
import numbers
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from base_station.node import BaseStationNode
from common.errors import StorageError, TrackingError
from common.scenario.config import Scenario
from common.transport.base import InMemoryBus, InMemoryTransport, NodeHost
from common.transport.linkemu import LinkEmulator
from common.wire.keys import Keys
from common.wire.messages import Control
from orchestration.recorder import RecorderNode
from orchestration.resolve import resolve
from orchestration.rundb import RunDatabase
from orchestration.summary import RunSummary, summarize
from robot_agent.node import RobotNode, robot_counters
from target_sim.node import TargetNode

log = logging.getLogger(__name__)


class Observed:
    """An observer hosted so that its errors end its part in the run, never the run: the first
    exception any of its calls raises (during the run, or at its ``close()``) is noted in
    ``notes`` (one line, with the observer's ``name``), and the observer is called no more (its
    ``close()`` still is, once, so that it keeps what it drew)."""

    def __init__(self, node, notes: list[str]):
        self._node, self._notes = node, notes
        self.name = getattr(node, "name", None) or "an observer"
        self.failed = False

    def _fail(self, exc: Exception, closing: bool) -> None:
        if self.failed:
            return
        self.failed = True
        why = " ".join(str(exc).split()) or "an error without a message (see the log)"
        self._notes.append(f"{self.name} failed{' at the end' if closing else ' during the run'}: {why}; "
                           "the run is not affected")
        log.info("%s", self._notes[-1], exc_info=exc)

    def __getattr__(self, name: str):
        attr = getattr(self._node, name)
        if not callable(attr):
            return attr

        def call(*args, **kwargs):
            if self.failed:
                return ()
            try:
                return attr(*args, **kwargs)
            except Exception as exc:
                self._fail(exc, closing=False)
                return ()
        self.__dict__[name] = call  # wrapped once: later lookups do not come here (one per message)
        return call

    def close(self) -> None:
        try:
            self._node.close()
        except Exception as exc:
            self._fail(exc, closing=True)


@dataclass
class InMemoryRun:
    """A finished in-memory run (:func:`run_in_memory`): the resolved scenario, the open run
    database, the nodes as they ended, the bus (it still answers queries) and the wall time."""

    scenario: Scenario
    db: RunDatabase
    target: TargetNode
    base: BaseStationNode
    robots: list[RobotNode]
    recorder: RecorderNode
    bus: InMemoryBus
    wall_time: float = 0.0
    notes: list[str] = field(default_factory=list)  # observers that failed (the run went on without them)

    def summary(self) -> RunSummary:
        return summarize(self.db)


def run_in_memory(scenario: Scenario, db_path: str | Path = ":memory:", roundtrip: bool = False,
                  on_epoch: Callable[[int], None] | None = None, strategy=None, formation=None,
                  deaths: dict[int, list[int]] | None = None, sign: bool = True,
                  observers: tuple = (), links: tuple[str, ...] = ()) -> InMemoryRun:
    """Run ``scenario`` to the end in this process and record it into ``db_path``.

    ``scenario``: a lockstep :class:`~common.scenario.config.Scenario`
    (:func:`common.scenario.config.load`); it is resolved here (:mod:`orchestration.resolve`).
    ``db_path``: the run database's file (an existing file there is replaced; its folder is
    created) or ``":memory:"``. Returns the :class:`InMemoryRun`: its ``db`` (the
    :class:`~orchestration.rundb.RunDatabase`, open), ``summary()``, the nodes and ``scenario``
    as resolved. Raises TypeError or ValueError for arguments of the wrong type or out of the
    team, :class:`~common.errors.TrackingError` for a realtime scenario or a run that stalls,
    :class:`~common.errors.StorageError` when the database cannot be created or written.
    The same scenario gives the same database (:func:`orchestration.rundb.deterministic_contents`),
    however many runs this process made before.

    ``roundtrip`` sends every message through the wire codec. ``on_epoch(k)`` is called after
    each epoch is written (for progress bars). ``strategy`` / ``formation`` override the base
    station's (for experiments). ``deaths`` ``{k: [robot, ...]}``: those robots die as the truth
    of epoch k goes out (their endpoint leaves the bus, their liveliness token vanishes), as a
    process killed mid-run does; the robots then hold liveliness tokens, which the other nodes
    follow (a run without deaths declares none, so its record is unchanged). ``sign``: the base
    station signs its plans with a key made for this run and the robots and the recorder check
    them, as over Zenoh (:mod:`common.wire.signing`; ``cryptography`` is imported here, not by the
    node logic). ``links``: link specs (``I-J=DELAY_MS[,JITTER_MS[,LOSS]]``) beside the
    scenario's ``[link]`` table; a robot's link emulator loses values as over Zenoh, and its
    rounds go on without them (delays are not emulated: lockstep's estimates do not depend on
    them). ``observers``:
    nodes that listen and publish nothing (the viewer, :mod:`orchestration.viewer`), hosted on the bus
    after the team; each one's ``close()`` is called at the end. An observer that raises (a full
    disk under its recording) is called no more and noted in ``InMemoryRun.notes`` (and the
    database's ``wall_observers``); the run goes on, as over Zenoh. Every host is started as a node
    shell starts it (each robot asks for the plan the base station serves, which changes nothing at
    the start of a run) and serves what its node serves; ``InMemoryRun.bus`` answers queries after
    the run as during it (the plan each live robot holds, the base station's).
    """
    if not isinstance(scenario, Scenario):
        raise TypeError(f"scenario: must be a Scenario (common.scenario.config.load(NAME_OR_FILE)), "
                        f"got {type(scenario).__name__} {scenario!r:.60}")
    if strategy is not None and not callable(getattr(strategy, "reconfigure", None)):
        raise TypeError(f"strategy: must be a strategy object with reconfigure(request) "
                        f"(base_station.strategies.make_strategy(NAME)), "
                        f"got {type(strategy).__name__} {strategy!r:.60}; "
                        f"to choose one by name: scenario.replace(reconfig={{'strategy': NAME}})")
    if formation is not None and not callable(formation):
        raise TypeError(f"formation: must be a callable (adjacency, heartbeats, k) -> positions or None "
                        f"(base_station.formation_planner.FormationPlanner), got {type(formation).__name__}")
    if isinstance(links, str):  # a str is iterable: its characters were taken for specs ('0', '-', ...)
        raise TypeError(f"links: must be a tuple of link specs, e.g. ({links!r:.40},), got a str")
    if deaths:
        if not isinstance(deaths, dict):
            raise TypeError(f"deaths: must be a dict {{epoch: [robot, ...]}}, got {type(deaths).__name__}")
        n = scenario.team.n
        for k, robots in deaths.items():
            if not isinstance(robots, (list, tuple, set, frozenset, np.ndarray)):
                raise TypeError(f"deaths: at epoch {k}: must be a list of robot labels, got "
                                f"{type(robots).__name__} {robots!r:.40}")
            for i in robots:  # a negative label would index from the end: robot n - 1 would die instead
                # an integer, numpy's too (a notebook's np.array of labels); never a bool
                if isinstance(i, (bool, np.bool_)) or not isinstance(i, numbers.Integral) or not 0 <= i < n:
                    raise ValueError(f"deaths: at epoch {k}: robot {i!r} is not in the team (labels 0-{n - 1})")
    if scenario.run.mode != "lockstep":
        raise TrackingError("the in-memory engine runs lockstep scenarios only (run.mode = 'lockstep'); a recorded "
                            "realtime run is replayed with python -m orchestration.fates RUN.sqlite")
    t0 = time.perf_counter()
    scenario = resolve(scenario)  # fastest-mixing weights, synthesized start positions: once, for every node
    keys = Keys()
    bus = InMemoryBus(roundtrip=roundtrip)
    db = RunDatabase(db_path)
    signer = verifier = None
    if sign:
        from common.wire import signing

        signer = signing.new_signer()
        verifier = signer.verifier()
    recorder = RecorderNode(scenario, db, keys, verifier=verifier)
    base = BaseStationNode(scenario, keys, strategy=strategy, formation=formation, signer=signer, verifier=verifier)
    target = TargetNode(scenario, keys)
    robots = [RobotNode(i, scenario, keys, verifier=verifier) for i in range(scenario.team.n)]
    recorder.write_initial_plan(base.plan)
    hosts = [NodeHost(recorder, bus.endpoint()), NodeHost(base, bus.endpoint()), NodeHost(target, bus.endpoint())]
    # each robot's link emulator, as its shell builds it (lost values, not delays: virtual time)
    endpoints = [InMemoryTransport(bus, LinkEmulator.for_robot(scenario, r.id, links, distance=r.motion.distance))
                 for r in robots]
    hosts += [NodeHost(r, t, liveliness_key=keys.alive("robot", r.id) if deaths else None)
              for r, t in zip(robots, endpoints)]
    notes: list[str] = []
    observers = tuple(Observed(o, notes) for o in observers)
    hosts += [NodeHost(o, bus.endpoint()) for o in observers]
    for host in hosts:  # as in a node shell: the base station serves its plan, each robot asks for it
        host.start()
    ctl = bus.endpoint()
    if deaths:
        pending = {int(k): [int(i) for i in v] for k, v in deaths.items()}

        def on_truth(key: str, msg) -> None:
            for i in pending.pop(getattr(msg, "k", -1), []):
                endpoints[i].close()

        ctl.subscribe(keys.truth, on_truth)
    ctl.publish(keys.control, Control("go"))
    written = 0
    try:
        while not bus.idle:
            bus.run_until_idle(max_messages=2000)
            for host in hosts:  # what each node serves now (the plan it holds): the bus answers queries with it
                host.serve()
            if db.failure is not None:  # disk full, read-only: the file keeps what was committed
                db.close()
                raise StorageError(f"the run database could not be written: {db.failure}")
            if on_epoch is not None:
                while written < recorder.epochs_written:
                    on_epoch(written)
                    written += 1
    except (KeyboardInterrupt, SystemExit):  # an interrupt (run_cluster: SIGINT, SIGTERM): what was committed is kept
        # rolled back to the last whole epoch the recorder committed (every 50): consistent, no journal left
        db.conn.rollback()
        db.conn.close()
        for o in observers:  # a recording (--rrd) is closed as a finished run's is (an error of its: a note)
            o.close()
        raise
    counters = robot_counters(robots)
    counters["messages_published"] = bus.stats.published
    if any(e.link is not None for e in endpoints):  # as over Zenoh; a perfect network's counters are as they were
        counters["link_lost"] = sum(e.link.lost for e in endpoints if e.link is not None)
        by_distance = sum(getattr(e.link, "lost_to_distance", 0) for e in endpoints if e.link is not None)
        if by_distance:  # only with link.distance_model on, as over Zenoh (orchestration.cluster)
            counters["link_lost_distance"] = by_distance
    recorder.close(counters)
    for o in observers:
        o.close()
    if db.failure is not None:
        db.close()
        raise StorageError(f"the run database could not be written at the end of the run: {db.failure}")
    run = InMemoryRun(scenario, db, target, base, robots, recorder, bus, time.perf_counter() - t0, notes)
    if observers:  # wall_: not part of the run's deterministic record
        db.set_meta("wall_observers", notes)
    db.set_meta("wall_time", run.wall_time)
    db.set_meta("engine", "in-memory")
    db.commit()
    if not recorder.done():
        raise TrackingError(f"in-memory run stalled after {recorder.epochs_written} of {scenario.time.T} epochs")
    return run
