"""KoopmanModel: exact recovery, prediction, eigen-analysis, CasADi, persistence, bad input."""
import json

import numpy as np
import pytest

import koopctl as kc
from conftest import linear_dataset

MODELS = {
    "dmd": lambda: kc.Identity(),
    "poly": lambda: kc.Polynomial(2),
    "poly_std": lambda: kc.Polynomial(2, standardize=True),
    "rbf": lambda: kc.RBF(n_centers=20, random_state=0),
}


def test_dmd_recovers_known_system_exactly(lin2):
    A, B, data = lin2
    m = kc.KoopmanModel(kc.Identity()).fit(data, goal=[0.0, 0.0])
    np.testing.assert_allclose(m.A_, A, atol=1e-12)
    np.testing.assert_allclose(m.B_, B, atol=1e-12)
    np.testing.assert_allclose(m.u0_, 0.0, atol=1e-12)
    np.testing.assert_allclose(m.C_, np.eye(2), atol=1e-12)
    assert m.controllability_rank() == 2


def test_dmd_recovers_shifted_goal_and_holding_input():
    A = np.array([[0.95, 0.1], [-0.1, 0.9]])
    B = np.array([[0.2], [1.0]])
    goal, u0 = np.array([1.0, -2.0]), np.array([0.7])
    data = linear_dataset(A, B, u0=u0, x_shift=goal)
    m = kc.KoopmanModel(kc.Identity()).fit(data, goal=goal)
    np.testing.assert_allclose(m.u0_, u0, atol=1e-10)
    np.testing.assert_allclose(m.A_, A, atol=1e-10)
    np.testing.assert_allclose(m.step(goal, u0), goal, atol=1e-10)


def test_predict_equals_manual_rollout(lin2):
    A, B, data = lin2
    m = kc.KoopmanModel(kc.RBF(n_centers=10)).fit(data, goal=[0.0, 0.0])
    U = np.random.default_rng(1).normal(size=(6, 1))
    x0 = np.array([0.3, -0.4])
    z = m.lift(x0)
    expect = [x0]
    for u in U:
        z = m.A_ @ z + m.B_ @ (u - m.u0_)
        expect.append(m.goal_ + m.C_ @ z)
    np.testing.assert_allclose(m.predict(x0, U), np.array(expect), atol=1e-12)
    # with the state in the lift the read-out is exact: C = [I, 0]
    np.testing.assert_allclose(m.C_[:, :2], np.eye(2), atol=1e-9)
    np.testing.assert_allclose(m.C_[:, 2:], 0.0, atol=1e-9)
    # and the true linear system is predicted exactly
    xs = [x0]
    for u in U:
        xs.append(A @ xs[-1] + B @ u)
    np.testing.assert_allclose(m.predict(x0, U), np.array(xs), atol=1e-8)


def test_constrained_readout_holds(pendulum_data):
    env, (train, _, _) = pendulum_data
    m = kc.KoopmanModel(kc.RBF(n_centers=30, include_state=False)).fit(train, goal=env.goal)
    C_aug = m.fit_info_["C_aug"]
    phi_goal = np.append(m.psi_goal_, 1.0)
    assert abs(C_aug @ phi_goal).max() < 1e-10 * max(1.0, abs(C_aug).max())
    np.testing.assert_allclose(m.output(m.lift(env.goal)), env.goal, atol=1e-12)


def test_eigenfunctions_of_linear_system(lin2):
    A, B, data = lin2
    m = kc.KoopmanModel(kc.Identity()).fit(data, goal=[0.0, 0.0])
    lam, V, W = m.eigen()
    np.testing.assert_allclose(np.sort_complex(lam), np.sort_complex(np.linalg.eigvals(A)), atol=1e-12)
    np.testing.assert_allclose(A @ V, V * lam, atol=1e-12)
    np.testing.assert_allclose(W.conj().T @ A, lam[:, None] * W.conj().T, atol=1e-12)
    X = np.random.default_rng(0).normal(size=(8, 2))
    phi, phi_next = m.eigenfunctions(X), m.eigenfunctions(X @ A.T)
    np.testing.assert_allclose(phi_next, phi * lam, atol=1e-12)


@pytest.mark.parametrize("name", sorted(MODELS))
def test_casadi_functions_equal_numpy(name, lin2):
    _, _, data = lin2
    m = kc.KoopmanModel(MODELS[name]()).fit(data, goal=[0.1, 0.0])
    f = m.to_casadi()
    rng = np.random.default_rng(2)
    X, U = rng.normal(size=(7, 2)), rng.normal(size=(7, 1))
    np.testing.assert_allclose(np.array(f["lift"].map(7)(X.T)).T, m.lift(X), atol=1e-10)
    np.testing.assert_allclose(np.array(f["step"].map(7)(X.T, U.T)).T, m.step(X, U), atol=1e-10)
    Z = m.lift(X)
    np.testing.assert_allclose(np.array(f["step_lifted"].map(7)(Z.T, U.T)).T, m.step_lifted(Z, U), atol=1e-10)
    np.testing.assert_allclose(np.array(f["output"].map(7)(Z.T)).T, m.output(Z), atol=1e-12)
    assert f["step"].name_in() == ["x", "u"] and f["step"].name_out() == ["x_next"]


