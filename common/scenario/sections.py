"""The sections of a scenario, one frozen dataclass each, with the checks of their values; a wrong
value raises :class:`~common.errors.ConfigError` naming the field (:mod:`common.scenario.config`
assembles them into a :class:`~common.scenario.config.Scenario`)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from common.errors import ConfigError
from common.maths.fusion import SELF_LOOPS

STATE_DIM = 4
MAX_EPOCHS = 2 ** 63 - 1  # an epoch is a 64-bit signed integer on the wire (msgpack) and in SQLite


#: what a number that no float holds is told (TOML and JSON integers have no size limit in Python)
TOO_LARGE = "must be finite (an integer too large for a float, beyond about 1.8e308)"


def _floats(name: str, value: Any, what: str) -> np.ndarray:
    """``value`` as a float array; ConfigError naming ``name``: a number no float holds
    (:data:`TOO_LARGE`), or anything else that is not numbers (``what`` it must be)."""
    try:
        return np.asarray(value, dtype=float)
    except OverflowError:
        raise ConfigError(name, TOO_LARGE) from None
    except (TypeError, ValueError):
        raise ConfigError(name, f"must be {what}, got {value!r}") from None


def _matrix(name: str, value: Any, shape: tuple[int, int], spd: bool = False, psd: bool = False) -> np.ndarray:
    """A matrix given as a full nested list or as its diagonal."""
    arr = _floats(name, value, "a list of numbers or a matrix")
    if arr.ndim == 1:
        if arr.shape[0] != shape[0]:
            raise ConfigError(name, f"diagonal must have {shape[0]} entries, got {arr.shape[0]}")
        arr = np.diag(arr)
    if arr.shape != shape:
        raise ConfigError(name, f"must have shape {shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(name, "must be finite")
    if spd or psd:
        if np.max(np.abs(arr - arr.T)) > 1e-12:
            raise ConfigError(name, "must be symmetric")
        lo = np.min(np.linalg.eigvalsh(arr))
        if spd and lo <= 0:
            raise ConfigError(name, f"must be positive definite (smallest eigenvalue {lo:.3g})")
        if psd and lo < -1e-12:
            raise ConfigError(name, f"must be positive semidefinite (smallest eigenvalue {lo:.3g})")
    return arr


def _vector(name: str, value: Any, length: int) -> np.ndarray:
    arr = _floats(name, value, f"a list of {length} numbers")
    if arr.shape != (length,):
        raise ConfigError(name, f"must be a list of {length} numbers, got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(name, "must be finite")
    return arr


def _require(name: str, ok: bool, reason: str) -> None:
    if not ok:
        raise ConfigError(name, reason)


@dataclass(frozen=True)
class Team:
    n: int = 6  # number of trackers
    L: int = 15  # consensus rounds per epoch
    initial_graph: str = "line"  # line | ring | star | complete
    # consensus fusion rule: paper (consensus on information) | hybrid (HCMCI, common.maths.fusion) |
    # authors (reproduces the authors' implementation, common.maths.rules.AuthorsRule: never for
    # conclusions about the paper's method)
    fusion: str = "paper"
    measurement_scale: str = "n"  # hybrid rule: w_i = n | capped (1 / max_j c_ij, provably consistent)
    weights: str = "metropolis"  # consensus weights of the initial graph and of greedy plans: metropolis | fastest
    initial_weights: tuple = ()  # explicit (n x n) weights of the initial graph; the launcher fills it for "fastest"
    # authors rule only (issue 16's ablations): when a robot's own term is added once more, as their
    # rebuilt graph's self-loop: after_reconfiguration (their code: from the first strategy's plan
    # on) | never | always
    authors_self_loop: str = "after_reconfiguration"

    def validate(self) -> None:
        _require("team.n", isinstance(self.n, int) and self.n >= 2, f"must be an integer >= 2, got {self.n!r}")
        _require("team.L", isinstance(self.L, int) and 0 <= self.L <= MAX_EPOCHS,
                 f"must be an integer in [0, 2**63 - 1] (rounds are 64-bit integers in messages), got {self.L!r}")
        _require("team.initial_graph", self.initial_graph in ("line", "ring", "star", "complete"),
                 f"must be one of line, ring, star, complete; got {self.initial_graph!r}")
        _require("team.fusion", self.fusion in ("paper", "hybrid", "authors"),
                 f"must be 'paper', 'hybrid' or 'authors'; got {self.fusion!r}")
        _require("team.measurement_scale", self.measurement_scale in ("n", "capped"),
                 f"must be 'n' or 'capped'; got {self.measurement_scale!r}")
        _require("team.L", not (self.fusion == "hybrid" and self.measurement_scale == "n" and self.L < 1),
                 "the hybrid rule with measurement_scale 'n' needs L >= 1 (with no consensus round it would "
                 "count the robot's own measurement n times); use measurement_scale 'capped'")
        _require("team.measurement_scale", self.fusion == "hybrid" or self.measurement_scale == "n",
                 f"only read with team.fusion = \"hybrid\" (fusion is \"{self.fusion}\"): the {self.fusion} rule "
                 f"has no measurement scale; leave it at \"n\"")
        _require("team.authors_self_loop", self.authors_self_loop in SELF_LOOPS,
                 f"must be one of {', '.join(SELF_LOOPS)}; got {self.authors_self_loop!r}")
        _require("team.authors_self_loop", self.fusion == "authors" or self.authors_self_loop == SELF_LOOPS[0],
                 f"only the authors' fusion rule has a self-loop (team.fusion is {self.fusion!r}); "
                 f"leave it at {SELF_LOOPS[0]!r}")
        _require("team.weights", self.weights in ("metropolis", "fastest"),
                 f"must be 'metropolis' or 'fastest'; got {self.weights!r}")
        if len(self.initial_weights):
            from common.maths import graphs

            make = {"line": graphs.line_graph, "ring": graphs.ring_graph, "star": graphs.star_graph,
                    "complete": graphs.complete_graph}[self.initial_graph]
            W = _matrix("team.initial_weights", self.initial_weights, (self.n, self.n))
            problems = graphs.check_weights(W, make(self.n), tol=1e-9)
            _require("team.initial_weights", not problems,
                     f"not valid consensus weights for the initial {self.initial_graph} graph: {'; '.join(problems)}")


@dataclass(frozen=True)
class Clock:
    T: int = 300  # epochs
    dt: float = 0.1  # seconds per epoch

    def validate(self) -> None:
        _require("time.T", isinstance(self.T, int) and 1 <= self.T <= MAX_EPOCHS,
                 f"must be an integer in [1, 2**63 - 1] (epochs are 64-bit integers in messages and the run "
                 f"database), got {self.T!r}")
        _require("time.dt", _pos(self.dt), f"must be a positive number, got {self.dt!r}")


@dataclass(frozen=True)
class Target:
    v: float = 2.0  # v_tilde, m/s
    turn_rate: float = 0.2  # theta_tilde, rad/s: a circle of radius v / turn_rate
    x0: tuple = (10.0, 0.0, float(np.pi / 2), 2.0)  # initial state [x, y, theta, v]
    altitude: float = 0.0  # z of the target (it moves in a plane)
    Q: tuple = (1e-3, 1e-3, 1e-4, 1e-3)  # process noise covariance (diagonal or matrix)
    # the filters' prediction: "paper" (F = diag(1, 1, 1, 0)) | "ekf" (the Jacobian of the Dubins
    # step at each filter's own estimate); see common.maths.dynamics
    model: str = "paper"

    def validate(self) -> None:
        _require("target.v", _num(self.v), f"must be a number, got {self.v!r}")
        _require("target.turn_rate", _num(self.turn_rate), f"must be a number, got {self.turn_rate!r}")
        _vector("target.x0", self.x0, STATE_DIM)
        _require("target.altitude", _num(self.altitude), f"must be a number, got {self.altitude!r}")
        _matrix("target.Q", self.Q, (STATE_DIM, STATE_DIM), psd=True)
        _require("target.model", self.model in ("paper", "ekf"), f"must be 'paper' or 'ekf'; got {self.model!r}")

    @property
    def u(self) -> np.ndarray:
        return np.array([self.v, self.turn_rate], dtype=float)

    @property
    def Q_matrix(self) -> np.ndarray:
        return _matrix("target.Q", self.Q, (STATE_DIM, STATE_DIM), psd=True)


@dataclass(frozen=True)
class Sensing:
    H: Any = "identity"  # "identity" or an m x 4 matrix
    R0: tuple = (0.5, 0.5, 0.05, 0.2)  # initial measurement noise covariance (diagonal or m x m)
    d_sen: Any = 20.0  # sensing radius: one number or one per tracker
    # z = H x exactly (the authors' simulations); the noise is still drawn, so every other stream
    # and the R the robots report are those of the noisy run
    noise_free: bool = False

    def validate(self, n: int) -> None:
        H = self.H_matrix
        m = H.shape[0]
        _matrix("sensing.R0", self.R0, (m, m), spd=True)
        # one radius for the team is checked as one number: a vector of n of them would be allocated
        # for a team of any size, before the launcher's memory check (team.n = 10**20: numpy's own error)
        d = self.d_sen_vector(n) if isinstance(self.d_sen, (list, tuple)) else self.d_sen_vector(1)
        _require("sensing.d_sen", bool(np.all(d > 0)), "must be positive")

    @property
    def H_matrix(self) -> np.ndarray:
        if isinstance(self.H, str):
            _require("sensing.H", self.H == "identity", f"must be 'identity' or a matrix, got {self.H!r}")
            return np.eye(STATE_DIM)
        H = _floats("sensing.H", self.H, "'identity' or a matrix")
        _require("sensing.H", H.ndim == 2 and H.shape[1] == STATE_DIM and H.shape[0] >= 1,
                 f"must be an m x {STATE_DIM} matrix, got shape {H.shape}")
        _require("sensing.H", bool(np.all(np.isfinite(H))), "must be finite")
        return H

    @property
    def R0_matrix(self) -> np.ndarray:
        m = self.H_matrix.shape[0]
        return _matrix("sensing.R0", self.R0, (m, m), spd=True)

    def d_sen_vector(self, n: int) -> np.ndarray:
        if isinstance(self.d_sen, (list, tuple)):
            _require("sensing.d_sen", len(self.d_sen) == n, f"must be one number or {n} numbers, got {len(self.d_sen)}")
            return _vector("sensing.d_sen", self.d_sen, n)
        _require("sensing.d_sen", _num(self.d_sen) or _too_large(self.d_sen),
                 f"must be a finite number or a list, got {self.d_sen!r}")
        _require("sensing.d_sen", not _too_large(self.d_sen), TOO_LARGE)
        return np.full(n, float(self.d_sen))


@dataclass(frozen=True)
class Prior:
    x0: tuple = (10.0, 0.0, float(np.pi / 2), 2.0)  # every tracker's initial estimate
    P0: tuple = (4.0, 4.0, 0.5, 1.0)  # its covariance (diagonal or matrix)

    def validate(self) -> None:
        _vector("prior.x0", self.x0, STATE_DIM)
        _matrix("prior.P0", self.P0, (STATE_DIM, STATE_DIM), spd=True)

    @property
    def P0_matrix(self) -> np.ndarray:
        return _matrix("prior.P0", self.P0, (STATE_DIM, STATE_DIM), spd=True)


@dataclass(frozen=True)
class Deterioration:
    """When and whose sensor deteriorates: R_i <- R_i + M M^T at each event, M square (m x m).

    ``draw`` is how M is drawn: ``gaussian`` (entries N(0, scale^2), this emulator's default) or
    ``uniform`` (entries U[0, scale), the authors' ``rand(m, m) * mult`` of their journal code:
    a positive-mean M, so R grows in every entry; E[(M M^T)_ii] = m scale^2 / 3).
    """

    mode: str = "random"  # random | same | list | none
    every: int = 50  # f: an event every f epochs (random and same modes)
    first: int = 0  # epoch of the first event (0: at epoch f)
    robot: int = 0  # the robot for mode "same"
    events: tuple = ()  # mode "list": [[epoch, robot], ...]
    scale: float = 1.0  # gaussian: std of the entries of M; uniform: their upper bound
    draw: str = "gaussian"  # gaussian | uniform: the distribution of M's entries

    def validate(self, n: int, T: int) -> None:
        _require("deterioration.mode", self.mode in ("random", "same", "list", "none"),
                 f"must be one of random, same, list, none; got {self.mode!r}")
        _require("deterioration.every", isinstance(self.every, int) and self.every >= 1,
                 f"must be an integer >= 1, got {self.every!r}")
        _require("deterioration.first", isinstance(self.first, int) and self.first >= 0,
                 f"must be an integer >= 0, got {self.first!r}")
        # as an events epoch past T is: a first event given explicitly that the run never reaches
        # (first = 0, "at epoch f", with f >= T is a short run of a preset, and is accepted)
        _require("deterioration.first", self.mode not in ("random", "same") or self.first < T,
                 f"epoch {self.first} is never reached: the run's epochs are 0 to {T - 1} (time.T = {T}); "
                 "give an earlier first event, or mode = \"none\" for a run without one")
        _require("deterioration.robot", isinstance(self.robot, int) and 0 <= self.robot < n,
                 f"must be a robot label in [0, {n - 1}], got {self.robot!r}")
        _require("deterioration.scale", _pos(self.scale), f"must be a positive number, got {self.scale!r}")
        _require("deterioration.draw", self.draw in ("gaussian", "uniform"),
                 f"must be 'gaussian' or 'uniform'; got {self.draw!r}")
        for idx, ev in enumerate(self.events):
            name = f"deterioration.events[{idx}]"
            _require(name, isinstance(ev, (list, tuple)) and len(ev) == 2
                     and all(isinstance(v, int) and not isinstance(v, bool) for v in ev),
                     f"must be [epoch, robot] (two integers), got {ev!r}")
            _require(name, 1 <= ev[0] < T, f"epoch must be in [1, {T - 1}], got {ev[0]}")
            _require(name, 0 <= ev[1] < n, f"robot must be in [0, {n - 1}], got {ev[1]}")
        if self.mode == "list":
            _require("deterioration.events", len(self.events) > 0, "mode 'list' needs at least one event")
        else:
            _require("deterioration.events", not len(self.events),
                     f"only read with deterioration.mode = \"list\" (mode is \"{self.mode}\"); set mode = \"list\" "
                     f"or leave events out")


#: every reconfiguration strategy (base_station.strategies makes them; ``keep``, an ablation of
#: issue 16, sends the current plan again)
STRATEGIES = ("none", "greedy", "accg", "tccg", "keep")

@dataclass(frozen=True)
class Reconfig:
    strategy: str = "greedy"  # none | greedy | accg | tccg | keep (an ablation: the current plan again)
    n_e: int = 1  # edge budget
    mu: float = 1e-3  # connectivity margin of (1/n)11^T + (1 - mu) I >= A
    eps: float = 1e-3  # lower bound on the diagonal of A
    plan_lead: int = 1  # a plan computed at epoch k activates at k + plan_lead
    time_limit: float = 30.0  # solver time limit, seconds
    node_limit: int = 100000  # solver node limit
    repair_budget: int = 2  # edges a repair plan may add to reconnect the team around a dead robot

    def validate(self) -> None:
        _require("reconfig.strategy", self.strategy in STRATEGIES,
                 f"must be one of {', '.join(STRATEGIES)}; got {self.strategy!r}")
        _require("reconfig.n_e", isinstance(self.n_e, int) and self.n_e >= 1,
                 f"must be an integer >= 1, got {self.n_e!r}")
        _require("reconfig.mu", _pos(self.mu) and self.mu < 1, f"must be in (0, 1), got {self.mu!r}")
        _require("reconfig.eps", _pos(self.eps) and self.eps < 1, f"must be in (0, 1), got {self.eps!r}")
        _require("reconfig.plan_lead", isinstance(self.plan_lead, int) and self.plan_lead >= 1,
                 f"must be an integer >= 1, got {self.plan_lead!r}")
        _require("reconfig.repair_budget", isinstance(self.repair_budget, int) and self.repair_budget >= 0,
                 f"must be an integer >= 0, got {self.repair_budget!r}")
        _require("reconfig.time_limit", _pos(self.time_limit), f"must be a positive number, got {self.time_limit!r}")
        _require("reconfig.node_limit", isinstance(self.node_limit, int) and self.node_limit >= 1,
                 f"must be an integer >= 1, got {self.node_limit!r}")


@dataclass(frozen=True)
class Formation:
    d_s: float = 5.0  # minimum distance between any two robots
    d_mc: float = 10.0  # communication range
    box_min: tuple = (-100.0, -100.0, -100.0)
    box_max: tuple = (100.0, 100.0, 100.0)
    altitude: float = 5.0  # z of the initial line of robots
    spacing: float = 7.5  # spacing of the initial line
    # formation synthesis (Problem 2, base_station/formation.py) and robots that move
    synthesize: bool = False  # after each reconfiguration, plan positions by formation synthesis
    initial: str = "line"  # start positions: "line" (above) or "synthesized" (annealed for the initial graph)
    max_speed: float = 5.0  # m/s: a robot moves at most max_speed * dt toward its planned position per epoch
    steps: int = 20000  # annealing steps per attempt
    max_restarts: int = 4  # attempts after the first when the annealed formation is infeasible
    w_centroid: float = 0.0  # beyond the paper: keep the formation's horizontal centroid over the target
    w_motion: float = 0.0  # beyond the paper: keep the movement from the current positions small
    refuse_long_links: bool = False  # a link longer than d_mc carries nothing that epoch (radio range)
    # explicit (n x 3) start positions; the launcher fills it for initial = "synthesized"
    start_positions: tuple = ()

    def validate(self, n: int) -> None:
        _require("formation.d_s", _pos(self.d_s), f"must be a positive number, got {self.d_s!r}")
        _require("formation.d_mc", _pos(self.d_mc) and self.d_mc >= self.d_s,
                 f"must be a number >= d_s ({self.d_s}), got {self.d_mc!r}")
        lo = _vector("formation.box_min", self.box_min, 3)
        hi = _vector("formation.box_max", self.box_max, 3)
        _require("formation.box_max", bool(np.all(hi > lo)), "must be greater than box_min in every coordinate")
        _require("formation.altitude", _num(self.altitude), f"must be a number, got {self.altitude!r}")
        _require("formation.spacing", _pos(self.spacing) and self.d_s <= self.spacing <= self.d_mc,
                 f"must lie in [d_s, d_mc] = [{self.d_s}, {self.d_mc}], got {self.spacing!r}")
        _require("formation.synthesize", isinstance(self.synthesize, bool),
                 f"must be true or false, got {self.synthesize!r}")
        _require("formation.refuse_long_links", isinstance(self.refuse_long_links, bool),
                 f"must be true or false, got {self.refuse_long_links!r}")
        _require("formation.initial", self.initial in ("line", "synthesized"),
                 f"must be line or synthesized; got {self.initial!r}")
        _require("formation.max_speed", _pos(self.max_speed),
                 f"must be a positive number, got {self.max_speed!r}")
        _require("formation.steps",
                 isinstance(self.steps, int) and not isinstance(self.steps, bool) and self.steps >= 1,
                 f"must be an integer >= 1, got {self.steps!r}")
        _require("formation.max_restarts",
                 isinstance(self.max_restarts, int) and not isinstance(self.max_restarts, bool)
                 and self.max_restarts >= 0, f"must be an integer >= 0, got {self.max_restarts!r}")
        for name in ("w_centroid", "w_motion"):
            v = getattr(self, name)
            _require(f"formation.{name}", _num(v) and v >= 0, f"must be a number >= 0, got {v!r}")
        if len(self.start_positions):
            X = _matrix("formation.start_positions", self.start_positions, (n, 3))
            _require("formation.start_positions", bool(np.all((X >= lo) & (X <= hi))),
                     "every start position must lie inside [box_min, box_max]")


@dataclass(frozen=True)
class Run:
    seed: int = 0
    mode: str = "lockstep"  # lockstep | realtime
    rate_hz: float = 10.0  # realtime epoch rate
    # realtime, before slotted rounds (issue 18): the deadline of one round. Unused since: a round
    # ends at its slot's end (consensus_budget); kept so that scenario files that set it still load
    round_timeout: float = 0.02
    # realtime: the share of the epoch period 1 / rate_hz that the L consensus rounds may take,
    # cut into slots on the target's epoch clock (the first for the measurements to arrive, see
    # first_slot; robot_agent.rounds); the rest of the period is the margin for the heartbeat
    consensus_budget: float = 0.8
    # realtime: the share of that budget given to the first slot (the measurements' way to the
    # robots and their local update); the L rounds share the rest equally. 0: a slot like the
    # others, budget / (L + 1). A big team on few cores needs more for its n local updates
    first_slot: float = 0.0
    # lockstep: deadline of a consensus round, of the base station's epoch and of the target's
    # wait for the ack; only a dead or frozen node ever reaches it (a round takes ~1 ms)
    lockstep_timeout: float = 5.0

    def validate(self) -> None:
        _require("run.seed", isinstance(self.seed, int) and self.seed >= 0,
                 f"must be an integer >= 0, got {self.seed!r}")
        _require("run.mode", self.mode in ("lockstep", "realtime"), f"must be lockstep or realtime; got {self.mode!r}")
        _require("run.rate_hz", _pos(self.rate_hz), f"must be a positive number, got {self.rate_hz!r}")
        _require("run.round_timeout", _pos(self.round_timeout),
                 f"must be a positive number, got {self.round_timeout!r}")
        _require("run.lockstep_timeout", _pos(self.lockstep_timeout),
                 f"must be a positive number, got {self.lockstep_timeout!r}")
        _require("run.consensus_budget", _num(self.consensus_budget) and 0 < self.consensus_budget < 1,
                 f"must be a fraction of the epoch period in (0, 1) (the last round ends before the next "
                 f"measurement is due), got {self.consensus_budget!r}")
        _require("run.first_slot", _num(self.first_slot) and 0 <= self.first_slot < 1,
                 f"must be a share of the consensus budget in [0, 1) (0: a slot like the rounds'), "
                 f"got {self.first_slot!r}")

    @property
    def period(self) -> float:
        """Seconds between two realtime epochs."""
        return 1.0 / self.rate_hz

    def first_share(self, L: int) -> float:
        """Realtime: the first slot's share of the consensus budget (``first_slot``, or 1 / (L + 1))."""
        return self.first_slot if self.first_slot > 0 else 1.0 / (L + 1)

    def first_slot_length(self, L: int) -> float:
        """Realtime: seconds from an epoch's stamp to the end of its first slot (the measurements')."""
        return self.consensus_budget * self.period * self.first_share(L)

    def slot(self, L: int) -> float:
        """Realtime: the length of one round's slot, seconds: what the first slot leaves of the
        budget, cut into L (round l ends with slot l + 1; robot_agent.rounds). At the default,
        the budget cut into L + 1 equal slots."""
        if L == 0:
            return self.consensus_budget * self.period
        return self.consensus_budget * self.period * (1.0 - self.first_share(L)) / L


#: the link's own loss (common.transport.linkemu emulates each), and the loss by distance
LOSS_MODELS = ("bernoulli", "gilbert_elliott")
DISTANCE_MODELS = ("none", "smooth")


@dataclass(frozen=True)
class Link:
    """Emulated link quality, applied by the receiving side (:mod:`common.transport.linkemu`).

    Loss: ``loss_model = "bernoulli"`` drops each message with probability ``loss``;
    ``"gilbert_elliott"`` runs a two-state chain per directed link (Good -> Bad with ``ge_p``,
    Bad -> Good with ``ge_r``, loss ``ge_loss_good`` / ``ge_loss_bad`` in each state), and then
    ``loss`` must be 0. ``distance_model = "smooth"`` adds an independent loss growing with the
    distance d past ``formation.d_mc``: ``1 - exp(-((d - d_mc) / distance_scale)**2)``."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0
    loss_model: str = "bernoulli"  # bernoulli | gilbert_elliott
    ge_p: float = 0.05  # P(Good -> Bad) per message
    ge_r: float = 0.5  # P(Bad -> Good) per message: mean stay in Bad 1 / ge_r messages
    ge_loss_good: float = 0.0  # loss probability in Good
    ge_loss_bad: float = 1.0  # loss probability in Bad
    distance_model: str = "none"  # none | smooth
    distance_scale: float = 5.0  # metres: the smooth model's width past d_mc

    def validate(self) -> None:
        _require("link.delay_ms", _num(self.delay_ms) and self.delay_ms >= 0, f"must be >= 0, got {self.delay_ms!r}")
        _require("link.jitter_ms", _num(self.jitter_ms) and self.jitter_ms >= 0,
                 f"must be >= 0, got {self.jitter_ms!r}")
        _require("link.loss", _num(self.loss) and 0 <= self.loss < 1, f"must be in [0, 1), got {self.loss!r}")
        _require("link.loss_model", self.loss_model in LOSS_MODELS,
                 f"must be {' or '.join(LOSS_MODELS)}; got {self.loss_model!r}")
        _require("link.ge_p", _num(self.ge_p) and 0 <= self.ge_p <= 1, f"must be in [0, 1], got {self.ge_p!r}")
        _require("link.ge_r", _num(self.ge_r) and 0 < self.ge_r <= 1, f"must be in (0, 1], got {self.ge_r!r}")
        for name in ("ge_loss_good", "ge_loss_bad"):
            v = getattr(self, name)
            _require(f"link.{name}", _num(v) and 0 <= v <= 1, f"must be in [0, 1], got {v!r}")
        if self.loss_model == "gilbert_elliott":
            _require("link.loss", self.loss == 0,
                     f"must be 0 with loss_model = gilbert_elliott (the ge_* fields set the loss), got {self.loss!r}")
        else:  # the chain's fields are read only by the chain: one set without it is a mistake
            for name in ("ge_p", "ge_r", "ge_loss_good", "ge_loss_bad"):
                _require(f"link.{name}", getattr(self, name) == getattr(Link, name),
                         f"only read with link.loss_model = \"gilbert_elliott\" (loss_model is "
                         f"\"{self.loss_model}\"); set loss_model = \"gilbert_elliott\" (--loss-model) or leave "
                         f"{name} at its default {getattr(Link, name)!r}")
        _require("link.distance_model", self.distance_model in DISTANCE_MODELS,
                 f"must be {' or '.join(DISTANCE_MODELS)}; got {self.distance_model!r}")
        _require("link.distance_scale", _pos(self.distance_scale),
                 f"must be a positive number (metres), got {self.distance_scale!r}")
        _require("link.distance_scale", self.distance_model == "smooth" or self.distance_scale == Link.distance_scale,
                 f"only read with link.distance_model = \"smooth\" (distance_model is \"{self.distance_model}\"); "
                 f"set distance_model = \"smooth\" (--distance-model) or leave distance_scale at its default "
                 f"{Link.distance_scale!r}")

    @property
    def bursty(self) -> bool:
        """Whether loss follows the Gilbert-Elliott chain."""
        return self.loss_model == "gilbert_elliott"

    @property
    def active(self) -> bool:
        """Whether the link is anything but perfect."""
        return (self.delay_ms > 0 or self.jitter_ms > 0 or self.loss > 0 or self.bursty
                or self.distance_model != "none")


def _num(v: Any) -> bool:
    """A finite number (an integer too large for a float is not: :func:`_too_large`)."""
    if not isinstance(v, (int, float)) or isinstance(v, bool):
        return False
    try:
        return math.isfinite(v)
    except OverflowError:
        return False


def _too_large(v: Any) -> bool:
    """An integer no float holds (a scenario file may give one: its integers have no size limit)."""
    return isinstance(v, int) and not isinstance(v, bool) and not _num(v)


def _pos(v: Any) -> bool:
    return _num(v) and v > 0
