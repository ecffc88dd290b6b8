"""The OptimalControlProblem's pieces its transcriptions build from are public and read-only
(affine_data, stage_expression, symbol_type, linearisations, condense_function, conic)."""
import casadi as ca
import numpy as np
import pytest

import koopctl as kc

rng = np.random.default_rng(3)
A, B, f0 = rng.standard_normal((3, 3)) * 0.4, rng.standard_normal((3, 2)), rng.standard_normal(3)


def _ocp(symbol=ca.SX, L=4):
    s, w = symbol.sym("s", 3), symbol.sym("w", 2)
    f = ca.Function("f", [s, w], [ca.DM(A) @ s + ca.DM(B) @ w + ca.DM(f0)])
    return kc.OptimalControlProblem(f, L, np.eye(3), np.eye(2), bounds=(-np.ones(2), np.ones(2)),
                                    terminal=np.eye(3))


def test_affine_data_are_the_given_matrices():
    d = _ocp().affine_data()
    np.testing.assert_allclose(d["A"], A, rtol=0, atol=1e-15)
    np.testing.assert_allclose(d["B"], B, rtol=0, atol=1e-15)
    np.testing.assert_allclose(d["f0"], f0, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(d["Jh"], np.eye(3))         # default cost output s − s*


def test_stage_expression_and_symbol_type_are_read_only():
    ocp = _ocp()
    s, w, f = ocp.stage_expression
    val = ca.Function("g", [s, w], [f])(np.ones(3), np.ones(2))
    np.testing.assert_allclose(np.array(val).ravel(), A @ np.ones(3) + B @ np.ones(2) + f0, atol=1e-14)
    assert ocp.symbol_type is ca.SX and _ocp(ca.MX).symbol_type is ca.MX
    with pytest.raises(AttributeError):
        ocp.stage_expression = None
    with pytest.raises(AttributeError):
        ocp.symbol_type = ca.MX


def test_condensing_matches_the_stacked_prediction():
    """condense_function along a zero trajectory: δS = c + Γ δW is the rollout of the affine model."""
    ocp, L = _ocp(), 4
    lin, linT = ocp.linearisations()["functions"]
    S0, W0 = np.zeros((3, L + 1)), np.zeros((2, L))
    F, Am, Bm, H, J = lin.map(L)(S0[:, :L], W0)
    hT, JT = linT(S0[:, L])
    cond = ocp.condense_function(3, 3)
    x0, dW = rng.standard_normal(3), rng.standard_normal((2, L))
    _, _, Gam, c, _ = cond(x0, S0, W0, F, Am, Bm, H, J, hT, JT)
    S = np.array(c).ravel() + np.array(Gam) @ dW.ravel(order="F")
    x, ref = x0, [x0]
    for k in range(L):
        x = A @ x + B @ dW[:, k] + f0
        ref.append(x)
    np.testing.assert_allclose(S, np.concatenate(ref), rtol=0, atol=1e-12)


def test_conic_refuses_a_stagewise_or_unknown_plugin():
    ocp = _ocp()
    qp = ocp.conic("qrqp", None, ca.Sparsity.dense(8, 8))
    assert qp.n_in() > 0
    for bad in ("hpipm", "no-such-plugin"):
        with pytest.raises(ValueError):
            ocp.conic(bad, None, ca.Sparsity.dense(8, 8))
