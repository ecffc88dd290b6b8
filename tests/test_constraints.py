"""State constraints (issue 18): rows G c(s) ≤ h in every transcription, the exact-penalty slack,
the MPCs' state_bounds / state_constraints, and evaluate's state_violations."""
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import koopctl as kc
from koopctl.controllers import OptimalControlProblem
from koopctl.controllers.constraints import constraint_rows

ROOT = Path(__file__).resolve().parents[1]
BILINEAR = ROOT / "models" / "pendulum_dkrc_bilinear"

A2 = np.array([[1.0, 0.1], [0.0, 1.0]])
B2 = np.array([[0.005], [0.1]])
S0 = np.array([1.0, 0.0])
BOUND = ([-10.0, -0.3], [10.0, 10.0])  # velocity ≥ −0.3 binds on the way from x = 1 to 0


def _dynamics(H=None):
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    f = ca.mtimes(ca.DM(A2), s) + ca.mtimes(ca.DM(B2), w)
    if H is not None:
        f = f + w * ca.mtimes(ca.DM(H), s)
    return ca.Function("f", [s, w], [f])


def _ocp(state_bounds=BOUND, H=None, terminal="dare", **kw):
    return OptimalControlProblem(_dynamics(H), 15, np.diag([1.0, 0.1]), [[0.01]],
                                 bounds=(-5, 5), state_bounds=state_bounds,
                                 terminal=terminal, **kw)


def _solve(ocp, name, s0):
    if name == "condensed":
        return ocp.condensed_qp(prestabilise=False).solve(s0)
    if name == "condensed_prestabilised":
        return ocp.condensed_qp(prestabilise=True).solve(s0)
    if name == "scheduled":
        return ocp.scheduled_qp().solve(s0, np.tile(s0, (ocp.horizon, 1)))
    if name in ("rti_single", "rti_multiple"):
        shooting = name.split("_")[1]
        W = np.zeros((ocp.horizon, 1))
        rti = ocp.real_time_iteration(shooting=shooting)
        return rti.step(s0, W, ocp.rollout(s0, W) if shooting == "multiple" else None,
                        line_search=shooting == "single")
    if name == "sqp":
        return ocp.sequential_qp().solve(s0)
    if name == "single_shooting":
        return ocp.single_shooting().solve(s0)
    if name == "multiple_shooting":
        return ocp.multiple_shooting().solve(s0)
    if name == "multiple_shooting_osqp":
        return ocp.multiple_shooting(solver="osqp").solve(s0)
    raise AssertionError(name)


TRANSCRIPTIONS = ["condensed", "condensed_prestabilised", "scheduled", "rti_single",
                  "rti_multiple", "sqp", "single_shooting", "multiple_shooting",
                  "multiple_shooting_osqp"]
# interior-point answers are within IPOPT's tolerance of the QP's
TOL = {"single_shooting": 5e-5, "multiple_shooting": 5e-5, "multiple_shooting_osqp": 5e-5}


@pytest.fixture(scope="module")
def reference():
    """The hard-constrained answer without slacks (soft=None), and the unconstrained one."""
    hard = _ocp(soft=None).condensed_qp(prestabilise=False).solve(S0)
    free = _ocp(state_bounds=None).condensed_qp(prestabilise=False).solve(S0)
    assert hard.success and free.success
    assert free.S[1:, 1].min() < -0.35          # the bound binds
    return hard


@pytest.mark.parametrize("name", TRANSCRIPTIONS)
def test_every_transcription_imposes_the_state_rows(name, reference):
    sol = _solve(_ocp(), name, S0)
    assert sol.success, sol.status
    assert sol.S[1:, 1].min() >= -0.3 - 1e-6
    assert sol.slack <= 1e-6                     # feasible: the exact penalty uses no slack
    np.testing.assert_allclose(sol.W, reference.W, atol=TOL.get(name, 1e-7))


