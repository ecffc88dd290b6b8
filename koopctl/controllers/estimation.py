"""Disturbance estimation for offset-free control: a Kalman filter on the lifted model.

A Koopman model is never exact (and the plant may differ from the one it was trained on: a
pendulum at g = 11 controlled with a model of g = 10). Under a constant model error the MPC's
closed loop settles with a steady-state offset. The classical remedy (Pannocchia and Rawlings,
AIChE J. 2003; Maeder, Borrelli and Morari, Automatica 2009) augments the model with a constant
disturbance, estimates it from the measurements, and lets the controller predict with it and
aim at the steady state that cancels it.

Which disturbance, for a Koopman lift
-------------------------------------
Here the disturbance is an **input disturbance** d (m,), acting where the model's input acts:

    z⁺ = F(z, u − u0 + d),    d⁺ = d,    y = Ψ(x) − Ψ(x*) = z,

with F the model form's lifted step (linear or bilinear) and y the lift of the measured state
(the controllers lift every measurement anyway, so the whole z is measured, C = [I 0]).
Why the input and not the output:

- A model error that acts like a force (a wrong gravity, friction, a mass) enters the plant
  through the same channel as the input; an input disturbance models it in the model's own
  dynamics, so the prediction over the horizon carries it (a wrong gravity changes how fast the
  pendulum falls, not where the sensor reads it).
- Its target is exact for every form: if (z_s, v_s) is a steady state of the nominal model,
  (z_s, v_s − d) is one of the disturbed model. The MPC therefore keeps its nominal problem in
  the effective input w = v + d (same dynamics, same cost, same target), with the input box
  moved by d, and applies u = u0 + w − d (see ``offset_free`` in
  :class:`~koopctl.LinearMPC` and :class:`~koopctl.NonlinearMPC`).
- An output disturbance on the read-out x̂ = x* + C z + d (n,) would need n ≤ m to be
  cancelled by the inputs (Pendulum-v1: n = 3 measured, m = 1 input) and does not change the
  predicted dynamics; a disturbance on every lifted coordinate (N,) is cancellable only for
  N ≤ m.

Observability: with C = [I 0] the augmented pair ([A B_d; 0 I], [I 0]) is observable iff the
Hautus matrix [[A − I, B_d], [I, 0]] has full column rank N + m, i.e. iff B_d = B (the model's
input matrix at the goal) has rank m. A model whose inputs do not act on the lift (B = 0), or
act along collinear directions, has an unobservable disturbance; the estimator raises then.

Two state spaces, matching the two predictions of :class:`~koopctl.NonlinearMPC`:

- ``prediction="lifted"``: the filter state is z (N), the model step is the form's lifted step
  and the measurement is the lift of the measured state (above). :class:`~koopctl.LinearMPC`
  and the lifted NonlinearMPC start their prediction from its ẑ.
- ``prediction="relift"`` (the state read-out): the filter state is x (n), the model step is
  the step through the lift x⁺ = x* + C F(Ψ(x) − Ψ(x*), u − u0 + d) and the measurement is x
  itself; the relift NonlinearMPC starts from its x̂. The condition is then rank(C B) = m.

The MPCs' ``offset_free=True`` filters the state read-out, whatever their prediction (a lifted
prediction starts from the lift of x̂): its covariances are in state units (a sensor's noise
is σ² per state entry) and its size is the state's, and on the shipped DKRC pendulum model its
disturbance estimate was closer to the true mismatch than the lifted filter's (measured in
``studies/constrained_tracking.py --parts mismatch``); measuring the state through C with the
lifted filter (the unmeasured lifted coordinates estimated by the filter) destabilised the
closed loop there, so it is not offered.

Either way the model step is nonlinear in the filter state for a bilinear form or a re-lift,
and the filter is an extended Kalman filter, linearised each step at the current estimate
(CasADi Jacobians of the step); for a linear form in the lift it is the ordinary Kalman
filter, whose gain converges to the steady-state one (python-control's ``dlqe`` of the
augmented pair; a test checks it).
"""
from __future__ import annotations

from typing import Any, Optional

import casadi as ca
import numpy as np

from .._validation import ShapeError, as_1d, check_psd
from .base import check_model, model_functions
from .ocp.qp import _Buffered

__all__ = ["DisturbanceEstimator", "augmented_observability_rank"]

#: Relative singular-value tolerance of the Hautus (observability) rank test.
OBSERVABILITY_RTOL = 1e-9


