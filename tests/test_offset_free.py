"""Offset-free control: evaluate(obs_noise=...) and offset_free=True on the MPCs."""
import numpy as np
import pytest

import koopctl as kc

gym = pytest.importorskip("gymnasium")


@pytest.fixture(scope="module")
def pendulum():
    return kc.make_env("Pendulum-v1")


class _Recorder:
    """A plain proportional controller that remembers what it was called with."""

    def __init__(self):
        self.seen = []

    def reset(self):
        self.seen.append([])

    def __call__(self, x):
        self.seen[-1].append(np.array(x))
        return np.array([-2.0 * x[1] - 0.5 * x[2]])


def test_evaluate_obs_noise_is_seeded_and_only_the_controller_sees_it(pendulum):
    sd = np.array([0.01, 0.02, 0.05])
    runs = []
    for _ in range(2):
        ctrl = _Recorder()
        df, tr = kc.evaluate(pendulum, ctrl, seeds=[3, 4], steps=150, progress=False,
                             return_trajectories=True, obs_noise=sd, obs_seed=7)
        runs.append((ctrl, df, tr))
    (c1, d1, t1), (c2, d2, t2) = runs
    np.testing.assert_array_equal(t1[0]["observations"], t2[0]["observations"])  # reproducible
    assert d1["return"].tolist() == d2["return"].tolist()
    for ctrl, tr in ((c1, t1),):
        for ep, traj in zip(ctrl.seen, tr):
            obs = np.array(ep)
            np.testing.assert_array_equal(obs, traj["observations"])  # what the controller saw
            noise = obs - traj["states"][:-1]
            # the noise is the observation minus the env's own state, of the asked-for size
            np.testing.assert_allclose(noise.std(axis=0), sd, rtol=0.25)
            assert np.abs(noise.mean(axis=0)).max() < 3 * sd.max() / np.sqrt(len(obs))
    # each episode has its own noise; another obs_seed gives other noise
    assert not np.allclose(t1[0]["observations"] - t1[0]["states"][:-1],
                           t1[1]["observations"] - t1[1]["states"][:-1])
    _, t3 = kc.evaluate(pendulum, _Recorder(), seeds=[3], steps=150, progress=False,
                        return_trajectories=True, obs_noise=sd, obs_seed=8)
    assert not np.allclose(t3[0]["observations"], t1[0]["observations"])
    # the env's return is computed on the true state: recompute it by hand
    th = np.arctan2(t1[0]["states"][:-1, 1], t1[0]["states"][:-1, 0])
    thd, u = t1[0]["states"][:-1, 2], t1[0]["inputs"][:, 0]
    ref = -(th ** 2 + 0.1 * thd ** 2 + 0.001 * u ** 2).sum()
    assert d1["return"].iloc[0] == pytest.approx(ref, rel=1e-5)


def test_evaluate_without_noise_is_unchanged(pendulum):
    a = kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=60, progress=False)
    b = kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=60, progress=False, obs_noise=0.0)
    assert a.drop(columns=["median_solve_ms", "max_solve_ms"]).equals(
        b.drop(columns=["median_solve_ms", "max_solve_ms"]))


def test_evaluate_obs_noise_bad_input(pendulum):
    with pytest.raises(kc.ShapeError, match="obs_noise"):
        kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=5, progress=False, obs_noise=[0.1, 0.1])
    with pytest.raises(ValueError, match="obs_noise must be >= 0"):
        kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=5, progress=False, obs_noise=-0.1)
    with pytest.raises(ValueError, match="NaN"):
        kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=5, progress=False, obs_noise=np.nan)
