"""The SQP's exact Hessian from the model form's curvature (MX dense products) instead of
CasADi's SX Hessian of the step: the second-order term against the SX Hessian at random points,
the data call and the closed loop against the SX path's bit for bit."""
import casadi as ca
import numpy as np
import pytest

import koopctl as kc
import koopctl.controllers.mpc as mpc

from conftest import rbf12_pendulum_models


@pytest.fixture(scope="module")
def env():
    return kc.make_env("Pendulum-v1")


@pytest.fixture(scope="module")
def models(env):
    return rbf12_pendulum_models(env)


@pytest.mark.parametrize("form", ["linear", "bilinear"])
def test_curvature_is_the_sx_hessian_of_the_step(models, form):
    """∇²_(z,v) λᵀ F(z, v) from (Wλ)ᵀ ∇²g equals casadi.hessian of λᵀ (the SX step), bit for bit,
    at random points; its structure is the form's (linear: no non-zero; bilinear: the z–v block)."""
    f = models[form].form_
    N, m = f.n_lift, f.n_input
    z, v, lam = ca.SX.sym("z", N), ca.SX.sym("v", m), ca.SX.sym("lam", N)
    ref = ca.Function("ref", [z, v, lam],
                      [ca.hessian(ca.dot(lam, f.function()(z, v)), ca.vertcat(z, v))[0]])
    curv = f.curvature_function()
    rng = np.random.default_rng(3)
    for _ in range(5):
        zz, vv, ll = rng.standard_normal(N), rng.uniform(-2, 2, m), rng.standard_normal(N)
        a, b = np.array(curv(zz, vv, ll)), np.array(ref(zz, vv, ll))
        np.testing.assert_array_equal(a, b)
    sp = curv.sparsity_out(0)
    if form == "linear":
        assert sp.nnz() == 0
    else:
        # only the cross block, and there Hᵢᵀλ (an independent computation from the parameters)
        H = f.params_["H"]
        assert sp.nnz() == 2 * N * m
        np.testing.assert_allclose(a[:N, N:], np.stack([Hi.T @ ll for Hi in H], axis=1),
                                   rtol=1e-12, atol=1e-12 * np.abs(a).max())
        assert np.abs(a[:N, N:]).max() > 0.1


def test_a_wrong_curvature_is_refused(models):
    f = models["bilinear"].form_
    N = f.n_lift
    z, v, lam = ca.MX.sym("z", N), ca.MX.sym("v", 1), ca.MX.sym("lam", N)
    good = f.curvature_function()
    bad = ca.Function("bad", [z, v, lam], [2 * good(z, v, lam)])
    kw = dict(bounds=(-np.ones(1), np.ones(1)), terminal="stage")
    ocp = kc.OptimalControlProblem(f.function(), 5, np.eye(N), np.eye(1), curvature=good, **kw)
    assert ocp.curvature is good
    with pytest.raises(ValueError, match="curvature differs"):
        kc.OptimalControlProblem(f.function(), 5, np.eye(N), np.eye(1), curvature=bad, **kw)
    short = ca.Function("short", [z, v, lam], [good(z, v, lam)[:N, :N]])
    with pytest.raises(kc.ShapeError):
        kc.OptimalControlProblem(f.function(), 5, np.eye(N), np.eye(1), curvature=short, **kw)
    with pytest.raises(TypeError):
        kc.OptimalControlProblem(f.function(), 5, np.eye(N), np.eye(1), curvature="hessian", **kw)


def _pair(monkeypatch, model, env, **kw):
    """NonlinearMPC(mode="sqp") on the MX path and on the SX path (no form linearisation)."""
    fast = kc.NonlinearMPC(model, 8, env.Q, env.R, env.bounds, mode="sqp", terminal="stage", **kw)
    with monkeypatch.context() as mp:
        mp.setattr(mpc, "_lifted_linearisation", lambda model: {})
        slow = kc.NonlinearMPC(model, 8, env.Q, env.R, env.bounds, mode="sqp", terminal="stage", **kw)
    assert fast.ocp.curvature is not None and slow.ocp.curvature is None
    assert fast.ocp.trajectory_linearisation is not None
    assert not slow.ocp.dynamics.is_a("MXFunction")
    return fast, slow


@pytest.mark.parametrize("kw", [{}, {"state_bounds": (np.array([-np.inf, -np.inf, -6.0]),
                                                       np.array([np.inf, np.inf, 6.0]))}],
                         ids=["box", "state rows"])
