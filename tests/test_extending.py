"""A new dictionary, form, preset and controller, each one class plus the public registration.

The same toy parts as ``docs/architecture.md``; each is checked against an independent
computation (a closed-form feature map, parameters recovered from data the form generated, the
Riccati equation solved by scipy).
"""
from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest
import scipy.linalg

import koopctl as kc


class Fourier(kc.Dictionary):
    """Ψ(x) = [x, sin(ω x), cos(ω x) − 1]."""

    def __init__(self, omega: float = 1.0) -> None:
        self.omega = omega

    def get_params(self):
        return {"omega": self.omega}

    def _fit(self, X):
        pass

    def _n_features(self):
        return 2 * self.n_features_in_

    def _features(self, X):
        return np.hstack([np.sin(self.omega * X), np.cos(self.omega * X) - 1.0])

    def _features_casadi(self, x):
        return ca.vertcat(ca.sin(self.omega * x), ca.cos(self.omega * x) - 1.0)


class StateLQR(kc.Controller):
    """LQR of the model's state linearisation, saturated at the bounds."""

    def __init__(self, model, Q, R, bounds):
        A, B = model.state_linearisation()
        self.K, _, _ = control.dlqr(A, B, Q, R)
        self.goal, self.u0 = model.goal_, model.u0_
        self.lo, self.hi = np.asarray(bounds[0], float), np.asarray(bounds[1], float)
        self.n_state, self.n_input = A.shape[0], B.shape[1]
        self._init_status()

    def _control(self, x):
        return np.clip(self.u0 - self.K @ (x - self.goal), self.lo, self.hi)


@pytest.fixture(scope="module")
def pendulum():
    env = kc.make_env("Pendulum-v1")
    return env, kc.collect(env, episodes=10, steps=100, seed=0, progress=False)


def test_a_new_dictionary_evaluates_fits_saves_and_loads(pendulum, tmp_path):
    env, data = pendulum
    model = kc.KoopmanModel(Fourier(2.0)).fit(data, goal=env.goal)
    X = data.states[0][:5]
    expected = np.hstack([X, np.sin(2 * X), np.cos(2 * X) - 1])          # closed form
    np.testing.assert_allclose(model.dictionary_.transform(X), expected, atol=1e-15)
    psi = model.dictionary_.casadi_function()
    np.testing.assert_allclose(np.vstack([np.asarray(psi(x)).ravel() for x in X]), expected, atol=1e-12)
    model.save(tmp_path / "fourier")
    back = kc.load(tmp_path / "fourier")                                 # found by class name
    assert type(back.dictionary_) is Fourier and back.dictionary_.omega == 2.0
    U = data.inputs[0][:10]
    np.testing.assert_allclose(back.predict(X[0], U), model.predict(X[0], U), atol=1e-12)


def test_a_new_form_recovers_the_parameters_that_generated_the_data():
    # defined here, not at import: subclassing registers the form, and other test modules
    # parametrise over FORM_REGISTRY when they are collected
    class InputSquared(kc.ModelForm):
        """z⁺ = A z + B v + D v²."""

        name = "test-input-squared"

        def regressor_blocks(self, Z, V):
            return [Z, V, V * V]

        def param_layout(self):
            N, m = self.n_lift, self.n_input
            return [("A", (N, N)), ("B", (N, m)), ("D", (N, m))]

    try:
        _check_input_squared()
    finally:
        kc.FORM_REGISTRY.pop(InputSquared.name)
    assert InputSquared.name not in kc.FORM_REGISTRY


def _check_input_squared():
    rng = np.random.default_rng(0)
    A = np.array([[0.9, 0.1], [-0.2, 0.8]])
    B = np.array([[0.0], [0.5]])
    D = np.array([[0.3], [-0.1]])
    states, inputs = [], []
    for _ in range(20):
        x = rng.uniform(-1, 1, 2)
        U = rng.uniform(-1, 1, (30, 1))
        X = [x]
        for u in U:
            X.append(A @ X[-1] + B @ u + D @ (u * u))
        states.append(np.array(X))
        inputs.append(U)
    data = kc.Dataset.from_trajectories(states, inputs)
    model = kc.KoopmanModel(kc.Identity(), form="test-input-squared", u0=np.zeros(1)).fit(
        data, goal=np.zeros(2))
    assert model.form_.name == "test-input-squared"
    np.testing.assert_allclose(model.A_, A, atol=1e-9)
    np.testing.assert_allclose(model.B_, B, atol=1e-9)
    np.testing.assert_allclose(model.form_.params_["D"], D, atol=1e-9)
    # the step derived from the one CasADi definition is the generating map
    np.testing.assert_allclose(model.predict(states[0][0], inputs[0][:5]), states[0][:6], atol=1e-9)


def test_a_new_preset_through_register_preset():
    class Valley(kc.EnvPreset):
        kind = "valley"
        default_goal, default_Q, default_R = (0.45, 0.0), ((10.0, 0.0), (0.0, 1.0)), ((0.1,),)

        def success(self, states, infos=None):
            hit = np.flatnonzero(np.asarray(states)[:, 0] >= 0.45)
            return (True, int(hit[0])) if hit.size else (False, None)

    kc.register_preset("MountainCarContinuous-v0", Valley)
    try:
        car = kc.make_env("MountainCarContinuous-v0")
        assert car.kind == "valley" and np.allclose(car.goal, [0.45, 0.0])
        assert car.success(np.array([[0.0, 0.0], [0.5, 0.1]])) == (True, 1)
        with pytest.raises(ValueError, match="MountainCarContinuous-v0"):
            kc.register_preset("MountainCarContinuous-v0", type("Other", (Valley,), {}))  # no silent overwrite
    finally:
        kc.envs.unregister_preset("MountainCarContinuous-v0")
    assert kc.make_env("MountainCarContinuous-v0", goal=np.array([0.45, 0.0]),
                       Q=np.eye(2), R=np.eye(1)).kind == "generic"


def test_a_new_controller_runs_in_evaluate_with_the_riccati_gain(pendulum):
    env, data = pendulum
    model = kc.KoopmanModel(kc.Polynomial(2)).fit(data, goal=env.goal)
    ctrl = StateLQR(model, env.Q, env.R, env.bounds)
    A, B = model.state_linearisation()
    P = scipy.linalg.solve_discrete_are(A, B, env.Q, env.R)             # a second implementation
    K = np.linalg.solve(env.R + B.T @ P @ B, B.T @ P @ A)
    np.testing.assert_allclose(ctrl.K, K, rtol=1e-8, atol=1e-10)
    df = kc.evaluate(env, ctrl, seeds=[0, 1], steps=40, start="near_upright", progress=False)
    assert (df["bound_violations"] == 0).all() and (df["steps"] == 40).all()
    assert ctrl.n_calls_ == 40 and ctrl.failure_rate_ == 0.0
