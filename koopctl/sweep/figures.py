"""Reading a sweep's results back and drawing its figures."""
from __future__ import annotations

import json
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from .common import _OLD_FORM


def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v)) or v == ""


def _label(s: dict) -> str:
    """``dictionary(n_lift) form/controller L=horizon`` of a summary row (``true`` for the
    oracle's model; the form only when it is not linear)."""
    d = "true" if _missing(s.get("dictionary")) else s["dictionary"]
    h = s.get("horizon")
    n = s.get("n_lift")
    f = s.get("form")
    lift = "" if _missing(n) or d in ("true", "dmd") else f"({int(n)})"
    form = "" if _missing(f) or f == _OLD_FORM else f" {f}"
    return f"{d}{lift}{form}/{s['controller']}" + ("" if _missing(h) else f" L={int(h)}")


def load_results(out: str | os.PathLike) -> dict[str, Any]:
    """Read a sweep folder: ``{"summary": DataFrame, "episodes": DataFrame, "meta": dict}``."""
    import pandas as pd

    out = Path(out)
    meta_path = out / "sweep.json"
    return {
        "summary": pd.read_csv(out / "summary.csv"),
        "episodes": pd.read_csv(out / "episodes.csv"),
        "meta": json.loads(meta_path.read_text()) if meta_path.exists() else {},
    }


def load_trajectories(out: str | os.PathLike, config_id: str) -> list[dict[str, np.ndarray]]:
    """The saved episodes of one configuration: a list of ``{"states", "inputs"}``."""
    path = Path(out) / "trajectories" / f"{config_id}.npz"
    with np.load(path) as f:
        n = sum(1 for k in f.files if k.startswith("states_"))
        return [{"states": f[f"states_{i}"], "inputs": f[f"inputs_{i}"]} for i in range(n)]


def make_figures(out: str | os.PathLike, env_id: str = "Pendulum-v1") -> list[Path]:
    """Write the sweep's figures into ``out``.

    - ``heatmap_return_<start>.png``: mean return, dictionary and form × horizon, one panel
      per controller (:func:`koopctl.plots.plot_return_heatmap`; rows "edmd-rbf (N=24)" for
      the linear form, "edmd-rbf bilinear (N=24)"), one file per start.
    - ``phase_portrait.png`` and ``trajectories_3d.png``: the episodes (the first 10 in 3-D)
      of the Koopman configuration with the highest mean return from the ``hanging`` start
      (else the first start), and ``phase_portrait_dkrc.png``, ``trajectories_3d_dkrc.png``
      for the best DKRC configuration when that is another one (the paper's figures are of
      DKRC) (:func:`koopctl.plots.plot_phase_portrait`,
      :func:`koopctl.plots.plot_trajectories_3d`).
    - ``phase_comparison.png``: that best Koopman configuration beside the best oracle one,
      over the same level lines (:func:`koopctl.plots.plot_phase_comparison`), when the sweep
      has an oracle row.
    """
    from .. import plots
    from ..envs import make_env

    out = Path(out)
    summary = load_results(out)["summary"]
    written = []
    for start, part in summary.groupby("start", sort=False):
        n = int(part["episodes"].iloc[0])
        written.append(plots.plot_return_heatmap(
            part, out / f"heatmap_return_{start}.png",
            title=f"Mean return over {n} episode{'s' * (n != 1)} per configuration, start '{start}'"))
    summary = summary[summary["status"] == "ok"]
    if not len(summary):
        return written
    env = make_env(env_id)
    try:
        if env.kind != "pendulum":
            return written
        starts = list(summary["start"].unique())
        start = "hanging" if "hanging" in starts else starts[0]
        part = summary[summary["start"] == start]
        koopman = part[part["dictionary"].notna()]
        picks = [("", koopman if len(koopman) else part)]
        dkrc = part[part["dictionary"] == "dkrc"]
        if len(dkrc):
            picks.append(("_dkrc", dkrc))
        oracle = part[part["dictionary"].isna()]
        if len(koopman) and len(oracle):
            panels = {}
            for pick in (koopman, oracle):
                best = pick.loc[pick["mean_return"].idxmax()]
                panels[f"{_label(best.to_dict())}: mean return {best['mean_return']:.0f}, "
                       f"success {100 * best['success_rate']:.0f} %"] = load_trajectories(
                           out, best["config_id"])
            written.append(plots.plot_phase_comparison(
                env, panels, out / "phase_comparison.png",
                title=f"The best Koopman configuration and the oracle, start '{start}'"))
        chosen = set()
        for suffix, pick in picks:
            best = pick.loc[pick["mean_return"].idxmax()]
            if best["config_id"] in chosen:
                continue
            chosen.add(best["config_id"])
            trajs = load_trajectories(out, best["config_id"])
            label = _label(best.to_dict())
            n = len(trajs)
            written.append(plots.plot_phase_portrait(
                env, trajs, out / f"phase_portrait{suffix}.png",
                title=f"{label}, start '{start}': {n} episode{'s' * (n != 1)} "
                      f"(mean return {best['mean_return']:.0f})"))
            k = min(10, n)
            written.append(plots.plot_trajectories_3d(
                env, trajs[:10], out / f"trajectories_3d{suffix}.png",
                title=f"{label}, start '{start}': {k} game{'s' * (k != 1)}, coloured by energy"))
    finally:
        env.close()
    return written
