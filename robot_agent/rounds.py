"""One tracker's L consensus rounds of an epoch: send, buffer, check, wait, combine.

For l = 0 .. L-1: send the value of round l on the link to every neighbour, wait for every
neighbour's round-l value (or the round's deadline, when the robot's own value stands in: the
link's weight moves onto the diagonal, ``consensus.combine``), combine with the fusion rule.

Messages are tagged (plan version, epoch, round, sender). Ones that arrive early are buffered
(checked against their epoch's plan when it starts); stale ones, ones from a non-neighbour,
and ones for another plan version are dropped and counted. A neighbour whose liveliness token
has vanished is not waited for, nor (in lockstep) one that missed a deadline, until it is
heard from again.

Realtime: slotted rounds (issue 18)
-----------------------------------
The epoch's consensus has a time budget, ``run.consensus_budget`` of the period 1 / rate_hz
(default 0.8), split into L equal slots on the *target's epoch clock*: epoch k's measurement is
stamped t_k, the time the epoch was due, and round l's slot ends at t_k + (l + 1) * budget / L
(:meth:`Rounds.round_end`, a function of (t_k, l) only), the same instant on every robot. A round
is combined as soon as every neighbour's value of that round is in, and at the latest when its
slot ends; the next round's value goes out at once (none goes out for a round whose slot is
already over: nobody on time would use it). The last slot ends at t_k + budget, before t_{k+1}:
an epoch never runs into the next, whatever the delays. A robot that wakes up late (a loaded
machine) closes every round whose slot has ended, in order, with what it holds, before it starts
the next epoch; cutting an epoch short (``aborted_epochs``) is left to clocks that disagree.

**A value that misses its round is replaced, never used later.** A neighbour's round-l value
counts in round l only: if round l is combined without it, the robot's own value stands in (its
weight moves onto the diagonal, as for a lost message), and when it comes afterwards it is
dropped (``stale``, its fate marked late). So every round's step is the rule's convex
combination of round-l values, a message is counted in at most one round (its own), and a
replay needs one fate per value. The fates of an epoch (:func:`format_fates`), per neighbour and
round: ``D`` delivered in its round, ``R`` replaced (never seen in the epoch), ``L`` replaced and
it came late, ``-`` the round was not run (an epoch cut short). L_eff, the effective rounds of
an epoch, is the number of rounds combined with every neighbour's value (:func:`effective_rounds`).

Replay (:mod:`orchestration.fates`): ``script`` gives, for an epoch, the fates recorded in a
realtime run; the rounds then wait for every neighbour (lockstep) and combine exactly the values
whose fate was ``D``, so the in-memory engine recomputes the run's estimates.
"""

from __future__ import annotations

from collections.abc import Callable

from common.maths.rules import FusionRule
from common.transport.base import Outgoing, Presence
from common.wire.messages import Consensus

DELIVERED, REPLACED, LATE, NOT_RUN = "D", "R", "L", "-"


def format_fates(fates: dict[int, list[str]]) -> str:
    """``{j: ['D', 'R', ...]}`` -> ``"j:DR...;..."`` (neighbours in increasing order)."""
    return ";".join(f"{j}:{''.join(f)}" for j, f in sorted(fates.items()))


def parse_fates(text: str) -> dict[int, str]:
    """The inverse of :func:`format_fates`; ValueError for text that is not one."""
    out: dict[int, str] = {}
    for part in text.split(";") if text else []:
        j, sep, f = part.partition(":")
        if not sep or not j.isdigit() or not set(f) <= {DELIVERED, REPLACED, LATE, NOT_RUN}:
            raise ValueError(f"not a fate list: {part!r}")
        out[int(j)] = f
    return out


def effective_rounds(fates: dict[int, str], rounds: int) -> int:
    """L_eff: of the ``rounds`` rounds run, those combined with every neighbour's value."""
    return sum(1 for l in range(rounds) if all(f[l] == DELIVERED for f in fates.values()))  # noqa: E741


