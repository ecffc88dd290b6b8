"""RL baselines: the Stable-Baselines3 adapter, the RLPolicy contract and the comparison study."""
import runpy
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import koopctl as kc
from koopctl.baselines import RLPolicy, train_rl, zoo_hyperparams

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "pendulum_vs_ddpg.py"
TINY = {"policy_kwargs": {"net_arch": [16, 16]}, "learning_starts": 40, "train_freq": 1,
        "gradient_steps": 1}


@pytest.fixture(autouse=True)
def _one_thread():
    torch = pytest.importorskip("torch")
    old = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(old)


def run_study(*args):
    old = sys.argv
    sys.argv = [str(STUDY), *map(str, args)]
    try:
        runpy.run_path(str(STUDY), run_name="__main__")
    finally:
        sys.argv = old


@pytest.fixture(scope="module")
def tiny_policy():
    pytest.importorskip("stable_baselines3")
    env = kc.make_env("Pendulum-v1")
    return env, train_rl(env, "ddpg", steps=80, seed=0, hyperparams=TINY, progress=False, num_threads=1)


def _states(n=200, seed=0):
    rng = np.random.default_rng(seed)
    th = rng.uniform(-np.pi, np.pi, n)
    return np.column_stack([np.cos(th), np.sin(th), rng.uniform(-8, 8, n)])


# ---------------------------------------------------------------------------------- without SB3
def test_missing_sb3_gives_install_hint(monkeypatch):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(kc.DependencyNotInstalled, match=r'pip install "koopctl\[rl\]"'):
        train_rl(kc.make_env("Pendulum-v1"), "ddpg", steps=10, progress=False)


def test_study_without_sb3_fails_with_install_hint(monkeypatch, tmp_path):
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    with pytest.raises(kc.DependencyNotInstalled, match=r'pip install "koopctl\[rl\]"'):
        run_study("--quick", "--no-progress", "--out", tmp_path)
    assert not (tmp_path / "summary.csv").exists()


def test_saved_policy_acts_without_sb3(tiny_policy, tmp_path, monkeypatch):
    env, pol = tiny_policy
    pol.save(tmp_path / "p")
    monkeypatch.setitem(sys.modules, "stable_baselines3", None)
    monkeypatch.setitem(sys.modules, "torch", None)
    again = RLPolicy.load(tmp_path / "p")
    np.testing.assert_array_equal(again.act(_states()), pol.act(_states()))


# ---------------------------------------------------------------------------------- the contract
def test_save_load_round_trip_gives_identical_actions(tiny_policy, tmp_path):
    env, pol = tiny_policy
    path = pol.save(tmp_path / "pendulum_ddpg")
    assert {p.name for p in path.iterdir()} == {"policy.json", "actor.npz"}
    again = RLPolicy.load(path)
    X = _states()
    np.testing.assert_array_equal(again.act(X), pol.act(X))
    for x in X[:20]:
        np.testing.assert_array_equal(again(x), pol(x))
    for key in ("algo", "steps", "seed", "env_samples", "train_time_s", "hyperparams",
                "hyperparams_source", "train_episode_returns"):
        assert again.meta[key] == pol.meta[key]
    assert again.meta["versions_saved"]["stable_baselines3"]
    assert again.sb3_model is None
    # saving over it replaces it; a foreign folder is left alone
    pol.save(path)
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "x.txt").write_text("keep")
    with pytest.raises(FileExistsError):
        pol.save(tmp_path / "other")


def test_numpy_actor_matches_sb3_predict(tiny_policy):
    env, pol = tiny_policy
    X = _states()
    a_sb3, _ = pol.sb3_model.predict(X.astype(np.float32), deterministic=True)
    np.testing.assert_allclose(pol.act(X), a_sb3, atol=1e-5)


def test_records_samples_time_and_protocol(tiny_policy):
    env, pol = tiny_policy
    assert pol.meta["env_samples"] == 80 and pol.meta["steps"] == 80
    assert pol.meta["train_time_s"] > 0
    assert pol.meta["hyperparams"]["gamma"] == 0.98  # the Zoo's value survives the overrides
    assert "overrides" in pol.meta["hyperparams_source"]
    assert pol.meta["hyperparams"]["policy_kwargs"] == {"net_arch": [16, 16]}  # as asked, not as SB3 left it
    pol.reset()
    u = pol(env.goal)
    assert u.shape == (1,) and pol.last_success is True and pol.last_status == "ok"
    assert pol.last_iterations == 0 and pol.last_solve_time >= 0
    with pytest.raises(kc.ShapeError):
        pol(np.zeros(4))
    with pytest.raises(ValueError):
        pol(np.array([np.nan, 0.0, 0.0]))


