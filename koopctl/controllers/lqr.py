"""LQR of the lifted linear system: the formulation's cost without horizon and bounds."""
from __future__ import annotations

from typing import Any, Optional

import casadi as ca
import numpy as np

from .._validation import SolverError
from .base import Controller, check_model, input_bounds, model_functions, state_weights
from .ocp.qp import _Buffered, use_calls
from .ocp.riccati import solve_dare
from .protocol import SamplePart, StepPort, StepSpec

__all__ = ["LQR", "lifted_gain_misses_state"]

_GAINS = ("auto", "lifted", "state")


def _n_unstable(M: np.ndarray) -> int:
    return int(np.sum(np.abs(np.linalg.eigvals(M)) > 1.0))


def lifted_gain_misses_state(A: np.ndarray, B: np.ndarray, C: np.ndarray, J: np.ndarray,
                             K: np.ndarray) -> Optional[tuple[float, int, int]]:
    """Whether a lifted gain is spent on lifted modes that the state does not have.

    The test of :class:`LQR`'s ``gain="auto"`` (see *Which gain* there), shared with the MPCs'
    default terminal weight: the lifted feedback v = −K z leaves the model's state closed loop
    at the goal, A_x − B_x K J_Ψ with A_x = C A J_Ψ and B_x = C B, unstable, while the lifted
    A has more eigenvalues outside the unit circle than A_x.

    Parameters
    ----------
    A : ndarray, (N, N)
    B : ndarray, (N, m)
        The lifted step's Jacobians at the goal.
    C : ndarray, (n, N)
        The read-out.
    J : ndarray, (N, n)
        The lift's Jacobian J_Ψ at the goal.
    K : ndarray, (m, N)
        The lifted gain.

    Returns
    -------
    tuple (float, int, int) or None
        None when the gain passes; otherwise (the state closed loop's spectral radius, the
        number of unstable eigenvalues of A, that of A_x).
    """
    Ax, Bx = C @ A @ J, C @ B
    rho_state = float(np.max(np.abs(np.linalg.eigvals(Ax - Bx @ K @ J))))
    n_lift, n_state = _n_unstable(A), _n_unstable(Ax)
    if rho_state >= 1.0 and n_lift > n_state:
        return rho_state, n_lift, n_state
    return None


