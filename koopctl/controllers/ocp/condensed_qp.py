"""The condensed QP of a linear-quadratic problem (states eliminated), optionally pre-stabilised."""
from __future__ import annotations

import time
import warnings
from typing import TYPE_CHECKING, Any, Optional, Union

import casadi as ca
import numpy as np

from ..._validation import ConditioningWarning, SolverError, as_1d
from .qp import (_COND_PRESTABILISE, _Buffered, _box_residual_mx, _certify, _condition,
                 _prestabilised_answer_mx, _stat_iterations, use_calls)
from .riccati import solve_dare
from ..constraints import augment_qp, qp_residual
from .solution import REFERENCE_NAMES, OCPSolution, _InputBox, _input_guess, _refuse_stage_cost

if TYPE_CHECKING:  # hints only: a transcription never imports the problem at run time
    from .problem import OptimalControlProblem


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


def _warn_conditioning(what: str, condition_number: float, A, Jh, JT, Q, R, P, Gam,
                       prestabilise, how: str, stacklevel: int) -> None:
    """A :class:`~koopctl.ConditioningWarning` naming the growth and the longest horizon whose
    condensed Hessian (without pre-stabilisation; Γ (L+1, n, L·m) of :func:`_propagation`) is
    conditioned below the threshold."""
    L = Gam.shape[0] - 1
    m = Gam.shape[2] // L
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
        f"{what} has condition number {condition_number:.1e} "
        f"(threshold {_COND_PRESTABILISE:.0e}; inf: not positive definite in double precision): "
        f"the model's spectral radius is {rho:.4g}, so its predictions grow by up to "
        f"{rho ** L:.1e} over {L} steps, and "
        + ("pre-stabilisation was not asked for (prestabilise=False)" if prestabilise is False
           else f"pre-stabilisation {how} did not help (weakly reachable unstable modes)")
        + ". QP solves will fail or be inaccurate. Remedies: "
        f"a shorter horizon ({hint}), or a model without these modes (see "
        "koopctl.controllers.unstable_modes; a standardised or smaller lift, more data near "
        "the goal, a ridge)", ConditioningWarning, stacklevel=stacklevel)


