"""The generic preset's "near_goal" start on gymnasium MuJoCo envs and its success= option."""
import json
import warnings

import numpy as np
import pytest

import koopctl as kc
from koopctl import ShapeError
from koopctl.envs import EnvPreset, make_env
from koopctl.envs.generic import NEAR_GOAL_SPREAD, GenericPreset
from conftest import assert_one_step_matches_raw_mujoco

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

IDP = "InvertedDoublePendulum-v5"
IDP_GOAL = [0, 0, 0, 1, 1, 0, 0, 0, 0]        # upright: x, sin θ1, sin θ2, cos θ1, cos θ2, ẋ, θ̇1, θ̇2, force
IP_ALIAS = "KoopctlGenericIP-v0"              # InvertedPendulum-v5's env, without its preset
if IP_ALIAS not in gym.registry:
    gym.register(id=IP_ALIAS, entry_point="gymnasium.envs.mujoco.inverted_pendulum_v5:InvertedPendulumEnv",
                 max_episode_steps=1000)
CAR = "MountainCarContinuous-v0"


def car_right(states, infos=None):
    """Success: the car's position passes −0.4 (a module-level test, importable by name)."""
    X = np.asarray(states)
    hit = np.flatnonzero(X[:, 0] > -0.4)
    return (True, int(hit[0])) if hit.size else (False, None)


def car_bad_return(states, infos=None):
    return True


class Tests:
    @staticmethod
    def always(states, infos=None):
        return True, 0


def _idp(**kw):
    return make_env(IDP, goal=IDP_GOAL, Q=np.eye(9), R=np.eye(1), **kw)


# ------------------------------------------------------------------ near_goal, obs = [qpos, qvel]
def test_near_goal_when_the_observation_is_qpos_qvel():
    goal = np.array([0.1, 0.0, 0.0, 0.0])
    spread = np.array([0.2, 0.1, 0.3, 0.3])
    env = make_env(IP_ALIAS, goal=goal, Q=np.eye(4), R=np.eye(1), near_goal_spread=spread)
    assert type(env) is GenericPreset and env.can_set_state and env.starts == ("reset", "near_goal")
    X = np.array([env.reset(seed=s, start="near_goal") for s in range(30)])
    assert np.all(np.abs(X - goal) <= spread) and np.all(np.abs(X - goal).max(0) > 0.5 * spread)
    # the draw is goal + spread * U(-1, 1) from default_rng([seed, 7193]), in state coordinates
    r = np.random.default_rng([7, 7193]).uniform(-1.0, 1.0, size=4)
    np.testing.assert_allclose(X[7], goal + spread * r, rtol=0, atol=1e-15)
    # the state set is the state observed, and the env is in it: one step matches a raw env set
    # to the same qpos, qvel
    x = env.reset(seed=7, start="near_goal")
    assert_one_step_matches_raw_mujoco(env, IP_ALIAS, x, [0.5])
    env.reset(seed=0)
    target = np.array([0.05, -0.02, 0.3, -0.1])
    np.testing.assert_array_equal(env.set_env_state(env.make(), target), target)
    # the same draw as the hand-written InvertedPendulum preset with the same box
    ip = make_env("InvertedPendulum-v5", goal=goal)
    np.testing.assert_allclose(ip.reset(seed=7, start="near_goal"), X[7], rtol=0, atol=1e-15)


def test_near_goal_default_spread_and_errors():
    env = make_env(IP_ALIAS, goal=[0, 0, 0, 0], Q=np.eye(4), R=np.eye(1))
    X = np.array([env.reset(seed=s, start="near_goal") for s in range(20)])
    assert np.all(np.abs(X) <= NEAR_GOAL_SPREAD) and np.abs(X).max() > 0.5 * NEAR_GOAL_SPREAD
    assert "near_goal_spread" not in env.to_dict()            # the default is not recorded
    with pytest.raises(ShapeError, match="nq \\+ nv = 2 \\+ 2"):
        make_env(IP_ALIAS, goal=[0, 0, 0, 0], Q=np.eye(4), R=np.eye(1), near_goal_spread=[0.1, 0.1])
    with pytest.raises(ValueError, match="finite and >= 0"):
        make_env(IP_ALIAS, goal=[0, 0, 0, 0], Q=np.eye(4), R=np.eye(1), near_goal_spread=-0.1)
    with pytest.raises(ValueError, match="MuJoCo envs only.*set_env_state"):
        make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]], near_goal_spread=0.1)
    car = make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]])
    with pytest.raises(ValueError, match="not a gymnasium MuJoCo env.*set_env_state"):
        car.reset(seed=0, start="near_goal")
    with pytest.raises(ValueError, match="option of GenericPreset, not of PendulumPreset"):
        make_env("Pendulum-v1", near_goal_spread=0.1)


