"""Consensus on information (eqs. 7-8) and the graph utilities it relies on."""

import numpy as np
import pytest
from scipy.sparse.csgraph import connected_components

from common.maths import consensus, graphs
from common.maths.consensus import MATRIX, VECTOR, Layout
from tests.conftest import random_connected_graph, random_spd
from tests.reference import combine_pair


def pair_layout(s):
    return Layout((MATRIX, s), (VECTOR, s))


def combine(i, weights_row, own, received):
    """consensus.combine (flat, what the robots run) on (Omega, q) arrays."""
    lay = pair_layout(len(own[1]))
    out = consensus.combine(i, consensus.weight_terms(weights_row), lay.flat(*own),
                            {j: lay.flat(*v) for j, v in received.items()}, lay)
    return tuple(lay.arrays(out))


def team_values(rng, n, s=4):
    omegas = np.stack([random_spd(rng, s, scale=10 ** rng.uniform(-1, 1)) for _ in range(n)])
    qs = rng.normal(size=(n, s))
    return omegas, qs


@pytest.mark.parametrize("n", [3, 5, 8, 12])
def test_doubly_stochastic_consensus_keeps_averages_and_converges_at_lambda2(rng, n):
    adj = random_connected_graph(rng, n)
    A = graphs.metropolis_weights(adj)
    lam2 = graphs.second_largest_eigenvalue(A)
    assert lam2 < 1
    omegas, qs = team_values(rng, n)
    avg_om, avg_q = omegas.mean(axis=0), qs.mean(axis=0)
    dev0 = np.linalg.norm(omegas - avg_om)
    devq0 = np.linalg.norm(qs - avg_q)
    for L in (1, 2, 5, 10, 20, 40):
        om, q = consensus.consensus_rounds(A, omegas, qs, L)
        # averages are invariant under a doubly stochastic A
        np.testing.assert_allclose(om.mean(axis=0), avg_om, rtol=1e-10, atol=1e-10)
        np.testing.assert_allclose(q.mean(axis=0), avg_q, rtol=1e-10, atol=1e-10)
        # and the disagreement shrinks no slower than lambda_2^L (symmetric A: exact bound)
        assert np.linalg.norm(om - avg_om) <= lam2 ** L * dev0 * (1 + 1e-9) + 1e-12
        assert np.linalg.norm(q - avg_q) <= lam2 ** L * devq0 * (1 + 1e-9) + 1e-12
    om, q = consensus.consensus_rounds(A, omegas, qs, 2000)
    np.testing.assert_allclose(om, np.broadcast_to(avg_om, om.shape), rtol=1e-6, atol=1e-8)


def test_complete_graph_uniform_weights_average_in_one_round(rng):
    n = 6
    A = np.full((n, n), 1.0 / n)
    omegas, qs = team_values(rng, n)
    om, q = consensus.consensus_rounds(A, omegas, qs, 1)
    for i in range(n):
        np.testing.assert_allclose(om[i], omegas.mean(axis=0), rtol=1e-12)
        np.testing.assert_allclose(q[i], qs.mean(axis=0), rtol=1e-12)
    # the per-tracker rule gives the same
    for i in range(n):
        got = combine(i, A[i], (omegas[i], qs[i]), {j: (omegas[j], qs[j]) for j in range(n) if j != i})
        np.testing.assert_allclose(got[0], omegas.mean(axis=0), rtol=1e-12)


def test_per_tracker_combine_equals_matrix_form(rng):
    n = 7
    adj = random_connected_graph(rng, n, 0.3)
    A = graphs.metropolis_weights(adj)
    omegas, qs = team_values(rng, n)
    om_m, q_m = consensus.consensus_rounds(A, omegas, qs, 1)
    for i in range(n):
        rec = {j: (omegas[j], qs[j]) for j in graphs.neighbours(adj, i)}
        om_i, q_i = combine(i, A[i], (omegas[i], qs[i]), rec)
        np.testing.assert_allclose(om_i, om_m[i], rtol=1e-12)
        np.testing.assert_allclose(q_i, q_m[i], rtol=1e-12)


def test_missing_neighbour_moves_its_weight_to_the_diagonal(rng):
    n = 4
    adj = graphs.complete_graph(n)
    A = graphs.metropolis_weights(adj)
    omegas, qs = team_values(rng, n)
    rec = {1: (omegas[1], qs[1]), 3: (omegas[3], qs[3])}  # 2 is missing
    om, q = combine(0, A[0], (omegas[0], qs[0]), rec)
    w = A[0].copy()
    w[0] += w[2]
    w[2] = 0
    np.testing.assert_allclose(om, np.einsum("j,jab->ab", w, omegas), rtol=1e-12)
    np.testing.assert_allclose(q, w @ qs, rtol=1e-12)


def test_flat_combine_is_bit_for_bit_the_array_combine(rng):
    # the robots' rounds run on flat values in plain Python; the array form of the same sum
    # (tests/reference.py) must get the very same bits (random sizes, scales, weights, lost neighbours)
    for trial in range(300):
        s, n = int(rng.integers(1, 7)), int(rng.integers(2, 9))
        i = int(rng.integers(n))
        adj = random_connected_graph(rng, n, 0.5)
        row = graphs.metropolis_weights(adj)[i]
        scale = 10.0 ** rng.integers(-8, 8, size=n)
        vals = {j: (random_spd(rng, s) * scale[j], rng.standard_normal(s) * scale[j]) for j in range(n)}
        rec = {j: vals[j] for j in graphs.neighbours(adj, i) if rng.random() < 0.8}
        om, q = combine_pair(i, row, vals[i], rec)
        lay = pair_layout(s)
        flat = consensus.combine(i, consensus.weight_terms(row), lay.flat(*vals[i]),
                                 {j: lay.flat(*v) for j, v in rec.items()}, lay)
        om_f, q_f = lay.arrays(flat)
        assert all(type(x) is float for x in flat) and len(flat) == s * s + s == lay.size
        assert om_f.tobytes() == om.tobytes() and q_f.tobytes() == q.tobytes(), trial
        assert np.array_equal(om_f, om_f.T)


