"""Sequential quadratic programming to convergence on the single-shooting NLP of an OCP.

:class:`SequentialQP` solves the problem of an :class:`~koopctl.controllers.OptimalControlProblem`

    min_W J(W) = Σ_{k<L} h(s_k)ᵀ Q h(s_k) + w_kᵀ R w_k + h_T(s_L)ᵀ P h_T(s_L),
    s_0 = ŝ, s_{k+1} = f(s_k, w_k),  w_lo ≤ w_k ≤ w_hi,

in the inputs alone (the states are the rollout, as in
:class:`~koopctl.controllers.SingleShooting`), by iterating the condensed QP step of the
real-time iteration (:class:`~koopctl.controllers.RealTimeIteration`) to convergence, each
step globalised by an Armijo line search on J. What makes it converge in a few steps where
the real-time iteration's Gauss–Newton Hessian needs hundreds (it converges only linearly
when the cost residuals at the optimum are not small, as in a swing-up) is the **exact
Hessian of J**, assembled from the stage structure instead of by differentiating the whole
rollout (which is what an NLP solver on the single-shooting problem does, and which costs
O(L) gradient evaluations):

    ∇²J = Σ_k D_kᵀ ∇²_{(s,w)} [ℓ_k(s, w) + λ_{k+1}ᵀ f(s, w)] D_k + D_Lᵀ ∇²ℓ_T D_L,

with D_k = ∂(s_k, w_k)/∂W (the condensing's Γ_k and a selection of w_k), ℓ_k the stage cost
and λ the adjoint (co-state) of the rollout, λ_L = ∇ℓ_T(s_L), λ_k = ∇_s ℓ_k + A_kᵀ λ_{k+1}.
The Gauss–Newton part is the real-time iteration's Hessian; the rest is the second derivative
of λᵀf and of the outputs h, h_T, whose blocks that are structurally zero (for a bilinear
model the state–state block of f, for affine outputs every block of h) are skipped at build
time. The exact Hessian can be indefinite away from a minimum (and along the bounds at one);
it is then made positive definite (see ``hessian``), so every QP is convex and every step a
descent direction.

Convergence: the full QP step ‖δW‖∞ is at most ``tol`` (in input units), or, near a minimum,
a step whose every line-search trial changes the merit only by round-off (relative 1e-10) at
an iterate whose KKT residual is within ``kkt_tol`` (the cost cannot resolve it). A solve that
reaches ``max_iterations`` first, whose QP fails, or whose line search finds no decrease is
reported as failed (``success`` False, the reason in ``status``) with the last iterate.
"""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Optional

import casadi as ca
import numpy as np

from .._validation import as_1d, check_positive_int
from .constraints import merit_weight
from .ocp.qp import _Buffered, _certify, _constrained_step, box_qp_residual, use_calls
from .ocp.solution import REFERENCE_NAMES, OCPSolution, _InputBox, _input_guess, _slack

if TYPE_CHECKING:  # hints only: the problem imports this module to build it
    from .ocp.problem import OptimalControlProblem

__all__ = ["SequentialQP", "HESSIANS"]

#: Relative size of the cost's round-off below which a line search cannot tell two inputs apart
_ROUND_OFF = 1e-10

#: Hessians of :class:`SequentialQP`: ``"exact"`` (the exact Hessian of J, eigenvalues floored
#: where it is not positive definite) and ``"gauss-newton"`` (the real-time iteration's).
HESSIANS = ("exact", "gauss-newton")


