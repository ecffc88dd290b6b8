"""Tests of the LunarLander preset: maps, flight-data cut, hover input, touchdown, landing."""
import runpy
import sys
from pathlib import Path

import numpy as np
import pytest

gym = pytest.importorskip("gymnasium")
pytest.importorskip("Box2D")

import koopctl as kc  # noqa: E402

STUDY = Path(__file__).resolve().parents[1] / "studies" / "lunar_lander.py"
OBS_TO_STATE = [0, 1, 4, 2, 3, 5]


@pytest.fixture
def lander():
    p = kc.make_env("LunarLanderContinuous-v3")
    yield p
    p.close()


# ------------------------------------------------------------------ state and action maps
def test_state_map_follows_the_env_through_the_modulator(lander):
    """Stepping the preset equals stepping gymnasium with the actions the map produced."""
    ref = gym.make("LunarLander-v3", continuous=True)
    obs, _ = ref.reset(seed=3)
    x = lander.reset(seed=3)
    np.testing.assert_array_equal(x, obs[OBS_TO_STATE])
    rng = np.random.default_rng(0)
    U = np.column_stack([rng.uniform(0, 1, 40), rng.uniform(-1, 1, 40)])
    A = lander.replay_actions(U)
    for u, a in zip(U, A):
        x, r, term, trunc, info = lander.step(u)
        obs, r_ref, term_ref, *_ = ref.step(a)
        np.testing.assert_array_equal(x, obs[OBS_TO_STATE])
        assert r == pytest.approx(r_ref) and term == term_ref
        assert set(info) >= {"lander_awake", "lander_crashed", "legs_contact"}
        if term:
            break
    ref.close()


def _one_step_velocity(action, seed=5):
    """(vx, vy, ω) after one step from the same reset; the dispersion draws do not depend on it."""
    env = gym.make("LunarLander-v3", continuous=True)
    env.reset(seed=seed)
    obs, *_ = env.step(np.asarray(action, dtype=np.float64))
    env.close()
    return obs[[2, 3, 5]]


def test_documented_engine_thresholds_hold_in_the_env():
    off = _one_step_velocity([-1.0, 0.0])
    np.testing.assert_array_equal(_one_step_velocity([0.0, 0.0]), off)  # main off at a0 = 0
    np.testing.assert_array_equal(_one_step_velocity([-1.0, 0.5]), off)  # side off at |a1| = 0.5
    np.testing.assert_array_equal(_one_step_velocity([-1.0, -0.5]), off)
    eps = kc.make_env("LunarLanderContinuous-v3")._ON_EPS
    half = _one_step_velocity([eps, 0.0])  # main on at 50 %
    full = _one_step_velocity([1.0, 0.0])
    assert half[1] > off[1] and full[1] > half[1]
    # the velocity change from the engine is linear in the power (0.5 vs 1.0), to float32 noise
    np.testing.assert_allclose(full[1] - off[1], 2 * (half[1] - off[1]), rtol=1e-3)
    side = _one_step_velocity([-1.0, 0.5 + eps])
    assert not np.allclose(side, off)


def test_pdm_map_passes_powers_above_half_and_pulses_below(lander):
    lander.reset(seed=0)
    for u1, u2 in [(0.7, -0.8), (0.5, 0.5), (1.0, -1.0), (0.95, 0.6)]:
        a = lander.to_action([u1, u2])
        P = lander.engine_power(a)[0]
        np.testing.assert_allclose(P, [u1, u2], atol=1e-6)
    # off
    lander.reset(seed=0)
    a = lander.to_action([0.0, 0.0])
    assert a[0] <= 0.0 and abs(a[1]) <= 0.5
    np.testing.assert_array_equal(lander.engine_power(a)[0], [0.0, 0.0])
    # below the 50 % minimum: pulses (off, or a deliverable power >= 50 %) whose mean is the request
    for u in ([0.2, -0.1], [0.45, 0.3], [0.05, -0.49]):
        lander.reset(seed=0)
        T = 400
        P = lander.engine_power(np.array([lander.to_action(u) for _ in range(T)]))
        on = np.abs(P) > 0
        assert on.any(axis=0).all() and not on.all(axis=0).any()
        assert np.all(np.abs(P[on]) >= 0.5)
        assert np.all(np.sign(P[:, 1]) * np.sign(u[1]) >= 0)
        # a first-order sigma-delta: the running sum stays within half a pulse of the request
        err = np.abs(np.cumsum(P, axis=0) - np.arange(1, T + 1)[:, None] * np.asarray(u))
        assert err.max() <= 0.25 + 1e-6


