"""Offset-free control: evaluate(obs_noise=...) and offset_free=True on the MPCs."""
import numpy as np
import pytest

import koopctl as kc

gym = pytest.importorskip("gymnasium")


@pytest.fixture(scope="module")
def pendulum():
    return kc.make_env("Pendulum-v1")


class _Recorder:
    """A plain proportional controller that remembers what it was called with."""

    def __init__(self):
        self.seen = []

    def reset(self):
        self.seen.append([])

    def __call__(self, x):
        self.seen[-1].append(np.array(x))
        return np.array([-2.0 * x[1] - 0.5 * x[2]])


def test_evaluate_obs_noise_is_seeded_and_only_the_controller_sees_it(pendulum):
    sd = np.array([0.01, 0.02, 0.05])
    runs = []
    for _ in range(2):
        ctrl = _Recorder()
        df, tr = kc.evaluate(pendulum, ctrl, seeds=[3, 4], steps=150, progress=False,
                             return_trajectories=True, obs_noise=sd, obs_seed=7)
        runs.append((ctrl, df, tr))
    (c1, d1, t1), (c2, d2, t2) = runs
    np.testing.assert_array_equal(t1[0]["observations"], t2[0]["observations"])  # reproducible
    assert d1["return"].tolist() == d2["return"].tolist()
    for ctrl, tr in ((c1, t1),):
        for ep, traj in zip(ctrl.seen, tr):
            obs = np.array(ep)
            np.testing.assert_array_equal(obs, traj["observations"])  # what the controller saw
            noise = obs - traj["states"][:-1]
            # the noise is the observation minus the env's own state, of the asked-for size
            np.testing.assert_allclose(noise.std(axis=0), sd, rtol=0.25)
            assert np.abs(noise.mean(axis=0)).max() < 3 * sd.max() / np.sqrt(len(obs))
    # each episode has its own noise; another obs_seed gives other noise
    assert not np.allclose(t1[0]["observations"] - t1[0]["states"][:-1],
                           t1[1]["observations"] - t1[1]["states"][:-1])
    _, t3 = kc.evaluate(pendulum, _Recorder(), seeds=[3], steps=150, progress=False,
                        return_trajectories=True, obs_noise=sd, obs_seed=8)
    assert not np.allclose(t3[0]["observations"], t1[0]["observations"])
    # the env's return is computed on the true state: recompute it by hand
    th = np.arctan2(t1[0]["states"][:-1, 1], t1[0]["states"][:-1, 0])
    thd, u = t1[0]["states"][:-1, 2], t1[0]["inputs"][:, 0]
    ref = -(th ** 2 + 0.1 * thd ** 2 + 0.001 * u ** 2).sum()
    assert d1["return"].iloc[0] == pytest.approx(ref, rel=1e-5)


def test_evaluate_without_noise_is_unchanged(pendulum):
    a = kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=60, progress=False)
    b = kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=60, progress=False, obs_noise=0.0)
    assert a.drop(columns=["median_solve_ms", "max_solve_ms"]).equals(
        b.drop(columns=["median_solve_ms", "max_solve_ms"]))


def test_evaluate_obs_noise_bad_input(pendulum):
    with pytest.raises(kc.ShapeError, match="obs_noise"):
        kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=5, progress=False, obs_noise=[0.1, 0.1])
    with pytest.raises(ValueError, match="obs_noise must be >= 0"):
        kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=5, progress=False, obs_noise=-0.1)
    with pytest.raises(ValueError, match="NaN"):
        kc.evaluate(pendulum, _Recorder(), seeds=[1], steps=5, progress=False, obs_noise=np.nan)


