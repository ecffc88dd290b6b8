"""kc.learn: the closed-loop learner (collect with the controller, refit, evaluate, repeat)."""
from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pytest

import koopctl as kc
from koopctl.learning import (LearnError, _default_controller, _episode_seed, default_controllers,
                              default_evaluation, default_validation)

TIMING = ["collect_s", "fit_s", "val_s", "eval_s", "wall_s"]
EVAL = {"reset": [0, 1], "hanging": [0]}
VAL = {"reset": [2, 3], "hanging": [1]}


@pytest.fixture(scope="module")
def env():
    e = kc.make_env("Pendulum-v1")
    yield e
    e.close()


def _ctrl(env):
    return lambda m: kc.LinearMPC(m, 5, env.Q, env.R, env.bounds)


def _tiny(env, **kw):
    args = dict(model=kc.KoopmanModel(kc.Polynomial(2), form="bilinear"), controller=_ctrl(env),
                initial_episodes=2, iterations=1, episodes_per_iteration=2, steps=40, seed=3,
                evaluation=EVAL, validation=VAL, evaluation_steps=30, progress=False)
    args.update(kw)
    return kc.learn(env, **args)


@pytest.fixture(scope="module")
def result(env):
    return _tiny(env)


def test_env_samples_count_the_collected_episodes(result):
    h, data = result.history, result.data
    lengths = [u.shape[0] for u in data.inputs]
    assert len(h) == 2 and list(h["iteration"]) == [0, 1]
    assert list(h["episodes"]) == [2, 4]
    assert list(h["env_samples"]) == [sum(lengths[:2]), sum(lengths)]
    assert h["env_samples"].iloc[-1] == data.n_transitions == 4 * 40
    assert list(h["new_samples"].cumsum()) == list(h["env_samples"])
    assert data.meta["iterations"] == [0, 0, 1, 1]
    # evaluation episodes are run but not counted
    ev = result.evaluations
    assert len(ev) == 2 * 3 and set(ev["iteration"]) == {0, 1}
    assert (ev["steps"] == 30).all()


def test_evaluation_columns_are_the_evaluate_means(result):
    ev, h = result.evaluations, result.history.set_index("iteration")
    for (it, start), g in ev.groupby(["iteration", "start"]):
        assert h.loc[it, f"return_{start}"] == pytest.approx(g["return"].mean(), abs=1e-12)
        assert h.loc[it, f"success_{start}"] == pytest.approx(g["success"].astype(float).mean())


def test_evaluation_seeds_are_never_trained_on(result, env):
    seeds = result.data.meta["env_seeds"]
    assert len(seeds) == 4 and len(set(seeds)) == 4
    assert not set(seeds) & set(EVAL["reset"])
    # the seed scheme skips a forbidden seed: forbid the first draw and get the second
    first, _ = _episode_seed(3, 0, 0, frozenset())
    again, _ = _episode_seed(3, 0, 0, frozenset({first}))
    assert again != first
    assert first == int(np.random.SeedSequence((3, 0, 0)).generate_state(8, dtype=np.uint32)[0])
    # the recorded starts are those env seeds: the first state is gymnasium's reset of that seed
    for s, x in zip(seeds, result.data.states):
        assert np.allclose(env.reset(s, start="reset"), x[0])


def test_refit_equals_a_direct_fit_on_the_data(result, env):
    """The last iteration's model is a direct fit on all the data (the returned one: see below)."""
    direct = kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(result.data, goal=env.goal)
    for a in ("A_", "B_", "H_", "C_", "u0_"):
        np.testing.assert_array_equal(getattr(result.last_model, a), getattr(direct, a))


def test_exploration_is_the_documented_ou_noise(result, env):
    """Replay a closed-loop training episode: u_t = clip(ctrl(x_t) + h ε_t), ε the seeded OU process."""
    data, h = result.data, result.history
    model0 = kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(data.subset([0, 1]), goal=env.goal)
    ctrl = _ctrl(env)(model0)
    k = 2  # first episode of iteration 1
    ss = np.random.SeedSequence((3, 1, 0))
    rng = np.random.default_rng(ss)
    X, U = data.states[k], data.inputs[k]
    low, high = env.bounds
    half = 0.5 * (high - low)
    eps = np.zeros(1)
    ctrl.reset()
    for t in range(U.shape[0]):
        u = np.clip(ctrl(X[t]) + half * eps, low, high)
        eps = eps - 0.15 * eps + 0.2 * rng.standard_normal(1)
        np.testing.assert_allclose(U[t], u, atol=1e-12)
    assert h["train_return"].notna().all()


def test_resume_equals_uninterrupted(env, tmp_path):
    full = _tiny(env, iterations=2, out=tmp_path / "full", figure=False)
    part = _tiny(env, iterations=1, out=tmp_path / "part", figure=False)
    assert len(part.history) == 2
    # an interrupted iteration: episodes appended to data.npz but no history row
    data = kc.Dataset.load(tmp_path / "part" / "data.npz")
    kc.Dataset.concatenate([data, data.subset([0])]).save(tmp_path / "part" / "data.npz")
    resumed = _tiny(env, iterations=2, out=tmp_path / "part")
    drop = lambda h: h.drop(columns=TIMING)  # noqa: E731
    pd.testing.assert_frame_equal(drop(full.history), drop(resumed.history))
    cols = ["iteration", "seed", "start", "return", "success", "steps"]
    pd.testing.assert_frame_equal(full.evaluations[cols].reset_index(drop=True),
                                  resumed.evaluations[cols].reset_index(drop=True), check_dtype=False)
    assert full.data.meta["env_seeds"] == resumed.data.meta["env_seeds"]
    for a, b in zip(full.data.states, resumed.data.states):
        np.testing.assert_array_equal(a, b)
    np.testing.assert_array_equal(full.model.H_, resumed.model.H_)
    # the folder: files, a model that loads, the figure
    out = tmp_path / "part"
    for f in ("learn.json", "data.npz", "history.csv", "evaluations.csv", "learning_curve.png"):
        assert (out / f).is_file(), f
    np.testing.assert_array_equal(kc.load(out / "model").H_, resumed.model.H_)
    assert len(pd.read_csv(out / "history.csv")) == 3
    # a finished run rerun: nothing new
    again = _tiny(env, iterations=2, out=out, figure=False)
    pd.testing.assert_frame_equal(drop(again.history), drop(resumed.history), check_dtype=False)


