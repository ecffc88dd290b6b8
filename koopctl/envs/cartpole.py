"""The CartPoleSwingUp-v0 preset (pip ``gymnasium-cartpole-swingup``): swing the pole up, hold it.

State = the env's trig observation ``[x, ẋ, sin θ, cos θ, θ̇]`` (θ = 0 upright, π hanging),
goal ``[0, 0, 0, 1, 0]``, input = the env action u ∈ [−1, 1] (force = ``force_mag`` · u).
The package is imported lazily (it registers the gymnasium id on import); without it
:func:`koopctl.make_env` raises :class:`~koopctl.DependencyNotInstalled` naming the ``cartpole``
extra. The env's equations are public and short, so the preset also gives them as a CasADi
Function (:meth:`CartPolePreset.true_dynamics`) for a true-model MPC
(:class:`koopctl.TrueModelMPC`).
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from .._validation import DependencyNotInstalled, as_2d
from .preset import EnvPreset

__all__ = ["CartPolePreset", "cartpole_dynamics"]

_HINT = ('CartPoleSwingUp-v0 needs the package gymnasium-cartpole-swingup, which is not '
         'installed; install it with `pip install "koopctl[cartpole]"` (or '
         '`pip install gymnasium-cartpole-swingup`)')

#: The physical parameters read from the unwrapped env, in the names of ``params``.
_PARAMS = ("g", "m_c", "m_p", "l", "force_mag", "b", "dt", "x_threshold")


def cartpole_dynamics(params: dict[str, float]):
    """The env's step in the trig state, as a CasADi Function ``f(x, u) -> x_next``.

    x = [x, ẋ, sin θ, cos θ, θ̇] (5, 1), u (1, 1) the action (force F = force_mag · u). With
    s = sin θ, c = cos θ, M = m_c + m_p (the package's explicit-Euler step):

        ẍ = (−2 m_p l θ̇² s + 3 m_p g s c + 4 F − 4 b ẋ) / (4 M − 3 m_p c²)
        θ̈ = (−3 m_p l θ̇² s c + 6 M g s + 6 (F − b ẋ) c) / (4 l M − 3 m_p l c²)
        x⁺ = x + ẋ dt,  ẋ⁺ = ẋ + ẍ dt,  θ̇⁺ = θ̇ + θ̈ dt,  θ⁺ = θ + θ̇ dt,

    where θ⁺ enters as the rotation (s⁺, c⁺) = (s cos(θ̇ dt) + c sin(θ̇ dt),
    c cos(θ̇ dt) − s sin(θ̇ dt)). The env wraps θ into [−π, π); sin and cos do not see the
    wrap, so the Function is smooth. The env clips u to [−1, 1]; the Function does not (an MPC
    keeps u inside its bounds, and a clip would make it non-smooth there). The env steps in
    float32, so the two agree to float32 round-off.

    Parameters
    ----------
    params : dict
        ``g, m_c, m_p, l, force_mag, b, dt`` (:attr:`CartPolePreset.params`).

    Returns
    -------
    casadi.Function
        ``cartpole(x[5], u[1]) -> x_next[5]``, inputs named ``x``, ``u``, output ``x_next``.
    """
    import casadi as ca

    missing = [k for k in _PARAMS[:-1] if k not in params]
    if missing:
        raise ValueError(f"cart-pole parameters missing: {', '.join(missing)}; pass "
                         "CartPolePreset.params")
    g, mc, mp, l, fm, b, dt = (float(params[k]) for k in _PARAMS[:-1])
    M = mc + mp
    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u", 1)
    pos, vel, s, c, om = x[0], x[1], x[2], x[3], x[4]
    F = fm * u[0]
    xacc = (-2 * mp * l * om**2 * s + 3 * mp * g * s * c + 4 * F - 4 * b * vel) / (4 * M - 3 * mp * c**2)
    thacc = (-3 * mp * l * om**2 * s * c + 6 * M * g * s + 6 * (F - b * vel) * c) / (
        4 * l * M - 3 * mp * l * c**2)
    ca_, sa_ = ca.cos(om * dt), ca.sin(om * dt)
    x_next = ca.vertcat(pos + vel * dt, vel + xacc * dt, s * ca_ + c * sa_, c * ca_ - s * sa_,
                        om + thacc * dt)
    return ca.Function("cartpole", [x, u], [x_next], ["x", "u"], ["x_next"])


class CartPolePreset(EnvPreset):
    """CartPoleSwingUp-v0 with ``obs_mode="trig"``: swing the pole up from hanging and hold it.

    Notes
    -----
    **Environment.** The package's defaults: dt 0.1 s, track ±2.4 m (leaving it terminates
    the episode), force 10 N per unit action, cart and pole 0.5 kg, pole 0.6 m, friction 0.1;
    reward cos θ · cos x per step. ``obs_mode`` is always ``"trig"`` (any other raises); the
    episode length is 300 steps (30 s), gymnasium's ``max_episode_steps``: pass
    ``max_episode_steps=...`` to :func:`koopctl.make_env` to change it. Other keywords (``dt``,
    ``friction``, ``force_mag``, ...) go to the env and are read back into :attr:`params`.

    **State, goal, input.** State = observation ``[x, ẋ, sin θ, cos θ, θ̇]``, goal
    ``[0, 0, 0, 1, 0]`` (upright, cart centred, at rest), input u ∈ [−1, 1].

    **Weights.** ``Q = diag(1, 0.1, 1, 1, 0.1)``, ``R = 0.01``. The reward is
    cos θ cos x ≈ 1 − θ²/2 − x²/2 near the goal, and (cos θ − 1)² + sin² θ = 2 − 2 cos θ ≈ θ²,
    so weight 1 on x, sin θ and cos θ makes the quadratic cost twice the per-step reward loss
    to second order; the small velocity weights damp the hold without making the controller
    fight the swing (which needs speed); R = 0.01 on an input of unit range keeps the full
    force cheap enough for the energy pumping a swing-up needs.

    **Starts.** ``"reset"``: the env's own (hanging, every entry ~ N(mean, 0.05²));
    ``"near_goal"``: near upright, for data that covers the region a controller must hold
    (x, θ ~ U(−0.5, 0.5) m / rad, ẋ, θ̇ ~ U(−1, 1), from ``numpy.random.default_rng(seed)``,
    through the env's ``reset(options={"initial_state": ...})``).

    **Success.** The pole held up, cos θ > 0.95, in each of the last 50 states, with the cart
    on the track (|x| ≤ x_threshold) in all of them; ``steps_to_success`` is the first step
    from which that holds to the end.
    """

    kind = "cartpole"
    starts = ("reset", "near_goal")
    default_goal = (0.0, 0.0, 0.0, 1.0, 0.0)
    default_Q = (1.0, 0.1, 1.0, 1.0, 0.1)
    default_R = ((0.01,),)
    #: episode length in steps (gymnasium's max_episode_steps unless the caller gives one)
    episode_steps = 300
    success_window = 50
    success_cos = 0.95
    #: half-widths of the "near_goal" start box: x (m), ẋ (m/s), θ (rad), θ̇ (rad/s)
    near_goal_box = (0.5, 1.0, 0.5, 1.0)

    @classmethod
    def register_gym(cls, env_id: str) -> None:
        """Import ``gymnasium_cartpole_swingup`` (which registers the id with gymnasium)."""
        try:
            import gymnasium_cartpole_swingup  # noqa: F401
        except ImportError as exc:
            raise DependencyNotInstalled(_HINT) from exc

    @classmethod
    def gym_target(cls, env_id: str, gym_kwargs: dict[str, Any],
                   options: dict[str, Any]) -> tuple[str, dict[str, Any]]:
        kwargs = dict(gym_kwargs)
        if kwargs.get("obs_mode", "trig") != "trig":
            raise ValueError(f"make_env({env_id!r}): the preset's state is the trig observation; "
                             f"do not pass obs_mode={kwargs['obs_mode']!r}")
        kwargs["obs_mode"] = "trig"
        kwargs.setdefault("max_episode_steps", cls.episode_steps)
        return env_id, kwargs

    def setup(self, env) -> None:
        un = env.unwrapped
        self.dt = float(un.dt)
        self.params = {"g": float(un.g), "m_c": float(un.m_c), "m_p": float(un.m_p),
                       "l": float(un.l), "force_mag": float(un.force_mag), "b": float(un.b),
                       "dt": self.dt, "x_threshold": float(un.x_threshold)}
        self.state_names = ["x", "x_dot", "sin_theta", "cos_theta", "theta_dot"]
        self.input_names = ["force"]

    def reset_env(self, env, seed: Optional[int], start: str):
        if start == "reset":
            obs, _ = env.reset(seed=seed)
        else:  # near_goal
            hx, hxd, hth, hthd = self.near_goal_box
            r = np.random.default_rng(seed).uniform(-1.0, 1.0, size=4)
            init = [hx * r[0], hxd * r[1], hth * r[2], hthd * r[3]]
            obs, _ = env.reset(seed=seed, options={"initial_state": init})
        return obs

    def true_dynamics(self):
        """The env's step in the trig state, :func:`cartpole_dynamics` of :attr:`params`."""
        return cartpole_dynamics(self.params)

    def success(self, states, infos=None):
        """Success: cos θ > 0.95 and |x| ≤ x_threshold in each of the last 50 states.

        ``steps_to_success`` is the first step t from which the condition holds in every state
        ``states[t:]``. ``infos`` is not used.
        """
        X = as_2d(states, "states", n_cols=5)
        ok = (X[:, 3] > self.success_cos) & (np.abs(X[:, 0]) <= self.params["x_threshold"])
        if ok.shape[0] < self.success_window or not ok[-self.success_window:].all():
            return False, None
        bad = np.flatnonzero(~ok)
        return True, int(bad[-1] + 1) if bad.size else 0
