"""Defaults that build and failures that speak (issue 17): the terminal-weight fallback, the
failure counts and warnings, the pre-stabilised condensed QP and the certificate."""
import shutil
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest
import scipy.linalg

import koopctl as kc
from koopctl.controllers import LinearMPC, NonlinearMPC, OptimalControlProblem, solve_dare, unstable_modes
from koopctl.controllers.ocp import _box_residual_mx

from conftest import linear_dataset

ROOT = Path(__file__).resolve().parents[1]

# x1⁺ = 1.2 x1 (the input never reaches it: unstable and unreachable), x2⁺ = 0.3 x1 + 0.5 x2 + u
A_UNREACH = np.array([[1.2, 0.0], [0.3, 0.5]])
B_UNREACH = np.array([[0.0], [1.0]])


@pytest.fixture(scope="module")
def unreachable_model():
    data = linear_dataset(A_UNREACH, B_UNREACH, n_traj=4, T=12, seed=3)
    return kc.KoopmanModel(kc.Identity()).fit(data, goal=np.zeros(2))


def test_dare_error_names_the_unreachable_eigenvalue_and_the_remedies():
    control = pytest.importorskip("control")
    with pytest.raises(Exception):  # python-control agrees: no stabilising solution
        control.dare(A_UNREACH, B_UNREACH, np.eye(2), np.eye(1))
    with pytest.raises(kc.SolverError, match=r"\|λ\| 1\.2, reachability 0\.0e\+00.*terminal='stage'"):
        solve_dare(A_UNREACH, B_UNREACH, np.eye(2), np.eye(1))
    (lam, mu), = unstable_modes(A_UNREACH, B_UNREACH)
    assert lam == pytest.approx(1.2) and mu == pytest.approx(0.0, abs=1e-15)


def test_dare_on_the_stabilisable_part_equals_the_reduced_dare():
    Q, R = np.diag([2.0, 1.0]), np.array([[0.5]])
    sol = solve_dare(A_UNREACH, B_UNREACH, Q, R, drop_unreachable=True)
    np.testing.assert_allclose(sol.dropped, [1.2])
    # independent: the reachable, A-invariant subspace is span(e2); its DARE is scalar
    p = scipy.linalg.solve_discrete_are(np.array([[0.5]]), np.array([[1.0]]), np.array([[1.0]]), R)
    np.testing.assert_allclose(sol.P, np.diag([0.0, p[0, 0]]), atol=1e-12)
    np.testing.assert_allclose(sol.K, [[0.0, 0.5 * p[0, 0] / (0.5 + p[0, 0])]], atol=1e-12)


def test_default_terminal_falls_back_to_the_stage_weight(unreachable_model):
    m = unreachable_model
    Q, R = np.diag([1.0, 2.0]), np.array([[0.1]])
    with pytest.warns(kc.TerminalWeightWarning, match=r"\|λ\| 1\.2.*terminal='stage'"):
        ctrl = LinearMPC(m, 8, Q, R, bounds=([-1.0], [1.0]))
    assert ctrl.ocp.dare is None
    np.testing.assert_allclose(ctrl.ocp.P, m.C_.T @ Q @ m.C_, atol=1e-12)  # Q_lift = CᵀQC
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        stage = LinearMPC(m, 8, Q, R, bounds=([-1.0], [1.0]), terminal="stage")
    np.testing.assert_array_equal(ctrl.transcription.H, stage.transcription.H)
    x = np.array([0.2, -0.4])
    np.testing.assert_array_equal(ctrl(x), stage(x))
    assert ctrl.last_success
    for prediction in ("relift", "lifted"):
        with pytest.warns(kc.TerminalWeightWarning):
            nl = NonlinearMPC(m, 8, Q, R, bounds=([-1.0], [1.0]), prediction=prediction)
        assert nl.P_ is None
        np.testing.assert_allclose(nl.ocp.P, Q)  # the stage weight on the state (or C z)
        nl(x)
        assert nl.last_success
    with pytest.raises(kc.SolverError, match=r"LQR.*\|λ\| 1\.2.*Remedies"):
        kc.LQR(m, Q, R)


