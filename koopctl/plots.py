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


# ---------------------------------------------------------------------------------- RL comparison
def plot_phase_comparison(env, panels: dict, path: str | os.PathLike,
                          title: str = "Phase-plane trajectories over energy level lines",
                          n_levels: int = 14, max_trajectories: int = 10) -> Path:
    """The DKRC paper's side-by-side figure: (θ, θ̇) trajectories of several controllers.

    One panel per entry of ``panels``, left to right in its order (the paper: DDPG left, DKRC
    right), all over the same Hamiltonian level lines and axes.

    Parameters
    ----------
    env : EnvPreset
        The pendulum (its ``phase`` and ``energy`` maps and ``params["max_speed"]``).
    panels : dict
        panel title -> sequence of dict, each with ``states`` (T + 1, n) (e.g. the
        trajectories of :func:`koopctl.evaluate`); the first ``max_trajectories`` are drawn.
    path : path-like
        PNG file to write.
    n_levels : int
        Number of energy level lines.
    max_trajectories : int
        Trajectories drawn per panel (the paper shows 10 games).
    """
    plt = _plt()
    vmax = float(env.params.get("max_speed", 8.0))
    phases = {k: [env.phase(t["states"]) for t in list(v)[:max_trajectories]] for k, v in panels.items()}
    peaks = [float(np.nanmax(np.abs(p[:, 1]))) for ps in phases.values() for p in ps]
    lim = min(vmax, 1.1 * max([vmax * 0.5] + peaks))
    TH, THD = np.meshgrid(np.linspace(-np.pi, np.pi, 301), np.linspace(-lim, lim, 241))
    E = env.energy(np.column_stack([np.cos(TH).ravel(), np.sin(TH).ravel(), THD.ravel()])).reshape(TH.shape)
    fig, axes = plt.subplots(1, len(phases), figsize=(6.0 * len(phases), 4.9), sharey=True, squeeze=False)
    colours = plt.get_cmap("tab10")
    for ax, (label, ps) in zip(axes[0], phases.items()):
        cs = ax.contour(TH, THD, E, levels=n_levels, colors="0.65", linewidths=0.7,
                        linestyles="solid")
        ax.clabel(cs, fontsize=6, fmt="%.1f J", colors="0.35")
        ax.contour(TH, THD, E, levels=[0.0], colors="0.25", linewidths=1.1, linestyles="--")
        for i, p in enumerate(ps):
            jump = np.flatnonzero(np.abs(np.diff(p[:, 0])) > np.pi) + 1  # break at the ±π wrap
            x, y = np.insert(p[:, 0], jump, np.nan), np.insert(p[:, 1], jump, np.nan)
            ax.plot(x, y, color=colours(i % 10), lw=1.2, alpha=0.9)
            ax.plot(p[0, 0], p[0, 1], "o", color=colours(i % 10), ms=4.5, mec="k", mew=0.5)
        ax.plot([0], [0], marker="*", ms=15, mfc="gold", mec="k", ls="none", zorder=5,
                label="goal (θ = 0, θ̇ = 0)")
        ax.plot([], [], "o", color="0.5", mec="k", mew=0.5, ls="none", label="start")
        ax.plot([], [], "--", color="0.25", lw=1.1, label="E = 0 (separatrix)")
        ax.set_xlim(-np.pi, np.pi)
        ax.set_ylim(-lim, lim)
        ax.set_xticks([-np.pi, -np.pi / 2, 0, np.pi / 2, np.pi])
        ax.set_xticklabels(["−π", "−π/2", "0", "π/2", "π"])
        ax.set_xlabel("θ (rad), 0 = upright")
        ax.set_title(label, fontsize=10)
    axes[0, 0].set_ylabel("θ̇ (rad/s)")
    axes[0, -1].legend(loc="upper right", fontsize=7, framealpha=0.9)
    fig.suptitle(title, fontsize=11)
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=130)
    plt.close(fig)
    return path


__all__ += ["plot_phase_comparison"]
