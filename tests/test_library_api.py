"""The project used as a library, as a notebook uses it: wrong argument types are refused on one
line naming the argument, before anything runs."""

import json

import pytest

from common.scenario import config
from orchestration.engine import run_in_memory
from orchestration.rundb import deterministic_contents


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


def test_deaths_given_with_numpy_labels_are_those_robots_and_a_bare_label_is_named(tmp_path):
    # np.int64 labels (a notebook's np.array) ran before the label check, and must again: the same
    # record as plain ints; a bare int where the list goes said only "'int' object is not iterable"
    import numpy as np

    s = config.load("paper-n5", {"time": {"T": 6}})
    for name, deaths in (("plain", {3: [1]}), ("given", {3: np.array([1])})):
        run_in_memory(s, tmp_path / f"{name}.sqlite", deaths=deaths).db.close()
    assert deterministic_contents(tmp_path / "given.sqlite") == deterministic_contents(tmp_path / "plain.sqlite")
    with pytest.raises(ValueError, match="robot np.True_ is not in the team|robot True is not in the team"):
        run_in_memory(s, deaths={3: [np.bool_(True)]})
    with pytest.raises(TypeError, match=r"^deaths: at epoch 3: must be a list of robot labels, got int 1$"):
        run_in_memory(s, deaths={3: 1})


def test_numpy_values_in_overrides_are_their_python_values():
    # an ndarray was refused as "must be an array, e.g. [1, 2], got ndarray", an np.int64 team size as
    # "must be an integer", and a list of np.float32 loaded but could not be written (to_json)
    import numpy as np

    given = config.load(overrides={"team": {"n": np.int64(7)}, "sensing": {"R0": np.array([1.0, 1.0, 0.5, 0.25])},
                                   "target": {"Q": [np.float32(0.5)] * 4},
                                   "deterioration": {"mode": "list", "events": np.array([[40, 2]])}})
    plain = config.load(overrides={"team": {"n": 7}, "sensing": {"R0": [1.0, 1.0, 0.5, 0.25]},
                                   "target": {"Q": [0.5] * 4}, "deterioration": {"mode": "list", "events": [[40, 2]]}})
    assert given == plain and given.to_json() == plain.to_json()
    assert type(given.team.n) is int


def test_a_runs_scenario_json_given_as_a_toml_scenario_says_how_to_load_it(tmp_path):
    path = tmp_path / "scenario.json"
    path.write_text(config.load("paper-n5").to_json())
    with pytest.raises(config.ConfigError, match=r"not valid TOML: .*looks like JSON.*--scenario-json.*load_json\)$"):
        config.load(path)
    assert config.load_json(path) == config.load("paper-n5")


@pytest.mark.parametrize("source, overrides", [(6, None), ({"team": {"n": 7}}, None), (None, [("team", {"n": 7})])])
def test_load_refuses_arguments_of_the_wrong_type_naming_them(source, overrides):
    # a pathlib TypeError (expected str, bytes or os.PathLike object, not int) or Scenario.replace's
    # (argument after ** must be a mapping), naming neither argument
    with pytest.raises(TypeError, match=r"^(source|overrides): must be a "):
        config.load(source, overrides)


@pytest.mark.parametrize("change", [{"team": {"weights": "metropolis"}}, {"team": {"initial_graph": "ring"}},
                                    {"formation": {"initial": "line"}}, {"run": {"seed": 3}}])
def test_a_resolved_scenario_changed_by_replace_is_resolved_again(change):
    # a run's scenario.json holds the weights and start positions resolve() computed: changed by
    # replace(), it kept them (metropolis asked, the line's fastest weights run; initial = "line"
    # asked, the synthesized positions used), unlike the same settings resolved from the preset
    from orchestration.resolve import resolve

    settings = {"team": {"weights": "fastest"}, "formation": {"initial": "synthesized"}}
    exact = config.Scenario.from_dict(json.loads(resolve(config.load("paper-n5", settings)).to_json()),
                                      name="paper-n5")  # as config.load_json reads a run's scenario.json
    want = {s: {**settings.get(s, {}), **change.get(s, {})} for s in {**settings, **change}}
    assert resolve(exact.replace(**change)) == resolve(config.load("paper-n5", want))
    assert resolve(exact.replace(time={"T": 7})) == exact.replace(time={"T": 7})  # nothing they come from: kept
    # nor what the synthesis does not read: the positions given stay (they were dropped for any change
    # in the team, formation, sensing, prior or target sections)
    for other in ({"team": {"L": 20}}, {"sensing": {"R0": [1.0, 1.0, 0.5, 0.5]}}, {"formation": {"max_speed": 3.0}}):
        assert exact.replace(**other).formation.start_positions == exact.formation.start_positions, other


def test_run_in_memory_refuses_one_link_spec_given_as_a_str():
    # its characters were taken for specs: "link spec '0': expected I-J=DELAY_MS[,JITTER_MS[,LOSS]]"
    with pytest.raises(TypeError, match=r"^links: must be a tuple of link specs, e\.g\. \('0-1=5',\), got a str$"):
        run_in_memory(config.load("paper-n5", {"time": {"T": 3}}), links="0-1=5")


def test_a_strategy_given_to_run_in_memory_is_the_one_its_events_and_plans_record():
    # they recorded the scenario's reconfig.strategy ('greedy') whatever strategy answered
    from base_station.strategies import make_strategy

    s = config.load("paper-n5", {"time": {"T": 5}, "deterioration": {"every": 2}})
    db = run_in_memory(s, strategy=make_strategy("keep")).db
    assert [e["strategy"] for e in db.events()] == ["keep", "keep"]
    assert [p["strategy"] for p in db.plans()] == ["initial", "keep", "keep"]