def _projected_gradient(g: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> float:
    """:func:`~koopctl.controllers.box_qp_residual` of the step QP at δW = 0 with the identity
    for H (the scaled projected gradient), without forming the identity: the same number."""
    r = np.minimum(np.maximum(-g, lo), hi)
    return float(np.abs(r).max(initial=0.0) / (1.0 + np.abs(g).max(initial=0.0)))


def _embed(Hs: Any, m: int) -> Any:
    """An (n, n) Hessian in the states as the (n + m, n + m) one in (s, w), zeros kept structural."""
    n = Hs.size1()
    return ca.blockcat([[Hs, type(Hs)(n, m)], [type(Hs)(m, n), type(Hs)(m, m)]])


class SequentialQP(_InputBox):
    """Condensed SQP with the exact Hessian, iterated to convergence from a warm start.

    Parameters
    ----------
    ocp : OptimalControlProblem
        Any smooth problem. Its state rows (``ocp.constraints``) become general constraints
        of each step's QP (linearised along the rollout, with their slacks), and the line
        search and the reported cost use the exact-penalty merit J + soft · Σ_j (row j's
        largest violation) instead of J.
    solver : str
        A CasADi QP plugin for the dense box QP of each step (``"daqp"`` default).
    solver_options : dict, optional
        Merged over :data:`~koopctl.controllers.QP_SOLVER_OPTIONS` ``[solver]``.
    kkt_tol : float
        Largest accepted :func:`~koopctl.controllers.box_qp_residual` of a QP step.
    hessian : {"exact", "gauss-newton"}
        ``"exact"`` (default): ∇²J as above; where it is not positive definite, the inputs a
        bound holds (at it, the gradient pushing outward) keep a diagonal curvature and the
        Hessian of the others has its eigenvalues replaced by max(|λ|, δ), δ = ``1e-8`` ·
        max(1, max |λ|) (a direction of negative curvature keeps its scale instead of a
        near-zero curvature that would send the step to the bounds). ``"gauss-newton"``: the
        real-time iteration's Hessian (always positive definite; converges only linearly).
    variable_bounds : bool
        Take the input box as two more inputs ``lbw``, ``ubw`` (m, 1) of the built Functions so
        that :meth:`set_bounds` moves it between solves (an offset-free MPC moves it by
        its disturbance estimate); default False: the problem's bounds built in, as before.

    Attributes
    ----------
    function : casadi.Function
        ``sqp_data(s0, W) -> (S, H, g, cost)``: the rollout S (n, L+1) of W (m, L) from s0,
        the Hessian H (L·m, L·m) of J at W (exact or Gauss–Newton, before any eigenvalue
        floor), its gradient g (L·m, 1) and J(W) (with state rows: a third input nu (L·r, 1),
        the rows' multipliers for the Hessian of the Lagrangian, the merit as cost, and a
        fifth output Gamma ((L+1)·n, L·m), ∂S/∂W).
    qp : casadi.Function
        ``sqp_qp(H, g, lbx, ubx) -> dW``: the box QP of one step (with state rows
        ``sqp_qp(H, g, lbx, ubx, S, Gamma) -> (dW, kkt_residual, penalty_change, nu)``, nu
        the rows' multipliers).
    objective : casadi.Function
        ``objective(s0, W) -> (S, cost)``, for the line search.
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "daqp",
                 solver_options: Optional[dict[str, Any]] = None, kkt_tol: float = 1e-6,
                 hessian: str = "exact", variable_bounds: bool = False) -> None:
        if hessian not in HESSIANS:
            raise ValueError(f"hessian must be one of {HESSIANS}, got {hessian!r}")
        self.ocp = ocp
        self.solver = solver
        self.kkt_tol = float(kkt_tol)
        self.hessian = hessian
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        Lm = L * m
        self._Lm = Lm
        self.function = self._data_function(hessian == "exact")
        self._data = _Buffered(self.function)
        Hs, gs = ca.MX.sym("H", Lm, Lm), ca.MX.sym("g", Lm)
        lbs, ubs = ca.MX.sym("lbx", Lm), ca.MX.sym("ubx", Lm)
        if ocp.constraints is None:
            conic = ocp.conic(solver, solver_options, ca.Sparsity.dense(Lm, Lm))
            sol = conic(h=Hs, g=gs, lbx=lbs, ubx=ubs, x0=ca.DM.zeros(Lm))
            self.qp = ca.Function("sqp_qp", [Hs, gs, lbs, ubs], [sol["x"]],
                                  ["H", "g", "lbx", "ubx"], ["dW"])
        else:  # the state rows along the rollout S with its Γ (single shooting: no free response)
            Ss, Gs = ca.MX.sym("S", n, L + 1), ca.MX.sym("Gamma", (L + 1) * n, Lm)
            step = _constrained_step(
                ocp, Hs, gs, Gs, ca.vec(Ss), lbs, ubs, Ss,
                lambda h_sp, a_sp: ocp.conic(solver, solver_options, h_sp, a_sp))
            self.qp = ca.Function("sqp_qp", [Hs, gs, lbs, ubs, Ss, Gs],
                                  [step["dW"], step["resid"], step["pen_qp"] - step["pen_lin"],
                                   step["lam_rows"]],
                                  ["H", "g", "lbx", "ubx", "S", "Gamma"],
                                  ["dW", "kkt_residual", "penalty_change", "nu"])
        self._qp = _Buffered(self.qp)
        self._init_input_box(ocp, variable_bounds)  # (its QP takes the bounds as inputs anyway)
        s0m = ca.MX.sym("s0", n)
        Wm = ca.MX.sym("W", m, L)
        refs = ocp.reference_symbols(ca.MX)
        names = REFERENCE_NAMES[:len(refs)]
        Sroll = ca.horzcat(s0m, ocp.dynamics.mapaccum(L)(s0m, Wm))
        Jroll = ocp.stage_costs()(Sroll, Wm, *refs)
        if ocp.constraints is not None:  # the merit J + soft · Σ_j max violation
            Jroll = Jroll + ocp.constraints.penalty(Sroll)
        self.objective = ca.Function("objective", [s0m, Wm] + refs, [Sroll, Jroll],
                                     ["s0", "W"] + names, ["S", "cost"])
        self._objective = _Buffered(self.objective)

    # ------------------------------------------------------------------ the data Function
    def _data_function(self, exact: bool) -> ca.Function:
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        p, pT = ocp.cost_output.size1_out(0), ocp.terminal_output.size1_out(0)
        pieces = ocp.linearisations()
        s, w, f, h, hT = (pieces[k] for k in ("s", "w", "f", "h", "hT"))
        lin, linT = pieces["functions"]
        condense = ocp.condense_function(p, pT, gamma="blocks")
        s0m = ca.MX.sym("s0", n)
        Wm = ca.MX.sym("W", m, L)
        if ocp.trajectory_linearisation is None:
            roll = lin.mapaccum("rollout_linearisation", L, [0], [0])
            Fm, Am, Bm, Hm, Jm = roll(s0m, Wm)
            Sm = ca.horzcat(s0m, Fm)
        else:  # the rollout, then the Jacobians of the whole of it and the outputs' per stage
            Fm = ocp.dynamics.mapaccum(L)(s0m, Wm)
            Sm = ca.horzcat(s0m, Fm)
            Am, Bm = ocp.trajectory_linearisation(Sm[:, :L], Wm)
            out = ca.Function("output_linearisation", [s], [h, ca.jacobian(h, s)])
            Hm, Jm = out.map(L)(Sm[:, :L])
        hTm, JTm = linT(Sm[:, L])
        refs = ocp.reference_symbols(ca.MX)
        Wc = Wm
        if refs:  # the cost on h − ȳ, w − w̄ and h_T − ȳ_T: shifted outputs and inputs
            Hm, Wc, hTm = Hm - refs[0], Wm - refs[1], hTm - refs[2]
        if ocp.stage_cost is not None:  # the terminal cost here, the stage cost ℓ below
            condense = ocp.condense_function(p, pT, (np.zeros((p, p)), np.zeros((m, m))),
                                             gamma="blocks")
        H, g, Gblk, _, J0 = condense(s0m, Sm, Wc, Fm, Am, Bm, Hm, Jm, hTm, JTm)
        # Γ_k = ∂s_k/∂(w_0 .. w_{k−1}) (n, k·m), k = 0 .. L: the non-zero blocks of Γ
        Gam = [ca.MX(n, 0)] + [Gblk[:, m * k * (k - 1) // 2: m * k * (k + 1) // 2]
                               for k in range(1, L + 1)]
        con = ocp.constraints
        nu = None if con is None else ca.MX.sym("nu", con.n_rows * L)
        nu_k = None if nu is None else ca.reshape(nu, con.n_rows, L)
        if ocp.stage_cost is not None:
            dH, dg, dJ = self._general_stage(s, w, f, h, hT, Sm, Wm, Am, Bm, Hm, Jm, hTm, JTm,
                                             Gam, exact, nu_k)
            H, g, J0 = H + dH, g + dg, J0 + dJ
        elif exact:
            H = H + self._second_order(s, w, f, h, hT, Sm, Wm, Am, Hm, Jm, hTm, JTm, Gam, nu_k)
        names = REFERENCE_NAMES[:len(refs)]
        if con is not None:  # the merit, and Γ for the state rows of the step QP
            Gmat = ca.vertcat(*[ca.horzcat(G, ca.MX(n, (L - k) * m)) for k, G in enumerate(Gam)])
            return ca.Function("sqp_data", [s0m, Wm] + refs + [nu],
                               [Sm, H, g, J0 + con.penalty(Sm), ca.densify(Gmat)], ["s0", "W"] + names + ["nu"],
                               ["S", "H", "g", "cost", "Gamma"])
        return ca.Function("sqp_data", [s0m, Wm] + refs, [Sm, H, g, J0], ["s0", "W"] + names,
                           ["S", "H", "g", "cost"])

    def _second_order(self, s, w, f, h, hT, Sm, Wm, Am, Hm, Jm, hTm, JTm, Gam, nu=None
                      ) -> ca.MX:
        """Σ_k D_kᵀ ∇²(μ_kᵀ h + λ_{k+1}ᵀ f) D_k + Γ_Lᵀ ∇²(μ_Tᵀ h_T) Γ_L (MX, Lm × Lm).

        μ_k = 2 Q h(s_k) and μ_T = 2 P h_T(s_L) are the output multipliers (the Gauss–Newton
        part holds the first-order output terms), λ the rollout's adjoint. With state rows,
        ``nu`` (r, L) are their multipliers at stages 1..L (the previous step QP's): the
        adjoint then differentiates the Lagrangian J + Σ_k ν_kᵀ GJ s_k, whose curvature through
        the dynamics the exact Hessian of J alone misses (without it the SQP converged only
        linearly along an active row). With references, Hm and hTm are the shifted outputs
        h − ȳ, h_T − ȳ_T (the multipliers are those of the shifted cost; the second derivatives
        of h are unchanged).
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        Lm = L * m
        p, pT = h.numel(), hT.numel()
        X = type(s)
        lam, mu = X.sym("lam", n), X.sym("mu", p)
        sw = ca.vertcat(s, w)
        if ocp.curvature is None:
            Hst = ca.hessian(ca.dot(lam, f) + ca.dot(mu, h), sw)[0]
        else:  # the dynamics' curvature given (its structural zeros kept), the outputs' here
            Hst = ocp.curvature(s, w, lam) + _embed(ca.hessian(ca.dot(mu, h), s)[0], m)
        Hss, Hsw, Hww = Hst[:n, :n], Hst[:n, n:], Hst[n:, n:]
        muT = X.sym("muT", pT)
        HT = ca.hessian(ca.dot(muT, hT), s)[0]
        use_ss, use_sw, use_ww = Hss.nnz() > 0, Hsw.nnz() > 0, Hww.nnz() > 0
        use_T = HT.nnz() > 0
        if not (use_ss or use_sw or use_ww or use_T):
            return ca.MX.zeros(Lm, Lm)
        # only the blocks used: a structurally zero block's densified (n × n per stage) zeros
        # would still be computed and copied at every call
        used = [b for b, u in ((Hss, use_ss), (Hsw, use_sw), (Hww, use_ww)) if u]
        stage = ca.Function("stage_hessian", [s, w, lam, mu],
                            [ca.densify(b) for b in used]).map(L) if used else None
        Q, P = ca.DM(ocp.Q), ca.DM(ocp.P)
        A_k = ca.horzsplit(Am, n)
        J_k = ca.horzsplit(Jm, n)
        # the adjoint of the rollout: λ_L = 2 J_Tᵀ P h_T, λ_k = 2 J_kᵀ Q h_k + A_kᵀ λ_{k+1}
        lams = self._adjoint(A_k, JTm, P, hTm, nu,
                             lambda k: 2 * ca.mtimes(J_k[k].T, ca.mtimes(Q, Hm[:, k])))
        Lam = ca.horzcat(*lams[1:])            # λ_1 .. λ_L: the multiplier of stage k is λ_{k+1}
        Mu = 2 * ca.mtimes(Q, Hm)
        blocks = iter(stage.call([Sm[:, :L], Wm, Lam, Mu]) if used else [])
        Mss_k = ca.horzsplit(next(blocks), n) if use_ss else None
        Msw_k = ca.horzsplit(next(blocks), m) if use_sw else None
        Mww_k = ca.horzsplit(next(blocks), m) if use_ww else None
        MT = None
        if use_T:
            HTf = ca.Function("terminal_hessian", [s, muT], [ca.densify(HT)])
            MT = HTf(Sm[:, L], 2 * ca.mtimes(P, hTm))
        return self._assemble(Gam, Mss_k, Msw_k, Mww_k, MT)

    def _assemble(self, Gam, Mss_k, Msw_k, Mww_k, MT) -> ca.MX:
        """½(X + Xᵀ), X = Σ_k D_kᵀ [M_ss,k M_sw,k; · M_ww,k] D_k + Γ_Lᵀ M_T Γ_L (Lm × Lm).

        ``Gam`` [Γ_0, ..., Γ_L], Γ_k (n, k·m) the non-zero block of ∂s_k/∂W; the M lists the
        stage blocks (None: structurally zero, skipped). The cross terms Γ_kᵀ M_sw,k fill
        column block k above the diagonal block. (Products as Γ_kᵀ M and A_kᵀ λ, not as the
        row products Mᵀ Γ_k, λᵀ A_k: the same sums bit for bit, but a product with a single row
        does not vectorise in the compiled kernel and took several times longer.)
        """
        m, L = self.ocp.n_input, self.ocp.horizon
        Lm = L * m
        out = ca.MX.zeros(Lm, Lm)
        if Mss_k is not None:
            for k in range(1, L):
                Gk = Gam[k]
                blk = ca.mtimes(Gk.T, ca.mtimes(Mss_k[k], Gk))
                out = out + ca.diagcat(blk, ca.MX((L - k) * m, (L - k) * m))
        if Msw_k is not None:
            cols = [ca.MX(Lm, m)] + [ca.vertcat(ca.mtimes(Gam[k].T, Msw_k[k]), ca.MX((L - k) * m, m))
                                     for k in range(1, L)]
            C = ca.horzcat(*cols)
            out = out + C + C.T
        if Mww_k is not None:
            out = out + ca.diagcat(*Mww_k)
        if MT is not None:
            out = out + ca.mtimes(Gam[L].T, ca.mtimes(MT, Gam[L]))
        return 0.5 * (out + out.T)

    def _adjoint(self, A_k, JTm, P, hTm, nu, stage_term) -> list:
        """The rollout's adjoint λ_1 .. λ_L (index 0 unused): λ_L = 2 J_Tᵀ P h_T, λ_k =
        ``stage_term(k)`` + A_kᵀ λ_{k+1}, plus the state rows' multipliers GJᵀ ν when given."""
        L = self.ocp.horizon
        lam = [None] * (L + 1)
        lam[L] = 2 * ca.mtimes(JTm.T, ca.mtimes(P, hTm))
        GJt = None if nu is None else ca.DM(self.ocp.constraints.GJ.T)
        if GJt is not None:
            lam[L] = lam[L] + ca.mtimes(GJt, nu[:, L - 1])
        for k in range(L - 1, 0, -1):
            lam[k] = stage_term(k) + ca.mtimes(A_k[k].T, lam[k + 1])
            if GJt is not None:
                lam[k] = lam[k] + ca.mtimes(GJt, nu[:, k - 1])
        return lam

    def _general_stage(self, s, w, f, h, hT, Sm, Wm, Am, Bm, Hm, Jm, hTm, JTm, Gam, exact,
                       nu=None):
        """A general stage cost Σ_k ℓ(h(s_k), w_k): its (Hessian, gradient, value) in W (MX).

        Gradient by the adjoint of the rollout, λ_k = J_kᵀ ∇_y ℓ_k + A_kᵀ λ_{k+1} (the terminal
        cost's part is the condensing's). Hessian ``exact``: Σ_k D_kᵀ ∇²_{(s,w)}[ℓ(h(s), w) +
        λ_{k+1}ᵀ f(s, w)] D_k + Γ_Lᵀ ∇²(μ_Tᵀ h_T) Γ_L with the full adjoint (stage and
        terminal) and μ_T = 2 P h_T; otherwise the generalised Gauss–Newton Hessian Σ_k D_kᵀ
        [J_k 0; 0 I]ᵀ ∇²_{(y,w)} ℓ_k [J_k 0; 0 I] D_k (no second derivatives of f and h). Either
        may be indefinite (ℓ need not be convex): :meth:`solve` makes it positive definite.
        ``nu`` (r, L): the state rows' multipliers, in the exact Hessian's adjoint as in
        :meth:`_second_order`.
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        Lm = L * m
        p = h.numel()
        X = type(s)
        ell = ocp.stage_cost
        ys, ws = X.sym("y", p), X.sym("w", m)
        lv = ell(ys, ws)
        yw = ca.vertcat(ys, ws)
        Hyw = ca.hessian(lv, yw)[0]
        grad = ca.Function("stage_cost_gradient", [ys, ws],
                           [lv, ca.gradient(lv, ys), ca.gradient(lv, ws)]).map(L)
        Lv, Gy, Gw = grad(Hm, Wm)
        A_k, B_k, J_k = ca.horzsplit(Am, n), ca.horzsplit(Bm, m), ca.horzsplit(Jm, n)
        P = ca.DM(ocp.P)
        # the stage part of the adjoint (λ^s_L = 0) for the gradient; the full one for the Hessian
        lam_s = [None] * (L + 1)
        lam_s[L] = ca.MX.zeros(n, 1)
        for k in range(L - 1, 0, -1):
            lam_s[k] = ca.mtimes(J_k[k].T, Gy[:, k]) + ca.mtimes(A_k[k].T, lam_s[k + 1])
        g = ca.vertcat(*[Gw[:, k] + ca.mtimes(B_k[k].T, lam_s[k + 1]) for k in range(L)])
        J = ca.sum2(Lv)
        if exact:
            lam = self._adjoint(A_k, JTm, P, hTm, nu, lambda k: ca.mtimes(J_k[k].T, Gy[:, k]))
            lm = X.sym("lam", n)
            sw = ca.vertcat(s, w)
            if ocp.curvature is None:
                Hst = ca.hessian(ell(h, w) + ca.dot(lm, f), sw)[0]
            else:  # as in _second_order
                Hst = ca.hessian(ell(h, w), sw)[0] + ocp.curvature(s, w, lm)
            stage = ca.Function("stage_hessian", [s, w, lm],
                                [ca.densify(Hst[:n, :n]), ca.densify(Hst[:n, n:]),
                                 ca.densify(Hst[n:, n:])]).map(L)
            Mss, Msw, Mww = stage(Sm[:, :L], Wm, ca.horzcat(*lam[1:]))
        else:
            ys2, ws2, Jy = X.sym("y", p), X.sym("w", m), X.sym("J", p, n)
            Hf = ca.Function("stage_ggn", [ys, ws], [Hyw])
            Hk = Hf(ys2, ws2)
            Hyy, Hyw_, Hww = Hk[:p, :p], Hk[:p, p:], Hk[p:, p:]
            stage = ca.Function("stage_ggn_blocks", [ys2, ws2, Jy],
                                [ca.densify(ca.mtimes(Jy.T, ca.mtimes(Hyy, Jy))),
                                 ca.densify(ca.mtimes(Jy.T, Hyw_)), ca.densify(Hww)]).map(L)
            Mss, Msw, Mww = stage(Hm, Wm, Jm)
        Mss_k, Msw_k, Mww_k = ca.horzsplit(Mss, n), ca.horzsplit(Msw, m), ca.horzsplit(Mww, m)
        MT = None
        if exact:
            muT = X.sym("muT", hT.numel())
            HT = ca.hessian(ca.dot(muT, hT), s)[0]
            if HT.nnz() > 0:
                HTf = ca.Function("terminal_hessian", [s, muT], [ca.densify(HT)])
                MT = HTf(Sm[:, L], 2 * ca.mtimes(P, hTm))
        return self._assemble(Gam, Mss_k, Msw_k, Mww_k, MT), g, J

    # ------------------------------------------------------------------ solve
    @staticmethod
    def _convexify(H: np.ndarray, g: np.ndarray, lo: np.ndarray, hi: np.ndarray,
                   rows: Optional[np.ndarray] = None) -> tuple[np.ndarray, bool]:
        """H itself when positive definite (Cholesky), else a positive definite modification.

        The inputs that a bound holds (at it, the gradient pushing outward: lo, hi are the
        step's bounds W_lo − W, W_hi − W) keep a diagonal curvature and stay at the bound; the
        Hessian of the others has its eigenvalues reflected and floored, max(|λ|, δ). Reflecting
        every eigenvalue instead keeps the steps into a bound short (the reflected negative
        curvature), and clipping them to δ sends free directions to the bounds; both took
        several times more steps on the lifted pendulum models.

        ``rows`` (a, L·m): the state rows the last step held active. At a constrained minimum
        the Hessian of the Lagrangian is positive definite only on their null space, and
        reflecting its eigenvalues also bends the curvature along the rows (the iteration then
        converged only linearly); so the free block first gets ρ A_fᵀA_f, the rows' own
        directions (ρ = 1, 10², 10⁴, 10⁶ relative to the diagonal), which leaves the step along
        them unchanged once the rows hold (A δW → 0); reflection only if none is enough.
        """
        try:
            np.linalg.cholesky(H)
            return H, False
        except np.linalg.LinAlgError:
            pass
        bind = ((lo >= -1e-12) & (g > 0)) | ((hi <= 1e-12) & (g < 0))
        free = ~bind
        Hm = np.zeros_like(H)
        d = np.abs(np.diag(H))
        Hm[bind, bind] = np.maximum(d[bind], 1e-8 * max(1.0, float(d.max(initial=0.0))))
        if free.any() and rows is not None:
            Hf = H[np.ix_(free, free)]
            Af = rows[:, free]
            AtA = Af.T @ Af
            scale = max(1.0, float(np.abs(np.diag(Hf)).max())) / max(1e-300, float(np.diag(AtA).max(initial=0.0)))
            for rho in (1.0, 1e2, 1e4, 1e6):
                Ht = Hf + rho * scale * AtA
                try:
                    np.linalg.cholesky(Ht)
                except np.linalg.LinAlgError:
                    continue
                Hm[np.ix_(free, free)] = Ht
                return Hm, True
        if free.any():  # (no bound holds: the whole Hessian as a view, no fancy-index copy)
            block = np.s_[:, :] if free.all() else np.ix_(free, free)
            lam, V = np.linalg.eigh(H[block])
            floor = 1e-8 * max(1.0, float(np.abs(lam).max()))
            Hm[block] = (V * np.maximum(np.abs(lam), floor)) @ V.T
        return Hm, True

    @staticmethod
    def _round_off_converged(kkt: float, kkt_tol: float, g: np.ndarray, H: np.ndarray,
                             dW: np.ndarray, M: float, dpen: float, rho: float, soft: float
                             ) -> bool:
        """A step the line search rejected only because J cannot resolve it: converged.

        Near a minimum the full step can be a little above ``tol`` while the decrease it
        promises is below the round-off of the cost (the SQP then ended as "no descent" at a
        converged iterate). It counts as converged when the iterate's KKT residual (the scaled
        projected gradient, as reported) is at most ``kkt_tol``, the decrease the step's QP
        model predicts, −(gᵀδW + ½ δWᵀHδW) (plus the state rows' linearised penalty change),
        is at most ``_ROUND_OFF`` · (1 + |M|), and every trial's merit was within that of M
        (the caller checks the trials).
        """
        pred = -(float(g @ dW) + 0.5 * float(dW @ (H @ dW)))
        if soft:
            pred -= rho * dpen / soft
        return kkt <= kkt_tol and pred <= _ROUND_OFF * (1 + abs(M))

    def _violation(self, S: np.ndarray) -> float:
        """Σ_j of each state row's largest violation by the rollout S (buffer of (n, L+1))."""
        ocp = self.ocp
        return float(ocp.constraints.violation(S.reshape(ocp.horizon + 1, ocp.n_state)).sum())

    def _filter_accepts(self, merit: float, th: float, merit_t: float, th_t: float,
                        decrease: float) -> bool:
        """A trial point the exact-penalty merit rejects, accepted as in a filter line search.

        With the penalty weight far above the objective's scale, a full SQP step that bends
        the rows by round-off-sized amounts (the rows are linearised) fails Armijo's test on
        the nonsmooth merit and the steps shrink to nothing (the Maratos effect, seen on the
        DKRC pendulum under a speed bound: α stuck near its floor for many samples). So a trial is also taken
        when the objective J = merit − soft·θ decreases by Armijo's amount (``decrease``:
        armijo · α · gᵀδW) while the violation θ stays within max(θ, 1e-6) · (1 + 1e-3), or
        when the violation falls by a thousandth without J rising more than the penalty saved.
        """
        soft = self.ocp.constraints.soft or 0.0
        J, Jt = merit - soft * th, merit_t - soft * th_t
        small = max(th, 1e-6) * (1 + 1e-3)
        if th_t <= small and Jt <= J + min(decrease, 0.0):
            return True
        return th > 1e-6 and th_t <= (1 - 1e-3) * th and Jt - J <= soft * (th - th_t)

    def _active_rows(self, Gam: np.ndarray, nu: np.ndarray) -> np.ndarray:
        """The state rows A (a, L·m) in δW that the last step QP held active (ν > 0)."""
        ocp = self.ocp
        con, n, L = ocp.constraints, ocp.n_state, ocp.horizon
        r = con.n_rows
        G = Gam.reshape(-1, (L + 1) * n).T  # ((L+1) n, L·m), from CasADi's column-major buffer
        return np.stack([con.GJ[i % r] @ G[(i // r + 1) * n:(i // r + 2) * n]
                         for i in np.flatnonzero(nu > 0)])

    def solve(self, s0: Any, W_guess: Any = None, max_iterations: int = 50, tol: float = 1e-6,
              armijo: float = 1e-4, min_step: float = 1.0 / 1024, reference: Any = None,
              accept_unconverged: bool = False) -> OCPSolution:
        """Iterate SQP steps from W_guess (L, m) until the full step ‖δW‖∞ ≤ ``tol`` (or the
        cost cannot resolve the step at a KKT residual within ``kkt_tol``: see the module).

        Parameters
        ----------
        s0 : array_like, (n,)
        W_guess : array_like, (L, m), optional
            The warm start (projected onto the bounds); zeros when None.
        max_iterations : int
            Most QP steps; reaching it unconverged is a failure.
        tol : float
            Convergence: the last full QP step, in input units.
        armijo, min_step : float
            The line search: α = 1, ½, ¼, ... ≥ ``min_step`` until
            J(W + αδW) ≤ J(W) + ``armijo`` · α · gᵀδW.
        reference : StageReference, optional
            Required exactly when the problem has ``reference=True``.
        accept_unconverged : bool
            Reaching ``max_iterations`` with every step accepted is a success (a real-time
            iteration: a fixed number of SQP steps per sample), not a failure.

        Returns
        -------
        OCPSolution
            W (L, m) the last iterate and S its rollout, ``cost`` = J(W), ``iterations`` the QP
            steps taken, ``kkt_residual`` the scaled projected gradient of J at the last
            linearisation point (:func:`~koopctl.controllers.box_qp_residual` of the step's QP
            at δW = 0, with the identity for H). ``success`` True only when converged.
            ``extra`` holds ``step_norm`` (the last full step), ``convexified`` (steps whose
            exact Hessian was not positive definite) and ``alpha`` (the last step length).
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        s0 = as_1d(s0, "s0", n)
        max_iterations = check_positive_int(max_iterations, "max_iterations")
        W = np.clip(_input_guess(W_guess, ocp), *self.input_box).ravel(order="C")
        refs = ocp.reference_args(reference)
        Lm = self._Lm
        constrained = ocp.constraints is not None
        t0 = time.perf_counter()
        ok, status, kkt, step, alpha, n_conv, it = False, "", float("nan"), float("inf"), 1.0, 0, 0
        S = J = None
        nu = np.zeros(0 if not constrained else ocp.constraints.n_rows * L)
        for it in range(1, max_iterations + 1):
            data = self._data(s0, W, *refs, nu) if constrained else self._data(s0, W, *refs)
            S_, H_, g_, J_ = data[:4]
            S, J, g = S_.copy(), float(J_[0]), g_.copy()
            H = H_.reshape(Lm, Lm)
            if not (np.isfinite(J) and np.all(np.isfinite(H)) and np.all(np.isfinite(g))):
                status = "non-finite rollout, gradient or Hessian"
                break
            lo, hi = self.lbx - W, self.ubx - W
            kkt = _projected_gradient(g, lo, hi)
            if self.hessian == "exact" or ocp.stage_cost is not None:
                rows = self._active_rows(data[4], nu) if constrained and np.any(nu > 0) else None
                H, conv = self._convexify(H, g, lo, hi, rows)
                n_conv += conv
            dpen = 0.0
            if constrained:
                dW_, r_, dp_, nu_ = self._qp(H, g, lo, hi, S_, data[4])
                dW, resid, dpen, nu = dW_.copy(), float(r_[0]), float(dp_[0]), nu_.copy()
            else:
                dW = self._qp(H, g, lo, hi)[0].copy()
                resid = box_qp_residual(H, g, dW, lo, hi)
            qp_ok, qp_status = _certify(self._qp.stats(), resid, self.kkt_tol,
                                        bool(np.all(np.isfinite(dW))))
            if not qp_ok:
                status = f"QP step {it} failed: {qp_status}"
                break
            step = float(np.abs(dW).max(initial=0.0))
            if step <= tol:
                W = np.minimum(np.maximum(W + dW, self.lbx), self.ubx)
                St, Jt = self._objective(s0, W, *refs)
                S, J = St.copy(), float(Jt[0])
                ok, status, alpha = True, f"converged (step {step:.1e} ≤ tol {tol:g})", 1.0
                break
            alpha = 1.0
            th = self._violation(S) if constrained else 0.0
            # with state rows: Armijo on the merit J + ρ Σ violation (J and the objective carry
            # soft · Σ violation, replaced by ρ's; ρ from the step's multipliers)
            soft = (ocp.constraints.soft or 0.0) if constrained else 0.0
            rho = merit_weight(ocp.constraints.soft, nu.reshape(L, -1).sum(axis=0)) if constrained else 0.0
            slope = float(g @ dW) + (rho * dpen / soft if soft else 0.0)
            M = J - (soft - rho) * th
            flat = True   # every trial's merit within round-off of M (see _round_off_converged)
            while True:
                Wt = np.minimum(np.maximum(W + alpha * dW, self.lbx), self.ubx)
                St, Jt = self._objective(s0, Wt, *refs)
                Jt = float(Jt[0])
                Mt = Jt - (soft - rho) * self._violation(St) if constrained else Jt
                flat = flat and bool(abs(Mt - M) <= _ROUND_OFF * (1 + abs(M)))
                if np.isfinite(Mt) and Mt <= M + armijo * alpha * min(slope, 0.0) + 1e-12 * (1 + abs(M)):
                    break
                if constrained and np.isfinite(Jt) and self._filter_accepts(
                        J, th, Jt, self._violation(St), armijo * alpha * float(g @ dW)):
                    break
                alpha *= 0.5
                if alpha < min_step:
                    break
            if alpha < min_step:
                if flat and self._round_off_converged(kkt, self.kkt_tol, g, H, dW, M, dpen, rho,
                                                          soft):
                    ok, alpha = True, 0.0
                    status = (f"converged (step {step:.1e}: the merit changes only by round-off "
                              f"along it)")
                else:
                    status = f"no descent along the QP step {it} (α < {min_step:g}, step {step:.1e})"
                break
            W, S, J = Wt, St.copy(), Jt
        else:
            status = (f"iteration limit: {max_iterations} SQP steps, last step {step:.1e} > "
                      f"tol {tol:g}")
            if accept_unconverged:
                ok, status = True, f"{max_iterations} SQP steps (real-time iteration; last step {step:.1e})"
        elapsed = time.perf_counter() - t0
        if S is None:
            S = self._objective(s0, W, *refs)[0].copy()
        return OCPSolution(W=W.reshape(L, m).copy(), S=S.reshape(L + 1, n).copy(),
                           cost=float("nan") if J is None else J, success=ok, status=status,
                           iterations=it, solve_time=elapsed, kkt_residual=kkt,
                           slack=_slack(ocp, S.reshape(L + 1, n)),
                           extra={"step_norm": step, "convexified": n_conv, "alpha": alpha})

    # ------------------------------------------------------------------ protocol
    def sample_functions(self) -> dict[str, ca.Function]:
        """The CasADi Functions a solve calls, by role (``"data"``, ``"objective"``, ``"qp"``):
        what ``compile=True`` compiles (see :mod:`koopctl.controllers.protocol`)."""
        return {"data": self.function, "objective": self.objective, "qp": self.qp}

    def use_compiled(self, calls: dict[str, Any]) -> None:
        """Call these (compiled twins of :meth:`sample_functions`, by role) instead."""
        use_calls(self, calls, {"data": "_data", "objective": "_objective", "qp": "_qp"})
