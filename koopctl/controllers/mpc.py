"""Model predictive control of Koopman models: linear MPC in the lift, nonlinear MPC through it."""
from __future__ import annotations

from typing import Any, Optional, Union

import warnings

import casadi as ca
import numpy as np

from .._validation import (ShapeError, SolverError, TerminalWeightWarning, check_positive_int,
                           deprecated_alias)
from .base import (Controller, check_model, check_on_failure, input_bounds, model_functions,
                   state_weights)
from .estimation import DisturbanceEstimator
from .lqr import LQR, lifted_gain_misses_state
from .ocp import OCPSolution, OptimalControlProblem, solve_dare, terminal_dare
from .ocp.solution import REFERENCE_NAMES
from .ocp.qp import _Buffered, use_calls
from .protocol import SamplePart, StepPort, StepSpec
from .constraints import DEFAULT_SOFT, check_visible, constraint_rows
from .reference import ReferenceSchedule, ReferenceTracker, StageReference
from .sqp import HESSIANS
from .target import TARGET_METHODS

__all__ = ["LinearMPC", "NonlinearMPC"]

_TERMINALS = ("dare", "stage", "none")


def _check_terminal(terminal: Any) -> Any:
    if isinstance(terminal, str) and terminal not in _TERMINALS:
        raise ValueError(f"terminal must be one of {_TERMINALS} or a matrix, got {terminal!r}")
    return terminal


def _dare_misses_state(model: Any, dare: Any, owner: str, stacklevel: int = 3) -> bool:
    """Whether the default terminal weight (``terminal="dare"``) of an MPC on ``model`` gives
    up the lifted DARE solution ``dare`` for the stage weight; warns
    (:class:`~koopctl.TerminalWeightWarning`) when it does.

    It does when the DARE's gain fails :class:`LQR`'s test
    (:func:`~koopctl.controllers.lqr.lifted_gain_misses_state`): it leaves the model's state
    closed loop unstable while the lifted A has unstable modes that the state linearisation
    does not have. Such a P is dominated by those modes (fitted modes the input reaches only
    weakly; its largest eigenvalue is then orders of magnitude above the stage weight's), so
    the plan is spent on steering them and the condensed QP inherits their scale; LQR takes
    its state gain there, and the MPCs the stage weight, as when the DARE has no stabilising
    solution at all (``studies/new_system.py`` measures both on InvertedPendulum-v5, EDMD-RBF
    bilinear: ``docs/figures/new_system/``).
    """
    A, B = model.equilibrium_linearisation()
    miss = lifted_gain_misses_state(A, B, model.C_, model.lift_jacobian(), dare.K)
    if miss is None:
        return False
    rho, n_lift, n_state = miss
    warnings.warn(
        f"{owner}: the DARE's gain leaves the model's state closed loop at the goal unstable "
        f"(spectral radius {rho:.3g} of A_x − B_x K J_Ψ) and A has {n_lift} eigenvalues with "
        f"|λ| > 1 where the state linearisation A_x has {n_state}: its weight (largest "
        f"eigenvalue {np.linalg.eigvalsh(0.5 * (dare.P + dare.P.T)).max():.3g}) is spent on "
        "lifted modes the state does not have. The terminal weight falls back to the stage "
        "weight (terminal='stage'); pass terminal='stage' to choose it without this warning, "
        "a matrix for another, or refit the model so that these modes are stable",
        TerminalWeightWarning, stacklevel=stacklevel)
    return True


def _terminal_dare_for_state(model: Any, A: np.ndarray, B: np.ndarray, Q: np.ndarray,
                             R: np.ndarray, owner: str) -> Any:
    """:func:`~koopctl.controllers.terminal_dare` of (A, B, Q, R), or None (warned) when it has
    no stabilising solution or its gain fails :func:`_dare_misses_state`."""
    dare = terminal_dare(A, B, Q, R, owner)
    if dare is not None and _dare_misses_state(model, dare, owner, stacklevel=4):
        return None
    return dare


def _ref_kw(ref: Optional[StageReference]) -> dict[str, Any]:
    """``reference=ref`` for a transcription's solve, or nothing without a reference (the call
    stays exactly the one without references)."""
    return {} if ref is None else {"reference": ref}


def _stage_cost_function(stage_cost: Any, goal: np.ndarray, u0: np.ndarray) -> ca.Function:
    """ℓ(x̂, u) (a casadi.Function or a Python function of CasADi symbols) as the problem's
    ℓ(y, w) on the cost output y = x̂ − x* and w = u − u0 (SX, or MX if ℓ needs MX)."""
    n, m = goal.size, u0.size
    if not (isinstance(stage_cost, ca.Function) or callable(stage_cost)):
        raise TypeError(f"stage_cost must be a casadi.Function or a callable ℓ(x, u) of CasADi "
                        f"symbols returning a scalar, got {type(stage_cost).__name__}")
    if isinstance(stage_cost, ca.Function) and (
            stage_cost.n_in() != 2 or stage_cost.n_out() != 1 or stage_cost.size_in(0) != (n, 1)
            or stage_cost.size_in(1) != (m, 1) or stage_cost.size_out(0) != (1, 1)):
        raise ShapeError(f"stage_cost must map (x ({n}, 1), u ({m}, 1)) to a scalar; found "
                         f"{stage_cost.n_in()} inputs and output {stage_cost.size_out(0) if stage_cost.n_out() else None}")
    last = None
    for X in (ca.SX, ca.MX):
        y, w = X.sym("y", n), X.sym("w", m)
        try:
            val = stage_cost(y + ca.DM(goal), w + ca.DM(u0))
        except Exception as exc:  # noqa: BLE001 - e.g. an MX-only Function called on SX
            last = exc
            continue
        if not isinstance(val, (ca.SX, ca.MX)) or val.shape != (1, 1):
            raise TypeError("stage_cost must return a CasADi scalar for CasADi symbols (write it "
                            "with casadi functions: ca.atan2, ca.sin, ... not numpy); got "
                            f"{type(val).__name__} {getattr(val, 'shape', '')}")
        return ca.Function("stage_cost", [y, w], [val], ["y", "w"], ["l"])
    raise TypeError(f"stage_cost could not be evaluated on CasADi symbols: {last}")


