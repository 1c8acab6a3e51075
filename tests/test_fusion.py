"""Fusion rules (issue 8): hybrid consensus vs the centralized filter, fastest-mixing weights,
the hybrid rule's one-step information for ACCG/TCCG."""

import numpy as np
import pytest

from common.maths import consensus, dynamics, fusion, graphs, kalman, metrics, rules
from common.maths.centralized import CentralizedFilter
from tests import reference
from tests.conftest import random_connected_graph

S = 4
X0 = np.array([10.0, 0.0, np.pi / 2, 2.0])
P0 = np.diag([4.0, 4.0, 0.5, 1.0])
Q = np.diag([1e-3, 1e-3, 1e-4, 1e-3])
U = np.array([2.0, 0.2])
DT = 0.1
H = np.eye(S)
R0 = np.diag([0.5, 0.5, 0.05, 0.2])


def _scenario_stream(n, T, seed, sense_prob=0.6):
    """Truth, measurements (None when not sensed) and per-tracker R of a seeded synthetic run."""
    rng = np.random.default_rng(seed)
    R = [R0 + (0.3 * i) * np.eye(S) * R0 for i in range(n)]  # heterogeneous sensors
    x = X0 + rng.multivariate_normal(np.zeros(S), P0)
    truth, zs = [], []
    for _ in range(T):
        x = dynamics.step(x, U, DT, Q, rng)
        truth.append(x.copy())
        sensed = rng.random(n) < sense_prob
        sensed[0] = True  # someone always sees it
        zs.append([H @ x + rng.multivariate_normal(np.zeros(S), R[i]) if sensed[i] else None for i in range(n)])
    return np.array(truth), zs, R


def _run_team(n, weights, L, zs, R, rule, scale="n"):
    tf = fusion.TeamFilter(n, X0, P0, Q, U, DT, H, rule, scale)
    xs, Ps = [], []
    for k in range(len(zs)):
        x, P = tf.step(weights, L, zs[k], R)
        xs.append(x)
        Ps.append(P)
    return np.array(xs), np.array(Ps)


def _run_central(zs, R):
    cf = CentralizedFilter(X0, P0, Q, U, DT)
    xs, Ps = [], []
    for k in range(len(zs)):
        x, P = cf.step([(z, H, R[i]) for i, z in enumerate(zs[k]) if z is not None])
        xs.append(x.copy())
        Ps.append(P.copy())
    return np.array(xs), np.array(Ps)


# --- limits -----------------------------------------------------------------------------------
@pytest.mark.parametrize("scale", fusion.SCALES)
def test_hybrid_converges_to_the_centralized_filter_as_L_grows(scale):
    n, T = 6, 40
    _, zs, R = _scenario_stream(n, T, seed=3)
    W = graphs.metropolis_weights(graphs.line_graph(n))
    xc, Pc = _run_central(zs, R)
    gaps = []
    for L in (1, 5, 20, 80, 400):
        x, P = _run_team(n, W, L, zs, R, "hybrid", scale)
        gaps.append(max(np.max(np.abs(P - Pc[:, None]) / np.abs(Pc[:, None]).max()),
                        np.max(np.abs(x - xc[:, None]))))
    assert all(b < a for a, b in zip(gaps, gaps[1:])), gaps
    assert gaps[-1] < 1e-8, gaps


def test_paper_rule_stays_far_from_the_centralized_filter_hybrid_does_not():
    """The motivation of issue 8, on a line of 6 with L = 15: Tr(P) ratios."""
    n, T = 6, 80
    _, zs, R = _scenario_stream(n, T, seed=4)
    W = graphs.metropolis_weights(graphs.line_graph(n))
    _, Pc = _run_central(zs, R)
    trc = np.trace(Pc, axis1=1, axis2=2)
    ratio = {}
    for rule in fusion.RULES:
        _, P = _run_team(n, W, 15, zs, R, rule)
        ratio[rule] = float(np.mean(np.trace(P, axis1=2, axis2=3).max(axis=1)[20:] / trc[20:]))
    assert ratio["paper"] > 2.0 and ratio["hybrid"] < 1.1, ratio


