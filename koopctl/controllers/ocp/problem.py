"""The problem statement, :class:`OptimalControlProblem`: dynamics, horizon, weights, bounds; the
transcriptions are built from it (:mod:`koopctl.controllers.ocp`)."""
from __future__ import annotations

from typing import Any, Optional, Union

import casadi as ca
import numpy as np

from ..._validation import (ShapeError, as_1d, as_square, check_bounds, check_no_kwargs, check_positive_int,
                           check_psd, deprecated_alias, renamed_kwarg)
from ..constraints import DEFAULT_SOFT, StateConstraints, constraint_rows
from .condensed_qp import CondensedQP
from .multiple_shooting import MultipleShooting
from .qp import (QP_SOLVER_OPTIONS, _STAGEWISE_ONLY, _Buffered, _merge, available_qp_solvers,
                 block_diagonal, use_calls)
from .real_time_iteration import RealTimeIteration
from .riccati import DareSolution, terminal_dare
from .scheduled_qp import ScheduledQP
from .solution import REFERENCE_NAMES
from .single_shooting import SingleShooting


class OptimalControlProblem:
    """A finite-horizon optimal control problem with box input bounds.

    minimise Σ_{k<L} h(s_k)ᵀQh(s_k) + w_kᵀRw_k + h_T(s_L)ᵀPh_T(s_L) subject to
    s_{k+1} = f(s_k, w_k), s_0 = ŝ, w_lo ≤ w_k ≤ w_hi and optional state rows G c(s_k) ≤ h
    on s_1..s_L (with an exact-penalty slack unless ``soft=None``).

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
    terminal : {"dare", "stage", "none"} or array_like
        ``"dare"`` (default): P solves the DARE of f linearised at (equilibrium, 0) with state
        weight JᵀQJ, J = ∂h/∂s there, and h_T(s) = s − equilibrium (the infinite-horizon
        cost-to-go of the linearisation; needs f(equilibrium, 0) = equilibrium and a differentiable
        h). When that DARE has no stabilising solution, the stage weight is used and a
        :class:`~koopctl.TerminalWeightWarning` says so (see :func:`terminal_dare`); ``dare``
        is then None. ``"stage"``: P = Q on h_T = h (the DKRC paper's terminal term). ``"none"``: no
        terminal cost. An array: P itself, applied to ``terminal_output``.
    terminal_output : casadi.Function, optional
        ``h_T(s) -> y_T``; default ``s − equilibrium``. Only with an array ``terminal``.
    bounds : pair of array_like ((m,), (m,)), optional
        ``(w_lo, w_hi)`` on the inputs; infinite entries leave a side free. Default unbounded.
    state_bounds : pair of array_like ((q,), (q,)), optional
        Bounds lo ≤ c(s_k) ≤ hi on the constraint output at stages 1 .. L (±inf: no bound).
    equilibrium : array_like, (n,), optional
        The state the default outputs and the DARE refer to; default zeros.
    state_constraints : pair (array_like (r, q), array_like (r,)), optional
        General rows G c(s_k) ≤ h at stages 1 .. L (with ``state_bounds``, one set of rows).
    constraint_output : casadi.Function, optional
        ``c(s) -> y`` (q, 1), affine in s, that the state rows constrain; default c(s) = s.
    soft : float or None
        Weight of the exact L1 penalty on one slack per row (default
        :data:`~koopctl.controllers.constraints.DEFAULT_SOFT`): hard rows that never make a
        problem infeasible; see :mod:`koopctl.controllers.constraints`. None: hard rows without
        slack (an infeasible problem is a failed solve). Every transcription imposes the rows.
    reference : bool
        True: the cost is Σ (h(s_k) − ȳ_k)ᵀQ(h(s_k) − ȳ_k) + (w_k − w̄_k)ᵀR(w_k − w̄_k) +
        (h_T(s_L) − ȳ_T)ᵀP(h_T(s_L) − ȳ_T) with the references given at each solve (a
        :class:`~koopctl.controllers.reference.StageReference`, ``reference=`` of every
        transcription's solve or step), and every transcription's Function takes them as three
        trailing inputs ``Y_ref`` (p, L), ``W_ref`` (m, L), ``yT_ref`` (p_T, 1) (see
        :meth:`reference_symbols`): the problem is built once and only its data change. False
        (default): the problem and its Functions exactly as without the argument.
    linearisation : casadi.Function, optional
        ``(s, w) -> (f, ∂f/∂s, ∂f/∂w)`` with shapes (n, 1), (n, n), (n, m): the dynamics and
        their Jacobians written out, used by the stage linearisations of the real-time iteration
        and the SQP (:meth:`linearisations`) instead of ``casadi.jacobian`` of ``dynamics``. A
        step known to be f = Wᵀ g(s, w) with a constant W has ∂f/∂s = Wᵀ ∂g/∂s: as MX dense
        products that is a fraction of the scalar instructions CasADi's SX Jacobian of the
        same expression evaluates (see ``studies/nmpc_horizon_speed.py``). It is checked
        against ``dynamics`` and its Jacobian at the equilibrium and at one more point.
        Default: the Jacobians of ``dynamics``.
    trajectory_linearisation : casadi.Function, optional
        ``(S (n, L), W (m, L)) -> (A_all (n, n·L), B_all (n, m·L))``: ∂f/∂s and ∂f/∂w at every
        stage of a trajectory side by side, for the SQP (:meth:`sequential_qp`), which then
        rolls out ``dynamics`` and takes the Jacobians of the whole rollout in one call instead
        of a linearisation per stage (a bilinear step's A + Σᵢ wᵢ Hᵢ elementwise:
        :meth:`~koopctl.forms.ModelForm.trajectory_linearisation_function`).
        Checked against the stage Jacobians along a fixed trajectory. Default: the stage
        linearisation, per stage.
    curvature : casadi.Function, optional
        ``(s, w, λ) -> ∇²_{(s,w)} λᵀf(s, w)`` ((n + m), (n + m)), λ (n, 1): the second
        derivative of the dynamics along a multiplier, for the exact Hessian of
        :meth:`sequential_qp` instead of ``casadi.hessian`` of λᵀ ``dynamics``. Its structural
        zeros are skipped (a bilinear step's curvature is only its state–input cross block),
        so it should keep them; for f = Wᵀ g(s, w) it is the Hessian of (Wλ)ᵀ g, one dense
        product and the regressors' second derivatives
        (:meth:`~koopctl.forms.ModelForm.curvature_function`). It is checked against the
        Hessian of λᵀ ``dynamics`` at the same two points as ``linearisation``. Default: that
        Hessian.
    stage_cost : casadi.Function, optional
        ℓ(y, w) -> scalar on the cost output y = h(s) (p, 1) and w (m, 1), replacing the
        quadratic stage terms (Q, R then still define the DARE terminal weight). The problem is
        then no QP: single and multiple shooting hand ℓ to the NLP solver, and
        :meth:`sequential_qp` assembles its derivatives; the condensed, scheduled and
        real-time-iteration QPs (Gauss–Newton, which needs a least-squares cost) refuse it.
        Excludes ``reference``.
    **renamed
        The old names ``terminal_weight`` (now ``terminal``) and ``input_bounds`` (now
        ``bounds``) still work for one release, with a :class:`DeprecationWarning`.

    Attributes
    ----------
    n_state, n_input, horizon : int
    Q, R, P : ndarray
    bounds : tuple of ndarray
        ``(w_lo, w_hi)``, each (m,) (``input_bounds``: its deprecated name).
    constraints : StateConstraints or None
        The state rows (see :mod:`koopctl.controllers.constraints`).
    dare : DareSolution or None
        The DARE solution when ``terminal="dare"``.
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
        terminal: Union[str, Any] = "dare",
        terminal_output: Optional[ca.Function] = None,
        bounds: Optional[tuple[Any, Any]] = None,
        state_bounds: Optional[tuple[Any, Any]] = None,
        equilibrium: Any = None,
        state_constraints: Optional[tuple[Any, Any]] = None,
        constraint_output: Optional[ca.Function] = None,
        soft: Optional[float] = DEFAULT_SOFT,
        reference: bool = False,
        stage_cost: Optional[ca.Function] = None,
        linearisation: Optional[ca.Function] = None,
        curvature: Optional[ca.Function] = None,
        trajectory_linearisation: Optional[ca.Function] = None,
        **renamed: Any,
    ) -> None:
        where = "OptimalControlProblem"
        terminal = renamed_kwarg(renamed, "terminal_weight", "terminal", terminal, "dare", where)
        bounds = renamed_kwarg(renamed, "input_bounds", "bounds", bounds, None, where)
        check_no_kwargs(renamed, where)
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
        self.linearisation = self._check_linearisation(linearisation)
        self.curvature = self._check_curvature(curvature)
        self.trajectory_linearisation = self._check_trajectory_linearisation(trajectory_linearisation)
        self.cost_output = self._output(cost_output, "cost_output")
        p = self.cost_output.size1_out(0)
        self.Q = check_psd(as_square(Q, "Q", p), "Q")
        self.R = check_psd(as_square(R, "R", m), "R", definite=True)
        if bounds is None:
            self.bounds = (np.full(m, -np.inf), np.full(m, np.inf))
        else:
            self.bounds = check_bounds(bounds, m, "bounds")
        self.constraints = self._state_constraints(state_bounds, state_constraints,
                                                   constraint_output, soft)
        self.state_bounds = (None if state_bounds is None else
                             check_bounds(state_bounds, self._constraint_width, "state_bounds"))

        self.dare: Optional[DareSolution] = None
        if isinstance(terminal, str):
            if terminal_output is not None:
                raise ValueError("terminal_output is only used with an array terminal weight "
                                 "(terminal=P); drop it or give P")
            if terminal not in ("dare", "stage", "none"):
                raise ValueError(
                    f"terminal must be 'dare', 'stage', 'none' or a matrix, got {terminal!r}"
                )
            if terminal == "dare":
                self.dare = self._dare()
            if self.dare is not None:
                self.terminal_output = self._output(None, "terminal_output")
                self.P = self.dare.P
            elif terminal in ("dare", "stage"):  # "dare" without a solution: warned
                self.terminal_output = self.cost_output
                self.P = self.Q.copy()
            else:
                self.terminal_output = self._output(None, "terminal_output")
                self.P = np.zeros((n, n))
        else:
            self.terminal_output = self._output(terminal_output, "terminal_output")
            pT = self.terminal_output.size1_out(0)
            self.P = check_psd(as_square(terminal, "terminal", pT), "terminal")

        self.reference = bool(reference)
        self.stage_cost = self._check_stage_cost(stage_cost, p, m)
        if self.reference and self.stage_cost is not None:
            raise ValueError("reference=True applies to the quadratic stage cost; a general "
                             "stage_cost takes no reference (write the reference into ℓ instead)")
        x = ca.vertcat(s, w)
        self.is_linear_quadratic = self.stage_cost is None and bool(
            ca.is_linear(self._f_expr, x)
            and ca.is_linear(self.cost_output(s), s)
            and ca.is_linear(self.terminal_output(s), s)
        )

    input_bounds = deprecated_alias("bounds", "input_bounds")

    # ------------------------------------------------------------------ internals
    def _state_constraints(self, state_bounds, state_constraints, constraint_output, soft
                           ) -> Optional[StateConstraints]:
        """The rows G c(s) ≤ h of ``state_bounds`` and ``state_constraints`` (None if neither)."""
        if constraint_output is None:  # c(s) = s
            sy = ca.SX.sym("s", self.n_state)
            out = ca.Function("constraint_output", [sy], [sy], ["s"], ["y"])
        else:
            out = self._output(constraint_output, "constraint_output")
        self._constraint_width = out.size1_out(0)
        rows = constraint_rows(state_bounds, state_constraints, self._constraint_width)
        if rows is None:
            return None
        return StateConstraints.from_output(out, rows[0], rows[1], soft)

    def _check_linearisation(self, fun: Optional[ca.Function]) -> Optional[ca.Function]:
        """``linearisation`` checked: its shapes, and its values against the dynamics and their
        Jacobian at the equilibrium and at one fixed point off it (inputs 0.5, states + 0.25)."""
        if fun is None:
            return None
        n, m = self.n_state, self.n_input
        _check_signature(fun, "linearisation", "(s, w) -> (f, ∂f/∂s, ∂f/∂w)",
                         [(n, 1), (m, 1)], [(n, 1), (n, n), (n, m)])
        s, w, f = self._s, self._w, self._f_expr
        ref = ca.Function("dynamics_jacobian", [s, w], [f, ca.jacobian(f, s), ca.jacobian(f, w)])
        for s0, w0 in self._check_points():
            for name, a, b in zip(("f", "∂f/∂s", "∂f/∂w"), fun(s0, w0), ref(s0, w0)):
                _check_close(f"linearisation: its {name} differs from the dynamics'", a, b,
                             f"at s = {np.round(s0, 3).tolist()}, w = {w0.tolist()}",
                             "give the Jacobians of the same dynamics (or leave linearisation=None)")
        return fun

    def _check_points(self) -> tuple[tuple[np.ndarray, np.ndarray], ...]:
        """The two points (s, w) a given linearisation or curvature is checked at."""
        eq, m = self.equilibrium, self.n_input
        return ((eq, np.zeros(m)), (eq + 0.25, np.full(m, 0.5)))

    def _check_curvature(self, fun: Optional[ca.Function]) -> Optional[ca.Function]:
        """``curvature`` checked: its shapes, and its values against the Hessian of λᵀf at the
        points of :meth:`_check_linearisation`, with λ = (1, −½, ⅓, ...)."""
        if fun is None:
            return None
        n, m = self.n_state, self.n_input
        _check_signature(fun, "curvature", "(s, w, λ) -> ∇²_(s,w) λᵀf",
                         [(n, 1), (m, 1), (n, 1)], [(n + m, n + m)])
        s, w, f = self._s, self._w, self._f_expr
        lam = ca.SX.sym("lam", n)
        ref = ca.Function("dynamics_hessian", [s, w, lam],
                          [ca.hessian(ca.dot(lam, f), ca.vertcat(s, w))[0]])
        lam0 = np.array([(-1.0) ** i / (i + 1) for i in range(n)])
        for s0, w0 in self._check_points():
            _check_close("curvature differs from the Hessian of λᵀ dynamics", fun(s0, w0, lam0),
                         ref(s0, w0, lam0), f"at s = {np.round(s0, 3).tolist()}, w = {w0.tolist()}",
                         "give the second derivative of the same dynamics (or leave curvature=None)")
        return fun

    def _check_trajectory_linearisation(self, fun: Optional[ca.Function]) -> Optional[ca.Function]:
        """``trajectory_linearisation`` checked: its shapes, and its values against the stage
        Jacobians (``linearisation``'s or CasADi's) along the trajectory s_k = equilibrium +
        0.25 sin(k + i), w_k = 0.5 cos(k + i) (entry i)."""
        if fun is None:
            return None
        n, m, L = self.n_state, self.n_input, self.horizon
        _check_signature(fun, "trajectory_linearisation",
                         "(S, W) -> (A_all, B_all), the horizon's stages side by side",
                         [(n, L), (m, L)], [(n, n * L), (n, m * L)])
        s, w, f = self._s, self._w, self._f_expr
        stage = self.linearisation or ca.Function("dynamics_jacobian", [s, w],
                                                  [f, ca.jacobian(f, s), ca.jacobian(f, w)])
        k = np.arange(L)[None, :]
        S = self.equilibrium[:, None] + 0.25 * np.sin(k + np.arange(n)[:, None])
        W = 0.5 * np.cos(k + np.arange(m)[:, None])
        ref = stage.map(L)(S, W)[1:]
        for name, a, b in zip(("∂f/∂s", "∂f/∂w"), fun(S, W), ref):
            _check_close(f"trajectory_linearisation: its {name} differs from the stage Jacobians",
                         a, b, "along a test trajectory", "give the Jacobians of the same dynamics "
                         "(or leave trajectory_linearisation=None)")
        return fun

    @staticmethod
    def _check_stage_cost(fun: Optional[ca.Function], p: int, m: int) -> Optional[ca.Function]:
        if fun is None:
            return None
        if not isinstance(fun, ca.Function):
            raise TypeError(f"stage_cost must be a casadi.Function ℓ(y, w) -> scalar, got "
                            f"{type(fun).__name__}")
        if (fun.n_in() != 2 or fun.n_out() != 1 or fun.size_in(0) != (p, 1)
                or fun.size_in(1) != (m, 1) or fun.size_out(0) != (1, 1)):
            raise ShapeError(f"stage_cost must map (y ({p}, 1), w ({m}, 1)) -> a scalar; found "
                             f"{fun.n_in()} inputs {[fun.size_in(i) for i in range(fun.n_in())]} and "
                             f"{fun.n_out()} outputs")
        return fun

    def reference_symbols(self, symbol: Any = ca.MX) -> list[Any]:
        """New symbols [Y_ref (p, L), W_ref (m, L), yT_ref (p_T, 1)] for a problem with ``reference=True``
        (an empty list without): the extra inputs, in this order, of every transcription's Function."""
        if not self.reference:
            return []
        p, pT = self.cost_output.size1_out(0), self.terminal_output.size1_out(0)
        return [symbol.sym("Y_ref", p, self.horizon), symbol.sym("W_ref", self.n_input, self.horizon),
                symbol.sym("yT_ref", pT)]

    def reference_args(self, reference: Any) -> tuple[np.ndarray, ...]:
        """The Function arguments (rows = stages) of a :class:`~koopctl.controllers.reference.StageReference`,
        validated; () for a problem without references (where ``reference`` must be None)."""
        if not self.reference:
            if reference is not None:
                raise ValueError("this problem was built without reference=True; it takes no "
                                 "reference (build it with reference=True to track one)")
            return ()
        if reference is None:
            raise ValueError("this problem was built with reference=True: pass reference= a "
                             "StageReference (outputs (L, p), inputs (L, m), terminal (p_T,))")
        from ..reference import StageReference

        if not isinstance(reference, StageReference):
            raise TypeError(f"reference must be a StageReference, got {type(reference).__name__}")
        p, pT = self.cost_output.size1_out(0), self.terminal_output.size1_out(0)
        r = reference.check(self.horizon, p, self.n_input, pT)
        return (r.outputs, r.inputs, r.terminal)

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
                f"terminal='dare' needs an equilibrium: f(equilibrium, 0) differs from the "
                f"equilibrium by {gap:.3g}; give equilibrium= or an explicit terminal weight (terminal=P)"
            )
        return terminal_dare(A, B, J.T @ self.Q @ J, self.R)

    def affine_data(self) -> dict[str, np.ndarray]:
        """Constant Jacobians and offsets of an affine problem, taken at s = 0, w = 0.

        For f = A s + B w + f0, h = Jh s + h0 and h_T = JT s + hT0 (what :class:`CondensedQP`
        condenses); for a problem that is not affine they are the Jacobians at the origin.

        Returns
        -------
        dict
            ``f0`` (n,), ``A`` (n, n), ``B`` (n, m), ``h0`` (p,), ``Jh`` (p, n), ``hT0`` (pT,),
            ``JT`` (pT, n).
        """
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
        """The objective as a Function ``cost(S, W[, Y_ref, W_ref, yT_ref]) -> J`` with S (n, L+1),
        W (m, L) (columns = time) and, with ``reference=True``, the references of
        :meth:`reference_symbols`."""
        n, m, L = self.n_state, self.n_input, self.horizon
        S = self.symbol_type.sym("S", n, L + 1)
        W = self.symbol_type.sym("W", m, L)
        refs = self.reference_symbols(self.symbol_type)
        J = 0
        for k in range(L):
            y = self.cost_output(S[:, k])
            if self.stage_cost is not None:
                J += self.stage_cost(y, W[:, k])
            elif refs:
                e, ew = y - refs[0][:, k], W[:, k] - refs[1][:, k]
                J += ca.bilin(ca.DM(self.Q), e, e) + ca.bilin(ca.DM(self.R), ew, ew)
            else:
                J += ca.bilin(ca.DM(self.Q), y, y) + ca.bilin(ca.DM(self.R), W[:, k], W[:, k])
        yT = self.terminal_output(S[:, L])
        if refs:
            yT = yT - refs[2]
        J += ca.bilin(ca.DM(self.P), yT, yT)
        return ca.Function("cost", [S, W] + refs, [J], ["S", "W"] + REFERENCE_NAMES[:len(refs)],
                           ["cost"])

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

    def sample_functions(self) -> dict[str, ca.Function]:
        """The CasADi Functions the problem itself calls every sample, by role (``"dynamics"``:
        :meth:`shift`'s step): what ``compile=True`` compiles (see :mod:`koopctl.controllers.protocol`)."""
        return {"dynamics": self.dynamics}

    def use_compiled(self, calls: dict[str, Any]) -> None:
        """Call these (compiled twins of :meth:`sample_functions`, by role) instead."""
        use_calls(self, calls, {"dynamics": "_f_buf"})

    @property
    def stage_expression(self) -> tuple[Any, Any, Any]:
        """One stage on SX symbols, read-only: ``(s, w, f)`` with s (n, 1), w (m, 1) and
        f = dynamics(s, w) (n, 1), built once (the transcriptions that test or differentiate
        the dynamics symbolically use it)."""
        return self._s, self._w, self._f_expr

    @property
    def symbol_type(self):
        """``casadi.MX`` when any of the user's Functions is an MX Function (kept whole: fast
        matrix operations), else ``casadi.SX``: the symbols the transcriptions build in."""
        funs = (self.dynamics, self.cost_output, self.terminal_output, self.linearisation,
                self.curvature, self.trajectory_linearisation)
        return ca.MX if any(f is not None and f.is_a("MXFunction") for f in funs) else ca.SX

    def linearisations(self) -> dict[str, Any]:
        """One stage's symbols and its linearisation Functions, shared by the RTI and the SQP.

        Returns
        -------
        dict
            ``s``, ``w``, ``f`` = f(s, w), ``h`` = h(s), ``hT`` = h_T(s) (in
            :attr:`symbol_type`) and ``functions`` = (``stage_linearisation`` (s, w) -> (f,
            ∂f/∂s, ∂f/∂w, h, ∂h/∂s), ``terminal_linearisation`` s -> (h_T, ∂h_T/∂s)). With a
            ``linearisation`` Function, f and its Jacobians are its outputs.
        """
        X = self.symbol_type
        s, w = X.sym("s", self.n_state), X.sym("w", self.n_input)
        if self.linearisation is None:
            f = self.dynamics(s, w)
            fs, fw = ca.jacobian(f, s), ca.jacobian(f, w)
        else:
            f, fs, fw = self.linearisation(s, w)
        h = self.cost_output(s)
        hT = self.terminal_output(s)
        lin = ca.Function("stage_linearisation", [s, w], [f, fs, fw, h, ca.jacobian(h, s)])
        linT = ca.Function("terminal_linearisation", [s], [hT, ca.jacobian(hT, s)])
        return {"s": s, "w": w, "f": f, "h": h, "hT": hT, "functions": (lin, linT)}

    def rti_data_function(self, shooting: str = "single", gamma: str = "matrix") -> ca.Function:
        """Condensed Gauss–Newton QP of the problem linearised along (S_lin, W_lin).

        With δs_0 = s0 − s̄_0 and δs_{k+1} = A_k δs_k + B_k δw_k + d_k (d_k the gap
        f(s̄_k, w̄_k) − s̄_{k+1}), δS = c + Γ δW, and the objective is ½δWᵀHδW + gᵀδW + J0.
        The stage linearisations are one Function mapped over the horizon (in the symbol type
        of the user's Functions); the condensing is a separate MX Function of them
        (:meth:`condense_function`). ``shooting="single"``: ``(s0, W_lin[, refs]) -> (S_base,
        H, g, Gamma, c, J0)`` along the rollout of W_lin; ``"multiple"``: ``(s0, S_lin, W_lin[,
        refs]) -> ...`` along a given state trajectory. ``gamma`` as in :meth:`condense_function`.
        """
        n, m, L = self.n_state, self.n_input, self.horizon
        p, pT = self.cost_output.size1_out(0), self.terminal_output.size1_out(0)
        lin, linT = self.linearisations()["functions"]
        lin_map = lin.map(L)

        condense = self.condense_function(p, pT, gamma=gamma)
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
        refs = self.reference_symbols(ca.MX)
        if refs:  # the cost on h − ȳ and w − w̄: the condensing of the shifted outputs and inputs
            out = condense(s0m, Sm, Wm - refs[1], Fm, Am, Bm, Hm - refs[0], Jm, hTm - refs[2], JTm)
        else:
            out = condense(s0m, Sm, Wm, Fm, Am, Bm, Hm, Jm, hTm, JTm)
        names = REFERENCE_NAMES[:len(refs)]
        return ca.Function("rti_qp_data", [s0m, Wm] + refs, [Sm] + list(out), ["s0", "W_lin"] + names,
                           ["S_base", "H", "g", "Gamma", "c", "J0"]) if shooting == "single" else \
            ca.Function("rti_qp_data", [s0m, Sm, Wm] + refs, [Sm] + list(out),
                        ["s0", "S_lin", "W_lin"] + names, ["S_base", "H", "g", "Gamma", "c", "J0"])

    def condense_function(self, p: int, pT: int, stage_weights: Optional[tuple[Any, Any]] = None,
                          gamma: str = "matrix") -> ca.Function:
        """The condensing of the linearised problem, on MX (whole-matrix operations).

        ``condense(s0, S_lin, W_lin, F, A, B, h, Jh, hT, JT) -> (H, g, Gamma, c, J0)``: with the
        stage Jacobians A_k, B_k, the gaps F_k − s̄_{k+1}, the outputs h_k and their Jacobians,
        δS = c + Γ δW (Γ block lower triangular) and the Gauss–Newton objective
        ½δWᵀHδW + gᵀδW + J0. Γ is built stage by stage from its non-zero blocks only
        (Γ_{k+1} = A_k Γ_k with B_k appended: L²N²m/2 multiply-adds), then H = 2(YᵀQ̄Y +
        Γ_Lᵀ J_TᵀPJ_T Γ_L) + 2R̄ with Y the stacked output blocks J_k Γ_k. As MX this is a few
        hundred dense matrix operations; the same algebra as a scalar SX graph grows with
        L²N² scalar instructions and is far slower to build and evaluate. The zero blocks of Γ
        and Y above the diagonal are structural (``ca.MX(r, c)``, not ``MX.zeros``, which stores
        its zeros) and Q̄ = I ⊗ Q is a sparse block diagonal: every product then skips them,
        with the same values (only exact zeros are left out of the sums).
        ``stage_weights`` = (Q, R) replaces the problem's stage weights (zeros: the terminal
        cost alone, for a general stage cost assembled elsewhere).

        ``gamma="matrix"`` (default): Gamma is Γ ((L+1)·n, L·m), block lower triangular.
        ``gamma="blocks"``: Gamma is its non-zero blocks side by side, [Γ_1, ..., Γ_L]
        (n, m·L(L+1)/2) with Γ_k = ∂s_k/∂(w_0, ..., w_{k−1}) (n, k·m): a copy of the same
        numbers without the interleaving of a block lower triangular matrix, for a caller that
        only needs Γ δW (:func:`~koopctl.controllers.ocp.qp.gamma_blocks_times`, bit for bit Γ δW).
        """
        if gamma not in ("matrix", "blocks"):
            raise ValueError(f"gamma must be 'matrix' or 'blocks', got {gamma!r}")
        n, m, L = self.n_state, self.n_input, self.horizon
        Qn, Rn = (self.Q, self.R) if stage_weights is None else stage_weights
        Q, R, P = ca.DM(Qn), ca.DM(Rn), ca.DM(self.P)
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
        cs, Gams, rows, y_free, blocks = [c], [ca.MX(n, Lm)], [], [], []
        J0 = 0
        for k in range(L):
            yk = Hs[:, k] + ca.mtimes(J_k[k], c)
            y_free.append(yk)
            J0 = J0 + ca.bilin(Q, yk, yk) + ca.bilin(R, Wb[:, k], Wb[:, k])
            if k > 0:
                rows.append(ca.horzcat(ca.mtimes(J_k[k], G), ca.MX(p, (L - k) * m)))
            c = ca.mtimes(A_k[k], c) + Fs[:, k] - Sb[:, k + 1]
            G = B_k[k] if G is None else ca.horzcat(ca.mtimes(A_k[k], G), B_k[k])
            blocks.append(G)
            cs.append(c)
            Gams.append(ca.horzcat(G, ca.MX(n, (L - k - 1) * m)) if k < L - 1 else G)
        yL = hTs + ca.mtimes(JTs, c)
        ML = ca.mtimes(JTs, G)
        PM = ca.mtimes(P, ML)
        H = 2 * ca.mtimes(ML.T, PM) + ca.DM(2 * np.kron(np.eye(L), Rn))
        g = 2 * ca.mtimes(PM.T, yL) + 2 * ca.vec(ca.mtimes(R, Wb))
        if rows:
            Y = ca.vertcat(*rows)
            Qb = block_diagonal(Qn, L - 1)
            QY = ca.mtimes(Qb, Y)
            H = H + 2 * ca.mtimes(Y.T, QY)
            g = g + 2 * ca.mtimes(QY.T, ca.vertcat(*y_free[1:]))
        J0 = J0 + ca.bilin(P, yL, yL)
        H = 0.5 * (H + H.T)
        Gam = ca.vertcat(*Gams) if gamma == "matrix" else ca.horzcat(*blocks)
        return ca.Function(
            "condense", [s0, Sb, Wb, Fs, As, Bs, Hs, Js, hTs, JTs],
            [H, g, Gam, ca.vertcat(*cs), J0])

    def conic(self, solver: str, solver_options: Optional[dict[str, Any]], H_sp: ca.Sparsity,
              A_sp: Optional[ca.Sparsity] = None) -> ca.Function:
        """A CasADi QP solver (``casadi.conic``) over the problem's L·m inputs.

        Parameters
        ----------
        solver : str
            A dense QP plugin of :func:`~koopctl.available_qp_solvers` (not the stage-wise
            HPIPM/FATROP).
        solver_options : dict or None
            Merged over the plugin's defaults in ``QP_SOLVER_OPTIONS``; ``error_on_fail``
            defaults to False (the transcriptions certify every answer).
        H_sp, A_sp : casadi.Sparsity
            Sparsity of the Hessian (v, v) and of the constraint rows (r, v); no rows when
            ``A_sp`` is None.

        Raises
        ------
        ValueError
            An unknown, unavailable or stage-wise plugin.
        """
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
                     kkt_tol: float = 1e-6, prestabilise: Union[str, bool] = "auto",
                     variable_bounds: bool = False) -> "CondensedQP":
        """The condensed QP (states eliminated) of a linear-quadratic problem; see :class:`CondensedQP`."""
        return CondensedQP(self, solver, solver_options, kkt_tol, prestabilise, variable_bounds)

    def scheduled_qp(self, solver: str = "daqp", solver_options: Optional[dict[str, Any]] = None,
                     kkt_tol: float = 1e-6, variable_bounds: bool = False,
                     prestabilise: Union[str, bool] = "auto") -> "ScheduledQP":
        """The linear time-varying QP with B_k = ∂f/∂w at a state schedule; see :class:`ScheduledQP`."""
        return ScheduledQP(self, solver, solver_options, kkt_tol, variable_bounds, prestabilise)

    def real_time_iteration(self, solver: str = "daqp",
                            solver_options: Optional[dict[str, Any]] = None,
                            kkt_tol: float = 1e-6, shooting: str = "single",
                            variable_bounds: bool = False) -> "RealTimeIteration":
        """One Gauss–Newton SQP step per call on the linearised condensed QP; see :class:`RealTimeIteration`."""
        return RealTimeIteration(self, solver, solver_options, kkt_tol, shooting, variable_bounds)

    def multiple_shooting(self, solver: str = "ipopt",
                          solver_options: Optional[dict[str, Any]] = None,
                          bound_tol: float = 1e-6, variable_bounds: bool = False) -> "MultipleShooting":
        """States × time decision variables solved by an NLP (or, if LQ, QP) plugin; see :class:`MultipleShooting`."""
        return MultipleShooting(self, solver, solver_options, bound_tol, variable_bounds)

    def single_shooting(self, solver: str = "ipopt",
                        solver_options: Optional[dict[str, Any]] = None,
                        bound_tol: float = 1e-6, variable_bounds: bool = False) -> "SingleShooting":
        """Inputs × time decision variables only, states by rollout, an NLP plugin; see :class:`SingleShooting`."""
        return SingleShooting(self, solver, solver_options, bound_tol, variable_bounds)

    def sequential_qp(self, solver: str = "daqp", solver_options: Optional[dict[str, Any]] = None,
                      kkt_tol: float = 1e-6, hessian: str = "exact",
                      variable_bounds: bool = False) -> Any:
        """SQP to convergence with the exact Hessian, from a warm start; see :class:`~koopctl.controllers.sqp.SequentialQP`."""
        from ..sqp import SequentialQP

        return SequentialQP(self, solver, solver_options, kkt_tol, hessian, variable_bounds)

    def __repr__(self) -> str:
        return (f"OptimalControlProblem(n_state={self.n_state}, n_input={self.n_input}, "
                f"horizon={self.horizon}, linear_quadratic={self.is_linear_quadratic})")