class _PlanController(Controller):
    """Receding-horizon bookkeeping for every MPC: the plan, its shift, the fallback on failure.

    :class:`LinearMPC`, :class:`NonlinearMPC` and :class:`~koopctl.controllers.OracleMPC` keep
    their plan here, in the OCP's coordinates (states S (L+1, ·) and inputs W (L, m) with
    w = u − u0). :meth:`_shifted` gives the plan moved one sample forward (the warm start),
    :meth:`_accept` stores a solved plan, :meth:`_fallback` handles a failed solve: the first
    input of the previous plan shifted by one sample (which lay inside the bounds when it was
    accepted), keeping that shifted plan; with no previous plan (the first sample after
    :meth:`reset`) v = 0 projected onto the bounds, i.e. u0 moved into the box.
    ``on_failure="raise"`` raises :class:`~koopctl.SolverError` instead.

    Offset-free control (:meth:`_setup_offset_free`): with a disturbance estimator the plan's
    inputs are the effective inputs w = v + d̂ the model sees, the transcription's input box is
    moved to [v_lo + d̂, v_hi + d̂] every sample, and the applied input is u = u0 + w_0 − d̂.
    """

    #: The disturbance estimator (offset-free control), or None.
    estimator: Optional[DisturbanceEstimator] = None
    _d: Optional[np.ndarray] = None

    def _setup_plan(self, ocp: OptimalControlProblem, u0: np.ndarray, on_failure: str) -> None:
        self.ocp = ocp
        self._u0 = u0.copy()
        self.on_failure = check_on_failure(on_failure)
        self._v_lo, self._v_hi = ocp.bounds
        self._v_box = ocp.bounds
        self._init_status()
        self._plan_S: Optional[np.ndarray] = None
        self._plan_W: Optional[np.ndarray] = None

    def _setup_offset_free(self, offset_free: Any, prediction: str, box_owner: Any = None) -> None:
        """The disturbance estimator of ``offset_free`` (True, False or a DisturbanceEstimator)
        in the OCP's state space ``prediction``; ``box_owner`` is the transcription whose input
        box moves with d̂ (built with ``variable_bounds=True``)."""
        if offset_free is None or offset_free is False:
            self.estimator = None
            return
        if offset_free is True:
            est = DisturbanceEstimator(self.model, prediction="relift")
        elif isinstance(offset_free, DisturbanceEstimator):
            est = offset_free
            if est.model is not self.model:
                raise ValueError(
                    f"offset_free: the DisturbanceEstimator must be built on this controller's model "
                    f"({self.model!r}), got one on {est.model!r}. Remedy: "
                    f"DisturbanceEstimator(model, ...) with the model given to the controller")
        else:
            raise TypeError("offset_free must be True, False or a koopctl.controllers."
                            f"DisturbanceEstimator, got {type(offset_free).__name__}")
        self.estimator = est
        self._of_prediction = prediction
        self._box_owner = box_owner
        self._d = np.zeros(self.model.n_input_)
        self._u_last: Optional[np.ndarray] = None

    def _observe(self, x: np.ndarray) -> np.ndarray:
        """Offset-free: update the estimate with the measured x, move the input box by d̂, and
        return the OCP's initial state (the estimator's ẑ or x̂)."""
        est = self.estimator
        d = est.update(x, self._u_last)
        self._d = d
        self._v_lo, self._v_hi = self._v_box[0] + d, self._v_box[1] + d
        self._box_owner.set_bounds(self._v_lo, self._v_hi)
        if est.prediction == self._of_prediction:
            return est.s_.copy()
        if est.prediction == "relift":  # a lifted OCP starts from the lift of the estimated state
            return self._lift(est.x_)[0].copy()
        return self.model.goal_ + self.model.C_ @ est.z_  # a relift OCP from the read-out of ẑ

    def _applied(self, w: np.ndarray) -> np.ndarray:
        """The input u for the plan's first input w: u0 + w, or u0 + w − d̂ (offset-free)."""
        if self.estimator is None:
            return self._u0 + w
        # w lies in [v_lo + d̂, v_hi + d̂]: the clip removes the sum's round-off only
        return np.clip(self._u0 + w - self._d, *self.bounds_)

    def __call__(self, x: Any) -> np.ndarray:
        u = super().__call__(x)
        if self.estimator is not None:
            self._u_last = u.copy()  # what the estimator's next prediction applies
        return u

    @property
    def disturbance_(self) -> Optional[np.ndarray]:
        """The input disturbance estimate d̂ (m,) of the last call (offset-free), or None."""
        return None if self.estimator is None else self._d.copy()

    def _init_status(self) -> None:
        super()._init_status()
        self.last_kkt_residual = float("nan")
        self.last_slack = 0.0

    def reset(self) -> None:
        """Forget the plan and warm start (and the disturbance estimate), restart the reference's
        sample count; call at the start of each episode."""
        self._init_status()
        self._plan_S = None
        self._plan_W = None
        if self.estimator is not None:
            self.estimator.reset()
            self._d = np.zeros(self.model.n_input_)
            self._u_last = None
        self._k = 0
        tracker = getattr(self, "_tracker", None)
        if tracker is not None and tracker.schedule.kind == "callable":
            tracker.schedule.clear()

    # ------------------------------------------------------------------ references
    def _setup_reference(self, reference: Any, prediction: str, output: str, Q: Any,
                         target: str) -> None:
        """The reference tracker (None without a reference) and the sample count since reset."""
        if target not in TARGET_METHODS:
            raise ValueError(f"target must be one of {TARGET_METHODS}, got {target!r}")
        self._k = 0
        self._tracker = None
        if reference is not None:
            Qt = np.eye(self.model.n_state_) if Q is None else Q
            # offset-free: the references are the model's own prediction of the targets
            # (ReferenceTracker's ``consistent``), so that holding the target costs nothing
            self._tracker = ReferenceTracker(reference, self.model, self.ocp, prediction, output,
                                             Qt, target, consistent=self.estimator is not None)

    @property
    def reference(self) -> Any:
        """The reference (as given: a state (n,), a trajectory (T, n) or a callable of the sample
        count since :meth:`reset`), or None when the controller regulates to the model's goal.

        Settable between samples on a controller built with a reference (the problem's
        Functions take it as an input: nothing is rebuilt); validated when set.
        """
        return None if self._tracker is None else self._tracker.schedule.value

    @reference.setter
    def reference(self, value: Any) -> None:
        if self._tracker is None:
            raise ValueError(
                f"{type(self).__name__} was built without a reference, so its problem has no "
                "reference input. Build it with reference= (e.g. reference=model.goal_, then set "
                "the reference you want between samples)")
        if value is None:
            raise ValueError("reference cannot be set to None on a controller built with one; "
                             "set it to the goal (model.goal_) to regulate")
        self._tracker.schedule = ReferenceSchedule(value, self.model.n_state_, self.ocp.horizon)

    @property
    def targets_(self) -> list:
        """The (reference, :class:`~koopctl.controllers.TargetSolution`) pairs of the last sample's
        horizon (stages 0 .. L), or [] without a reference."""
        return [] if self._tracker is None else list(self._tracker.last_targets)

    def stage_reference(self, k: int) -> StageReference:
        """The problem's references at sample ``k`` since :meth:`reset` (what the exported step's
        reference inputs take; see :meth:`step_spec`).

        Raises
        ------
        ValueError
            The controller has no reference.
        """
        if self._tracker is None:
            raise ValueError(f"{type(self).__name__} has no reference (build it with reference=)")
        return self._tracker.stage_reference(int(k))

    def _next_reference(self) -> Optional[StageReference]:
        """The problem's references at this sample (None without a reference); counts the sample."""
        if self._tracker is None:
            return None
        ref = self._tracker.stage_reference(self._k)
        self._k += 1
        return ref

    @property
    def plan_(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """The current plan (S (L+1, ·) predicted states, U (L, m) inputs u), or None before a call."""
        if self._plan_W is None:
            return None
        return self._states().copy(), self._applied(self._plan_W)

    def _states(self) -> Optional[np.ndarray]:
        """The plan's predicted states S (L+1, ·) (a subclass may compute them on demand)."""
        return self._plan_S

    def _shifted(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """The plan moved one sample forward (:meth:`OptimalControlProblem.shift`), or None."""
        if self._plan_W is None:
            return None
        S, W = self.ocp.shift(self._states(), self._plan_W)
        if self.estimator is not None:  # into this sample's box (it moved with d̂)
            W = np.clip(W, self._v_lo, self._v_hi)
        return S, W

    def _accept(self, sol: OCPSolution) -> np.ndarray:
        self._plan_S, self._plan_W = sol.S, sol.W
        self.last_success = True
        self.last_status = sol.status
        self.last_slack = sol.slack
        return self._applied(sol.W[0])

    def _fallback(self, status: str, shifted: Optional[tuple[np.ndarray, np.ndarray]]
                  ) -> np.ndarray:
        self.last_success = False
        self.last_slack = float("nan")
        self.last_status = status or "solver failed"
        if self.on_failure == "raise":
            raise SolverError(
                f"{type(self).__name__}: the solver failed ({self.last_status}). Remedies: "
                "on_failure='fallback' applies the previous plan's next input instead; a "
                "shorter horizon or a better-conditioned model (see ConditioningWarning), "
                "another solver=..., or a larger kkt_tol if the status reports a rejected residual")
        if shifted is not None:
            self._plan_S, self._plan_W = shifted
            # (offset-free: planned in the previous sample's box, d̂ has moved since; the applied
            # input is clipped to the bounds)
            return self._applied(self._plan_W[0])
        self._plan_S = self._plan_W = None
        return self._applied(np.clip(np.zeros_like(self._u0), self._v_lo, self._v_hi))

    # ------------------------------------------------------------------ protocol
    #: the compiled one-call sample (``use_compiled({"fused sample": ...})``), or None
    _fused: Any = None
    #: ``last_iterations`` reported by a fused sample
    _fused_iterations = -1

    def set_plan(self, U: Any, S: Any) -> None:
        """Set the plan carried to the next sample (the setter of :attr:`plan_`).

        Parameters
        ----------
        U : array_like, (L, m), or None
            Planned inputs in input units u.
        S : array_like, (L + 1, ocp.n_state), or None
            Their predicted states in the OCP's coordinates (z for :class:`LinearMPC` and
            ``prediction="lifted"``, x for ``"relift"``). ``set_plan(None, None)`` forgets the
            plan (the next sample starts as after :meth:`reset`).

        Raises
        ------
        ShapeError
            U or S of the wrong shape.
        """
        if U is None and S is None:
            self._plan_S = self._plan_W = None
            return
        L, m, ns = self.ocp.horizon, self.n_input, self.ocp.n_state
        U = np.asarray(U, dtype=float)
        S = np.asarray(S, dtype=float)
        if U.shape != (L, m):
            raise ShapeError(f"U: expected ({L}, {m}), found {U.shape}")
        if S.shape != (L + 1, ns):
            raise ShapeError(f"S: expected ({L + 1}, {ns}) (the OCP's states), found {S.shape}")
        self._plan_W, self._plan_S = U - self._u0, S.copy()

    def _sample_graph(self, x: ca.MX, Wl: ca.MX, refs: Any = (), box: Any = None
                      ) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
        """The sample from state x and linearisation / warm-start plan Wl (m, L), in v = u − u0
        (and the stage references' symbols ``refs`` with a reference; offset-free: ``box`` the
        effective input's box (lo + d̂, hi + d̂) as MX (m, 1), the plan in w = v + d̂).

        Returns (W, ok, kkt_residual, S): the new plan (m, L) and its predicted states
        (n_s, L+1) in the OCP's coordinates when ok, else Wl projected onto the bounds (the
        Python controller's fallback) and S undefined.
        """
        raise NotImplementedError(f"no one-Function step for {type(self).__name__}")

    def _check_steppable(self, export: bool = False) -> None:
        """Raise NotImplementedError when the sample is not one Function (``export``: the
        exported step, which takes an offset-free filter's estimates as inputs)."""
        if self.estimator is None:
            return
        if not export:  # (its sample runs the estimator in Python)
            raise NotImplementedError("no fused sample for an offset-free MPC (its sample "
                                      "updates the disturbance estimate first); compile=True compiles "
                                      "its per-sample Functions, the estimator runs in numpy")
        if self.estimator.prediction != "relift":
            raise NotImplementedError(
                "the exported step of an offset-free MPC takes the estimate x̂ (n,) of a filter on "
                "the state read-out (DisturbanceEstimator(prediction='relift'), what "
                "offset_free=True builds) and d̂; a filter in the lift is not exported")

    def _sample_function(self) -> ca.Function:
        """The steady-state sample in the controller's own coordinates (the fused sample).

        ``sample(x, W_prev) -> (W, ok, kkt_residual, S)``: W_prev (m, L) the stored plan in v,
        shifted inside; W and S the new plan and its predicted states when ok.
        """
        m, L = self.n_input, self.ocp.horizon
        x = ca.MX.sym("x", self.n_state)
        Wp = ca.MX.sym("W_prev", m, L)
        refs = self.ocp.reference_symbols(ca.MX)
        Wsh = ca.horzcat(Wp[:, 1:], Wp[:, L - 1]) if L > 1 else Wp
        W, ok, r, S = self._sample_graph(x, Wsh, refs)
        return ca.Function("mpc_sample", [x, Wp] + refs, [W, ok, r, S],
                           ["x", "W_prev"] + REFERENCE_NAMES[:len(refs)],
                           ["W", "ok", "kkt_residual", "S"])

    def _fused_args(self, x: np.ndarray) -> tuple:
        """The fused sample's inputs, in its order (a controller with more inputs adds them here):
        x, the plan and, with a reference, this sample's stage references (counts the sample)."""
        return (x, self._plan_W) + self.ocp.reference_args(self._next_reference())

    def _fused_control(self, x: np.ndarray) -> np.ndarray:
        """A sample as one call of the compiled fused sample (from the second sample after a reset on).

        The fused sample does the lift, the shift, the schedule or linearisation, the QP, the
        certificate and the line search; Python only stores the plan. A sample that is not
        certified goes through :meth:`_fallback` as before.
        """
        W, ok, r, S = self._fused(*self._fused_args(x))
        self.last_kkt_residual = float(r[0])
        self.last_iterations = self._fused_iterations
        if ok[0] == 1.0 and self._fused.stats()["success"]:
            L = self.ocp.horizon
            self._plan_W = W.reshape(L, self.n_input).copy()
            self._plan_S = S.reshape(L + 1, self.ocp.n_state).copy()
            self.last_success = True
            self.last_status = "compiled"
            rows = self.ocp.constraints
            self.last_slack = 0.0 if rows is None else rows.slack(self._plan_S)
            return self._u0 + self._plan_W[0]
        return self._fallback(f"compiled sample rejected (box-QP residual {float(r[0]):.1e}, "
                              f"kkt_tol {self._kkt_tol:.0e}, or no descent)", self._shifted())

    def step_spec(self, name: str = "koopctl_step") -> StepSpec:
        """``name(x, U_prev, shift) -> (u, U, ok, kkt_residual)``: one sample as one Function.

        ``U_prev`` (m, L) is the previous plan in input units (columns = time); with ``shift``
        = 1 it is moved one sample forward (drop the first input, repeat the last) and used as
        the warm start / linearisation plan, exactly as the Python controller does with its own
        plan; with ``shift`` = 0 it is used as it is. ``U`` is the new plan, ``ok`` 1 when the
        answer passed the box-QP certificate (and, for the RTI, the line search found a step);
        when ``ok`` is 0, u and U are the (shifted) previous plan projected onto the bounds.
        With a reference the stage references ``Y_ref``, ``W_ref``, ``yT_ref`` follow ``x``
        (:meth:`stage_reference`); offset-free, ``x`` is the filter's estimate x̂, the input
        disturbance estimate ``d`` (m,) follows (the references), the plan is in the effective
        input u0 + w with w = v + d̂ in the box moved by d̂, and u = u0 + w_0 − d̂.
        """
        self._check_steppable(export=True)
        m, L = self.n_input, self.ocp.horizon
        x = ca.MX.sym("x", self.n_state)
        u0 = ca.repmat(ca.DM(self._u0), 1, L)
        Up = ca.MX.sym("U_prev", m, L)
        shift = ca.MX.sym("shift")
        Wp = Up - u0
        Wsh = ca.horzcat(Wp[:, 1:], Wp[:, L - 1]) if L > 1 else Wp
        refs = self.ocp.reference_symbols(ca.MX)
        ref_names = REFERENCE_NAMES[:len(refs)]
        of = self.estimator is not None
        d = [ca.MX.sym("d", m)] if of else []
        # offset-free: the plan is in the effective input w = v + d̂, whose box moves with d̂
        box = (ca.DM(self._v_box[0]) + d[0], ca.DM(self._v_box[1]) + d[0]) if of else None
        Wl = ca.if_else(shift, Wsh, Wp)
        Wn, ok, r, _ = self._sample_graph(x, Wl, refs, box)
        U = Wn + u0
        u = U[:, 0]
        if of:  # u = u0 + w_0 − d̂, inside the bounds (as the Python controller applies it)
            u = ca.fmin(ca.fmax(u - d[0], ca.DM(self.bounds_[0])), ca.DM(self.bounds_[1]))
        f = ca.Function(name, [x] + refs + d + [Up, shift], [u, U, ok, r],
                        ["x"] + ref_names + ["d"] * of + ["U_prev", "shift"],
                        ["u", "U", "ok", "kkt_residual"])
        ref_ports = tuple(StepPort(nm, "measured", descr) for nm, descr in zip(ref_names, (
            "the cost output's reference at stages 0 .. L−1 (p, L), column k = stage k: "
            "`ctrl.stage_reference(k).outputs.T` of the Python controller at sample k",
            "the input references w̄ = ū − u0 (m, L): `ctrl.stage_reference(k).inputs.T`",
            "the terminal output's reference (p_T,): `ctrl.stage_reference(k).terminal`")))
        d_port = (StepPort("d", "measured", "the input disturbance estimate d̂ (m,) of the "
                           "offset-free filter after its update with this sample's measurement: "
                           "`ctrl.disturbance_` of the Python controller"),) if of else ()
        x_descr = ("the offset-free filter's state estimate x̂ (n,) after its update with this "
                   "sample's measurement (`ctrl.estimator.x_`; run the filter, "
                   "`DisturbanceEstimator.update`, before the step)") if of else \
            "the measured state (n,)"
        inputs = (
            StepPort("x", "measured", x_descr),) + ref_ports + d_port + (
            StepPort("U_prev", "carried", "the previous plan, inputs u over the horizon, column k = "
                     "stage k (in C: `U_prev[k*m + j]`); u0 everywhere after a reset"
                     + ("; offset-free: the effective inputs u0 + w, w = v + d̂ (the applied input "
                        "is u0 + w_0 − d̂)" if of else ""),
                     value=np.tile(self._u0[:, None], (1, L)), pair="U"),
            StepPort("shift", "constant", "1: shift `U_prev` one sample forward first (every "
                     "sample); 0: use it as it is", value=np.ones(1)),
        )
        outputs = (
            StepPort("u", "input", "the input to apply, inside the bounds"),
            StepPort("U", "carried", "the new plan (feed it back as `U_prev` next sample)"),
            StepPort("ok", "flag", "1 if the QP answer was certified (box-QP residual ≤ kkt_tol) "
                     "and, for the RTI, the line search accepted a step; 0: u and U are the "
                     "shifted previous plan"),
            StepPort("kkt_residual", "residual", "the box-QP optimality residual of the QP answer"),
        )
        notes = ("The plan is state carried between samples: keep `U` and pass it back as `U_prev` "
                 "with `shift` = 1. The Python controller's first sample after `reset()` is not "
                 "part of the step: LinearMPC on a linear model starts from u0 everywhere (the "
                 "same as Python); on a bilinear model Python iterates the schedule up to "
                 "`initial_iterations` times, and NonlinearMPC iterates up to `initial_iterations` "
                 "SQP steps from `n_starts` plans. In C, iterate at the first state by calling "
                 "the step with `shift` = 0 and the returned plan, or start from a plan computed "
                 "in Python (`ctrl.plan_[1]`).")
        return StepSpec(f, inputs, outputs, notes)


def _finite(*vs: ca.MX) -> ca.MX:
    """1 when every entry of every ``v`` is finite (0·NaN and 0·inf are NaN, and NaN == 0 is false)."""
    return ca.sum1(ca.vertcat(*[ca.vec(v) for v in vs]) * 0) == 0


def _clip(W: ca.MX, lo: Any, hi: Any) -> ca.MX:
    """W (m, L) projected onto the box lo, hi (m,) per column (arrays, or MX (m, 1))."""
    L = W.size2()
    lo, hi = (b if isinstance(b, ca.MX) else ca.DM(b) for b in (lo, hi))
    return ca.fmin(ca.fmax(W, ca.repmat(lo, 1, L)), ca.repmat(hi, 1, L))


def _box_residual(H, g, w, lo, hi) -> ca.MX:
    r = w - ca.fmin(ca.fmax(w - (ca.mtimes(H, w) + g), lo), hi)
    return ca.norm_inf(r) / (1 + ca.norm_inf(g))


def _state_rows(ctrl: _PlanController, state_bounds: Any, state_constraints: Any,
                backoff: Any) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """The MPCs' state rows G x̂ ≤ h on the predicted state x̂ = x* + C z, tightened by ``backoff``.

    Sets ``ctrl.state_constraints_`` to the rows as given (G (r, n), h (r,); None without any),
    which :func:`koopctl.evaluate` measures the plant against, and returns (G, h − backoff),
    the rows the prediction must satisfy (None without any).
    """
    model = ctrl.model
    rows = constraint_rows(state_bounds, state_constraints, model.n_state_)
    ctrl.state_constraints_ = rows
    if rows is None:
        return None
    G, h = rows
    names = tuple(getattr(model, "state_names_", None) or
                  [f"x[{i}]" for i in range(model.n_state_)])
    check_visible(G, model.C_, names)
    b = np.asarray(backoff, dtype=float).reshape(-1)
    if b.size == 1:
        b = np.full(G.shape[0], b[0])
    if b.shape != (G.shape[0],) or not np.all(np.isfinite(b)) or np.any(b < 0):
        raise ValueError(f"backoff must be a finite number ≥ 0 or one per constraint row "
                         f"({G.shape[0]},), got {backoff!r}")
    return G, h - b


def _predicted_state(model) -> ca.Function:
    """x̂(z) = x* + C z: the predicted state of a goal-shifted lifted state z, on SX."""
    z = ca.SX.sym("z", model.n_lift_)
    return ca.Function("predicted_state", [z], [ca.DM(model.goal_) + ca.mtimes(ca.DM(model.C_), z)],
                       ["z"], ["x"])



def _koopman_weights(model, Q, R, Q_lift):
    Qs, Ql, Rs = state_weights(model, Q, R, Q_lift)
    C = model.C_
    Qlift = C.T @ Qs @ C if Ql is None else Ql
    return Qs, Ql, 0.5 * (Qlift + Qlift.T), Rs


def _lifted_dynamics(model, symbol: Any = ca.SX) -> ca.Function:
    """The model form's step in OCP coordinates, (z, v) -> z_next, on SX (z goal-shifted, v = u − u0)
    or on MX (``symbol=ca.MX``: the product with the form's parameter matrix one dense node)."""
    return model.form_.function("dynamics", symbol)


def _lifted_linearisation(model) -> dict[str, ca.Function]:
    """The dynamics on MX, their linearisation and their curvature, for the real-time iteration
    and the SQP: the form's step z⁺ = Wᵀ g(z, v) (:meth:`~koopctl.forms.base.ModelForm.casadi_step`,
    W its stacked parameters), ∂z⁺/∂z = Wᵀ ∂g/∂z and ∂z⁺/∂v = Wᵀ ∂g/∂v with the regressors' sparse
    Jacobians (dense products instead of the SX Jacobian's scalar instructions, the same sums in
    the same order: the values bit for bit), and ∇² λᵀz⁺ = ∇² (Wλ)ᵀ g
    (:meth:`~koopctl.forms.base.ModelForm.curvature_function`); ``trajectory_linearisation`` is
    the form's builder of the Jacobians along a whole rollout (called with the horizon; the
    SQP's). ``{}`` for a form that defines its step otherwise."""
    form = model.form_
    lin, curv = form.linearisation_function(), form.curvature_function()
    if lin is None or curv is None:
        return {}
    return {"dynamics": _lifted_dynamics(model, ca.MX), "linearisation": lin, "curvature": curv,
            "trajectory_linearisation": form.trajectory_linearisation_function}


_SCHEDULES = ("plan", "frozen")
_MODES = ("rti", "sqp", "converged")
_SQP_MAX_ITERATIONS = 50  # mode="sqp": default most SQP steps a sample
_PREDICTIONS = ("relift", "lifted")


#: parameter paragraphs LinearMPC and NonlinearMPC share (filled into both docstrings below)
_SHARED_DOC = {
    'offset_free': """\
    offset_free : bool or DisturbanceEstimator
        Offset-free control under model mismatch: estimate a constant input disturbance d
        from the measured states with a Kalman filter on the model augmented with it
        (:class:`~koopctl.controllers.DisturbanceEstimator`, whose parameters are the noise
        covariances; why an input disturbance is in its module notes), predict with it and aim
        at the input that cancels it. Every sample the estimate is updated with the measured
        x and the input applied since, the prediction starts from the filter's estimate (the
        lift of x̂ for a prediction in the lift), its inputs are the effective inputs
        w = v + d̂ (model, cost and target unchanged), the input box moves to
        [u_min − u0 + d̂, u_max − u0 + d̂], and u = u0 + w_0 − d̂ is applied (inside the
        bounds). ``True``: ``DisturbanceEstimator(model, prediction="relift")``, the extended
        Kalman filter on the state read-out (its noise covariances in state units; on the
        shipped DKRC pendulum model its estimate and the closed loop were as good as the
        filter on the 24-wide lift, with a filter of the state's size: see
        ``studies/constrained_tracking.py --parts mismatch``); pass an estimator of your own
        to choose the covariances or the filter's space. False (default): the controller as
        without the argument, bit for bit. A model whose input does not act on the measured
        coordinates raises ValueError (the disturbance is not observable). With
        ``compile=True`` the per-sample Functions are compiled and the estimator runs in numpy;
        ``export`` (a filter on the state read-out, the default) generates the step with the
        filter's x̂ and d̂ as inputs: run the filter before it (see :meth:`step_spec`).
""",
    'state_bounds': """\
    state_bounds : pair of array_like ((n,), (n,)), optional
        Bounds ``(low, high)`` on the predicted state x̂ = x* + C z at stages 1 .. L (±inf:
        no bound on that side).
""",
    'state_constraints': """\
    state_constraints : pair (array_like (r, n), array_like (r,)), optional
        General rows ``(G, h)`` meaning G x̂ ≤ h at stages 1 .. L (with ``state_bounds``: one
        set of rows).
""",
    'soft': """\
    soft : float or None
        The rows are hard, imposed with an exact L1 penalty of weight ``soft`` on one slack per
        row (:mod:`koopctl.controllers.constraints`): while the constrained problem is feasible
        and ``soft`` exceeds the sum of the multipliers the slack is zero and the answer is
        the hard-constrained one, and a disturbed state the model cannot bring back inside
        still gets an answer (the least violation) instead of a failed QP. ``last_slack`` is
        the slack the accepted plan uses. None: no slack (an infeasible QP is a failed solve).
""",
    'backoff': """\
    backoff : float or array_like (r,)
        Tightening of each row on the prediction, G x̂ ≤ h − backoff (≥ 0; default 0), for a
        plant that must satisfy the rows although the model's prediction is not exact;
        ``state_constraints_`` and :func:`koopctl.evaluate` keep the rows as given.

""",
    'reference': """\
    reference : array_like (n,), array_like (T, n) or callable, optional
        What to track instead of the model's goal: a constant state, a trajectory whose row k
        is the reference at sample k since :meth:`reset` (at least L + 1 rows; after its end
        the last row is held), or a function of the sample count returning the state (n,).
        The stage cost is then on x̂ − r(k + j) over the horizon (x̂ = x* + C z the predicted
        state), the input cost on u − ū(k + j) with ū the input that holds the reference
        (``target``), and the terminal cost on the target state of r(k + L). The QP is built
        once with the references as inputs (only its linear term changes between samples), so
        the ``reference`` property can be set between samples. None (default): regulate to
        the goal, the problem exactly as without this argument. With ``offset_free`` the
        stage references are the model's own prediction of following the targets from the
        first one's state (``ReferenceTracker(consistent=True)`` in
        ``koopctl.controllers.reference``): a learned lift drifts off a held reference over
        the horizon, and a cost on that drift would keep the loop off r although the
        disturbance estimate corrects the holding input.
""",
    'target': """\
    target : {"hold", "equilibrium"}
        How ū and the terminal target are computed from the model (see
        :func:`~koopctl.controllers.model_target`): ``"hold"`` (default) the reference lifted
        and the model's one-step input from r(k) to r(k + 1) (its feed-forward; for a constant
        r the input that holds it), ``"equilibrium"`` the Q-closest equilibrium of the model.
        A reference that is no equilibrium of the model (a moving trajectory, or a point the
        learned model cannot hold) leaves a residual (``targets_``): the stage cost on x̂ − r
        then trades it off; a model error shows as a tracking error (offset-free control
        estimates it).
""",
}


def _shared_doc(cls):
    """Fill the ``%(shared)s`` line of a class docstring with :data:`_SHARED_DOC`'s paragraphs,
    in their order."""
    cls.__doc__ = cls.__doc__.replace("    %(shared)s\n", "".join(_SHARED_DOC.values()))
    return cls


@_shared_doc
class LinearMPC(_PlanController):
    """Linear MPC in the lift: one box-constrained QP per sample, solved through CasADi's ``conic``.

    Each sample solves, from z0 = Ψ(x) − Ψ(x*),

        min Σ_{k<L} z_kᵀ Q_lift z_k + v_kᵀ R v_k + z_Lᵀ P z_L
        s.t. z_{k+1} = A z_k + B_k v_k,  u_min − u0 ≤ v_k ≤ u_max − u0,

    with Q_lift = CᵀQC, and applies u = u0 + v_0.

    - On a **linear** model (B_k = B) the states are eliminated once at build time (Hessian and
      gradient map precomputed), so a sample is one dense box QP of size L·m
      (:class:`~koopctl.controllers.CondensedQP`).
    - On a **bilinear** model (z⁺ = A z + B v + Σᵢ vᵢ Hᵢ z) the QP is linear time-varying:
      B_k = B + [H₁ z̄_k, …, H_m z̄_k] along a schedule z̄ — the model's own rollout, from the
      measured z0, of the previous plan's inputs shifted by one sample (``schedule="plan"``,
      default), or z̄_k = z0 frozen over the horizon (``schedule="frozen"``). Rolling the
      shifted inputs out from z0, rather than shifting the previous QP's predicted states,
      keeps the schedule a trajectory of the model from where the system is: on Pendulum-v1
      (Polynomial(2) lift, hanging seeds 0–19) it swung up 20 of 20 starts against 15 of 20. This is the model linearised at (z̄_k, v = 0)
      (there ∂z⁺/∂z = A and ∂z⁺/∂v = B_k), built as
      :meth:`~koopctl.controllers.OptimalControlProblem.scheduled_qp` and condensed every
      sample from precomputed output Markov parameters. At the first sample after
      :meth:`reset` (no plan yet) the schedule starts frozen and is replaced by the QP's own
      plan up to ``initial_iterations`` times. Still one QP with box input bounds per solve.

    The default terminal weight P is the DARE solution of the same cost for (A, B) at the goal,
    so with bounds that never bind the first input equals :class:`LQR`'s (exactly for a
    linear model, at z0 = 0 for a bilinear one). Every answer is certified by the box-QP
    optimality residual (see :func:`~koopctl.controllers.box_qp_residual`); a solve that fails
    or exceeds ``kkt_tol`` is recorded in ``last_success``/``last_status`` and handled by the
    fallback below, never applied as if solved.

    Fallback on failure: the previous plan shifted by one sample (its first input, inside the
    bounds); with no previous plan, u0 projected onto the bounds. ``on_failure="raise"``
    raises :class:`~koopctl.SolverError` instead.

    State constraints (``state_bounds``, ``state_constraints``) act on the predicted state
    x̂_k = x* + C z_k, k = 1 .. L: linear in z, so they are rows of the same QP (Korda and
    Mezić's lifted output constraints), whose size stays L·m inputs plus one slack per row
    whatever the lift's size.

    Parameters
    ----------
    model : KoopmanModel
        A fitted model, linear or bilinear form.
    horizon : int
        Prediction horizon L ≥ 1 (samples).
    Q : array_like, (n, n) or (n,), or None
        State weight (PSD); None when ``Q_lift`` is given.
    R : array_like, (m, m) or (m,)
        Input weight (positive definite).
    bounds : pair of array_like ((m,), (m,)), optional
        Input bounds ``(low, high)`` in input units u.
    solver : str
        CasADi QP plugin. ``"daqp"`` (default): the most consistent fast plugin on these
        small dense QPs, and exact against qpOASES. ``"qpoases"``, ``"osqp"``, ``"piqp"``,
        ``"proxqp"``, ``"highs"``, ``"ipqp"``, ``"qrqp"`` and ``"superscs"`` also work; the
        timings and failures of each are measured by ``studies/controller_benchmark.py``
        (``docs/figures/controller_benchmark/qp_solvers.csv``).
    solver_options : dict, optional
        Merged over :data:`~koopctl.controllers.QP_SOLVER_OPTIONS`.
    terminal : {"dare", "stage", "none"} or array_like (N, N)
        Terminal weight: the DARE solution (default), Q_lift (the DKRC paper's), none, or a
        matrix in the lift. When the DARE has no stabilising solution (unstable lifted modes
        the input cannot reach), the default falls back to ``"stage"`` with a
        :class:`~koopctl.TerminalWeightWarning` (see
        :func:`~koopctl.controllers.terminal_dare`); so it does when the DARE's gain leaves
        the model's state closed loop unstable while the lifted A has unstable modes the state
        linearisation does not have (:class:`LQR`'s test for its state gain, see
        :func:`~koopctl.controllers.lqr.lifted_gain_misses_state`): such a P is dominated by
        those modes.
    Q_lift : array_like, (N, N), optional
        A weight given directly in the lift instead of Q.
    on_failure : {"fallback", "raise"}
    kkt_tol : float
        Largest accepted box-QP residual.
    schedule : {"plan", "frozen"}
        Bilinear models only: where B_k is evaluated (see above).
    initial_iterations : int
        Bilinear models, ``schedule="plan"``: most QPs solved at the first sample after
        :meth:`reset`, each rescheduled along the previous one's plan (stops early once the
        inputs change by less than 1e-8).
    compile : bool
        Generate the per-sample Functions (lift, rollouts, the QP transcription with its
        solver when the plugin generates code: ``"daqp"`` and ``"qrqp"`` do) as C, compile
        them with the system compiler and call the compiled libraries (cached on disk; see
        :mod:`koopctl.controllers.codegen`). Without a compiler, or for a plugin CasADi cannot
        generate, a warning says so and that part runs interpreted (``compiled_`` False).
    %(shared)s
    Attributes
    ----------
    targets_ : list of (ndarray, TargetSolution)
        With a reference: the last sample's references r(k .. k + L) and their targets.
    ocp : OptimalControlProblem
        The formulation (in z and v).
    transcription : CondensedQP or ScheduledQP
        Its transcription: the condensed QP (linear model) or the scheduled linear
        time-varying QP (bilinear model); the name NonlinearMPC uses too (``qp`` is its
        deprecated name).
    bounds_ : tuple of ndarray
        ``(low, high)`` in u.
    plan_ : tuple of ndarray or None
        Last plan (Z (L+1, N), U (L, m)).
    estimator : DisturbanceEstimator or None
        The disturbance estimator (``offset_free``).
    disturbance_ : ndarray (m,) or None
        Its estimate d̂ at the last call (None without ``offset_free``).
    state_constraints_ : tuple of ndarray or None
        The state rows (G (r, n), h (r,)) as given (bounds included, before ``backoff``).
    last_slack : float
        The largest violation of the state rows by the last accepted plan's prediction (0:
        inside; NaN after a failed solve).
    last_kkt_residual : float
        Box-QP optimality residual of the last answer (see ``kkt_tol``), with the attributes
        of :class:`~koopctl.controllers.Controller`; ``last_iterations`` is the plugin's count,
        −1 for plugins that report none (DAQP).

    Raises
    ------
    NotFittedError, ValueError, ShapeError, TypeError
        Unfitted model, horizon < 1, non-PSD Q, R not positive definite, low > high, wrong
        sizes, unknown solver or schedule.
    """

    def __init__(
        self,
        model: Any,
        horizon: int,
        Q: Any,
        R: Any,
        bounds: Optional[tuple[Any, Any]] = None,
        solver: str = "daqp",
        solver_options: Optional[dict[str, Any]] = None,
        terminal: Union[str, Any] = "dare",
        Q_lift: Any = None,
        on_failure: str = "fallback",
        kkt_tol: float = 1e-6,
        schedule: str = "plan",
        initial_iterations: int = 5,
        compile: bool = False,
        offset_free: Any = False,
        state_bounds: Optional[tuple[Any, Any]] = None,
        state_constraints: Optional[tuple[Any, Any]] = None,
        soft: Optional[float] = DEFAULT_SOFT,
        backoff: Any = 0.0,
        reference: Any = None,
        target: str = "hold",
    ) -> None:
        self.model = check_model(model)
        horizon = check_positive_int(horizon, "horizon")
        if schedule not in _SCHEDULES:
            raise ValueError(f"schedule must be one of {_SCHEDULES}, got {schedule!r}")
        self.schedule = schedule
        self.initial_iterations = check_positive_int(initial_iterations, "initial_iterations")
        _, _, Qlift, Rs = _koopman_weights(self.model, Q, R, Q_lift)
        terminal = _check_terminal(terminal)
        if isinstance(terminal, str) and terminal == "dare":
            try:  # no stabilising solution: the problem falls back and warns, as before
                dare = solve_dare(*self.model.equilibrium_linearisation(), Qlift, Rs)
            except SolverError:
                dare = None
            if dare is not None and _dare_misses_state(self.model, dare,
                                                       "LinearMPC(terminal='dare')"):
                terminal = "stage"  # warned; an accepted DARE is solved again by the problem
        m, N = self.model.n_input_, self.model.n_lift_
        self.n_state, self.n_input = self.model.n_state_, m
        self.bounds_ = input_bounds(bounds, m)
        u0 = self.model.u0_
        self.time_varying = not self.model.is_linear
        v_bounds = (self.bounds_[0] - u0, self.bounds_[1] - u0)
        rows = _state_rows(self, state_bounds, state_constraints, backoff)
        con_kw = {} if rows is None else dict(state_constraints=rows, soft=soft,
                                              constraint_output=_predicted_state(self.model))
        if self.time_varying and Q_lift is None:
            # the same cost zᵀ CᵀQC z written on the output C z: a p = n output instead of N
            # makes the per-sample condensing several times cheaper
            Qs, _, _, _ = _koopman_weights(self.model, Q, R, None)
            zs = ca.SX.sym("z", N)
            h = ca.Function("state_error", [zs], [ca.mtimes(ca.DM(self.model.C_), zs)], ["z"], ["e"])
            if isinstance(terminal, str) and terminal == "stage":
                terminal = Qlift
            ocp = OptimalControlProblem(_lifted_dynamics(self.model), horizon, Qs, Rs, cost_output=h,
                                        terminal=terminal, bounds=v_bounds,
                                        reference=reference is not None, **con_kw)
            ref_output = "state"
        else:
            ocp = OptimalControlProblem(_lifted_dynamics(self.model), horizon, Qlift, Rs,
                                        terminal=terminal, bounds=v_bounds,
                                        reference=reference is not None, **con_kw)
            ref_output = "lift"
        vb = {} if offset_free is False else {"variable_bounds": True}
        if self.time_varying:
            self.transcription = ocp.scheduled_qp(solver=solver, solver_options=solver_options, kkt_tol=kkt_tol,
                                       **vb)
        else:
            self.transcription = ocp.condensed_qp(solver=solver, solver_options=solver_options, kkt_tol=kkt_tol,
                                       **vb)
        self._lift_f = model_functions(self.model)["lift"]
        self._lift = _Buffered(self._lift_f)
        self._rollout = self._rollout_f = None
        if self.time_varying and horizon > 1:  # the schedule's rollout, on MX (whole matrices)
            step = self.model.form_.function("dynamics", ca.MX)
            self._rollout_f = step.mapaccum(horizon - 1)
            self._rollout = _Buffered(self._rollout_f)
        self._setup_plan(ocp, u0, on_failure)
        self._setup_offset_free(offset_free, "lifted", self.transcription)
        Qt = None if Q is None else state_weights(self.model, Q, R)[0]
        self._setup_reference(reference, "lifted", ref_output, Qt, target)
        if compile:
            from .codegen import compile_controller

            compile_controller(self)

    def _control(self, x: np.ndarray) -> np.ndarray:
        if self._fused is not None and self._plan_W is not None:
            return self._fused_control(x)
        z0 = self._lift(x)[0].copy() if self.estimator is None else self._observe(x)
        ref = self._next_reference()
        if self.time_varying:
            return self._control_ltv(z0, ref)
        m, L = self.n_input, self.ocp.horizon
        prev = self._plan_W
        w_guess = np.zeros(L * m) if prev is None else np.concatenate((prev.ravel()[m:], prev[-1]))
        w, ok, status, it, resid, _ = self.transcription.solve_vec(z0, w_guess, *self.ocp.reference_args(ref))
        self.last_iterations = it
        self.last_status = status
        self.last_kkt_residual = resid
        if ok:
            np.minimum(np.maximum(w, self.transcription.lbx, out=w), self.transcription.ubx, out=w)  # round-off ≤ kkt_tol
            # the predicted states are computed only when the plan is read or shifted (about
            # an eighth of a sample's time otherwise, at N = 24, L = 30)
            self._plan_W, self._plan_S, self._plan_z0 = w.reshape(L, m), None, z0
            self.last_success = True
            if self.state_constraints_ is not None:
                self.last_slack = self.transcription.slack(z0, w)
            return self._applied(self._plan_W[0])
        return self._fallback(status, self._shifted())

    def _states(self) -> Optional[np.ndarray]:
        if self._plan_S is None and self._plan_W is not None:  # the condensed QP's plan
            self._plan_S = self.transcription.predict(self._plan_z0, self._plan_W.ravel())
        return self._plan_S

    def _control_ltv(self, z0: np.ndarray, ref: Optional[StageReference] = None) -> np.ndarray:
        """One LTV QP (more at the first sample) along the schedule of the bilinear model's B_k."""
        L = self.ocp.horizon
        shifted = self._shifted()
        if self.schedule == "frozen" or shifted is None:
            sched = np.tile(z0, (L, 1))
        else:
            sched = self._schedule(z0, shifted[1])
        W_guess = None if shifted is None else shifted[1]
        n_solves = self.initial_iterations if (shifted is None and self.schedule == "plan") else 1
        best, iters, sol = None, 0, None
        for i in range(n_solves):
            if i > 0:
                sched, W_guess = self._schedule(z0, best.W), best.W
            sol = self.transcription.solve(z0, sched, W_guess, **_ref_kw(ref))
            iters += max(sol.iterations, 0)
            if not sol.success:
                break
            change = np.inf if best is None else float(np.max(np.abs(sol.W - best.W)))
            best = sol
            if change < 1e-8:
                break
        self.last_iterations = iters
        self.last_kkt_residual = sol.kkt_residual
        if best is None:
            return self._fallback(sol.status, shifted)
        return self._accept(best)

    def _schedule(self, z0: np.ndarray, W: np.ndarray) -> np.ndarray:
        """z̄_0 .. z̄_{L−1}: the model's rollout of the inputs W (L, m) from z0."""
        if self._rollout is None:
            return z0[None, :].copy()
        Z = self._rollout(z0, W[:-1])[0].reshape(-1, z0.size)
        return np.vstack([z0, Z])

    # ------------------------------------------------------------------ protocol
    @property
    def _kkt_tol(self) -> float:
        return self.transcription.kkt_tol

    def _qp_label(self) -> str:
        return f"{type(self.transcription).__name__} ({self.transcription.solver})"

    def sample_functions(self) -> dict[str, SamplePart]:
        """Lift, dynamics, the schedule's rollout (bilinear), the QP and the fused sample."""
        parts = {"lift": SamplePart(self._lift_f),
                 "dynamics": SamplePart(self.ocp.sample_functions()["dynamics"])}
        if self._rollout_f is not None:
            parts["schedule rollout"] = SamplePart(self._rollout_f)
        parts[self._qp_label()] = SamplePart(self.transcription.sample_functions()["qp"], self.transcription.solver)
        try:
            self._check_steppable()
        except NotImplementedError:
            return parts
        parts["fused sample"] = SamplePart(self._sample_function(), self.transcription.solver)
        return parts

    def use_compiled(self, calls: dict[str, Any]) -> None:
        calls = dict(calls)
        if "dynamics" in calls:
            self.ocp.use_compiled({"dynamics": calls.pop("dynamics")})
        if self._qp_label() in calls:
            self.transcription.use_compiled({"qp": calls.pop(self._qp_label())})
        use_calls(self, calls, {"lift": "_lift", "schedule rollout": "_rollout",
                                "fused sample": "_fused"})

    def _sample_graph(self, x: ca.MX, Wl: ca.MX, refs: Any = (), box: Any = None
                      ) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
        ocp = self.ocp
        L = ocp.horizon
        lo, hi = ocp.bounds if box is None else box
        Wfb = _clip(Wl, lo, hi)
        z0 = self._lift_f(x)
        qp = self.transcription
        qp_f = qp.sample_functions()["qp"]
        box_args = () if box is None else box
        if box is not None and self.time_varying:  # (Python: the shifted plan, in the moved box)
            Wl = Wfb
        if not self.time_varying:
            W, g, r = qp_f(z0, Wl, *refs, *box_args)
            ok = ca.logic_and(r <= qp.kkt_tol, _finite(W, g))
            Wc = _clip(W, lo, hi)
            S = qp.predict_symbolic(z0, ca.vec(Wc))
        else:
            if self.schedule == "frozen" or L == 1:
                sched = ca.repmat(z0, 1, L)
            else:
                sched = ca.horzcat(z0, self._rollout_f(z0, Wl[:, :L - 1]))
            W, S, _, r = qp_f(z0, sched, Wl, *refs, *box_args)
            ok = ca.logic_and(r <= qp.kkt_tol, _finite(W, S))
            Wc = _clip(W, lo, hi)
        return ca.if_else(ok, Wc, Wfb), ok, r, S

    qp = deprecated_alias("transcription", "qp")

    def __repr__(self) -> str:
        return f"LinearMPC({self.model!r}, horizon={self.ocp.horizon}, solver={self.transcription.solver!r})"


@_shared_doc
class NonlinearMPC(_PlanController):
    """Nonlinear MPC with the model's own nonlinear step, in one of two predictions.

    ``prediction="relift"`` (the state re-lifted every stage): from the measured x::

        min Σ_{k<L} (x_k − x*)ᵀ Q (x_k − x*) + v_kᵀ R v_k + (terminal term at x_L)
        s.t. x_{k+1} = x* + C F(z(x_k), v_k),  z(x) = Ψ(x) − Ψ(x*),
             u_min − u0 ≤ v_k ≤ u_max − u0,

    (``model.to_casadi(ca.MX)["step"]``: see :func:`~koopctl.controllers.base.model_functions`),
    with F the model form's lifted step. ``prediction="lifted"`` (the state lifted once and
    rolled forward in z): from z_0 = z(x),

        min Σ_{k<L} (C z_k)ᵀ Q (C z_k) + v_kᵀ R v_k + (terminal term at z_L)
        s.t. z_{k+1} = F(z_k, v_k),  u_min − u0 ≤ v_k ≤ u_max − u0,

    the Koopman NMPC of Folkestad and Burdick for a bilinear F. For a linear F it is the
    problem :class:`LinearMPC` solves; for a bilinear F it is a smooth NLP in z that the
    real-time iteration below solves. The default, ``prediction=None``, is ``"lifted"`` for a
    model whose step is not linear (bilinear) and ``"relift"`` for a linear one: the lift of
    a predicted state is only meaningful near the data, and re-lifting each stage gave a
    bilinear model a fragile swing-up (see the README's bilinear section), while a linear
    lift rolled forward in z is plain linear MPC.

    The terminal term is ``terminal``; with ``terminal="dare"`` (P the DARE solution of the
    lifted cost Cᵀ Q C for (A, B) at the goal) the relift problem for the identity lift (DMD)
    is exactly :class:`LinearMPC`'s.

    Three modes solve it:

    - ``"rti"`` (default, fast): the real-time iteration — one Gauss–Newton SQP step per sample
      on the condensed QP linearised along the previous plan shifted by one sample (as
      acados does; by default along the rollout of its inputs from the measured state, see
      ``shooting``), with an Armijo line search on the exact objective, solved by a QP plugin
      (``solver``, default ``"daqp"``). After :meth:`reset` the first sample iterates up to
      ``initial_iterations`` SQP steps from each of ``n_starts`` initial plans, until the step
      ‖δv‖∞ is below ``tol``, and keeps the cheapest. ``last_iterations`` is the number of SQP
      steps taken.
    - ``"sqp"`` (converged, fast): sequential quadratic programming to convergence on the
      single-shooting problem (:class:`~koopctl.controllers.SequentialQP`): the real-time
      iteration's condensed QP step with the **exact** Hessian of the objective (assembled from
      the stage structure: the Gauss–Newton part plus the second derivatives of the dynamics
      weighted by the rollout's adjoint; where it is not positive definite, the inputs held
      at a bound by the gradient are fixed and the rest's eigenvalues reflected), an Armijo line
      search on the exact objective, solved by a QP plugin (``solver``, default ``"daqp"``),
      warm-started with the shifted plan (``n_starts`` plans at the first sample). It stops
      when a full QP step ‖δv‖∞ is at most ``tol``; reaching ``sqp_iterations`` steps
      (``initial_iterations`` at the first sample) first, a failed QP or a line search without
      descent is a failure (``last_success`` False, the reason in ``last_status``) handled by
      the fallback below. ``last_iterations`` is the number of QP steps. It converges to the
      same local solution as ``"converged"`` in a few steps where the Gauss–Newton iteration
      (``hessian="gauss-newton"``) needs tens to hundreds; with ``compile=True`` its per-step
      Functions run compiled. Measured against IPOPT in ``studies/nmpc_solvers.py``.
    - ``"converged"`` (reference): solved to convergence by an NLP plugin (``solver``,
      default ``"ipopt"``), warm-started with the shifted plan (``n_starts`` plans at the first
      sample): single shooting by default (inputs × time variables;
      :class:`~koopctl.controllers.SingleShooting`), or multiple shooting (states × time and
      inputs × time; :class:`~koopctl.controllers.MultipleShooting`) with
      ``shooting="multiple"``, both with the exact Hessian. ``last_iterations`` is the NLP's
      iteration count. On a learned lift multiple shooting is somewhat faster per sample but
      IPOPT often declares local infeasibility there (the state variables leave the region the
      model was trained on); single shooting converges in a few iterations per sample
      (times per step: ``studies/nmpc_solvers.py``, ``docs/figures/nmpc_solvers/summary.csv``).

    Fallback on failure (a failed QP step or NLP solve): the previous plan shifted by one
    sample; with no previous plan, u0 projected onto the bounds. ``on_failure="raise"`` raises
    :class:`~koopctl.SolverError`.

    State constraints (``state_bounds``, ``state_constraints``) act on the predicted state
    (x_k itself for ``"relift"``, x* + C z_k for ``"lifted"``), k = 1 .. L, in every mode: rows
    of the step QPs of ``"rti"`` and ``"sqp"``, NLP constraints of ``"converged"``.

    Parameters
    ----------
    model : KoopmanModel
        A fitted model, linear or bilinear form.
    horizon : int
        Prediction horizon L ≥ 1.
    Q : array_like, (n, n) or (n,)
        State weight on x − x* (PSD).
    R : array_like, (m, m) or (m,)
        Input weight (positive definite).
    bounds : pair of array_like ((m,), (m,)), optional
        Input bounds ``(low, high)`` in input units u.
    mode : {"rti", "sqp", "converged"}
    solver : str, optional
        QP plugin for ``"rti"`` and ``"sqp"`` (default ``"daqp"``), NLP plugin for
        ``"converged"`` (default ``"ipopt"``).
    solver_options : dict, optional
        Merged over the plugin's defaults (:data:`~koopctl.controllers.QP_SOLVER_OPTIONS`,
        :data:`~koopctl.controllers.NLP_SOLVER_OPTIONS`).
    terminal : {"dare", "stage", "none"} or array_like (N, N)
        ``"dare"`` (default): z(x_L)ᵀ P z(x_L) with P the lifted DARE solution (the lifted LQR
        cost-to-go; with it the identity lift gives exactly :class:`LinearMPC`). ``"stage"``:
        Q on x_L − x*, the DKRC paper's z_Lᵀ CᵀQC z_L read out in the state. A matrix: weight
        on z(x_L). Which is better depends on the model: a weakly controllable lifted mode with
        ``|λ| > 1`` gives P huge eigenvalues that then dominate the objective (the shipped
        linear DKRC pendulum model does better with ``"stage"``), while the DKRC lander lands
        with ``"dare"`` and not with ``"stage"`` (``studies/lunar_lander.py``). When
        the DARE has no stabilising solution, or its gain fails :class:`LQR`'s test (the
        model's state closed loop unstable under it while the lifted A has unstable modes the
        state linearisation does not have), the default falls back to ``"stage"`` with a
        :class:`~koopctl.TerminalWeightWarning`.
    sqp_iterations : int, optional
        SQP steps per sample in ``"rti"`` mode (default 1: the real-time iteration); the most
        SQP steps per sample in ``"sqp"`` mode (default 50).
    initial_iterations : int
        Maximum SQP steps at the first sample after :meth:`reset` (``"rti"`` and ``"sqp"``
        modes, for each of the ``n_starts`` plans).
    tol : float
        Step size ‖δv‖∞ that ends the initial iterations (``"rti"``) or, at every sample, the
        iteration (``"sqp"``: converged).
    shooting : {"single", "multiple"}
        ``"rti"`` mode: linearise along the rollout of the shifted inputs from the measured
        state (default; keeps a learned model where it was trained) or along the shifted
        predicted states with gaps (acados' multiple-shooting RTI); see
        :class:`~koopctl.controllers.RealTimeIteration`. ``"converged"`` mode: the NLP's
        transcription (see above).
    line_search : bool
        ``"rti"`` with single shooting: backtrack each SQP step on the exact objective
        (Armijo); see :meth:`~koopctl.controllers.RealTimeIteration.step`.
    n_starts : int
        Initial plans tried at the first sample after :meth:`reset` (1: v = 0; 2: also the
        upper bound held over the horizon; 3: also the lower bound; 4 (default): also the
        closed loop of the model's :class:`LQR` with the same Q and R, v_k = −K z(s_k) clipped
        to the bounds, rolled out through the prediction over the horizon); the lowest-cost
        solution is kept (more starts avoid poor local plans at the first sample). The fourth
        is there for open-loop unstable systems: holding an input for L samples drives the
        model far from its data (on InvertedPendulum-v5 a cubic relift's rollouts reached
        non-finite values or costs 1e7), where the iteration failed or converged to a plan
        that lets the system fall, while the LQR's closed loop stays near the goal
        (``studies/new_system.py``). Where the model has no stabilising LQR gain, that start is
        left out.
    on_failure : {"fallback", "raise"}
    kkt_tol : float
        Largest accepted box-QP residual of an SQP step.
    prediction : {None, "relift", "lifted"}
        How the horizon is predicted (see above); None chooses by the model's form.
    hessian : {None, "exact", "gauss-newton"}
        ``"sqp"`` mode's Hessian (None: ``"exact"``), and ``"rti"``'s with a ``stage_cost``
        (None: ``"gauss-newton"``, see ``stage_cost``); the other modes have their own (None).
    compile : bool
        Generate the per-sample Functions (lift, dynamics, line-search objective, the real-time
        iteration, or the SQP's data Function, with its QP when the plugin generates code:
        ``"daqp"`` and ``"qrqp"`` do; not the NLP of ``"converged"``) as C, compile
        them with the system compiler and call the compiled libraries (cached on disk; see
        :mod:`koopctl.controllers.codegen`). Without a compiler, or for a plugin CasADi cannot
        generate, a warning says so and that part runs interpreted (``compiled_`` False).
    %(shared)s
    stage_cost : casadi.Function or callable, optional
        ℓ(x̂, u) -> scalar replacing the quadratic stage cost, written in CasADi operations on
        the predicted state x̂ (n, 1) and the input u (m, 1) (SX or MX in, no numpy), e.g. a
        preset's ``env.stage_cost()``. Q and R still define the terminal weight. Solved in
        every mode: ``"converged"`` hands ℓ to the NLP solver; ``"sqp"`` and ``"rti"`` use the
        SQP of :class:`~koopctl.controllers.SequentialQP` with ℓ's derivatives (gradient by the
        adjoint; Hessian ``hessian``), ``"rti"`` taking ``sqp_iterations`` (default 1) steps a
        sample. A general ℓ has no Gauss–Newton Hessian (that needs a least-squares cost): the
        Hessian is ℓ's own, through the linearised dynamics (``hessian="gauss-newton"``, the
        generalised Gauss–Newton Hessian) or with the dynamics' curvature as well
        (``"exact"``, the default for ``mode="sqp"``); either may be indefinite (θ² read
        through atan2 is not convex in (cos θ, sin θ) away from upright) and is made positive
        definite by the SQP's eigenvalue floor. For ``mode="rti"`` the default is
        ``"gauss-newton"``: on the shipped bilinear DKRC pendulum model the exact Hessian
        left θ̇ oscillating near upright (see ``studies/constrained_tracking.py``). Excludes
        ``reference``.
    Attributes
    ----------
    targets_ : list of (ndarray, TargetSolution)
        With a reference: the last sample's references r(k .. k + L) and their targets.
    prediction : str
        The prediction in use.
    ocp : OptimalControlProblem
        The formulation (in x and v for ``"relift"``, in z and v for ``"lifted"``).
    transcription : RealTimeIteration, SequentialQP, SingleShooting or MultipleShooting
    P_ : ndarray, (N, N) or None
        The lifted DARE solution (``terminal="dare"``; None when it had no stabilising
        solution, or one whose gain fails the test above, and the stage weight was used
        instead, with a
        :class:`~koopctl.TerminalWeightWarning`).
    bounds_ : tuple of ndarray
    plan_ : tuple of ndarray or None
        Last plan (X (L+1, n), U (L, m)); for ``"lifted"`` the states are read out of the
        predicted z, x = x* + C z.
    estimator : DisturbanceEstimator or None
        The disturbance estimator (``offset_free``).
    disturbance_ : ndarray (m,) or None
        Its estimate d̂ at the last call (None without ``offset_free``).
    state_constraints_ : tuple of ndarray or None
        The state rows (G (r, n), h (r,)) as given (bounds included, before ``backoff``).
    last_slack : float
        The largest violation of the state rows by the last accepted plan's prediction (0:
        inside; NaN after a failed solve).
    last_kkt_residual : float
        Box-QP residual of the last SQP step (``"rti"``), the scaled projected gradient of the
        objective at the last linearisation point (``"sqp"``), NaN in ``"converged"`` mode.
    """

    def __init__(
        self,
        model: Any,
        horizon: int,
        Q: Any,
        R: Any,
        bounds: Optional[tuple[Any, Any]] = None,
        mode: str = "rti",
        solver: Optional[str] = None,
        solver_options: Optional[dict[str, Any]] = None,
        terminal: Union[str, Any] = "dare",
        sqp_iterations: Optional[int] = None,
        initial_iterations: int = 20,
        tol: float = 1e-6,
        shooting: str = "single",
        line_search: bool = True,
        n_starts: int = 4,
        on_failure: str = "fallback",
        kkt_tol: float = 1e-6,
        prediction: Optional[str] = None,
        hessian: Optional[str] = None,
        compile: bool = False,
        offset_free: Any = False,
        state_bounds: Optional[tuple[Any, Any]] = None,
        state_constraints: Optional[tuple[Any, Any]] = None,
        soft: Optional[float] = DEFAULT_SOFT,
        backoff: Any = 0.0,
        reference: Any = None,
        target: str = "hold",
        stage_cost: Any = None,
    ) -> None:
        self.model = check_model(model)
        horizon = check_positive_int(horizon, "horizon")
        if stage_cost is not None and reference is not None:
            raise ValueError("stage_cost and reference exclude each other: a general stage cost "
                             "ℓ(x̂, u) has no reference input (write the reference into ℓ), and "
                             "the reference applies to the quadratic default")
        self._rti_sqp = stage_cost is not None and mode == "rti"
        if prediction is None:
            prediction = "relift" if self.model.is_linear else "lifted"
        if prediction not in _PREDICTIONS:
            raise ValueError(f"prediction must be None or one of {_PREDICTIONS}, got {prediction!r}")
        self.prediction = prediction
        if mode not in _MODES:
            raise ValueError(f"mode must be one of {_MODES}, got {mode!r}")
        if shooting not in ("single", "multiple"):
            raise ValueError(f"shooting must be 'single' or 'multiple', got {shooting!r}")
        self.mode = mode
        self.shooting = shooting
        self.line_search = bool(line_search) and shooting == "single"
        self.n_starts = check_positive_int(n_starts, "n_starts")
        if self.n_starts > 4:
            raise ValueError(f"n_starts must be 1, 2, 3 or 4, got {self.n_starts}")
        if sqp_iterations is None:
            sqp_iterations = _SQP_MAX_ITERATIONS if mode == "sqp" else 1
        self.sqp_iterations = check_positive_int(sqp_iterations, "sqp_iterations")
        if hessian is None:
            hessian = "exact" if mode == "sqp" else "gauss-newton"
        if hessian not in HESSIANS:
            raise ValueError(f"hessian must be None or one of {HESSIANS}, got {hessian!r}")
        if self._rti_sqp and shooting != "single":
            raise ValueError("stage_cost in mode='rti' takes single-shooting SQP steps; use "
                             "shooting='single' (or mode='converged' with shooting='multiple')")
        if mode != "sqp" and hessian != "gauss-newton" and not self._rti_sqp:
            raise ValueError(f"hessian={hessian!r} needs mode='sqp' (mode={mode!r} has its own: the "
                             "real-time iteration's Gauss–Newton Hessian, the NLP solver's for "
                             "'converged')")
        if mode == "sqp" and shooting != "single":
            raise ValueError("mode='sqp' iterates single-shooting steps; use shooting='single' "
                             "(or mode='converged' with shooting='multiple')")
        self.hessian = hessian
        self.initial_iterations = check_positive_int(initial_iterations, "initial_iterations")
        self.tol = float(tol)
        Qs, _, Qlift, Rs = _koopman_weights(self.model, Q, R, None)
        terminal = _check_terminal(terminal)
        n, m = self.model.n_state_, self.model.n_input_
        self.n_state, self.n_input = n, m
        self.bounds_ = input_bounds(bounds, m)
        u0, goal = self.model.u0_, self.model.goal_
        ell = None if stage_cost is None else _stage_cost_function(stage_cost, goal, u0)
        self.stage_cost = stage_cost
        fns = model_functions(self.model)
        self._lift_f = fns["lift"]
        self._lift = _Buffered(self._lift_f)
        A, B = self.model.equilibrium_linearisation()
        self.P_ = None
        v_bounds = (self.bounds_[0] - u0, self.bounds_[1] - u0)
        rows = _state_rows(self, state_bounds, state_constraints, backoff)
        con_kw = {} if rows is None else dict(state_constraints=rows, soft=soft)
        if rows is not None and prediction == "lifted":
            con_kw["constraint_output"] = _predicted_state(self.model)
        if prediction == "relift":
            x = ca.MX.sym("x", n)
            v = ca.MX.sym("v", m)
            f = ca.Function("dynamics", [x, v], [fns["step"](x, v + ca.DM(u0))], ["x", "v"],
                            ["x_next"])
            xs = ca.SX.sym("x", n)
            h = ca.Function("state_error", [xs], [xs - ca.DM(goal)], ["x"], ["e"])
            if isinstance(terminal, str) and terminal == "dare":
                dare = _terminal_dare_for_state(self.model, A, B, Qlift, Rs,
                                                "NonlinearMPC(terminal='dare')")
                terminal = "stage" if dare is None else terminal  # none, or one for the extra modes: warned
            if isinstance(terminal, str) and terminal == "dare":
                self.P_ = dare.P
                term_kw = dict(terminal=self.P_, terminal_output=fns["lift"])
            elif isinstance(terminal, str):
                term_kw = dict(terminal=terminal)
            else:
                term_kw = dict(terminal=terminal, terminal_output=fns["lift"])
            ocp = OptimalControlProblem(f, horizon, Qs, Rs, cost_output=h, equilibrium=goal,
                                        bounds=v_bounds, reference=reference is not None,
                                        stage_cost=ell, **term_kw, **con_kw)
        else:
            N = self.model.n_lift_
            zs = ca.SX.sym("z", N)
            h = ca.Function("state_error", [zs], [ca.mtimes(ca.DM(self.model.C_), zs)], ["z"], ["e"])
            dare = None
            if isinstance(terminal, str) and terminal == "dare":
                dare = _terminal_dare_for_state(self.model, A, B, Qlift, Rs,
                                                "NonlinearMPC(terminal='dare')")
                terminal = "stage" if dare is None else terminal  # none, or one for the extra modes: warned
            if dare is not None:
                self.P_ = dare.P
                term_kw = dict(terminal=self.P_)
            else:
                term_kw = dict(terminal=terminal)
            # the real-time iteration and the SQP linearise and roll out in MX dense products
            # (the same values), the SQP's exact Hessian from the form's curvature; "converged"
            # keeps the SX step its NLP solver differentiates
            fast = _lifted_linearisation(self.model) if mode in ("rti", "sqp") else {}
            if hessian == "gauss-newton":
                fast.pop("curvature", None)   # (no second derivatives needed)
            trajectory = fast.pop("trajectory_linearisation", None)
            if trajectory is not None and (mode == "sqp" or self._rti_sqp):   # (the SQP's)
                fast["trajectory_linearisation"] = trajectory(horizon)
            dyn = fast.pop("dynamics", None) or _lifted_dynamics(self.model)
            ocp = OptimalControlProblem(dyn, horizon, Qs, Rs,
                                        cost_output=h, bounds=v_bounds,
                                        reference=reference is not None, stage_cost=ell, **term_kw,
                                        **con_kw, **fast)
        vb = {} if offset_free is False else {"variable_bounds": True}
        if mode == "sqp" or self._rti_sqp:
            self.transcription = ocp.sequential_qp(solver=solver or "daqp",
                                                   solver_options=solver_options,
                                                   kkt_tol=kkt_tol, hessian=hessian, **vb)
        elif mode == "rti":
            self.transcription = ocp.real_time_iteration(
                solver=solver or "daqp", solver_options=solver_options, kkt_tol=kkt_tol,
                shooting=shooting, **vb)
        elif shooting == "single":
            self.transcription = ocp.single_shooting(solver=solver or "ipopt",
                                                     solver_options=solver_options, **vb)
        else:
            self.transcription = ocp.multiple_shooting(solver=solver or "ipopt",
                                                       solver_options=solver_options, **vb)
        self._setup_plan(ocp, u0, on_failure)
        self._setup_offset_free(offset_free, prediction, self.transcription)
        self._start_gain: Optional[np.ndarray] = None
        if self.n_starts > 3:
            try:
                self._start_gain = LQR(self.model, Q, R).K_  # v = −K z
            except SolverError:  # no stabilising gain: the open-loop starts only
                pass
        self._setup_reference(reference, prediction, "state", Qs, target)
        if compile:
            from .codegen import compile_controller

            compile_controller(self)

    def _first_guesses(self, s0: np.ndarray) -> list[np.ndarray]:
        """Input plans (L, m) tried at the first sample from the OCP state s0: v = 0, each
        finite bound held, the LQR's closed loop (see ``n_starts``)."""
        L, m = self.ocp.horizon, self.n_input
        cands = [np.zeros((L, m))]
        for side in (self._v_hi, self._v_lo):
            if np.all(np.isfinite(side)):
                cands.append(np.tile(side, (L, 1)))
        cands = cands[: min(self.n_starts, 3)]
        if self._start_gain is not None:
            cands.append(self._closed_loop_plan(s0))
        return cands

    def _closed_loop_plan(self, s0: np.ndarray) -> np.ndarray:
        """v_k = −K z(s_k) clipped to the bounds along the prediction from s0 (zeros once the
        rollout is no longer finite)."""
        L, m = self.ocp.horizon, self.n_input
        W = np.zeros((L, m))
        s = s0
        for k in range(L):
            z = s if self.prediction == "lifted" else self._lift(s)[0]
            if not np.all(np.isfinite(z)):
                break
            W[k] = np.clip(-self._start_gain @ z, self._v_lo, self._v_hi)
            s = np.asarray(self.ocp.dynamics(s, W[k]), dtype=float).ravel()
        return W

    def _solve_from(self, x: np.ndarray, W0: np.ndarray, S0: Optional[np.ndarray],
                    max_it: int, first: bool, ref: Optional[StageReference] = None
                    ) -> tuple[Optional[OCPSolution], OCPSolution, int]:
        """(accepted solution or None, last solution, iterations) from one initial plan."""
        if self.mode == "converged":
            if S0 is None:
                S0 = self.ocp.rollout(x, W0)
            sol = self.transcription.solve(x, S0, W0, **_ref_kw(ref))
            return (sol if sol.success else None), sol, max(sol.iterations, 0)
        if self.mode == "sqp" or self._rti_sqp:
            kw = dict(accept_unconverged=True) if self._rti_sqp else {}
            sol = self.transcription.solve(x, W0, max_iterations=max_it, tol=self.tol,
                                           **_ref_kw(ref), **kw)
            return (sol if sol.success else None), sol, sol.iterations
        S, W = S0, W0
        accepted = None
        it = 0
        for it in range(1, max_it + 1):
            sol = self.transcription.step(x, W, S, line_search=self.line_search, **_ref_kw(ref))
            if not sol.success:
                break
            accepted = sol
            S, W = sol.S, sol.W
            if first and sol.extra["step_norm"] <= self.tol:
                break
        return accepted, sol, it

    def _control(self, x: np.ndarray) -> np.ndarray:
        if self._fused is not None and self._plan_W is not None:
            return self._fused_control(x)
        ocp = self.ocp
        if self.estimator is not None:
            x = self._observe(x)  # the estimate ẑ or x̂, in the OCP's state space
        elif self.prediction == "lifted":
            x = self._lift(x)[0].copy()  # the OCP's state is z
        ref = self._next_reference()
        shifted = None
        if self._plan_W is None:
            best, last, iters = None, None, 0
            for W0 in self._first_guesses(x):
                S0 = ocp.rollout(x, W0) if self.shooting == "multiple" else None
                acc, last, it = self._solve_from(x, W0, S0, self.initial_iterations, True, ref)
                iters += it
                if acc is not None and (best is None or acc.cost < best.cost):
                    best = acc
        else:
            shifted = self._shifted()
            S0, W0 = shifted
            best, last, iters = self._solve_from(x, W0, S0, self.sqp_iterations, False, ref)
        self.last_iterations = int(iters)
        self.last_kkt_residual = last.kkt_residual
        if best is None:  # (an earlier successful step of the initial iterations is kept)
            return self._fallback(last.status, shifted)
        if self.mode == "converged":
            best.W = np.clip(best.W, self._v_lo, self._v_hi)  # the NLP's bound round-off (≤ 1e-6)
        return self._accept(best)

    @property
    def plan_(self) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """The current plan (X (L+1, n) predicted states, U (L, m) inputs u), or None."""
        plan = super().plan_
        if plan is None or self.prediction == "relift":
            return plan
        return self.model.goal_ + plan[0] @ self.model.C_.T, plan[1]

    # ------------------------------------------------------------------ protocol
    _fused_iterations = 1

    @property
    def _kkt_tol(self) -> float:
        return self.transcription.kkt_tol

    def _tr_roles(self) -> dict[str, str]:
        """This mode's transcription parts: label -> the transcription's role."""
        tr = self.transcription
        if self.mode == "rti" and not self._rti_sqp:
            return {"line-search objective": "objective", f"RealTimeIteration ({tr.solver})": "qp"}
        if self.mode == "sqp" or self._rti_sqp:
            return {"SQP data": "data", "line-search objective": "objective",
                    f"SequentialQP ({tr.solver})": "qp"}
        return {}

    def sample_functions(self) -> dict[str, SamplePart]:
        """Lift, dynamics, the transcription's Functions (RTI, SQP) and, when the sample is one
        Function (RTI, single shooting, one SQP step), the fused sample."""
        parts = {"lift": SamplePart(self._lift_f),
                 "dynamics": SamplePart(self.ocp.sample_functions()["dynamics"])}
        tr = self.transcription
        fs = tr.sample_functions() if self.mode != "converged" else {}
        for label, role in self._tr_roles().items():
            parts[label] = SamplePart(fs[role], tr.solver if role == "qp" else None)
        try:
            self._check_steppable()
        except NotImplementedError:
            return parts
        parts["fused sample"] = SamplePart(self._sample_function(), tr.solver)
        return parts

    def use_compiled(self, calls: dict[str, Any]) -> None:
        calls = dict(calls)
        if "dynamics" in calls:
            self.ocp.use_compiled({"dynamics": calls.pop("dynamics")})
        roles = self._tr_roles()
        tr_calls = {roles[k]: calls.pop(k) for k in list(calls) if k in roles}
        if tr_calls:
            self.transcription.use_compiled(tr_calls)
        use_calls(self, calls, {"lift": "_lift", "fused sample": "_fused"})

    def interpreted_parts(self) -> list[str]:
        if self.mode == "converged":
            return ["NonlinearMPC(mode='converged', compile=True): the NLP solver is not "
                    "generated; only the lift and the dynamics are compiled"]
        return []

    def _check_steppable(self, export: bool = False) -> None:
        super()._check_steppable(export)
        if self._rti_sqp:
            raise NotImplementedError("no one-Function step for a NonlinearMPC with a stage_cost "
                                      "yet (its SQP step convexifies the Hessian in numpy); "
                                      "compile=True compiles the SQP's Functions")
        if self.mode != "rti" or self.shooting != "single" or self.sqp_iterations != 1:
            raise NotImplementedError("a one-Function step exists for NonlinearMPC(mode='rti', "
                                      "shooting='single', sqp_iterations=1) only")

    def _sample_graph(self, x: ca.MX, Wl: ca.MX, refs: Any = (), box: Any = None
                      ) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
        self._check_steppable(export=box is not None)
        tr, ocp = self.transcription, self.ocp
        m, L = self.n_input, ocp.horizon
        lo, hi = ocp.bounds if box is None else box
        Wfb = _clip(Wl, lo, hi)
        box_args = () if box is None else box
        if box is not None:  # (Python: the shifted plan, in the moved box)
            Wl = Wfb
        n_s = ocp.n_state
        s0 = self._lift_f(x) if self.prediction == "lifted" else x
        out = tr.sample_functions()["qp"](s0, Wl, *refs, *box_args)
        S, W, H, g, dW, _, J_lin = out[:7]
        wl = ca.vec(Wl)
        slope, rho = ca.dot(g, dW), ca.MX(0)
        lbx, ubx = ((ca.DM(tr.lbx), ca.DM(tr.ubx)) if box is None
                    else (ca.repmat(box[0], L, 1), ca.repmat(box[1], L, 1)))
        if ocp.constraints is None:
            r = _box_residual(H, g, dW, lbx - wl, ubx - wl)
        else:  # state rows: RealTimeIteration.step's certificate and merit J + ρ Σ violation
            soft = ocp.constraints.soft or 0.0
            r, rho, v_lin = out[7], out[9], out[10]
            if soft:
                slope = slope + rho * out[8] / soft
                J_lin = J_lin - (soft - rho) * v_lin
        ok = ca.logic_and(r <= tr.kkt_tol, _finite(S, W, dW, g))
        if not self.line_search:
            return ca.if_else(ok, _clip(W, lo, hi), Wfb), ok, r, S
        search = tr.line_search_function()
        res = search(s0, Wl, dW, J_lin, ca.fmin(slope, 0), *refs, *box_args, rho)
        n_w, n_S = L * m, n_s * (L + 1)
        ok = ca.logic_and(ok, res[n_w + n_S] == 1)
        return (ca.if_else(ok, ca.reshape(res[:n_w], m, L), Wfb), ok, r,
                ca.reshape(res[n_w:n_w + n_S], n_s, L + 1))

    def __repr__(self) -> str:
        return (f"NonlinearMPC({self.model!r}, horizon={self.ocp.horizon}, mode={self.mode!r}, "
                f"prediction={self.prediction!r})")
