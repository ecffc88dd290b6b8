"""Single shooting: the inputs as decision variables, the states by rollout, an NLP plugin."""
from __future__ import annotations

import time
from typing import TYPE_CHECKING, Any, Optional

import casadi as ca
import numpy as np

from ..._validation import as_1d
from .qp import NLP_SOLVER_OPTIONS, _Buffered, _merge, _stat_iterations, _stat_status
from .solution import (REFERENCE_NAMES, OCPSolution, _InputBox, _check_input_bounds, _input_guess,
                       _nlp_rows, _slack)

if TYPE_CHECKING:  # hints only: a transcription never imports the problem at run time
    from .problem import OptimalControlProblem


class SingleShooting(_InputBox):
    """Inputs × time decision variables; the states are the rollout of the dynamics from s0.

    The NLP is min_W J(rollout(s0, W), W) subject to the input bounds only: no equality
    constraints, so every iterate is a trajectory of the model. For learned models this is the
    robust choice: with multiple shooting the state variables can leave the region the model
    was trained on, and IPOPT then often declares local infeasibility (seen on the DKRC
    pendulum model); in single shooting with the exact Hessian it converges in a few
    iterations per sample after the first (``studies/nmpc_solvers.py`` times it). IPOPT's
    limited-memory Hessian (``{"ipopt": {"hessian_approximation": "limited-memory"}}``) needs
    several times the iterations and sometimes hits the iteration limit.

    State rows (``ocp.constraints``) are NLP constraints on the rollout, GJ s_k − ε ≤ h0, with
    one slack variable per row (cost soft · Σε + ½μ Σε²).

    Parameters
    ----------
    ocp : OptimalControlProblem
    solver : str
        NLP plugin.
    solver_options : dict, optional
        Merged over :data:`NLP_SOLVER_OPTIONS` ``[solver]``.
    bound_tol : float
        As for :class:`MultipleShooting`.
    variable_bounds : bool
        Take the input box as two more inputs ``lbw``, ``ubw`` (m, 1) of the built Functions so
        that :meth:`set_bounds` moves it between solves (an offset-free MPC moves it by
        its disturbance estimate); default False: the problem's bounds built in, as before.

    Attributes
    ----------
    function : casadi.Function
        ``single_shooting(s0, W_guess) -> (S, W, cost)`` with S (n, L+1), W (m, L).
    """

    def __init__(self, ocp: OptimalControlProblem, solver: str = "ipopt",
                 solver_options: Optional[dict[str, Any]] = None, bound_tol: float = 1e-6,
                 variable_bounds: bool = False) -> None:
        if not (isinstance(solver, str) and ca.has_nlpsol(solver)):
            raise ValueError(f"unknown or unavailable NLP plugin {solver!r}")
        self.ocp = ocp
        self.solver = solver
        self.bound_tol = float(bound_tol)
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        X = ocp.symbol_type
        Wv = X.sym("W", m, L)
        s0 = X.sym("s0", n)
        refs = ocp.reference_symbols(X)
        S = ca.horzcat(s0, ocp.dynamics.mapaccum(L)(s0, Wv))
        J = ocp.stage_costs()(S, Wv, *refs)
        opts = _merge(NLP_SOLVER_OPTIONS.get(solver, {}), solver_options)
        opts.setdefault("error_on_fail", False)
        xv, lbg, ubg, ns = ca.vec(Wv), [], [], 0
        prob = {"p": ca.vertcat(s0, *[ca.vec(r) for r in refs]), "f": J}
        e_lo = e_hi = np.zeros(0)
        if ocp.constraints is not None:  # rows on the rollout, with their slacks
            xv, prob["f"], rows, ns, e_lo, e_hi = _nlp_rows(ocp, xv, J, S)
            prob["g"], lbg, ubg = rows[0], rows[1], rows[2]
        prob["x"] = xv
        self._solver = ca.nlpsol("ss", solver, prob, opts)
        self._roll = ca.Function("rollout", [s0, Wv], [S])
        self._init_input_box(ocp, variable_bounds)
        box_in, lb, ub = self._box_inputs()
        s0m = ca.MX.sym("s0", n)
        Wg = ca.MX.sym("W_guess", m, L)
        refs_m = ocp.reference_symbols(ca.MX)
        kw = {"lbg": ca.DM(lbg), "ubg": ca.DM(ubg)} if ocp.constraints is not None else {}
        sol = self._solver(x0=ca.vertcat(ca.vec(Wg), ca.DM.zeros(ns)),
                           p=ca.vertcat(s0m, *[ca.vec(r) for r in refs_m]),
                           lbx=ca.vertcat(lb, ca.DM(e_lo)), ubx=ca.vertcat(ub, ca.DM(e_hi)), **kw)
        Wo = ca.reshape(sol["x"][:L * m], m, L)
        self.function = ca.Function("single_shooting", [s0m, Wg] + refs_m + box_in,
                                    [self._roll(s0m, Wo), Wo, sol["f"]],
                                    ["s0", "W_guess"] + REFERENCE_NAMES[:len(refs_m)]
                                    + [b.name() for b in box_in], ["S", "W", "cost"])
        self._call = _Buffered(self.function)

    def solve(self, s0: Any, S_guess: Any = None, W_guess: Any = None,
              multipliers: Any = None, reference: Any = None) -> OCPSolution:
        """Solve from s0 (n,) warm-started with W_guess (L, m) (S_guess and multipliers are unused).

        ``reference`` (a :class:`~koopctl.controllers.reference.StageReference`) is required
        exactly when the problem has ``reference=True``.

        Returns
        -------
        OCPSolution
        """
        ocp = self.ocp
        n, m, L = ocp.n_state, ocp.n_input, ocp.horizon
        s0 = as_1d(s0, "s0", n)
        W_guess = np.clip(_input_guess(W_guess, ocp), *self.input_box)
        refs = ocp.reference_args(reference)
        t0 = time.perf_counter()
        S, W, cost = self._call(s0, W_guess, *refs, *self._box_args())
        elapsed = time.perf_counter() - t0
        stats = self._call.stats()
        W = W.reshape(L, m).copy()
        S = S.reshape(L + 1, n).copy()
        ok, status = _check_input_bounds(
            W, ocp, bool(stats.get("success", False)) and bool(np.all(np.isfinite(W))),
            _stat_status(stats), self.bound_tol, self.input_box)
        return OCPSolution(W=W, S=S, cost=float(cost[0]), success=ok, status=status,
                           iterations=_stat_iterations(stats), solve_time=elapsed,
                           slack=_slack(ocp, S))
