"""Shared fixtures: small seeded systems and data sets."""
import numpy as np
import pytest

import koopctl as kc


def assert_one_step_matches_raw_mujoco(env, gym_id, x, u, atol=1e-12):
    """One step of the preset ``env`` from its current state ``x = [qpos, qvel]`` equals a raw
    gymnasium env ``gym_id`` set to the same qpos, qvel and stepped with the same input."""
    import gymnasium as gym

    y = env.step(u)[0]
    ref = gym.make(gym_id)
    ref.reset(seed=0)
    nq = ref.unwrapped.model.nq
    ref.unwrapped.set_state(np.asarray(x[:nq]), np.asarray(x[nq:]))
    np.testing.assert_allclose(y, ref.step(np.asarray(u, dtype=float))[0], rtol=0, atol=atol)
    ref.close()


def linear_dataset(A, B, n_traj=6, T=40, seed=0, u0=None, x_shift=None):
    """Noise-free trajectories of x⁺ = A (x − s) + B (u − u0) + s with random inputs."""
    rng = np.random.default_rng(seed)
    n, m = B.shape
    u0 = np.zeros(m) if u0 is None else np.asarray(u0, float)
    s = np.zeros(n) if x_shift is None else np.asarray(x_shift, float)
    S, U = [], []
    for _ in range(n_traj):
        x = s + rng.normal(size=n)
        xs, us = [x], rng.normal(size=(T, m)) + u0
        for u in us:
            x = A @ (x - s) + B @ (u - u0) + s
            xs.append(x)
        S.append(np.array(xs))
        U.append(us)
    return kc.Dataset.from_trajectories(S, U)


@pytest.fixture
def lin2():
    A = np.array([[0.9, 0.1], [-0.2, 0.8]])
    B = np.array([[0.0], [0.5]])
    return A, B, linear_dataset(A, B)


@pytest.fixture(scope="session")
def pendulum_data():
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=40, steps=200, seed=0)
    return env, data.split((0.7, 0.15, 0.15), seed=0)


def unstable_quadratic_system():
    """x⁺ = A x + B u + (0, 0.1 x₀²) with an unstable mode (1.05): known f, A, B and 60 short
    random episodes of it; returns (A, B, f, data)."""
    A = np.array([[1.05, 0.1], [0.0, 0.95]])
    B = np.array([[0.0], [0.3]])

    def f(x, u):
        return A @ x + B @ u + np.array([0.0, 0.1 * x[0] ** 2])

    rng = np.random.default_rng(0)
    S, U = [], []
    for _ in range(60):
        x = rng.uniform(-1, 1, 2)
        xs, us = [x], rng.normal(size=(8, 1))
        for u in us:
            x = f(x, u)
            xs.append(x)
        S.append(np.array(xs))
        U.append(us)
    return A, B, f, kc.Dataset.from_trajectories(S, U)


def rbf12_pendulum_models(env):
    """RBF(12) EDMD on 12 Pendulum-v1 episodes, both forms: the SQP tests' small lifted models."""
    data = kc.collect(env, episodes=12, steps=100, seed=0)
    return {form: kc.KoopmanModel(kc.RBF(n_centers=12, random_state=0), form=form).fit(data, env.goal)
            for form in ("linear", "bilinear")}
