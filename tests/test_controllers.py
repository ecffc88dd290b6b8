"""Controllers: LQR vs python-control, linear MPC vs LQR, QP plugins against each other, nonlinear
MPC vs linear MPC for DMD, the true-model oracle, the controller protocol and bad requests."""
import math

import casadi as ca
import control
import numpy as np
import pytest

import koopctl as kc
from conftest import linear_dataset, unstable_quadratic_system
from koopctl.controllers import (
    LQR,
    LinearMPC,
    NonlinearMPC,
    OptimalControlProblem,
    OracleMPC,
    box_qp_residual,
    pendulum_dynamics,
    pendulum_linearisation,
    solve_dare,
)

HORIZON = 20


# ----------------------------------------------------------------------------------- fixtures
@pytest.fixture(scope="module")
def env():
    return kc.make_env("Pendulum-v1")


@pytest.fixture(scope="module")
def pend_data(env):
    return kc.collect(env, episodes=12, steps=100, seed=0)


@pytest.fixture(scope="module")
def models(env, pend_data):
    """Small fitted models: DMD and EDMD-RBF of the pendulum, and DMD of a known linear system."""
    A = np.array([[0.95, 0.1], [-0.1, 0.9]])
    B = np.array([[0.2], [1.0]])
    lin = kc.KoopmanModel(kc.Identity()).fit(linear_dataset(A, B, u0=[0.3], x_shift=[1.0, -2.0]),
                                             goal=[1.0, -2.0])
    return {
        "dmd": kc.KoopmanModel(kc.Identity()).fit(pend_data, env.goal),
        "rbf": kc.KoopmanModel(kc.RBF(n_centers=12, random_state=0)).fit(pend_data, env.goal),
        "lin": lin,
    }


def _weights(model):
    n = model.n_state_
    return np.diag(np.linspace(1.0, 0.1, n)), np.array([[0.01]])


def _states(model, k, scale, seed=0):
    rng = np.random.default_rng(seed)
    return model.goal_ + scale * rng.standard_normal((k, model.n_state_))


# ----------------------------------------------------------------------------------- LQR
@pytest.mark.parametrize("name", ["dmd", "rbf", "lin"])
def test_lqr_equals_python_control_dlqr(models, name):
    m = models[name]
    Q, R = _weights(m)
    ctrl = LQR(m, Q, R)
    K, S, _ = control.dlqr(m.A_, m.B_, ctrl.Q_lift_, R)
    np.testing.assert_allclose(ctrl.K_, K, rtol=1e-8, atol=1e-10)
    np.testing.assert_allclose(ctrl.P_, S, rtol=1e-7, atol=1e-9)
    N = m.n_lift_
    np.testing.assert_allclose(ctrl.Q_lift_ - m.C_.T @ Q @ m.C_,
                               ctrl.regularization_ * np.eye(N), atol=1e-12)
    x = _states(m, 1, 0.1)[0]
    np.testing.assert_allclose(ctrl(x), m.u0_ - K @ m.lift(x), atol=1e-10)


def test_lqr_saturates_inside_bounds(models):
    m = models["lin"]
    Q, R = _weights(m)
    free = LQR(m, Q, R)
    sat = LQR(m, Q, R, bounds=([-0.1], [0.2]))
    for x in _states(m, 20, 2.0):
        u = sat(x)
        assert -0.1 <= u[0] <= 0.2
        np.testing.assert_allclose(u, np.clip(free(x), -0.1, 0.2))
    assert sat.last_status in ("optimal", "saturated")


def test_solve_dare_regularises_an_unobservable_unit_mode():
    A = np.diag([1.0, 0.5])
    B = np.array([[1.0], [1.0]])
    sol = solve_dare(A, B, np.diag([0.0, 1.0]), np.eye(1))
    assert sol.regularization > 0
    assert np.max(np.abs(np.linalg.eigvals(A - B @ sol.K))) < 1
    K, _, _ = control.dlqr(A, B, sol.Q, np.eye(1))
    np.testing.assert_allclose(sol.K, K, rtol=1e-6)


# ----------------------------------------------------------------------------------- linear MPC
@pytest.mark.parametrize("name", ["dmd", "rbf", "lin"])
def test_linear_mpc_with_bounds_that_never_bind_equals_lqr(models, name):
    m = models[name]
    Q, R = _weights(m)
    lqr = LQR(m, Q, R)
    mpc = LinearMPC(m, HORIZON, Q, R, bounds=([-1e4], [1e4]))  # DARE terminal weight (default)
    for x in _states(m, 10, 0.2):
        u = mpc(x)
        assert mpc.last_success, mpc.last_status
        np.testing.assert_allclose(u, lqr(x), atol=1e-6)