class LQR(Controller):
    """Infinite-horizon LQR of a Koopman model, u = u0 − K z(x), saturated to the bounds.

    K is (by default, see *Which gain* below) the Riccati gain of z⁺ = A z + B v — the model's
    step linearised at the goal
    (:meth:`KoopmanModel.equilibrium_linearisation`; for a bilinear model the Hᵢ vanish there,
    since z = 0) — for the cost Σ zᵀ Q_lift z + vᵀ R v with
    Q_lift = Cᵀ Q C (the state error read out of the lift and weighted by Q), the same cost as
    :class:`LinearMPC` without horizon and bounds. Q_lift has rank ≤ n < N, so the DARE can lack
    a stabilising solution; :func:`~koopctl.controllers.solve_dare` then adds the smallest
    ε·I (ε from 1e-12 upwards, scaled by trace(Q_lift)/N) that makes it solvable, and
    :attr:`regularization_` records it (0 when none was needed).

    **Which gain** (``gain``). The state's closed loop is x⁺ = f(x, u0 − K(Ψ(x) − Ψ(x*))), whose
    Jacobian at the goal is A_x − B_x K J_Ψ (J_Ψ the lift's Jacobian there). LQR of the lifted
    (A, B) makes A − B K stable, which implies that only when (A, B) respects the lift — A J_Ψ =
    J_Ψ A_x and B = J_Ψ B_x, the lifted features following Ψ(x⁺) to first order. A fitted lift
    need not: its A can carry unstable modes that no state linearisation has (products of the
    unstable mode with itself in a polynomial lift, RBF modes fitted far from the data), which
    vanish to first order at the goal; the DARE then spends its gain on stabilising them through
    whatever input channel the fit left them — very large gains on those features and a state
    closed loop that is unstable, or no stabilising solution at all. ``gain="state"`` instead
    solves the DARE of the model's own step through the lift linearised at the goal,
    (A_x, B_x) = :meth:`KoopmanModel.state_linearisation`, with the state weight Q, and applies it
    in the lift as K = K_x (C J_Ψ)⁺ C, so that K J_Ψ = K_x and the model's state closed loop
    A_x − B_x K_x is stable by construction. ``gain="auto"`` (default) keeps the lifted gain
    unless the lifted DARE has no stabilising solution, or the lifted gain leaves the model's
    state closed loop unstable while the lifted A has more eigenvalues outside the unit circle
    than A_x (modes the state does not have: the cause above); then it takes the state gain.
    :attr:`gain_` says which one was used, :attr:`state_spectral_radius_` the spectral radius
    of the model's state closed loop with it. Both conditions are needed: a state whose
    entries are tied to each other (cos θ and sin θ of one angle) has a direction the data never
    leaves, and A_x is arbitrary along it: there the state gain and the state spectral radius
    describe that direction too, and the lifted gain is usually the better one; and a lifted
    gain that holds the state despite a marginal extra lifted mode (``|λ| ≈ 1``) is kept
    (``studies/lift_scaling.py`` measures both gains). The MPCs' default terminal weight
    applies the same test (:func:`lifted_gain_misses_state`) and takes the stage weight where
    this LQR takes its state gain.

    With ``bounds`` the input is **saturated**: the unconstrained LQR input is clipped into
    the box. That is LQR's usual saturation, not a constrained solve; for an input that is
    optimal under the bounds use :class:`LinearMPC`.

    Parameters
    ----------
    model : KoopmanModel
        A fitted model (any dictionary: DMD, EDMD, DKRC; any form).
    Q : array_like, (n, n) or (n,) diagonal, or None
        State weight (PSD); None when ``Q_lift`` is given.
    R : array_like, (m, m) or (m,) diagonal
        Input weight (positive definite).
    bounds : pair of array_like ((m,), (m,)), optional
        Input bounds ``(low, high)`` in the model's input units u (not v = u − u0).
    Q_lift : array_like, (N, N), optional
        A weight given directly in the lift instead of Q (then Q must be None).
    gain : {"auto", "lifted", "state"}
        The Riccati problem the gain comes from (see above); ``"lifted"`` is the DARE of the
        lifted (A, B) with Q_lift, ``"state"`` that of (A_x, B_x) with Q (not with ``Q_lift``).
    compile : bool
        Generate the lift as C, compile it with the system compiler and call the compiled
        library (cached on disk; see :mod:`koopctl.controllers.codegen`). Without a compiler
        a warning says so and the controller runs interpreted (``compiled_`` False).

    Attributes
    ----------
    K_ : ndarray, (m, N)
        Gain in the lift: v = −K z.
    P_ : ndarray, (N, N)
        DARE solution.
    Q_lift_ : ndarray, (N, N)
        The lifted weight actually used (regularisation included).
    regularization_ : float
    gain_ : str
        ``"lifted"`` or ``"state"``: the gain actually used.
    state_spectral_radius_ : float
        Spectral radius of A_x − B_x K J_Ψ, the model's state closed loop at the goal.
    bounds_ : tuple of ndarray
        ``(low, high)`` in u.
    last_success, last_status, last_iterations, last_solve_time
        See :class:`Controller`. ``last_status`` is ``"optimal"`` or ``"saturated"``;
        ``last_iterations`` is 0.

    Raises
    ------
    NotFittedError
        The model is not fitted.
    ValueError, ShapeError
        Non-PSD Q, R not positive definite, bounds with low > high, wrong sizes.
    SolverError
        (A, B) is not stabilisable for this cost.
    """

    def __init__(self, model: Any, Q: Any, R: Any, bounds: Optional[tuple[Any, Any]] = None,
                 Q_lift: Any = None, gain: str = "auto", compile: bool = False) -> None:
        self.model = check_model(model)
        if gain not in _GAINS:
            raise ValueError(f"unknown gain {gain!r}; choose one of {', '.join(_GAINS)}")
        Qs, Ql, Rs = state_weights(self.model, Q, R, Q_lift)
        if gain == "state" and Ql is not None:
            raise ValueError("gain='state' weighs the state error with Q; pass Q instead of "
                             "Q_lift, or use gain='lifted'")
        C = self.model.C_
        Qlift = C.T @ Qs @ C if Ql is None else Ql
        Qlift = 0.5 * (Qlift + Qlift.T)
        A, B = self.model.equilibrium_linearisation()
        J = self.model.lift_jacobian()
        Ax, Bx = C @ A @ J, C @ B
        dare, error = None, None
        if gain != "state":
            try:
                dare = solve_dare(A, B, Qlift, Rs)
            except SolverError as exc:
                if gain == "lifted":
                    raise
                error = exc
        if gain == "auto" and dare is not None and Ql is None:
            if lifted_gain_misses_state(A, B, C, J, dare.K) is not None:
                dare = None
        if dare is None:
            CL = np.linalg.pinv(C @ J) @ C  # C_L J_Ψ = I (C J invertible): the state deviation from z
            try:
                sd = solve_dare(Ax, Bx, 0.5 * (Qs + Qs.T), Rs)
            except SolverError as exc:
                raise SolverError(
                    f"LQR: no stabilising gain from the lifted model ({error or 'its extra unstable modes'}) "
                    f"nor from its linearisation through the lift ({exc}); the model's state "
                    f"linearisation at the goal is not stabilisable: refit with more data near the goal"
                ) from None
            self.gain_ = "state"
            self.K_, self.P_ = sd.K @ CL, CL.T @ sd.P @ CL
            self.Q_lift_, self.regularization_ = CL.T @ sd.Q @ CL, sd.regularization
        else:
            self.gain_ = "lifted"
            self.K_, self.P_, self.Q_lift_, self.regularization_ = (dare.K, dare.P, dare.Q,
                                                                    dare.regularization)
        self.state_spectral_radius_ = float(np.max(np.abs(np.linalg.eigvals(Ax - Bx @ self.K_ @ J))))
        self.R_ = Rs
        self.n_state, self.n_input = self.model.n_state_, self.model.n_input_
        self.bounds_ = input_bounds(bounds, self.n_input)
        self._lift_f = model_functions(self.model)["lift"]
        self._lift = _Buffered(self._lift_f)
        self._u0 = self.model.u0_.copy()
        self._init_status()
        if compile:
            from .codegen import compile_controller

            compile_controller(self)

    def _control(self, x: np.ndarray) -> np.ndarray:
        z = self._lift(x)[0]
        u = self._u0 - self.K_ @ z
        low, high = self.bounds_
        saturated = bool(np.any(u < low) or np.any(u > high))
        u = np.clip(u, low, high)
        self.last_success = True
        self.last_status = "saturated" if saturated else "optimal"
        self.last_iterations = 0
        return u

    # ------------------------------------------------------------------ protocol
    def sample_functions(self) -> dict[str, SamplePart]:
        """The lift only: the gain product stays numpy's (see :mod:`koopctl.controllers.protocol`).

        A compiled u0 − K z (one call with the lift) sums in another order than numpy's BLAS,
        about 1e-12 apart, which a swing-up's closed loop amplifies within a few hundred steps.
        """
        return {"lift": SamplePart(self._lift_f)}

    def use_compiled(self, calls: dict[str, Any]) -> None:
        use_calls(self, calls, {"lift": "_lift"})

    def step_spec(self, name: str = "koopctl_step") -> StepSpec:
        """``name(x) -> u``, u = clip(u0 − K z(x)) (see :class:`~koopctl.controllers.protocol.StepSpec`)."""
        lo_u, hi_u = self.bounds_
        x = ca.MX.sym("x", self.n_state)
        z = self._lift_f(x)
        u = ca.fmin(ca.fmax(ca.DM(self._u0) - ca.mtimes(ca.DM(self.K_), z), ca.DM(lo_u)), ca.DM(hi_u))
        return StepSpec(
            ca.Function(name, [x], [u], ["x"], ["u"]),
            (StepPort("x", "measured", "the measured state (n,)"),),
            (StepPort("u", "input", "the input to apply, inside the bounds"),),
            "LQR: the lift, the gain and the saturation; no state between samples.")

    def __repr__(self) -> str:
        return f"LQR({self.model!r})"
