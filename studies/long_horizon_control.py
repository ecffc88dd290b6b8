"""Closed loop with a long-horizon DKRC lift on Pendulum-v1: NonlinearMPC and LinearMPC against
the horizon and the terminal weight, on the same seeds.

Every row is ``koopctl.evaluate`` in the real gymnasium environment with the preset's Q, R and
torque bounds; the controllers keep their defaults except the horizon L (``--horizons``) and
the terminal weight (``--terminals``; NonlinearMPC only). One row per model, controller,
horizon, terminal and start: mean return, success rate, the per-step CPU time of the whole
episode loop (process CPU seconds over steps: what the computation costs on a shared machine)
and the median wall time of a controller call, solver failures. The oracle's returns at the
same horizon are not recomputed here (``studies/controller_benchmark.py`` has them).

    python studies/long_horizon_control.py --out docs/figures/dkrc_long    # the shipped models
    python studies/long_horizon_control.py --models models/pendulum_dkrc_bilinear_long \\
        --horizons 60 --terminals dare --controllers NonlinearMPC --seed-offset 100
    python studies/long_horizon_control.py --quick --out /tmp/long_smoke   # seconds

Writes ``closed_loop.csv`` and ``closed_loop.png`` (mean return against horizon per start) and
``run.json`` (arguments, versions, load average) into ``--out``.
"""
from __future__ import annotations

import os

# a shared machine: one BLAS thread (numpy's OpenBLAS thrashes when cores are busy); set before numpy
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import json
import sys
import time
from pathlib import Path

import pandas as pd

import koopctl as kc

ROOT = Path(__file__).resolve().parents[1]
CONTROLLERS = {"NonlinearMPC": kc.NonlinearMPC, "LinearMPC": kc.LinearMPC}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--models", type=Path, nargs="+",
                   default=[ROOT / "models" / "pendulum_dkrc_bilinear_long",
                            ROOT / "models" / "pendulum_dkrc_bilinear"],
                   help="model folders (default: the long-horizon and the default bilinear DKRC)")
    p.add_argument("--controllers", nargs="+", default=list(CONTROLLERS), choices=list(CONTROLLERS))
    p.add_argument("--horizons", type=int, nargs="+", default=[30, 60])
    p.add_argument("--terminals", nargs="+", default=["dare", "stage"], choices=["dare", "stage", "none"],
                   help="NonlinearMPC's terminal weights (LinearMPC keeps its default)")
    p.add_argument("--starts", nargs="+", default=["reset", "hanging"])
    p.add_argument("--episodes", type=int, default=50, help="reset seeds (default 50)")
    p.add_argument("--hanging", type=int, default=20, help="hanging seeds (default 20)")
    p.add_argument("--seed-offset", type=int, default=0, help="first seed of every start")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (env default 200)")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "long_horizon_control")
    p.add_argument("--quick", action="store_true", help="tiny settings, for the tests")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.quick:
        a.horizons, a.terminals, a.episodes, a.hanging, a.steps = [5], ["stage"], 1, 1, 10
        a.models = [ROOT / "models" / "pendulum_dkrc_bilinear"]
    return a


def main(argv=None) -> pd.DataFrame:
    a = parse_args(argv)
    env = kc.make_env("Pendulum-v1")
    seeds = {"reset": range(a.seed_offset, a.seed_offset + a.episodes),
             "hanging": range(a.seed_offset, a.seed_offset + a.hanging)}
    jobs = []
    for folder in a.models:
        for name in a.controllers:
            for L in a.horizons:
                for terminal in (a.terminals if name == "NonlinearMPC" else [None]):
                    jobs.append((Path(folder), name, L, terminal))
    rows = []
    progress = None
    if not a.no_progress:
        from tqdm.auto import tqdm

        progress = tqdm(total=len(jobs) * len(a.starts), desc="closed loop", unit="row")
    for folder, name, L, terminal in jobs:
        model = kc.load(folder)
        kw = {} if terminal is None else {"terminal": terminal}
        ctrl = CONTROLLERS[name](model, L, env.Q, env.R, env.bounds, **kw)
        for start in a.starts:
            cpu = time.process_time()
            wall = time.perf_counter()
            df = kc.evaluate(env, ctrl, seeds=seeds[start], start=start, steps=a.steps, progress=False)
            cpu = time.process_time() - cpu
            rows.append({
                "model": folder.name, "controller": name, "horizon": L,
                "terminal": terminal or "default", "start": start, "episodes": len(df),
                "first_seed": seeds[start][0], "mean_return": float(df["return"].mean()),
                "std_return": float(df["return"].std(ddof=0)), "success": float(df["success"].mean()),
                "cpu_ms_per_step": 1000 * cpu / max(int(df["steps"].sum()), 1),
                "median_solve_ms": float(df["median_solve_ms"].median()),
                "solver_failures": int(df["solver_failures"].sum()),
                "wall_s": round(time.perf_counter() - wall, 1)})
            if progress is not None:
                progress.update(1)
    if progress is not None:
        progress.close()
    out = pd.DataFrame(rows)
    a.out.mkdir(parents=True, exist_ok=True)
    out.to_csv(a.out / "closed_loop.csv", index=False)
    _figure(out, a.out / "closed_loop.png")
    (a.out / "run.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(a).items()}, "versions": kc.io.package_versions(),
         "loadavg": os.getloadavg()}, indent=2))
    with pd.option_context("display.width", 180, "display.float_format", "{:.4g}".format):
        print(out.to_string(index=False))
    print(f"wrote {a.out / 'closed_loop.csv'}")
    return out


def _figure(df, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    starts = list(dict.fromkeys(df["start"]))
    fig, axes = plt.subplots(1, len(starts), figsize=(5 * len(starts), 3.8), squeeze=False)
    for ax, start in zip(axes[0], starts):
        part = df[df["start"] == start]
        for key, g in part.groupby(["model", "controller", "terminal"], sort=False):
            g = g.sort_values("horizon")
            ax.plot(g["horizon"], g["mean_return"], marker="o", label=" · ".join(key))
        ax.set_title(f"start: {start}")
        ax.set_xlabel("horizon L (steps)")
        ax.set_ylabel("mean return")
        ax.grid(True, alpha=0.3)
    axes[0][-1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
