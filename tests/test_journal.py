"""Issue 16, items 1 and 2: the improvement in Table II's units (the mean log ratio over event
windows) against hand computations, and the authors' journal protocol as presets (their event
schedule, their deterioration draw)."""

import math

import numpy as np
import pytest

from common.errors import ConfigError
from common.maths import randomness, sensing
from common.scenario import config
from orchestration import study, study_runs, study_tables
from orchestration.rundb import open_existing
from target_sim.node import TargetNode
from target_sim.schedule import deterioration_schedule

SHORT = study.StudyConfig(preset="journal", sizes=(5,), sequences=2, T=20, L=10, kinds=("random",))


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    """One short in-memory run per strategy and sequence of journal-n5 (T = 20: events at 1, 10, 19)."""
    out = tmp_path_factory.mktemp("journal")
    (out / "runs").mkdir()
    results = {job.name: study_runs.run_job(SHORT, job, out) for job in study_runs.jobs(SHORT)}
    return out, results


def _db_values(out, seq, strategy):
    """Per epoch, straight from the run database: max_i Tr P_i, the robots' mean of ln(error),
    the coverage; and the recorded event epochs."""
    db = open_existing(out / "runs" / f"{study.Job(5, 'random', seq, strategy, preset='journal').name}.sqlite")
    tr, err = db.per_epoch("trace_P"), db.per_epoch("err")
    T, n = tr.shape
    max_tr = [max(float(tr[k, i]) for i in range(n)) for k in range(T)]
    mean_log_err = [sum(math.log(float(err[k, i])) for i in range(n)) / n for k in range(T)]
    cov = study_runs.coverage_series(db).tolist()
    events = sorted({e["k"] for e in db.events()})
    db.conn.close()
    return max_tr, mean_log_err, cov, events


def test_the_log_ratio_equals_a_hand_computation_on_recorded_runs(recorded):
    out, results = recorded
    table = {r["strategy"]: r for r in study.improvement_table(results, SHORT, "random")}
    base = {seq: _db_values(out, seq, "none") for seq in range(SHORT.sequences)}
    events = base[0][3]
    assert events == [1, 10, 19] == study.event_epochs(SHORT, 5, "random")
    windows = [(1, 10), (10, 19), (19, 20)]  # from one event to the next, the last to T
    for strat in ("greedy", "accg", "tccg"):
        mine = {seq: _db_values(out, seq, strat) for seq in range(SHORT.sequences)}
        assert all(mine[s][3] == events for s in mine)  # paired: the same event epochs
        expect_tr, expect_err, expect_cov = [], [], []
        for a, b in windows:
            # the authors' pooling: every (sequence, epoch) of the window in one list, then its mean
            pooled_tr = [math.log(base[s][0][k]) - math.log(mine[s][0][k]) for s in base for k in range(a, b)]
            pooled_err = [base[s][1][k] - mine[s][1][k] for s in base for k in range(a, b)]
            at_end = [math.log(abs(base[s][2][b - 1])) - math.log(abs(mine[s][2][b - 1])) for s in base]
            expect_tr.append(sum(pooled_tr) / len(pooled_tr))
            expect_err.append(sum(pooled_err) / len(pooled_err))
            expect_cov.append(sum(at_end) / len(at_end))
        row = table[strat]
        assert row["log_trace_P_per_event"] == pytest.approx(expect_tr, rel=1e-12, abs=1e-14)
        assert row["log_trace_P"][0] == pytest.approx(sum(expect_tr) / 3, rel=1e-12, abs=1e-14)
        assert row["log_error"][0] == pytest.approx(sum(expect_err) / 3, rel=1e-10, abs=1e-12)
        assert row["log_coverage"][0] == pytest.approx(sum(expect_cov) / 3, rel=1e-12, abs=1e-14)
        # the ratio of the old table is still there, unchanged in meaning
        ratios = [np.mean(base[s][0]) / np.mean(mine[s][0]) for s in base]
        assert row["trace_P"][0] == pytest.approx(np.mean(ratios), rel=1e-12)
        # coverage is negative here (overlap outweighs area): the ratio is |C_none| / |C_strategy|
        assert max(max(base[s][2]) for s in base) < 0 and not row["coverage_positive"]
        cov_ratios = [abs(np.mean(base[s][2])) / abs(np.mean(mine[s][2])) for s in base]
        assert row["coverage"][0] == pytest.approx(np.mean(cov_ratios), rel=1e-12)


def test_log_improvement_of_a_constant_factor_is_its_log():
    rng = np.random.default_rng(4)
    none = rng.uniform(0.5, 5.0, size=(7, 40))
    for c in (0.0, 0.3, 2.369):
        out = study_tables.log_improvement(none, none * math.exp(-c), [5, 17, 30])
        assert out["mean"] == pytest.approx(c, abs=1e-12)
        assert out["per_event"] == pytest.approx([c] * 3, abs=1e-12)
        assert out["ci"] == pytest.approx(0.0, abs=1e-12)
        # higher is better (coverage): a strategy e^c times larger is +c
        up = study_tables.log_improvement(none, none * math.exp(c), [5, 17, 30], higher_is_better=True,
                                          at_window_end=True)
        assert up["mean"] == pytest.approx(c, abs=1e-12)
    # a negative trace (the authors' filter) counts by its absolute value
    assert study_tables.log_improvement(-none, none / 2, [3])["mean"] == pytest.approx(math.log(2))
    assert study_tables.event_windows([30, 5, 17, 99], 40) == [(5, 17), (17, 30), (30, 40)]


