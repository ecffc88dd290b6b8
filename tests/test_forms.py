"""Model forms: one CasADi definition of the lifted step; numpy, Jacobians and fits derive from it."""
import json

import numpy as np
import pytest

import koopctl as kc
from koopctl.forms import FORM_REGISTRY, BilinearForm, LinearForm, make_form
from koopctl.regression import fit_form

# every form koopctl ships (a test module's own toy form, registered when that module is
# imported, e.g. tests/test_extending.py's, is tested there: this file's formula knows A, B, H)
FORMS = sorted(n for n, c in FORM_REGISTRY.items() if c.__module__.startswith("koopctl."))


def _random_params(form, rng):
    return {name: 0.3 * rng.standard_normal(shape) for name, shape in form.param_layout()}


def bilinear_dataset(A, B, H, n_traj=8, T=30, seed=0):
    """Noise-free trajectories of x⁺ = A x + B u + Σᵢ uᵢ Hᵢ x (goal 0, u0 0)."""
    rng = np.random.default_rng(seed)
    n, m = B.shape
    S, U = [], []
    for _ in range(n_traj):
        x = rng.normal(size=n)
        xs, us = [x], 0.5 * rng.normal(size=(T, m))
        for u in us:
            x = A @ x + B @ u + sum(u[i] * H[i] @ x for i in range(m))
            xs.append(x)
        S.append(np.array(xs))
        U.append(us)
    return kc.Dataset.from_trajectories(S, U)


@pytest.mark.parametrize("name", FORMS)
def test_casadi_step_equals_an_independent_numpy_formula(name):
    rng = np.random.default_rng(0)
    form = make_form(name, 5, 2)
    P = _random_params(form, rng)
    form.set_params(P)
    Z, V = rng.standard_normal((7, 5)), rng.standard_normal((7, 2))
    expect = Z @ P["A"].T + V @ P["B"].T
    if "H" in P:
        expect = expect + np.einsum("ki,inj,kj->kn", V, P["H"], Z)
    np.testing.assert_allclose(form.step(Z, V), expect, atol=1e-12)
    # the regression side: rows of regressors times the stacked parameters
    np.testing.assert_allclose(form.regressors(Z, V) @ form.stack(), expect, atol=1e-12)
    # split inverts stack exactly
    back = form.split(form.stack())
    assert sorted(back) == sorted(P) and all(np.array_equal(back[k], P[k]) for k in P)
    # rollout is repeated steps
    z, zs = Z[0], []
    for v in V:
        z = form.step(z[None], v[None])[0]
        zs.append(z)
    np.testing.assert_allclose(form.rollout(Z[0], V), np.array(zs), atol=1e-12)


@pytest.mark.parametrize("name", FORMS)
def test_jacobians_match_finite_differences(name):
    rng = np.random.default_rng(1)
    form = make_form(name, 4, 2).set_params(_random_params(make_form(name, 4, 2), rng))
    z, v = rng.standard_normal(4), rng.standard_normal(2)
    Jz, Jv = form.linearise(z[None], v[None])
    h = 1e-6
    fd_z = np.array([(form.step((z + h * e)[None], v[None]) - form.step((z - h * e)[None], v[None]))[0]
                     / (2 * h) for e in np.eye(4)]).T
    fd_v = np.array([(form.step(z[None], (v + h * e)[None]) - form.step(z[None], (v - h * e)[None]))[0]
                     / (2 * h) for e in np.eye(2)]).T
    np.testing.assert_allclose(Jz[0], fd_z, atol=1e-8)
    np.testing.assert_allclose(Jv[0], fd_v, atol=1e-8)
    A, B = form.equilibrium_linearisation()
    np.testing.assert_array_equal(A, form.params_["A"])
    np.testing.assert_array_equal(B, form.params_["B"])


