"""A new system through the public API: which data, and which model x form x controller holds it.

    python studies/new_system.py                                # InvertedPendulum-v5, 20 seeds
    python studies/new_system.py --env Pendulum-v1 --start near_upright
    python studies/new_system.py --quick                        # seconds, for the tests
    python studies/new_system.py --env MountainCarContinuous-v0 \
        --env-kwargs '{"goal": [0.45, 0], "Q": [10, 1], "R": [0.1]}'   # no preset: the generic one
    python studies/new_system.py --env InvertedDoublePendulum-v5 --amplitude 0.1 --goal-width 0.5 \
        --env-kwargs '{"state_indices": [0, 1, 2, 5, 6, 7], "goal": [0, 0, 0, 0, 0, 0],
                       "Q": [1, 1, 1, 1, 1, 1], "R": [1], "success": "survived"}'

What a user with a preset (``kc.make_env(env_id)``, their own registered one included) does
first, measured on any env id whose preset has default weights, or on any Box env through the
generic preset with ``--env-kwargs`` (the JSON of :func:`koopctl.make_env`'s keywords: ``goal``,
``Q``, ``R``, ``state_indices``, ``success``, ...):

1. **Data options** (``exploration.csv``), each a transition budget of ``--budget`` with
   ``kc.collect(..., transitions=...)``, episodes of at most ``--steps`` steps:
   ``random`` (random actor + OU noise from ``reset``), ``near_goal`` (the same from the
   preset's ``"near_goal"`` start, where it has one), ``controller`` (an LQR on a DMD model
   of the ``near_goal`` data, or of the ``random`` data where there is no near-goal start, plus
   OU noise of ``--controller-sigma`` half-widths), and ``near_goal+controller`` (both
   together). ``recommended`` is the ``controller`` data: on InvertedPendulum-v5 the EDMD
   lifts fitted on it hold the pole where the same lifts fitted on ``near_goal+controller``
   do not (the random episodes' few steps after each reset are fast falls that dominate the
   fit; see the CSVs of ``--data``). Recorded: transitions, episodes, mean episode length,
   terminated episodes, the state's spread.
2. **The grid** (``episodes.csv``, ``summary.csv``, ``summary.png``): DMD (``Identity``),
   EDMD-poly (``Polynomial()``) and EDMD-RBF (``RBF()``), every class with its defaults, in
   each form of ``--forms``, fitted on the data ``--data`` (default ``recommended``), times
   ``LQR``, ``LinearMPC`` and ``NonlinearMPC`` at horizon ``--horizon`` with their defaults and the preset's Q, R and
   bounds, evaluated by ``kc.evaluate`` on ``--seeds`` from ``--start``. A controller that
   does not build, or raises while running, is a row with its error (``error``); ``success``
   is the preset's success test (the fraction of seeds; for a preset without one the mean
   return is what to read), ``solver_failure_rate`` the fraction of steps whose solve failed.

Writes into ``--out``: ``exploration.csv``, ``episodes.csv``, ``summary.csv``, ``summary.png``
and ``run.json`` (arguments, versions).
"""
from __future__ import annotations

import argparse
import json
import os
import time
import traceback
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import koopctl as kc  # noqa: E402

MODELS = {"DMD": lambda: kc.Identity(), "EDMD-poly": lambda: kc.Polynomial(),
          "EDMD-RBF": lambda: kc.RBF()}
CONTROLLERS = ("LQR", "LinearMPC", "NonlinearMPC")