def test_both_rules_consistent_in_monte_carlo_anees():
    """20 seeds, n = 5 line, L = 15: every tracker's ANEES (Monte-Carlo average over seeds,
    then over the run) within the chi-square 95 % band of a 20-run average. Averaging over
    seeds first keeps the samples independent (epochs within a run are not)."""
    n, T, runs = 5, 60, 20
    W = graphs.metropolis_weights(graphs.line_graph(n))
    lo, hi = metrics.nees_band(S, runs)
    for rule, scale in (("paper", "n"), ("hybrid", "n"), ("hybrid", "capped")):
        nees = np.zeros((runs, T, n))
        for seed in range(runs):
            truth, zs, R = _scenario_stream(n, T, seed=100 + seed)
            x, P = _run_team(n, W, 15, zs, R, rule, scale)
            for k in range(T):
                nees[seed, k] = [kalman.nees(x[k, i], P[k, i], truth[k]) for i in range(n)]
        anees = nees.mean(axis=0).mean(axis=0)
        print(rule, scale, anees.round(2), (lo, hi))
        if rule == "paper":
            # the paper's rule is conservative by construction (CI of local posteriors):
            # here, with 40 % missed detections, below the band; never above it
            assert np.all(anees <= hi), (rule, anees, hi)
        else:
            assert np.all((anees >= lo) & (anees <= hi)), (rule, scale, anees, lo, hi)


# --- one tracker vs the team ------------------------------------------------------------------
def test_measurement_information_and_zero_without_measurement():
    z = np.array([1.0, 2.0, 0.5, 1.5])
    d_om, d_q = fusion.measurement_information(z, H, R0)
    np.testing.assert_allclose(d_om, np.linalg.inv(R0))
    np.testing.assert_allclose(d_q, np.linalg.solve(R0, z))
    d_om, d_q = fusion.measurement_information(None, H, R0)
    assert not d_om.any() and not d_q.any() and d_om.shape == (S, S)
    # information form of the local update: prior + the new information = Kalman update
    x, P = X0, P0
    xu, Pu = kalman.update(x, P, z, H, R0)
    om, q = kalman.to_information(x, P)
    d_om, d_q = fusion.measurement_information(z, H, R0)
    xb, Pb = kalman.from_information(om + d_om, q + d_q)
    np.testing.assert_allclose(xb, xu, rtol=1e-10)
    np.testing.assert_allclose(Pb, Pu, rtol=1e-10)


def combine_hybrid(i, weights_row, own, received):
    """The hybrid rule's round (rules.HybridRule.combine, on flat values, what the robots run) on arrays."""
    rule = rules.HybridRule(S, len(own[4]), H)
    out = rule.combine(i, consensus.weight_terms(weights_row), rule.layout.flat(*own),
                       {j: rule.layout.flat(*r) for j, r in received.items()})
    return tuple(rule.layout.arrays(out))


def test_hybrid_rule_round_is_the_array_form_bit_for_bit():
    rng = np.random.default_rng(9)
    for trial in range(100):
        n = int(rng.integers(2, 8))
        adj = random_connected_graph(rng, n, 0.5)
        W = graphs.metropolis_weights(adj)
        i = int(rng.integers(n))
        vals = {}
        for j in range(n):
            M = rng.normal(size=(S, S))
            sensed = bool(rng.random() < 0.6)
            d_om, d_q = fusion.measurement_information(rng.normal(size=S) if sensed else None, H, R0)
            vals[j] = (M @ M.T + np.eye(S), rng.normal(size=S), d_om, d_q, rng.random(n) * sensed)
        rec = {j: vals[j] for j in graphs.neighbours(adj, i) if rng.random() < 0.8}
        got, want = combine_hybrid(i, W[i], vals[i], rec), reference.combine_hybrid(i, W[i], vals[i], rec)
        for a, b in zip(got[:4], want[:4]):
            assert a.tobytes() == b.tobytes(), trial
        # the indicator: equal (the array form sums from 0.0, so a -0.0 may come out as 0.0 there)
        assert np.array_equal(got[4], want[4]), trial