# ------------------------------------------------------------------ near_goal, another observation
def _idp_obs(qpos, qvel, force):
    """InvertedDoublePendulum-v5's observation, written out (gymnasium's docs)."""
    return np.concatenate([qpos[:1], np.sin(qpos[1:]), np.cos(qpos[1:]), np.clip(qvel, -10, 10),
                           [force]])


def test_near_goal_around_the_reset_pose_when_the_observation_is_not_qpos_qvel():
    env = _idp(near_goal_spread=[0.2, 0.1, 0.05, 0.3, 0.2, 0.1])
    assert env.starts == ("reset", "near_goal") and not env.can_set_state
    spread = np.array([0.2, 0.1, 0.05, 0.3, 0.2, 0.1])
    ref = env.make()   # a second env only for its constraint force at each pose
    un = ref.unwrapped
    for s in range(10):
        x = env.reset(seed=s, start="near_goal")
        # the drawn pose, qpos = init_qpos + s_q U, qvel = init_qvel + s_v U (init: zeros)
        r = np.random.default_rng([s, 7193]).uniform(-1.0, 1.0, size=6)
        q, v = spread[:3] * r[:3], spread[3:] * r[3:]
        un.set_state(q, v)
        np.testing.assert_allclose(x, _idp_obs(q, v, un.data.qfrc_constraint[0]), rtol=0, atol=1e-12)
        np.testing.assert_allclose(x[1:3] ** 2 + x[3:5] ** 2, 1.0, rtol=0, atol=1e-12)
    with pytest.raises(NotImplementedError, match="set_env_state"):
        env.set_env_state(ref, np.array(IDP_GOAL, dtype=float))
    ref.close()
    d = env.to_dict()
    assert d["near_goal_spread"] == spread.tolist() and EnvPreset.from_dict(d).to_dict() == d


def test_near_goal_refused_when_the_reset_pose_is_not_the_goal():
    env = make_env(IDP, goal=np.zeros(9), Q=np.eye(9), R=np.eye(1))   # cos θ = 0: not upright
    assert env.starts == ("reset",)
    with pytest.raises(ValueError, match=r"reset pose.*x3: 1 \(goal 0\), x4: 1 \(goal 0\)"):
        env.reset(seed=0, start="near_goal")
    with pytest.raises(ValueError, match="reset pose"):
        kc.collect(env, transitions=10, start="near_goal")


def test_near_goal_collect_and_pickle():
    import pickle

    env = _idp()
    with pytest.warns(kc.envs.ShortEpisodesWarning):   # random inputs tip the poles within steps
        d = kc.collect(env, transitions=60, steps=20, start="near_goal", seed=0)
    assert d.n_transitions == 60 and d.meta["start"] == "near_goal"
    for x in d.states:  # every episode starts inside the default box around upright
        assert np.all(np.abs(x[0, :3]) <= NEAR_GOAL_SPREAD + 1e-12)
    twin = pickle.loads(pickle.dumps(env))
    np.testing.assert_array_equal(twin.reset(seed=4, start="near_goal"),
                                  env.reset(seed=4, start="near_goal"))