def test_bilinear_input_matrix_closed_form():
    rng = np.random.default_rng(2)
    form = BilinearForm(3, 2)
    P = _random_params(form, rng)
    form.set_params(P)
    z, v = rng.standard_normal(3), rng.standard_normal(2)
    Jz, Jv = form.linearise(z[None], v[None])
    np.testing.assert_allclose(Jv[0], P["B"] + np.stack([P["H"][i] @ z for i in range(2)], axis=1),
                               atol=1e-13)
    np.testing.assert_allclose(Jz[0], P["A"] + v[0] * P["H"][0] + v[1] * P["H"][1], atol=1e-13)
    assert not form.is_linear and LinearForm(3, 2).is_linear


def test_bilinear_model_recovers_a_known_bilinear_system_exactly():
    A = np.array([[0.9, 0.1], [-0.2, 0.8]])
    B = np.array([[0.0], [0.5]])
    H = np.array([[[0.0, 0.2], [-0.3, 0.1]]])
    data = bilinear_dataset(A, B, H)
    # (u0 fixed: the local affine estimate is not exactly 0 for a bilinear system)
    m = kc.KoopmanModel(kc.Identity(), form="bilinear", u0=[0.0]).fit(data, goal=[0.0, 0.0])
    np.testing.assert_allclose(m.A_, A, atol=1e-12)
    np.testing.assert_allclose(m.B_, B, atol=1e-12)
    np.testing.assert_allclose(m.H_, H, atol=1e-12)
    x0, U = np.array([0.4, -0.3]), np.array([[0.5], [-1.0], [0.2]])
    xs = [x0]
    for u in U:
        xs.append(A @ xs[-1] + B @ u + u[0] * H[0] @ xs[-1])
    np.testing.assert_allclose(m.predict(x0, U), np.array(xs), atol=1e-12)
    # the linear form of the same data cannot: its one-step residual stays
    lin = kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(data, goal=[0.0, 0.0])
    assert lin.fit_info_["residual_rms_state"] > 1e-3 > 1e-10 > m.fit_info_["residual_rms_state"]
    assert lin.H_ is None and lin.form == "linear"


def test_linear_form_fit_is_fit_linear():
    rng = np.random.default_rng(3)
    Z, V, Zn = rng.standard_normal((50, 4)), rng.standard_normal((50, 1)), rng.standard_normal((50, 4))
    w = rng.uniform(0.1, 2.0, 50)
    P = fit_form(LinearForm(4, 1), Z, V, Zn, ridge=0.1, weights=w)
    A, B = kc.regression.fit_linear(Z, V, Zn, ridge=0.1, weights=w)
    np.testing.assert_array_equal(P["A"], A)
    np.testing.assert_array_equal(P["B"], B)
    # the same minimiser written out: ridge normal equations with √w-scaled rows
    G = np.hstack([Z, V]) * np.sqrt(w / w.mean())[:, None]
    Wref = np.linalg.solve(G.T @ G + 0.1 * np.eye(5), G.T @ (Zn * np.sqrt(w / w.mean())[:, None]))
    np.testing.assert_allclose(np.hstack([A, B]), Wref.T, atol=1e-12)


def test_rank_tolerance_drops_a_rounding_direction():
    """Two columns equal up to float32 rounding: the cutoff keeps the fit finite and small."""
    rng = np.random.default_rng(4)
    Z = rng.standard_normal((400, 3))
    Z[:, 2] = -Z[:, 1] + np.float32(1e-8) * rng.standard_normal(400)  # an identity up to noise
    V = rng.standard_normal((400, 1))
    Zn = Z @ np.diag([0.9, 0.5, 0.5]) + 0.01 * rng.standard_normal((400, 3))
    kept = fit_form(LinearForm(3, 1), Z, V, Zn, rcond=None)
    cut = fit_form(LinearForm(3, 1), Z, V, Zn)
    assert np.abs(kept["A"]).max() > 1e3  # the pseudo-inverse fits the noise direction
    assert np.abs(cut["A"]).max() < 2.0
    # and predicts the data as well
    r_cut = Zn - Z @ cut["A"].T - V @ cut["B"].T
    assert np.sqrt(np.mean(r_cut**2)) < 0.02