def _check_signature(fun: Any, name: str, signature: str, want_in: list, want_out: list) -> None:
    """A given Function's type and its inputs' and outputs' shapes, or a TypeError / ShapeError
    naming ``name`` and the ``signature`` it must have."""
    if not isinstance(fun, ca.Function):
        raise TypeError(f"{name} must be a casadi.Function {signature}, got {type(fun).__name__}")
    got_in = [fun.size_in(i) for i in range(fun.n_in())]
    got_out = [fun.size_out(i) for i in range(fun.n_out())]
    if got_in != want_in or got_out != want_out:
        raise ShapeError(f"{name} must be {signature}, inputs of shapes {want_in} and outputs of "
                         f"shapes {want_out}; found {got_in} -> {got_out}")


def _check_close(what: str, a: Any, b: Any, where: str, remedy: str) -> None:
    """``a`` equal to the reference ``b`` within 1e-9 relative to b's largest entry (NaN where both
    are NaN counts as equal), or a ValueError "<what> by <gap> <where>; <remedy>"."""
    a, b = np.array(a), np.array(b)
    gap = np.where(np.isnan(a) & np.isnan(b), 0.0, np.abs(a - b))
    err = float(np.max(gap, initial=0.0))
    if not err <= 1e-9 * (1.0 + float(np.max(np.abs(b), initial=0.0))):
        raise ValueError(f"{what} by {err:.3g} {where}; {remedy}")