# ------------------------------------------------------------------ per-sample input bounds
def _lq(bounds, horizon=8, bilinear=False):
    import casadi as ca

    A = np.array([[1.0, 0.1], [0.0, 1.0]])
    B = np.array([[0.005], [0.1]])
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    rhs = ca.mtimes(ca.DM(A), s) + ca.mtimes(ca.DM(B), w)
    if bilinear:
        rhs = rhs + w * ca.mtimes(ca.DM([[0.0, 0.0], [0.05, 0.0]]), s)
    f = ca.Function("f", [s, w], [rhs])
    return kc.OptimalControlProblem(f, horizon, np.diag([1.0, 0.1]), [[0.01]], bounds=bounds)


_TRANSCRIPTIONS = {
    "condensed": lambda ocp, vb: ocp.condensed_qp(variable_bounds=vb),
    "scheduled": lambda ocp, vb: ocp.scheduled_qp(variable_bounds=vb),
    "rti": lambda ocp, vb: ocp.real_time_iteration(variable_bounds=vb),
    "rti-multiple": lambda ocp, vb: ocp.real_time_iteration(shooting="multiple", variable_bounds=vb),
    "sqp": lambda ocp, vb: ocp.sequential_qp(variable_bounds=vb),
    "single": lambda ocp, vb: ocp.single_shooting(variable_bounds=vb),
    "multiple": lambda ocp, vb: ocp.multiple_shooting(variable_bounds=vb),
}


def _solve(name, tr, ocp, s0):
    L = ocp.horizon
    if name == "scheduled":
        return tr.solve(s0, np.tile(s0, (L, 1)))
    if name.startswith("rti"):
        W = np.zeros((L, 1))
        return tr.step(s0, W, ocp.rollout(s0, W) if name == "rti-multiple" else None)
    return tr.solve(s0)


@pytest.mark.parametrize("name", sorted(_TRANSCRIPTIONS))
def test_set_input_bounds_equals_a_problem_built_with_those_bounds(name):
    """Moving the box of a variable-bounds transcription gives the transcription built with it."""
    s0 = np.array([1.0, -0.5])
    moved = (np.array([-0.25]), np.array([0.55]))  # binding: the free answer starts near −0.6
    ref = _solve(name, _TRANSCRIPTIONS[name](_lq(moved), False), _lq(moved), s0)
    ocp = _lq((-0.4, 0.4))
    tr = _TRANSCRIPTIONS[name](ocp, True)
    before = _solve(name, tr, ocp, s0)
    tr.set_bounds(*moved)
    sol = _solve(name, tr, ocp, s0)
    assert ref.success and sol.success, (ref.status, sol.status)
    tol = 1e-5 if name in ("single", "multiple") else 1e-10
    np.testing.assert_allclose(sol.W, ref.W, atol=tol)
    assert sol.W.min() >= moved[0][0] - tol and abs(sol.W.min() - moved[0][0]) < 1e-5  # binds
    assert before.W.min() < moved[0][0] - 0.1
    # the default box is the problem's own, and a fixed-bounds transcription refuses to move it
    fixed = _TRANSCRIPTIONS[name](ocp, False)
    np.testing.assert_allclose(_solve(name, fixed, ocp, s0).W, before.W, atol=tol)
    with pytest.raises(ValueError, match="variable_bounds=True"):
        fixed.set_bounds(*moved)
    with pytest.raises(ValueError, match="lower bound"):
        tr.set_bounds([1.0], [0.0])
    with pytest.raises(kc.ShapeError):
        tr.set_bounds([0.0, 0.0], [1.0, 1.0])


# ------------------------------------------------------------------ offset_free on the MPCs
A_P = np.array([[1.0, 0.1], [-0.05, 0.98]])
B_P = np.array([[0.0], [0.1]])
D_TRUE = np.array([0.4])


@pytest.fixture(scope="module")
def exact_linear():
    from conftest import linear_dataset

    return kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(linear_dataset(A_P, B_P), goal=[0.0, 0.0])


def _closed_loop(ctrl, steps=300, x0=(0.5, -0.3)):
    """The plant is the model's system with a constant input disturbance D_TRUE."""
    ctrl.reset()
    x, us = np.array(x0, float), []
    for _ in range(steps):
        u = ctrl(x)
        us.append(u)
        x = A_P @ x + B_P @ (u + D_TRUE)
    return x, np.array(us)


