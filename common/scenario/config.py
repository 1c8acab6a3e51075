"""Scenario configuration: one typed, validated object per run, loaded from TOML or a preset.

A scenario file has one table per section below; every key is optional and defaults to the
paper's setting (Section VI). A wrong value raises :class:`ConfigError` naming the field::

    [team]
    n = 6
    [reconfig]
    strategy = "tccg"

Presets ``paper-n5``, ``paper-n6`` (the default, ``paper``) and ``paper-n7`` are the paper's
settings for those team sizes; ``unsensed`` is paper-n6 with a short sensing radius and the team
held on its line, so the target goes unsensed for long stretches (issue 19). Values the paper does not give (dt, the target input, Q, R, the
deterioration size, T and f) are chosen here and documented in the README.
"""

from __future__ import annotations

import dataclasses
import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError

STATE_DIM = 4
MAX_EPOCHS = 2 ** 63 - 1  # an epoch is a 64-bit signed integer on the wire (msgpack) and in SQLite


def _matrix(name: str, value: Any, shape: tuple[int, int], spd: bool = False, psd: bool = False) -> np.ndarray:
    """A matrix given as a full nested list or as its diagonal."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(name, f"must be a list of numbers or a matrix, got {value!r}") from None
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
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(name, f"must be a list of {length} numbers, got {value!r}") from None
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
    fusion: str = "paper"  # consensus fusion rule: paper (consensus on information) | hybrid (HCMCI, common.maths.fusion)
    measurement_scale: str = "n"  # hybrid rule: w_i = n | capped (1 / max_j c_ij, provably consistent)
    weights: str = "metropolis"  # consensus weights of the initial graph and of greedy plans: metropolis | fastest
    initial_weights: tuple = ()  # explicit (n x n) weights of the initial graph; the launcher fills it for "fastest"

    def validate(self) -> None:
        _require("team.n", isinstance(self.n, int) and self.n >= 2, f"must be an integer >= 2, got {self.n!r}")
        _require("team.L", isinstance(self.L, int) and self.L >= 0, f"must be an integer >= 0, got {self.L!r}")
        _require("team.initial_graph", self.initial_graph in ("line", "ring", "star", "complete"),
                 f"must be one of line, ring, star, complete; got {self.initial_graph!r}")
        _require("team.fusion", self.fusion in ("paper", "hybrid"), f"must be 'paper' or 'hybrid'; got {self.fusion!r}")
        _require("team.measurement_scale", self.measurement_scale in ("n", "capped"),
                 f"must be 'n' or 'capped'; got {self.measurement_scale!r}")
        _require("team.L", not (self.fusion == "hybrid" and self.measurement_scale == "n" and self.L < 1),
                 "the hybrid rule with measurement_scale 'n' needs L >= 1 (with no consensus round it would "
                 "count the robot's own measurement n times); use measurement_scale 'capped'")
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

    def validate(self, n: int) -> None:
        H = self.H_matrix
        m = H.shape[0]
        _matrix("sensing.R0", self.R0, (m, m), spd=True)
        d = self.d_sen_vector(n)
        _require("sensing.d_sen", bool(np.all(d > 0)), "must be positive")

    @property
    def H_matrix(self) -> np.ndarray:
        if isinstance(self.H, str):
            _require("sensing.H", self.H == "identity", f"must be 'identity' or a matrix, got {self.H!r}")
            return np.eye(STATE_DIM)
        try:
            H = np.asarray(self.H, dtype=float)
        except (TypeError, ValueError):
            raise ConfigError("sensing.H", f"must be 'identity' or a matrix, got {self.H!r}") from None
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
        _require("sensing.d_sen", _num(self.d_sen), f"must be a number or a list, got {self.d_sen!r}")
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
    """When and whose sensor deteriorates: R_i <- R_i + M M^T at each event."""

    mode: str = "random"  # random | same | list | none
    every: int = 50  # f: an event every f epochs (random and same modes)
    first: int = 0  # epoch of the first event (0: at epoch f)
    robot: int = 0  # the robot for mode "same"
    events: tuple = ()  # mode "list": [[epoch, robot], ...]
    scale: float = 1.0  # std of the entries of M

    def validate(self, n: int, T: int) -> None:
        _require("deterioration.mode", self.mode in ("random", "same", "list", "none"),
                 f"must be one of random, same, list, none; got {self.mode!r}")
        _require("deterioration.every", isinstance(self.every, int) and self.every >= 1,
                 f"must be an integer >= 1, got {self.every!r}")
        _require("deterioration.first", isinstance(self.first, int) and self.first >= 0,
                 f"must be an integer >= 0, got {self.first!r}")
        _require("deterioration.robot", isinstance(self.robot, int) and 0 <= self.robot < n,
                 f"must be a robot label in [0, {n - 1}], got {self.robot!r}")
        _require("deterioration.scale", _pos(self.scale), f"must be a positive number, got {self.scale!r}")
        for idx, ev in enumerate(self.events):
            name = f"deterioration.events[{idx}]"
            _require(name, isinstance(ev, (list, tuple)) and len(ev) == 2 and all(isinstance(v, int) for v in ev),
                     f"must be [epoch, robot], got {ev!r}")
            _require(name, 1 <= ev[0] < T, f"epoch must be in [1, {T - 1}], got {ev[0]}")
            _require(name, 0 <= ev[1] < n, f"robot must be in [0, {n - 1}], got {ev[1]}")
        if self.mode == "list":
            _require("deterioration.events", len(self.events) > 0, "mode 'list' needs at least one event")


@dataclass(frozen=True)
class Reconfig:
    strategy: str = "greedy"  # none | greedy | accg | tccg
    n_e: int = 1  # edge budget
    mu: float = 1e-3  # connectivity margin of (1/n)11^T + (1 - mu) I >= A
    eps: float = 1e-3  # lower bound on the diagonal of A
    plan_lead: int = 1  # a plan computed at epoch k activates at k + plan_lead
    time_limit: float = 30.0  # solver time limit, seconds
    node_limit: int = 100000  # solver node limit
    repair_budget: int = 2  # edges a repair plan may add to reconnect the team around a dead robot

    def validate(self) -> None:
        _require("reconfig.strategy", self.strategy in ("none", "greedy", "accg", "tccg"),
                 f"must be one of none, greedy, accg, tccg; got {self.strategy!r}")
        _require("reconfig.n_e", isinstance(self.n_e, int) and self.n_e >= 1, f"must be an integer >= 1, got {self.n_e!r}")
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
        _require("formation.spacing", _pos(self.spacing) and self.d_s <= self.spacing <= self.d_mc,
                 f"must lie in [d_s, d_mc] = [{self.d_s}, {self.d_mc}], got {self.spacing!r}")
        _require("formation.synthesize", isinstance(self.synthesize, bool), f"must be true or false, got {self.synthesize!r}")
        _require("formation.refuse_long_links", isinstance(self.refuse_long_links, bool),
                 f"must be true or false, got {self.refuse_long_links!r}")
        _require("formation.initial", self.initial in ("line", "synthesized"),
                 f"must be line or synthesized; got {self.initial!r}")
        _require("formation.max_speed", _pos(self.max_speed), f"must be a positive number, got {self.max_speed!r}")
        _require("formation.steps", isinstance(self.steps, int) and not isinstance(self.steps, bool) and self.steps >= 1,
                 f"must be an integer >= 1, got {self.steps!r}")
        _require("formation.max_restarts", isinstance(self.max_restarts, int) and not isinstance(self.max_restarts, bool)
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
    round_timeout: float = 0.02  # realtime: deadline of one consensus round, seconds
    # lockstep: deadline of a consensus round, of the base station's epoch and of the target's
    # wait for the ack; only a dead or frozen node ever reaches it (a round takes ~1 ms)
    lockstep_timeout: float = 5.0

    def validate(self) -> None:
        _require("run.seed", isinstance(self.seed, int) and self.seed >= 0, f"must be an integer >= 0, got {self.seed!r}")
        _require("run.mode", self.mode in ("lockstep", "realtime"), f"must be lockstep or realtime; got {self.mode!r}")
        _require("run.rate_hz", _pos(self.rate_hz), f"must be a positive number, got {self.rate_hz!r}")
        _require("run.round_timeout", _pos(self.round_timeout), f"must be a positive number, got {self.round_timeout!r}")
        _require("run.lockstep_timeout", _pos(self.lockstep_timeout),
                 f"must be a positive number, got {self.lockstep_timeout!r}")


@dataclass(frozen=True)
class Link:
    """Emulated link quality, applied by the receiving side."""

    delay_ms: float = 0.0
    jitter_ms: float = 0.0
    loss: float = 0.0

    def validate(self) -> None:
        _require("link.delay_ms", _num(self.delay_ms) and self.delay_ms >= 0, f"must be >= 0, got {self.delay_ms!r}")
        _require("link.jitter_ms", _num(self.jitter_ms) and self.jitter_ms >= 0, f"must be >= 0, got {self.jitter_ms!r}")
        _require("link.loss", _num(self.loss) and 0 <= self.loss < 1, f"must be in [0, 1), got {self.loss!r}")

    @property
    def active(self) -> bool:
        """Whether the link is anything but perfect."""
        return self.delay_ms > 0 or self.jitter_ms > 0 or self.loss > 0


#: fields added after run databases were first recorded: left out of :meth:`Scenario.to_dict`
#: (and so of the scenario stored in a run database's meta table) while at their default, so a
#: run that does not use them records byte for byte what it recorded before they existed.
#: ``from_dict`` fills a missing field with its default, so the round trip is exact.
OMITTED_AT_DEFAULT = frozenset({"target.model", "formation.start_positions"})

SECTIONS = {
    "team": Team, "time": Clock, "target": Target, "sensing": Sensing, "prior": Prior,
    "deterioration": Deterioration, "reconfig": Reconfig, "formation": Formation, "run": Run,
    "link": Link,
}


@dataclass(frozen=True)
class Scenario:
    name: str = "paper-n6"
    team: Team = field(default_factory=Team)
    time: Clock = field(default_factory=Clock)
    target: Target = field(default_factory=Target)
    sensing: Sensing = field(default_factory=Sensing)
    prior: Prior = field(default_factory=Prior)
    deterioration: Deterioration = field(default_factory=Deterioration)
    reconfig: Reconfig = field(default_factory=Reconfig)
    formation: Formation = field(default_factory=Formation)
    run: Run = field(default_factory=Run)
    link: Link = field(default_factory=Link)

    def __post_init__(self) -> None:
        self.team.validate()
        self.time.validate()
        self.target.validate()
        self.sensing.validate(self.team.n)
        self.prior.validate()
        self.deterioration.validate(self.team.n, self.time.T)
        self.reconfig.validate()
        self.formation.validate(self.team.n)
        self.run.validate()
        self.link.validate()

    # --- conversions -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict, name: str = "custom", base: "Scenario | None" = None) -> "Scenario":
        """Build from nested dicts; every key not given keeps the value of ``base``."""
        if not isinstance(data, dict):
            raise ConfigError("scenario", f"must be a table, got {type(data).__name__}")
        base = base or Scenario()
        sections = {}
        for key in data:
            if key not in SECTIONS and key != "name":
                raise ConfigError(key, f"unknown section; known: {', '.join(SECTIONS)}")
        for sname, scls in SECTIONS.items():
            current = getattr(base, sname)
            given = data.get(sname, {})
            if not isinstance(given, dict):
                raise ConfigError(sname, f"must be a table, got {type(given).__name__}")
            known = {f.name for f in dataclasses.fields(scls)}
            for key in given:
                if key not in known:
                    raise ConfigError(f"{sname}.{key}", f"unknown field; known: {', '.join(sorted(known))}")
            values = {}
            for f in dataclasses.fields(scls):
                v = given.get(f.name, getattr(current, f.name))
                values[f.name] = _freeze(_typed(f"{sname}.{f.name}", v, getattr(scls(), f.name)))
            try:
                sections[sname] = scls(**values)
            except TypeError as exc:  # pragma: no cover - guarded above
                raise ConfigError(sname, str(exc)) from None
        return cls(name=str(data.get("name", name)), **sections)

    def to_dict(self) -> dict:
        """Nested dicts of every field, except a field of :data:`OMITTED_AT_DEFAULT` at its default."""
        out: dict = {"name": self.name}
        for sname in SECTIONS:
            section = getattr(self, sname)
            out[sname] = {f.name: _thaw(getattr(section, f.name)) for f in dataclasses.fields(SECTIONS[sname])
                          if not (f"{sname}.{f.name}" in OMITTED_AT_DEFAULT and getattr(section, f.name) == f.default)}
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def replace(self, **sections: dict) -> "Scenario":
        """A copy with some fields changed: ``s.replace(team={"n": 7}, run={"seed": 3})``."""
        return Scenario.from_dict(sections, name=self.name, base=self)

    # --- derived quantities ------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.team.n


def _num(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and bool(np.isfinite(v))


def _pos(v: Any) -> bool:
    return _num(v) and v > 0


_FREE_TYPED = {"sensing.H", "sensing.d_sen"}


def _typed(name: str, value: Any, default: Any) -> Any:
    """Type check against the default's type, accepting ints where floats are expected."""
    if name in _FREE_TYPED:  # checked by the section's own validate()
        return value
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            value = float(value)
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, tuple):
        ok = isinstance(value, (list, tuple))
    else:
        ok = True
    if not ok:
        raise ConfigError(name, f"must be of type {type(default).__name__}, got {type(value).__name__} {value!r}")
    return value


