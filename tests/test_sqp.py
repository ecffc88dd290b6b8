"""NonlinearMPC(mode="sqp") and SequentialQP: the exact Hessian against CasADi's automatic
differentiation, the converged answer against IPOPT's, warm starts, failures that are reported."""
import casadi as ca
import numpy as np
import pytest

import koopctl as kc
from koopctl.controllers import NonlinearMPC, SequentialQP

from conftest import rbf12_pendulum_models


@pytest.fixture(scope="module")
def env():
    return kc.make_env("Pendulum-v1")


@pytest.fixture(scope="module")
def models(env):
    return rbf12_pendulum_models(env)


X0 = np.array([np.cos(2.5), np.sin(2.5), 0.5])


def _s0(ctrl, x):
    return ctrl._lift(x)[0].copy() if ctrl.prediction == "lifted" else x


@pytest.mark.parametrize("form, prediction", [("bilinear", "lifted"), ("linear", "relift"),
                                              ("bilinear", "relift")])
def test_exact_hessian_equals_automatic_differentiation(models, env, form, prediction):
    """The structured Hessian (adjoint + stage second derivatives) is CasADi's Hessian of J(W)."""
    ctrl = NonlinearMPC(models[form], 6, env.Q, env.R, bounds=env.bounds, mode="sqp",
                        terminal="stage", prediction=prediction)
    sq = ctrl.transcription
    assert isinstance(sq, SequentialQP) and sq.hessian == "exact"
    s0 = _s0(ctrl, X0)
    W = np.random.default_rng(0).uniform(-1.5, 1.5, (6, 1))
    S, H, g, J = (np.array(v) for v in sq.function(s0, W.T))
    Wsym = ca.MX.sym("W", 1, 6)
    _, Jsym = sq.objective(ca.DM(s0), Wsym)
    Href, gref = ca.hessian(Jsym, ca.vec(Wsym))
    Hr, gr, Jr = (np.array(v) for v in ca.Function("ref", [Wsym], [Href, gref, Jsym])(W.T))
    scale = np.abs(Hr).max()
    np.testing.assert_allclose(J, Jr, rtol=1e-12)
    np.testing.assert_allclose(g.ravel(), gr.ravel(), atol=1e-10 * np.abs(gr).max())
    np.testing.assert_allclose(H, Hr, atol=1e-10 * scale)
    # and the second-order part is not zero here (the test could not fail otherwise)
    _, Hgn, _, _ = (np.array(v) for v in SequentialQP(ctrl.ocp, hessian="gauss-newton").function(s0, W.T))
    assert np.abs(Hgn - Hr).max() > 1e-4 * scale


@pytest.mark.parametrize("form", ["bilinear", "linear"])
def test_sqp_converges_to_ipopts_answer(models, env, form):
    m = models[form]
    kw = dict(bounds=env.bounds, terminal="stage")
    sqp = NonlinearMPC(m, 10, env.Q, env.R, mode="sqp", tol=1e-9, **kw)
    ref = NonlinearMPC(m, 10, env.Q, env.R, mode="converged",
                       solver_options={"ipopt": {"tol": 1e-12}}, **kw)
    x = X0
    for _ in range(3):
        u, u_ref = sqp(x), ref(x)
        assert sqp.last_success and ref.last_success, (sqp.last_status, ref.last_status)
        np.testing.assert_allclose(sqp.plan_[1], ref.plan_[1], atol=1e-6)
        np.testing.assert_allclose(u, u_ref, atol=1e-6)
        assert sqp.last_kkt_residual < 1e-7
        x = m.step(x, u)


def test_warm_start_reduces_iterations(models, env):
    m = models["bilinear"]
    ctrl = NonlinearMPC(m, 10, env.Q, env.R, bounds=env.bounds, mode="sqp", n_starts=1)
    cold = NonlinearMPC(m, 10, env.Q, env.R, bounds=env.bounds, mode="sqp", n_starts=1)
    u = ctrl(X0)
    first = ctrl.last_iterations
    x1 = m.step(X0, u)
    ctrl(x1)
    assert ctrl.last_success
    cold(x1)   # the same state from v = 0 (no plan to shift)
    assert cold.last_success
    assert ctrl.last_iterations < cold.last_iterations
    assert ctrl.last_iterations < first


