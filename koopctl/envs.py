"""Environments: presets, rollouts, data collection and evaluation in gymnasium.

This is the only module of koopctl that imports gymnasium (lazily, inside functions), so the rest
of the library (models, controllers, saved models) works without it.

An :class:`EnvPreset` fixes everything a controller needs to know about an environment: the state
map (observation -> state, rows = time steps), the action map (input -> env action), the goal, the
quadratic weights ``Q`` and ``R``, the box input bounds, the time step and the episode length.
Build one with :func:`make_env`:

- ``"Pendulum-v1"``: state = observation ``[cos θ, sin θ, θ̇]``, goal upright at rest.
- ``"LunarLanderContinuous-v3"`` (or ``"LunarLander-v3"`` with ``continuous=True``): the DKRC
  paper's 6-D state ``[x, y, θ, ẋ, ẏ, θ̇]`` taken from the 8-D observation, goal on the pad.
- any other gymnasium id with 1-D ``Box`` observation and action spaces: state = observation;
  ``goal``, ``Q`` and ``R`` must be given.

:func:`collect` gathers the paper's training data (an untrained random actor plus
Ornstein-Uhlenbeck noise), :func:`rollout` runs one episode of any policy, and :func:`evaluate`
runs a controller in the real gymnasium environment over many seeds and returns a DataFrame.
"""
from __future__ import annotations

import difflib
import json
import math
import time
import warnings
from collections import Counter
from typing import Any, Callable, Iterable, Optional, Sequence, Union

import numpy as np

from ._validation import (
    DependencyNotInstalled,
    UnknownEnvironmentError,
    as_1d,
    as_2d,
    as_square,
    check_bounds,
    check_positive_int,
    check_psd,
)
from .data import Dataset

__all__ = ["EnvPreset", "make_env", "collect", "rollout", "evaluate"]

_DICT_FORMAT = 1
_VIOLATION_TOL = 1e-9

_GYM_HINT = 'gymnasium is not installed; install it with `pip install "gymnasium>=1.0"`'
_BOX2D_HINT = (
    "LunarLander needs Box2D, which is not installed; install it with "
    '`pip install "koopctl[box2d]"` (or `pip install swig "gymnasium[box2d]"`)'
)


# ---------------------------------------------------------------------------------- imports
def _gym():
    """Import gymnasium lazily, with an install hint if it is missing."""
    try:
        import gymnasium
    except ImportError as exc:
        raise DependencyNotInstalled(_GYM_HINT) from exc
    return gymnasium


def _require_box2d() -> None:
    try:
        import Box2D  # noqa: F401
    except ImportError as exc:
        raise DependencyNotInstalled(_BOX2D_HINT) from exc


def _gym_make(gym_id: str, kwargs: dict[str, Any]):
    """``gymnasium.make`` with koopctl's errors for missing dependencies and bad arguments."""
    gym = _gym()
    try:
        return gym.make(gym_id, **kwargs)
    except gym.error.DependencyNotInstalled as exc:
        raise DependencyNotInstalled(f"{gym_id}: {exc}") from exc
    except TypeError as exc:
        raise TypeError(
            f"gymnasium.make({gym_id!r}) rejected the keyword argument(s) "
            f"{sorted(kwargs)}: {exc}"
        ) from exc


def _angle_normalize(theta):
    """Wrap angles into [-π, π), as gymnasium's pendulum does for its cost."""
    return ((theta + np.pi) % (2 * np.pi)) - np.pi


