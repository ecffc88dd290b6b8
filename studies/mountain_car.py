"""MountainCarContinuous-v0 through koopctl's generic path: the issue's example, measured.

    python studies/mountain_car.py                  # 10 seeds (1000-1009), writes CSV
    python studies/mountain_car.py --quick          # seconds

``kc.make_env("MountainCarContinuous-v0", goal=[0.45, 0], Q=diag(10, 1), R=[[0.1]])`` (no
preset: state = observation [position, velocity], input = force in [-1, 1], dt unknown), then
``kc.collect`` (40 games × 200 steps, seed 0), ``kc.KoopmanModel(kc.RBF(n_centers=40,
random_state=0)).fit(train, goal=env.goal)`` and LQR (its default gain and ``gain="lifted"``),
LinearMPC(30), NonlinearMPC(30), each
through ``kc.evaluate`` for the env's 999 steps. Reaching the flag (position ≥ 0.45) ends the
episode with +100. Writes ``<out>/summary.csv``, ``<out>/episodes.csv`` and
``<out>/position.png`` (the car's position over time, first seed, each controller).
"""
from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import pandas as pd

import koopctl as kc


def main(argv=None) -> pd.DataFrame:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=10, help="evaluation games, seeds 1000.. (10)")
    p.add_argument("--out", type=Path, default=Path("results/mountain_car"))
    p.add_argument("--horizon", type=int, default=30, help="horizon of the MPCs (30)")
    p.add_argument("--form", default="linear", choices=sorted(kc.FORM_REGISTRY),
                   help="model form (linear)")
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    episodes, steps, centers, horizon, ev_steps = 40, 200, 40, a.horizon, None
    if a.quick:
        episodes, steps, centers, horizon, ev_steps, a.seeds = 4, 60, 10, 5, 30, 1
    a.out.mkdir(parents=True, exist_ok=True)
    env = kc.make_env("MountainCarContinuous-v0", goal=np.array([0.45, 0.0]),
                      Q=np.diag([10.0, 1.0]), R=np.array([[0.1]]))
    train = kc.collect(env, episodes=episodes, steps=steps, seed=0)
    model = kc.KoopmanModel(kc.RBF(n_centers=centers, random_state=0), form=a.form).fit(
        train, goal=env.goal)
    print(f"{train}; model N = {model.n_lift_}, u0 = {np.round(model.u0_, 4).tolist()}, dt = {model.dt_}")
    ctrls = {"LQR": kc.LQR(model, env.Q, env.R, env.bounds),
             'LQR(gain="lifted")': kc.LQR(model, env.Q, env.R, env.bounds, gain="lifted"),
             f"LinearMPC({horizon})": kc.LinearMPC(model, horizon, env.Q, env.R, env.bounds),
             f"NonlinearMPC({horizon})": kc.NonlinearMPC(model, horizon, env.Q, env.R,
                                                         env.bounds)}
    seeds = list(range(1000, 1000 + a.seeds))
    rows, eps, paths = [], [], {}
    zero, ztraj = kc.evaluate(env, lambda x: [0.0], seeds=seeds, steps=ev_steps, progress=False,
                              return_trajectories=True)
    for name, ctrl in [("zero force", None), *ctrls.items()]:
        t0 = time.perf_counter()
        df, traj = (zero, ztraj) if ctrl is None else kc.evaluate(
            env, ctrl, seeds=seeds, steps=ev_steps, progress=False, return_trajectories=True)
        paths[name] = np.asarray(traj[0]["states"])[:, 0]
        df.insert(0, "controller", name)
        eps.append(df)
        rows.append({"controller": name, "form": a.form, "episodes": len(df),
                     "mean_return": df["return"].mean(),
                     "std_return": df["return"].std(),
                     "flag_pct": 100 * df["terminated"].mean(),
                     "mean_steps": df["steps"].mean(),
                     "max_position": df["final_x0"].max(),
                     "median_solve_ms": float(df["median_solve_ms"].median()),
                     "solver_failures": int(df["solver_failures"].sum()),
                     "wall_s": round(time.perf_counter() - t0, 1)})
        print(rows[-1], flush=True)
    summary = pd.DataFrame(rows)
    summary.to_csv(a.out / "summary.csv", index=False)
    pd.concat(eps, ignore_index=True).to_csv(a.out / "episodes.csv", index=False)
    _plot_positions(paths, seeds[0], a.out / "position.png")
    print(summary.round(2).to_string(index=False))
    env.close()
    return summary


def _plot_positions(paths: dict, seed: int, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for name, x in paths.items():
        ax.plot(x, label=name)
    ax.axhline(0.45, color="k", ls="--", lw=0.8, label="flag (0.45)")
    ax.set(xlabel="step", ylabel="position", title=f"MountainCarContinuous-v0, seed {seed}")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
