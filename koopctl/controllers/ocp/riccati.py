"""The discrete algebraic Riccati equation: :func:`solve_dare` (with regularisation and the
stabilisable part), :func:`terminal_dare` (the default MPC terminal weight) and
:func:`unstable_modes` (which eigenvalues block it, and how reachable they are)."""
from __future__ import annotations

import warnings
from dataclasses import dataclass, field
from typing import Any, Optional

import numpy as np
import scipy.linalg

from ..._validation import ShapeError, SolverError, TerminalWeightWarning, as_square, check_psd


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


def terminal_dare(A: Any, B: Any, Q: Any, R: Any, owner: str = "terminal='dare'"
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
