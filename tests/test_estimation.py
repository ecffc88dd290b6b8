"""DisturbanceEstimator: the Kalman filter on the lifted model with a constant input disturbance."""
import numpy as np
import pytest

import koopctl as kc
from koopctl.controllers.estimation import DisturbanceEstimator, augmented_observability_rank

from conftest import linear_dataset

A2 = np.array([[0.9, 0.1], [-0.2, 0.8]])
B2 = np.array([[0.0], [0.5]])
H2 = np.array([[[0.0, 0.2], [-0.3, 0.1]]])


def _bilinear_data(seed=0, n_traj=8, T=30):
    rng = np.random.default_rng(seed)
    S, U = [], []
    for _ in range(n_traj):
        x = rng.normal(size=2)
        xs, us = [x], 0.5 * rng.normal(size=(T, 1))
        for u in us:
            x = A2 @ x + B2 @ u + u[0] * H2[0] @ x
            xs.append(x)
        S.append(np.array(xs))
        U.append(us)
    return kc.Dataset.from_trajectories(S, U)


@pytest.fixture(scope="module")
def linear_model():
    return kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(linear_dataset(A2, B2), goal=[0.0, 0.0])


@pytest.fixture(scope="module")
def bilinear_model():
    return kc.KoopmanModel(kc.Identity(), form="bilinear", u0=[0.0]).fit(_bilinear_data(),
                                                                          goal=[0.0, 0.0])


def test_gain_and_covariance_converge_to_python_control_dlqe(linear_model):
    """The time-varying filter of a linear model settles at the stationary Kalman filter."""
    control = pytest.importorskip("control")
    Qz, Qd, R = np.diag([1e-3, 2e-3]), np.array([[5e-3]]), np.diag([1e-2, 3e-2])
    est = DisturbanceEstimator(linear_model, process_noise=Qz, disturbance_noise=Qd,
                               measurement_noise=R, initial_covariance=np.eye(3))
    rng = np.random.default_rng(1)
    x = np.array([0.3, -0.2])
    est.update(x)
    for _ in range(400):
        u = rng.normal(size=1)
        x = A2 @ x + B2 @ u
        est.update(x, u)
    Aa = np.block([[A2, B2], [np.zeros((1, 2)), np.eye(1)]])
    Ca = np.hstack([np.eye(2), np.zeros((2, 1))])
    L, Pp, _ = control.dlqe(Aa, np.eye(3), Ca, np.block([[Qz, np.zeros((2, 1))],
                                                         [np.zeros((1, 2)), Qd]]), R)
    # dlqe's predictor gain L = Aa K with K the filter gain; Pp the prior covariance
    np.testing.assert_allclose(Aa @ est.gain_, L, rtol=1e-8, atol=1e-10)
    P_prior = Aa @ est.P_ @ Aa.T + np.block([[Qz, np.zeros((2, 1))], [np.zeros((1, 2)), Qd]])
    np.testing.assert_allclose(P_prior, Pp, rtol=1e-8, atol=1e-12)
    # the default initial covariance is that steady state: the first gain is already L
    est2 = DisturbanceEstimator(linear_model, process_noise=Qz, disturbance_noise=Qd,
                                measurement_noise=R)
    est2.update([0.1, 0.1])
    est2.update([0.2, 0.0], [0.5])
    np.testing.assert_allclose(Aa @ est2.gain_, L, rtol=1e-7, atol=1e-10)


def test_scalar_closed_form():
    """N = m = 1 with d measured perfectly through a known B: the first update in closed form."""
    rng = np.random.default_rng(0)
    xs, us = [], []
    for _ in range(3):
        x = rng.normal(size=1)
        X, U = [x], rng.normal(size=(20, 1))
        for u in U:
            x = 0.5 * x + 2.0 * u
            X.append(x)
        xs.append(np.array(X))
        us.append(U)
    model = kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(kc.Dataset.from_trajectories(xs, us),
                                                         goal=[0.0])
    P0 = np.diag([0.3, 0.7])
    q, qd, r = 0.01, 0.02, 0.05
    est = DisturbanceEstimator(model, process_noise=q, disturbance_noise=qd, measurement_noise=r,
                               initial_covariance=P0)
    est.update([1.0])
    d = est.update([0.5 * 1.0 + 2.0 * 0.1 + 0.4], [0.1])
    # prior: z- = 0.5 + 0.2, P- = F P0 Fᵀ + Q with F = [[0.5, 2], [0, 1]]
    F = np.array([[0.5, 2.0], [0.0, 1.0]])
    Pm = F @ P0 @ F.T + np.diag([q, qd])
    K = Pm[:, 0] / (Pm[0, 0] + r)
    innov = 0.4
    np.testing.assert_allclose(est.z_, [0.7 + K[0] * innov], rtol=1e-10)
    np.testing.assert_allclose(d, [K[1] * innov], rtol=1e-10)


