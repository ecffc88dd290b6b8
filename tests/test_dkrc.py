"""NeuralDictionary (numpy, CasADi, torch agree; save/load; no torch needed) and the DKRC trainer."""
from __future__ import annotations

import os
import subprocess
import sys
import textwrap

import casadi as ca
import numpy as np
import pytest

import koopctl
from koopctl import KoopmanModel, ShapeError, TrainingDivergedError
from koopctl.dictionaries import NeuralDictionary
from koopctl.dictionaries.neural import LAYER_TYPES, UnknownLayerError

torch = pytest.importorskip("torch")
from koopctl.dkrc import DKRC  # noqa: E402

torch.set_num_threads(1)


# ---------------------------------------------------------------------------------- fixtures
def _random_layers(rng, n=3, widths=(7, 5), out=4, acts=("tanh", "sigmoid")):
    layers = [{"type": "standardize", "shift": rng.normal(size=n), "scale": rng.uniform(0.5, 2, n)}]
    w = n
    for i, h in enumerate(widths):
        layers += [{"type": "linear", "W": rng.normal(size=(h, w)), "b": rng.normal(size=h)},
                   {"type": acts[i % len(acts)]}]
        w = h
    layers.append({"type": "linear", "W": rng.normal(size=(out, w)), "b": rng.normal(size=out)})
    return layers


@pytest.fixture(scope="module")
def pendulum_data():
    env = koopctl.make_env("Pendulum-v1")
    data = koopctl.collect(env, episodes=8, steps=40, seed=3)
    train, val = data.split((0.75, 0.25), seed=0)
    return env, train, val


def _tiny(**kw):
    base = dict(n_lift=8, hidden=(16, 16), epochs=3, kstep_horizon=4, kstep_ramp=2, batch_size=32,
                progress=False, random_state=0)
    base.update(kw)
    return DKRC(**base)


@pytest.fixture(scope="module")
def tiny_model(pendulum_data):
    env, train, val = pendulum_data
    trainer = _tiny()
    return trainer, trainer.fit(train, val, goal=env.goal)


# ---------------------------------------------------------------------------------- dictionary
@pytest.mark.parametrize("include_state", [True, False])
@pytest.mark.parametrize("acts", [("tanh",), ("relu", "softplus"), ("sigmoid", "identity")])
def test_numpy_equals_casadi(include_state, acts):
    rng = np.random.default_rng(0)
    d = NeuralDictionary(_random_layers(rng, acts=acts), include_state=include_state).fit(
        rng.normal(size=(10, 3)))
    assert d.n_lift_ == 4 + 3 * include_state
    X = rng.normal(size=(25, 3)) * 2
    f = d.casadi_function()
    sym = np.hstack([np.asarray(f(x)) for x in X]).T
    np.testing.assert_allclose(sym, d.transform(X), rtol=0, atol=1e-10)


def test_casadi_matches_torch_forward_and_jacobian():
    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(3, 12), torch.nn.Tanh(), torch.nn.Linear(12, 12), torch.nn.Tanh(),
        torch.nn.Linear(12, 12), torch.nn.ReLU(), torch.nn.Linear(12, 6),
    ).double()
    shift, scale = np.array([0.1, -0.2, 0.5]), np.array([0.7, 0.6, 4.0])
    d = NeuralDictionary.from_torch(net, include_state=True, shift=shift, scale=scale).fit(np.zeros((1, 3)))
    x = ca.SX.sym("x", 3)
    psi = d.casadi(x)
    f = ca.Function("f", [x], [psi, ca.jacobian(psi, x)])
    rng = np.random.default_rng(1)
    for xv in rng.normal(size=(8, 3)) * [1, 1, 3]:
        xt = torch.tensor(xv, dtype=torch.float64)

        def ref(t):
            return torch.cat([t, net((t - torch.tensor(shift)) / torch.tensor(scale))])

        val, jac = f(xv)
        np.testing.assert_allclose(np.asarray(val).ravel(), ref(xt).detach().numpy(), rtol=0, atol=1e-9)
        J = torch.autograd.functional.jacobian(ref, xt).numpy()
        np.testing.assert_allclose(np.asarray(jac), J, rtol=0, atol=1e-8)


