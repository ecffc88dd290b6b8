"""Tests of koopctl.envs: presets, state maps, starts, collect, rollout and evaluate."""
import json
import pickle
import sys

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")

from koopctl._validation import (  # noqa: E402
    DependencyNotInstalled,
    ShapeError,
    UnknownEnvironmentError,
)
from koopctl.data import Dataset  # noqa: E402
from koopctl.envs import EnvPreset, collect, evaluate, make_env, rollout  # noqa: E402


def _angle_normalize(x):
    return ((x + np.pi) % (2 * np.pi)) - np.pi


@pytest.fixture
def pendulum():
    p = make_env("Pendulum-v1")
    yield p
    p.close()


@pytest.fixture
def lander():
    pytest.importorskip("Box2D")
    p = make_env("LunarLanderContinuous-v3")
    yield p
    p.close()


# ------------------------------------------------------------------ pendulum preset
def test_pendulum_preset_values(pendulum):
    p = pendulum
    np.testing.assert_array_equal(p.goal, [1.0, 0.0, 0.0])
    np.testing.assert_array_equal(p.Q, np.diag([1.0, 1.0, 0.1]))
    np.testing.assert_array_equal(p.R, [[0.001]])
    np.testing.assert_array_equal(p.bounds[0], [-2.0])
    np.testing.assert_array_equal(p.bounds[1], [2.0])
    assert p.dt == pytest.approx(0.05)
    assert (p.n_state, p.n_input, p.max_episode_steps) == (3, 1, 200)
    assert p.params == {"g": 10.0, "m": 1.0, "l": 1.0, "max_speed": 8.0, "max_torque": 2.0,
                        "dt": 0.05}
    assert p.state_names == ["cos_theta", "sin_theta", "theta_dot"]
    # the quadratic cost equals the env's cost θ² + 0.1 θ̇² to second order in θ
    th, thd = 0.01, 0.3
    x = np.array([np.cos(th), np.sin(th), thd])
    e = x - p.goal
    assert e @ p.Q @ e == pytest.approx(th**2 + 0.1 * thd**2, rel=1e-4)


def test_pendulum_state_map_matches_env(pendulum):
    p = pendulum
    ref = gym.make("Pendulum-v1")
    obs, _ = ref.reset(seed=3)
    x = p.reset(seed=3)
    np.testing.assert_array_equal(x, obs.astype(np.float64))
    th_true = _angle_normalize(ref.unwrapped.state[0])
    assert p.phase(x)[0, 0] == pytest.approx(th_true, abs=1e-6)
    for u in (0.5, -1.0, 2.0):
        obs, r_ref, *_ = ref.step(np.array([u]))
        x, r, *_ = p.step(np.array([u]))
        np.testing.assert_array_equal(x, obs.astype(np.float64))
        assert r == pytest.approx(r_ref)
        np.testing.assert_allclose(
            p.phase(x)[0], [_angle_normalize(ref.unwrapped.state[0]), ref.unwrapped.state[1]],
            atol=1e-6,
        )
    ref.close()


def test_pendulum_starts_in_range_and_reproducible(pendulum):
    p = pendulum
    for s in range(10):
        th, thd = p.phase(p.reset(seed=s, start="near_upright"))[0]
        assert abs(th) <= 0.5 + 1e-6 and abs(thd) <= 1.0 + 1e-6
        th_h, thd_h = p.phase(p.reset(seed=s, start="hanging"))[0]
        assert abs(abs(th_h) - np.pi) <= 0.1 + 1e-6 and thd_h == 0.0
        # the env's internal state is the wrapped angle
        assert -np.pi <= p._env.unwrapped.state[0] < np.pi
    for start in p.starts:
        np.testing.assert_array_equal(p.reset(seed=7, start=start), p.reset(seed=7, start=start))
        assert not np.array_equal(p.reset(seed=7, start=start), p.reset(seed=8, start=start))
    with pytest.raises(ValueError, match="hanging"):
        p.reset(seed=0, start="sideways")


