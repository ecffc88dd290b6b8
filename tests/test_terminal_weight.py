"""The MPCs' default terminal weight gives up a lifted DARE whose gain is spent on lifted modes
the state does not have (LQR's ``gain="auto"`` test), for the stage weight, and says so."""
from __future__ import annotations

import warnings

import control
import numpy as np
import pytest
import scipy.linalg

import koopctl as kc
from koopctl.controllers.lqr import lifted_gain_misses_state

from conftest import unstable_quadratic_system


def _rho(M):
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def _model_closed_loop_jacobian(model, K, h=1e-6):
    """Central differences at the goal of x ↦ x* + C F(Ψ(x) − Ψ(x*), −K z(x)): the model's own
    state closed loop under the lifted gain, without the Jacobians the library computes."""
    n = model.n_state_
    J = np.zeros((n, n))

    def step(x):
        z = model.lift(x)
        return model.step(x, model.u0_ - K @ z)

    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        J[:, i] = (step(e) - step(-e)) / (2 * h)
    return J


@pytest.fixture(scope="module", params=["linear", "bilinear"])
def cubic(request):
    _, _, f, data = unstable_quadratic_system()
    m = kc.KoopmanModel(kc.Polynomial(3, standardize=True), form=request.param).fit(data, np.zeros(2))
    return f, m


def test_the_test_against_finite_differences_and_scipy(cubic):
    """The state closed loop's spectral radius by finite differences of the model's step under
    scipy's DARE gain, and the unstable counts by numpy: the function returns those."""
    _, m = cubic
    A, B = m.equilibrium_linearisation()
    Q, R = np.eye(2), np.eye(1)
    Ql = m.C_.T @ Q @ m.C_
    P = scipy.linalg.solve_discrete_are(A, B, Ql + 1e-12 * np.eye(m.n_lift_), R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    assert _rho(A - B @ K) < 1  # stable in the lift ...
    rho_fd = _rho(_model_closed_loop_jacobian(m, K))
    assert rho_fd > 1  # ... not in the state
    miss = lifted_gain_misses_state(A, B, m.C_, m.lift_jacobian(), K)
    assert miss is not None
    assert miss[0] == pytest.approx(rho_fd, rel=1e-5)
    Ax = m.C_ @ A @ m.lift_jacobian()
    assert miss[1] == int(np.sum(np.abs(np.linalg.eigvals(A)) > 1)) > miss[2]
    assert miss[2] == int(np.sum(np.abs(np.linalg.eigvals(Ax)) > 1))
    # the state DARE's gain read through the lift (LQR's state gain) passes
    Kx, _, _ = control.dlqr(Ax, m.C_ @ B, Q, R)
    CL = np.linalg.pinv(m.C_ @ m.lift_jacobian()) @ m.C_
    assert lifted_gain_misses_state(A, B, m.C_, m.lift_jacobian(), Kx @ CL) is None
    assert kc.LQR(m, Q, R).gain_ == "state"


@pytest.mark.parametrize("mpc", ["LinearMPC", "NonlinearMPC"])
def test_default_terminal_falls_back_to_the_stage_weight(cubic, mpc):
    f, m = cubic
    Q, R, bounds = np.eye(2), np.eye(1), (np.array([-2.0]), np.array([2.0]))
    cls = getattr(kc, mpc)
    with pytest.warns(kc.TerminalWeightWarning,
                      match=rf"{mpc}\(terminal='dare'\).*state closed loop.*terminal='stage'"):
        default = cls(m, 10, Q, R, bounds)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.TerminalWeightWarning)
        stage = cls(m, 10, Q, R, bounds, terminal="stage")
    if mpc == "NonlinearMPC":
        assert default.P_ is None
    for x in (np.array([0.2, -0.1]), np.array([-0.3, 0.25])):
        default.reset()
        stage.reset()
        np.testing.assert_array_equal(default(x), stage(x))
    # on the true system the default settles near the goal (off it by the estimated u0's error)
    default.reset()
    x = np.array([0.2, -0.1])
    for _ in range(100):
        x = f(x, default(x))
        assert default.last_success
    assert np.linalg.norm(x) < 0.05


def test_an_accepted_dare_is_kept(cubic):
    """A model whose lifted gain holds its state (DMD of the same data): the DARE stays, no
    warning, P_ equals python-control's."""
    _, _, _, data = unstable_quadratic_system()
    m = kc.KoopmanModel(kc.Identity(), form=cubic[1].form).fit(data, np.zeros(2))
    Q, R = np.eye(2), np.eye(1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.TerminalWeightWarning)
        ctrl = kc.NonlinearMPC(m, 10, Q, R)
        kc.LinearMPC(m, 10, Q, R)
    A, B = m.equilibrium_linearisation()
    _, P, _ = control.dlqr(A, B, m.C_.T @ Q @ m.C_, R)
    np.testing.assert_allclose(ctrl.P_, P, rtol=1e-8, atol=1e-10)