def _builders():
    Q, R = np.diag([1.0, 0.1]), [[0.01]]
    return {
        "linear-mpc": lambda mdl, of, b: kc.LinearMPC(mdl, 10, Q, R, bounds=b, offset_free=of),
        "nmpc-rti-relift": lambda mdl, of, b: kc.NonlinearMPC(mdl, 10, Q, R, bounds=b,
                                                              prediction="relift", offset_free=of),
        "nmpc-rti-lifted": lambda mdl, of, b: kc.NonlinearMPC(mdl, 10, Q, R, bounds=b,
                                                              prediction="lifted", offset_free=of),
        "nmpc-sqp": lambda mdl, of, b: kc.NonlinearMPC(mdl, 10, Q, R, bounds=b, mode="sqp",
                                                       offset_free=of),
        # the filter in the lift (the default filters the state read-out)
        "linear-mpc-lifted-filter": lambda mdl, of, b: kc.LinearMPC(
            mdl, 10, Q, R, bounds=b, offset_free=of and kc.controllers.DisturbanceEstimator(
                mdl, prediction="lifted")),
        "nmpc-relift-lifted-filter": lambda mdl, of, b: kc.NonlinearMPC(
            mdl, 10, Q, R, bounds=b, prediction="relift", offset_free=of and
            kc.controllers.DisturbanceEstimator(mdl, prediction="lifted")),
    }


@pytest.mark.parametrize("name", sorted(_builders()))
def test_offset_free_removes_the_offset_of_a_constant_input_disturbance(exact_linear, name):
    """Without it the loop settles where the closed-form LQR loop does, x = (I − A + BK)⁻¹ B d;
    with it at the goal, with d̂ = d and u = −d, inside the bounds."""
    make = _builders()[name]
    bounds = (-2.0, 2.0)  # never binding at the steady state
    x_off, _ = _closed_loop(make(exact_linear, False, bounds))
    K = kc.LQR(exact_linear, np.diag([1.0, 0.1]), [[0.01]]).K_
    x_lqr = np.linalg.solve(np.eye(2) - A_P + B_P @ K, B_P @ D_TRUE)
    np.testing.assert_allclose(x_off, x_lqr, atol=1e-6)
    assert np.abs(x_off).max() > 0.05  # a real offset
    ctrl = make(exact_linear, True, bounds)
    x_on, us = _closed_loop(ctrl)
    np.testing.assert_allclose(x_on, 0.0, atol=1e-6)
    np.testing.assert_allclose(ctrl.disturbance_, D_TRUE, atol=1e-6)
    np.testing.assert_allclose(us[-1], -D_TRUE, atol=1e-6)
    assert us.min() >= bounds[0] and us.max() <= bounds[1]
    U = ctrl.plan_[1]
    np.testing.assert_allclose(U[0], us[-1], atol=1e-12)  # the plan is in input units


@pytest.mark.parametrize("name", ["linear-mpc", "nmpc-rti-lifted"])
def test_offset_free_keeps_the_true_bounds_when_the_box_moves(exact_linear, name):
    """A disturbance that pushes the holding input to the bound: the applied input never leaves
    the box although the model's effective input box moved by d̂ every sample."""
    make = _builders()[name]
    ctrl = make(exact_linear, True, (-0.45, 0.45))
    _, us = _closed_loop(ctrl, x0=(1.5, 1.0))
    assert us.min() >= -0.45 and us.max() <= 0.45
    assert us.min() < -0.449  # it binds on the way
    assert ctrl.n_failures_ == 0