def test_polynomial_lift_of_the_pendulum_stays_bounded_off_the_circle(pendulum_data):
    """cos² + sin² = 1 makes the Polynomial(2) regressors singular; the fit must not blow up."""
    env, (train, _, _) = pendulum_data
    m = kc.KoopmanModel(kc.Polynomial(2)).fit(train, goal=env.goal)
    assert np.abs(m.A_).max() < 10
    x = np.array([-0.99, 0.05, 0.3])  # 1 % off the unit circle
    xn = m.step(x, [0.5])
    assert np.all(np.abs(xn[:2]) < 1.5) and abs(xn[2]) < 8.5


def test_fit_leaves_the_given_dictionary_alone(lin2):
    _, _, data = lin2
    rbf = kc.RBF(n_centers=8, random_state=0)
    first = kc.KoopmanModel(rbf, form="bilinear").fit(data, goal=[0.0, 0.0])
    z_goal = first.lift([0.0, 0.0]).copy()
    shifted = kc.Dataset.from_trajectories([s + 5.0 for s in data.states], data.inputs)
    kc.KoopmanModel(rbf).fit(shifted, goal=[5.0, 5.0])
    np.testing.assert_array_equal(first.lift([0.0, 0.0]), z_goal)
    assert not rbf.is_fitted and first.dictionary is rbf and first.dictionary_ is not rbf


def test_bilinear_save_load_roundtrip(tmp_path, pendulum_data):
    env, (train, _, test) = pendulum_data
    m = kc.KoopmanModel(kc.RBF(n_centers=10, random_state=0), form="bilinear").fit(train, goal=env.goal)
    back = kc.load(m.save(tmp_path / "bil"))
    assert back.form == "bilinear" and back.H_.shape == (1, 13, 13)
    for k in ("A_", "B_", "H_", "C_", "u0_"):
        np.testing.assert_array_equal(getattr(back, k), getattr(m, k))
    U = np.random.default_rng(0).uniform(-2, 2, (12, 1))
    np.testing.assert_array_equal(back.predict(test.states[0][0], U), m.predict(test.states[0][0], U))
    meta = json.loads((tmp_path / "bil" / "model.json").read_text())
    assert meta["format_version"] == 2 and meta["form"] == "bilinear"


def test_format_1_models_still_load():
    m = kc.load("models/pendulum_dkrc")
    assert m.meta_["format_version_saved"] == 1 and m.form == "linear" and m.H_ is None
    assert m.A_.shape == (24, 24)


def test_bad_forms_are_refused(tmp_path, lin2):
    _, _, data = lin2
    with pytest.raises(ValueError, match="unknown model form 'trilinear'.*bilinear, linear"):
        kc.KoopmanModel(kc.Identity(), form="trilinear").fit(data, goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="unknown model form"):
        kc.DKRC(form="quadratic").fit(data, goal=[0.0, 0.0])
    form = BilinearForm(2, 1)
    with pytest.raises(kc.ShapeError, match=r"H expected \(1, 2, 2\), found \(1, 3, 3\)"):
        form.set_params({"A": np.eye(2), "B": np.ones((2, 1)), "H": np.zeros((1, 3, 3))})
    with pytest.raises(kc.ShapeError, match="missing \\['H'\\]"):
        form.set_params({"A": np.eye(2), "B": np.ones((2, 1))})
    with pytest.raises(ValueError, match="NaN"):
        form.set_params({"A": np.eye(2), "B": np.ones((2, 1)), "H": np.full((1, 2, 2), np.nan)})
    # a saved model whose H has the wrong shape
    m = kc.KoopmanModel(kc.Identity(), form="bilinear").fit(data, goal=[0.0, 0.0])
    path = m.save(tmp_path / "m")
    arrays = dict(np.load(path / "arrays.npz"))
    arrays["form/H"] = np.zeros((1, 3, 3))
    np.savez(path / "arrays.npz", **arrays)
    with pytest.raises(ValueError, match=r"H expected \(1, 2, 2\)"):
        kc.load(path)


@pytest.mark.parametrize("name", FORMS)
def test_a_form_without_features_or_inputs_names_the_remedy(name):
    with pytest.raises(ValueError, match="at least one function.*check the dictionary"):
        make_form(name, 0, 1)
    with pytest.raises(ValueError, match="at least one input.*Box action space"):
        make_form(name, 3, 0)