@pytest.mark.parametrize("name", ["dmd", "rbf", "lin"])
def test_linear_mpc_inputs_stay_inside_binding_bounds(models, name):
    m = models[name]
    Q, R = _weights(m)
    low, high = m.u0_ - 0.05, m.u0_ + 0.02
    mpc = LinearMPC(m, HORIZON, Q, R, bounds=(low, high))
    bound_hit = 0
    for x in _states(m, 15, 1.0, seed=1):
        u = mpc(x)
        assert mpc.last_success, mpc.last_status
        assert np.all(u >= low - 1e-8) and np.all(u <= high + 1e-8)
        _, U = mpc.plan_
        assert np.all(U >= low - 1e-8) and np.all(U <= high + 1e-8)
        bound_hit += int(np.isclose(u, low, atol=1e-8).any() or np.isclose(u, high, atol=1e-8).any())
    assert bound_hit >= 5  # the bounds do bind


@pytest.mark.parametrize("second", ["qpoases", "osqp"])
def test_default_qp_solver_agrees_with_a_second_solver(models, second):
    m = models["rbf"]
    Q, R = _weights(m)
    bounds = (m.u0_ - 0.5, m.u0_ + 0.5)
    default = LinearMPC(m, HORIZON, Q, R, bounds=bounds)
    assert default.transcription.solver == "daqp"
    other = LinearMPC(m, HORIZON, Q, R, bounds=bounds, solver=second)
    for x in _states(m, 10, 0.6, seed=2):
        ud, uo = default(x), other(x)
        assert default.last_success and other.last_success, (default.last_status, other.last_status)
        np.testing.assert_allclose(default.plan_[1], other.plan_[1], atol=1e-6)
        np.testing.assert_allclose(ud, uo, atol=1e-6)


def test_box_qp_residual_certifies_the_exact_answer():
    H = np.array([[2.0, 0.5], [0.5, 1.0]])
    g = np.array([-4.0, 1.0])
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    w = np.array([1.0, -1.0])  # both bounds active: gradient (1.5, -0.5) points outwards
    assert box_qp_residual(H, g, w, lo, hi) == 0.0
    assert box_qp_residual(H, g, np.array([0.9, -1.0]), lo, hi) > 1e-3


def test_block_diagonal_is_the_kronecker_product_without_its_zeros():
    from koopctl.controllers.ocp.qp import block_diagonal

    Q = np.array([[2.0, 0.3, 0.0], [0.3, 1.0, 0.0], [0.0, 0.0, 0.1]])
    D = block_diagonal(Q, 4)
    np.testing.assert_array_equal(np.array(D), np.kron(np.eye(4), Q))
    assert D.nnz() == 4 * np.count_nonzero(Q)  # only the blocks' non-zeros are stored
    assert block_diagonal(Q, 0).shape == (0, 0)
    # a product with it is the dense Kronecker product's, bit for bit
    Y = np.random.default_rng(0).normal(size=(12, 5))
    np.testing.assert_array_equal(np.array(ca.mtimes(D, ca.DM(Y))),
                                  np.array(ca.mtimes(ca.DM(np.kron(np.eye(4), Q)), ca.DM(Y))))


def test_linear_mpc_solver_failure_uses_the_documented_fallback(models):
    m = models["lin"]
    Q, R = _weights(m)
    bounds = (m.u0_ - 0.05, m.u0_ + 0.05)
    ok = LinearMPC(m, HORIZON, Q, R, bounds=bounds)
    bad = LinearMPC(m, HORIZON, Q, R, bounds=bounds, solver_options={"daqp": {"iter_limit": 1}})
    x = _states(m, 1, 1.0, seed=3)[0]
    u = bad(x)  # no plan yet: u0 projected onto the bounds
    assert not bad.last_success and bad.last_status
    np.testing.assert_allclose(u, np.clip(m.u0_, *bounds))
    # with a previous plan: its first input after the shift
    ok(x)
    bad._plan_S, bad._plan_W = ok._states().copy(), ok._plan_W.copy()
    u = bad(x)
    assert not bad.last_success
    np.testing.assert_allclose(u, ok.plan_[1][1])
    raising = LinearMPC(m, HORIZON, Q, R, bounds=bounds, on_failure="raise",
                        solver_options={"daqp": {"iter_limit": 1}})
    with pytest.raises(kc.SolverError):
        raising(x)


# ----------------------------------------------------------------------------------- nonlinear MPC
@pytest.mark.parametrize("mode, atol", [("rti", 1e-6), ("converged", 1e-5)])
@pytest.mark.parametrize("bound", [1e4, 0.3])
def test_nonlinear_mpc_with_identity_lift_equals_linear_mpc(models, env, mode, atol, bound):
    m = models["dmd"]
    bounds = (m.u0_ - bound, m.u0_ + bound)
    lin = LinearMPC(m, HORIZON, env.Q, env.R, bounds=bounds)
    nl = NonlinearMPC(m, HORIZON, env.Q, env.R, bounds=bounds, mode=mode)  # DARE terminal
    for x in [env.reset(seed=s) for s in range(4)]:
        lin.reset()
        nl.reset()
        ul, un = lin(x), nl(x)
        assert nl.last_success, nl.last_status
        np.testing.assert_allclose(un, ul, atol=atol)
        np.testing.assert_allclose(nl.plan_[1], lin.plan_[1], atol=10 * atol)
        # and again from the shifted plan (one SQP step suffices for a linear problem)
        x2 = m.step(x, ul)
        np.testing.assert_allclose(nl(x2), lin(x2), atol=atol)