def test_failure_counts_and_warning_on_a_controller_forced_to_fail(unreachable_model):
    m = unreachable_model
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kc.TerminalWeightWarning)
        bad = LinearMPC(m, 8, np.eye(2), [[0.1]], bounds=([-1.0], [1.0]),
                        solver_options={"daqp": {"iter_limit": 1}})
    x = np.array([0.3, 0.8])
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.SolverFailureWarning)
        for _ in range(kc.controllers.base.FAILURE_WARN_MIN_CALLS - 1):
            bad(x)
    assert bad.n_calls_ == bad.n_failures_ == kc.controllers.base.FAILURE_WARN_MIN_CALLS - 1
    with pytest.warns(kc.SolverFailureWarning, match="20 of 20 solves since reset failed"):
        bad(x)
    assert bad.failure_rate_ == 1.0
    with warnings.catch_warnings():  # once per reset
        warnings.simplefilter("error", kc.SolverFailureWarning)
        bad(x)
    bad.reset()
    assert (bad.n_calls_, bad.n_failures_, bad.failure_rate_) == (0, 0, 0.0)


@pytest.mark.parametrize("kind", ["LinearMPC", "NonlinearMPC"])
@pytest.mark.parametrize("path", ["pendulum_dkrc", "pendulum_dkrc_bilinear"])
def test_no_failure_warning_on_the_shipped_pendulum_models(kind, path):
    env = kc.make_env("Pendulum-v1")
    model = kc.load(ROOT / "models" / path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.KoopctlWarning)
        cls = LinearMPC if kind == "LinearMPC" else NonlinearMPC
        ctrl = cls(model, 30, env.Q, env.R, bounds=env.bounds)
        df = kc.evaluate(env, ctrl, seeds=[0, 1], steps=60, progress=False)
    assert (df["failure_rate"] <= 0.05).all()
    assert ctrl.n_calls_ == 60
    if kind == "LinearMPC":  # well conditioned: the QP the pendulum always had (bit for bit)
        assert getattr(ctrl.transcription, "K_pre", None) is None
        assert not getattr(ctrl.transcription, "prestabilised", False)


def _unstable_ocp(lam=2.0, horizon=30):
    s, w = ca.SX.sym("s", 1), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [lam * s + w])
    return OptimalControlProblem(f, horizon, np.eye(1), 0.1 * np.eye(1), terminal="stage",
                                 bounds=([-1.0], [1.0]))


def test_prestabilised_condensed_qp_solves_what_daqp_could_not():
    ocp = _unstable_ocp()
    with pytest.warns(kc.ConditioningWarning, match="a horizon of at most 16"):
        plain = ocp.condensed_qp(prestabilise=False)  # (the build says so)
    assert not plain.condition_number < 1e16  # 2^60 growth: H is not PD in double precision
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.ConditioningWarning)
        auto = ocp.condensed_qp()
    assert auto.K_pre is not None and auto.condition_number < 1e3
    # independent: the sparse (multiple-shooting) QP, solved by HPIPM's Riccati recursion
    ref = ocp.multiple_shooting(solver="hpipm")
    for s0 in (0.3, -0.45, 0.05):  # states the bounded input can still hold
        before = plain.solve([s0])
        assert not before.success
        after = auto.solve([s0])
        assert after.success and after.kkt_residual <= 1e-6
        truth = ref.solve([s0])
        assert truth.success
        np.testing.assert_allclose(after.W, truth.W, atol=1e-7)
        assert after.cost == pytest.approx(truth.cost, rel=1e-8)
        assert np.abs(after.W).max() <= 1.0


def test_a_well_conditioned_qp_is_not_prestabilised():
    ocp = _unstable_ocp(lam=1.05, horizon=10)
    auto, plain = ocp.condensed_qp(), ocp.condensed_qp(prestabilise=False)
    assert auto.K_pre is None and auto.condition_number == plain.condition_number
    for s0 in (0.3, -2.0):
        np.testing.assert_array_equal(auto.solve([s0]).W, plain.solve([s0]).W)


def test_the_certificate_rejects_a_non_finite_answer():
    w, g = ca.MX.sym("w", 2), ca.MX.sym("g", 2)
    f = ca.Function("r", [w, g], [_box_residual_mx(w, ca.DM.eye(2), g, ca.DM([-1, -1]), ca.DM([1, 1]))])
    assert float(f([0.5, -1.0], [-0.5, 2.0])) == 0.0  # the exact minimiser
    for bad in ([np.nan, 0.0], [np.inf, 0.0]):
        assert np.isnan(float(f(bad, [0.0, 0.0])))
    assert np.isnan(float(f([0.0, 0.0], [np.nan, 0.0])))