class CondensedQP(_InputBox):
    """The states-eliminated QP of a linear-quadratic :class:`OptimalControlProblem`.

    With S = Φ s0 + Γ W + c the objective is ½ vec(W)ᵀ H vec(W) + (G s0 + g0)ᵀ vec(W) + const,
    where H, G and g0 are computed once here; a call computes the gradient and hands the dense
    box QP to the ``conic`` plugin, which is the only work done per sample.

    State rows (``ocp.constraints``, see :mod:`koopctl.controllers.constraints`) become general
    constraints of the same QP, GJ(Φ_k s0 + Γ_k W + c_k) − ε ≤ h0 (constant matrix, bounds
    affine in s0), with one slack per row; the answer is then certified by
    :func:`~koopctl.controllers.constraints.qp_residual` instead of the box-QP residual, and
    :meth:`slack` gives the slack a plan uses.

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
    variable_bounds : bool
        Take the input box as two more inputs ``lbw``, ``ubw`` (m, 1) of the built Functions so
        that :meth:`set_bounds` moves it between solves (an offset-free MPC moves it by
        its disturbance estimate); default False: the problem's bounds built in, as before.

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
                 prestabilise: Union[str, bool] = "auto", variable_bounds: bool = False) -> None:
        if prestabilise not in ("auto", True, False):
            raise ValueError(f"prestabilise must be 'auto', True or False, got {prestabilise!r}")
        if not ocp.is_linear_quadratic:
            raise ValueError("condensed_qp needs affine dynamics and affine cost outputs; use "
                             "real_time_iteration or multiple_shooting for a nonlinear problem")
        _refuse_stage_cost(ocp, "condensed_qp")
        self.ocp = ocp
        self.solver = solver
        self.kkt_tol = float(kkt_tol)
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        d = ocp.affine_data()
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
        ref_maps = []  # reference=True: ∂g/∂ȳ_k of each stage (Lm, p) and of the terminal (Lm, p_T)
        HJ = np.zeros((n, n))
        J0_lin = np.zeros(n)
        J00 = 0.0
        for k in range(L + 1):
            J, y0, W = (Jh, h0, Q) if k < L else (JT, hT0, P)
            r0 = J @ cvec[k] + y0            # output at s0 = 0, W = 0
            JP, JG = J @ Phi[k], J @ Gam[k]
            WJG = W @ JG
            ref_maps.append(-2 * WJG.T)
            H += 2 * JG.T @ WJG
            G += 2 * WJG.T @ JP
            g0 += 2 * WJG.T @ r0
            HJ += 2 * JP.T @ W @ JP
            J0_lin += 2 * JP.T @ W @ r0
            J00 += float(r0 @ W @ r0)
        self.H = 0.5 * (H + H.T)
        self.G, self.g0 = G, g0
        # g = G s0 + g0 + G_ref [vec(Y_ref); vec(W_ref); yT_ref] (reference=True; see _reference_map)
        self.G_ref = self._reference_map(ref_maps, -2 * np.kron(np.eye(L), R)) if ocp.reference else None
        self._HJ, self._J0_lin, self._J00 = HJ, J0_lin, J00
        self._Gam = Gam.reshape((L + 1) * n, Lm)
        self._Phi = Phi.reshape((L + 1) * n, n)
        self._c0 = cvec.ravel()
        self._init_input_box(ocp, variable_bounds)
        self.condition_number = _condition(self.H)
        self.K_pre: Optional[np.ndarray] = None
        pre = None
        if prestabilise is True or (prestabilise == "auto"
                                    and not self.condition_number <= _COND_PRESTABILISE):
            pre = self._prestabilised(A, B, f0, Jh, h0, JT, hT0, Q, R, P, force=prestabilise is True)
        s0m = ca.MX.sym("s0", n)
        Wg = ca.MX.sym("W_guess", m, L)
        refs = ocp.reference_symbols(ca.MX)
        ref_vec = ca.vertcat(*[ca.vec(r) for r in refs]) if refs else None
        box_in, lb, ub = self._box_inputs()
        self._rows = None
        if ocp.constraints is not None:
            w, gm, resid = self._constrained(pre, s0m, Wg, Phi, Gam, cvec, solver, solver_options,
                                             lb, ub, ref_vec)
        elif pre is None:
            self._qp = ocp.conic(solver, solver_options, ca.DM(self.H).sparsity())
            gm = ca.mtimes(ca.DM(self.G), s0m) + ca.DM(self.g0)
            if refs:
                gm = gm + ca.mtimes(ca.DM(self.G_ref), ref_vec)
            Hd = ca.DM(self.H)
            sol = self._qp(h=Hd, g=gm, lbx=lb, ubx=ub, x0=ca.vec(Wg))
            w = sol["x"]
            # box_qp_residual inside the Function (saves the numpy round trip every sample)
            resid = _box_residual_mx(w, Hd, gm, lb, ub)
        else:
            # v = M ν + N s0 + c_v: the box on v is a (unit lower triangular) linear constraint
            # on ν; the certificate is the box-QP optimality of v with the constraint
            # multipliers as −∇_v J, plus the stationarity of the ν-problem
            K, Hn, Gn, gn0, Mv, Nv, cv = pre[:7]
            Gref = pre[10]
            self.K_pre, self.condition_number = K, _condition(Hn)
            Md = ca.DM(Mv)
            self._qp = ocp.conic(solver, solver_options, ca.DM(Hn).sparsity(), Md.sparsity())
            gm = ca.mtimes(ca.DM(Gn), s0m) + ca.DM(gn0)
            if refs:
                self.G_ref = Gref
                gm = gm + ca.mtimes(ca.DM(Gref), ref_vec)
            off = ca.mtimes(ca.DM(Nv), s0m) + ca.DM(cv)
            w, resid = _prestabilised_answer_mx(self._qp, ca.DM(Hn), gm, Md, off, lb, ub)
        self.function = ca.Function(
            "condensed_qp", [s0m, Wg] + refs + box_in, [ca.reshape(w, m, L), gm, resid],
            ["s0", "W_guess"] + REFERENCE_NAMES[:len(refs)] + [b.name() for b in box_in],
            ["W", "g", "kkt_residual"],
        )
        self._call = _Buffered(self.function)
        if not self.condition_number <= _COND_PRESTABILISE:
            _warn_conditioning("the condensed QP's Hessian", self.condition_number, A, Jh, JT, Q,
                               R, P, Gam, prestabilise, "by the DARE gain", stacklevel=5)

    def _constrained(self, pre, s0m, Wg, Phi, Gam, cvec, solver, solver_options, lb, ub, ref_vec):
        """The QP with the state rows (and their slacks) as general constraints: (w, residual) MX.

        The rows GJ s_k ≤ h0 are affine in the decision variables through the condensing
        (s_k = Φ_k s0 + Γ_k x + c_k, x = vec(W), or ν when pre-stabilised, whose input box
        is then a general constraint too); :func:`~koopctl.controllers.constraints.qp_residual`
        certifies the answer. ``ref_vec`` (MX, or None without references) enters the gradient
        only: the rows do not depend on the references.
        """
        ocp = self.ocp
        con = ocp.constraints
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        Lm = L * m
        if pre is not None:
            K, Hn, Gn, gn0, Mv, Nv, cv, Phi, Gam, cvec, Gref = pre
            self.K_pre, self.condition_number = K, _condition(Hn)
            Hx, gx = ca.DM(Hn), ca.mtimes(ca.DM(Gn), s0m) + ca.DM(gn0)
            if ref_vec is not None:
                self.G_ref = Gref
        else:
            Hx, gx = ca.DM(self.H), ca.mtimes(ca.DM(self.G), s0m) + ca.DM(self.g0)
        if ref_vec is not None:
            gx = gx + ca.mtimes(ca.DM(self.G_ref), ref_vec)
        GJb = np.kron(np.eye(L), con.GJ)
        Ar = GJb @ Gam[1:].reshape(L * n, Lm)                    # rows in x
        Br = GJb @ Phi[1:].reshape(L * n, n)                     # ... and in s0
        br = np.tile(con.h0, L) - GJb @ cvec[1:].ravel()
        self._rows = (Ar, Br, br)
        b = ca.DM(br) - ca.mtimes(ca.DM(Br), s0m)
        if pre is None:
            aug = augment_qp(con, Hx, gx, ca.DM(Ar), b, L)
            lbx = ca.vertcat(lb, ca.DM(aug["lbe"]))
            ubx = ca.vertcat(ub, ca.DM(aug["ube"]))
            x0 = ca.vertcat(ca.vec(Wg), ca.DM.zeros(aug["ns"]))
        else:
            off = ca.mtimes(ca.DM(Nv), s0m) + ca.DM(cv)
            aug = augment_qp(con, Hx, gx, ca.DM(Ar), b, L, A0=ca.DM(Mv), lba0=lb - off,
                             uba0=ub - off)
            lbx = ca.vertcat(ca.DM.ones(Lm) * -np.inf, ca.DM(aug["lbe"]))
            ubx = ca.vertcat(ca.DM.ones(Lm) * np.inf, ca.DM(aug["ube"]))
            x0 = ca.DM.zeros(Lm + aug["ns"])
        Ha, A = ca.DM(aug["h"]), ca.DM(aug["a"])
        self._qp = ocp.conic(solver, solver_options, Ha.sparsity(), A.sparsity())
        sol = self._qp(h=Ha, g=aug["g"], a=A, lba=aug["lba"], uba=aug["uba"], lbx=lbx, ubx=ubx,
                       x0=x0)
        x = sol["x"]
        resid = qp_residual(x, Ha, aug["g"], A, aug["lba"], aug["uba"], lbx, ubx, sol["lam_a"],
                            sol["lam_x"], Lm)
        w = x[:Lm] if pre is None else ca.mtimes(ca.DM(Mv), x[:Lm]) + off
        return w, gx, resid

    def slack(self, s0: np.ndarray, w: np.ndarray) -> float:
        """The largest state-row violation of the plan vec(W) (L·m,) from s0 (n,) (0: inside, or no rows)."""
        if self._rows is None:
            return 0.0
        if self.K_pre is not None:
            return self.ocp.constraints.slack(self.predict(s0, w))
        Ar, Br, br = self._rows
        return float(max(0.0, np.max(Ar @ w + Br @ s0 - br, initial=0.0)))

    def _reference_map(self, stage_maps: list, input_map: np.ndarray) -> np.ndarray:
        """[∂g/∂vec(Y_ref), ∂g/∂vec(W_ref), ∂g/∂yT_ref] from the per-stage maps (stages 0..L−1,
        then the terminal; stage 0's output does not depend on the inputs, so its map is zero)."""
        L = self.ocp.horizon
        return np.hstack([np.hstack(stage_maps[:L]), input_map, stage_maps[L]])

    def _prestabilised(self, A, B, f0, Jh, h0, JT, hT0, Q, R, P, force=False):
        """The QP in ν with v_k = −K s_k + ν_k, K the DARE gain of the stage cost (None if no
        K makes the Hessian better conditioned, unless ``force``).

        Returns (K, H_ν, G_ν, g0_ν, M, N, c_v, Φ, Γ, c, G_ref) with v = M ν + N s0 + c_v, the
        closed loop's propagation (Φ, Γ, c) of :func:`_propagation` in ν and the reference map
        G_ref of the ν-gradient (None without references).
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
        ref_maps = [np.zeros((Lm, Jh.shape[0]))]
        for k in range(1, L + 1):
            J, y0, W = (Jh, h0, Q) if k < L else (JT, hT0, P)
            JG = J @ Gam[k]
            WJG = W @ JG
            ref_maps.append(-2 * WJG.T)
            H += 2 * JG.T @ WJG
            G += 2 * WJG.T @ (J @ Phi[k])
            g0 += 2 * WJG.T @ (J @ cvec[k] + y0)
        H = 0.5 * (H + H.T)
        if not force and not _condition(H) < 1e-2 * self.condition_number:
            return None
        Gref = self._reference_map(ref_maps, -2 * RM.T) if ocp.reference else None
        return K, H, G, g0, Mv, Nv, cv, Phi, Gam, cvec, Gref

    def solve_vec(self, s0: np.ndarray, w_guess: np.ndarray, *refs: np.ndarray):
        """Fast path: (s0 (n,), vec(W) guess[, the reference arguments]) -> (vec(W), success,
        status, iterations, residual, time)."""
        t0 = time.perf_counter()
        w, g, r = self._call(s0, w_guess, *refs, *self._box_args())
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        resid = float(r[0])
        ok, status = _certify(stats, resid, self.kkt_tol, bool(np.isfinite(w).all()))
        return w.copy(), ok, status, _stat_iterations(stats), resid, elapsed

    def solve(self, s0: Any, W_guess: Any = None, reference: Any = None) -> OCPSolution:
        """Solve from state s0 (n,), optionally warm-started with W_guess (L, m).

        ``reference`` (a :class:`~koopctl.controllers.reference.StageReference`) is required
        exactly when the problem has ``reference=True``.

        Returns
        -------
        OCPSolution
            The inputs are projected onto the bounds to remove the solver's round-off (at most
            ``kkt_tol``) only when the solve succeeded.
        """
        ocp = self.ocp
        s0 = as_1d(s0, "s0", ocp.n_state)
        Wg = _input_guess(W_guess, ocp)
        refs = ocp.reference_args(reference)
        w, ok, status, it, resid, elapsed = self.solve_vec(s0, Wg.ravel(), *refs)
        if ok:
            w = np.clip(w, self.lbx, self.ubx)
        return OCPSolution(W=w.reshape(ocp.horizon, ocp.n_input), S=self.predict(s0, w),
                           cost=self.cost(s0, w, reference), success=ok, status=status,
                           iterations=it, solve_time=elapsed, kkt_residual=resid,
                           slack=self.slack(s0, w))

    def predict(self, s0: np.ndarray, w: np.ndarray) -> np.ndarray:
        """Predicted states (L + 1, n) for s0 (n,) and vec(W) (L·m,)."""
        S = self._c0 + self._Phi @ s0 + self._Gam @ w
        return S.reshape(self.ocp.horizon + 1, self.ocp.n_state)

    def cost(self, s0: np.ndarray, w: np.ndarray, reference: Any = None) -> float:
        """The objective for s0 (n,) and vec(W) (L·m,) (and the reference, with ``reference=True``)."""
        if self.K_pre is not None or self.ocp.reference:
            # (pre-stabilised: the quadratic form in W cancels catastrophically)
            ocp = self.ocp
            S = self.predict(s0, w)
            W = w.reshape(ocp.horizon, ocp.n_input)
            refs = [r.T if r.ndim == 2 else r for r in ocp.reference_args(reference)]
            return float(ocp.stage_costs()(S.T, W.T, *refs))
        g = self.G @ s0 + self.g0
        const = self._J00 + self._J0_lin @ s0 + 0.5 * s0 @ self._HJ @ s0
        return float(0.5 * w @ self.H @ w + g @ w + const)

    def predict_symbolic(self, s0: Any, w: Any) -> Any:
        """:meth:`predict` on CasADi symbols: S (n, L + 1) (columns = time) for s0 (n, 1) and vec(W) (L·m, 1)."""
        ocp = self.ocp
        return ca.reshape(ca.DM(self._c0) + ca.mtimes(ca.DM(self._Phi), s0)
                          + ca.mtimes(ca.DM(self._Gam), w), ocp.n_state, ocp.horizon + 1)

    # ------------------------------------------------------------------ protocol
    def sample_functions(self) -> dict[str, ca.Function]:
        """The CasADi Functions a solve calls, by role (``"qp"``): what ``compile=True``
        compiles (see :mod:`koopctl.controllers.protocol`)."""
        return {"qp": self.function}

    def use_compiled(self, calls: dict[str, Any]) -> None:
        """Call these (compiled twins of :meth:`sample_functions`, by role) instead."""
        use_calls(self, calls, {"qp": "_call"})
