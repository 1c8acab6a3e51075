"""The project used as a library, as a notebook uses it: wrong argument types are refused on one
line naming the argument, before anything runs."""

import pytest

from common.scenario import config
from orchestration.engine import run_in_memory


@pytest.mark.parametrize("scenario", ["paper", None, {"team": {"n": 6}}])
def test_run_in_memory_refuses_what_is_not_a_scenario(scenario):
    with pytest.raises(TypeError, match=r"^scenario: must be a Scenario .*config\.load"):
        run_in_memory(scenario)


def test_run_in_memory_refuses_a_strategy_given_by_name():
    # it ran the scenario's greedy base station with every event an AttributeError, and said nothing
    s = config.load("paper-n5", {"time": {"T": 3}})
    with pytest.raises(TypeError, match=r"^strategy: must be a strategy object .*reconfig=\{'strategy': NAME\}"):
        run_in_memory(s, strategy="tccg")
    with pytest.raises(TypeError, match=r"^formation: must be a callable"):
        run_in_memory(s, formation="synthesized")


@pytest.mark.parametrize("robot", [-1, 5, "1"])
def test_run_in_memory_refuses_a_death_of_a_robot_not_in_the_team(robot):
    # -1 killed robot 4 of the five (a list index from the end), 5 was an IndexError
    s = config.load("paper-n5", {"time": {"T": 3}})
    with pytest.raises(ValueError, match=rf"^deaths: at epoch 2: robot {robot!r} is not in the team \(labels 0-4\)$"):
        run_in_memory(s, deaths={2: [robot]})
