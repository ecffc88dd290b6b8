"""Tests of the LunarLander preset's maps and of studies/lunar_lander.py."""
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


@pytest.fixture(scope="module")
def study():
    return runpy.run_path(str(STUDY), run_name="lunar_lander_study")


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


# ------------------------------------------------------------------ controllers and the study
def test_study_helpers(study, lander):
    data = kc.collect(lander, episodes=3, steps=1000, seed=0, policy="uniform")
    flight = study["flight_data"](data)
    assert flight.n_transitions < data.n_transitions
    assert max(np.abs(x[:, 2]).max() for x in flight.states) <= study["MAX_TILT"]
    u0 = study["hover_input"](flight)
    assert 0.45 < u0[0] < 0.75 and abs(u0[1]) < 0.1  # the true hover power is 0.556


def test_controllers_never_leave_the_action_space(study, lander):
    data = study["flight_data"](kc.collect(lander, episodes=3, steps=1000, seed=0, policy="uniform"))
    u0 = study["hover_input"](data)
    model = kc.KoopmanModel(kc.Identity(), ridge=study["RIDGE"], u0=u0).fit(data, lander.goal)
    ctrls = study["koopman_controllers"](lander, model, nmpc=False)
    ctrls["heuristic"] = study["Heuristic"](lander)
    ctrls["random"] = study["RandomActions"](lander)
    low, high = lander.action_bounds
    for name, ctrl in ctrls.items():
        df, trajs = kc.evaluate(lander, ctrl, seeds=[0, 1], steps=150, progress=False,
                                return_trajectories=True)
        assert (df["bound_violations"] == 0).all(), name
        for tr in trajs:
            U = tr["raw_inputs"]
            assert np.all(U >= low - 1e-9) and np.all(U <= high + 1e-9), name
            A = lander.replay_actions(tr["inputs"])
            assert np.all(np.abs(A) <= 1.0), name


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