def test_resume_with_other_settings_is_refused(env, tmp_path):
    _tiny(env, iterations=0, out=tmp_path / "r", figure=False)
    with pytest.raises(LearnError, match="seed"):
        _tiny(env, iterations=0, out=tmp_path / "r", seed=4)


@pytest.mark.parametrize("kw, match", [
    ({"initial_episodes": 0}, "initial_episodes"),
    ({"ou_sigma": -1.0}, "ou_sigma"),
    ({"start": "upside"}, "unknown start"),
    ({"evaluation": {"reset": []}}, "no seeds"),
    ({"model": "poly"}, "model must be"),
])
def test_bad_arguments(env, kw, match):
    with pytest.raises((LearnError, ValueError), match=match):
        _tiny(env, **kw)


def test_plot_learning_curves(result, tmp_path):
    from koopctl.learning import plot_learning_curves

    p = plot_learning_curves({"a": result.history, "b": result.history}, tmp_path / "c.png",
                             references={"target": -150.0})
    assert p.is_file() and p.stat().st_size > 1000


def test_cli_learn(tmp_path, capsys):
    from koopctl.cli import main

    out = tmp_path / "cli"
    rc = main(["learn", "--dictionary", "edmd-poly", "--n-lift", "9", "--horizon", "5",
               "--initial-episodes", "2", "--iterations", "1", "--episodes-per-iteration", "1",
               "--steps", "30", "--eval-reset", "2", "--eval-hanging", "1", "--eval-steps", "20",
               "--seed", "1", "--out", str(out), "--no-progress", "--val-reset", "1",
               "--val-hanging", "0"])
    assert rc == 0
    h = pd.read_csv(out / "history.csv")
    assert list(h["env_samples"]) == [60, 90]
    printed = capsys.readouterr().out
    assert "env_samples" in printed and "stopped: iterations" in printed
    # resumed with more iterations and a budget: cut at the budget, and says so
    rc = main(["learn", "--dictionary", "edmd-poly", "--n-lift", "9", "--horizon", "5",
               "--initial-episodes", "2", "--iterations", "3", "--episodes-per-iteration", "1",
               "--steps", "30", "--eval-reset", "2", "--eval-hanging", "1", "--eval-steps", "20",
               "--seed", "1", "--out", str(out), "--no-progress", "--val-reset", "1",
               "--val-hanging", "0", "--max-env-samples", "100"])
    assert rc == 0
    assert list(pd.read_csv(out / "history.csv")["env_samples"]) == [60, 90, 100]
    assert "stopped: max_env_samples" in capsys.readouterr().out


def test_cli_learn_without_a_horizon_uses_the_learners_default_controller(tmp_path):
    import json

    from koopctl.cli import main

    out = tmp_path / "cli_default"
    rc = main(["learn", "--initial-episodes", "2", "--iterations", "0", "--steps", "30",
               "--eval-reset", "0", "--eval-hanging", "0", "--eval-steps", "10", "--out", str(out),
               "--no-progress", "--no-figures", "--val-reset", "1", "--val-hanging", "0"])
    assert rc == 0
    settings = json.loads((out / "learn.json").read_text())["settings"]
    e = kc.make_env("Pendulum-v1")
    assert settings["controller"] == {k: f.__qualname__ for k, f in default_controllers(e).items()}
    assert list(settings["controller"]) == ["LinearMPC", "LQR"]
    assert settings["controller"]["LinearMPC"] == _default_controller(e).__qualname__
    e.close()


def test_default_horizon_follows_the_open_loop_conditioning(env, monkeypatch):
    """The longest horizon whose QP is conditioned within the limit without pre-stabilisation."""
    import types

    import koopctl.controllers as controllers

    def fake(cond, pre):
        class MPC:
            def __init__(self, model, L, Q, R, bounds):
                self.L = L
                self.transcription = types.SimpleNamespace(condition_number=cond(L), prestabilised=pre(L))
        return MPC

    limit = kc.controllers.ocp.CONDITION_LIMIT

    def chosen(cond, pre):
        monkeypatch.setattr(controllers, "LinearMPC", fake(cond, pre))
        return _default_controller(env)(None).L

    assert chosen(lambda L: 1.0, lambda L: False) == 30
    assert chosen(lambda L: 10.0 ** L, lambda L: False) == 10  # 1e10 is within the limit
    # pre-stabilised above 15: well conditioned after the change of variables, but not chosen
    assert chosen(lambda L: 1.0, lambda L: L > 15) == 15
    assert chosen(lambda L: 2 * limit, lambda L: False) == 5


def test_dkrc_warm_start_continues_from_the_previous_weights(env):
    torch = pytest.importorskip("torch")
    data = kc.collect(env, episodes=3, steps=30, seed=0)
    kw = dict(n_lift=6, hidden=(8,), epochs=2, kstep_horizon=3, kstep_ramp=1, batch_size=16,
              random_state=0, progress=False, num_threads=1, form="bilinear")
    tr = kc.DKRC(warm_start=True, **kw)
    tr.fit(data, goal=env.goal)
    before = {k: v.clone() for k, v in tr.network_.state_dict().items()}
    shift = tr.shift_.copy()
    tr.lr = 1e-14  # a refit that cannot move the weights: it must start where the last one ended
    tr.fit(kc.collect(env, episodes=3, steps=30, seed=1), goal=env.goal)
    for k, v in tr.network_.state_dict().items():
        torch.testing.assert_close(v, before[k], rtol=0, atol=1e-10)
    np.testing.assert_array_equal(tr.shift_, shift)  # the network keeps its standardisation
    cold = kc.DKRC(**kw)
    cold.fit(data, goal=env.goal)
    cold.lr = 1e-14
    cold.fit(kc.collect(env, episodes=3, steps=30, seed=1), goal=env.goal)
    diff = max(float((v - before[k]).abs().max()) for k, v in cold.network_.state_dict().items())
    assert diff > 1e-3  # without warm_start the refit starts from fresh random weights
    assert kc.DKRC(**kw).get_params()["warm_start"] is False


