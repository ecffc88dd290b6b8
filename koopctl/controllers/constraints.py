"""State constraints of the optimal control formulation: rows G y ≤ h on an affine output y = c(s).

An :class:`~koopctl.controllers.OptimalControlProblem` may carry :class:`StateConstraints`:

    G c(s_k) ≤ h + ε,   k = 1 .. L,   ε ≥ 0 (one slack per row, shared by the stages),

with c(s) = J_c s + c_0 affine (for a Koopman MPC the predicted state x̂ = x* + C z, or the state
itself), and the objective gains the exact penalty soft · Σ_j ε_j + ½ μ Σ_j ε_j², μ =
:data:`SLACK_CURVATURE` · soft. The penalty is an L1 norm over the rows of each row's largest
violation over the horizon. It is *exact*: when the constrained problem is feasible and ``soft``
exceeds the sum of the constraints' multipliers (the sensitivity of the optimal cost to the
bounds h), every slack is zero and the answer is the hard-constrained one; when it is not
feasible (a disturbed state the model cannot bring back inside in one step), the QP still has an
answer, the least violation the penalty buys, instead of failing. The small curvature μ keeps
each QP strictly convex (DAQP needs a positive definite Hessian) and changes nothing while the
slacks are zero. ``soft=None`` drops the slacks: hard rows, and an infeasible QP is a failed
solve. One slack per row, shared by the stages, keeps the QPs small (r extra variables, not
L·r); the price is that a plan forced outside by ε may stay outside by up to ε at its later
stages too. In closed loop the next sample's plan returns inside as soon as that is feasible.

Every transcription turns these rows into rows of its one problem: the condensed QPs into
general linear constraints of the same QP (affine in the decision variables through the
condensing's Γ), the NLPs into nonlinear constraints. The slack a plan uses is reported by
:meth:`StateConstraints.slack` on the plan's own prediction.

The helpers here build the pieces on CasADi MX: :meth:`StateConstraints.condensed_rows` (rows
in the inputs from a condensing's Γ and free response) and :func:`augment_qp` (the slack
variables, their cost and the general-constraint QP data), and :func:`qp_residual`, the
optimality certificate of a QP with general constraints that replaces the box-QP residual.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import casadi as ca
import numpy as np

from .._validation import ShapeError, check_bounds

__all__ = ["StateConstraints", "DEFAULT_SOFT", "SLACK_CURVATURE", "MERIT_FLOOR", "constraint_rows", "merit_weight",
           "augment_qp", "qp_residual", "check_visible"]

#: Default weight ``soft`` of the exact L1 penalty on the state-constraint slacks. Exact when it
#: exceeds, for each row, the sum over the stages of its multipliers (the sensitivity of the
#: optimal cost to that row's bound); check ``last_slack`` (zero whenever the constrained
#: problem is feasible) and raise it for costs of a larger scale. The line searches do not use
#: it: their merit weight adapts to the multipliers (:func:`merit_weight`).
DEFAULT_SOFT = 1e4

#: The slacks' curvature μ relative to ``soft`` (½ μ ε² beside soft · ε): strict convexity only.
SLACK_CURVATURE = 1e-4


def _as_matrix(G: Any, q: int, name: str) -> np.ndarray:
    G = np.asarray(G, dtype=np.float64)
    if G.ndim == 1:
        G = G.reshape(1, -1)
    if G.ndim != 2 or G.shape[1] != q:
        raise ShapeError(f"{name}: G must be (r, {q}) (one row per constraint, a column per "
                         f"state), found {G.shape}")
    if not np.all(np.isfinite(G)):
        raise ValueError(f"{name}: G must be finite")
    return G


def constraint_rows(state_bounds: Any, state_constraints: Any, q: int,
                    names: tuple[str, str] = ("state_bounds", "state_constraints")
                    ) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """Validate bounds lo ≤ y ≤ hi and rows G y ≤ h on y (q,) and merge them into (G (r, q), h (r,)).

    Infinite bound entries and rows with h = +inf are dropped (no constraint); None when nothing
    is left.

    Raises
    ------
    ShapeError
        Bounds not of length q, G not (r, q), h not (r,).
    ValueError
        lo > hi, NaN, a non-finite G, or a row h = −inf (never satisfiable).
    """
    Gs, hs = [], []
    if state_bounds is not None:
        lo, hi = check_bounds(state_bounds, q, names[0])
        eye = np.eye(q)
        for i in range(q):
            if np.isfinite(hi[i]):
                Gs.append(eye[i]), hs.append(hi[i])
            if np.isfinite(lo[i]):
                Gs.append(-eye[i]), hs.append(-lo[i])
    if state_constraints is not None:
        try:
            G, h = state_constraints
        except (TypeError, ValueError):
            raise ValueError(f"{names[1]} must be a pair (G, h) meaning G x ≤ h") from None
        G = _as_matrix(G, q, names[1])
        h = np.asarray(h, dtype=np.float64).reshape(-1)
        if h.shape != (G.shape[0],):
            raise ShapeError(f"{names[1]}: h must be ({G.shape[0]},) (one entry per row of G), "
                             f"found {h.shape}")
        if np.any(np.isnan(h)) or np.any(h == -np.inf):
            raise ValueError(f"{names[1]}: h contains NaN or −inf (a row nothing satisfies)")
        keep = np.isfinite(h)
        Gs.extend(G[keep]), hs.extend(h[keep])
    if not Gs:
        return None
    return np.array(Gs, dtype=np.float64).reshape(-1, q), np.array(hs, dtype=np.float64)


def check_visible(G: np.ndarray, C: np.ndarray, names: tuple[str, ...]) -> None:
    """Raise when a constraint row of G on x̂ = x* + C z does not depend on z (G_i C = 0).

    Such a row is a constant of the prediction (the read-out cannot see the states it
    constrains), so no input can satisfy or violate it.
    """
    GC = G @ C
    scale = np.abs(G).max(axis=1) * max(1.0, float(np.abs(C).max()))
    blind = np.abs(GC).max(axis=1) <= 1e-12 * scale
    if np.any(blind):
        i = int(np.argmax(blind))
        states = ", ".join(names[j] for j in np.flatnonzero(G[i])) or "none"
        raise ValueError(
            f"state constraint row {i} (on {states}) acts on states that the model's read-out "
            "x̂ = x* + C z cannot see (those rows of C are zero), so the predicted value is the "
            "constant x* and no input moves it. Remedies: a lift that contains the state "
            "(include_state=True or a dictionary with the state among its functions), refitted "
            "so that C reads it out, or drop that bound")


@dataclass
class StateConstraints:
    """Rows G c(s) ≤ h on an affine output c(s) = J_c s + c_0, stages 1..L, with a slack per row.

    Attributes
    ----------
    G : ndarray, (r, q)
    h : ndarray, (r,)
    Jc : ndarray, (q, n)
    c0 : ndarray, (q,)
    soft : float or None
        Penalty weight (None: hard rows, no slack).
    GJ : ndarray, (r, n)
        G J_c: the rows in the state s.
    h0 : ndarray, (r,)
        h − G c_0: the rows are ``GJ s ≤ h0``.
    """

    G: np.ndarray
    h: np.ndarray
    Jc: np.ndarray
    c0: np.ndarray
    soft: Optional[float]

    def __post_init__(self) -> None:
        self.GJ = self.G @ self.Jc
        self.h0 = self.h - self.G @ self.c0

    @classmethod
    def from_output(cls, output: ca.Function, G: np.ndarray, h: np.ndarray,
                    soft: Optional[float]) -> "StateConstraints":
        """From a constraint output Function s (n, 1) -> y (q, 1) that must be affine in s."""
        n = output.size1_in(0)
        s = ca.SX.sym("s", n)
        try:
            y = output(s)
        except RuntimeError as exc:
            raise TypeError(f"constraint_output must evaluate on SX symbols: {exc}") from None
        if not ca.is_linear(y, s) and ca.depends_on(ca.jacobian(y, s), s):
            raise ValueError("constraint_output must be affine in the state (c(s) = J s + c0); "
                             "write a nonlinear constraint as bounds on a state the model carries")
        f = ca.Function("constraint_affine", [s], [y, ca.jacobian(y, s)])
        c0, Jc = (np.array(v) for v in f(np.zeros(n)))
        if soft is not None:
            soft = float(soft)
            if not (np.isfinite(soft) and soft > 0):
                raise ValueError(f"soft must be a positive finite penalty weight or None (hard "
                                 f"rows without slack), got {soft!r}")
        return cls(np.asarray(G, float), np.asarray(h, float), Jc, c0.ravel(), soft)

    @property
    def n_rows(self) -> int:
        return int(self.G.shape[0])

    @property
    def n_slack(self) -> int:
        """Slack variables: one per row, or none for hard rows."""
        return 0 if self.soft is None else self.n_rows

    # ------------------------------------------------------------------ numpy
    def violation(self, S: np.ndarray) -> np.ndarray:
        """Each row's largest violation over stages 1..L of a plan S (L+1, n), floored at 0: (r,)."""
        V = np.asarray(S)[1:] @ self.GJ.T - self.h0
        return np.maximum(V.max(axis=0, initial=-np.inf), 0.0)

    def slack(self, S: np.ndarray) -> float:
        """The largest violation of any row by the plan S (L+1, n): the slack it uses (0 inside)."""
        return float(self.violation(S).max(initial=0.0))

    # ------------------------------------------------------------------ CasADi
    def penalty(self, S: Any) -> Any:
        """soft · Σ_j max(0, max_k violation) for S (n, L+1) symbolic (0 for hard rows)."""
        if self.soft is None:
            return 0
        V = ca.mtimes(ca.DM(self.GJ), S[:, 1:]) - ca.repmat(ca.DM(self.h0), 1, S.shape[1] - 1)
        return self.soft * ca.sum1(ca.fmax(_row_max(V), 0))

    def condensed_rows(self, Gam: Any, c: Any, L: int) -> tuple[Any, Any]:
        """Rows A x ≤ b in the condensed variables x, for states s_k = c_k + Γ_k x (k = 0..L).

        Parameters
        ----------
        Gam : MX or DM, ((L+1) n, Lm)
            Γ_0 .. Γ_L stacked (Γ_0 = 0).
        c : MX or DM, ((L+1) n, 1)
            The states at x = 0, stacked.

        Returns
        -------
        A : ((L r), Lm), b : ((L r), 1)
            Stage k's rows at positions (k − 1) r .. k r − 1.
        """
        n = self.GJ.shape[1]
        GJb = ca.sparsify(ca.DM(np.kron(np.eye(L), self.GJ)))  # block diagonal: L r × L n
        A = ca.mtimes(GJb, Gam[n:, :])
        b = ca.DM(np.tile(self.h0, L)) - ca.mtimes(GJb, c[n:])
        return A, b