# ---------------------------------------------------------------------------------- presets
class EnvPreset:
    """A gymnasium environment with a state map, goal, weights and input bounds.

    Build presets with :func:`make_env` (or :meth:`from_dict`), not with the constructor.

    Attributes
    ----------
    env_id : str
        The id given to :func:`make_env` (``"Pendulum-v1"``, ``"LunarLanderContinuous-v3"``, ...).
    gym_id : str
        The id passed to ``gymnasium.make``.
    gym_kwargs : dict
        Keyword arguments given by the user and passed to ``gymnasium.make``.
    goal : ndarray, (n,)
        Goal state.
    Q : ndarray, (n, n)
        State weight, symmetric positive semi-definite.
    R : ndarray, (m, m)
        Input weight, symmetric positive definite.
    action_bounds : tuple of ndarray, ((m,), (m,))
        Finite box bounds ``(low, high)`` on the input, in preset input coordinates.
    dt : float or None
        Time step of one env step in seconds (None if the env does not say).
    n_state, n_input : int
        Widths n of a state and m of an input.
    state_names, input_names : list of str
    max_episode_steps : int or None
        The env's time limit.
    params : dict
        Physical parameters read from the unwrapped env (preset-specific; see :func:`make_env`).
    starts : tuple of str
        The values accepted by ``reset(start=...)``.
    """

    kind = "generic"
    starts: tuple[str, ...] = ("reset",)

    def __init__(
        self,
        env_id: str,
        gym_id: str,
        gym_kwargs: dict[str, Any],
        make_kwargs: dict[str, Any],
        goal: np.ndarray,
        Q: np.ndarray,
        R: np.ndarray,
        action_bounds: tuple[np.ndarray, np.ndarray],
        dt: Optional[float],
        max_episode_steps: Optional[int],
        state_names: list[str],
        input_names: list[str],
        params: dict[str, Any],
        obs_dim: int,
    ) -> None:
        self.env_id = env_id
        self.gym_id = gym_id
        self.gym_kwargs = dict(gym_kwargs)
        self._make_kwargs = dict(make_kwargs)
        self.goal = goal
        self.Q = Q
        self.R = R
        self.action_bounds = action_bounds
        self.dt = dt
        self.max_episode_steps = max_episode_steps
        self.state_names = list(state_names)
        self.input_names = list(input_names)
        self.params = dict(params)
        self._obs_dim = obs_dim
        self._env = None
        self._needs_reset = True

    # ------------------------------------------------------------------ sizes, repr, pickling
    @property
    def n_state(self) -> int:
        """Width n of a state."""
        return int(self.goal.shape[0])

    @property
    def n_input(self) -> int:
        """Width m of an input."""
        return int(self.R.shape[0])

    def __repr__(self) -> str:
        return (
            f"EnvPreset({self.env_id!r}, n_state={self.n_state}, n_input={self.n_input}, "
            f"dt={self.dt})"
        )

    def __getstate__(self) -> dict:
        state = dict(self.__dict__)
        state["_env"] = None  # a live gymnasium env is not shipped to other processes
        state["_needs_reset"] = True
        return state

    def __enter__(self) -> "EnvPreset":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ------------------------------------------------------------------ envs
    def make(self):
        """A fresh gymnasium environment (with gymnasium's usual wrappers) for this preset."""
        return _gym_make(self.gym_id, self._make_kwargs)

    def _get_env(self):
        if self._env is None:
            self._env = self.make()
            self._needs_reset = True
        return self._env

    def close(self) -> None:
        """Close the internal environment (a later :meth:`reset` opens a new one)."""
        if self._env is not None:
            self._env.close()
            self._env = None
        self._needs_reset = True

    # ------------------------------------------------------------------ maps
    def observe(self, obs: Any) -> np.ndarray:
        """Map an observation to a state.

        Parameters
        ----------
        obs : array_like, (obs_dim,) or (T, obs_dim)
            One observation or observations in rows.

        Returns
        -------
        ndarray, (n,) or (T, n)
        """
        O = self._check_obs(obs)
        X = self._observe_rows(O)
        return X[0] if np.ndim(obs) == 1 else X

    def _check_obs(self, obs: Any) -> np.ndarray:
        return as_2d(obs, "obs", n_cols=self._obs_dim, allow_1d_row=True)

    def _observe_rows(self, O: np.ndarray) -> np.ndarray:
        return O.copy()

    def to_action(self, u: Any) -> np.ndarray:
        """Map an input in preset coordinates to the env action (the identity here).

        Parameters
        ----------
        u : array_like, (m,)

        Returns
        -------
        ndarray, (m,), float64
            The action handed to ``env.step``. No clipping here: :func:`rollout` clips to
            :attr:`action_bounds` before calling this.
        """
        return as_1d(u, "u", size=self.n_input).copy()

    # ------------------------------------------------------------------ stepping
    def reset(self, seed: Optional[int] = None, start: str = "reset") -> np.ndarray:
        """Reset the internal environment and return the initial state (n,).

        Parameters
        ----------
        seed : int, optional
            Seed of ``env.reset(seed=...)`` (and of any extra randomness of ``start``); the same
            seed gives the same initial state.
        start : str
            One of :attr:`starts`; ``"reset"`` is gymnasium's own reset.
        """
        self._check_start(start)
        if seed is not None:
            seed = check_positive_int(seed, "seed", minimum=0)
        env = self._get_env()
        obs = self._reset_env(env, seed, start)
        self._needs_reset = False
        return self.observe(obs)

    def _check_start(self, start: str) -> None:
        if start not in self.starts:
            raise ValueError(
                f"{self.env_id}: unknown start {start!r}; expected one of {list(self.starts)}"
            )

    def _reset_env(self, env, seed: Optional[int], start: str):
        obs, _ = env.reset(seed=seed)
        return obs

    def step(self, u: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply input ``u`` (m,) for one env step.

        The input is passed through :meth:`to_action` unclipped (the env clips as it does);
        :func:`rollout` is the place that enforces :attr:`action_bounds`.

        Returns
        -------
        state : ndarray, (n,)
        reward : float
        terminated, truncated : bool
        info : dict
            The env's info, plus preset-specific entries (the lander adds ``lander_awake``,
            ``lander_crashed`` and ``legs_contact``, a pair of bools).
        """
        if self._env is None or self._needs_reset:
            raise RuntimeError(f"{self.env_id}: call reset(seed) before step(u)")
        action = self.to_action(u)
        obs, reward, terminated, truncated, info = self._env.step(action)
        info = self._augment_info(dict(info))
        return self.observe(obs), float(reward), bool(terminated), bool(truncated), info

    def _augment_info(self, info: dict) -> dict:
        return info

    # ------------------------------------------------------------------ task helpers
    def success(self, states: Any, infos: Union[None, dict, Sequence[dict]] = None
                ) -> tuple[bool, Optional[int]]:
        """Whether an episode reached the task's goal.

        Parameters
        ----------
        states : array_like, (T + 1, n)
            The episode's states.
        infos : dict or list of dict, optional
            The infos returned by :meth:`step` (a list, one per step, or the final one).

        Returns
        -------
        success : bool
        steps_to_success : int or None
            The step from which the task counts as done (None if not successful).

        Raises
        ------
        NotImplementedError
            For generic environments, which have no built-in success criterion.
        """
        raise NotImplementedError(f"{self.env_id}: no success criterion is defined for this environment")

    def phase(self, X: Any) -> np.ndarray:
        """Phase-plane coordinates of states (pendulum only); (T, 2)."""
        raise NotImplementedError(f"{self.env_id}: no phase-plane map is defined for this environment")

    def energy(self, X: Any) -> np.ndarray:
        """Mechanical energy of states (pendulum only); (T,)."""
        raise NotImplementedError(f"{self.env_id}: no energy is defined for this environment")

    # ------------------------------------------------------------------ serialisation
    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable description (for saved-model metadata); see :meth:`from_dict`."""
        for key, value in self.gym_kwargs.items():
            try:
                json.dumps(value)
            except (TypeError, ValueError):
                raise TypeError(
                    f"{self.env_id}: gym keyword argument {key!r}={value!r} is not JSON-serialisable"
                ) from None
        return {
            "format": _DICT_FORMAT,
            "env_id": self.env_id,
            "gym_id": self.gym_id,
            "gym_kwargs": dict(self.gym_kwargs),
            "goal": self.goal.tolist(),
            "Q": self.Q.tolist(),
            "R": self.R.tolist(),
            "action_bounds": [self.action_bounds[0].tolist(), self.action_bounds[1].tolist()],
            "dt": self.dt,
            "max_episode_steps": self.max_episode_steps,
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EnvPreset":
        """Rebuild a preset from :meth:`to_dict` output.

        Warns if the rebuilt environment's ``dt`` differs from the recorded one (a model trained
        at one time step does not transfer to another).
        """
        if not isinstance(d, dict) or d.get("format") != _DICT_FORMAT:
            raise ValueError(f"not a koopctl environment description (format {_DICT_FORMAT}): {d!r}")
        preset = make_env(
            d["env_id"], goal=d["goal"], Q=d["Q"], R=d["R"],
            action_bounds=tuple(d["action_bounds"]), action_map=d.get("action_map"),
            **d.get("gym_kwargs", {}),
        )
        if d.get("dt") is not None and preset.dt is not None and not math.isclose(d["dt"], preset.dt):
            warnings.warn(f"{d['env_id']}: recorded dt={d['dt']} but the environment has dt={preset.dt}")
        return preset

    # ------------------------------------------------------------------ internals
    def _episode_steps(self, steps: Optional[int]) -> int:
        if steps is None:
            if self.max_episode_steps is None:
                raise ValueError(f"{self.env_id} has no time limit; give steps=")
            return int(self.max_episode_steps)
        return check_positive_int(steps, "steps")


class _PendulumPreset(EnvPreset):
    kind = "pendulum"
    starts = ("reset", "near_upright", "hanging")
    success_window = 20
    success_tol = (0.1, 0.5)  # |θ| (rad), |θ̇| (rad/s)

    def _reset_env(self, env, seed, start):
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


class _SigmaDelta:
    """First-order sigma-delta (pulse-density) modulator for one engine of the lander.

    The engine can deliver a thrust fraction of 0 or anything in [``lo``, 1] (with a sign for
    the side engines); a requested mean fraction ``u`` with |u| < ``lo`` is produced as a
    deterministic pulse train. Each step the carried error e is added to the request,
    d = u + e, quantised to the nearest deliverable level q (0 for |d| < lo/2, ±lo for
    lo/2 <= |d| < lo, d itself up to ±1 above), and e <- d − q. |e| <= lo/2 always, so the
    running mean of q tracks u with an error that shrinks as 1/steps, and for |u| >= lo the
    output is u itself (once any earlier error has been paid out).
    """

    def __init__(self, lo: float, signed: bool) -> None:
        self.lo = float(lo)
        self.signed = bool(signed)
        self.error = 0.0

    def reset(self) -> None:
        self.error = 0.0

    def __call__(self, u: float) -> float:
        d = u + self.error
        a = abs(d)
        if a < 0.5 * self.lo:
            q = 0.0
        elif a < self.lo:
            q = self.lo
        else:
            q = min(a, 1.0)
        q = math.copysign(q, d) if self.signed else q
        self.error = d - q
        return q


class _LanderPreset(EnvPreset):
    kind = "lander"
    action_maps = ("pdm", "identity")
    # 8-D obs [x, y, vx, vy, angle, angvel, leg1, leg2] -> 6-D state [x, y, θ, vx, vy, ω]
    _obs_index = np.array([0, 1, 4, 2, 3, 5])
    # gymnasium's LunarLander: the main engine fires for a0 > 0 at power (a0 + 1)/2 in (0.5, 1];
    # the side engines fire for |a1| > 0.5 at power |a1| in (0.5, 1]. An action a hair above a
    # threshold (_ON_EPS) gives power 0.5 (to float32 precision).
    _MIN_POWER = 0.5
    _ON_EPS = 1e-6

    action_map = "pdm"

    def _init_action_map(self, action_map: str) -> None:
        if action_map not in self.action_maps:
            raise ValueError(f"{self.env_id}: action_map must be one of {list(self.action_maps)}, "
                             f"got {action_map!r}")
        self.action_map = action_map
        self._modulators = self._new_modulators()

    def _new_modulators(self) -> tuple[_SigmaDelta, _SigmaDelta]:
        # the smallest powers the env delivers for the "just on" actions of _power_to_action
        main_lo = (1.0 + self._ON_EPS) / 2.0
        side_lo = self._MIN_POWER + self._ON_EPS
        return (_SigmaDelta(main_lo, signed=False), _SigmaDelta(side_lo, signed=True))

    def reset_action_map(self) -> None:
        """Reset the pulse-density modulators (done by :meth:`reset` at every episode start)."""
        for mod in getattr(self, "_modulators", ()):
            mod.reset()

    def _reset_env(self, env, seed, start):
        self.reset_action_map()
        return super()._reset_env(env, seed, start)

    def _observe_rows(self, O):
        return O[:, self._obs_index].copy()

    @classmethod
    def _power_to_action(cls, main: float, side: float) -> np.ndarray:
        """Engine powers (0 or [0.5, 1]; side signed) -> the env action that produces them."""
        a0 = -1.0 if main <= 0.0 else max(2.0 * main - 1.0, cls._ON_EPS)
        if side == 0.0:
            a1 = 0.0
        else:
            a1 = math.copysign(max(abs(side), cls._MIN_POWER + cls._ON_EPS), side)
        return np.array([a0, a1])

    def to_action(self, u):
        """Map an input ``[main, lateral]`` to the env action.

        ``action_map="pdm"`` (default): u is the mean engine power, main in [0, 1], lateral in
        [−1, 1] (sign = side), and a sigma-delta modulator (stateful, reset by :meth:`reset`)
        turns requests below the engines' 50 % minimum into pulses of 50 %, so the power
        averaged over a few steps is u. Inputs outside [0, 1] × [−1, 1] are clipped to it.
        ``action_map="identity"``: u is the env action itself.

        Parameters
        ----------
        u : array_like, (2,)

        Returns
        -------
        ndarray, (2,), float64
        """
        u = as_1d(u, "u", size=2)
        if self.action_map == "identity":
            return u.copy()
        main = self._modulators[0](float(np.clip(u[0], 0.0, 1.0)))
        side = self._modulators[1](float(np.clip(u[1], -1.0, 1.0)))
        return self._power_to_action(main, side)

    @staticmethod
    def engine_power(actions: Any) -> np.ndarray:
        """The engine powers gymnasium applies for env actions, as in ``LunarLander.step``.

        Parameters
        ----------
        actions : array_like, (T, 2)
            Env actions (after :meth:`to_action`).

        Returns
        -------
        ndarray, (T, 2)
            Main power (0 for a0 <= 0, else (clip(a0, 0, 1) + 1)/2) and signed side power
            (0 for |a1| <= 0.5, else sign(a1) clip(|a1|, 0.5, 1)); the env's fuel penalty per
            step is 0.3 main + 0.03 |side|.
        """
        A = np.clip(as_2d(actions, "actions", n_cols=2, allow_1d_row=True), -1.0, 1.0)
        main = np.where(A[:, 0] > 0.0, (np.clip(A[:, 0], 0.0, 1.0) + 1.0) * 0.5, 0.0)
        side = np.where(np.abs(A[:, 1]) > 0.5, np.sign(A[:, 1]) * np.clip(np.abs(A[:, 1]), 0.5, 1.0),
                        0.0)
        return np.column_stack([main, side])

    def replay_actions(self, inputs: Any) -> np.ndarray:
        """The env actions an episode's inputs produced, replayed through a fresh action map.

        The modulator is deterministic and reset at each episode start, so this reproduces the
        actions sent by :meth:`step` exactly; the live modulator is not touched.

        Parameters
        ----------
        inputs : array_like, (T, 2)
            The episode's inputs (``rollout(...)["inputs"]``).

        Returns
        -------
        ndarray, (T, 2)
        """
        U = as_2d(inputs, "inputs", n_cols=2, allow_1d_row=True)
        if self.action_map == "identity":
            return U.copy()
        mods = self._new_modulators()
        return np.array([self._power_to_action(mods[0](float(np.clip(u[0], 0.0, 1.0))),
                                               mods[1](float(np.clip(u[1], -1.0, 1.0))))
                         for u in U]).reshape(-1, 2)

    def _augment_info(self, info):
        lander = self._env.unwrapped
        info["lander_awake"] = bool(lander.lander.awake)
        info["lander_crashed"] = bool(lander.game_over)
        info["legs_contact"] = (bool(lander.legs[0].ground_contact),
                                bool(lander.legs[1].ground_contact))
        return info

    def to_dict(self):
        d = super().to_dict()
        d["action_map"] = self.action_map
        return d

    def success(self, states, infos=None):
        """Success: the episode ended with the lander at rest between the flags, without crashing.

        That is, in the final info from :meth:`step`: ``lander_awake`` is False (Box2D put the
        body to sleep, which is what terminates the env with +100) and ``lander_crashed`` is
        False, and the final x lies within the flags (``params["helipad_x_obs"]``, ±0.2 in
        observation units). ``steps_to_success`` is the episode length T.

        Raises
        ------
        ValueError
            Without the infos of :meth:`step`, which carry the lander's awake flag.
        """
        X = as_2d(states, "states", n_cols=6)
        if isinstance(infos, dict):
            info = infos
        elif infos:
            info = infos[-1]
        else:
            info = None
        if info is None or "lander_awake" not in info:
            raise ValueError(
                "lander success needs the final info returned by EnvPreset.step "
                "(with key 'lander_awake')"
            )
        x1, x2 = self.params["helipad_x_obs"]
        ok = (not info["lander_awake"]) and (not info.get("lander_crashed", False)) \
            and (x1 <= X[-1, 0] <= x2)
        return (True, X.shape[0] - 1) if ok else (False, None)


# ---------------------------------------------------------------------------------- make_env
_PENDULUM_IDS = ("Pendulum-v1",)
_LANDER_IDS = ("LunarLander-v3", "LunarLanderContinuous-v3")


def _check_box(gym, env, env_id: str, hint: str = "") -> None:
    Box = gym.spaces.Box
    for label, space in (("observation", env.observation_space), ("action", env.action_space)):
        if not isinstance(space, Box):
            raise UnknownEnvironmentError(
                f"{env_id}: the {label} space is {type(space).__name__} ({space}); koopctl needs "
                f"Box observation and action spaces{hint}"
            )
        if len(space.shape) != 1:
            raise UnknownEnvironmentError(
                f"{env_id}: the {label} space {space} is not 1-D; koopctl needs flat Box spaces"
            )


def _weights(goal, Q, R, n: int, m: int, where: str):
    goal = as_1d(goal, f"{where} goal", size=n)
    Q = check_psd(as_square(Q, f"{where} Q", n), f"{where} Q")
    R = check_psd(as_square(R, f"{where} R", m), f"{where} R", definite=True)
    return goal, Q, R


def _bounds(action_bounds, space, m: int, where: str, user_given: bool):
    low, high = check_bounds(action_bounds, m, name=f"{where} action_bounds")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        if user_given:
            raise ValueError(f"{where}: action_bounds must be finite, got low={low}, high={high}")
        raise ValueError(
            f"{where}: the action space {space} is unbounded; give finite action_bounds=(low, high)"
        )
    if user_given:
        s_low = np.asarray(space.low, dtype=float)
        s_high = np.asarray(space.high, dtype=float)
        if np.any(low < s_low) or np.any(high > s_high):
            raise ValueError(
                f"{where}: action_bounds ({low}, {high}) reach outside the action space {space}"
            )
    return low, high


def make_env(
    env_id: str,
    goal: Any = None,
    Q: Any = None,
    R: Any = None,
    action_bounds: Optional[tuple[Any, Any]] = None,
    action_map: Optional[str] = None,
    **gym_kwargs: Any,
) -> EnvPreset:
    """Build an :class:`EnvPreset` for a gymnasium environment.

    Parameters
    ----------
    env_id : str
        ``"Pendulum-v1"``, ``"LunarLanderContinuous-v3"`` (= ``"LunarLander-v3"`` with
        ``continuous=True``) or any registered id with 1-D Box observation and action spaces.
    goal : array_like, (n,), optional
        Goal state; overrides the preset's default. Required for generic environments.
    Q : array_like, (n, n) or (n,) diagonal, optional
        State weight (PSD); overrides the default. Required for generic environments.
    R : array_like, (m, m) or (m,) diagonal, optional
        Input weight (positive definite); overrides the default. Required for generic
        environments.
    action_bounds : pair of array_like, ((m,), (m,)), optional
        Box bounds on the input; default the action space's (the lander's default action
        map: [0, 1] × [−1, 1]). Must be finite and inside the action space (inside
        [0, 1] × [−1, 1] for the lander's ``"pdm"`` map).
    action_map : {"pdm", "identity"}, optional
        LunarLander only (an error elsewhere): how an input becomes an env action, see the
        notes; default ``"pdm"``. Recorded by :meth:`EnvPreset.to_dict`.
    **gym_kwargs
        Passed to ``gymnasium.make`` (e.g. ``g=9.81`` for the pendulum, ``gravity=-5.0`` or
        ``enable_wind=True`` for the lander, ``max_episode_steps=500``). Unknown ones raise.

    Returns
    -------
    EnvPreset

    Notes
    -----
    **Pendulum-v1.** State = observation ``[cos θ, sin θ, θ̇]`` (θ = 0 upright), goal
    ``[1, 0, 0]``, bounds ±max_torque (±2), dt 0.05 s, 200 steps. ``Q = diag(1, 1, 0.1)``,
    ``R = diag(0.001)`` reproduce the env's own cost θ² + 0.1 θ̇² + 0.001 u² near the goal, since
    (cos θ − 1)² + sin² θ = 2 − 2 cos θ ≈ θ². Starts: ``"reset"`` (gymnasium's reset,
    |θ| ≤ π, |θ̇| ≤ 1), ``"near_upright"`` (|θ| ≤ 0.5, |θ̇| ≤ 1, via reset options) and
    ``"hanging"`` (the DKRC paper's θ = π + δ, δ ~ U(−0.1, 0.1) from
    ``numpy.random.default_rng(seed)``, θ̇ = 0, wrapped into [−π, π)). ``params`` holds g, m, l,
    max_speed, max_torque and dt read from the env, so a true-model controller can be built
    without gymnasium.

    **LunarLanderContinuous-v3.** State ``[x, y, θ, ẋ, ẏ, θ̇]`` = observation entries
    ``[0, 1, 4, 2, 3, 5]`` in the env's normalised units (legs dropped; θ̇ is in units of
    0.4 rad/s, as the env reports it). Goal zeros(6): the observation puts the pad centre at
    x = 0 and subtracts the pad height plus the leg length from y, so a landed lander reads
    y ≈ 0 (measured −0.0008 ± 0.0005 over heuristic landings; the legs compress slightly).
    dt = 1/FPS = 0.02 s, 1000 steps. ``params`` holds gravity, wind settings, dt and the flag
    positions ``helipad_x_obs`` (±0.2) in observation units.

    *Inputs and the action map.* The DKRC paper's inputs are u1 ∈ [0, 1] (main engine) and
    u2 ∈ [−1, 1] (side engines, sign = side). gymnasium fires the main engine only for
    a0 > 0, at power (a0 + 1)/2 ∈ (0.5, 1], and a side engine only for |a1| > 0.5, at power
    |a1| ∈ (0.5, 1]: below 50 % an engine cannot run. With ``action_map="pdm"`` (default) the
    input is the mean engine power, bounds [0, 1] × [−1, 1], and :meth:`to_action` runs a
    deterministic first-order sigma-delta modulator per engine (stateful, reset with each
    episode by :meth:`reset`): a request of at least 50 % is sent as that power, a smaller one as
    pulses of 50 % (and off) whose running sum stays within a quarter pulse of the requested
    sum. The engines' mean force, and the env's fuel charge (0.3 per unit of main power,
    0.03 per unit of side power, per step), are then linear in u, which is what a lifted
    linear model assumes. With ``action_map="identity"`` the input is the env action itself,
    bounds the action space [−1, 1]²: the force jumps from 0 to 50 % at a0 = 0 and a linear fit
    straddles that jump. Measured on five games of random inputs each (upright flight,
    ``studies/lunar_lander.py``): the main engine's gain on ẏ per step is 0.045 with "pdm"
    (true 0.048 per unit of power) and 0.027 with "identity" (true 0.024 per unit of a0,
    plus a step of 0.024 at a0 = 0), and the hover input comes out 0.58 ("pdm", true power
    0.556) against 0.35 ("identity", true a0 0.111): the identity map's fit puts the jump
    into the intercept, and its controllers hold the lander above the pad.
    :meth:`engine_power` turns env actions into the powers gymnasium applies (so a pilot
    that speaks env actions, like gymnasium's heuristic, can be fed through the map
    unchanged), :meth:`replay_actions` the inputs of an episode into the actions sent.
    ``action_bounds`` and ``evaluate``'s bound violations are in these input coordinates.

    *Dynamics are stochastic.* gymnasium's reset ignores options and pushes the lander with
    a random force (initial ẋ up to ±0.8); every engine firing moves the impulse point by a
    random dispersion, so one step's main-engine impulse varies by ±50 % in size and ±25 %
    sideways. Only seeds make episodes repeatable.

    *Goal, u0 and contact.* A lifted model of free flight knows no contact forces. At the goal
    the model's input u0 is the hover power (about 0.56), which holds a lander whose legs
    just touch the pad; a lander resting on the pad is held by the ground for any input below
    that, and it only counts as landed (+100, the episode ends) once Box2D puts it to sleep,
    which any engine firing prevents. A controller that tracks the goal therefore never
    lands by itself; ``studies/lunar_lander.py`` adds a terminal phase (engines off below a
    touchdown height) and says how u0 is estimated. Default weights ``Q = diag(1, 1, 1, 1, 2,
    1)`` (the vertical speed weighted twice: a slower, gentler descent; chosen with DKRC +
    LQR on seeds 1000-1059, see the study) and ``R = 0.1 I₂``.

    **Other environments.** State = observation, input = action; ``goal``, ``Q`` and ``R`` are
    required; dt is the env's ``dt`` attribute if it has one, else None.

    Raises
    ------
    UnknownEnvironmentError
        Unregistered id (with close names suggested), or a non-Box / non-flat space.
    DependencyNotInstalled
        gymnasium (or Box2D for the lander) is missing.
    ValueError, ShapeError
        Missing or malformed goal, Q, R or bounds.
    TypeError
        Keyword arguments ``gymnasium.make`` does not accept.
    """
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a str, got {type(env_id).__name__}")
    gym = _gym()
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry.keys()), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise UnknownEnvironmentError(f"{env_id!r} is not a registered gymnasium environment{hint}")

    user_kwargs = dict(gym_kwargs)
    is_lander = env_id == "LunarLanderContinuous-v3" or (
        env_id == "LunarLander-v3" and bool(user_kwargs.get("continuous", False))
    )
    if env_id in _LANDER_IDS:
        _require_box2d()
    if env_id == "LunarLanderContinuous-v3":
        if user_kwargs.get("continuous", True) is not True:
            raise ValueError("LunarLanderContinuous-v3 is continuous; do not pass continuous=False")
        gym_id = "LunarLander-v3"
        make_kwargs = {**user_kwargs, "continuous": True}
    else:
        gym_id = env_id
        make_kwargs = dict(user_kwargs)

    where = f"make_env({env_id!r})"
    if action_map is not None and not is_lander:
        raise ValueError(f"{where}: action_map is a LunarLander option (got {action_map!r})")
    if is_lander:
        action_map = "pdm" if action_map is None else action_map
        if action_map not in _LanderPreset.action_maps:
            raise ValueError(f"{where}: action_map must be one of "
                             f"{list(_LanderPreset.action_maps)}, got {action_map!r}")
    env = _gym_make(gym_id, make_kwargs)
    try:
        hint = ""
        if env_id == "LunarLander-v3" and not is_lander:
            hint = "; pass continuous=True or use 'LunarLanderContinuous-v3'"
        _check_box(gym, env, env_id, hint)
        obs_dim = int(env.observation_space.shape[0])
        m = int(env.action_space.shape[0])
        un = env.unwrapped
        max_steps = env.spec.max_episode_steps if env.spec is not None else None
        bounds_given = action_bounds is not None
        space = env.action_space
        if is_lander and action_map == "pdm":  # inputs are mean engine powers, not env actions
            space = gym.spaces.Box(low=np.array([0.0, -1.0]), high=np.array([1.0, 1.0]),
                                   dtype=np.float64)
        bounds_arg = action_bounds if bounds_given else (space.low, space.high)
        low, high = _bounds(bounds_arg, space, m, where, bounds_given)

        if env_id in _PENDULUM_IDS:
            cls = _PendulumPreset
            n = 3
            defaults = (np.array([1.0, 0.0, 0.0]), np.diag([1.0, 1.0, 0.1]), np.diag([0.001]))
            dt = float(un.dt)
            params = {
                "g": float(un.g), "m": float(un.m), "l": float(un.l),
                "max_speed": float(un.max_speed), "max_torque": float(un.max_torque), "dt": dt,
            }
            state_names = ["cos_theta", "sin_theta", "theta_dot"]
            input_names = ["torque"]
        elif is_lander:
            from gymnasium.envs.box2d import lunar_lander as ll

            cls = _LanderPreset
            n = 6
            defaults = (np.zeros(6), np.diag([1.0, 1.0, 1.0, 1.0, 2.0, 1.0]), 0.1 * np.eye(2))
            dt = 1.0 / ll.FPS
            env.reset(seed=0)  # the helipad is laid out in reset
            half_w = ll.VIEWPORT_W / ll.SCALE / 2
            params = {
                "gravity": float(un.gravity),
                "enable_wind": bool(un.enable_wind),
                "wind_power": float(un.wind_power),
                "turbulence_power": float(un.turbulence_power),
                "dt": dt,
                "helipad_x_obs": (float((un.helipad_x1 - half_w) / half_w),
                                  float((un.helipad_x2 - half_w) / half_w)),
            }
            state_names = ["x", "y", "theta", "vx", "vy", "omega"]
            input_names = ["main", "lateral"]
        else:
            cls = EnvPreset
            n = obs_dim
            missing = [k for k, v in (("goal", goal), ("Q", Q), ("R", R)) if v is None]
            if missing:
                raise ValueError(
                    f"{where}: koopctl has no preset for this environment, so goal, Q and R must "
                    f"be given (missing: {', '.join(missing)}); state = observation (n={n}), "
                    f"input = action (m={m})"
                )
            defaults = (None, None, None)
            dt = float(un.dt) if isinstance(getattr(un, "dt", None), (int, float)) else None
            params = {"dt": dt}
            state_names = [f"x{i}" for i in range(n)]
            input_names = [f"u{i}" for i in range(m)]

        goal_, Q_, R_ = _weights(
            defaults[0] if goal is None else goal,
            defaults[1] if Q is None else Q,
            defaults[2] if R is None else R,
            n, m, where,
        )
    except BaseException:
        env.close()
        raise

    preset = cls(
        env_id=env_id, gym_id=gym_id, gym_kwargs=user_kwargs, make_kwargs=make_kwargs,
        goal=goal_, Q=Q_, R=R_, action_bounds=(low, high), dt=dt,
        max_episode_steps=None if max_steps is None else int(max_steps),
        state_names=state_names, input_names=input_names, params=params, obs_dim=obs_dim,
    )
    if is_lander:
        preset._init_action_map(action_map)
    preset._env = env  # reuse the inspected env as the internal one; reset() is still required
    preset._needs_reset = True
    return preset