def test_combine_hybrid_matches_matrix_form_and_indicator_tracks_lost_messages():
    rng = np.random.default_rng(5)
    n, L = 5, 4
    adj = graphs.ring_graph(n)
    W = graphs.metropolis_weights(adj)
    sensed = np.array([True, False, True, True, False])
    vals = []
    for i in range(n):
        M = rng.normal(size=(S, S))
        po = M @ M.T + np.eye(S)
        d_om, d_q = fusion.measurement_information(rng.normal(size=S) if sensed[i] else None, H, R0)
        vals.append((po, rng.normal(size=S), d_om, d_q, fusion.sensed_indicator(i, n, sensed[i])))
    state = list(vals)
    lost = {(2, 2, 3), (0, 4, 0)}  # (round, sender, receiver): a message missing at the deadline
    effective = []
    for l in range(L):
        E = W.copy()
        new = []
        for i in range(n):
            rec = {j: state[j] for j in graphs.neighbours(adj, i) if (l, j, i) not in lost}
            for j in graphs.neighbours(adj, i):
                if (l, j, i) in lost:  # its weight moves onto the diagonal
                    E[i, i] += E[i, j]
                    E[i, j] = 0.0
            new.append(combine_hybrid(i, W[i], state[i], rec))
        state = new
        effective.append(E)
    prod = np.eye(n)
    for E in effective:
        prod = E @ prod
    ref = fusion.hybrid_rounds(W, *[np.stack([v[m] for v in vals]) for m in range(4)], L)
    for i in range(n):
        # the indicator is row i of the *effective* product, on the sensing columns
        np.testing.assert_allclose(state[i][4], prod[i] * sensed, atol=1e-15)
        # and every pair went through the same effective weights
        for m in range(4):
            np.testing.assert_allclose(state[i][m], np.tensordot(prod[i], np.stack([v[m] for v in vals]), 1),
                                       rtol=1e-12, atol=1e-14)
    assert not np.allclose(prod, np.linalg.matrix_power(W, L))  # the loss did change the weights
    # without losses the per-tracker steps equal the matrix form
    state = list(vals)
    for _ in range(L):
        state = [combine_hybrid(i, W[i], state[i], {j: state[j] for j in graphs.neighbours(adj, i)})
                 for i in range(n)]
    for i in range(n):
        for m in range(4):
            np.testing.assert_allclose(state[i][m], ref[m][i], rtol=1e-12, atol=1e-14)
        np.testing.assert_allclose(state[i][4], np.linalg.matrix_power(W, L)[i] * sensed, atol=1e-15)


def test_capped_scale_counts_every_measurement_at_most_once():
    n, L = 7, 15
    W = graphs.metropolis_weights(graphs.line_graph(n))
    AL = np.linalg.matrix_power(W, L)
    for sensed in (np.ones(n, bool), np.array([0, 0, 1, 1, 1, 0, 0], bool), np.eye(n, dtype=bool)[6]):
        w = fusion.team_scales("capped", W, L, sensed)
        c = w[:, None] * AL * sensed[None, :]
        assert np.all(c <= 1 + 1e-12)
        np.testing.assert_allclose(c.max(axis=1), 1.0)  # and the best-reached one exactly once
    # w = n overcounts near a sensor at finite L (the reason capped exists)
    assert np.max(n * AL) > 1.5
    assert fusion.measurement_scale("capped", n, np.zeros(n)) == 0.0  # nothing reached it
    with pytest.raises(ValueError):
        fusion.measurement_scale("double", n)
    with pytest.raises(ValueError):
        fusion.TeamFilter(n, X0, P0, Q, U, DT, H, rule="average")


# --- fastest-mixing weights -------------------------------------------------------------------
def test_fastest_mixing_weights_never_slower_than_metropolis():
    from base_station.weights import fastest_mixing_weights

    rng = np.random.default_rng(8)
    for n in range(3, 13):
        for name, adj in (("line", graphs.line_graph(n)), ("ring", graphs.ring_graph(n)),
                          ("star", graphs.star_graph(n)), ("random", random_connected_graph(rng, n, p=0.35))):
            res = fastest_mixing_weights(adj)
            W = res.weights
            assert graphs.check_weights(W, adj) == [], (n, name)
            assert np.min(np.diag(W)) >= 1e-3 - 1e-9, (n, name)
            assert np.array_equal(W, W.T) and np.all(W[~adj & ~np.eye(n, dtype=bool)] == 0)
            lam_m = graphs.second_largest_eigenvalue(graphs.metropolis_weights(adj))
            assert res.lam <= lam_m + 1e-9, (n, name, res.lam, lam_m)
            assert res.lam == pytest.approx(graphs.second_largest_eigenvalue(W))
            if res.status == "optimal":
                assert res.lam == pytest.approx(res.bound, abs=1e-6)
            if name == "line":
                # Boyd, Diaconis, Parrilo, Xiao (2009): the fastest chain on a path mixes at cos(pi/n)
                # (diagonal allowed to be 0); diag >= 1e-3 costs only a little
                assert np.cos(np.pi / n) - 1e-7 <= res.lam <= np.cos(np.pi / n) + 2e-3, (n, res.lam)
            if name in ("ring", "star") and n > 4:
                assert res.lam < lam_m - 1e-4, (n, name)  # strictly better where Metropolis is not optimal


