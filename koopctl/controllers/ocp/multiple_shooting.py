"""Multiple shooting: states and inputs as decision variables, solved by an NLP or a structured QP plugin."""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Optional

import casadi as ca
import numpy as np

from ..._validation import ShapeError, as_1d
from .qp import NLP_SOLVER_OPTIONS, QP_SOLVER_OPTIONS, _Buffered, _merge, _stat_iterations, _stat_status
from .qp import _STAGEWISE_ONLY
from .solution import (REFERENCE_NAMES, OCPSolution, _InputBox, _check_input_bounds, _input_guess,
                       _nlp_rows, _slack)

if TYPE_CHECKING:  # hints only: a transcription never imports the problem at run time
    from .problem import OptimalControlProblem


class MultipleShooting(_InputBox):
    """States × time and inputs × time decision variables, interleaved ``[s_0, w_0, ..., s_L]``.

    The equality constraints are the gaps f(s_k, w_k) − s_{k+1} = 0 in stage order; s_0 is fixed
    through its bounds (lbx = ubx = ŝ), the inputs and states carry their box bounds. An NLP
    plugin (``"ipopt"``, ``"sqpmethod"``, ``"fatrop"``, ...) solves any problem; a QP plugin
    (``"hpipm"``, ``"osqp"``, ...) can solve a linear-quadratic one (this sparse QP is what
    HPIPM and FATROP are built for; for everything else the condensed QP is faster).

    State rows (``ocp.constraints``) follow the gaps in the constraints, GJ s_k − ε ≤ h0, with
    one slack variable per row after the states and inputs (not with HPIPM or FATROP, whose
    stage layout here has no general rows).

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
    variable_bounds : bool
        Take the input box as two more inputs ``lbw``, ``ubw`` (m, 1) of the built Functions so
        that :meth:`set_bounds` moves it between solves (an offset-free MPC moves it by
        its disturbance estimate); default False: the problem's bounds built in, as before.

    Attributes
    ----------
    function : casadi.Function
        ``multiple_shooting(s0, S_guess, W_guess, lam_x0, lam_g0) -> (S, W, cost, lam_x, lam_g)``
        with S (n, L+1), W (m, L), multipliers as vectors.
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "ipopt",
                 solver_options: Optional[dict[str, Any]] = None, bound_tol: float = 1e-6,
                 variable_bounds: bool = False) -> None:
        self.ocp = ocp
        self.solver = solver
        self.bound_tol = float(bound_tol)
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        X = ocp.symbol_type
        Sv = [X.sym(f"s_{k}", n) for k in range(L + 1)]
        Wv = [X.sym(f"w_{k}", m) for k in range(L)]
        x = ca.vertcat(*[v for k in range(L) for v in (Sv[k], Wv[k])], Sv[L])
        S = ca.horzcat(*Sv)   # states × time
        W = ca.horzcat(*Wv)   # inputs × time
        refs = ocp.reference_symbols(X)
        J = ocp.stage_costs()(S, W, *refs)
        gaps = ca.vertcat(*[ocp.dynamics(Sv[k], Wv[k]) - Sv[k + 1] for k in range(L)])
        n_gaps, ns = gaps.numel(), 0
        lbg, ubg = np.zeros(n_gaps), np.zeros(n_gaps)
        e_lo = e_hi = np.zeros(0)
        if ocp.constraints is not None:  # the state rows after the gaps, slacks after x
            x, J, rows, ns, e_lo, e_hi = _nlp_rows(ocp, x, J, S)
            gaps = ca.vertcat(gaps, rows[0])
            lbg, ubg = np.r_[lbg, rows[1]], np.r_[ubg, rows[2]]
            if solver in _STAGEWISE_ONLY:
                raise ValueError(f"{solver} takes the stage structure without general state "
                                 "rows here; use solver='ipopt' (or the condensed QP) for a "
                                 "problem with state constraints")
        prob = {"x": x, "f": J, "g": gaps}
        if refs:
            prob["p"] = ca.vertcat(*[ca.vec(r) for r in refs])
        if isinstance(solver, str) and ca.has_nlpsol(solver) and solver not in QP_SOLVER_OPTIONS:
            opts = _merge(NLP_SOLVER_OPTIONS.get(solver, {}), solver_options)
            if solver == "fatrop":
                opts.setdefault("structure_detection", "auto")
            opts.setdefault("error_on_fail", False)
            self._solver = ca.nlpsol("ms", solver, prob, opts)
            self.kind = "nlp"
        elif isinstance(solver, str) and ca.has_conic(solver):
            if refs:
                raise ValueError(f"{solver}: a QP plugin in multiple_shooting takes no reference "
                                 "(reference=True); use an NLP plugin such as 'ipopt' or the "
                                 "condensed QP")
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
        self._init_input_box(ocp, variable_bounds)
        box_in = []
        lo, hi = ca.DM(ocp.bounds[0]), ca.DM(ocp.bounds[1])
        if self.variable_bounds:
            box_in = [ca.MX.sym("lbw", m), ca.MX.sym("ubw", m)]
            lo, hi = box_in
        slo, shi = np.full(n, -np.inf), np.full(n, np.inf)  # the state rows are in g
        s0 = ca.MX.sym("s0", n)
        Sg = ca.MX.sym("S_guess", n, L + 1)
        Wg = ca.MX.sym("W_guess", m, L)
        nx, ng = x.numel(), gaps.numel()
        lam_x0 = ca.MX.sym("lam_x0", nx)
        lam_g0 = ca.MX.sym("lam_g0", ng)
        refs_m = ocp.reference_symbols(ca.MX)

        x0 = ca.vertcat(ca.vec(ca.vertcat(Sg[:, :L], Wg)), Sg[:, L], ca.DM.zeros(ns))
        lb_stage = ca.vertcat(ca.DM(slo), lo)
        ub_stage = ca.vertcat(ca.DM(shi), hi)
        lbx = ca.vertcat(s0, lo, ca.repmat(lb_stage, L - 1, 1), ca.DM(slo), ca.DM(e_lo))
        ubx = ca.vertcat(s0, hi, ca.repmat(ub_stage, L - 1, 1), ca.DM(shi), ca.DM(e_hi))
        if self.kind == "nlp":
            kw = {"p": ca.vertcat(*[ca.vec(r) for r in refs_m])} if refs_m else {}
            sol = self._solver(x0=x0, lbx=lbx, ubx=ubx, lbg=ca.DM(lbg), ubg=ca.DM(ubg),
                               lam_x0=lam_x0, lam_g0=lam_g0, **kw)
            cost, lam_g = sol["f"], sol["lam_g"]
        else:  # g = A x + b within [lbg, ubg]; objective ½xᵀHx + gᵀx + J(0), g = ∇J(0)
            Hn, gn, Jn, An, bn = self._qp_data
            sol = self._solver(h=Hn, g=gn, a=An, lba=ca.DM(lbg) - bn, uba=ca.DM(ubg) - bn,
                               lbx=lbx, ubx=ubx, x0=x0, lam_x0=lam_x0, lam_a0=lam_g0)
            cost, lam_g = sol["cost"] + Jn, sol["lam_a"]
        xs = sol["x"]
        SW = ca.reshape(xs[: L * (n + m)], n + m, L)
        S_out = ca.horzcat(SW[:n, :], xs[L * (n + m):L * (n + m) + n])
        W_out = SW[n:, :]
        self.function = ca.Function(
            "multiple_shooting", [s0, Sg, Wg, lam_x0, lam_g0] + refs_m + box_in,
            [S_out, W_out, cost, sol["lam_x"], lam_g],
            ["s0", "S_guess", "W_guess", "lam_x0", "lam_g0"] + REFERENCE_NAMES[:len(refs_m)]
            + [b.name() for b in box_in],
            ["S", "W", "cost", "lam_x", "lam_g"],
        )
        self._call = _Buffered(self.function)
        self._nx, self._ng = nx, ng

    def solve(self, s0: Any, S_guess: Any = None, W_guess: Any = None,
              multipliers: Optional[tuple[np.ndarray, np.ndarray]] = None,
              reference: Any = None) -> OCPSolution:
        """Solve from s0 (n,) with a primal guess (S (L+1, n), W (L, m)) and optional multipliers.

        Without guesses, W = 0 and S is the rollout of the dynamics from s0. ``reference`` (a
        :class:`~koopctl.controllers.reference.StageReference`) is required exactly when the
        problem has ``reference=True``.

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
        refs = ocp.reference_args(reference)
        t0 = time.perf_counter()
        S, W, cost, lx, lg = self._call(s0, S_guess, W_guess, lam_x, lam_g, *refs, *self._box_args())
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        W = W.reshape(L, m).copy()
        S = S.reshape(L + 1, n).copy()
        ok, status = _check_input_bounds(
            W, ocp, bool(stats.get("success", False)) and bool(np.all(np.isfinite(W))),
            _stat_status(stats), self.bound_tol, self.input_box)
        return OCPSolution(
            W=W, S=S, cost=float(cost[0]),
            success=ok, status=status, iterations=_stat_iterations(stats),
            solve_time=elapsed, extra={"multipliers": (lx.copy(), lg.copy())},
            slack=_slack(ocp, S),
        )
