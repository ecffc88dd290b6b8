"""InvertedDoublePendulum-v5 through the generic preset, as a user without a preset of their own:
``state_indices`` (no cos θ, no constraint force), ``success="survived"``, the MuJoCo
``near_goal`` start, ``collect(amplitude=)`` and ``kc.learn``. Results: docs/results/new_systems.md.

    python studies/inverted_double_pendulum.py recipe [--data-seed 0]
        the guide's two stages: small random inputs from near_goal, DMD (goal_width 0.5) + LQR;
        that LQR plus noise collects; DMD / Poly2 x goal_width 0.5 / none x linear / bilinear x
        LQR / LinearMPC(30)
    python studies/inverted_double_pendulum.py learn [--seed 0] [--tuned | --amp | --polygw [--goal-width W]] [--full]
        kc.learn with start="near_goal" (--tuned: initial_amplitude 0.1 and a DMD goal_width 0.5
        model; --amp: initial_amplitude 0.1 only; --polygw: the default lift and form with
        goal_width --goal-width (0.5) + initial_amplitude 0.1; --full: all nine observation entries as the state)

Evaluation from reset on seeds 1000-1019 (set A) and 2000-2019 (set B); writes
``recipe_<idx|full>_<data seed>.csv`` or ``learn_<variant>_<seed>.csv`` (+ ``_history.csv``) and a
bar chart of steps alive (``<the CSV's name>.png``) into ``--out``.
"""
import argparse
import time
import warnings
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import pandas as pd

import koopctl as kc

OUT = Path(__file__).resolve().parents[1] / "docs" / "figures" / "inverted_double_pendulum"
SEEDS = {"A": list(range(1000, 1020)), "B": list(range(2000, 2020))}
KEEP = [0, 1, 2, 5, 6, 7]   # x, sin θ1, sin θ2, ẋ, θ̇1, θ̇2 (dropped: cos θ1, cos θ2, constraint force)


def make(full=False):
    if full:
        return kc.make_env("InvertedDoublePendulum-v5", goal=[0, 0, 0, 1, 1, 0, 0, 0, 0],
                           Q=np.eye(9), R=np.eye(1), success="survived")
    return kc.make_env("InvertedDoublePendulum-v5", state_indices=KEEP, goal=np.zeros(6),
                       Q=np.eye(6), R=np.eye(1), success="survived")


def score(env, ctrl, label, rows):
    for set_name, seeds in SEEDS.items():
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            t0 = time.perf_counter()
            df = kc.evaluate(env, ctrl, seeds=seeds, progress=False)
        msgs = sorted({type(x.message).__name__ for x in w})
        rows.append({"case": label, "set": set_name, "mean_steps": df["steps"].mean(),
                     "min_steps": int(df["steps"].min()),
                     "success": df["success"].astype(float).mean(),
                     "failure_rate": float(df["failure_rate"].mean()),
                     "eval_s": round(time.perf_counter() - t0, 1), "warnings": ",".join(msgs)})
        print(rows[-1], flush=True)


def write(rows, path: Path) -> None:
    """The CSV and a bar chart of mean steps alive per case and seed set."""
    path.parent.mkdir(parents=True, exist_ok=True)
    df = pd.DataFrame(rows)
    df.to_csv(path, index=False)
    ok = df.dropna(subset=["mean_steps"]) if "mean_steps" in df else df.iloc[:0]
    if len(ok):
        tab = ok.pivot_table(index="case", columns="set", values="mean_steps", sort=False)
        tab = tab.rename(columns={"A": "seeds 1000–1019", "B": "seeds 2000–2019"}).iloc[::-1]
        ax = tab.plot.barh(figsize=(11, 0.35 * len(tab) + 1.6), width=0.8)
        ax.set_xscale("log")
        ax.set_xlim(1, 2000)
        ax.axvline(1000, color="k", lw=0.8, ls="--")
        ax.set_xlabel("mean steps alive from reset (1000: the episode's end, held)")
        ax.set_ylabel("")
        ax.set_title(f"InvertedDoublePendulum-v5 through the generic preset: {path.stem}")
        ax.legend(loc="lower right")
        plt.tight_layout()
        plt.savefig(path.with_suffix(".png"), dpi=110)
        plt.close("all")
    print("wrote", path)


