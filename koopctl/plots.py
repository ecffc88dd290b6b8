"""Figures (matplotlib, Agg backend, saved as PNG). Every function takes data and a path."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Optional, Sequence

import numpy as np

__all__ = ["plot_prediction_error", "plot_return_heatmap", "plot_phase_portrait", "plot_trajectories_3d"]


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
    return _save(fig, path, dpi=120)


# ---------------------------------------------------------------------------------- sweep figures
_DICT_ORDER = ("dmd", "edmd-poly", "edmd-rbf", "dkrc")
_CTRL_ORDER = ("lqr", "mpc", "nmpc", "oracle")


def _save(fig, path, dpi=130) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    _plt().close(fig)
    return path


def plot_return_heatmap(summary, path: str | os.PathLike, value: str = "mean_return",
                        title: Optional[str] = None) -> Path:
    """Heat map of a summary column, dictionary (rows) × horizon (columns), one panel per controller.

    Parameters
    ----------
    summary : pandas.DataFrame
        Rows of a sweep's ``summary.csv`` (columns ``dictionary``, ``controller``, ``horizon``,
        ``n_lift`` and ``value``; ``form`` if present). One row per dictionary, model form and
        lift size N ("edmd-rbf (N=24)" for a linear model, "edmd-rbf bilinear (N=24)");
        LQR (no horizon) gets one column "∞"; the oracle (no dictionary) one row "true model".
        Rows that share a cell (several q/r scales or seeds) are averaged, and the title says
        over what. A cell whose value is NaN (a
        configuration that failed, e.g. a controller that could not be built) reads "failed".
    path : path-like
        PNG file to write.
    value : str
        The column to show.
    """
    import pandas as pd

    plt = _plt()
    df = summary.copy()
    rank = {d: i for i, d in enumerate(_DICT_ORDER)}

    def row_key(r):
        d, n, f = r["dictionary"], r.get("n_lift"), r.get("form")
        if pd.isna(d):
            return (len(rank) + 1, "", 0, "true model")
        n_ok = n is not None and not pd.isna(n)
        f = "" if f is None or pd.isna(f) or f == "linear" else str(f)  # linear first
        name = f"{d} {f}" if f else str(d)
        return (rank.get(d, len(rank)), f, int(n) if n_ok else 0,
                f"{name} (N={int(n)})" if n_ok else name)

    keys = df.apply(row_key, axis=1)
    df["_row"] = [k[-1] for k in keys]
    order = [k[-1] for k in sorted(set(keys))]
    averaged = [c for c in ("q_scale", "r_scale", "seed")
                if c in df and df.groupby(["_row", "controller", "horizon"], dropna=False)[c]
                .nunique(dropna=False).max() > 1]
    ctrls = [c for c in _CTRL_ORDER if c in set(df["controller"])] + sorted(
        set(df["controller"]) - set(_CTRL_ORDER))
    tables = []
    for c in ctrls:
        part = df[df["controller"] == c]
        cols = part["horizon"].fillna(np.inf)
        t = part.assign(_h=cols).pivot_table(index="_row", columns="_h", values=value,
                                             aggfunc="mean", dropna=False)
        t = t.reindex([r for r in order if r in set(part["_row"])])
        tables.append(t)
    vals = np.concatenate([t.to_numpy().ravel() for t in tables])
    vals = vals[np.isfinite(vals)]
    vmin, vmax = (float(vals.min()), float(vals.max())) if vals.size else (0.0, 1.0)
    if vmin == vmax:
        vmin, vmax = vmin - 1.0, vmax + 1.0
    widths = [max(t.shape[1], 1) + 0.8 for t in tables]
    n_rows = max(t.shape[0] for t in tables)
    # sizes in inches: row labels on the left, panels, gaps, the colour bar on the right
    label_w, gap_w, bar_w = max(1.9, 0.075 * max(map(len, order)) + 0.3), 0.45, 1.2
    panels_w = 1.15 * sum(widths)
    fig_w = label_w + panels_w + gap_w * (len(tables) - 1) + bar_w
    fig_h = 0.75 * n_rows + 2.0
    fig, axes = plt.subplots(1, len(tables), figsize=(fig_w, fig_h),
                             gridspec_kw={"width_ratios": widths}, squeeze=False)
    axes = axes[0]
    cmap = plt.get_cmap("viridis")

    def fmt(v):
        return f"{v:.0f}" if abs(v) >= 99.5 else f"{v:.3g}"

    for k, (ax, c, t) in enumerate(zip(axes, ctrls, tables)):
        data = t.to_numpy(dtype=float)
        im = ax.imshow(np.ma.masked_invalid(data), cmap=cmap, vmin=vmin, vmax=vmax, aspect="auto")
        ax.set_xticks(range(t.shape[1]))
        ax.set_xticklabels(["∞" if np.isinf(h) else f"{int(h)}" for h in t.columns])
        ax.set_yticks(range(t.shape[0]))
        same_rows = k > 0 and list(tables[k - 1].index) == list(t.index)
        only_oracle = list(t.index) == ["true model"]
        ax.set_yticklabels([] if (same_rows or (only_oracle and k > 0)) else list(t.index))
        ax.set_xlabel("horizon L (steps)" if c != "lqr" else "no horizon")
        ax.set_title(c.upper() if c != "oracle" else "oracle\n(true model)", fontsize=11)
        for i in range(t.shape[0]):
            for j in range(t.shape[1]):
                v = data[i, j]
                if np.isfinite(v):
                    dark = (v - vmin) / (vmax - vmin) < 0.55
                    ax.text(j, i, fmt(v), ha="center", va="center", fontsize=9,
                            color="white" if dark else "black")
                else:
                    ax.text(j, i, "failed", ha="center", va="center", fontsize=8, color="0.35")
    head = title or f"{value.replace('_', ' ')} by dictionary and horizon"
    if averaged:
        head += f"\n(cells average over {', '.join(averaged)})"
    fig.suptitle(head, fontsize=11)
    right = 1.0 - bar_w / fig_w
    fig.subplots_adjust(left=label_w / fig_w, right=right, bottom=0.85 / fig_h,
                        top=1.0 - (1.45 if averaged else 1.15) / fig_h,
                        wspace=gap_w * len(tables) / panels_w)
    pos = axes[-1].get_position()
    cax = fig.add_axes((right + 0.2 / fig_w, pos.y0, 0.2 / fig_w, pos.height))
    cb = fig.colorbar(im, cax=cax)
    cb.set_label(value.replace("_", " "))
    return _save(fig, path)


def _phase_lines(th: np.ndarray, thd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Break a trajectory where θ wraps around ±π (insert NaN) so no line crosses the plot."""
    jump = np.flatnonzero(np.abs(np.diff(th)) > np.pi)
    return np.insert(th, jump + 1, np.nan), np.insert(thd, jump + 1, np.nan)


