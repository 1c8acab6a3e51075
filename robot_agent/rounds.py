"""One tracker's L consensus rounds of an epoch: send, buffer, check, wait, combine.

For l = 0 .. L-1: send the value of round l on the link to every neighbour, wait for every
neighbour's round-l value (or the round's deadline, when the robot's own value stands in: the
link's weight moves onto the diagonal, ``consensus.combine``), combine with the fusion rule.

Messages are tagged (plan version, epoch, round, sender). Ones that arrive early are buffered
(checked against their epoch's plan when it starts); stale ones, ones from a non-neighbour,
and ones for another plan version are dropped and counted. A neighbour whose liveliness token
has vanished is not waited for, nor (in lockstep) one that missed a deadline, until it is
heard from again. In lockstep a value that link emulation lost is not waited for either
(:meth:`Rounds.lost_value`): its round goes on without it, as at a deadline.

Realtime: slotted rounds (issue 18)
-----------------------------------
The epoch's consensus has a time budget, ``run.consensus_budget`` of the period 1 / rate_hz
(default 0.8), cut into slots on the *target's epoch clock*: epoch k's measurement is stamped t_k,
the time the epoch was due; the first slot, of length f, is the measurements' way to the robots
(and their local update), the L rounds share the rest equally (slots of length d), and round l
ends at t_k + f + (l + 1) * d (:meth:`Rounds.round_end`, a function of (t_k, l) only), the same
instant on every robot. By default f = d = budget / (L + 1); ``run.first_slot`` gives the first
slot a share of its own (a team of 20 on two cores needs about 20 ms for its 20 local updates,
BENCHMARKS.md). (With L slots and no first one, round 0 would end 5.3 ms after t_k at 10 Hz and
L = 15, about when the measurements reach the robots of a loaded machine: most links missed
round 0's value in an n = 7 run.)

A round is combined as soon as every neighbour's value of that round is in, and at the latest
when its slot ends; the next round's value goes out at once (none goes out for a round whose
slot is already over: nobody on time would use it, counted as ``unsent``). The last round ends
at t_k + budget, before t_{k+1}: an epoch never runs into the next, whatever the delays. A robot
that wakes up late (a loaded machine) closes every round whose slot has ended, in order, with
what it holds, before it starts the next epoch; cutting an epoch short (``aborted_epochs``) is
left to clocks that disagree.

**A value that misses its round is used late, once.** Round l combines each neighbour j's
round-l value if it is in. If it is not, but a value of j from an earlier round of this epoch
came after its own round was combined (late, counted as ``late``) and has not been used, the
newest such value stands in for j in round l (so a delay of a few slots still carries j's
information: with 20 ms links and 5 ms slots a value is used two to five rounds after its own,
mostly three or four); failing that, the robot's own value stands in (its weight moves onto the
diagonal, as for a lost message). A value is consumed when it is used, and a late value is
dropped once a newer one from j has been used (nor is one older than that kept when it comes),
so the rounds of j's values a robot combines only increase and **a message is counted in at
most one round**: its own, or the first later one that lacks j's value. Each step is the rule's
own step on values of this epoch (a convex combination under the paper's and the hybrid rule):
late values slow the consensus down, they never count anything twice.

The fates of an epoch (:func:`format_fates`), per neighbour, one token per round: the round
whose value of j was combined (l itself: delivered in its round; m < l: j's round-m value, used
late), ``R`` (replaced by the robot's own) or ``-`` (the round was not run: an epoch cut short).
L_eff, the effective rounds of an epoch, is the number of rounds combined with every neighbour's
value of that very round (:func:`effective_rounds`).

Replay (:mod:`orchestration.fates`): ``script`` gives, for an epoch, the fates recorded in a
realtime run; the rounds then wait for every neighbour (lockstep) and combine exactly the values
the recorded run combined, each in the round it was used in, so the in-memory engine recomputes
the run's estimates.
"""

from __future__ import annotations

from collections.abc import Callable

from common.errors import TrackingError
from common.maths.rules import FusionRule
from common.transport.base import Outgoing, Presence
from common.wire.messages import Consensus

REPLACED, NOT_RUN = -1, -2  # fate tokens besides a round number; written "R" and "-"
_TOKEN = {REPLACED: "R", NOT_RUN: "-"}


def format_tokens(tokens: list[int]) -> str:
    """One link's fates: ``[0, 1, REPLACED, 1, NOT_RUN]`` -> ``"0,1,R,1,-"``."""
    return ",".join(_TOKEN.get(t) or str(t) for t in tokens)


def format_fates(fates: dict[int, list[int]]) -> str:
    """``{j: [0, 1, REPLACED, 1, ...]}`` -> ``"j:0,1,R,1,...;..."`` (neighbours in increasing order)."""
    return ";".join(f"{j}:{format_tokens(f)}" for j, f in sorted(fates.items()))


