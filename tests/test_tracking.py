"""References (issue 18): every transcription against each other, no steady-state offset on a
perfect model, the schedule's indexing, the setter, and bad input."""
import casadi as ca
import numpy as np
import pytest

import koopctl as kc
from conftest import linear_dataset
from koopctl.controllers import LinearMPC, NonlinearMPC, OptimalControlProblem
from koopctl.controllers.reference import ReferenceSchedule, StageReference

A = np.array([[0.95, 0.1], [-0.1, 0.9]])
B = np.array([[0.2], [1.0]])
U0, SHIFT = np.array([0.3]), np.array([1.0, -2.0])
Q, R = np.diag([1.0, 0.5]), np.array([[0.1]])


@pytest.fixture(scope="module")
def lin():
    data = linear_dataset(A, B, u0=U0, x_shift=SHIFT)
    return kc.KoopmanModel(kc.Identity()).fit(data, goal=SHIFT)


@pytest.fixture(scope="module")
def bil():
    """A bilinear Polynomial(2) model of the pendulum (small)."""
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=6, steps=100, seed=0)
    return env, kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(data, env.goal)


def _lq_problem(L=6, reference=True, terminal="dare", bounds=(-0.6, 0.4)):
    z, w = ca.SX.sym("z", 2), ca.SX.sym("w", 1)
    f = ca.Function("f", [z, w], [ca.mtimes(ca.DM(A), z) + ca.mtimes(ca.DM(B), w)])
    return OptimalControlProblem(f, L, Q, R, terminal=terminal,
                                 bounds=([bounds[0]], [bounds[1]]), reference=reference)


def _random_reference(L, seed=0):
    rng = np.random.default_rng(seed)
    return StageReference(rng.normal(size=(L, 2)), 0.3 * rng.normal(size=(L, 1)), rng.normal(size=2))


def test_every_transcription_solves_the_same_reference_problem():
    """The condensed QP (plain and pre-stabilised), the scheduled QP, one RTI step (exact for an
    LQ problem), the SQP and IPOPT in single and multiple shooting: one answer."""
    L = 6
    ocp = _lq_problem(L)
    ref = _random_reference(L)
    s0 = np.array([0.7, -0.4])
    Ws = {
        "condensed": ocp.condensed_qp(prestabilise=False).solve(s0, reference=ref).W,
        "prestabilised": ocp.condensed_qp(prestabilise=True).solve(s0, reference=ref).W,
        "scheduled": ocp.scheduled_qp().solve(s0, np.zeros((L, 2)), reference=ref).W,
        "rti": ocp.real_time_iteration().step(s0, np.zeros((L, 1)), reference=ref).W,
        "sqp": ocp.sequential_qp().solve(s0, reference=ref).W,
        "single": ocp.single_shooting().solve(s0, reference=ref).W,
        "multiple": ocp.multiple_shooting().solve(s0, reference=ref).W,
    }
    # the references must matter: the answer differs from the problem without them
    W0 = _lq_problem(L, reference=False).condensed_qp().solve(s0).W
    assert np.abs(Ws["condensed"] - W0).max() > 0.05
    assert np.any(np.isclose(Ws["condensed"], 0.4)) or np.any(np.isclose(Ws["condensed"], -0.6))
    for name, W in Ws.items():
        np.testing.assert_allclose(W, Ws["condensed"], atol=2e-6, err_msg=name)
    # the objective: the condensed QP's value against the problem's stage_costs
    qp = ocp.condensed_qp(prestabilise=False)
    sol = qp.solve(s0, reference=ref)
    J = ocp.stage_costs()(sol.S.T, sol.W.T, ref.outputs.T, ref.inputs.T, ref.terminal)
    assert abs(sol.cost - float(J)) < 1e-9 * (1 + abs(sol.cost))


def _closed_loop_true(ctrl, x0, steps):
    x = x0.copy()
    for _ in range(steps):
        u = ctrl(x)
        x = A @ (x - SHIFT) + B @ (u - U0) + SHIFT
    return x, u


