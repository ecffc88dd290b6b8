"""Building a configuration's model and controller (the built-in lifts and controllers are registered here), cached per process."""
from __future__ import annotations

import json
import math
import os
import threading
import time
from typing import Any, Callable, Optional

import numpy as np

from .common import SpecError, _suggest
from .registry import _controller_entry, _dictionary_names, register_controller, register_dictionary, SWEEP_DICTIONARIES
from .grid import Config


def _n_poly(n: int, d: int) -> int:
    return math.comb(n + d, d) - 1


def poly_degree_for(n_lift: int, n_state: int) -> int:
    """The polynomial degree d >= 2 whose lift size C(n + d, d) − 1 is closest to ``n_lift``."""
    best, d = 2, 2
    while _n_poly(n_state, d) < n_lift:
        d += 1
        if abs(_n_poly(n_state, d) - n_lift) < abs(_n_poly(n_state, best) - n_lift):
            best = d
    return best


# ---------------------------------------------------------------------------------- building
def build_model(dictionary: str, n_lift: Optional[int], data, goal, seed: int = 0,
                dkrc_model: Optional[str | os.PathLike] = None, train_dkrc: bool = False,
                dkrc_epochs: Optional[int] = None, goal_width: Optional[float] = None,
                form: str = "linear",
                dkrc_bilinear_model: Optional[str | os.PathLike] = None):
    """Fit (or load) one Koopman model of a sweep.

    Parameters
    ----------
    dictionary : {"dmd", "edmd-poly", "edmd-rbf", "dkrc"}
    n_lift : int or None
        The resolved lift size (see the module notes); ignored by ``dmd`` and a loaded DKRC.
    data : Dataset or None
        Training data (unused, may be None, for a loaded DKRC model used as saved).
    goal : array_like, (n,)
    seed : int
        ``random_state`` of the RBF centres and of DKRC training.
    dkrc_model : path, optional
        DKRC folder to load; required for ``"dkrc"`` unless ``train_dkrc`` (or ``form`` is
        "bilinear" and ``dkrc_bilinear_model`` is given).
    goal_width : float, optional
        Goal-weighted A, B (see :class:`SweepSpec`); a DKRC lift is refitted on ``data``.
    form : str
        The model form (a name of :data:`koopctl.FORM_REGISTRY`): DMD and EDMD are fitted as
        ``KoopmanModel(lift, form=form)``, a trained DKRC as ``DKRC(form=form)``. A loaded DKRC
        model is used as saved when its form is ``form``; otherwise its lift (and u0) is
        refitted in ``form`` on ``data``: ``KoopmanModel(model.dictionary, u0=model.u0_,
        form=form).fit(data, goal)``.
    dkrc_bilinear_model : path, optional
        A saved bilinear DKRC model, loaded instead of ``dkrc_model`` when ``form="bilinear"``.

    Returns
    -------
    KoopmanModel
    """
    from ..io import load
    from ..model import KoopmanModel

    def refit(model, fit_data):  # a DKRC lift and its u0 kept; A, B (H) in `form`, goal-weighted
        if goal_width is None and model.form == form:
            return model
        if fit_data is None:
            why = ("goal_width refits" if goal_width is not None else
                   f"a {model.form} DKRC model used in form {form!r} is refitted, which refits")
            raise ValueError(f"{why} the DKRC model and needs training data")
        return KoopmanModel(model.dictionary, u0=model.u0_, goal_width=goal_width,
                            form=form).fit(fit_data, goal)

    if dictionary == "dkrc" and not train_dkrc:
        folder = dkrc_bilinear_model if (form == "bilinear" and dkrc_bilinear_model is not None) \
            else dkrc_model
        if folder is None:
            raise ValueError("dictionary 'dkrc' without train_dkrc needs dkrc_model=FOLDER")
        return refit(load(folder), data)
    if data is None:
        raise ValueError(f"dictionary {dictionary!r} needs training data")
    n = data.n_state
    if dictionary in SWEEP_DICTIONARIES:
        lift = SWEEP_DICTIONARIES[dictionary].build(n_lift, n, seed)
    elif dictionary == "dkrc":
        from ..dkrc import DKRC

        train, val = data.split((0.8, 0.2), seed=seed)
        kw: dict[str, Any] = {"random_state": seed, "form": form}
        if n_lift is not None:
            kw["n_lift"] = n_lift
        if dkrc_epochs is not None:
            kw["epochs"] = dkrc_epochs
        return refit(DKRC(**kw).fit(train, val, goal=goal), train)
    else:
        raise SpecError(f"unknown dictionary {dictionary!r}{_suggest(dictionary, _dictionary_names())}")
    return KoopmanModel(lift, goal_width=goal_width, form=form).fit(data, goal=goal)