@pytest.mark.parametrize("name", sorted(MODELS))
def test_save_load_bit_for_bit(name, lin2, tmp_path):
    _, _, data = lin2
    m = kc.KoopmanModel(MODELS[name]()).fit(data, goal=[0.1, 0.0])
    m.save(tmp_path / "m")
    m2 = kc.load(tmp_path / "m")
    U = np.linspace(-1, 1, 9)[:, None]
    np.testing.assert_array_equal(m2.predict([0.2, 0.1], U), m.predict([0.2, 0.1], U))
    np.testing.assert_array_equal(m2.A_, m.A_)
    meta = json.loads((tmp_path / "m" / "model.json").read_text())
    assert meta["versions"]["koopctl"] == kc.__version__ and meta["n_lift"] == m.n_lift_
    m.save(tmp_path / "m")  # overwriting a model folder works
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]


def test_load_refuses_other_format_version(lin2, tmp_path):
    _, _, data = lin2
    kc.KoopmanModel(kc.Identity()).fit(data, goal=[0.0, 0.0]).save(tmp_path / "m")
    p = tmp_path / "m" / "model.json"
    meta = json.loads(p.read_text())
    meta["format_version"] = 999
    meta["versions"]["koopctl"] = "9.9.9"
    p.write_text(json.dumps(meta))
    with pytest.raises(kc.ModelVersionError, match="koopctl 9.9.9 in model format 999"):
        kc.load(tmp_path / "m")
    with pytest.raises(FileNotFoundError, match="no koopctl model"):
        kc.load(tmp_path / "nowhere")


def test_bad_input(lin2):
    _, _, data = lin2
    with pytest.raises(kc.ShapeError, match=r"goal: expected \(2,\)"):
        kc.KoopmanModel(kc.Identity()).fit(data, goal=[0.0, 0.0, 0.0])
    with pytest.raises(kc.ShapeError, match="too few samples"):
        kc.KoopmanModel(kc.Polynomial(8)).fit(data.head(30), goal=[0.0, 0.0])
    with pytest.raises(kc.NotFittedError):
        kc.KoopmanModel(kc.Identity()).predict([0, 0], [[0.0]])
    m = kc.KoopmanModel(kc.Identity()).fit(data, goal=[0.0, 0.0])
    with pytest.raises(kc.ShapeError):
        m.predict([0.0, 0.0], np.zeros((3, 2)))
    with pytest.raises(ValueError, match="NaN"):
        m.lift([np.nan, 0.0])
    with pytest.raises(TypeError, match="Dataset"):
        kc.KoopmanModel(kc.Identity()).fit(np.zeros((3, 2)), goal=[0, 0])


def _rmse_at(model, data, horizon):
    errs, pers = [], []
    for x, u in zip(data.states, data.inputs):
        for t0 in range(0, u.shape[0] - horizon, 10):
            pred = model.predict(x[t0], u[t0: t0 + horizon])[-1]
            errs.append(pred - x[t0 + horizon])
            pers.append(x[t0] - x[t0 + horizon])
    return np.sqrt(np.mean(np.square(errs))), np.sqrt(np.mean(np.square(pers)))


def test_pendulum_edmd_beats_persistence(pendulum_data):
    env, (train, _, test) = pendulum_data
    m = kc.KoopmanModel(kc.RBF(n_centers=60, random_state=0)).fit(train, goal=env.goal)
    for h in (1, 10):
        err, persistence = _rmse_at(m, test, h)
        assert err < 0.5 * persistence, (h, err, persistence)


def test_saved_folder_is_not_private(lin2, tmp_path):
    _, _, data = lin2
    p = kc.KoopmanModel(kc.Identity()).fit(data, goal=[0.0, 0.0]).save(tmp_path / "m")
    assert p.stat().st_mode & 0o777 == 0o755


def test_goal_weighted_fit_recovers_the_local_system(tmp_path):
    # x+ = a x + b u with (a, b) = (0.9, 1.0) for |x| < 1 and (0.97, -1.0) outside: the plain fit
    # averages the two, the goal-weighted fit returns the system around the goal x* = 0
    rng = np.random.default_rng(3)
    trajs_x, trajs_u = [], []
    for _ in range(40):
        x = rng.uniform(-3, 3, size=1)
        xs, us = [x], []
        for _ in range(8):
            u = rng.uniform(-0.3, 0.3, size=1)
            a, b = (0.9, 1.0) if abs(x[0]) < 1 else (0.97, -1.0)
            x = a * x + b * u
            xs.append(x)
            us.append(u)
        trajs_x.append(np.array(xs))
        trajs_u.append(np.array(us))
    data = kc.Dataset.from_trajectories(trajs_x, trajs_u)
    plain = kc.KoopmanModel(kc.Identity(), u0=np.zeros(1)).fit(data, goal=np.zeros(1))
    local = kc.KoopmanModel(kc.Identity(), u0=np.zeros(1), goal_width=0.1, weight_floor=0.0).fit(
        data, goal=np.zeros(1))
    assert abs(plain.B_[0, 0] - 1.0) > 0.3
    np.testing.assert_allclose([local.A_[0, 0], local.B_[0, 0]], [0.9, 1.0], atol=1e-3)
    assert local.fit_info_["effective_samples"] < data.n_transitions
    back = kc.load(local.save(tmp_path / "m"))
    assert back.goal_width == 0.1 and back.weight_floor == 0.0
    np.testing.assert_array_equal(back.B_, local.B_)


