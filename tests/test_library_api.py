"""The project used as a library, as a notebook uses it: wrong argument types are refused on one
line naming the argument, before anything runs."""

import pytest

from orchestration.engine import run_in_memory


@pytest.mark.parametrize("scenario", ["paper", None, {"team": {"n": 6}}])
def test_run_in_memory_refuses_what_is_not_a_scenario(scenario):
    with pytest.raises(TypeError, match=r"^scenario: must be a Scenario .*config\.load"):
        run_in_memory(scenario)