def test_data_call_is_the_sx_paths_bit_for_bit(monkeypatch, models, env, kw):
    """S, H, g, cost (and Γ with state rows) at random plans: the same numbers."""
    fast, slow = _pair(monkeypatch, models["bilinear"], env, **kw)
    rng = np.random.default_rng(5)
    con = fast.ocp.constraints
    extra = () if con is None else (rng.uniform(0, 1, con.n_rows * 8),)
    for _ in range(3):
        x = np.array([np.cos(a := rng.uniform(-3, 3)), np.sin(a), rng.uniform(-4, 4)])
        s0 = fast._lift(x)[0].copy()
        W = rng.uniform(-2, 2, (1, 8))
        a_, b_ = (fast.transcription.function(s0, W, *extra), slow.transcription.function(s0, W, *extra))
        for p, q in zip(a_, b_):
            np.testing.assert_array_equal(np.array(p), np.array(q))
        o1, o2 = fast.transcription.objective(s0, W), slow.transcription.objective(s0, W)
        for p, q in zip(o1, o2):
            np.testing.assert_array_equal(np.array(p), np.array(q))
    # the second-order term is there (H differs from the Gauss–Newton Hessian)
    gn = kc.OptimalControlProblem.sequential_qp(fast.ocp, hessian="gauss-newton").function(s0, W, *extra)
    assert np.abs(np.array(gn[1]) - np.array(a_[1])).max() > 1e-3 * np.abs(np.array(a_[1])).max()


def test_closed_loop_is_the_sx_paths_bit_for_bit(monkeypatch, env):
    """The shipped bilinear DKRC model, from hanging (a swing-up: many SQP steps a sample)."""
    model = kc.load("models/pendulum_dkrc_bilinear")
    fast, slow = _pair(monkeypatch, model, env)
    for ctrl in (fast, slow):
        ctrl.reset()
    x = env.reset(0, start="hanging")
    its = []
    for _ in range(12):
        u1, u2 = fast(x), slow(x)
        np.testing.assert_array_equal(u1, u2)
        np.testing.assert_array_equal(fast.plan_[1], slow.plan_[1])
        assert fast.last_iterations == slow.last_iterations
        its.append(fast.last_iterations)
        x = env.step(np.clip(u1, *env.bounds))[0]
    assert max(its) > 3


@pytest.mark.parametrize("m", [1, 2])
def test_bilinear_trajectory_linearisation_is_the_stage_jacobians(m):
    """A_k = A + Σ v_i H_i and B_k = B + [H_i z_k] for all stages at once: the stage Jacobians
    Wᵀ∂g mapped over the trajectory, bit for bit, and the closed forms to round-off."""
    rng = np.random.default_rng(8 + m)
    N, L = 6, 5
    P = {"A": rng.standard_normal((N, N)), "B": rng.standard_normal((N, m)),
         "H": rng.standard_normal((m, N, N))}
    f = kc.forms.BilinearForm(N, m).set_params(P)
    Z, V = rng.standard_normal((N, L)), rng.standard_normal((m, L))
    A, B = (np.array(x) for x in f.trajectory_linearisation_function(L)(Z, V))
    _, A2, B2 = f.linearisation_function().map(L)(Z, V)
    np.testing.assert_array_equal(A, np.array(A2))
    np.testing.assert_array_equal(B, np.array(B2))
    for k in range(L):
        Ak = P["A"] + sum(V[i, k] * P["H"][i] for i in range(m))
        Bk = P["B"] + np.stack([P["H"][i] @ Z[:, k] for i in range(m)], axis=1)
        np.testing.assert_allclose(A[:, k * N:(k + 1) * N], Ak, rtol=1e-13, atol=1e-13)
        np.testing.assert_allclose(B[:, k * m:(k + 1) * m], Bk, rtol=1e-13, atol=1e-13)
    # the problem checks a given one against the dynamics
    kw = dict(bounds=(-np.ones(m), np.ones(m)), terminal="stage")
    good = f.trajectory_linearisation_function(L)
    ocp = kc.OptimalControlProblem(f.function(), L, np.eye(N), np.eye(m),
                                   trajectory_linearisation=good, **kw)
    assert ocp.trajectory_linearisation is good
    Zs, Vs = ca.MX.sym("Z", N, L), ca.MX.sym("V", m, L)
    a, b = good(Zs, Vs)
    bad = ca.Function("bad", [Zs, Vs], [a, 1.001 * b])
    with pytest.raises(ValueError, match="∂f/∂w differs"):
        kc.OptimalControlProblem(f.function(), L, np.eye(N), np.eye(m), trajectory_linearisation=bad, **kw)
    with pytest.raises(kc.ShapeError):
        kc.OptimalControlProblem(f.function(), L + 1, np.eye(N), np.eye(m),
                                 trajectory_linearisation=good, **kw)