def make_controller(controller: str, model, env, horizon: Optional[int] = None,
                    q_scale: float = 1.0, r_scale: float = 1.0, mpc_solver: Optional[str] = None,
                    nmpc_mode: Optional[str] = None):
    """Build a controller of :mod:`koopctl.controllers` with weights ``q_scale·Q``, ``r_scale·R``.

    ``controller`` is a name of :data:`SWEEP_CONTROLLERS` (built in: :data:`CONTROLLERS`);
    ``model`` is ignored by the oracle, ``horizon`` by LQR.
    """
    entry = _controller_entry(controller)
    Q = (q_scale or 1.0) * np.asarray(env.Q, dtype=float)
    R = (r_scale or 1.0) * np.asarray(env.R, dtype=float)
    if entry.horizon and horizon is None:
        raise ValueError(f"controller {controller!r} needs a horizon")
    return entry.build(model if entry.model else None, env, horizon if entry.horizon else None,
                       Q, R, env.bounds, {"mpc_solver": mpc_solver, "nmpc_mode": nmpc_mode})


# the built-in lifts and controllers (the libraries are imported when one is built)
def _identity(n_lift: Optional[int], n_state: int, seed: int) -> Any:
    from ..dictionaries import Identity

    return Identity()


def _polynomial(n_lift: Optional[int], n_state: int, seed: int) -> Any:
    from ..dictionaries import Polynomial

    return Polynomial(poly_degree_for(n_lift, n_state))


def _rbf(n_lift: Optional[int], n_state: int, seed: int) -> Any:
    from ..dictionaries import RBF

    if n_lift is None or n_lift <= n_state:
        raise ValueError(f"edmd-rbf needs n_lift > {n_state}, got {n_lift}")
    return RBF(n_centers=n_lift - n_state, random_state=seed)


def _lqr(model, env, horizon, Q, R, bounds, options):
    from ..controllers import LQR

    return LQR(model, Q, R, bounds)


def _linear_mpc(model, env, horizon, Q, R, bounds, options):
    from ..controllers import LinearMPC

    kw = {} if options.get("mpc_solver") is None else {"solver": options["mpc_solver"]}
    return LinearMPC(model, horizon, Q, R, bounds, **kw)


def _nonlinear_mpc(model, env, horizon, Q, R, bounds, options):
    from ..controllers import NonlinearMPC

    kw = {} if options.get("nmpc_mode") is None else {"mode": options["nmpc_mode"]}
    return NonlinearMPC(model, horizon, Q, R, bounds, **kw)


def _oracle(model, env, horizon, Q, R, bounds, options):
    from ..controllers import OracleMPC

    return OracleMPC(env, horizon=horizon)  # the env's exact cost: Q and R do not apply


register_dictionary("dmd", _identity, lambda n_lift, n_state: n_state)
register_dictionary("edmd-poly", _polynomial,
                    lambda n_lift, n_state: _n_poly(n_state, poly_degree_for(n_lift, n_state)))
register_dictionary("edmd-rbf", _rbf, lambda n_lift, n_state: n_lift)
register_controller("lqr", _lqr, horizon=False)
register_controller("mpc", _linear_mpc)
register_controller("nmpc", _nonlinear_mpc)
register_controller("oracle", _oracle, model=False)


#: Per-process caches (each joblib or Dask worker has its own): models and training data.
_CACHE: dict[tuple, Any] = {}
_CACHE_LOCK = threading.RLock()  # re-entrant: a model build fetches cached data


def _cached(key: tuple, build: Callable[[], Any]) -> tuple[Any, float]:
    """The cached value for ``key`` (built once per process) and the seconds spent building it."""
    with _CACHE_LOCK:
        if key in _CACHE:
            return _CACHE[key], 0.0
        t0 = time.perf_counter()
        value = build()
        _CACHE[key] = value
        return value, time.perf_counter() - t0


def _default_model_factory(config: Config, settings: dict[str, Any], env):
    """(config, settings, env) -> model: data collected once per seed, model fitted once per key."""
    from ..envs import collect

    data = None
    goal_width = settings.get("goal_width")
    bilinear_model = settings.get("dkrc_bilinear_model")
    as_saved = (config.form == "linear" or (config.form == "bilinear" and bilinear_model))
    if not (config.dictionary == "dkrc" and not settings["train_dkrc"] and goal_width is None
            and as_saved):
        data, _ = _cached(("data", _settings_key(settings), config.seed), lambda: collect(
            env, episodes=settings["data_episodes"], steps=settings["data_steps"], seed=config.seed))
    return build_model(config.dictionary, config.n_lift, data, env.goal, seed=config.seed,
                       dkrc_model=settings["dkrc_model"], train_dkrc=settings["train_dkrc"],
                       dkrc_epochs=settings["dkrc_epochs"], goal_width=goal_width,
                       form=config.form, dkrc_bilinear_model=bilinear_model)


def _default_controller_factory(config: Config, model, env, settings: dict[str, Any]):
    return make_controller(config.controller, model, env, config.horizon, config.q_scale,
                           config.r_scale, settings["mpc_solver"], settings["nmpc_mode"])


def _factory_key(f: Callable) -> str:
    qual = getattr(f, "__qualname__", None)
    return f"{getattr(f, '__module__', '')}.{qual}" if qual else repr(f)


def _settings_key(settings: dict[str, Any]) -> str:
    return json.dumps(settings, sort_keys=True, default=str)
