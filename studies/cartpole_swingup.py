"""CartPoleSwingUp-v0: learned Koopman controllers beside the true-model MPC, same horizon and cost.

    python studies/cartpole_swingup.py                    # seeds 0-49
    python studies/cartpole_swingup.py --seed-offset 1000 # the second seed set, 1000-1049
    python studies/cartpole_swingup.py --quick            # seconds (smoke test)

Everything through the public API: ``kc.make_env("CartPoleSwingUp-v0")`` (the preset's Q, R,
bounds, 300 steps), training data by ``kc.collect`` (``--data``: random actor + OU noise from the
hanging reset, plus as many transitions from the preset's ``"near_goal"`` start, each
``--transitions`` long), DMD / EDMD (polynomial, RBF) / DKRC lifts in the linear and bilinear
forms, each under ``kc.LinearMPC`` and ``kc.NonlinearMPC`` (RTI), all fitted once on that data,
and ``kc.learn`` (the recipe that swings up: the current controller plus OU noise, σ = 0.1, in
closed loop; ``KoopmanModel(Polynomial(3), form="bilinear", goal_width=1.0)``, the fit
weighted towards the goal, under ``NonlinearMPC(prediction="relift")``; 60 random episodes
then 4 iterations of 10 controller episodes of 100 steps, ``fill=False``: exactly these episodes,
however early the cart leaves the track; its history in
``cartpole_swingup_learn_history.csv``); beside them ``kc.TrueModelMPC``, the
same formulation with the env's own equations (``env.true_dynamics()``). Every controller has
horizon ``--horizon``, the preset's Q and R and the terminal term ``--terminal``, so a row differs
from the true-model row only in the model.

Writes into ``--out`` (default ``results/cartpole_swingup``; the measured runs are kept in
``docs/figures/cartpole_swingup/``): ``cartpole_swingup.csv`` (one row per
configuration: success rate, mean and std of the return, its ratio to the true-model MPC's,
solver failures, solve times, samples, fit time), ``cartpole_swingup_episodes.csv`` (one row per
episode) and ``cartpole_swingup.png`` (cos θ and x against time for the first episodes of the
true-model MPC and of the best learned configuration). Seeds: evaluation resets
``seed_offset + 0 .. seed_offset + seeds - 1``; data and learner seeds are fixed (data seeds 0
and 1, learner seed 0, learner validation seeds 10000-10004, which choose its returned iteration); their env seeds are 32-bit
``SeedSequence`` draws, and the study warns if one of them is an evaluation seed.
"""
from __future__ import annotations

import argparse
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd

import koopctl as kc

ROOT = Path(__file__).resolve().parent.parent
ENV_ID = "CartPoleSwingUp-v0"


def _args(argv):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--seeds", type=int, default=50, help="evaluation episodes (50)")
    p.add_argument("--seed-offset", type=int, default=0,
                   help="first evaluation seed (0; 1000 for the second set)")
    p.add_argument("--horizon", type=int, default=10, help="horizon of every MPC (10 = 1 s)")
    p.add_argument("--terminal", default="stage", choices=["stage", "none", "dare"],
                   help="terminal term of every MPC (stage)")
    p.add_argument("--transitions", type=int, default=3000,
                   help="transitions per data source (3000 from hanging + 3000 near the goal)")
    p.add_argument("--models", nargs="+",
                   default=["dmd", "edmd-poly2", "edmd-rbf", "dkrc"],
                   choices=["dmd", "edmd-poly2", "edmd-poly3", "edmd-rbf", "dkrc"])
    p.add_argument("--forms", nargs="+", default=["linear", "bilinear"],
                   choices=["linear", "bilinear"])
    p.add_argument("--controllers", nargs="+", default=["LinearMPC", "NonlinearMPC"],
                   choices=["LinearMPC", "NonlinearMPC"])
    p.add_argument("--dkrc-time", type=float, default=120.0, help="DKRC time limit, s (120)")
    p.add_argument("--no-learn", action="store_true", help="skip the kc.learn row")
    p.add_argument("--learn-iterations", type=int, default=4)
    p.add_argument("--learn-seed", type=int, default=0)
    p.add_argument("--learn-goal-width", type=float, default=1.0,
                   help="goal_width of the learner's model (1.0; see KoopmanModel)")
    p.add_argument("--figure-episodes", type=int, default=3)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "cartpole_swingup")
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.transitions, a.horizon = 2, 150, 5
        a.models, a.dkrc_time, a.learn_iterations, a.figure_episodes = ["dmd", "edmd-poly2"], 5.0, 1, 1
    return a


