"""Issue 19: the extended Kalman filter's prediction (``target.model = "ekf"``).

Oracles: a finite-difference Jacobian of the project's own Dubins step; the chi-square band of
a Monte-Carlo ANEES; run databases recorded by the code before the option existed.
"""

import contextlib
import functools
import json
import lzma
import os
import platform
import re
import subprocess
import sys
import warnings
from pathlib import Path

import numpy as np
import pytest

from common.errors import ConfigError
from common.maths import dynamics, fusion, kalman, metrics
from common.maths.centralized import CentralizedFilter
from common.scenario import config
from orchestration.engine import run_in_memory
from orchestration.rundb import deterministic_contents
from tests.conftest import random_spd


def finite_difference_jacobian(x, u, dt, h=1e-6):
    """Central differences of dynamics.drift, column by column."""
    J = np.zeros((len(x), len(x)))
    for c in range(len(x)):
        e = np.zeros(len(x))
        e[c] = h
        J[:, c] = (dynamics.drift(x + e, u, dt) - dynamics.drift(x - e, u, dt)) / (2 * h)
    return J


def random_states(rng, count=200):
    for _ in range(count):
        x = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-4 * np.pi, 4 * np.pi),
                      rng.uniform(-3, 5)])
        yield x, np.array([rng.uniform(-5, 5), rng.uniform(-1, 1)]), float(rng.uniform(0.01, 1.0))


# --- the Jacobian and the prediction ---------------------------------------------------------
def test_jacobian_equals_a_finite_difference_jacobian_of_the_dubins_step():
    rng = np.random.default_rng(19)
    for x, u, dt in random_states(rng):
        J = dynamics.jacobian(x, u, dt)
        np.testing.assert_allclose(J, finite_difference_jacobian(x, u, dt), rtol=0, atol=1e-7)
        # only the heading column differs from the paper's F
        assert np.array_equal(np.delete(J, 2, axis=1), np.delete(dynamics.F_DUBINS, 2, axis=1))


def test_extended_prediction_uses_the_finite_difference_jacobian_and_the_same_mean():
    rng = np.random.default_rng(1919)
    Q = np.diag([1e-3, 1e-3, 1e-4, 1e-3])
    for x, u, dt in random_states(rng, 100):
        P = random_spd(rng, 4)
        xe, Pe = dynamics.predict(x, P, u, dt, Q, "ekf")
        Jfd = finite_difference_jacobian(x, u, dt)
        np.testing.assert_allclose(Pe, Jfd @ P @ Jfd.T + Q, rtol=0, atol=1e-7 * max(1.0, np.abs(P).max()))
        assert np.array_equal(Pe, Pe.T)
        # the mean is the Dubins step at the estimate under either model, bit for bit
        xp, Pp = dynamics.predict(x, P, u, dt, Q, "paper")
        assert np.array_equal(xe, xp) and np.array_equal(xe, dynamics.drift(x, u, dt))
        # the paper's model is exactly the prediction the filters ran before the option existed
        xo, Po = kalman.predict(x, P, dynamics.F_DUBINS, Q, dynamics.input_matrix(float(x[2]), dt) @ u)
        assert np.array_equal(xp, xo) and np.array_equal(Pp, Po)
    with pytest.raises(ValueError, match="prediction model"):
        dynamics.predict(x, P, u, dt, Q, "ukf")


def test_heading_uncertainty_widens_the_position_covariance_only_with_ekf():
    """A target nobody senses: m predictions from a heading variance s2 alone. Closed form of the
    extended prediction (Q = 0, theta_tilde = 0, so the heading stays put): the position error is
    m v dt (-sin theta, cos theta) times the heading error, so P_xy = s2 (m v dt)^2 n n^T."""
    theta, v, dt, s2, m = 0.7, 2.0, 0.1, 0.01, 50
    x = np.array([0.0, 0.0, theta, v])
    P0 = np.diag([0.0, 0.0, s2, 0.0])
    u = np.array([v, 0.0])
    Q = np.zeros((4, 4))
    out = {}
    for model in dynamics.MODELS:
        xm, P = x, P0
        for _ in range(m):
            xm, P = dynamics.predict(xm, P, u, dt, Q, model)
        out[model] = P
    nrm = np.array([-np.sin(theta), np.cos(theta)])
    np.testing.assert_allclose(out["ekf"][:2, :2], s2 * (m * v * dt) ** 2 * np.outer(nrm, nrm), atol=1e-12)
    assert not out["paper"][:2, :2].any()