@pytest.mark.slow
def test_learn_with_dkrc_resumes(env, tmp_path):
    pytest.importorskip("torch")
    kw = dict(model=kc.DKRC(n_lift=6, hidden=(8,), epochs=2, kstep_horizon=3, kstep_ramp=1,
                            batch_size=16, num_threads=1, form="bilinear"), figure=False)
    full = _tiny(env, iterations=2, out=tmp_path / "a", **kw)
    _tiny(env, iterations=1, out=tmp_path / "b", **kw)
    resumed = _tiny(env, iterations=2, out=tmp_path / "b", **kw)
    cols = ["iteration", "episodes", "env_samples", "return_reset", "return_hanging"]
    pd.testing.assert_frame_equal(full.history[cols], resumed.history[cols])
    assert (tmp_path / "b" / "dkrc_warm.pt").is_file()


def test_train_rl_checkpoints_do_not_change_the_training(env):
    """DDPG's learning curve: checkpoints read nothing random; the last one is the final policy."""
    pytest.importorskip("stable_baselines3")
    from koopctl.baselines import train_rl

    hp = {"learning_starts": 100, "policy_kwargs": {"net_arch": [16, 16]}}
    a = train_rl(env, steps=400, seed=0, hyperparams=hp, progress=False, num_threads=1,
                 checkpoints=[200, 400])
    b = train_rl(env, steps=400, seed=0, hyperparams=hp, progress=False, num_threads=1)
    X = np.random.default_rng(0).normal(size=(20, 3))
    assert [k for k, _ in a.checkpoints] == [200, 400]
    np.testing.assert_array_equal(a.act(X), b.act(X))
    np.testing.assert_array_equal(a.checkpoints[-1][1].act(X), a.act(X))
    assert not np.array_equal(a.checkpoints[0][1].act(X), a.act(X))  # trained between the two
    assert a.checkpoints[0][1].meta["env_samples"] == 200


# ---------------------------------------------------------------------------------- preset hooks
def test_presets_without_data_hooks_fit_on_everything(result, env):
    assert env.prepare_data(result.data) is result.data and env.equilibrium_input(result.data) is None
    assert list(result.history["fit_samples"]) == list(result.history["env_samples"])


def test_fits_go_through_the_preset_data_hooks(tmp_path):
    """Every fit is on env.prepare_data(data) with u0 = env.equilibrium_input of it; env_samples counts all."""
    env = kc.make_env("Pendulum-v1")
    env.prepare_data = lambda d: d.subset(list(range(1, d.n_trajectories)))  # drop the first episode
    env.equilibrium_input = lambda d: np.array([0.25 + 1e-3 * d.n_trajectories])
    res = _tiny(env, out=tmp_path / "hooks", figure=False)
    res.model = res.last_model  # the fit of the last iteration, on all the data
    h, data = res.history, res.data
    assert list(h["env_samples"]) == [80, 160] and data.n_transitions == 160
    assert list(h["fit_samples"]) == [40, 120]
    fit_data = data.subset([1, 2, 3])
    direct = kc.KoopmanModel(kc.Polynomial(2), form="bilinear", u0=np.array([0.253])).fit(fit_data, goal=env.goal)
    np.testing.assert_array_equal(res.model.u0_, [0.253])
    for a in ("A_", "B_", "H_", "C_"):
        np.testing.assert_array_equal(getattr(res.model, a), getattr(direct, a))
    # a template's own u0 wins over the preset's estimate
    mine = _tiny(env, model=kc.KoopmanModel(kc.Polynomial(2), form="bilinear", u0="lift"),
                 iterations=0)
    lift_u0 = kc.KoopmanModel(kc.Polynomial(2), form="bilinear", u0="lift").fit(
        mine.data.subset([1]), goal=env.goal).u0_
    np.testing.assert_array_equal(mine.model.u0_, lift_u0)
    assert abs(float(lift_u0[0]) - 0.251) > 1e-6
    # a resumed KoopmanModel run refits the same way
    again = _tiny(env, out=tmp_path / "hooks", figure=False)
    np.testing.assert_array_equal(again.last_model.u0_, [0.253])
    np.testing.assert_array_equal(again.last_model.H_, res.model.H_)


@pytest.mark.slow
def test_dkrc_with_a_preset_u0_keeps_it(env):
    pytest.importorskip("torch")
    e = kc.make_env("Pendulum-v1")
    e.equilibrium_input = lambda d: np.array([0.1])
    res = _tiny(e, model=kc.DKRC(n_lift=6, hidden=(8,), epochs=2, kstep_horizon=3, kstep_ramp=1,
                                 batch_size=16, num_threads=1, form="bilinear"), iterations=1)
    np.testing.assert_array_equal(res.model.u0_, [0.1])
    assert res.model.meta_["u0_source"].startswith("env.equilibrium_input")
    assert res.model.form == "bilinear"


def test_lander_learner_uses_the_lander_recipe():
    """On the lander: fitted on the upright free flight with the hover input, as models/lander_dkrc."""
    pytest.importorskip("Box2D")
    env = kc.make_env("LunarLanderContinuous-v3")
    with pytest.warns(kc.envs.ShortEpisodesWarning, match="fill=True ran"):  # crashes
        res = kc.learn(env, model=kc.KoopmanModel(kc.Identity(), ridge=1e-2), initial_episodes=3,
                       initial_policy="uniform", iterations=0, steps=None, evaluation={"reset": [0]},
                       validation={"reset": [1]}, evaluation_steps=50, progress=False)
    assert res.data.n_transitions == 3 * env.max_episode_steps  # fill: crashes cost episodes, not data
    flight = env.prepare_data(res.data)
    assert res.history["env_samples"].iloc[0] == res.data.n_transitions > flight.n_transitions
    assert res.history["fit_samples"].iloc[0] == flight.n_transitions
    np.testing.assert_allclose(res.model.u0_, env.equilibrium_input(flight), rtol=0, atol=1e-12)
    assert 0.4 < res.model.u0_[0] < 0.75  # the hover power (true 0.556)
    # uniform random inputs in the initial episodes: not the random actor's smooth inputs
    U = res.data.inputs[0]
    assert np.abs(np.diff(U[:, 0])).mean() > 0.1
    env.close()


