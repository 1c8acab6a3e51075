"""Issue 16, item 4: the ablation table's arithmetic against a hand computation on small synthetic
results, its jobs, and the paper's claims in both units (ties fail)."""

import math

import numpy as np
import pytest

from orchestration import study_ablation, study_tables
from orchestration.study_runs import Job, StudyConfig, event_epochs

CFG = StudyConfig(preset="journal", sizes=(5,), sequences=3, T=20, L=10, strategies=("none", "greedy", "tccg"),
                  kinds=("random",))
WINDOWS = [(1, 10), (10, 19), (19, 20)]  # journal-n5 with T = 20: events at 1, 10, 19


def _synthetic(cfg, jobs, seed=16):
    rng = np.random.default_rng(seed)
    return {job.name: {"max_trace_P": rng.uniform(0.5, 4.0, cfg.T).tolist(),
                       "max_error": rng.uniform(0.1, 2.0, cfg.T).tolist(),
                       "gmean_error": rng.uniform(0.1, 2.0, cfg.T).tolist(),
                       "coverage": (-rng.uniform(50.0, 150.0, cfg.T)).tolist()} for job in jobs}


def _hand_log(none, mine, windows, at_end=False):
    """Per window: the mean of ln|none| - ln|mine| pooled over the window's epochs and the
    sequences (or over the sequences at its last epoch); then the mean over windows."""
    per = []
    for a, b in windows:
        ks = [b - 1] if at_end else range(a, b)
        d = [math.log(abs(none[s][k])) - math.log(abs(mine[s][k])) for s in range(len(none)) for k in ks]
        per.append(sum(d) / len(d))
    return sum(per) / len(per)


def test_the_ablation_jobs_are_each_needed_run_once():
    jobs = study_ablation.ablation_jobs(CFG)
    names = [j.name for j in jobs]
    assert len(names) == len(set(names))
    per_seq = {n for n in names if "-s00-" in n}
    assert per_seq == {
        "journal-n5-random-s00-none-authors", "journal-n5-random-s00-greedy-authors",
        "journal-n5-random-s00-tccg-authors", "journal-n5-random-s00-keep-authors",
        "journal-n5-random-s00-greedy-authors-noloop", "journal-n5-random-s00-tccg-authors-noloop",
        "journal-n5-random-s00-none", "journal-n5-random-s00-greedy", "journal-n5-random-s00-tccg",
        "journal-n5-random-s00-greedy-authors-nosynth", "journal-n5-random-s00-tccg-authors-nosynth",
        "journal-n5-random-s00-none-authors-complete", "journal-n5-random-s00-none-complete"}
    assert len(names) == 3 * len(per_seq)


def test_variants_change_only_their_fields():
    from orchestration.study_runs import job_scenario

    base = job_scenario(CFG, Job(5, "random", 0, "tccg", "authors", preset="journal")).to_dict()
    for variant, (section, field, value) in {"noloop": ("team", "authors_self_loop", "never"),
                                            "nosynth": ("formation", "synthesize", False),
                                            "complete": ("team", "initial_graph", "complete")}.items():
        d = job_scenario(CFG, Job(5, "random", 0, "tccg", "authors", preset="journal", variant=variant)).to_dict()
        assert d[section][field] == value
        d[section].pop(field)
        base_section = dict(base[section])
        base_section.pop(field, None)
        assert d[section] == base_section and {k: v for k, v in d.items() if k != section} == \
            {k: v for k, v in base.items() if k != section}


