"""The linear time-varying QP of input-affine dynamics along a state schedule (bilinear models)."""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Optional, Union

import casadi as ca
import numpy as np

from ..._validation import ShapeError, as_1d
from .condensed_qp import _propagation, _warn_conditioning
from .qp import (_COND_PRESTABILISE, _Buffered, _box_residual_mx, _certify, _condition,
                 _prestabilised_answer_mx, _stat_iterations, block_diagonal, use_calls)
from ..constraints import augment_qp, qp_residual
from .solution import REFERENCE_NAMES, OCPSolution, _InputBox, _input_guess, _refuse_stage_cost, _slack

if TYPE_CHECKING:  # hints only: a transcription never imports the problem at run time
    from .problem import OptimalControlProblem


def _markov_rows(blocks: list, Bk: ca.MX, m: int) -> ca.MX:
    """The block lower-triangular matrix of rows M_q B_j at block (k, j) for j < k, q = k − 1 − j
    (k = 1 .. K, K = len(blocks)), picked out of the one product [M_0; ..; M_{K−1}] Bk, Bk the
    (n, L m) schedule's input matrices side by side; the blocks j ≥ k are zeros."""
    K, p = len(blocks), blocks[0].shape[0]
    Lm = Bk.shape[1]
    MB = ca.mtimes(ca.DM(np.vstack(blocks)), Bk)                # K p × L m
    rows = K * p
    idx = np.full((rows, Lm), rows * Lm, dtype=np.int64)        # default: an appended zero
    for k in range(1, K + 1):
        for j in range(k):
            q = k - 1 - j
            for r in range(p):
                for cc in range(m):
                    # column-major position of MB[q p + r, j m + cc]
                    idx[(k - 1) * p + r, j * m + cc] = (j * m + cc) * rows + q * p + r
    flat = ca.vertcat(ca.vec(MB), ca.MX.zeros(1, 1))
    return ca.reshape(flat[idx.ravel(order="F").tolist()], rows, Lm)


