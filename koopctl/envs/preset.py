"""The environment wrapper :class:`EnvPreset` and the input-replacing :class:`Phase`.

An :class:`EnvPreset` fixes everything a controller needs to know about a gymnasium environment:
the state map (observation -> state, rows = time steps), the action map (input -> env action),
the goal, the quadratic weights ``Q`` and ``R``, the box input bounds, the time step (where the
env has one), the episode length, the starts, the success test and the phases in which the task
itself replaces a controller's input (the lander's touchdown). Build one with
:func:`koopctl.make_env`; a preset for a new environment is a subclass registered with
:func:`koopctl.envs.register_preset` (see :class:`EnvPreset` for the hooks).
"""
from __future__ import annotations

import json
import math
import warnings
from typing import Any, Callable, ClassVar, Mapping, Optional, Sequence, Union

import numpy as np

from .._validation import (as_1d, as_2d, as_square, check_bounds, check_positive_int, check_psd,
                           deprecated_alias)
from ..data import Dataset
from . import _gym

__all__ = ["EnvPreset", "Phase", "NEAR_GOAL"]

_DICT_FORMAT = 1

#: The factory :meth:`EnvPreset.from_dict` rebuilds presets with: ``{"make_env": make_env}``,
#: set by :mod:`koopctl.envs.registry` when it is imported (the registry imports the presets,
#: never the other way round, so the two form no import circle).
PRESET_FACTORY: dict[str, Any] = {}

#: The generic start name: reset, then the state set near the goal (:meth:`EnvPreset.reset`).
NEAR_GOAL = "near_goal"
#: Stream tag of the near-goal draw, so it is independent of the env's own reset noise.
_NEAR_GOAL_STREAM = 7193


# ---------------------------------------------------------------------------------- phases
class _Below:
    """``x[index] <= threshold`` (a picklable condition for :meth:`Phase.below`)."""

    def __init__(self, index: int, threshold: float) -> None:
        self.index = int(index)
        self.threshold = float(threshold)

    def __call__(self, x: np.ndarray) -> bool:
        return bool(x[self.index] <= self.threshold)

    def __repr__(self) -> str:
        return f"x[{self.index}] <= {self.threshold}"


