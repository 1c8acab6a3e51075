"""Fixed-support ACCG/TCCG leaf problem in the Laplacian parameterization, solved by a primal
log-barrier Newton method in numpy (no cvxpy, no Clarabel).

For a fixed support Pi with edge list E (m edges e = (p, q), b_e = e_p - e_q), every symmetric A
with A 1 = 1 (eqn:cons:unity sum), (eqn:cons:adj sym) and off-diagonal entries a_e on E and 0
elsewhere (eqn:cons:adj off diag max) is exactly

    A = I - L(a),   L(a) = sum_e a_e b_e b_e^T   (weighted Laplacian),

so the variables are the m edge weights only, and the constraints of Section IV become

    a_e >= 0                                          (eqn:cons:adj off diag min)
    1 - eps - deg_p(a) >= 0,  deg_p = sum_{e ni p} a_e  (eqn:cons:adj diag), A_pp = 1 - deg_p
    M1(a) = I - L(a) >= 0                             A in S^n_+   (lambda_max(L) <= 1)
    M2(a) = L(a) + 11^T/n - mu I >= 0                 (eqn:cons:connectivity), Theorem 1:
            (1/n)11^T + (1 - mu) I - A = M2           (lambda_2(L) >= mu)

Objectives (always minimized):
    ACCG  -Tr(Omega_i(1)) = -(t_i - sum_{j in N(i)} a_ij (t_i - t_j)),  t_j = Tr(Omega_j(0))
          (eqn: agent MISDP obj)
    TCCG  f(a) = (1/n) sum_i Tr(inv(Delta_i)),  Delta_i = sum_j A_ij Omega_j(0)
          = Omega_i - sum_{j in N(i)} a_ij (Omega_i - Omega_j)
          (eqn: team MISDP obj) with (eqn:cons:compact version of consensus); the LMIs
          [[P_i, I], [I, Delta_i]] >= 0 are eliminated by the Schur complement (Lemma 1), the
          optimum of the "small" form is exactly this f.
    TCCG is smooth and convex on the feasible set (Delta_i >= eps Omega_i > 0 there).

Barrier: phi_t(a) = t f(a) - sum log a_e - sum log(1 - eps - deg_p) - log det M1 - log det M2,
with nu = m + 3n. The Hessians of the log det terms are (B^T M^-1 B) o (B^T M^-1 B) (Hadamard
square, B the n x m incidence matrix), the TCCG Hessian is local (edges sharing a robot).

Certificates (rigorous for any point on the path, not only at exact centering):

* Lower bound. With Z1 = M1^-1 / t, Z2 = M2^-1 / t, w = 1 / (t s) (all >= 0 because the
  iterate is strictly feasible), convexity f(a) >= f(a*) + grad f(a*)^T (a - a*) and the fact that
  every feasible a lies in the box 0 <= a_e <= 1/2 (4 a_e <= b_e^T L b_e <= |b_e|^2 = 2 from
  lambda_max(L) <= 1), for ANY support S (not only this one)
      v(S) >= c + (1/2) sum_{e in S} min(0, rho_e),
      rho_e = grad f_e + b_e^T (Z1 - Z2) b_e + w_p + w_q      (reduced cost of pair e),
      c     = f(a*) - grad f^T a* - Tr Z1 - <Z2, 11^T/n - mu I> - (1 - eps) sum w.
  rho is returned for every pair (p < q); on S itself it is 1/(t a_e) > 0 at exact centering and
  the bound of S is f(a*) - nu / t.
* Infeasibility. Phase 1 maximizes sigma subject to L + 11^T/n - sigma I >= 0 and the rest. Any
  Z1, Z2 >= 0, w >= 0 with
      max_{a in box on S}  <Z1, I - L(a)> + <Z2, L(a) + 11^T/n - mu I> + w^T (1 - eps - K a)
      = c0 + (1/2) sum_{e in S} max(0, coef_e)  <  0,
      coef_e = -b_e^T Z1 b_e + b_e^T Z2 b_e - w_p - w_q,
  proves that no a on S is feasible (the expression is a sum of nonnegative terms for feasible a).
  Again valid for any support S, so one certificate can discard many candidate supports.
  The certificates use mu - MU_TOL (MU_TOL = 1e-8) in place of mu: they prove the looser margin
  cannot be met, so round-off never discards a support whose best lambda_2 is exactly mu.

Starting point: equal weights with weighted degrees <= min(1/4, (1 - eps)/2) are strictly
inside every constraint but the connectivity LMI, for any eps < 1; eps = 1 forces A = I.

Over 400 lines because it is one solver: the barrier, its two phases and the two certificates
share the same factorizations and are checked together against cvxpy in the tests.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass

import numpy as np
from scipy.linalg.lapack import dpotrf as _potrf
from scipy.linalg.lapack import dpotri as _potri

from base_station.reconfig import ACCG, TCCG

_BLAS_CONTROLS = None


def _blas_controls():
    """(get, set) pairs of the OpenBLAS thread controls bundled with numpy and scipy."""
    global _BLAS_CONTROLS
    if _BLAS_CONTROLS is None:
        import ctypes
        import glob
        import os

        import scipy

        found = []
        dirs = [os.path.join(os.path.dirname(np.__file__), os.pardir, "numpy.libs"),
                os.path.join(os.path.dirname(scipy.__file__), os.pardir, "scipy.libs")]
        names = [("scipy_openblas_get_num_threads64_", "scipy_openblas_set_num_threads64_"),
                 ("scipy_openblas_get_num_threads", "scipy_openblas_set_num_threads"),
                 ("openblas_get_num_threads", "openblas_set_num_threads")]
        for d in dirs:
            for path in glob.glob(os.path.join(d, "*openblas*")):
                try:
                    lib = ctypes.CDLL(path)
                except OSError:
                    continue
                for get, set_ in names:
                    if hasattr(lib, get) and hasattr(lib, set_):
                        found.append((getattr(lib, get), getattr(lib, set_)))
                        break
        _BLAS_CONTROLS = found
    return _BLAS_CONTROLS


@contextlib.contextmanager
def single_thread_blas():
    """Run the block with one OpenBLAS thread, then restore the previous count.

    The leaf works on matrices of size n <= ~50 and 4 x 4 blocks: BLAS threads only add
    synchronisation, which made solves several times slower (BENCHMARKS.md).
    Affects other threads of the process during the block; a no-op when no OpenBLAS is found.
    """
    saved = []
    for get, set_ in _blas_controls():
        try:
            saved.append((set_, int(get())))
            set_(1)
        except Exception:  # pragma: no cover - exotic builds
            pass
    try:
        yield
    finally:
        for set_, value in saved:
            set_(value)


# Infeasibility (phase-1 certificates and bounds) is proven for the margin lambda_2 >= mu - MU_TOL,
# not mu itself: a support whose best lambda_2 equals mu exactly (feasible, but with no interior)
# is then never discarded by round-off, and goes to the cvxpy fallback instead.
MU_TOL = 1e-8


class _NotStrictlyFeasible(ValueError):
    """A Newton iterate that is not strictly feasible (the barrier is undefined there)."""


def _inverse_from_cholesky(c: np.ndarray) -> np.ndarray:
    """inv(M) from the lower Cholesky factor of M (LAPACK potri; fills the upper triangle)."""
    X, info = _potri(c, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError("potri failed")
    low = np.tril(X)
    return low + np.tril(low, -1).T


@dataclass
class LeafSolution:
    """Outcome of one fixed-support solve.

    status : "optimal" | "infeasible" | "error"
    value : f(a*) (minimized sign: -Tr(Omega_i(1)) for ACCG), +inf unless optimal
    lower : rigorous lower bound on the support's optimum (the certificate bound on S itself)
    A : (n, n) consensus weights I - L(a*) or None
    a : (m,) edge weights on ``edges``
    const, rho : lower-bound certificate, v(S') >= const + 0.5 sum_{e in S'} min(0, rho_e) for any
        support S'; rho is over all pairs in np.triu_indices(n, 1) order
    cert0, cert : infeasibility certificate (see module docstring); S' is infeasible when
        cert0 + 0.5 sum_{e in S'} max(0, cert_e) < 0
    start : a strictly feasible, well-centred point (m,) for warm-starting supersets
    newton : Newton steps taken
    """

    status: str
    value: float = float("inf")
    lower: float = -float("inf")
    A: np.ndarray | None = None
    a: np.ndarray | None = None
    const: float = -float("inf")
    rho: np.ndarray | None = None
    cert0: float = float("nan")
    cert: np.ndarray | None = None
    start: np.ndarray | None = None
    newton: int = 0
    message: str = ""


class LaplacianLeaf:
    """Fixed-support solver for one instance (kind, omega0, robot, mu, eps).

    Parameters
    ----------
    kind : {"accg", "tccg"}
    omega0 : (n, s, s) Omega_j(0), symmetric positive definite
    robot : int, the deteriorated robot (ACCG)
    mu, eps : connectivity margin and diag(A) lower bound. Infeasibility is only reported when
        even lambda_2 >= mu - MU_TOL cannot be met (``self.mu_cert``), so round-off never discards
        a support whose best lambda_2 is exactly mu (see :mod:`base_station.misdp`).
    gap_tol : relative duality gap at which a solve stops, (f - lower) <= gap_tol * max(|f|, 1e-12)
    """

    def __init__(self, kind: str, omega0: np.ndarray, robot: int = 0, mu: float = 1e-3,
                 eps: float = 1e-3, gap_tol: float = 3e-7):
        self.kind, self.robot, self.mu, self.eps, self.gap_tol = kind, int(robot), mu, eps, gap_tol
        self.mu_cert = max(float(mu) - MU_TOL, 0.0)  # the margin infeasibility is proven for
        self.omega = np.asarray(omega0, float)
        self.n = n = self.omega.shape[0]
        self.s = self.omega.shape[1]
        self.tr = np.trace(self.omega, axis1=1, axis2=2)
        self.iu, self.ju = np.triu_indices(n, 1)
        self.pair_index = -np.ones((n, n), dtype=int)
        self.pair_index[self.iu, self.ju] = np.arange(len(self.iu))
        self.pair_index[self.ju, self.iu] = np.arange(len(self.iu))
        self.J = np.full((n, n), 1.0 / n)
        self._I = np.eye(n)
        self._cache_key, self._cache_val = None, None
        self._uid = 0
        self._one_eps = 1.0 - eps
        self.kappa = 50.0
        self.newton_tol = 1e-3

    # ------------------------------------------------------------------------------------------
    # support-dependent data
    # ------------------------------------------------------------------------------------------

    def _setup(self, pairs: np.ndarray):
        """Incidence data for the support given by pair indices ``pairs`` (m,)."""
        n = self.n
        p, q = self.iu[pairs], self.ju[pairs]
        m = len(pairs)
        B = np.zeros((n, m))
        B[p, np.arange(m)] = 1.0
        B[q, np.arange(m)] = -1.0
        K = np.abs(B)
        self._uid += 1
        sup = dict(pairs=pairs, p=p, q=q, m=m, B=B, BT=B.T.copy(), K=K, uid=self._uid)
        if self.kind == TCCG:
            # half-edges h = (edge, endpoint i, other endpoint j), C_h = Omega_i - Omega_j;
            # d Delta_i / d a_e = -C_h
            he = np.concatenate([np.arange(m), np.arange(m)])
            hi = np.concatenate([p, q])
            hj = np.concatenate([q, p])
            C = self.omega[hi] - self.omega[hj]
            # pairs of half-edges at the same robot (for the Hessian)
            order = np.argsort(hi, kind="stable")
            h1, h2 = [], []
            for i in range(n):
                hs = order[hi[order] == i]
                if len(hs):
                    a_, b_ = np.meshgrid(hs, hs, indexing="ij")
                    h1.append(a_.ravel())
                    h2.append(b_.ravel())
            h1 = np.concatenate(h1) if h1 else np.zeros(0, int)
            h2 = np.concatenate(h2) if h2 else np.zeros(0, int)
            sup.update(he=he, hi=hi, C=C, h1=h1, h2=h2, hflat=he[h1] * m + he[h2])
        else:
            r = self.robot
            g = np.zeros(m)
            g[p == r] = self.tr[r] - self.tr[q[p == r]]
            g[q == r] = self.tr[r] - self.tr[p[q == r]]
            sup.update(gacc=g)  # gradient of -Tr(Omega_i(1)) in a
        return sup

    def _deltas(self, sup, a):
        """Delta_i = Omega_i - sum_{h at i} a_e C_h  (eqn:cons:compact version of consensus)."""
        D = self.omega.copy()
        np.subtract.at(D, sup["hi"], a[sup["he"]][:, None, None] * sup["C"])
        return D

    def objective(self, sup, a, order: int = 2):
        """(f, grad, Hess) of the minimized objective at a (grad/Hess None below ``order``)."""
        m = sup["m"]
        if self.kind == ACCG:
            f = -float(self.tr[self.robot]) + float(sup["gacc"] @ a)
            return f, sup["gacc"], (np.zeros((m, m)) if order >= 2 else None)
        D = self._deltas(sup, a)
        try:
            Dinv = np.linalg.inv(D)
        except np.linalg.LinAlgError:
            return float("inf"), None, None
        f = float(np.trace(Dinv, axis1=1, axis2=2).sum()) / self.n
        if order == 0:
            return f, None, None
        Di = Dinv[sup["hi"]]
        G = Di @ sup["C"]  # Delta_i^-1 C_h
        # d/da_e Tr(Delta_i^-1) = Tr(Delta_i^-2 C_h)
        gh = np.einsum("hab,hba->h", Di, G)
        grad = np.bincount(sup["he"], gh, minlength=m) / self.n
        if order == 1:
            return f, grad, None
        # d2/da_e da_f Tr(Delta_i^-1) = 2 Tr(Delta_i^-1 C_h Delta_i^-1 C_h' Delta_i^-1)
        Hh = G @ Di  # Delta^-1 C_h Delta^-1
        vals = 2.0 * np.einsum("kab,kba->k", Hh[sup["h1"]], G[sup["h2"]]) / self.n
        H = np.bincount(sup["hflat"], vals, minlength=m * m).reshape(m, m)
        return f, grad, H

    def full_gradient(self, sup, a) -> np.ndarray:
        """grad f with respect to every pair weight (p < q), at a point supported on ``sup``."""
        n = self.n
        if self.kind == ACCG:
            g = np.zeros((n, n))
            r = self.robot
            g[r, :] = self.tr[r] - self.tr
            g[:, r] = g[r, :]
            return g[self.iu, self.ju]
        Dinv = np.linalg.inv(self._deltas(sup, a))
        D2 = Dinv @ Dinv
        T = np.einsum("pab,qba->pq", D2, self.omega)  # T_pq = Tr(Delta_p^-2 Omega_q)
        d = np.diag(T)
        g = d[:, None] - T + d[None, :] - T.T
        return g[self.iu, self.ju] / n

    # ------------------------------------------------------------------------------------------
    # barrier
    # ------------------------------------------------------------------------------------------

    def _laplacian(self, sup, a):
        return (sup["B"] * a) @ sup["BT"]

    def _feasible_parts(self, sup, a, sigma):
        """(M1, M2, Cholesky factors, s) at a, or None when a is not strictly feasible.

        The last answer is cached: the line search evaluates the accepted point, and the next
        Newton step needs the same factors."""
        key = (sup["uid"], a.tobytes(), sigma)
        if self._cache_key == key:
            return self._cache_val
        out = None
        if a.min() > 0:
            s = self._one_eps - sup["K"] @ a
            if s.min() > 0:
                L = (sup["B"] * a) @ sup["BT"]
                M1 = self._I - L
                c1, info1 = _potrf(M1, lower=1, clean=0)
                if info1 == 0:
                    M2 = L + self.J - sigma * self._I
                    c2, info2 = _potrf(M2, lower=1, clean=0)
                    if info2 == 0:
                        out = (M1, M2, c1, c2, s)
        self._cache_key, self._cache_val = key, out
        return out

    @staticmethod
    def _logdet(c):
        return 2.0 * float(np.log(c.diagonal()).sum())

    def _barrier_value(self, sup, x, t, phase1):
        a, sigma = (x[:-1], x[-1]) if phase1 else (x, self.mu)
        parts = self._feasible_parts(sup, a, sigma)
        if parts is None:
            return float("inf")
        M1, M2, c1, c2, s = parts
        if phase1:
            f = -sigma
        else:
            f = self.objective(sup, a, order=0)[0]
            if not np.isfinite(f):
                return float("inf")
        return (t * f - float(np.log(a).sum()) - float(np.log(s).sum())
                - self._logdet(c1) - self._logdet(c2))

    def _derivs(self, sup, x, t, phase1):
        """phi_t, gradient, Hessian at a strictly feasible x (a, or (a, sigma) in phase 1)."""
        a, sigma = (x[:-1], x[-1]) if phase1 else (x, self.mu)
        parts = self._feasible_parts(sup, a, sigma)
        if parts is None:
            raise _NotStrictlyFeasible("iterate left the interior of the feasible set")
        M1, M2, c1, c2, s = parts
        B, BT, K = sup["B"], sup["BT"], sup["K"]
        X1 = _inverse_from_cholesky(c1)
        X2 = _inverse_from_cholesky(c2)
        Y2 = X2 @ B
        Q1 = BT @ (X1 @ B)
        Q2 = BT @ Y2
        logdet = self._logdet(c1) + self._logdet(c2)
        # -log det(I - L): grad b^T X1 b, Hess (B^T X1 B)^o2; -log det(L + J/n - sigma I):
        # grad -b^T X2 b, Hess (B^T X2 B)^o2
        inv_a = 1.0 / a
        inv_s = 1.0 / s
        gb = -inv_a + K.T @ inv_s + Q1.diagonal() - Q2.diagonal()
        Hb = (K.T * (inv_s * inv_s)) @ K + Q1 * Q1 + Q2 * Q2
        Hb.flat[:: len(a) + 1] += inv_a * inv_a
        barrier = -float(np.log(a).sum()) - float(np.log(s).sum()) - logdet
        if phase1:
            m = len(a)
            g = np.empty(m + 1)
            g[:m] = gb
            g[m] = -t + np.trace(X2)  # t * (-sigma) - log det(... - sigma I)
            H = np.empty((m + 1, m + 1))
            H[:m, :m] = Hb
            H[m, m] = float(np.sum(X2 * X2))
            H[:m, m] = H[m, :m] = -np.sum(Y2 * Y2, axis=0)
            return -t * sigma + barrier, g, H, (X1, X2, s, None)
        f, gf, Hf = self.objective(sup, a, order=2)
        return t * f + barrier, t * gf + gb, t * Hf + Hb, (X1, X2, s, (f, gf))

    def _newton(self, sup, x, t, phase1, tol=None, maxit=60, stop=None):
        tol = self.newton_tol if tol is None else tol
        """Damped Newton centring of phi_t from the strictly feasible x. Returns (x, info, steps)."""
        steps = 0
        for _ in range(maxit):
            phi, g, H, info = self._derivs(sup, x, t, phase1)
            self._lastH = H
            if stop is not None and stop(x, info):
                return x, info, steps, True
            try:
                dx = -np.linalg.solve(H, g)
            except np.linalg.LinAlgError:
                dx = -np.linalg.lstsq(H, g, rcond=None)[0]
            dec = float(-g @ dx)
            if dec / 2.0 <= tol:
                return x, info, steps, False
            # largest step keeping the linear constraints strict, then backtracking (Armijo)
            step = 1.0
            a, da = (x[:-1], dx[:-1]) if phase1 else (x, dx)
            neg = da < 0
            if np.any(neg):
                step = min(step, 0.99 * float(np.min(-a[neg] / da[neg])))
            dd = sup["K"] @ da
            slack = self._one_eps - sup["K"] @ a
            pos = dd > 0
            if np.any(pos):
                step = min(step, 0.99 * float(np.min(slack[pos] / dd[pos])))
            while True:
                val = self._barrier_value(sup, x + step * dx, t, phase1)
                if val <= phi - 0.25 * step * dec:
                    break
                step *= 0.5
                if step < 1e-14:
                    return x, info, steps, False
            x = x + step * dx
            steps += 1
        phi, g, H, info = self._derivs(sup, x, t, phase1)
        self._lastH = H
        return x, info, steps, False

    # ------------------------------------------------------------------------------------------
    # public
    # ------------------------------------------------------------------------------------------

    def pairs_of(self, Pi: np.ndarray) -> np.ndarray:
        return np.flatnonzero(np.asarray(Pi, bool)[self.iu, self.ju])

    def weights(self, sup, a) -> np.ndarray:
        return np.eye(self.n) - self._laplacian(sup, a)

    def _initial_point(self, sup, start):
        """A strictly feasible a for the phase-1 problem (no sigma) or the given warm start."""
        if start is not None:
            a = np.asarray(start, float).copy()
            newmask = a <= 0
            if np.any(newmask):
                # new edges: a small weight that keeps every inequality strict
                delta = 1e-2
                base = a.copy()
                for _ in range(40):
                    a = base.copy()
                    a[newmask] = delta
                    if self._feasible_parts(sup, a, self.mu) is not None:
                        return a, True
                    delta *= 0.5
                a = None
            elif self._feasible_parts(sup, a, self.mu) is not None:
                return a, True
        # equal weights c with weighted degrees c deg_p <= min(1/4, (1 - eps)/2): strictly inside
        # a_e > 0 and deg_p < 1 - eps (A_pp > eps), and lambda_max(L) <= 2 max deg_p <= 1/2 < 1
        # (I - L > 0). Only the connectivity LMI may fail here; phase 1 then works on it alone.
        deg = np.bincount(np.concatenate([sup["p"], sup["q"]]), minlength=self.n)
        c = min(0.25, 0.5 * self._one_eps) / max(int(deg.max()), 1)
        a = np.full(sup["m"], c)
        return a, self._feasible_parts(sup, a, self.mu) is not None

    def solve(self, Pi: np.ndarray, start: np.ndarray | None = None,
              cutoff: float = float("inf")) -> LeafSolution:
        """Minimize the objective over A supported on the adjacency ``Pi`` ((n, n) bool).

        ``start`` (m,) over the support's edges in pair order: a warm start, e.g. the parent's
        ``start`` with 0 on the new edges. ``cutoff``: stop with status "pruned" as soon as the
        certified lower bound reaches it (the caller has an incumbent at least that good).
        """
        pairs = self.pairs_of(Pi)
        sup = self._setup(pairs)
        with single_thread_blas():
            return self.solve_support(sup, start, cutoff)

    def solve_support(self, sup, start=None, cutoff=float("inf")) -> LeafSolution:
        """:meth:`solve` on prepared support data; numerical failures come back as "error"."""
        if sup["m"] == 0:
            return LeafSolution("infeasible", message="empty support")
        if self._one_eps <= 0.0:
            # eps = 1: A_pp >= 1 with unit row sums forces A = I (every a_e = 0), no interior
            if self.mu_cert > 0.0:
                return LeafSolution("infeasible", message="eps = 1 forces A = I, whose lambda_2 = 0 < mu")
            return LeafSolution("error", message="eps = 1 and mu = 0: only A = I, no interior point")
        try:
            sol = self._solve_support(sup, start, cutoff)
        except (_NotStrictlyFeasible, np.linalg.LinAlgError, FloatingPointError, ValueError) as exc:
            return LeafSolution("error", message=f"barrier failed: {type(exc).__name__}: {exc}")
        if sol.status == "optimal" and (not np.isfinite(sol.value) or sol.A is None
                                        or not np.all(np.isfinite(sol.A))):
            return LeafSolution("error", newton=sol.newton, message="barrier: non-finite solution")
        return sol

    def _solve_support(self, sup, start, cutoff) -> LeafSolution:
        n, m = self.n, sup["m"]
        nu = m + 3 * n
        newton = 0
        a, ok = self._initial_point(sup, start)
        if not ok:
            # phase 1: maximize sigma s.t. L + J/n - sigma I > 0 and the rest
            lam = np.linalg.eigvalsh(self._laplacian(sup, a) + self.J)[0]
            x = np.append(a, lam - max(0.5 * abs(lam), 1e-3))
            nu1 = nu + 0.0
            t = 1.0
            target = self.mu + 1e-9
            found = False
            for _ in range(60):
                x, info, st, hit = self._newton(sup, x, t, True, tol=1e-8,
                                                stop=lambda z, info: z[-1] > target)
                newton += st
                if hit or x[-1] > target:
                    found = True
                    break
                X1, X2, s, _ = info
                w = 1.0 / s
                # infeasibility certificate with Z1 = X1, Z2 = X2 (scale-free)
                cert_full = self._cert(sup, X1, X2, w)
                c0, coef = cert_full
                sig_ub = x[-1] + nu1 / t
                own = c0 + 0.5 * np.sum(np.maximum(0.0, coef[sup["pairs"]]))
                if own < 0:
                    return LeafSolution("infeasible", cert0=c0, cert=coef, newton=newton,
                                        message="phase 1 certificate: max lambda_2 < mu")
                if sig_ub < self.mu_cert:
                    # duality: max lambda_2 <= sig_ub < mu - MU_TOL
                    return LeafSolution("infeasible", cert0=c0, cert=coef, newton=newton,
                                        message="phase 1 bound: max lambda_2 < mu")
                if sig_ub < target and nu1 / t < 1e-10:
                    # max lambda_2 in [mu - MU_TOL, mu + 1e-9): on the margin (the boundary point
                    # is feasible), but no point inside to start phase 2 from; the caller falls
                    # back to cvxpy + Clarabel, which needs no interior
                    return LeafSolution("error", newton=newton,
                                        message="no strictly feasible start: max lambda_2 on the margin")
                t *= 8.0
            if not found:
                return LeafSolution("error", newton=newton, message="phase 1 did not converge")
            a = x[:-1]
            # push a little further inside along the phase-1 direction is not needed: the
            # phase-2 barrier starts at this strictly feasible point
            if self._feasible_parts(sup, a, self.mu) is None:
                return LeafSolution("error", newton=newton, message="phase 1 point infeasible")
        # phase 2: t0 balances the objective and barrier gradients in the Newton metric
        phi, g, H, info = self._derivs(sup, a, 1.0, False)
        X1, X2, s, (f0, gf) = info
        scale = nu / max(abs(f0), 1e-12)
        try:
            u = np.linalg.solve(H, gf)
            t = -float((g - gf) @ u) / float(gf @ u)  # Python floats: 0/0 raises, numpy's would warn
        except (np.linalg.LinAlgError, ZeroDivisionError):
            t = scale
        if not np.isfinite(t):
            t = scale
        t = min(max(t, 0.3 * scale), 1e2 * scale)
        first_center = None
        best = {"lower": -float("inf")}

        def certify(x, info):
            """Certificate at the current iterate; True when the gap goal or the cutoff is met."""
            X1, X2, s, (f, gf) = info
            const, rho = self._lower(sup, x, t, f, X1, X2, s)
            low = const + 0.5 * float(np.sum(np.minimum(0.0, rho[sup["pairs"]])))
            if low > best["lower"]:
                best.update(lower=low, const=const, rho=rho)
            return (best["lower"] >= cutoff
                    or f - best["lower"] <= self.gap_tol * max(abs(f), 1e-12))

        f = f0
        for _ in range(40):
            # loose centring while nu/t is far from the goal. The certificate needs an accurate
            # centre (the centring residual enters rho), so in the last centrings it is
            # evaluated at every Newton iterate and ends the solve as soon as it is good enough.
            target = self.gap_tol * max(abs(f), 1e-12)
            final = nu / t <= 0.3 * target
            check = final or np.isfinite(cutoff)
            a, info, st, hit = self._newton(sup, a, t, False,
                                            tol=1e-10 if final else self.newton_tol,
                                            maxit=25 if final else 60,
                                            stop=certify if final else None)
            newton += st
            if first_center is None:
                first_center = a.copy()
            f, gf = info[3]
            if check and not hit:
                hit = certify(a, info)
            if best["lower"] >= cutoff:
                return LeafSolution("pruned", f, best["lower"], None, a, best["const"],
                                    best["rho"], start=first_center, newton=newton)
            if hit and final:
                break
            if final and nu / t < 0.03 * self.gap_tol * max(abs(f), 1e-12):
                # round-off of inv(M) near the boundary limits the certificate (about
                # cond(M) * 1e-16): keep the best bound found, the gap is reported
                break
            t = self._predict(sup, a, t, gf)
        else:
            return LeafSolution("error", newton=newton, message="barrier did not converge")
        lower, best_const, best_rho = best["lower"], best["const"], best["rho"]
        return LeafSolution("optimal", f, min(lower, f), self.weights(sup, a), a, best_const,
                            best_rho, start=first_center, newton=newton)

    def _predict(self, sup, a, t, gf):
        """Predictor along the central path: t grad f + grad b = 0 gives dx/dt = -H^-1 grad f.
        Moves ``a`` (in place) towards the centre at kappa t, shortened to stay strictly feasible;
        returns the new t."""
        t_new = self.kappa * t
        try:
            dxdt = -np.linalg.solve(self._lastH, gf)
        except np.linalg.LinAlgError:
            return t_new
        step = t_new - t
        for _ in range(30):
            cand = a + step * dxdt
            if np.isfinite(self._barrier_value(sup, cand, t_new, False)):
                a[:] = cand
                break
            step *= 0.5
        return t_new

    def _cert(self, sup, X1, X2, w):
        """Infeasibility certificate (c0, coef over all pairs) from Z1 = X1, Z2 = X2, w, for the
        margin mu - MU_TOL (so it also proves that mu itself cannot be met)."""
        n = self.n
        iu, ju = self.iu, self.ju
        c0 = np.trace(X1) + X2.sum() / n - self.mu_cert * np.trace(X2) + (1.0 - self.eps) * w.sum()
        d1 = np.diag(X1)
        d2 = np.diag(X2)
        bZ1b = d1[iu] + d1[ju] - 2.0 * X1[iu, ju]
        bZ2b = d2[iu] + d2[ju] - 2.0 * X2[iu, ju]
        coef = -bZ1b + bZ2b - w[iu] - w[ju]
        scale = np.trace(X2)
        return c0 / scale, coef / scale

    def _lower(self, sup, a, t, f, X1, X2, s):
        """Lower-bound certificate (const, rho over all pairs); see the module docstring."""
        n = self.n
        iu, ju = self.iu, self.ju
        Z1, Z2, w = X1 / t, X2 / t, 1.0 / (t * s)
        gfull = self.full_gradient(sup, a)
        d1, d2 = np.diag(Z1), np.diag(Z2)
        rho = (gfull + d1[iu] + d1[ju] - 2.0 * Z1[iu, ju] - (d2[iu] + d2[ju] - 2.0 * Z2[iu, ju])
               + w[iu] + w[ju])
        ga = gfull[sup["pairs"]]
        const = (f - float(ga @ a) - np.trace(Z1) - (Z2.sum() / n - self.mu * np.trace(Z2))
                 - (1.0 - self.eps) * w.sum())
        return float(const), rho
