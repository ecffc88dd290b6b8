"""The CartPoleSwingUp-v0 preset, its true dynamics, and the generic true-model MPC."""
import sys

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("gymnasium_cartpole_swingup")

import casadi as ca  # noqa: E402

import koopctl as kc  # noqa: E402
from koopctl._validation import DependencyNotInstalled  # noqa: E402
from koopctl.envs import CartPolePreset  # noqa: E402


@pytest.fixture
def cartpole():
    p = kc.make_env("CartPoleSwingUp-v0")
    yield p
    p.close()


def test_cartpole_preset_values(cartpole):
    p = cartpole
    assert isinstance(p, CartPolePreset)
    assert (p.n_state, p.n_input, p.max_episode_steps) == (5, 1, 300)
    np.testing.assert_array_equal(p.goal, [0.0, 0.0, 0.0, 1.0, 0.0])
    np.testing.assert_array_equal(p.Q, np.diag([1.0, 0.1, 1.0, 1.0, 0.1]))
    np.testing.assert_array_equal(p.R, [[0.01]])
    np.testing.assert_array_equal(p.bounds[0], [-1.0])
    np.testing.assert_array_equal(p.bounds[1], [1.0])
    assert p.dt == pytest.approx(0.1)
    assert p.params == {"g": 9.82, "m_c": 0.5, "m_p": 0.5, "l": 0.6, "force_mag": 10.0,
                        "b": 0.1, "dt": 0.1, "x_threshold": 2.4}
    assert p.state_names == ["x", "x_dot", "sin_theta", "cos_theta", "theta_dot"]
    # the state is the env's trig observation, from the hanging reset
    x = p.reset(seed=0)
    s = p._env.unwrapped.state
    np.testing.assert_allclose(x, [s[0], s[1], np.sin(s[2]), np.cos(s[2]), s[3]], atol=1e-6)
    assert x[3] < -0.99
    # the quadratic cost is twice the per-step reward loss 1 − cos θ cos x to second order
    th, xc = 0.01, 0.02
    e = np.array([xc, 0.0, np.sin(th), np.cos(th), 0.0]) - p.goal
    assert e @ p.Q @ e == pytest.approx(2 * (1 - np.cos(th) * np.cos(xc)), rel=1e-3)


def test_cartpole_episode_length_and_obs_mode_options():
    p = kc.make_env("CartPoleSwingUp-v0", max_episode_steps=40)
    assert p.max_episode_steps == 40
    df = kc.evaluate(p, lambda x: np.zeros(1), seeds=[0], progress=False)
    assert df["steps"].iloc[0] == 40
    p.close()
    with pytest.raises(ValueError, match="trig"):
        kc.make_env("CartPoleSwingUp-v0", obs_mode="raw")


def test_cartpole_missing_package_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium_cartpole_swingup", None)
    with pytest.raises(DependencyNotInstalled, match=r"koopctl\[cartpole\]"):
        CartPolePreset.register_gym("CartPoleSwingUp-v0")


def test_cartpole_near_goal_start_in_its_box_and_reproducible(cartpole):
    p = cartpole
    X = np.array([p.reset(seed=s, start="near_goal") for s in range(30)])
    hx, hxd, hth, hthd = p.near_goal_box
    th = np.arctan2(X[:, 2], X[:, 3])
    assert np.all(np.abs(X[:, 0]) <= hx) and np.all(np.abs(X[:, 1]) <= hxd + 1e-6)
    assert np.all(np.abs(th) <= hth + 1e-6) and np.all(np.abs(X[:, 4]) <= hthd + 1e-6)
    assert np.all(X[:, 3] > np.cos(hth) - 1e-6)
    assert np.std(th) > 0.1  # spread over the box, not one state
    np.testing.assert_array_equal(p.reset(seed=4, start="near_goal"), X[4])


def test_cartpole_success_both_ways(cartpole):
    p = cartpole
    T = 120

    def traj(theta, x=None):
        z = np.zeros(len(theta))
        x = z if x is None else x
        return np.column_stack([x, z, np.sin(theta), np.cos(theta), z])

    theta = np.where(np.arange(T + 1) < 40, np.pi, 0.1)  # up (cos 0.1 = 0.995) from step 40
    assert p.success(traj(theta)) == (True, 40)
    # up only for the last 49 states: not held long enough
    late = np.where(np.arange(T + 1) < T + 1 - 49, np.pi, 0.0)
    assert p.success(traj(late)) == (False, None)
    # cos θ = cos 0.33 = 0.946 < 0.95 at the end: not up
    assert p.success(traj(np.full(T + 1, 0.33))) == (False, None)
    assert p.success(traj(np.full(T + 1, 0.3))) == (True, 0)  # cos 0.3 = 0.955
    # the pole up but the cart off the track at the end
    x = np.where(np.arange(T + 1) > T - 3, 2.5, 0.0)
    assert p.success(traj(np.zeros(T + 1), x)) == (False, None)
    assert p.success(traj(np.zeros(20))) == (False, None)  # shorter than the window