def test_every_filter_takes_the_model():
    """The centralized filter, the matrix-form team and the robots' scenario all follow target.model."""
    s = config.load("unsensed", {"target": {"model": "ekf"}})
    assert s.target.model == "ekf" and config.load("unsensed").target.model == "paper"
    Q, u, dt = s.target.Q_matrix, s.target.u, s.time.dt
    x0, P0 = np.array(s.prior.x0), s.prior.P0_matrix
    for model in dynamics.MODELS:
        xc, Pc = CentralizedFilter(x0, P0, Q, u, dt, model).step([])
        team = fusion.TeamFilter(3, x0, P0, Q, u, dt, np.eye(4), model=model)
        xt, Pt = team.step(np.full((3, 3), 1 / 3), 2, [None] * 3, [np.eye(4)] * 3)
        xe, Pe = dynamics.predict(x0, P0, u, dt, Q, model)
        np.testing.assert_allclose(Pc, Pe, rtol=1e-12)
        np.testing.assert_allclose(Pt[0], Pe, rtol=1e-10)
        np.testing.assert_allclose(xc, xe, rtol=1e-12)
    with pytest.raises(ValueError, match="prediction model"):
        CentralizedFilter(x0, P0, Q, u, dt, "ukf")


# --- configuration ---------------------------------------------------------------------------
@pytest.mark.parametrize("value,words", [("ukf", "'paper' or 'ekf'"), (3, "a string")])
def test_a_bad_model_names_the_field(value, words):
    with pytest.raises(ConfigError) as exc:
        config.load(overrides={"target": {"model": value}})
    assert exc.value.field == "target.model" and words in str(exc.value)


def test_the_stored_scenario_omits_the_default_model_and_round_trips():
    paper = config.load("paper-n5")
    assert "model" not in paper.to_dict()["target"]
    ekf = paper.replace(target={"model": "ekf"})
    assert ekf.to_dict()["target"]["model"] == "ekf"
    for s in (paper, ekf):
        assert config.Scenario.from_dict(json.loads(s.to_json()), name=s.name) == s


def test_unsensed_preset_leaves_the_target_unsensed_for_long_stretches():
    s = config.load("unsensed")
    assert s.sensing.d_sen == 8.0 and not s.formation.synthesize and s.n == 6
    db = run_in_memory(s.replace(time={"T": 140}, team={"L": 0})).db
    nobody = ~db.per_epoch("sensed").any(axis=1)
    assert nobody[40:120].all() and not nobody[:20].any() and nobody.sum() >= 90


# --- the paper's model records exactly what it recorded before --------------------------------
#: the deterministic contents of these runs, recorded by the code of commit 74461ed (main before
#: issue 19 was merged) on an AMD EPYC machine (AVX2; numpy 2.4.6 and OpenBLAS 0.3.31, which
#: picks its Haswell kernels there). Not a hash: the same code gave other bytes on the Intel
#: machine of an earlier session (AVX-512 kernels), and with OPENBLAS_CORETYPE=Sandybridge on the
#: AMD one, where every float moved by at most 4.3e-13 relative and nothing else changed
#: (measured 2026-12-17); another numpy may bring other kernels. Made in a worktree of 74461ed:
#: ``common.runner.run_in_memory(common.config.load(preset, overrides), path)``, then
#: ``common.rundb.deterministic_contents(path)`` of each case, json.dumps and xz.
BEFORE_ISSUE_19_DATA = Path(__file__).with_name("data") / "before_issue_19.json.xz"
BEFORE_ISSUE_19 = {
    "paper-greedy": ("paper-n5", {"time": {"T": 60}, "deterioration": {"every": 20}, "run": {"seed": 3}}),
    "hybrid-tccg": ("paper-n5", {"time": {"T": 40}, "team": {"fusion": "hybrid"}, "deterioration": {"every": 15},
                                 "reconfig": {"strategy": "tccg"}, "formation": {"synthesize": False},
                                 "run": {"seed": 7}}),
    "unsensed-line": ("paper-n6", {"time": {"T": 80}, "sensing": {"d_sen": 8.0}, "formation": {"synthesize": False},
                                   "run": {"seed": 11}}),
}
#: a float written by json (a point or an exponent): all the kernels may change
FLOAT = re.compile(r"-?\d+\.\d+(?:[eE][-+]?\d+)?|-?\d+[eE][-+]?\d+")
KERNEL_RTOL, KERNEL_ATOL = 1e-10, 1e-15  # 4.3e-13 relative measured between two kernels