def test_same_seed_same_policy(tiny_policy):
    env, pol = tiny_policy
    again = train_rl(env, "ddpg", steps=80, seed=0, hyperparams=TINY, progress=False, num_threads=1)
    np.testing.assert_array_equal(again.act(_states()), pol.act(_states()))
    assert again.meta["train_episode_returns"] == pol.meta["train_episode_returns"]


def test_actions_inside_preset_bounds():
    pytest.importorskip("stable_baselines3")
    env = kc.make_env("Pendulum-v1", bounds=(-0.5, 1.0))
    pol = train_rl(env, "td3", steps=60, seed=1, hyperparams=TINY, progress=False)
    U = pol.act(_states(2000) * np.array([1.0, 1.0, 5.0]))
    assert U.min() >= -0.5 and U.max() <= 1.0
    np.testing.assert_array_equal(pol.bounds_[0], [-0.5])
    df = kc.evaluate(env, pol, seeds=[0, 1], progress=False, steps=50)
    assert (df["bound_violations"] == 0).all() and (df["solver_failures"] == 0).all()


def test_saturated_actor_maps_exactly_onto_the_bounds():
    layers = [{"type": "linear", "weight": np.array([[1e3, 0.0, 0.0]]), "bias": np.zeros(1)},
              {"type": "tanh"}]
    pol = RLPolicy(layers, (np.array([-0.3]), np.array([1.7])), {"algo": "ddpg"})
    np.testing.assert_array_equal(pol.act(np.array([[1.0, 0, 0], [-1.0, 0, 0], [0.0, 0, 0]])),
                                  [[1.7], [-0.3], [0.7]])


def test_bad_arguments():
    env = kc.make_env("Pendulum-v1")
    with pytest.raises(ValueError, match="algo"):
        train_rl(env, "ppo", steps=10)
    with pytest.raises(TypeError, match="env_preset"):
        train_rl("Pendulum-v1", steps=10)
    pytest.importorskip("stable_baselines3")
    with pytest.raises(TypeError, match="no_such_setting"):
        train_rl(env, "ddpg", steps=10, hyperparams={"no_such_setting": 1}, progress=False)
    with pytest.raises(ValueError, match="noise_type"):
        train_rl(env, "ddpg", steps=10, hyperparams={"noise_type": "pink"}, progress=False)


def test_zoo_defaults_are_the_published_ones():
    hp, source = zoo_hyperparams(kc.make_env("Pendulum-v1"), "ddpg")
    assert source == "rl-baselines3-zoo hyperparams/ddpg.yml (Pendulum-v1)"
    assert hp == {"n_timesteps": 20000, "gamma": 0.98, "buffer_size": 200000,
                  "learning_starts": 10000, "noise_type": "normal", "noise_std": 0.1,
                  "gradient_steps": -1, "train_freq": [1, "episode"], "learning_rate": 1e-3,
                  "policy_kwargs": {"net_arch": [400, 300]}}
    assert zoo_hyperparams(kc.make_env("Pendulum-v1"), "sac")[0] == {"n_timesteps": 20000,
                                                                       "learning_rate": 1e-3}


def test_shipped_policy():
    path = ROOT / "models" / "pendulum_ddpg"
    if not (path / "policy.json").is_file():
        pytest.skip("no shipped DDPG policy")
    pol = RLPolicy.load(path)
    assert pol.algo == "ddpg" and pol.meta["steps"] == 20000 and pol.meta["env_samples"] == 20000
    zoo = zoo_hyperparams(kc.make_env("Pendulum-v1"), "ddpg")[0]
    assert pol.meta["hyperparams"] == {k: v for k, v in zoo.items() if k != "n_timesteps"}
    U = pol.act(_states(500))
    assert U.min() >= -2.0 and U.max() <= 2.0


# ---------------------------------------------------------------------------------- the study
@pytest.mark.slow
def test_pendulum_vs_ddpg_quick(tmp_path):
    pytest.importorskip("stable_baselines3")
    shipped = ROOT / "models" / "pendulum_ddpg" / "policy.json"
    before = shipped.stat().st_mtime_ns if shipped.exists() else None
    run_study("--quick", "--no-progress", "--out", tmp_path)
    s = pd.read_csv(tmp_path / "summary.csv")
    assert {"method", "start", "mean_return", "std_return", "success_rate", "env_samples",
            "train_samples", "train_time_s"} <= set(s.columns)
    assert set(s["start"]) == {"reset", "hanging"}
    assert "DDPG" in set(s["method"])
    ddpg = s[s.method == "DDPG"].iloc[0]
    assert ddpg.env_samples == 400 and ddpg.train_time_s > 0
    assert (s["bound_violations"] == 0).all()
    ep = pd.read_csv(tmp_path / "episodes.csv")
    assert len(ep) == 2 * len(s)  # --quick evaluates two seeds per method and start
    assert (tmp_path / "policies" / "pendulum_ddpg" / "policy.json").is_file()
    assert (tmp_path / "phase_hanging.png").stat().st_size > 10_000
    assert (shipped.stat().st_mtime_ns if shipped.exists() else None) == before  # --quick never writes models/
    # the bilinear DKRC rows and the closed-loop learners, and their curves beside DDPG's
    assert {"DKRC bilinear + LinearMPC", "DKRC bilinear + NonlinearMPC",
            "EDMD closed loop (seed 0) + LinearMPC", "DKRC closed loop (seed 1) + LinearMPC"} <= set(s["method"])
    curves = pd.read_csv(tmp_path / "learning_curves.csv")
    assert {"DDPG (SB3, RL Zoo settings)", "EDMD closed loop (seed 0)"} <= set(curves["method"])
    assert list(curves[curves.method.str.startswith("DDPG")]["env_samples"]) == [200, 400]
    assert (tmp_path / "learning_curves.png").is_file()


