"""Scenario configuration: one typed, validated object per run, loaded from TOML or a preset.

A scenario file has one table per section below; every key is optional and defaults to the
paper's setting (Section VI). A wrong value raises :class:`ConfigError` naming the field::

    [team]
    n = 6
    [reconfig]
    strategy = "tccg"

Presets ``paper-n5``, ``paper-n6`` (the default, ``paper``) and ``paper-n7`` are the paper's
settings for those team sizes (``paper-n10`` and ``paper-n20``: the same for larger teams, for
the topology grid); ``unsensed`` is paper-n6 with a short sensing radius and the team held on
its line, so the target goes unsensed for long stretches (issue 19). Values the paper
does not give (dt, the target input, Q, R, the deterioration size, T and f) are chosen here and
documented in the README. ``journal-n5``, ``journal-n6`` and ``journal-n7`` are the protocol of
the authors' journal version (issue 16, :func:`_journal`).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from common.errors import ConfigError
from common.scenario.sections import (  # noqa: F401
    MAX_EPOCHS,
    STATE_DIM,
    TOO_LARGE,
    Clock,
    Deterioration,
    Formation,
    Link,
    Prior,
    Reconfig,
    Run,
    Sensing,
    Target,
    Team,
)

#: fields added after run databases were first recorded: left out of :meth:`Scenario.to_dict`
#: (and so of the scenario stored in a run database's meta table) while at their default, so a
#: run that does not use them records byte for byte what it recorded before they existed.
#: ``from_dict`` fills a missing field with its default, so the round trip is exact.
OMITTED_AT_DEFAULT = frozenset({"target.model", "formation.start_positions", "sensing.noise_free", "deterioration.draw",
                                "link.loss_model", "link.ge_p", "link.ge_r", "link.ge_loss_good", "link.ge_loss_bad",
                                "link.distance_model", "link.distance_scale",
                                "team.authors_self_loop", "run.consensus_budget", "run.first_slot"})

#: the values orchestration.resolve computes, each with the setting it is computed under and the
#: fields it is computed from: :meth:`Scenario.replace` drops one whose
#: inputs it changes, so that a run's scenario.json changed by replace() is resolved again
#: rather than run with the weights or start positions of the scenario it was before
RESOLVED = {
    "team.initial_weights": (("team", "weights", "fastest"), {"team.n", "team.initial_graph", "team.weights"}),
    # what base_station.formation_planner.initial_formation_positions reads
    "formation.start_positions": (("formation", "initial", "synthesized"),
                                  {"team.n", "team.initial_graph", "formation.initial", "formation.d_s",
                                   "formation.d_mc", "formation.box_min", "formation.box_max",
                                   "formation.w_centroid", "formation.steps", "formation.max_restarts",
                                   "sensing.d_sen", "prior.x0", "target.altitude", "run.seed"}),
}

SECTIONS = {
    "team": Team, "time": Clock, "target": Target, "sensing": Sensing, "prior": Prior,
    "deterioration": Deterioration, "reconfig": Reconfig, "formation": Formation, "run": Run,
    "link": Link,
}


def _unknown_section(key: str) -> str:
    """Why ``key`` is not a scenario section, with what the user probably meant."""
    if key == "preset":
        return ("unknown section: a preset is named in a scenario file (--scenario my.toml); an exact scenario "
                "(--scenario-json, as run_cluster writes it) gives every section itself")
    homes = [s for s, cls in SECTIONS.items() if key in {f.name for f in dataclasses.fields(cls)}]
    if homes:
        return f"unknown section: a field of [{'] or ['.join(homes)}] (write it under that table)"
    return (f"unknown section or key; the sections: {', '.join(SECTIONS)}; the keys above them: name, and "
            "preset in a scenario file")


@dataclass(frozen=True)
class Scenario:
    name: str = "paper-n6"
    team: Team = field(default_factory=Team)
    time: Clock = field(default_factory=Clock)
    target: Target = field(default_factory=Target)
    sensing: Sensing = field(default_factory=Sensing)
    prior: Prior = field(default_factory=Prior)
    deterioration: Deterioration = field(default_factory=Deterioration)
    reconfig: Reconfig = field(default_factory=Reconfig)
    formation: Formation = field(default_factory=Formation)
    run: Run = field(default_factory=Run)
    link: Link = field(default_factory=Link)

    def __post_init__(self) -> None:
        self.team.validate()
        self.time.validate()
        self.target.validate()
        self.sensing.validate(self.team.n)
        self.prior.validate()
        self.deterioration.validate(self.team.n, self.time.T)
        self.reconfig.validate()
        # a plan made at epoch k < T activates at k + plan_lead, which is signed and sent as a
        # 64-bit integer: a lead past that was a struct.error at the first event. (T - 1, not T:
        # time.T = 2**63 - 1 stays legal with the default lead of 1)
        lead_max = MAX_EPOCHS - (self.time.T - 1)
        if self.reconfig.plan_lead > lead_max:
            raise ConfigError("reconfig.plan_lead",
                              f"must be at most 2**63 - time.T = {lead_max} (a plan's activation epoch, up to "
                              f"T - 1 + plan_lead, is a 64-bit integer in messages), got {self.reconfig.plan_lead!r}")
        self.formation.validate(self.team.n)
        self.run.validate()
        self.link.validate()

    # --- conversions -------------------------------------------------------------------
    @classmethod
    def from_dict(cls, data: dict, name: str = "custom", base: Scenario | None = None) -> Scenario:
        """Build from nested dicts; every key not given keeps the value of ``base``."""
        if not isinstance(data, dict):
            raise ConfigError("scenario", f"must be a table, got {type(data).__name__}")
        base = base or Scenario()
        sections = {}
        for key in data:
            if key not in SECTIONS and key != "name":
                raise ConfigError(key, _unknown_section(key))
        for sname, scls in SECTIONS.items():
            current = getattr(base, sname)
            given = data.get(sname, {})
            if not isinstance(given, dict):
                raise ConfigError(sname, f"must be a table, got {type(given).__name__}")
            known = {f.name for f in dataclasses.fields(scls)}
            for key in given:
                if key not in known:
                    raise ConfigError(f"{sname}.{key}", f"unknown field; known: {', '.join(sorted(known))}")
            values = {}
            for f in dataclasses.fields(scls):
                v = given.get(f.name, getattr(current, f.name))
                values[f.name] = _freeze(_typed(f"{sname}.{f.name}", v, getattr(scls(), f.name)))
            try:
                sections[sname] = scls(**values)
            except TypeError as exc:  # pragma: no cover - guarded above
                raise ConfigError(sname, str(exc)) from None
        given_name = data.get("name", name)
        if not isinstance(given_name, str):
            raise ConfigError("name", f"must be a string, got {type(given_name).__name__} {given_name!r}")
        return cls(name=given_name, **sections)

    def to_dict(self) -> dict:
        """Nested dicts of every field, except a field of :data:`OMITTED_AT_DEFAULT` at its default."""
        out: dict = {"name": self.name}
        for sname in SECTIONS:
            section = getattr(self, sname)
            out[sname] = {f.name: _thaw(getattr(section, f.name)) for f in dataclasses.fields(SECTIONS[sname])
                          if not (f"{sname}.{f.name}" in OMITTED_AT_DEFAULT and getattr(section, f.name) == f.default)}
        return out

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), sort_keys=True)

    def digest(self) -> str:
        """A short fingerprint of every value (:meth:`to_json`): the launcher compares it with the one
        each node started elsewhere reports, so a node given another scenario is caught at start-up."""
        return hashlib.sha256(self.to_json().encode()).hexdigest()[:16]

    def replace(self, **sections: dict) -> Scenario:
        """A copy with some fields changed: ``s.replace(team={"n": 7}, run={"seed": 3})``.

        A value :func:`orchestration.resolve.resolve` computed (:data:`RESOLVED`: a run's
        ``scenario.json`` holds them) is dropped, to be computed again for the copy, when the
        change touches what it was computed from and does not give the value itself."""
        changed = {f"{sname}.{key}" for sname, given in sections.items()
                   if sname in SECTIONS and isinstance(given, dict)
                   for key, v in given.items() if _freeze(v) != getattr(getattr(self, sname), key, object())}
        for name, ((sname, key, setting), inputs) in RESOLVED.items():
            home, fname = name.split(".")
            given = sections.get(home, {})
            if (getattr(getattr(self, sname), key) == setting and len(getattr(getattr(self, home), fname))
                    and isinstance(given, dict) and fname not in given
                    and changed & inputs):
                sections = {**sections, home: {**given, fname: ()}}
        return Scenario.from_dict(sections, name=self.name, base=self)

    # --- derived quantities ------------------------------------------------------------
    @property
    def n(self) -> int:
        return self.team.n


_FREE_TYPED = {"sensing.H", "sensing.d_sen"}


def _typed(name: str, value: Any, default: Any) -> Any:
    """Type check against the default's type, accepting ints where floats are expected."""
    if name in _FREE_TYPED:  # checked by the section's own validate()
        return value
    if isinstance(value, np.generic):  # a numpy scalar (a sweep's np.arange, an array's item): as Python's
        value = value.item()
    elif isinstance(value, np.ndarray):  # an array is an array: frozen into tuples by _freeze
        value = value.tolist()
    if isinstance(default, bool):
        ok = isinstance(value, bool)
    elif isinstance(default, int):
        ok = isinstance(value, int) and not isinstance(value, bool)
    elif isinstance(default, float):
        ok = isinstance(value, (int, float)) and not isinstance(value, bool)
        if ok:
            try:
                value = float(value)
            except OverflowError:
                raise ConfigError(name, TOO_LARGE) from None
    elif isinstance(default, str):
        ok = isinstance(value, str)
    elif isinstance(default, tuple):
        ok = isinstance(value, (list, tuple))
    else:
        ok = True
    if not ok:
        # in the words of a scenario file (TOML, JSON): an array, a number, a string
        want = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
                tuple: "an array, e.g. [1, 2]"}[type(default)]
        raise ConfigError(name, f"must be {want}, got {type(value).__name__} {value!r}")
    return value


