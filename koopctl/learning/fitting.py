"""Fitting each iteration's model: a fresh copy of a KoopmanModel template or the warm-started
DKRC trainer, through the preset's ``prepare_data`` and ``equilibrium_input``."""
from __future__ import annotations

import copy
import json

import numpy as np

from ..data import Dataset


def _is_dkrc(model) -> bool:
    from ..dkrc import DKRC

    return isinstance(model, DKRC)


def _fit(template, trainer, data: Dataset, env):
    """Fit a fresh copy of a KoopmanModel template, or the (warm-started) DKRC trainer.

    On ``env.prepare_data(data)``, with u0 = ``env.equilibrium_input`` of it where the preset
    has one (see the module notes). Returns (model, the data it was fitted on).
    """
    from ..model import KoopmanModel

    fit_data = env.prepare_data(data)
    u0 = env.equilibrium_input(fit_data)
    if trainer is not None:
        if u0 is None:
            return trainer.fit(fit_data, None, goal=env.goal), fit_data
        u0 = np.asarray(u0, dtype=np.float64)
        centred = Dataset.from_trajectories(fit_data.states, [u - u0 for u in fit_data.inputs],
                                            meta=fit_data.meta)
        lift = trainer.fit(centred, None, goal=env.goal)
        meta = {**lift.meta_, "u0_source": "env.equilibrium_input of env.prepare_data(data)",
                "trained_u0": np.asarray(trainer.u0_).tolist()}
        model = KoopmanModel(lift.dictionary, ridge=trainer.ridge, u0=u0,
                             goal_width=trainer.goal_width, weight_floor=trainer.weight_floor,
                             form=trainer.form).fit(fit_data, env.goal, meta=meta)
        return model, fit_data
    model = copy.deepcopy(template)
    if u0 is not None and model.u0 is None:
        model.u0 = np.asarray(u0, dtype=np.float64)
    return model.fit(fit_data, goal=env.goal), fit_data


def _describe_model(model) -> str:
    if _is_dkrc(model):
        p = model.get_params()
        p.pop("num_threads", None)
        return "DKRC(" + json.dumps(p, sort_keys=True) + ")"
    return repr(model)


def _describe_controller(controller) -> str:
    return getattr(controller, "__qualname__", None) or repr(controller)
