"""One vocabulary: ``bounds`` for inputs, ``terminal`` for the terminal weight, ``transcription``
for a controller's solver object. Each old name still works for one release, warns with a
DeprecationWarning, and gives the identical object or result as the new name."""
import warnings

import casadi as ca
import numpy as np
import pytest

import koopctl as kc

A = np.array([[1.0, 0.1], [0.0, 1.0]])
B = np.array([[0.005], [0.1]])


def _f():
    s, w = ca.SX.sym("s", 2), ca.SX.sym("w", 1)
    return ca.Function("f", [s, w], [ca.DM(A) @ s + ca.DM(B) @ w])


def _quiet(fn, *a, **kw):
    """Call with DeprecationWarnings turned into errors: the new names never warn."""
    with warnings.catch_warnings():
        warnings.simplefilter("error", DeprecationWarning)
        return fn(*a, **kw)


@pytest.mark.parametrize("old,new,value", [
    ("input_bounds", "bounds", ([-0.5], [0.7])),
    ("terminal_weight", "terminal", np.diag([3.0, 2.0])),
    ("terminal_weight", "terminal", "stage"),
])
def test_problem_old_keyword_warns_and_equals_the_new_one(old, new, value):
    f = _f()
    ref = _quiet(kc.OptimalControlProblem, f, 8, np.eye(2), [[0.1]], **{new: value})
    with pytest.warns(DeprecationWarning, match=f"{old}= is deprecated.*use {new}="):
        dep = kc.OptimalControlProblem(f, 8, np.eye(2), [[0.1]], **{old: value})
    np.testing.assert_array_equal(dep.P, ref.P)
    for a, b in zip(dep.bounds, ref.bounds):
        np.testing.assert_array_equal(a, b)
    # the same QP and the same answer
    x0 = np.array([1.0, -0.5])
    np.testing.assert_array_equal(dep.condensed_qp().solve(x0).W, ref.condensed_qp().solve(x0).W)


def test_problem_refuses_both_names_and_unknown_keywords():
    with pytest.raises(TypeError, match="give bounds= only"):
        kc.OptimalControlProblem(_f(), 5, np.eye(2), [[0.1]], bounds=(-1, 1), input_bounds=(-1, 1))
    with pytest.raises(TypeError, match="unexpected keyword"):
        kc.OptimalControlProblem(_f(), 5, np.eye(2), [[0.1]], input_bound=(-1, 1))


def test_problem_bounds_attribute_and_its_old_name():
    ocp = _quiet(kc.OptimalControlProblem, _f(), 5, np.eye(2), [[0.1]], bounds=([-0.5], [0.7]))
    np.testing.assert_array_equal(ocp.bounds[0], [-0.5])
    np.testing.assert_array_equal(ocp.bounds[1], [0.7])
    with pytest.warns(DeprecationWarning, match="input_bounds is deprecated.*use .bounds"):
        old = ocp.input_bounds
    assert old is ocp.bounds


def test_transcription_set_bounds_and_its_old_name():
    ocp = _quiet(kc.OptimalControlProblem, _f(), 6, np.eye(2), [[0.1]], bounds=(-1, 1))
    new, dep = (ocp.condensed_qp(variable_bounds=True) for _ in range(2))
    _quiet(new.set_bounds, [-0.2], [0.3])
    with pytest.warns(DeprecationWarning, match="set_input_bounds is deprecated"):
        dep.set_input_bounds([-0.2], [0.3])
    x0 = np.array([1.0, -0.5])
    a, b = new.solve(x0).W, dep.solve(x0).W
    np.testing.assert_array_equal(a, b)
    assert a.min() >= -0.2 - 1e-9 and a.max() <= 0.3 + 1e-9


@pytest.fixture(scope="module")
def pendulum_model():
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=6, steps=40, seed=0, progress=False)
    return env, kc.KoopmanModel(kc.Polynomial(2)).fit(data, goal=env.goal)


def test_linear_mpc_transcription_and_its_old_name(pendulum_model):
    env, model = pendulum_model
    ctrl = kc.LinearMPC(model, 6, env.Q, env.R, env.bounds)
    assert isinstance(_quiet(lambda: ctrl.transcription), kc.controllers.CondensedQP)
    with pytest.warns(DeprecationWarning, match="LinearMPC.qp is deprecated.*use .transcription"):
        old = ctrl.qp
    assert old is ctrl.transcription
    nmpc = kc.NonlinearMPC(model, 6, env.Q, env.R, env.bounds)
    assert nmpc.transcription is not None                    # the same name on both MPCs