def test_unknown_layer_type_raises():
    rng = np.random.default_rng(0)
    with pytest.raises(UnknownLayerError, match="unknown layer type 'gelu'.*known types"):
        NeuralDictionary([{"type": "linear", "W": np.eye(3), "b": np.zeros(3)}, {"type": "gelu"}])
    # a spec edited after construction is caught by the CasADi translation too
    d = NeuralDictionary(_random_layers(rng)).fit(np.zeros((1, 3)))
    d.layers[2] = {"type": "swish"}
    with pytest.raises(UnknownLayerError, match="swish"):
        d.casadi_function()

    class Mish:  # a torch-like module of an unsupported class
        pass

    with pytest.raises(UnknownLayerError, match="Mish"):
        NeuralDictionary.from_torch([torch.nn.Linear(3, 4), Mish()])
    assert "linear" in LAYER_TYPES and "tanh" in LAYER_TYPES


def test_bad_specs_raise():
    with pytest.raises(ValueError, match="unexpected entry"):
        NeuralDictionary([{"type": "tanh", "W": np.eye(2)}])
    d = NeuralDictionary([{"type": "linear", "W": np.ones((2, 4)), "b": np.zeros(2)}])
    with pytest.raises(ShapeError, match=r"layer 0.*\(out, 3\)"):
        d.fit(np.zeros((5, 3)))
    with pytest.raises(ValueError, match="has no W"):
        NeuralDictionary([{"type": "linear"}]).fit(np.zeros((2, 3)))


# ---------------------------------------------------------------------------------- trainer
def test_fit_returns_model_from_the_regression_path(tiny_model, pendulum_data):
    env, train, _ = pendulum_data
    trainer, model = tiny_model
    assert isinstance(model, KoopmanModel) and isinstance(model.dictionary, NeuralDictionary)
    assert model.n_lift_ == 8 and model.A_.shape == (8, 8) and model.B_.shape == (8, 1)
    np.testing.assert_array_equal(model.u0_, trainer.u0_)
    # A, B are exactly what KoopmanModel.fit gives for this lift and u0
    again = KoopmanModel(model.dictionary, u0=trainer.u0_).fit(train, goal=env.goal)
    np.testing.assert_array_equal(again.A_, model.A_)
    np.testing.assert_array_equal(again.B_, model.B_)
    # the lift evaluated by numpy equals the torch network that was trained
    X = np.vstack(train.states)[:50]
    with torch.no_grad():
        F = trainer.network_(torch.as_tensor((X - trainer.shift_) / trainer.scale_)).numpy()
    np.testing.assert_allclose(model.dictionary.transform(X), np.hstack([X, F]), atol=1e-12)
    h = trainer.history_
    assert len(h) >= 1 and {"linearity", "residual", "kstep", "state", "rank_deficit",
                            "rank_surrogate", "l1", "loss", "val"} <= set(h[0])
    assert model.meta_["trainer"] == "DKRC" and model.meta_["dkrc_params"]["n_lift"] == 8


def test_same_seed_same_model(tiny_model, pendulum_data):
    env, train, val = pendulum_data
    trainer, model = tiny_model
    twin = _tiny().fit(train, val, goal=env.goal)
    for key, arr in model.dictionary.get_arrays().items():
        np.testing.assert_array_equal(twin.dictionary.get_arrays()[key], arr)
    np.testing.assert_array_equal(twin.A_, model.A_)
    other = _tiny(random_state=1).fit(train, val, goal=env.goal)
    assert not np.array_equal(other.A_, model.A_)