def test_iteration_limit_is_a_failure(models, env):
    m = models["bilinear"]
    kw = dict(bounds=env.bounds, mode="sqp", n_starts=1, tol=1e-14)
    ctrl = NonlinearMPC(m, 10, env.Q, env.R, initial_iterations=1, **kw)
    u = ctrl(X0)
    assert not ctrl.last_success
    assert "iteration limit" in ctrl.last_status
    assert ctrl.last_iterations == 1
    # no plan to fall back on: u0 projected onto the bounds, never the unconverged iterate
    np.testing.assert_allclose(u, np.clip(m.u0_, *env.bounds))
    assert ctrl.plan_ is None
    strict = NonlinearMPC(m, 10, env.Q, env.R, initial_iterations=1, on_failure="raise", **kw)
    with pytest.raises(kc.SolverError, match="iteration limit"):
        strict(X0)
    # a later sample: one SQP step allowed, not converged -> the previous plan shifted
    ok = NonlinearMPC(m, 10, env.Q, env.R, sqp_iterations=1, **{**kw, "tol": 1e-6})
    x = np.array([np.cos(0.3), np.sin(0.3), 0.2])   # near the top: inputs inside the bounds
    ok(x)
    assert ok.last_success
    prev = ok.plan_[1].copy()
    assert np.sum(np.abs(prev) < 1.9) >= 5
    ok.tol = 1e-14
    u = ok(m.step(x, prev[0]) + np.array([0.0, 0.0, 0.3]))   # off the plan: more than one step
    assert not ok.last_success and "iteration limit" in ok.last_status
    np.testing.assert_allclose(u, prev[1])


def test_sqp_options_are_validated(models, env):
    m = models["bilinear"]
    with pytest.raises(ValueError, match="needs mode='sqp'"):
        NonlinearMPC(m, 5, env.Q, env.R, hessian="exact")
    with pytest.raises(ValueError, match="hessian must be"):
        NonlinearMPC(m, 5, env.Q, env.R, mode="sqp", hessian="bfgs")
    with pytest.raises(ValueError, match="shooting='single'"):
        NonlinearMPC(m, 5, env.Q, env.R, mode="sqp", shooting="multiple")
    with pytest.raises(ValueError, match="mode must be one of"):
        NonlinearMPC(m, 5, env.Q, env.R, mode="newton")
    ctrl = NonlinearMPC(m, 5, env.Q, env.R, mode="sqp")
    assert ctrl.sqp_iterations > 1 and ctrl.hessian == "exact"
    assert NonlinearMPC(m, 5, env.Q, env.R).sqp_iterations == 1   # rti unchanged


@pytest.mark.parametrize("case", ["input only", "state and cross"])
def test_exact_hessian_of_each_stage_block_alone(case):
    """Dynamics whose stage Hessian has only some blocks: the input–input block alone
    (s⁺ = A s + B sin w) and the state–state and cross blocks without the input one
    (s⁺ = A s + B w + 0.1 w s₁ e₂ + 0.05 sin(s₁) e₁): the SQP's Hessian is CasADi's Hessian
    of J(W) either way (the stage Hessian Function carries only the blocks that are not
    structurally zero)."""
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    A, B = ca.DM([[1.0, 0.1], [-0.2, 0.95]]), ca.DM([[0.0], [0.1]])
    if case == "input only":
        f = ca.mtimes(A, s) + B * ca.sin(w)
    else:
        f = ca.mtimes(A, s) + B * w + ca.vertcat(0.05 * ca.sin(s[0]), 0.1 * w * s[0])
    L = 5
    ocp = kc.OptimalControlProblem(ca.Function("f", [s, w], [f]), L, np.diag([1.0, 0.3]), [[0.1]],
                                   terminal="stage", bounds=([-2.0], [2.0]))
    sq = SequentialQP(ocp)
    s0 = np.array([0.7, -0.4])
    W = np.random.default_rng(1).uniform(-1.5, 1.5, (1, L))
    _, H, g, J = (np.array(v) for v in sq.function(s0, W))
    Wsym = ca.MX.sym("W", 1, L)
    _, Jsym = sq.objective(ca.DM(s0), Wsym)
    Href, gref = ca.hessian(Jsym, ca.vec(Wsym))
    Hr, gr = (np.array(v) for v in ca.Function("ref", [Wsym], [Href, gref])(W))
    scale = np.abs(Hr).max()
    np.testing.assert_allclose(g.ravel(), gr.ravel(), atol=1e-10 * np.abs(gr).max())
    np.testing.assert_allclose(H, Hr, atol=1e-10 * scale)
    _, Hgn, _, _ = (np.array(v) for v in SequentialQP(ocp, hessian="gauss-newton").function(s0, W))
    assert np.abs(Hgn - Hr).max() > 1e-4 * scale