def test_cartpole_true_dynamics_match_the_env_step(cartpole):
    p = cartpole
    f = p.true_dynamics()
    assert isinstance(f, ca.Function) and f.name_in() == ["x", "u"]
    e = p.make()
    e.reset(seed=0)
    rng = np.random.default_rng(1)
    for _ in range(200):
        s = np.array([rng.uniform(-2, 2), rng.uniform(-4, 4), rng.uniform(-np.pi, np.pi),
                      rng.uniform(-10, 10)])
        u = rng.uniform(-1, 1, size=1)
        obs, _ = e.reset(options={"initial_state": s})
        nxt, *_ = e.step(u.astype(np.float32))
        mine = np.array(f(np.asarray(obs, float), float(np.float32(u[0])))).ravel()
        assert np.all(np.isfinite(mine))
        # the env steps in float32
        np.testing.assert_allclose(mine, nxt, rtol=2e-6, atol=2e-6 * (1 + np.abs(nxt).max()))
    e.close()
    # upright at rest with zero force is an equilibrium; the hanging rest too
    np.testing.assert_allclose(np.array(f(p.goal, 0.0)).ravel(), p.goal, atol=1e-15)
    down = np.array([0.0, 0.0, 0.0, -1.0, 0.0])
    np.testing.assert_allclose(np.array(f(down, 0.0)).ravel(), down, atol=1e-15)


def test_true_model_mpc_swings_up_and_holds(cartpole):
    ctrl = kc.TrueModelMPC(cartpole, horizon=10, n_starts=3)
    assert ctrl.ocp.horizon == 10
    np.testing.assert_array_equal(ctrl.ocp.Q, cartpole.Q)
    np.testing.assert_array_equal(ctrl.ocp.R, cartpole.R)
    df = kc.evaluate(cartpole, ctrl, seeds=[0], steps=70, progress=False)
    row = df.iloc[0]
    assert row["success"] and row["solver_failures"] == 0 and row["bound_violations"] == 0
    assert row["steps_to_success"] < 20


def test_true_model_mpc_bounded_and_equals_lqr_on_a_linear_preset():
    """On a linear system with the DARE terminal weight and inactive bounds, the MPC is LQR."""
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])

    class Lin(gym.Env):
        def __init__(self):
            self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float64)
            self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

        def reset(self, seed=None, options=None):
            super().reset(seed=seed)
            self.x = self.np_random.uniform(-0.1, 0.1, size=2)
            return self.x.copy(), {}

        def step(self, u):
            self.x = A @ self.x + B @ np.clip(u, -1, 1)
            return self.x.copy(), 0.0, False, False, {}

    class LinPreset(kc.EnvPreset):
        kind = "linear-test"
        default_goal, default_Q, default_R = (0.0, 0.0), (1.0, 1.0), ((0.1,),)

        def true_dynamics(self):
            x, u = ca.SX.sym("x", 2), ca.SX.sym("u", 1)
            return ca.Function("lin", [x, u], [ca.DM(A) @ x + ca.DM(B) @ u])

    gym.register("KoopctlTestTrueLinear-v0", entry_point=Lin, max_episode_steps=20)
    kc.envs.register_preset("KoopctlTestTrueLinear-v0", LinPreset)
    try:
        env = kc.make_env("KoopctlTestTrueLinear-v0")
        from scipy.linalg import solve_discrete_are

        P = solve_discrete_are(A, B, env.Q, env.R)
        K = np.linalg.solve(env.R + B.T @ P @ B, B.T @ P @ A)
        ctrl = kc.TrueModelMPC(env, horizon=8, terminal="dare")
        x = env.reset(seed=2)
        for _ in range(5):
            u = ctrl(x)
            assert ctrl.last_success and u.shape == (1,) and abs(u[0]) <= 1.0
            np.testing.assert_allclose(u, -K @ x, atol=1e-7)
            x = env.step(u)[0]
        # large states: the bound binds and the input stays inside it
        ctrl.reset()
        u = ctrl(np.array([8.0, 5.0]))
        assert u[0] == pytest.approx(-1.0, abs=1e-9)
        env.close()
    finally:
        kc.envs.unregister_preset("KoopctlTestTrueLinear-v0")
        del gym.registry["KoopctlTestTrueLinear-v0"]


def test_true_model_mpc_needs_true_dynamics():
    env = kc.make_env("MountainCarContinuous-v0", goal=[0.45, 0.0], Q=[1.0, 1.0], R=[[0.1]])
    with pytest.raises(ValueError, match="true_dynamics"):
        kc.TrueModelMPC(env)
    with pytest.raises(ValueError, match="TrueModelMPC"):
        kc.OracleMPC(kc.make_env("CartPoleSwingUp-v0"))
    env.close()


def test_pendulum_true_dynamics_match_the_env_and_the_oracle():
    """The pendulum's trig-state step against the env, and TrueModelMPC against OracleMPC
    (a second implementation: [θ, θ̇] coordinates, the same preset cost and horizon)."""
    env = kc.make_env("Pendulum-v1")
    f = env.true_dynamics()
    e = env.make()
    e.reset(seed=0)
    rng = np.random.default_rng(3)
    for _ in range(50):
        th, thd, u = rng.uniform(-np.pi, np.pi), rng.uniform(-6, 6), rng.uniform(-2, 2)
        e.unwrapped.state = np.array([th, thd])
        obs = e.step(np.array([u], dtype=np.float32))[0]
        mine = np.array(f([np.cos(th), np.sin(th), thd], float(np.float32(u)))).ravel()
        np.testing.assert_allclose(mine, obs, atol=1e-5)
    e.close()
    true = kc.TrueModelMPC(env, horizon=10, terminal="stage", n_starts=1)
    oracle = kc.OracleMPC(env, horizon=10, cost="preset", terminal="stage", n_starts=1)
    for seed in range(3):
        true.reset()
        oracle.reset()
        x = env.reset(seed=seed, start="near_upright")
        for _ in range(4):
            u = true(x)
            np.testing.assert_allclose(u, oracle(x), atol=1e-5)
            x = env.step(u)[0]
    env.close()