@pytest.mark.skipif(not any(shutil.which(c) for c in ("cc", "gcc", "clang")), reason="no C compiler")
def test_compiled_prestabilised_linear_mpc_equals_the_interpreted_one(tmp_path, monkeypatch):
    monkeypatch.setenv("KOOPCTL_CACHE", str(tmp_path / "koopctl_cache"))  # never ~/.cache
    monkeypatch.setenv("KOOPCTL_CFLAGS", "-O0")
    A = np.array([[2.0, 0.0], [0.3, 0.5]])  # unstable and reachable: 2^80 growth over L = 40
    data = linear_dataset(A, np.array([[1.0], [0.5]]), n_traj=4, T=12, seed=3)
    m = kc.KoopmanModel(kc.Identity()).fit(data, goal=np.zeros(2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.KoopctlWarning)
        kw = dict(bounds=([-1.0], [1.0]), terminal="stage")
        interp = LinearMPC(m, 40, np.eye(2), [[0.1]], **kw)
        comp = LinearMPC(m, 40, np.eye(2), [[0.1]], compile=True, **kw)
    assert interp.transcription.K_pre is not None and comp.compiled_
    x = np.array([0.2, -0.3])
    for _ in range(6):
        u = interp(x)
        np.testing.assert_allclose(comp(x), u, rtol=0, atol=1e-12)
        assert interp.last_success and comp.last_success
        x = A @ x + np.array([1.0, 0.5]) * u[0]
    assert np.abs(x).max() < 0.05  # held at the origin


def _bilinear_ocp(lam, b=0.1, horizon=30):
    s, w = ca.SX.sym("s", 1), ca.SX.sym("w", 1)
    f = ca.Function("f", [s, w], [lam * s + w + b * w * s])  # bilinear: B(s) = 1 + b s
    return OptimalControlProblem(f, horizon, np.eye(1), 0.1 * np.eye(1), terminal="stage",
                                 bounds=([-1.0], [1.0]))


def test_scheduled_qp_warns_when_its_hessian_is_ill_conditioned():
    for lam, warns in ((2.0, True), (1.05, False)):
        ocp = _bilinear_ocp(lam)
        with warnings.catch_warnings(record=True) as rec:
            warnings.simplefilter("always")
            qp = ocp.scheduled_qp(prestabilise=False)
        got = [r for r in rec if issubclass(r.category, kc.ConditioningWarning)]
        assert bool(got) == warns, (lam, qp.condition_number)
        assert (qp.condition_number > 1e10) == warns
        if warns:
            assert "a horizon of at most 16" in str(got[0].message)
            assert "prestabilise=False" in str(got[0].message)


def test_prestabilised_scheduled_qp_solves_what_daqp_could_not():
    ocp = _bilinear_ocp(2.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kc.ConditioningWarning)
        plain = ocp.scheduled_qp(prestabilise=False)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.ConditioningWarning)
        auto = ocp.scheduled_qp()
    assert auto.prestabilised and not plain.prestabilised and auto.condition_number < 1e3
    # independent: at a frozen schedule s̄ the problem is time-invariant, s⁺ = 2 s + (1 + 0.1 s̄) w,
    # whose sparse QP HPIPM solves by its own Riccati recursion
    for s0, sbar in ((0.3, 0.0), (-0.45, 0.2), (0.05, -1.0)):
        s, w = ca.SX.sym("s", 1), ca.SX.sym("w", 1)
        f = ca.Function("f", [s, w], [2.0 * s + (1 + 0.1 * sbar) * w])
        lti = OptimalControlProblem(f, 30, np.eye(1), 0.1 * np.eye(1), terminal="stage",
                                    bounds=([-1.0], [1.0]))
        truth = lti.multiple_shooting(solver="hpipm").solve([s0])
        assert truth.success
        sched = np.full((30, 1), sbar)
        assert not plain.solve([s0], sched).success
        got = auto.solve([s0], sched)
        assert got.success and got.kkt_residual <= 1e-6
        np.testing.assert_allclose(got.W, truth.W, atol=1e-7)
        assert got.cost == pytest.approx(truth.cost, rel=1e-8)
        np.testing.assert_allclose(got.S[:, 0], truth.S[:, 0], atol=1e-7)