def test_the_rows_agree_with_an_independent_condensing(reference):
    # the same QP written out in numpy (Γ from the matrix powers) and solved by scipy's SLSQP
    from scipy.optimize import minimize

    ocp = _ocp(soft=None)
    L, P = ocp.horizon, ocp.P
    Q, R = np.diag([1.0, 0.1]), 0.01

    def states(w):
        s, out = S0.copy(), [S0.copy()]
        for k in range(L):
            s = A2 @ s + B2[:, 0] * w[k]
            out.append(s)
        return np.array(out)

    # the states are affine in w: S(w) = S(0) + Γ w, so cost and rows have exact gradients
    base = states(np.zeros(L))
    Gam = np.stack([states(e) - base for e in np.eye(L)], axis=-1)   # (L+1, 2, L)
    W_stage = [Q] * L + [P]

    def cost(w):
        S = states(w)
        return float(sum(S[k] @ W_stage[k] @ S[k] for k in range(L + 1)) + R * w @ w)

    def grad(w):
        S = states(w)
        return sum(2 * Gam[k].T @ (W_stage[k] @ S[k]) for k in range(L + 1)) + 2 * R * w

    res = minimize(cost, np.zeros(L), jac=grad, method="SLSQP", bounds=[(-5, 5)] * L,
                   constraints={"type": "ineq", "fun": lambda w: states(w)[1:, 1] + 0.3,
                                "jac": lambda w: Gam[1:, 1, :]},
                   options={"ftol": 1e-12, "maxiter": 500})
    assert res.success
    np.testing.assert_allclose(reference.W[:, 0], res.x, atol=1e-4)


@pytest.mark.parametrize("name", ["condensed", "scheduled", "rti_single", "sqp",
                                  "multiple_shooting"])
def test_a_disturbed_state_uses_the_slack_instead_of_failing(name):
    # v = −1 < −0.3 and one input step moves v by at most 0.5: v_1 ≥ −0.5 is the best there is
    s1 = np.array([1.0, -1.0])
    sol = _solve(_ocp(), name, s1)
    assert sol.success, sol.status
    assert sol.slack == pytest.approx(0.2, abs=2e-6)
    assert sol.W[0, 0] == pytest.approx(5.0, abs=1e-5)
    # the slack is shared by the stages, so the plan may stay 0.2 outside; from the state it
    # reaches (v = −0.5) the rows are feasible again and the next plan uses no slack
    nxt = _solve(_ocp(), name, sol.S[1])
    assert nxt.success and nxt.slack <= 1e-6
    assert nxt.S[1:, 1].min() >= -0.3 - 1e-6


def test_hard_rows_without_slack_fail_from_a_disturbed_state():
    sol = _ocp(soft=None).condensed_qp().solve(np.array([1.0, -1.0]))
    assert not sol.success


def test_a_penalty_weight_too_small_is_not_exact():
    small = _ocp(soft=1e-3).condensed_qp().solve(S0)
    assert small.success and small.slack > 1e-3  # cheaper to violate than to obey
    assert _ocp().condensed_qp().solve(S0).slack <= 1e-9


def test_scheduled_rows_follow_the_schedule():
    # a bilinear step along a frozen schedule is the linear problem with B + H s̄
    H = np.array([[0.0, 0.0], [0.02, 0.0]])
    ocp = _ocp(H=H)
    sol = ocp.scheduled_qp().solve(S0, np.tile(S0, (15, 1)))
    Bf = B2 + H @ S0[:, None]
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [ca.mtimes(ca.DM(A2), s) + ca.mtimes(ca.DM(Bf), w)])
    lin = OptimalControlProblem(f, 15, np.diag([1.0, 0.1]), [[0.01]], bounds=(-5, 5),
                                state_bounds=BOUND, terminal=ocp.P)
    np.testing.assert_allclose(sol.W, lin.condensed_qp().solve(S0).W, atol=1e-9)