def test_hanging_start_steps_like_the_model(pendulum):
    p = pendulum
    x0 = p.reset(seed=5, start="hanging")
    th0, _ = p.phase(x0)[0]
    g, m, l, dt = (p.params[k] for k in ("g", "m", "l", "dt"))
    u = 1.5
    thd1 = (3 * g / (2 * l) * np.sin(th0) + 3.0 / (m * l**2) * u) * dt
    x1, *_ = p.step([u])
    np.testing.assert_allclose(x1, [np.cos(th0 + thd1 * dt), np.sin(th0 + thd1 * dt), thd1],
                               atol=1e-6)


def test_pendulum_energy_convention(pendulum):
    p = pendulum
    g, m, l = (p.params[k] for k in ("g", "m", "l"))
    E = p.energy([[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0], [1.0, 0.0, 2.0]])
    np.testing.assert_allclose(E, [0.0, -m * g * l, 0.5 * m * l**2 / 3 * 4.0])
    # without torque the env's semi-implicit Euler step (dt = 0.05) keeps E within a bounded
    # band of about 0.15 m g l over a full swing; the wrong sign of the potential would swing
    # E by about 2 m g l
    out = rollout(p, lambda x: [0.0], seed=1, steps=200, start="near_upright")
    Es = p.energy(out["states"])
    assert np.ptp(Es) < 0.2 * m * g * l
    assert abs(Es[-1] - Es[0]) < 0.1 * m * g * l
    with pytest.raises(ShapeError):
        p.energy(np.zeros((4, 6)))


def test_gym_kwargs_pass_through_and_round_trip():
    p = make_env("Pendulum-v1", g=9.81)
    assert p.params["g"] == 9.81 and p.gym_kwargs == {"g": 9.81}
    env = p.make()
    assert env.unwrapped.g == 9.81
    env.close()
    d = json.loads(json.dumps(p.to_dict()))
    q = EnvPreset.from_dict(d)
    assert q.params["g"] == 9.81 and q.to_dict() == p.to_dict()
    r = pickle.loads(pickle.dumps(p))
    np.testing.assert_array_equal(r.reset(seed=0), p.reset(seed=0))
    for x in (p, q, r):
        x.close()
    with pytest.raises(TypeError, match="not_an_argument"):
        make_env("Pendulum-v1", not_an_argument=1)


def test_user_weights_override_and_are_validated():
    p = make_env("Pendulum-v1", Q=[2.0, 2.0, 0.5], R=0.1, goal=[1, 0, 0],
                 bounds=([-1.0], [1.0]))
    np.testing.assert_array_equal(p.Q, np.diag([2.0, 2.0, 0.5]))
    np.testing.assert_array_equal(p.R, [[0.1]])
    np.testing.assert_array_equal(p.bounds[1], [1.0])
    p.close()
    with pytest.raises(ShapeError, match=r"\(3, 3\)"):
        make_env("Pendulum-v1", Q=np.eye(4))
    with pytest.raises(ShapeError):
        make_env("Pendulum-v1", goal=[1.0, 0.0])
    with pytest.raises(ValueError, match="positive definite"):
        make_env("Pendulum-v1", R=0.0)
    with pytest.raises(ValueError, match="outside the action space"):
        make_env("Pendulum-v1", bounds=([-3.0], [3.0]))


# ------------------------------------------------------------------ errors and generic envs
def test_unknown_id_names_it_and_suggests():
    with pytest.raises(UnknownEnvironmentError, match="Pendulm-v1") as info:
        make_env("Pendulm-v1")
    assert "Pendulum-v1" in str(info.value)


def test_non_box_space_names_the_space():
    with pytest.raises(UnknownEnvironmentError, match="CartPole-v1.*Discrete"):
        make_env("CartPole-v1")


def test_missing_gymnasium_raises_dependency_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "gymnasium", None)
    with pytest.raises(DependencyNotInstalled, match="pip install"):
        make_env("Pendulum-v1")


def test_missing_box2d_raises_dependency_error(monkeypatch):
    monkeypatch.setitem(sys.modules, "Box2D", None)
    with pytest.raises(DependencyNotInstalled, match="box2d"):
        make_env("LunarLanderContinuous-v3")


