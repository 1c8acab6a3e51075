"""Wire messages exchanged by the nodes: frozen dataclasses, and one plain class (Consensus).

These are the *types*; turning them into bytes and back (with validation) is the job of
:mod:`common.wire.codec`. Node logic creates and consumes these objects only, so the same node code
runs over the in-memory transport (which may pass the objects straight through) and over Zenoh
(which encodes them).

Arrays are numpy float64 arrays (Consensus may hold its pair as Python floats instead, see
there). Every message carries a schema version through the codec.
"""

from __future__ import annotations

import math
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


def flat_size_of(n: int) -> int | None:
    """The state size s of a flat information pair of ``n = s * s + s`` floats, or None."""
    s = (math.isqrt(4 * n + 1) - 1) // 2 if n > 0 else 0
    return s if s >= 1 and s * s + s == n else None


def flat_size(n: int) -> int:
    """:func:`flat_size_of`, raising ValueError for a length that is no flat pair."""
    s = flat_size_of(n)
    if s is None:
        raise ValueError(f"{n} floats are not a flat information pair (s * s + s for some s >= 1)")
    return s


def to_flat(omega: np.ndarray, q: np.ndarray) -> tuple:
    """The flat form of an information pair: Omega row by row, then q, as Python floats."""
    return tuple(np.asarray(omega, dtype=np.float64).ravel().tolist()
                 + np.asarray(q, dtype=np.float64).ravel().tolist())


def from_flat(info: tuple, s: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """The arrays (Omega (s, s), q (s,)) of a flat pair (fresh, writeable)."""
    if s is None:
        s = flat_size(len(info))
    a = np.array(info, dtype=np.float64)
    return a[: s * s].reshape(s, s), a[s * s:]


class Consensus:
    """One consensus round's information pair (Omega, q) sent on the link sender -> receiver.

    ``l`` is the round index of the values carried: Omega_i(l), q_i(l). ``sent_at`` is the
    sender's clock in seconds (used by link emulation to apply a delay); 0 in lockstep.

    The pair is held either as arrays (``omega`` (s, s), ``q`` (s,)) or flat, as ``info``: a
    tuple of s * s + s Python floats, Omega row by row and then q. Either view is built from the
    other on first use. The robots' rounds work on the flat form (see
    :func:`common.maths.consensus.combine_flat`), and the codec writes and reads it without numpy:
    a round's work is a few dozen microseconds of Python that runs right after a process wakes
    up, when its caches are cold, and there each numpy call on a 4 x 4 array costs 5-15 us
    (BENCHMARKS.md, issue 3).

    Under the hybrid fusion rule (:mod:`common.maths.fusion`) the pair is the *prior* information and
    the message carries the measurement information ``d_omega``/``d_q`` and the sensed-indicator
    vector as well (arrays); under the paper's rule those three are None.

    A plain class with slots, not a frozen dataclass like the other messages: it is built
    thousands of times per second. Treat it as immutable all the same.
    """

    #: the wire fields, in the codec's order (a dataclass would list them in ``dataclasses.fields``)
    FIELDS = ("plan_ver", "k", "l", "sender", "receiver", "omega", "q", "sent_at", "d_omega", "d_q", "indicator")
    __slots__ = ("plan_ver", "k", "l", "sender", "receiver", "sent_at", "d_omega", "d_q", "indicator",
                 "_omega", "_q", "_info")

    def __init__(self, plan_ver: int, k: int, l: int, sender: int, receiver: int,  # noqa: E741
                 omega: np.ndarray | None = None, q: np.ndarray | None = None, sent_at: float = 0.0,
                 d_omega: np.ndarray | None = None, d_q: np.ndarray | None = None,
                 indicator: np.ndarray | None = None, *, info: tuple | None = None):
        if info is None and (omega is None or q is None):
            raise TypeError("Consensus needs omega and q, or info")
        if info is not None and (omega is not None or q is not None):
            raise TypeError("Consensus takes omega and q, or info, not both (they could disagree)")
        self.plan_ver = plan_ver
        self.k = k
        self.l = l
        self.sender = sender
        self.receiver = receiver
        self.sent_at = sent_at
        self.d_omega = d_omega
        self.d_q = d_q
        self.indicator = indicator
        self._omega = omega
        self._q = q
        self._info = info

    @property
    def omega(self) -> np.ndarray:
        if self._omega is None:
            self._omega, self._q = from_flat(self._info)
        return self._omega

    @property
    def q(self) -> np.ndarray:
        if self._q is None:
            self._omega, self._q = from_flat(self._info)
        return self._q

    @property
    def info(self) -> tuple:
        """The pair flat: Omega row by row, then q, as Python floats."""
        if self._info is None:
            self._info = to_flat(self._omega, self._q)
        return self._info

    @property
    def has_info(self) -> bool:
        """Whether the flat form is at hand (the codec then writes it without numpy)."""
        return self._info is not None

    def __repr__(self) -> str:
        s = flat_size_of(len(self._info)) if self._info is not None else np.shape(self._q)
        return ("Consensus(" + ", ".join(f"{name}={getattr(self, name)!r}" for name in self.FIELDS[:5])
                + f", s={s}, sent_at={self.sent_at!r}, hybrid={self.d_omega is not None})")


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

    Takes effect at the start of epoch ``activate_at`` on every robot (a robot that receives it
    after starting that epoch counts it as late and switches at the next epoch it starts).
    ``positions`` is an (n, 3) array, or None to keep the robots where they are.
    ``signature`` is the base station's Ed25519 signature of every other field
    (:mod:`common.wire.signing`), or empty for an unsigned plan (in-memory runs without a key).
    """

    ver: int
    activate_at: int
    adjacency: np.ndarray  # (n, n) bool, symmetric, False diagonal
    weights: np.ndarray  # (n, n) float, symmetric doubly stochastic
    positions: np.ndarray | None = None
    strategy: str = ""
    robot: int = -1  # the deteriorated robot that triggered it, -1 for the initial plan
    epoch: int = -1  # the epoch at which the triggering event was detected
    signature: bytes = b""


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
