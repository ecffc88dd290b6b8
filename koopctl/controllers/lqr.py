"""LQR of the lifted linear system: the formulation's cost without horizon and bounds."""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from .base import Controller, check_model, input_bounds, model_functions, state_weights
from .ocp import _Buffered, solve_dare

__all__ = ["LQR"]


class LQR(Controller):
    """Infinite-horizon LQR of a Koopman model, u = u0 − K z(x), saturated to the bounds.

    K is the Riccati gain of z⁺ = A z + B v — the model's step linearised at the goal
    (:meth:`KoopmanModel.equilibrium_linearisation`; for a bilinear model the Hᵢ vanish there,
    since z = 0) — for the cost Σ zᵀ Q_lift z + vᵀ R v with
    Q_lift = Cᵀ Q C (the state error read out of the lift and weighted by Q), the same cost as
    :class:`LinearMPC` without horizon and bounds. Q_lift has rank ≤ n < N, so the DARE can lack
    a stabilising solution; :func:`~koopctl.controllers.solve_dare` then adds the smallest
    ε·I (ε from 1e-12 upwards, scaled by trace(Q_lift)/N) that makes it solvable, and
    :attr:`regularization_` records it (0 when none was needed).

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
                 Q_lift: Any = None, compile: bool = False) -> None:
        self.model = check_model(model)
        Qs, Ql, Rs = state_weights(self.model, Q, R, Q_lift)
        C = self.model.C_
        Qlift = C.T @ Qs @ C if Ql is None else Ql
        Qlift = 0.5 * (Qlift + Qlift.T)
        A, B = self.model.equilibrium_linearisation()
        dare = solve_dare(A, B, Qlift, Rs)
        self.K_, self.P_, self.Q_lift_, self.regularization_ = dare.K, dare.P, dare.Q, dare.regularization
        self.R_ = Rs
        self.n_state, self.n_input = self.model.n_state_, self.model.n_input_
        self.bounds_ = input_bounds(bounds, self.n_input)
        self._lift = _Buffered(model_functions(self.model)["lift"])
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

    def __repr__(self) -> str:
        return f"LQR({self.model!r})"
