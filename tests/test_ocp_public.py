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


def test_gamma_blocks_are_the_nonzero_blocks_and_give_gamma_times_dw_bit_for_bit():
    """condense_function(gamma="blocks"): [Γ_1, ..., Γ_L] side by side; Γ δW from them is the
    block lower triangular product bit for bit (the RTI's prediction without the big matrix)."""
    from koopctl.controllers.ocp.qp import gamma_blocks_times

    L, n, m = 5, 3, 2
    ocp = _ocp(L=L)
    lin, linT = ocp.linearisations()["functions"]
    S0, W0 = rng.standard_normal((3, L + 1)), rng.standard_normal((2, L))
    F, Am, Bm, H, J = lin.map(L)(S0[:, :L], W0)
    hT, JT = linT(S0[:, L])
    args = (S0[:, 0], S0, W0, F, Am, Bm, H, J, hT, JT)
    full = ocp.condense_function(3, 3)(*args)
    part = ocp.condense_function(3, 3, gamma="blocks")(*args)
    for k in (0, 1, 3, 4):  # H, g, c, J0 unchanged
        np.testing.assert_array_equal(np.array(part[k]), np.array(full[k]))
    Gam, blocks = np.array(full[2]), np.array(part[2])
    assert blocks.shape == (n, m * L * (L + 1) // 2)
    col = 0
    for k in range(1, L + 1):
        np.testing.assert_array_equal(blocks[:, col:col + k * m], Gam[k * n:(k + 1) * n, :k * m])
        assert not Gam[k * n:(k + 1) * n, k * m:].any()
        col += k * m
    b, d = ca.MX.sym("b", *blocks.shape), ca.MX.sym("d", L * m)
    via_blocks = ca.Function("p", [b, d], [gamma_blocks_times(b, d, n, m, L)])
    dW = rng.standard_normal(L * m)
    np.testing.assert_array_equal(np.array(via_blocks(blocks, dW)).ravel(),
                                  np.array(ca.mtimes(full[2], ca.DM(dW))).ravel())
    with pytest.raises(ValueError, match="gamma"):
        ocp.condense_function(3, 3, gamma="dense")


def _bilinear_step(symbol):
    """A bilinear step f = Wᵀ [s; w; w s] (n = 3, m = 1) and its Jacobians written out."""
    r = np.random.default_rng(11)
    Wt = np.hstack([0.5 * r.standard_normal((3, 3)), r.standard_normal((3, 1)),
                    0.3 * r.standard_normal((3, 3))])
    s, w = symbol.sym("s", 3), symbol.sym("w", 1)
    g = ca.vertcat(s, w, w * s)
    f = ca.Function("f", [s, w], [ca.mtimes(ca.DM(Wt), g)])
    return f, Wt, s, w, g


def test_a_given_linearisation_is_used_and_checked():
    f, Wt, s, w, g = _bilinear_step(ca.MX)
    lin = ca.Function("lin", [s, w], [f(s, w), ca.mtimes(ca.DM(Wt), ca.jacobian(g, s)),
                                      ca.mtimes(ca.DM(Wt), ca.jacobian(g, w))])
    kw = dict(bounds=(-np.ones(1), np.ones(1)), terminal=np.eye(3))
    fs = _bilinear_step(ca.SX)[0]
    ref = kc.OptimalControlProblem(fs, 6, np.eye(3), np.eye(1), **kw)
    ocp = kc.OptimalControlProblem(f, 6, np.eye(3), np.eye(1), linearisation=lin, **kw)
    assert ocp.linearisation is lin and ocp.symbol_type is ca.MX
    # its stage linearisation returns the given Jacobians, here the SX problem's bit for bit
    # (Wᵀ ∂g sums the same products in the same order as CasADi's SX Jacobian)
    x, u = rng.standard_normal(3), rng.standard_normal(1)
    a = ocp.linearisations()["functions"][0](x, u)
    b = ref.linearisations()["functions"][0](x, u)
    for p, q in zip(a, b):
        np.testing.assert_array_equal(np.array(p), np.array(q))
    # one RTI step from the same plan: the same step as with CasADi's Jacobians
    W0 = 0.3 * rng.standard_normal((6, 1))
    s1 = ocp.real_time_iteration().step(x, W0, line_search=True)
    s2 = ref.real_time_iteration().step(x, W0, line_search=True)
    assert s1.success and s2.success
    np.testing.assert_array_equal(s1.W, s2.W)
    # a linearisation of other dynamics (a wrong ∂f/∂w) and one of the wrong shape are refused
    bad = ca.Function("bad", [s, w], [f(s, w), ca.mtimes(ca.DM(Wt), ca.jacobian(g, s)),
                                      2 * ca.mtimes(ca.DM(Wt), ca.jacobian(g, w))])
    with pytest.raises(ValueError, match="∂f/∂w differs"):
        kc.OptimalControlProblem(f, 6, np.eye(3), np.eye(1), linearisation=bad, **kw)
    short = ca.Function("short", [s, w], [f(s, w), ca.jacobian(f(s, w), s)])
    with pytest.raises(kc.ShapeError):
        kc.OptimalControlProblem(f, 6, np.eye(3), np.eye(1), linearisation=short, **kw)
    with pytest.raises(TypeError):
        kc.OptimalControlProblem(f, 6, np.eye(3), np.eye(1), linearisation="jacobian", **kw)