class Phase:
    """A region of state space in which the task, not the controller, sets the input.

    :func:`koopctl.rollout` (and so :func:`koopctl.evaluate`) asks every phase of the preset,
    in order, after the controller's input has been bound-checked and clipped: the first phase
    whose ``when(x)`` is true replaces the input by its ``input``. The controller is still called
    at every step (its warm start stays current and its solve time is the one recorded). Data
    collection (:func:`koopctl.collect`) applies no phases: it explores the dynamics, not the task.

    Parameters
    ----------
    name : str
        Recorded per step in ``rollout(...)["phases"]``.
    when : callable
        ``when(x) -> bool`` for a state x (n,). Must be picklable for parallel sweeps (a
        module-level function or :meth:`below`; not a lambda).
    input : array_like (m,) or callable
        The input applied while the phase is active, or ``input(x, u) -> u`` (m,) computed from
        the state and the controller's (clipped) input. Clipped to the preset's bounds.

    Examples
    --------
    The lander's touchdown: engines off once the height y = x[1] is at most 0.015.

    >>> Phase.below("touchdown", index=1, threshold=0.015, input=[0.0, 0.0])
    Phase('touchdown', when=x[1] <= 0.015, input=[0.0, 0.0])
    """

    def __init__(self, name: str, when: Callable[[np.ndarray], bool],
                 input: Union[Any, Callable[[np.ndarray, np.ndarray], Any]]) -> None:
        if not isinstance(name, str) or not name:
            raise TypeError(f"Phase name must be a non-empty str, got {name!r}")
        if not callable(when):
            raise TypeError(f"Phase {name!r}: when must be callable, got {type(when).__name__}")
        self.name = name
        self.when = when
        self.input = input if callable(input) else as_1d(input, f"Phase {name!r} input")

    @classmethod
    def below(cls, name: str, index: int, threshold: float, input: Any) -> "Phase":
        """The phase active while state entry ``index`` is at most ``threshold``."""
        return cls(name, _Below(index, threshold), input)

    def apply(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """The phase's input (m,) at state x for the controller's input u."""
        out = self.input(x, u) if callable(self.input) else self.input
        return as_1d(out, f"Phase {self.name!r} input", size=u.shape[0]).copy()

    def __repr__(self) -> str:
        inp = "<callable>" if callable(self.input) else self.input.tolist()
        return f"Phase({self.name!r}, when={self.when!r}, input={inp})"


# ---------------------------------------------------------------------------------- presets
class EnvPreset:
    """A gymnasium environment with a state map, goal, weights, input bounds and task logic.

    Build presets with :func:`koopctl.make_env` (or :meth:`from_dict`), not with the
    constructor. Any gymnasium id with flat ``Box`` spaces gets the generic preset (state =
    observation, input = action, goal, Q and R given by the caller); a registered preset
    (:func:`koopctl.envs.register_preset`) is a subclass that overrides some of the hooks below.

    Notes
    -----
    Subclass hooks, all optional:

    kind : str
        A short name (``"pendulum"``, ``"lander"``, ``"generic"``).
    starts : tuple of str
        The values ``reset(start=...)`` accepts; with :meth:`reset_env` to implement them.
    default_goal, default_Q, default_R : array_like or None
        Used when make_env is not given ``goal``, ``Q``, ``R``; None makes the argument required.
    options : dict
        Preset-specific make_env keywords and their defaults (the lander's ``action_map``);
        stored in :attr:`options`, recorded by :meth:`to_dict`, never passed to gymnasium.
    register_gym(env_id) : classmethod
        Called by make_env before it looks the id up in gymnasium's registry: import the
        package that registers the id (lazily, with an install hint); default nothing.
    gym_target(env_id, gym_kwargs, options) : classmethod
        The ``(gym_id, make_kwargs)`` handed to ``gymnasium.make``; default ``(env_id, kwargs)``.
    setup(env)
        Called once with a made env; read physical parameters into :attr:`params`, set
        :attr:`dt`, :attr:`state_names`, :attr:`input_names`, options-dependent state.
    input_space(env) -> (low, high)
        The bounds of the input coordinates; default the action space's.
    state_map(O) -> X
        Observations (T, obs_dim) to states (T, n); default the identity.
    to_action(u)
        Input (m,) to env action; default the identity.
    reset_env(env, seed, start) -> obs
        Reset the gymnasium env for a start; default ``env.reset(seed=seed)``.
    set_env_state(env, x) -> obs
        Put a (reset) gymnasium env in the preset state x (n,) and return its observation;
        default none (``NotImplementedError``). A preset that implements it gets the generic
        start ``"near_goal"`` (see :meth:`reset`), used by :func:`koopctl.collect` to gather
        data where the task is.
    near_goal_spread : array_like (n,) or None
        Half-widths of the box around the goal that ``"near_goal"`` draws from, in state
        units; with :meth:`sample_near_goal` to draw differently (on a manifold).
    set_near_goal(env, rng) -> obs
        The ``"near_goal"`` start itself: default ``set_env_state(env, sample_near_goal(rng))``;
        overridden where the state is drawn in the env's own coordinates (the generic preset on
        a gymnasium MuJoCo env draws qpos and qvel, :class:`~koopctl.envs.generic.GenericPreset`).
    state_bounds(env) -> (low, high) or None
        Bounds of the states the observation space allows, used to reject a goal outside
        them; default the observation space's bounds when the state map is the identity,
        else None (not checked: a nonlinear map's image is not a box).
    augment_info(info) -> info
        Add preset-specific entries to a step's info.
    success(states, infos) -> (bool, steps or None)
        The task's success test; default none (``NotImplementedError``).
    default_phases() -> tuple of Phase
        The phases applied when make_env is not given ``phases``; default none.
    prepare_data(data) -> Dataset
        Cut collected data to the part a model should be fitted on; default unchanged.
    equilibrium_input(data) -> ndarray (m,) or None
        The input that holds the goal, estimated from data, for ``KoopmanModel(..., u0=...)``;
        default None (no preset estimate: the model's own, ``u0=None``, is the one to use).
    true_dynamics() -> casadi.Function or None
        The env's own step ``f(x, u) -> x_next`` in the preset's state and input coordinates,
        for a true-model MPC (:class:`koopctl.TrueModelMPC`); default None (not known).

    Attributes
    ----------
    env_id : str
        The id given to :func:`make_env` (``"Pendulum-v1"``, ``"LunarLanderContinuous-v3"``, ...).
    gym_id : str
        The id passed to ``gymnasium.make``.
    gym_kwargs : dict
        Keyword arguments given by the user and passed to ``gymnasium.make``.
    options : dict
        Preset options (see above).
    goal : ndarray, (n,)
        Goal state.
    Q : ndarray, (n, n)
        State weight, symmetric positive semi-definite.
    R : ndarray, (m, m)
        Input weight, symmetric positive definite.
    bounds : tuple of ndarray, ((m,), (m,))
        Finite box bounds ``(low, high)`` on the input, in preset input coordinates
        (``action_bounds``: its deprecated name).
    dt : float or None
        Time step of one env step in seconds; None where the env does not define one (then
        nothing in koopctl needs it: models and controllers work per step).
    n_state, n_input : int
        Widths n of a state and m of an input.
    state_names, input_names : list of str
    max_episode_steps : int or None
        The env's time limit.
    params : dict
        Physical parameters read from the unwrapped env (preset-specific).
    phases : tuple of Phase
        The phases rollouts apply (see :class:`Phase`).
    """

    kind: ClassVar[str] = "generic"
    starts: ClassVar[tuple[str, ...]] = ("reset",)
    near_goal_spread: ClassVar[Any] = None
    default_goal: ClassVar[Any] = None
    default_Q: ClassVar[Any] = None
    default_R: ClassVar[Any] = None
    options: Mapping[str, Any] = {}

    def __init__(self, env_id: str, gym_id: str, gym_kwargs: dict[str, Any],
                 make_kwargs: dict[str, Any], options: Optional[dict[str, Any]] = None) -> None:
        self.env_id = env_id
        self.gym_id = gym_id
        self.gym_kwargs = dict(gym_kwargs)
        self._make_kwargs = dict(make_kwargs)
        self.options = {**type(self).options, **(options or {})}
        self.goal = self.Q = self.R = None
        self.bounds: tuple[np.ndarray, np.ndarray] = (np.zeros(0), np.zeros(0))
        self.dt: Optional[float] = None
        self.max_episode_steps: Optional[int] = None
        self.state_names: list[str] = []
        self.input_names: list[str] = []
        self.params: dict[str, Any] = {}
        self.phases: tuple[Phase, ...] = ()
        self._obs_dim = 0
        self._env = None
        self._needs_reset = True
        if self.can_set_state and NEAR_GOAL not in type(self).starts:
            self.starts = type(self).starts + (NEAR_GOAL,)

    # ------------------------------------------------------------------ construction
    @classmethod
    def register_gym(cls, env_id: str) -> None:
        """Make ``env_id`` known to gymnasium (import its package); nothing here."""

    @classmethod
    def gym_target(cls, env_id: str, gym_kwargs: dict[str, Any],
                   options: dict[str, Any]) -> tuple[str, dict[str, Any]]:
        """The id and keyword arguments handed to ``gymnasium.make``."""
        return env_id, dict(gym_kwargs)

    def setup(self, env) -> None:
        """Read what the preset needs from a made env (default: its ``dt``, if it has one).

        ``env.unwrapped.dt`` is used if it is a number, else ``env.unwrapped.tau`` (CartPole's
        name for it); otherwise dt stays None. ``params`` gets ``{"dt": dt}``.
        """
        un = env.unwrapped
        dt = None
        for name in ("dt", "tau"):
            v = getattr(un, name, None)
            if isinstance(v, (int, float)) and not isinstance(v, bool) and v > 0:
                dt = float(v)
                break
        self.dt = dt
        self.params = {"dt": dt}

    def input_space(self, env) -> tuple[np.ndarray, np.ndarray]:
        """The bounds of the input coordinates (default the env's action space)."""
        return (np.asarray(env.action_space.low, dtype=float),
                np.asarray(env.action_space.high, dtype=float))

    def default_phases(self) -> tuple[Phase, ...]:
        """The phases used when :func:`make_env` gets no ``phases`` (none here)."""
        return ()

    def state_bounds(self, env) -> Optional[tuple[np.ndarray, np.ndarray]]:
        """Bounds ``(low, high)``, ((n,), (n,)), on the states the observation space allows.

        :func:`make_env` rejects a goal outside them. Default: the observation space's bounds
        when the state map is the identity (the state is the observation), else None, which
        skips the check: the image of the observation box under a nonlinear state map is not a
        box, so a preset with another map overrides this where it knows the image (an index
        selection: the selected bounds).
        """
        if type(self).state_map is not EnvPreset.state_map:
            return None
        space = env.observation_space
        return (np.asarray(space.low, dtype=float).reshape(-1),
                np.asarray(space.high, dtype=float).reshape(-1))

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
            f"{type(self).__name__}({self.env_id!r}, n_state={self.n_state}, "
            f"n_input={self.n_input}, dt={self.dt})"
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
        return _gym.gym_make(self.gym_id, self._make_kwargs)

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
        O = as_2d(obs, "obs", n_cols=self._obs_dim, allow_1d_row=True)
        X = np.asarray(self.state_map(O), dtype=np.float64)
        return X[0] if np.ndim(obs) == 1 else X

    def state_map(self, O: np.ndarray) -> np.ndarray:
        """Observations (T, obs_dim) to states (T, n); the identity here."""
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
            :attr:`bounds` before calling this.
        """
        return as_1d(u, "u", size=self.n_input).copy()

    def apply_phases(self, x: np.ndarray, u: np.ndarray) -> tuple[np.ndarray, str]:
        """The input the task applies at state x for a controller input u, and the phase's name.

        Returns ``(u, "")`` when no phase is active; otherwise the first active phase's input,
        clipped to :attr:`bounds`, and its name.
        """
        for ph in self.phases:
            if ph.when(x):
                low, high = self.bounds
                return np.clip(ph.apply(x, u), low, high), ph.name
        return u, ""

    # ------------------------------------------------------------------ stepping
    def reset(self, seed: Optional[int] = None, start: str = "reset") -> np.ndarray:
        """Reset the internal environment and return the initial state (n,).

        Parameters
        ----------
        seed : int, optional
            Seed of ``env.reset(seed=...)`` (and of any extra randomness of ``start``); the same
            seed gives the same initial state.
        start : str
            One of :attr:`starts`; ``"reset"`` is gymnasium's own reset. ``"near_goal"``,
            offered by every preset that implements :meth:`set_env_state` (and not handled by
            its own :meth:`reset_env`), resets the env and sets it near the goal with
            :meth:`set_near_goal`, drawing from ``numpy.random.default_rng([seed, 7193])``.
        """
        self.check_start(start)
        if seed is not None:
            seed = check_positive_int(seed, "seed", minimum=0)
        env = self._get_env()
        if start == NEAR_GOAL and NEAR_GOAL not in type(self).starts:
            self.reset_env(env, seed, "reset")
            rng = np.random.default_rng(None if seed is None else [seed, _NEAR_GOAL_STREAM])
            obs = self.set_near_goal(env, rng)
        else:
            obs = self.reset_env(env, seed, start)
        self._needs_reset = False
        return self.observe(obs)

    @property
    def can_set_state(self) -> bool:
        """Whether the preset implements :meth:`set_env_state` (and so the start ``"near_goal"``)."""
        return type(self).set_env_state is not EnvPreset.set_env_state

    def set_env_state(self, env, x: Any):
        """Put the reset gymnasium ``env`` in the preset state ``x`` (n,); return its observation.

        Not implemented here: a preset whose env can be set (MuJoCo's
        ``unwrapped.set_state(qpos, qvel)``, a classic-control env's ``unwrapped.state``)
        overrides it and so offers the start ``"near_goal"``.
        """
        raise NotImplementedError(
            f"{self.env_id}: the {self.kind} preset cannot set the env's state; implement "
            "set_env_state(env, x) in the preset to get the 'near_goal' start"
        )

    def set_near_goal(self, env, rng: np.random.Generator):
        """Put the reset gymnasium ``env`` in a state near the goal; return its observation.

        The generic ``"near_goal"`` start: ``set_env_state(env, sample_near_goal(rng))`` here.
        A preset that draws in the env's own coordinates overrides this instead (the generic
        preset on a MuJoCo env: qpos and qvel around the reset pose).
        """
        return self.set_env_state(env, self.sample_near_goal(rng))

    def sample_near_goal(self, rng: np.random.Generator) -> np.ndarray:
        """A state (n,) near the goal: ``goal + near_goal_spread * U(-1, 1)`` per entry.

        Parameters
        ----------
        rng : numpy.random.Generator

        Raises
        ------
        ValueError
            The preset defines no :attr:`near_goal_spread` (and does not override this).
        """
        if self.near_goal_spread is None:
            raise ValueError(
                f"{self.env_id}: the {self.kind} preset has no near_goal_spread; set the class "
                "attribute near_goal_spread (n,) or override sample_near_goal(rng)"
            )
        spread = as_1d(self.near_goal_spread, f"{self.env_id} near_goal_spread", size=self.n_state)
        return self.goal + spread * rng.uniform(-1.0, 1.0, size=self.n_state)

    def check_start(self, start: str) -> None:
        """Raise ``ValueError`` (naming the preset's starts) unless ``start`` is one of :attr:`starts`."""
        if start not in self.starts:
            hint = ""
            if start == NEAR_GOAL:
                hint = (f"; the {self.kind} preset cannot set its env's state (implement "
                        "set_env_state(env, x) in the preset to get it)")
            raise ValueError(
                f"{self.env_id}: unknown start {start!r}; expected one of {list(self.starts)}{hint}"
            )

    def reset_env(self, env, seed: Optional[int], start: str):
        """Reset the gymnasium ``env`` for ``start`` and return its observation."""
        obs, _ = env.reset(seed=seed)
        return obs

    def step(self, u: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """Apply input ``u`` (m,) for one env step.

        The input is passed through :meth:`to_action` unclipped (the env clips as it does);
        :func:`rollout` is the place that enforces :attr:`bounds` and the phases.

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
        info = self.augment_info(dict(info))
        return self.observe(obs), float(reward), bool(terminated), bool(truncated), info

    def augment_info(self, info: dict) -> dict:
        """Add preset-specific entries to a step's info (nothing here)."""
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
            For presets without a success criterion (the generic one).
        """
        raise NotImplementedError(f"{self.env_id}: no success criterion is defined for this environment")

    def phase(self, X: Any) -> np.ndarray:
        """Phase-plane coordinates of states (pendulum only); (T, 2)."""
        raise NotImplementedError(f"{self.env_id}: no phase-plane map is defined for this environment")

    def energy(self, X: Any) -> np.ndarray:
        """Mechanical energy of states (pendulum only); (T,)."""
        raise NotImplementedError(f"{self.env_id}: no energy is defined for this environment")

    def prepare_data(self, data: Dataset) -> Dataset:
        """The part of collected data a model should be fitted on (all of it here).

        Parameters
        ----------
        data : Dataset
            As returned by :func:`koopctl.collect` for this preset.

        Returns
        -------
        Dataset
        """
        return data

    def true_dynamics(self):
        """The env's step as a CasADi Function ``f(x, u) -> x_next``, or None (not known here).

        A preset whose environment's equations are public returns them in its own state and
        input coordinates: x (n, 1) a state as :meth:`observe` gives it, u (m, 1) an input
        inside :attr:`bounds`, x_next (n, 1) the state after one env step.
        :class:`koopctl.TrueModelMPC` plugs it into the one optimal control formulation.

        Returns
        -------
        casadi.Function or None
        """
        return None

    def stage_cost(self):
        """The env's own per-step cost as a CasADi Function ``l(x, u) -> scalar``, or None.

        A preset whose reward is a known smooth function of its state and input returns minus
        the reward (so that lower is better) in its own coordinates, for
        ``NonlinearMPC(stage_cost=env.stage_cost())``.

        Returns
        -------
        casadi.Function or None
        """
        return None

    def equilibrium_input(self, data: Dataset) -> Optional[np.ndarray]:
        """The input (m,) that holds the goal, estimated from data (preset-specific).

        The hook :func:`koopctl.learn` and the studies use as ``KoopmanModel(..., u0=...)``;
        None here (no preset estimate), which ``KoopmanModel`` reads as its own default, the
        local estimate of ``u0=None``. The lander returns its hover input.

        Returns
        -------
        ndarray (m,) or None
        """
        return None

    # ------------------------------------------------------------------ serialisation
    action_bounds = deprecated_alias("bounds", "action_bounds", settable=True)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable description (for saved-model metadata); see :meth:`from_dict`.

        Phases are recorded by name; :meth:`from_dict` restores the preset's default phases, or
        none if none were recorded.
        """
        for key, value in {**self.gym_kwargs, **self.options}.items():
            try:
                json.dumps(value)
            except (TypeError, ValueError):
                raise TypeError(
                    f"{self.env_id}: keyword argument {key!r}={value!r} is not JSON-serialisable"
                ) from None
        d = {
            "format": _DICT_FORMAT,
            "env_id": self.env_id,
            "gym_id": self.gym_id,
            "gym_kwargs": dict(self.gym_kwargs),
            "goal": self.goal.tolist(),
            "Q": self.Q.tolist(),
            "R": self.R.tolist(),
            # the file's key keeps its name: descriptions written before the rename still load
            "action_bounds": [self.bounds[0].tolist(), self.bounds[1].tolist()],
            "dt": self.dt,
            "max_episode_steps": self.max_episode_steps,
            "state_names": list(self.state_names),
            "input_names": list(self.input_names),
        }
        # e.g. the lander's "action_map", at the top level as before; an option left at None
        # is not recorded (from_dict passes only the recorded ones, and None is the default)
        options = {k: v for k, v in self.options.items() if v is not None}
        d.update(options)
        if options:
            d["options"] = sorted(options)
        if self.phases:
            d["phases"] = [ph.name for ph in self.phases]
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> "EnvPreset":
        """Rebuild a preset from :meth:`to_dict` output.

        Warns if the rebuilt environment's ``dt`` differs from the recorded one (a model trained
        at one time step does not transfer to another), or if the recorded phases are not the
        preset's defaults.
        """
        make_env = PRESET_FACTORY["make_env"]
        if not isinstance(d, dict) or d.get("format") != _DICT_FORMAT:
            raise ValueError(f"not a koopctl environment description (format {_DICT_FORMAT}): {d!r}")
        options = {k: d[k] for k in d.get("options", ["action_map"]) if d.get(k) is not None}
        preset = make_env(
            d["env_id"], goal=d["goal"], Q=d["Q"], R=d["R"],
            bounds=tuple(d["action_bounds"]), **options, **d.get("gym_kwargs", {}),
        )
        recorded = d.get("phases", [])
        if not recorded:
            preset.phases = ()
        elif recorded != [ph.name for ph in preset.phases]:
            warnings.warn(f"{d['env_id']}: recorded phases {recorded} are not the preset's "
                          f"{[ph.name for ph in preset.phases]}; the preset's are used")
        if d.get("dt") is not None and preset.dt is not None and not math.isclose(d["dt"], preset.dt):
            warnings.warn(f"{d['env_id']}: recorded dt={d['dt']} but the environment has dt={preset.dt}")
        return preset

    def episode_length(self, steps: Optional[int]) -> int:
        """``steps`` checked (a positive int), or the env's time limit when None.

        Raises
        ------
        ValueError
            ``steps`` is None and the env has no time limit, or ``steps`` < 1.
        """
        if steps is None:
            if self.max_episode_steps is None:
                raise ValueError(f"{self.env_id} has no time limit; give steps=")
            return int(self.max_episode_steps)
        return check_positive_int(steps, "steps")

    # ------------------------------------------------------------------ internals
    def configure(self, env, goal: Any, Q: Any, R: Any, bounds: Any,
                  phases: Optional[Sequence[Phase]]) -> None:
        """Fill the preset from a made gymnasium ``env`` and :func:`~koopctl.make_env`'s
        arguments, and adopt ``env`` as its internal env (a :meth:`reset` is still required).
        Called by :func:`~koopctl.make_env`, which closes ``env`` if this raises."""
        where = f"make_env({self.env_id!r})"
        self._obs_dim = int(env.observation_space.shape[0])
        m = int(env.action_space.shape[0])
        self.max_episode_steps = (None if env.spec is None or env.spec.max_episode_steps is None
                                  else int(env.spec.max_episode_steps))
        self.setup(env)
        n = int(np.asarray(self.state_map(np.zeros((1, self._obs_dim)))).shape[1])
        missing = [k for k, v, dv in (("goal", goal, self.default_goal), ("Q", Q, self.default_Q),
                                      ("R", R, self.default_R)) if v is None and dv is None]
        if missing:
            raise ValueError(
                f"{where}: the {self.kind} preset has no default for {', '.join(missing)}, so "
                f"goal, Q and R must be given (missing: {', '.join(missing)}); state = "
                f"observation (n={n}), input = action (m={m})"
            )
        self.goal = as_1d(self.default_goal if goal is None else goal, f"{where} goal", size=n)
        self._check_goal(env, where)
        self.Q = check_psd(as_square(self.default_Q if Q is None else Q, f"{where} Q", n),
                           f"{where} Q")
        self.R = check_psd(as_square(self.default_R if R is None else R, f"{where} R", m),
                           f"{where} R", definite=True)
        self.bounds = _bounds(bounds, self.input_space(env), m, where)
        if not self.state_names:
            self.state_names = [f"x{i}" for i in range(n)]
        if not self.input_names:
            self.input_names = [f"u{i}" for i in range(m)]
        if len(self.state_names) != n or len(self.input_names) != m:
            raise ValueError(f"{where}: {len(self.state_names)} state names for n={n} and "
                             f"{len(self.input_names)} input names for m={m}")
        ph = self.default_phases() if phases is None else tuple(phases)
        for p in ph:
            if not isinstance(p, Phase):
                raise TypeError(f"{where}: phases must be koopctl Phase objects, got {type(p).__name__}")
            if not callable(p.input):
                as_1d(p.input, f"{where} phase {p.name!r} input", size=m)
        self.phases = ph
        self._env = env  # reuse the inspected env as the internal one; reset() is still required
        self._needs_reset = True


    def _check_goal(self, env, where: str) -> None:
        """Reject a goal that no observation can reach (outside :meth:`state_bounds`)."""
        bounds = self.state_bounds(env)
        if bounds is None:
            return
        low, high = (np.asarray(b, dtype=float).reshape(-1) for b in bounds)
        out = np.flatnonzero((self.goal < low) | (self.goal > high))
        if out.size:
            names = self.state_names or [f"x{i}" for i in range(self.goal.shape[0])]
            parts = ", ".join(f"{names[i]}={self.goal[i]:g} not in [{low[i]:g}, {high[i]:g}]"
                              for i in out)
            raise ValueError(
                f"{where}: the goal lies outside the observation space ({parts}), so no episode "
                "can reach it; give a goal inside the observation space's bounds (goal=...), in "
                "the preset's state coordinates"
            )


def _bounds(bounds, space: tuple[np.ndarray, np.ndarray], m: int, where: str):
    """Finite input bounds: the user's (inside ``space``) or ``space`` itself."""
    s_low, s_high = (np.asarray(b, dtype=float).reshape(-1) for b in space)
    user_given = bounds is not None
    low, high = check_bounds(bounds if user_given else (s_low, s_high), m,
                             name=f"{where} bounds")
    if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high))):
        if user_given:
            raise ValueError(f"{where}: bounds must be finite, got low={low}, high={high}")
        raise ValueError(
            f"{where}: the action space [{s_low}, {s_high}] is unbounded; give finite "
            "bounds=(low, high)"
        )
    if user_given and (np.any(low < s_low) or np.any(high > s_high)):
        raise ValueError(
            f"{where}: bounds ({low}, {high}) reach outside the action space "
            f"[{s_low}, {s_high}]"
        )
    return low, high