def test_generic_box_env_needs_goal_q_r():
    with pytest.raises(ValueError, match="missing: goal, Q, R"):
        make_env("MountainCarContinuous-v0")
    with pytest.raises(ValueError, match="missing: R"):
        make_env("MountainCarContinuous-v0", goal=[0.45, 0.0], Q=[1.0, 1.0])
    p = make_env("MountainCarContinuous-v0", goal=[0.45, 0.0], Q=[1.0, 1.0], R=[0.1])
    assert (p.n_state, p.n_input, p.dt) == (2, 1, None)
    np.testing.assert_array_equal(p.bounds[0], [-1.0])
    ref = gym.make("MountainCarContinuous-v0")
    obs, _ = ref.reset(seed=2)
    np.testing.assert_array_equal(p.reset(seed=2), obs.astype(np.float64))
    ref.close()
    # no built-in success criterion: NotImplementedError, and evaluate records None
    with pytest.raises(NotImplementedError):
        p.success(np.zeros((3, 2)))
    df = evaluate(p, lambda x: [0.0], seeds=[0], steps=5, progress=False)
    assert df["success"].iloc[0] is None and df["steps"].iloc[0] == 5
    p.close()


# ------------------------------------------------------------------ collect and rollout
def test_collect_reproducible_and_within_bounds(pendulum):
    a = collect(pendulum, episodes=3, steps=30, seed=4)
    b = collect(pendulum, episodes=3, steps=30, seed=4)
    c = collect(pendulum, episodes=3, steps=30, seed=5)
    assert isinstance(a, Dataset) and a.n_trajectories == 3 and a.n_transitions == 90
    for x, y in zip(a.states + a.inputs, b.states + b.inputs):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.inputs[0], c.inputs[0])
    U = np.concatenate(a.inputs)
    assert U.min() >= -2.0 and U.max() <= 2.0 and U.std() > 0.3
    assert a.meta["seed"] == 4 and a.meta["policy"] == "random"
    assert a.meta["ou_theta"] == 0.15 and a.meta["ou_sigma"] == 0.2
    assert a.meta["state_names"] == pendulum.state_names and a.meta["steps"] == 30
    assert a.meta["env"] == pendulum.to_dict()
    json.dumps(a.meta)
    # the recorded inputs really drove the recorded states
    ref = gym.make("Pendulum-v1")
    obs, _ = ref.reset(seed=a.meta["env_seeds"][1])
    np.testing.assert_array_equal(a.states[1][0], obs)
    for t in range(5):
        obs, *_ = ref.step(a.inputs[1][t])
        np.testing.assert_array_equal(a.states[1][t + 1], obs)
    ref.close()


def test_collect_other_policies(pendulum):
    u = collect(pendulum, episodes=2, steps=20, seed=0, policy="uniform")
    assert np.concatenate(u.inputs).min() >= -2.0
    seen = []

    def pol(x, rng):
        seen.append(rng)
        return np.array([5.0])

    c = collect(pendulum, episodes=2, steps=10, seed=0, policy=pol, ou_sigma=0.0)
    np.testing.assert_array_equal(np.concatenate(c.inputs), 2.0)  # clipped to the bounds
    assert isinstance(seen[0], np.random.Generator)
    assert c.meta["policy"].startswith("callable:")
    with pytest.raises(ValueError, match="policy"):
        collect(pendulum, episodes=1, steps=5, policy="greedy")
    with pytest.raises(TypeError):
        collect(pendulum, episodes=1, steps=5, noise=0.1)


def test_rollout_records_raw_and_clipped_inputs(pendulum):
    out = rollout(pendulum, lambda x: [3.0], seed=0, steps=4)
    assert out["states"].shape == (5, 3) and out["inputs"].shape == (4, 1)
    np.testing.assert_array_equal(out["inputs"], 2.0)
    np.testing.assert_array_equal(out["raw_inputs"], 3.0)
    np.testing.assert_allclose(out["violations"], 1.0)
    with pytest.raises(ShapeError, match="step 0"):
        rollout(pendulum, lambda x: [0.0, 0.0], seed=0, steps=3)
    with pytest.raises(ValueError, match="NaN"):
        rollout(pendulum, lambda x: [np.nan], seed=0, steps=3)


