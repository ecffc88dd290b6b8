"""The generic preset: any gymnasium environment with flat Box spaces.

State = observation, input = action, bounds = the action space (or the caller's, inside it);
``goal``, ``Q`` and ``R`` must be given to :func:`koopctl.make_env`. dt is the unwrapped env's
``dt`` (or CartPole's ``tau``) where it has one, else None: MountainCarContinuous-v0, for one,
has no time step, and nothing in koopctl needs one (models and controllers work per step).

Options of :func:`koopctl.make_env` give a generic preset what a registered preset writes as
hooks: ``state_indices=`` the observation entries that form the state, ``success=`` a success
test (by name, so the preset still describes itself as JSON; :mod:`koopctl.envs.success`) and,
on a gymnasium MuJoCo env, the ``"near_goal"`` start, with ``near_goal_spread=`` its width
(:class:`GenericPreset`). No phases.
"""
from __future__ import annotations

from typing import Any, Optional, Sequence, Union

import numpy as np

from .._validation import as_1d, as_2d
from ._mujoco import MujocoState
from .preset import NEAR_GOAL, EnvPreset, Phase
from .success import BUILTIN_SUCCESS, resolve_success, success_name

__all__ = ["GenericPreset", "NEAR_GOAL_SPREAD"]

#: Default half-width of the generic MuJoCo ``"near_goal"`` box in every qpos and qvel
#: coordinate (SI units: 0.1 m or rad, 0.1 m/s or rad/s), a perturbation of the order of
#: gymnasium's own reset noise on its MuJoCo tasks; give ``near_goal_spread=`` for another.
NEAR_GOAL_SPREAD = 0.1

#: Relative and absolute tolerance of "the reset pose observes as the goal".
_POSE_TOL = 1e-6