def test_nonlinear_mpc_multiple_shooting_rti_equals_linear_mpc_for_dmd(models, env):
    m = models["dmd"]
    bounds = (m.u0_ - 0.3, m.u0_ + 0.3)
    lin = LinearMPC(m, HORIZON, env.Q, env.R, bounds=bounds)
    nl = NonlinearMPC(m, HORIZON, env.Q, env.R, bounds=bounds, terminal="dare",
                      shooting="multiple")
    x = env.reset(seed=5)
    for _ in range(3):
        u = nl(x)
        assert nl.last_success, nl.last_status
        np.testing.assert_allclose(u, lin(x), atol=1e-6)
        x = m.step(x, u)


def test_nonlinear_mpc_rti_and_converged_agree_on_a_nonlinear_lift(models, env):
    m = models["rbf"]
    bounds = env.bounds
    rti = NonlinearMPC(m, 10, env.Q, env.R, bounds=bounds, initial_iterations=50, tol=1e-9)
    ref = NonlinearMPC(m, 10, env.Q, env.R, bounds=bounds, mode="converged")
    x = np.array([np.cos(0.3), np.sin(0.3), 0.2])
    u_rti, u_ref = rti(x), ref(x)
    assert rti.last_success and ref.last_success
    np.testing.assert_allclose(u_rti, u_ref, atol=1e-4)
    assert np.all(u_rti >= bounds[0] - 1e-8) and np.all(u_rti <= bounds[1] + 1e-8)


def test_nonlinear_mpc_failure_falls_back_to_the_shifted_plan(models, env):
    m = models["rbf"]
    good = NonlinearMPC(m, 10, env.Q, env.R, bounds=env.bounds)
    bad = NonlinearMPC(m, 10, env.Q, env.R, bounds=env.bounds,
                       solver_options={"daqp": {"iter_limit": 1}})
    x = env.reset(seed=4)
    u = bad(x)
    assert not bad.last_success
    np.testing.assert_allclose(u, np.clip(m.u0_, *env.bounds))
    good(x)
    bad._plan_S, bad._plan_W = good._plan_S.copy(), good._plan_W.copy()
    u = bad(x)
    assert not bad.last_success
    np.testing.assert_allclose(u, good.plan_[1][1])


# ----------------------------------------------------------------------------------- the formulation
def _lq_ocp(horizon=8, bounds=(-0.4, 0.4)):
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [ca.mtimes(ca.DM(A), s) + ca.mtimes(ca.DM(B), w)])
    return OptimalControlProblem(f, horizon, np.diag([1.0, 0.1]), [[0.01]], bounds=bounds)


@pytest.mark.parametrize("plugin", ["hpipm", "osqp", "ipopt"])
def test_multiple_shooting_equals_the_condensed_qp(plugin):
    ocp = _lq_ocp()
    assert ocp.is_linear_quadratic
    s0 = np.array([1.0, -0.5])
    ref = ocp.condensed_qp().solve(s0)
    sol = ocp.multiple_shooting(solver=plugin).solve(s0)
    assert ref.success and sol.success, (ref.status, sol.status)
    np.testing.assert_allclose(sol.W, ref.W, atol=1e-5)
    np.testing.assert_allclose(sol.S, ref.S, atol=1e-5)
    np.testing.assert_allclose(sol.cost, ref.cost, rtol=1e-6)
    assert sol.S.shape == (9, 2) and sol.W.shape == (8, 1)  # rows are time steps


def test_single_shooting_nlp_equals_the_condensed_qp():
    ocp = _lq_ocp()
    s0 = np.array([1.0, -0.5])
    ref = ocp.condensed_qp().solve(s0)
    sol = ocp.single_shooting().solve(s0)
    assert sol.success, sol.status
    np.testing.assert_allclose(sol.W, ref.W, atol=1e-5)
    np.testing.assert_allclose(sol.S, ref.S, atol=1e-5)
    np.testing.assert_allclose(sol.cost, ref.cost, rtol=1e-6)


@pytest.mark.parametrize("shooting", ["single", "multiple"])
def test_one_real_time_iteration_solves_a_linear_quadratic_problem(shooting):
    ocp = _lq_ocp()
    s0 = np.array([1.0, -0.5])
    ref = ocp.condensed_qp().solve(s0)
    rti = ocp.real_time_iteration(shooting=shooting)
    W = np.full((8, 1), 0.3)
    S = ocp.rollout(s0, W) + 0.1  # gaps, for multiple shooting
    sol = rti.step(s0, W, S if shooting == "multiple" else None)
    assert sol.success
    np.testing.assert_allclose(sol.W, ref.W, atol=1e-8)
    np.testing.assert_allclose(sol.S, ref.S, atol=1e-8)