def test_the_ablation_table_equals_a_hand_computation():
    results = _synthetic(CFG, study_ablation.ablation_jobs(CFG))
    assert event_epochs(CFG, 5, "random") == [1, 10, 19]
    table = study_ablation.ablation_table(results, CFG)
    assert [a["key"] for a in table["ablations"]] == ["a", "b", "c", "d", "e", "f_authors", "f_paper"]
    rows = {r["strategy"]: r for r in table["rows"]}
    assert set(rows) == {"greedy", "tccg"}

    def runs(strategy, fusion, variant=""):
        return [results[Job(5, "random", s, strategy, fusion, preset="journal", variant=variant).name]
                for s in range(CFG.sequences)]

    expect = {  # (column, row) -> (baseline runs, the column's runs)
        ("a", "tccg"): (runs("none", "authors"), runs("tccg", "authors")),
        ("b", "greedy"): (runs("none", "authors"), runs("keep", "authors")),
        ("b", "tccg"): (runs("none", "authors"), runs("keep", "authors")),
        ("c", "greedy"): (runs("none", "authors"), runs("greedy", "authors", "noloop")),
        ("d", "tccg"): (runs("none", "paper"), runs("tccg", "paper")),
        ("e", "greedy"): (runs("none", "authors"), runs("greedy", "authors", "nosynth")),
        ("f_authors", "tccg"): (runs("none", "authors"), runs("none", "authors", "complete")),
        ("f_paper", "greedy"): (runs("none", "paper"), runs("none", "paper", "complete")),
    }
    for (col, strat), (none, mine) in expect.items():
        cell = rows[strat]["cells"][col]
        tr_n, tr_m = [r["max_trace_P"] for r in none], [r["max_trace_P"] for r in mine]
        want = _hand_log(tr_n, tr_m, WINDOWS)
        assert cell["log_trace_P"][0] == pytest.approx(want, rel=1e-12)
        err = _hand_log([r["gmean_error"] for r in none], [r["gmean_error"] for r in mine], WINDOWS)
        assert cell["log_error"][0] == pytest.approx(err, rel=1e-12)
        cov = _hand_log([r["coverage"] for r in none], [r["coverage"] for r in mine], WINDOWS, at_end=True)
        assert cell["log_coverage"][0] == pytest.approx(cov, rel=1e-12, abs=1e-15)
        ratios = [np.mean(tr_n[s]) / np.mean(tr_m[s]) for s in range(CFG.sequences)]
        assert cell["trace_P"][0] == pytest.approx(sum(ratios) / len(ratios), rel=1e-12)
        # the 95 % t interval over the sequences' ratios (t_{0.975, 2} = 4.302653)
        sd = math.sqrt(sum((r - np.mean(ratios)) ** 2 for r in ratios) / (len(ratios) - 1))
        assert cell["trace_P"][1] == pytest.approx(4.302653 * sd / math.sqrt(len(ratios)), rel=1e-6)
        err_ratios = [np.mean(none[s]["max_error"]) / np.mean(mine[s]["max_error"]) for s in range(CFG.sequences)]
        assert cell["error"][0] == pytest.approx(np.mean(err_ratios), rel=1e-12)
        cov_ratios = [abs(np.mean(none[s]["coverage"])) / abs(np.mean(mine[s]["coverage"]))
                      for s in range(CFG.sequences)]
        assert cell["coverage"][0] == pytest.approx(np.mean(cov_ratios), rel=1e-12)
        published = {"greedy": 1.884, "tccg": 2.369}[strat]
        assert cell["share_trace_P"] == pytest.approx(want / published, rel=1e-12)
        assert cell["share_error"] == pytest.approx(err / {"greedy": 0.621, "tccg": 0.855}[strat], rel=1e-12)
    # strategy-independent columns repeat one value in every row
    assert rows["greedy"]["cells"]["b"]["log_trace_P"] == rows["tccg"]["cells"]["b"]["log_trace_P"]
    # column a is the authors' study table, column d the paper rule's: the same numbers
    for col, fusion in (("a", "authors"), ("d", "paper")):
        cfg = StudyConfig(**{**CFG.__dict__, "fusion": fusion})
        for r in study_tables.improvement_table(results, cfg, "random"):
            cell = rows[r["strategy"]]["cells"][col]
            for key in ("trace_P", "error", "coverage", "log_trace_P", "log_error", "log_coverage"):
                assert cell[key] == pytest.approx(r[key], rel=1e-12)
    lines = study_ablation.ablation_lines(table)
    assert sum(line.startswith("| 5 | TCCG |") for line in lines) == 4  # Tr(P), error, coverage, shares