class Rounds:
    """The round state machine. ``on_done(now)`` is called when the last round of an epoch is
    combined and returns what to publish then (the heartbeat, and whatever comes next).
    ``slot`` (realtime): the length of one round's slot, seconds (``Run.slot``); None in lockstep,
    where a round's deadline is ``round_timeout`` after its value went out."""

    def __init__(self, robot_id: int, L: int, rule: FusionRule, round_timeout: float, lockstep: bool,
                 stats: dict, presence: Presence, on_done: Callable[[float], Outgoing],
                 slot: float | None = None):
        self.id = robot_id
        self.L = L
        self.rule = rule
        self.round_timeout = round_timeout
        self.lockstep = lockstep
        self.slot = None if lockstep else slot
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
        #: realtime and replay: neighbour -> the fate of its value in each round of this epoch
        self.fates: dict[int, list[str]] = {}
        #: replay: the fates to follow this epoch (neighbour -> one letter per round), or None,
        #: and how many rounds the recorded run combined (the rest leave the value as it is)
        self.script: dict[int, str] | None = None
        self.script_rounds = 0
        self._terms: list[tuple[int, float]] = []  # this epoch's nonzero (j, A_ij)
        self._links: list[tuple[int, str]] = []  # this epoch's (neighbour, key)
        self._buffer: dict[tuple[int, int], dict[int, Consensus]] = {}  # (epoch, round) -> sender -> message
        self._early: set[tuple[int, int]] = set()  # buffer slots filled before their epoch started

    @property
    def recording(self) -> bool:
        """Whether this epoch's fates are kept (realtime, and a replay of it)."""
        return self.slot is not None or self.script is not None

    def round_end(self, l: int) -> float:  # noqa: E741
        """Realtime: when round l's slot ends, t_k + (l + 1) * slot, on the target's clock."""
        return self.t0 + (l + 1) * self.slot

    def begin(self, k: int, plan_ver: int, neigh: list[int], terms: list[tuple[int, float]],
              links: list[tuple[int, str]], value: tuple, t0: float = 0.0,
              script: tuple[int, dict[int, str]] | None = None) -> None:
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
        for key in [key for key in self._buffer if key[0] < k]:
            self.stats["stale"] += len(self._buffer.pop(key))
            self._early.discard(key)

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
            self.stats["stale"] += 1
            f = self.fates.get(sender) if k == self.k and self.in_epoch else None
            if f is not None and l < len(f) and f[l] == REPLACED:
                f[l] = LATE  # its round was combined without it
                self.stats["late"] += 1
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
            waiting = [] if len(got) == len(self.neigh) else [
                j for j in self.neigh if j not in got and j not in self.presence.gone and j not in self.silent]
            overdue = self.slot is not None and now >= self.deadline  # realtime: the slot has ended
            if waiting and not force and not overdue:
                break
            if force and self.lockstep:
                self.silent.update(waiting)  # a frozen neighbour: not waited for again until heard from
            force = False
            if self.script is None or self.l < self.script_rounds:
                self._combine(got)
            # else: a replay of an epoch cut short after script_rounds rounds: the value stays
            self._buffer.pop(slot, None)
            self.l += 1
            if self.l < self.L:
                out += self.send(now)
            else:
                out += self.on_done(now)
                break
        return out

    def _combine(self, got: dict[int, Consensus]) -> None:
        """Round l's step, eqs. (7)-(8) on the rule's value; a neighbour not in ``got`` is replaced."""
        if self.script is not None:  # a replay: only the values the recorded run combined
            l = self.l  # noqa: E741
            got = {j: m for j, m in got.items() if self.script.get(j, "")[l:l + 1] == DELIVERED}
        lost = len(self.neigh) - len(got)
        if lost:
            self.missing += lost
            self.stats["missing"] += lost
        if self.recording:
            for j, f in self.fates.items():
                f[self.l] = DELIVERED if j in got else REPLACED
        self.value = self.rule.combine(self.id, self._terms, self.value, {j: m.value for j, m in got.items()})