def _double_integrator_ocp(state_bounds=None):
    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [ca.mtimes(ca.DM(A), s) + ca.mtimes(ca.DM(B), w)])
    return OptimalControlProblem(f, 15, np.diag([1.0, 0.1]), [[0.01]], bounds=(-5, 5),
                                 state_bounds=state_bounds)


def test_multiple_shooting_respects_state_bounds():
    s0 = np.array([1.0, 0.0])
    sol = _double_integrator_ocp(([-10, -0.3], [10, 10])).multiple_shooting().solve(s0)
    assert sol.success
    assert sol.S[1:, 1].min() >= -0.3 - 1e-6
    free = _double_integrator_ocp().multiple_shooting().solve(s0)  # same transcription, no bound
    assert free.success and free.S[1:, 1].min() < -0.35  # so the bound binds


def test_the_formulation_takes_a_true_model(env):
    f = pendulum_dynamics(env.params)
    ocp = OptimalControlProblem(f, 10, np.diag([1.0, 0.1]), [[0.001]], bounds=(-2, 2))
    assert not ocp.is_linear_quadratic
    with pytest.raises(ValueError, match="linear"):
        ocp.condensed_qp()
    sol = ocp.multiple_shooting().solve(np.array([0.2, 0.0]))
    assert sol.success and np.all(np.abs(sol.W) <= 2 + 1e-6)


def test_pendulum_linearisation_closed_form():
    # θ̈ = 3g/(2l) sin θ + 3/(m l²) u, semi-implicit Euler; a non-default g and l to see them used
    g, m, l, dt = 9.81, 1.3, 0.8, 0.05
    A, B = pendulum_linearisation({"g": g, "m": m, "l": l, "max_speed": 8.0, "dt": dt})
    a, b = 3 * g / (2 * l) * dt, 3 / (m * l**2) * dt
    np.testing.assert_allclose(A, [[1 + a * dt, dt], [a, 1]], atol=1e-12)
    np.testing.assert_allclose(B, [[b * dt], [b]], atol=1e-12)


def test_pendulum_dynamics_equal_gymnasium(env):
    import gymnasium as gym

    f = pendulum_dynamics(env.params)
    e = gym.make("Pendulum-v1")
    e.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(20):
        th, thd, u = rng.uniform(-math.pi, math.pi), rng.uniform(-6, 6), rng.uniform(-2, 2)
        e.unwrapped.state = np.array([th, thd])
        e.step(np.array([u], dtype=np.float32))
        mine = np.array(f([th, thd], float(np.float32(u)))).ravel()
        np.testing.assert_allclose(mine, e.unwrapped.state, atol=1e-9)
    e.close()


# ----------------------------------------------------------------------------------- oracle
def test_oracle_swings_up_from_hanging(env):
    ctrl = OracleMPC(env)
    df = kc.evaluate(env, ctrl, seeds=[0], start="hanging", progress=False)
    row = df.iloc[0]
    assert row["success"], row.to_dict()
    assert row["bound_violations"] == 0 and row["solver_failures"] == 0
    assert row["return"] > -400


@pytest.mark.slow
def test_oracle_matches_the_reference_returns(env):
    ctrl = OracleMPC(env)
    df = kc.evaluate(env, ctrl, seeds=range(20), start="hanging", progress=False)
    assert df["success"].all()
    assert df["return"].mean() > -310
    df = kc.evaluate(env, ctrl, seeds=range(50), start="reset", progress=False)
    assert df["return"].mean() > -140


def test_oracle_rejects_an_environment_that_is_not_the_pendulum():
    with pytest.raises(ValueError, match="Pendulum"):
        OracleMPC(object())


# ----------------------------------------------------------------------------------- the contract
def _controllers(models, env):
    m = models["rbf"]
    b = env.bounds
    return {
        "LQR": lambda: LQR(m, env.Q, env.R, bounds=b),
        "LinearMPC": lambda: LinearMPC(m, HORIZON, env.Q, env.R, bounds=b),
        "NonlinearMPC": lambda: NonlinearMPC(m, 10, env.Q, env.R, bounds=b),
        "NonlinearMPC-converged": lambda: NonlinearMPC(m, 5, env.Q, env.R, bounds=b,
                                                       mode="converged"),
        "OracleMPC": lambda: OracleMPC(env, horizon=10, n_starts=2),
    }


@pytest.mark.parametrize("kind", ["LQR", "LinearMPC", "NonlinearMPC", "NonlinearMPC-converged",
                                  "OracleMPC"])
def test_controller_protocol(models, env, kind):
    ctrl = _controllers(models, env)[kind]()
    low, high = env.bounds
    for seed in range(2):
        ctrl.reset()
        x = env.reset(seed=seed)
        for _ in range(3):
            u = ctrl(x)
            assert isinstance(u, np.ndarray) and u.shape == (1,)
            assert np.all(u >= low - 1e-8) and np.all(u <= high + 1e-8)
            assert isinstance(ctrl.last_success, bool) and ctrl.last_success
            assert isinstance(ctrl.last_status, str) and ctrl.last_status
            assert isinstance(ctrl.last_iterations, int)
            assert 0 < ctrl.last_solve_time < 30
            x, *_ = env.step(u)
    with pytest.raises(kc.ShapeError):
        ctrl(np.zeros(4))
    with pytest.raises(ValueError):
        ctrl(np.array([np.nan, 0.0, 0.0]))