def _seeds(text: str) -> list[int]:
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="InvertedPendulum-v5", help="gymnasium id with a preset")
    p.add_argument("--env-kwargs", type=json.loads, default={},
                   help="JSON object of make_env keywords (goal, Q, R, ... for the generic preset)")
    p.add_argument("--out", default="results/new_system")
    p.add_argument("--budget", type=int, default=4000, help="transitions per data option")
    p.add_argument("--steps", type=int, default=200, help="steps per collected episode at most")
    p.add_argument("--amplitude", type=float, default=1.0,
                   help="the random data's reach, a fraction of the input bounds (kc.collect)")
    p.add_argument("--goal-width", type=float, default=None,
                   help="goal weighting of every fit (KoopmanModel(goal_width=)); default none")
    p.add_argument("--controller-sigma", type=float, default=0.1,
                   help="OU noise of the controller data, in half-widths of the bounds")
    p.add_argument("--data", default="recommended",
                   choices=["recommended", "random", "near_goal", "controller",
                            "near_goal+controller"])
    p.add_argument("--forms", default="linear,bilinear")
    p.add_argument("--models", default=",".join(MODELS))
    p.add_argument("--controllers", default=",".join(CONTROLLERS))
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--seeds", default="1000-1019", help="evaluation seeds: a-b or a,b,c")
    p.add_argument("--start", default="reset", help="evaluation start (one of the preset's)")
    p.add_argument("--eval-steps", type=int, default=None, help="default: the env's time limit")
    p.add_argument("--seed", type=int, default=0, help="data seed")
    p.add_argument("--quick", action="store_true", help="tiny settings (seconds)")
    a = p.parse_args(argv)
    if a.quick:
        a.budget, a.steps, a.horizon, a.seeds, a.eval_steps = 300, 50, 5, "1000", 30
        a.models, a.forms = "DMD", "linear"
    return a


def _describe(name: str, data: kc.Dataset) -> dict:
    X = np.concatenate(data.states)
    row = {"data": name, "transitions": data.n_transitions, "episodes": data.n_trajectories,
           "mean_episode_length": data.n_transitions / data.n_trajectories}
    if "+" not in name:  # a concatenation keeps the first part's meta
        row.update({"terminated_episodes": data.meta["terminated_episodes"],
                    "start": data.meta["start"], "policy": data.meta["policy"],
                    "short_episodes_warning": data.meta["short_episodes"] is not None})
    row.update({f"std_{n}": float(s) for n, s in zip(data.meta["state_names"], X.std(0))})
    return row


def collect_options(env, a) -> dict[str, kc.Dataset]:
    """The three data options of the module notes, each a budget of ``a.budget`` transitions."""
    near = "near_goal" in env.starts
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", kc.envs.ShortEpisodesWarning)  # recorded in the CSV
        out = {"random": kc.collect(env, transitions=a.budget, steps=a.steps, seed=a.seed,
                                    amplitude=a.amplitude)}
        if near:
            out["near_goal"] = kc.collect(env, transitions=a.budget, steps=a.steps, seed=a.seed,
                                          start="near_goal", amplitude=a.amplitude)
        first = out["near_goal" if near else "random"]
        dmd = kc.KoopmanModel(kc.Identity(), goal_width=a.goal_width).fit(first, goal=env.goal)
        lqr = kc.LQR(dmd, env.Q, env.R, env.bounds)
        out["controller"] = kc.collect(env, transitions=a.budget, steps=a.steps, seed=a.seed + 1,
                                       start="near_goal" if near else "reset", policy=lqr,
                                       ou_sigma=a.controller_sigma)
    out["near_goal+controller"] = kc.Dataset.concatenate([first, out["controller"]])
    out["recommended"] = out["controller"]
    return out


def _build(name: str, model, env, horizon: int):
    if name == "LQR":
        return kc.LQR(model, env.Q, env.R, env.bounds)
    if name == "LinearMPC":
        return kc.LinearMPC(model, horizon, env.Q, env.R, env.bounds)
    return kc.NonlinearMPC(model, horizon, env.Q, env.R, env.bounds)


