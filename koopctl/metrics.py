"""Prediction metrics shared by studies, tests and the DKRC trainer's reports."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from ._validation import ShapeError, check_positive_int
from .data import Dataset

__all__ = ["prediction_errors", "prediction_rmse"]


def prediction_errors(model, data: Dataset, horizon: int, stride: int = 10) -> np.ndarray:
    """Multi-step prediction errors of a model rolled forward in its lift, on every horizon step.

    From every ``stride``-th state of every trajectory that leaves ``horizon`` steps after it,
    the model predicts the next ``horizon`` states from the state and the recorded inputs.

    Parameters
    ----------
    model : KoopmanModel
        Fitted model (anything with ``lift``, ``step_lifted`` and ``output`` on batches).
    data : Dataset
        Held-out trajectories.
    horizon : int
        Largest prediction horizon L.
    stride : int
        Spacing of the start points along each trajectory.

    Returns
    -------
    ndarray, (L, n_starts, n)
        ``errors[k - 1]`` is prediction minus truth at k steps ahead.
    """
    horizon = check_positive_int(horizon, "horizon")
    stride = check_positive_int(stride, "stride")
    X0, Us, Xs = [], [], []
    for x, u in zip(data.states, data.inputs):
        for t0 in range(0, u.shape[0] - horizon + 1, stride):
            X0.append(x[t0])
            Us.append(u[t0: t0 + horizon])
            Xs.append(x[t0 + 1: t0 + horizon + 1])
    if not X0:
        raise ShapeError(f"no trajectory in the data set is longer than the horizon {horizon}")
    U = np.stack(Us, axis=1)  # (L, S, m)
    truth = np.stack(Xs, axis=1)  # (L, S, n)
    z = model.lift(np.asarray(X0))
    out = np.empty_like(truth)
    for k in range(horizon):
        z = model.step_lifted(z, U[k])
        out[k] = model.output(z)
    return out - truth


def prediction_rmse(model, data: Dataset, horizons: Sequence[int] = (1, 10, 50),
                    stride: int = 10) -> dict[int, np.ndarray]:
    """Per-state RMSE of multi-step prediction at each horizon, over the same start points.

    Returns
    -------
    dict
        horizon -> ndarray (n,) of per-state RMSE.
    """
    hs = sorted({check_positive_int(h, "horizon") for h in horizons})
    err = prediction_errors(model, data, hs[-1], stride)
    return {h: np.sqrt(np.mean(err[h - 1] ** 2, axis=0)) for h in hs}