def test_general_rows_equal_the_bounds_they_spell():
    G, h = np.array([[0.0, -1.0]]), np.array([0.3])
    a = _ocp(state_bounds=None, state_constraints=(G, h)).condensed_qp().solve(S0)
    b = _ocp().condensed_qp().solve(S0)
    np.testing.assert_allclose(a.W, b.W, atol=1e-10)


def test_constraint_rows_validation():
    G, h = constraint_rows(([-1, -np.inf], [2, np.inf]), ([[1.0, 1.0]], [np.inf]), 2)
    np.testing.assert_array_equal(G, [[1, 0], [-1, 0]])   # infinite sides and rows dropped
    np.testing.assert_array_equal(h, [2, 1])
    assert constraint_rows(([-np.inf] * 2, [np.inf] * 2), None, 2) is None
    with pytest.raises(ValueError, match="lower bound .* above upper bound"):
        constraint_rows(([1, 0], [0, 1]), None, 2)
    with pytest.raises(kc.ShapeError, match=r"expected \(2,\)"):
        constraint_rows(([0, 0, 0], [1, 1, 1]), None, 2)
    with pytest.raises(kc.ShapeError, match=r"G must be \(r, 2\)"):
        constraint_rows(None, ([[1.0, 0.0, 0.0]], [1.0]), 2)
    with pytest.raises(kc.ShapeError, match=r"h must be \(1,\)"):
        constraint_rows(None, ([[1.0, 0.0]], [1.0, 2.0]), 2)
    with pytest.raises(ValueError, match="nothing satisfies"):
        constraint_rows(None, ([[1.0, 0.0]], [-np.inf]), 2)
    with pytest.raises(ValueError, match="soft must be a positive"):
        _ocp(soft=0.0)
    s = ca.SX.sym("s", 2)
    with pytest.raises(ValueError, match="affine"):
        _ocp(constraint_output=ca.Function("c", [s], [s ** 2]))


# ----------------------------------------------------------------------------------- the MPCs
@pytest.fixture(scope="module")
def env():
    return kc.make_env("Pendulum-v1")


@pytest.fixture(scope="module")
def bilinear():
    return kc.load(BILINEAR)


SPEED = 5.5
SPEED_BOUNDS = ([-np.inf, -np.inf, -SPEED], [np.inf, np.inf, SPEED])


def _mpc(kind, model, env, **kw):
    Q, R, b = env.Q, env.R, env.bounds
    if kind == "LinearMPC":
        return kc.LinearMPC(model, 30, Q, R, b, **kw)
    mode = {"NonlinearMPC": "rti", "NonlinearMPC-sqp": "sqp"}[kind]
    return kc.NonlinearMPC(model, 30, Q, R, b, mode=mode, **kw)


@pytest.mark.parametrize("kind", ["LinearMPC", "NonlinearMPC",
                                  pytest.param("NonlinearMPC-sqp", marks=pytest.mark.slow)])
def test_mpc_plants_stay_near_the_speed_bound(kind, bilinear, env):
    V = 4.0
    ctrl = _mpc(kind, bilinear, env, state_bounds=([-np.inf, -np.inf, -V], [np.inf, np.inf, V]))
    free = _mpc(kind, bilinear, env)
    df, tr = kc.evaluate(env, ctrl, seeds=[0], start="hanging", steps=60, progress=False,
                         return_trajectories=True)
    _, tr0 = kc.evaluate(env, free, seeds=[0], start="hanging", steps=60, progress=False,
                         return_trajectories=True)
    assert np.abs(tr0[0]["states"][:, 2]).max() > V + 1.0          # unconstrained: well above
    assert df["failure_rate"].iloc[0] <= 0.1
    np.testing.assert_array_equal(ctrl.state_constraints_[0], [[0, 0, 1], [0, 0, -1]])
    # the plant stays close to the bound (what the prediction promises, up to model error)
    assert np.abs(tr[0]["states"][:, 2]).max() <= V + 0.2
    assert df["max_state_violation"].iloc[0] == pytest.approx(
        max(0.0, np.abs(tr[0]["states"][1:, 2]).max() - V))