class ScheduledQP(_InputBox):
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

    **Pre-stabilisation** (``prestabilise``), the exact change of variables of
    :class:`CondensedQP`: the condensed Hessian grows like ρ(A)^{2L}, and for a drift with
    unstable modes (a lift of an unstable system) it is not positive definite in double
    precision at L = 30, so every solve fails. With ``"auto"`` (default), when the Hessian
    along the goal schedule (B_k = ∂f/∂w at s = 0) is conditioned above
    :data:`~koopctl.controllers.ocp.CONDITION_LIMIT`, each call substitutes w_k = −K_k s_k + ν_k
    and solves for ν, with the box on w a lower triangular linear constraint on ν (the same
    problem). The gains K_k are those of the Riccati recursion of the call's own time-varying
    (A, B_k) and cost, from the terminal weight backwards: in ν the unconstrained problem
    decouples over the stages, so its Hessian is block diagonal (2(R + B_kᵀP_{k+1}B_k)) and
    the prediction's growth leaves it. One fixed gain, as in :class:`CondensedQP`, does not
    do here: B_k moves with the schedule, a DARE gain of weakly reachable modes is large, and
    A − B_k K was unstable off the goal (on InvertedPendulum-v5 Polynomial(2) bilinear fits
    every solve failed with it). It is used when it lowers the goal schedule's condition
    number at least 100-fold; otherwise, or with ``prestabilise=False``, a
    :class:`~koopctl.ConditioningWarning` names the longest well-conditioned horizon. A
    pre-stabilised call costs a Riccati recursion of the lifted width more (O(L n³)).

    State rows (``ocp.constraints``) are general constraints of the same QP, their blocks
    GJ A^(k−1−j) B_j picked out of one product with the schedule's input matrices, with one
    slack per row, certified by :func:`~koopctl.controllers.constraints.qp_residual`.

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
    prestabilise : {"auto", True, False}
        Pre-stabilise (see above) when the goal schedule's Hessian is ill-conditioned
        (``"auto"``), always (True) or never (False).
    variable_bounds : bool
        Take the input box as two more inputs ``lbw``, ``ubw`` (m, 1) of the built Functions so
        that :meth:`set_bounds` moves it between solves (an offset-free MPC moves it by
        its disturbance estimate); default False: the problem's bounds built in, as before.

    Attributes
    ----------
    function : casadi.Function
        ``scheduled_qp(s0, S_schedule, W_guess) -> (W, S, cost, kkt_residual)`` with s0 (n, 1),
        S_schedule (n, L) the schedule s̄_0 .. s̄_{L−1}, W_guess and W (m, L), S (n, L+1) the
        predicted states of the time-varying model, cost the objective.
    condition_number : float
        Of the Hessian (in ν when pre-stabilised) along the goal schedule.
    prestabilised : bool
        Whether the calls solve the pre-stabilised QP.

    Raises
    ------
    ValueError
        f(s, 0) is not affine in s, f is not affine in w, a cost output is not affine, or the
        problem has state bounds.
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "daqp",
                 solver_options: Optional[dict[str, Any]] = None, kkt_tol: float = 1e-6,
                 variable_bounds: bool = False, prestabilise: Union[str, bool] = "auto") -> None:
        if prestabilise not in ("auto", True, False):
            raise ValueError(f"prestabilise must be 'auto', True or False, got {prestabilise!r}")
        _refuse_stage_cost(ocp, "scheduled_qp")
        s, w, f = ocp.stage_expression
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
                                                       ca.jacobian(hT, s), hT, Bs])
        A, f0, Jh, h0, JT, hT0, B0 = (np.array(v) for v in consts(zero_n))
        f0, h0, hT0 = f0.ravel(), h0.ravel(), hT0.ravel()
        Q, R, P = ocp.Q, ocp.R, ocp.P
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
            Y = _markov_rows([Jh @ Apow[q] for q in range(L - 1)], Bk, m)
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
        refs = ocp.reference_symbols(ca.MX)
        if refs:  # the cost on y − ȳ and w − w̄
            Yr, Wr, yTr = refs
            y0 = y0 - Yr[:, 0]
            if L > 1:
                y_free = y_free - ca.vec(Yr[:, 1:])
            yT_free = yT_free - yTr
        Qb = block_diagonal(Q, L - 1)
        QY = ca.mtimes(Qb, Y)
        PYT = ca.mtimes(ca.DM(P), YT)
        H = 2 * (ca.mtimes(Y.T, QY) + ca.mtimes(YT.T, PYT)) + ca.DM(2 * np.kron(np.eye(L), R))
        H = 0.5 * (H + H.T)
        g = 2 * (ca.mtimes(QY.T, y_free) + ca.mtimes(PYT.T, yT_free))
        const = ca.bilin(ca.DM(Q), y0, y0) + ca.bilin(Qb, y_free, y_free) + ca.bilin(ca.DM(P), yT_free, yT_free)
        if refs:
            Rb = ca.DM(np.kron(np.eye(L), R))
            g = g - 2 * ca.mtimes(Rb, ca.vec(Wr))
            const = const + ca.bilin(Rb, ca.vec(Wr), ca.vec(Wr))
        data = ca.Function("scheduled_qp_data", [s0, Sb] + refs, [H, g, const, Bk])
        self._data = data
        # the Hessian along the goal schedule (B_k = ∂f/∂w at s = 0): the conditioning check of
        # CondensedQP (this QP is condensed anew every sample)
        goal = (zero_n, np.zeros((n, L)))
        zero_refs = [np.zeros(r.shape) for r in refs]
        self.condition_number = _condition(np.array(data(*goal, *zero_refs)[0]))
        self.prestabilised = False
        pre = None
        if prestabilise is True and refs:
            raise ValueError("scheduled_qp(prestabilise=True) takes no references yet (the problem "
                             "has reference=True); use prestabilise='auto' or False")
        if ocp.constraints is None and not refs and (prestabilise is True or (
                prestabilise == "auto" and not self.condition_number <= _COND_PRESTABILISE)):
            pre = self._riccati_data(A, f0, Jh, h0, JT, hT0, Bfun)
            cond = _condition(np.array(pre(*goal)[0]))
            if prestabilise is True or cond < 1e-2 * self.condition_number:
                self.prestabilised, self.condition_number = True, cond
            else:
                pre = None
        self._pre_data = pre

        self._init_input_box(ocp, variable_bounds)
        s0m = ca.MX.sym("s0", n)
        Sm = ca.MX.sym("S_schedule", n, L)
        Wg = ca.MX.sym("W_guess", m, L)
        refs_m = ocp.reference_symbols(ca.MX)
        box_in, lb, ub = self._box_inputs()
        if ocp.constraints is not None:  # the rows in the same QP (not pre-stabilised)
            Hm, gm, cm, Bm = data(s0m, Sm, *refs_m)
            wv, resid = self._constrained(s0m, Hm, gm, Bm, Wg, Apow, c, solver, solver_options,
                                          lb, ub)
            cost = 0.5 * ca.bilin(Hm, wv, wv) + ca.dot(gm, wv) + cm
        elif pre is None:
            self._qp = ocp.conic(solver, solver_options, ca.Sparsity.dense(Lm, Lm))
            Hm, gm, cm, Bm = data(s0m, Sm, *refs_m)
            sol = self._qp(h=Hm, g=gm, lbx=lb, ubx=ub, x0=ca.vec(Wg))
            wv = sol["x"]
            resid = _box_residual_mx(wv, Hm, gm, lb, ub)
            cost = 0.5 * ca.bilin(Hm, wv, wv) + ca.dot(gm, wv) + cm
        else:
            dense = ca.Sparsity.dense(Lm, Lm)
            self._qp = ocp.conic(solver, solver_options, dense, dense)
            Hm, gm, Mm, offm, Bm = pre(s0m, Sm)
            wv, resid = _prestabilised_answer_mx(self._qp, Hm, gm, Mm, offm, lb, ub)
            cost = 0  # the objective of the rollout below (its quadratic form in w cancels)
        # the time-varying model's prediction of the planned inputs
        sk, S_cols = s0m, [s0m]
        Wm = ca.reshape(wv, m, L)
        for k in range(L):
            if pre is not None:
                y = ca.mtimes(ca.DM(Jh), sk) + ca.DM(h0)
                cost += ca.bilin(ca.DM(Q), y, y) + ca.bilin(ca.DM(R), Wm[:, k], Wm[:, k])
            sk = ca.mtimes(ca.DM(A), sk) + ca.mtimes(Bm[:, k * m:(k + 1) * m], Wm[:, k]) + ca.DM(f0)
            S_cols.append(sk)
        if pre is not None:
            yT = ca.mtimes(ca.DM(JT), sk) + ca.DM(hT0)
            cost += ca.bilin(ca.DM(P), yT, yT)
        self.function = ca.Function(
            "scheduled_qp", [s0m, Sm, Wg] + refs_m + box_in, [Wm, ca.horzcat(*S_cols), cost, resid],
            ["s0", "S_schedule", "W_guess"] + REFERENCE_NAMES[:len(refs_m)] + [b.name() for b in box_in],
            ["W", "S", "cost", "kkt_residual"])
        self._call = _Buffered(self.function)
        if not self.condition_number <= _COND_PRESTABILISE:
            Gam = _propagation(A, B0, f0, L)[1]  # the goal schedule's condensing
            _warn_conditioning("the scheduled QP's Hessian at the goal", self.condition_number,
                               A, Jh, JT, Q, R, P, Gam, prestabilise,
                               "by the Riccati gains along the schedule", stacklevel=6)

    def _riccati_data(self, A, f0, Jh, h0, JT, hT0, Bfun) -> ca.Function:
        """``(s0, S_schedule) -> (H_ν, g_ν, M, off, B_k)``: the QP in ν with w = M ν + off,
        w_k = −K_k s_k + ν_k, K_k from the Riccati recursion of (A, B_k) and the cost."""
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        Q, R, P = ocp.Q, ocp.R, ocp.P
        Lm = L * m
        s0 = ca.MX.sym("s0", n)
        Sb = ca.MX.sym("S_schedule", n, L)
        Bk = Bfun(Sb)
        Ad, Rd = ca.DM(A), ca.DM(R)
        Bj = [Bk[:, k * m:(k + 1) * m] for k in range(L)]
        # backwards: P_L = JTᵀ P JT, K_k = (R + B_kᵀP_{k+1}B_k)⁻¹ B_kᵀP_{k+1}A, P_k in Joseph form
        Qx = ca.DM(Jh.T @ Q @ Jh)
        Pk = ca.DM(JT.T @ P @ JT)
        K = [None] * L
        for k in reversed(range(L)):
            PB = ca.mtimes(Pk, Bj[k])
            K[k] = ca.solve(Rd + ca.mtimes(Bj[k].T, PB), ca.mtimes(PB.T, Ad))
            Acl = Ad - ca.mtimes(Bj[k], K[k])
            Pk = Qx + ca.mtimes([K[k].T, Rd, K[k]]) + ca.mtimes([Acl.T, Pk, Acl])
            Pk = 0.5 * (Pk + Pk.T)
        # forwards: s_k = x_k + Γ_k ν (x_k the response to s0 at ν = 0), w_k = M_k ν + off_k
        x, Gam = s0, ca.MX(n, Lm)
        M, off = [], []
        H, g = ca.MX(Lm, Lm), ca.MX(Lm, 1)
        for k in range(L):
            E = ca.DM.zeros(m, Lm)
            E[:, k * m:(k + 1) * m] = np.eye(m)
            M.append(E - ca.mtimes(K[k], Gam))
            off.append(-ca.mtimes(K[k], x))
            Acl = Ad - ca.mtimes(Bj[k], K[k])
            Gam = ca.mtimes(Acl, Gam) + ca.mtimes(Bj[k], E)
            x = ca.mtimes(Acl, x) + ca.DM(f0)
            J, y0, W = (Jh, h0, Q) if k + 1 < L else (JT, hT0, P)
            JG = ca.mtimes(ca.DM(J), Gam)
            WJG = ca.mtimes(ca.DM(W), JG)
            H = H + 2 * ca.mtimes(JG.T, WJG)
            g = g + 2 * ca.mtimes(WJG.T, ca.mtimes(ca.DM(J), x) + ca.DM(y0))
        Mv, offv = ca.vertcat(*M), ca.vertcat(*off)
        RM = ca.mtimes(ca.DM(np.kron(np.eye(L), R)), Mv)
        H = H + 2 * ca.mtimes(Mv.T, RM)
        g = g + 2 * ca.mtimes(RM.T, offv)
        return ca.Function("scheduled_qp_riccati_data", [s0, Sb], [0.5 * (H + H.T), g, Mv, offv, Bk])

    def _constrained(self, s0m, Hm, gm, Bm, Wg, Apow, c, solver, solver_options, lb, ub):
        """The QP with the state rows GJ s_k ≤ h0 (k = 1..L) and their slacks: (w, residual) MX.

        The rows in W are the Markov blocks GJ A^(k−1−j) B_j of the schedule's input matrices,
        picked out of one product as for the cost outputs; the answer is certified by
        :func:`~koopctl.controllers.constraints.qp_residual`.
        """
        ocp = self.ocp
        con = ocp.constraints
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        Lm = L * m
        Ar = _markov_rows([con.GJ @ Apow[q] for q in range(L)], Bm, m)
        Fc = np.vstack([con.GJ @ Apow[k] for k in range(1, L + 1)])
        fc = np.concatenate([con.GJ @ c[k] for k in range(1, L + 1)])
        b = ca.DM(np.tile(con.h0, L) - fc) - ca.mtimes(ca.DM(Fc), s0m)
        aug = augment_qp(con, Hm, gm, Ar, b, L)
        self._qp = ocp.conic(solver, solver_options, aug["h"].sparsity(), aug["a"].sparsity())
        lbx = ca.vertcat(lb, ca.DM(aug["lbe"]))
        ubx = ca.vertcat(ub, ca.DM(aug["ube"]))
        sol = self._qp(h=aug["h"], g=aug["g"], a=aug["a"], lba=aug["lba"], uba=aug["uba"],
                       lbx=lbx, ubx=ubx, x0=ca.vertcat(ca.vec(Wg), ca.DM.zeros(aug["ns"])))
        x = sol["x"]
        resid = qp_residual(x, aug["h"], aug["g"], aug["a"], aug["lba"], aug["uba"], lbx, ubx,
                            sol["lam_a"], sol["lam_x"], Lm)
        return x[:Lm], resid

    def solve(self, s0: Any, S_schedule: Any, W_guess: Any = None, reference: Any = None
              ) -> OCPSolution:
        """Solve from s0 (n,) with input matrices at the schedule S_schedule (L, n), rows s̄_0 .. s̄_{L−1}.

        ``reference`` (a :class:`~koopctl.controllers.reference.StageReference`) is required
        exactly when the problem has ``reference=True``.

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
        refs = ocp.reference_args(reference)
        t0 = time.perf_counter()
        W, S, cost, r = self._call(s0, Sb, Wg, *refs, *self._box_args())
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        resid = float(r[0])
        ok, status = _certify(stats, resid, self.kkt_tol, bool(np.all(np.isfinite(S))))
        W = W.reshape(L, m).copy()
        if ok:
            W = np.clip(W, *self.input_box)
        S = S.reshape(L + 1, n).copy()
        return OCPSolution(W=W, S=S, cost=float(cost[0]), success=ok,
                           status=status, iterations=_stat_iterations(stats), solve_time=elapsed,
                           kkt_residual=resid, slack=_slack(ocp, S))

    # ------------------------------------------------------------------ protocol
    def sample_functions(self) -> dict[str, ca.Function]:
        """The CasADi Functions a solve calls, by role (``"qp"``): what ``compile=True``
        compiles (see :mod:`koopctl.controllers.protocol`)."""
        return {"qp": self.function}

    def use_compiled(self, calls: dict[str, Any]) -> None:
        """Call these (compiled twins of :meth:`sample_functions`, by role) instead."""
        use_calls(self, calls, {"qp": "_call"})
