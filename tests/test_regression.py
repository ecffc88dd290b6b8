"""The one least-squares path: A, B, u0, the constrained read-out and controllability."""
import control
import numpy as np
import pytest
import scipy.linalg

from koopctl.regression import (controllability_rank, estimate_u0, estimate_u0_local, fit_linear,
                                fit_output, goal_weights)


def test_fit_linear_recovers_exact_system():
    rng = np.random.default_rng(0)
    A = rng.normal(size=(4, 4)) * 0.4
    B = rng.normal(size=(4, 2))
    Z, V = rng.normal(size=(50, 4)), rng.normal(size=(50, 2))
    Ah, Bh = fit_linear(Z, V, Z @ A.T + V @ B.T)
    np.testing.assert_allclose(Ah, A, atol=1e-12)
    np.testing.assert_allclose(Bh, B, atol=1e-12)


def test_weighted_fit_linear_equals_repeated_rows():
    # integer weights are the same as repeating each row that many times
    rng = np.random.default_rng(5)
    Z, V, Zn = rng.normal(size=(40, 3)), rng.normal(size=(40, 1)), rng.normal(size=(40, 3))
    w = rng.integers(1, 4, size=40)
    rep = np.repeat(np.arange(40), w)
    A_rep, B_rep = fit_linear(Z[rep], V[rep], Zn[rep])
    A_w, B_w = fit_linear(Z, V, Zn, weights=w)
    np.testing.assert_allclose(A_w, A_rep, atol=1e-12)
    np.testing.assert_allclose(B_w, B_rep, atol=1e-12)
    with pytest.raises(ValueError, match="non-negative"):
        fit_linear(Z, V, Zn, weights=-np.ones(40))
    with pytest.raises(Exception, match="weights for 40 samples"):
        fit_linear(Z, V, Zn, weights=np.ones(39))


def test_goal_weights_closed_form():
    X = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0]])
    w = goal_weights(X, np.zeros(2), np.array([1.0, 2.0]), width=0.5, floor=0.1)
    np.testing.assert_allclose(w, [1.1, 0.1 + np.exp(-2.0), 0.1 + np.exp(-2.0)], atol=1e-15)
    with pytest.raises(ValueError, match="width"):
        goal_weights(X, np.zeros(2), np.ones(2), width=0.0)


def test_fit_linear_matches_paper_formula_and_ridge():
    rng = np.random.default_rng(1)
    Z, V, Zn = rng.normal(size=(30, 3)), rng.normal(size=(30, 1)), rng.normal(size=(30, 3))
    G = np.vstack([Z.T, V.T])  # the paper's column layout
    AB = Zn.T @ G.T @ np.linalg.pinv(G @ G.T)
    A, B = fit_linear(Z, V, Zn)
    np.testing.assert_allclose(np.hstack([A, B]), AB, atol=1e-12)
    lam = 0.3
    W = np.linalg.solve(G @ G.T + lam * np.eye(4), G @ Zn).T
    Ar, Br = fit_linear(Z, V, Zn, ridge=lam)
    np.testing.assert_allclose(np.hstack([Ar, Br]), W, atol=1e-12)
    with pytest.raises(ValueError, match="ridge"):
        fit_linear(Z, V, Zn, ridge=-1)


def test_estimate_u0_recovers_holding_input():
    rng = np.random.default_rng(2)
    A = np.array([[0.9, 0.2], [0.0, 0.7]])
    B = np.array([[0.0, 1.0], [1.0, 0.5]])
    u0 = np.array([0.3, -1.2])
    Z, U = rng.normal(size=(40, 2)), rng.normal(size=(40, 2))
    Zn = Z @ A.T + (U - u0) @ B.T
    np.testing.assert_allclose(estimate_u0(Z, U, Zn), u0, atol=1e-12)


def test_fit_output_constraint_against_kkt():
    rng = np.random.default_rng(3)
    Phi, E, phi = rng.normal(size=(60, 5)), rng.normal(size=(60, 2)), rng.normal(size=5)
    C = fit_output(Phi, E, phi)
    np.testing.assert_allclose(C @ phi, 0.0, atol=1e-13)
    # second implementation: the KKT system of min ‖E − Φ Cᵀ‖² s.t. C φ = 0, row by row
    K = np.block([[2 * Phi.T @ Phi, phi[:, None]], [phi[None, :], np.zeros((1, 1))]])
    for i in range(2):
        sol = np.linalg.solve(K, np.concatenate([2 * Phi.T @ E[:, i], [0.0]]))
        np.testing.assert_allclose(C[i], sol[:5], atol=1e-10)


def test_controllability_rank_against_ctrb():
    rng = np.random.default_rng(4)
    for _ in range(5):
        A, B = rng.normal(size=(5, 5)) * 0.5, rng.normal(size=(5, 1))
        assert controllability_rank(A, B) == np.linalg.matrix_rank(control.ctrb(A, B)) == 5
    # a block that B cannot reach: rank 2 of 4
    A = scipy.linalg.block_diag(np.array([[0.9, 1.0], [0.0, 0.8]]), np.array([[0.5, 0.1], [0.0, 0.3]]))
    B = np.array([[0.0], [1.0], [0.0], [0.0]])
    assert controllability_rank(A, B) == np.linalg.matrix_rank(control.ctrb(A, B)) == 2


def test_estimate_u0_in_state_ignores_unseen_lift_drift():
    # two lifted rows follow a linear system exactly (u0 = 0); a third has a constant drift that
    # the read-out C = [I, 0] does not see: only the state-based estimate stays at 0
    rng = np.random.default_rng(5)
    A = np.array([[0.9, 0.1], [0.0, 0.8]])
    B = np.array([[0.0], [1.0]])
    Z, U = rng.normal(size=(40, 3)), rng.normal(size=(40, 1))
    Zn = np.column_stack([Z[:, :2] @ A.T + U @ B.T, 0.5 * Z[:, 2] + 3.0 + 0.2 * U[:, 0]])
    C = np.array([[1.0, 0, 0], [0, 1.0, 0]])
    np.testing.assert_allclose(estimate_u0(Z, U, Zn, C=C), 0.0, atol=1e-12)
    assert abs(estimate_u0(Z, U, Zn)[0]) > 0.1


def test_estimate_u0_local_recovers_equilibrium_input():
    # pendulum-like: x⁺ = x + dt (sin(x) + u − 0.4) has the equilibrium x* = 0 at u0 = 0.4;
    # far from it the dynamics are nonlinear, near it the local affine fit is close to exact
    rng = np.random.default_rng(6)
    X = rng.uniform(-3, 3, size=(4000, 1))
    U = rng.uniform(-1, 1, size=(4000, 1))
    Y = X + 0.05 * (np.sin(X) + U - 0.4)
    u0 = estimate_u0_local(X, U, Y, goal=np.zeros(1), fraction=0.05)
    np.testing.assert_allclose(u0, [0.4], atol=1e-3)
    with pytest.raises(ValueError, match="fraction"):
        estimate_u0_local(X, U, Y, np.zeros(1), fraction=0)
