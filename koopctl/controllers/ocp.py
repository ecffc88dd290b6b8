"""The one optimal control formulation of koopctl, in CasADi.

:class:`OptimalControlProblem` states the finite-horizon problem

    minimise    Σ_{k=0}^{L-1} ( h(s_k)ᵀ Q h(s_k) + w_kᵀ R w_k ) + h_T(s_L)ᵀ P h_T(s_L)
    subject to  s_{k+1} = f(s_k, w_k),   s_0 = ŝ,   w_lo ≤ w_k ≤ w_hi,   [s_lo ≤ s_k ≤ s_hi, k ≥ 1]

for any dynamics Function ``f(s, w) -> s_next``, cost output ``h`` and terminal output ``h_T``.
It knows nothing about Koopman models: a lifted linear step, the step through a lift, or a
true-model step all plug in the same way. Three transcriptions are built from it, each once,
then called every sample with a warm start:

- :meth:`OptimalControlProblem.condensed_qp` — linear dynamics and affine outputs only: the
  states are eliminated (condensing), leaving a dense box-constrained QP in the inputs solved
  through CasADi's ``conic`` interface. The Hessian and the map s0 -> gradient are computed
  once at build time.
- :meth:`OptimalControlProblem.scheduled_qp` — dynamics s⁺ = A s + B(s) w + f0 (a linear drift
  and an input matrix that depends on the state, such as a bilinear model): the input matrix is
  evaluated along a given state schedule, which makes the problem a linear time-varying QP,
  condensed every sample from precomputed powers of A (output Markov parameters).
- :meth:`OptimalControlProblem.real_time_iteration` — any smooth dynamics: one Gauss–Newton SQP
  step per call on the condensed QP of the problem linearised along a given plan (the
  real-time iteration of Diehl et al., as in acados): along the rollout of the plan's inputs
  (single shooting, optional Armijo line search on the exact objective) or along given plan
  states with their gaps (multiple shooting).
- :meth:`OptimalControlProblem.multiple_shooting` — states × time and inputs × time decision
  variables, interleaved stage by stage ``[s_0, w_0, s_1, w_1, ..., s_L]``, solved by an NLP
  plugin (IPOPT by default) or, for a linear-quadratic problem, by a QP plugin (the
  interleaving is the layout HPIPM and FATROP expect).

Every transcription exposes a CasADi Function with named inputs and outputs (``.function``)
and a ``solve`` (``step`` for the real-time iteration) method that returns an
:class:`OCPSolution` with rows = time steps. The Functions are called through their zero-copy
buffers (about 1 µs of call overhead instead of about 50 µs for numpy arguments).

HPIPM segfaulted on a dense condensed QP here (it needs the stage structure), so HPIPM and
FATROP are accepted only by :meth:`OptimalControlProblem.multiple_shooting`.

Box-QP answers are certified: the solution w of min ½wᵀHw + gᵀw, lo ≤ w ≤ hi is optimal iff
w = Π_[lo,hi](w − (Hw + g)), so the residual of that fixed point (scaled) is computed after
every QP solve and a solve whose residual exceeds ``kkt_tol`` is reported as failed, whatever
the plugin's own status says (some plugins return wrong or loose answers quietly).
"""
from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field
from typing import Any, Optional, Union

import casadi as ca
import numpy as np
import scipy.linalg

from .._validation import (
    ShapeError,
    ConditioningWarning,
    SolverError,
    TerminalWeightWarning,
    as_1d,
    as_square,
    check_bounds,
    check_positive_int,
    check_psd,
)

__all__ = [
    "OptimalControlProblem",
    "OCPSolution",
    "CondensedQP",
    "RealTimeIteration",
    "MultipleShooting",
    "SingleShooting",
    "ScheduledQP",
    "DareSolution",
    "solve_dare",
    "terminal_dare",
    "unstable_modes",
    "QP_SOLVER_OPTIONS",
    "NLP_SOLVER_OPTIONS",
    "box_qp_residual",
]

#: Default options per QP plugin (merged under the user's ``solver_options``). Tolerances are
#: tightened where the plugin's defaults are loose, as measured here on the condensed pendulum
#: QPs: OSQP's 1e-3 gave box-QP residuals up to 1e-3 and PROXQP's up to 3e-2; DAQP at its default
#: primal tolerance once returned "success" with a residual of 2.5e-6 (caught by the certificate),
#: never with 1e-9 (same speed).
QP_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "daqp": {"daqp": {"primal_tol": 1e-9}},
    "qpoases": {"printLevel": "none", "sparse": False, "hessian_type": "posdef"},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 100000}},
    "piqp": {"piqp": {"verbose": False}},
    "proxqp": {"proxqp": {"verbose": False, "eps_abs": 1e-9}},
    "highs": {"highs": {"output_flag": False}},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "ipqp": {"print_iter": False, "print_header": False, "print_info": False},
    "superscs": {"superscs": {"verbose": 0}},
    "hpipm": {"hpipm": {}},
    "fatrop": {},
}

#: Default options per NLP plugin (merged under the user's ``solver_options``).
NLP_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "ipopt": {"print_time": False,
              "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 200, "tol": 1e-8}},
    "sqpmethod": {"print_time": False, "print_header": False, "print_iteration": False,
                  "print_status": False, "qpsol": "qrqp",
                  "qpsol_options": {"print_iter": False, "print_header": False,
                                    "print_info": False, "error_on_fail": False}},
    "fatrop": {"print_time": False, "fatrop": {"print_level": 0}},
}

_STAGEWISE_ONLY = ("hpipm", "fatrop")  # need the stage structure: multiple shooting only


# ----------------------------------------------------------------------------------- helpers
def _merge(defaults: dict[str, Any], user: Optional[dict[str, Any]]) -> dict[str, Any]:
    """Merge user options over defaults, one level deep for nested plugin dictionaries."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in defaults.items()}
    for k, v in (user or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = v
    return out


class _Buffered:
    """Call a CasADi Function through its zero-copy buffer (≈1 µs overhead instead of ≈50 µs).

    Inputs and outputs are dense numpy vectors in CasADi's column-major order; a (rows = time)
    C-ordered array of shape (T, n) is exactly the column-major vector of the n × T matrix.
    """

    def __init__(self, f: ca.Function) -> None:
        for i in range(f.n_in()):
            if f.nnz_in(i) != f.numel_in(i):
                raise ValueError(f"{f.name()}: input {f.name_in(i)} is not dense")
        for i in range(f.n_out()):
            if f.nnz_out(i) != f.numel_out(i):
                raise ValueError(f"{f.name()}: output {f.name_out(i)} is not dense")
        self.f = f
        self._buf, self._eval = f.buffer()
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        for a, v in zip(self.args, args):
            a[:] = np.ravel(v)
        self._eval()
        return self.res

    def stats(self) -> dict[str, Any]:
        return self._buf.stats()


def box_qp_residual(H: np.ndarray, g: np.ndarray, w: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray) -> float:
    """Scaled optimality residual of w for min ½wᵀHw + gᵀw s.t. lo ≤ w ≤ hi (H positive definite).

    Returns ‖w − Π(w − (Hw + g))‖∞ / (1 + ‖g‖∞), zero exactly at the unique minimiser; it also
    counts any bound violation of w.
    """
    r = w - np.minimum(np.maximum(w - (H @ w + g), lo), hi)
    return float(np.abs(r).max(initial=0.0) / (1.0 + np.abs(g).max(initial=0.0)))


@dataclass
class DareSolution:
    """Solution of the discrete algebraic Riccati equation.

    Attributes
    ----------
    P : ndarray, (n, n)
        Cost-to-go matrix.
    K : ndarray, (m, n)
        Optimal gain: w = −K s.
    Q : ndarray, (n, n)
        The state weight actually used (``Q + regularization · I``; on the stabilisable part,
        ``Q + regularization · V Vᵀ``).
    regularization : float
        The ε added to Q's diagonal (0 unless the DARE needed it).
    dropped : ndarray of complex, (r,)
        Eigenvalues of A left out of the DARE (``drop_unreachable=True`` only; empty when the
        full DARE was solved). P and K are zero on their left-invariant subspace.
    """

    P: np.ndarray
    K: np.ndarray
    Q: np.ndarray
    regularization: float
    dropped: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=complex))


#: Reachability (see :func:`unstable_modes`) at or below which an unstable mode counts as
#: unreachable: the input matrix of a fitted model carries round-off of about 1e-16 in
#: directions the input cannot move (scipy then "solves" the DARE with P ~ 1e30).
_UNREACHABLE = 1e-10


def unstable_modes(A: Any, B: Any) -> list[tuple[complex, float]]:
    """The eigenvalues of A with |λ| ≥ 1 and how well the input reaches each, least reachable first.

    The reachability of λ is the PBH measure σ_min([A − λI, B]) / ‖B‖₂ (0: some mode of λ
    cannot be moved by the input; a DARE has a stabilising solution only if every λ with
    |λ| ≥ 1 has a positive one). A repeated eigenvalue is listed once per multiplicity.

    Parameters
    ----------
    A : array_like, (n, n)
    B : array_like, (n, m)

    Returns
    -------
    list of (complex, float)
        ``(λ, reachability)`` pairs, ascending reachability.
    """
    A = np.asarray(A, dtype=float)
    B = np.asarray(B, dtype=float)
    n = A.shape[0]
    lam = np.linalg.eigvals(A)
    nb = max(float(np.linalg.norm(B, 2)), np.finfo(float).tiny)
    out = []
    for i in np.flatnonzero(np.abs(lam) >= 1.0):
        sig = np.linalg.svd(np.hstack([A - lam[i] * np.eye(n), B]), compute_uv=False)[-1]
        out.append((complex(lam[i]), float(sig / nb)))
    out.sort(key=lambda t: (t[1], -abs(t[0])))
    return out


def _describe_modes(modes: list[tuple[complex, float]], limit: int = 6) -> str:
    parts = []
    for lam, mu in modes[:limit]:
        lam_s = f"{lam.real:.4g}" if abs(lam.imag) < 1e-12 else f"{lam.real:.4g}{lam.imag:+.4g}j"
        parts.append(f"{lam_s} (|λ| {abs(lam):.4g}, reachability {mu:.1e})")
    more = f" and {len(modes) - limit} more" if len(modes) > limit else ""
    return ", ".join(parts) + more


def _dare_attempts(A, B, Q, R, max_regularization):
    """The regularisation ladder of :func:`solve_dare`: (DareSolution or None, last error)."""
    n = A.shape[0]
    scale = max(1.0, float(np.trace(Q)) / n)
    eps_list = [0.0] + [10.0 ** e for e in range(-12, 1) if 10.0 ** e <= max_regularization]
    last_error = "no attempt"
    for eps in eps_list:
        Qe = Q + eps * scale * np.eye(n)
        try:
            P = scipy.linalg.solve_discrete_are(A, B, Qe, R)
        except (np.linalg.LinAlgError, ValueError) as exc:
            last_error = str(exc)
            continue
        if not np.all(np.isfinite(P)):
            last_error = "non-finite solution"
            continue
        P = 0.5 * (P + P.T)
        K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
        rho = float(np.max(np.abs(np.linalg.eigvals(A - B @ K))))
        lam_min = float(np.linalg.eigvalsh(P).min())
        resid = A.T @ P @ A - P - A.T @ P @ B @ K + Qe
        rel = float(np.abs(resid).max() / max(1.0, np.abs(P).max()))
        if rho < 1.0 and lam_min > -1e-8 * max(1.0, np.abs(P).max()) and rel < 1e-6:
            return DareSolution(P=P, K=K, Q=Qe, regularization=float(eps * scale)), last_error
        last_error = f"spectral radius of A − BK {rho:.6g}, min eig(P) {lam_min:.3g}, residual {rel:.1e}"
    return None, last_error


def _dare_on_stabilisable_part(A, B, Q, R, max_regularization, modes):
    """Drop the least reachable unstable modes (conjugate pairs together), fewest first, until the
    DARE of the rest solves; (DareSolution or None, last error)."""
    last_error = "no unstable mode to drop"
    groups: list[list[complex]] = []
    for lam, _ in modes:  # conjugates are adjacent or equal in reachability: group them
        if lam.imag < 0 and any(abs(g[0] - lam.conjugate()) < 1e-9 * (1 + abs(lam)) for g in groups):
            continue
        groups.append([lam] if abs(lam.imag) < 1e-12 else [lam, lam.conjugate()])
    for k in range(1, len(groups) + 1):
        drop = [lam for g in groups[:k] for lam in g]

        def select(x, y, drop=drop):
            return any(abs(complex(x, y) - lam) <= 1e-8 * (1.0 + abs(lam)) for lam in drop)

        # left-invariant subspace of the dropped modes = the leading Schur vectors of Aᵀ; its
        # orthogonal complement V is A-invariant and (for unreachable modes) holds range(B)
        _, Z, sdim = scipy.linalg.schur(A.T, output="real", sort=select)
        if sdim != len(drop):
            last_error = f"could not separate {len(drop)} eigenvalues (Schur selected {sdim})"
            continue
        V = Z[:, sdim:]
        sol, last_error = _dare_attempts(V.T @ A @ V, V.T @ B, V.T @ Q @ V, R, max_regularization)
        if sol is not None:
            eps = sol.regularization
            return DareSolution(P=V @ sol.P @ V.T, K=sol.K @ V.T, Q=Q + eps * (V @ V.T),
                                regularization=eps, dropped=np.array(drop, dtype=complex)), last_error
    return None, last_error


def solve_dare(A: Any, B: Any, Q: Any, R: Any, max_regularization: float = 1e-6,
               drop_unreachable: bool = False) -> DareSolution:
    """Stabilising solution of P = AᵀPA − AᵀPB(R + BᵀPB)⁻¹BᵀPA + Q, and the gain K.

    A lifted weight Q = CᵀQ_xC has rank ≤ n in a lift of width N, so a lifted mode that the cost
    does not see and that is not stable makes the DARE unsolvable. In that case (scipy raises,
    or the answer is not finite, not PSD, or not stabilising), ε·s·I is added to Q with
    s = max(1, trace(Q)/n) and ε = 1e-12, 1e-11, ..., up to ``max_regularization``; the first ε
    that works is returned in :attr:`DareSolution.regularization` (0 when none was needed).

    A mode with |λ| ≥ 1 that the input cannot reach (reachability ≤ 1e-10 in
    :func:`unstable_modes`, i.e. round-off) or reaches so weakly that the DARE cannot be solved
    accurately (as for spurious unstable modes of a lift fitted on little data) has no
    stabilising solution. With ``drop_unreachable=True`` the DARE is then solved on
    the stabilisable part: the least reachable unstable modes (see :func:`unstable_modes`;
    complex pairs together) are removed, as few as make the rest solvable, through the
    orthonormal complement V of their left-invariant subspace (an ordered real Schur form of
    Aᵀ): P = V P_s Vᵀ and K = K_s Vᵀ with (P_s, K_s) the DARE solution of
    (VᵀAV, VᵀB, VᵀQV, R). The removed eigenvalues are in :attr:`DareSolution.dropped`.

    Parameters
    ----------
    A : array_like, (n, n)
    B : array_like, (n, m)
    Q : array_like, (n, n), symmetric PSD
    R : array_like, (m, m), symmetric positive definite
    max_regularization : float
        Largest ε tried.
    drop_unreachable : bool
        Solve on the stabilisable part when the full DARE has no stabilising solution.

    Returns
    -------
    DareSolution

    Raises
    ------
    SolverError
        No stabilising solution even with the largest regularisation; the message lists the
        unstable eigenvalues with their moduli and reachability, and the remedies.
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    A = as_square(A, "A", n)
    B = np.asarray(B, dtype=float)
    if B.ndim != 2 or B.shape[0] != n:
        raise ShapeError(f"B: expected ({n}, m), found {B.shape}")
    m = B.shape[1]
    Q = check_psd(as_square(Q, "Q", n), "Q")
    R = check_psd(as_square(R, "R", m), "R", definite=True)
    modes = unstable_modes(A, B)
    stuck = [lam for lam, mu in modes if mu <= _UNREACHABLE]
    if stuck:  # (scipy may still "solve" it, with P ~ 1/μ² from round-off in B)
        sol, last_error = None, (f"{len(stuck)} eigenvalues with |λ| ≥ 1 are unreachable to "
                                 f"round-off (reachability ≤ {_UNREACHABLE:.0e})")
    else:
        sol, last_error = _dare_attempts(A, B, Q, R, max_regularization)
    if sol is not None:
        return sol
    if drop_unreachable and np.all(np.isfinite(A)) and np.all(np.isfinite(B)):
        sol, err2 = _dare_on_stabilisable_part(A, B, Q, R, max_regularization, modes)
        if sol is not None:
            return sol
        last_error = f"{last_error}; on the stabilisable part: {err2}"
    where = (f"A has {len(modes)} eigenvalues with |λ| ≥ 1, least reachable first (PBH "
             f"σ_min([A − λI, B])/‖B‖, 0 = unreachable): {_describe_modes(modes)}" if modes else
             "A has no eigenvalue with |λ| ≥ 1, so the equation is badly scaled")
    raise SolverError(
        "the discrete algebraic Riccati equation has no stabilising solution, even with the state "
        f"weight regularised by {max_regularization:g}·I ({last_error}); is (A, B) stabilisable? "
        f"{where}. Remedies: solve_dare(..., drop_unreachable=True) for the DARE on the "
        "stabilisable part; for an MPC terminal weight pass terminal='stage' (or a matrix); for "
        "a model, refit so that these modes are stable or reachable (more data near the goal, a "
        "ridge, a standardised or smaller lift)"
    )


