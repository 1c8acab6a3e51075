"""Wire messages exchanged by the nodes: frozen dataclasses, and one plain class (Consensus).

These are the *types*; turning them into bytes and back (with validation) is the job of
:mod:`common.wire.codec`. Node logic creates and consumes these objects only, so the same node code
runs over the in-memory transport (which may pass the objects straight through) and over Zenoh
(which encodes them).

Arrays are numpy float64 arrays (Consensus holds its value as Python floats, see there). Every
message carries a schema version through the codec.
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
    ``stamp`` (realtime) is the epoch's time on the target's clock: when epoch k was due, not
    when the message went out; the robots slot their consensus rounds from it. 0 in lockstep.
    """

    k: int
    robot: int
    z: np.ndarray | None  # (m,)
    R: np.ndarray  # (m, m)
    plan_ver: int = -1
    stamp: float = 0.0


class Consensus:
    """One consensus round's value, sent on the link sender -> receiver.

    ``value`` is what the fusion rule combines in round ``l`` (:mod:`common.maths.rules`), flat: a
    tuple of Python floats, Omega_i(l) (s x s, row by row) and q_i(l) (s), and under the hybrid
    rule dOmega_i(l), dq_i(l) and the sensed indicator (n entries) after them. ``s`` is the state
    size. ``sent_at`` is the sender's clock in seconds (link emulation delays from it); 0 in lockstep.

    Flat, because a robot's round runs right after its process wakes up, caches cold, where each
    numpy call costs more than the whole round in plain Python; the codec packs the tuple with one
    ``struct`` call (BENCHMARKS.md, issue 3). :meth:`of_arrays` and :meth:`arrays` convert at the
    edges (tools, tests, the codec's map form).

    A plain class with slots, built thousands of times per second: treat it as immutable.
    """

    FIELDS = ("plan_ver", "k", "l", "sender", "receiver", "s", "value", "sent_at")
    #: the arrays of the value, in its order (the last three only under the hybrid rule)
    ARRAYS = ("omega", "q", "d_omega", "d_q", "indicator")
    __slots__ = FIELDS

    def __init__(self, plan_ver: int, k: int, l: int, sender: int, receiver: int, s: int,  # noqa: E741
                 value: tuple, sent_at: float = 0.0):
        self.plan_ver = plan_ver
        self.k = k
        self.l = l
        self.sender = sender
        self.receiver = receiver
        self.s = s
        self.value = value
        self.sent_at = sent_at

    @classmethod
    def of_arrays(cls, plan_ver: int, k: int, l: int, sender: int, receiver: int,  # noqa: E741
                  omega, q, sent_at: float = 0.0, d_omega=None, d_q=None, indicator=None) -> Consensus:
        """A message from arrays (Omega (s, s), q (s,), and the hybrid rule's three, all or none).
        Raises ValueError for arrays that do not fit together."""
        parts = {"omega": omega, "q": q}
        extra = {"d_omega": d_omega, "d_q": d_q, "indicator": indicator}
        present = [v is not None for v in extra.values()]
        if any(present) and not all(present):
            raise ValueError("fields 'd_omega', 'd_q', 'indicator': all three or none")
        if all(present):
            parts.update(extra)
        arrays = {}
        for name, a in parts.items():
            arr = np.asarray(a)
            if arr.dtype.kind not in "fiu":
                raise ValueError(f"field {name!r}: array of dtype {arr.dtype} is not numeric")
            arrays[name] = arr.astype(np.float64)
        s = arrays["q"].shape[0] if arrays["q"].ndim == 1 else 0
        for name, arr in arrays.items():
            want = (s, s) if name in ("omega", "d_omega") else (s,) if name != "indicator" else None
            fits = arr.shape == want if want is not None else arr.ndim == 1 and arr.shape[0] >= 1
            if s < 1 or not fits:
                raise ValueError(f"field {name!r}: shape {arr.shape} does not fit q of shape {np.shape(q)}")
        value = []
        for arr in arrays.values():
            value += arr.ravel().tolist()
        return cls(plan_ver, k, l, sender, receiver, s, tuple(value), sent_at)

    def arrays(self) -> dict:
        """The value as fresh arrays by name (:attr:`ARRAYS`; the hybrid ones None under the paper's rule)."""
        s = self.s
        a = np.array(self.value, dtype=np.float64)
        b = s * s + s
        out = {"omega": a[: s * s].reshape(s, s), "q": a[s * s:b], "d_omega": None, "d_q": None, "indicator": None}
        if len(a) > b:
            c = b + s * s
            out.update(d_omega=a[b:c].reshape(s, s), d_q=a[c:c + s], indicator=a[c + s:])
        return out

    def __repr__(self) -> str:
        size = len(self.value) if hasattr(self.value, "__len__") else "?"
        return ("Consensus(" + ", ".join(f"{name}={getattr(self, name)!r}" for name in self.FIELDS[:6])
                + f", value=<{size} floats>, sent_at={self.sent_at!r})")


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
    #: realtime only (lockstep: -1, "", 0.0): the rounds combined, the fate of every neighbour's
    #: value in each round (robot_agent.rounds.format_fates), and the seconds from the epoch's stamp
    #: to this heartbeat
    rounds: int = -1
    fates: str = ""
    epoch_time: float = 0.0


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

#: plan versions count the plans of a run, from 0; the signature packs them as int64
#: (common.wire.signing). A version at or above this bound is nobody's plan: a restarted base
#: station does not take it up from a heartbeat (its next versions would not fit the wire).
PLAN_VER_LIMIT = 2 ** 62
