"""Deterioration schedules: which robot's sensor deteriorates at which epoch.

The schedule is generated as the run goes (:func:`deterioration_events` is an iterator), so its
memory does not grow with T: a scenario of T = 10^12 epochs starts as fast as one of 300. It
draws exactly what the eager list of earlier versions drew (one ``rng.integers(n)`` per event of
mode ``random``, in epoch order), so runs and their databases are unchanged.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from common.scenario.config import Scenario


def deterioration_events(scenario: Scenario, rng: np.random.Generator) -> Iterator[tuple[int, int]]:
    """(epoch, robot) events in epoch order, drawn lazily.

    ``random``: a random robot every f epochs; ``same``: the configured robot every f epochs
    (the paper's worst case); ``list``: the explicit events; ``none``: no event.
    Epochs start at ``first`` (or f when ``first`` is 0) and stay below T.
    """
    det = scenario.deterioration
    n, T = scenario.team.n, scenario.time.T
    if det.mode == "none":
        return
    if det.mode == "list":  # as many as the scenario file lists: already in memory
        yield from sorted((int(k), int(r)) for k, r in det.events)
        return
    for k in range(det.first or det.every, T, det.every):  # a range is O(1) whatever T
        yield (k, det.robot) if det.mode == "same" else (k, int(rng.integers(n)))


def deterioration_schedule(scenario: Scenario, rng: np.random.Generator) -> list[tuple[int, int]]:
    """Every event as a sorted list (for a bounded T: analysis and tests)."""
    return list(deterioration_events(scenario, rng))