@pytest.mark.parametrize("which", ["linear", "bilinear"])
def test_a_constant_input_disturbance_is_recovered(which, linear_model, bilinear_model):
    """Plant = the model with u + d_true: the (extended) filter's d̂ converges to d_true."""
    model = linear_model if which == "linear" else bilinear_model
    d_true = np.array([0.37])
    est = DisturbanceEstimator(model, process_noise=1e-6, disturbance_noise=1e-3,
                               measurement_noise=1e-6)
    rng = np.random.default_rng(2)
    x = np.array([0.5, -0.4])
    est.update(x)
    for k in range(200):
        u = 0.3 * np.sin(0.3 * k) + 0.05 * rng.normal(size=1)
        x = A2 @ x + B2 @ (u + d_true) + (0.0 if which == "linear" else (u + d_true)[0] * H2[0] @ x)
        est.update(x, u)
    np.testing.assert_allclose(est.d_, d_true, atol=1e-6)
    np.testing.assert_allclose(est.z_, x, atol=1e-6)
    assert est.x_ is None


def test_hautus_rank():
    assert augmented_observability_rank(A2, B2, np.eye(2)) == (3, 3)
    assert augmented_observability_rank(A2, np.zeros((2, 1)), np.eye(2)) == (2, 3)
    # an integrator state (A has eigenvalue 1) measured through C = [1, 0] with an input
    # disturbance on that state: not distinguishable from its own drift
    Ai = np.array([[1.0, 0.0], [0.0, 0.5]])
    assert augmented_observability_rank(Ai, np.array([[0.0], [1.0]]), np.array([[0.0, 1.0]]))[0] < 3


def test_bad_input(linear_model):
    with pytest.raises(kc.ShapeError, match="process_noise.*expected"):
        DisturbanceEstimator(linear_model, process_noise=np.eye(3))
    with pytest.raises(kc.ShapeError, match="disturbance_noise"):
        DisturbanceEstimator(linear_model, disturbance_noise=[1.0, 2.0])
    with pytest.raises(kc.ShapeError, match="initial_covariance"):
        DisturbanceEstimator(linear_model, initial_covariance=np.eye(2))
    with pytest.raises(ValueError, match="measurement_noise must be positive definite"):
        DisturbanceEstimator(linear_model, measurement_noise=0.0)
    with pytest.raises(ValueError, match="positive semi-definite"):
        DisturbanceEstimator(linear_model, process_noise=-1.0)
    with pytest.raises(TypeError):
        DisturbanceEstimator(object())
    est = DisturbanceEstimator(linear_model)
    est.update([0.0, 0.1])
    with pytest.raises(ValueError, match="input applied since the previous measurement"):
        est.update([0.0, 0.1])
    with pytest.raises(kc.ShapeError):
        est.update([0.0, 0.1, 0.2], [0.0])


def test_a_model_whose_input_does_nothing_is_refused():
    data = linear_dataset(A2, np.zeros((2, 1)))
    model = kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(data, goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="not observable.*offset_free=False"):
        DisturbanceEstimator(model)


def test_extended_filter_through_a_nonlinear_lift_recovers_the_disturbance():
    """Plant = a Polynomial(2) bilinear model's own step through the lift with u + d_true: the
    state read-out EKF (prediction="relift") converges to d_true and to the state."""
    data = _bilinear_data(seed=3)
    model = kc.KoopmanModel(kc.Polynomial(2), form="bilinear", u0=[0.0]).fit(data, goal=[0.0, 0.0])
    d_true = np.array([-0.21])
    est = DisturbanceEstimator(model, prediction="relift", process_noise=1e-8,
                               disturbance_noise=1e-3, measurement_noise=1e-8)
    assert est.P_.shape == (3, 3) and est.z_ is None
    x = np.array([0.3, -0.2])
    est.update(x)
    for k in range(150):
        u = np.array([0.2 * np.sin(0.2 * k)])
        x = model.step(x, u + d_true)
        est.update(x, u)
    np.testing.assert_allclose(est.d_, d_true, atol=1e-5)
    np.testing.assert_allclose(est.x_, x, atol=1e-6)
    with pytest.raises(ValueError, match="prediction must be one of"):
        DisturbanceEstimator(model, prediction="state")