def test_mpc_plan_is_inside_the_rows_when_no_slack_is_used(bilinear, env):
    V = 5.2
    ctrl = _mpc("NonlinearMPC", bilinear, env,
                state_bounds=([-np.inf, -np.inf, -V], [np.inf, np.inf, V]))
    x = env.goal.copy()
    x[:2] = [-1.0, 0.0]
    x[2] = 5.0   # moving fast near the bottom: the unconstrained plan speeds up
    ctrl(x)
    assert ctrl.last_success and ctrl.last_slack <= 1e-9
    X, _ = ctrl.plan_
    assert np.abs(X[1:, 2]).max() <= V + 1e-6
    free = _mpc("NonlinearMPC", bilinear, env)
    free(x)
    assert np.abs(free.plan_[0][1:, 2]).max() > V + 0.1


def test_backoff_tightens_the_prediction_only(bilinear, env):
    ctrl = _mpc("NonlinearMPC", bilinear, env, state_bounds=SPEED_BOUNDS, backoff=0.5)
    x = np.array([-1.0, 0.0, 4.5])
    ctrl(x)
    # (the plan's states are the rollout of the line-searched inputs, not the linearisation)
    assert np.abs(ctrl.plan_[0][1:, 2]).max() <= SPEED - 0.5 + 1e-4
    np.testing.assert_array_equal(ctrl.state_constraints_[1], [SPEED, SPEED])
    with pytest.raises(ValueError, match="backoff"):
        _mpc("LinearMPC", bilinear, env, state_bounds=SPEED_BOUNDS, backoff=-0.1)


def test_a_row_the_read_out_cannot_see_is_refused(env):
    # Identity lift of a 3-state data set whose read-out is then zeroed in one row
    A = np.diag([0.9, 0.8, 0.7])
    B = np.array([[0.1], [0.0], [0.2]])
    from conftest import linear_dataset

    model = kc.KoopmanModel(kc.Identity()).fit(linear_dataset(A, B), goal=np.zeros(3))
    model.C_ = model.C_.copy()
    model.C_[1] = 0.0
    with pytest.raises(ValueError, match="read-out .* cannot see"):
        kc.LinearMPC(model, 5, np.eye(3), [[1.0]], state_bounds=([-1, -1, -1], [1, 1, 1]))
    kc.LinearMPC(model, 5, np.eye(3), [[1.0]], state_bounds=([-1, -np.inf, -1], [1, np.inf, 1]))


def test_mpc_bad_bounds(bilinear, env):
    with pytest.raises(kc.ShapeError, match=r"expected \(3,\)"):
        _mpc("LinearMPC", bilinear, env, state_bounds=([-1, -1], [1, 1]))
    with pytest.raises(ValueError, match="above upper bound"):
        _mpc("NonlinearMPC", bilinear, env, state_bounds=([0, 0, 6], [1, 1, 5]))
    with pytest.raises(kc.ShapeError, match=r"G must be \(r, 3\)"):
        _mpc("NonlinearMPC", bilinear, env, state_constraints=(np.eye(2), [1, 1]))


def test_evaluate_counts_the_plants_state_violations(env):
    class Push:
        """A constant torque with published rows, as the MPCs publish theirs."""
        state_constraints_ = (np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), np.array([1.0, 1.0]))

        def __call__(self, x):
            return np.array([2.0])

    df, tr = kc.evaluate(env, Push(), seeds=[0, 1], start="hanging", steps=80, progress=False,
                         return_trajectories=True)
    for k, t in enumerate(tr):
        speed = np.abs(t["states"][1:, 2])
        assert df["state_violations"].iloc[k] == int(np.sum(speed > 1.0 + 1e-9)) > 0
        assert df["max_state_violation"].iloc[k] == pytest.approx(speed.max() - 1.0)
    assert df["max_slack"].isna().all()
    wide = kc.evaluate(env, Push(), seeds=[0], start="hanging", steps=80, progress=False,
                       state_constraints=(np.array([[0.0, 0.0, 1.0]]), np.array([100.0])))
    assert wide["state_violations"].iloc[0] == 0 and wide["max_state_violation"].iloc[0] == 0.0


