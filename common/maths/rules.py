"""The fusion rules as objects: what a tracker puts into its consensus rounds and how it reads
its posterior out (the maths of both rules is in :mod:`common.maths.fusion`).

A rule gives the robot node all it needs, so the node never asks which rule it runs:

* :meth:`FusionRule.start`: from the prediction and the epoch's measurement, the round-0
  consensus value (flat, :class:`common.maths.consensus.Layout`), the heartbeat's Omega(0)
  (what ACCG/TCCG optimize with) and the estimate held until the rounds end;
* :meth:`FusionRule.terms`: the coefficients of its round from the active plan's weights row;
* :meth:`FusionRule.combine`: one round (eqs. 7-8 on the whole value);
* :meth:`FusionRule.posterior`: (x, P) after the last round (from the value, and the estimate
  ``Start`` held when the rule needs it);
* :meth:`FusionRule.fits`: whether a neighbour's value was built by this rule, for this state
  size (the codec checks only that a message agrees with itself);
* :meth:`FusionRule.information`: the pair (Omega, q) a value holds (``RobotNode.information``).

A new rule: a class here (``_Rule`` gives ``terms``, ``combine``, ``information`` and ``fits`` for a
rule whose rounds are eqs. 7-8 on its whole value), its name in :func:`for_team`, and in the
scenario's check of ``team.fusion`` (``common.scenario.sections.Team``); the study's ``--fusion``
choices are ``orchestration.study``'s. A round-0 value that does not fit the rule's own layout is
a ``TrackingError`` naming the rule (``robot_agent.filter``).

``paper``: the value is the local posterior's pair (Omega, q). ``hybrid`` (HCMCI): the prior
pair, the measurement pair and the sensed indicator, combined with the same weights.
``authors``: what the authors' code does (:class:`AuthorsRule`), to reproduce their numbers;
never the default, and not the paper's method.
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

    def terms(self, i: int, weights_row: np.ndarray, reconfigured: bool) -> list[tuple[int, float]]: ...

    def combine(self, i: int, terms: list[tuple[int, float]], own: tuple, received: Mapping[int, tuple]) -> tuple: ...

    def posterior(self, value: tuple, held: tuple | None = None) -> tuple[np.ndarray, np.ndarray]: ...

    def information(self, value: tuple) -> tuple[np.ndarray, np.ndarray]: ...

    def fits(self, s: int, value: tuple) -> bool: ...


class _Rule:
    name = ""

    def __init__(self, s: int, H: np.ndarray, layout: consensus.Layout):
        self.s = s
        self.H = H
        self.layout = layout
        self.size = layout.size

    def terms(self, i: int, weights_row: np.ndarray, reconfigured: bool) -> list[tuple[int, float]]:
        """The nonzero (j, A_ij) of row i, whatever plan it comes from (``reconfigured``: not the initial one)."""
        return consensus.weight_terms(weights_row)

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

    def posterior(self, value: tuple, held: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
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

    def posterior(self, value: tuple, held: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Omega = Omega^p(L) + w dOmega(L), q likewise (HCMCI read-out)."""
        omega, q, d_omega, d_q, indicator = self.layout.arrays(value)
        w = fusion.measurement_scale(self.scale, self.n, indicator)
        return kalman.from_information(*fusion.hybrid_posterior((omega, q), (d_omega, d_q), w))