def test_initial_policy_and_old_folders(env, tmp_path):
    import json

    with pytest.raises(LearnError, match="initial_policy"):
        _tiny(env, initial_policy="heuristic")
    # a folder written before initial_policy existed ran the random actor: it resumes as such
    _tiny(env, iterations=0, out=tmp_path / "old", figure=False)
    meta = json.loads((tmp_path / "old" / "learn.json").read_text())
    del meta["settings"]["initial_policy"]
    (tmp_path / "old" / "learn.json").write_text(json.dumps(meta))
    assert len(_tiny(env, iterations=1, out=tmp_path / "old", figure=False).history) == 2
    with pytest.raises(LearnError, match="initial_policy"):
        _tiny(env, iterations=1, out=tmp_path / "old", initial_policy="uniform")


# ---------------------------------------------------------------------------------- validation, best, stop
@pytest.fixture(scope="module")
def best_run(env, tmp_path_factory):
    """Seed 6: the validation score falls after the initial fit, so the best is not the last."""
    out = tmp_path_factory.mktemp("best") / "run"
    return _tiny(env, seed=6, iterations=4, out=out, figure=False)


def test_returned_model_is_the_best_on_validation(best_run, env):
    res, h = best_run, best_run.history
    # the selection score is the mean of the recorded validation episodes of each iteration
    table = res.validation.groupby("iteration")["return"].mean()
    np.testing.assert_allclose(h.set_index("iteration")["val_score"], table, rtol=0, atol=1e-9)
    for st in VAL:
        g = res.validation[res.validation.start == st].groupby("iteration")["return"].mean()
        np.testing.assert_allclose(h[f"val_return_{st}"], g.values, rtol=0, atol=1e-9)
    best = int(table.values.argmax())
    assert res.best_iteration == best == 0 and len(h) == 5  # not the last iteration
    # the returned model is the fit on the episodes up to the best iteration, not the last fit
    keep = [k for k, i in enumerate(res.data.meta["iterations"]) if i <= best]
    direct = kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(res.data.subset(keep), goal=env.goal)
    np.testing.assert_array_equal(res.model.H_, direct.H_)
    last = kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(res.data, goal=env.goal)
    np.testing.assert_array_equal(res.last_model.H_, last.H_)
    assert not np.array_equal(res.model.H_, res.last_model.H_)
    # the returned controller is built on it: its input is the best model's controller's
    x = env.reset(0)
    np.testing.assert_allclose(res.controller(x), _ctrl(env)(direct)(x), rtol=0, atol=1e-9)
    # the folder: model/ is the best, last_model/ the last, learn.json says which and why
    import json

    np.testing.assert_array_equal(kc.load(res.out / "model").H_, direct.H_)
    np.testing.assert_array_equal(kc.load(res.out / "last_model").H_, last.H_)
    run = json.loads((res.out / "learn.json").read_text())["runs"][-1]
    assert run["best_iteration"] == 0 and run["stop_reason"] == res.stop_reason == "iterations"
    cols = ["iteration", "start", "seed", "return", "steps"]
    pd.testing.assert_frame_equal(pd.read_csv(res.out / "validation.csv")[cols],
                                  res.validation[cols].reset_index(drop=True), check_dtype=False)


def test_validation_seeds_are_disjoint_from_training_and_evaluation(best_run, env):
    res = best_run
    train = set(res.data.meta["env_seeds"])
    for st, seeds in VAL.items():
        assert sorted(set(res.validation[res.validation.start == st]["seed"])) == seeds
        assert not set(seeds) & set(EVAL.get(st, []))
    assert not train & set(VAL["reset"]) and not train & set(EVAL["reset"])
    # training seeds skip validation seeds: put the first draw of episode (6, 0, 0) in validation
    first, _ = _episode_seed(6, 0, 0, frozenset())
    again = _tiny(env, seed=6, iterations=0, validation={"reset": [first]})
    assert again.data.meta["env_seeds"][0] != first
    assert again.data.meta["env_seeds"][1:] == res.data.meta["env_seeds"][1:2]
    # the defaults are disjoint too
    dv, de = default_validation(env), default_evaluation(env)
    assert set(dv) == set(de) == {"reset", "hanging"}
    for st in dv:
        assert not set(dv[st]) & set(de[st]) and not set(dv[st]) & set(range(1000, 1050))
    with pytest.raises(LearnError, match=r"share 'reset' seeds \[1\]"):
        _tiny(env, validation={"reset": [1, 9]})


def test_stop_patience(best_run, env):
    res = _tiny(env, seed=6, iterations=4, patience=2)
    scores = best_run.history["val_score"].to_numpy()
    # the first iteration i with i - argmax(scores[:i+1]) >= 2, from the uninterrupted table
    stop = next(i for i in range(len(scores)) if i - int(scores[:i + 1].argmax()) >= 2)
    assert res.stop_reason == "patience" and len(res.history) == stop + 1 < len(scores)
    assert "patience=2" in res.stop_message
    drop = lambda h: h.drop(columns=TIMING)  # noqa: E731
    pd.testing.assert_frame_equal(drop(res.history), drop(best_run.history.iloc[:stop + 1]))
    np.testing.assert_array_equal(res.model.H_, best_run.model.H_)