@pytest.mark.parametrize("make", [
    lambda m, r: LinearMPC(m, 10, Q, R, ([-3.0], [3.0]), reference=r),
    lambda m, r: NonlinearMPC(m, 10, Q, R, ([-3.0], [3.0]), reference=r),
    lambda m, r: NonlinearMPC(m, 10, Q, R, ([-3.0], [3.0]), reference=r, mode="sqp"),
    lambda m, r: NonlinearMPC(m, 10, Q, R, ([-3.0], [3.0]), reference=r, prediction="lifted"),
])
def test_no_offset_on_a_perfect_model(lin, make):
    """A reachable constant reference (an equilibrium of the true system) is reached exactly."""
    G = np.linalg.solve(np.eye(2) - A, B)[:, 0]
    r = SHIFT + 0.8 * G  # held by u = u0 + 0.8
    ctrl = make(lin, r)
    x, u = _closed_loop_true(ctrl, SHIFT + np.array([0.5, 0.5]), 150)
    np.testing.assert_allclose(x, r, atol=1e-6)
    np.testing.assert_allclose(u, U0 + 0.8, atol=1e-6)
    # the same controller without a reference settles at the goal instead
    ctrl0 = make(lin, None)
    x0, _ = _closed_loop_true(ctrl0, SHIFT + np.array([0.5, 0.5]), 150)
    np.testing.assert_allclose(x0, SHIFT, atol=1e-6)


@pytest.mark.parametrize("kind", ["lmpc", "nmpc", "nmpc-relift"])
def test_goal_reference_equals_no_reference(bil, kind):
    env, model = bil
    x = np.array([np.cos(0.4), np.sin(0.4), 0.2])
    kw = dict(prediction="relift") if kind == "nmpc-relift" else {}
    cls = LinearMPC if kind == "lmpc" else NonlinearMPC
    a = cls(model, 10, env.Q, env.R, env.bounds, **kw)
    b = cls(model, 10, env.Q, env.R, env.bounds, reference=env.goal, **kw)
    ua = np.array([a(x) for _ in range(3)])
    ub = np.array([b(x) for _ in range(3)])
    np.testing.assert_allclose(ub, ua, atol=1e-8)


def test_setter_and_indexing(bil):
    env, model = bil
    L = 5
    ctrl = NonlinearMPC(model, L, env.Q, env.R, env.bounds, reference=env.goal)
    transcription = ctrl.transcription
    th = 0.3 * np.sin(np.arange(40) / 5.0)
    traj = np.c_[np.cos(th), np.sin(th), np.zeros(40)]
    ctrl.reference = traj
    assert ctrl.transcription is transcription  # nothing rebuilt
    x = np.array([1.0, 0.0, 0.0])
    for k in range(3):
        ctrl(x)
        refs = [r for r, _ in ctrl.targets_]
        np.testing.assert_array_equal(np.array(refs), traj[k:k + L + 1])
    # against a controller built with the trajectory: the same inputs
    other = NonlinearMPC(model, L, env.Q, env.R, env.bounds, reference=traj)
    ctrl.reset()
    np.testing.assert_allclose(np.array([ctrl(x) for _ in range(3)]),
                               np.array([other(x) for _ in range(3)]), atol=1e-12)
    # after its end a trajectory holds its last row
    sched = ReferenceSchedule(traj, 3, L)
    np.testing.assert_array_equal(sched.at(100), traj[-1])
    # a callable is called with the sample count since reset
    calls = []

    def fun(k):
        calls.append(k)
        return traj[min(k, 39)]

    ctrl.reference = fun
    ctrl.reset()
    ctrl(x)
    ctrl(x)
    assert sorted(set(calls)) == list(range(L + 3))