def test_gradient_norm_history_matches_torch_and_reads_only(pendulum_data):
    # grad_norm is the whole gradient's norm before clipping: the trainer's own sum over
    # parameters (grad_clip=None) equals torch's clip_grad_norm_ (a clip too large to act), the
    # two runs are the same training, and a clip below every norm scales every step
    env, train, val = pendulum_data
    free, loose, tight = (_tiny(grad_clip=c, epochs=2) for c in (None, 1e12, 1e-12))
    m_free, m_loose = (t.fit(train, val, goal=env.goal) for t in (free, loose))
    tight.fit(train, val, goal=env.goal)
    np.testing.assert_array_equal(m_free.A_, m_loose.A_)
    for a, b in zip(free.history_, loose.history_):
        assert a["grad_norm"] > 0
        np.testing.assert_allclose(a["grad_norm"], b["grad_norm"], rtol=1e-12)
        assert a["clipped"] == 0.0 and b["clipped"] == 0.0
    assert [h["clipped"] for h in tight.history_] == [1.0, 1.0]


def test_relative_step_weights_value_and_gradient():
    # the relative k-step mean has the uniform mean's value and the gradient of
    # ē · mean_k log e_k (ē held fixed), computed here independently by autograd
    theta = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, requires_grad=True)
    a = torch.tensor([[1.0, 0.5, 0.1], [0.2, 3.0, -1.0], [4.0, 0.0, 2.5]], dtype=torch.float64)

    def errors():
        return [((a[k] * theta).sum() ** 2) for k in range(3)]

    rel = DKRC._relative_mean(errors())
    e = errors()
    mean = sum(e) / 3
    assert float(rel) == pytest.approx(float(mean), rel=1e-9)  # (up to the guard eps)
    (g_rel,) = torch.autograd.grad(rel, theta)
    e = errors()
    ref = (sum(x.detach() for x in e) / 3) * sum(torch.log(x) for x in e) / 3
    (g_ref,) = torch.autograd.grad(ref, theta)
    np.testing.assert_allclose(g_rel.numpy(), g_ref.numpy(), rtol=1e-8)
    (g_uni,) = torch.autograd.grad(sum(errors()) / 3, theta)
    assert not np.allclose(g_rel.numpy(), g_uni.numpy())
    with pytest.raises(ValueError, match="kstep_weighting"):
        _tiny(kstep_weighting="far").fit(*_two_steps())


def test_blended_step_weights_value_and_gradient():
    # a number a in kstep_weighting blends the gradients: value the plain mean, gradient
    # (1 - a) * d(mean) + a * d(ē · mean_k log e_k), both computed here by autograd
    theta = torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64, requires_grad=True)
    a = torch.tensor([[1.0, 0.5, 0.1], [0.2, 3.0, -1.0], [4.0, 0.0, 2.5]], dtype=torch.float64)

    def errors():
        return [((a[k] * theta).sum() ** 2) for k in range(3)]

    e = errors()
    (g_uni,) = torch.autograd.grad(sum(e) / 3, theta)
    e = errors()
    (g_log,) = torch.autograd.grad((sum(x.detach() for x in e) / 3) * sum(torch.log(x) for x in e) / 3,
                                   theta)
    for share in (0.25, 0.5):
        e = errors()
        out = DKRC._step_mean(e, sum(e) / 3, share)
        assert float(out) == pytest.approx(float(sum(e) / 3), rel=1e-9)
        (g,) = torch.autograd.grad(out, theta)
        np.testing.assert_allclose(g.numpy(), ((1 - share) * g_uni + share * g_log).numpy(), rtol=1e-8)
    # the ends are the two named weightings, exactly
    e = errors()
    mean = sum(e) / 3
    assert DKRC._step_mean(e, mean, 0.0) is mean
    assert float(DKRC._step_mean(e, mean, 1.0)) == float(DKRC._relative_mean(e))
    assert DKRC(kstep_weighting="relative")._relative_share() == 1.0
    assert DKRC()._relative_share() == 0.0
    assert DKRC(kstep_weighting=0.3).get_params()["kstep_weighting"] == 0.3
    assert "kstep_weighting" not in DKRC().get_params()
    with pytest.raises(ValueError, match=r"outside \[0, 1\]"):
        _tiny(kstep_weighting=1.5).fit(*_two_steps())
    with pytest.raises(TypeError, match="kstep_weighting"):
        _tiny(kstep_weighting=[0.5]).fit(*_two_steps())