def test_stop_budget_cuts_the_last_iteration(env, tmp_path):
    res = _tiny(env, iterations=5, max_env_samples=100, out=tmp_path / "b", figure=False)
    assert res.stop_reason == "max_env_samples" and "max_env_samples=100" in res.stop_message
    assert list(res.history["env_samples"]) == [80, 100] and res.data.n_transitions == 100
    assert [u.shape[0] for u in res.data.inputs] == [40, 40, 20]
    # a budget below the initial data cuts the initial episodes
    small = _tiny(env, iterations=5, max_env_samples=50)
    assert [u.shape[0] for u in small.data.inputs] == [40, 10] and len(small.history) == 1
    # resumed with the same budget: nothing new; with a larger one: it goes on
    again = _tiny(env, iterations=5, max_env_samples=100, out=tmp_path / "b", figure=False)
    assert len(again.history) == 2 and again.stop_reason == "max_env_samples"
    more = _tiny(env, iterations=5, max_env_samples=180, out=tmp_path / "b", figure=False)
    assert list(more.history["env_samples"]) == [80, 100, 180]
    import json

    runs = json.loads((tmp_path / "b" / "learn.json").read_text())["runs"]
    assert [r["stop_reason"] for r in runs] == ["max_env_samples"] * 3
    assert [r["max_env_samples"] for r in runs] == [100, 100, 180]


def test_stop_time_limit(env):
    res = _tiny(env, iterations=5, time_limit=1e-3)
    assert res.stop_reason == "time_limit" and len(res.history) == 1  # the first fit always runs
    assert "time_limit=0.001" in res.stop_message
    assert res.best_iteration == 0


def _ranked(validation: pd.DataFrame) -> int:
    """The returned iteration by the documented keys, recomputed from the validation episodes."""
    best, key = None, None
    for it, g in validation.groupby("iteration", sort=True):
        k = (g["success"].astype(float).mean(),
             -g["solver_failures"].sum() / (g["steps"] - g["phase_steps"]).sum(), g["return"].mean())
        if key is None or k > key:
            best, key = int(it), k
    return best


def test_validation_keys_are_the_episode_rates(best_run):
    h = best_run.history.set_index("iteration")
    v = best_run.validation
    for it, g in v.groupby("iteration"):
        assert h.loc[it, "val_success"] == g["success"].astype(float).mean()
        assert h.loc[it, "val_failure_rate"] == g["solver_failures"].sum() / g["steps"].sum()
    assert best_run.best_iteration == _ranked(v)
    # every latest controller succeeds as rarely as the best (0 %): the latest always collects
    assert list(best_run.history["collected_with"]) == [-1, 0, 1, 2, 3]


def test_selection_ranks_success_then_failures_then_return():
    from koopctl.learning import _best

    def row(it, score, succ=float("nan"), fail=0.0):
        return {"iteration": it, "val_score": score, "val_success": succ, "val_failure_rate": fail}

    # success first: a higher return with more falls loses
    assert _best([row(0, -300, 1.0), row(1, -150, 0.9)]) == 0
    # then solver failures, then return
    assert _best([row(0, -150, 1.0, 0.2), row(1, -300, 1.0, 0.0), row(2, -200, 1.0, 0.0)]) == 2
    # no success test (NaN everywhere): failures, then return; ties go to the earlier iteration
    assert _best([row(0, -200, fail=0.1), row(1, -300), row(2, -250), row(3, -250)]) == 2
    assert _best([row(0, -200), row(1, -200)]) == 0
    # NaN scores never win unless all are (then the last, as before)
    assert _best([row(0, float("nan")), row(1, -900)]) == 1
    assert _best([row(0, float("nan")), row(1, float("nan"))]) == 1
    # a folder written before these keys: the return alone
    assert _best([{"iteration": 0, "val_score": -2.0}, {"iteration": 1, "val_score": -1.0}]) == 1


@pytest.mark.filterwarnings("ignore::koopctl.SolverFailureWarning")
def test_a_mostly_failing_latest_controller_hands_collection_to_the_best():
    """Controllers of refits that fail every solve (faked) never collect: the best one does."""
    e = kc.make_env("Pendulum-v1")
    e.success = lambda states, infos=None: (True, 0)  # every episode succeeds: failures decide

    def run(fail_after_first):
        seen, calls = [], []

        def factory(m):
            if all(m is not o for o in seen):
                seen.append(m)
            k = next(i for i, o in enumerate(seen) if o is m)
            calls.append(k)
            inner = kc.LinearMPC(m, 5, e.Q, e.R, e.bounds)

            class Ctrl:
                last_success = not (fail_after_first and k > 0)

                def __call__(self, x):
                    return inner(x)

                def reset(self):
                    inner.reset()

            return Ctrl()

        res = _tiny(e, controller=factory, iterations=3, evaluation={})
        return res, calls

    res, calls = run(True)
    h = res.history
    assert list(h["val_failure_rate"]) == [0.0, 1.0, 1.0, 1.0]
    assert res.best_iteration == 0 == _ranked(res.validation)
    # factory calls: validation of fit i, then the collecting controller of iteration i + 1;
    # the last one is the returned controller
    assert calls == [0, 0, 1, 0, 2, 0, 3, 0]
    assert list(h["collected_with"]) == [-1, 0, 0, 0]
    ok, calls_ok = run(False)
    assert calls_ok == [0, 0, 1, 1, 2, 2, 3, ok.best_iteration] and list(ok.history["collected_with"]) == [-1, 0, 1, 2]
    # the same first two iterations; from iteration 2 on the collected episodes differ
    n = ok.history["episodes"].iloc[1]
    for a, b in zip(res.data.states[:n], ok.data.states[:n]):
        np.testing.assert_array_equal(a, b)
    assert not np.array_equal(res.data.states[n], ok.data.states[n])
    e.close()


def test_fill_never_cuts_the_asked_episodes(env):
    """Episodes that run their steps (the pendulum): every asked episode runs in full, fill or not."""
    res = _tiny(env, initial_episodes=3, episodes_per_iteration=1, iterations=1)
    assert [u.shape[0] for u in res.data.inputs] == [40] * 4
    assert list(res.history["env_samples"]) == [120, 160]


