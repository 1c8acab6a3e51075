"""The viewer node: the team's messages in, drawing calls out, on an ``epoch`` timeline.

Sans I/O like every node: it subscribes to truth, measurements, heartbeats, plans and events,
follows the liveliness tokens (deaths and rejoins), and publishes nothing. An epoch is drawn
once its truth, every measurement and every live robot's heartbeat are in, or once the truth of
an epoch ``FLUSH_WINDOW`` later is (the recorder's rule: a dead robot sends no heartbeat), so a
slow viewer is late, never wrong; what arrives after its epoch was drawn is counted and dropped,
as is a message that does not fit the scenario's team (a plan for another team size, a state or
an R of another size: a forgery, or another run's scenario), with a warning.

It draws through a :class:`Sink` (``set_epoch``, ``log(path, kind, **fields)``, ``close``), so
the mapping is tested without Rerun (:class:`ListSink`); :class:`orchestration.viewer.rerun_sink.RerunSink`
turns the calls into Rerun archetypes. Entities (``ENTITIES`` lists the fixed ones):

======================================  ============  ==============================================
path                                    kind          what
======================================  ============  ==============================================
``world/target``                        points        the target's true position
``world/target/path``                   lines         its true path (the last ``TRAIL`` epochs)
``world/robots``                        points        every robot's pose, labelled ``r<i>``
``world/plan/positions``                points        the active plan's positions, ``r<i>*``
``world/links``                         lines         the active plan's links, coloured by weight
``world/sensing``                       lines         sensing discs (green: sensed the target)
``world/estimates/team``                ellipsoids    each robot's estimate, ``SIGMAS``-sigma position (wire)
``world/estimates/centralized``         ellipsoids    the centralized filter's, likewise (solid grey)
``relative/team``, ``relative/centralized``  ellipsoids  the same, minus the true position (a close-up)
``plots/trace_P/max``                   scalar        max_i Tr(P_i)
``plots/trace_P/robot_<i>``             scalar        Tr(P_i)
``plots/trace_P/centralized``           scalar        Tr(P) of the centralized filter
``plots/trace_R/robot_<i>``             scalar        Tr(R_i)
``plots/error/max``                     scalar        max_i of the position error |x_i - x|
``plots/error/centralized``             scalar        the centralized filter's position error
``events``                              text          deteriorations, results, plans, deaths
======================================  ============  ==============================================

The centralized filter is the recorder's (:class:`common.maths.centralized.CentralizedFilter`, stepped
on every epoch whose measurements are all in): a viewer that joined after epoch 0 cannot know
it and draws none (it says so in ``events``).
"""

from __future__ import annotations

import logging
import math
from collections import deque
from typing import Any, Protocol

import numpy as np

from common.maths.centralized import CentralizedFilter
from common.scenario.config import Scenario
from common.scenario.layout import initial_adjacency, initial_weights
from common.transport.base import Outgoing
from common.wire.keys import Keys
from common.wire.messages import Control, EventReport, Heartbeat, Measurement, Plan, Truth

log = logging.getLogger(__name__)

FLUSH_WINDOW = 10  # epochs (as the recorder's)
TRAIL = 300  # epochs of the target's true path drawn
SIGMAS = 2.0  # the ellipsoids' half axes: this many standard deviations of the position
FLAT = 0.05  # the ellipsoids' half height, as a fraction of their largest half axis (the state is planar)

ROBOT = "world/robots"
TARGET = "world/target"
TRAIL_PATH = "world/target/path"
PLANNED = "world/plan/positions"
LINKS = "world/links"
SENSING = "world/sensing"
TEAM_EST = "world/estimates/team"
CENTRAL_EST = "world/estimates/centralized"
REL_TEAM = "relative/team"
REL_CENTRAL = "relative/centralized"
REL_TARGET = "relative/target"  # static: the origin
EVENTS = "events"
MAX_P = "plots/trace_P/max"
CENTRAL_P = "plots/trace_P/centralized"
MAX_ERR = "plots/error/max"
CENTRAL_ERR = "plots/error/centralized"


def robot_p(i: int) -> str:
    return f"plots/trace_P/robot_{i}"


def robot_r(i: int) -> str:
    return f"plots/trace_R/robot_{i}"