def test_claims_in_both_units_hold_fail_and_a_tie_fails():
    cfg = StudyConfig(preset="journal", sizes=(5,), sequences=2, T=20, L=10,
                      strategies=("none", "greedy", "accg", "tccg"), kinds=("random",), fusion="authors")
    base = np.full(cfg.T, 4.0)
    # greedy halves Tr(P) in the first window only; TCCG divides it by 1.5 throughout; ACCG = TCCG early
    shape = {"none": base, "greedy": np.r_[base[:10] / 2, base[10:]], "tccg": base / 1.5,
             "accg": np.r_[base[:10] / 1.5, base[10:]]}
    results = {Job(5, "random", s, st, "authors", preset="journal").name: {"max_trace_P": shape[st].tolist()}
               for s in range(2) for st in shape}
    claims = {c["claim"]: c for c in study_tables.claims_in_both_units(results, cfg)}
    c1 = claims["TCCG has the lowest max Tr(P) for every team size"]
    c2 = claims["greedy is best early in a run"]
    assert c1["ratio"]["holds"] and c1["log"]["holds"]
    # log over the windows (1,10), (10,19), (19,20): TCCG ln 1.5 in each, greedy ln 2 in the first only
    assert c1["log"]["values"][5]["tccg"] == pytest.approx(math.log(1.5))
    assert c1["log"]["values"][5]["greedy"] == pytest.approx(math.log(2) / 3)
    assert c1["ratio"]["values"][5]["greedy"] == pytest.approx(4.0 / np.mean(shape["greedy"]))
    assert c2["ratio"]["holds"] and c2["log"]["holds"]
    assert c2["log"]["values"][5]["greedy"] == pytest.approx(math.log(2))
    assert c2["ratio"]["values"][5]["greedy"] == pytest.approx(2.0)  # the first window is epochs 1-9
    # a tie fails: TCCG equal to ACCG everywhere
    tie = {"max_trace_P": (base / 1.5).tolist()}
    results.update({Job(5, "random", s, "accg", "authors", preset="journal").name: tie for s in range(2)})
    c1 = study_tables.claims_in_both_units(results, cfg)[0]
    assert not c1["ratio"]["holds"] and not c1["log"]["holds"] and "a tie with ACCG" in c1["log"]["details"][0]
    level = study_tables.check_claims(results, cfg)[0]  # the mean max Tr(P) itself: a tie fails there too
    assert not level["holds"] and "a tie with ACCG" in level["details"][0]


def test_the_claims_margin_is_the_paired_difference():
    cfg = StudyConfig(preset="journal", sizes=(5,), sequences=3, T=20, L=10,
                      strategies=("none", "greedy", "tccg"), kinds=("random",), fusion="authors")
    rng = np.random.default_rng(3)
    results = {Job(5, "random", s, st, "authors", preset="journal").name:
               {"max_trace_P": rng.uniform(1, 2, 20).tolist()} for s in range(3) for st in ("none", "greedy", "tccg")}
    c1 = study_tables.claims_in_both_units(results, cfg)[0]

    def tr(s, st):
        return np.array(results[Job(5, "random", s, st, "authors", preset="journal").name]["max_trace_P"])

    diffs = [np.mean(tr(s, "none")) / np.mean(tr(s, "tccg")) - np.mean(tr(s, "none")) / np.mean(tr(s, "greedy"))
             for s in range(3)]
    assert c1["ratio"]["margin"][5][0] == pytest.approx(np.mean(diffs), rel=1e-12)
    sd = np.std(diffs, ddof=1)
    assert c1["ratio"]["margin"][5][1] == pytest.approx(4.302653 * sd / math.sqrt(3), rel=1e-6)
    logs = [_hand_log([tr(s, "none")], [tr(s, "tccg")], WINDOWS)
            - _hand_log([tr(s, "none")], [tr(s, "greedy")], WINDOWS) for s in range(3)]
    assert c1["log"]["margin"][5][0] == pytest.approx(np.mean(logs), rel=1e-10)
