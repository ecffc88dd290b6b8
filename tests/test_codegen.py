"""Compiled controllers (compile=True) and exported C steps, checked against the interpreted controllers."""
import os
import subprocess
import warnings
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import koopctl as kc
from koopctl.controllers import codegen

ROOT = Path(__file__).resolve().parents[1]
HAS_CC = codegen.find_compiler() is not None
needs_cc = pytest.mark.skipif(not HAS_CC, reason="no C compiler (cc, gcc, clang) on PATH")


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    """Compiled libraries go to a per-session temporary cache, never into the repo or ~/.cache;
    built without optimisation (seconds less per test, the same numbers)."""
    monkeypatch.setenv("KOOPCTL_CACHE", str(tmp_path_factory.getbasetemp() / "koopctl_cache"))
    monkeypatch.setenv("KOOPCTL_CFLAGS", "-O0")


@pytest.fixture(scope="module")
def pendulum():
    """Pendulum-v1, a small seeded data set, and Polynomial(2) models in both forms (N = 9)."""
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=12, steps=60, seed=0)
    models = {form: kc.KoopmanModel(kc.Polynomial(2), form=form).fit(data, goal=env.goal)
              for form in ("linear", "bilinear")}
    return env, models


def _make(kind, model, env, compile, horizon=6, **kw):
    Q, R, b = env.Q, env.R, env.bounds
    if kind == "LQR":
        return kc.LQR(model, Q, R, b, compile=compile)
    cls = kc.LinearMPC if kind == "LinearMPC" else kc.NonlinearMPC
    return cls(model, horizon, Q, R, b, compile=compile, **kw)


def _record(ctrl, model, x0, T):
    """States, previous plans (None before the first call) and inputs of a closed loop on the model."""
    step = model.to_casadi()["step"]
    ctrl.reset()
    X, plans, U = [], [], []
    x = np.asarray(x0, float)
    for _ in range(T):
        p = getattr(ctrl, "plan_", None)
        plans.append(None if p is None else p[1].copy())
        u = ctrl(x)
        X.append(x.copy())
        U.append(u.copy())
        x = np.array(step(x, u)).ravel()
    return np.array(X), plans, np.array(U)


X0 = np.array([np.cos(2.0), np.sin(2.0), 0.5])


# ----------------------------------------------------------------------------------- machinery
def test_cache_dir_from_environment(tmp_path, monkeypatch):
    monkeypatch.setenv("KOOPCTL_CACHE", str(tmp_path / "c"))
    assert codegen.cache_dir() == tmp_path / "c" and (tmp_path / "c").is_dir()


@needs_cc
def test_compile_function_is_cached_by_source(tmp_path):
    x = ca.SX.sym("x", 2)
    f = ca.Function("twice", [x], [2 * x + ca.sin(x)])
    g = codegen.compile_function(f, cache=tmp_path)
    v = np.array([0.3, -1.2])
    assert np.array_equal(np.array(g(v)), np.array(f(v)))
    libs = list(tmp_path.glob("twice_*.so"))
    assert len(libs) == 1
    mtime = libs[0].stat().st_mtime_ns
    codegen.compile_function(f, cache=tmp_path)            # cached: not rebuilt
    assert libs[0].stat().st_mtime_ns == mtime and len(list(tmp_path.glob("*.so"))) == 1
    f3 = ca.Function("twice", [x], [3 * x + ca.sin(x)])     # another constant: another library
    assert np.allclose(np.array(codegen.compile_function(f3, cache=tmp_path)(v)).ravel(), 3 * v + np.sin(v))
    assert len(list(tmp_path.glob("twice_*.so"))) == 2
    assert not list(tmp_path.glob("*.c"))                  # sources are not left behind