class _Bumped:
    """The line-search objective with its cost raised by ``rel`` · (1 + |J|): round-off-like
    noise of that size between the data Function's J and the objective's."""

    def __init__(self, f, rel):
        self.f, self.rel = f, rel

    def __call__(self, *args):
        S, J = self.f(*args)
        return S, J + self.rel * (1 + np.abs(J))

    def stats(self):
        return self.f.stats()


@pytest.mark.parametrize("rel, converged", [(3e-11, True), (1e-7, False)])
def test_a_step_the_cost_cannot_resolve_is_converged(models, env, rel, converged):
    """Near the minimum a full step just above ``tol`` promises less decrease than the cost's
    round-off: every line-search trial then fails Armijo's test. Within round-off (rel ≤ 1e-10)
    and with the KKT residual within ``kkt_tol`` that is convergence, within that step of the
    noise-free answer; noise above it stays a "no descent" failure."""
    ctrl = NonlinearMPC(models["bilinear"], 10, env.Q, env.R, bounds=env.bounds, mode="sqp",
                        terminal="stage")
    sq = ctrl.transcription
    s0 = _s0(ctrl, np.array([np.cos(0.3), np.sin(0.3), 0.2]))   # near the top: inputs inside
    clean = sq.solve(s0, None, tol=1e-8)
    assert np.sum(np.abs(clean.W) < 1.9) >= 5
    assert clean.success and clean.status.startswith("converged (step"), clean.status
    sq._objective = _Bumped(sq._objective, rel)
    sol = sq.solve(s0, None, tol=1e-8)
    assert sol.success is converged, sol.status
    if converged:
        assert "round-off" in sol.status
        assert sol.kkt_residual <= sq.kkt_tol
        # within the refused step of the noise-free answer
        np.testing.assert_allclose(sol.W, clean.W, atol=2 * sol.extra["step_norm"])
    else:
        assert "no descent" in sol.status


def test_sqp_equals_the_closed_form_box_lq_solution():
    """A linear model with a quadratic cost: J(W) is the quadratic ½ Wᵀ(2(ΓᵀQ̄Γ + R̄))W + … of the
    batch (condensed) form built here in numpy; the SQP's plan and cost equal the box-QP minimiser
    found by scipy's L-BFGS-B on that quadratic, with some inputs at their bounds."""
    import scipy.optimize

    A = np.array([[1.0, 0.1], [-0.3, 1.05]])
    B = np.array([[0.0], [0.12]])
    Q, R, P = np.diag([1.0, 0.5]), np.array([[0.05]]), np.diag([3.0, 2.0])
    L, lo, hi = 8, -0.8, 0.8
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [ca.mtimes(ca.DM(A), s) + ca.mtimes(ca.DM(B), w)])
    ocp = kc.OptimalControlProblem(f, L, Q, R, terminal=P, bounds=([lo], [hi]))
    s0 = np.array([2.0, -1.0])
    Phi = np.vstack([np.linalg.matrix_power(A, k) for k in range(L + 1)])
    Gam = np.zeros((2 * (L + 1), L))
    for k in range(1, L + 1):
        for j in range(k):
            Gam[2 * k:2 * k + 2, j] = (np.linalg.matrix_power(A, k - 1 - j) @ B).ravel()
    Qbar = np.kron(np.eye(L + 1), Q)
    Qbar[-2:, -2:] = P
    c = Phi @ s0

    def J(W):
        S = c + Gam @ W
        return S @ Qbar @ S + R[0, 0] * W @ W

    def dJ(W):
        return 2 * Gam.T @ Qbar @ (c + Gam @ W) + 2 * R[0, 0] * W

    ref = scipy.optimize.minimize(J, np.zeros(L), jac=dJ, method="L-BFGS-B",
                                  bounds=[(lo, hi)] * L, options={"ftol": 1e-15, "gtol": 1e-12})
    assert np.sum(np.isclose(np.abs(ref.x), hi)) >= 2   # bounds active: not a linear solve
    sol = SequentialQP(ocp).solve(s0, None, tol=1e-10)
    assert sol.success, sol.status
    assert sol.iterations <= 3   # one Newton step on a quadratic, then a zero step
    np.testing.assert_allclose(sol.W.ravel(), ref.x, atol=1e-6)
    assert sol.cost == pytest.approx(J(ref.x), rel=1e-9)
    np.testing.assert_allclose(sol.S.ravel(), c + Gam @ sol.W.ravel(), atol=1e-10)
