"""The hybrid and the authors fusion rules over Zenoh, one OS process per node, equal the in-memory run (issues 8, 16).

Same harness as :mod:`tests.test_cluster`; the scenario adds the hybrid rule and the
fastest-mixing weights (solved by the launcher, read by the robots from the scenario file).
"""

from __future__ import annotations

import pytest

pytest.importorskip("zenoh")

from orchestration.engine import run_in_memory  # noqa: E402
from tests.test_cluster import _run, assert_same_run, scenario_n5  # noqa: E402

pytestmark = [pytest.mark.zenoh, pytest.mark.slow, pytest.mark.timeout(240)]


def test_zenoh_hybrid_run_with_fastest_weights_equals_in_memory(tmp_path_factory):
    scen = scenario_n5(team={"fusion": "hybrid", "weights": "fastest"})
    memory = run_in_memory(scen)
    assert len(memory.db.plans()) >= 3  # greedy plans did change the graph
    result = _run(tmp_path_factory, "hybrid", scen)
    assert result.epochs == 60
    assert_same_run(result.db_path, memory.db)
    for i in range(scen.n):
        assert result.stats[f"robot/{i}"]["cvxpy"] is False  # the weights came in the scenario


def test_zenoh_authors_run_with_noise_free_sensing_equals_in_memory(tmp_path_factory):
    """The authors' rule and sensing.noise_free reach every process through the scenario file."""
    scen = scenario_n5(team={"fusion": "authors", "L": 10}, sensing={"noise_free": True})
    memory = run_in_memory(scen)
    assert len(memory.db.plans()) >= 3  # the self-loop is in use after the first plan
    result = _run(tmp_path_factory, "authors", scen)
    assert result.epochs == 60
    assert_same_run(result.db_path, memory.db)
