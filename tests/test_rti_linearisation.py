"""NonlinearMPC's real-time iteration rolls out and linearises the model form's step as MX dense
products (OptimalControlProblem(linearisation=...)): the closed loop is the SX path's bit for bit."""
import numpy as np
import pytest

import koopctl as kc
import koopctl.controllers.mpc as mpc


def _loop(ctrl, env, seed, steps):
    ctrl.reset()
    x, us = env.reset(seed, start="hanging"), []
    for _ in range(steps):
        u = ctrl(x)
        us.append(u)
        x = env.step(np.clip(u, *env.bounds))[0]
    return np.array(us)


@pytest.mark.parametrize("kw", [{}, {"shooting": "multiple"},
                                {"state_bounds": (np.array([-np.inf, -np.inf, -6.0]),
                                                  np.array([np.inf, np.inf, 6.0]))}],
                         ids=["single", "multiple", "state rows"])
def test_rti_closed_loop_is_the_sx_paths_bit_for_bit(monkeypatch, kw):
    """Default, multiple shooting (the QP's prediction is the next linearisation trajectory,
    Γ δW from its blocks) and with state rows (Γ as the matrix): the same inputs bit for bit."""
    env = kc.make_env("Pendulum-v1")
    model = kc.load("models/pendulum_dkrc_bilinear")
    fast = kc.NonlinearMPC(model, 12, env.Q, env.R, env.bounds, **kw)
    assert fast.ocp.linearisation is not None      # the MX path is the default for the RTI
    monkeypatch.setattr(mpc, "_lifted_linearisation", lambda model: {})
    slow = kc.NonlinearMPC(model, 12, env.Q, env.R, env.bounds, **kw)
    assert slow.ocp.linearisation is None
    for seed in (0, 1):
        np.testing.assert_array_equal(_loop(fast, env, seed, 25), _loop(slow, env, seed, 25))


def test_converged_mode_keeps_the_sx_step():
    """IPOPT differentiates the step itself: mode="converged" keeps the SX step (mode="sqp"
    uses the MX path with the form's curvature: tests/test_sqp_curvature.py)."""
    env = kc.make_env("Pendulum-v1")
    model = kc.load("models/pendulum_dkrc_bilinear")
    ctrl = kc.NonlinearMPC(model, 5, env.Q, env.R, env.bounds, mode="converged")
    assert ctrl.ocp.linearisation is None and not ctrl.ocp.dynamics.is_a("MXFunction")
    sqp = kc.NonlinearMPC(model, 5, env.Q, env.R, env.bounds, mode="sqp")
    assert sqp.ocp.linearisation is not None and sqp.ocp.curvature is not None