class AuthorsRule(_Rule):
    """The authors' implementation (``team.fusion = "authors"``), to reproduce their published
    numbers; never the default, and no evidence about the paper's method. What it does, where the
    paper's rule does otherwise:

    * round 0 is the measurement information alone, Omega_i(0) = H^T R^-1 H, q_i(0) = H^T R^-1 z_i
      with **R = I** whatever the sensor's R (zeros when not sensing; the heartbeat's trace_R still
      reports the real R, so the base station still sees deteriorations);
    * each round is their in-place sum with own weight 1 (:func:`common.maths.fusion.authors_terms`):
      Omega_i(l+1) = Omega_i(l) + sum_{j in N_i} A_ij Omega_j(l) + s A_ii Omega_i(l), q likewise,
      s = 1 once the active plan is a reconfiguration (their rebuilt graph has self-loops), else 0;
      ``self_loop`` (``team.authors_self_loop``, an ablation) sets s = 0 (``never``) or s = 1
      (``always``) whatever the plans instead;
    * the read-out adds the team-size-scaled prediction after the rounds and divides by n
      (:func:`common.maths.fusion.authors_posterior`): P = (P_pred^-1 + n Omega_i(L))^-1.

    The heartbeat's Omega(0) (what ACCG/TCCG optimize) is P_pred^-1 + n H^T H, the information the
    read-out would give with no round (positive definite, as TCCG needs).

    Differences from their code, on purpose: their rounds update the robots one after another in
    label order on shared arrays (numpy's in-place ``+=`` on the neighbours' own arrays), so a
    robot sums the values its lower-labelled neighbours already have *after* this round, and its
    self-loop term is A_ii times its partial sum; a team of robots that exchange round-l values
    cannot do that, so this is the synchronous form above. A neighbour whose value is missing at
    a deadline adds nothing (their code never loses one). A robot that senses nothing adds zeros
    (theirs reuses its previous measurement). Their unknown-input estimation in the read-out is
    left out (:func:`common.maths.fusion.authors_posterior`).
    """

    name = fusion.AUTHORS

    def __init__(self, s: int, n: int, H: np.ndarray, self_loop: str = fusion.SELF_LOOPS[0]):
        super().__init__(s, H, consensus.Layout((MATRIX, s), (VECTOR, s)))
        if self_loop not in fusion.SELF_LOOPS:
            raise ValueError(f"unknown self_loop {self_loop!r}; use one of {', '.join(fusion.SELF_LOOPS)}")
        self.n = n
        self.self_loop = self_loop
        self.R_filter = np.eye(H.shape[0])  # the R their filter uses, whatever the sensor's

    def start(self, i: int, x: np.ndarray, P: np.ndarray, z: np.ndarray | None, R: np.ndarray) -> Start:
        d_omega, d_q = fusion.measurement_information(z, self.H, self.R_filter, self.s)
        omega0 = fusion.design_information(kalman.to_information(x, P)[0], d_omega, float(self.n))
        return Start(self.layout.flat(d_omega, d_q), omega0, x, P)

    def terms(self, i: int, weights_row: np.ndarray, reconfigured: bool) -> list[tuple[int, float]]:
        loop = {"never": False, "always": True}.get(self.self_loop, reconfigured)
        return fusion.authors_terms(i, weights_row, loop)

    def combine(self, i: int, terms: list[tuple[int, float]], own: tuple, received: Mapping[int, tuple]) -> tuple:
        """One in-place sum; a neighbour with no value (lost, late) adds nothing."""
        present = [(j, a) for j, a in terms if j == i or j in received]
        return consensus.combine(i, present, own, received, self.layout)

    def posterior(self, value: tuple, held: tuple | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``held`` is the prediction (x, P) the filter held through the rounds (Start.x, Start.P)."""
        if held is None:
            raise ValueError("the authors' read-out needs the prediction the rounds started from")
        omega, q = self.layout.arrays(value)
        return fusion.authors_posterior(held[0], held[1], omega, q, self.n)


def for_team(rule: str, s: int, n: int, H: np.ndarray, scale: str = fusion.DEFAULT_SCALE,
             self_loop: str = fusion.SELF_LOOPS[0]) -> FusionRule:
    """The rule named ``rule`` (``team.fusion``) for state size s, a team of n and sensing matrix H
    (``scale``: the hybrid rule's ``team.measurement_scale``; ``self_loop``: the authors' rule's
    ``team.authors_self_loop``)."""
    if rule == fusion.PAPER:
        return PaperRule(s, H)
    if rule == fusion.HYBRID:
        return HybridRule(s, n, H, scale)
    if rule == fusion.AUTHORS:
        return AuthorsRule(s, n, H, self_loop)
    raise ValueError(f"unknown fusion rule {rule!r}; use one of {', '.join(fusion.RULES + (fusion.AUTHORS,))}")