def test_modulator_is_reset_with_the_episode_and_replayed_exactly(lander):
    U = np.column_stack([np.full(7, 0.3), np.full(7, -0.2)])
    lander.reset(seed=0)
    first = np.array([lander.to_action(u) for u in U])
    lander.reset(seed=1)
    again = np.array([lander.to_action(u) for u in U])
    np.testing.assert_array_equal(first, again)
    np.testing.assert_array_equal(lander.replay_actions(U), first)
    # inputs outside [0, 1] x [-1, 1] still map into the action space
    lander.reset(seed=0)
    a = lander.to_action([1.7, -3.0])
    assert np.all(np.abs(a) <= 1.0)
    np.testing.assert_allclose(lander.engine_power(a)[0], [1.0, -1.0])


def test_identity_map_is_the_action():
    p = kc.make_env("LunarLanderContinuous-v3", action_map="identity")
    p.reset(seed=0)
    np.testing.assert_array_equal(p.to_action([0.2, -0.3]), [0.2, -0.3])
    np.testing.assert_array_equal(p.replay_actions([[0.2, -0.3]]), [[0.2, -0.3]])
    p.close()


def test_engine_power_round_trip_reproduces_heuristic_powers(lander):
    """A controller that speaks env actions (the heuristic) keeps its engine powers via the map."""
    rng = np.random.default_rng(1)
    A = rng.uniform(-1, 1, size=(200, 2))
    P = lander.engine_power(A)
    lander.reset(seed=0)
    back = np.array([lander.to_action(p) for p in P])
    np.testing.assert_allclose(lander.engine_power(back), P, atol=1e-6)


# ------------------------------------------------------------------ training data
def _games(states, inputs):
    return kc.Dataset.from_trajectories(states, inputs)


def test_prepare_data_cuts_at_the_first_tilt_and_trims_the_end(lander):
    rng = np.random.default_rng(0)
    X1 = rng.normal(0, 0.1, size=(31, 6))  # 30 steps, upright throughout
    X2 = rng.normal(0, 0.1, size=(31, 6))
    X2[12, 2] = 0.6  # tilts past 0.5 rad at state 12
    X3 = rng.normal(0, 0.1, size=(31, 6))
    X3[4, 2] = -0.7  # tilts at state 4: keeps 4 states, dropped
    U = [rng.uniform(0, 1, size=(30, 2)) for _ in range(3)]
    out = lander.prepare_data(_games([X1, X2, X3], U))
    assert out.n_trajectories == 2
    np.testing.assert_array_equal(out.states[0], X1[:26])  # 30 - 5 trimmed steps: 26 states
    np.testing.assert_array_equal(out.inputs[0], U[0][:25])
    np.testing.assert_array_equal(out.states[1], X2[:12])  # cut before the tilted state
    np.testing.assert_array_equal(out.inputs[1], U[1][:11])
    assert out.meta["flight_filter"] == {"max_tilt": 0.5, "end_trim": 5}
    looser = lander.prepare_data(_games([X2], U[1:2]), max_tilt=0.65, end_trim=0)
    np.testing.assert_array_equal(looser.states[0], X2)
    with pytest.raises(ValueError, match="upright free-flight"):
        lander.prepare_data(_games([X3], U[2:3]))


def test_equilibrium_input_recovers_a_known_hover_input(lander):
    """Velocity changes Δv = F (θ, ω) + G u + c exactly: u0 = −G⁺c, the input that cancels c."""
    rng = np.random.default_rng(1)
    F = rng.normal(0, 0.01, size=(3, 2))
    G = np.array([[0.0, 0.02], [0.048, 0.0], [0.0, 0.05]])
    u_hover = np.array([0.556, 0.01])
    c = -G @ u_hover
    S, U = [], []
    for _ in range(4):
        x = np.zeros(6)
        X, Us = [x], rng.uniform(0, 1, size=(40, 2)) * [1, 2] - [0, 1]
        for u in Us:
            x = x.copy()
            x[2] = rng.uniform(-0.4, 0.4)  # any θ inside the envelope
            x_next = x.copy()
            x_next[3:] += F @ x[[2, 5]] + G @ u + c
            X[-1] = x
            X.append(x_next)
            x = x_next
        S.append(np.array(X))
        U.append(Us)
    u0 = lander.equilibrium_input(_games(S, U))
    np.testing.assert_allclose(u0, u_hover, atol=1e-10)


def test_prepare_data_and_hover_input_on_real_games(lander):
    data = kc.collect(lander, episodes=3, steps=1000, seed=0, policy="uniform")
    flight = lander.prepare_data(data)
    assert flight.n_transitions < data.n_transitions
    assert max(np.abs(x[:, 2]).max() for x in flight.states) <= lander.max_tilt
    u0 = lander.equilibrium_input(flight)
    assert 0.45 < u0[0] < 0.75 and abs(u0[1]) < 0.1  # the true hover power is 0.556


# ------------------------------------------------------------------ touchdown phase
def test_touchdown_phase_cuts_the_engines_near_the_pad(lander):
    (ph,) = lander.phases
    assert ph.name == "touchdown" and lander.touchdown_y == 0.015
    u = np.array([0.7, 0.3])
    x = np.zeros(6)
    x[1] = 0.0151
    np.testing.assert_array_equal(lander.apply_phases(x, u)[0], u)
    x[1] = 0.015
    out, name = lander.apply_phases(x, u)
    np.testing.assert_array_equal(out, [0.0, 0.0])
    assert name == "touchdown"