@needs_cc
@pytest.mark.parametrize("shape", [(24, 24, 9), (3, 24, 4), (5, 2, 3), (1, 7, 1), (6, 6, 13)])
def test_dense_product_kernel_is_bitwise_casadis(tmp_path, shape):
    """The patched dense product (axpy order, four columns of z per pass, and the remainder
    columns) sums every z[j] in CasADi's order: compiled z = x y + z0 equals the interpreted one
    bit for bit, and the generated source carries the patch."""
    r, k, c = shape
    x, y, z0 = ca.MX.sym("x", r, k), ca.MX.sym("y", k, c), ca.MX.sym("z", r, c)
    f = ca.Function("dense_mac", [x, y, z0], [ca.mac(x, y, z0)])
    src, _ = codegen.generate_source(f)
    assert "four" in src and "casadi_mtimes_dense" in src
    g = codegen.compile_function(f, cache=tmp_path)
    rng = np.random.default_rng(sum(shape))
    args = [rng.standard_normal(a) for a in ((r, k), (k, c), (r, c))]
    assert np.array_equal(np.array(g(*args)), np.array(f(*args)))


def test_no_compiler_warns_and_runs_interpreted(pendulum, monkeypatch):
    env, models = pendulum
    monkeypatch.setenv("PATH", "")
    monkeypatch.delenv("KOOPCTL_CC", raising=False)
    monkeypatch.delenv("CC", raising=False)
    assert codegen.find_compiler() is None
    with pytest.warns(RuntimeWarning, match="no C compiler"):
        ctrl = _make("LinearMPC", models["linear"], env, compile=True)
    assert ctrl.compiled_ is False and ctrl.compiled_parts_ == ()
    ref = _make("LinearMPC", models["linear"], env, compile=False)
    assert np.array_equal(ctrl(X0), ref(X0))
    with pytest.raises(codegen.CompilerNotFound):
        codegen.compile_function(ca.Function("f", [ca.SX.sym("x")], [ca.SX.sym("x") * 0 + 1]))


@needs_cc
def test_qp_plugin_table():
    table = codegen.qp_codegen_support(["qrqp", "daqp", "qpoases"])
    for p in ("qrqp", "daqp"):
        assert table[p]["generates"] and table[p]["compiles"]
        assert table[p]["max_diff"] <= 1e-12
    assert not table["qpoases"]["generates"]


# ----------------------------------------------------------------------------------- compile=True
CASES = [("LQR", "linear", {}), ("LQR", "bilinear", {}),
         ("LinearMPC", "linear", {}), ("LinearMPC", "bilinear", {}),
         ("LinearMPC", "bilinear", {"schedule": "frozen"}),
         ("LinearMPC", "linear", {"solver": "qrqp"}),
         ("NonlinearMPC", "linear", {}), ("NonlinearMPC", "bilinear", {})]


@needs_cc
@pytest.mark.parametrize("kind,form,kw", CASES)
def test_compiled_controller_matches_interpreted(pendulum, kind, form, kw):
    env, models = pendulum
    model = models[form]
    comp = _make(kind, model, env, compile=True, **kw) if kind != "LQR" else _make(kind, model, env, True)
    interp = _make(kind, model, env, compile=False, **kw) if kind != "LQR" else _make(kind, model, env, False)
    assert comp.compiled_ is True and "lift" in comp.compiled_parts_
    X, _, U = _record(interp, model, X0, 25)
    comp.reset()
    Uc = np.array([comp(x) for x in X])
    # the compiled Functions do the interpreted ones' floating-point operations in the same order
    np.testing.assert_allclose(Uc, U, rtol=0, atol=1e-12)
    if kind != "LQR":
        assert "fused sample" in comp.compiled_parts_        # one compiled call per sample
        assert comp.last_success and comp.last_status.startswith("compiled")
        assert np.allclose(comp.plan_[1], interp.plan_[1], atol=1e-12)
        assert np.allclose(comp.plan_[0], interp.plan_[0], atol=1e-9)   # the predicted states


