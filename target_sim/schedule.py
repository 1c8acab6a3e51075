"""Deterioration schedules: which robot's sensor deteriorates at which epoch."""

from __future__ import annotations

import numpy as np

from common.config import Scenario


def deterioration_schedule(scenario: Scenario, rng: np.random.Generator) -> list[tuple[int, int]]:
    """Sorted (epoch, robot) events.

    ``random``: a random robot every f epochs; ``same``: the configured robot every f epochs
    (the paper's worst case); ``list``: the explicit events; ``none``: no event.
    Epochs start at ``first`` (or f when ``first`` is 0) and stay below T.
    """
    det = scenario.deterioration
    n, T = scenario.team.n, scenario.time.T
    if det.mode == "none":
        return []
    if det.mode == "list":
        return sorted((int(k), int(r)) for k, r in det.events)
    epochs = range(det.first or det.every, T, det.every)
    if det.mode == "same":
        return [(k, det.robot) for k in epochs]
    return [(k, int(rng.integers(n))) for k in epochs]