def test_log_improvement_ci_is_the_t_interval_over_sequences():
    rng = np.random.default_rng(9)
    none = rng.uniform(1.0, 3.0, size=(5, 30))
    strategy = rng.uniform(1.0, 3.0, size=(5, 30))
    out = study_tables.log_improvement(none, strategy, [0, 10, 20])
    d = np.log(none) - np.log(strategy)
    per_trial = np.mean([d[:, 0:10].mean(axis=1), d[:, 10:20].mean(axis=1), d[:, 20:30].mean(axis=1)], axis=0)
    assert out["per_trial"] == pytest.approx(per_trial.tolist())
    assert out["mean"] == pytest.approx(per_trial.mean())
    assert out["ci"] == pytest.approx(2.7764451051977987 * per_trial.std(ddof=1) / math.sqrt(5))  # t(0.975, 4)


@pytest.mark.parametrize("n, every", [(5, 9), (6, 5), (7, 4)])
def test_the_journal_event_schedule_is_the_authors_formula(n, every):
    s = config.load(f"journal-n{n}")
    assert math.ceil(50 / (n * (n - 1) / 2 - n + 1)) == every == config.journal_every(n)
    epochs = [k for k, _ in deterioration_schedule(s, np.random.default_rng(0))]
    assert epochs == [1 + k * every for k in range(50) if 1 + k * every < 50]
    assert epochs == list(range(1, 50, every))  # the authors' fail_int
    assert (s.time.T, s.time.dt, s.team.L, s.team.n, s.team.fusion) == (50, 1.0, 10, n, "paper")
    assert np.array_equal(s.target.Q_matrix, np.eye(4)) and np.array_equal(s.sensing.R0_matrix, np.eye(4))
    assert (s.deterioration.draw, s.deterioration.scale) == ("uniform", 3.0)
    # the ±30 field of view: the box is the cube ±30, and d_sen reaches the ±30 square from any of its points
    assert s.formation.box_min == (-30.0, -30.0, -30.0) and s.formation.box_max == (30.0, 30.0, 30.0)
    corners = np.array([[x, y, z] for x in (-30, 30) for y in (-30, 30) for z in (-30, 30)], float)
    far = max(np.linalg.norm(c - np.array([-c[0], -c[1], 0.0])) for c in corners)
    assert far <= s.sensing.d_sen


def test_the_uniform_draw_has_the_authors_moments():
    rng = np.random.default_rng(2026)
    m, draws = 4, 20000
    total = np.zeros((m, m))
    for _ in range(draws):
        D = sensing.deteriorate(np.zeros((m, m)), rng, 3.0, "uniform")
        total += D
    mean = total / draws
    # (M M^T)_ii = sum_j r_ij^2, E[r^2] = 3 for r ~ U[0, 3); off the diagonal E[r]^2 = 2.25
    assert np.diag(mean) / m == pytest.approx([3.0] * m, abs=0.03)
    off = mean[~np.eye(m, dtype=bool)] / m
    assert off == pytest.approx([2.25] * (m * m - m), abs=0.03)


def test_the_target_draws_the_uniform_deterioration_from_the_scenarios_stream():
    s = config.load("journal-n5", {"run": {"seed": 77}})
    target = TargetNode(s)
    target.emit_epoch(0)
    target.emit_epoch(1)  # the first event
    robot = deterioration_schedule(s, randomness.stream(77, "schedule"))[0][1]
    M = randomness.stream(77, "deterioration").uniform(0.0, 3.0, size=(4, 4))
    expect = np.eye(4) + M @ M.T
    assert np.allclose(target.R[robot], 0.5 * (expect + expect.T), rtol=0, atol=1e-12)
    assert all(np.array_equal(target.R[i], np.eye(4)) for i in range(5) if i != robot)


def test_the_gaussian_draw_is_the_default_and_unchanged():
    R = np.diag([0.5, 0.5, 0.05, 0.2])
    M = np.random.default_rng(3).normal(0.0, 1.0, size=(4, 4))
    expect = 0.5 * ((R + M @ M.T) + (R + M @ M.T).T)
    assert np.array_equal(sensing.deteriorate(R, np.random.default_rng(3), 1.0), expect)
    paper = config.load("paper")
    assert paper.deterioration.draw == "gaussian" and "draw" not in paper.to_dict()["deterioration"]
    journal = config.load("journal-n6")
    assert journal.to_dict()["deterioration"]["draw"] == "uniform"
    assert config.Scenario.from_dict(journal.to_dict()) == journal


@pytest.mark.parametrize("overrides, field", [
    ({"deterioration": {"draw": "beta"}}, "deterioration.draw"),
    ({"deterioration": {"draw": 3}}, "deterioration.draw"),
    ({"deterioration": {"scale": -3.0, "draw": "uniform"}}, "deterioration.scale"),
    ({"deterioration": {"first": -1}}, "deterioration.first"),
    # a first event past the run: accepted, and the run had none (as events past T are refused)
    ({"deterioration": {"first": 50}}, "deterioration.first"),
    ({"deterioration": {"first": 400, "mode": "same", "robot": 1}, "time": {"T": 300}}, "deterioration.first"),
])
def test_bad_deterioration_values_name_the_field(overrides, field):
    with pytest.raises(ConfigError) as exc:
        config.load("journal-n7", overrides)
    assert exc.value.field == field


def test_a_first_event_within_the_run_or_without_events_is_accepted():
    assert config.load("journal-n7", {"deterioration": {"first": 49}}).time.T == 50
    assert config.load("journal-n7", {"deterioration": {"first": 50, "mode": "none"}}).deterioration.mode == "none"


def test_the_journal_flag_refuses_sizes_without_a_preset(capsys):
    with pytest.raises(SystemExit):
        study.main(["--journal", "--sizes", "8", "--out", "/nonexistent/never-written"])
    assert "journal presets are n = 5, 6, 7" in capsys.readouterr().err
