"""Lazy gymnasium imports and the checks every preset shares (the only gymnasium import)."""
from __future__ import annotations

from typing import Any

from .._validation import DependencyNotInstalled, UnknownEnvironmentError

_GYM_HINT = 'gymnasium is not installed; install it with `pip install "gymnasium>=1.0"`'
_BOX2D_HINT = (
    "LunarLander needs Box2D, which is not installed; install it with "
    '`pip install "koopctl[box2d]"` (or `pip install swig "gymnasium[box2d]"`)'
)


def gym():
    """Import gymnasium lazily, with an install hint if it is missing."""
    try:
        import gymnasium
    except ImportError as exc:
        raise DependencyNotInstalled(_GYM_HINT) from exc
    return gymnasium


def require_box2d() -> None:
    """Raise :class:`DependencyNotInstalled` with an install hint if Box2D is missing."""
    try:
        import Box2D  # noqa: F401
    except ImportError as exc:
        raise DependencyNotInstalled(_BOX2D_HINT) from exc


def gym_make(gym_id: str, kwargs: dict[str, Any]):
    """``gymnasium.make`` with koopctl's errors for missing dependencies and bad arguments."""
    g = gym()
    try:
        return g.make(gym_id, **kwargs)
    except g.error.DependencyNotInstalled as exc:
        raise DependencyNotInstalled(f"{gym_id}: {exc}") from exc
    except TypeError as exc:
        raise TypeError(
            f"gymnasium.make({gym_id!r}) rejected the keyword argument(s) "
            f"{sorted(kwargs)}: {exc}"
        ) from exc


def check_box(env, env_id: str, hint: str = "") -> None:
    """Raise :class:`UnknownEnvironmentError` unless both spaces are flat ``Box`` spaces."""
    Box = gym().spaces.Box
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
