"""The preset registry and :func:`make_env`.

A preset is an :class:`~koopctl.envs.EnvPreset` subclass; :func:`register_preset` maps gymnasium
ids to it (as gymnasium's own ``register``/``make`` map ids to env classes). An id without a
registered preset gets :class:`~koopctl.envs.generic.GenericPreset` if its spaces are flat Box
spaces, so an environment the user registered with ``gymnasium.register`` at run time works
through the same call.
"""
from __future__ import annotations

import difflib
from typing import Any, Optional, Sequence

from .._validation import UnknownEnvironmentError, renamed_kwarg
from . import _gym
from .cartpole import CartPolePreset
from .generic import GenericPreset
from .inverted_pendulum import InvertedPendulumPreset
from .lander import LanderPreset
from .pendulum import PendulumPreset
from .preset import PRESET_FACTORY, EnvPreset, Phase

__all__ = ["register_preset", "unregister_preset", "registered_presets", "preset_class", "make_env"]

_PRESETS: dict[str, type[EnvPreset]] = {}


def register_preset(env_id: str, preset: type[EnvPreset], overwrite: bool = False) -> None:
    """Use ``preset`` for the gymnasium id ``env_id`` in :func:`make_env`.

    Parameters
    ----------
    env_id : str
        A gymnasium id (it need not be registered with gymnasium yet; :func:`make_env` checks).
    preset : type
        A subclass of :class:`EnvPreset` (see its hooks).
    overwrite : bool
        Replace an existing registration (otherwise that is an error).

    Raises
    ------
    TypeError
        ``preset`` is not an EnvPreset subclass, or ``env_id`` not a str.
    ValueError
        ``env_id`` already has a preset and ``overwrite`` is False.

    Examples
    --------
    >>> class Car(kc.EnvPreset):                                       # doctest: +SKIP
    ...     kind = "car"
    ...     default_goal, default_Q, default_R = [0.45, 0.0], [10.0, 1.0], [[0.1]]
    ...     def success(self, states, infos=None):
    ...         hit = np.flatnonzero(np.asarray(states)[:, 0] >= 0.45)
    ...         return (True, int(hit[0])) if hit.size else (False, None)
    >>> kc.envs.register_preset("MountainCarContinuous-v0", Car)      # doctest: +SKIP
    """
    if not isinstance(env_id, str) or not env_id:
        raise TypeError(f"env_id must be a non-empty str, got {env_id!r}")
    if not (isinstance(preset, type) and issubclass(preset, EnvPreset)):
        raise TypeError(f"preset must be a subclass of koopctl.EnvPreset, got {preset!r}")
    if env_id in _PRESETS and not overwrite and _PRESETS[env_id] is not preset:
        raise ValueError(f"{env_id!r} already has the preset {_PRESETS[env_id].__name__}; "
                         "pass overwrite=True to replace it")
    _PRESETS[env_id] = preset


def unregister_preset(env_id: str) -> None:
    """Remove the preset registered for ``env_id`` (KeyError naming it if there is none)."""
    if env_id not in _PRESETS:
        raise KeyError(f"no preset is registered for {env_id!r}; registered: {sorted(_PRESETS)}")
    del _PRESETS[env_id]


def registered_presets() -> dict[str, str]:
    """The registered ids and the names of their preset classes."""
    return {k: v.__name__ for k, v in sorted(_PRESETS.items())}


def preset_class(env_id: str) -> type[EnvPreset]:
    """The preset class :func:`make_env` uses for ``env_id`` (GenericPreset if none is registered)."""
    return _PRESETS.get(env_id, GenericPreset)