class Sink(Protocol):
    def set_epoch(self, k: int) -> None: ...

    def log(self, path: str, kind: str, **fields: Any) -> None: ...

    def close(self) -> None: ...


class ListSink:
    """A sink that keeps every call: ``calls`` is a list of ``(epoch, path, kind, fields)``."""

    def __init__(self) -> None:
        self.epoch: int | None = None
        self.calls: list[tuple[int | None, str, str, dict]] = []
        self.closed = False

    def set_epoch(self, k: int) -> None:
        self.epoch = k

    def log(self, path: str, kind: str, **fields: Any) -> None:
        self.calls.append((self.epoch, path, kind, fields))

    def close(self) -> None:
        self.closed = True

    def epochs(self, path: str) -> list[int]:
        return [k for k, p, _, _ in self.calls if p == path]

    def last(self, path: str) -> dict:
        return [f for _, p, _, f in self.calls if p == path][-1]


# --- colours and shapes (pure) ---------------------------------------------------------------------
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]
SENSED = (40, 200, 80)
NOT_SENSED = (150, 150, 150)
TARGET_COLOUR = (230, 30, 30)
CENTRAL_COLOUR = (160, 160, 160)
TEAM_MAX_COLOUR = (255, 90, 0)
WEAK, STRONG = np.array([70, 110, 230.0]), np.array([250, 200, 20.0])  # link colour at weight 0 and 1/2


def robot_colour(i: int) -> tuple[int, int, int]:
    return PALETTE[i % len(PALETTE)]


def weight_colour(w: float) -> tuple[int, int, int]:
    """Blue (weight 0) to yellow (weight 1/2 or more), linearly."""
    t = min(max(2.0 * float(w), 0.0), 1.0)
    return tuple(int(round(c)) for c in (1 - t) * WEAK + t * STRONG)


def position_ellipse(P: np.ndarray, sigmas: float = SIGMAS) -> tuple[np.ndarray, float]:
    """The half axes (2,) and the rotation angle about z of the ``sigmas``-sigma ellipse of the
    position block ``P[:2, :2]``: half axis a_j = sigmas * sqrt(lambda_j), along eigenvector v_j."""
    vals, vecs = np.linalg.eigh(0.5 * (P[:2, :2] + P[:2, :2].T))
    half = sigmas * np.sqrt(np.clip(vals, 0.0, None))
    angle = math.atan2(vecs[1, 0], vecs[0, 0])  # the x half axis lies along the first eigenvector
    return half, angle


_UNIT = np.column_stack([np.cos(np.linspace(0.0, 2 * math.pi, 41)), np.sin(np.linspace(0.0, 2 * math.pi, 41)),
                         np.zeros(41)])


def circle(center: np.ndarray, radius: float) -> np.ndarray:
    """(41, 3): the horizontal circle of ``radius`` around ``center``, closed."""
    return np.asarray(center, float) + radius * _UNIT


def active_plan(plans: dict[int, Plan], k: int) -> Plan | None:
    """The plan in force at epoch ``k``: the newest version whose ``activate_at`` is <= k."""
    live = [p for p in plans.values() if p.activate_at <= k]
    return max(live, key=lambda p: p.ver) if live else None


