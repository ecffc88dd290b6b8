"""Peers side by side (koopctl.peers, studies/peer_benchmark.py): the same problem, the same data.

The peers (do-mpc, pykoop; the extra ``peers``) are optional: tests that need one skip without
it, and a missing one is simulated by blocking its import (``sys.modules[name] = None``).
"""
import runpy
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import koopctl as kc
from koopctl import peers

from conftest import linear_dataset

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "peer_benchmark.py"


def _have(name):
    try:
        peers.import_peer(name)
        return True
    except kc.DependencyNotInstalled:
        return False


needs_dompc = pytest.mark.skipif(not _have("do-mpc"), reason="do-mpc is not installed (extra 'peers')")
needs_pykoop = pytest.mark.skipif(not _have("pykoop"), reason="pykoop is not installed (extra 'peers')")


def run_study(*args):
    old = sys.argv
    sys.argv = [str(STUDY), *map(str, args)]
    try:
        runpy.run_path(str(STUDY), run_name="__main__")
    finally:
        sys.argv = old


# ------------------------------------------------------------------------------ missing peers
@pytest.mark.parametrize("dist,module", [("do-mpc", "do_mpc"), ("pykoop", "pykoop"),
                                         ("pykoopman", "pykoopman")])
def test_blocked_peer_raises_one_line(monkeypatch, dist, module):
    monkeypatch.setitem(sys.modules, module, None)
    with pytest.raises(kc.DependencyNotInstalled) as err:
        peers.import_peer(dist)
    msg = str(err.value)
    assert "\n" not in msg and msg.startswith(f"{dist} is not available") and "koopctl[peers]" in msg
    assert isinstance(err.value, ImportError)


def test_unknown_peer_names_the_known_ones():
    with pytest.raises(ValueError, match="known peers: do-mpc"):
        peers.import_peer("acados")


def test_study_skips_missing_peers_in_one_line(tmp_path, monkeypatch, capsys):
    for module in ("do_mpc", "pykoop", "pykoopman", "stable_baselines3"):
        monkeypatch.setitem(sys.modules, module, None)
    run_study("--quick", "--no-progress", "--out", tmp_path, "--parts", "ident", "learning")
    out = capsys.readouterr()
    assert "Traceback" not in out.out + out.err
    skips = [line for line in out.out.splitlines() if line.startswith("skip:")]
    for dist in ("pykoop", "pykoopman", "stable-baselines3"):
        assert any(line.startswith(f"skip: {dist} is not available") for line in skips), (dist, skips)
    ident = pd.read_csv(tmp_path / "ident.csv")
    assert list(ident.tool) == ["koopctl"]  # koopctl's own row still there
    assert (tmp_path / "learning_curves.png").is_file()  # the curves already in the repo, plotted


# --------------------------------------------------------------------------- the same problem
@pytest.fixture(scope="module")
def bilinear():
    return kc.make_env("Pendulum-v1"), kc.load(ROOT / "models" / "pendulum_dkrc_bilinear")


@needs_dompc
def test_dompc_solves_koopctls_problem_bilinear(bilinear):
    """do-mpc on NonlinearMPC's OCP: from states near the goal (one minimum) the plans agree with
    koopctl's converged solve, and do-mpc's own objective equals koopctl's cost of its plan."""
    env, model = bilinear
    ref = kc.NonlinearMPC(model, 6, env.Q, env.R, env.bounds, terminal="stage",
                          mode="converged")
    dm = peers.DoMPCController(ref.ocp, state_map=model.to_casadi()["lift"], u0=model.u0_)
    cost = ref.ocp.stage_costs()
    for x in (np.array([np.cos(0.3), np.sin(0.3), 0.5]), np.array([np.cos(-0.5), np.sin(-0.5), -0.5])):
        ref.reset(), dm.reset()
        uk, ud = ref(x), dm(x)
        assert dm.last_success and ref.last_success
        (_, Uk), (_, Ud) = ref.plan_, dm.plan_
        assert np.abs(Uk - Ud).max() < 1e-4
        assert abs(uk[0] - ud[0]) < 1e-5
        z0 = dm.ocp_state(x)
        W = Ud - model.u0_
        J = float(cost(ref.ocp.rollout(z0, W).T, W.T))  # koopctl's formulation at do-mpc's plan
        assert J == pytest.approx(dm.objective(), rel=1e-9)
        assert np.all(ud >= env.bounds[0]) and np.all(ud <= env.bounds[1])