def plot_phase_portrait(env, trajectories: Sequence[dict], path: str | os.PathLike,
                        title: str = "Trajectories in the phase plane over energy level lines",
                        n_levels: int = 14) -> Path:
    """The DKRC paper's phase-portrait figure: trajectories in (θ, θ̇) over Hamiltonian level lines.

    Parameters
    ----------
    env : EnvPreset
        The pendulum (its ``phase`` and ``energy`` maps and ``params["max_speed"]``).
    trajectories : sequence of dict
        Each with ``states`` (T + 1, n).
    path : path-like
        PNG file to write.
    n_levels : int
        Number of energy level lines.
    """
    plt = _plt()
    vmax = float(env.params.get("max_speed", 8.0))
    phases = [env.phase(t["states"]) for t in trajectories]
    peak = max([vmax * 0.5] + [float(np.nanmax(np.abs(p[:, 1]))) for p in phases])
    lim = min(vmax, 1.1 * peak)
    th = np.linspace(-np.pi, np.pi, 301)
    thd = np.linspace(-lim, lim, 241)
    TH, THD = np.meshgrid(th, thd)
    grid = np.column_stack([np.cos(TH).ravel(), np.sin(TH).ravel(), THD.ravel()])
    E = env.energy(grid).reshape(TH.shape)
    fig, ax = plt.subplots(figsize=(7.5, 5.2))
    cs = ax.contour(TH, THD, E, levels=n_levels, colors="0.6", linewidths=0.7, linestyles="solid")
    ax.clabel(cs, fontsize=7, fmt="%.1f J", colors="0.3")
    ax.contour(TH, THD, E, levels=[0.0], colors="0.25", linewidths=1.2, linestyles="--")
    colours = plt.get_cmap("tab10")
    for i, p in enumerate(phases):
        x, y = _phase_lines(p[:, 0], p[:, 1])
        c = colours(i % 10)
        ax.plot(x, y, color=c, lw=1.3, alpha=0.9)
        ax.plot(p[0, 0], p[0, 1], "o", color=c, ms=5, mec="k", mew=0.5)
    ax.plot([0], [0], marker="*", color="k", ms=16, mfc="gold", mec="k", zorder=5, ls="none",
            label="goal (θ = 0, θ̇ = 0)")
    ax.plot([], [], "o", color="0.5", mec="k", mew=0.5, label="start", ls="none")
    ax.plot([], [], "--", color="0.25", lw=1.2, label="E = 0 (separatrix through the goal)")
    ax.set_xlim(-np.pi, np.pi)
    ax.set_ylim(-lim, lim)
    ax.set_xticks([-np.pi, -np.pi / 2, 0, np.pi / 2, np.pi])
    ax.set_xticklabels(["−π", "−π/2", "0 (upright)", "π/2", "π"])
    ax.set_xlabel("θ (rad)")
    ax.set_ylabel("θ̇ (rad/s)")
    ax.legend(loc="upper right", fontsize=8, framealpha=0.9)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_trajectories_3d(env, trajectories: Sequence[dict], path: str | os.PathLike,
                         title: str = "State against time, coloured by energy") -> Path:
    """The DKRC paper's 3-D figure: (time, θ, θ̇) of each game, coloured by the energy.

    Parameters
    ----------
    env : EnvPreset
        The pendulum (``phase``, ``energy``, ``dt``).
    trajectories : sequence of dict
        Each with ``states`` (T + 1, n); the paper shows 10 games.
    path : path-like
        PNG file to write.
    """
    plt = _plt()
    from mpl_toolkits.mplot3d.art3d import Line3DCollection

    dt = env.dt or 1.0
    fig = plt.figure(figsize=(10, 6.2))
    ax = fig.add_axes((0.0, 0.02, 0.86, 0.92), projection="3d")
    energies = [env.energy(t["states"]) for t in trajectories]
    allE = np.concatenate(energies)
    norm = plt.Normalize(float(allE.min()), float(max(allE.max(), allE.min() + 1e-9)))
    cmap = plt.get_cmap("plasma")
    t_end = 0.0
    for traj, E in zip(trajectories, energies):
        p = env.phase(traj["states"])
        t = dt * np.arange(p.shape[0])
        t_end = max(t_end, t[-1])
        pts = np.column_stack([t, p[:, 0], p[:, 1]])
        segs = np.stack([pts[:-1], pts[1:]], axis=1)
        keep = np.abs(np.diff(p[:, 0])) < np.pi  # no segment across the ±π wrap
        lc = Line3DCollection(segs[keep], cmap=cmap, norm=norm, linewidths=1.4)
        lc.set_array(0.5 * (E[:-1] + E[1:])[keep])
        ax.add_collection3d(lc)
        ax.scatter([t[0]], [p[0, 0]], [p[0, 1]], color="k", s=10)
    ax.scatter([t_end], [0.0], [0.0], color="red", s=50, depthshade=False, label="goal")
    ax.set_xlim(0, t_end)
    ax.set_ylim(-np.pi, np.pi)
    vm = max(1.0, max(float(np.abs(env.phase(t["states"])[:, 1]).max()) for t in trajectories))
    ax.set_zlim(-vm, vm)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("θ (rad)")
    ax.set_zlabel("θ̇ (rad/s)")
    ax.view_init(elev=24, azim=-62)
    ax.set_box_aspect((2.2, 1.0, 1.0), zoom=1.1)
    sm = plt.cm.ScalarMappable(norm=norm, cmap=cmap)
    cb = fig.colorbar(sm, cax=fig.add_axes((0.87, 0.22, 0.02, 0.56)))
    cb.set_label("energy (J), 0 = upright at rest")
    ax.legend(loc="upper left", fontsize=8)
    fig.suptitle(title, fontsize=11, y=0.96)
    return _save(fig, path)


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
    return _save(fig, path, dpi=130)