def _text(contents) -> str:
    return json.dumps(contents, separators=(",", ":"))


@functools.cache
def _before_issue_19() -> dict[str, str]:
    """Case -> the recording's contents as JSON text (read once)."""
    return {case: _text(c) for case, c in json.loads(lzma.decompress(BEFORE_ISSUE_19_DATA.read_bytes())).items()}


def _far_apart(got: str, want: str) -> list[str]:
    """Where two contents' JSON texts differ other than by floats within KERNEL_RTOL (relative,
    beside KERNEL_ATOL): everything else (every integer, text, key and its order, whether a
    value is written as an integer or a float, a float inside a stored JSON string) exact."""
    if FLOAT.split(got) != FLOAT.split(want):
        at = len(os.path.commonprefix((got, want)))
        return [f"not only floats: at character {at}, {got[max(0, at - 40):at + 40]!r} != "
                f"{want[max(0, at - 40):at + 40]!r}"]
    return [f"float {i}: {a} != {b}" for i, (a, b) in enumerate(zip(FLOAT.findall(got), FLOAT.findall(want)))
            if abs(float(a) - float(b)) > KERNEL_RTOL * max(abs(float(a)), abs(float(b))) + KERNEL_ATOL]


def test_the_comparison_with_the_recording_catches_a_change_and_forgives_only_the_kernels():
    """The oracle's own check: a float moved by 1e-13 relative passes (other kernels), by 1e-8 or
    from 0 to 1e-12 fails, wherever it is (a column or inside a stored JSON string); an integer
    changed, an integer written as a float, a key reordered inside a stored string, a row left
    out: each fails."""
    want = _before_issue_19()["unsensed-line"]
    c = json.loads(want)
    assert _far_apart(want, want) == []
    column = next(i for i, v in enumerate(c["centralized"][40]) if isinstance(v, float) and abs(v) > 1e-3)

    def nudged(factor: float = 1.0, inside: bool = False, zero_to: float | None = None) -> str:
        got = json.loads(want)
        row = got["centralized"][40]
        if inside:  # the estimate is a stored JSON string: its first float
            x = json.loads(row[1])
            x[0] *= factor
            row[1] = json.dumps(x)
        elif zero_to is not None:
            cov = json.loads(row[2])
            assert cov[0][1] == 0.0
            cov[0][1] = zero_to
            row[2] = json.dumps(cov)
        else:
            row[column] *= factor
        return _text(got)

    assert _far_apart(nudged(1 + 1e-13), want) == [] and _far_apart(nudged(1 + 1e-13, inside=True), want) == []
    assert _far_apart(nudged(1 + 1e-8), want) and _far_apart(nudged(1 + 1e-8, inside=True), want)
    assert _far_apart(nudged(zero_to=1e-12), want)
    got = json.loads(want)
    got["measurements"][7][0] += 1
    assert _far_apart(_text(got), want)
    got = json.loads(want)
    got["measurements"][7][0] = float(got["measurements"][7][0])  # 1 -> 1.0: equal in Python, not here
    assert got == json.loads(want) and _far_apart(_text(got), want)
    got = json.loads(want)
    meta = dict(got["meta"])
    key = next(k for k, v in meta.items() if str(v).startswith("{"))
    at = next(i for i, r in enumerate(got["meta"]) if r[0] == key)
    got["meta"][at][1] = json.dumps(dict(reversed(list(json.loads(meta[key]).items()))))
    assert _far_apart(_text(got), want)
    got = json.loads(want)
    del got["estimates"][-1]
    assert _far_apart(_text(got), want)