def _freeze(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, np.ndarray):
        return _freeze(v.tolist())
    return v


def _thaw(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_thaw(x) for x in v]
    return v


# --- presets ---------------------------------------------------------------------------
def _paper(n: int) -> Scenario:
    # the paper's product: a formation synthesized after every reconfiguration. The team starts on
    # the line above the target's circle (so someone always sees it), not on a formation
    # annealed around the target's start, which the target soon leaves.
    return Scenario.from_dict({"team": {"n": n}, "formation": {"synthesize": True}},
                              name=f"paper-n{n}")


def _unsensed() -> Scenario:
    # issue 19: the paper's n = 6 scenario with a sensing radius of 8 m (6.2 m on the ground from
    # the robots' 5 m altitude) and no formation synthesis, so the team stays on its line over the
    # target's 10 m circle and nobody senses the target for two stretches of about 95 epochs per
    # lap (epochs ~30-125 and ~190-285): where the prediction model decides consistency.
    return Scenario.from_dict({"sensing": {"d_sen": 8.0}, "formation": {"synthesize": False}},
                              name="unsensed")


PRESETS = {
    "paper-n5": lambda: _paper(5),
    "paper-n6": lambda: _paper(6),
    "paper-n7": lambda: _paper(7),
    "paper": lambda: _paper(6),
    "unsensed": _unsensed,
}


