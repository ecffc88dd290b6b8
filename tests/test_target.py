"""The steady-state target (koopctl.controllers.target) against closed forms and scipy."""
import casadi as ca
import numpy as np
import pytest
import scipy.optimize

import koopctl as kc
from conftest import linear_dataset
from koopctl.controllers.target import HoldTarget, SteadyStateTarget, model_target

A = np.array([[0.9, 0.1], [-0.2, 0.8]])
B = np.array([[0.3], [0.5]])
U0, SHIFT = np.array([0.3]), np.array([1.0, -2.0])


@pytest.fixture(scope="module")
def lin():
    data = linear_dataset(A, B, u0=U0, x_shift=SHIFT)
    return kc.KoopmanModel(kc.Identity()).fit(data, goal=SHIFT)


def _closed_form(r, Q):
    """Q-closest equilibrium of x⁺ = A(x − s) + B v + s: x − s = G v, G = (I − A)⁻¹B."""
    G = np.linalg.solve(np.eye(2) - A, B)
    v = np.linalg.solve(G.T @ Q @ G, G.T @ Q @ (r - SHIFT))
    return SHIFT + G @ v, v


@pytest.mark.parametrize("method", ["equilibrium", "hold"])
@pytest.mark.parametrize("prediction", ["lifted", "relift"])
def test_linear_reachable_reference_is_held_exactly(lin, method, prediction):
    G = np.linalg.solve(np.eye(2) - A, B)
    r = SHIFT + G[:, 0] * 0.7  # an equilibrium (v = 0.7)
    sol = model_target(lin, prediction, method=method).solve(r)
    assert sol.success
    # (the tie-breaking input weight 1e-8 moves the answer by about 1e-8)
    np.testing.assert_allclose(sol.input, [0.7], atol=1e-7)
    np.testing.assert_allclose(sol.error, 0, atol=1e-7)
    assert sol.residual < 1e-7
    np.testing.assert_allclose(sol.state, r - SHIFT if prediction == "lifted" else r, atol=1e-7)


def test_equilibrium_unreachable_reference_is_the_closest(lin):
    Q = np.diag([2.0, 0.5])
    r = SHIFT + np.array([0.4, 0.3])
    x_s, v_s = _closed_form(r, Q)
    sol = model_target(lin, "lifted", Q=Q, method="equilibrium").solve(r)
    np.testing.assert_allclose(sol.input, v_s, atol=1e-7)
    np.testing.assert_allclose(sol.output, x_s, atol=1e-7)
    assert sol.residual < 1e-9  # an exact equilibrium, not the reference
    assert np.abs(sol.error).max() > 0.05


def test_hold_input_is_one_step_least_squares(lin):
    Q = np.diag([2.0, 0.5])
    r = SHIFT + np.array([0.4, 0.3])
    # min_v ‖A(r − s) + B v − (r − s)‖_Q (the model is exact: it is the data's system)
    e0 = (A - np.eye(2)) @ (r - SHIFT)
    v = -np.linalg.solve(B.T @ Q @ B, B.T @ Q @ e0)
    sol = model_target(lin, "lifted", Q=Q).solve(r)
    np.testing.assert_allclose(sol.input, v, atol=1e-7)
    np.testing.assert_allclose(sol.residual, np.abs(e0 + B @ v).max(), atol=1e-9)


def test_disturbances(lin):
    G = np.linalg.solve(np.eye(2) - A, B)
    r = SHIFT + G[:, 0] * 0.7
    for method in ("equilibrium", "hold"):
        ti = model_target(lin, "lifted", disturbance="input", method=method)
        np.testing.assert_allclose(ti.solve(r, disturbance=[0.25]).input, [0.45], atol=1e-7)
        to = model_target(lin, "lifted", disturbance="output", method=method)
        d = np.array([0.1, -0.05])
        sol = to.solve(r + d, disturbance=d)  # y = x̂ + d = r + d  <=>  x̂ = r
        np.testing.assert_allclose(sol.input, [0.7], atol=1e-7)
        np.testing.assert_allclose(sol.error, 0, atol=1e-7)


def test_bilinear_equilibrium_against_scipy():
    """The re-lifted equilibrium of the shipped bilinear DKRC model against SLSQP."""
    model = kc.load("models/pendulum_dkrc_bilinear")
    Q = np.diag([1.0, 1.0, 0.1])
    th = 0.3
    r = np.array([np.cos(th), np.sin(th), 0.0])
    T = model_target(model, "relift", Q=Q, method="equilibrium")
    sol = T.solve(r, guess=(r, np.zeros(1)))
    assert sol.success and sol.residual < 1e-9
    step = model.to_casadi()["step"]

    def gap(p):
        return np.array(step(p[:3], p[3:] + model.u0_)).ravel() - p[:3]

    def obj(p):
        e = p[:3] - r
        return 0.5 * e @ Q @ e + 0.5e-8 * p[3] ** 2

    ref = scipy.optimize.minimize(obj, np.r_[r, 0.0], method="SLSQP",
                                  constraints=[{"type": "eq", "fun": gap}],
                                  options={"ftol": 1e-14, "maxiter": 500})
    assert ref.success
    np.testing.assert_allclose(sol.state, ref.x[:3], atol=1e-5)
    np.testing.assert_allclose(sol.input, ref.x[3:], atol=1e-4)


def test_bilinear_hold_is_exact_gauss_newton():
    """Hold target on a bilinear model: the input is affine in the step, one-step least squares."""
    model = kc.load("models/pendulum_dkrc_bilinear")
    r = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    sol = model_target(model, "lifted").solve(r)
    step = model.to_casadi()["step"]
    e = lambda v: np.array(step(r, v + model.u0_)).ravel() - r  # noqa: E731
    e0, e1 = e(np.zeros(1)), e(np.ones(1))
    b = e1 - e0  # affine in v
    v = -(b @ e0) / (b @ b + 1e-8)
    np.testing.assert_allclose(sol.input, [v], atol=1e-9)
    np.testing.assert_allclose(sol.state, np.array(model.to_casadi()["lift"](r)).ravel(), atol=1e-12)
    assert sol.iterations <= 3


def test_bad_input(lin):
    T = model_target(lin, "lifted")
    with pytest.raises(kc.ShapeError, match=r"reference"):
        T.solve(np.zeros(3))
    with pytest.raises(ValueError, match="disturbance"):
        T.solve(SHIFT, disturbance=[0.1])
    with pytest.raises(ValueError, match="disturbance"):
        model_target(lin, "lifted", disturbance="input").solve(SHIFT)
    with pytest.raises(ValueError, match="method"):
        model_target(lin, method="nope")
    with pytest.raises(ValueError, match="disturbance must be"):
        model_target(lin, disturbance="state")
    s = ca.SX.sym("s", 2)
    with pytest.raises(kc.ShapeError):
        SteadyStateTarget(ca.Function("f", [s], [s]))
    assert isinstance(T, HoldTarget)