def _pinned_kernels() -> dict[str, str]:
    """The environment for a run with the recording's kernels where this CPU runs them (x86-64
    with AVX2 and FMA): OpenBLAS's Haswell ones, and numpy's own SIMD loops at X86_V3 (no
    AVX-512), as numpy 2.4 and OpenBLAS 0.3.31 picked them on the recording's machine."""
    flags: set[str] = set()
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("flags"):
                flags = set(line.split(":", 1)[1].split())
                break
    env = dict(os.environ)
    if platform.machine() in ("x86_64", "AMD64") and {"avx2", "fma"} <= flags:
        env["OPENBLAS_CORETYPE"] = "Haswell"
        env["NPY_DISABLE_CPU_FEATURES"] = "X86_V4 AVX512_ICL AVX512_SPR"
    return env


RUN_CASES = """
import json, sys
from common.scenario import config
from orchestration.engine import run_in_memory
from orchestration.rundb import deterministic_contents
folder, cases = sys.argv[1], json.loads(sys.argv[2])
out = {}
for case, (preset, overrides) in cases.items():
    path = f"{folder}/{case}.sqlite"
    run_in_memory(config.load(preset, overrides), path).db.close()
    out[case] = deterministic_contents(path)
print(json.dumps(out))
"""


@pytest.fixture(scope="module")
def paper_runs(tmp_path_factory) -> tuple[dict[str, str], str | None]:
    """Case -> this code's contents as JSON text, run in a process with the recording's kernels
    pinned where the CPU allows; and the pinned core type (None: this machine's own)."""
    def run(env: dict[str, str]) -> subprocess.CompletedProcess:
        return subprocess.run([sys.executable, "-c", RUN_CASES, str(tmp_path_factory.mktemp("paper")),
                               json.dumps(BEFORE_ISSUE_19)], cwd=Path(__file__).resolve().parents[1], env=env,
                              capture_output=True, text=True, timeout=240)

    env = _pinned_kernels()
    res = run(env)
    if res.returncode != 0 and "OPENBLAS_CORETYPE" in env:  # a numpy that refuses the cap, say: unpinned
        env = dict(os.environ)
        res = run(env)
    assert res.returncode == 0, res.stderr
    return {case: _text(c) for case, c in json.loads(res.stdout).items()}, env.get("OPENBLAS_CORETYPE")


@pytest.mark.parametrize("case", sorted(BEFORE_ISSUE_19))
def test_paper_model_run_database_is_byte_identical_to_before(case, paper_runs):
    """Byte for byte where the run gets the recording's kernels (here: 74461ed's code and this
    one gave the same bytes, with Haswell kernels and, against each other, with Sandybridge ones).
    Where it cannot (another CPU, another numpy, where pinning the kernels is not enough), every float to
    KERNEL_RTOL and everything else exact, and a warning says so: a hard byte check there would
    fail CI for the machine, not for the code."""
    runs, pinned = paper_runs
    got, want = runs[case], _before_issue_19()[case]
    if got != want:
        apart = _far_apart(got, want)
        assert not apart, f"{len(apart)} differences, first: {apart[:5]}"
        warnings.warn(f"{case}: the paper model's run database equals the recording before issue 19 in every "
                      f"float to {KERNEL_RTOL:g} relative, the rest exactly, but not byte for byte "
                      f"({'kernels pinned to ' + pinned if pinned else 'kernels not pinned on this CPU'}: "
                      "this machine's floating point is not the recording's)", stacklevel=1)


def test_the_ekf_model_changes_the_filters_only(tmp_path):
    """The same run under ekf differs (it is a real option), in the filters only."""
    preset, overrides = BEFORE_ISSUE_19["unsensed-line"]
    contents = {}
    for model in ("paper", "ekf"):
        path = tmp_path / f"{model}.sqlite"
        run_in_memory(config.load(preset, {**overrides, "target": {"model": model}}), path).db.close()
        contents[model] = deterministic_contents(path)
    paper, ekf = contents["paper"], contents["ekf"]
    assert ekf["truth"] == paper["truth"] and ekf["measurements"] == paper["measurements"]
    assert ekf["centralized"] != paper["centralized"] and ekf["estimates"] != paper["estimates"]