def load(source: str | Path | None = None, overrides: dict | None = None) -> Scenario:
    """A scenario from a preset name or a TOML file (None: the default preset), plus overrides."""
    if source is None:
        scenario = PRESETS["paper"]()
    elif str(source) in PRESETS:
        scenario = PRESETS[str(source)]()
    else:
        path = Path(source)
        if not path.exists():
            raise ConfigError("scenario", f"{source!r} is neither a preset ({', '.join(PRESETS)}) nor a file")
        try:
            data = tomllib.loads(_read_text("scenario", path))
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError("scenario", f"{path}: not valid TOML: {exc}") from None
        preset = data.pop("preset", "paper")
        if preset not in PRESETS:
            raise ConfigError("preset", f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        scenario = Scenario.from_dict(data, name=data.get("name", path.stem), base=PRESETS[preset]())
    if overrides:
        scenario = scenario.replace(**overrides)
    return scenario


def load_json(path: str | Path, field: str = "scenario-json") -> Scenario:
    """The exact scenario a launcher wrote (``<out>/scenario.json``): one JSON object of sections.
    Every problem (missing, unreadable, not JSON, not an object, a bad value) is a
    :class:`ConfigError` naming ``field``."""
    text = _read_text(field, Path(path))
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise ConfigError(field, f"{path}: not valid JSON: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(field, f"{path}: must hold a JSON object of sections, got {type(data).__name__}")
    return Scenario.from_dict(data, name=str(data.get("name", "custom")))


def _read_text(field: str, path: Path) -> str:
    """A scenario file's text, or a ConfigError naming ``field`` (missing, a directory, unreadable,
    not UTF-8 text)."""
    if path.is_dir():
        raise ConfigError(field, f"{path} is a directory, not a file")
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError(field, f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise ConfigError(field, f"{path}: not a text file (not UTF-8)") from None
    except OSError as exc:
        raise ConfigError(field, f"{path}: cannot be read: {exc.strerror or exc}") from None
