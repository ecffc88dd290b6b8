"""The Pendulum-v1 preset: state [cos θ, sin θ, θ̇], goal upright, the paper's hanging start."""
from __future__ import annotations

from typing import Any

import numpy as np

from .._validation import as_2d
from .preset import EnvPreset

__all__ = ["PendulumPreset"]


def _angle_normalize(theta):
    """Wrap angles into [-π, π), as gymnasium's pendulum does for its cost."""
    return ((theta + np.pi) % (2 * np.pi)) - np.pi


class PendulumPreset(EnvPreset):
    """Pendulum-v1: state = observation ``[cos θ, sin θ, θ̇]`` (θ = 0 upright).

    Goal ``[1, 0, 0]``, bounds ±max_torque (±2), dt 0.05 s, 200 steps. ``Q = diag(1, 1, 0.1)``,
    ``R = diag(0.001)`` reproduce the env's own cost θ² + 0.1 θ̇² + 0.001 u² near the goal, since
    (cos θ − 1)² + sin² θ = 2 − 2 cos θ ≈ θ². Starts: ``"reset"`` (gymnasium's reset,
    |θ| ≤ π, |θ̇| ≤ 1), ``"near_upright"`` (|θ| ≤ 0.5, |θ̇| ≤ 1, via reset options) and
    ``"hanging"`` (the DKRC paper's θ = π + δ, δ ~ U(−0.1, 0.1) from
    ``numpy.random.default_rng(seed)``, θ̇ = 0, wrapped into [−π, π)). ``params`` holds g, m, l,
    max_speed, max_torque and dt read from the env, so a true-model controller can be built
    without gymnasium. Success: |θ| < 0.1 rad and |θ̇| < 0.5 rad/s in each of the last 20 states.
    """

    kind = "pendulum"
    starts = ("reset", "near_upright", "hanging")
    default_goal = (1.0, 0.0, 0.0)
    default_Q = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 0.1))
    default_R = ((0.001,),)
    success_window = 20
    success_tol = (0.1, 0.5)  # |θ| (rad), |θ̇| (rad/s)

    def setup(self, env) -> None:
        un = env.unwrapped
        self.dt = float(un.dt)
        self.params = {
            "g": float(un.g), "m": float(un.m), "l": float(un.l),
            "max_speed": float(un.max_speed), "max_torque": float(un.max_torque), "dt": self.dt,
        }
        self.state_names = ["cos_theta", "sin_theta", "theta_dot"]
        self.input_names = ["torque"]

    def true_dynamics(self, sharpness: float = 20.0):
        """Pendulum-v1's step in the state [cos θ, sin θ, θ̇], a CasADi Function ``f(x, u) -> x_next``.

        θ̇⁺ = c(θ̇ + (3g/(2l) sin θ + 3/(m l²) u) dt) and θ⁺ = θ + θ̇⁺ dt (gymnasium's
        semi-implicit Euler), with θ⁺ entering as the rotation of (cos θ, sin θ) by θ̇⁺ dt and c
        the smooth speed clip of :func:`koopctl.controllers.pendulum_dynamics`,
        c(ω) = ω − sp(ω − M) + sp(−ω − M), sp(y) = log(1 + e^{βy})/β, β = ``sharpness``. The env
        clips u to ±max_torque; the Function does not.
        """
        import casadi as ca

        g, m, l, M, dt = (self.params[k] for k in ("g", "m", "l", "max_speed", "dt"))
        x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)

        def sp(y):
            by = sharpness * y
            return (ca.fmax(by, 0) + ca.log1p(ca.exp(-ca.fabs(by)))) / sharpness

        w = x[2] + (3 * g / (2 * l) * x[1] + 3.0 / (m * l**2) * u[0]) * dt
        w = w - sp(w - M) + sp(-w - M)
        ca_, sa_ = ca.cos(w * dt), ca.sin(w * dt)
        x_next = ca.vertcat(x[0] * ca_ - x[1] * sa_, x[1] * ca_ + x[0] * sa_, w)
        return ca.Function("pendulum_trig", [x, u], [x_next], ["x", "u"], ["x_next"])

    def stage_cost(self):
        """Pendulum-v1's own cost θ² + 0.1 θ̇² + 0.001 u² as a CasADi Function ``l(x, u)``.

        θ = atan2(sin θ, cos θ) is read from the state [cos θ, sin θ, θ̇] (for a predicted state
        off the unit circle, the angle of its (cos, sin) part), so θ² is the env's wrapped
        angle squared. It is not convex in (cos θ, sin θ) away from upright; the MPCs using it
        make their QPs convex (see :class:`koopctl.NonlinearMPC`'s ``stage_cost``).
        """
        import casadi as ca

        x, u = ca.SX.sym("x", 3), ca.SX.sym("u", 1)
        th = ca.atan2(x[1], x[0])
        return ca.Function("pendulum_cost", [x, u], [th**2 + 0.1 * x[2]**2 + 0.001 * u[0]**2],
                           ["x", "u"], ["l"])

    def reset_env(self, env, seed, start):
        if start == "reset":
            obs, _ = env.reset(seed=seed)
        elif start == "near_upright":
            obs, _ = env.reset(seed=seed, options={"x_init": 0.5, "y_init": 1.0})
        else:  # hanging: the DKRC paper's start
            env.reset(seed=seed)
            delta = np.random.default_rng(seed).uniform(-0.1, 0.1)
            theta = float(_angle_normalize(np.pi + delta))
            env.unwrapped.state = np.array([theta, 0.0])
            # the observation the env would report for this state (PendulumEnv._get_obs)
            obs = np.array([np.cos(theta), np.sin(theta), 0.0], dtype=np.float32)
        return obs

    #: |θ| and |θ̇| half-widths of the generic ``"near_goal"`` start (drawn in angle space)
    near_goal_spread_phase = (0.3, 0.5)

    def set_env_state(self, env, x):
        """Set the pendulum to the state x = [cos θ, sin θ, θ̇] (3,); return the observation.

        θ = atan2(sin θ, cos θ), so a point off the unit circle is projected onto it.
        """
        x = np.asarray(x, dtype=float).reshape(-1)
        theta = float(np.arctan2(x[1], x[0]))
        env.unwrapped.state = np.array([theta, float(x[2])])
        return np.array([np.cos(theta), np.sin(theta), float(x[2])], dtype=np.float32)

    def sample_near_goal(self, rng):
        """θ ~ U(±0.3), θ̇ ~ U(±0.5) around upright (:attr:`near_goal_spread_phase`), as a state."""
        a, b = self.near_goal_spread_phase
        theta, thd = rng.uniform(-a, a), rng.uniform(-b, b)
        return np.array([np.cos(theta), np.sin(theta), thd])

    def _theta(self, X: Any) -> tuple[np.ndarray, np.ndarray]:
        X = as_2d(X, "X", n_cols=3, allow_1d_row=True)
        return np.arctan2(X[:, 1], X[:, 0]), X[:, 2]

    def phase(self, X: Any) -> np.ndarray:
        """Phase-plane coordinates ``[θ, θ̇]`` of states.

        Parameters
        ----------
        X : array_like, (T, 3) or (3,)
            States ``[cos θ, sin θ, θ̇]``.

        Returns
        -------
        ndarray, (T, 2)
            θ = atan2(sin θ, cos θ) in [-π, π] (0 upright) and θ̇.
        """
        th, thd = self._theta(X)
        return np.column_stack([th, thd])

    def energy(self, X: Any) -> np.ndarray:
        """Mechanical energy (the Hamiltonian) of states, in joules, zero at upright rest.

        The env's model θ̈ = 3g/(2l) sin θ + 3/(m l²) u is a uniform rod of mass m, length l,
        pivoted at one end (inertia I = m l²/3, centre of mass at l/2, θ = 0 upright), so

            E = ½ (m l²/3) θ̇² − m g (l/2) (1 − cos θ),

        with dE/dt = u θ̇ in continuous time. E = 0 upright at rest, −m g l hanging at rest.

        Parameters
        ----------
        X : array_like, (T, 3) or (3,)

        Returns
        -------
        ndarray, (T,)
        """
        th, thd = self._theta(X)
        g, m, l = self.params["g"], self.params["m"], self.params["l"]
        return 0.5 * (m * l**2 / 3.0) * thd**2 - m * g * (l / 2.0) * (1.0 - np.cos(th))

    def success(self, states, infos=None):
        """Success: |θ| < 0.1 rad and |θ̇| < 0.5 rad/s in each of the last 20 states.

        ``steps_to_success`` is the first step t from which the condition holds in every state
        ``states[t:]`` up to the end. ``infos`` is not used.
        """
        th, thd = self._theta(as_2d(states, "states", n_cols=3))
        ok = (np.abs(th) < self.success_tol[0]) & (np.abs(thd) < self.success_tol[1])
        if ok.shape[0] < self.success_window or not ok[-self.success_window:].all():
            return False, None
        bad = np.flatnonzero(~ok)
        return True, int(bad[-1] + 1) if bad.size else 0
