"""The public controller protocol (koopctl.controllers.protocol): a controller written outside
koopctl compiles and exports through it alone, extra step inputs pass through by name, and the
plan setter round-trips."""
import ast
import os
import subprocess
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

import koopctl as kc
from koopctl.controllers import Controller, codegen
from koopctl.controllers.protocol import SamplePart, StepPort, StepSpec

ROOT = Path(__file__).resolve().parents[1]
needs_cc = pytest.mark.skipif(codegen.find_compiler() is None, reason="no C compiler on PATH")


@pytest.fixture(autouse=True)
def _cache(tmp_path_factory, monkeypatch):
    monkeypatch.setenv("KOOPCTL_CACHE", str(tmp_path_factory.getbasetemp() / "koopctl_cache"))
    monkeypatch.setenv("KOOPCTL_CFLAGS", "-O0")


class Tracker(Controller):
    """A toy controller written against the protocol only: u = clip(−K (x − r)) toward a reference r,
    with r an extra ("measured") input of its step, as an issue-18 controller adds one."""

    def __init__(self, K, r, bounds, compile=False):
        self.K, self.r = np.asarray(K, float), np.asarray(r, float)
        self.n_input, self.n_state = self.K.shape
        self.bounds_ = (np.asarray(bounds[0], float), np.asarray(bounds[1], float))
        x, r_ = ca.MX.sym("x", self.n_state), ca.MX.sym("r", self.n_state)
        lo, hi = self.bounds_
        law = ca.fmin(ca.fmax(-ca.mtimes(ca.DM(self.K), x - r_), ca.DM(lo)), ca.DM(hi))
        self._law_f = ca.Function("tracker_law", [x, r_], [law], ["x", "r"], ["u"])
        self._law = self._law_f          # a casadi Function is callable like a compiled call
        self._init_status()
        if compile:
            codegen.compile_controller(self)

    def _control(self, x):
        out = self._law(x, self.r)
        out = out[0] if isinstance(out, list) else out
        return np.array(out, dtype=float).ravel()

    def sample_functions(self):
        return {"law": SamplePart(self._law_f)}

    def use_compiled(self, calls):
        for label, call in calls.items():
            if label != "law":
                raise ValueError(label)
            self._law = call

    def step_spec(self, name="koopctl_step"):
        x, r_ = ca.MX.sym("x", self.n_state), ca.MX.sym("r", self.n_state)
        f = ca.Function(name, [x, r_], [self._law_f(x, r_)], ["x", "r"], ["u"])
        return StepSpec(f, (StepPort("x", "measured", "the state"), StepPort("r", "measured", "the reference")),
                        (StepPort("u", "input", "the input"),), "A toy tracker.")


TOY = dict(K=[[0.8, 0.3]], r=[0.5, -0.2], bounds=([-1.0], [1.0]))


def test_step_spec_checks_its_ports():
    x = ca.MX.sym("x", 2)
    f = ca.Function("s", [x], [2 * x], ["x"], ["u"])
    with pytest.raises(ValueError, match="do not match"):
        StepSpec(f, (StepPort("y", "measured"),), (StepPort("u", "input"),))
    with pytest.raises(ValueError, match="kind must be one of"):
        StepSpec(f, (StepPort("x", "read"),), (StepPort("u", "input"),))
    with pytest.raises(ValueError, match="pair must name an output"):
        StepSpec(f, (StepPort("x", "carried", value=np.zeros(2), pair="nope"),), (StepPort("u", "input"),))


@needs_cc
def test_a_controller_outside_koopctl_compiles_through_the_protocol():
    rng = np.random.default_rng(0)
    interp, comp = Tracker(**TOY), Tracker(**TOY, compile=True)
    assert comp.compiled_ and comp.compiled_parts_ == ("law",)
    for x in rng.normal(size=(20, 2)):
        u_ref = np.clip(-np.array(TOY["K"]) @ (x - TOY["r"]), -1, 1)   # the law by hand
        np.testing.assert_allclose(interp(x), u_ref, rtol=0, atol=1e-15)
        assert np.array_equal(comp(x), interp(x))


def test_compile_refuses_a_controller_that_publishes_nothing():
    class Bare(Controller):
        n_state, n_input = 1, 1

    if codegen.find_compiler() is None:
        pytest.skip("no C compiler")
    with pytest.raises(TypeError, match="publishes no sample functions"):
        codegen.compile_controller(Bare())
    with pytest.raises(ValueError, match="publishes no sample functions"):
        Bare().use_compiled({"lift": None})
    with pytest.raises(NotImplementedError):
        Bare().step_spec()


