"""Wire messages exchanged by the nodes, as plain frozen dataclasses.

These are the *types*; turning them into bytes and back (with validation) is the job of
:mod:`common.codec`. Node logic creates and consumes these objects only, so the same node code
runs over the in-memory transport (which may pass the objects straight through) and over Zenoh
(which encodes them).

Arrays are numpy float64 arrays. Every message carries a schema version through the codec.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class Truth:
    """Ground truth of the target at epoch ``k`` (state [x, y, theta, v] and 3D position)."""

    k: int
    x: np.ndarray  # (s,)
    position: np.ndarray  # (3,)


@dataclass(frozen=True)
class Measurement:
    """What robot ``robot`` senses at epoch ``k``.

    ``z`` is None when the target is outside the robot's sensing disc; ``R`` is always sent
    (the robot knows its own noise covariance, Section I of the paper). ``plan_ver`` is the plan
    version the robot must hold before it processes this epoch (lockstep mode), or -1 for none.
    """

    k: int
    robot: int
    z: np.ndarray | None  # (m,)
    R: np.ndarray  # (m, m)
    plan_ver: int = -1


@dataclass(slots=True)
class Consensus:
    """One consensus round's information pair (Omega, q) sent on the link sender -> receiver.

    Not frozen, unlike the other messages: it is built thousands of times per second (twice
    per link and round), and a frozen dataclass costs eight times as much to build. Treat it
    as immutable all the same.

    ``l`` is the round index of the values carried: Omega_i(l), q_i(l). ``sent_at`` is the
    sender's clock in seconds (used by link emulation to apply a delay); 0 in lockstep.

    Under the hybrid fusion rule (:mod:`common.fusion`) ``omega``/``q`` carry the *prior*
    information and the message carries the measurement information ``d_omega``/``d_q`` and
    the sensed-indicator vector as well; under the paper's rule those three are None.
    """

    plan_ver: int
    k: int
    l: int
    sender: int
    receiver: int
    omega: np.ndarray  # (s, s)
    q: np.ndarray  # (s,)
    sent_at: float = 0.0
    d_omega: np.ndarray | None = None  # (s, s) hybrid rule: measurement information H^T R^-1 H after l rounds
    d_q: np.ndarray | None = None  # (s,) hybrid rule: H^T R^-1 z after l rounds
    indicator: np.ndarray | None = None  # (n,) hybrid rule: weights with which each sensor's measurement arrived


@dataclass(frozen=True)
class Heartbeat:
    """A tracker's report after epoch ``k``'s consensus rounds."""

    k: int
    robot: int
    trace_R: float
    omega0: np.ndarray  # (s, s) Omega_i(0) of this epoch, after the local update
    x: np.ndarray  # (s,) posterior estimate after L rounds
    P: np.ndarray  # (s, s) posterior covariance after L rounds
    pose: np.ndarray  # (3,) current position
    plan_ver: int
    sensed: bool  # whether the robot had a measurement at k
    missing: int = 0  # neighbour messages replaced by the robot's own value at a deadline


@dataclass(frozen=True)
class Plan:
    """A reconfiguration plan: new graph, consensus weights and (optionally) target positions.

    Takes effect at the start of epoch ``activate_at`` on every robot.
    ``positions`` is an (n, 3) array, or None to keep the robots where they are.
    """

    ver: int
    activate_at: int
    adjacency: np.ndarray  # (n, n) bool, symmetric, False diagonal
    weights: np.ndarray  # (n, n) float, symmetric doubly stochastic
    positions: np.ndarray | None = None
    strategy: str = ""
    robot: int = -1  # the deteriorated robot that triggered it, -1 for the initial plan
    epoch: int = -1  # the epoch at which the triggering event was detected


@dataclass(frozen=True)
class EpochAck:
    """Base station's 'I have processed every heartbeat of epoch k'.

    ``plan_ver`` is the newest plan version published so far; in lockstep the target puts it
    into the next measurements so that no robot starts epoch k+1 without it.
    """

    k: int
    plan_ver: int


@dataclass(frozen=True)
class EventReport:
    """Base station's record of one detected deterioration event and what it did about it.

    ``status`` is the strategy's result status (optimal, feasible, infeasible, unchanged, error)
    or ``none`` for the no-reconfiguration strategy; ``plan_ver`` is the plan it published, -1 if
    it kept the current one.
    """

    k: int
    robot: int
    trace_R_before: float
    trace_R_after: float
    strategy: str
    status: str
    plan_ver: int
    objective: float
    solve_time: float
    message: str = ""


@dataclass(frozen=True)
class Control:
    """Launcher / operator commands: 'go', 'stop', 'deteriorate' (robot, scale)."""

    command: str
    robot: int = -1
    value: float = 0.0
    args: dict = field(default_factory=dict)


MESSAGE_TYPES = (Truth, Measurement, Consensus, Heartbeat, Plan, EpochAck, EventReport, Control)