def _covariance(value: Any, size: int, name: str, definite: bool) -> np.ndarray:
    """A (size, size) symmetric PSD (or PD) matrix from a scalar (× I), a vector (diagonal) or a matrix."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = float(arr) * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape != (size,):
            raise ShapeError(f"{name}: expected a scalar, a ({size},) diagonal or a ({size}, {size}) "
                             f"matrix, found shape {arr.shape}. Remedy: give one variance per "
                             f"coordinate ({size} of them) or a full covariance")
        arr = np.diag(arr)
    if arr.shape != (size, size):
        raise ShapeError(f"{name}: expected a scalar, a ({size},) diagonal or a ({size}, {size}) "
                         f"matrix, found shape {arr.shape}. Remedy: give one variance per "
                         f"coordinate ({size} of them) or a full covariance")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return check_psd(arr, name, definite=definite)


def augmented_observability_rank(A: Any, B_d: Any, C: Any, C_d: Any = None) -> tuple[int, int]:
    """Rank of the Hautus matrix [[A − I, B_d], [C, C_d]] at λ = 1, and the rank needed.

    The pair of the model (A (N, N), C (p, N)) augmented with a constant disturbance
    (B_d (N, q), C_d (p, q)) is observable iff (A, C) is observable and this matrix has full
    column rank N + q (the classical condition for offset-free estimation).

    Returns
    -------
    (rank, N + q) : tuple of int
    """
    A, B_d, C = (np.atleast_2d(np.asarray(M, dtype=float)) for M in (A, B_d, C))
    N, q = B_d.shape
    C_d = np.zeros((C.shape[0], q)) if C_d is None else np.atleast_2d(np.asarray(C_d, dtype=float))
    M = np.block([[A - np.eye(N), B_d], [C, C_d]])
    s = np.linalg.svd(M, compute_uv=False)
    tol = OBSERVABILITY_RTOL * max(1.0, float(s.max(initial=0.0)))
    return int(np.sum(s > tol)), N + q


_PREDICTIONS = ("lifted", "relift")


class DisturbanceEstimator:
    """Kalman filter on the Koopman model augmented with a constant input disturbance.

    The filter state is [s; d]: s the lifted state z (N) for ``prediction="lifted"`` or the
    state x (n) for ``"relift"``, and d the input disturbance (m,) in input units, like u.
    Model and measurement (module notes), with F_s the model step in s:

        s⁺ = F_s(s, u + d) + w_s,   d⁺ = d + w_d,   y = s + e,

    y the lift of the measured state (``"lifted"``: y = Ψ(x) − Ψ(x*)) or the measured state
    itself (``"relift"``), w_s ~ N(0, ``process_noise``), w_d ~ N(0, ``disturbance_noise``),
    e ~ N(0, ``measurement_noise``). Each :meth:`update` predicts with the input applied since
    the last measurement (an extended Kalman filter: the step's Jacobians at the current
    estimate) and corrects with the new measurement.

    Parameters
    ----------
    model : KoopmanModel
        A fitted model (any form). Its input must act on the measured coordinates at the goal
        (rank B = m for ``"lifted"``, rank C B = m for ``"relift"``: the observability
        condition in the module notes).
    prediction : {"lifted", "relift"}
        The filter's state space (see the module notes).
    process_noise : float, array_like (k,) or (k, k), optional
        Covariance of the model's one-step error in s (k = N or n). A scalar is a multiple of
        the identity, a vector a diagonal. Default: the model's one-step residual on its
        training data, squared, times the identity (``model.fit_info_["residual_rms_lift"]``
        for ``"lifted"``, ``["residual_rms_state"]`` for ``"relift"``).
    disturbance_noise : float, array_like (m,) or (m, m)
        Covariance of the disturbance's random walk per step: larger follows a changing
        disturbance faster and passes more measurement noise into d̂.
    measurement_noise : float, array_like (k,) or (k, k)
        Covariance of the measurement's noise (positive definite). A state noise of standard
        deviation σ is σ² per state entry for ``"relift"`` and about σ² J_Ψ J_Ψᵀ in the lift
        (J_Ψ = :meth:`KoopmanModel.lift_jacobian`).
    initial_covariance : array_like (k + m,) or (k + m, k + m), optional
        Covariance of [s; d] after the first measurement. Default: the steady-state covariance
        of the filter for the model's linearisation at the goal (the filter starts as it would
        settle there).

    Attributes
    ----------
    s_ : ndarray, (k,)
        The state estimate in the filter's space (after the last measurement).
    z_ : ndarray, (N,) or None
        ``s_`` for ``"lifted"`` (None for ``"relift"``).
    x_ : ndarray, (n,) or None
        ``s_`` for ``"relift"`` (None for ``"lifted"``).
    d_ : ndarray, (m,)
        The disturbance estimate.
    P_ : ndarray, (k + m, k + m)
        The estimate's covariance.
    gain_ : ndarray, (k + m, k) or None
        The last Kalman gain (None before the second measurement).
    innovation_ : ndarray, (k,) or None
        The last measurement minus its prediction.
    n_updates_ : int
        Measurements since :meth:`reset`.

    Raises
    ------
    NotFittedError, TypeError
        An unfitted model or not a KoopmanModel.
    ShapeError, ValueError
        Covariances of the wrong shape, not PSD (``measurement_noise`` not positive definite),
        an unknown prediction.
    ValueError
        An unobservable disturbance (the model's input does not act on the measured coordinates).
    """

    def __init__(self, model: Any, prediction: str = "lifted", process_noise: Any = None,
                 disturbance_noise: Any = 1e-3, measurement_noise: Any = 1e-6,
                 initial_covariance: Any = None) -> None:
        self.model = check_model(model)
        if prediction not in _PREDICTIONS:
            raise ValueError(f"prediction must be one of {_PREDICTIONS}, got {prediction!r}")
        self.prediction = prediction
        m = self.model.n_input_
        if prediction == "lifted":
            k = self.model.n_lift_
            A, B = self.model.equilibrium_linearisation()
            rms_key, what = "residual_rms_lift", "input matrix B"
        else:
            k = self.model.n_state_
            A, B = self.model.state_linearisation()
            rms_key, what = "residual_rms_state", "input matrix in the state, C B,"
        self.n_filter_state, self.n_input = k, m
        rank, need = augmented_observability_rank(A, B, np.eye(k))
        if rank < need:
            sv = np.linalg.svd(B, compute_uv=False)
            raise ValueError(
                f"offset-free estimation needs an input disturbance the measurement can see, but "
                f"the augmented pair ([A B; 0 I], [I 0]) is not observable: the model's {what} "
                f"({k}, {m}) has singular values {np.array2string(sv, precision=3)} (rank "
                f"{rank - k} < {m}), so its input does not act on the measured coordinates (or its "
                f"inputs act along the same direction). Remedies: a model whose input acts on the "
                f"state (check model.B_; more input excitation in the training data), or "
                f"offset_free=False")
        if process_noise is None:
            rms = float(self.model.fit_info_.get(rms_key, 0.0) or 0.0)
            process_noise = max(rms, 1e-6) ** 2
        self.process_noise = _covariance(process_noise, k, "process_noise", definite=False)
        self.disturbance_noise = _covariance(disturbance_noise, m, "disturbance_noise", definite=False)
        self.measurement_noise = _covariance(measurement_noise, k, "measurement_noise", definite=True)
        self._Qa = np.block([[self.process_noise, np.zeros((k, m))],
                             [np.zeros((m, k)), self.disturbance_noise]])
        fns = model_functions(self.model)  # MX: a network's layers stay matrix operations
        step = fns["step_lifted"] if prediction == "lifted" else fns["step"]
        ss, us = ca.MX.sym("s", k), ca.MX.sym("u", m)
        nxt = step(ss, us)
        self.step_function = ca.Function("estimator_step", [ss, us],
                                         [nxt, ca.densify(ca.jacobian(nxt, ss)),
                                          ca.densify(ca.jacobian(nxt, us))],
                                         ["s", "u"], ["s_next", "ds_next_ds", "ds_next_du"])
        self._step = _Buffered(self.step_function)
        self._lift = _Buffered(fns["lift"])
        self._Fa = np.eye(k + m)  # the augmented Jacobian [[A_k, B_k], [0, I]], filled each step
        if initial_covariance is None:
            self.initial_covariance = self._steady_covariance(A, B)
        else:
            self.initial_covariance = _covariance(initial_covariance, k + m, "initial_covariance",
                                                  definite=False)
        self.reset()

    def _steady_covariance(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """The filtered (posterior) steady-state covariance at the goal's linearisation."""
        import scipy.linalg

        k, m = self.n_filter_state, self.n_input
        Aa, Ca = self._augmented(A, B), np.hstack([np.eye(k), np.zeros((k, m))])
        Qa = self._Qa + 1e-12 * np.eye(k + m)  # the DARE wants a stabilisable (Aa, Qa^½)
        try:
            Pp = scipy.linalg.solve_discrete_are(Aa.T, Ca.T, Qa, self.measurement_noise)
        except (np.linalg.LinAlgError, ValueError):
            return self._Qa + np.block([[self.measurement_noise, np.zeros((k, m))],
                                        [np.zeros((m, k)), np.eye(m)]])
        K = Pp @ Ca.T @ np.linalg.inv(Ca @ Pp @ Ca.T + self.measurement_noise)
        P = (np.eye(k + m) - K @ Ca) @ Pp
        return 0.5 * (P + P.T)

    @staticmethod
    def _augmented(A_k: np.ndarray, B_k: np.ndarray) -> np.ndarray:
        k, m = B_k.shape
        return np.block([[A_k, B_k], [np.zeros((m, k)), np.eye(m)]])

    @property
    def z_(self) -> Optional[np.ndarray]:
        return self.s_ if self.prediction == "lifted" else None

    @property
    def x_(self) -> Optional[np.ndarray]:
        return self.s_ if self.prediction == "relift" else None

    def reset(self, d0: Any = None) -> None:
        """Forget the estimate; the next :meth:`update` initialises it from its measurement.

        Parameters
        ----------
        d0 : array_like (m,), optional
            The disturbance the next episode starts from (default 0).
        """
        self._d_init = (np.zeros(self.n_input) if d0 is None
                        else as_1d(d0, "d0", self.n_input).copy())
        self.s_: Optional[np.ndarray] = None
        self.d_ = self._d_init.copy()
        self.P_ = self.initial_covariance.copy()
        self.gain_: Optional[np.ndarray] = None
        self.innovation_: Optional[np.ndarray] = None
        self.n_updates_ = 0

    def measure(self, x: Any) -> np.ndarray:
        """The measurement y (k,) of the state x (n,): its lift (``"lifted"``) or x itself."""
        x = as_1d(x, "x", self.model.n_state_)
        return self._lift(x)[0].ravel().copy() if self.prediction == "lifted" else x.copy()

    def update(self, x: Any, u: Any = None) -> np.ndarray:
        """Take the measured state x and return the disturbance estimate d̂ (m,).

        Parameters
        ----------
        x : array_like, (n,)
            The measured state (noisy or not).
        u : array_like, (m,), optional
            The input applied since the previous measurement (required after the first
            measurement since :meth:`reset`; ignored at the first, which initialises ŝ = y and
            d̂ = d0).

        Returns
        -------
        ndarray, (m,)
            d̂ after this measurement (also in :attr:`d_`; the state estimate is :attr:`s_`).
        """
        y = self.measure(x)
        k, m = self.n_filter_state, self.n_input
        if self.s_ is None:
            self.s_ = y
            self.d_ = self._d_init.copy()
            self.P_ = self.initial_covariance.copy()
            self.n_updates_ = 1
            return self.d_.copy()
        if u is None:
            raise ValueError("update(x, u): u, the input applied since the previous measurement, "
                             "is required after the first measurement (call reset() to start over)")
        u = as_1d(u, "u", m)
        nxt, A_k, B_k = self._step(self.s_, u + self.d_)  # the effective input the model sees
        s_pred = nxt.ravel().copy()
        Fa = self._Fa
        Fa[:k, :k] = A_k.reshape(k, k, order="F")  # (the buffers are column-major)
        Fa[:k, k:] = B_k.reshape(k, m, order="F")
        P_pred = Fa @ self.P_ @ Fa.T + self._Qa
        # correction with y = s + e (C = [I 0]): S = P_ss + R, K = P Cᵀ S⁻¹
        S = P_pred[:k, :k] + self.measurement_noise
        K = np.linalg.solve(S, P_pred[:k, :]).T  # P Cᵀ S⁻¹ (P and S symmetric)
        innov = y - s_pred
        xa = np.concatenate([s_pred, self.d_]) + K @ innov
        IKC = np.eye(k + m)
        IKC[:, :k] -= K
        P = IKC @ P_pred @ IKC.T + K @ self.measurement_noise @ K.T  # Joseph form
        self.P_ = 0.5 * (P + P.T)
        self.s_, self.d_ = xa[:k], xa[k:]
        self.gain_, self.innovation_ = K, innov
        self.n_updates_ += 1
        return self.d_.copy()

    def __repr__(self) -> str:
        return (f"DisturbanceEstimator({self.model!r}, prediction={self.prediction!r}, "
                f"k={self.n_filter_state}, m={self.n_input})")