# --- consistency where nobody senses the target ---------------------------------------------
SEEDS = 20
T_MC = 130  # the first unsensed stretch: epochs ~30-127


def recorded(db, n):
    """A run's measurements (z or None, R) per epoch and robot, its plans' weights by activation
    epoch, and its truth, parsed once."""
    from orchestration.rundb import loads

    zs, Rs = {}, {}
    for k, i, sensed, z, R, _ in db.table("measurements"):
        zs.setdefault(k, [None] * n)[i] = loads(z) if sensed else None
        Rs.setdefault(k, [None] * n)[i] = loads(R)
    plans = {p["activate_at"]: loads(p["weights"]) for p in db.plans() if p["ver"] > 0}
    return zs, Rs, loads(db.plans()[0]["weights"]), plans, db.truth_states()


def replay_team(s, rec, rule, model):
    """The matrix-form team filter (common.maths.fusion.TeamFilter, the robots' filter: see
    test_engine_team_equals_matrix_form_filter_under_ekf) fed a run's recorded measurements and
    plans (:func:`recorded`), under ``rule`` and ``model``. Returns every tracker's NEES, (T, n)."""
    zs, Rs, A, plans, truth = rec
    tf = fusion.TeamFilter(s.n, s.prior.x0, s.prior.P0_matrix, s.target.Q_matrix, s.target.u, s.time.dt,
                           s.sensing.H_matrix, rule, model=model)
    out = np.zeros((s.time.T, s.n))
    for k in range(s.time.T):
        A = plans.get(k, A)
        x, P = tf.step(A, s.team.L, zs[k], Rs[k])
        out[k] = [kalman.nees(x[i], P[i], truth[k]) for i in range(s.n)]
    return out


def replay_central(s, rec, model):
    """The centralized filter under ``model`` fed a run's recorded measurements: NEES, shape (T,)."""
    zs, Rs, _, _, truth = rec
    cf = CentralizedFilter(s.prior.x0, s.prior.P0_matrix, s.target.Q_matrix, s.target.u, s.time.dt, model)
    H = s.sensing.H_matrix
    return np.array([kalman.nees(*cf.step([(z, H, R) for z, R in zip(zs[k], Rs[k]) if z is not None]), truth[k])
                     for k in range(s.time.T)])


@pytest.fixture(scope="module")
def monte_carlo():
    """20 engine runs of the unsensed preset under ekf (seeds 0..19, T = 130: up to the end of the
    first unsensed stretch, epochs ~30-127).

    For speed the engine runs with L = 0: the consensus rounds change neither the measurements
    nor the centralized filter. The paper model's centralized filter and the team's L = 15
    filters (both rules, both models) are replayed on the recorded measurements and plans; the
    replays are checked against the engine (the centralized one below, the team's in
    test_engine_team_equals_matrix_form_filter_under_ekf). bench/bench_ekf.py measures the same
    from 80 full engine runs of T = 300 (BENCHMARKS.md, "Issue 19: EKF model")."""
    central = {m: np.zeros((SEEDS, T_MC)) for m in dynamics.MODELS}
    team = {(m, r): np.zeros((SEEDS, T_MC, 6)) for m in dynamics.MODELS for r in fusion.RULES}
    sensed = np.zeros((SEEDS, T_MC, 6), bool)
    replay = config.load("unsensed", {"time": {"T": T_MC}})
    for seed in range(SEEDS):
        s = config.load("unsensed", {"target": {"model": "ekf"}, "time": {"T": T_MC}, "team": {"L": 0},
                                     "run": {"seed": seed}})
        db = run_in_memory(s).db
        rec = recorded(db, 6)
        central["ekf"][seed] = db.centralized_column("nees")
        central["paper"][seed] = replay_central(replay, rec, "paper")
        sensed[seed] = db.per_epoch("sensed").astype(bool)
        for model, rule in team:
            team[(model, rule)][seed] = replay_team(replay, rec, rule, model)
        if seed == 0:
            np.testing.assert_allclose(replay_central(replay, rec, "ekf"), central["ekf"][0], rtol=1e-9)
            paper = run_in_memory(config.load("unsensed", {"time": {"T": T_MC}, "team": {"L": 0}})).db
            assert paper.table("measurements") == db.table("measurements")
            np.testing.assert_allclose(central["paper"][0], paper.centralized_column("nees"), rtol=1e-9)
    unsensed = ~sensed.any(axis=(0, 2))  # no robot sensed the target in any of the runs
    assert unsensed.sum() >= 70  # measured: 81
    return central, team, unsensed


