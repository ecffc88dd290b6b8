"""The sweep's registries: a toy controller and a toy lift added through the public registration
alone run in a sweep, and a taken name is refused."""
import numpy as np
import pandas as pd
import pytest

import koopctl as kc
from koopctl import sweep as ks


class HoldGoal(kc.controllers.Controller):
    """Toy: a proportional law on the state error, u = clip(u0 − k·C(x − x*)) with the model's u0."""

    def __init__(self, model, gain, bounds):
        self.model, self.gain = model, gain
        self.n_state, self.n_input = model.n_state_, model.n_input_
        self.lo, self.hi = bounds
        self._init_status()

    def _control(self, x):
        e = x - self.model.goal_
        u = self.model.u0_ - self.gain * np.array([e[1] + 0.1 * e[2]])
        self.last_success, self.last_status = True, "ok"
        return np.clip(u, self.lo, self.hi)


def _build_hold(model, env, horizon, Q, R, bounds, options):
    return HoldGoal(model, gain=float(Q[0, 0]), bounds=bounds)



def _toy_lift(n_lift, n_state, seed):
    return kc.Polynomial(2)


@pytest.fixture
def registered():
    ks.register_controller("toy-hold", _build_hold, horizon=False)
    ks.register_dictionary("toy-poly2", _toy_lift, lambda n_lift, n_state: 9)
    yield
    del ks.SWEEP_CONTROLLERS["toy-hold"], ks.SWEEP_DICTIONARIES["toy-poly2"]


def test_registered_controller_and_lift_run_in_a_sweep(tmp_path, registered):
    spec = ks.SweepSpec(dictionaries=["dmd", "toy-poly2"], controllers=["toy-hold", "lqr"],
                        horizons=[5, 10], n_lifts=[10], starts=["near_upright"], episodes=2,
                        steps=20, data_episodes=6, data_steps=40)
    configs = ks.expand_grid(spec, 3)
    toy = [c for c in configs if c.controller == "toy-hold"]
    assert {c.horizon for c in toy} == {None}            # horizon=False collapses the axis
    assert {c.n_lift for c in configs if c.dictionary == "toy-poly2"} == {9}
    ks.run_sweep(spec, tmp_path / "out", progress=False, figures=False)
    ep = pd.read_csv(tmp_path / "out" / "episodes.csv")
    assert set(ep["controller"]) == {"toy-hold", "lqr"}
    assert set(ep["dictionary"]) == {"dmd", "toy-poly2"}
    # the toy rows are what the toy controller does on the same data and starts, by hand
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=6, steps=40, seed=0)
    model = kc.KoopmanModel(kc.Polynomial(2)).fit(data, goal=env.goal)
    ctrl = HoldGoal(model, gain=float(np.asarray(env.Q)[0, 0]), bounds=env.bounds)
    rows = ep[(ep.controller == "toy-hold") & (ep.dictionary == "toy-poly2")].sort_values("episode")
    ref = kc.evaluate(env, ctrl, seeds=rows["episode_seed"].tolist(), start="near_upright",
                      steps=20, progress=False)
    np.testing.assert_allclose(rows["return"].to_numpy(), ref["return"].to_numpy(), rtol=0, atol=1e-9)


def test_a_taken_or_bad_name_is_refused(registered):
    with pytest.raises(ValueError, match="already registered"):
        ks.register_controller("mpc", _build_hold)
    with pytest.raises(ValueError, match="already registered"):
        ks.register_controller("toy-hold", _build_hold)
    with pytest.raises(ValueError, match="already registered"):
        ks.register_dictionary("dkrc", _toy_lift, lambda n, s: 3)
    with pytest.raises(ValueError, match="non-empty string"):
        ks.register_controller(" spaced ", _build_hold)
    with pytest.raises(TypeError, match="callable"):
        ks.register_controller("toy-2", "not a function")
    with pytest.raises(ks.SpecError, match="unknown controller"):
        ks.SweepSpec(controllers=["toy-missing"])


def test_the_cli_offers_registered_controllers(registered, tmp_path):
    from koopctl import cli

    args = cli.build_parser().parse_args(["evaluate", "--controller", "toy-hold", "--model", "m"])
    assert args.controller == "toy-hold"
    with pytest.raises(SystemExit):                       # an unknown name is still refused
        cli.build_parser().parse_args(["evaluate", "--controller", "toy-unknown"])
    # and it runs: a saved model, the toy controller, two episodes in the real env
    env = kc.make_env("Pendulum-v1")
    kc.KoopmanModel(kc.Polynomial(2)).fit(kc.collect(env, episodes=4, steps=40, seed=0),
                                          goal=env.goal).save(tmp_path / "m")
    assert cli.main(["evaluate", "--controller", "toy-hold", "--model", str(tmp_path / "m"),
                     "--episodes", "2", "--steps", "20", "--start", "near_upright",
                     "--out", str(tmp_path / "ep.csv"), "--no-progress"]) == 0
    assert len(pd.read_csv(tmp_path / "ep.csv")) == 2


def test_the_cli_trains_a_registered_lift(registered, tmp_path):
    from koopctl import cli

    args = cli.build_parser().parse_args(["train", "--dictionary", "toy-poly2", "--out", "m"])
    assert args.dictionary == "toy-poly2"
    for builtin in ("dmd", "edmd-poly", "edmd-rbf", "dkrc"):   # the built-ins stay offered
        assert cli.build_parser().parse_args(["train", "--dictionary", builtin, "--out", "m"])
    with pytest.raises(SystemExit):                       # an unknown name is still refused
        cli.build_parser().parse_args(["train", "--dictionary", "toy-unknown", "--out", "m"])
    # and it trains: the saved model is the toy lift fitted by hand on the same data
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=4, steps=40, seed=0)
    data.save(tmp_path / "d.npz")
    assert cli.main(["train", "--dictionary", "toy-poly2", "--data", str(tmp_path / "d.npz"),
                     "--out", str(tmp_path / "m")]) == 0
    saved = kc.load(tmp_path / "m")
    by_hand = kc.KoopmanModel(kc.Polynomial(2)).fit(data, goal=env.goal)
    assert saved.n_lift_ == by_hand.n_lift_ == 9
    np.testing.assert_allclose(saved.A_, by_hand.A_, rtol=0, atol=1e-12)
    np.testing.assert_allclose(saved.B_, by_hand.B_, rtol=0, atol=1e-12)