# ----------------------------------------------------------------------------------- compiled
from koopctl.controllers import codegen  # noqa: E402

needs_cc = pytest.mark.skipif(codegen.find_compiler() is None, reason="no C compiler on PATH")


@pytest.fixture()
def _cache(tmp_path, monkeypatch):
    monkeypatch.setenv("KOOPCTL_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("KOOPCTL_CFLAGS", "-O0")


@pytest.fixture(scope="module")
def poly(env):
    data = kc.collect(env, episodes=12, steps=60, seed=0)
    return {form: kc.KoopmanModel(kc.Polynomial(2), form=form).fit(data, goal=env.goal)
            for form in ("linear", "bilinear")}


def _closed_loop(ctrl, model, x0, T):
    step = model.to_casadi()["step"]
    ctrl.reset()
    X, U, plans, slacks = [], [], [], []
    x = np.asarray(x0, float)
    for _ in range(T):
        p = ctrl.plan_
        plans.append(None if p is None else p[1].copy())
        u = ctrl(x)
        X.append(x.copy()), U.append(u.copy()), slacks.append(ctrl.last_slack)
        x = np.array(step(x, u)).ravel()
    return np.array(X), np.array(U), plans, np.array(slacks)


@needs_cc
@pytest.mark.parametrize("kind,form", [("LinearMPC", "linear"), ("LinearMPC", "bilinear"),
                                       ("NonlinearMPC", "bilinear")])
def test_compiled_and_exported_steps_carry_the_rows(_cache, poly, env, tmp_path, kind, form):
    import os
    import subprocess

    model = poly[form]
    V = ([-np.inf, -np.inf, -1.0], [np.inf, np.inf, 1.0])   # binds on the way down from x0
    cls = kc.LinearMPC if kind == "LinearMPC" else kc.NonlinearMPC
    interp = cls(model, 6, env.Q, env.R, env.bounds, state_bounds=V)
    comp = cls(model, 6, env.Q, env.R, env.bounds, state_bounds=V, compile=True)
    x0 = np.array([np.cos(2.0), np.sin(2.0), 0.5])
    X, U, plans, slacks = _closed_loop(interp, model, x0, 20)
    free = cls(model, 6, env.Q, env.R, env.bounds)
    Xf, Uf, _, _ = _closed_loop(free, model, x0, 20)
    assert np.abs(U - Uf).max() > 1e-3                             # the rows change the inputs
    comp.reset()
    Uc, Sc = [], []
    for x in X:
        Uc.append(comp(x)), Sc.append(comp.last_slack)
    np.testing.assert_allclose(np.array(Uc), U, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(Sc), slacks, rtol=0, atol=1e-9)
    folder = interp.export(tmp_path / "step")
    libs = (folder / "build_args.txt").read_text().split()
    subprocess.run([codegen.find_compiler(), os.environ.get("KOOPCTL_CFLAGS", "-O2"), "-o", "demo",
                    "main.c", "koopctl_step.c", *libs], cwd=folder, check=True, capture_output=True)
    idx = [t for t in range(len(X)) if plans[t] is not None]
    lines = "\n".join(" ".join("%.17g" % v for v in np.r_[X[t], np.ravel(plans[t])]) for t in idx)
    out = subprocess.run([str(folder / "demo"), "--plan"], input=lines + "\n", capture_output=True,
                         text=True, check=True).stdout
    got = np.array([[float(v) for v in line.split()] for line in out.strip().splitlines()])
    np.testing.assert_allclose(got[:, :1], U[idx], rtol=0, atol=1e-9)