def make_env(
    env_id: str,
    goal: Any = None,
    Q: Any = None,
    R: Any = None,
    bounds: Optional[tuple[Any, Any]] = None,
    phases: Optional[Sequence[Phase]] = None,
    **kwargs: Any,
) -> EnvPreset:
    """Build an :class:`EnvPreset` for a gymnasium environment.

    Parameters
    ----------
    env_id : str
        A gymnasium id: ``"Pendulum-v1"`` (:class:`~koopctl.envs.pendulum.PendulumPreset`),
        ``"LunarLanderContinuous-v3"`` or ``"LunarLander-v3"`` with ``continuous=True``
        (:class:`~koopctl.envs.lander.LanderPreset`), ``"InvertedPendulum-v5"``
        (:class:`~koopctl.envs.inverted_pendulum.InvertedPendulumPreset`, needs MuJoCo), an id with a preset registered by
        :func:`register_preset`, or any registered id with 1-D Box observation and action
        spaces (:class:`~koopctl.envs.generic.GenericPreset`: state = observation, input =
        action).
    goal : array_like, (n,), optional
        Goal state; overrides the preset's default. Required where the preset has none (the
        generic one).
    Q : array_like, (n, n) or (n,) diagonal, optional
        State weight (PSD); overrides the default. Required where the preset has none.
    R : array_like, (m, m) or (m,) diagonal, optional
        Input weight (positive definite); overrides the default. Required where the preset has
        none.
    bounds : pair of array_like, ((m,), (m,)), optional
        Box bounds on the input; default the preset's input space (the action space; the
        lander's mean-power inputs: [0, 1] × [−1, 1]). Must be finite and inside it.
        (``action_bounds=`` is its deprecated name: it still works, with a warning.)
    phases : sequence of Phase, optional
        Replace the preset's phases (``()``: none; the lander's default is its touchdown).
    **kwargs
        The preset's options (``action_map="pdm"|"identity"`` for the lander; for the generic
        preset ``state_indices=`` the observation entries that form the state, ``success=`` a
        success test (``"survived"``, ``"module:function"`` or an importable function) and
        ``near_goal_spread=`` the width of its ``"near_goal"`` start on a MuJoCo env, in qpos /
        qvel coordinates: :class:`~koopctl.envs.generic.GenericPreset`), the rest passed
        to ``gymnasium.make`` (``g=9.81`` for the pendulum, ``gravity=-5.0`` or
        ``enable_wind=True`` for the lander, ``max_episode_steps=500``). Unknown ones raise, and
        an option of another preset raises naming that preset.

    Returns
    -------
    EnvPreset

    Raises
    ------
    UnknownEnvironmentError
        Unregistered id (with close names suggested), or a non-Box / non-flat space.
    DependencyNotInstalled
        gymnasium (or Box2D for the lander) is missing.
    ValueError, ShapeError
        Missing or malformed goal, Q, R, bounds or options.
    TypeError
        Keyword arguments ``gymnasium.make`` does not accept, or phases that are not Phases.
    """
    if not isinstance(env_id, str):
        raise TypeError(f"env_id must be a str, got {type(env_id).__name__}")
    bounds = renamed_kwarg(kwargs, "action_bounds", "bounds", bounds, None, "make_env")
    gym = _gym.gym()
    preset_class(env_id).register_gym(env_id)  # e.g. import the package that registers the id
    if env_id not in gym.registry:
        close = difflib.get_close_matches(env_id, list(gym.registry.keys()), n=3, cutoff=0.6)
        hint = f"; did you mean {', '.join(repr(c) for c in close)}?" if close else ""
        raise UnknownEnvironmentError(f"{env_id!r} is not a registered gymnasium environment{hint}")
    cls = preset_class(env_id)
    where = f"make_env({env_id!r})"
    options = {k: kwargs.pop(k) for k in list(kwargs) if k in cls.options}
    for key in kwargs:  # an option of another preset would otherwise reach gymnasium
        owners = sorted({c.__name__ for c in (*_PRESETS.values(), GenericPreset)
                         if key in c.options and not issubclass(cls, c)})
        if owners:
            raise ValueError(f"{where}: {key!r} is an option of {', '.join(owners)}, not of "
                             f"{cls.__name__} (the preset of {env_id!r}); a registered preset "
                             "sets that through its own hooks: subclass it to change them")
    gym_kwargs = dict(kwargs)
    options = {**cls.options, **options}
    gym_id, make_kwargs = cls.gym_target(env_id, gym_kwargs, options)
    preset = cls(env_id, gym_id, gym_kwargs, make_kwargs, options)
    env = _gym.gym_make(gym_id, make_kwargs)
    try:
        _gym.check_box(env, env_id)
        preset.configure(env, goal, Q, R, bounds, phases)  # adopts env as the preset's own
    except BaseException:
        env.close()
        raise
    return preset


register_preset("Pendulum-v1", PendulumPreset)
register_preset("LunarLanderContinuous-v3", LanderPreset)
register_preset("LunarLander-v3", LanderPreset)
register_preset("CartPoleSwingUp-v0", CartPolePreset)
register_preset("InvertedPendulum-v5", InvertedPendulumPreset)
PRESET_FACTORY["make_env"] = make_env  # for EnvPreset.from_dict