# ---------------------------------------------------------------------------------- rollout
def _check_preset(env: Any) -> EnvPreset:
    if not isinstance(env, EnvPreset):
        raise TypeError(f"env must be an EnvPreset (from koopctl.make_env), got {type(env).__name__}")
    return env


def rollout(
    env: EnvPreset,
    policy: Callable[[np.ndarray], Any],
    seed: Optional[int],
    steps: Optional[int] = None,
    start: str = "reset",
) -> dict[str, Any]:
    """Run one episode of ``policy`` in the real environment.

    Each step the policy's input is checked against ``env.action_bounds`` (the excess is
    recorded), clipped to the bounds and sent to the env. The episode ends when the env
    terminates, when gymnasium's time limit truncates it, or after ``steps`` steps.

    Parameters
    ----------
    env : EnvPreset
    policy : callable
        ``policy(state) -> u``, state (n,), u array_like (m,) in preset input coordinates.
    seed : int or None
        Seed of :meth:`EnvPreset.reset`.
    steps : int, optional
        Maximum number of steps; default ``env.max_episode_steps``.
    start : str
        One of ``env.starts``.

    Returns
    -------
    dict
        ``states`` (T + 1, n); ``inputs`` (T, m), the clipped inputs actually applied;
        ``raw_inputs`` (T, m), the policy's inputs; ``violations`` (T,), how far each raw input
        lay outside the bounds (0 inside); ``rewards`` (T,); ``terminated``, ``truncated``
        (bool, at the last step); ``infos``, list of T dicts.

    Raises
    ------
    ShapeError, ValueError
        A policy output of the wrong size, or with NaN or inf.
    """
    env = _check_preset(env)
    if not callable(policy):
        raise TypeError(f"policy must be callable, got {type(policy).__name__}")
    T = env._episode_steps(steps)
    low, high = env.action_bounds
    m = env.n_input
    x = env.reset(seed, start=start)
    X, U, Uraw, viol, rewards, infos = [x], [], [], [], [], []
    terminated = truncated = False
    for t in range(T):
        u_raw = as_1d(policy(x), f"policy output (seed {seed}, step {t})", size=m)
        excess = float(max(0.0, np.max(low - u_raw), np.max(u_raw - high)))
        u = np.clip(u_raw, low, high)
        x, r, terminated, truncated, info = env.step(u)
        X.append(x)
        U.append(u)
        Uraw.append(u_raw)
        viol.append(excess)
        rewards.append(r)
        infos.append(info)
        if terminated or truncated:
            break
    return {
        "states": np.asarray(X, dtype=np.float64),
        "inputs": np.asarray(U, dtype=np.float64).reshape(-1, m),
        "raw_inputs": np.asarray(Uraw, dtype=np.float64).reshape(-1, m),
        "violations": np.asarray(viol, dtype=np.float64),
        "rewards": np.asarray(rewards, dtype=np.float64),
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "infos": infos,
    }