# ------------------------------------------------------------------ evaluate
def test_evaluate_zero_torque_return_matches_hand_stepping(pendulum):
    df = evaluate(pendulum, lambda x: np.zeros(1), seeds=[0, 1], progress=False)
    assert list(df["seed"]) == [0, 1] and list(df["steps"]) == [200, 200]
    for s in (0, 1):
        ref = gym.make("Pendulum-v1")
        obs, _ = ref.reset(seed=s)
        total, done = 0.0, False
        while not done:
            obs, r, term, trunc, _ = ref.step(np.zeros(1, dtype=np.float32))
            total += r
            done = term or trunc
        ref.close()
        row = df[df["seed"] == s].iloc[0]
        assert row["return"] == pytest.approx(total, rel=1e-12)
        np.testing.assert_allclose([row["final_cos_theta"], row["final_sin_theta"],
                                    row["final_theta_dot"]], obs, rtol=0, atol=1e-7)
    assert (df["bound_violations"] == 0).all() and (df["solver_failures"] == 0).all()
    assert {"median_solve_ms", "max_solve_ms", "success", "steps_to_success"} <= set(df.columns)


class _FakeController:
    """Follows the controller protocol; fails its 'solve' on every third step."""

    def __init__(self, u):
        self.u = u
        self.resets = 0

    def reset(self):
        self.resets += 1
        self.k = 0

    def __call__(self, x):
        self.k += 1
        self.last_success = self.k % 3 != 0
        self.last_status = "ok" if self.last_success else "Maximum_Iterations_Exceeded"
        self.last_iterations = 7
        self.last_solve_time = 0.002
        return np.array([self.u])


def test_evaluate_counts_bound_violations_and_failures(pendulum):
    ctrl = _FakeController(2.5)
    with pytest.warns(kc.SolverFailureWarning, match="20 of its 60 calls"):
        df, trajs = evaluate(pendulum, ctrl, seeds=[3, 4], steps=30, progress=False,
                             return_trajectories=True)
    assert ctrl.resets == 2
    np.testing.assert_allclose(df["failure_rate"], [1 / 3, 1 / 3])
    assert list(df["bound_violations"]) == [30, 30]
    assert df["max_violation"].iloc[0] == pytest.approx(0.5)
    assert list(df["solver_failures"]) == [10, 10]
    assert df["failure_statuses"].iloc[0] == "Maximum_Iterations_Exceeded:10"
    assert df["median_solve_ms"].iloc[0] == pytest.approx(2.0)
    assert df["mean_iterations"].iloc[0] == 7
    np.testing.assert_array_equal(trajs[0]["inputs"], 2.0)  # clipped before it was sent
    np.testing.assert_array_equal(trajs[0]["raw_inputs"], 2.5)
    assert trajs[0]["seed"] == 3 and trajs[0]["states"].shape == (31, 3)
    with pytest.warns(kc.SolverFailureWarning):
        ok = evaluate(pendulum, _FakeController(2.0), seeds=[3], steps=10, progress=False)
    assert ok["bound_violations"].iloc[0] == 0


def test_pendulum_success_on_synthetic_trajectory(pendulum):
    T = 60
    th = np.concatenate([np.linspace(np.pi - 0.01, 0.2, 30), np.full(T + 1 - 30, 0.05)])
    thd = np.zeros(T + 1)
    X = np.column_stack([np.cos(th), np.sin(th), thd])
    assert pendulum.success(X) == (True, 30)
    X_late = X.copy()
    X_late[-5, 2] = 0.6  # too fast inside the last 20 steps
    assert pendulum.success(X_late) == (False, None)
    X_early = X.copy()
    X_early[-25, 2] = 0.6  # outside the last 20 steps: still a success, but later
    assert pendulum.success(X_early) == (True, T + 1 - 24)
    assert pendulum.success(X[-10:]) == (False, None)  # shorter than the window