def test_offset_free_bilinear_linear_mpc():
    """A bilinear model of a bilinear system: the scheduled QP with the moving box, offset-free."""
    H = np.array([[[0.0, 0.0], [0.2, 0.0]]])
    rng = np.random.default_rng(0)
    S, U = [], []
    for _ in range(8):
        x = rng.normal(size=2)
        xs, us = [x], 0.5 * rng.normal(size=(30, 1))
        for u in us:
            x = A_P @ x + B_P @ u + u[0] * H[0] @ x
            xs.append(x)
        S.append(np.array(xs))
        U.append(us)
    mdl = kc.KoopmanModel(kc.Identity(), form="bilinear", u0=[0.0]).fit(
        kc.Dataset.from_trajectories(S, U), goal=[0.0, 0.0])
    ctrl = kc.LinearMPC(mdl, 10, np.diag([1.0, 0.1]), [[0.01]], bounds=(-2, 2), offset_free=True)
    x = np.array([0.5, -0.3])
    for _ in range(300):
        u = ctrl(x)
        x = A_P @ x + B_P @ (u + D_TRUE) + (u + D_TRUE)[0] * H[0] @ x
    np.testing.assert_allclose(x, 0.0, atol=1e-6)
    np.testing.assert_allclose(ctrl.disturbance_, D_TRUE, atol=1e-6)


def test_offset_free_bad_input(exact_linear):
    from koopctl.controllers import DisturbanceEstimator
    from conftest import linear_dataset

    Q, R = np.diag([1.0, 0.1]), [[0.01]]
    with pytest.raises(TypeError, match="offset_free must be True, False or"):
        kc.LinearMPC(exact_linear, 5, Q, R, offset_free="yes")
    other = kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(linear_dataset(A_P, B_P, seed=1),
                                                          goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="built on this controller's model"):
        kc.LinearMPC(exact_linear, 5, Q, R, offset_free=DisturbanceEstimator(other))
    ok = kc.LinearMPC(exact_linear, 5, Q, R, offset_free=DisturbanceEstimator(
        exact_linear, disturbance_noise=[1e-2], measurement_noise=[1e-4, 1e-4]))
    assert ok.estimator.disturbance_noise[0, 0] == 1e-2
    with pytest.raises(kc.ShapeError, match="measurement_noise"):
        DisturbanceEstimator(exact_linear, measurement_noise=np.eye(3))
    # a model whose input does nothing: the disturbance is not observable
    dead = kc.KoopmanModel(kc.Identity(), u0=[0.0]).fit(linear_dataset(A_P, np.zeros((2, 1))),
                                                         goal=[0.0, 0.0])
    with pytest.raises(ValueError, match="input does not act.*offset_free=False"):
        kc.NonlinearMPC(dead, 5, Q, R, terminal="stage", offset_free=True)
    with pytest.raises(ValueError, match="input does not act.*offset_free=False"):
        kc.LinearMPC(dead, 5, Q, R, terminal="stage", offset_free=True)
    # no one-Function step (export) for an offset-free controller yet: a clear refusal
    with pytest.raises(NotImplementedError, match="offset-free"):
        ok.export("unused_folder")


@pytest.mark.parametrize("kind", ["linear-mpc", "nmpc-rti-lifted"])
def test_offset_free_compiled_equals_interpreted(exact_linear, kind):
    from koopctl.controllers import codegen

    if codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    make = _builders()[kind]
    ref = make(exact_linear, True, (-2.0, 2.0))
    if kind == "linear-mpc":
        comp = kc.LinearMPC(exact_linear, 10, np.diag([1.0, 0.1]), [[0.01]], bounds=(-2.0, 2.0),
                            offset_free=True, compile=True)
    else:
        comp = kc.NonlinearMPC(exact_linear, 10, np.diag([1.0, 0.1]), [[0.01]], bounds=(-2.0, 2.0),
                               prediction="lifted", offset_free=True, compile=True)
    assert comp.compiled_ and "fused sample" not in comp.compiled_parts_
    _, u_ref = _closed_loop(ref, steps=60)
    _, u_comp = _closed_loop(comp, steps=60)
    np.testing.assert_allclose(u_comp, u_ref, atol=1e-9)