def test_fastest_mixing_rejects_bad_graphs():
    from base_station.weights import fastest_mixing_weights, weights_for

    adj = graphs.from_edges(4, [(0, 1), (2, 3)])
    with pytest.raises(ValueError, match="not connected"):
        fastest_mixing_weights(adj)
    with pytest.raises(ValueError):
        weights_for(graphs.line_graph(4), "slowest")
    np.testing.assert_array_equal(weights_for(graphs.line_graph(4), "metropolis"),
                                  graphs.metropolis_weights(graphs.line_graph(4)))


# --- ACCG / TCCG under the hybrid rule --------------------------------------------------------
def _hybrid_design(n, rng):
    """Prior information and measurement information of a team at a deterioration event."""
    priors, meas = [], []
    for i in range(n):
        M = rng.normal(size=(S, S))
        priors.append(M @ M.T + 2 * np.eye(S))
        R = R0 * (1 + 3 * rng.random())
        meas.append(fusion.measurement_information(rng.normal(size=S), H, R)[0] if i % 3 else np.zeros((S, S)))
    return np.stack(priors), np.stack(meas)


def test_one_step_information_is_the_first_hybrid_round_and_linear_in_A():
    rng = np.random.default_rng(9)
    n = 5
    po, do = _hybrid_design(n, rng)
    pq, dq = rng.normal(size=(n, S)), rng.normal(size=(n, S))
    A = graphs.metropolis_weights(graphs.line_graph(n))
    B = graphs.metropolis_weights(graphs.star_graph(n))
    om1 = fusion.one_step_information(A, po, do, float(n))
    r = fusion.hybrid_rounds(A, po, pq, do, dq, 1)
    np.testing.assert_allclose(om1, r[0] + n * r[2], rtol=1e-12)
    mix = fusion.one_step_information(0.3 * A + 0.7 * B, po, do, float(n))
    np.testing.assert_allclose(mix, 0.3 * om1 + 0.7 * fusion.one_step_information(B, po, do, float(n)), rtol=1e-12)


@pytest.mark.parametrize("kind", ["accg", "tccg"])
def test_solver_optimizes_the_hybrid_one_step_information(kind):
    from base_station import misdp, strategies
    from tests.test_misdp import instance

    rng = np.random.default_rng(10)
    n = 5
    po, do = _hybrid_design(n, rng)
    design = np.stack([fusion.design_information(p, d, float(n)) for p, d in zip(po, do)])
    adj = graphs.line_graph(n)
    inst = instance(kind, adj, design, robot=2, n_e=1)
    res = strategies.MISDPStrategy(kind).solve(inst)
    ref = misdp.enumerate_solve(inst)
    assert res.status == ref.status == "optimal"
    om1 = fusion.one_step_information(res.A, po, do, float(n))
    if kind == "accg":
        value = float(np.trace(om1[2]))  # Tr(Omega_i(1)) of the deteriorated robot
    else:
        value = float(np.mean([np.trace(np.linalg.inv(o)) for o in om1]))
    assert res.objective == pytest.approx(value, rel=1e-9)
    assert res.objective == pytest.approx(ref.objective, rel=1e-5)
    # no candidate graph with Metropolis weights does better than the exact optimum
    sign = inst.minimize_sign()
    for Pi in misdp.candidate_adjacencies(adj, 1):
        if graphs.is_connected(Pi):
            W = graphs.metropolis_weights(Pi)
            if not misdp.violations(inst, W, Pi):
                assert sign * misdp.objective(inst, W) >= sign * res.objective - 1e-6