class _PerStepDKRC(DKRC):
    """The k-step errors as the trainer computed them before they were batched over the steps:
    one rollout step, one error of each kind, in turn (a second implementation)."""

    def _rollout_errors(self, torch, Z, V, Ex, P, read, var, var_x, wts, h):
        from koopctl.dkrc import _weighted_nmse

        z = Z[:, 0]
        ez, ex = [], []
        for k in range(h):
            z = self._step(z, V[:, k], P)
            ez.append(_weighted_nmse(z - Z[:, k + 1], var, wts))
            ex.append(_weighted_nmse(read(z) - Ex[:, k + 1], var_x, wts))
        return ez, ex


def _two_input_data():
    # a lightly damped oscillator with two inputs, one of them bilinear in the state
    rng = np.random.default_rng(5)
    xs, us = [], []
    for _ in range(6):
        x = rng.uniform(-1, 1, 3)
        X, U = [x], rng.uniform(-1, 1, (30, 2))
        for u in U:
            x = np.array([0.98 * x[0] + 0.1 * x[1], -0.1 * x[0] + 0.97 * x[1] + 0.1 * u[0] * x[2],
                          0.9 * x[2] + 0.05 * u[1]])
            X.append(x)
        xs.append(np.array(X))
        us.append(U)
    d = koopctl.Dataset.from_trajectories(xs, us)
    train, val = d.split((0.67, 0.33), seed=0)
    return train, val, np.zeros(3)


@pytest.mark.parametrize("kw, two_inputs", [
    (dict(), False),
    (dict(form="bilinear", kstep_weighting="relative"), True),
    (dict(form="bilinear", kstep_weighting=0.5, include_state=False), False),
    (dict(kstep_weighting="relative", goal_width=1.0, ab_update="paper"), False),
    (dict(form="bilinear", ab_update="gradient", w_l1=0.1, rank_tol=0.5, w_rank=1.0), True),
])
def test_batched_step_errors_train_bit_for_bit_as_step_by_step(pendulum_data, kw, two_inputs):
    # the k-step errors of all steps are formed in one batch (fewer, larger tensor operations);
    # the gradient then still sums every contribution in the order the step-by-step graph does,
    # so the trained models are identical to the last bit (rank_tol=0.5 keeps the rank
    # surrogate's gradient active, which reaches A and B alongside the rollout's)
    if two_inputs:
        train, val, goal = _two_input_data()
    else:
        env, train, val = pendulum_data
        goal = env.goal
    base = dict(n_lift=8, hidden=(16, 16), epochs=2, kstep_horizon=6, kstep_ramp=1, batch_size=32,
                progress=False, random_state=0)
    base.update(kw)
    fast, ref = DKRC(**base), _PerStepDKRC(**base)
    m_fast, m_ref = fast.fit(train, val, goal=goal), ref.fit(train, val, goal=goal)
    for name in ("A_", "B_", "C_", "u0_") + (("H_",) if m_ref.form == "bilinear" else ()):
        np.testing.assert_array_equal(getattr(m_fast, name), getattr(m_ref, name))
    for key, arr in m_ref.dictionary.get_arrays().items():
        np.testing.assert_array_equal(m_fast.dictionary.get_arrays()[key], arr)
    for a, b in zip(fast.history_, ref.history_):
        assert {k: v for k, v in a.items() if k != "time"} == {k: v for k, v in b.items() if k != "time"}
    if kw.get("rank_tol") == 0.5:
        assert max(r["rank_surrogate"] for r in ref.history_) > 0


def _two_steps():
    env = koopctl.make_env("Pendulum-v1")
    d = koopctl.collect(env, episodes=2, steps=10, seed=0)
    return d, None, env.goal