#: Floor of the line searches' merit weight relative to ``soft`` (see :func:`merit_weight`).
MERIT_FLOOR = 1e-2


def merit_weight(soft: Optional[float], row_sums: Any) -> Any:
    """The exact-penalty merit's weight ρ of a line search: twice the largest row multiplier.

    ρ = min(soft, max(2 · max_j Σ_k ν_kj, MERIT_FLOOR · soft)), ν the step QP's multipliers
    of the rows (``row_sums``: Σ_k ν_kj per row, numpy or CasADi). The QP keeps ``soft`` on its
    slacks (large, so the penalty is exact); its step is a descent direction of the merit
    J + ρ Σ_j v_j for any ρ above the multipliers (Han, Powell), and a ρ far above them makes
    the merit steep and nonsmooth: the real-time iteration then took tiny steps and kept poor
    plans (measured on the Pendulum-v1 swing-up under a speed bound).
    """
    if soft is None:
        return 0.0
    if isinstance(row_sums, np.ndarray):
        return float(min(soft, max(2.0 * float(row_sums.max(initial=0.0)), MERIT_FLOOR * soft)))
    return ca.fmin(soft, ca.fmax(2 * ca.mmax(row_sums), MERIT_FLOOR * soft))


def _row_max(V: Any) -> Any:
    """The maximum of each row of V (r, L) as a column (r, 1)."""
    return ca.vertcat(*[ca.mmax(V[j, :]) for j in range(V.shape[0])])