# ----------------------------------------------------------------------------------- bad requests
@pytest.mark.parametrize("cls", [LQR, LinearMPC, NonlinearMPC])
def test_bad_requests_raise_clear_errors(models, env, cls):
    m = models["dmd"]
    Q, R, b = env.Q, env.R, env.bounds
    extra = {} if cls is LQR else {"horizon": 5}

    def make(model=m, Q=Q, R=R, bounds=b, **kw):
        return cls(model, Q=Q, R=R, bounds=bounds, **{**extra, **kw})

    with pytest.raises(ValueError, match="lower bound"):
        make(bounds=([1.0], [-1.0]))
    with pytest.raises(ValueError, match="positive semi-definite"):
        make(Q=np.diag([1.0, -1.0, 0.1]))
    with pytest.raises(ValueError, match="positive definite"):
        make(R=[[0.0]])
    with pytest.raises(kc.ShapeError):
        make(Q=np.eye(2))
    with pytest.raises(kc.ShapeError):
        make(bounds=([-1.0, -1.0], [1.0, 1.0]))
    with pytest.raises(kc.NotFittedError):
        make(model=kc.KoopmanModel(kc.Identity()))
    with pytest.raises(TypeError):
        make(model="not a model")
    if cls is not LQR:
        with pytest.raises(ValueError, match="horizon"):
            make(horizon=0)
        with pytest.raises(TypeError):
            make(horizon=2.5)
        with pytest.raises(ValueError):
            make(terminal="nonsense")
        with pytest.raises(ValueError):
            make(solver="no-such-solver")
        with pytest.raises(ValueError):
            make(on_failure="ignore")
    if cls is NonlinearMPC:
        with pytest.raises(ValueError, match="mode"):
            make(mode="fast")


def test_the_formulation_rejects_bad_pieces():
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [0.5 * s + w])
    with pytest.raises(TypeError):
        OptimalControlProblem(lambda s, w: s, 5, np.eye(2), [[1.0]])
    with pytest.raises(kc.ShapeError):
        OptimalControlProblem(ca.Function("g", [s], [s]), 5, np.eye(2), [[1.0]])
    with pytest.raises(ValueError, match="horizon"):
        OptimalControlProblem(f, 0, np.eye(2), [[1.0]])
    with pytest.raises(ValueError, match="lower bound"):
        OptimalControlProblem(f, 5, np.eye(2), [[1.0]], bounds=(1, -1))
    g = ca.Function("g", [s, w], [0.5 * s + w + 1])
    with pytest.raises(ValueError, match="equilibrium"):
        OptimalControlProblem(g, 5, np.eye(2), [[1.0]])
    unstabilisable = ca.Function("u", [s, w], [s + w])  # A = I, B = [1, 1]ᵀ: one mode is stuck at 1
    with pytest.raises(kc.SolverError, match="stabilisable.*terminal='stage'"):
        solve_dare(np.eye(2), np.ones((2, 1)), np.eye(2), [[1.0]])
    with pytest.warns(kc.TerminalWeightWarning, match="terminal='stage'"):
        ocp = OptimalControlProblem(unstabilisable, 5, np.eye(2), [[1.0]])
    assert ocp.dare is None
    np.testing.assert_array_equal(ocp.P, np.eye(2))  # the stage weight
    with pytest.raises(ValueError, match="stage structure"):
        OptimalControlProblem(f, 5, np.eye(2), [[1.0]]).condensed_qp(solver="hpipm")
    with pytest.raises(ValueError, match="QP plugin"):
        OptimalControlProblem(f, 5, np.eye(2), [[1.0]]).condensed_qp(solver="gurobi-not-here")


# ----------------------------------------------------------------------------------- the study
@pytest.mark.slow
def test_controller_benchmark_study_runs_quick(tmp_path):
    import runpy
    from pathlib import Path

    study = Path(__file__).resolve().parents[1] / "studies" / "controller_benchmark.py"
    mod = runpy.run_path(str(study))
    assert mod["main"](["--quick", "--out", str(tmp_path), "--no-progress"]) == 0
    import pandas as pd

    s = pd.read_csv(tmp_path / "summary.csv")
    assert {"mean_return", "success_rate", "median_solve_ms", "latency_ratio_to_oracle"} <= set(s)
    assert (s["bound_violations"] == 0).all()
    assert {"DMD (goal-weighted)", "DKRC (goal-weighted)", "exact linearisation"} <= set(s["model"])
    # (the exact linearisation behind its reference rows is library code, checked in
    # test_pendulum_linearisation_closed_form, not through the study)
    for f in ("episodes.csv", "targets.csv", "qp_solvers.csv", "controller_benchmark.png",
              "run.json"):
        assert (tmp_path / f).exists(), f
    import json
    import subprocess
    run = json.loads((tmp_path / "run.json").read_text())
    head = subprocess.run(["git", "-C", str(study.parent), "rev-parse", "HEAD"],
                          capture_output=True, text=True).stdout.strip() or None
    assert run["commit"] == head and run["versions"]["koopctl"] == kc.__version__