@pytest.mark.slow
def test_pendulum_vs_ddpg_quick_lander(tmp_path):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("Box2D")
    run_study("--quick", "--no-progress", "--lander", "--methods", "rl", "mpc", "--out", tmp_path)
    s = pd.read_csv(tmp_path / "lander" / "summary.csv")
    assert set(s["method"]) == {"DDPG (300 steps)", "DKRC + LinearMPC"}  # the RL budget is labelled
    assert (s["start"] == "reset").all() and (s["bound_violations"] == 0).all()
    assert (tmp_path / "policies" / "lander_ddpg" / "policy.json").is_file()


def test_pendulum_vs_ddpg_lander_controllers_are_the_lander_study_s(tmp_path):
    """The lander's DKRC rows: the lunar-lander study's controllers; touchdown is the preset's.

    Smoke-runs the study (``--quick``) and reads what it wrote; nothing of the study is imported.
    """
    pytest.importorskip("Box2D")
    import json

    run_study("--quick", "--no-progress", "--lander-only", "--methods", "lqr", "mpc", "--out", tmp_path)
    s = pd.read_csv(tmp_path / "lander" / "summary.csv")
    assert list(s["method"]) == ["DKRC + LQR", "DKRC + LinearMPC"]
    model = kc.load(ROOT / "models" / "lander_dkrc")
    # samples: the five collected games' transitions, of which the model is fitted on the upright ones
    assert (s["env_samples"] == model.meta_["pairs_collected"]).all()
    assert (s["train_samples"] == model.meta_["n_transitions"]).all()
    rec = json.loads((tmp_path / "lander" / "comparison.json").read_text())["training"]["DKRC"]
    assert rec["controller_settings"] == {"DKRC + LQR": {"class": "LQR", "horizon": None},
                                          "DKRC + LinearMPC": {"class": "LinearMPC", "horizon": 30}}
    assert "touchdown" in rec["controllers"] and "y <= 0.02" in rec["controllers"]
    # the touchdown the rows are evaluated with is the preset's phase: engines off below the height
    env = kc.make_env("LunarLanderContinuous-v3", phases=[kc.envs.LanderPreset.touchdown_phase(0.02)])
    x = np.array([0.1, 0.01, 0, 0, -0.1, 0])
    assert np.array_equal(env.apply_phases(x, np.array([0.7, 0.2]))[0], np.zeros(2))
    env.close()


@pytest.mark.slow
def test_pendulum_vs_ddpg_quick_lander_only(tmp_path):
    pytest.importorskip("stable_baselines3")
    pytest.importorskip("Box2D")
    run_study("--quick", "--no-progress", "--lander-only", "--methods", "rl", "lqr", "mpc", "nmpc",
              "--out", tmp_path)
    assert not (tmp_path / "summary.csv").exists()  # no pendulum rows
    s = pd.read_csv(tmp_path / "lander" / "summary.csv")
    assert list(s["method"]) == ["DDPG (300 steps)", "DKRC + LQR", "DKRC + LinearMPC", "DKRC + NonlinearMPC"]
    assert {"mean_return", "std_return", "success_rate", "env_samples", "train_samples",
            "train_time_s"} <= set(s.columns)
    assert len(pd.read_csv(tmp_path / "lander" / "episodes.csv")) == len(s)  # --quick: one seed


@pytest.mark.slow
def test_pendulum_vs_ddpg_quick_learners_only(tmp_path):
    # an old run's episodes in the folder are not mixed into the learners' (the file is new)
    (tmp_path / "episodes.csv").write_text("method,return\nstale,0\n")
    run_study("--quick", "--no-progress", "--methods", "learn", "--out", tmp_path)
    s = pd.read_csv(tmp_path / "summary.csv")
    assert s["method"].str.contains("closed loop").all() and set(s["start"]) == {"reset", "hanging"}
    ep = pd.read_csv(tmp_path / "episodes.csv")
    assert "stale" not in set(ep["method"]) and len(ep) == 2 * len(s)
    assert (tmp_path / "learning_curves.png").is_file()
