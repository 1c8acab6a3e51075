"""The deterioration schedule is drawn as the epochs come: the same events and draws as the eager
list of earlier versions, and memory that does not grow with T (T = 10^12 starts at once)."""

from __future__ import annotations

import time
import tracemalloc

import numpy as np
import pytest

from common.errors import ConfigError
from common.maths import randomness
from common.scenario import config
from common.wire.keys import Keys
from common.wire.messages import Control, Measurement
from target_sim.node import TargetNode
from target_sim.schedule import deterioration_events, deterioration_schedule

MODES = ("random", "same", "list", "none")
LIST_EVENTS = [[40, 1], [12, 3], [40, 0], [99, 4], [12, 3]]  # unsorted, two in one epoch, a repeat


def _eager_reference(scenario, rng) -> list[tuple[int, int]]:
    """The schedule as it was computed before (the whole list up front), the oracle."""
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


def _scenario(seed: int, mode: str, T: int = 300, every: int = 7, first: int = 0) -> config.Scenario:
    det = {"mode": mode, "every": every, "first": first, "robot": 2}
    if mode == "list":
        det["events"] = LIST_EVENTS
    return config.load("paper-n5", {"time": {"T": T}, "run": {"seed": seed}, "deterioration": det,
                                    "formation": {"synthesize": False}})


@pytest.mark.parametrize("mode", MODES)
@pytest.mark.parametrize("seed", [0, 1, 7, 2024])
def test_lazy_schedule_equals_the_eager_one(seed, mode):
    for every, first in ((7, 0), (50, 3), (1, 0)):
        s = _scenario(seed, mode, every=every, first=first)
        expected = _eager_reference(s, randomness.stream(seed, "schedule"))
        assert list(deterioration_events(s, randomness.stream(seed, "schedule"))) == expected
        assert deterioration_schedule(s, randomness.stream(seed, "schedule")) == expected
        if mode == "random":
            assert len({r for _, r in expected}) > 1  # really drawn


def _drive(node: TargetNode, epochs: int) -> list[list[np.ndarray]]:
    """Every robot's R after each epoch, emitting epochs one after the other."""
    node.on_message("ctl", Control("go"), 0.0)
    Rs = [[R.copy() for R in node.R]]
    for k in range(1, epochs):
        node.emit_epoch(k)
        Rs.append([R.copy() for R in node.R])
    return Rs


@pytest.mark.parametrize("mode", MODES)
def test_target_deteriorates_the_scheduled_sensors_at_the_scheduled_epochs(mode):
    """The target's R over a run against the eager schedule: same epochs, robots and draws."""
    seed = 5
    s = _scenario(seed, mode, T=120, every=9)
    node = TargetNode(s, Keys())
    Rs = _drive(node, 120)
    # oracle: the eager schedule applied with the deterioration stream, epoch by epoch
    from common.maths import sensing

    det_rng = randomness.stream(seed, "deterioration")
    by_epoch: dict[int, list[int]] = {}
    for k, r in _eager_reference(s, randomness.stream(seed, "schedule")):
        by_epoch.setdefault(k, []).append(r)
    R = [s.sensing.R0_matrix.copy() for _ in range(s.team.n)]
    for k in range(120):
        for r in by_epoch.get(k, []):
            R[r] = sensing.deteriorate(R[r], det_rng, s.deterioration.scale)
        for i in range(s.team.n):
            np.testing.assert_array_equal(Rs[k][i], R[i])


def test_a_target_of_10_to_the_12_epochs_starts_at_once_in_bounded_memory():
    s = _scenario(3, "random", T=10 ** 12, every=5)
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        node = TargetNode(s, Keys())
        out = node.on_message("ctl", Control("go"), 0.0)
        for k in range(1, 200):
            out = node.emit_epoch(k)
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert sum(isinstance(m, Measurement) for _, m in out) == s.team.n
    assert elapsed < 5.0
    assert peak < 5 * 2 ** 20  # bytes; the eager list of 2e11 events would need terabytes


def test_an_in_memory_run_of_10_to_the_12_epochs_runs_in_bounded_memory():
    """The whole engine (recorder, base station, robots, target) builds and runs its first epochs."""
    from orchestration.engine import run_in_memory

    class Enough(Exception):
        pass

    def stop(k: int) -> None:
        if k >= 30:
            raise Enough

    s = _scenario(1, "random", T=10 ** 12, every=10)
    tracemalloc.start()
    try:
        t0 = time.perf_counter()
        with pytest.raises(Enough):
            run_in_memory(s, ":memory:", on_epoch=stop)
        elapsed = time.perf_counter() - t0
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert elapsed < 20.0
    assert peak < 50 * 2 ** 20


def test_T_is_bounded_by_64_bit_epochs():
    config.load("paper-n5", {"time": {"T": 2 ** 63 - 1}})
    with pytest.raises(ConfigError, match="time.T"):
        config.load("paper-n5", {"time": {"T": 2 ** 63}})