def test_prestabilised_scheduled_qp_equals_the_plain_one_where_both_work():
    # a well-conditioned time-varying problem, forced through the change of variables
    ocp = _bilinear_ocp(1.05, b=0.5, horizon=12)
    plain, forced = ocp.scheduled_qp(), ocp.scheduled_qp(prestabilise=True)
    assert not plain.prestabilised and forced.prestabilised
    rng = np.random.default_rng(0)
    for s0 in (0.3, -2.0, 1.5):
        sched = rng.uniform(-1.0, 1.0, size=(12, 1))
        a, b = plain.solve([s0], sched), forced.solve([s0], sched)
        assert a.success and b.success
        np.testing.assert_allclose(b.W, a.W, atol=1e-9)
        np.testing.assert_allclose(b.S, a.S, atol=1e-9)
        assert b.cost == pytest.approx(a.cost, rel=1e-9)
    # the Riccati gains decouple the stages: H_ν = diag(2 (R + B_k² P_{k+1})), P from numpy
    sched = rng.uniform(-1.0, 1.0, size=(12, 1))
    H = np.array(forced._pre_data([0.7], sched.T)[0])
    Bk = 1 + 0.5 * sched[:, 0]
    Pn, diag = 1.0, np.zeros(12)  # terminal "stage": P = Q = 1
    for k in reversed(range(12)):
        diag[k] = 2 * (0.1 + Bk[k] ** 2 * Pn)
        K = Bk[k] * Pn * 1.05 / (0.1 + Bk[k] ** 2 * Pn)
        Pn = 1.0 + 0.1 * K ** 2 + (1.05 - Bk[k] * K) ** 2 * Pn
    np.testing.assert_allclose(H, np.diag(diag), rtol=1e-10, atol=1e-10)


class _Scripted(kc.controllers.base.Controller):
    """A controller whose calls fail with the given statuses (None: a success)."""

    n_state, n_input = 1, 1

    def __init__(self, script):
        self.script = list(script)
        self._init_status()

    def _control(self, x):
        status = self.script[self.n_calls_]
        self.last_success = status is None
        self.last_status = "converged (step 1.0e-07 ≤ tol 1e-06)" if status is None else status
        return np.zeros(1)


def test_failure_warning_names_the_failed_statuses_not_the_last_one():
    """Two failure kinds early, then successes: the warning (raised on a successful call, whose
    status is "converged") counts the failed statuses, those differing only in numbers together."""
    n = kc.controllers.base.FAILURE_WARN_MIN_CALLS
    script = (["iteration limit: 50 SQP steps, last step 2.0e-03 > tol 1e-06",
               "iteration limit: 50 SQP steps, last step 7.5e-02 > tol 1e-06",
               "QP step 3 failed: SOLVER_RET_UNKNOWN"] + [None] * (n - 3))
    ctrl = _Scripted(script)
    with warnings.catch_warnings():
        warnings.simplefilter("error", kc.SolverFailureWarning)
        for _ in range(n - 1):
            ctrl(np.zeros(1))
    with pytest.warns(kc.SolverFailureWarning) as rec:
        ctrl(np.zeros(1))
    msg = str(rec[0].message)
    assert ctrl.last_success and "converged" in ctrl.last_status
    assert "3 of 20 solves since reset failed" in msg
    assert "converged" not in msg
    assert "'iteration limit: 50 SQP steps, last step 2.0e-03 > tol 1e-06' ×2" in msg
    assert "'QP step 3 failed: SOLVER_RET_UNKNOWN' ×1" in msg
    assert ctrl.failure_statuses_ == {script[0]: 1, script[1]: 1, script[2]: 1}
    ctrl.reset()
    assert ctrl.failure_statuses_ == {}


def test_group_statuses_counts_statuses_that_differ_only_in_numbers_together():
    from koopctl.controllers.base import group_statuses

    seq = ["step 2.0e-03 > tol", "QP failed", "step 7.5e-02 > tol", "step -1 > tol", 3, "QP failed"]
    got = group_statuses(seq)
    assert list(got.items()) == [("step 2.0e-03 > tol", 3), ("QP failed", 2), ("3", 1)]
    # a mapping of counts groups the same way as the sequence it counts
    assert group_statuses({"step 1 > tol": 2, "step 5e-3 > tol": 4, "QP failed": 1}) == \
        {"step 1 > tol": 6, "QP failed": 1}