def terminal_dare(A: Any, B: Any, Q: Any, R: Any, owner: str = "terminal_weight='dare'"
                  ) -> Optional[DareSolution]:
    """The default terminal weight: the DARE solution, or None for the stage weight.

    When the DARE has no stabilising solution (Koopman lifts often carry unstable modes the
    input cannot reach, or reaches so weakly that the equation cannot be solved accurately), a
    :class:`~koopctl.TerminalWeightWarning` names those eigenvalues and None is returned: the
    caller then uses the stage weight (``terminal="stage"``, the DKRC paper's terminal term).
    The stage weight was chosen over the DARE on the stabilisable part
    (``solve_dare(..., drop_unreachable=True)``, still available as an explicit matrix) by
    closed-loop measurement: that P stays dominated by the next weakly reachable modes and
    swamped the stage cost (see /work/notes/ctrlsafety/findings.md and the tests). Every MPC of
    koopctl (and so the compiled controllers and the sweep, which build them) gets its default
    terminal weight here.

    Parameters
    ----------
    A, B, Q, R : array_like
        As for :func:`solve_dare`.
    owner : str
        Who asks, for the warning's text.

    Returns
    -------
    DareSolution or None
    """
    try:
        return solve_dare(A, B, Q, R)
    except SolverError as exc:
        reason = str(exc).split("; is (A, B) stabilisable?")[0]
        modes = unstable_modes(A, B)
    warnings.warn(
        f"{owner}: {reason}. A has {len(modes)} eigenvalues with |λ| ≥ 1, least reachable "
        f"first: {_describe_modes(modes, 4)}. The terminal weight falls back to the stage "
        "weight (terminal='stage'); pass terminal='stage' to choose it without this warning, a "
        "matrix such as solve_dare(A, B, Q, R, drop_unreachable=True).P (the DARE on the "
        "stabilisable part) for another, or refit the model so that these modes are stable",
        TerminalWeightWarning, stacklevel=3)
    return None


@dataclass
class OCPSolution:
    """The result of one solve of an :class:`OptimalControlProblem` (rows are time steps).

    Attributes
    ----------
    W : ndarray, (L, m)
        Planned inputs w_0 .. w_{L-1}.
    S : ndarray, (L + 1, n)
        Predicted states s_0 .. s_L (for a real-time iteration: the linearised prediction).
    cost : float
        Objective value (for a real-time iteration: the Gauss–Newton model's value).
    success : bool
        The solver reported success and, for QPs, the box-QP residual is within ``kkt_tol``.
    status : str
        The solver's return status (with the reason when koopctl rejects an answer).
    iterations : int
        Solver iterations (−1 when the plugin does not report them).
    solve_time : float
        Wall time of the solver call, seconds.
    kkt_residual : float
        :func:`box_qp_residual` of the QP answer (NaN for NLP solves).
    extra : dict
        Multipliers for warm starts and other solver-specific data.
    """

    W: np.ndarray
    S: np.ndarray
    cost: float
    success: bool
    status: str
    iterations: int
    solve_time: float
    kkt_residual: float = float("nan")
    extra: dict = field(default_factory=dict)


def _stat_iterations(stats: dict[str, Any]) -> int:
    it = stats.get("iter_count", -1)
    try:
        return int(it)
    except (TypeError, ValueError):
        return -1


def _input_guess(W_guess: Any, ocp: "OptimalControlProblem") -> np.ndarray:
    """W_guess (L, m) as a float array (zeros when None), its shape checked."""
    L, m = ocp.horizon, ocp.n_input
    W = np.zeros((L, m)) if W_guess is None else np.asarray(W_guess, dtype=float)
    if W.shape != (L, m):
        raise ShapeError(f"W_guess: expected ({L}, {m}), found {W.shape}")
    return W


def _check_input_bounds(W: np.ndarray, ocp: "OptimalControlProblem", ok: bool, status: str,
                        bound_tol: float) -> tuple[bool, str]:
    """Reject an NLP answer whose inputs leave the box by more than ``bound_tol`` (relative)."""
    lo, hi = ocp.input_bounds
    excess = float(max(0.0, np.max(lo - W), np.max(W - hi)))
    scale = 1.0 + np.max(np.abs(np.r_[lo, hi][np.isfinite(np.r_[lo, hi])]), initial=0.0)
    if ok and excess > bound_tol * scale:
        return False, f"{status} (rejected: input bound exceeded by {excess:.1e})"
    return ok, status


def _refuse_state_bounds(ocp: "OptimalControlProblem", transcription: str) -> None:
    """Raise if ``ocp`` has state bounds, which ``transcription`` cannot impose."""
    if ocp.state_bounds is not None:
        raise ValueError(
            f"{transcription} cannot impose state_bounds (only input bounds are enforced there); "
            "use multiple_shooting for a problem with state bounds, or drop state_bounds"
        )


def _certify(stats: dict[str, Any], resid: float, kkt_tol: float, finite: bool = True
             ) -> tuple[bool, str]:
    """(success, status) of a box QP: the plugin's success, a finite answer and the box-QP
    residual within ``kkt_tol`` (NaN fails too); the status says why an answer was rejected."""
    solved = bool(stats.get("success", False))
    ok = solved and finite and resid <= kkt_tol
    status = _stat_status(stats)
    if solved and not ok:
        status = (f"{status} (rejected: box-QP residual {resid:.1e} > kkt_tol {kkt_tol:.0e})"
                  if finite else f"{status} (rejected: non-finite answer)")
    return ok, status