def test_goal_weighted_training_uses_the_model_weights(pendulum_data):
    # with goal_width, the trainer's end-of-epoch fit and the returned model use the weights of
    # KoopmanModel(goal_width=...), and they change the fit
    env, train, val = pendulum_data
    trainer = _tiny(epochs=2, goal_width=0.5, weight_floor=0.01)
    model = trainer.fit(train, val, goal=env.goal)
    assert model.goal_width == 0.5 and model.weight_floor == 0.01
    again = KoopmanModel(model.dictionary, u0=trainer.u0_, goal_width=0.5, weight_floor=0.01).fit(
        train, goal=env.goal)
    np.testing.assert_array_equal(again.B_, model.B_)
    plain = KoopmanModel(model.dictionary, u0=trainer.u0_).fit(train, goal=env.goal)
    assert not np.allclose(plain.B_, model.B_)
    w = trainer._window_weights(np.stack([np.vstack(train.states)] * 2, axis=1), env.goal)
    from koopctl.regression import goal_weights
    np.testing.assert_allclose(w, goal_weights(np.vstack(train.states), env.goal, trainer.scale_,
                                               0.5, 0.01))
    with pytest.raises(ValueError, match="goal_width"):
        _tiny(goal_width=0.0).fit(train, val, goal=env.goal)


@pytest.mark.parametrize("kw", [dict(ab_update="paper", kstep_horizon=1, w_kstep=0, w_state=0),
                                dict(ab_update="gradient"),
                                dict(include_state=False, dtype="float32", w_rank=0.0)])
def test_other_modes_train(pendulum_data, kw):
    env, train, val = pendulum_data
    model = _tiny(epochs=2, **kw).fit(train, val, goal=env.goal)
    assert np.all(np.isfinite(model.predict(train.states[0][0], train.inputs[0][:10])))


def test_rank_surrogate_has_a_gradient_that_restores_controllability():
    from koopctl.regression import controllability_rank

    g = torch.Generator().manual_seed(0)
    A = torch.zeros(6, 6, dtype=torch.float64)
    A[:3, :3] = torch.randn(3, 3, generator=g, dtype=torch.float64)
    A[3:, 3:] = torch.randn(3, 3, generator=g, dtype=torch.float64)
    A[3:, :3] = 1e-13 * torch.randn(3, 3, generator=g, dtype=torch.float64)
    B = torch.zeros(6, 1, dtype=torch.float64)
    B[:3, 0] = 1.0
    assert controllability_rank(A.numpy(), B.numpy()) < 6
    A.requires_grad_(True)
    trainer = DKRC(rank_tol=1e-6)
    s0 = trainer._rank_surrogate(torch, A, B)
    s0.backward()
    assert s0.item() > 0 and A.grad.abs().sum() > 0
    opt = torch.optim.Adam([A], lr=1e-2)
    for _ in range(60):
        opt.zero_grad()
        s = trainer._rank_surrogate(torch, A, B)
        s.backward()
        opt.step()
    assert s.item() < s0.item()
    assert controllability_rank(A.detach().numpy(), B.numpy()) == 6


# ---------------------------------------------------------------------------------- bilinear form
@pytest.fixture(scope="module")
def tiny_bilinear(pendulum_data):
    env, train, val = pendulum_data
    trainer = _tiny(form="bilinear", epochs=2)
    return trainer, trainer.fit(train, val, goal=env.goal)