# ------------------------------------------------------------------ lander
def test_lander_preset_and_state_map(lander):
    p = lander
    assert (p.n_state, p.n_input, p.max_episode_steps) == (6, 2, 1000)
    assert p.dt == pytest.approx(0.02)
    np.testing.assert_array_equal(p.goal, np.zeros(6))
    # default action map "pdm": inputs are mean engine powers, main in [0, 1], side in [-1, 1]
    assert p.action_map == "pdm"
    np.testing.assert_array_equal(p.bounds[0], [0.0, -1.0])
    np.testing.assert_array_equal(p.bounds[1], [1.0, 1.0])
    ref = gym.make("LunarLander-v3", continuous=True)
    obs, _ = ref.reset(seed=11)
    x = p.reset(seed=11)
    np.testing.assert_array_equal(x, obs[[0, 1, 4, 2, 3, 5]])
    u = np.array([0.7, -0.8])  # above the engines' 50 % minimum: passed through as powers
    np.testing.assert_allclose(p.to_action(u), [0.4, -0.8])  # main power (a0 + 1)/2 = 0.7
    p.reset(seed=11)
    obs, *_ = ref.step(np.array([0.4, -0.8]))
    x, *_ = p.step(u)
    np.testing.assert_array_equal(x, obs[[0, 1, 4, 2, 3, 5]])
    np.testing.assert_array_equal(p.observe(np.stack([obs, obs])), np.stack([x, x]))
    # flags: the helipad edges in observation units
    un = ref.unwrapped
    half_w = 600 / 30.0 / 2
    x1, x2 = p.params["helipad_x_obs"]
    assert x1 == pytest.approx((un.helipad_x1 - half_w) / half_w)
    assert x2 == pytest.approx((un.helipad_x2 - half_w) / half_w)
    assert (x1, x2) == pytest.approx((-0.2, 0.2))
    ref.close()
    with pytest.raises(NotImplementedError):
        p.energy(np.zeros((2, 6)))


def test_lander_identity_action_map():
    pytest.importorskip("Box2D")
    p = make_env("LunarLanderContinuous-v3", action_map="identity")
    np.testing.assert_array_equal(p.bounds[0], [-1.0, -1.0])
    np.testing.assert_array_equal(p.bounds[1], [1.0, 1.0])
    p.reset(seed=0)
    u = np.array([0.3, -0.2])
    np.testing.assert_array_equal(p.to_action(u), u)
    q = EnvPreset.from_dict(p.to_dict())
    assert q.action_map == "identity"
    p.close()
    q.close()
    with pytest.raises(ValueError, match="action_map"):
        make_env("LunarLanderContinuous-v3", action_map="pwm")
    with pytest.raises(ValueError, match="action_map.*option of LanderPreset"):
        make_env("Pendulum-v1", action_map="identity")


def test_lander_alias_and_discrete_lander():
    pytest.importorskip("Box2D")
    p = make_env("LunarLander-v3", continuous=True)
    assert p.n_state == 6 and p.gym_kwargs == {"continuous": True}
    q = EnvPreset.from_dict(p.to_dict())
    assert q.action_map == p.action_map == "pdm"
    np.testing.assert_array_equal(q.reset(seed=1), p.reset(seed=1))
    p.close()
    q.close()
    with pytest.raises(UnknownEnvironmentError, match="Discrete.*continuous=True"):
        make_env("LunarLander-v3")


def test_lander_collect_keeps_terminated_episodes(lander):
    d = collect(lander, episodes=3, steps=1000, seed=0)
    lengths = [u.shape[0] for u in d.inputs]
    assert all(1 <= t < 1000 for t in lengths)  # the random actor crashes every time
    U = np.concatenate(d.inputs)
    assert U.min() >= -1.0 and U.max() <= 1.0


def test_lander_success_on_synthetic_trajectory(lander):
    X = np.zeros((11, 6))
    rest = {"lander_awake": False, "lander_crashed": False}
    assert lander.success(X, [{}] * 9 + [rest]) == (True, 10)
    assert lander.success(X, rest) == (True, 10)
    X_off = X.copy()
    X_off[-1, 0] = 0.3  # landed outside the flags
    assert lander.success(X_off, rest) == (False, None)
    assert lander.success(X, {"lander_awake": True, "lander_crashed": False}) == (False, None)
    assert lander.success(X, {"lander_awake": False, "lander_crashed": True}) == (False, None)
    with pytest.raises(ValueError, match="lander_awake"):
        lander.success(X)