class GenericPreset(EnvPreset):
    """Any gymnasium id with flat Box observation and action spaces; goal, Q and R required.

    Notes
    -----
    **State entries** (``make_env(..., state_indices=[...])``): the state is the observation's
    entries at these indices, in that order (goal, Q, the goal check and the near-goal check
    are in those coordinates; state names ``x<index>``); default the whole observation. For
    observations with entries that are not a state of the dynamics (a contact or constraint
    force) or that vary only to second order near the goal where another entry varies to first
    order (cos θ beside sin θ at an upright θ = 0): a linear least-squares fit gives such
    entries spurious unstable modes, and an LQR on the model then puts huge gains on them (seen
    on InvertedDoublePendulum-v5, whose observation holds cos θ1, cos θ2 and a constraint force).

    **Success test** (``make_env(..., success=...)``): ``"survived"`` (the episode lasted the
    env's time limit, ``max_episode_steps``: the task of MuJoCo's +1-per-step-alive envs), an
    importable ``"module:function"`` name, or such a function itself, called as
    ``success(states, infos) -> (bool, steps_to_success or None)``. It is recorded by name in
    :meth:`to_dict` and rebuilt by :meth:`from_dict`; a lambda or a nested function has no
    importable name and is refused (:mod:`koopctl.envs.success`). Without one, :meth:`success`
    raises ``NotImplementedError`` (evaluate's ``success`` column is None, and
    :func:`koopctl.learn` chooses on the return alone, with a warning).

    **The "near_goal" start on a gymnasium MuJoCo env** (one with ``unwrapped.set_state(qpos,
    qvel)``, ``init_qpos``, ``init_qvel``, ``model.nq`` / ``nv``): reset, then set

        qpos = q_c + s_q · U(−1, 1),   qvel = v_c + s_v · U(−1, 1)

    per coordinate, drawn from ``numpy.random.default_rng([seed, 7193])`` as every preset's
    ``"near_goal"``, with (s_q, s_v) = ``near_goal_spread`` in qpos / qvel coordinates (a
    number for all nq + nv of them, or nq + nv numbers; default :data:`NEAR_GOAL_SPREAD`). The
    centre (q_c, v_c):

    - when the observation is exactly ``[qpos, qvel]`` (InvertedPendulum-v5), the goal itself
      (state = observation = [qpos, qvel]); :meth:`set_env_state` then sets any state, and
      ``can_set_state`` is True;
    - otherwise (sines and cosines of angles, clipped velocities, contact forces:
      InvertedDoublePendulum-v5), the env's reset pose (``init_qpos``, ``init_qvel``), around
      which gymnasium's own reset draws, offered only when that pose observes as the goal
      (every entry within 1e-6 relative): for a goal elsewhere no pose near it is known, and
      ``reset(start="near_goal")`` says so. Give the goal the reset pose observes as (the
      upright pendulum: x = 0, sin = 0, cos = 1, velocities and forces 0), or write a preset
      subclass with ``set_env_state``.

    Not a MuJoCo env: no ``"near_goal"`` (a preset subclass with ``set_env_state`` and
    ``near_goal_spread`` gives it).
    """

    kind = "generic"
    options = {"near_goal_spread": None, "success": None, "state_indices": None}
    _mujoco: Optional[MujocoState] = None
    _indices: Optional[tuple[int, ...]] = None
    _success = None
    #: (qpos centre, qvel centre, spread (nq + nv,)) of the near-goal box, once configured
    _near_goal: Optional[tuple[np.ndarray, np.ndarray, np.ndarray]] = None
    #: why "near_goal" is not offered (for the messages), "" where it is
    _no_near_goal = ""

    def setup(self, env) -> None:
        """Read dt; check the state indices and the success test; detect a MuJoCo state to set."""
        super().setup(env)
        where = f"make_env({self.env_id!r})"
        self._indices = _indices(self.options.get("state_indices"), self._obs_dim, where)
        if self._indices is not None:
            self.options = {**self.options, "state_indices": list(self._indices)}
            self.state_names = [f"x{i}" for i in self._indices]
        name = success_name(self.options.get("success"), where)
        if name == "survived" and self.max_episode_steps is None:
            raise ValueError(f"{where}: success='survived' needs the env's time limit, which it "
                             "does not have; pass max_episode_steps=... to make_env, or another "
                             "success test")
        self.options = {**self.options, "success": name}
        self._success = resolve_success(name, where)
        self._mujoco = MujocoState.detect(env)

    def configure(self, env, goal: Any, Q: Any, R: Any, bounds: Any,
                  phases: Optional[Sequence[Phase]]) -> None:
        super().configure(env, goal, Q, R, bounds, phases)
        self._configure_near_goal(env)

    def _configure_near_goal(self, env) -> None:
        where = f"make_env({self.env_id!r})"
        given = self.options.get("near_goal_spread")
        mj = self._mujoco
        if mj is None:
            self._no_near_goal = (
                f"{self.env_id} is not a gymnasium MuJoCo env (no unwrapped.set_state(qpos, qvel)), "
                "so the generic preset cannot set its state; a preset subclass with "
                "set_env_state(env, x) and near_goal_spread gives the start "
                "(kc.envs.register_preset)")
            if given is not None:
                raise ValueError(f"{where}: near_goal_spread= sets the width of the 'near_goal' "
                                 f"start, which the generic preset offers on MuJoCo envs only: "
                                 f"{self._no_near_goal}")
            return
        size = mj.nq + mj.nv
        if given is None:
            spread = np.full(size, NEAR_GOAL_SPREAD)
        else:
            arr = np.asarray(given, dtype=np.float64)
            spread = (np.full(size, float(arr)) if arr.ndim == 0 else
                      as_1d(arr, f"{where} near_goal_spread (qpos then qvel coordinates, "
                                 f"nq + nv = {mj.nq} + {mj.nv})", size=size))
            if not (np.all(np.isfinite(spread)) and np.all(spread >= 0)):
                raise ValueError(f"{where}: near_goal_spread must be finite and >= 0, got {given!r}")
            self.options = {**self.options, "near_goal_spread":
                            float(arr) if arr.ndim == 0 else spread.tolist()}
        identity = mj.obs_is_state and self._state_is_observation()
        if identity:
            centre = self.goal.copy()
        else:
            x0 = self.observe(mj.observe_pose(env))
            off = np.abs(x0 - self.goal) > _POSE_TOL * (1.0 + np.abs(self.goal))
            if off.any():
                parts = ", ".join(f"{self.state_names[i]}: {x0[i]:.6g} (goal {self.goal[i]:.6g})"
                                  for i in np.flatnonzero(off)[:6])
                self._no_near_goal = (
                    f"the observation of {self.env_id} is not [qpos, qvel], so the generic "
                    "'near_goal' start draws around the env's reset pose (init_qpos, init_qvel), "
                    f"but that pose observes as another state than the goal ({parts}); give the "
                    "goal the reset pose observes as, or a preset subclass with "
                    "set_env_state(env, x)")
                return
            centre = np.concatenate([mj.init_qpos, mj.init_qvel])
        self._near_goal = (centre[:mj.nq].copy(), centre[mj.nq:].copy(), spread)
        self._no_near_goal = ""
        if identity:
            self.near_goal_spread = tuple(spread.tolist())  # sample_near_goal in state coordinates
        if NEAR_GOAL not in self.starts:
            self.starts = tuple(self.starts) + (NEAR_GOAL,)

    # ------------------------------------------------------------------ state
    def _state_is_observation(self) -> bool:
        return self._indices is None and type(self).state_map is GenericPreset.state_map

    def state_map(self, O: np.ndarray) -> np.ndarray:
        """Observations (T, obs_dim) to states: the entries ``state_indices``, else all of them."""
        return O.copy() if self._indices is None else O[:, list(self._indices)]

    def state_bounds(self, env) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """The observation space's bounds of the state entries (None under a subclass's map)."""
        if type(self).state_map is not GenericPreset.state_map:
            return None
        space = env.observation_space
        low, high = (np.asarray(b, dtype=float).reshape(-1) for b in (space.low, space.high))
        idx = slice(None) if self._indices is None else list(self._indices)
        return low[idx], high[idx]

    # ------------------------------------------------------------------ near_goal
    @property
    def can_set_state(self) -> bool:
        """Whether :meth:`set_env_state` sets any state: a MuJoCo env observed as [qpos, qvel]."""
        mj = self._mujoco
        return bool(mj is not None and mj.obs_is_state and self._state_is_observation())

    def set_env_state(self, env, x: Any) -> np.ndarray:
        """Set the MuJoCo state to x = [qpos, qvel] (n,) and return the observation (n,).

        Only where the observation is [qpos, qvel] (:attr:`can_set_state`); otherwise no map
        from a state back to qpos and qvel is known (``NotImplementedError``).
        """
        if not self.can_set_state:
            return super().set_env_state(env, x)
        mj = self._mujoco
        x = as_1d(x, "state", size=mj.nq + mj.nv)
        return mj.set(env, x[:mj.nq], x[mj.nq:])

    def set_near_goal(self, env, rng: np.random.Generator) -> np.ndarray:
        """qpos, qvel drawn in the box around the near-goal centre (class notes); the observation."""
        if self._near_goal is None:  # pragma: no cover - check_start refuses the start first
            raise ValueError(f"{self.env_id}: {self._no_near_goal}")
        q, v, spread = self._near_goal
        x = np.concatenate([q, v]) + spread * rng.uniform(-1.0, 1.0, size=spread.shape[0])
        return self._mujoco.set(env, x[:q.shape[0]], x[q.shape[0]:])

    def check_start(self, start: str) -> None:
        if start == NEAR_GOAL and start not in self.starts and self._no_near_goal:
            raise ValueError(f"{self.env_id}: unknown start {start!r}; expected one of "
                             f"{list(self.starts)}: {self._no_near_goal}")
        super().check_start(start)

    # ------------------------------------------------------------------ success
    def success(self, states: Any, infos: Union[None, dict, Sequence[dict]] = None
                ) -> tuple[bool, Optional[int]]:
        """The test given as ``make_env(..., success=...)`` (class notes); none: NotImplementedError.

        ``"survived"``: the episode's T + 1 states reach T = ``max_episode_steps``
        (an episode run for the env's time limit: gymnasium truncates there, and a termination
        earlier ends it shorter); ``steps_to_success`` is ``max_episode_steps``.
        """
        name = self.options.get("success")
        if name is None:
            raise NotImplementedError(
                f"{self.env_id}: no success criterion is defined for this environment; give "
                f"make_env(..., success=...): {', '.join(map(repr, BUILTIN_SUCCESS))} or a "
                "'module:function' name")
        if name == "survived":
            X = as_2d(states, "states", n_cols=self.n_state)
            T = X.shape[0] - 1
            if T >= self.max_episode_steps:
                return True, int(self.max_episode_steps)
            return False, None
        out = self._success(states, infos)
        if not (isinstance(out, tuple) and len(out) == 2):
            raise TypeError(f"{self.env_id}: success test {name!r} returned {out!r}; it must "
                            "return (success: bool, steps_to_success: int or None)")
        ok, steps = out
        return bool(ok), (None if steps is None else int(steps))


def _indices(given: Any, obs_dim: int, where: str) -> Optional[tuple[int, ...]]:
    """``state_indices`` checked: distinct observation indices in [0, obs_dim), or None."""
    if given is None:
        return None
    try:
        idx = [int(i) for i in given]
        ok = all(float(i) == j for i, j in zip(given, idx))
    except (TypeError, ValueError):
        ok = False
    if not ok or not idx:
        raise TypeError(f"{where}: state_indices must be a non-empty sequence of int observation "
                        f"indices, got {given!r}")
    bad = [i for i in idx if not 0 <= i < obs_dim]
    if bad or len(set(idx)) != len(idx):
        raise ValueError(f"{where}: state_indices {idx} must be distinct indices into the "
                         f"observation of width {obs_dim} (0 to {obs_dim - 1})")
    return tuple(idx)
