"""The real-time iteration: one Gauss–Newton SQP step per sample on the linearised condensed QP."""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Optional

import casadi as ca
import numpy as np

from ..._validation import ShapeError, as_1d
from .qp import (_Buffered, _certify, _constrained_step, _stat_iterations, box_qp_residual,
                 gamma_blocks_times, use_calls)
from .solution import REFERENCE_NAMES, OCPSolution, _InputBox, _refuse_stage_cost, _slack

if TYPE_CHECKING:  # hints only: a transcription never imports the problem at run time
    from .problem import OptimalControlProblem


class RealTimeIteration(_InputBox):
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

    State rows (``ocp.constraints``) are linearised with the states, GJ(s̄_k + δs_k) − ε ≤ h0,
    general constraints of the same step QP with one slack per row; the Function then has four
    more outputs, ``kkt_residual`` (:func:`~koopctl.controllers.constraints.qp_residual`),
    ``penalty_change`` (the step's change of soft · Σ slack), ``merit_weight`` (ρ of
    :func:`~koopctl.controllers.constraints.merit_weight`, from the step's multipliers) and
    ``violation_lin`` (Σ_j row j's largest violation at the plan). ``cost`` and ``objective``
    are the exact-penalty J + soft · Σ_j (row j's largest violation); the line search is
    Armijo's on the merit J + ρ · Σ_j (the same).

    Parameters
    ----------
    ocp : OptimalControlProblem
    solver : str
        A CasADi QP plugin.
    solver_options : dict, optional
    kkt_tol : float
        Largest accepted :func:`box_qp_residual` of the QP step.
    shooting : {"single", "multiple"}
    variable_bounds : bool
        Take the input box as two more inputs ``lbw``, ``ubw`` (m, 1) of the built Functions so
        that :meth:`set_bounds` moves it between solves (an offset-free MPC moves it by
        its disturbance estimate); default False: the problem's bounds built in, as before.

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
                 shooting: str = "single", variable_bounds: bool = False) -> None:
        if shooting not in ("single", "multiple"):
            raise ValueError(f"shooting must be 'single' or 'multiple', got {shooting!r}")
        _refuse_stage_cost(ocp, "real_time_iteration")
        self.ocp = ocp
        self.solver = solver
        self.kkt_tol = float(kkt_tol)
        self.shooting = shooting
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        # without state rows only Γ δW is needed: Γ as its blocks (the same numbers, no
        # interleaved copy of the block lower triangular matrix)
        gamma = "matrix" if ocp.constraints is not None else "blocks"
        data = ocp.rti_data_function(shooting, gamma=gamma)
        self._data = data
        self._init_input_box(ocp, variable_bounds)

        s0m = ca.MX.sym("s0", n)
        Sm = ca.MX.sym("S_lin", n, L + 1)
        Wm = ca.MX.sym("W_lin", m, L)
        box_in, lb, ub = self._box_inputs()
        ins = [s0m, Wm] if shooting == "single" else [s0m, Sm, Wm]
        refs = ocp.reference_symbols(ca.MX)
        ins = ins + refs
        Sl, Hm, gm, Gm, cm, J0m = data(*ins)
        ins = ins + box_in
        wv = ca.vec(Wm)
        extra_out, extra_names = [], []
        if ocp.constraints is None:
            self._qp = ocp.conic(solver, solver_options, ca.Sparsity.dense(L * m, L * m))
            sol = self._qp(h=Hm, g=gm, lbx=lb - wv, ubx=ub - wv, x0=ca.DM.zeros(L * m))
            dW = sol["x"]
            cost_model = J0m + 0.5 * ca.bilin(Hm, dW, dW) + ca.dot(gm, dW)
        else:
            step = _constrained_step(
                ocp, Hm, gm, Gm, ca.vec(Sl) + cm, lb - wv, ub - wv, Sl,
                lambda h_sp, a_sp: ocp.conic(solver, solver_options, h_sp, a_sp))
            self._qp, dW, resid = step["qp"], step["dW"], step["resid"]
            pen_qp, pen_lin = step["pen_qp"], step["pen_lin"]
            cost_model = J0m + 0.5 * ca.bilin(Hm, dW, dW) + ca.dot(gm, dW) + pen_qp
            J0m = J0m + pen_lin  # the merit J + penalty at the linearisation plan
            v_lin = pen_lin / ocp.constraints.soft if ocp.constraints.soft else ca.MX(0)
            extra_out = [resid, pen_qp - pen_lin, step["rho"], v_lin]
            extra_names = ["kkt_residual", "penalty_change", "merit_weight", "violation_lin"]
        dS = cm + (ca.mtimes(Gm, dW) if gamma == "matrix" else gamma_blocks_times(Gm, dW, n, m, L))
        S_new = Sl + ca.reshape(dS, n, L + 1)
        W_new = Wm + ca.reshape(dW, m, L)
        self.function = ca.Function(
            "rti", ins, [S_new, W_new, Hm, gm, dW, cost_model, J0m] + extra_out,
            [x.name() for x in ins], ["S", "W", "H", "g", "dW", "cost_model", "cost_lin"]
            + extra_names,
        )
        self._call = _Buffered(self.function)
        self._Lm = L * m
        # the exact single-shooting objective, for the line search: (s0, W) -> (S, J) (with
        # state rows: the merit J + soft · Σ_j max violation)
        Sroll = ca.horzcat(s0m, ocp.dynamics.mapaccum(L)(s0m, Wm))
        Jroll = ocp.stage_costs()(Sroll, Wm, *refs)
        if ocp.constraints is not None:
            Jroll = Jroll + ocp.constraints.penalty(Sroll)
        self.objective = ca.Function("objective", [s0m, Wm] + refs, [Sroll, Jroll],
                                     ["s0", "W"] + REFERENCE_NAMES[:len(refs)], ["S", "cost"])
        self._objective = _Buffered(self.objective)

    def step(self, s0: Any, W_lin: Any, S_lin: Any = None, line_search: bool = False,
             armijo: float = 1e-4, min_step: float = 1.0 / 64, reference: Any = None
             ) -> OCPSolution:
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
        reference : StageReference, optional
            Required exactly when the problem has ``reference=True``.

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
        refs = ocp.reference_args(reference)
        t0 = time.perf_counter()
        out = self._call(*args, *refs, *self._box_args())
        S, W, H, g, dW, cost, cost_lin = out[:7]
        stats = self._call.stats()
        wl = W_lin.ravel()
        con = ocp.constraints
        rho = soft = 0.0
        if con is None:
            resid = box_qp_residual(H.reshape(self._Lm, self._Lm), g, dW, self.lbx - wl,
                                    self.ubx - wl)
            dpen = 0.0
        else:  # the general-constraint certificate, and the merit J + ρ Σ violation (merit_weight)
            resid, dpen, rho, v_lin = (float(out[k][0]) for k in (7, 8, 9, 10))
            soft = con.soft or 0.0
            dpen = rho * ((dpen / soft if soft else 0.0))
        finite = bool(np.all(np.isfinite(S)) and np.all(np.isfinite(W)))
        ok, status = _certify(stats, resid, self.kkt_tol, finite)
        alpha = 1.0
        J_lin = float(cost_lin[0])
        cost_out = float(cost[0])
        Sn = Wn = None
        if ok and line_search:
            slope = float(g @ dW) + dpen
            dWm = dW.reshape(L, m)
            # with state rows: Armijo on the merit J + ρ Σ violation (J_lin and the objective
            # carry soft · Σ violation, replaced here by ρ's)
            M_lin = J_lin if con is None else J_lin - (soft - rho) * v_lin
            while True:
                Wt = np.clip(W_lin + alpha * dWm, *self.input_box)
                St, Jt = self._objective(s0, Wt, *refs)
                Jt = float(Jt[0])
                Mt = Jt if con is None else Jt - (soft - rho) * float(
                    con.violation(St.reshape(L + 1, n)).sum())
                # Armijo's condition, with room for round-off between the two evaluations of J
                if np.isfinite(Mt) and Mt <= (M_lin + armijo * alpha * min(slope, 0.0)
                                              + 1e-9 * (1.0 + abs(M_lin))):
                    Wn, Sn, cost_out = Wt, St.reshape(L + 1, n).copy(), Jt
                    break
                alpha *= 0.5
                if alpha < min_step:
                    ok = False
                    status = f"{status} (rejected: no descent along the QP step, α < {min_step:g})"
                    break
        elapsed = time.perf_counter() - t0
        if ok and Wn is None:
            Wn = np.clip(W.reshape(L, m), *self.input_box)
            Sn = S.reshape(L + 1, n).copy()
        if not ok:
            Wn = W_lin.copy()
            Sn = S_lin.copy() if self.shooting == "multiple" else ocp.rollout(s0, W_lin)
            cost_out = J_lin
        return OCPSolution(W=Wn, S=Sn, cost=cost_out, success=ok, status=status,
                           iterations=_stat_iterations(stats), solve_time=elapsed,
                           kkt_residual=resid, slack=_slack(ocp, Sn),
                           extra={"step_norm": float(alpha * np.max(np.abs(dW), initial=0.0)),
                                  "alpha": alpha, "cost_lin": J_lin})

    def line_search_function(self, k: int = 0) -> ca.Function:
        """:meth:`step`'s Armijo backtracking (its defaults) as nested CasADi switches.

        ``search(s0, W_lin, dW, J_lin, slope[, Y_ref, W_ref, yT_ref], merit_weight) -> [vec(W);
        vec(S); found]`` (the references with ``reference=True``) tries α = 2^-k, 2^-k-1,
        ... ≥ 1/64 (the step's ``min_step``; ``armijo`` = 1e-4): W = clip(W_lin + α dW), S its
        rollout and J its exact objective (:attr:`objective`), accepted when J is finite and
        J ≤ J_lin + armijo α slope + 1e-9 (1 + |J_lin|). Each smaller α is a branch of a switch,
        evaluated only when the larger one was refused (each branch is a Function of the search's
        own inputs, so nothing before the search is evaluated again). Used by the controllers'
        one-Function sample (compiled and exported steps). With state rows J is :meth:`step`'s
        merit J + ρ Σ violation, ρ = ``merit_weight`` (an unused input without rows). Built
        with ``variable_bounds=True`` the search takes the input box ``lbw``, ``ubw`` (m, 1)
        after the references (the trials are clipped to it, as :meth:`step` clips to
        :attr:`input_box`).
        """
        armijo, min_step = 1e-4, 1.0 / 64   # step()'s defaults
        ocp = self.ocp
        n_s, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        lo, hi = ocp.bounds
        s0 = ca.MX.sym("s0", n_s)
        Wl = ca.MX.sym("W_lin", m, L)
        dW = ca.MX.sym("dW", L * m)
        J_lin = ca.MX.sym("J_lin")
        slope = ca.MX.sym("slope")
        refs = ocp.reference_symbols(ca.MX)
        box = [ca.MX.sym("lbw", m), ca.MX.sym("ubw", m)] if self.variable_bounds else []
        if box:
            lo, hi = box
        rho = ca.MX.sym("merit_weight")
        ins = [s0, Wl, dW, J_lin, slope] + refs + box + [rho]
        alpha = 0.5 ** k
        if alpha < min_step:
            return ca.Function(f"line_search_{k}", ins, [ca.vertcat(ca.vec(Wl), ca.DM.zeros(n_s * (L + 1)), 0)])
        lo_m, hi_m = (lo, hi) if box else (ca.DM(lo), ca.DM(hi))
        Wt = ca.fmin(ca.fmax(Wl + alpha * ca.reshape(dW, m, L), ca.repmat(lo_m, 1, L)),
                     ca.repmat(hi_m, 1, L))
        St, Jt = self.objective(s0, Wt, *refs)
        con = ocp.constraints
        if con is not None and con.soft:  # the merit J + ρ Σ violation (objective carries soft's)
            Jt = Jt - (con.soft - rho) * con.penalty(St) / con.soft
        accept = ca.logic_and(Jt - Jt == 0,
                              Jt <= J_lin + armijo * alpha * slope + 1e-9 * (1 + ca.fabs(J_lin)))
        Wts, Sts = ca.MX.sym("W_trial", m, L), ca.MX.sym("S_trial", n_s, L + 1)
        take = ca.Function(f"line_search_take_{k}", ins + [Wts, Sts],
                           [ca.vertcat(ca.vec(Wts), ca.vec(Sts), 1)])
        nxt = self.line_search_function(k + 1)
        smaller = ca.Function(f"line_search_next_{k}", ins + [Wts, Sts], [nxt(*ins)])
        switch = ca.Function.if_else(f"line_search_switch_{k}", take, smaller)
        return ca.Function(f"line_search_{k}", ins, [switch(accept, *ins, Wt, St)])

    # ------------------------------------------------------------------ protocol
    def sample_functions(self) -> dict[str, ca.Function]:
        """The CasADi Functions a solve calls, by role (``"qp"``, ``"objective"``): what ``compile=True``
        compiles (see :mod:`koopctl.controllers.protocol`)."""
        return {"qp": self.function, "objective": self.objective}

    def use_compiled(self, calls: dict[str, Any]) -> None:
        """Call these (compiled twins of :meth:`sample_functions`, by role) instead."""
        use_calls(self, calls, {"qp": "_call", "objective": "_objective"})