def test_bad_references(bil):
    env, model = bil
    with pytest.raises(kc.ShapeError, match=r"\(3,\)"):
        NonlinearMPC(model, 5, env.Q, env.R, env.bounds, reference=np.zeros(4))
    with pytest.raises(kc.ShapeError, match="horizon"):
        LinearMPC(model, 5, env.Q, env.R, env.bounds, reference=np.zeros((3, 3)))
    with pytest.raises(kc.ShapeError, match=r"\(T, 3\)"):
        LinearMPC(model, 5, env.Q, env.R, env.bounds, reference=np.zeros((10, 2)))
    ctrl = NonlinearMPC(model, 5, env.Q, env.R, env.bounds, reference=lambda k: np.zeros(2))
    with pytest.raises(kc.ShapeError, match="callable"):
        ctrl(env.goal)
    plain = LinearMPC(model, 5, env.Q, env.R, env.bounds)
    with pytest.raises(ValueError, match="built without a reference"):
        plain.reference = env.goal
    with pytest.raises(ValueError, match="target"):
        LinearMPC(model, 5, env.Q, env.R, env.bounds, reference=env.goal, target="nope")
    ocp = _lq_problem(4)
    qp = ocp.condensed_qp()
    with pytest.raises(ValueError, match="reference=True"):
        qp.solve(np.zeros(2))
    with pytest.raises(kc.ShapeError, match="outputs"):
        qp.solve(np.zeros(2), reference=StageReference(np.zeros((3, 2)), np.zeros((4, 1)), np.zeros(2)))
    with pytest.raises(ValueError, match="without reference"):
        _lq_problem(4, reference=False).condensed_qp().solve(np.zeros(2), reference=_random_reference(4))


# ----------------------------------------------------------------------------------- stage_cost
def _nonlinear_problem(L=5, stage_cost=True):
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [ca.vertcat(s[0] + 0.1 * s[1], s[1] + 0.1 * (ca.sin(s[0]) + w[0]
                                                                                 + 0.5 * w[0] * s[0]))])
    y, v = ca.SX.sym("y", 2), ca.SX.sym("v", 1)
    ell = ca.Function("l", [y, v], [ca.atan2(y[1], 1 + y[0]) ** 2 + 0.3 * y[1] ** 4
                                    + 0.1 * v[0] ** 2 + 0.05 * ca.sin(y[0]) * v[0]])
    return OptimalControlProblem(f, L, np.eye(2), [[0.1]], terminal="stage",
                                 stage_cost=ell if stage_cost else None)


@pytest.mark.parametrize("hessian", ["exact", "gauss-newton"])
def test_general_stage_cost_derivatives_against_casadi(hessian):
    """The SQP's adjoint gradient and structured Hessian of a general ℓ against CasADi's
    derivatives of the whole single-shooting objective."""
    ocp = _nonlinear_problem()
    L = ocp.horizon
    sq = ocp.sequential_qp(hessian=hessian)
    s0, W = np.array([0.4, -0.3]), np.array([[0.2], [-0.1], [0.3], [0.0], [-0.2]])
    S, H, g, J = (np.array(v) for v in sq.function(s0, W.T))
    Wv = ca.MX.sym("W", 1, L)
    J_sym = sq.objective(ca.DM(s0), Wv)[1]
    g_ref = np.array(ca.Function("g", [Wv], [ca.gradient(J_sym, Wv)])(W.T)).ravel()
    H_ref = np.array(ca.Function("H", [Wv], [ca.hessian(J_sym, Wv)[0]])(W.T))
    np.testing.assert_allclose(J.ravel(), np.array(sq.objective(s0, W.T)[1]).ravel(), rtol=1e-12)
    np.testing.assert_allclose(g.ravel(), g_ref, atol=1e-10)
    if hessian == "exact":
        np.testing.assert_allclose(H, H_ref, atol=1e-9)
    else:  # generalised Gauss–Newton: differs from the exact Hessian by the curvature of f
        assert np.abs(H - H_ref).max() > 1e-4
        np.testing.assert_allclose(H, H.T, atol=1e-12)