# ---------------------------------------------------------------------------------- collect
_ACTOR_HIDDEN = 32


def _random_actor(rng: np.random.Generator, n: int, m: int) -> Callable[[np.ndarray], np.ndarray]:
    """An untrained tanh actor n -> 32 -> m with outputs in (-1, 1).

    Weights ~ N(0, 1/fan_in), biases ~ N(0, 0.5²), drawn from ``rng``.
    """
    W1 = rng.normal(0.0, 1.0 / math.sqrt(n), size=(_ACTOR_HIDDEN, n))
    b1 = rng.normal(0.0, 0.5, size=_ACTOR_HIDDEN)
    W2 = rng.normal(0.0, 1.0 / math.sqrt(_ACTOR_HIDDEN), size=(m, _ACTOR_HIDDEN))
    b2 = rng.normal(0.0, 0.5, size=m)

    def actor(x: np.ndarray) -> np.ndarray:
        return np.tanh(W2 @ np.tanh(W1 @ x + b1) + b2)

    return actor


def _episode_policy(policy, rng: np.random.Generator, env: EnvPreset, ou_theta: float,
                    ou_sigma: float) -> Callable[[np.ndarray], np.ndarray]:
    """One episode's data-collection policy: base policy plus OU noise, clipped to the bounds."""
    low, high = env.action_bounds
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    n, m = env.n_state, env.n_input
    if policy == "random":
        actor = _random_actor(rng, n, m)

        def base(x):
            return mid + half * actor(x)
    elif policy == "uniform":
        def base(x):
            return mid + half * rng.uniform(-1.0, 1.0, size=m)
    else:
        def base(x):
            return as_1d(policy(x, rng), "policy output", size=m)

    noise = np.zeros(m)

    def pol(x):
        nonlocal noise
        u = base(x) + half * noise
        noise = noise - ou_theta * noise + ou_sigma * rng.standard_normal(m)
        return np.clip(u, low, high)

    return pol