def _lift(name: str, quick: bool):
    if name == "dmd":
        return kc.Identity()
    if name == "edmd-poly2":
        return kc.Polynomial(2)
    if name == "edmd-poly3":
        return kc.Polynomial(3)
    if name == "edmd-rbf":
        return kc.RBF(n_centers=10 if quick else 50, random_state=0)
    raise ValueError(name)


def _fit(name, form, train, val, env, a):
    if name == "dkrc":
        tr = kc.DKRC(n_lift=8 if a.quick else 24, hidden=(16,) if a.quick else (64, 64),
                     epochs=2 if a.quick else 40, time_limit=a.dkrc_time, form=form,
                     random_state=0, progress=False)
        return tr.fit(train, val, goal=env.goal)
    return kc.KoopmanModel(_lift(name, a.quick), form=form).fit(train, goal=env.goal)


def _controller(kind, model, env, a):
    kw = dict(terminal=a.terminal)
    if kind == "LinearMPC":
        return kc.LinearMPC(model, a.horizon, env.Q, env.R, env.bounds, **kw)
    return kc.NonlinearMPC(model, a.horizon, env.Q, env.R, env.bounds, **kw)


def _row(label, df, t_eval, **extra):
    return {"configuration": label, **extra, "episodes": len(df),
            "success_rate": float(df["success"].mean()),
            "mean_return": float(df["return"].mean()), "std_return": float(df["return"].std()),
            "mean_steps": float(df["steps"].mean()),
            "solver_failures": int(df["solver_failures"].sum()),
            "median_solve_ms": float(df["median_solve_ms"].median()),
            "max_solve_ms": float(df["max_solve_ms"].max()), "eval_s": round(t_eval, 1)}