def _freeze(v: Any) -> Any:
    if isinstance(v, (list, tuple)):
        return tuple(_freeze(x) for x in v)
    if isinstance(v, np.ndarray):
        return _freeze(v.tolist())
    if isinstance(v, np.generic):  # a numpy number in a list: Python's, so that to_json() can write it
        return v.item()
    return v


def _thaw(v: Any) -> Any:
    if isinstance(v, tuple):
        return [_thaw(x) for x in v]
    return v


# --- presets ---------------------------------------------------------------------------
def _paper(n: int) -> Scenario:
    # the paper's product: a formation synthesized after every reconfiguration. The team starts on
    # the line above the target's circle (so someone always sees it), not on a formation
    # annealed around the target's start, which the target soon leaves.
    return Scenario.from_dict({"team": {"n": n}, "formation": {"synthesize": True}},
                              name=f"paper-n{n}")


#: the authors' journal protocol (issue 16): T, and the half width of the square field of view
JOURNAL_T = 50
JOURNAL_FIELD = 30.0


def journal_every(n: int, T: int = JOURNAL_T) -> int:
    """The authors' event period: ceil(T / (n(n-1)/2 - n + 1)), T spread over as many events as
    edges a line graph (n - 1 of them) lacks to be complete: 9, 5 and 4 epochs for n = 5, 6, 7."""
    return math.ceil(T / (n * (n - 1) // 2 - n + 1))


def _journal(n: int) -> Scenario:
    # The protocol of the authors' journal code (issue 16) on this emulator's paper DKF: T = 50,
    # dt = 1, Q = I, R0 = I, L = 10, a random robot deteriorates at epoch 1 and then every
    # journal_every(n) epochs by R += M M^T with M's entries U[0, 3). Their ±30 square field of
    # view: the formation box is the cube ±30 (the team's line, 7.5 m apart, fits for n <= 9)
    # and d_sen = 90 >= the distance from any point of the box to any point of the ±30 square
    # (sqrt(60² + 60² + 30²) = 90), so every robot senses the target anywhere in the field, as
    # theirs see their whole field of view. One target (theirs track four), on the default 10 m
    # circle; with Q = I its truth is noisy too (our Q is both the truth's and the filters').
    # The formation is synthesized after every reconfiguration, as in the paper's preset.
    f = JOURNAL_FIELD
    return Scenario.from_dict({
        "team": {"n": n, "L": 10},
        "time": {"T": JOURNAL_T, "dt": 1.0},
        "target": {"Q": [1.0, 1.0, 1.0, 1.0]},
        "sensing": {"R0": [1.0, 1.0, 1.0, 1.0], "d_sen": 90.0},
        "deterioration": {"mode": "random", "first": 1, "every": journal_every(n), "draw": "uniform", "scale": 3.0},
        "formation": {"synthesize": True, "box_min": [-f, -f, -f], "box_max": [f, f, f]},
    }, name=f"journal-n{n}")


def _unsensed() -> Scenario:
    # issue 19: the paper's n = 6 scenario with a sensing radius of 8 m (6.2 m on the ground from
    # the robots' 5 m altitude) and no formation synthesis, so the team stays on its line over the
    # target's 10 m circle and nobody senses the target for two stretches of about 95 epochs per
    # lap (epochs ~30-125 and ~190-285): where the prediction model decides consistency.
    return Scenario.from_dict({"sensing": {"d_sen": 8.0}, "formation": {"synthesize": False}},
                              name="unsensed")


PRESETS = {
    "paper-n5": lambda: _paper(5),
    "paper-n6": lambda: _paper(6),
    "paper-n7": lambda: _paper(7),
    "paper-n10": lambda: _paper(10),
    "paper-n20": lambda: _paper(20),
    "paper": lambda: _paper(6),
    "unsensed": _unsensed,
    "journal-n5": lambda: _journal(5),
    "journal-n6": lambda: _journal(6),
    "journal-n7": lambda: _journal(7),
}


def load(source: str | Path | None = None, overrides: dict | None = None) -> Scenario:
    """A scenario from a preset name or a TOML file (None: the default preset), plus overrides.

    ``source``: a name of :data:`PRESETS` or the path of a TOML scenario file (a run's exact
    ``scenario.json`` is read by :func:`load_json`). ``overrides``: sections of fields to change,
    as a scenario file's tables, e.g. ``{"team": {"n": 7}, "run": {"seed": 3}}``. Returns the
    validated, frozen :class:`Scenario`; change it with :meth:`Scenario.replace`. A bad value,
    an unknown section or field, or a file that cannot be read is a :class:`ConfigError` naming
    the field; a source or overrides of the wrong type a TypeError."""
    if source is not None and not isinstance(source, (str, os.PathLike)):
        raise TypeError(f"source: must be a preset name or the path of a TOML file, got {type(source).__name__} "
                        f"{source!r:.60}" + ("; sections are given as overrides=" if isinstance(source, dict) else ""))
    if overrides is not None and not isinstance(overrides, dict):
        raise TypeError(f"overrides: must be a dict of sections, e.g. {{'team': {{'n': 7}}}}, "
                        f"got {type(overrides).__name__}")
    if source == "":  # Path("") is ".", the folder it is run in: say what was given
        raise ConfigError("scenario", f"is empty: give a preset ({', '.join(PRESETS)}) or the path of a TOML file")
    if source is None:
        scenario = PRESETS["paper"]()
    elif str(source) in PRESETS:
        scenario = PRESETS[str(source)]()
    else:
        path = Path(source)
        if not path.exists():
            raise ConfigError("scenario", f"{source!r} is neither a preset ({', '.join(PRESETS)}) nor a file")
        text = _read_text("scenario", path)  # its own errors name the file (not a text file, a folder)
        try:
            data = tomllib.loads(text)
        except ValueError as exc:  # TOMLDecodeError, or an integer of more than 4300 digits
            hint = ""
            if text.lstrip().startswith("{"):  # a run's scenario.json given where a TOML file goes
                hint = ("; it looks like JSON, the exact scenario a run writes (scenario.json): give it with "
                        "--scenario-json (in Python: common.scenario.config.load_json)")
            raise ConfigError("scenario", f"{path}: not valid TOML: {exc}{hint}") from None
        preset = data.pop("preset", "paper")
        if not isinstance(preset, str):  # an array or a table is not hashable: no lookup before this
            raise ConfigError("preset", f"must be a preset name (a string; known: {', '.join(PRESETS)}), "
                                        f"got {type(preset).__name__} {preset!r}")
        if preset not in PRESETS:
            raise ConfigError("preset", f"unknown preset {preset!r}; known: {', '.join(PRESETS)}")
        scenario = Scenario.from_dict(data, name=data.get("name", path.stem), base=PRESETS[preset]())
    if overrides:
        scenario = scenario.replace(**overrides)
    return scenario


def load_json(path: str | Path, field: str = "scenario-json") -> Scenario:
    """The exact scenario a launcher wrote (``<out>/scenario.json``): one JSON object of sections.
    Every problem (missing, unreadable, not JSON, not an object, a bad value) is a
    :class:`ConfigError` naming ``field``."""
    if path == "":  # Path("") is ".", the folder it is run in: say what was given
        raise ConfigError(field, "is empty: give the path of a scenario.json (as a run writes it)")
    text = _read_text(field, Path(path))
    try:
        data = json.loads(text)
    except ValueError as exc:  # JSONDecodeError, or an integer of more than 4300 digits
        hint = ""
        try:  # a TOML scenario file given where the exact scenario goes (as load() says of the converse)
            if tomllib.loads(text):  # an empty file is not one
                hint = ("; it is a TOML scenario file (a preset and changes to it): give it with --scenario "
                        "(in Python: common.scenario.config.load)")
        except ValueError:
            pass
        raise ConfigError(field, f"{path}: not valid JSON: {exc}{hint}") from None
    if not isinstance(data, dict):
        raise ConfigError(field, f"{path}: must hold a JSON object of sections, got {type(data).__name__}")
    return Scenario.from_dict(data, name=str(data.get("name", "custom")))


def _read_text(field: str, path: Path) -> str:
    """A scenario file's text, or a ConfigError naming ``field`` (missing, a directory, unreadable,
    not UTF-8 text)."""
    if path.is_dir():
        raise ConfigError(field, f"{path} is a directory, not a file")
    try:
        # utf-8-sig: a byte-order mark (Windows editors write one) is dropped; tomllib and json refuse it
        # (TOML: "Invalid statement (at line 1, column 1)" for a first line that reads right)
        return path.read_text(encoding="utf-8-sig")
    except FileNotFoundError:
        raise ConfigError(field, f"{path}: no such file") from None
    except UnicodeDecodeError:
        raise ConfigError(field, f"{path}: not a text file (not UTF-8)") from None
    except OSError as exc:
        raise ConfigError(field, f"{path}: cannot be read: {exc.strerror or exc}") from None
