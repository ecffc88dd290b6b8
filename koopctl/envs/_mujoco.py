"""Setting the state of a gymnasium MuJoCo env: the generic preset's ``"near_goal"`` start.

Gymnasium's MuJoCo envs (subclasses of ``gymnasium.envs.mujoco.MujocoEnv``) publish
``set_state(qpos, qvel)``, the reset pose ``init_qpos`` / ``init_qvel`` around which their own
reset draws, and the sizes ``model.nq`` / ``model.nv``. The observation of a state set that way
is their ``_get_obs()``, the method each of them implements and ``reset`` returns; gymnasium
gives it no public name, so it is read here, in the one place koopctl touches it.
"""
from __future__ import annotations

from typing import Any, Optional

import numpy as np

__all__ = ["MujocoState"]

#: Offsets of the probe states that test whether the observation is [qpos, qvel] (small, so
#: that no clipping of the observation or joint limit is met; two, so a coincidence cannot pass).
_PROBES = (1e-3, -2e-3)


class MujocoState:
    """The qpos / qvel of a gymnasium MuJoCo env: sizes, reset pose, set-and-observe.

    Build with :meth:`detect`; None there for an env that is not a gymnasium MuJoCo env.

    Attributes
    ----------
    nq, nv : int
        Widths of qpos and qvel.
    init_qpos : ndarray, (nq,)
    init_qvel : ndarray, (nv,)
        The env's reset pose (gymnasium's reset perturbs around it).
    obs_is_state : bool
        Whether the observation is exactly ``[qpos, qvel]`` (width nq + nv, equal to it at two
        probe states).
    """

    def __init__(self, nq: int, nv: int, init_qpos: np.ndarray, init_qvel: np.ndarray,
                 obs_is_state: bool) -> None:
        self.nq = int(nq)
        self.nv = int(nv)
        self.init_qpos = np.array(init_qpos, dtype=np.float64).reshape(-1)
        self.init_qvel = np.array(init_qvel, dtype=np.float64).reshape(-1)
        self.obs_is_state = bool(obs_is_state)

    @classmethod
    def detect(cls, env: Any) -> Optional["MujocoState"]:
        """The MuJoCo state of a made gymnasium env, or None if it is not a MuJoCo env.

        The probe states used to test :attr:`obs_is_state` are set on the env and the reset
        pose is set back afterwards (the preset resets the env before any episode anyway).
        """
        un = getattr(env, "unwrapped", env)
        model = getattr(un, "model", None)
        needed = (callable(getattr(un, "set_state", None)) and callable(cls._observer(un))
                  and hasattr(un, "init_qpos") and hasattr(un, "init_qvel")
                  and isinstance(getattr(model, "nq", None), int)
                  and isinstance(getattr(model, "nv", None), int))
        if not needed:
            return None
        nq, nv = int(model.nq), int(model.nv)
        q0 = np.array(un.init_qpos, dtype=np.float64).reshape(-1)
        v0 = np.array(un.init_qvel, dtype=np.float64).reshape(-1)
        if q0.shape != (nq,) or v0.shape != (nv,):
            return None
        state = cls(nq, nv, q0, v0, obs_is_state=False)
        obs_dim = int(np.prod(env.observation_space.shape))
        same = obs_dim == nq + nv
        ramp = np.arange(1.0, nq + nv + 1.0)
        for scale in _PROBES if same else ():
            x = np.concatenate([q0, v0]) + scale * ramp
            obs = state.set(env, x[:nq], x[nq:])
            same = same and obs.shape == x.shape and bool(np.allclose(obs, x, rtol=0, atol=1e-12))
        state.set(env, q0, v0)
        state.obs_is_state = same
        return state

    @staticmethod
    def _observer(un: Any):
        return getattr(un, "_get_obs", None)

    def set(self, env: Any, qpos: Any, qvel: Any) -> np.ndarray:
        """Set the env to (qpos (nq,), qvel (nv,)) and return its observation (obs_dim,)."""
        un = env.unwrapped
        un.set_state(np.array(qpos, dtype=np.float64).reshape(self.nq),
                     np.array(qvel, dtype=np.float64).reshape(self.nv))
        return np.asarray(self._observer(un)(), dtype=np.float64).reshape(-1)

    def observe_pose(self, env: Any) -> np.ndarray:
        """The observation (obs_dim,) at the reset pose (init_qpos, init_qvel), which stays set."""
        return self.set(env, self.init_qpos, self.init_qvel)