def collect(
    env: EnvPreset,
    episodes: int = 40,
    steps: int = 200,
    seed: int = 0,
    policy: Union[str, Callable[[np.ndarray, np.random.Generator], Any]] = "random",
    ou_theta: float = 0.15,
    ou_sigma: float = 0.2,
    start: str = "reset",
    progress: bool = False,
) -> Dataset:
    """Collect training data: a random policy plus Ornstein-Uhlenbeck noise (the DKRC paper's).

    Each episode's input is ``clip(mid + half * (a_t + ε_t), low, high)`` where ``mid`` and
    ``half`` are the centre and half-width of ``env.action_bounds``, ``a_t`` the base policy's
    output in [-1, 1] and ε the OU noise ε_{t+1} = ε_t − θ ε_t + σ ξ_t, ξ_t ~ N(0, I), ε_0 = 0
    (dt = one step; stationary std σ / sqrt(1 − (1 − θ)²) ≈ 0.38 half-widths at the defaults).

    Parameters
    ----------
    env : EnvPreset
    episodes : int
        Number of episodes.
    steps : int
        Steps per episode; an episode ends earlier if the env terminates (a lander crash) or
        truncates, and the shorter trajectory is kept.
    seed : int
        Master seed. Episode i gets its own child seed (``numpy.random.SeedSequence(seed)``),
        which seeds the env reset, the actor's weights and the noise; the same seed gives
        identical arrays. The env seeds are recorded in ``meta["env_seeds"]``.
    policy : {"random", "uniform"} or callable
        ``"random"``: an untrained actor, a tanh network n -> 32 -> m with new random weights
        each episode (weights N(0, 1/fan_in), biases N(0, 0.25)), scaled to the bounds.
        ``"uniform"``: i.i.d. uniform inputs on the bounds (a_t ~ U(-1, 1)).
        A callable ``policy(state, rng) -> u`` returns u (m,) in input coordinates; the OU noise
        is added to it as well (pass ``ou_sigma=0`` for the pure policy).
    ou_theta : float
        OU mean reversion per step, in [0, 2).
    ou_sigma : float
        OU noise scale per step, >= 0, in half-widths of the bounds.
    start : str
        One of ``env.starts``.
    progress : bool
        Show a tqdm progress bar over episodes.

    Returns
    -------
    Dataset
        ``inputs`` are the inputs actually applied (after clipping). ``meta`` records the env
        (``to_dict``), seed, policy, OU parameters, start, episodes, steps, state and input
        names, and the env seeds.
    """
    env = _check_preset(env)
    episodes = check_positive_int(episodes, "episodes")
    steps = check_positive_int(steps, "steps")
    seed = check_positive_int(seed, "seed", minimum=0)
    ou_theta = float(ou_theta)
    ou_sigma = float(ou_sigma)
    if not (0.0 <= ou_theta < 2.0):
        raise ValueError(f"ou_theta must be in [0, 2), got {ou_theta}")
    if not (ou_sigma >= 0.0) or not math.isfinite(ou_sigma):
        raise ValueError(f"ou_sigma must be finite and >= 0, got {ou_sigma}")
    if callable(policy):
        policy_name = f"callable:{getattr(policy, '__qualname__', type(policy).__name__)}"
    elif policy in ("random", "uniform"):
        policy_name = policy
    else:
        raise ValueError(f"policy must be 'random', 'uniform' or a callable, got {policy!r}")
    env._check_start(start)

    from tqdm.auto import tqdm

    S, U, env_seeds = [], [], []
    for child in tqdm(np.random.SeedSequence(seed).spawn(episodes), desc=f"collect {env.env_id}",
                      disable=not progress):
        env_seed = int(child.generate_state(1, dtype=np.uint32)[0])
        pol = _episode_policy(policy, np.random.default_rng(child), env, ou_theta, ou_sigma)
        out = rollout(env, pol, env_seed, steps=steps, start=start)
        S.append(out["states"])
        U.append(out["inputs"])
        env_seeds.append(env_seed)
    meta = {
        "env": env.to_dict(),
        "seed": seed,
        "policy": policy_name,
        "ou_theta": ou_theta,
        "ou_sigma": ou_sigma,
        "start": start,
        "episodes": episodes,
        "steps": steps,
        "state_names": list(env.state_names),
        "input_names": list(env.input_names),
        "env_seeds": env_seeds,
    }
    if policy == "random":
        meta["actor"] = {"hidden": _ACTOR_HIDDEN, "activation": "tanh"}
    return Dataset.from_trajectories(S, U, meta=meta)


