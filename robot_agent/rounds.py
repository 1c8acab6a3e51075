"""One tracker's L consensus rounds of an epoch: send, buffer, check, wait, combine.

For l = 0 .. L-1: send the value of round l on the link to every neighbour, wait for every
neighbour's round-l value (or the round's deadline, when the robot's own value stands in: the
link's weight moves onto the diagonal, ``consensus.combine``), combine with the fusion rule.

Messages are tagged (plan version, epoch, round, sender). Ones that arrive early are buffered
(checked against their epoch's plan when it starts); stale ones, ones from a non-neighbour,
and ones for another plan version are dropped and counted. A neighbour whose liveliness token
has vanished is not waited for, nor (in lockstep) one that missed a deadline, until it is
heard from again.
"""

from __future__ import annotations

from collections.abc import Callable

from common.maths.rules import FusionRule
from common.transport.base import Outgoing, Presence
from common.wire.messages import Consensus


class Rounds:
    """The round state machine. ``on_done(now)`` is called when the last round of an epoch is
    combined and returns what to publish then (the heartbeat, and whatever comes next)."""

    def __init__(self, robot_id: int, L: int, rule: FusionRule, round_timeout: float, lockstep: bool,
                 stats: dict, presence: Presence, on_done: Callable[[float], Outgoing]):
        self.id = robot_id
        self.L = L
        self.rule = rule
        self.round_timeout = round_timeout
        self.lockstep = lockstep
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
        self._terms: list[tuple[int, float]] = []  # this epoch's nonzero (j, A_ij)
        self._links: list[tuple[int, str]] = []  # this epoch's (neighbour, key)
        self._buffer: dict[tuple[int, int], dict[int, Consensus]] = {}  # (epoch, round) -> sender -> message
        self._early: set[tuple[int, int]] = set()  # buffer slots filled before their epoch started

    def begin(self, k: int, plan_ver: int, neigh: list[int], terms: list[tuple[int, float]],
              links: list[tuple[int, str]], value: tuple) -> None:
        """Epoch k's rounds start from ``value``; buffered messages of earlier epochs are dropped."""
        self.k = k
        self.plan_ver, self.neigh, self._terms, self._links, self.value = plan_ver, neigh, terms, links, value
        self.l = 0
        self.missing = 0
        self.in_epoch = True
        for key in [key for key in self._buffer if key[0] < k]:
            self.stats["stale"] += len(self._buffer.pop(key))
            self._early.discard(key)

    def end(self) -> None:
        self.in_epoch = False
        self.deadline = float("inf")

    def send(self, now: float) -> Outgoing:
        """The value of the round in progress, to every neighbour; the round's deadline from now."""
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
        """Run every round whose neighbour values are all in (or whose deadline has passed)."""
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
            if waiting and not force:
                break
            if force and self.lockstep:
                self.silent.update(waiting)  # a frozen neighbour: not waited for again until heard from
            lost = len(self.neigh) - len(got)
            if lost:
                self.missing += lost
                self.stats["missing"] += lost
            force = False
            # eqs. (7)-(8) on the rule's value
            self.value = self.rule.combine(self.id, self._terms, self.value, {j: m.value for j, m in got.items()})
            self._buffer.pop(slot, None)
            self.l += 1
            if self.l < self.L:
                out += self.send(now)
            else:
                out += self.on_done(now)
                break
        return out
