"""The dictionary contract, for every dictionary: numpy = CasADi, errors, persistence."""
import casadi as ca
import numpy as np
import pytest
from scipy.spatial.distance import cdist

import koopctl as kc
from koopctl.dictionaries import dictionary_from_config

DICTIONARIES = {
    "identity": lambda: kc.Identity(),
    "poly2": lambda: kc.Polynomial(2),
    "poly2_std": lambda: kc.Polynomial(2, standardize=True),
    "poly3_std_nostate": lambda: kc.Polynomial(3, include_state=False, standardize=True),
    "poly3_nostate": lambda: kc.Polynomial(3, include_state=False),
    "rbf_tps": lambda: kc.RBF(n_centers=15, random_state=1),
    "rbf_gauss": lambda: kc.RBF(n_centers=15, kernel="gaussian", random_state=2),
    "rbf_gauss_w": lambda: kc.RBF(n_centers=10, kernel="gaussian", width=0.7, include_state=False),
    "rbf_raw": lambda: kc.RBF(n_centers=12, random_state=3, standardize=False),
}


@pytest.fixture
def X():
    return np.random.default_rng(3).normal(size=(200, 3)) * [1.0, 2.0, 5.0]


@pytest.fixture(params=sorted(DICTIONARIES))
def fitted(request, X):
    return DICTIONARIES[request.param]().fit(X)


def test_numpy_equals_casadi(fitted):
    P = np.random.default_rng(4).normal(size=(25, 3)) * 3
    f = fitted.casadi_function()
    sym = np.array(f.map(P.shape[0])(P.T)).T
    num = fitted.transform(P)
    assert num.shape == (25, fitted.n_lift_)
    np.testing.assert_allclose(sym, num, rtol=1e-12, atol=1e-10)


def test_contains_state_first(fitted, X):
    if fitted.include_state:
        np.testing.assert_array_equal(fitted.transform(X[:5])[:, :3], X[:5])


def test_not_fitted_raises():
    for make in DICTIONARIES.values():
        with pytest.raises(kc.NotFittedError, match="not fitted"):
            make().transform(np.zeros((2, 3)))


def test_wrong_width_and_nan_raise(fitted):
    with pytest.raises(kc.ShapeError, match=r"expected \(n, 3\), found \(4, 2\)"):
        fitted.transform(np.zeros((4, 2)))
    bad = np.zeros((4, 3))
    bad[2, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        fitted.transform(bad)
    with pytest.raises(kc.ShapeError):
        fitted.casadi(ca.SX.sym("x", 2))


def test_config_round_trip_bit_for_bit(fitted, X):
    clone = dictionary_from_config(fitted.get_config(), fitted.get_arrays())
    np.testing.assert_array_equal(clone.transform(X), fitted.transform(X))


def test_polynomial_closed_form():
    X = np.random.default_rng(0).normal(size=(30, 2))
    a, b = X[:, 0], X[:, 1]
    expect = np.column_stack([a, b, a * a, a * b, b * b, a**3, a * a * b, a * b * b, b**3])
    np.testing.assert_allclose(kc.Polynomial(3, standardize=False).fit(X).transform(X), expect,
                               rtol=1e-14)


def test_standardised_polynomial_closed_form():
    """Monomials of s = (x − mean) / std after the raw state; the floor for an entry that
    hardly varies (cos θ of a pole that stayed near the top)."""
    rng = np.random.default_rng(5)
    X = np.column_stack([rng.normal(3.0, 0.5, 40), 1.0 + 1e-6 * rng.normal(size=40)])
    d = kc.Polynomial(2, standardize=True).fit(X)
    mu, sd = X.mean(axis=0), X.std(axis=0)
    floor = kc.dictionaries.base.STD_FLOOR * np.sqrt((X**2).mean(axis=0))
    np.testing.assert_allclose(d.scale_, [sd[0], floor[1]], rtol=1e-14)  # entry 2: floored
    assert floor[1] > 1e3 * sd[1]
    s = (X - mu) / d.scale_
    a, b = s[:, 0], s[:, 1]
    np.testing.assert_allclose(d.transform(X), np.column_stack([X, a * a, a * b, b * b]),
                               rtol=1e-13, atol=1e-15)
    np.testing.assert_allclose(d.shift_, mu, rtol=1e-15)
    # an entry that is zero on every sample keeps scale 1; raw has zero shift and unit scale
    Z = np.column_stack([X[:, 0], np.zeros(40)])
    np.testing.assert_array_equal(kc.Polynomial(2, standardize=True).fit(Z).scale_[1], 1.0)
    raw = kc.Polynomial(2, standardize=False).fit(X)
    np.testing.assert_array_equal(raw.shift_, 0.0)
    np.testing.assert_array_equal(raw.scale_, 1.0)
    with pytest.raises(TypeError, match="standardize must be True or False"):
        kc.Polynomial(2, standardize="yes").fit(X)
    with pytest.raises(ValueError, match="floor must be >= 0"):
        kc.Polynomial(2, standardize=True, std_floor=-1.0).fit(X)


def test_rbf_scale_is_the_floored_standard_deviation():
    rng = np.random.default_rng(6)
    X = np.column_stack([rng.normal(0.0, 2.0, 60), 1.0 + 1e-7 * rng.normal(size=60)])
    d = kc.RBF(n_centers=10, random_state=0).fit(X)
    np.testing.assert_allclose(d.scale_, [X[:, 0].std(), 1e-2 * np.sqrt((X[:, 1] ** 2).mean())],
                               rtol=1e-14)
    np.testing.assert_array_equal(kc.RBF(n_centers=10, standardize=False).fit(X).scale_, 1.0)


def test_rbf_kernels_against_cdist(X):
    d = kc.RBF(n_centers=12, random_state=0).fit(X)
    r = cdist(X / d.scale_, d.centers_ / d.scale_)
    with np.errstate(divide="ignore", invalid="ignore"):
        tps = np.where(r > 0, r**2 * np.log(r), 0.0)
    np.testing.assert_allclose(d.transform(X)[:, 3:], tps, rtol=1e-10, atol=1e-12)
    g = kc.RBF(n_centers=12, kernel="gaussian", width=1.3, random_state=0).fit(X)
    np.testing.assert_allclose(g.transform(X)[:, 3:], np.exp(-(r / 1.3) ** 2), rtol=1e-12)
    # the centres are training states and the RBF at its own centre is 0 (thin plate)
    assert np.all(np.isin(d.centers_, X))


def test_rbf_bad_parameters(X):
    with pytest.raises(ValueError, match="unknown kernel"):
        kc.RBF(kernel="cubic").fit(X)
    with pytest.raises(kc.ShapeError, match="distinct states"):
        kc.RBF(n_centers=500).fit(X)
    with pytest.raises(ValueError, match="n_centers"):
        kc.RBF(n_centers=0).fit(X)


def test_restore_rebuilds_the_fitted_lift_and_checks_its_width():
    import koopctl as kc

    X = np.random.default_rng(0).standard_normal((50, 3))
    fitted = kc.RBF(n_centers=7, random_state=0).fit(X)
    again = kc.RBF(n_centers=7, random_state=1).restore(3, fitted.get_arrays(), fitted.n_lift_)
    np.testing.assert_array_equal(again.transform(X), fitted.transform(X))
    with pytest.raises(ValueError, match="lift width 99"):
        kc.RBF(n_centers=7).restore(3, fitted.get_arrays(), 99)
