"""Per-link delay and loss, applied by the receiving robot in the application (no netem here).

A :class:`LinkEmulator` belongs to one receiver. For every consensus message that arrives on a
link it decides, with its own seeded generator, whether the message is lost and otherwise how
long to hold it: ``delay + U(-jitter, +jitter)`` milliseconds after arrival (never negative).
Other messages pass untouched. Pure: no transport, no clock.

Link specs on the command line: ``I-J=DELAY_MS[,JITTER_MS[,LOSS]]`` sets the undirected link
between robots I and J (both directions); links not named use the scenario's ``[link]`` table.
"""

from __future__ import annotations

from collections.abc import Iterable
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
        if not 1 <= len(nums) <= 3 or i == j or min(i, j) < 0:
            raise ValueError
        spec = Link(*nums)
    except (ValueError, TypeError):
        raise ValueError(f"link spec {text!r}: expected I-J=DELAY_MS[,JITTER_MS[,LOSS]]") from None
    try:
        spec.validate()  # a ConfigError names link.delay_ms, link.jitter_ms or link.loss
    except ValueError as exc:
        raise ValueError(f"link spec {text!r}: {exc}") from None
    if n is not None and max(i, j) >= n:
        raise ValueError(f"link spec {text!r}: robot {max(i, j)} is not in the team (labels 0-{n - 1})")
    return (min(i, j), max(i, j)), spec


class LinkEmulator:
    """The receiving side of every link into robot ``receiver``."""

    def __init__(self, receiver: int, default: Link, per_link: dict[tuple[int, int], Link] | None = None,
                 rng: np.random.Generator | None = None):
        self.receiver = receiver
        self.default = default
        self.per_link = dict(per_link or {})
        self.rng = rng if rng is not None else np.random.default_rng(0)
        self.lost = 0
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
    def for_robot(cls, scenario: Scenario, robot: int, specs: Iterable[str] = ()) -> LinkEmulator | None:
        """The emulator of robot ``robot`` (None when every link is perfect)."""
        default = scenario.link
        per_link = dict(parse_link_spec(s, scenario.team.n) for s in specs)
        if not default.active and not any(s.active for s in per_link.values()):
            return None
        # one generator per receiver, spawned from the scenario's "links" stream
        rng = randomness.stream(scenario.run.seed, "links").spawn(scenario.team.n)[robot]
        return cls(robot, default, per_link, rng)

    def spec(self, sender: int) -> Link:
        return self.per_link.get((min(sender, self.receiver), max(sender, self.receiver)), self.default)

    def decide(self, key: str, msg: Any) -> float | None:
        """Seconds to hold ``msg`` (0: deliver now), or None to lose it."""
        if type(msg) is not Consensus:
            return 0.0
        if msg.sender in self.blocked:
            self.lost += 1
            return None
        spec = self.spec(msg.sender)
        if spec.loss > 0 and self.rng.random() < spec.loss:
            self.lost += 1
            return None
        delay = spec.delay_ms
        if spec.jitter_ms > 0:
            delay += self.rng.uniform(-spec.jitter_ms, spec.jitter_ms)
        delay += self.fault_delay.get(msg.sender, 0.0)
        if delay <= 0:
            return 0.0
        self.delayed += 1
        return delay / 1000.0
