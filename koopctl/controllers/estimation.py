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

Bilinear models (B_k = B + [H₁z, …, H_m z]): the filter is an extended Kalman filter,
linearised each step at the current estimate (:meth:`koopctl.KoopmanModel.linearise`); for a
linear form this is the ordinary Kalman filter, whose gain converges to the steady-state one
(python-control's ``dlqe`` of the augmented pair; a test checks it).
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from .._validation import ShapeError, as_1d, check_psd
from ..model import KoopmanModel
from .base import check_model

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


class DisturbanceEstimator:
    """Kalman filter on the lifted model augmented with a constant input disturbance.

    The filter state is [z; d] (N + m): z the goal-shifted lifted state, d the input
    disturbance (in input units, like u). Model and measurement (module notes):

        z⁺ = F(z, u − u0 + d) + w_z,   d⁺ = d + w_d,   y = Ψ(x) − Ψ(x*) = z + e,

    with w_z ~ N(0, ``process_noise``), w_d ~ N(0, ``disturbance_noise``) and
    e ~ N(0, ``measurement_noise``). Each :meth:`update` predicts with the input applied since
    the last measurement (an extended Kalman filter for a bilinear model: the step's Jacobians
    at the current estimate) and corrects with the new measurement.

    Parameters
    ----------
    model : KoopmanModel
        A fitted model (any form); its input matrix at the goal must have full column rank
        (the observability condition in the module notes).
    process_noise : float, array_like (N,) or (N, N), optional
        Covariance of the lifted model's one-step error. A scalar is a multiple of the identity,
        a vector a diagonal. Default: the model's one-step residual in the lift on its training
        data, squared (``model.fit_info_["residual_rms_lift"] ** 2``), times the identity.
    disturbance_noise : float, array_like (m,) or (m, m)
        Covariance of the disturbance's random walk per step: larger follows a changing
        disturbance faster, and passes more measurement noise into d.
    measurement_noise : float, array_like (N,) or (N, N)
        Covariance of the measured lift's noise (positive definite). A state noise of standard
        deviation σ maps to about σ² J_Ψ J_Ψᵀ in the lift (J_Ψ = :meth:`KoopmanModel.lift_jacobian`).
    initial_covariance : array_like (N + m,) or (N + m, N + m), optional
        Covariance of [z; d] after the first measurement. Default: the steady-state covariance
        of the filter for the model's linearisation at the goal (the filter starts as it would
        settle there).

    Attributes
    ----------
    z_ : ndarray, (N,)
        The lifted state estimate (after the last measurement).
    d_ : ndarray, (m,)
        The disturbance estimate.
    P_ : ndarray, (N + m, N + m)
        The estimate's covariance.
    gain_ : ndarray, (N + m, N) or None
        The last Kalman gain (None before the second measurement).
    innovation_ : ndarray, (N,) or None
        The last measurement minus its prediction.
    n_updates_ : int
        Measurements since :meth:`reset`.

    Raises
    ------
    NotFittedError, TypeError
        An unfitted model or not a KoopmanModel.
    ShapeError, ValueError
        Covariances of the wrong shape, not PSD (``measurement_noise`` not positive definite).
    ValueError
        An unobservable disturbance (the model's input has no effect on the lift).
    """

    def __init__(self, model: Any, process_noise: Any = None, disturbance_noise: Any = 1e-3,
                 measurement_noise: Any = 1e-6, initial_covariance: Any = None) -> None:
        self.model = check_model(model)
        N, m = self.model.n_lift_, self.model.n_input_
        self.n_lift, self.n_input = N, m
        A, B = self.model.equilibrium_linearisation()
        rank, need = augmented_observability_rank(A, B, np.eye(N))
        if rank < need:
            sv = np.linalg.svd(B, compute_uv=False)
            raise ValueError(
                f"offset-free estimation needs an input disturbance the measured lift can see, but "
                f"the augmented pair ([A B; 0 I], [I 0]) is not observable: the model's input "
                f"matrix B ({N}, {m}) has singular values {np.array2string(sv, precision=3)} "
                f"(rank {rank - N} < {m}), so its input does not act on the lift "
                f"(or its inputs act along the same direction). Remedies: a model whose input acts "
                f"on the lifted state (check model.B_; more input excitation in the training "
                f"data), or offset_free=False")
        if process_noise is None:
            rms = float(self.model.fit_info_.get("residual_rms_lift", 0.0) or 0.0)
            process_noise = max(rms, 1e-6) ** 2
        self.process_noise = _covariance(process_noise, N, "process_noise", definite=False)
        self.disturbance_noise = _covariance(disturbance_noise, m, "disturbance_noise", definite=False)
        self.measurement_noise = _covariance(measurement_noise, N, "measurement_noise", definite=True)
        self._Qa = np.block([[self.process_noise, np.zeros((N, m))],
                             [np.zeros((m, N)), self.disturbance_noise]])
        if initial_covariance is None:
            self.initial_covariance = self._steady_covariance(A, B)
        else:
            self.initial_covariance = _covariance(initial_covariance, N + m, "initial_covariance",
                                                  definite=False)
        self.reset()

    def _steady_covariance(self, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """The filtered (posterior) steady-state covariance at the goal's linearisation."""
        import scipy.linalg

        N, m = self.n_lift, self.n_input
        Aa, Ca = self._augmented(A, B), np.hstack([np.eye(N), np.zeros((N, m))])
        Qa = self._Qa + 1e-12 * np.eye(N + m)  # the DARE wants a stabilisable (Aa, Qa^½)
        try:
            Pp = scipy.linalg.solve_discrete_are(Aa.T, Ca.T, Qa, self.measurement_noise)
        except (np.linalg.LinAlgError, ValueError):
            return self._Qa + np.block([[self.measurement_noise, np.zeros((N, m))],
                                        [np.zeros((m, N)), np.eye(m)]])
        K = Pp @ Ca.T @ np.linalg.inv(Ca @ Pp @ Ca.T + self.measurement_noise)
        P = (np.eye(N + m) - K @ Ca) @ Pp
        return 0.5 * (P + P.T)

    @staticmethod
    def _augmented(A_k: np.ndarray, B_k: np.ndarray) -> np.ndarray:
        N, m = B_k.shape
        return np.block([[A_k, B_k], [np.zeros((m, N)), np.eye(m)]])

    def reset(self, d0: Any = None) -> None:
        """Forget the estimate; the next :meth:`update` initialises it from its measurement.

        Parameters
        ----------
        d0 : array_like (m,), optional
            The disturbance the next episode starts from (default 0).
        """
        self._d_init = (np.zeros(self.n_input) if d0 is None
                        else as_1d(d0, "d0", self.n_input).copy())
        self.z_: Optional[np.ndarray] = None
        self.d_ = self._d_init.copy()
        self.P_ = self.initial_covariance.copy()
        self.gain_: Optional[np.ndarray] = None
        self.innovation_: Optional[np.ndarray] = None
        self.n_updates_ = 0

    def predict_measurement(self, u: Any) -> np.ndarray:
        """The lift the model expects next, F(ẑ, u − u0 + d̂) (N,), for the input u (m,)."""
        if self.z_ is None:
            raise ValueError("predict_measurement needs an estimate: call update(x) first")
        u = as_1d(u, "u", self.n_input)
        return self.model.step_lifted(self.z_, u + self.d_)

    def update(self, x: Any, u: Any = None) -> np.ndarray:
        """Take the measured state x and return the disturbance estimate d̂ (m,).

        Parameters
        ----------
        x : array_like, (n,)
            The measured state (noisy or not).
        u : array_like, (m,), optional
            The input applied since the previous measurement (required after the first
            measurement since :meth:`reset`; ignored at the first, which initialises ẑ = Ψ(x)
            − Ψ(x*) and d̂ = d0).

        Returns
        -------
        ndarray, (m,)
            d̂ after this measurement (also in :attr:`d_`; the lifted estimate is :attr:`z_`).
        """
        y = self.model.lift(as_1d(x, "x", self.model.n_state_))
        N, m = self.n_lift, self.n_input
        if self.z_ is None:
            self.z_ = y.copy()
            self.d_ = self._d_init.copy()
            self.P_ = self.initial_covariance.copy()
            self.n_updates_ = 1
            return self.d_.copy()
        if u is None:
            raise ValueError("update(x, u): u, the input applied since the previous measurement, "
                             "is required after the first measurement (call reset() to start over)")
        u = as_1d(u, "u", m)
        ue = u + self.d_  # the effective input the model sees
        A_k, B_k = self.model.linearise(self.z_[None, :], ue[None, :])
        Fa = self._augmented(A_k[0], B_k[0])
        z_pred = self.model.step_lifted(self.z_, ue)
        P_pred = Fa @ self.P_ @ Fa.T + self._Qa
        # correction with y = z + e (C = [I 0]): S = P_zz + R, K = P[:, :N] S⁻¹
        S = P_pred[:N, :N] + self.measurement_noise
        K = np.linalg.solve(S, P_pred[:N, :]).T  # P Cᵀ S⁻¹ (P and S symmetric)
        innov = y - z_pred
        xa = np.concatenate([z_pred, self.d_]) + K @ innov
        IKC = np.eye(N + m)
        IKC[:, :N] -= K
        P = IKC @ P_pred @ IKC.T + K @ self.measurement_noise @ K.T  # Joseph form
        self.P_ = 0.5 * (P + P.T)
        self.z_, self.d_ = xa[:N], xa[N:]
        self.gain_, self.innovation_ = K, innov
        self.n_updates_ += 1
        return self.d_.copy()

    def __repr__(self) -> str:
        return f"DisturbanceEstimator({self.model!r}, N={self.n_lift}, m={self.n_input})"
