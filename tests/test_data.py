"""Dataset: construction checks, split by trajectory, npz and pandas."""
import numpy as np
import pytest

import koopctl as kc


def make(k=10, T=7, seed=0):
    rng = np.random.default_rng(seed)
    return kc.Dataset.from_trajectories([rng.normal(size=(T + 1, 3)) for _ in range(k)],
                                        [rng.normal(size=(T, 1)) for _ in range(k)],
                                        meta={"note": "test"})


def test_split_by_trajectory_and_reproducible():
    d = make(20)
    tr, va, te = d.split((0.7, 0.15, 0.15), seed=0)
    assert (tr.n_trajectories, va.n_trajectories, te.n_trajectories) == (14, 3, 3)
    ids = np.concatenate([tr.episode_ids, va.episode_ids, te.episode_ids])
    assert sorted(ids) == list(range(20))
    tr2, _, _ = d.split((0.7, 0.15, 0.15), seed=0)
    np.testing.assert_array_equal(tr.episode_ids, tr2.episode_ids)
    for i, e in enumerate(tr.episode_ids):
        np.testing.assert_array_equal(tr.states[i], d.states[e])
    with pytest.raises(ValueError, match="sum to 1"):
        d.split((0.5, 0.2))
    with pytest.raises(ValueError, match="cannot split"):
        make(2).split((0.7, 0.15, 0.15))


def test_snapshots_pair_consecutive_states():
    d = make(3, T=4)
    X, U, Y = d.snapshots()
    assert X.shape == (12, 3) and U.shape == (12, 1)
    np.testing.assert_array_equal(X[4], d.states[1][0])
    np.testing.assert_array_equal(Y[3], d.states[0][4])


def test_npz_round_trip_and_dataframe(tmp_path):
    d = make(4)
    p = d.save(tmp_path / "d.npz")
    e = kc.Dataset.load(p)
    assert e.meta == d.meta
    for a, b in zip(d.states + d.inputs, e.states + e.inputs):
        np.testing.assert_array_equal(a, b)
    df = d.to_dataframe()
    assert len(df) == d.n_transitions
    assert list(df.columns) == ["episode", "t", "x0", "x1", "x2", "u0", "next_x0", "next_x1", "next_x2"]
    np.testing.assert_array_equal(df[["next_x0", "next_x1", "next_x2"]].to_numpy()[:7], d.states[0][1:])


def test_bad_trajectories_raise():
    with pytest.raises(kc.ShapeError, match="one row more"):
        kc.Dataset.from_trajectories([np.zeros((5, 2))], [np.zeros((5, 1))])
    with pytest.raises(kc.ShapeError, match=r"expected \(n, 2\)"):
        kc.Dataset.from_trajectories([np.zeros((5, 2)), np.zeros((5, 3))], [np.zeros((4, 1))] * 2)
    x = np.zeros((5, 2))
    x[1, 1] = np.inf
    with pytest.raises(ValueError, match="inf"):
        kc.Dataset.from_trajectories([x], [np.zeros((4, 1))])
    with pytest.raises(kc.ShapeError, match="at least one"):
        kc.Dataset.from_trajectories([], [])