# ------------------------------------------------------------------ success=
def test_success_survived():
    env = _idp(success="survived", max_episode_steps=25)
    assert env.max_episode_steps == 25 and env.to_dict()["success"] == "survived"
    ok = np.tile(np.array(IDP_GOAL, dtype=float), (26, 1))
    assert env.success(ok) == (True, 25)
    assert env.success(ok[:25]) == (False, None)              # 24 steps: terminated early
    df = kc.evaluate(env, lambda x: [1.0], seeds=[0, 1], progress=False)
    # a constant full push tips the poles over: the episodes terminate early and fail
    assert (df["steps"] < 25).all() and not df["success"].any()
    car = make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]], success="survived",
                   max_episode_steps=30)
    df = kc.evaluate(car, lambda x: [0.0], seeds=[0], progress=False)  # nothing ends a car episode
    assert df["steps"].iloc[0] == 30 and bool(df["success"].iloc[0]) and df["steps_to_success"].iloc[0] == 30
    nolimit = "KoopctlCarNoLimit-v0"
    if nolimit not in gym.registry:
        gym.register(id=nolimit, entry_point="gymnasium.envs.classic_control:Continuous_MountainCarEnv")
    with pytest.raises(ValueError, match="survived' needs the env's time limit.*max_episode_steps"):
        make_env(nolimit, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]], success="survived")


def test_success_by_importable_name_and_function():
    name = f"{car_right.__module__}:car_right"
    a = make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]], success=car_right)
    b = make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]], success=name)
    assert a.to_dict()["success"] == b.to_dict()["success"] == name
    X = np.column_stack([np.linspace(-0.6, -0.3, 7), np.zeros(7)])   # passes −0.4 at row 5
    assert a.success(X) == b.success(X) == (True, 5)
    assert a.success(X[:4]) == (False, None)
    c = EnvPreset.from_dict(a.to_dict())
    assert c.success(X) == (True, 5) and c.to_dict() == a.to_dict()
    nested = make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]], success=Tests.always)
    assert nested.to_dict()["success"].endswith(":Tests.always") and nested.success(X) == (True, 0)
    df, traj = kc.evaluate(a, lambda x: [1.0], seeds=[0, 1], steps=60, progress=False,
                           return_trajectories=True)
    for k in range(2):  # evaluate's column is the test on the episode's own states
        assert (bool(df["success"].iloc[k]), df["steps_to_success"].iloc[k]) == car_right(traj[k]["states"])


def test_success_refusals_name_the_remedy():
    where = dict(goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]])
    with pytest.raises(TypeError, match="no importable name.*top level.*module:function"):
        make_env(CAR, success=lambda X, i=None: (True, 0), **where)

    def local(states, infos=None):
        return True, 0

    with pytest.raises(TypeError, match="no importable name"):
        make_env(CAR, success=local, **where)
    with pytest.raises(ValueError, match="neither a built-in name \\(survived\\)"):
        make_env(CAR, success="alive", **where)
    with pytest.raises(ValueError, match="cannot be imported"):
        make_env(CAR, success="math:no_such_test", **where)
    with pytest.raises(TypeError, match="not a function"):
        make_env(CAR, success="math:pi", **where)
    with pytest.raises(TypeError, match="must be a built-in name"):
        make_env(CAR, success=3, **where)
    bad = make_env(CAR, success=car_bad_return, **where)
    with pytest.raises(TypeError, match=r"returned True; it must return \(success"):
        bad.success(np.zeros((3, 2)))
    with pytest.raises(NotImplementedError, match="success="):
        make_env(CAR, **where).success(np.zeros((3, 2)))
    with pytest.raises(ValueError, match="option of GenericPreset, not of PendulumPreset.*subclass"):
        make_env("Pendulum-v1", success="survived")


def test_generic_description_without_options_is_unchanged():
    d = make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]]).to_dict()
    assert "options" not in d and "success" not in d and "near_goal_spread" not in d
    assert EnvPreset.from_dict(d).to_dict() == d
    json.dumps(_idp(success="survived", near_goal_spread=0.05).to_dict())