# ----------------------------------------------------------------------------------- bilinear models
@pytest.fixture(scope="module")
def bilinear(env, pend_data):
    """A bilinear EDMD model of the pendulum and a bilinear fit of a known linear system."""
    A = np.array([[0.95, 0.1], [-0.1, 0.9]])
    B = np.array([[0.2], [1.0]])
    data = linear_dataset(A, B, u0=[0.3], x_shift=[1.0, -2.0])
    return {
        "rbf": kc.KoopmanModel(kc.RBF(n_centers=12, random_state=0), form="bilinear").fit(
            pend_data, env.goal),
        "lin": kc.KoopmanModel(kc.Identity(), form="bilinear", u0=[0.3]).fit(data, goal=[1.0, -2.0]),
        "lin_linear": kc.KoopmanModel(kc.Identity(), u0=[0.3]).fit(data, goal=[1.0, -2.0]),
    }


def test_bilinear_lqr_is_the_riccati_gain_of_the_goal_linearisation(bilinear):
    m = bilinear["rbf"]
    Q, R = _weights(m)
    ctrl = LQR(m, Q, R)
    A, B = m.equilibrium_linearisation()
    np.testing.assert_array_equal(A, m.A_)
    np.testing.assert_array_equal(B, m.B_)
    K, _, _ = control.dlqr(A, B, ctrl.Q_lift_, R)
    np.testing.assert_allclose(ctrl.K_, K, rtol=1e-8, atol=1e-10)


def _closed_loop_jacobian(step, ctrl, n, h=1e-6):
    """Central finite differences at 0 of x ↦ step(x, ctrl(x))."""
    J = np.zeros((n, n))
    for i in range(n):
        e = np.zeros(n)
        e[i] = h
        J[:, i] = (step(e, ctrl(e)) - step(-e, ctrl(-e))) / (2 * h)
    return J


def _rho(M):
    return float(np.max(np.abs(np.linalg.eigvals(M))))


@pytest.mark.parametrize("form", ["linear", "bilinear"])
def test_lqr_state_gain_holds_where_the_lifted_gain_tips_over(form):
    """A cubic lift of an unstable system has unstable lifted modes the state does not have
    (products of the unstable mode); the lifted DARE's gain is stable in z, not in x. The
    default picks the gain of the model's linearisation through the lift, which is."""
    A, B, f, data = unstable_quadratic_system()
    Q, R = np.eye(2), np.eye(1)
    m = kc.KoopmanModel(kc.Polynomial(3, standardize=True), form=form).fit(data, np.zeros(2))
    lifted = LQR(m, Q, R, gain="lifted")
    auto = LQR(m, Q, R)
    assert lifted.gain_ == "lifted" and auto.gain_ == "state"
    Al, Bl = m.equilibrium_linearisation()
    assert _rho(Al - Bl @ lifted.K_) < 1  # the lifted closed loop looks stable ...
    J = m.lift_jacobian()
    # J_Ψ by CasADi against finite differences of the numpy lift
    h = 1e-6
    J_fd = np.column_stack([(m.lift(h * e) - m.lift(-h * e)) / (2 * h) for e in np.eye(2)])
    np.testing.assert_allclose(J, J_fd, atol=1e-7)
    for ctrl, stable in ((lifted, False), (auto, True)):
        # the true closed loop x ↦ f(x, κ(x)): finite differences = closed form A − B K J_Ψ
        J_true = _closed_loop_jacobian(f, ctrl, 2)
        np.testing.assert_allclose(J_true, A - B @ ctrl.K_ @ J, atol=1e-6)
        assert (_rho(J_true) < 1) == stable
        # the model's own closed loop through the lift, x ↦ x* + C F(z(x), κ(x) − u0)
        J_model = _closed_loop_jacobian(lambda x, u: m.step(x, u), ctrl, 2)
        Ax, Bx = m.state_linearisation()
        np.testing.assert_allclose(J_model, Ax - Bx @ ctrl.K_ @ J, atol=1e-6)
        assert ctrl.state_spectral_radius_ == pytest.approx(_rho(J_model), abs=1e-6)
    assert _rho(_closed_loop_jacobian(f, lifted, 2)) > 1.5
    # the state gain is the Riccati gain of (A_x, B_x) with Q, read through the lift
    Kx, _, _ = control.dlqr(Ax, Bx, Q, R)
    np.testing.assert_allclose(auto.K_ @ J, Kx, rtol=1e-8, atol=1e-10)
    # on the true system from a small state: the default settles near the goal (off it by the
    # error of the estimated u0), the lifted gain leaves
    ends = {}
    for name, ctrl in (("auto", auto), ("lifted", lifted)):
        x = np.array([0.2, -0.1])
        for _ in range(100):
            x = f(x, ctrl(x))
            if not np.linalg.norm(x) < 1e3:
                break
        ends[name] = np.linalg.norm(x)
    assert ends["auto"] < 0.05 and not ends["lifted"] < 1.0


