"""The InvertedPendulum-v5 preset (gymnasium's MuJoCo cart-pole): balance the pole for 1000 steps.

Needs MuJoCo (``pip install "koopctl[mujoco]"``, i.e. ``gymnasium[mujoco]``); the import is
lazy, so koopctl works without it and :func:`koopctl.make_env` names the extra when it is missing.
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

from .._validation import DependencyNotInstalled, as_1d, as_2d
from .preset import EnvPreset

__all__ = ["InvertedPendulumPreset"]

_MUJOCO_HINT = (
    "InvertedPendulum-v5 needs MuJoCo, which is not installed; install it with "
    '`pip install "koopctl[mujoco]"` (or `pip install "gymnasium[mujoco]>=1.0"`)'
)


def require_mujoco() -> None:
    """Raise :class:`DependencyNotInstalled` with an install hint if MuJoCo is missing."""
    try:
        import mujoco  # noqa: F401
    except ImportError as exc:
        raise DependencyNotInstalled(_MUJOCO_HINT) from exc


class InvertedPendulumPreset(EnvPreset):
    """InvertedPendulum-v5: a pole on a cart on a rail, in MuJoCo; +1 for every step alive.

    Notes
    -----
    **State and goal.** State = observation ``[x, θ, ẋ, θ̇]`` (gymnasium's order: qpos =
    cart position on the rail (m) and pole angle from the vertical (rad), then qvel, their
    velocities). Goal zeros(4): upright at rest in the middle of the rail. Input = action, the
    motor command in [−3, 3] (gear 100 on the slider); bounds from the action space. dt is the
    env's, 0.04 s (MuJoCo timestep 0.02 s, frame_skip 2); 1000 steps.

    **Weights** (Bryson's rule, Q_ii = 1/x_i,max², R = 1/u_max²): the episode terminates at
    |θ| > 0.2 rad, so θ_max = 0.2; the rail ends at |x| = 1 m, so x_max = 1; both velocities get
    the scale 1 (m/s, rad/s), at which a pole leaning by less than 0.2 rad is still caught;
    u_max = 3 is the action bound. ``Q = diag(1, 25, 1, 1)``, ``R = [[1/9]]``: the angle is what
    ends an episode, so it dominates; the cart position keeps the cart off the rail's ends.

    **Starts.** ``"reset"``: gymnasium's, every coordinate uniform in ±``reset_noise_scale``
    (0.01) around zero. ``"near_goal"`` (the generic start of :class:`EnvPreset`): reset, then
    the state is set to ``goal + near_goal_spread * U(−1, 1)`` with
    ``near_goal_spread = (0.2, 0.1, 0.3, 0.3)`` through ``env.unwrapped.set_state(qpos, qvel)``;
    a wider box than reset's, still inside the termination limit, for data collection.

    **Success**: the episode lasted 1000 steps without termination (the env's own task).
    ``steps_to_success`` is 1000, the step at which that is decided.
    """

    kind = "inverted_pendulum"
    default_goal = (0.0, 0.0, 0.0, 0.0)
    default_Q = ((1.0, 0.0, 0.0, 0.0), (0.0, 25.0, 0.0, 0.0), (0.0, 0.0, 1.0, 0.0),
                 (0.0, 0.0, 0.0, 1.0))
    default_R = ((1.0 / 9.0,),)
    near_goal_spread = (0.2, 0.1, 0.3, 0.3)
    #: the env's termination limit on |θ| (rad), InvertedPendulumEnv.step
    max_angle = 0.2
    #: steps alive that count as success (the env's time limit)
    success_steps = 1000

    @classmethod
    def gym_target(cls, env_id, gym_kwargs, options):
        require_mujoco()
        return env_id, dict(gym_kwargs)

    def setup(self, env) -> None:
        super().setup(env)
        un = env.unwrapped
        self.params = {
            "dt": self.dt,
            "frame_skip": int(un.frame_skip),
            "timestep": float(un.model.opt.timestep),
            "max_angle": self.max_angle,
            "rail": tuple(float(v) for v in un.model.jnt_range[0]),
        }
        self.state_names = ["x", "theta", "x_dot", "theta_dot"]
        self.input_names = ["force"]

    def set_env_state(self, env, x: Any) -> np.ndarray:
        """Set the MuJoCo state to x = [qpos, qvel] (4,) and return the observation (4,)."""
        x = as_1d(x, "state", size=4)
        un = env.unwrapped
        un.set_state(x[:2].copy(), x[2:].copy())
        return np.concatenate([un.data.qpos, un.data.qvel]).ravel()

    def success(self, states, infos=None) -> tuple[bool, Optional[int]]:
        """Success: :attr:`success_steps` (1000) steps with every |θ| <= 0.2 (alive throughout).

        ``infos`` is not used: the env terminates exactly when |θ| > 0.2, so an episode of
        1000 steps whose states all satisfy the limit was not terminated.
        """
        X = as_2d(states, "states", n_cols=4)
        T = X.shape[0] - 1
        alive = bool(np.all(np.isfinite(X)) and np.all(np.abs(X[:, 1]) <= self.max_angle))
        if T >= self.success_steps and alive:
            return True, self.success_steps
        return False, None