def run_grid(env, data: kc.Dataset, a):
    from tqdm.auto import tqdm

    seeds = _seeds(a.seeds)
    combos = [(m, f, c) for m in a.models.split(",") for f in a.forms.split(",")
              for c in a.controllers.split(",")]
    rows, summary, models = [], [], {}
    for mname, form, cname in tqdm(combos, desc="grid"):
        key = (mname, form)
        base = {"model": mname, "form": form, "controller": cname}
        try:
            if key not in models:
                models[key] = kc.KoopmanModel(MODELS[mname](), form=form,
                                                goal_width=a.goal_width).fit(data, goal=env.goal)
            model = models[key]
            t0 = time.perf_counter()
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                ctrl = _build(cname, model, env, a.horizon)
                df = kc.evaluate(env, ctrl, seeds=seeds, start=a.start, steps=a.eval_steps,
                                 progress=False)
            wall = time.perf_counter() - t0
            error = ""
            warned = "; ".join(sorted({f"{w.category.__name__}: {str(w.message)[:160]}"
                                       for w in caught}))
        except Exception as exc:  # a row with the error: that is the finding
            error = f"{type(exc).__name__}: {str(exc)[:300]}"
            traceback.print_exc()
            summary.append({**base, "n_lift": getattr(models.get(key), "n_lift_", None),
                            "error": error, "success": np.nan, "episodes": 0})
            continue
        for r in df.to_dict("records"):
            rows.append({**base, **r})
        steps = df["steps"].to_numpy()
        succ = df["success"]
        summary.append({
            **base, "n_lift": model.n_lift_, "error": "", "episodes": len(df),
            "success": float(succ.astype(float).mean()) if succ.notna().all() else np.nan,
            "mean_steps": float(steps.mean()), "min_steps": int(steps.min()),
            "mean_return": float(df["return"].mean()),
            "solver_failure_rate": float(df["solver_failures"].sum() / max(steps.sum(), 1)),
            "failure_statuses": ";".join(s for s in df["failure_statuses"].unique() if s),
            "median_solve_ms": float(df["median_solve_ms"].median()),
            "wall_s": wall, "warnings": warned,
        })
    return pd.DataFrame(rows), pd.DataFrame(summary)


def plot(summary: pd.DataFrame, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    labels = [f"{m} {f}" for m, f in dict.fromkeys(zip(summary["model"], summary["form"]))]
    ctrls = list(dict.fromkeys(summary["controller"]))
    M = np.full((len(labels), len(ctrls)), np.nan)
    failed = np.zeros_like(M, dtype=bool)
    for r in summary.itertuples():
        i, j = labels.index(f"{r.model} {r.form}"), ctrls.index(r.controller)
        M[i, j], failed[i, j] = r.success, bool(r.error)
    fig, ax = plt.subplots(figsize=(1.8 * len(ctrls) + 2.5, 0.5 * len(labels) + 1.5))
    ax.imshow(np.nan_to_num(M, nan=-0.2), vmin=-0.2, vmax=1.0, cmap="RdYlGn", aspect="auto")
    for i in range(len(labels)):
        for j in range(len(ctrls)):
            text = "error" if failed[i, j] else "no test" if np.isnan(M[i, j]) else \
                f"{100 * M[i, j]:.0f} %"
            ax.text(j, i, text,
                    ha="center", va="center", fontsize=9)
    ax.set_xticks(range(len(ctrls)), ctrls)
    ax.set_yticks(range(len(labels)), labels)
    ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv=None) -> None:
    a = parse(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    env = kc.make_env(a.env, **a.env_kwargs)
    t0 = time.time()
    options = collect_options(env, a)
    pd.DataFrame([_describe(k, d) for k, d in options.items()]).to_csv(
        out / "exploration.csv", index=False)
    if a.data not in options:
        raise SystemExit(f"{a.env}: data option {a.data!r} is not available "
                         f"(have {sorted(options)})")
    episodes, summary = run_grid(env, options[a.data], a)
    episodes.to_csv(out / "episodes.csv", index=False)
    summary.to_csv(out / "summary.csv", index=False)
    plot(summary, out / "summary.png",
         f"{a.env}: success over seeds {a.seeds} ({a.data} data, {options[a.data].n_transitions} "
         f"transitions, L = {a.horizon})")
    run = {"args": vars(a), "env": env.to_dict(), "versions": kc.io.package_versions(),
           "commit": kc.io.source_commit(), "wall_s": time.time() - t0}
    (out / "run.json").write_text(json.dumps(run, indent=2))
    print(summary.to_string(index=False))


if __name__ == "__main__":
    main()