__all__ += ["plot_phase_comparison"]


# ---------------------------------------------------------------------------------- lander
def plot_lander_trajectories(env, trajectories: Sequence[dict], path: str | os.PathLike,
                             title: str = "Lunar lander: 2-D trajectories") -> Path:
    """The DKRC paper's lander figure: (x, y) of each game from its initial state to the pad.

    Parameters
    ----------
    env : EnvPreset
        The lander (``params["helipad_x_obs"]`` for the flags; states ``[x, y, θ, ẋ, ẏ, θ̇]``).
    trajectories : sequence of dict
        Each with ``states`` (T + 1, 6); the paper shows 10 games.
    path : path-like
        PNG file to write.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(7.5, 5.0))
    x1, x2 = env.params["helipad_x_obs"]
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.plot([x1, x2], [0.0, 0.0], color="k", lw=3, solid_capstyle="butt", label="pad")
    for xf in (x1, x2):
        ax.plot([xf, xf], [0.0, 0.12], color="goldenrod", lw=1.5)
    for i, traj in enumerate(trajectories):
        X = np.asarray(traj["states"])
        ax.plot(X[:, 0], X[:, 1], lw=1.2, color=plt.cm.tab10(i % 10))
        ax.plot(X[0, 0], X[0, 1], "o", color="red", ms=5, label="initial state" if i == 0 else None)
        ax.plot(X[-1, 0], X[-1, 1], "o", color="blue", ms=4, label="final state" if i == 0 else None)
    ax.set_xlim(-1.0, 1.0)
    ax.set_ylim(-0.1, max(1.6, max(float(np.max(t["states"][:, 1])) for t in trajectories) + 0.05))
    ax.set_xlabel("x (observation units; flags at ±0.2)")
    ax.set_ylabel("y (observation units; 0 = legs on the pad)")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path, dpi=130)


__all__ += ["plot_lander_trajectories"]