def test_quadratic_stage_cost_equals_the_default(bil):
    env, model = bil
    Qm, Rm = env.Q, env.R
    goal, u0 = model.goal_, model.u0_

    def quad(x, u):
        e, du = x - ca.DM(goal), u - ca.DM(u0)
        return ca.bilin(ca.DM(Qm), e, e) + ca.bilin(ca.DM(Rm), du, du)

    x = np.array([np.cos(0.5), np.sin(0.5), 0.3])
    for mode in ("sqp", "converged"):
        a = NonlinearMPC(model, 8, Qm, Rm, env.bounds, mode=mode, tol=1e-9)
        b = NonlinearMPC(model, 8, Qm, Rm, env.bounds, mode=mode, tol=1e-9, stage_cost=quad)
        np.testing.assert_allclose(b(x), a(x), atol=1e-5, err_msg=mode)
        np.testing.assert_allclose(b.plan_[1], a.plan_[1], atol=1e-4, err_msg=mode)


def test_stage_cost_in_rti_mode_and_bad_input(bil):
    env, model = bil
    ctrl = NonlinearMPC(model, 8, env.Q, env.R, env.bounds, stage_cost=env.stage_cost())
    x = np.array([np.cos(2.5), np.sin(2.5), 0.0])
    for _ in range(3):
        u = ctrl(x)
        assert ctrl.last_success and np.all(np.abs(u) <= 2.0)
    assert ctrl.last_iterations == 1  # one SQP step per sample after the first
    with pytest.raises(ValueError, match="exclude"):
        NonlinearMPC(model, 8, env.Q, env.R, stage_cost=env.stage_cost(), reference=env.goal)
    with pytest.raises(kc.ShapeError, match="stage_cost"):
        NonlinearMPC(model, 8, env.Q, env.R, stage_cost=ca.Function(
            "l", [ca.SX.sym("x", 2), ca.SX.sym("u", 1)], [ca.SX(0)]))
    with pytest.raises(TypeError, match="CasADi scalar"):
        NonlinearMPC(model, 8, env.Q, env.R, stage_cost=lambda x, u: np.zeros(2))
    with pytest.raises(ValueError, match="single"):
        NonlinearMPC(model, 8, env.Q, env.R, stage_cost=env.stage_cost(), shooting="multiple")