def recipe(args):
    env = make(args.full)
    rows = []
    t0 = time.time()
    n = 600 if args.quick else 4000
    first = kc.collect(env, transitions=n, steps=50, start="near_goal", seed=args.data_seed,
                       amplitude=0.1, ou_sigma=0.02)
    print("first data: mean episode length", round(first.meta["mean_episode_length"], 1), flush=True)
    lqr0 = kc.LQR(kc.KoopmanModel(kc.Identity(), goal_width=0.5).fit(first, goal=env.goal),
                  env.Q, env.R, env.bounds)
    score(env, lqr0, "LQR on DMD(goal_width 0.5) of small random near_goal data", rows)
    data = kc.collect(env, transitions=n, steps=200, start="near_goal", seed=args.data_seed + 1,
                      policy=lqr0, ou_sigma=0.1)
    print("second data: mean episode length", round(data.meta["mean_episode_length"], 1), flush=True)
    lifts = (("DMD", kc.Identity), ("Poly2", lambda: kc.Polynomial(2)))
    for lift_name, lift in lifts[:1] if args.quick else lifts:
        for gw in (0.5,) if args.quick else (0.5, None):
            for form in ("linear", "bilinear"):
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    model = kc.KoopmanModel(lift(), form=form, goal_width=gw).fit(data, goal=env.goal)
                for cname in ("LQR", "LinearMPC"):
                    label = f"{lift_name} gw={gw} {form} {cname}"
                    try:
                        with warnings.catch_warnings():
                            warnings.simplefilter("ignore")
                            ctrl = (kc.LQR(model, env.Q, env.R, env.bounds) if cname == "LQR" else
                                    kc.LinearMPC(model, 30, env.Q, env.R, env.bounds))
                    except Exception as exc:  # noqa: BLE001 - reported
                        rows.append({"case": label, "set": "-",
                                     "warnings": f"build failed: {type(exc).__name__}: {exc}"[:200]})
                        print(rows[-1], flush=True)
                        continue
                    score(env, ctrl, label, rows)
    print(f"total {time.time() - t0:.0f} s")
    tag = "full" if args.full else "idx"
    write(rows, args.out / f"recipe_{tag}_{args.data_seed}.csv")


def learn(args):
    env = make(args.full)
    rows = []
    t0 = time.time()
    kw = {}
    if args.tuned:
        kw = dict(model=kc.KoopmanModel(kc.Identity(), goal_width=0.5), initial_amplitude=0.1)
    elif args.amp:
        kw = dict(initial_amplitude=0.1)
    elif args.polygw:
        kw = dict(model=kc.KoopmanModel(kc.Polynomial(2), form="bilinear", goal_width=args.goal_width),
                  initial_amplitude=0.1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kc.TerminalWeightWarning)
        res = kc.learn(env, start="near_goal", seed=args.seed, evaluation={}, progress=False, **kw)
    h = res.history
    print(h[["iteration", "env_samples", "val_score", "val_success", "val_failure_rate",
             "controller", "build_errors", "wall_s"]].to_string(), flush=True)
    print("best", res.best_iteration, res.stop_reason, f"{time.time() - t0:.0f} s", flush=True)
    for n in res.warnings:
        print("WARN", n[:400])
    name = ("tuned" if args.tuned else "amp0.1" if args.amp else
            f"poly2-bilinear-gw{args.goal_width:g}+amp0.1" if args.polygw else "defaults")
    label = (f"learn {name} seed {args.seed} (it {res.best_iteration},"
             f" {h['controller'].iloc[res.best_iteration]}, {int(h['env_samples'].iloc[res.best_iteration])} samples)")
    score(env, res.controller, label, rows)
    polygw = "polygw" + ("" if args.goal_width == 0.5 else f"_w{args.goal_width:g}")
    tag = ("tuned" if args.tuned else "amp" if args.amp else polygw if args.polygw else "default") + ("_full" if args.full else "")
    write(rows, args.out / f"learn_{tag}_{args.seed}.csv")
    h.to_csv(args.out / f"learn_{tag}_{args.seed}_history.csv", index=False)


if __name__ == "__main__":
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("mode", choices=["recipe", "learn"])
    p.add_argument("--data-seed", type=int, default=0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--tuned", action="store_true", help="DMD goal_width 0.5 model, initial_amplitude 0.1")
    p.add_argument("--amp", action="store_true", help="defaults + initial_amplitude 0.1")
    p.add_argument("--polygw", action="store_true",
                   help="the default lift and form with goal_width --goal-width, + initial_amplitude 0.1")
    p.add_argument("--goal-width", type=float, default=0.5, help="--polygw's goal_width (default 0.5)")
    p.add_argument("--full", action="store_true", help="the whole 9-entry observation as the state")
    p.add_argument("--out", type=Path, default=OUT, help="folder for the CSVs and figures")
    p.add_argument("--quick", action="store_true",
                   help="recipe only: 600 transitions a stage, DMD with goal_width 0.5, two seeds a set")
    a = p.parse_args()
    if a.quick:
        SEEDS.update(A=SEEDS["A"][:2], B=SEEDS["B"][:2])
    recipe(a) if a.mode == "recipe" else learn(a)