def test_lqr_state_gain_of_a_state_lift_is_the_lifted_gain(models):
    m = models["lin"]
    Q, R = _weights(m)
    a, b = LQR(m, Q, R, gain="state"), LQR(m, Q, R, gain="lifted")
    assert LQR(m, Q, R).gain_ == "lifted"
    np.testing.assert_allclose(a.K_, b.K_, rtol=1e-8, atol=1e-10)
    with pytest.raises(ValueError, match="unknown gain 'riccati'"):
        LQR(m, Q, R, gain="riccati")
    with pytest.raises(ValueError, match="pass Q instead of Q_lift"):
        LQR(m, None, R, Q_lift=np.eye(m.n_lift_), gain="state")


def test_scheduled_qp_equals_the_multiple_shooting_rti_at_zero_input(bilinear, env):
    """Two transcriptions of the same LTV problem: the scheduled QP and the RTI linearised at w = 0."""
    m = bilinear["rbf"]
    mpc = LinearMPC(m, 15, env.Q, env.R, env.bounds)
    assert mpc.time_varying and isinstance(mpc.transcription, kc.controllers.ScheduledQP)
    rti = mpc.ocp.real_time_iteration(shooting="multiple")
    rng = np.random.default_rng(0)
    z0 = m.lift(env.reset(seed=1))
    sched = z0 + 0.2 * rng.standard_normal((15, m.n_lift_))
    a = mpc.transcription.solve(z0, sched)
    b = rti.step(z0, np.zeros((15, 1)), np.vstack([sched, sched[-1]]))
    assert a.success and b.success
    np.testing.assert_allclose(a.W, b.W, atol=1e-8)
    # the prediction follows z⁺ = A z + B(z̄_k) v, B(z̄) = B + H z̄ (closed form of the form)
    z = z0
    for k in range(15):
        z = m.A_ @ z + (m.B_[:, 0] + m.H_[0] @ sched[k]) * a.W[k, 0]
        np.testing.assert_allclose(a.S[k + 1], z, atol=1e-9)
    assert abs(a.cost - b.cost) < 1e-6 * (1 + abs(b.cost))


def test_bilinear_linear_mpc_of_a_linear_system_equals_linear_mpc(bilinear):
    """A bilinear fit of linear data has H = 0: the time-varying QP is the condensed one."""
    m, ml = bilinear["lin"], bilinear["lin_linear"]
    np.testing.assert_allclose(m.H_, 0.0, atol=1e-10)
    Q, R = _weights(m)
    bounds = ([0.0], [0.6])
    for schedule in ("plan", "frozen"):
        tv = LinearMPC(m, HORIZON, Q, R, bounds=bounds, schedule=schedule)
        ref = LinearMPC(ml, HORIZON, Q, R, bounds=bounds)
        assert tv.time_varying and not ref.time_varying
        x = np.array([1.5, -2.5])
        for _ in range(4):
            u = tv(x)
            assert tv.last_success, tv.last_status
            np.testing.assert_allclose(u, ref(x), atol=1e-7)
            np.testing.assert_allclose(tv.plan_[1], ref.plan_[1], atol=1e-7)
            x = ml.step(x, u)


def test_bilinear_nonlinear_mpc_rti_iterated_equals_the_converged_nlp(bilinear, env):
    m = bilinear["rbf"]
    rti = NonlinearMPC(m, 10, env.Q, env.R, bounds=env.bounds, initial_iterations=400,
                       tol=1e-10)
    ref = NonlinearMPC(m, 10, env.Q, env.R, bounds=env.bounds, mode="converged")
    assert rti.prediction == ref.prediction == "lifted"
    x = np.array([np.cos(0.4), np.sin(0.4), -0.3])
    u_rti, u_ref = rti(x), ref(x)
    assert rti.last_success and ref.last_success
    np.testing.assert_allclose(u_rti, u_ref, atol=1e-4)  # Gauss–Newton converges slowly here
    # the lifted plan is the form's own rollout, read out through C
    X, U = rti.plan_
    Z = m.form_.rollout(m.lift(x), U - m.u0_)
    np.testing.assert_allclose(X[1:], m.goal_ + Z @ m.C_.T, atol=1e-8)


def test_lifted_prediction_of_a_linear_model_equals_linear_mpc(models, env):
    m = models["rbf"]
    bounds = (m.u0_ - 0.5, m.u0_ + 0.5)
    lin = LinearMPC(m, HORIZON, env.Q, env.R, bounds=bounds)
    nl = NonlinearMPC(m, HORIZON, env.Q, env.R, bounds=bounds, prediction="lifted")
    assert NonlinearMPC(m, 5, env.Q, env.R).prediction == "relift"
    for s in range(3):
        x = env.reset(seed=s)
        lin.reset()
        nl.reset()
        np.testing.assert_allclose(nl(x), lin(x), atol=1e-6)


