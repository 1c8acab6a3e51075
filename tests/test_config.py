"""Scenario configuration: presets, TOML files, and errors that name the field."""

import numpy as np
import pytest

from common.errors import ConfigError
from common.scenario import config


def test_presets_hold_the_papers_settings():
    for n in (5, 6, 7):
        s = config.load(f"paper-n{n}")
        assert s.team.n == n and s.team.L == 15 and s.reconfig.n_e == 1
        assert (s.formation.d_s, s.formation.d_mc) == (5.0, 10.0)
        assert np.all(s.sensing.d_sen_vector(n) == 20.0)
        assert s.formation.box_min == (-100.0, -100.0, -100.0) and s.formation.box_max == (100.0, 100.0, 100.0)
        assert s.team.initial_graph == "line"
    assert config.load().team.n == 6


def test_toml_file_overrides_a_preset(tmp_path):
    f = tmp_path / "s.toml"
    f.write_text('preset = "paper-n7"\n[reconfig]\nstrategy = "tccg"\n[target]\nQ = [0.1, 0.1, 0.01, 0.1]\n'
                 '[deterioration]\nmode = "list"\nevents = [[10, 2], [20, 3]]\n')
    s = config.load(f)
    assert s.team.n == 7 and s.reconfig.strategy == "tccg"
    assert s.deterioration.events == ((10, 2), (20, 3))
    np.testing.assert_allclose(np.diag(s.target.Q_matrix), [0.1, 0.1, 0.01, 0.1])
    assert config.Scenario.from_dict(s.to_dict(), name=s.name) == s