def main(argv=None) -> pd.DataFrame:
    a = _args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    from tqdm.auto import tqdm

    env = kc.make_env(ENV_ID)
    seeds = list(range(a.seed_offset, a.seed_offset + a.seeds))
    steps = 40 if a.quick else None
    base = dict(horizon=a.horizon, terminal=a.terminal, seed_offset=a.seed_offset)
    rows, episodes, trajs = [], [], {}

    def evaluate(label, ctrl, **extra):
        t0 = time.perf_counter()
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            df, tr = kc.evaluate(env, ctrl, seeds=seeds, steps=steps, progress=False,
                                 return_trajectories=True)
        rows.append(_row(label, df, time.perf_counter() - t0, **base, **extra))
        df.insert(0, "configuration", label)
        episodes.append(df)
        trajs[label] = tr[: a.figure_episodes]
        return rows[-1]

    # data: the random actor + OU from the hanging reset, and the same from near the goal
    hanging = kc.collect(env, transitions=a.transitions, steps=100, seed=0)
    near = kc.collect(env, transitions=a.transitions, steps=100, seed=1, start="near_goal")
    train = kc.Dataset.concatenate([hanging, near])
    n_train = train.n_transitions
    overlap = set(hanging.meta["env_seeds"]) & set(seeds)
    if overlap:
        warnings.warn(f"training seeds {sorted(overlap)} are evaluation seeds")
    val = kc.collect(env, transitions=max(100, a.transitions // 5), steps=100, seed=2)

    jobs = [("true", None, None)] + [(m, f, c) for m in a.models for f in a.forms
                                     for c in a.controllers]
    if not a.no_learn:
        jobs.append(("learn", None, None))
    bar = tqdm(jobs, desc="cart-pole configurations")
    models = {}
    for name, form, kind in bar:
        bar.set_postfix_str(f"{name} {form or ''} {kind or ''}")
        if name == "true":
            evaluate("TrueModelMPC", kc.TrueModelMPC(env, horizon=a.horizon, terminal=a.terminal),
                     model="true model", form="", controller="TrueModelMPC", env_samples=0,
                     n_lift=np.nan, fit_s=0.0)
            continue
        if name == "learn":
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                res = kc.learn(
                    env, model=kc.KoopmanModel(kc.Polynomial(2 if a.quick else 3), form="bilinear",
                                               goal_width=a.learn_goal_width),
                    controller=lambda m: kc.NonlinearMPC(
                        m, a.horizon, env.Q, env.R, env.bounds, terminal=a.terminal,
                        prediction="relift"),
                    initial_episodes=10 if a.quick else 60, iterations=a.learn_iterations,
                    episodes_per_iteration=2 if a.quick else 10, steps=40 if a.quick else 100,
                    ou_sigma=0.1, seed=a.learn_seed, fill=False,
                    validation={"reset": [10000, 10001] if a.quick else list(range(10000, 10005))},
                    evaluation={},
                    evaluation_steps=steps, progress=False, figure=False)
            fit_s = time.perf_counter() - t0
            samples = int(res.history["env_samples"].iloc[-1])
            overlap = set(res.data.meta.get("env_seeds", [])) & set(seeds)
            if overlap:
                warnings.warn(f"learner training seeds {sorted(overlap)} are evaluation seeds")
            res.history.assign(learn_seed=a.learn_seed).to_csv(
                a.out / "cartpole_swingup_learn_history.csv", index=False)
            evaluate("kc.learn: EDMD-poly3 bilinear, goal-weighted + NonlinearMPC(relift)",
                     res.controller, model="kc.learn", form="bilinear",
                     controller="NonlinearMPC(relift)", env_samples=samples,
                     n_lift=res.model.n_lift_, fit_s=round(fit_s, 1))
            continue
        key = (name, form)
        if key not in models:
            t0 = time.perf_counter()
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                models[key] = (_fit(name, form, train, val, env, a), time.perf_counter() - t0)
        model, fit_s = models[key]
        label = f"{name} {form} + {kind}"
        try:
            ctrl = _controller(kind, model, env, a)
        except (kc.SolverError, ValueError) as exc:
            rows.append({"configuration": label, **base, "model": name, "form": form,
                         "controller": kind, "env_samples": n_train, "n_lift": model.n_lift_,
                         "fit_s": round(fit_s, 1), "error": f"{type(exc).__name__}: {exc}"[:200]})
            continue
        evaluate(label, ctrl, model=name, form=form, controller=kind, env_samples=n_train,
                 n_lift=model.n_lift_, fit_s=round(fit_s, 1))

    summary = pd.DataFrame(rows)
    ref = summary.loc[summary["configuration"] == "TrueModelMPC", "mean_return"].iloc[0]
    summary["return_ratio_to_true"] = summary["mean_return"] / ref
    summary.to_csv(a.out / "cartpole_swingup.csv", index=False)
    pd.concat(episodes, ignore_index=True).to_csv(a.out / "cartpole_swingup_episodes.csv",
                                                  index=False)
    _figure(summary, trajs, env, a.out / "cartpole_swingup.png")
    cols = ["configuration", "success_rate", "mean_return", "return_ratio_to_true",
            "solver_failures", "median_solve_ms"]
    print(summary[[c for c in cols if c in summary]].round(3).to_string(index=False))
    env.close()
    return summary


def _figure(summary, trajs, env, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    learned = summary[(summary["configuration"] != "TrueModelMPC") & summary["mean_return"].notna()]
    show = ["TrueModelMPC"]
    if len(learned):
        show.append(learned.sort_values(["success_rate", "mean_return"]).iloc[-1]["configuration"])
    fig, axes = plt.subplots(2, len(show), figsize=(5.5 * len(show), 5.5), squeeze=False,
                             sharex=True)
    for j, label in enumerate(show):
        for tr in trajs[label]:
            X = tr["states"]
            t = np.arange(X.shape[0]) * env.dt
            axes[0, j].plot(t, X[:, 3], lw=1, label=f"seed {tr['seed']}")
            axes[1, j].plot(t, X[:, 0], lw=1)
        axes[0, j].axhline(env.success_cos, color="k", ls=":", lw=0.8)
        axes[1, j].axhline(env.params["x_threshold"], color="r", ls=":", lw=0.8)
        axes[1, j].axhline(-env.params["x_threshold"], color="r", ls=":", lw=0.8)
        axes[0, j].set_title(label, fontsize=9)
        axes[0, j].set_ylabel("cos θ")
        axes[1, j].set_ylabel("x (m)")
        axes[1, j].set_xlabel("t (s)")
        axes[0, j].legend(fontsize=7)
    fig.suptitle(f"{ENV_ID}: swing-up, horizon {int(summary['horizon'].iloc[0])}")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