# ------------------------------------------------------------------ state_indices=
def test_state_indices_select_observation_entries():
    keep = [0, 1, 2, 5, 6, 7]
    full = _idp()
    env = make_env(IDP, state_indices=keep, goal=np.zeros(6), Q=np.eye(6), R=np.eye(1))
    assert env.n_state == 6 and env.state_names == ["x0", "x1", "x2", "x5", "x6", "x7"]
    for s in range(3):   # the state is the full observation's entries, for both starts
        for start in ("reset", "near_goal"):
            np.testing.assert_array_equal(env.reset(seed=s, start=start),
                                          full.reset(seed=s, start=start)[keep])
    y, yf = env.step([0.3])[0], full.step([0.3])[0]
    np.testing.assert_array_equal(y, yf[keep])
    d = env.to_dict()
    assert d["state_indices"] == keep and EnvPreset.from_dict(d).to_dict() == d
    with pytest.raises(ValueError, match="distinct indices into the observation of width 9"):
        make_env(IDP, state_indices=[0, 9], goal=np.zeros(2), Q=np.eye(2), R=np.eye(1))
    with pytest.raises(ValueError, match="distinct"):
        make_env(IDP, state_indices=[1, 1], goal=np.zeros(2), Q=np.eye(2), R=np.eye(1))
    with pytest.raises(TypeError, match="sequence of int"):
        make_env(IDP, state_indices=[0.5], goal=np.zeros(1), Q=np.eye(1), R=np.eye(1))
    with pytest.raises(ShapeError):   # goal in the selected coordinates
        make_env(IDP, state_indices=keep, goal=np.zeros(9), Q=np.eye(6), R=np.eye(1))
    # MountainCar's observation space is bounded: the goal check uses the selected entries' bounds
    with pytest.raises(ValueError, match="outside the observation space"):
        make_env(CAR, state_indices=[1], goal=[0.5], Q=[[1.0]], R=[[1.0]])   # |velocity| <= 0.07


def test_state_indices_on_qpos_qvel_use_the_pose_route():
    # a selection is not [qpos, qvel]: near_goal draws around the reset pose, set_env_state is off
    env = make_env(IP_ALIAS, state_indices=[1, 3], goal=[0.0, 0.0], Q=np.eye(2), R=np.eye(1))
    assert not env.can_set_state and "near_goal" in env.starts
    full = make_env(IP_ALIAS, goal=[0, 0, 0, 0], Q=np.eye(4), R=np.eye(1))
    np.testing.assert_allclose(env.reset(seed=5, start="near_goal"),
                               full.reset(seed=5, start="near_goal")[[1, 3]], rtol=0, atol=1e-15)


# ------------------------------------------------------------------ collect(amplitude=)
def test_collect_amplitude_scales_the_builtin_policies():
    car = make_env(CAR, goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]])
    for policy in ("random", "uniform"):
        full = kc.collect(car, episodes=2, steps=40, seed=1, policy=policy, ou_sigma=0.0)
        tenth = kc.collect(car, episodes=2, steps=40, seed=1, policy=policy, ou_sigma=0.0,
                           amplitude=0.1)
        assert tenth.meta["amplitude"] == 0.1 and full.meta["amplitude"] == 1.0
        # the first input of an episode depends only on the reset state and the draw: a tenth
        # of the full one (mid = 0 on MountainCar's [-1, 1])
        for a, b in zip(full.inputs, tenth.inputs):
            np.testing.assert_allclose(b[0], 0.1 * a[0], rtol=1e-12, atol=0)
        assert np.abs(np.concatenate(tenth.inputs)).max() <= 0.1
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ValueError, match="amplitude must be in \\(0, 1\\]"):
            kc.collect(car, episodes=1, steps=5, amplitude=bad)
    with pytest.raises(kc.LearnError, match="initial_amplitude must be in"):
        kc.learn(car, initial_amplitude=2.0)


@pytest.mark.slow
def test_double_pendulum_recipe_holds():
    """The guide's two-stage recipe on InvertedDoublePendulum-v5 through the generic preset."""
    env = make_env(IDP, state_indices=[0, 1, 2, 5, 6, 7], goal=np.zeros(6), Q=np.eye(6),
                   R=np.eye(1), success="survived")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kc.envs.ShortEpisodesWarning)
        first = kc.collect(env, transitions=4000, steps=50, start="near_goal", seed=0,
                           amplitude=0.1, ou_sigma=0.02)
        lqr0 = kc.LQR(kc.KoopmanModel(kc.Identity(), goal_width=0.5).fit(first, goal=env.goal),
                      env.Q, env.R, env.bounds)
        data = kc.collect(env, transitions=4000, steps=200, start="near_goal", seed=1,
                          policy=lqr0, ou_sigma=0.1)
    lqr = kc.LQR(kc.KoopmanModel(kc.Identity(), goal_width=0.5).fit(data, goal=env.goal),
                 env.Q, env.R, env.bounds)
    df = kc.evaluate(env, lqr, seeds=range(1000, 1003), progress=False)
    assert df["success"].all() and (df["steps"] == 1000).all()