def test_preset_bounds_and_its_old_names():
    env = _quiet(kc.make_env, "Pendulum-v1", bounds=([-1.5], [1.0]))
    np.testing.assert_array_equal(env.bounds[0], [-1.5])
    np.testing.assert_array_equal(env.bounds[1], [1.0])
    with pytest.warns(DeprecationWarning, match="action_bounds is deprecated.*use .bounds"):
        old = env.action_bounds
    assert old is env.bounds
    with pytest.warns(DeprecationWarning, match="make_env: action_bounds= is deprecated"):
        dep = kc.make_env("Pendulum-v1", action_bounds=([-1.5], [1.0]))
    for a, b in zip(dep.bounds, env.bounds):
        np.testing.assert_array_equal(a, b)
    # the same data: rollout clips to the same box
    d1 = _quiet(kc.collect, env, episodes=2, steps=20, seed=4, progress=False)
    d2 = kc.collect(dep, episodes=2, steps=20, seed=4, progress=False)
    for a, b in zip(d1.inputs, d2.inputs):
        np.testing.assert_array_equal(a, b)
    assert max(np.abs(u).max() for u in d1.inputs) <= 1.5
    # the saved description keeps its key and rebuilds the same box without a warning
    d = env.to_dict()
    assert d["action_bounds"] == [[-1.5], [1.0]]
    again = _quiet(kc.envs.EnvPreset.from_dict, d)
    np.testing.assert_array_equal(again.bounds[0], [-1.5])
    with pytest.raises(TypeError, match="give bounds= only"):
        kc.make_env("Pendulum-v1", bounds=(-1, 1), action_bounds=(-1, 1))
    for e in (env, dep, again):
        e.close()


def test_rl_policy_bounds_and_its_old_names():
    from koopctl.baselines import RLPolicy

    layers = [{"type": "linear", "weight": np.array([[2.0, 0.0, -1.0]]), "bias": np.zeros(1)},
              {"type": "tanh"}]
    box = (np.array([-0.3]), np.array([1.7]))
    new = _quiet(RLPolicy, layers, bounds=box, meta={"algo": "ddpg"})
    with pytest.warns(DeprecationWarning, match="RLPolicy: action_bounds= is deprecated"):
        dep = RLPolicy(layers, action_bounds=box, meta={"algo": "ddpg"})
    X = np.array([[1.0, 0.0, 0.0], [-0.2, 0.5, 0.3]])
    np.testing.assert_array_equal(dep.act(X), new.act(X))
    # the closed form: u = low + (tanh(W x) + 1)(high − low)/2 (the actor runs at float32 precision)
    np.testing.assert_allclose(new.act(X).ravel(), -0.3 + (np.tanh(X @ [2.0, 0.0, -1.0]) + 1.0),
                               rtol=0, atol=1e-6)
    with pytest.warns(DeprecationWarning, match="RLPolicy.action_bounds is deprecated.*use .bounds_"):
        assert new.action_bounds is new.bounds_
    assert _quiet(RLPolicy, layers, box, {"algo": "ddpg"}).bounds_[1][0] == 1.7   # positional


def test_dkrc_kstep_horizon_and_its_old_names():
    """DKRC's loss horizon is ``kstep_horizon`` / ``kstep_ramp`` (apart from a controller's
    horizon); ``horizon=`` / ``horizon_ramp=`` warn and set the same, recorded metadata under the
    old names rebuilds silently, and a kc.learn folder described with them still matches."""
    pytest.importorskip("torch")
    from koopctl.learning.fitting import _describe_model
    from koopctl.learning.store import _renamed_model

    new = _quiet(kc.DKRC, n_lift=6, kstep_horizon=7, kstep_ramp=3)
    with pytest.warns(DeprecationWarning) as caught:
        dep = kc.DKRC(n_lift=6, horizon=7, horizon_ramp=3)
    said = [str(w.message) for w in caught]
    assert any("DKRC: horizon= is deprecated" in m and "use kstep_horizon=" in m for m in said)
    assert any("DKRC: horizon_ramp= is deprecated" in m and "use kstep_ramp=" in m for m in said)
    assert dep.get_params() == new.get_params()
    assert new.get_params()["kstep_horizon"] == 7 and "horizon" not in new.get_params()
    with pytest.warns(DeprecationWarning, match="DKRC.horizon is deprecated"):
        assert new.horizon == 7
    with pytest.raises(TypeError, match="give kstep_horizon= only"):
        kc.DKRC(kstep_horizon=5, horizon=7)
    with pytest.raises(TypeError, match="unexpected keyword argument.*horizn"):
        kc.DKRC(horizn=5)
    old = {**{k: v for k, v in new.get_params().items() if k not in ("kstep_horizon", "kstep_ramp")},
           "horizon": 7, "horizon_ramp": 3}
    assert _quiet(kc.DKRC.from_params, old).get_params() == new.get_params()
    # a folder written before the rename: its description in the old names, sorted as written
    import json
    p = new.get_params()
    p.pop("num_threads", None)
    written = "DKRC(" + json.dumps({("horizon" if k == "kstep_horizon" else "horizon_ramp"
                                      if k == "kstep_ramp" else k): v for k, v in p.items()},
                                     sort_keys=True) + ")"
    assert written != _describe_model(new) and _renamed_model(written) == _describe_model(new)
    assert _renamed_model("KoopmanModel(Polynomial(2))") == "KoopmanModel(Polynomial(2))"