def test_bilinear_training_returns_the_bilinear_regression_of_its_lift(tiny_bilinear, pendulum_data):
    env, train, _ = pendulum_data
    trainer, model = tiny_bilinear
    assert model.form == "bilinear" and model.H_.shape == (1, 8, 8)
    assert model.meta_["dkrc_params"]["form"] == "bilinear"
    again = KoopmanModel(model.dictionary, u0=trainer.u0_, form="bilinear").fit(train, goal=env.goal)
    for name in ("A_", "B_", "H_", "C_", "u0_"):
        np.testing.assert_array_equal(getattr(again, name), getattr(model, name))
    # and that fit is the least squares of z⁺ on [z, v, v z], written out here by hand
    X, U, Y = train.snapshots()
    Z, Zn = model.lift(X), model.lift(Y)
    V = U - model.u0_
    G = np.hstack([Z, V, V * Z])
    Wref = np.linalg.lstsq(G, Zn, rcond=None)[0]
    np.testing.assert_allclose(G @ np.vstack([model.A_.T, model.B_.T, model.H_[0].T]), G @ Wref,
                               atol=1e-8)
    # the bilinear terms are used: the one-step residual is below the linear fit's on this lift
    lin = KoopmanModel(model.dictionary, u0=trainer.u0_).fit(train, goal=env.goal)
    assert model.fit_info_["residual_rms_lift"] < lin.fit_info_["residual_rms_lift"]


def test_training_step_equals_the_forms_casadi_step(tiny_bilinear):
    trainer, model = tiny_bilinear
    rng = np.random.default_rng(5)
    Z, V = rng.standard_normal((9, 8)), rng.standard_normal((9, 1))
    W = model.form_.stack()
    with torch.no_grad():
        step_t = trainer._step(torch.as_tensor(Z), torch.as_tensor(V), torch.as_tensor(W)).numpy()
    np.testing.assert_allclose(step_t, model.form_.step(Z, V), rtol=0, atol=1e-12)
    expect = Z @ model.A_.T + V @ model.B_.T + V[:, :1] * (Z @ model.H_[0].T)
    np.testing.assert_allclose(step_t, expect, rtol=0, atol=1e-12)
    # named parameters (as shared across the k-step rollout in training) give the same step
    P = model.form_.split(torch.as_tensor(W))
    np.testing.assert_array_equal(trainer._step(torch.as_tensor(Z), torch.as_tensor(V), P).numpy(),
                                  step_t)
    # the differentiable batch least squares is the model's fit (up to its tiny relative ridge)
    Zb, Vb = rng.standard_normal((200, 8)), rng.uniform(-2, 2, (200, 1))
    Znb = model.form_.step(Zb, Vb) + 1e-3 * rng.standard_normal((200, 8))
    G = model.form_.regressors(torch.as_tensor(Zb), torch.as_tensor(Vb), lambda b: torch.cat(b, dim=1))
    W_t = trainer._lstsq(torch, G, torch.as_tensor(Znb)).numpy()
    from koopctl.regression import fit_form
    W_np = model.form_.stack(fit_form(model.form_, Zb, Vb, Znb))
    np.testing.assert_allclose(W_t, W_np, atol=1e-7)
    np.testing.assert_allclose(W_np, W, atol=0.05)  # noise 1e-3: close to the generating W


def test_bilinear_model_saves_and_loads(tiny_bilinear, tmp_path, pendulum_data):
    _, train, _ = pendulum_data
    _, model = tiny_bilinear
    back = koopctl.load(model.save(tmp_path / "dkrc_bilinear"))
    assert back.form == "bilinear" and isinstance(back.dictionary, NeuralDictionary)
    for name in ("A_", "B_", "H_", "C_", "u0_", "psi_goal_"):
        assert np.array_equal(getattr(model, name), getattr(back, name)), name
    x0, U = train.states[0][0], train.inputs[0][:20]
    assert np.array_equal(model.predict(x0, U), back.predict(x0, U))
    # through CasADi as well: the step through the lift has the bilinear term
    xn = np.asarray(back.to_casadi()["step"](x0, U[0])).ravel()
    z, v = model.lift(x0), U[0] - model.u0_
    expect = model.goal_ + model.C_ @ (model.A_ @ z + model.B_ @ v + v[0] * model.H_[0] @ z)
    np.testing.assert_allclose(xn, expect, atol=1e-10)