def test_fill_keeps_the_transition_count_when_episodes_end_early():
    """InvertedPendulum-v5's random episodes end after a few steps: fill runs more of them."""
    pytest.importorskip("mujoco")
    e = kc.make_env("InvertedPendulum-v5")
    kw = dict(model=kc.KoopmanModel(kc.Identity()), controller=lambda m: kc.LQR(m, e.Q, e.R),
              initial_episodes=2, iterations=0, steps=30, evaluation={}, validation={"reset": [5000]},
              evaluation_steps=20, progress=False)
    with pytest.warns(kc.envs.ShortEpisodesWarning, match="fill=True ran"):
        full = kc.learn(e, **kw)
    lengths = [u.shape[0] for u in full.data.inputs]
    assert sum(lengths) == 60 == full.history["env_samples"].iloc[0] and len(lengths) > 2
    with pytest.warns(kc.envs.ShortEpisodesWarning, match="instead of 60; fill=True"):
        short = kc.learn(e, fill=False, **kw)
    assert short.data.n_trajectories == 2 and short.data.n_transitions < 30
    # the same seeded episodes: fill only adds episodes after them
    assert short.data.meta["env_seeds"] == full.data.meta["env_seeds"][:2]
    assert full.evaluations.empty and "return_reset" not in full.history
    # more initial episodes than an iteration has: they all run, and are topped up only to one
    # closed-loop iteration's transitions (2 * 30), not to 5 * 30
    with pytest.warns(kc.envs.ShortEpisodesWarning):
        five = kc.learn(e, **{**kw, "initial_episodes": 5, "episodes_per_iteration": 2})
    lengths = [u.shape[0] for u in five.data.inputs]
    assert five.data.meta["env_seeds"][:2] == full.data.meta["env_seeds"][:2]
    assert sum(lengths[:5]) < 60 and len(lengths) > 5  # the random episodes end after a few steps
    assert sum(lengths) == 60 == five.history["env_samples"].iloc[0] and sum(lengths[:-1]) < 60
    e.close()


@pytest.mark.parametrize("kw, match", [
    ({"validation": {}}, "validation has no start"),
    ({"validation": {"reset": []}}, "no seeds"),
    ({"validation": {"upside": [1]}}, "unknown start"),
    ({"validation": [5000]}, "mapping of start"),
    ({"max_env_samples": 0}, "max_env_samples"),
    ({"time_limit": -1.0}, "time_limit"),
    ({"time_limit": "10 min"}, "time_limit"),
    ({"patience": 0}, "patience"),
    ({"fill": "yes"}, "fill"),
])
def test_bad_stopping_and_validation_arguments(env, kw, match):
    with pytest.raises(LearnError, match=match):
        _tiny(env, **kw)


def test_old_folder_format_is_refused(env, tmp_path):
    import json

    _tiny(env, iterations=0, out=tmp_path / "f1", figure=False)
    meta = json.loads((tmp_path / "f1" / "learn.json").read_text())
    meta["format"] = 1
    (tmp_path / "f1" / "learn.json").write_text(json.dumps(meta))
    with pytest.raises(LearnError, match="format 1.*new output folder"):
        _tiny(env, iterations=0, out=tmp_path / "f1")


def test_episodes_that_end_at_their_first_step_are_refused():
    """An env whose every episode terminates at once gives no dynamics: a clear error, not a loop."""
    e = kc.make_env("Pendulum-v1")
    step = e.step

    def terminal(u):
        x, r, _, trunc, info = step(u)
        return x, r, True, trunc, info

    e.step = terminal
    with pytest.raises(ValueError, match="terminated at its first step"):
        _tiny(e)
    e.close()


# ------------------------------------------------------------------------ candidate controllers
def _pooled_key(df):
    """The selection key of one candidate's validation episodes, computed here from the rows."""
    succ = df["success"].astype(float).mean()
    fail = df["solver_failures"].sum() / (df["steps"] - df.get("phase_steps", 0)).sum()
    return (succ, -fail, df["return"].mean())


def test_candidates_are_chosen_on_validation(env):
    """Each iteration's controller is the candidate whose own validation episodes rank first;
    checked against a direct fit and kc.evaluate of every candidate."""
    lo, hi = env.bounds
    cands = {"push": lambda m: (lambda x: hi.copy()),          # full input: spins the pendulum
             "mpc": lambda m: kc.LinearMPC(m, 5, env.Q, env.R, env.bounds)}
    res = _tiny(env, controller=cands, iterations=1)
    h, val = res.history, res.validation
    assert set(val["controller"]) == {"push", "mpc"}
    for it in (0, 1):
        keep = [k for k, i in enumerate(res.data.meta["iterations"]) if i <= it]
        data = kc.Dataset.from_trajectories([res.data.states[k] for k in keep],
                                            [res.data.inputs[k] for k in keep])
        model = kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(data, goal=env.goal)
        keys = {}
        for name, make in cands.items():
            df = pd.concat([kc.evaluate(env, make(model), seeds=s, start=st, steps=30, progress=False)
                            for st, s in VAL.items()])
            keys[name] = _pooled_key(df)
            mine = val[(val["iteration"] == it) & (val["controller"] == name)]
            assert np.allclose(np.sort(mine["return"]), np.sort(df["return"]))
        chosen = max(keys, key=lambda n: (keys[n], -list(cands).index(n)))
        assert h["controller"].iloc[it] == chosen
        assert h["val_score"].iloc[it] == pytest.approx(keys[chosen][2], abs=1e-9)
    assert type(res.controller).__name__ == ("LinearMPC" if h["controller"].iloc[res.best_iteration] == "mpc"
                                             else "function")


