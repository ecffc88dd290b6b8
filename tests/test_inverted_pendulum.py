"""InvertedPendulum-v5 preset, the generic near-goal start, and collect by a transition budget,
with a controller plus noise, the short-episode warning and the bad-input errors."""
import sys
import warnings

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("mujoco")

import koopctl as kc  # noqa: E402
from koopctl._validation import DependencyNotInstalled  # noqa: E402
from koopctl.envs import ShortEpisodesWarning, collect, make_env  # noqa: E402
from conftest import assert_one_step_matches_raw_mujoco

IP = "InvertedPendulum-v5"


@pytest.fixture
def ip():
    p = make_env(IP)
    yield p
    p.close()


@pytest.fixture
def pendulum():
    p = make_env("Pendulum-v1")
    yield p
    p.close()


def _fd_linearisation(env_id="InvertedPendulum-v5", eps=1e-6):
    """(A, B) of the raw MuJoCo env at the origin by central differences (independent of koopctl)."""
    e = gym.make(env_id)
    e.reset(seed=0)
    un = e.unwrapped

    def f(x, u):
        un.set_state(x[:2].copy(), x[2:].copy())
        return un.step(np.array([u]))[0]

    I4 = np.eye(4)
    A = np.column_stack([(f(eps * I4[i], 0.0) - f(-eps * I4[i], 0.0)) / (2 * eps) for i in range(4)])
    B = ((f(np.zeros(4), eps) - f(np.zeros(4), -eps)) / (2 * eps)).reshape(4, 1)
    e.close()
    return A, B


def _lqr_gain(env):
    """The discrete LQR gain (1, 4) of the finite-difference linearisation (scipy's Riccati)."""
    from scipy.linalg import solve_discrete_are

    A, B = _fd_linearisation()
    P = solve_discrete_are(A, B, env.Q, env.R)
    return np.linalg.solve(env.R + B.T @ P @ B, B.T @ P @ A)


# ------------------------------------------------------------------ the preset
def test_preset_values_and_state_is_the_observation(ip):
    assert isinstance(ip, kc.envs.InvertedPendulumPreset)
    assert (ip.n_state, ip.n_input) == (4, 1)
    np.testing.assert_array_equal(ip.goal, np.zeros(4))
    np.testing.assert_allclose(ip.Q, np.diag([1.0, 25.0, 1.0, 1.0]))  # Bryson: 1/0.2² on θ
    np.testing.assert_allclose(ip.R, [[1.0 / 9.0]])
    np.testing.assert_array_equal(ip.bounds[0], [-3.0])
    np.testing.assert_array_equal(ip.bounds[1], [3.0])
    ref = gym.make(IP)
    assert ip.dt == pytest.approx(ref.unwrapped.model.opt.timestep * ref.unwrapped.frame_skip)
    assert ip.max_episode_steps == 1000 and ip.state_names == ["x", "theta", "x_dot", "theta_dot"]
    # state = observation [qpos, qvel], and a short rollout steps exactly like the raw env
    obs, _ = ref.reset(seed=5)
    np.testing.assert_array_equal(ip.reset(seed=5), obs)
    out = kc.rollout(ip, lambda x: [0.7], seed=5, steps=4)
    for t in range(4):
        obs, *_ = ref.step(np.array([0.7]))
        np.testing.assert_array_equal(out["states"][t + 1], obs)
    np.testing.assert_array_equal(obs, np.concatenate([ref.unwrapped.data.qpos, ref.unwrapped.data.qvel]))
    ref.close()
    assert kc.make_env(IP).to_dict()["env_id"] == IP


def test_success_both_ways(ip):
    X = np.zeros((1001, 4))
    assert ip.success(X) == (True, 1000)
    X[400, 1] = 0.21  # past the termination limit once
    assert ip.success(X) == (False, None)
    assert ip.success(np.zeros((600, 4))) == (False, None)  # too short
    # a real episode: an LQR on the finite-difference linearisation holds 1000 steps ...
    K = _lqr_gain(ip)
    df = kc.evaluate(ip, lambda x: -K @ x, seeds=[3], progress=False)
    assert df["steps"].iloc[0] == 1000 and not df["terminated"].iloc[0]
    assert df["success"].iloc[0] and df["steps_to_success"].iloc[0] == 1000
    # ... and pushing one way terminates it: no success
    df = kc.evaluate(ip, lambda x: [3.0], seeds=[3], progress=False)
    assert df["terminated"].iloc[0] and df["steps"].iloc[0] < 1000 and not df["success"].iloc[0]


def test_missing_mujoco_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "mujoco", None)
    with pytest.raises(DependencyNotInstalled, match=r"koopctl\[mujoco\]"):
        make_env(IP)