def augment_qp(con: StateConstraints, H: Any, g: Any, A_rows: Any, b_rows: Any, L: int,
               A0: Any = None, lba0: Any = None, uba0: Any = None) -> dict[str, Any]:
    """The QP in (x, ε): min ½xᵀHx + gᵀx + soft Σε + ½μ Σε², A_rows x − E ε ≤ b_rows, ε ≥ 0.

    E = 1_L ⊗ I_r (stage k's row j uses slack j). Existing general rows ``lba0 ≤ A0 x ≤ uba0``
    (the pre-stabilised QP's) come first. Returns ``h``, ``g``, ``a``, ``lba``, ``uba`` of the
    augmented QP, the slack count ``ns`` and the slack bounds ``lbe``, ``ube`` (append them to
    the inputs' lbx, ubx).
    """
    ns, r = con.n_slack, con.n_rows
    nx = H.shape[0]
    if ns:
        mu = SLACK_CURVATURE * con.soft
        Ha = ca.diagcat(H, ca.DM(np.eye(ns) * mu))
        ga = ca.vertcat(g, ca.DM(np.full(ns, con.soft)))
        E = ca.DM(np.kron(np.ones((L, 1)), np.eye(r)))
        Ar = ca.horzcat(A_rows, -E)
    else:
        Ha, ga, Ar = H, g, A_rows
    lba = ca.DM(np.full(L * r, -np.inf))
    uba = b_rows
    if A0 is not None:
        A0a = ca.horzcat(A0, ca.MX(A0.shape[0], ns) if isinstance(A0, ca.MX) else ca.DM(A0.shape[0], ns))
        Ar = ca.vertcat(A0a, Ar)
        lba = ca.vertcat(lba0, lba)
        uba = ca.vertcat(uba0, uba)
    return {"h": Ha, "g": ga, "a": Ar, "lba": lba, "uba": uba, "ns": ns, "nx": nx,
            "lbe": np.zeros(ns), "ube": np.full(ns, np.inf)}