def _box_residual_mx(w: ca.MX, H: Any, g: ca.MX, lb: Any, ub: Any) -> ca.MX:
    """:func:`box_qp_residual` as a CasADi expression (evaluated inside a QP's Function).

    CasADi's fmin, fmax and norm_inf drop NaN (as C's fmin does), so a NaN answer would have a
    zero residual and be certified; the residual is NaN (never within a tolerance) unless
    Σw + Σg is finite.
    """
    r = w - ca.fmin(ca.fmax(w - (ca.mtimes(H, w) + g), lb), ub)
    finite = ca.fabs(ca.sum1(w) + ca.sum1(g)) < np.inf
    return ca.if_else(finite, ca.norm_inf(r) / (1 + ca.norm_inf(g)), np.nan)


def _stat_status(stats: dict[str, Any]) -> str:
    st = stats.get("return_status", "")
    if not isinstance(st, str) or not st:
        st = f"{stats.get('unified_return_status', 'unknown')} ({st})"
    return st


# ----------------------------------------------------------------------------------- the OCP
class OptimalControlProblem:
    """A finite-horizon optimal control problem with box input bounds.

    minimise Σ_{k<L} h(s_k)ᵀQh(s_k) + w_kᵀRw_k + h_T(s_L)ᵀPh_T(s_L) subject to
    s_{k+1} = f(s_k, w_k), s_0 = ŝ, w_lo ≤ w_k ≤ w_hi and optional state bounds on s_1..s_L.

    Parameters
    ----------
    dynamics : casadi.Function
        ``f(s, w) -> s_next`` with s (n, 1), w (m, 1); it must evaluate on SX symbols (plain
        CasADi arithmetic, SX or MX, no callbacks).
    horizon : int
        Number of stages L ≥ 1.
    Q : array_like, (p, p) or (p,) diagonal
        Stage weight on the cost output, symmetric PSD.
    R : array_like, (m, m) or (m,) diagonal
        Input weight, symmetric positive definite.
    cost_output : casadi.Function, optional
        ``h(s) -> y`` (p, 1); default ``s − equilibrium``.
    terminal_weight : {"dare", "stage", "none"} or array_like
        ``"dare"`` (default): P solves the DARE of f linearised at (equilibrium, 0) with state
        weight JᵀQJ, J = ∂h/∂s there, and h_T(s) = s − equilibrium (the infinite-horizon
        cost-to-go of the linearisation; needs f(equilibrium, 0) = equilibrium and a differentiable
        h). When that DARE has no stabilising solution, the stage weight is used and a
        :class:`~koopctl.TerminalWeightWarning` says so (see :func:`terminal_dare`); ``dare``
        is then None. ``"stage"``: P = Q on h_T = h (the DKRC paper's terminal term). ``"none"``: no
        terminal cost. An array: P itself, applied to ``terminal_output``.
    terminal_output : casadi.Function, optional
        ``h_T(s) -> y_T``; default ``s − equilibrium``. Only with an array ``terminal_weight``.
    input_bounds : pair of array_like ((m,), (m,)), optional
        ``(w_lo, w_hi)``; infinite entries leave a side free. Default unbounded.
    state_bounds : pair of array_like ((n,), (n,)), optional
        Bounds on s_1 .. s_L. Only :meth:`multiple_shooting` imposes them; the condensed QP,
        the real-time iteration and single shooting refuse a problem that has them
        (``ValueError`` naming the transcription) rather than ignore them.
    equilibrium : array_like, (n,), optional
        The state the default outputs and the DARE refer to; default zeros.

    Attributes
    ----------
    n_state, n_input, horizon : int
    Q, R, P : ndarray
    input_bounds : tuple of ndarray
    dare : DareSolution or None
        The DARE solution when ``terminal_weight="dare"``.
    is_linear_quadratic : bool
        f is affine in (s, w) and h, h_T are affine in s, so the problem is a QP.

    Raises
    ------
    ShapeError
        Dynamics, outputs or weights of inconsistent sizes.
    ValueError
        Horizon < 1, non-PSD Q or P, R not positive definite, lower bound above upper bound, or
        a DARE terminal weight at a point that is not an equilibrium.
    TypeError
        ``dynamics`` or an output that is not a casadi.Function.
    """

    def __init__(
        self,
        dynamics: ca.Function,
        horizon: int,
        Q: Any,
        R: Any,
        cost_output: Optional[ca.Function] = None,
        terminal_weight: Union[str, Any] = "dare",
        terminal_output: Optional[ca.Function] = None,
        input_bounds: Optional[tuple[Any, Any]] = None,
        state_bounds: Optional[tuple[Any, Any]] = None,
        equilibrium: Any = None,
    ) -> None:
        if not isinstance(dynamics, ca.Function):
            raise TypeError(f"dynamics must be a casadi.Function, got {type(dynamics).__name__}")
        if dynamics.n_in() != 2 or dynamics.n_out() != 1:
            raise ShapeError(
                f"dynamics must map (s, w) -> s_next; it has {dynamics.n_in()} inputs and "
                f"{dynamics.n_out()} outputs"
            )
        n, m = dynamics.size1_in(0), dynamics.size1_in(1)
        if dynamics.size2_in(0) != 1 or dynamics.size2_in(1) != 1 or dynamics.size_out(0) != (n, 1):
            raise ShapeError(
                f"dynamics must take column vectors s ({n}, 1), w ({m}, 1) and return ({n}, 1); "
                f"found inputs {dynamics.size_in(0)}, {dynamics.size_in(1)} and output "
                f"{dynamics.size_out(0)}"
            )
        self.dynamics = dynamics
        self._f_buf: Optional[_Buffered] = None
        self.n_state, self.n_input = n, m
        self.horizon = check_positive_int(horizon, "horizon")
        self.equilibrium = np.zeros(n) if equilibrium is None else as_1d(equilibrium, "equilibrium", n)

        s = ca.SX.sym("s", n)
        w = ca.SX.sym("w", m)
        try:
            self._f_expr = dynamics(s, w)
        except RuntimeError as exc:
            raise TypeError(f"dynamics must evaluate on SX symbols: {exc}") from None
        self._s, self._w = s, w
        self.cost_output = self._output(cost_output, "cost_output")
        p = self.cost_output.size1_out(0)
        self.Q = check_psd(as_square(Q, "Q", p), "Q")
        self.R = check_psd(as_square(R, "R", m), "R", definite=True)
        if input_bounds is None:
            self.input_bounds = (np.full(m, -np.inf), np.full(m, np.inf))
        else:
            self.input_bounds = check_bounds(input_bounds, m, "input_bounds")
        self.state_bounds = None if state_bounds is None else check_bounds(state_bounds, n, "state_bounds")

        self.dare: Optional[DareSolution] = None
        if isinstance(terminal_weight, str):
            if terminal_output is not None:
                raise ValueError("terminal_output is only used with an array terminal_weight")
            if terminal_weight not in ("dare", "stage", "none"):
                raise ValueError(
                    f"terminal_weight must be 'dare', 'stage', 'none' or a matrix, got {terminal_weight!r}"
                )
            if terminal_weight == "dare":
                self.dare = self._dare()
            if self.dare is not None:
                self.terminal_output = self._output(None, "terminal_output")
                self.P = self.dare.P
            elif terminal_weight in ("dare", "stage"):  # "dare" without a solution: warned
                self.terminal_output = self.cost_output
                self.P = self.Q.copy()
            else:
                self.terminal_output = self._output(None, "terminal_output")
                self.P = np.zeros((n, n))
        else:
            self.terminal_output = self._output(terminal_output, "terminal_output")
            pT = self.terminal_output.size1_out(0)
            self.P = check_psd(as_square(terminal_weight, "terminal_weight", pT), "terminal_weight")

        x = ca.vertcat(s, w)
        self.is_linear_quadratic = bool(
            ca.is_linear(self._f_expr, x)
            and ca.is_linear(self.cost_output(s), s)
            and ca.is_linear(self.terminal_output(s), s)
        )

    # ------------------------------------------------------------------ internals
    def _output(self, fun: Optional[ca.Function], name: str) -> ca.Function:
        n = self.n_state
        if fun is None:
            s = ca.SX.sym("s", n)
            return ca.Function(name, [s], [s - ca.DM(self.equilibrium)], ["s"], ["y"])
        if not isinstance(fun, ca.Function):
            raise TypeError(f"{name} must be a casadi.Function, got {type(fun).__name__}")
        if fun.n_in() != 1 or fun.n_out() != 1 or fun.size_in(0) != (n, 1) or fun.size2_out(0) != 1:
            raise ShapeError(f"{name} must map s ({n}, 1) -> y (p, 1); found {fun.size_in(0)} -> "
                             f"{fun.size_out(0) if fun.n_out() else 'nothing'}")
        return fun

    def _dare(self) -> Optional[DareSolution]:
        s, w = self._s, self._w
        lin = ca.Function("lin", [s, w], [self._f_expr, ca.jacobian(self._f_expr, s),
                                          ca.jacobian(self._f_expr, w),
                                          ca.jacobian(self.cost_output(s), s)])
        f0, A, B, J = (np.array(v) for v in lin(self.equilibrium, np.zeros(self.n_input)))
        gap = np.abs(f0.ravel() - self.equilibrium).max()
        if gap > 1e-8 * max(1.0, np.abs(self.equilibrium).max()):
            raise ValueError(
                f"terminal_weight='dare' needs an equilibrium: f(equilibrium, 0) differs from the "
                f"equilibrium by {gap:.3g}; give equilibrium= or an explicit terminal_weight"
            )
        return terminal_dare(A, B, J.T @ self.Q @ J, self.R)

    def _affine_data(self) -> dict[str, np.ndarray]:
        """Constant Jacobians and offsets of an affine problem: f = A s + B w + f0, h = Jh s + h0, h_T = JT s + hT0."""
        s, w = self._s, self._w
        h, hT = self.cost_output(s), self.terminal_output(s)
        fun = ca.Function("affine", [s, w], [self._f_expr, ca.jacobian(self._f_expr, s),
                                             ca.jacobian(self._f_expr, w), h, ca.jacobian(h, s),
                                             hT, ca.jacobian(hT, s)])
        out = [np.array(v) for v in fun(np.zeros(self.n_state), np.zeros(self.n_input))]
        keys = ("f0", "A", "B", "h0", "Jh", "hT0", "JT")
        d = dict(zip(keys, out))
        for k in ("f0", "h0", "hT0"):
            d[k] = d[k].ravel()
        return d

    def stage_costs(self) -> ca.Function:
        """The objective as a Function ``cost(S, W) -> J`` with S (n, L+1), W (m, L) (columns = time)."""
        n, m, L = self.n_state, self.n_input, self.horizon
        S = self._symbol.sym("S", n, L + 1)
        W = self._symbol.sym("W", m, L)
        J = 0
        for k in range(L):
            y = self.cost_output(S[:, k])
            J += ca.bilin(ca.DM(self.Q), y, y) + ca.bilin(ca.DM(self.R), W[:, k], W[:, k])
        yT = self.terminal_output(S[:, L])
        J += ca.bilin(ca.DM(self.P), yT, yT)
        return ca.Function("cost", [S, W], [J], ["S", "W"], ["cost"])

    def rollout(self, s0: Any, W: Any) -> np.ndarray:
        """Simulate the dynamics: s0 (n,), W (L', m) -> S (L' + 1, n)."""
        s0 = as_1d(s0, "s0", self.n_state)
        W = np.asarray(W, dtype=float).reshape(-1, self.n_input)
        F = self.dynamics.mapaccum(W.shape[0])
        S = np.array(F(s0, W.T)).T
        return np.vstack([s0, S])

    def shift(self, S: np.ndarray, W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Shift a plan one sample forward: drop stage 0, repeat the last input, extend the states.

        Parameters
        ----------
        S : ndarray, (L + 1, n)
        W : ndarray, (L, m)

        Returns
        -------
        S_next : ndarray, (L + 1, n)
            ``[s_1, ..., s_L, f(s_L, w_{L-1})]``.
        W_next : ndarray, (L, m)
            ``[w_1, ..., w_{L-1}, w_{L-1}]``.
        """
        if self._f_buf is None:
            self._f_buf = _Buffered(self.dynamics)
        W_next = np.empty_like(W)
        W_next[:-1], W_next[-1] = W[1:], W[-1]
        S_next = np.empty_like(S)
        S_next[:-1] = S[1:]
        S_next[-1] = self._f_buf(S[-1], W[-1])[0]
        return S_next, W_next

    @property
    def _symbol(self):
        """MX when any of the user's Functions is an MX Function (kept whole: fast matrix ops), else SX."""
        funs = (self.dynamics, self.cost_output, self.terminal_output)
        return ca.MX if any(f.is_a("MXFunction") for f in funs) else ca.SX

    def _linearisations(self) -> dict[str, Any]:
        """One stage's symbols s, w, f(s, w), h(s), h_T(s) (in :attr:`_symbol`) and the Functions
        ``stage_linearisation`` (s, w) -> (f, ∂f/∂s, ∂f/∂w, h, ∂h/∂s) and
        ``terminal_linearisation`` s -> (h_T, ∂h_T/∂s), shared by the RTI and the SQP."""
        X = self._symbol
        s, w = X.sym("s", self.n_state), X.sym("w", self.n_input)
        f = self.dynamics(s, w)
        h = self.cost_output(s)
        hT = self.terminal_output(s)
        lin = ca.Function("stage_linearisation", [s, w],
                          [f, ca.jacobian(f, s), ca.jacobian(f, w), h, ca.jacobian(h, s)])
        linT = ca.Function("terminal_linearisation", [s], [hT, ca.jacobian(hT, s)])
        return {"s": s, "w": w, "f": f, "h": h, "hT": hT, "functions": (lin, linT)}

    def _rti_data_function(self, shooting: str = "single") -> ca.Function:
        """Condensed Gauss–Newton QP of the problem linearised along (S_lin, W_lin).

        With δs_0 = s0 − s̄_0 and δs_{k+1} = A_k δs_k + B_k δw_k + d_k (d_k the gap
        f(s̄_k, w̄_k) − s̄_{k+1}), δS = c + Γ δW, and the objective is ½δWᵀHδW + gᵀδW + J0.
        The stage linearisations are one Function mapped over the horizon (in the symbol type
        of the user's Functions); the condensing is a separate MX Function of them
        (:meth:`_condense_function`).
        """
        n, m, L = self.n_state, self.n_input, self.horizon
        p, pT = self.cost_output.size1_out(0), self.terminal_output.size1_out(0)
        lin, linT = self._linearisations()["functions"]
        lin_map = lin.map(L)

        condense = self._condense_function(p, pT)
        s0m = ca.MX.sym("s0", n)
        Sm = ca.MX.sym("S_lin", n, L + 1)
        Wm = ca.MX.sym("W_lin", m, L)
        if shooting == "single":
            # linearise along the rollout of W_lin from s0 (no gaps): one pass that simulates
            # and linearises, stage k's state being the accumulated output of stage k − 1
            roll = lin.mapaccum("rollout_linearisation", L, [0], [0])
            Fm, Am, Bm, Hm, Jm = roll(s0m, Wm)
            Sm = ca.horzcat(s0m, Fm)
        else:
            Fm, Am, Bm, Hm, Jm = lin_map(Sm[:, :L], Wm)
        hTm, JTm = linT(Sm[:, L])
        out = condense(s0m, Sm, Wm, Fm, Am, Bm, Hm, Jm, hTm, JTm)
        return ca.Function("rti_qp_data", [s0m, Wm], [Sm] + list(out), ["s0", "W_lin"],
                           ["S_base", "H", "g", "Gamma", "c", "J0"]) if shooting == "single" else \
            ca.Function("rti_qp_data", [s0m, Sm, Wm], [Sm] + list(out), ["s0", "S_lin", "W_lin"],
                        ["S_base", "H", "g", "Gamma", "c", "J0"])

    def _condense_function(self, p: int, pT: int) -> ca.Function:
        """The condensing of the linearised problem, on MX (whole-matrix operations).

        ``condense(s0, S_lin, W_lin, F, A, B, h, Jh, hT, JT) -> (H, g, Gamma, c, J0)``: with the
        stage Jacobians A_k, B_k, the gaps F_k − s̄_{k+1}, the outputs h_k and their Jacobians,
        δS = c + Γ δW (Γ block lower triangular) and the Gauss–Newton objective
        ½δWᵀHδW + gᵀδW + J0. Γ is built stage by stage from its non-zero blocks only
        (Γ_{k+1} = A_k Γ_k with B_k appended: L²N²m/2 multiply-adds), then H = 2(YᵀQ̄Y +
        Γ_Lᵀ J_TᵀPJ_T Γ_L) + 2R̄ with Y the stacked output blocks J_k Γ_k. As MX this is a few
        hundred dense matrix operations; the same algebra as a scalar SX graph had about 8e5
        instructions for N = 24, L = 30 and took 10–20 ms to evaluate (1.5 ms at N = 16).
        """
        n, m, L = self.n_state, self.n_input, self.horizon
        Q, R, P = ca.DM(self.Q), ca.DM(self.R), ca.DM(self.P)
        s0 = ca.MX.sym("s0", n)
        Sb = ca.MX.sym("S_lin", n, L + 1)
        Wb = ca.MX.sym("W_lin", m, L)
        Fs = ca.MX.sym("F", n, L)
        As = ca.MX.sym("A", n, n * L)
        Bs = ca.MX.sym("B", n, m * L)
        Hs = ca.MX.sym("h", p, L)
        Js = ca.MX.sym("Jh", p, n * L)
        hTs = ca.MX.sym("hT", pT)
        JTs = ca.MX.sym("JT", pT, n)
        Lm = L * m
        A_k = ca.horzsplit(As, n)
        B_k = ca.horzsplit(Bs, m)
        J_k = ca.horzsplit(Js, n)
        c = s0 - Sb[:, 0]
        G = None  # the non-zero column blocks of Γ_k, n × (k m)
        cs, Gams, rows, y_free = [c], [ca.MX.zeros(n, Lm)], [], []
        J0 = 0
        for k in range(L):
            yk = Hs[:, k] + ca.mtimes(J_k[k], c)
            y_free.append(yk)
            J0 = J0 + ca.bilin(Q, yk, yk) + ca.bilin(R, Wb[:, k], Wb[:, k])
            if k > 0:
                rows.append(ca.horzcat(ca.mtimes(J_k[k], G), ca.MX.zeros(p, (L - k) * m)))
            c = ca.mtimes(A_k[k], c) + Fs[:, k] - Sb[:, k + 1]
            G = B_k[k] if G is None else ca.horzcat(ca.mtimes(A_k[k], G), B_k[k])
            cs.append(c)
            Gams.append(ca.horzcat(G, ca.MX.zeros(n, (L - k - 1) * m)) if k < L - 1 else G)
        yL = hTs + ca.mtimes(JTs, c)
        ML = ca.mtimes(JTs, G)
        PM = ca.mtimes(P, ML)
        H = 2 * ca.mtimes(ML.T, PM) + ca.DM(2 * np.kron(np.eye(L), self.R))
        g = 2 * ca.mtimes(PM.T, yL) + 2 * ca.vec(ca.mtimes(R, Wb))
        if rows:
            Y = ca.vertcat(*rows)
            Qb = ca.DM(np.kron(np.eye(L - 1), self.Q))
            QY = ca.mtimes(Qb, Y)
            H = H + 2 * ca.mtimes(Y.T, QY)
            g = g + 2 * ca.mtimes(QY.T, ca.vertcat(*y_free[1:]))
        J0 = J0 + ca.bilin(P, yL, yL)
        H = 0.5 * (H + H.T)
        return ca.Function(
            "condense", [s0, Sb, Wb, Fs, As, Bs, Hs, Js, hTs, JTs],
            [H, g, ca.vertcat(*Gams), ca.vertcat(*cs), J0])

    def _qp_solver(self, solver: str, solver_options: Optional[dict[str, Any]], H_sp: ca.Sparsity,
                   A_sp: Optional[ca.Sparsity] = None):
        if not isinstance(solver, str) or not ca.has_conic(solver):
            raise ValueError(f"unknown or unavailable QP plugin {solver!r}; available here: "
                             f"{', '.join(available_qp_solvers())}")
        if solver in _STAGEWISE_ONLY:
            raise ValueError(f"{solver} needs the stage structure of a multiple-shooting QP; use it "
                             f"with multiple_shooting(solver={solver!r}), not with the condensed QP")
        opts = _merge(QP_SOLVER_OPTIONS.get(solver, {}), solver_options)
        opts.setdefault("error_on_fail", False)
        Lm = self.horizon * self.n_input
        return ca.conic("qp", solver, {"h": H_sp, "a": ca.Sparsity(0, Lm) if A_sp is None else A_sp},
                        opts)

    # ------------------------------------------------------------------ transcriptions
    def condensed_qp(self, solver: str = "daqp", solver_options: Optional[dict[str, Any]] = None,
                     kkt_tol: float = 1e-6, prestabilise: Union[str, bool] = "auto") -> "CondensedQP":
        """The condensed QP (states eliminated) of a linear-quadratic problem; see :class:`CondensedQP`."""
        return CondensedQP(self, solver, solver_options, kkt_tol, prestabilise)

    def scheduled_qp(self, solver: str = "daqp", solver_options: Optional[dict[str, Any]] = None,
                     kkt_tol: float = 1e-6) -> "ScheduledQP":
        """The linear time-varying QP with B_k = ∂f/∂w at a state schedule; see :class:`ScheduledQP`."""
        return ScheduledQP(self, solver, solver_options, kkt_tol)

    def real_time_iteration(self, solver: str = "daqp",
                            solver_options: Optional[dict[str, Any]] = None,
                            kkt_tol: float = 1e-6, shooting: str = "single") -> "RealTimeIteration":
        """One Gauss–Newton SQP step per call on the linearised condensed QP; see :class:`RealTimeIteration`."""
        return RealTimeIteration(self, solver, solver_options, kkt_tol, shooting)

    def multiple_shooting(self, solver: str = "ipopt",
                          solver_options: Optional[dict[str, Any]] = None,
                          bound_tol: float = 1e-6) -> "MultipleShooting":
        """States × time decision variables solved by an NLP (or, if LQ, QP) plugin; see :class:`MultipleShooting`."""
        return MultipleShooting(self, solver, solver_options, bound_tol)

    def single_shooting(self, solver: str = "ipopt",
                        solver_options: Optional[dict[str, Any]] = None,
                        bound_tol: float = 1e-6) -> "SingleShooting":
        """Inputs × time decision variables only, states by rollout, an NLP plugin; see :class:`SingleShooting`."""
        return SingleShooting(self, solver, solver_options, bound_tol)

    def sequential_qp(self, solver: str = "daqp", solver_options: Optional[dict[str, Any]] = None,
                      kkt_tol: float = 1e-6, hessian: str = "exact") -> Any:
        """SQP to convergence with the exact Hessian, from a warm start; see :class:`~koopctl.controllers.sqp.SequentialQP`."""
        from .sqp import SequentialQP

        return SequentialQP(self, solver, solver_options, kkt_tol, hessian)

    def __repr__(self) -> str:
        return (f"OptimalControlProblem(n_state={self.n_state}, n_input={self.n_input}, "
                f"horizon={self.horizon}, linear_quadratic={self.is_linear_quadratic})")


#: Condition number of the condensed Hessian above which :class:`CondensedQP` pre-stabilises
#: (``prestabilise="auto"``): measured on z⁺ = λz + v condensed over 30 steps, DAQP's certified
#: answers agreed with qpOASES' to ≤ 3e-6 up to 9e9 and differed by 3e-4 at 3e11; from about
#: 1e16 the Hessian formed in double precision is indefinite and DAQP fails every solve.
def _propagation(A: np.ndarray, B: np.ndarray, f0: np.ndarray, L: int
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """S_k = Φ_k s0 + Γ_k vec(W) + c_k for s⁺ = A s + B w + f0: (Φ (L+1, n, n), Γ (L+1, n, L·m),
    c (L+1, n)), the condensing of :class:`CondensedQP` (A the open or the pre-stabilised loop)."""
    n, m = B.shape
    Phi = np.zeros((L + 1, n, n))
    Gam = np.zeros((L + 1, n, L * m))
    cvec = np.zeros((L + 1, n))
    Phi[0] = np.eye(n)
    for k in range(L):
        Phi[k + 1] = A @ Phi[k]
        Gam[k + 1] = A @ Gam[k]
        Gam[k + 1][:, k * m:(k + 1) * m] += B
        cvec[k + 1] = A @ cvec[k] + f0
    return Phi, Gam, cvec


CONDITION_LIMIT = 1e10
"""Condition number of a condensed QP's Hessian above which it is pre-stabilised or warned about."""
_COND_PRESTABILISE = CONDITION_LIMIT


def _condition(H: np.ndarray) -> float:
    """2-norm condition number of a symmetric matrix (inf when it is not positive definite)."""
    ev = np.linalg.eigvalsh(H)
    return float(ev[-1] / ev[0]) if ev.size and ev[0] > 0 else float("inf")


def available_qp_solvers() -> list[str]:
    """QP plugins of :data:`QP_SOLVER_OPTIONS` that this CasADi build can load."""
    return [p for p in QP_SOLVER_OPTIONS if ca.has_conic(p)]


# ----------------------------------------------------------------------------------- condensed QP
class CondensedQP:
    """The states-eliminated QP of a linear-quadratic :class:`OptimalControlProblem`.

    With S = Φ s0 + Γ W + c the objective is ½ vec(W)ᵀ H vec(W) + (G s0 + g0)ᵀ vec(W) + const,
    where H, G and g0 are computed once here; a call computes the gradient and hands the dense
    box QP to the ``conic`` plugin, which is the only work done per sample.

    Parameters
    ----------
    ocp : OptimalControlProblem
        Must be linear-quadratic.
    solver : str
        A CasADi QP plugin (see :data:`QP_SOLVER_OPTIONS`; ``"daqp"`` measured fastest here).
    solver_options : dict, optional
        Merged over :data:`QP_SOLVER_OPTIONS` ``[solver]``.
    kkt_tol : float
        Largest accepted :func:`box_qp_residual`.

    Attributes
    ----------
    function : casadi.Function
        ``condensed_qp(s0, W_guess) -> (W, g, kkt_residual)``: s0 (n, 1), W_guess (m, L) warm
        start (used by plugins that accept a primal start), W (m, L) the solution, g (L·m, 1)
        the gradient, and :func:`box_qp_residual` of W.
    H : ndarray, (L·m, L·m)
    G : ndarray, (L·m, n)
    g0 : ndarray, (L·m,)
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "daqp",
                 solver_options: Optional[dict[str, Any]] = None, kkt_tol: float = 1e-6,
                 prestabilise: Union[str, bool] = "auto") -> None:
        if prestabilise not in ("auto", True, False):
            raise ValueError(f"prestabilise must be 'auto', True or False, got {prestabilise!r}")
        if not ocp.is_linear_quadratic:
            raise ValueError("condensed_qp needs affine dynamics and affine cost outputs; use "
                             "real_time_iteration or multiple_shooting for a nonlinear problem")
        _refuse_state_bounds(ocp, "condensed_qp")
        self.ocp = ocp
        self.solver = solver
        self.kkt_tol = float(kkt_tol)
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        d = ocp._affine_data()
        A, B, f0 = d["A"], d["B"], d["f0"]
        Jh, h0, JT, hT0 = d["Jh"], d["h0"], d["JT"], d["hT0"]
        Q, R, P = ocp.Q, ocp.R, ocp.P
        Lm = L * m
        # S_k = Φ_k s0 + Γ_k vec(W) + c_k, then the quadratic objective in vec(W) (numerically:
        # for an affine problem every Jacobian is a constant)
        Phi, Gam, cvec = _propagation(A, B, f0, L)
        H = 2 * np.kron(np.eye(L), R)
        G = np.zeros((Lm, n))
        g0 = np.zeros(Lm)
        HJ = np.zeros((n, n))
        J0_lin = np.zeros(n)
        J00 = 0.0
        for k in range(L + 1):
            J, y0, W = (Jh, h0, Q) if k < L else (JT, hT0, P)
            r0 = J @ cvec[k] + y0            # output at s0 = 0, W = 0
            JP, JG = J @ Phi[k], J @ Gam[k]
            WJG = W @ JG
            H += 2 * JG.T @ WJG
            G += 2 * WJG.T @ JP
            g0 += 2 * WJG.T @ r0
            HJ += 2 * JP.T @ W @ JP
            J0_lin += 2 * JP.T @ W @ r0
            J00 += float(r0 @ W @ r0)
        self.H = 0.5 * (H + H.T)
        self.G, self.g0 = G, g0
        self._HJ, self._J0_lin, self._J00 = HJ, J0_lin, J00
        self._Gam = Gam.reshape((L + 1) * n, Lm)
        self._Phi = Phi.reshape((L + 1) * n, n)
        self._c0 = cvec.ravel()
        lo, hi = ocp.input_bounds
        self.lbx, self.ubx = np.tile(lo, L), np.tile(hi, L)
        self.condition_number = _condition(self.H)
        self.K_pre: Optional[np.ndarray] = None
        pre = None
        if prestabilise is True or (prestabilise == "auto"
                                    and not self.condition_number <= _COND_PRESTABILISE):
            pre = self._prestabilised(A, B, f0, Jh, h0, JT, hT0, Q, R, P, force=prestabilise is True)
        s0m = ca.MX.sym("s0", n)
        Wg = ca.MX.sym("W_guess", m, L)
        lb, ub = ca.DM(self.lbx), ca.DM(self.ubx)
        if pre is None:
            self._qp = ocp._qp_solver(solver, solver_options, ca.DM(self.H).sparsity())
            gm = ca.mtimes(ca.DM(self.G), s0m) + ca.DM(self.g0)
            Hd = ca.DM(self.H)
            sol = self._qp(h=Hd, g=gm, lbx=lb, ubx=ub, x0=ca.vec(Wg))
            w = sol["x"]
            # box_qp_residual inside the Function (saves the numpy round trip every sample)
            resid = _box_residual_mx(w, Hd, gm, lb, ub)
        else:
            # v = M ν + N s0 + c_v: the box on v is a (unit lower triangular) linear constraint
            # on ν; the certificate is the box-QP optimality of v with the constraint
            # multipliers as −∇_v J, plus the stationarity of the ν-problem
            K, Hn, Gn, gn0, Mv, Nv, cv = pre
            self.K_pre, self.condition_number = K, _condition(Hn)
            Md = ca.DM(Mv)
            self._qp = ocp._qp_solver(solver, solver_options, ca.DM(Hn).sparsity(), Md.sparsity())
            gm = ca.mtimes(ca.DM(Gn), s0m) + ca.DM(gn0)
            off = ca.mtimes(ca.DM(Nv), s0m) + ca.DM(cv)
            Hd = ca.DM(Hn)
            sol = self._qp(h=Hd, g=gm, a=Md, lba=lb - off, uba=ub - off,
                           x0=ca.DM.zeros(Lm))
            nu, lam = sol["x"], sol["lam_a"]
            w = ca.mtimes(Md, nu) + off
            stat = ca.norm_inf(ca.mtimes(Hd, nu) + gm + ca.mtimes(Md.T, lam) + sol["lam_x"])
            comp = ca.norm_inf(w - ca.fmin(ca.fmax(w + lam, lb), ub))
            finite = ca.fabs(ca.sum1(w) + ca.sum1(gm) + ca.sum1(lam)) < np.inf
            resid = ca.if_else(finite, ca.fmax(stat, comp) / (1 + ca.norm_inf(gm)), np.nan)
        self.function = ca.Function(
            "condensed_qp", [s0m, Wg], [ca.reshape(w, m, L), gm, resid],
            ["s0", "W_guess"], ["W", "g", "kkt_residual"],
        )
        self._call = _Buffered(self.function)
        if not self.condition_number <= _COND_PRESTABILISE:
            self._warn_conditioning(A, Jh, JT, Q, R, P, Gam, prestabilise)

    def _warn_conditioning(self, A, Jh, JT, Q, R, P, Gam, prestabilise) -> None:
        """A :class:`~koopctl.ConditioningWarning` naming the growth and the longest horizon
        whose condensed Hessian (without pre-stabilisation) is conditioned below the threshold."""
        L, m = self.ocp.horizon, self.ocp.n_input
        rho = float(np.max(np.abs(np.linalg.eigvals(A)), initial=0.0))
        H = 2 * np.kron(np.eye(L), R)
        best = 0
        for k in range(1, L + 1):  # H of horizon k: stages 1..k−1 and the terminal weight at k
            JG = JT @ Gam[k][:, :k * m]
            cond = _condition(H[:k * m, :k * m] + 2 * JG.T @ P @ JG)
            if cond <= _COND_PRESTABILISE:
                best = k
            JGs = Jh @ Gam[k]
            H = H + 2 * JGs.T @ Q @ JGs
        hint = (f"a horizon of at most {best} keeps it below {_COND_PRESTABILISE:.0e}" if best
                else "no horizon keeps it well conditioned")
        warnings.warn(
            f"the condensed QP's Hessian has condition number {self.condition_number:.1e} "
            f"(threshold {_COND_PRESTABILISE:.0e}; inf: not positive definite in double precision): "
            f"the model's spectral radius is {rho:.4g}, so its predictions grow by up to "
            f"{rho ** L:.1e} over {L} steps, and "
            + ("pre-stabilisation was not asked for (prestabilise=False)" if prestabilise is False
               else "pre-stabilisation by the DARE gain did not help (weakly reachable unstable "
                    "modes)")
            + ". QP solves will fail or be inaccurate. Remedies: "
            f"a shorter horizon ({hint}), or a model without these modes (see "
            "koopctl.controllers.unstable_modes; a standardised or smaller lift, more data near "
            "the goal, a ridge)", ConditioningWarning, stacklevel=5)

    def _prestabilised(self, A, B, f0, Jh, h0, JT, hT0, Q, R, P, force=False):
        """The QP in ν with v_k = −K s_k + ν_k, K the DARE gain of the stage cost (None if no
        K makes the Hessian better conditioned, unless ``force``).

        Returns (K, H_ν, G_ν, g0_ν, M, N, c_v) with v = M ν + N s0 + c_v.
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        Lm = L * m
        try:
            K = solve_dare(A, B, Jh.T @ Q @ Jh, R, drop_unreachable=True).K
        except SolverError:
            return None
        Ac = A - B @ K
        Phi, Gam, cvec = _propagation(Ac, B, f0, L)
        Mv = np.zeros((Lm, Lm))
        Nv = np.zeros((Lm, n))
        cv = np.zeros(Lm)
        for k in range(L):
            rows = slice(k * m, (k + 1) * m)
            Mv[rows] = -K @ Gam[k]
            Mv[rows, rows] += np.eye(m)
            Nv[rows] = -K @ Phi[k]
            cv[rows] = -K @ cvec[k]
        Rb = np.kron(np.eye(L), R)
        RM = Rb @ Mv
        H = 2 * Mv.T @ RM
        G = 2 * RM.T @ Nv
        g0 = 2 * RM.T @ cv
        for k in range(1, L + 1):
            J, y0, W = (Jh, h0, Q) if k < L else (JT, hT0, P)
            JG = J @ Gam[k]
            WJG = W @ JG
            H += 2 * JG.T @ WJG
            G += 2 * WJG.T @ (J @ Phi[k])
            g0 += 2 * WJG.T @ (J @ cvec[k] + y0)
        H = 0.5 * (H + H.T)
        if not force and not _condition(H) < 1e-2 * self.condition_number:
            return None
        return K, H, G, g0, Mv, Nv, cv

    def _solve_vec(self, s0: np.ndarray, w_guess: np.ndarray):
        """Fast path: (s0 (n,), vec(W) guess) -> (vec(W), success, status, iterations, residual, time)."""
        t0 = time.perf_counter()
        w, g, r = self._call(s0, w_guess)
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        resid = float(r[0])
        ok, status = _certify(stats, resid, self.kkt_tol, bool(np.isfinite(w).all()))
        return w.copy(), ok, status, _stat_iterations(stats), resid, elapsed

    def solve(self, s0: Any, W_guess: Any = None) -> OCPSolution:
        """Solve from state s0 (n,), optionally warm-started with W_guess (L, m).

        Returns
        -------
        OCPSolution
            The inputs are projected onto the bounds to remove the solver's round-off (at most
            ``kkt_tol``) only when the solve succeeded.
        """
        ocp = self.ocp
        s0 = as_1d(s0, "s0", ocp.n_state)
        Wg = _input_guess(W_guess, ocp)
        w, ok, status, it, resid, elapsed = self._solve_vec(s0, Wg.ravel())
        if ok:
            w = np.clip(w, self.lbx, self.ubx)
        return OCPSolution(W=w.reshape(ocp.horizon, ocp.n_input), S=self.predict(s0, w),
                           cost=self.cost(s0, w), success=ok, status=status, iterations=it,
                           solve_time=elapsed, kkt_residual=resid)

    def predict(self, s0: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Predicted states (L + 1, n) for s0 (n,) and vec(W) (L·m,)."""
        S = self._c0 + self._Phi @ s0 + self._Gam @ w
        return S.reshape(self.ocp.horizon + 1, self.ocp.n_state)

    def cost(self, s0: np.ndarray, w: np.ndarray) -> float:
        """The objective for s0 (n,) and vec(W) (L·m,)."""
        if self.K_pre is not None:  # the quadratic form in W cancels catastrophically here
            ocp = self.ocp
            S = self.predict(s0, w)
            W = w.reshape(ocp.horizon, ocp.n_input)
            return float(ocp.stage_costs()(S.T, W.T))
        g = self.G @ s0 + self.g0
        const = self._J00 + self._J0_lin @ s0 + 0.5 * s0 @ self._HJ @ s0
        return float(0.5 * w @ self.H @ w + g @ w + const)


# ----------------------------------------------------------------------------------- scheduled QP
class ScheduledQP:
    """The linear time-varying QP of input-affine dynamics with a linear drift, along a schedule.

    For dynamics s⁺ = f(s, w) = A s + B(s) w + f0 (f(s, 0) affine in s and f affine in w for
    fixed s, as for a bilinear Koopman model s⁺ = A s + B w + Σᵢ wᵢ Hᵢ s) and affine cost
    outputs, each call takes a state schedule s̄_0 .. s̄_{L−1} and solves

        min J  s.t. s_{k+1} = A s_k + B_k w_k + f0,  B_k = ∂f/∂w (s̄_k),  w_lo ≤ w_k ≤ w_hi,

    exactly the problem linearised at (s̄_k, w = 0) (for such f, ∂f/∂s there is A and the gap
    is zero). The states are eliminated with the output Markov parameters J A^p B_k, with the
    powers of A and their products with the output Jacobians computed once at build time; per
    call only the B_k, the condensed Hessian and gradient and one dense box QP of size L·m are
    computed, all inside one CasADi Function. The answer is certified with
    :func:`box_qp_residual` as for :class:`CondensedQP`.

    Parameters
    ----------
    ocp : OptimalControlProblem
        Dynamics of the form above, affine cost outputs, no state bounds.
    solver : str
        A CasADi QP plugin.
    solver_options : dict, optional
        Merged over :data:`QP_SOLVER_OPTIONS` ``[solver]``.
    kkt_tol : float
        Largest accepted :func:`box_qp_residual`.

    Attributes
    ----------
    function : casadi.Function
        ``scheduled_qp(s0, S_schedule, W_guess) -> (W, S, cost, kkt_residual)`` with s0 (n, 1),
        S_schedule (n, L) the schedule s̄_0 .. s̄_{L−1}, W_guess and W (m, L), S (n, L+1) the
        predicted states of the time-varying model, cost the objective.

    Raises
    ------
    ValueError
        f(s, 0) is not affine in s, f is not affine in w, a cost output is not affine, or the
        problem has state bounds.
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "daqp",
                 solver_options: Optional[dict[str, Any]] = None, kkt_tol: float = 1e-6) -> None:
        _refuse_state_bounds(ocp, "scheduled_qp")
        s, w = ocp._s, ocp._w
        f = ocp._f_expr
        Bs = ca.jacobian(f, w)
        f_free = ca.substitute(f, w, ca.DM.zeros(ocp.n_input))
        h, hT = ocp.cost_output(s), ocp.terminal_output(s)
        if (ca.depends_on(Bs, w) or ca.depends_on(ca.jacobian(f_free, s), s)
                or not ca.is_linear(h, s) and ca.depends_on(ca.jacobian(h, s), s)
                or not ca.is_linear(hT, s) and ca.depends_on(ca.jacobian(hT, s), s)):
            raise ValueError("scheduled_qp needs dynamics s⁺ = A s + B(s) w + f0 (affine drift, "
                             "affine in w) and affine cost outputs; use real_time_iteration or "
                             "multiple_shooting for other problems")
        self.ocp = ocp
        self.solver = solver
        self.kkt_tol = float(kkt_tol)
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        zero_n, zero_m = np.zeros(n), np.zeros(m)
        consts = ca.Function("scheduled_consts", [s], [ca.jacobian(f_free, s), f_free, ca.jacobian(h, s), h,
                                                       ca.jacobian(hT, s), hT])
        A, f0, Jh, h0, JT, hT0 = (np.array(v) for v in consts(zero_n))
        f0, h0, hT0 = f0.ravel(), h0.ravel(), hT0.ravel()
        Q, R, P = ocp.Q, ocp.R, ocp.P
        p, pT = Jh.shape[0], JT.shape[0]
        # free response c_k (w = 0 from s0 = 0) and the powers of A
        Apow = [np.eye(n)]
        for _ in range(L):
            Apow.append(A @ Apow[-1])
        c = [np.zeros(n)]
        for _ in range(L):
            c.append(A @ c[-1] + f0)

        # on MX: a few dense matrix operations (the scalar SX graph of the same algebra was
        # several times slower to evaluate for N = 24, L = 30)
        s0 = ca.MX.sym("s0", n)
        Sb = ca.MX.sym("S_schedule", n, L)
        Bfun = ca.Function("input_matrix", [s], [Bs]).map(L)
        Bk = Bfun(Sb)  # n × (L m)
        Lm = L * m
        # outputs y_k = Jh s_k + h0 (k = 1..L−1) and y_L = JT s_L + hT0, s_k = A^k s0 + c_k + Σ Γ_kj w_j;
        # every Markov block Jh A^q B_j at once, then Y_kj = (Jh A^(k−1−j)) B_j picked out of it
        if L > 1:
            Mstack = np.vstack([Jh @ Apow[q] for q in range(L - 1)])  # (L−1) p × n
            MB = ca.mtimes(ca.DM(Mstack), Bk)                        # (L−1) p × L m
            rows_mb = (L - 1) * p
            zero = rows_mb * Lm  # index of an appended zero
            idx = np.full(((L - 1) * p, Lm), zero, dtype=np.int64)
            for k in range(1, L):
                for j in range(k):
                    q = k - 1 - j
                    for r in range(p):
                        for cc in range(m):
                            # column-major position of MB[q p + r, j m + cc]
                            idx[(k - 1) * p + r, j * m + cc] = (j * m + cc) * rows_mb + q * p + r
            flat = ca.vertcat(ca.vec(MB), ca.MX.zeros(1, 1))
            Y = ca.reshape(flat[idx.ravel(order="F").tolist()], (L - 1) * p, Lm)
        else:
            Y = ca.MX(0, Lm)
        GL = ca.horzcat(*[ca.mtimes(ca.DM(Apow[L - 1 - j]), Bk[:, j * m:(j + 1) * m]) for j in range(L)])
        YT = ca.mtimes(ca.DM(JT), GL)
        if L > 1:
            Fstack = np.vstack([Jh @ Apow[k] for k in range(1, L)])
            fstack = np.concatenate([Jh @ c[k] + h0 for k in range(1, L)])
            y_free = ca.mtimes(ca.DM(Fstack), s0) + ca.DM(fstack)
        else:
            y_free = ca.MX(0, 1)
        yT_free = ca.mtimes(ca.DM(JT @ Apow[L]), s0) + ca.DM(JT @ c[L] + hT0)
        y0 = ca.mtimes(ca.DM(Jh), s0) + ca.DM(h0)
        Qb = ca.DM(np.kron(np.eye(L - 1), Q)) if L > 1 else ca.DM(0, 0)
        QY = ca.mtimes(Qb, Y)
        PYT = ca.mtimes(ca.DM(P), YT)
        H = 2 * (ca.mtimes(Y.T, QY) + ca.mtimes(YT.T, PYT)) + ca.DM(2 * np.kron(np.eye(L), R))
        H = 0.5 * (H + H.T)
        g = 2 * (ca.mtimes(QY.T, y_free) + ca.mtimes(PYT.T, yT_free))
        const = ca.bilin(ca.DM(Q), y0, y0) + ca.bilin(Qb, y_free, y_free) + ca.bilin(ca.DM(P), yT_free, yT_free)
        data = ca.Function("scheduled_qp_data", [s0, Sb], [H, g, const, Bk])
        self._data = data
        # the Hessian along the goal schedule (B_k = ∂f/∂w at s = 0): the conditioning check of
        # CondensedQP, as a warning only (this QP is condensed anew every sample)
        self.condition_number = _condition(np.array(data(zero_n, np.zeros((n, L)))[0]))
        if not self.condition_number <= _COND_PRESTABILISE:
            rho = float(np.max(np.abs(np.linalg.eigvals(A)), initial=0.0))
            warnings.warn(
                f"the scheduled QP's Hessian at the goal has condition number "
                f"{self.condition_number:.1e} (threshold {_COND_PRESTABILISE:.0e}; inf: not positive "
                f"definite in double precision): the drift's spectral radius is {rho:.4g}, so "
                f"predictions grow by up to {rho ** L:.1e} over {L} steps. QP solves will fail or "
                "be inaccurate. Remedies: a shorter horizon, or a model without these modes (see "
                "koopctl.controllers.unstable_modes)", ConditioningWarning, stacklevel=5)

        self._qp = ocp._qp_solver(solver, solver_options, ca.Sparsity.dense(Lm, Lm))
        lo, hi = ocp.input_bounds
        self.lbx, self.ubx = np.tile(lo, L), np.tile(hi, L)
        s0m = ca.MX.sym("s0", n)
        Sm = ca.MX.sym("S_schedule", n, L)
        Wg = ca.MX.sym("W_guess", m, L)
        Hm, gm, cm, Bm = data(s0m, Sm)
        lb, ub = ca.DM(self.lbx), ca.DM(self.ubx)
        sol = self._qp(h=Hm, g=gm, lbx=lb, ubx=ub, x0=ca.vec(Wg))
        wv = sol["x"]
        resid = _box_residual_mx(wv, Hm, gm, lb, ub)
        cost = 0.5 * ca.bilin(Hm, wv, wv) + ca.dot(gm, wv) + cm
        # the time-varying model's prediction of the planned inputs
        sk, S_cols = s0m, [s0m]
        Wm = ca.reshape(wv, m, L)
        for k in range(L):
            sk = ca.mtimes(ca.DM(A), sk) + ca.mtimes(Bm[:, k * m:(k + 1) * m], Wm[:, k]) + ca.DM(f0)
            S_cols.append(sk)
        self.function = ca.Function(
            "scheduled_qp", [s0m, Sm, Wg], [Wm, ca.horzcat(*S_cols), cost, resid],
            ["s0", "S_schedule", "W_guess"], ["W", "S", "cost", "kkt_residual"])
        self._call = _Buffered(self.function)

    def solve(self, s0: Any, S_schedule: Any, W_guess: Any = None) -> OCPSolution:
        """Solve from s0 (n,) with input matrices at the schedule S_schedule (L, n), rows s̄_0 .. s̄_{L−1}.

        Returns
        -------
        OCPSolution
            W (L, m) projected onto the bounds (round-off ≤ ``kkt_tol``) when successful, S
            (L + 1, n) the time-varying model's prediction.
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        s0 = as_1d(s0, "s0", n)
        Sb = np.asarray(S_schedule, dtype=float)
        if Sb.shape != (L, n):
            raise ShapeError(f"S_schedule: expected ({L}, {n}), found {Sb.shape}")
        Wg = _input_guess(W_guess, ocp)
        t0 = time.perf_counter()
        W, S, cost, r = self._call(s0, Sb, Wg)
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        resid = float(r[0])
        ok, status = _certify(stats, resid, self.kkt_tol, bool(np.all(np.isfinite(S))))
        W = W.reshape(L, m).copy()
        if ok:
            W = np.clip(W, *ocp.input_bounds)
        return OCPSolution(W=W, S=S.reshape(L + 1, n).copy(), cost=float(cost[0]), success=ok,
                           status=status, iterations=_stat_iterations(stats), solve_time=elapsed,
                           kkt_residual=resid)


# ----------------------------------------------------------------------------------- RTI
class RealTimeIteration:
    """One Gauss–Newton SQP iteration on the condensed QP, linearised along a given plan.

    For any smooth problem and a plan W̄ (typically the previous solution shifted by
    :meth:`OptimalControlProblem.shift`), the dynamics are linearised at each (s̄_k, w̄_k), the
    cost outputs are linearised (Gauss–Newton Hessian 2JᵀQJ, always PSD), the states are
    eliminated, and the box QP in δW (bounds w_lo − w̄ ≤ δw ≤ w_hi − w̄) is solved by a
    ``conic`` plugin. The new plan is (S̄ + δS, W̄ + δW). For a linear-quadratic problem one
    step gives the exact optimum from any plan. This is the real-time iteration of Diehl, Bock
    and Schlöder (as in acados), in its condensed form.

    Two linearisation trajectories:

    - ``shooting="single"`` (default): S̄ is the rollout of W̄ from the current state, so the
      plan never leaves the model's own trajectories. Learned models extrapolate badly off the
      states they were trained on, and linearising there gave QP Hessians with condition
      numbers of 1e18 for the DKRC pendulum model (the QP solver then fails); the rollout keeps
      the linearisation where the model is meaningful.
    - ``shooting="multiple"``: S̄ is given (the shifted predicted states), and the gaps
      d_k = f(s̄_k, w̄_k) − s̄_{k+1} and δs_0 = s0 − s̄_0 enter the QP, as in acados.

    Parameters
    ----------
    ocp : OptimalControlProblem
    solver : str
        A CasADi QP plugin.
    solver_options : dict, optional
    kkt_tol : float
        Largest accepted :func:`box_qp_residual` of the QP step.
    shooting : {"single", "multiple"}

    Attributes
    ----------
    function : casadi.Function
        ``rti(s0, [S_lin,] W_lin) -> (S, W, H, g, dW, cost_model)`` with s0 (n, 1), S_lin and S
        (n, L+1), W_lin and W (m, L), H (L·m, L·m), g (L·m, 1) and dW (L·m, 1) the QP in δW and
        its solution, cost_model the Gauss–Newton model's objective at the new plan. S_lin is
        an input only for ``shooting="multiple"``.
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "daqp",
                 solver_options: Optional[dict[str, Any]] = None, kkt_tol: float = 1e-6,
                 shooting: str = "single") -> None:
        if shooting not in ("single", "multiple"):
            raise ValueError(f"shooting must be 'single' or 'multiple', got {shooting!r}")
        _refuse_state_bounds(ocp, "real_time_iteration")
        self.ocp = ocp
        self.solver = solver
        self.kkt_tol = float(kkt_tol)
        self.shooting = shooting
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        data = ocp._rti_data_function(shooting)
        self._data = data
        self._qp = ocp._qp_solver(solver, solver_options, ca.Sparsity.dense(L * m, L * m))
        lo, hi = ocp.input_bounds
        self.lbx, self.ubx = np.tile(lo, L), np.tile(hi, L)

        s0m = ca.MX.sym("s0", n)
        Sm = ca.MX.sym("S_lin", n, L + 1)
        Wm = ca.MX.sym("W_lin", m, L)
        ins = [s0m, Wm] if shooting == "single" else [s0m, Sm, Wm]
        Sl, Hm, gm, Gm, cm, J0m = data(*ins)
        wv = ca.vec(Wm)
        sol = self._qp(h=Hm, g=gm, lbx=ca.DM(self.lbx) - wv, ubx=ca.DM(self.ubx) - wv,
                       x0=ca.DM.zeros(L * m))
        dW = sol["x"]
        dS = cm + ca.mtimes(Gm, dW)
        S_new = Sl + ca.reshape(dS, n, L + 1)
        W_new = Wm + ca.reshape(dW, m, L)
        cost_model = J0m + 0.5 * ca.bilin(Hm, dW, dW) + ca.dot(gm, dW)
        self.function = ca.Function(
            "rti", ins, [S_new, W_new, Hm, gm, dW, cost_model, J0m],
            [x.name() for x in ins], ["S", "W", "H", "g", "dW", "cost_model", "cost_lin"],
        )
        self._call = _Buffered(self.function)
        self._Lm = L * m
        # the exact single-shooting objective, for the line search: (s0, W) -> (S, J)
        Sroll = ca.horzcat(s0m, ocp.dynamics.mapaccum(L)(s0m, Wm))
        self.objective = ca.Function("objective", [s0m, Wm], [Sroll, ocp.stage_costs()(Sroll, Wm)],
                                     ["s0", "W"], ["S", "cost"])
        self._objective = _Buffered(self.objective)

    def step(self, s0: Any, W_lin: Any, S_lin: Any = None, line_search: bool = False,
             armijo: float = 1e-4, min_step: float = 1.0 / 64) -> OCPSolution:
        """One SQP step from the plan W_lin (L, m) (and S_lin (L+1, n) for multiple shooting).

        Parameters
        ----------
        s0 : array_like, (n,)
        W_lin : array_like, (L, m)
        S_lin : array_like, (L + 1, n), only for ``shooting="multiple"``
        line_search : bool
            Single shooting only: backtrack W_lin + α δW, α = 1, ½, ¼, ... ≥ ``min_step`` until
            the exact objective (a rollout) satisfies Armijo's condition
            J(α) ≤ J(0) + ``armijo`` · α · gᵀδW. Every trial point lies inside the bounds (the
            box is convex). If no α passes, the step is reported failed and the plan kept.

        Returns
        -------
        OCPSolution
            The new plan: S is its rollout when the line search ran, else the QP's linearised
            prediction. ``success`` is the QP step's (plugin status and box-QP residual, and the
            line search when used); on failure W is the linearisation plan, unchanged, and S
            its rollout or S_lin. ``extra`` holds ``step_norm`` = α‖δW‖∞, ``alpha`` and
            ``cost_lin``, the objective at the linearisation plan.
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        s0 = as_1d(s0, "s0", n)
        W_lin = np.asarray(W_lin, dtype=float)
        if W_lin.shape != (L, m):
            raise ShapeError(f"W_lin: expected ({L}, {m}), found {W_lin.shape}")
        if self.shooting == "multiple":
            if line_search:
                raise ValueError("the line search needs shooting='single'")
            S_lin = np.asarray(S_lin, dtype=float)
            if S_lin.shape != (L + 1, n):
                raise ShapeError(f"S_lin: expected ({L + 1}, {n}), found {S_lin.shape}")
            args = (s0, S_lin, W_lin)
        else:
            args = (s0, W_lin)
        t0 = time.perf_counter()
        S, W, H, g, dW, cost, cost_lin = self._call(*args)
        stats = self._call.stats()
        wl = W_lin.ravel()
        resid = box_qp_residual(H.reshape(self._Lm, self._Lm), g, dW, self.lbx - wl, self.ubx - wl)
        finite = bool(np.all(np.isfinite(S)) and np.all(np.isfinite(W)))
        ok, status = _certify(stats, resid, self.kkt_tol, finite)
        alpha = 1.0
        J_lin = float(cost_lin[0])
        cost_out = float(cost[0])
        Sn = Wn = None
        if ok and line_search:
            slope = float(g @ dW)
            dWm = dW.reshape(L, m)
            while True:
                Wt = np.clip(W_lin + alpha * dWm, *ocp.input_bounds)
                St, Jt = self._objective(s0, Wt)
                Jt = float(Jt[0])
                # Armijo's condition, with room for round-off between the two evaluations of J
                if np.isfinite(Jt) and Jt <= (J_lin + armijo * alpha * min(slope, 0.0)
                                              + 1e-9 * (1.0 + abs(J_lin))):
                    Wn, Sn, cost_out = Wt, St.reshape(L + 1, n).copy(), Jt
                    break
                alpha *= 0.5
                if alpha < min_step:
                    ok = False
                    status = f"{status} (rejected: no descent along the QP step, α < {min_step:g})"
                    break
        elapsed = time.perf_counter() - t0
        if ok and Wn is None:
            Wn = np.clip(W.reshape(L, m), *ocp.input_bounds)
            Sn = S.reshape(L + 1, n).copy()
        if not ok:
            Wn = W_lin.copy()
            Sn = S_lin.copy() if self.shooting == "multiple" else ocp.rollout(s0, W_lin)
            cost_out = J_lin
        return OCPSolution(W=Wn, S=Sn, cost=cost_out, success=ok, status=status,
                           iterations=_stat_iterations(stats), solve_time=elapsed,
                           kkt_residual=resid,
                           extra={"step_norm": float(alpha * np.max(np.abs(dW), initial=0.0)),
                                  "alpha": alpha, "cost_lin": J_lin})


# ----------------------------------------------------------------------------------- multiple shooting
class MultipleShooting:
    """States × time and inputs × time decision variables, interleaved ``[s_0, w_0, ..., s_L]``.

    The equality constraints are the gaps f(s_k, w_k) − s_{k+1} = 0 in stage order; s_0 is fixed
    through its bounds (lbx = ubx = ŝ), the inputs and states carry their box bounds. An NLP
    plugin (``"ipopt"``, ``"sqpmethod"``, ``"fatrop"``, ...) solves any problem; a QP plugin
    (``"hpipm"``, ``"osqp"``, ...) can solve a linear-quadratic one (this sparse QP is what
    HPIPM and FATROP are built for; for everything else the condensed QP is faster).

    Parameters
    ----------
    ocp : OptimalControlProblem
    solver : str
        NLP plugin, or QP plugin for a linear-quadratic problem.
    solver_options : dict, optional
        Merged over :data:`NLP_SOLVER_OPTIONS` / :data:`QP_SOLVER_OPTIONS` ``[solver]``.
    bound_tol : float
        A solution whose inputs leave the bounds by more than ``bound_tol · (1 + max |bound|)``
        is rejected (interior-point solvers relax bounds by about 1e-8).

    Attributes
    ----------
    function : casadi.Function
        ``multiple_shooting(s0, S_guess, W_guess, lam_x0, lam_g0) -> (S, W, cost, lam_x, lam_g)``
        with S (n, L+1), W (m, L), multipliers as vectors.
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "ipopt",
                 solver_options: Optional[dict[str, Any]] = None, bound_tol: float = 1e-6) -> None:
        self.ocp = ocp
        self.solver = solver
        self.bound_tol = float(bound_tol)
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        X = ocp._symbol
        Sv = [X.sym(f"s_{k}", n) for k in range(L + 1)]
        Wv = [X.sym(f"w_{k}", m) for k in range(L)]
        x = ca.vertcat(*[v for k in range(L) for v in (Sv[k], Wv[k])], Sv[L])
        S = ca.horzcat(*Sv)   # states × time
        W = ca.horzcat(*Wv)   # inputs × time
        J = ocp.stage_costs()(S, W)
        gaps = ca.vertcat(*[ocp.dynamics(Sv[k], Wv[k]) - Sv[k + 1] for k in range(L)])
        prob = {"x": x, "f": J, "g": gaps}
        if isinstance(solver, str) and ca.has_nlpsol(solver) and solver not in QP_SOLVER_OPTIONS:
            opts = _merge(NLP_SOLVER_OPTIONS.get(solver, {}), solver_options)
            if solver == "fatrop":
                opts.setdefault("structure_detection", "auto")
            opts.setdefault("error_on_fail", False)
            self._solver = ca.nlpsol("ms", solver, prob, opts)
            self.kind = "nlp"
        elif isinstance(solver, str) and ca.has_conic(solver):
            if not ocp.is_linear_quadratic:
                raise ValueError(f"{solver} is a QP plugin but the problem is not linear-quadratic; "
                                 "use an NLP plugin such as 'ipopt'")
            opts = _merge(QP_SOLVER_OPTIONS.get(solver, {}), solver_options)
            if solver == "qpoases":
                opts["sparse"] = True
                opts.pop("hessian_type", None)
            if solver == "hpipm":
                opts.setdefault("N", L)
                opts.setdefault("nx", [n] * (L + 1))
                opts.setdefault("nu", [m] * L + [0])
                opts.setdefault("ng", [0] * (L + 1))
            if solver == "fatrop":
                opts.setdefault("N", L)
                opts.setdefault("nx", [n] * (L + 1))
                opts.setdefault("nu", [m] * L + [0])
                opts.setdefault("ng", [0] * (L + 1))
            opts.setdefault("error_on_fail", False)
            # the QP's constant data, so the conic is called directly (its stats stay readable)
            x_sx = x if isinstance(x, ca.SX) else None
            if x_sx is None:
                raise ValueError("a QP plugin needs SX-evaluable dynamics and outputs")
            H_sx, g_sx = ca.hessian(J, x)
            A_sx = ca.jacobian(gaps, x)
            data = ca.Function("ms_qp_data", [x], [H_sx, g_sx, J, A_sx, gaps])
            Hn, gn, Jn, An, bn = data(np.zeros(x.numel()))
            self._qp_data = (ca.DM(Hn), ca.DM(gn), float(Jn), ca.DM(An), ca.DM(bn))
            self._solver = ca.conic("ms", solver, {"h": self._qp_data[0].sparsity(),
                                                   "a": self._qp_data[3].sparsity()}, opts)
            self.kind = "qp"
        else:
            raise ValueError(f"unknown or unavailable solver plugin {solver!r}")
        lo, hi = ocp.input_bounds
        if ocp.state_bounds is None:
            slo, shi = np.full(n, -np.inf), np.full(n, np.inf)
        else:
            slo, shi = ocp.state_bounds
        s0 = ca.MX.sym("s0", n)
        Sg = ca.MX.sym("S_guess", n, L + 1)
        Wg = ca.MX.sym("W_guess", m, L)
        nx, ng = x.numel(), gaps.numel()
        lam_x0 = ca.MX.sym("lam_x0", nx)
        lam_g0 = ca.MX.sym("lam_g0", ng)

        x0 = ca.vertcat(ca.vec(ca.vertcat(Sg[:, :L], Wg)), Sg[:, L])
        lb_stage = ca.vertcat(ca.DM(slo), ca.DM(lo))
        ub_stage = ca.vertcat(ca.DM(shi), ca.DM(hi))
        lbx = ca.vertcat(s0, ca.DM(lo), ca.repmat(lb_stage, L - 1, 1), ca.DM(slo))
        ubx = ca.vertcat(s0, ca.DM(hi), ca.repmat(ub_stage, L - 1, 1), ca.DM(shi))
        if self.kind == "nlp":
            sol = self._solver(x0=x0, lbx=lbx, ubx=ubx, lbg=0, ubg=0, lam_x0=lam_x0, lam_g0=lam_g0)
            cost, lam_g = sol["f"], sol["lam_g"]
        else:  # gaps = A x + b = 0; objective ½xᵀHx + gᵀx + J(0), g = ∇J(0)
            Hn, gn, Jn, An, bn = self._qp_data
            sol = self._solver(h=Hn, g=gn, a=An, lba=-bn, uba=-bn, lbx=lbx, ubx=ubx, x0=x0,
                               lam_x0=lam_x0, lam_a0=lam_g0)
            cost, lam_g = sol["cost"] + Jn, sol["lam_a"]
        xs = sol["x"]
        SW = ca.reshape(xs[: L * (n + m)], n + m, L)
        S_out = ca.horzcat(SW[:n, :], xs[L * (n + m):])
        W_out = SW[n:, :]
        self.function = ca.Function(
            "multiple_shooting", [s0, Sg, Wg, lam_x0, lam_g0],
            [S_out, W_out, cost, sol["lam_x"], lam_g],
            ["s0", "S_guess", "W_guess", "lam_x0", "lam_g0"], ["S", "W", "cost", "lam_x", "lam_g"],
        )
        self._call = _Buffered(self.function)
        self._nx, self._ng = nx, ng

    def solve(self, s0: Any, S_guess: Any = None, W_guess: Any = None,
              multipliers: Optional[tuple[np.ndarray, np.ndarray]] = None) -> OCPSolution:
        """Solve from s0 (n,) with a primal guess (S (L+1, n), W (L, m)) and optional multipliers.

        Without guesses, W = 0 and S is the rollout of the dynamics from s0.

        Returns
        -------
        OCPSolution
            ``extra["multipliers"]`` = (lam_x, lam_g) for a dual warm start.
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        s0 = as_1d(s0, "s0", n)
        W_guess = _input_guess(W_guess, ocp)
        S_guess = ocp.rollout(s0, W_guess) if S_guess is None else np.asarray(S_guess, dtype=float)
        if S_guess.shape != (L + 1, n):
            raise ShapeError(f"S_guess: expected ({L + 1}, {n}), found {S_guess.shape}")
        S_guess = S_guess.copy()
        S_guess[0] = s0
        lam_x, lam_g = (np.zeros(self._nx), np.zeros(self._ng)) if multipliers is None else multipliers
        t0 = time.perf_counter()
        S, W, cost, lx, lg = self._call(s0, S_guess, W_guess, lam_x, lam_g)
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        W = W.reshape(L, m).copy()
        S = S.reshape(L + 1, n).copy()
        ok, status = _check_input_bounds(
            W, ocp, bool(stats.get("success", False)) and bool(np.all(np.isfinite(W))),
            _stat_status(stats), self.bound_tol)
        return OCPSolution(
            W=W, S=S, cost=float(cost[0]),
            success=ok, status=status, iterations=_stat_iterations(stats),
            solve_time=elapsed, extra={"multipliers": (lx.copy(), lg.copy())},
        )


# ----------------------------------------------------------------------------------- single shooting
class SingleShooting:
    """Inputs × time decision variables; the states are the rollout of the dynamics from s0.

    The NLP is min_W J(rollout(s0, W), W) subject to the input bounds only: no equality
    constraints, so every iterate is a trajectory of the model. For learned models this is the
    robust choice: with multiple shooting the state variables can leave the region the model
    was trained on, and IPOPT then declared local infeasibility at about a third of the samples
    on the DKRC pendulum model (L = 30); in single shooting with the exact Hessian it converged
    in 9–11 iterations (0.3–0.4 s CPU) per sample after the first. IPOPT's limited-memory
    Hessian (``{"ipopt": {"hessian_approximation": "limited-memory"}}``) took about 40
    iterations for the same time and sometimes hit the iteration limit.

    Parameters
    ----------
    ocp : OptimalControlProblem
    solver : str
        NLP plugin.
    solver_options : dict, optional
        Merged over :data:`NLP_SOLVER_OPTIONS` ``[solver]``.
    bound_tol : float
        As for :class:`MultipleShooting`.

    Attributes
    ----------
    function : casadi.Function
        ``single_shooting(s0, W_guess) -> (S, W, cost)`` with S (n, L+1), W (m, L).
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "ipopt",
                 solver_options: Optional[dict[str, Any]] = None, bound_tol: float = 1e-6) -> None:
        if not (isinstance(solver, str) and ca.has_nlpsol(solver)):
            raise ValueError(f"unknown or unavailable NLP plugin {solver!r}")
        _refuse_state_bounds(ocp, "single_shooting")
        self.ocp = ocp
        self.solver = solver
        self.bound_tol = float(bound_tol)
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        X = ocp._symbol
        Wv = X.sym("W", m, L)
        s0 = X.sym("s0", n)
        S = ca.horzcat(s0, ocp.dynamics.mapaccum(L)(s0, Wv))
        J = ocp.stage_costs()(S, Wv)
        opts = _merge(NLP_SOLVER_OPTIONS.get(solver, {}), solver_options)
        opts.setdefault("error_on_fail", False)
        self._solver = ca.nlpsol("ss", solver, {"x": ca.vec(Wv), "p": s0, "f": J}, opts)
        self._roll = ca.Function("rollout", [s0, Wv], [S])
        lo, hi = ocp.input_bounds
        s0m = ca.MX.sym("s0", n)
        Wg = ca.MX.sym("W_guess", m, L)
        sol = self._solver(x0=ca.vec(Wg), p=s0m, lbx=ca.DM(np.tile(lo, L)),
                           ubx=ca.DM(np.tile(hi, L)))
        Wo = ca.reshape(sol["x"], m, L)
        self.function = ca.Function("single_shooting", [s0m, Wg], [self._roll(s0m, Wo), Wo, sol["f"]],
                                    ["s0", "W_guess"], ["S", "W", "cost"])
        self._call = _Buffered(self.function)

    def solve(self, s0: Any, S_guess: Any = None, W_guess: Any = None,
              multipliers: Any = None) -> OCPSolution:
        """Solve from s0 (n,) warm-started with W_guess (L, m) (S_guess and multipliers are unused).

        Returns
        -------
        OCPSolution
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        s0 = as_1d(s0, "s0", n)
        lo, hi = ocp.input_bounds
        W_guess = np.clip(_input_guess(W_guess, ocp), lo, hi)
        t0 = time.perf_counter()
        S, W, cost = self._call(s0, W_guess)
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        W = W.reshape(L, m).copy()
        S = S.reshape(L + 1, n).copy()
        ok, status = _check_input_bounds(
            W, ocp, bool(stats.get("success", False)) and bool(np.all(np.isfinite(W))),
            _stat_status(stats), self.bound_tol)
        return OCPSolution(W=W, S=S, cost=float(cost[0]), success=ok, status=status,
                           iterations=_stat_iterations(stats), solve_time=elapsed)