def test_a_tie_goes_to_the_first_candidate_and_a_failing_build_is_skipped(env):
    def broken(m):
        raise ValueError("does not build")

    mpc = _ctrl(env)
    res = _tiny(env, controller={"broken": broken, "a": mpc, "b": mpc}, iterations=0)
    assert list(res.history["controller"]) == ["a"]            # b ties with a: the first wins
    assert set(res.validation["controller"]) == {"a", "b"}
    with pytest.raises(LearnError, match="no candidate controller builds.*broken: ValueError"):
        _tiny(env, controller={"broken": broken, "broken2": broken}, iterations=0)
    with pytest.raises(ValueError, match="does not build"):   # a single controller: its own error
        _tiny(env, controller=broken, iterations=0)
    with pytest.raises(LearnError, match="non-empty mapping"):
        _tiny(env, controller={})


def test_improved_column_and_warnings_of_a_run_that_never_improves():
    from koopctl.learning import MOSTLY_FAILING, _best, _diagnose
    import types

    def row(it, succ, score):
        return {"iteration": it, "val_success": succ, "val_failure_rate": 0.0, "val_score": score,
                "controller": "LQR"}

    plan = types.SimpleNamespace(env=types.SimpleNamespace(env_id="Toy-v0"))
    rows = [row(0, 0.9, -100.0), row(1, 0.8, -50.0), row(2, 0.9, -100.0)]   # a tie: not improved
    assert _best(rows) == 0
    notes = _diagnose(plan, types.SimpleNamespace(rows=rows))
    assert len(notes) == 1 and "no closed-loop iteration ranked above iteration 0" in notes[0]
    rows = [row(0, 0.1, -100.0), row(1, 0.2, -120.0)]
    notes = _diagnose(plan, types.SimpleNamespace(rows=rows))
    assert len(notes) == 1 and "succeeded in 20% of the validation episodes" in notes[0]
    assert 0.2 < MOSTLY_FAILING
    assert _diagnose(plan, types.SimpleNamespace(rows=[row(0, 1.0, -1.0), row(1, 1.0, 0.0)])) == []
    # iteration 0 already succeeded on every validation episode: nothing to warn about
    assert _diagnose(plan, types.SimpleNamespace(rows=[row(0, 1.0, 1000.0), row(1, 1.0, 1000.0)])) == []
    nan = [row(0, float("nan"), -99.9), row(1, float("nan"), -99.8)]
    notes = _diagnose(plan, types.SimpleNamespace(rows=nan))
    assert len(notes) == 1 and "no success test" in notes[0] and "register_preset" in notes[0]


def test_a_preset_without_success_test_warns_and_records_it(tmp_path):
    env = kc.make_env("MountainCarContinuous-v0", goal=[0.45, 0.0], Q=[10.0, 1.0], R=[0.1])
    with pytest.warns(kc.LearnWarning, match="no success test"):
        res = kc.learn(env, kc.KoopmanModel(kc.Identity()), initial_episodes=2, iterations=1,
                       episodes_per_iteration=1, steps=30, seed=0, evaluation={},
                       validation={"reset": [5000]}, evaluation_steps=30, progress=False,
                       out=tmp_path / "mc")
    h = res.history
    assert h["val_success"].isna().all()
    # improved: whether the row ranks above every earlier one (here by val_score alone)
    assert list(h["improved"]) == [True, bool(h["val_score"].iloc[1] > h["val_score"].iloc[0])]
    assert any("no success test" in n for n in res.warnings)
    import json
    run = json.loads((tmp_path / "mc" / "learn.json").read_text())["runs"][-1]
    assert run["warnings"] == res.warnings
    assert list(pd.read_csv(tmp_path / "mc" / "history.csv")["improved"]) == list(h["improved"])
    env.close()


def test_a_first_fit_too_small_for_the_model_names_the_learners_settings(env):
    with pytest.raises(LearnError, match=r"20 transitions.*initial_episodes=1, steps=20.*too few "
                                         r"samples.*raise initial_episodes or steps"):
        kc.learn(env, kc.KoopmanModel(kc.Polynomial(4), form="bilinear"), initial_episodes=1,
                 steps=20, progress=False, evaluation={}, validation={"reset": [5000]})


def test_a_candidate_that_fails_to_build_is_recorded(env, tmp_path):
    first = []

    def flaky(m):   # builds on iteration 0's model only (again when that one collects)
        first.append(first[0] if first else m)
        if m is not first[0]:
            raise ValueError("no gain; try terminal='stage'")
        return _ctrl(env)(m)

    with pytest.warns(kc.LearnWarning, match="failed to build and were skipped.*flaky on "
                      "iteration\\(s\\) 1 \\(first: ValueError: no gain; try terminal='stage'\\)"):
        res = _tiny(env, controller={"flaky": flaky, "lqr": _ctrl(env)}, iterations=1,
                    out=tmp_path / "run")
    errors = list(res.history["build_errors"])
    assert errors[0] == ""
    assert json.loads(errors[1]) == {"flaky": "ValueError: no gain; try terminal='stage'"}
    assert list(res.history["controller"])[1:] == ["lqr"]
    assert any("flaky on iteration(s) 1 (first" in n for n in res.warnings)
    # the folder's history has the column
    on_disk = pd.read_csv(tmp_path / "run" / "history.csv", keep_default_na=False)
    assert list(on_disk["build_errors"]) == errors


def test_build_failures_are_gathered_per_candidate():
    from koopctl.learning.loop import _build_failures

    rows = [{"iteration": 0, "build_errors": ""}, {"iteration": 1, "build_errors": float("nan")},
            {"iteration": 2, "build_errors": json.dumps({"a": "E: x; y", "b": "F: z"})},
            {"iteration": 3, "build_errors": json.dumps({"a": "E: later"})}, {"iteration": 4}]
    assert _build_failures(rows) == {"a": ([2, 3], "E: x; y"), "b": ([2], "F: z")}


def test_the_no_success_warning_names_the_generic_route():
    from koopctl.learning import _diagnose
    import types

    rows = [{"iteration": 0, "val_success": float("nan"), "val_failure_rate": 0.0, "val_score": 1.0}]
    plan = types.SimpleNamespace(env=types.SimpleNamespace(env_id="Toy-v0"))
    (note,) = _diagnose(plan, types.SimpleNamespace(rows=rows))
    assert "success='survived'" in note and "success='module:function'" in note