def qp_residual(x: Any, H: Any, g: Any, A: Any, lba: Any, uba: Any, lbx: Any, ubx: Any,
                lam_a: Any, lam_x: Any, scale_rows: int) -> Any:
    """Optimality certificate of min ½xᵀHx + gᵀx, lba ≤ Ax ≤ uba, lbx ≤ x ≤ ubx (CasADi expression).

    max(‖Hx + g + Aᵀλ_a + λ_x‖∞, ‖Ax − Π(Ax + λ_a)‖∞, ‖x − Π(x + λ_x)‖∞) / (1 + ‖g_{:scale_rows}‖∞)
    with CasADi's multiplier signs (positive at an upper bound): zero exactly at a KKT point
    (the projections hold feasibility and complementarity). Scaled by the gradient of the
    first ``scale_rows`` variables (the inputs; the slacks' penalty weight would otherwise mask
    the inputs' residual). NaN unless everything is finite (CasADi's min/max drop NaN).
    """
    Ax = ca.mtimes(A, x)
    stat = ca.norm_inf(ca.mtimes(H, x) + g + ca.mtimes(A.T, lam_a) + lam_x)
    comp_a = ca.norm_inf(Ax - ca.fmin(ca.fmax(Ax + lam_a, lba), uba))
    comp_x = ca.norm_inf(x - ca.fmin(ca.fmax(x + lam_x, lbx), ubx))
    finite = ca.fabs(ca.sum1(x) + ca.sum1(g[:scale_rows]) + ca.sum1(lam_a) + ca.sum1(lam_x)) < np.inf
    return ca.if_else(finite, ca.fmax(stat, ca.fmax(comp_a, comp_x))
                      / (1 + ca.norm_inf(g[:scale_rows])), np.nan)
