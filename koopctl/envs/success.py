"""Success tests by name, for the generic preset's ``make_env(..., success=...)``.

A preset describes itself as JSON (:meth:`~koopctl.envs.EnvPreset.to_dict`: the data sets of
:func:`koopctl.collect`, the run record of :func:`koopctl.learn` and saved models carry that
description), so a success test given to :func:`koopctl.make_env` is recorded by name and
rebuilt from it by :meth:`~koopctl.envs.EnvPreset.from_dict`:

- a built-in name (:data:`BUILTIN_SUCCESS`): ``"survived"``, the episode lasted the env's time
  limit (``max_episode_steps``), the task of gymnasium's MuJoCo balance and locomotion envs that
  pay +1 per step alive;
- ``"module:function"``, a function importable by that name (``"mytasks:held"``; a nested
  name, ``"mytasks:Tests.held"``, works too);
- the function itself, if it is importable by its own ``__module__`` and ``__qualname__`` (a
  function defined at the top level of a module or script; it is recorded as
  ``"module:function"``). A lambda or a function defined inside another function has no such
  name and is refused with a message saying what to do.

A function is called as ``success(states, infos)`` with the episode's states (T + 1, n) and the
infos of its steps, and returns ``(success: bool, steps_to_success: int or None)``, the contract
of :meth:`~koopctl.envs.EnvPreset.success`.
"""
from __future__ import annotations

import importlib
from typing import Any, Callable, Optional

__all__ = ["BUILTIN_SUCCESS", "success_name", "resolve_success"]

#: The built-in success tests by name, with what each decides.
BUILTIN_SUCCESS = {
    "survived": "the episode lasted the env's time limit, max_episode_steps (alive throughout)",
}


def _import(name: str, where: str) -> Callable:
    module, _, qual = name.partition(":")
    if not module or not qual:
        raise ValueError(
            f"{where}: success={name!r} is neither a built-in name ({', '.join(BUILTIN_SUCCESS)}) "
            "nor an importable 'module:function' name; give one of those, or a function "
            "defined at the top level of a module"
        )
    try:
        obj: Any = importlib.import_module(module)
        for part in qual.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise ValueError(
            f"{where}: success={name!r} cannot be imported ({type(exc).__name__}: {exc}); give "
            "an importable 'module:function' name (the module on the path, the function at "
            "its top level), or import the module that defines it first"
        ) from None
    if not callable(obj):
        raise TypeError(f"{where}: success={name!r} names a {type(obj).__name__}, not a function "
                        "success(states, infos) -> (bool, steps or None)")
    return obj


def success_name(success: Any, where: str) -> Optional[str]:
    """The name a success test is recorded by: a built-in name or ``"module:function"``.

    Parameters
    ----------
    success : None, str or callable
        As given to :func:`koopctl.make_env`.
    where : str
        The caller, for messages.

    Returns
    -------
    str or None
        None for None.

    Raises
    ------
    TypeError
        A callable without an importable name (a lambda, a nested function), or neither a str
        nor a callable.
    ValueError
        A name that is neither built-in nor importable.
    """
    if success is None:
        return None
    if isinstance(success, str):
        if success not in BUILTIN_SUCCESS:
            _import(success, where)
        return success
    if not callable(success):
        raise TypeError(f"{where}: success must be a built-in name ({', '.join(BUILTIN_SUCCESS)}), "
                        f"a 'module:function' name or a function, got {type(success).__name__}")
    module = getattr(success, "__module__", None)
    qual = getattr(success, "__qualname__", None)
    name = f"{module}:{qual}" if isinstance(module, str) and isinstance(qual, str) else None
    if name is None or "<" in qual:
        raise TypeError(
            f"{where}: success={success!r} has no importable name (a lambda or a function "
            "defined inside another one), so the preset's JSON description (to_dict, which "
            "kc.collect, kc.learn and saved models record) could not rebuild it; define it at the "
            "top level of a module or script, or pass its name, success='module:function'"
        )
    try:
        found = _import(name, where)
    except (TypeError, ValueError):
        found = None
    if found is not success:
        raise TypeError(f"{where}: success={success!r} is not what its name {name!r} imports; "
                        "give a function defined at the top level of a module, or its name")
    return name


def resolve_success(name: Optional[str], where: str) -> Optional[Callable]:
    """The function a recorded name stands for (None for None and for a built-in name)."""
    if name is None or name in BUILTIN_SUCCESS:
        return None
    return _import(name, where)