# --- the engine (phase 2): the node code is the matrix-form filter ------------------------------
@pytest.mark.parametrize("scale,weights", [("n", "metropolis"), ("capped", "fastest")])
def test_engine_hybrid_team_equals_matrix_form_filter(scale, weights):
    """The message-passing nodes (in memory) against :class:`common.maths.fusion.TeamFilter` fed the
    recorded measurements and plans (greedy reconfigurations included)."""
    from common.scenario import config
    from orchestration.engine import run_in_memory
    from orchestration.rundb import loads

    s = config.load("paper-n5", {"time": {"T": 70}, "deterioration": {"every": 25},
                                 "team": {"fusion": "hybrid", "measurement_scale": scale, "weights": weights}})
    run = run_in_memory(s)
    db = run.db
    n, L = s.n, s.team.L
    meas = {(k, i): (sensed, z, R) for k, i, sensed, z, R, _ in db.table("measurements")}
    plans = db.plans()
    assert len(plans) == 3
    A = loads(plans[0]["weights"])
    if weights == "fastest":
        from base_station.weights import fastest_mixing_weights

        np.testing.assert_allclose(A, fastest_mixing_weights(graphs.line_graph(n)).weights, atol=1e-12)
        for p in plans[1:]:  # greedy plans use the selected weights too
            adj = loads(p["adjacency"]).astype(bool)
            np.testing.assert_allclose(loads(p["weights"]), fastest_mixing_weights(adj).weights, atol=1e-9)
    tf = fusion.TeamFilter(n, s.prior.x0, s.prior.P0_matrix, s.target.Q_matrix, s.target.u, s.time.dt,
                           s.sensing.H_matrix, "hybrid", scale)
    est = db.estimates()
    for k in range(s.time.T):
        for p in plans:
            if p["ver"] > 0 and p["activate_at"] == k:
                A = loads(p["weights"])
        zs = [loads(meas[(k, i)][1]) if meas[(k, i)][0] else None for i in range(n)]
        x, _ = tf.step(A, L, zs, [loads(meas[(k, i)][2]) for i in range(n)])
        np.testing.assert_allclose(est[k], x, rtol=1e-9, atol=1e-9)
    assert run.db.counters()["robot_wrong_rule"] == 0
    # the codec's round trip changes nothing
    b = run_in_memory(s, roundtrip=True).db.estimates()
    assert np.array_equal(est, b)


def test_robot_drops_consensus_messages_of_the_other_rule():
    from common.scenario import config
    from common.wire.messages import Consensus
    from robot_agent.node import RobotNode

    s = config.load("paper-n5", {"team": {"fusion": "hybrid"}})
    r = RobotNode(1, s)
    paper_msg = Consensus.of_arrays(0, 0, 0, 0, 1, np.eye(S), np.zeros(S))
    assert r.on_message("x", paper_msg, 0.0) == [] and r.stats["wrong_rule"] == 1
    short = Consensus.of_arrays(0, 0, 0, 0, 1, np.eye(S), np.zeros(S), 0.0, np.eye(S), np.zeros(S), np.zeros(3))
    assert r.on_message("x", short, 0.0) == [] and r.stats["wrong_rule"] == 2
    p = RobotNode(1, config.load("paper-n5"))
    hybrid_msg = Consensus.of_arrays(0, 0, 0, 0, 1, np.eye(S), np.zeros(S), 0.0, np.eye(S), np.zeros(S), np.zeros(5))
    assert p.on_message("x", hybrid_msg, 0.0) == [] and p.stats["wrong_rule"] == 1
    # a pair of another state size (the codec only checks a message against itself): dropped too
    for s in (S - 1, S + 1):
        other = Consensus.of_arrays(0, 0, 0, 0, 1, 2 * np.eye(s), np.ones(s))
        assert p.on_message("x", other, 0.0) == []
        wide = Consensus.of_arrays(0, 0, 0, 0, 1, 2 * np.eye(s), np.ones(s), 0.0, np.eye(s), np.zeros(s), np.zeros(5))
        assert r.on_message("x", wide, 0.0) == []
    assert p.stats["wrong_rule"] == 3 and r.stats["wrong_rule"] == 4


