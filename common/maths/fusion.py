"""Consensus fusion rules: the paper's consensus on information, and the hybrid rule (HCMCI).

Two rules decide what a tracker puts into the L consensus rounds of an epoch and how it reads
its posterior out of the result.

``paper`` (Section III.A, eqs. 4-8)
    Round 0 holds the local posterior, Omega_i(0) = P_{k,0}^-1, q_i(0) = P_{k,0}^-1 x_{k,0};
    L rounds of eqs. (7)-(8); P_i = Omega_i(L)^-1, x_i = P_i q_i(L). Every tracker ends with a
    convex combination of the team's local posteriors: roughly the information of *one* sensor,
    so Tr(P) sits well above the centralized filter's.

``hybrid`` (Battistelli, Chisci, Mugnai, Farina, Graziano, "Consensus-based linear and
nonlinear filtering", IEEE TAC 60(5), 2015, Sec. III: HCMCI, "hybrid consensus on measurements
and consensus on information")
    Two pairs go through the *same* rounds with the *same* weights:

    * the prior information  Omega^p_i(0) = P_{k|k-1}^-1,  q^p_i(0) = P_{k|k-1}^-1 x_{k|k-1};
    * the new measurement information  dOmega_i(0) = H^T R_i^-1 H,  dq_i(0) = H^T R_i^-1 z_i
      (both zero when tracker i does not sense the target);

    then  Omega_i = Omega^p_i(L) + w_i dOmega_i(L),  q_i = q^p_i(L) + w_i dq_i(L)
    (HCMCI, eq. (24) of the TAC paper, with w_i their weight omega_i).
    The prior part is a covariance-intersection average (consistent whatever the correlation of
    the priors); the measurement part is an average of independent likelihoods that w_i scales
    back up toward their *sum*, which is what the centralized filter adds.

Choosing w_i (measured; see BENCHMARKS.md "Fusion rules (issue 8)")
--------------------------------------------------------------------
After L rounds, measurement j enters tracker i with weight c_ij = w_i [A^L]_ij (A^L the product
of the rounds' effective weights, i.e. with a lost neighbour's weight moved onto the diagonal).
Write M_j = H^T R_j^-1 H. The prior error of epoch k is independent of the measurement noise of
epoch k, so if the fused prior is consistent (CI is) the posterior is consistent whenever
c_ij <= 1 for every sensing j: the true covariance of the measurement part,
sum_j c_ij^2 M_j, is then below the claimed sum_j c_ij M_j. With c_ij > 1 it is above it.

* ``w = n`` (the TAC paper's choice). Because A is doubly stochastic, sum_i c_ij = n sum_i
  [A^L]_ij = n for every j: *averaged over the team*, every measurement counts exactly once, so
  the prior consensus of the next epochs spreads exactly the centralized information. For any
  finite L, though, n [A^L]_ij > 1 for trackers near a sensor (on a line of 7 with L = 15 and
  Metropolis weights the diagonal of n A^L reaches 1.7 at the ends), which is a per-epoch
  overconfidence that the averaging of the priors has to repair.
* ``w_i = 1 / max_j c'_ij`` ("capped", :func:`measurement_scale`), where
  c'_ij = [A^L]_ij 1[j sensed]: the largest weight that keeps every c_ij <= 1, i.e. provably
  consistent at every epoch. Tracker i learns
  c'_ij *exactly*, including the effect of lost messages, by running the same consensus rounds
  on an indicator vector (row j of it is 1[j sensed] e_j at round 0): no knowledge of A, L or of
  who sensed is needed. It pays for that with information: on a line of 7 with L = 15 a tracker
  keeps 60-100 % (ends to centre) of what the team measured in the epoch.
* Measured on the engine (bench/bench_fusion.py; line graph, L = 15, Metropolis weights,
  Monte-Carlo ANEES over seeds; the centralized filter's own ANEES is the reference, above 4
  because G depends on the estimated heading):

  ======  =======  ==============  ====================  ==================
  n       scale    ratio Tr(P)     ANEES per tracker     centralized ANEES
  ======  =======  ==============  ====================  ==================
  7       n        1.027           4.38 - 4.43           4.38
  7       capped   1.171           4.05 - 4.09           4.38
  20      n        1.468           3.98 - 5.06           4.16
  20      capped   1.508           3.52 - 3.75           4.16
  ======  =======  ==============  ====================  ==================

  So w = n is the default (``DEFAULT_SCALE``): where L rounds mix the graph reasonably (n = 5, 7)
  it is as consistent as the centralized filter itself and within 3 % of its Tr(P); the
  per-epoch over-count is repaired by the prior consensus of the following epochs. Where they do
  not (n = 20 on a line: diameter 19 > L) the trackers next to the sensors become overconfident
  (ANEES up to 22 % above the centralized one; worse with fastest-mixing weights, whose rows of
  A^L are even more uneven there), and ``capped`` is the consistent choice at almost the same
  accuracy. ``capped`` is also the safe choice when rounds are lost (realtime deadlines, an
  epoch closed early, a dead neighbour): the indicator records the weights actually used, while
  w = n assumes L complete rounds. With ACCG/TCCG plans, whose weights mix slowly, w = n was
  measured overconfident as well (BENCHMARKS.md, "Fusion rules (issue 8)").

The one-step information used by ACCG/TCCG under the hybrid rule is linear in A as well
(:func:`one_step_information`), so the same exact MISDP solver applies when the heartbeat sends
Omega^p_j + w dOmega_j in place of the paper's Omega_j(0).

``authors`` (the authors' implementation, not the paper's method)
    What the authors' code does (repository nicaless/distributed_phd_filter, branch
    multi_target_refactor, ``DKFNode.py`` / ``DKFNetwork.py``), kept only to reproduce their
    published numbers and to take them apart; no conclusion about the paper's method may be
    drawn from it. See :func:`authors_terms` and :func:`authors_posterior`.

Pure functions over numpy arrays: no transport, no clock, no random state.
"""