def test_compiled_and_exported_controller_with_a_reference(bil, tmp_path, monkeypatch):
    """compile=True and export with a (moving) reference, and with state rows as well: the
    fused sample and the exported step take the stage references as inputs; inputs equal the
    interpreted controller's."""
    from koopctl.controllers import codegen
    from test_codegen import _fmt, _run_export

    if codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("KOOPCTL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("KOOPCTL_CFLAGS", "-O0")
    env, model = bil
    th = 0.2 * np.sin(np.arange(60) / 4.0)
    traj = np.c_[np.cos(th), np.sin(th), np.zeros(60)]
    step = model.to_casadi()["step"]
    speed = dict(state_bounds=([-np.inf, -np.inf, -0.15], [np.inf, np.inf, 0.15]))
    runs = []
    for i, (cls, kw) in enumerate(((LinearMPC, {}), (NonlinearMPC, {}), (NonlinearMPC, speed))):
        interp = cls(model, 6, env.Q, env.R, env.bounds, reference=traj, **kw)
        comp = cls(model, 6, env.Q, env.R, env.bounds, reference=traj, compile=True, **kw)
        assert "fused sample" in comp.compiled_parts_
        x = np.array([np.cos(0.5), np.sin(0.5), 0.3])
        X, plans, U = [], [], []
        for _ in range(6):
            plans.append(None if interp.plan_ is None else interp.plan_[1].copy())
            u = interp(x)
            X.append(x.copy())
            U.append(u)
            x = np.array(step(x, u)).ravel()
        runs.append(np.array(U))
        Uc = np.array([comp(x) for x in X])
        np.testing.assert_allclose(Uc, np.array(U), rtol=0, atol=1e-12)
        assert comp.last_status == "compiled"
        folder = interp.export(tmp_path / f"{cls.__name__}{i}")
        lines = []
        for t in range(1, len(X)):
            r = interp.stage_reference(t)
            lines.append(_fmt(X[t], r.outputs, r.inputs, r.terminal, plans[t]))
        out = _run_export(interp, folder, lines, plan_mode=True)
        np.testing.assert_allclose(out[:, :1], np.array(U[1:]), rtol=0, atol=1e-9)
    assert np.abs(runs[2] - runs[1]).max() > 1e-3  # the state rows changed the inputs


# ------------------------------------------------------- references with state rows and offset-free
_BUILD = {
    "lmpc": lambda m, **kw: LinearMPC(m, 10, Q, R, ([-3.0], [3.0]), **kw),
    "nmpc": lambda m, **kw: NonlinearMPC(m, 10, Q, R, ([-3.0], [3.0]), **kw),
    "nmpc-sqp": lambda m, **kw: NonlinearMPC(m, 10, Q, R, ([-3.0], [3.0]), mode="sqp", **kw),
}


def _trajectory_true(ctrl, x0, steps):
    x, X = x0.copy(), [x0.copy()]
    for _ in range(steps):
        u = ctrl(x)
        x = A @ (x - SHIFT) + B @ (u - U0) + SHIFT
        X.append(x)
    return np.array(X), u


@pytest.mark.parametrize("kind", sorted(_BUILD))
def test_reference_with_a_state_bound_active_on_the_way(lin, kind):
    """r = x* + 0.8 G (G = (I − A)⁻¹B, held by u0 + 0.8) is reached exactly while the bound
    x₂ ≤ 0, which the unconstrained approach exceeds, holds all the way."""
    G = np.linalg.solve(np.eye(2) - A, B)[:, 0]
    r = SHIFT + 0.8 * G
    x0 = SHIFT + np.array([0.5, 0.5])
    free, _ = _trajectory_true(_BUILD[kind](lin, reference=r), x0, 150)
    assert free[:, 1].max() > 1.0  # the bound below binds on the way
    ctrl = _BUILD[kind](lin, reference=r, state_bounds=([-np.inf, -np.inf], [np.inf, 0.0]))
    X, u = _trajectory_true(ctrl, x0, 150)
    assert X[:, 1].max() <= 1e-6  # the model is exact: the plant keeps the predicted bound
    np.testing.assert_allclose(X[-1], r, atol=1e-6)
    np.testing.assert_allclose(u, U0 + 0.8, atol=1e-6)


@pytest.mark.parametrize("kind", sorted(_BUILD))
def test_reference_beyond_a_state_bound_settles_at_the_best_feasible_equilibrium(lin, kind):
    """x₁ ≤ 5 cuts the reference r = x* + 0.8 G (x₁ = 7.4) off. The equilibria are x* + v G,
    whose stage cost (v − 0.8)²(GᵀQG + R) falls towards v = 0.8, so the best feasible one is
    on the bound, v = (5 − x*₁)/G₁ = 0.5: the loop settles there, with u = u0 + 0.5."""
    G = np.linalg.solve(np.eye(2) - A, B)[:, 0]
    r = SHIFT + 0.8 * G
    ctrl = _BUILD[kind](lin, reference=r, state_bounds=([-np.inf, -np.inf], [5.0, np.inf]))
    X, u = _trajectory_true(ctrl, SHIFT + np.array([0.5, 0.5]), 150)
    v = (5.0 - SHIFT[0]) / G[0]
    np.testing.assert_allclose(X[-1], SHIFT + v * G, atol=1e-6)
    np.testing.assert_allclose(u, U0 + v, atol=1e-6)
    assert X[:, 0].max() <= 5.0 + 1e-6


A_P = np.array([[1.0, 0.1], [-0.05, 0.98]])
B_P = np.array([[0.0], [0.1]])
D_P = np.array([0.4])
_BUILD_P = {
    "lmpc": lambda m, **kw: LinearMPC(m, 10, np.diag([1.0, 0.1]), [[0.01]], (-2, 2), **kw),
    "nmpc-relift": lambda m, **kw: NonlinearMPC(m, 10, np.diag([1.0, 0.1]), [[0.01]], (-2, 2),
                                                prediction="relift", **kw),
    "nmpc-lifted": lambda m, **kw: NonlinearMPC(m, 10, np.diag([1.0, 0.1]), [[0.01]], (-2, 2),
                                                prediction="lifted", **kw),
    "nmpc-sqp": lambda m, **kw: NonlinearMPC(m, 10, np.diag([1.0, 0.1]), [[0.01]], (-2, 2),
                                             mode="sqp", **kw),
}


@pytest.fixture(scope="module")
def plant_model():
    """An exact model of x⁺ = A_P x + B_P u; the plant adds the input disturbance D_P."""
    return kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(linear_dataset(A_P, B_P), goal=[0.0, 0.0])


def _disturbed(ctrl, steps=300, x0=(0.5, -0.3)):
    x, X = np.array(x0, float), []
    for _ in range(steps):
        u = ctrl(x)
        x = A_P @ x + B_P @ (u + D_P)
        X.append(x)
    return np.array(X), u


@pytest.mark.parametrize("kind", sorted(_BUILD_P))
def test_reference_with_offset_free_and_state_bounds(plant_model, kind):
    """The constant input disturbance d = 0.4 on an exact model: tracking r = (0.6, 0) (held
    by v = 0.3, since (I − A_P)⁻¹B_P = (2, 0)) keeps an offset without offset_free and none
    with it, where the applied input is v − d = −0.1 and d̂ = d; with the bound |x₂| ≤ 0.1
    (exceeded on the way without it) as well, the same steady state and the bound holds up
    to the transient of the estimate."""
    r = np.array([0.6, 0.0])
    make = _BUILD_P[kind]
    X, _ = _disturbed(make(plant_model, reference=r))
    assert np.abs(X[-1] - r).max() > 0.02
    ctrl = make(plant_model, reference=r, offset_free=True)
    X, u = _disturbed(ctrl)
    np.testing.assert_allclose(X[-1], r, atol=1e-6)
    np.testing.assert_allclose(u, [-0.1], atol=1e-6)
    np.testing.assert_allclose(ctrl.disturbance_, D_P, atol=1e-6)
    assert X[:, 1].max() > 0.15
    ctrl = make(plant_model, reference=r, offset_free=True,
                state_bounds=([-np.inf, -0.1], [np.inf, 0.1]))
    X, u = _disturbed(ctrl)
    np.testing.assert_allclose(X[-1], r, atol=1e-6)
    np.testing.assert_allclose(u, [-0.1], atol=1e-6)
    assert np.abs(X[:, 1]).max() <= 0.1 + 1e-4


@pytest.mark.parametrize("kind", ["lmpc", "nmpc", "nmpc-relift"])
def test_offset_free_references_are_the_models_own_prediction(bil, kind):
    """With offset_free, the stage references are the prediction model's rollout from the
    first target's state under the target inputs (checked against ocp.rollout and the cost
    output), so that from the target state the plan that holds it costs nothing: the first
    input is the target input (u0 + w̄_0 − d̂, d̂ = 0 at the first sample) to solver accuracy,
    which the references r themselves (offset_free=False) do not give on a learned lift."""
    env, model = bil
    th = 0.3
    r = np.array([np.cos(th), np.sin(th), 0.0])
    cls = LinearMPC if kind == "lmpc" else NonlinearMPC
    kw = dict(prediction="relift") if kind == "nmpc-relift" else {}
    # (LinearMPC: enough rescheduled QPs at the first sample for the schedule to converge)
    it = dict(initial_iterations=30) if kind == "lmpc" else {}
    ctrl = cls(model, 8, env.Q, env.R, env.bounds, reference=r, offset_free=True,
               terminal="stage", **kw, **it)
    u = ctrl(r)
    sol = ctrl.targets_[0][1]
    ref = ctrl.stage_reference(0)
    ocp = ctrl.ocp
    S = ocp.rollout(sol.state, ref.inputs)
    np.testing.assert_allclose(ref.outputs, np.array([np.ravel(ocp.cost_output(s)) for s in S[:-1]]),
                               atol=1e-10)
    np.testing.assert_allclose(ref.terminal, np.ravel(ocp.terminal_output(S[-1])), atol=1e-10)
    np.testing.assert_allclose(ref.inputs, np.tile(sol.input, (8, 1)), atol=1e-12)
    assert np.abs(sol.input).max() < 1.5  # inside the bounds: the hold is the optimum
    np.testing.assert_allclose(u, model.u0_ + sol.input, atol=1e-5)
    plain = cls(model, 8, env.Q, env.R, env.bounds, reference=r, terminal="stage", **kw)
    assert np.abs(plain(r) - u).max() > 1e-3


def test_exported_offset_free_step_equals_the_interpreted_controller(plant_model, tmp_path,
                                                                    monkeypatch):
    """export of an offset-free controller (with and without a reference): the step takes the
    filter's x̂ and d̂ (after the filter's update) as inputs, carries the effective-input plan
    u0 + w and returns u = u0 + w_0 − d̂; on a disturbed closed loop where the box binds it
    equals the Python controller to 1e-9."""
    from koopctl.controllers import codegen
    from test_codegen import _fmt, _run_export

    if codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    monkeypatch.setenv("KOOPCTL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("KOOPCTL_CFLAGS", "-O0")
    r = np.array([0.6, 0.0])
    Qp, Rp, b = np.diag([1.0, 0.1]), [[0.01]], (-0.45, 0.45)
    cases = {
        "lmpc": lambda: LinearMPC(plant_model, 8, Qp, Rp, b, offset_free=True),
        "lmpc-ref": lambda: LinearMPC(plant_model, 8, Qp, Rp, b, offset_free=True, reference=r),
        "nmpc-ref": lambda: NonlinearMPC(plant_model, 8, Qp, Rp, b, offset_free=True,
                                         reference=r, prediction="lifted"),
    }
    for name, make in cases.items():
        ctrl = make()
        x = np.array([1.5, 1.0])
        lines, U = [], []
        for t in range(12):
            W_prev = None if ctrl.plan_ is None else ctrl._plan_W.copy()
            u = ctrl(x)
            if W_prev is not None:
                refs = ()
                if ctrl.reference is not None:
                    sr = ctrl.stage_reference(t)
                    refs = (sr.outputs, sr.inputs, sr.terminal)
                lines.append(_fmt(ctrl.estimator.x_, *refs, ctrl.disturbance_,
                                  W_prev + plant_model.u0_))  # (L, m): U_prev[k*m + j]
                U.append(u)
            x = A_P @ x + B_P @ (u + D_P)
        assert np.min(U) <= -0.449  # the bound binds on the way
        folder = ctrl.export(tmp_path / name)
        out = _run_export(ctrl, folder, lines, plan_mode=True)
        np.testing.assert_allclose(out[:, :1], np.array(U), rtol=0, atol=1e-9, err_msg=name)
        assert np.all(out[:, 1] == 1)


@pytest.mark.parametrize("kind", ["lmpc", "nmpc"])
def test_offset_free_holds_a_reference_on_the_heavier_pendulum(kind):
    """Issue 18's mismatch target on one episode: the shipped bilinear DKRC model (g = 10)
    holding θ_r = 0.3 on Pendulum-v1 at g = 11 (tracking horizons, terminal 'stage'):
    with offset_free the mean θ − θ_r over the last 2 s is within 0.01 rad, without it not
    (docs/figures/constrained_tracking/mismatch_summary.csv has both seed sets)."""
    from pathlib import Path

    model = kc.load(Path(__file__).resolve().parents[1] / "models" / "pendulum_dkrc_bilinear")
    env = kc.make_env("Pendulum-v1", g=11.0)
    r = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    cls, L = (LinearMPC, 5) if kind == "lmpc" else (NonlinearMPC, 10)
    errors = []
    for of in (False, True):
        ctrl = cls(model, L, env.Q, env.R, env.bounds, terminal="stage", reference=r,
                   offset_free=of)
        _, tr = kc.evaluate(env, ctrl, seeds=[0], steps=200, start="near_goal", progress=False,
                            return_trajectories=True)
        X = tr[0]["states"][-40:]
        errors.append(float(np.mean(np.arctan2(X[:, 1], X[:, 0])) - 0.3))
    assert abs(errors[0]) > 0.02
    assert abs(errors[1]) <= 0.01