def test_bad_bilinear_requests_are_refused(bilinear, env):
    m = bilinear["rbf"]
    with pytest.raises(ValueError, match="schedule must be one of"):
        LinearMPC(m, 5, env.Q, env.R, schedule="future")
    with pytest.raises(ValueError, match="prediction must be None or one of"):
        NonlinearMPC(m, 5, env.Q, env.R, prediction="both")
    f = pendulum_dynamics(env.params)
    ocp = OptimalControlProblem(f, 5, np.eye(2), np.eye(1), terminal="none")
    with pytest.raises(ValueError, match="scheduled_qp needs dynamics"):
        ocp.scheduled_qp()
    with pytest.raises(ValueError, match="condensed_qp needs affine dynamics"):
        OptimalControlProblem(m.form_.function(), 5, np.eye(m.n_lift_), np.eye(1),
                              terminal="none").condensed_qp()


def test_bilinear_linear_mpc_schedules_along_the_rollout_of_the_shifted_plan(bilinear, env):
    m = bilinear["rbf"]
    mpc = LinearMPC(m, 12, env.Q, env.R, env.bounds)
    x = env.reset(seed=2)
    mpc(x)
    _, U = mpc.plan_
    x2 = m.step(x, U[0])
    z2 = m.lift(x2)
    shifted = np.vstack([U[1:], U[-1:]]) - m.u0_
    seen = {}
    orig = mpc.transcription.solve

    def spy(s0, sched, W_guess=None):
        seen["sched"], seen["W"] = np.array(sched), np.array(W_guess)
        return orig(s0, sched, W_guess)

    mpc.transcription.solve = spy
    mpc(x2)
    expect = np.vstack([z2, m.form_.rollout(z2, shifted[:-1])])  # z̄_0 = z0, then the rollout
    np.testing.assert_allclose(seen["sched"], expect, atol=1e-10)
    np.testing.assert_allclose(seen["W"], shifted, atol=1e-12)


def test_oracle_with_the_preset_cost_minimises_the_koopman_controllers_cost(env):
    o = OracleMPC(env, horizon=10, cost="preset", n_starts=1)
    np.testing.assert_array_equal(o.ocp.Q, env.Q)
    np.testing.assert_array_equal(o.ocp.R, env.R)
    th, thd = 2.5, -0.7
    y = np.array(o.ocp.cost_output([th, thd])).ravel()
    x = np.array([np.cos(th), np.sin(th), thd])
    np.testing.assert_allclose(y, x - env.goal, atol=1e-15)  # the preset's state error
    u = o(x)
    assert o.last_success and -2.0 <= u[0] <= 2.0
    with pytest.raises(ValueError, match="cost must be 'env' or 'preset'"):
        OracleMPC(env, cost="reward")


def test_timed_controller_records_each_call(models, env):
    m = models["dmd"]
    inner = LQR(m, env.Q, env.R, env.bounds)
    timed = kc.controllers.TimedController(inner)
    xs = [env.reset(seed=s) for s in range(3)]
    us = [timed(x) for x in xs]
    assert len(timed.cpu_ms) == len(timed.wall_ms) == 3 and min(timed.cpu_ms) >= 0
    assert timed.wall_ms[-1] == 1e3 * inner.last_solve_time
    np.testing.assert_array_equal(us[-1], inner(xs[-1]))
    assert timed.last_status == inner.last_status  # the wrapped controller's attributes


@pytest.mark.parametrize("prediction", ["relift", "lifted"])
def test_nonlinear_mpc_fourth_start_is_the_lqr_closed_loop_through_the_prediction(models, env,
                                                                                   prediction):
    # an independent rollout: kc.LQR's (saturated) inputs fed to the model's own step
    m = models["rbf"]
    bounds = (m.u0_ - 0.4, m.u0_ + 0.4)
    nl = NonlinearMPC(m, 8, env.Q, env.R, bounds=bounds, prediction=prediction)
    lqr = kc.LQR(m, env.Q, env.R, bounds=bounds)
    x = np.array([np.cos(2.5), np.sin(2.5), 0.5])
    s0 = x if prediction == "relift" else m.lift(x)
    starts = nl._first_guesses(s0)
    assert len(starts) == 4
    np.testing.assert_array_equal(starts[0], 0.0)
    U, xk, zk = [], x.copy(), m.lift(x)
    for _ in range(8):
        if prediction == "relift":
            u = lqr(xk)
            xk = m.step(xk, u)
        else:
            u = np.clip(m.u0_ - lqr.K_ @ zk, *bounds)
            zk = m.step_lifted(zk, u)
        U.append(u - m.u0_)
    assert np.abs(np.array(U)).max() > 0.1  # (not a trivial plan)
    np.testing.assert_allclose(starts[3], np.array(U), atol=1e-10)
    assert len(NonlinearMPC(m, 8, env.Q, env.R, bounds=bounds, n_starts=3)._first_guesses(s0)) == 3
    with pytest.raises(ValueError, match="n_starts must be 1, 2, 3 or 4"):
        NonlinearMPC(m, 8, env.Q, env.R, n_starts=5)