def parse_tokens(tokens: str) -> list[int]:
    """The inverse of :func:`format_tokens`; ValueError for text that is not one (a token that is
    not R, -, or the number of this or an earlier round; rounds used that do not increase, which
    would count a value twice)."""
    f = [REPLACED if t == "R" else NOT_RUN if t == "-" else int(t) if t.isdigit() else None
         for t in (tokens.split(",") if tokens else [])]  # "" is the empty list (L = 0)
    if any(t is None or t > l for l, t in enumerate(f)):  # noqa: E741
        raise ValueError(f"not a fate list: {tokens[:40]!r}")
    used = [t for t in f if t >= 0]
    if any(b <= a for a, b in zip(used, used[1:])):  # a value used twice, or an older one after a newer
        raise ValueError(f"not a fate list (the rounds used must increase): {tokens[:40]!r}")
    return f


def parse_fates(text: str) -> dict[int, list[int]]:
    """The inverse of :func:`format_fates`; ValueError for text that is not one (a link's tokens
    that :func:`parse_tokens` refuses, a neighbour listed twice)."""
    out: dict[int, list[int]] = {}
    for part in text.split(";") if text else []:
        j, sep, tokens = part.partition(":")
        if not sep or not j.isdigit():
            raise ValueError(f"not a fate list: {part[:40]!r}")
        if int(j) in out:
            raise ValueError(f"not a fate list (neighbour {j} twice): {text[:40]!r}")
        out[int(j)] = parse_tokens(tokens)
    return out


def effective_rounds(fates: dict[int, list[int]], rounds: int) -> int:
    """L_eff: of the ``rounds`` rounds run, those combined with every neighbour's value of that round."""
    return sum(1 for l in range(rounds) if all(f[l] == l for f in fates.values()))  # noqa: E741


def value_fates(tokens: list[int]) -> list[str]:
    """One link's fates by value: for the sender's value of each round, ``delivered`` (combined in
    its round), ``late`` (combined in a later one) or ``replaced`` (never combined: the receiver's
    own value stood in; lost, too late, or superseded). When every round ran, as many values are
    replaced as there are R tokens: each round combines one value of the sender or none, none twice."""
    used = {t: r for r, t in enumerate(tokens) if t >= 0}
    return ["replaced" if m not in used else "delivered" if used[m] == m else "late" for m in range(len(tokens))]


def fate_counts(fates: dict[int, list[int]]) -> dict[str, int]:
    """How the neighbour values of an epoch's rounds run fared: ``delivered`` in their round,
    ``late`` (a value used in a later round than its own), ``replaced`` (the own value stood in)."""
    tokens = [(l, t) for f in fates.values() for l, t in enumerate(f) if t != NOT_RUN]  # noqa: E741
    return {"delivered": sum(t == l for l, t in tokens), "late": sum(0 <= t < l for l, t in tokens),
            "replaced": sum(t == REPLACED for _, t in tokens)}


