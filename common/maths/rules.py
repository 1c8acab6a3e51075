"""The fusion rules as objects: what a tracker puts into its consensus rounds and how it reads
its posterior out (the maths of both rules is in :mod:`common.maths.fusion`).

A rule gives the robot node all it needs, so the node never asks which rule it runs:

* :meth:`FusionRule.start`: from the prediction and the epoch's measurement, the round-0
  consensus value (flat, :class:`common.maths.consensus.Layout`), the heartbeat's Omega(0)
  (what ACCG/TCCG optimize with) and the estimate held until the rounds end;
* :meth:`FusionRule.combine`: one round (eqs. 7-8 on the whole value);
* :meth:`FusionRule.posterior`: (x, P) after the last round;
* :meth:`FusionRule.fits`: whether a neighbour's value was built by this rule, for this state
  size (the codec checks only that a message agrees with itself).

``paper``: the value is the local posterior's pair (Omega, q). ``hybrid`` (HCMCI): the prior
pair, the measurement pair and the sensed indicator, combined with the same weights.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import NamedTuple, Protocol

import numpy as np

from common.maths import consensus, fusion, kalman
from common.maths.consensus import MATRIX, VECTOR


class Start(NamedTuple):
    value: tuple  # the round-0 consensus value, flat
    omega0: np.ndarray  # (s, s) the heartbeat's Omega(0)
    x: np.ndarray  # the local estimate until the rounds end: posterior (paper) or prediction (hybrid)
    P: np.ndarray


class FusionRule(Protocol):
    name: str
    s: int
    layout: consensus.Layout

    def start(self, i: int, x: np.ndarray, P: np.ndarray, z: np.ndarray | None, R: np.ndarray) -> Start: ...

    def combine(self, i: int, terms: list[tuple[int, float]], own: tuple, received: Mapping[int, tuple]) -> tuple: ...

    def posterior(self, value: tuple) -> tuple[np.ndarray, np.ndarray]: ...

    def information(self, value: tuple) -> tuple[np.ndarray, np.ndarray]: ...

    def fits(self, s: int, value: tuple) -> bool: ...


class _Rule:
    name = ""

    def __init__(self, s: int, H: np.ndarray, layout: consensus.Layout):
        self.s = s
        self.H = H
        self.layout = layout
        self.size = layout.size

    def combine(self, i: int, terms: list[tuple[int, float]], own: tuple, received: Mapping[int, tuple]) -> tuple:
        """Eqs. (7)-(8) on every quantity of the value, with the same weights."""
        return consensus.combine(i, terms, own, received, self.layout)

    def information(self, value: tuple) -> tuple[np.ndarray, np.ndarray]:
        """The pair (Omega, q) a value starts with (the prior pair under the hybrid rule)."""
        arrays = self.layout.arrays(value)
        return arrays[0], arrays[1]

    def fits(self, s: int, value: tuple) -> bool:
        return s == self.s and len(value) == self.size


class PaperRule(_Rule):
    """Consensus on information (Section III.A): round 0 holds the local posterior, eqs. (4)-(6)."""

    name = fusion.PAPER

    def __init__(self, s: int, H: np.ndarray):
        super().__init__(s, H, consensus.Layout((MATRIX, s), (VECTOR, s)))

    def start(self, i: int, x: np.ndarray, P: np.ndarray, z: np.ndarray | None, R: np.ndarray) -> Start:
        if z is not None:
            x, P = kalman.update(x, P, z, self.H, R)  # eqs. (4)-(6): local innovation
        omega, q = kalman.to_information(x, P)
        return Start(self.layout.flat(omega, q), omega, x, P)

    def posterior(self, value: tuple) -> tuple[np.ndarray, np.ndarray]:
        return kalman.from_information(*self.layout.arrays(value))


class HybridRule(_Rule):
    """HCMCI (Battistelli et al. 2015): consensus on the prior information and, separately, on
    the new measurement information and the sensed indicator; w_i by ``scale``
    (:func:`common.maths.fusion.measurement_scale`)."""

    name = fusion.HYBRID

    def __init__(self, s: int, n: int, H: np.ndarray, scale: str = fusion.DEFAULT_SCALE):
        super().__init__(s, H, consensus.Layout((MATRIX, s), (VECTOR, s), (MATRIX, s), (VECTOR, s), (VECTOR, n)))
        self.n = n
        self.scale = scale

    def start(self, i: int, x: np.ndarray, P: np.ndarray, z: np.ndarray | None, R: np.ndarray) -> Start:
        omega, q = kalman.to_information(x, P)
        d_omega, d_q = fusion.measurement_information(z, self.H, R, len(x))
        indicator = fusion.sensed_indicator(i, self.n, z is not None)
        omega0 = fusion.design_information(omega, d_omega, float(self.n))
        return Start(self.layout.flat(omega, q, d_omega, d_q, indicator), omega0, x, P)

    def posterior(self, value: tuple) -> tuple[np.ndarray, np.ndarray]:
        """Omega = Omega^p(L) + w dOmega(L), q likewise (HCMCI read-out)."""
        omega, q, d_omega, d_q, indicator = self.layout.arrays(value)
        w = fusion.measurement_scale(self.scale, self.n, indicator)
        return kalman.from_information(*fusion.hybrid_posterior((omega, q), (d_omega, d_q), w))


def for_team(rule: str, s: int, n: int, H: np.ndarray, scale: str = fusion.DEFAULT_SCALE) -> FusionRule:
    """The rule named ``rule`` (``team.fusion``) for state size s, a team of n and sensing matrix H."""
    if rule == fusion.PAPER:
        return PaperRule(s, H)
    if rule == fusion.HYBRID:
        return HybridRule(s, n, H, scale)
    raise ValueError(f"unknown fusion rule {rule!r}; use one of {', '.join(fusion.RULES)}")