@pytest.mark.parametrize("overrides,field,words", [
    ({"team": {"n": 1}}, "team.n", ">= 2"),
    ({"team": {"n": "six"}}, "team.n", "an integer"),
    ({"deterioration": {"events": "x"}}, "deterioration.events", "an array"),
    ({"team": {"L": -1}}, "team.L", "[0, 2**63 - 1]"),
    ({"team": {"L": 10 ** 21}}, "team.L", "64-bit"),  # a round past int64 could not be sent
    # an activation epoch k + plan_lead past int64 could not be signed or sent (a struct.error)
    ({"reconfig": {"plan_lead": 2 ** 63 - 1}}, "reconfig.plan_lead", "64-bit"),
    ({"reconfig": {"plan_lead": 2 ** 63 - 299}}, "reconfig.plan_lead", "at most 2**63 - time.T = 9223372036854775508"),
    ({"team": {"colour": 1}}, "team.colour", "unknown field"),
    ({"teams": {}}, "teams", "unknown section"),
    ({"seed": 3}, "seed", "a field of [run]"),  # a field put outside its table: where it belongs
    ({"preset": "paper"}, "preset", "--scenario my.toml"),  # a preset in an exact scenario
    ({"time": {"dt": 0}}, "time.dt", "positive"),
    ({"target": {"Q": [1, 2, 3]}}, "target.Q", "4 entries"),
    ({"target": {"Q": [[1, 2, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]}}, "target.Q", "symmetric"),
    ({"sensing": {"R0": [1, 1, -1, 1]}}, "sensing.R0", "positive definite"),
    ({"sensing": {"H": [[1, 0, 0]]}}, "sensing.H", "m x 4"),
    ({"sensing": {"d_sen": [1, 2]}}, "sensing.d_sen", "6 numbers"),
    ({"reconfig": {"strategy": "magic"}}, "reconfig.strategy", "one of"),
    ({"reconfig": {"n_e": 0}}, "reconfig.n_e", ">= 1"),
    ({"formation": {"d_mc": 1.0}}, "formation.d_mc", ">= d_s"),
    ({"formation": {"box_max": [-200, 0, 0]}}, "formation.box_max", "greater than box_min"),
    # nan was taken: the line at z = nan, no robot ever sensed the target, the run went on as if fine
    ({"formation": {"altitude": float("nan")}}, "formation.altitude", "must be a number"),
    ({"formation": {"altitude": float("inf")}}, "formation.altitude", "must be a number"),
    ({"deterioration": {"mode": "list"}}, "deterioration.events", "at least one"),
    ({"deterioration": {"mode": "list", "events": [[500, 1]]}}, "deterioration.events[0]", "epoch"),
    ({"deterioration": {"robot": 9}}, "deterioration.robot", "robot label"),
    ({"run": {"mode": "fast"}}, "run.mode", "lockstep or realtime"),
    ({"link": {"loss": 1.5}}, "link.loss", "[0, 1)"),
])
def test_bad_values_name_the_field_and_the_reason(overrides, field, words):
    with pytest.raises(ConfigError) as exc:
        config.load(overrides=overrides)
    assert exc.value.field == field
    assert words in str(exc.value)


def test_bad_files_are_refused_clearly(tmp_path):
    with pytest.raises(ConfigError, match="neither a preset"):
        config.load(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[team\nn = 3")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(bad)
    other = tmp_path / "other.toml"
    other.write_text('preset = "paper-n9"\n')
    with pytest.raises(ConfigError, match="unknown preset"):
        config.load(other)


def test_cli_reports_a_bad_configuration(capsys):
    import run_cluster

    assert run_cluster.main(["--in-memory", "--n", "1", "--quiet"]) == 2
    assert "team.n" in capsys.readouterr().err


def test_every_strategy_the_scenario_accepts_is_one_the_base_station_makes_and_the_flag_offers():
    """One list of strategy names (common.scenario.sections.STRATEGIES) for the scenario's check, the
    --strategy flag and the base station's registry."""
    import argparse

    from base_station import strategies
    from common.scenario.flags import add_scenario_args
    from common.scenario.sections import STRATEGIES

    assert set(strategies._REGISTRY) | {"none"} == set(STRATEGIES)
    p = argparse.ArgumentParser()
    add_scenario_args(p)
    for name in STRATEGIES:
        assert p.parse_args(["--strategy", name]).strategy == name
        assert config.load("paper-n5", {"reconfig": {"strategy": name}}).reconfig.strategy == name
    with pytest.raises(ConfigError, match="reconfig.strategy"):
        config.load("paper-n5", {"reconfig": {"strategy": "best"}})


# --- a field read only under another field's value: refused when set without it ---------------------
@pytest.mark.parametrize("overrides, field, why", [
    ({"deterioration": {"events": [[10, 2]]}}, "deterioration.events",
     'only read with deterioration.mode = "list" (mode is "random")'),
    ({"deterioration": {"mode": "none", "events": [[10, 2]]}}, "deterioration.events", '(mode is "none")'),
    ({"team": {"measurement_scale": "capped"}}, "team.measurement_scale",
     'only read with team.fusion = "hybrid" (fusion is "paper")'),
    ({"team": {"fusion": "authors", "measurement_scale": "capped"}}, "team.measurement_scale", '(fusion is "authors")'),
    ({"link": {"ge_p": 0.1}}, "link.ge_p",
     'only read with link.loss_model = "gilbert_elliott" (loss_model is "bernoulli")'),
    ({"link": {"ge_r": 0.2}}, "link.ge_r", "only read with link.loss_model"),
    ({"link": {"loss": 0.1, "ge_loss_good": 0.1}}, "link.ge_loss_good", "only read with link.loss_model"),
    ({"link": {"ge_loss_bad": 0.5}}, "link.ge_loss_bad", "only read with link.loss_model"),
    ({"link": {"distance_scale": 2.0}}, "link.distance_scale",
     'only read with link.distance_model = "smooth" (distance_model is "none")'),
])
def test_a_value_that_another_field_leaves_unread_is_refused_not_ignored(overrides, field, why, tmp_path):
    """Each of these was accepted and changed nothing (``events`` without mode "list": "deterioration
    events handled: 0"); as team.authors_self_loop without the authors rule, it is refused, naming it."""
    with pytest.raises(ConfigError) as exc:
        config.load("paper-n5", overrides)
    assert exc.value.field == field and why in exc.value.reason, str(exc.value)
    section, fields = next(iter(overrides.items()))  # the same from a scenario file
    f = tmp_path / "s.toml"
    f.write_text(f"[{section}]\n" + "".join(f"{k} = {_toml(v)}\n" for k, v in fields.items()))
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        config.load(f)


def _toml(v) -> str:
    import json

    return json.dumps(v)  # numbers, strings and arrays of numbers are written alike in TOML


def test_those_fields_are_accepted_at_their_defaults_and_with_the_field_that_reads_them():
    """A default is never refused, given or not (a resolved scenario.json writes every field), and
    each field loads with the value that reads it; the presets and their stored form load again."""
    at_defaults = {"deterioration": {"events": []}, "team": {"measurement_scale": "n"},
                   "link": {"ge_p": 0.05, "ge_r": 0.5, "ge_loss_good": 0.0, "ge_loss_bad": 1.0, "distance_scale": 5.0}}
    s = config.load("paper-n5", at_defaults)
    assert config.Scenario.from_dict(s.to_dict(), name=s.name) == s
    read = config.load("paper-n5", {"deterioration": {"mode": "list", "events": [[10, 2]]},
                                    "team": {"fusion": "hybrid", "measurement_scale": "capped"},
                                    "link": {"loss_model": "gilbert_elliott", "ge_p": 0.1, "ge_r": 0.2,
                                             "ge_loss_good": 0.01, "ge_loss_bad": 0.9,
                                             "distance_model": "smooth", "distance_scale": 2.0}})
    assert config.Scenario.from_dict(read.to_dict(), name=read.name) == read
    assert (read.deterioration.events, read.team.measurement_scale, read.link.ge_p, read.link.distance_scale) == (
        ((10, 2),), "capped", 0.1, 2.0)
    for name in config.PRESETS:
        p = config.load(name)
        assert config.Scenario.from_dict(p.to_dict(), name=p.name) == p
    # kept on purpose: values a scenario holds for another run (README, "Scenarios")
    kept = config.load("journal-n5", {"deterioration": {"mode": "list", "events": [[3, 1]]},  # its every, first
                                      "reconfig": {"strategy": "none", "n_e": 2},  # a baseline keeps its n_e
                                      "run": {"consensus_budget": 0.5, "first_slot": 0.3, "rate_hz": 5.0}})
    assert kept.run.mode == "lockstep" and kept.deterioration.every == 9


def test_flags_that_set_such_a_field_are_refused_without_the_one_that_reads_it(capsys, tmp_path):
    import run_cluster

    for argv, field in ((["--ge-p", "0.1"], "link.ge_p"), (["--ge-r", "0.2"], "link.ge_r"),
                        (["--distance-scale", "2"], "link.distance_scale")):
        assert run_cluster.main(["--in-memory", "--quiet", "--T", "5", "--out", str(tmp_path / "run"), *argv]) == 2
        err = capsys.readouterr().err
        assert err.startswith(f"bad configuration: {field}: only read with") and err.count("\n") == 1, err


@pytest.mark.parametrize("text", ['preset = ["paper"]\n', "preset = {a = 1}\n", "preset = 5\n"])
def test_a_preset_that_is_not_a_name_is_refused_naming_it(tmp_path, text):
    f = tmp_path / "s.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        config.load(f)
    assert exc.value.field == "preset"
    assert "must be a preset name" in str(exc.value)


@pytest.mark.parametrize("text, field, says", [
    ('[deterioration]\nmode = "list"\nevents = [[true, 1]]\n', "deterioration.events[0]", "two integers"),
    ('[deterioration]\nmode = "list"\nevents = [[5, false]]\n', "deterioration.events[0]", "two integers"),
    ("name = 5\n", "name", "must be a string"),
    ("name = [\"a\"]\n", "name", "must be a string")])
def test_a_boolean_event_or_a_name_that_is_not_a_string_is_refused(tmp_path, text, field, says):
    """true was read as epoch 1 (a bool is an int in Python) and name = 5 became "5"."""
    f = tmp_path / "s.toml"
    f.write_text(text)
    with pytest.raises(ConfigError) as exc:
        config.load(f)
    assert exc.value.field == field and says in str(exc.value)


BEYOND_A_FLOAT = 10 ** 400  # TOML and JSON integers have no size limit in Python's parsers


@pytest.mark.parametrize("section,key,value", [
    ("target", "v", BEYOND_A_FLOAT), ("time", "dt", BEYOND_A_FLOAT), ("run", "rate_hz", BEYOND_A_FLOAT),
    ("link", "loss", BEYOND_A_FLOAT), ("target", "Q", [BEYOND_A_FLOAT, 1, 1, 1]),
    ("sensing", "R0", [1, BEYOND_A_FLOAT, 1, 1]), ("formation", "box_min", [-BEYOND_A_FLOAT, 0, 0]),
    ("sensing", "H", [[BEYOND_A_FLOAT, 0, 0, 0]]), ("sensing", "d_sen", BEYOND_A_FLOAT),
    ("sensing", "d_sen", [BEYOND_A_FLOAT] * 6), ("team", "initial_weights", [[BEYOND_A_FLOAT]]),
])
def test_a_number_too_large_for_a_float_is_refused_naming_the_field(section, key, value):
    with pytest.raises(ConfigError) as exc:
        config.load(overrides={section: {key: value}})
    assert exc.value.field == f"{section}.{key}"
    assert "finite" in str(exc.value)


def test_an_integer_beyond_64_bits_where_a_float_fits_is_a_number():
    # 1e23 m: larger than numpy's int64, not than a float (np.isfinite refused the integer itself)
    s = config.load(overrides={"sensing": {"d_sen": 10 ** 23}})
    assert s.sensing.d_sen_vector(s.n)[0] == 1e23


def test_an_integer_of_more_digits_than_python_parses_is_not_valid_toml_or_json(tmp_path):
    toml, js = tmp_path / "s.toml", tmp_path / "s.json"
    toml.write_text("[team]\nL = " + "9" * 5000 + "\n")
    js.write_text('{"team": {"L": ' + "9" * 5000 + "}}")
    with pytest.raises(ConfigError, match="not valid TOML"):
        config.load(toml)
    with pytest.raises(ConfigError, match="not valid JSON"):
        config.load_json(js)


def test_a_team_of_any_size_is_validated_without_arrays_of_its_size():
    # the launcher's memory check (orchestration.preflight.check_memory) refuses it with a reason;
    # validation must get it there: an n-vector of sensing radii was numpy's 'Maximum allowed
    # dimension exceeded' at n = 10**20, a MemoryError at 10**12 and 8 GB at 10**9
    import tracemalloc

    tracemalloc.start()
    try:
        s = config.load(overrides={"team": {"n": 10 ** 12}})
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert s.n == 10 ** 12 and peak < 50e6
    assert config.load(overrides={"team": {"n": 10 ** 20}}).n == 10 ** 20
    with pytest.raises(ConfigError, match="6 numbers"):
        config.load(overrides={"sensing": {"d_sen": [1.0, 2.0]}})  # a list is still checked against n


def test_a_refused_value_of_thousands_of_digits_is_shown_by_its_ends_not_in_full():
    # a 4000-digit integer is a valid TOML/JSON number; its refusal used to print every digit
    with pytest.raises(ConfigError) as exc:
        config.load(overrides={"team": {"n": -(10 ** 4000)}})
    text = str(exc.value)
    assert exc.value.field == "team.n" and text.startswith("team.n: must be an integer >= 2, got -1000")
    assert len(text) < 1100 and "characters left out" in text and text.endswith("000")
    short = ConfigError("team.n", "must be an integer >= 2, got 1")  # a usual one is untouched
    assert str(short) == "team.n: must be an integer >= 2, got 1"


def test_the_readmes_annotated_scenario_file_parses_equals_its_preset_and_lists_every_field(tmp_path):
    """README, "Scenarios": the annotated file, copied to a .toml, loads; it gives its preset's values
    (every default as the README states it); and it names every field of every section (commented
    out where the launcher resolves the value)."""
    import dataclasses
    import re
    from pathlib import Path

    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    text = re.search(r"^## Scenarios\n.*?^```toml\n(.*?)^```", readme, re.S | re.M).group(1)
    (tmp_path / "annotated.toml").write_text(text, encoding="utf-8")
    s = config.load(tmp_path / "annotated.toml")
    preset = config.load(re.search(r'^preset = "([^"]+)"', text, re.M).group(1))
    assert dataclasses.replace(s, name=preset.name) == preset
    listed, section = set(), None
    for line in text.splitlines():
        if m := re.match(r"\[(\w+)\]", line):
            section = m.group(1)
        elif section and (m := re.match(r"#?\s*(\w+)\s*=", line)):
            listed.add(f"{section}.{m.group(1)}")
    fields = {f"{name}.{f.name}" for name, cls in config.SECTIONS.items() for f in dataclasses.fields(cls)}
    assert fields - listed == set(), "fields the README's scenario file does not list"
    assert listed - fields == set(), "fields the README's scenario file lists that do not exist"


def test_an_empty_scenario_path_is_refused_not_read_as_the_current_folder_or_ignored(tmp_path, capsys):
    """``--scenario "$F"`` / ``--scenario-json "$F"`` with F unset: ``--scenario-json ""`` ran the
    default scenario as if it were not given (launcher and node shells), ``--scenario ""`` said
    "scenario: . is a directory". Both now say the value is empty."""
    import argparse

    import run_cluster
    from common.transport.shell import add_scenario_source_args, scenario_from_shell_args

    with pytest.raises(ConfigError, match="scenario: is empty: give a preset"):
        config.load("")
    with pytest.raises(ConfigError, match="--scenario-json: is empty"):
        config.load_json("", "--scenario-json")
    assert run_cluster.main(["--in-memory", "--quiet", "--scenario-json", "", "--out", str(tmp_path / "r")]) == 2
    assert "--scenario-json: is empty" in capsys.readouterr().err
    assert not (tmp_path / "r").exists()
    p = argparse.ArgumentParser()
    add_scenario_source_args(p)
    with pytest.raises(ConfigError, match="--scenario-json: is empty"):
        scenario_from_shell_args(p.parse_args(["--scenario-json", ""]))


def test_a_toml_scenario_given_as_the_exact_scenario_is_told_where_it_goes(tmp_path):
    """--scenario-json my.toml said only 'not valid JSON: Expecting value'; a scenario.json given to
    --scenario already got the converse hint."""
    toml = tmp_path / "my.toml"
    toml.write_text('preset = "paper-n7"\n[team]\nL = 10\n')
    with pytest.raises(ConfigError, match="not valid JSON: .*it is a TOML scenario file.*--scenario "):
        config.load_json(toml, "--scenario-json")
    for text in ("[team\n", ""):  # neither, or an empty file: no hint
        garbage = tmp_path / "garbage.json"
        garbage.write_text(text)
        with pytest.raises(ConfigError) as exc:
            config.load_json(garbage, "--scenario-json")
        assert "TOML" not in str(exc.value)


def test_a_scenario_file_with_a_byte_order_mark_loads(tmp_path):
    """A Windows editor's UTF-8 byte-order mark: tomllib refused it as "Invalid statement (at line 1,
    column 1)", json as "Unexpected UTF-8 BOM"; both files now load."""
    toml = tmp_path / "bom.toml"
    toml.write_bytes(b"\xef\xbb\xbf[team]\nn = 5\n")
    assert config.load(toml).team.n == 5
    exact = tmp_path / "scenario.json"
    exact.write_bytes(b"\xef\xbb\xbf" + config.load("paper-n7").to_json().encode())
    assert config.load_json(exact) == config.load("paper-n7")


def test_the_longest_plan_lead_that_fits_a_64_bit_activation_epoch_loads():
    assert config.load(overrides={"reconfig": {"plan_lead": 2 ** 63 - 300}}).reconfig.plan_lead == 2 ** 63 - 300
    assert config.load(overrides={"time": {"T": 2 ** 63 - 1}}).reconfig.plan_lead == 1  # the longest run, default lead