def test_rollout_applies_the_phase_and_calls_the_policy_every_step(lander):
    calls = []
    pilot = kc.envs.HeuristicPilot(lander)  # lands: its last steps are below the touchdown height

    def policy(x):
        calls.append(x[1])
        return pilot(x)

    on = kc.rollout(lander, policy, seed=0)
    T = on["inputs"].shape[0]
    assert len(calls) == T  # the policy is called in the phase as well
    low = on["states"][:-1, 1] <= lander.touchdown_y
    assert 0 < low.sum() < T and [p == "touchdown" for p in on["phases"]] == low.tolist()
    np.testing.assert_array_equal(on["inputs"][low], 0.0)
    np.testing.assert_array_equal(on["inputs"][~low], np.clip(on["raw_inputs"][~low], *lander.bounds))
    assert np.abs(on["raw_inputs"][low]).max() > 0  # what the pilot asked for there was replaced
    off = kc.rollout(lander, pilot, seed=0, phases=False)
    assert not any(off["phases"])
    np.testing.assert_array_equal(off["inputs"], np.clip(off["raw_inputs"], *lander.bounds))
    # no phases for a preset built with phases=()
    bare = kc.make_env("LunarLanderContinuous-v3", phases=())
    assert bare.phases == () and "phases" not in bare.to_dict()
    assert kc.EnvPreset.from_dict(bare.to_dict()).phases == ()
    assert [p.name for p in kc.EnvPreset.from_dict(lander.to_dict()).phases] == ["touchdown"]
    bare.close()


# ------------------------------------------------------------------ controllers
def _dmd(lander):
    data = lander.prepare_data(kc.collect(lander, episodes=3, steps=1000, seed=0, policy="uniform"))
    u0 = lander.equilibrium_input(data)
    return kc.KoopmanModel(kc.Identity(), ridge=1e-2, u0=u0).fit(data, lander.goal)


def test_controllers_never_leave_the_action_space(lander):
    model = _dmd(lander)
    Q, R, b = lander.Q, lander.R, lander.bounds
    ctrls = {"lqr": kc.LQR(model, Q, R, b), "mpc": kc.LinearMPC(model, 30, Q, R, b),
             "heuristic": kc.envs.HeuristicPilot(lander), "random": kc.envs.RandomPilot(lander)}
    low, high = b
    for name, ctrl in ctrls.items():
        df, trajs = kc.evaluate(lander, ctrl, seeds=[0, 1], steps=150, progress=False,
                                return_trajectories=True)
        assert (df["bound_violations"] == 0).all(), name
        for tr in trajs:
            U = tr["raw_inputs"]
            assert np.all(U >= low - 1e-9) and np.all(U <= high + 1e-9), name
            A = lander.replay_actions(tr["inputs"])
            assert np.all(np.abs(A) <= 1.0), name
    with pytest.raises(TypeError, match="lander preset"):
        kc.envs.HeuristicPilot(kc.make_env("Pendulum-v1"))


def test_the_library_alone_lands_the_lander(lander):
    """The README snippet: shipped model, LinearMPC with the preset's weights; touchdown lands it."""
    model = kc.load(Path(__file__).resolve().parents[1] / "models" / "lander_dkrc")
    mpc = kc.LinearMPC(model, 30, lander.Q, lander.R, lander.bounds)
    df = kc.evaluate(lander, mpc, seeds=[2000], progress=False)
    assert df["success"].iloc[0] and df["return"].iloc[0] > 200 and df["phase_steps"].iloc[0] > 0
    # without the touchdown phase the same controller hovers over the pad until the time limit
    df = kc.evaluate(lander, mpc, seeds=[2000], progress=False, phases=False)
    assert not df["success"].iloc[0] and df["truncated"].iloc[0]


@pytest.mark.slow
def test_quick_study_end_to_end(tmp_path, monkeypatch):
    monkeypatch.setattr(sys, "argv", ["lunar_lander.py", "--quick", "--no-progress",
                                      "--out", str(tmp_path)])
    runpy.run_path(str(STUDY), run_name="__main__")
    for f in ("episodes.csv", "summary.csv", "learning_curve.csv", "trajectories.png", "study.json"):
        assert (tmp_path / f).is_file(), f
    import pandas as pd

    s = pd.read_csv(tmp_path / "summary.csv")
    assert {"heuristic (gymnasium)", "dkrc + mpc", "dmd + lqr"} <= set(s["method"])
    assert (s["bound_violations"] == 0).all()
    e = pd.read_csv(tmp_path / "episodes.csv")
    assert {"fuel_main", "fuel_side", "return", "success", "median_solve_ms"} <= set(e.columns)
