"""A tracker's filter: its estimate, the prediction, and the fusion rule's round 0 and read-out.

Predict (eqs. 2-3, G at its own heading estimate; with ``target.model = "ekf"`` the covariance
with the Jacobian of the Dubins step at its estimate, :mod:`common.maths.dynamics`); the rule
(:mod:`common.maths.rules`) then makes the round-0 consensus value from the prediction and the
measurement, and after the rounds reads the posterior out of the last value (and of the estimate
held through the rounds, which the authors' rule needs).
"""

from __future__ import annotations

import numpy as np

from common.errors import TrackingError
from common.maths import dynamics
from common.maths.rules import FusionRule, Start
from common.scenario.config import Scenario


class TrackerFilter:
    def __init__(self, scenario: Scenario, rule: FusionRule):
        self.rule = rule
        self.x = np.array(scenario.prior.x0, dtype=float)
        self.P = scenario.prior.P0_matrix.copy()
        self.Q = scenario.target.Q_matrix
        self.u = scenario.target.u
        self.model = scenario.target.model  # the prediction's covariance model: paper | ekf
        self.dt = scenario.time.dt

    def start(self, i: int, z: np.ndarray | None, R: np.ndarray, steps: int = 1) -> Start:
        """Epoch start of tracker i: predict, then the rule's round 0 with measurement z (None: not
        sensed). ``steps``: the epochs since its last posterior; more than one when it missed
        epochs (frozen, its measurements lost), each a prediction without a measurement."""
        x, P = self.x, self.P
        for _ in range(steps):
            x, P = dynamics.predict(x, P, self.u, self.dt, self.Q, self.model)
        start = self.rule.start(i, x, P, z, R)
        if not self.rule.fits(self.rule.s, start.value):
            # a rule's own bug: its neighbours would drop every value (``wrong_rule``), and a
            # lockstep round in memory, where no deadline ends it, would wait for them for ever
            raise TrackingError(f"fusion rule {self.rule.name!r}: its round-0 value has {len(start.value)} "
                                f"entries, its layout {self.rule.layout.size} (common.maths.rules)")
        self.x, self.P = start.x, start.P
        return start

    def finish(self, value: tuple) -> None:
        """The posterior from the last round's value."""
        self.x, self.P = self.rule.posterior(value, (self.x, self.P))