def test_standardised_lift_recovers_a_known_linear_system_exactly(lin2):
    """Polynomial(1) of the standardised state, s = (x − μ)/σ, is the state in other units: the
    model is D⁻¹ A D, D⁻¹ B with D = diag(σ), read out by C = D (closed form)."""
    A, B, data = lin2
    m = kc.KoopmanModel(kc.Polynomial(1, include_state=False, standardize=True)).fit(
        data, goal=[0.0, 0.0])
    X = np.vstack(data.states)
    D = np.diag(X.std(axis=0))
    np.testing.assert_allclose(m.dictionary_.scale_, np.diag(D), rtol=1e-14)
    Di = np.linalg.inv(D)
    np.testing.assert_allclose(m.A_, Di @ A @ D, atol=1e-12)
    np.testing.assert_allclose(m.B_, Di @ B, atol=1e-12)
    np.testing.assert_allclose(m.C_, D, atol=1e-12)
    U = np.linspace(-1, 1, 6)[:, None]
    x0 = np.array([0.4, -0.3])
    xs = [x0]
    for u in U:
        xs.append(A @ xs[-1] + B @ u)
    np.testing.assert_allclose(m.predict(x0, U), np.array(xs), atol=1e-12)
    # and the raw Identity (DMD) lift still contains the state exactly
    dmd = kc.KoopmanModel(kc.Identity()).fit(data, goal=[0.0, 0.0])
    np.testing.assert_array_equal(dmd.lift(X[:5]), X[:5])


def test_standardised_polynomial_round_trip_and_an_old_folder_loads_raw(lin2, tmp_path):
    _, _, data = lin2
    m = kc.KoopmanModel(kc.Polynomial(2, standardize=True)).fit(data, goal=[0.1, 0.0])
    m.save(tmp_path / "std")
    m2 = kc.load(tmp_path / "std")
    np.testing.assert_array_equal(m2.dictionary_.shift_, m.dictionary_.shift_)
    np.testing.assert_array_equal(m2.dictionary_.scale_, m.dictionary_.scale_)
    X = np.vstack(data.states)[:20]
    np.testing.assert_array_equal(m2.lift(X), m.lift(X))
    # a folder written before standardisation existed: no standardize/std_floor parameter and no
    # shift/scale arrays; it must load as the raw lift it was, bit for bit
    raw = kc.KoopmanModel(kc.Polynomial(2, standardize=False)).fit(data, goal=[0.1, 0.0])
    raw.save(tmp_path / "old")
    p = tmp_path / "old" / "model.json"
    meta = json.loads(p.read_text())
    for key in ("standardize", "std_floor"):
        del meta["dictionary"]["params"][key]
    p.write_text(json.dumps(meta))
    old = kc.load(tmp_path / "old")
    assert old.dictionary_.standardize is False
    U = np.linspace(-1, 1, 9)[:, None]
    np.testing.assert_array_equal(old.predict([0.2, 0.1], U), raw.predict([0.2, 0.1], U))
    np.testing.assert_array_equal(old.lift(X), raw.lift(X))
    # the standardised and the raw lift span the same functions: same one-step predictions
    np.testing.assert_allclose(m.step(X, np.zeros((20, 1))), raw.step(X, np.zeros((20, 1))),
                               atol=1e-9)


def test_a_dataset_too_small_for_the_lift_names_the_remedy(lin2):
    _, _, data = lin2
    small = data.head(30)  # 31 distinct states, 30 transitions
    for form, regressors in (("linear", 30 + 1), ("bilinear", 2 * 30 + 1)):
        with pytest.raises(kc.ShapeError, match=(
                rf"30 transitions for a {form} model with N=30 .* {regressors} regressors "
                rf".*Collect more transitions.*smaller dictionary")):
            kc.KoopmanModel(kc.RBF(n_centers=28), form=form).fit(small, goal=[0.0, 0.0])
    from koopctl.forms import make_form
    from koopctl.regression import fit_form
    with pytest.raises(kc.ShapeError, match=r"3 transitions .* \(need at least 4 transitions\)"):
        fit_form(make_form("linear", 2, 1), np.zeros((3, 2)), np.zeros((3, 1)), np.zeros((3, 2)))


def test_source_commit_is_the_checkout_s_head():
    import subprocess
    from pathlib import Path

    root = Path(kc.__file__).resolve().parent
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        assert kc.io.source_commit() is None  # an installed copy outside git
    else:
        assert kc.io.source_commit() == head.stdout.strip() and len(head.stdout.strip()) == 40