class ViewerNode:
    name = "viewer"  # in the notes of a run it failed in (orchestration.engine.Observed)

    def __init__(self, scenario: Scenario, sink: Sink, keys: Keys | None = None):
        self.scenario = scenario
        self.sink = sink
        self.keys = keys or Keys()
        self.n = scenario.team.n
        self.d_sen = scenario.sensing.d_sen_vector(self.n)
        self.H = scenario.sensing.H_matrix
        self.plans: dict[int, Plan] = {0: Plan(0, 0, initial_adjacency(scenario), initial_weights(scenario), None,
                                               "initial")}
        self.truth: dict[int, Truth] = {}
        self.meas: dict[int, dict[int, Measurement]] = {}
        self.hbs: dict[int, dict[int, Heartbeat]] = {}
        self.next_k: int | None = None  # the next epoch to draw (None: no truth seen yet)
        self.last_k = 0  # the newest epoch seen (text entries go there)
        self.central: CentralizedFilter | None = None
        self.trail: deque = deque(maxlen=TRAIL)
        self.dead: set[int] = set()
        self.seen_alive: set[int] = set()
        self.ended = False
        self._planned_drawn = False
        self.epochs_drawn = 0
        self.stats = {"late": 0, "flushed_incomplete": 0, "ignored": 0, "malformed": 0}

    # --- the node interface ----------------------------------------------------------------------
    def subscriptions(self) -> list[str]:
        k = self.keys
        return [k.truth, k.all_measurements, k.all_heartbeats, k.plan, k.event, k.control]

    def liveliness_watch(self) -> str:
        return self.keys.alive("robot", "*")

    def on_message(self, key: str, msg, now: float) -> Outgoing:
        T = self.scenario.time.T
        if self._dropped(msg):
            return []
        if isinstance(msg, Truth) and 0 <= msg.k < T:
            if self.next_k is None:
                self._start(msg.k)
            self.last_k = max(self.last_k, msg.k)
            if msg.k >= self.next_k:
                self.truth[msg.k] = msg
        elif isinstance(msg, Measurement) and 0 <= msg.robot < self.n and 0 <= msg.k < T:
            self._keep(self.meas, msg.k, msg.robot, msg)
        elif isinstance(msg, Heartbeat) and 0 <= msg.robot < self.n and 0 <= msg.k < T:
            self._keep(self.hbs, msg.k, msg.robot, msg)
        elif isinstance(msg, Plan):
            self.add_plan(msg)
        elif isinstance(msg, EventReport):
            self.note(self._event_text(msg), "WARN", at=msg.k)
        elif isinstance(msg, Control):
            if msg.command == "end" and not self.ended:
                self.ended = True  # the nodes leave from here on: no deaths
                self.note("the target ended the run", "INFO")
        else:
            self.stats["ignored"] += 1
        self._flush_complete()
        return []

    def _dropped(self, msg) -> bool:
        """Whether ``msg`` was dropped for not fitting the team (well-formed on the wire: drawing it
        would fail; fuzzing, a forgery, another run's scenario): counted and logged."""
        misfit = self._misfit(msg)
        if misfit:
            self.stats["malformed"] += 1
            log.warning("viewer: dropped a %s %s (is --scenario-json the run's?)", type(msg).__name__, misfit)
        return misfit is not None

    def _misfit(self, msg) -> str | None:
        """Why ``msg`` does not fit the scenario's team and state (the codec checks each message
        against itself only), or None: a plan for another team size, a state or noise of another size."""
        s, m = len(self.scenario.prior.x0), self.H.shape[0]
        if isinstance(msg, Plan) and np.shape(msg.adjacency) != (self.n, self.n):
            return f"for {np.shape(msg.adjacency)[0]} robots; the scenario has {self.n}"
        if isinstance(msg, (Truth, Heartbeat)) and np.shape(msg.x) != (s,):
            return f"with a state of {np.size(msg.x)} values; the scenario's has {s}"
        if isinstance(msg, Measurement) and np.shape(msg.R) != (m, m):
            return f"with R of shape {np.shape(msg.R)}; the scenario's is ({m}, {m})"
        return None

    def on_tick(self, now: float) -> Outgoing:
        return []

    def on_liveliness(self, key: str, alive: bool, now: float) -> Outgoing:
        i = self.keys.robot_of_token(key, self.n)
        if i is None or self.ended:
            return []
        if alive:
            if i in self.dead:
                self.dead.discard(i)
                self.note(f"robot {i} rejoined", "INFO")
            self.seen_alive.add(i)
        elif i in self.seen_alive and i not in self.dead:
            self.dead.add(i)
            self.note(f"robot {i} died (its liveliness token vanished)", "ERROR")
            self._flush_complete()
        return []

    def close(self) -> None:
        """Draw what is left, in epoch order, and close the sink."""
        if self.next_k is not None:
            last = max([self.next_k - 1, *self.truth, *self.meas, *self.hbs], default=-1)
            while self.next_k <= last:
                self._draw_epoch(self.next_k)
        self.sink.close()

    # --- what the node is told besides messages (the replay uses these too) -------------------------
    def add_plan(self, p: Plan) -> None:
        if (p.ver in self.plans and p.ver != 0) or self._dropped(p):  # the live viewer's query calls this too
            return
        self.plans[p.ver] = p
        edges = int(np.triu(np.asarray(p.adjacency, bool), 1).sum())
        why = "" if p.robot < 0 else f" after robot {p.robot}'s event at epoch {p.epoch}"
        moves = "" if p.positions is None else ", with new positions"
        self.note(f"plan v{p.ver} ({p.strategy or '?'}){why}: {edges} links{moves}, active from epoch {p.activate_at}",
                  "INFO", at=max(p.epoch, 0) if p.ver else 0)

    def note(self, text: str, level: str = "INFO", at: int | None = None) -> None:
        k = self.last_k if at is None else at
        self.sink.set_epoch(k)
        self.sink.log(EVENTS, "text", text=f"epoch {k}: {text}", level=level)

    # --- epochs ----------------------------------------------------------------------------------
    def _start(self, k: int) -> None:
        self.next_k = k
        self.note(f"{self.n} robots, {self.scenario.team.initial_graph} graph to start, strategy "
                  f"{self.scenario.reconfig.strategy}; ellipsoids: {SIGMAS:g}-sigma position covariance", "INFO", at=k)
        if k == 0:
            p = self.scenario.prior
            t = self.scenario.target
            self.central = CentralizedFilter(p.x0, p.P0_matrix, t.Q_matrix, t.u, self.scenario.time.dt)
        else:
            self.note(f"the viewer joined at epoch {k}: drawing from here on; no centralized filter "
                      "(it needs every epoch from 0; the run database has it)", "INFO", at=k)

    def _keep(self, table: dict, k: int, robot: int, msg) -> None:
        if self.next_k is not None and k < self.next_k:
            self.stats["late"] += 1  # its epoch is drawn already
            return
        table.setdefault(k, {})[robot] = msg

    def _complete(self, k: int) -> bool:
        live = self.n - len(self.dead)
        return k in self.truth and len(self.meas.get(k, {})) >= live and len(self.hbs.get(k, {})) >= live

    def _flush_complete(self) -> None:
        if self.next_k is None:
            return
        while self._complete(self.next_k) or (self.next_k + FLUSH_WINDOW) in self.truth:
            if not self._complete(self.next_k):
                self.stats["flushed_incomplete"] += 1
            self._draw_epoch(self.next_k)

    def _draw_epoch(self, k: int) -> None:
        truth = self.truth.pop(k, None)
        meas = self.meas.pop(k, {})
        hbs = self.hbs.pop(k, {})
        self.next_k = k + 1
        s = self.sink
        s.set_epoch(k)
        z = 0.0
        if truth is not None:
            pos = np.asarray(truth.position, float)
            z = float(pos[2])
            self.trail.append(pos)
            s.log(TARGET, "points", positions=[pos], colors=[TARGET_COLOUR], radii=[0.1], labels=["target"])
            s.log(TRAIL_PATH, "lines", strips=[np.array(self.trail)], colors=[TARGET_COLOUR], radii=[0.15])
        central = None  # as the recorder: an epoch without every measurement is not fused (nor predicted)
        if self.central is not None and len(meas) == self.n:
            central = self.central.step([(m.z, self.H, m.R) for _, m in sorted(meas.items()) if m.z is not None])
        rows = sorted(hbs.items())
        if rows:
            poses = np.array([hb.pose for _, hb in rows], float)
            ids = [i for i, _ in rows]
            s.log(ROBOT, "points", positions=poses, colors=[robot_colour(i) for i in ids], radii=[0.6] * len(ids),
                  labels=[f"r{i}" for i in ids])
            sensed = [bool(hb.sensed) for _, hb in rows]
            s.log(SENSING, "lines", strips=[circle(p, self.d_sen[i]) for i, p in zip(ids, poses)],
                  colors=[SENSED if f else NOT_SENSED for f in sensed], radii=[0.05] * len(ids))
            self._draw_plan(k, dict(zip(ids, poses)))
            centers, halves, angles = [], [], []
            for _, hb in rows:
                c, h, a = self._ellipsoid(hb.x, hb.P, z)
                centers.append(c), halves.append(h), angles.append(a)
            s.log(TEAM_EST, "ellipsoids", centers=centers, half_sizes=halves, angles=angles,
                  colors=[robot_colour(i) for i in ids], labels=[f"x{i}" for i in ids])
            if truth is not None:
                s.log(REL_TEAM, "ellipsoids", centers=[self._relative(c, truth) for c in centers], half_sizes=halves,
                      angles=angles, colors=[robot_colour(i) for i in ids], labels=[f"x{i}" for i in ids])
            traces = [float(np.trace(hb.P)) for _, hb in rows]
            s.log(MAX_P, "scalar", value=max(traces))
            for (i, hb), tr in zip(rows, traces):
                s.log(robot_p(i), "scalar", value=tr)
                s.log(robot_r(i), "scalar", value=float(hb.trace_R))
            if truth is not None:
                errs = [float(np.linalg.norm(hb.x[:2] - truth.x[:2])) for _, hb in rows]
                s.log(MAX_ERR, "scalar", value=max(errs))
        if central is not None:
            x, P = central
            c, h, a = self._ellipsoid(x, P, z)
            s.log(CENTRAL_EST, "ellipsoids", centers=[c], half_sizes=[h], angles=[a], colors=[CENTRAL_COLOUR],
                  labels=["centralized"])
            if truth is not None:
                s.log(REL_CENTRAL, "ellipsoids", centers=[self._relative(c, truth)], half_sizes=[h], angles=[a],
                      colors=[CENTRAL_COLOUR], labels=["centralized"])
            s.log(CENTRAL_P, "scalar", value=float(np.trace(P)))
            if truth is not None:
                s.log(CENTRAL_ERR, "scalar", value=float(np.linalg.norm(x[:2] - truth.x[:2])))
        self.epochs_drawn += 1

    def _draw_plan(self, k: int, poses: dict[int, np.ndarray]) -> None:
        plan = active_plan(self.plans, k)
        if plan is None:
            return
        A = np.asarray(plan.adjacency, bool)
        W = np.asarray(plan.weights, float)
        strips, colours, labels = [], [], []
        for i in range(self.n):
            for j in range(i + 1, self.n):
                if A[i, j] and i in poses and j in poses:
                    strips.append(np.array([poses[i], poses[j]]))
                    colours.append(weight_colour(W[i, j]))
                    labels.append(f"{W[i, j]:.2f}")
        self.sink.log(LINKS, "lines", strips=strips, colors=colours, radii=[0.12] * len(strips), labels=labels)
        if plan.positions is not None:
            X = np.asarray(plan.positions, float)
            self.sink.log(PLANNED, "points", positions=X, colors=[robot_colour(i) for i in range(len(X))],
                          radii=[0.3] * len(X), labels=[f"r{i}*" for i in range(len(X))])
            self._planned_drawn = True
        elif self._planned_drawn:
            self.sink.log(PLANNED, "clear")
            self._planned_drawn = False

    @staticmethod
    def _relative(center: list, truth: Truth) -> list:
        return [center[0] - float(truth.x[0]), center[1] - float(truth.x[1]), 0.0]

    @staticmethod
    def _ellipsoid(x: np.ndarray, P: np.ndarray, z: float) -> tuple[list, list, float]:
        half, angle = position_ellipse(P)
        flat = FLAT * float(max(half.max(), 1e-9))
        return [float(x[0]), float(x[1]), z], [float(half[0]), float(half[1]), flat], angle

    @staticmethod
    def _event_text(e: EventReport) -> str:
        obj = "" if e.objective is None or np.isnan(e.objective) else f", objective {e.objective:.4g}"
        plan = f", plan v{e.plan_ver}" if e.plan_ver >= 0 else ", plan kept"
        return (f"robot {e.robot} deteriorated: Tr(R) {e.trace_R_before:.3g} -> {e.trace_R_after:.3g}; "
                f"{e.strategy}: {e.status}{obj}, solved in {1e3 * e.solve_time:.1f} ms{plan}"
                + (f" ({e.message})" if e.message else ""))


def entity_paths(n: int, central: bool = True, planned: bool = False) -> set[str]:
    """The entity paths a run of ``n`` robots draws (the fixed ones and one per robot)."""
    paths = {TARGET, TRAIL_PATH, ROBOT, LINKS, SENSING, TEAM_EST, REL_TEAM, MAX_P, MAX_ERR, EVENTS}
    paths |= {robot_p(i) for i in range(n)} | {robot_r(i) for i in range(n)}
    if central:
        paths |= {CENTRAL_EST, REL_CENTRAL, CENTRAL_P, CENTRAL_ERR}
    if planned:
        paths.add(PLANNED)
    return paths