# ------------------------------------------------------------------ near-goal starts
def test_near_goal_start_is_near_the_goal_and_really_set(ip):
    assert ip.starts == ("reset", "near_goal") and ip.can_set_state
    spread = np.asarray(ip.near_goal_spread)
    X = np.array([ip.reset(seed=s, start="near_goal") for s in range(40)])
    assert np.all(np.abs(X - ip.goal) <= spread)
    # wider than gymnasium's reset (±0.01) in every coordinate, and reproducible
    assert np.all(np.abs(X).max(0) > 0.5 * spread)
    np.testing.assert_array_equal(ip.reset(seed=7, start="near_goal"), X[7])
    # the env is in that state: one step matches the raw env set to the same qpos, qvel
    x = ip.reset(seed=7, start="near_goal")
    assert_one_step_matches_raw_mujoco(ip, IP, x, [0.5])


def test_pendulum_near_goal_start(pendulum):
    assert "near_goal" in pendulum.starts
    for s in range(20):
        x = pendulum.reset(seed=s, start="near_goal")
        th = np.arctan2(x[1], x[0])
        assert abs(th) <= 0.3 and abs(x[2]) <= 0.5
        ref = gym.make("Pendulum-v1")
        ref.reset(seed=0)
        ref.unwrapped.state = np.array([th, x[2]])
        np.testing.assert_allclose(pendulum.step([1.0])[0], ref.step(np.array([1.0]))[0], atol=1e-6)
        ref.close()
    # the existing starts are unchanged
    np.testing.assert_array_equal(pendulum.reset(seed=3, start="hanging"),
                                  make_env("Pendulum-v1").reset(seed=3, start="hanging"))


def test_near_goal_without_set_state_names_the_hook():
    env = make_env("MountainCarContinuous-v0", goal=[0.45, 0.0], Q=np.eye(2), R=[[1.0]])
    assert not env.can_set_state and "near_goal" not in env.starts
    with pytest.raises(ValueError, match="set_env_state"):
        env.reset(seed=0, start="near_goal")
    with pytest.raises(ValueError, match="set_env_state"):
        collect(env, transitions=10, start="near_goal")


# ------------------------------------------------------------------ collect by budget
def test_budget_is_exact_and_episodes_are_a_prefix(pendulum):
    d = collect(pendulum, transitions=70, steps=30, seed=2)
    assert d.n_transitions == 70 and d.meta["transitions"] == 70
    assert d.meta["episode_lengths"] == [30, 30, 10] and d.meta["episodes"] == 3
    e = collect(pendulum, episodes=3, steps=30, seed=2)
    for k in range(2):
        np.testing.assert_array_equal(d.states[k], e.states[k])
        np.testing.assert_array_equal(d.inputs[k], e.inputs[k])
    np.testing.assert_array_equal(d.inputs[2], e.inputs[2][:10])  # the last episode is cut
    assert d.meta["env_seeds"] == e.meta["env_seeds"]
    with pytest.raises(ValueError, match="not both"):
        collect(pendulum, episodes=3, transitions=70)
    with pytest.raises(ValueError, match="transitions"):
        collect(pendulum, transitions=0)


def test_budget_on_terminating_env_and_the_warning(ip):
    with pytest.warns(ShortEpisodesWarning, match=r"after \d+\.\d steps on average of the 50") as w:
        d = collect(ip, transitions=300, steps=50, seed=0)
    assert "near_goal" in str(w[0].message) and "policy=ctrl" in str(w[0].message)
    assert d.n_transitions == 300 and d.n_trajectories == len(d.meta["episode_lengths"])
    L = np.array(d.meta["episode_lengths"])
    assert L.sum() == 300 and d.meta["mean_episode_length"] == pytest.approx(L.mean())
    assert d.meta["terminated_episodes"] >= len(L) - 1 and L.mean() < 25  # random inputs tip it
    assert d.meta["short_episodes"] == str(w[0].message)
    # by episodes the data shrinks, and the warning says by how much
    with pytest.warns(ShortEpisodesWarning, match="instead of 500"):
        e = collect(ip, episodes=10, steps=50, seed=0)
    assert e.n_transitions < 250


def test_no_warning_on_pendulum(pendulum):
    with warnings.catch_warnings():
        warnings.simplefilter("error", ShortEpisodesWarning)
        d = collect(pendulum, episodes=3, steps=50, seed=0)
    assert d.meta["short_episodes"] is None and d.meta["terminated_episodes"] == 0


class _Counting:
    """A deterministic linear controller that counts its resets."""

    def __init__(self, K):
        self.K, self.resets = np.asarray(K, float), 0

    def reset(self):
        self.resets += 1

    def __call__(self, x):
        return -self.K @ x