# ---------------------------------------------------------------------------------- bad input
def test_nan_data_raises(pendulum_data):
    env, train, val = pendulum_data
    bad = train.subset(range(train.n_trajectories))
    bad.states[0][3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        _tiny().fit(bad, val, goal=env.goal)


def test_wrong_goal_width_raises(pendulum_data):
    env, train, val = pendulum_data
    with pytest.raises(ShapeError, match=r"goal: expected \(3,\)"):
        _tiny().fit(train, val, goal=[1.0, 0.0])


def test_lift_too_large_for_data_raises(pendulum_data):
    env, train, val = pendulum_data
    small = train.head(30)
    with pytest.raises(ShapeError, match="too few samples"):
        _tiny(n_lift=40, kstep_horizon=2).fit(small, val, goal=env.goal)
    with pytest.raises(ValueError, match="n_lift=3 leaves no learned features"):
        _tiny(n_lift=3).fit(train, val, goal=env.goal)


def test_divergent_run_raises_and_writes_nothing(pendulum_data, tmp_path):
    env, train, val = pendulum_data
    trainer = _tiny(lr=1e3, ab_update="gradient", grad_clip=None, kstep_horizon=30, kstep_ramp=1,
                    dtype="float32", epochs=5)
    with pytest.raises(TrainingDivergedError, match="diverged"):
        trainer.fit(train, val, goal=env.goal)
    assert not hasattr(trainer, "model_")
    assert list(tmp_path.iterdir()) == []


def test_bad_parameters_raise(pendulum_data):
    env, train, val = pendulum_data
    with pytest.raises(ValueError, match="ab_update"):
        _tiny(ab_update="magic").fit(train, val, goal=env.goal)
    with pytest.raises(ValueError, match="not available"):
        _tiny(device="cuda:7" if not torch.cuda.is_available() else "tpu").fit(train, val, goal=env.goal)
    with pytest.raises(TypeError, match="goal"):
        _tiny().fit(train, val)
    with pytest.raises(TypeError, match="sequence of layer widths"):
        _tiny(hidden=64).fit(train, val, goal=env.goal)


# ---------------------------------------------------------------------------------- persistence
def test_save_load_round_trip_bit_for_bit(tiny_model, tmp_path, pendulum_data):
    _, train, _ = pendulum_data
    _, model = tiny_model
    path = model.save(tmp_path / "dkrc")
    back = koopctl.load(path)
    assert isinstance(back.dictionary, NeuralDictionary)
    a, b = model.dictionary.get_arrays(), back.dictionary.get_arrays()
    assert a.keys() == b.keys()
    for k in a:
        assert a[k].dtype == b[k].dtype and np.array_equal(a[k], b[k])
    for name in ("A_", "B_", "C_", "u0_", "psi_goal_"):
        assert np.array_equal(getattr(model, name), getattr(back, name))
    x0, U = train.states[0][0], train.inputs[0][:20]
    assert np.array_equal(model.predict(x0, U), back.predict(x0, U))
    X = np.vstack(train.states)
    assert np.array_equal(model.lift(X), back.lift(X))


def test_saved_model_works_without_torch(tiny_model, tmp_path, pendulum_data):
    _, train, _ = pendulum_data
    _, model = tiny_model
    path = model.save(tmp_path / "dkrc")
    x0, U = train.states[0][0], train.inputs[0][:15]
    np.save(tmp_path / "x0.npy", x0)
    np.save(tmp_path / "U.npy", U)
    np.save(tmp_path / "expected.npy", model.predict(x0, U))
    script = textwrap.dedent(f"""
        import sys
        sys.modules["torch"] = None  # any `import torch` now raises ImportError
        import numpy as np, casadi as ca
        import koopctl
        m = koopctl.load({str(path)!r})
        x0 = np.load({str(tmp_path / 'x0.npy')!r}); U = np.load({str(tmp_path / 'U.npy')!r})
        P = m.predict(x0, U)
        assert np.array_equal(P, np.load({str(tmp_path / 'expected.npy')!r}))
        fs = m.to_casadi()
        xn = np.asarray(fs["step"](x0, U[0])).ravel()
        assert np.allclose(xn, m.step(x0[None], U[:1])[0], atol=1e-10)
        J = ca.Function("J", [ca.SX.sym("x", 3)], [0])  # CasADi works
        try:
            import torch  # noqa: F401
        except ImportError:
            print("ok-no-torch")
        # training, and only training, needs torch
        data = koopctl.Dataset.from_trajectories([x0 + 0.1 * np.arange(16)[:, None]], [U[:15]])
        try:
            koopctl.DKRC(n_lift=5, kstep_horizon=2).fit(data, goal=x0)
        except koopctl.DependencyNotInstalled as exc:
            assert "pip install" in str(exc) and "koopctl[torch]" in str(exc)
            print("ok-hint")
    """)
    env = dict(os.environ)
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env,
                         timeout=120)
    assert out.returncode == 0, out.stderr
    assert "ok-no-torch" in out.stdout and "ok-hint" in out.stdout