@needs_cc
def test_plugin_without_codegen_keeps_qp_interpreted(pendulum):
    env, models = pendulum
    with pytest.warns(RuntimeWarning, match="cannot generate code for the QP plugin 'qpoases'"):
        ctrl = _make("LinearMPC", models["linear"], env, compile=True, solver="qpoases")
    assert ctrl.compiled_ is False and "lift" in ctrl.compiled_parts_
    ref = _make("LinearMPC", models["linear"], env, compile=False, solver="qpoases")
    assert np.allclose(ctrl(X0), ref(X0), atol=1e-12)


@needs_cc
def test_converged_nmpc_compiles_what_it_can(pendulum):
    env, models = pendulum
    with pytest.warns(RuntimeWarning, match="NLP solver is not generated"):
        ctrl = _make("NonlinearMPC", models["bilinear"], env, compile=True, mode="converged")
    assert ctrl.compiled_ is False and ctrl.compiled_parts_ == ("lift", "dynamics")


# ----------------------------------------------------------------------------------- export
def _run_export(ctrl, folder, lines, plan_mode):
    """Build the exported folder with the system compiler alone (as its Makefile does) and run it."""
    libs = (folder / "build_args.txt").read_text().split()
    cmd = [codegen.find_compiler(), os.environ.get("KOOPCTL_CFLAGS", "-O2"), "-o", "koopctl_step_demo",
           "main.c", "koopctl_step.c", *libs]
    r = subprocess.run(cmd, cwd=folder, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    exe = folder / "koopctl_step_demo"
    out = subprocess.run([str(exe)] + (["--plan"] if plan_mode else []), input="\n".join(lines) + "\n",
                         capture_output=True, text=True, check=True).stdout
    return np.array([[float(v) for v in line.split()] for line in out.strip().splitlines()])


def _fmt(*arrays):
    return " ".join("%.17g" % v for a in arrays for v in np.ravel(a))


def _check_export(ctrl, model, tmp_path, T=12, tol=1e-9):
    folder = ctrl.export(tmp_path / "step")
    for name in ("koopctl_step.c", "koopctl_step.h", "main.c", "Makefile", "README.md"):
        assert (folder / name).is_file()
    X, plans, U = _record(ctrl, model, X0, T)
    m = ctrl.n_input
    if isinstance(ctrl, kc.LQR):
        out = _run_export(ctrl, folder, [_fmt(x) for x in X], plan_mode=False)
        np.testing.assert_allclose(out[:, :m], U, rtol=0, atol=tol)
        return out
    # every sample after the first: the Python controller's previous plan in, its input out
    idx = [t for t in range(T) if plans[t] is not None]
    out = _run_export(ctrl, folder, [_fmt(X[t], plans[t]) for t in idx], plan_mode=True)
    np.testing.assert_allclose(out[:, :m], U[idx], rtol=0, atol=tol)
    assert np.all(out[:, m] == 1)                                   # ok flag
    return out


@needs_cc
def test_export_lqr(pendulum, tmp_path):
    env, models = pendulum
    ctrl = _make("LQR", models["linear"], env, compile=False)
    _check_export(ctrl, models["linear"], tmp_path)
    text = (tmp_path / "step" / "README.md").read_text()
    assert "`x` (3 × 1)" in text and "`u` (1 × 1)" in text


@needs_cc
@pytest.mark.parametrize("kind,form", [("LinearMPC", "linear"), ("LinearMPC", "bilinear"),
                                       ("NonlinearMPC", "linear"), ("NonlinearMPC", "bilinear")])
def test_export_mpc_matches_python(pendulum, tmp_path, kind, form):
    env, models = pendulum
    ctrl = _make(kind, models[form], env, compile=False)
    _check_export(ctrl, models[form], tmp_path)


@needs_cc
def test_export_linear_mpc_closed_loop_from_reset(pendulum, tmp_path):
    """The C program's own closed loop (plan fed back, u0 everywhere at the start) is Python's."""
    env, models = pendulum
    model = models["linear"]
    ctrl = _make("LinearMPC", model, env, compile=False, solver="qrqp")
    folder = ctrl.export(tmp_path / "step")
    X, _, U = _record(ctrl, model, X0, 15)
    out = _run_export(ctrl, folder, [_fmt(x) for x in X], plan_mode=False)
    np.testing.assert_allclose(out[:, 0], U[:, 0], rtol=0, atol=1e-9)
    assert "libdaqpstat" not in (folder / "Makefile").read_text()   # qrqp: nothing but C


def test_export_refuses_what_it_cannot_write(pendulum, tmp_path):
    env, models = pendulum
    ctrl = _make("NonlinearMPC", models["linear"], env, compile=False, mode="converged")
    with pytest.raises(NotImplementedError):
        ctrl.export(tmp_path / "x")
    ctrl = _make("LinearMPC", models["linear"], env, compile=False, solver="qpoases")
    with pytest.raises(ValueError, match="cannot generate code"):
        ctrl.export(tmp_path / "y")
    with pytest.raises(ValueError, match="C identifier"):
        _make("LQR", models["linear"], env, False).export(tmp_path / "z", name="not-valid")


@needs_cc
@pytest.mark.slow
@pytest.mark.parametrize("kind", ["LQR", "LinearMPC", "NonlinearMPC"])
@pytest.mark.parametrize("path", ["pendulum_dkrc", "pendulum_dkrc_bilinear"])
def test_shipped_dkrc_models_compiled_and_exported(tmp_path, kind, path):
    """The shipped DKRC lifts (N = 24) at L = 30: compiled and exported steps equal the interpreted ones."""
    env = kc.make_env("Pendulum-v1")
    model = kc.load(ROOT / "models" / path)
    interp = _make(kind, model, env, compile=False, horizon=30)
    comp = _make(kind, model, env, compile=True, horizon=30)
    assert comp.compiled_
    X, _, U = _record(interp, model, X0, 20)
    comp.reset()
    np.testing.assert_allclose(np.array([comp(x) for x in X]), U, rtol=0, atol=1e-12)
    _check_export(interp, model, tmp_path, T=20)


@needs_cc
@pytest.mark.slow
def test_compiled_controllers_study_quick(tmp_path):
    import runpy
    import sys

    argv = sys.argv
    sys.argv = ["compiled_controllers.py", "--quick", "--out", str(tmp_path)]
    try:
        runpy.run_path(str(ROOT / "studies" / "compiled_controllers.py"), run_name="__main__")
    finally:
        sys.argv = argv
    import pandas as pd

    s = pd.read_csv(tmp_path / "summary.csv")
    assert len(s) == 6 and s["compiled"].all()
    assert (s["max_input_diff"] <= 1e-9).all()
    plugins = pd.read_csv(tmp_path / "qp_plugins.csv").set_index("plugin")
    assert plugins.loc["qrqp", "generates"] and plugins.loc["daqp", "compiles"]


@needs_cc
@pytest.mark.parametrize("form", ["linear", "bilinear"])
def test_sqp_nmpc_compiles_and_matches_interpreted(pendulum, form):
    """mode="sqp", compile=True: the SQP's data, objective and QP compiled, the same closed loop."""
    env, models = pendulum
    model = models[form]
    ctrl = _make("NonlinearMPC", model, env, compile=True, mode="sqp")
    assert ctrl.compiled_ is True
    assert {"SQP data", "line-search objective", "SequentialQP (daqp)"} <= set(ctrl.compiled_parts_)
    ref = _make("NonlinearMPC", model, env, compile=False, mode="sqp")
    x = X0.copy()
    for _ in range(5):
        u, u_ref = ctrl(x), ref(x)
        assert ctrl.last_success and ref.last_success, (ctrl.last_status, ref.last_status)
        assert ctrl.last_iterations == ref.last_iterations
        np.testing.assert_allclose(u, u_ref, atol=1e-9)
        x = model.step(x, u)