def test_controller_plus_noise_reproduces_and_resets(ip):
    K = _lqr_gain(ip)
    c = _Counting(K)
    a = collect(ip, transitions=400, steps=100, seed=3, policy=c, ou_sigma=0.1, start="near_goal")
    assert c.resets == a.n_trajectories == 4 and a.meta["policy"] == "controller:_Counting"
    assert a.meta["terminated_episodes"] == 0 and a.meta["short_episodes"] is None
    b = collect(ip, transitions=400, steps=100, seed=3, policy=_Counting(K), ou_sigma=0.1,
                start="near_goal")
    for x, y in zip(a.states + a.inputs, b.states + b.inputs):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a.inputs[0], collect(ip, transitions=100, steps=100, seed=4,
                                                   policy=c, ou_sigma=0.1).inputs[0])
    # without noise the inputs are the controller's own, clipped: an independent replay
    p = collect(ip, episodes=1, steps=30, seed=3, policy=lambda x: -K @ x, ou_sigma=0.0)
    np.testing.assert_allclose(p.inputs[0], np.clip(-(p.states[0][:-1] @ K.T), -3.0, 3.0),
                               rtol=0, atol=1e-12)
    # with noise, the inputs differ from the controller's by the OU noise only
    ctrl_u = np.clip(-(a.states[0][:-1] @ K.T), -3.0, 3.0)
    assert 0.0 < np.abs(a.inputs[0] - ctrl_u).max() and np.abs(a.inputs[0] - ctrl_u).mean() < 1.0
    # a koopctl Controller is taken as ctrl(x) as well
    lqr = kc.LQR(kc.KoopmanModel(kc.Identity()).fit(a, goal=ip.goal), ip.Q, ip.R, ip.bounds)
    d = collect(ip, transitions=200, steps=100, seed=0, policy=lqr, ou_sigma=0.1)
    assert d.meta["policy"] == "controller:LQR" and d.meta["terminated_episodes"] == 0


def test_policy_kinds_are_told_apart():
    from koopctl.envs.episodes import _policy_kind

    assert _policy_kind(lambda x: x) == "controller"
    assert _policy_kind(lambda x, rng: x) == "policy"
    assert _policy_kind(lambda x, rng=None: x) == "policy"  # two positional: as before
    assert _policy_kind(lambda *a: a[0]) == "policy"
    with pytest.raises(TypeError, match="no positional argument"):
        _policy_kind(lambda: 0)
    with pytest.raises(ValueError, match="policy"):
        _policy_kind(3)


# ------------------------------------------------------------------ bad input
class _DiesAtOnce(gym.Env):
    """Terminates at every first step (its reset state is already terminal)."""

    def __init__(self):
        self.observation_space = gym.spaces.Box(-1.0, 1.0, shape=(2,), dtype=np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, shape=(1,), dtype=np.float64)

    def reset(self, seed=None, options=None):
        super().reset(seed=seed)
        return self.np_random.uniform(-1, 1, size=2), {}

    def step(self, action):
        return np.zeros(2), 0.0, True, False, {}


@pytest.fixture
def dies_at_once():
    gym.register("KoopctlTestDiesAtOnce-v0", entry_point=_DiesAtOnce, max_episode_steps=50)
    yield "KoopctlTestDiesAtOnce-v0"
    del gym.registry["KoopctlTestDiesAtOnce-v0"]


def test_env_whose_episodes_end_at_once_raises_naming_remedies(dies_at_once):
    env = make_env(dies_at_once, goal=[0.0, 0.0], Q=np.eye(2), R=[[1.0]])
    for kw in ({"episodes": 3}, {"transitions": 1000}):
        with pytest.raises(ValueError, match="terminated at its first step.*near_goal.*policy=ctrl"):
            collect(env, steps=20, **kw)
    env.close()


def test_goal_outside_the_observation_space(dies_at_once, pendulum):
    with pytest.raises(ValueError, match=r"outside the observation space \(x0=2 not in \[-1, 1\]\)"):
        make_env(dies_at_once, goal=[2.0, 0.0], Q=np.eye(2), R=[[1.0]])
    with pytest.raises(ValueError, match="theta_dot=9 not in"):
        make_env("Pendulum-v1", goal=[1.0, 0.0, 9.0])
    # the lander's state is a selection of the observation: its bounds are checked too
    pytest.importorskip("Box2D")
    with pytest.raises(ValueError, match="outside the observation space"):
        make_env("LunarLanderContinuous-v3", goal=[0.0, 0.0, 7.0, 0.0, 0.0, 0.0])
    make_env("LunarLanderContinuous-v3").close()  # the default goal is inside


def test_cli_collect_by_budget(tmp_path):
    from koopctl.cli import main

    out = tmp_path / "ip.npz"
    with pytest.warns(ShortEpisodesWarning):
        assert main(["collect", "--env", IP, "--transitions", "57", "--steps", "20", "--start",
                     "near_goal", "--out", str(out), "--no-progress"]) == 0
    d = kc.Dataset.load(out)
    assert d.n_transitions == 57 and d.meta["transitions"] == 57 and d.meta["start"] == "near_goal"


def test_collect_by_episodes_is_unchanged(pendulum):
    """Values recorded from kc.collect at commit 1801b90 (before the budget and controller policy)."""
    d = collect(pendulum, episodes=5, steps=50, seed=3)
    assert d.meta["env_seeds"] == [819382448, 1645421708, 3451799802, 118549108, 2942680743]
    assert float(np.concatenate(d.inputs).sum()) == -95.28009366351043
    assert d.inputs[4][-1].tolist() == [1.0334642811686403]
    assert d.states[2][7].tolist() == [0.6741088032722473, 0.738632082939148, 0.8514934182167053]