def test_heartbeat_omega0_is_the_hybrid_design_information():
    """What ACCG/TCCG receive: Omega^p_j + n dOmega_j of the epoch of the event."""
    from common.scenario import config
    from orchestration.engine import run_in_memory
    from orchestration.rundb import loads

    s = config.load("paper-n5", {"time": {"T": 30}, "deterioration": {"every": 20},
                                 "team": {"fusion": "hybrid"}, "reconfig": {"strategy": "accg"}})
    run = run_in_memory(s)
    ev = run.db.events()
    assert len(ev) == 1 and ev[0]["status"] == "optimal"
    k, robot = ev[0]["k"], ev[0]["robot"]
    est = run.db.estimates()
    Ps = {(kk, i): loads(P) for kk, i, _, P, *_ in run.db.table("estimates")}
    meas = {(kk, i): (sensed, z, R) for kk, i, sensed, z, R, _ in run.db.table("measurements")}
    design = []
    for i in range(s.n):
        Bu = dynamics.input_matrix(float(est[k - 1, i, 2]), s.time.dt) @ s.target.u
        xp, Pp = kalman.predict(est[k - 1, i], Ps[(k - 1, i)], dynamics.F_DUBINS, s.target.Q_matrix, Bu)
        po, _ = kalman.to_information(xp, Pp)
        sensed, z, R = meas[(k, i)]
        d_om, _ = fusion.measurement_information(loads(z) if sensed else None, H, loads(R))
        design.append(fusion.design_information(po, d_om, float(s.n)))
    plan = run.db.plans()[1]
    A = loads(plan["weights"])
    om1 = np.einsum("ij,jab->iab", A, np.stack(design))
    assert ev[0]["objective"] == pytest.approx(float(np.trace(om1[robot])), rel=1e-6)


def test_config_fusion_and_weights_fields():
    from common.errors import ConfigError
    from common.scenario import config, layout

    s = config.load("paper-n5", {"team": {"fusion": "hybrid", "measurement_scale": "capped", "weights": "fastest"}})
    assert (s.team.fusion, s.team.measurement_scale, s.team.weights) == ("hybrid", "capped", "fastest")
    for bad in ({"fusion": "average"}, {"measurement_scale": "2n"}, {"weights": "slowest"},
                {"fusion": "hybrid", "L": 0}, {"initial_weights": np.eye(5).tolist()[:4]},
                {"initial_weights": (0.5 * np.eye(5)).tolist()}):
        with pytest.raises(ConfigError):
            config.load("paper-n5", {"team": bad})
    assert config.load("paper-n5", {"team": {"fusion": "hybrid", "measurement_scale": "capped", "L": 0}}).team.L == 0
    # robots never solve the SDP: unresolved fastest weights are an error, resolved ones are read
    assert layout.needs_weights(s)
    with pytest.raises(ConfigError, match="not resolved"):
        layout.initial_weights(s)
    from base_station.weights import fastest_mixing_weights, resolve_initial_weights

    r = resolve_initial_weights(s)
    assert not layout.needs_weights(r) and resolve_initial_weights(r) is r
    back = config.Scenario.from_dict(__import__("json").loads(r.to_json()))  # what the robots read
    np.testing.assert_array_equal(layout.initial_weights(back), fastest_mixing_weights(graphs.line_graph(5)).weights)


def test_study_runs_both_rules_and_compares_them(tmp_path):
    from orchestration import study, study_runs

    cfg = study.StudyConfig(sizes=(5,), sequences=1, strategies=("none", "greedy"), kinds=("random",),
                            T=30, every=12, compare_fusion="hybrid")
    assert len(study_runs.jobs(cfg)) == 4
    assert {j.name for j in study_runs.jobs(cfg)} >= {"n5-random-s00-none", "n5-random-s00-none-hybrid"}
    results = study_runs.run_all(cfg, tmp_path, workers=1, progress=False)
    rows = study.fusion_table(results, cfg)
    for r in rows:
        assert r["paper"]["ratio"][0] > 1.5 and r["hybrid"]["ratio"][0] < 1.1
    report = study.write_report(results, cfg, tmp_path, 0.0).read_text()
    assert "## Fusion rules compared" in report and "ratio hybrid" in report
    # the same sequences: identical truth under both rules
    from orchestration.rundb import open_existing

    a = open_existing(tmp_path / "runs" / "n5-random-s00-greedy.sqlite")
    b = open_existing(tmp_path / "runs" / "n5-random-s00-greedy-hybrid.sqlite")
    assert a.table("truth") == b.table("truth")
    a.conn.close()
    b.conn.close()