def test_lander_evaluate_detects_a_real_landing(lander):
    from gymnasium.envs.box2d.lunar_lander import heuristic

    def land(x):  # the env's own heuristic pilot, fed the observation rebuilt from the state
        obs = np.array([x[0], x[1], x[3], x[4], x[2], x[5], 0.0, 0.0])
        # its env action as engine powers (preset inputs), which the modulator passes through
        return lander.engine_power(heuristic(lander._env.unwrapped, obs))[0]

    df = evaluate(lander, land, seeds=[0], progress=False)
    row = df.iloc[0]
    assert row["success"] and row["terminated"] and row["steps_to_success"] == row["steps"]
    assert abs(row["final_y"]) < 0.01  # the landed height is the goal's y = 0


# ------------------------------------------------------------------ registry and the generic path
import koopctl as kc  # noqa: E402,I001

_A = np.array([[1.0, 0.1], [0.0, 1.0]])  # a double integrator, one step
_B = np.array([[0.005], [0.1]])


class _DoubleIntegrator(gym.Env):
    """x⁺ = A x + B u with Box spaces and no dt attribute; reward −xᵀx − 0.1u²."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-10.0, 10.0, shape=(2,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        lim = (options or {}).get("spread", 1.0)
        self.x = self.np_random.uniform(-lim, lim, size=2)
        return self.x.copy(), {}

    def step(self, action):
        u = np.clip(np.asarray(action, dtype=float), -1.0, 1.0)
        r = -float(self.x @ self.x) - 0.1 * float(u @ u)
        self.x = _A @ self.x + _B @ u
        return self.x.copy(), r, False, False, {}


class _DoubleIntegratorPreset(kc.EnvPreset):
    kind = "double_integrator"
    starts = ("reset", "near")
    default_goal = (0.0, 0.0)
    default_Q = ((1.0, 0.0), (0.0, 1.0))
    default_R = ((0.1,),)

    def setup(self, env):
        super().setup(env)
        self.state_names, self.input_names = ["position", "velocity"], ["force"]

    def reset_env(self, env, seed, start):
        return env.reset(seed=seed, options={"spread": 0.1 if start == "near" else 1.0})[0]

    def success(self, states, infos=None):
        ok = np.abs(np.asarray(states)[:, 0]) < 0.05
        bad = np.flatnonzero(~ok)
        if ok[-1]:
            return True, int(bad[-1] + 1) if bad.size else 0
        return False, None

    def default_phases(self):
        return (kc.Phase.below("parked", index=0, threshold=-5.0, input=[0.0]),)


@pytest.fixture
def double_integrator():
    gym.register("KoopctlTestDoubleIntegrator-v0", entry_point=_DoubleIntegrator,
                 max_episode_steps=80)
    kc.envs.register_preset("KoopctlTestDoubleIntegrator-v0", _DoubleIntegratorPreset)
    yield "KoopctlTestDoubleIntegrator-v0"
    kc.envs.unregister_preset("KoopctlTestDoubleIntegrator-v0")
    del gym.registry["KoopctlTestDoubleIntegrator-v0"]


def test_a_user_registered_env_and_preset_run_the_whole_path(double_integrator):
    env = kc.make_env(double_integrator)
    assert isinstance(env, _DoubleIntegratorPreset) and env.dt is None
    assert env.state_names == ["position", "velocity"] and [p.name for p in env.phases] == ["parked"]
    assert kc.envs.registered_presets()[double_integrator] == "_DoubleIntegratorPreset"
    data = kc.collect(env, episodes=6, steps=40, seed=0)
    assert data.meta["env"]["dt"] is None
    model = kc.KoopmanModel(kc.Identity()).fit(data, goal=env.goal)
    assert model.dt_ is None
    # DMD of a linear system recovers it exactly (goal 0 and u0 = 0 here)
    np.testing.assert_allclose(model.A_, _A, atol=1e-8)
    np.testing.assert_allclose(model.B_, _B, atol=1e-8)
    np.testing.assert_allclose(model.u0_, [0.0], atol=1e-8)
    # the LQR return against an independent closed-loop simulation with scipy's Riccati gain
    from scipy.linalg import solve_discrete_are

    P = solve_discrete_are(_A, _B, env.Q, env.R)
    K = np.linalg.solve(env.R + _B.T @ P @ _B, _B.T @ P @ _A)
    lqr = kc.LQR(model, env.Q, env.R, env.bounds)
    df = kc.evaluate(env, lqr, seeds=[3], start="near", progress=False)
    x = env.reset(seed=3, start="near")
    ret = 0.0
    for _ in range(80):
        u = np.clip(-K @ x, -1.0, 1.0)
        ret += -float(x @ x) - 0.1 * float(u @ u)
        x = _A @ x + _B @ u
    assert df["return"].iloc[0] == pytest.approx(ret, rel=1e-6)
    assert df["success"].iloc[0] and df["phase_steps"].iloc[0] == 0
    for ctrl in (kc.LinearMPC(model, 10, env.Q, env.R, env.bounds),
                 kc.NonlinearMPC(model, 10, env.Q, env.R, env.bounds)):
        df = kc.evaluate(env, ctrl, seeds=[3], start="near", progress=False)
        assert df["return"].iloc[0] == pytest.approx(ret, rel=1e-3)  # the bounds do not bind here
    # the phase replaces the input where it is active
    assert env.apply_phases(np.array([-6.0, 0.0]), np.array([0.7]))[1] == "parked"
    env.close()


def test_register_preset_checks_its_arguments(double_integrator):
    with pytest.raises(ValueError, match="already has the preset"):
        kc.envs.register_preset(double_integrator, kc.envs.GenericPreset)
    with pytest.raises(TypeError, match="subclass of koopctl.EnvPreset"):
        kc.envs.register_preset("Other-v0", object)
    with pytest.raises(KeyError, match="Nope-v0"):
        kc.envs.unregister_preset("Nope-v0")
    assert kc.envs.preset_class("MountainCarContinuous-v0") is kc.envs.GenericPreset
    with pytest.raises(ValueError, match="unknown start 'far'"):
        kc.make_env(double_integrator).reset(seed=0, start="far")
    with pytest.raises(TypeError, match="Phase objects"):
        kc.make_env(double_integrator, phases=[lambda x: True])
    with pytest.raises(ShapeError):
        kc.make_env(double_integrator, phases=[kc.Phase.below("p", 0, 0.0, [0.0, 0.0])])


def test_generic_path_mountain_car_end_to_end():
    """make_env → collect → fit → LQR / LinearMPC / NonlinearMPC → evaluate, dt unknown."""
    env = kc.make_env("MountainCarContinuous-v0", goal=np.array([0.45, 0.0]),
                      Q=np.diag([10.0, 1.0]), R=np.array([[0.1]]))
    data = kc.collect(env, episodes=4, steps=60, seed=0)
    model = kc.KoopmanModel(kc.RBF(n_centers=10, random_state=0)).fit(data, goal=env.goal)
    assert model.dt_ is None and model.n_lift_ == 12
    for ctrl in (kc.LQR(model, env.Q, env.R, env.bounds),
                 kc.LinearMPC(model, 5, env.Q, env.R, env.bounds),
                 kc.NonlinearMPC(model, 5, env.Q, env.R, env.bounds)):
        df, tr = kc.evaluate(env, ctrl, seeds=[0], steps=20, progress=False,
                             return_trajectories=True)
        assert df["steps"].iloc[0] == 20 and df["bound_violations"].iloc[0] == 0
        # the return is the env's: −0.1 u² per step (no flag reached in 20 steps)
        assert df["return"].iloc[0] == pytest.approx(-0.1 * float(np.sum(tr[0]["inputs"] ** 2)))
    env.close()


def test_preset_start_check_and_episode_length_are_public():
    p = make_env("Pendulum-v1")
    assert p.episode_length(None) == 200 == p.max_episode_steps       # gymnasium's time limit
    assert p.episode_length(17) == 17
    with pytest.raises(ValueError):
        p.episode_length(0)
    p.check_start("hanging")
    with pytest.raises(ValueError, match="unknown start 'upside'.*'reset'"):
        p.check_start("upside")
    p.close()