def test_flat_combine_symmetrizes_every_matrix_of_a_layout(rng):
    # two matrices and vectors in between (the hybrid rule's value): each matrix as combine_pair has it
    s, m = 3, 5
    lay = Layout((MATRIX, s), (VECTOR, s), (MATRIX, s), (VECTOR, s), (VECTOR, m))
    row = np.array([0.5, 0.3, 0.2])
    vals = {j: (rng.standard_normal((s, s)), rng.standard_normal(s), rng.standard_normal((s, s)),
                rng.standard_normal(s), rng.random(m)) for j in range(3)}
    out = lay.arrays(consensus.combine(0, consensus.weight_terms(row), lay.flat(*vals[0]),
                                       {j: lay.flat(*vals[j]) for j in (1, 2)}, lay))
    for a, b in ((0, 1), (2, 3)):
        om, q = combine_pair(0, row, vals[0][a:b + 1], {j: vals[j][a:b + 1] for j in (1, 2)})
        assert out[a].tobytes() == om.tobytes() and out[b].tobytes() == q.tobytes()
    assert out[4].tobytes() == (0.5 * vals[0][4] + 0.3 * vals[1][4] + 0.2 * vals[2][4]).tobytes()


def test_flat_combine_refuses_a_value_of_another_size(rng):
    terms = [(0, 0.5), (1, 0.5)]
    own = pair_layout(2).flat(random_spd(rng, 2), rng.standard_normal(2))
    for other in (pair_layout(3).flat(random_spd(rng, 3), rng.standard_normal(3)), own[:-1]):
        with pytest.raises(ValueError):
            consensus.combine(0, terms, own, {1: other}, pair_layout(2))


def test_flat_form_is_omega_by_rows_then_q(rng):
    om, q = random_spd(rng, 3), rng.standard_normal(3)
    flat = pair_layout(3).flat(om, q)
    assert flat == tuple(om[0]) + tuple(om[1]) + tuple(om[2]) + tuple(q)
    om2, q2 = pair_layout(3).arrays(flat)
    assert om2.tobytes() == om.tobytes() and q2.tobytes() == q.tobytes() and om2.flags.writeable


def test_metropolis_weights_are_symmetric_doubly_stochastic_and_on_the_graph(rng):
    for n in range(2, 15):
        adj = random_connected_graph(rng, n, 0.35)
        A = graphs.metropolis_weights(adj)
        assert np.allclose(A, A.T)
        assert np.allclose(A.sum(axis=0), 1) and np.allclose(A.sum(axis=1), 1)
        assert np.all(np.diag(A) > 0)
        off = ~np.eye(n, dtype=bool)
        assert np.all((A[off] > 0) == adj[off])
        assert graphs.check_weights(A, adj) == []


def test_connectivity_against_scipy(rng):
    for _ in range(200):
        n = int(rng.integers(1, 12))
        adj = np.triu(rng.random((n, n)) < 0.25, 1)
        adj = adj | adj.T
        ncomp, _ = connected_components(adj.astype(int), directed=False)
        assert graphs.is_connected(adj) == (ncomp == 1)


def test_components_against_scipy(rng):
    """Components of the graph induced by a random set of members (scipy on the subgraph)."""
    for _ in range(200):
        n = int(rng.integers(1, 12))
        adj = np.triu(rng.random((n, n)) < 0.25, 1)
        adj = adj | adj.T
        members = sorted(rng.choice(n, size=int(rng.integers(0, n + 1)), replace=False).tolist())
        for mem in (None, members):
            idx = list(range(n)) if mem is None else mem
            comps = graphs.components(adj, mem)
            assert (sorted(v for c in comps for v in c) == idx
                    and [min(c) for c in comps] == sorted(min(c) for c in comps))
            if not idx:
                assert comps == []
                continue
            ncomp, label = connected_components(adj[np.ix_(idx, idx)].astype(int), directed=False)
            assert len(comps) == ncomp
            for c in comps:
                assert c == sorted(c) and len({label[idx.index(v)] for v in c}) == 1


def test_edge_changes_is_the_papers_frobenius_budget(rng):
    n = 6
    for _ in range(50):
        a = random_connected_graph(rng, n)
        b = random_connected_graph(rng, n)
        pa, pb = a | np.eye(n, dtype=bool), b | np.eye(n, dtype=bool)
        assert graphs.edge_changes(a, b) * 2 == int(np.sum((pa.astype(int) - pb.astype(int)) ** 2))


def test_second_largest_eigenvalue_closed_forms():
    n = 5
    assert graphs.second_largest_eigenvalue(np.full((n, n), 1 / n)) == pytest.approx(0.0, abs=1e-12)
    # two nodes with weight a on the edge: eigenvalues 1 and 1 - 2a
    assert graphs.second_largest_eigenvalue(np.array([[0.7, 0.3], [0.3, 0.7]])) == pytest.approx(0.4)
    # a disconnected graph keeps a second eigenvalue of one
    assert graphs.second_largest_eigenvalue(np.eye(3)) == pytest.approx(1.0)


def test_clean_weights_projects_onto_the_graph(rng):
    adj = graphs.line_graph(4)
    noisy = graphs.metropolis_weights(adj) + 1e-9 * rng.normal(size=(4, 4))
    w = graphs.clean_weights(noisy, adj)
    assert graphs.check_weights(w, adj, tol=1e-12) == []