from __future__ import annotations

import numpy as np

from common.maths import consensus, dynamics, kalman

PAPER = "paper"
HYBRID = "hybrid"
RULES = (PAPER, HYBRID)  # the correct rules (and those of TeamFilter, the matrix form)
#: the authors' implementation, reproduced (``authors`` below): never the default, not in RULES
AUTHORS = "authors"
#: when the authors' rule adds a robot's own term once more (``team.authors_self_loop``, issue 16's
#: ablations): after the first reconfiguration (their code, the default), never, or always
SELF_LOOPS = ("after_reconfiguration", "never", "always")

#: measurement scaling of the hybrid rule: "n" (w_i = n) or "capped" (w_i = 1 / max_j c'_ij)
SCALES = ("n", "capped")
DEFAULT_SCALE = "n"
#: below this weight a measurement counts as not having reached a tracker (capped scale)
REACH_FLOOR = 1e-9


# ----------------------------------------------------------------------------------------------
# One tracker
# ----------------------------------------------------------------------------------------------


def measurement_information(z: np.ndarray | None, H: np.ndarray, R: np.ndarray,
                            s: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """New information of one measurement: (H^T R^-1 H, H^T R^-1 z); zeros without one.

    Parameters
    ----------
    z : (m,) array or None
        The measurement; None when the target is outside the sensing disc.
    H : (m, s) array
    R : (m, m) array, symmetric positive definite
    s : int, optional
        State dimension (defaults to H.shape[1]).

    Returns
    -------
    d_omega : (s, s) array
    d_q : (s,) array
    """
    s = H.shape[1] if s is None else s
    if z is None:
        return np.zeros((s, s)), np.zeros(s)
    # information-filter update terms (Section III.A, eqs. 4-6 written in information form)
    HtRinv = np.linalg.solve(R, H).T
    d_omega = HtRinv @ H
    return 0.5 * (d_omega + d_omega.T), HtRinv @ np.asarray(z, float)


def sensed_indicator(i: int, n: int, sensed: bool) -> np.ndarray:
    """Round-0 indicator vector of tracker i: e_i if it sensed, else 0. Shape (n,).

    After L consensus rounds tracker i holds sum_j [A^L]_ij 1[j sensed] e_j: entry j is the
    weight c'_ij with which measurement j reached it.
    """
    v = np.zeros(n)
    if sensed:
        v[i] = 1.0
    return v


def measurement_scale(scale: str, n: int, indicator: np.ndarray | None = None) -> float:
    """The factor w_i of the measurement part.

    Parameters
    ----------
    scale : {"n", "capped"}
    n : int
        Team size.
    indicator : (n,) array, optional
        Tracker i's indicator vector after L rounds (needed for "capped").

    ``capped``: w_i = 1 / max_j c'_ij: every measurement counted at most once, the best-reached
    one exactly once. When no measurement reached the tracker with a weight above
    ``REACH_FLOOR`` the measurement part is dropped (w_i = 0): scaling a weight that small back
    up would amplify round-off, and dropping information is always consistent.
    """
    if scale == "n":
        return float(n)
    if scale == "capped":
        if indicator is None:
            raise ValueError("the capped scale needs the indicator vector")
        top = float(np.max(indicator)) if len(indicator) else 0.0
        return 0.0 if top <= REACH_FLOOR else 1.0 / top
    raise ValueError(f"unknown measurement scale {scale!r}; use one of {', '.join(SCALES)}")


def hybrid_posterior(prior: tuple[np.ndarray, np.ndarray], meas: tuple[np.ndarray, np.ndarray],
                     w: float) -> tuple[np.ndarray, np.ndarray]:
    """HCMCI read-out: Omega = Omega^p(L) + w dOmega(L), q = q^p(L) + w dq(L)  (TAC 2015, eq. 24).

    prior, meas : ((s, s), (s,)) pairs after L rounds. Returns (Omega, q).
    """
    omega = prior[0] + w * meas[0]
    return 0.5 * (omega + omega.T), prior[1] + w * meas[1]


def design_information(prior_omega: np.ndarray, d_omega: np.ndarray, w: float) -> np.ndarray:
    """What tracker j contributes to the one-step information under the hybrid rule.

    Omega^p_j + w dOmega_j, shape (s, s). Sent in the heartbeat as ``omega0`` so that ACCG and
    TCCG optimize the hybrid rule's Omega_i(1) with the unchanged solver.
    """
    out = prior_omega + w * d_omega
    return 0.5 * (out + out.T)


# ----------------------------------------------------------------------------------------------
# The authors' implementation (team.fusion = "authors")
# ----------------------------------------------------------------------------------------------


def authors_terms(i: int, weights_row: np.ndarray, self_loop: bool) -> list[tuple[int, float]]:
    """The coefficients (j, c_ij) of the authors' consensus step for tracker i, label order.

    Their round is an in-place sum with the robot's own value at weight 1:

        Omega_i(l+1) = Omega_i(l) + sum_{j in N_i} A_ij Omega_j(l)
                     + [self_loop] A_ii Omega_i(l),          q likewise,

    so c_ij = A_ij for j != i and c_ii = 1 + A_ii when ``self_loop`` else 1. Every
    reconfiguration of theirs rebuilds the graph from an adjacency with ones on the diagonal, so
    after one the robot is its own neighbour and its own term is added once more with A_ii
    (``self_loop``: the active plan is not the initial one). Rows are no longer stochastic
    (they sum to 2 - A_ii, or 2 with the self-loop): the information grows by up to that factor
    every round.
    """
    terms = [(j, float(weights_row[j])) for j in np.flatnonzero(weights_row).tolist() if j != i]
    own = 1.0 + float(weights_row[i]) if self_loop else 1.0
    return sorted(terms + [(i, own)])


def authors_posterior(x_pred: np.ndarray, P_pred: np.ndarray, omega: np.ndarray, q: np.ndarray,
                      n: int) -> tuple[np.ndarray, np.ndarray]:
    """The authors' read-out after the rounds, with their team-size scaling (the one place it is).

    (Omega, q) is the consensus of the measurement information H^T H, H^T z (R = I) after L
    rounds; x_pred, P_pred = F P F^T + Q the tracker's own prediction. Their prediction is scaled
    by the team size, P_s = n (F P F^T + Q) (their eq. "42a": F (nP) F^T + nQ), the prior
    information added after the rounds, and the covariance divided by n at the end:

        Omega_post = P_s^-1 + Omega,   q_post = P_s^-1 x_pred + q,
        x = Omega_post^-1 q_post,      P = Omega_post^-1 / n   (= (P_pred^-1 + n Omega)^-1).

    Assumption: their read-out also estimates an unknown input through the input matrix
    (their eqs. "42c-k", with a random perturbation of a Gram matrix, which is where their traces
    go negative); it is left out here, leaving the information read-out above.
    """
    P_s = float(n) * np.asarray(P_pred, float)
    omega_s = kalman.to_information(x_pred, P_s)
    info = omega_s[0] + omega
    x, P = kalman.from_information(0.5 * (info + info.T), omega_s[1] + q)
    return x, P / float(n)


# ----------------------------------------------------------------------------------------------
# The whole team (matrix form)
# ----------------------------------------------------------------------------------------------


def hybrid_rounds(weights: np.ndarray, prior_omegas: np.ndarray, prior_qs: np.ndarray,
                  d_omegas: np.ndarray, d_qs: np.ndarray, L: int):
    """L rounds of eqs. (7)-(8) on both pairs for the whole team.

    Parameters
    ----------
    weights : (n, n)
    prior_omegas, d_omegas : (n, s, s)
    prior_qs, d_qs : (n, s)

    Returns the four arrays after L rounds.
    """
    po, pq = consensus.consensus_rounds(weights, prior_omegas, prior_qs, L)
    do, dq = consensus.consensus_rounds(weights, d_omegas, d_qs, L)
    return po, pq, do, dq


def team_scales(scale: str, weights: np.ndarray, L: int, sensed: np.ndarray) -> np.ndarray:
    """w_i of every tracker, shape (n,); ``sensed`` is an (n,) bool array.

    The indicator vectors after L rounds are the rows of A^L with the non-sensing columns
    zeroed.
    """
    n = weights.shape[0]
    AL = np.linalg.matrix_power(weights, L)
    ind = AL * np.asarray(sensed, float)[None, :]
    return np.array([measurement_scale(scale, n, ind[i]) for i in range(n)])


def one_step_information(A: np.ndarray, prior_omegas: np.ndarray, d_omegas: np.ndarray,
                         w: float) -> np.ndarray:
    """Omega_i(1) of the hybrid rule for every i, shape (n, s, s).

    Omega_i(1) = sum_j A_ij Omega^p_j + w sum_j A_ij dOmega_j = sum_j A_ij (Omega^p_j + w dOmega_j):
    linear in A, the paper's Delta_i of TCCG (eqn:cons:compact version of consensus) with
    Omega_j(0) replaced by :func:`design_information`. Its trace for the deteriorated robot is
    ACCG's objective (eqn: agent MISDP obj).
    """
    design = np.stack([design_information(p, d, w) for p, d in zip(prior_omegas, d_omegas)])
    return np.einsum("ij,jab->iab", A, design)


class TeamFilter:
    """The whole team's filter in matrix form (for experiments and as a test oracle).

    Mirrors the robot node epoch by epoch: prediction with G at each tracker's own heading
    estimate (eqs. 2-3; the covariance under ``model``), then the selected rule with L rounds on ``weights``.

    Parameters
    ----------
    x0 : (s,) ; P0 : (s, s)
        Every tracker's prior.
    Q : (s, s) ; u : (2,) ; dt : float
        Process noise, constant input, epoch length.
    H : (m, s)
    rule : {"paper", "hybrid"}
    scale : {"n", "capped"}
        The hybrid rule's w_i.
    model : {"paper", "ekf"}
        The prediction's covariance model (:func:`common.maths.dynamics.predict`).
    """

    def __init__(self, n: int, x0, P0, Q, u, dt: float, H, rule: str = PAPER, scale: str = DEFAULT_SCALE,
                 model: str = dynamics.PAPER):
        if model not in dynamics.MODELS:
            raise ValueError(f"unknown prediction model {model!r}; use one of {', '.join(dynamics.MODELS)}")
        self.model = model
        if rule not in RULES:
            raise ValueError(f"unknown fusion rule {rule!r}; use one of {', '.join(RULES)}")
        if scale not in SCALES:
            raise ValueError(f"unknown measurement scale {scale!r}; use one of {', '.join(SCALES)}")
        self.n, self.rule, self.scale = n, rule, scale
        self.x = np.tile(np.asarray(x0, float), (n, 1))
        self.P = np.tile(np.asarray(P0, float), (n, 1, 1))
        self.Q, self.u, self.dt, self.H = np.asarray(Q, float), np.asarray(u, float), dt, np.asarray(H, float)

    def step(self, weights: np.ndarray, L: int, zs: list, Rs: list) -> tuple[np.ndarray, np.ndarray]:
        """One epoch. ``zs[i]`` is tracker i's measurement or None, ``Rs[i]`` its R.

        Returns the posteriors x (n, s) and P (n, s, s).
        """
        n, s = self.n, self.x.shape[1]
        xp = np.zeros((n, s))
        Pp = np.zeros((n, s, s))
        for i in range(n):
            xp[i], Pp[i] = dynamics.predict(self.x[i], self.P[i], self.u, self.dt, self.Q, self.model)
        sensed = np.array([z is not None for z in zs])
        if self.rule == PAPER:
            oms, qs = zip(*[kalman.to_information(*(kalman.update(xp[i], Pp[i], zs[i], self.H, Rs[i])
                                                    if sensed[i] else (xp[i], Pp[i]))) for i in range(n)])
            oms, qs = consensus.consensus_rounds(weights, np.stack(oms), np.stack(qs), L)
        else:
            po, pq = zip(*[kalman.to_information(xp[i], Pp[i]) for i in range(n)])
            do, dq = zip(*[measurement_information(zs[i], self.H, Rs[i], s) for i in range(n)])
            po, pq, do, dq = hybrid_rounds(weights, np.stack(po), np.stack(pq), np.stack(do), np.stack(dq), L)
            w = team_scales(self.scale, weights, L, sensed)
            oms = po + w[:, None, None] * do
            qs = pq + w[:, None] * dq
        for i in range(n):
            self.x[i], self.P[i] = kalman.from_information(oms[i], qs[i])
        return self.x.copy(), self.P.copy()
