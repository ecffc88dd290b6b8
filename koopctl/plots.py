"""Figures (matplotlib, Agg backend, saved as PNG). Every function takes data and a path."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

__all__ = ["plot_prediction_error"]


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def plot_prediction_error(curves: dict[str, np.ndarray], path: str | os.PathLike,
                          state_names: Optional[Sequence[str]] = None,
                          title: str = "Multi-step prediction error on held-out trajectories") -> Path:
    """RMSE against horizon, one panel per state, one line per model.

    Parameters
    ----------
    curves : dict
        model label -> ndarray (L, n) of per-state RMSE at horizons 1..L.
    path : path-like
        PNG file to write.
    """
    plt = _plt()
    first = next(iter(curves.values()))
    n = first.shape[1]
    names = list(state_names or [f"x{i}" for i in range(n)])
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), sharex=True)
    axes = np.atleast_1d(axes)
    for label, rmse in curves.items():
        h = np.arange(1, rmse.shape[0] + 1)
        for i, ax in enumerate(axes):
            ax.semilogy(h, rmse[:, i], label=label, lw=1.8)
    for i, ax in enumerate(axes):
        ax.set_title(names[i])
        ax.set_xlabel("prediction horizon (steps)")
        ax.grid(True, which="both", alpha=0.3)
    axes[0].set_ylabel("RMSE")
    axes[-1].legend(fontsize=8, loc="lower right")
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