# ---------------------------------------------------------------------------------- evaluate
def evaluate(
    env: EnvPreset,
    ctrl: Callable[[np.ndarray], Any],
    seeds: Iterable[int] = range(50),
    start: str = "reset",
    steps: Optional[int] = None,
    progress: bool = True,
    return_trajectories: bool = False,
):
    """Run a controller in the real gymnasium environment, one episode per seed.

    Controller protocol: ``ctrl.reset()`` (if it exists) at the start of each episode, then
    ``u = ctrl(state)`` each step, u (m,) in preset input coordinates. After each call the
    optional attributes ``last_success`` (bool, default True), ``last_status`` (str),
    ``last_iterations`` (int) and ``last_solve_time`` (seconds; default the measured wall time
    of the call) are read, so a plain callable works too.

    An input outside ``env.action_bounds`` by more than 1e-9 is counted as a bound violation;
    it is then clipped to the bounds before it is sent, so the env always receives a valid
    action (the recorded ``inputs`` are the clipped ones).

    Parameters
    ----------
    env : EnvPreset
    ctrl : callable
        ``ctrl(state) -> u``.
    seeds : iterable of int
        Seeds of the episodes' resets.
    start : str
        One of ``env.starts``.
    steps : int, optional
        Maximum steps per episode; default ``env.max_episode_steps``.
    progress : bool
        Show a tqdm progress bar over episodes.
    return_trajectories : bool
        Also return the trajectories.

    Returns
    -------
    df : pandas.DataFrame
        One row per episode with columns ``seed``, ``start``, ``return`` (sum of env rewards),
        ``success``, ``steps_to_success`` (None where the env has no success criterion or the
        episode failed), ``steps``, ``terminated``, ``truncated``, ``bound_violations``,
        ``max_violation``, ``solver_failures`` (steps with ``last_success`` False),
        ``failure_statuses`` (``status:count`` of those steps), ``mean_iterations``,
        ``median_solve_ms``, ``max_solve_ms`` and ``final_<state name>`` for each state entry.
    trajectories : list of dict, only if ``return_trajectories``
        Per episode: ``seed``, ``states`` (T + 1, n), ``inputs`` (T, m), ``raw_inputs`` (T, m),
        ``rewards`` (T,), ``solve_ms`` (T,).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    env = _check_preset(env)
    if not callable(ctrl):
        raise TypeError(f"ctrl must be callable, got {type(ctrl).__name__}")
    env._check_start(start)
    seeds = [check_positive_int(s, "seed", minimum=0) for s in seeds]
    if not seeds:
        raise ValueError("evaluate needs at least one seed")
    if steps is not None:
        steps = check_positive_int(steps, "steps")

    rows, trajectories = [], []
    for s in tqdm(seeds, desc=f"evaluate {env.env_id}", disable=not progress):
        solve_ms, ok_flags, statuses, iters = [], [], [], []

        def pol(x):
            t0 = time.perf_counter()
            u = ctrl(x)
            wall = time.perf_counter() - t0
            st = getattr(ctrl, "last_solve_time", None)
            solve_ms.append(1e3 * (wall if st is None else float(st)))
            ok_flags.append(bool(getattr(ctrl, "last_success", True)))
            statuses.append(str(getattr(ctrl, "last_status", "")))
            it = getattr(ctrl, "last_iterations", None)
            iters.append(np.nan if it is None else float(it))
            return u

        if callable(getattr(ctrl, "reset", None)):
            ctrl.reset()
        out = rollout(env, pol, s, steps=steps, start=start)
        X = out["states"]
        try:
            success, steps_to = env.success(X, out["infos"])
        except NotImplementedError:
            success, steps_to = None, None
        fails = Counter(st for st, ok in zip(statuses, ok_flags) if not ok)
        ms = np.asarray(solve_ms)
        row = {
            "seed": s,
            "start": start,
            "return": float(out["rewards"].sum()),
            "success": success,
            "steps_to_success": steps_to,
            "steps": int(out["inputs"].shape[0]),
            "terminated": out["terminated"],
            "truncated": out["truncated"],
            "bound_violations": int(np.sum(out["violations"] > _VIOLATION_TOL)),
            "max_violation": float(out["violations"].max()),
            "solver_failures": int(sum(not ok for ok in ok_flags)),
            "failure_statuses": ";".join(f"{k}:{v}" for k, v in sorted(fails.items())),
            "mean_iterations": float(np.nanmean(iters)) if np.any(np.isfinite(iters)) else np.nan,
            "median_solve_ms": float(np.median(ms)),
            "max_solve_ms": float(ms.max()),
        }
        row.update({f"final_{name}": float(v) for name, v in zip(env.state_names, X[-1])})
        rows.append(row)
        if return_trajectories:
            trajectories.append({
                "seed": s, "states": X, "inputs": out["inputs"], "raw_inputs": out["raw_inputs"],
                "rewards": out["rewards"], "solve_ms": ms,
            })
    df = pd.DataFrame(rows)
    return (df, trajectories) if return_trajectories else df
