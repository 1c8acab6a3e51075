"""Per-link delay and loss, applied by the receiving robot in the application (no netem here).

A :class:`LinkEmulator` belongs to one receiver. For every consensus message that arrives on a
link it decides, with that directed link's own seeded generator, whether the message is lost and
otherwise how long to hold it: ``delay + U(-jitter, +jitter)`` milliseconds after arrival (never
negative). Other messages pass untouched. Pure: no transport, no clock. One generator per link,
so the n-th message on a link meets the same draws whatever the other links carry and in
whichever order their messages arrive: a lockstep run with loss is the same run every time.

Loss has two independent parts; a message is delivered only if neither drops it:

* the link's own loss: Bernoulli (``link.loss`` per message) or, with ``link.loss_model =
  "gilbert_elliott"``, a :class:`GilbertElliott` chain per directed link, stepped once per
  message on that link (bursts of loss: long-run rate ``pi_B k_bad + pi_G k_good``,
  ``pi_B = p / (p + r)``; mean stay in Bad ``1 / r`` messages);
* with ``link.distance_model = "smooth"``, the distance d between the two robots at the epoch in
  progress (:func:`distance_loss`: 0 up to ``formation.d_mc``, then ``1 - exp(-((d - d_mc) /
  distance_scale)**2)``). The receiver knows d from its dead-reckoned team (the robot shell
  passes ``robot_agent.motion.TeamMotion.distance``), so link quality follows the robots as they
  move and the formation the base station synthesizes shapes the network the team gets.

Link specs on the command line: ``I-J=DELAY_MS[,JITTER_MS[,LOSS]]`` sets the undirected link
between robots I and J (both directions): its delay, jitter and Bernoulli loss (the scenario's
Gilbert-Elliott chain does not apply to a named link; the distance model applies to every link).
Links not named use the scenario's ``[link]`` table; a link named twice is refused.

A new loss model: its name in ``common.scenario.sections.LOSS_MODELS`` (the scenario's check of
``link.loss_model`` and the ``--loss-model`` choices), its fields and their checks in
``sections.Link`` (and in ``Link.active``, or a link with only that loss is taken for perfect and
gets no emulator), and its draw in :meth:`LinkEmulator._lost`, which takes every model that is not
the chain for Bernoulli; a new distance model likewise (``DISTANCE_MODELS``, :meth:`LinkEmulator.loss_at`).
Keep the draws per message fixed in number, whatever the outcome (see ``_lost``).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterable
from typing import Any

import numpy as np

from common.maths import randomness
from common.scenario.config import Link, Scenario
from common.wire.messages import Consensus


def parse_link_spec(text: str, n: int | None = None) -> tuple[tuple[int, int], Link]:
    """``"0-1=20,5,0.05"`` -> ((0, 1), Link(20, 5, 0.05)), checked as the scenario's ``[link]`` is;
    with ``n``, both robots must be labels of a team of n."""
    try:
        pair, _, values = text.partition("=")
        i, j = (int(v) for v in pair.split("-"))
        nums = [float(v) for v in values.split(",")] if values else []
        if not 1 <= len(nums) <= 3 or min(i, j) < 0:
            raise ValueError
        spec = Link(*nums)
    except (ValueError, TypeError):
        raise ValueError(f"link spec {text!r}: expected I-J=DELAY_MS[,JITTER_MS[,LOSS]]") from None
    if i == j:
        raise ValueError(f"link spec {text!r}: a link joins two robots; {i}-{j} names one")
    try:
        spec.validate()  # a ConfigError names link.delay_ms, link.jitter_ms or link.loss
    except ValueError as exc:
        raise ValueError(f"link spec {text!r}: {exc}") from None
    if n is not None and max(i, j) >= n:
        raise ValueError(f"link spec {text!r}: robot {max(i, j)} is not in the team (labels 0-{n - 1})")
    return (min(i, j), max(i, j)), spec


def parse_link_specs(specs: Iterable[str], n: int | None = None) -> dict[tuple[int, int], Link]:
    """Every ``--link`` spec (:func:`parse_link_spec`), by link; a link named twice (``0-1=5`` and
    ``1-0=50``: one undirected link) is a ValueError naming both, not the last one silently kept."""
    out: dict[tuple[int, int], Link] = {}
    given: dict[tuple[int, int], str] = {}
    for text in specs:
        pair, spec = parse_link_spec(text, n)
        if pair in given:
            raise ValueError(f"link spec {text!r}: link {pair[0]}-{pair[1]} is already set by {given[pair]!r} "
                             "(a link is both directions); give each link once")
        out[pair], given[pair] = spec, text
    return out


def distance_loss(d: float, d_mc: float, scale: float) -> float:
    """Loss probability of a link of length ``d`` metres: 0 for ``d <= d_mc`` (in radio range), then
    ``1 - exp(-((d - d_mc) / scale)**2)``: smooth at d_mc (value and slope 0), 63 % at
    ``d_mc + scale``, 98 % at ``d_mc + 2 scale``. A soft version of ``formation.refuse_long_links``."""
    if d <= d_mc:
        return 0.0
    return 1.0 - math.exp(-(((d - d_mc) / scale) ** 2))


class GilbertElliott:
    """The two-state (Good, Bad) bursty loss chain of one directed link, stepped once per message.

    A step loses the message with probability ``k_good`` or ``k_bad`` (the current state's), then
    moves Good -> Bad with probability ``p`` or Bad -> Good with probability ``r``. Starts in Good.
    Two uniform draws per step, always, so the sequence of draws does not depend on the outcome."""

    def __init__(self, p: float, r: float, k_good: float = 0.0, k_bad: float = 1.0, bad: bool = False):
        self.p, self.r, self.k_good, self.k_bad = float(p), float(r), float(k_good), float(k_bad)
        self.bad = bad

    @classmethod
    def of(cls, spec: Link) -> GilbertElliott:
        return cls(spec.ge_p, spec.ge_r, spec.ge_loss_good, spec.ge_loss_bad)

    def step(self, rng: np.random.Generator) -> bool:
        """One message: whether it is lost."""
        u_loss, u_move = rng.random(2)
        lost = bool(u_loss < (self.k_bad if self.bad else self.k_good))
        self.bad = bool(u_move >= self.r) if self.bad else bool(u_move < self.p)
        return lost


class LinkEmulator:
    """The receiving side of every link into robot ``receiver``.

    ``distance(j, k)``: metres between sender j and this receiver at epoch k (None: now), read by the distance model
    (``link.distance_model``); without it (None) that model drops nothing. ``d_mc``: where the
    distance model's loss starts (``formation.d_mc``)."""

    def __init__(self, receiver: int, default: Link, per_link: dict[tuple[int, int], Link] | None = None,
                 rng: np.random.Generator | None = None, d_mc: float = 10.0,
                 distance: Callable[[int, int | None], float] | None = None):
        self.receiver = receiver
        self.default = default
        self.per_link = dict(per_link or {})
        # each link's generator is seeded with (this, sender); ``rng`` (the receiver's) gives this
        self._seed = int((rng if rng is not None else np.random.default_rng(0)).integers(2**63))
        self._rngs: dict[int, np.random.Generator] = {}  # sender -> the generator of its link
        self.d_mc = float(d_mc)
        self.distance = distance
        self.chains: dict[int, GilbertElliott] = {}  # sender -> the chain of link sender -> receiver
        self.lost = 0
        self.lost_to_distance = 0  # of those, lost to distance alone (the link's own loss let them through)
        self.delayed = 0
        self.blocked: set[int] = set()  # senders whose links are cut by a fault (every message lost)
        self.fault_delay: dict[int, float] = {}  # sender -> extra delay (ms) set by a fault

    def apply_fault(self, mode: str, pairs, delay_ms: float = 0.0) -> None:
        """A link fault (``orchestration.faults``): 'drop', 'delay' or 'restore' the links in ``pairs``
        that end at this receiver."""
        for i, j in pairs:
            if self.receiver not in (i, j) or i == j:
                continue
            other = j if i == self.receiver else i
            if mode == "drop":
                self.blocked.add(other)
            elif mode == "delay":
                self.fault_delay[other] = float(delay_ms)
            elif mode == "restore":
                self.blocked.discard(other)
                self.fault_delay.pop(other, None)
            else:
                raise ValueError(f"link fault mode {mode!r}: expected drop, delay or restore")

    @classmethod
    def for_robot(cls, scenario: Scenario, robot: int, specs: Iterable[str] = (),
                  distance: Callable[[int, int | None], float] | None = None) -> LinkEmulator | None:
        """The emulator of robot ``robot`` (None when every link is perfect); ``distance`` as in the class."""
        default = scenario.link
        per_link = parse_link_specs(specs, scenario.team.n)
        if not default.active and not any(s.active for s in per_link.values()):
            return None
        # one generator per receiver, spawned from the scenario's "links" stream (each link's from it)
        rng = randomness.stream(scenario.run.seed, "links").spawn(scenario.team.n)[robot]
        return cls(robot, default, per_link, rng, d_mc=scenario.formation.d_mc, distance=distance)

    def spec(self, sender: int) -> Link:
        return self.per_link.get((min(sender, self.receiver), max(sender, self.receiver)), self.default)

    def loss_at(self, sender: int, k: int | None = None) -> float:
        """The distance model's loss probability on the link from ``sender`` at epoch ``k`` (default:
        now; 0 when the model is off)."""
        if self.default.distance_model == "none" or self.distance is None:
            return 0.0
        return distance_loss(self.distance(sender, k), self.d_mc, self.default.distance_scale)

    def link_rng(self, sender: int) -> np.random.Generator:
        """The generator of the link from ``sender`` (made the first time it is needed)."""
        rng = self._rngs.get(sender)
        if rng is None:
            rng = self._rngs[sender] = np.random.default_rng((self._seed, sender))
        return rng

    def _lost(self, sender: int, spec: Link, rng: np.random.Generator, k: int | None = None) -> bool:
        if spec.bursty:
            chain = self.chains.get(sender)
            if chain is None:
                chain = self.chains[sender] = GilbertElliott.of(spec)
            lost = chain.step(rng)
        else:
            lost = spec.loss > 0 and rng.random() < spec.loss
        # independent of the link's own loss; drawn whether or not q > 0, so that the link's
        # later draws do not depend on its distances (a dead-reckoned guess for an early value)
        if self.default.distance_model != "none" and self.distance is not None and (
                rng.random() < self.loss_at(sender, k) and not lost):
            self.lost_to_distance += 1
            lost = True
        return lost

    def decide(self, key: str, msg: Any) -> float | None:
        """Seconds to hold ``msg`` (0: deliver now), or None to lose it."""
        if type(msg) is not Consensus:
            return 0.0
        if msg.sender in self.blocked:
            self.lost += 1
            return None
        spec = self.spec(msg.sender)
        rng = self.link_rng(msg.sender)
        lost = self._lost(msg.sender, spec, rng, msg.k)
        # the jitter is drawn for a lost message too: a link's n-th message meets the same draws
        # whether or not an earlier one was lost (to the distance model's guess, say)
        jitter = rng.uniform(-spec.jitter_ms, spec.jitter_ms) if spec.jitter_ms > 0 else 0.0
        if lost:
            self.lost += 1
            return None
        delay = spec.delay_ms + jitter
        delay += self.fault_delay.get(msg.sender, 0.0)
        if delay <= 0:
            return 0.0
        self.delayed += 1
        return delay / 1000.0