def test_the_default_model_is_the_documented_unweighted_fit(env):
    """learn's default model is ``KoopmanModel(Polynomial(2), form="bilinear")`` (its docstring),
    fitted without goal weights: the last fit equals a direct unweighted fit on all the data, and
    differs from the goal-weighted one (so a goal-weighted default would fail here)."""
    res = _tiny(env, model=None)
    assert res.last_model.goal_width is None and res.last_model.fit_info_["goal_width"] is None
    assert res.last_model.form == "bilinear" and isinstance(res.last_model.dictionary_, kc.Polynomial)
    assert res.last_model.dictionary_.degree == 2 and res.last_model.dictionary_.standardize is False
    direct = kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(res.data, goal=env.goal)
    for a in ("A_", "B_", "H_", "C_", "u0_"):
        np.testing.assert_array_equal(getattr(res.last_model, a), getattr(direct, a))
    weighted = kc.KoopmanModel(kc.Polynomial(2), form="bilinear", goal_width=0.5).fit(res.data, goal=env.goal)
    assert not np.allclose(res.last_model.B_, weighted.B_)


# ------------------------------------------------------------------------ candidate models
def _fit_upto(env, data, it, template):
    keep = [k for k, i in enumerate(data.meta["iterations"]) if i <= it]
    part = kc.Dataset.from_trajectories([data.states[k] for k in keep], [data.inputs[k] for k in keep])
    return kc.KoopmanModel(template.dictionary, ridge=template.ridge, goal_width=template.goal_width,
                           form=template.form).fit(part, goal=env.goal)


def test_model_candidates_are_chosen_with_the_controllers_on_validation(env, tmp_path):
    """Every (model, controller) pair is validated; each iteration keeps the first pair to rank
    highest by the selection key, computed here from direct fits and kc.evaluate; the returned
    model is the chosen fit of the best iteration, and a resumed run gives the same rows."""
    models = {"weighted": kc.KoopmanModel(kc.Polynomial(2), form="bilinear", goal_width=0.5),
              "plain": kc.KoopmanModel(kc.Polynomial(2), form="bilinear")}
    cands = {"mpc": _ctrl(env), "lqr": lambda m: kc.LQR(m, env.Q, env.R, env.bounds)}
    res = _tiny(env, model=models, controller=cands, iterations=1, out=tmp_path / "run")
    h, val = res.history, res.validation
    assert set(zip(val["model"], val["controller"])) == {(m, c) for m in models for c in cands}
    for it in (0, 1):
        keys = {}
        for mname, template in models.items():
            fitted = _fit_upto(env, res.data, it, template)
            for cname, make in cands.items():
                df = pd.concat([kc.evaluate(env, make(fitted), seeds=s, start=st, steps=30,
                                            progress=False) for st, s in VAL.items()])
                keys[(mname, cname)] = _pooled_key(df)
                mine = val[(val["iteration"] == it) & (val["model"] == mname) & (val["controller"] == cname)]
                assert np.allclose(np.sort(mine["return"]), np.sort(df["return"]))
        order = list(keys)
        chosen = max(order, key=lambda k: (keys[k], -order.index(k)))
        assert (h["model"].iloc[it], h["controller"].iloc[it]) == chosen
        assert h["val_score"].iloc[it] == pytest.approx(keys[chosen][2], abs=1e-9)
    best = res.best_iteration
    direct = _fit_upto(env, res.data, best, models[h["model"].iloc[best]])
    np.testing.assert_allclose(res.model.B_, direct.B_, rtol=1e-9, atol=1e-12)
    last = _fit_upto(env, res.data, 1, models[h["model"].iloc[1]])
    np.testing.assert_allclose(res.last_model.B_, last.B_, rtol=1e-9, atol=1e-12)
    # the two candidates are different fits (a test of the choice must be able to fail)
    assert not np.allclose(_fit_upto(env, res.data, 1, models["weighted"]).B_,
                           _fit_upto(env, res.data, 1, models["plain"]).B_)
    # resume: a larger iterations extends the run with the rows an uninterrupted run gives
    longer = _tiny(env, model=models, controller=cands, iterations=2, out=tmp_path / "run")
    whole = _tiny(env, model=models, controller=cands, iterations=2)
    cols = [c for c in whole.history if c not in TIMING]
    pd.testing.assert_frame_equal(longer.history[cols], whole.history[cols])


def test_model_candidates_are_checked_and_a_failing_fit_is_skipped(env):
    with pytest.raises(LearnError, match="non-empty mapping"):
        _tiny(env, model={})
    with pytest.raises(LearnError, match="learned alone"):
        _tiny(env, model={"a": kc.DKRC(n_lift=4)})
    with pytest.raises(LearnError, match="model 'a' must be an unfitted koopctl.KoopmanModel"):
        _tiny(env, model={"a": "poly"})
    # Polynomial(6) of 3 states has 83 features, more than the 80 transitions of iteration 0
    big = kc.KoopmanModel(kc.Polynomial(6), form="bilinear")
    res = _tiny(env, model={"big": big, "plain": kc.KoopmanModel(kc.Polynomial(2), form="bilinear")},
                iterations=0)
    assert list(res.history["model"]) == ["plain"]
    assert "big" in json.loads(res.history["build_errors"].iloc[0])
    assert list(_tiny(env, iterations=0).history["model"]) == ["model"]   # a single template


def test_the_cli_schedule_defaults_are_learn_s():
    """``koopctl learn`` and ``kc.learn`` share their schedule defaults (20 random episodes, then
    8 iterations of 5 episodes of 100 steps: 6000 transitions), read from both sources."""
    import inspect

    from koopctl.cli import build_parser

    args = build_parser().parse_args(["learn", "--env", "Pendulum-v1"])
    sig = inspect.signature(kc.learn).parameters
    for name in ("initial_episodes", "iterations", "episodes_per_iteration", "steps"):
        assert getattr(args, name) == sig[name].default, name
    assert (sig["initial_episodes"].default + sig["iterations"].default
            * sig["episodes_per_iteration"].default) * sig["steps"].default == 6000