class Rounds:
    """The round state machine. ``on_done(now)`` is called when the last round of an epoch is
    combined and returns what to publish then (the heartbeat, and whatever comes next).
    ``slot`` (realtime): the length of one round's slot, seconds (``Run.slot``), and ``first`` that
    of the first slot (``Run.first_slot_length``; default: ``slot``); None in lockstep,
    where a round's deadline is ``round_timeout`` after its value went out."""

    def __init__(self, robot_id: int, L: int, rule: FusionRule, round_timeout: float, lockstep: bool,
                 stats: dict, presence: Presence, on_done: Callable[[float], Outgoing],
                 slot: float | None = None, first: float | None = None):
        self.id = robot_id
        self.L = L
        self.rule = rule
        self.round_timeout = round_timeout
        self.lockstep = lockstep
        self.slot = None if lockstep else slot
        self.first = slot if first is None else first  # realtime: the first slot's length (the measurements')
        self.stats = stats
        self.presence = presence  # teammates' liveliness tokens: .gone is not waited for
        self.on_done = on_done
        self.silent: set[int] = set()  # neighbours that missed a deadline (lockstep): not waited for
        # the epoch in progress
        self.k = -1  # last epoch started
        self.in_epoch = False
        self.l = 0
        self.value: tuple | None = None  # the consensus value of the round in progress (the rule's, flat)
        self.plan_ver = 0
        self.neigh: list[int] = []
        self.missing = 0
        self.deadline = float("inf")
        self.t0 = 0.0  # realtime: the epoch's stamp (its time on the target's clock)
        #: realtime and replay: neighbour -> the fate token of each round of this epoch
        self.fates: dict[int, list[int]] = {}
        #: realtime: neighbour -> its newest value of this epoch that came after its round was combined
        self._late: dict[int, Consensus] = {}
        self._used: dict[int, int] = {}  # realtime: neighbour -> the round of its newest value combined
        #: replay: the fates to follow this epoch (neighbour -> one token per round), or None, how
        #: many rounds the recorded run combined (the rest leave the value as it is), and the
        #: neighbours' values of this epoch's rounds so far ((j, round) -> message)
        self.script: dict[int, list[int]] | None = None
        self.script_rounds = 0
        self._history: dict[tuple[int, int], Consensus] = {}
        self._terms: list[tuple[int, float]] = []  # this epoch's nonzero (j, A_ij)
        self._links: list[tuple[int, str]] = []  # this epoch's (neighbour, key)
        self._buffer: dict[tuple[int, int], dict[int, Consensus]] = {}  # (epoch, round) -> sender -> message
        self._early: set[tuple[int, int]] = set()  # buffer slots filled before their epoch started
        #: lockstep: (epoch, round) -> sender -> plan version of its value that link emulation lost
        self._lost: dict[tuple[int, int], dict[int, int]] = {}

    @property
    def recording(self) -> bool:
        """Whether this epoch's fates are kept (realtime, and a replay of it)."""
        return self.slot is not None or self.script is not None

    def round_end(self, l: int) -> float:  # noqa: E741
        """Realtime: when round l's slot ends, t_k + first + (l + 1) * slot, on the target's clock."""
        return self.t0 + self.first + (l + 1) * self.slot

    def begin(self, k: int, plan_ver: int, neigh: list[int], terms: list[tuple[int, float]],
              links: list[tuple[int, str]], value: tuple, t0: float = 0.0,
              script: tuple[int, dict[int, list[int]]] | None = None) -> None:
        """Epoch k's rounds start from ``value``; buffered messages of earlier epochs are dropped.
        ``t0``: the epoch's stamp (realtime); ``script``: (rounds combined, fates) to follow (a replay)."""
        self.k = k
        self.plan_ver, self.neigh, self._terms, self._links, self.value = plan_ver, neigh, terms, links, value
        self.l = 0
        self.missing = 0
        self.in_epoch = True
        self.t0 = t0
        self.script_rounds, self.script = script if script is not None else (0, None)
        self.fates = {j: [NOT_RUN] * self.L for j in neigh} if self.recording else {}
        self._late.clear()
        self._used.clear()
        self._history.clear()
        for key in [key for key in self._buffer if key[0] < k]:
            self.stats["stale"] += len(self._buffer.pop(key))
            self._early.discard(key)
        for key in [key for key in self._lost if key[0] < k]:
            del self._lost[key]

    def end(self) -> None:
        self.in_epoch = False
        self.deadline = float("inf")

    def send(self, now: float) -> Outgoing:
        """The value of the round in progress, to every neighbour; the round's deadline: its slot's
        end (realtime: nothing goes out once it has passed), or round_timeout from now."""
        if self.slot is not None:
            self.deadline = self.round_end(self.l)
            if now >= self.deadline:
                self.stats["unsent"] += len(self._links)
                return []
        else:
            self.deadline = now + self.round_timeout
        pv, k, l, i, s, value = self.plan_ver, self.k, self.l, self.id, self.rule.s, self.value  # noqa: E741
        return [(key, Consensus(pv, k, l, i, j, s, value, now)) for j, key in self._links]

    def receive(self, msg: Consensus, now: float) -> Outgoing:
        """A neighbour's round-l value of epoch k."""
        if msg.receiver != self.id:
            self.stats["wrong_receiver"] += 1
            return []
        if not self.rule.fits(msg.s, msg.value):
            self.stats["wrong_rule"] += 1
            return []
        k, l, sender = msg.k, msg.l, msg.sender  # noqa: E741
        if k < self.k or (k == self.k and (l < self.l or not self.in_epoch)):
            if (self.slot is not None and k == self.k and self.in_epoch and sender in self.neigh
                    and msg.plan_ver == self.plan_ver):
                # realtime: its round was combined without it; it may stand in for a later one (the newest does)
                held = self._late.get(sender)
                if (held is None or held.l < l) and l > self._used.get(sender, -1):  # newer than any used
                    self._late[sender] = msg
                self.stats["late"] += 1
                return []
            self.stats["stale"] += 1
            return []
        self.silent.discard(sender)
        if k == self.k:
            if sender not in self.neigh:
                self.stats["non_neighbour"] += 1
                return []
            if msg.plan_ver != self.plan_ver:
                self.stats["wrong_plan"] += 1
                return []
        slot = (k, l)
        self._buffer.setdefault(slot, {})[sender] = msg
        if k == self.k:
            if l == self.l:
                return self.advance(now)
        else:
            self._early.add(slot)  # an epoch not started yet: checked against its plan when it starts
        return []

    def lost_value(self, msg: Consensus, now: float) -> Outgoing:
        """Lockstep: a neighbour's round-l value of epoch k was lost on its way (link emulation,
        :meth:`robot_agent.node.RobotNode.on_lost`): that round does not wait for it."""
        k, l, sender = msg.k, msg.l, msg.sender  # noqa: E741
        if (msg.receiver != self.id or k < self.k or (k == self.k and (l < self.l or not self.in_epoch))
                or self.slot is not None):
            return []
        self.silent.discard(sender)  # alive: its value was on its way
        self._lost.setdefault((k, l), {})[sender] = msg.plan_ver
        if k == self.k and l == self.l:
            return self.advance(now)
        return []

    def lost(self, j: int, now: float) -> Outgoing:
        """Teammate j's token vanished: if it is a neighbour, the round in progress stops waiting for it."""
        if self.in_epoch and j in self.neigh:
            return self.advance(now)
        return []

    def tick(self, now: float) -> Outgoing:
        if self.in_epoch and now >= self.deadline:
            return self.advance(now, force=True)
        return []

    def advance(self, now: float, force: bool = False) -> Outgoing:
        """Run every round whose neighbour values are all in (or whose deadline has passed:
        realtime, every round whose slot has ended)."""
        out: Outgoing = []
        while self.in_epoch:
            slot = (self.k, self.l)
            got = self._buffer.get(slot, {})
            if slot in self._early:
                # validate what was buffered before this epoch's plan was known
                self._early.discard(slot)
                for j in [j for j, m in got.items() if j not in self.neigh or m.plan_ver != self.plan_ver]:
                    self.stats["non_neighbour" if j not in self.neigh else "wrong_plan"] += 1
                    del got[j]
            # every message in got is from a neighbour of this epoch's plan: all in when as many
            lost = self._lost.get(slot)
            waiting = [] if len(got) == len(self.neigh) else [
                j for j in self.neigh if j not in got and j not in self.presence.gone and j not in self.silent
                and not (lost and lost.get(j) == self.plan_ver)]
            overdue = self.slot is not None and now >= self.deadline  # realtime: the slot has ended
            if waiting and not force and not overdue:
                break
            if force and self.lockstep:
                self.silent.update(waiting)  # a frozen neighbour: not waited for again until heard from
            force = False
            if self.script is None:
                self._combine(got)
            else:
                if self.l < self.script_rounds:
                    self._replay_combine(got)
                # else: a replay of an epoch cut short after script_rounds rounds: the value stays
                self._history.update({(j, self.l): m for j, m in got.items()})
            self._buffer.pop(slot, None)
            if lost is not None:
                del self._lost[slot]
            self.l += 1
            if self.l < self.L:
                out += self.send(now)
            else:
                out += self.on_done(now)
                break
        return out

    def _combine(self, got: dict[int, Consensus]) -> None:
        """Round l's step, eqs. (7)-(8) on the rule's value: each neighbour's round-l value, else
        (realtime) its newest late one, else the robot's own value stands in."""
        values: dict[int, tuple] = {}
        fates = self.fates
        for j in self.neigh:
            msg = got.get(j)
            late = self._late.pop(j, None) if self.slot is not None else None  # superseded when msg is in
            used = msg if msg is not None else late
            if used is not None:
                values[j] = used.value
                self._used[j] = used.l
            if fates:
                fates[j][self.l] = REPLACED if used is None else used.l
        self._step(values)

    def _replay_combine(self, got: dict[int, Consensus]) -> None:
        """Round l's step as the recorded run took it: each neighbour's value of the round its
        fate names (this one, an earlier one of this epoch), or none (replaced)."""
        values: dict[int, tuple] = {}
        for j in self.neigh:
            t = self.script[j][self.l]
            if t >= 0:
                msg = got.get(j) if t == self.l else self._history.get((j, t))
                if msg is None:  # the replay ran a round without the value the record says it combined
                    raise TrackingError(f"replay: robot {self.id}, epoch {self.k}, round {self.l}: the recorded "
                                        f"fate uses robot {j}'s round-{t} value, which this replay does not hold")
                values[j] = msg.value
            self.fates[j][self.l] = t if t >= 0 else REPLACED
        self._step(values)

    def _step(self, values: dict[int, tuple]) -> None:
        lost = len(self.neigh) - len(values)
        if lost:
            self.missing += lost
            self.stats["missing"] += lost
        self.value = self.rule.combine(self.id, self._terms, self.value, values)