@needs_cc
def test_exported_step_reads_an_extra_measured_input(tmp_path):
    """The exported program reads every "measured" port in order (x, then r) and prints u."""
    ctrl = Tracker(**TOY)
    folder = ctrl.export(tmp_path / "step")
    libs = (folder / "build_args.txt").read_text().split()
    r = subprocess.run([codegen.find_compiler(), "-O0", "-o", "demo", "main.c", "koopctl_step.c", *libs],
                       cwd=folder, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    rng = np.random.default_rng(1)
    X, Rf = rng.normal(size=(6, 2)), rng.normal(size=(6, 2))
    lines = "\n".join(" ".join("%.17g" % v for v in np.r_[x, rr]) for x, rr in zip(X, Rf)) + "\n"
    out = subprocess.run([str(folder / "demo")], input=lines, capture_output=True, text=True,
                         check=True).stdout.split()
    expected = [np.clip(-np.array(TOY["K"]) @ (x - rr), -1, 1)[0] for x, rr in zip(X, Rf)]
    np.testing.assert_allclose([float(v) for v in out], expected, rtol=0, atol=1e-15)
    text = (folder / "README.md").read_text()
    assert "`r` (2 × 1): the reference" in text


@pytest.fixture(scope="module")
def linear_model():
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=8, steps=50, seed=0)
    return env, {form: kc.KoopmanModel(kc.Polynomial(2), form=form).fit(data, goal=env.goal)
                 for form in ("linear", "bilinear")}


@pytest.mark.parametrize("cls,form", [(kc.LinearMPC, "linear"), (kc.LinearMPC, "bilinear"),
                                      (kc.NonlinearMPC, "linear")])
def test_set_plan_hands_a_plan_from_one_controller_to_another(linear_model, cls, form):
    """B.set_plan(A's plan): B's next input is A's, bit for bit (the plan is all they carry)."""
    env, models = linear_model
    model = models[form]
    a = cls(model, 6, env.Q, env.R, env.bounds)
    b = cls(model, 6, env.Q, env.R, env.bounds)
    x = np.array([np.cos(2.5), np.sin(2.5), 0.3])
    for _ in range(4):
        u = a(x)
        x = model.step(x, u)
    S, W = a.plan_       # (LinearMPC: z; NonlinearMPC relift: x — the OCP's own states)
    b.set_plan(W, S)
    np.testing.assert_array_equal(b.plan_[1], a.plan_[1])
    assert np.array_equal(b(x), a(x))
    b.set_plan(None, None)
    assert b.plan_ is None
    with pytest.raises(kc.ShapeError):
        b.set_plan(W[:-1], S)
    with pytest.raises(kc.ShapeError):
        b.set_plan(W, S[:, :-1])


CODEGEN = sorted((ROOT / "koopctl" / "controllers" / "codegen").glob("*.py"))


def _imported_modules(path, root=ROOT):
    """The absolute module names ``path`` imports (``from pkg import name``: pkg.name as well)."""
    parts = list(path.relative_to(root).with_suffix("").parts)
    pkg = parts[:-1]                                    # the package the file lives in
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = ".".join(pkg[: len(pkg) - node.level + 1] if node.level else [])
            mod = ".".join(x for x in (base, node.module or "") if x)
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
    return out


def test_codegen_reaches_no_controller_internals():
    """codegen (every file of the subpackage) imports no controller class, switches on no type,
    and uses no getattr fallbacks."""
    assert {p.name for p in CODEGEN} >= {"__init__.py", "build.py", "plugins.py", "compiled.py", "export.py"}
    controllers = {f"koopctl.controllers.{m}" for m in ("lqr", "mpc", "oracle", "sqp", "base", "estimation")}
    for path in CODEGEN:
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Name):
                assert node.func.id not in ("isinstance", "getattr", "hasattr"), (path.name, ast.unparse(node))
            absolute = ([a.name for a in node.names] if isinstance(node, ast.Import) else
                        [node.module or ""] if isinstance(node, ast.ImportFrom) and not node.level else [])
            assert not any(m.split(".")[0] == "koopctl" for m in absolute), (path.name, ast.unparse(node))
        mods = _imported_modules(path)
        assert not any(m.split(".")[:3] == c.split(".") for m in mods for c in controllers), (path.name, mods)
        # neither the top package nor koopctl.controllers itself (which imports every controller)
        assert not mods & {"koopctl", "koopctl.controllers"}, (path.name, mods)


def test_the_import_reader_sees_a_controller_import(tmp_path):
    root = tmp_path / "koopctl" / "controllers" / "codegen"
    root.mkdir(parents=True)
    (root / "x.py").write_text("from ..mpc import LinearMPC\nfrom .. import lqr\nfrom ...io import load\n")
    mods = _imported_modules(root / "x.py", root=tmp_path)
    assert {"koopctl.controllers.mpc", "koopctl.controllers.lqr", "koopctl.io"} <= mods