def test_centralized_filter_is_consistent_unsensed_with_ekf_and_not_with_the_paper_model(monte_carlo):
    """ANEES (Monte-Carlo mean over 20 runs at each epoch, then over the unsensed epochs) against
    the chi-square 95 % band of a 20-run average of 4-dof NEES."""
    central, _, unsensed = monte_carlo
    lo, hi = metrics.nees_band(4, SEEDS)
    ekf, paper = metrics.anees(central["ekf"], unsensed), metrics.anees(central["paper"], unsensed)
    print(f"centralized ANEES on {unsensed.sum()} unsensed epochs: paper {paper:.2f}, ekf {ekf:.2f}, "
          f"band [{lo:.2f}, {hi:.2f}]")
    assert lo <= ekf <= hi
    assert paper > hi


def test_worst_tracker_under_ekf_is_never_overconfident_unsensed_and_the_paper_model_is(monte_carlo):
    """The worst tracker's ANEES on the unsensed epochs, under both fusion rules.

    hybrid: with ekf inside the band (it follows the centralized filter), above it with the
    paper's model. paper rule: with ekf *below* the band, i.e. conservative: the paper's consensus
    on information leaves every tracker about 1/n of the team's measurement information
    (common.maths.fusion), which no prediction model changes; so for that rule the claim is one-sided
    (not overconfident). With the paper's model the same conservatism hides part of the
    overconfidence: over this first stretch the worst tracker is at the band's top (measured
    5.10), over a whole lap (T = 300, both stretches, bench/bench_ekf.py) above it (6.49); here
    it must be at least 1.8 times ekf's (measured 1.98)."""
    _, team, unsensed = monte_carlo
    lo, hi = metrics.nees_band(4, SEEDS)
    worst = {key: float(metrics.anees(v, unsensed).max()) for key, v in team.items()}
    print("worst tracker ANEES unsensed:", {k: round(v, 2) for k, v in worst.items()}, (round(lo, 2), round(hi, 2)))
    assert lo <= worst[("ekf", "hybrid")] <= hi
    assert worst[("paper", "hybrid")] > hi
    assert worst[("ekf", "paper")] <= hi
    assert worst[("paper", "paper")] > 1.8 * worst[("ekf", "paper")]


@pytest.mark.parametrize("rule", fusion.RULES)
def test_engine_team_equals_matrix_form_filter_under_ekf(rule):
    """The robots' filter under ekf (in memory, every message through the node code) is the
    matrix-form filter fed the recorded measurements and plans."""
    s = config.load("unsensed", {"target": {"model": "ekf"}, "team": {"fusion": rule}, "time": {"T": 70},
                                 "deterioration": {"every": 25}, "run": {"seed": 4}})
    db = run_in_memory(s).db
    assert len(db.plans()) == 3
    np.testing.assert_allclose(replay_team(s, recorded(db, s.n), rule, "ekf"), db.per_epoch("nees"),
                               rtol=1e-8, atol=1e-9)


def test_the_study_runs_either_model_under_its_own_file_names():
    from orchestration import study, study_runs

    for model in ("paper", "ekf"):
        cfg = study.StudyConfig(sizes=(5,), sequences=1, T=20, model=model, compare_fusion="hybrid")
        jobs = study_runs.jobs(cfg)
        assert {j.model for j in jobs} == {model} and len(jobs) == 16
        for job in jobs:
            assert job.name.endswith("-ekf") == (model == "ekf")
            assert study_runs.job_scenario(cfg, job).target.model == model
    assert study.Job(5, "random", 0, "tccg", "hybrid", "ekf").name == "n5-random-s00-tccg-hybrid-ekf"
    assert study.Job(5, "random", 0, "tccg").name == "n5-random-s00-tccg"  # the paper's cache is reused
