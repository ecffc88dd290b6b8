"""The sweep's registries of controllers and lifts: a new one is a function plus a registration."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional

from .common import SpecError, _suggest


# ---------------------------------------------------------------------------------- registries
@dataclass(frozen=True)
class SweepController:
    """How a sweep builds a controller (an entry of :data:`SWEEP_CONTROLLERS`).

    Attributes
    ----------
    build : callable
        ``build(model, env, horizon, Q, R, bounds, options) -> controller`` with Q, R the
        preset's weights scaled by the configuration's ``q_scale``, ``r_scale``, ``bounds`` the
        preset's input bounds and ``options`` the sweep's controller settings
        (``{"mpc_solver": ..., "nmpc_mode": ...}``); ``model`` is None when ``model`` is False,
        ``horizon`` None when ``horizon`` is False.
    horizon : bool
        The controller takes a horizon (the grid's ``horizons`` axis applies to it).
    model : bool
        The controller needs a Koopman model (the ``dictionaries``, ``forms``, ``n_lifts``,
        ``q_scales`` and ``r_scales`` axes apply); False for a true-model reference.
    """

    build: Callable[..., Any]
    horizon: bool = True
    model: bool = True


@dataclass(frozen=True)
class SweepDictionary:
    """How a sweep builds a lift (an entry of :data:`SWEEP_DICTIONARIES`).

    Attributes
    ----------
    build : callable
        ``build(n_lift, n_state, seed) -> Dictionary``: the lift of a configuration (fitted by
        the sweep as ``KoopmanModel(lift, goal_width=..., form=...)``).
    size : callable
        ``size(n_lift, n_state) -> int``: the lift width N that configuration has (the grid's
        ``n_lift`` column; configurations of equal size collapse).
    """

    build: Callable[..., Any]
    size: Callable[[Optional[int], int], int]


#: Sweep controllers by name: the built-ins ``lqr``, ``mpc``, ``nmpc``, ``oracle`` and any
#: :func:`register_controller` added. A spec's ``controllers`` are names of this table.
SWEEP_CONTROLLERS: dict[str, SweepController] = {}
#: Sweep lifts by name: ``dmd``, ``edmd-poly``, ``edmd-rbf`` and any :func:`register_dictionary`
#: added (``dkrc``, a trained network rather than a fixed lift, is built by :func:`build_model`).
SWEEP_DICTIONARIES: dict[str, SweepDictionary] = {}


def _register(table: dict[str, Any], kind: str, name: Any, entry: Any) -> None:
    if not isinstance(name, str) or not name.strip() or name != name.strip():
        raise ValueError(f"a sweep {kind} name must be a non-empty string without surrounding "
                         f"spaces, got {name!r}")
    if name in table or (kind == "dictionary" and name == "dkrc"):
        raise ValueError(f"a sweep {kind} named {name!r} is already registered; choose another name")
    table[name] = entry


def register_controller(name: str, build: Callable[..., Any], *, horizon: bool = True,
                        model: bool = True) -> None:
    """Add a controller to the sweep (and so to every spec) under ``name``; see :class:`SweepController`.

    Raises
    ------
    ValueError
        The name is taken (names are never overwritten) or not a clean string.
    TypeError
        ``build`` is not callable.
    """
    if not callable(build):
        raise TypeError(f"build must be callable, got {type(build).__name__}")
    _register(SWEEP_CONTROLLERS, "controller", name, SweepController(build, bool(horizon), bool(model)))


def register_dictionary(name: str, build: Callable[..., Any],
                        size: Callable[[Optional[int], int], int]) -> None:
    """Add a lift to the sweep under ``name``; see :class:`SweepDictionary`.

    Raises
    ------
    ValueError
        The name is taken (``dkrc`` included) or not a clean string.
    TypeError
        ``build`` or ``size`` is not callable.
    """
    if not callable(build) or not callable(size):
        raise TypeError("build and size must be callable")
    _register(SWEEP_DICTIONARIES, "dictionary", name, SweepDictionary(build, size))


def _controller_entry(name: str) -> SweepController:
    if name not in SWEEP_CONTROLLERS:
        raise SpecError(f"unknown controller {name!r}{_suggest(name, SWEEP_CONTROLLERS)}")
    return SWEEP_CONTROLLERS[name]


def _dictionary_names() -> tuple:
    return tuple(SWEEP_DICTIONARIES) + ("dkrc",)