@pytest.mark.slow
def test_default_dkrc_beats_edmd_at_ten_steps():
    """Default training (time-capped) predicts 10 steps better than EDMD-RBF of the same size."""
    from koopctl.metrics import prediction_rmse

    env = koopctl.make_env("Pendulum-v1")
    data = koopctl.collect(env, episodes=60, steps=200, seed=0)
    train, val, test = data.split((0.7, 0.15, 0.15), seed=0)
    model = DKRC(time_limit=60, progress=False, num_threads=1).fit(train, val, goal=env.goal)
    edmd = KoopmanModel(koopctl.RBF(n_centers=model.n_lift_ - 3)).fit(train, goal=env.goal)
    r_dkrc = prediction_rmse(model, test, (10,))[10]
    r_edmd = prediction_rmse(edmd, test, (10,))[10]
    assert np.all(r_dkrc < r_edmd), (r_dkrc, r_edmd)
    assert model.controllability_rank() == model.n_lift_


# ---------------------------------------------------------------------------------- studies
def _study(name):
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "studies" / f"{name}.py"
    spec = importlib.util.spec_from_file_location(f"_study_{name}", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_train_study_quick(tmp_path):
    out = tmp_path / "model"
    assert _study("train_pendulum_dkrc").main(["--quick", "--no-progress", "--out", str(out)]) == 0
    m = koopctl.load(out)
    assert "--quick" in m.meta_["command"] and m.meta_["dkrc_params"]["random_state"] == 0
    assert (out / "evaluation.csv").is_file()
    assert m.form == "linear" and "form" not in m.meta_["command"]


def test_train_study_quick_bilinear(tmp_path):
    out = tmp_path / "model"
    assert _study("train_pendulum_dkrc").main(["--quick", "--no-progress", "--form", "bilinear",
                                               "--out", str(out)]) == 0
    m = koopctl.load(out)
    assert m.form == "bilinear" and m.meta_["dkrc_params"]["form"] == "bilinear"
    assert "--form bilinear" in m.meta_["command"]
    rows = (out / "evaluation.csv").read_text().splitlines()
    assert rows[0].startswith("model,form,") and any(r.startswith("DKRC-bilinear,bilinear,") for r in rows)


def test_ablation_study_quick(tmp_path):
    assert _study("dkrc_ablation").main(["--quick", "--out", str(tmp_path), "--only", "default",
                                         "no k-step loss (horizon=1)"]) == 0
    lines = (tmp_path / "ablation.csv").read_text().splitlines()
    # two configurations in each of the two forms, and EDMD-RBF in each form
    assert len(lines) == 7 and lines[0].startswith("config,form,")
    forms = [line.split(",")[1] for line in lines[1:]]
    assert forms == ["linear", "linear", "bilinear", "bilinear", "linear", "bilinear"]


@pytest.mark.slow
def test_eigenfunctions_study_quick(tmp_path):
    assert _study("eigenfunctions").main(["--quick", "--grid", "9", "--out", str(tmp_path)]) == 0
    assert (tmp_path / "eigenfunctions.png").stat().st_size > 10_000
    assert len((tmp_path / "eigenfunctions.csv").read_text().splitlines()) == 1 + 2 * 2 * 81