@needs_dompc
def test_dompc_equals_linear_mpc_on_a_qp(pendulum_data):
    """On a linear lift the problem is a convex QP: do-mpc's IPOPT (default and qp_friendly) and
    koopctl's condensed QP give the same plan from a hanging state, where the bounds bind."""
    env, (train, _, _) = pendulum_data
    model = kc.KoopmanModel(kc.Polynomial(2)).fit(train, goal=env.goal)
    bounds = (np.array([-1.0]), np.array([1.0]))  # narrower than the env's, so that they bind
    lin = kc.LinearMPC(model, 12, env.Q, env.R, bounds, terminal="stage")
    nl = kc.NonlinearMPC(model, 12, env.Q, env.R, bounds, terminal="stage", prediction="lifted")
    lift = model.to_casadi()["lift"]
    x = np.array([np.cos(np.pi - 0.2), np.sin(np.pi - 0.2), 0.3])
    lin.reset()
    lin(x)
    _, Ul = lin.plan_
    assert np.isclose(np.abs(Ul), 1.0).any()  # a bound binds: an active-set answer to match
    cost = nl.ocp.stage_costs()
    z0 = np.array(lift(x)).ravel()

    def J(U):
        W = U - model.u0_
        return float(cost(nl.ocp.rollout(z0, W).T, W.T))

    for qp in (False, True):
        dm = peers.DoMPCController(nl.ocp, state_map=lift, u0=model.u0_, qp_friendly=qp)
        dm(x)
        _, Ud = dm.plan_
        # IPOPT's interior point stops ~1e-5 inside an active bound (its default tol 1e-8)
        assert np.abs(Ul - Ud).max() < 1e-4, qp
        assert J(Ul) <= J(Ud) <= J(Ul) * (1 + 1e-6), qp  # the QP's minimum, reached by both
    with pytest.raises(ValueError, match="linear-quadratic"):
        bil = kc.KoopmanModel(kc.Polynomial(2), form="bilinear").fit(train, goal=env.goal)
        peers.DoMPCController(kc.NonlinearMPC(bil, 5, env.Q, env.R, env.bounds).ocp,
                              qp_friendly=True)


@needs_dompc
def test_dompc_controller_rejects_bad_input(bilinear):
    env, model = bilinear
    ocp = kc.NonlinearMPC(model, 4, env.Q, env.R, env.bounds, terminal="stage").ocp
    with pytest.raises(TypeError, match="OptimalControlProblem"):
        peers.DoMPCController("ocp")
    with pytest.raises(kc.ShapeError, match=r"OCP's state \(24, 1\)"):
        peers.DoMPCController(ocp, state_map=_identity(3))


def _identity(n):
    import casadi as ca
    x = ca.SX.sym("x", n)
    return ca.Function("id", [x], [x])


# ------------------------------------------------------------------------------------ pykoop
@needs_pykoop
def test_pykoop_adapter_recovers_a_linear_system():
    """Degree-1 lift (the state): pykoop's EDMD through the adapter recovers A and B exactly and
    predicts what the system does."""
    A = np.array([[0.9, 0.1], [-0.2, 0.8]])
    B = np.array([[0.0], [0.5]])
    data = linear_dataset(A, B, n_traj=5, T=30)
    pk = peers.fit_pykoop_edmd(data, order=1)
    assert np.allclose(pk.A_, A, atol=1e-10) and np.allclose(pk.B_, B, atol=1e-10)
    rmse = kc.metrics.prediction_rmse(pk, data, horizons=(10,), stride=5)
    assert rmse[10].max() < 1e-9
    assert pk.fit_time_s > 0


@needs_pykoop
def test_pykoop_lift_equals_koopctls_polynomial(pendulum_data):
    env, (train, _, test) = pendulum_data
    pk = peers.fit_pykoop_edmd(train, order=3)
    m = kc.KoopmanModel(kc.Polynomial(3)).fit(train, goal=env.goal)
    X = np.vstack(test.states)
    assert peers.feature_mismatch(pk.lift(X), m.dictionary_.transform(X)) < 1e-12
    assert peers.feature_mismatch(pk.lift(X), m.dictionary_.transform(X)[:, ::-1]) < 1e-12
    assert peers.feature_mismatch(pk.lift(X), m.dictionary_.transform(X) + 1e-3) > 5e-4
    assert peers.feature_mismatch(pk.lift(X)[:, :5], m.dictionary_.transform(X)) == np.inf


# ------------------------------------------------------------------------- the study, quick
@needs_dompc
@needs_pykoop
def test_peer_benchmark_quick(tmp_path):
    run_study("--quick", "--no-progress", "--out", tmp_path, "--parts", "mpc", "ident")
    s = pd.read_csv(tmp_path / "mpc_summary.csv")
    assert {"do-mpc default (IPOPT)", "do-mpc qp_friendly (IPOPT)", "LinearMPC",
            "NonlinearMPC rti"} <= set(s.controller)
    assert np.isfinite(s[["median_wall_ms", "p95_cpu_ms", "mean_return"]].to_numpy()).all()
    lin = s[s.model == "EDMD-RBF21 linear"].set_index("controller")
    # one QP, four solvers: the same closed loop
    assert np.ptp(lin["mean_return"]) < 1e-3 * abs(lin["mean_return"]).max()
    same = pd.read_csv(tmp_path / "mpc_same_problem.csv")
    assert (same.max_plan_diff < 1e-4).all()
    assert np.allclose(same.objective_dompc_by_koopctl, same.objective_dompc_own, rtol=1e-8)
    steps = pd.read_csv(tmp_path / "mpc_steps.csv")
    assert len(steps) == len(s) * 12
    ident = pd.read_csv(tmp_path / "ident.csv")
    assert {"koopctl", "pykoop"} <= set(ident.tool)
    assert (tmp_path / "mpc_step_time.png").stat().st_size > 10_000
    assert (tmp_path / "ident_rmse.png").stat().st_size > 5_000
    import json
    run = json.loads((tmp_path / "run_mpc.json").read_text())
    assert run["peers"]["do-mpc"] and run["peers"]["pykoop"]
    assert len(run["commit"]) == 40 or run["commit"] == "unknown"
