"""The ``koopctl`` command: ``koopctl sweep | collect | train | evaluate | learn``.

    koopctl sweep --quick --out results/sweep_quick      # the sweep study, tiny
    koopctl sweep --spec sweep.yaml --jobs 2             # a grid from a file, two processes
    koopctl collect --episodes 40 --out data/pendulum.npz
    koopctl train --data data/pendulum.npz --dictionary edmd-rbf --n-lift 24 --out models/rbf24
    koopctl train --data data/pendulum.npz --dictionary edmd-poly --n-lift 9 --form bilinear --out m9
    koopctl evaluate --model m9 --controller mpc --horizon 30 --start hanging

Each subcommand wraps the library (:mod:`koopctl.sweep`, :func:`koopctl.collect`,
:func:`koopctl.sweep.build_model`, :func:`koopctl.sweep.make_controller`,
:func:`koopctl.evaluate`); ``studies/pendulum_mpc_sweep.py`` uses the same sweep flags.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Any, Optional, Sequence

__all__ = ["main", "add_sweep_arguments", "spec_from_args", "run_sweep_from_args",
           "format_summary", "SWEEP_PRESETS"]

#: The sweep study's grids. ``default``: ≤ 10 min on 2 cores with the shipped models;
#: ``quick``: an honest miniature (every stage runs) in well under a minute.
SWEEP_PRESETS: dict[str, dict[str, Any]] = {
    # 4 dictionaries (two lift sizes for EDMD: N = 9 and 24, i.e. polynomial degree 2 and 3,
    # 6 and 21 RBF centres; DMD N = 3; the shipped DKRC N = 24) × 2 forms (linear, bilinear;
    # the bilinear DKRC rows refit the shipped lift unless --dkrc-bilinear-model) × (LQR, and
    # MPC and NMPC at L = 10, 25) + the oracle at L = 10, 25, from the paper's hanging start
    # and from near upright, 10 games each: 124 configurations, 1240 episodes of 200 steps.
    # Per-step costs of each controller are in the sweep's CSV (median_solve_ms; the default
    # sweep's is docs/figures/sweep/summary.csv).
    "default": {
        "dictionaries": ["dmd", "edmd-poly", "edmd-rbf", "dkrc"],
        "forms": ["linear", "bilinear"],
        "controllers": ["lqr", "mpc", "nmpc", "oracle"],
        "horizons": [10, 25],
        "n_lifts": [9, 24],
        "q_scales": [1.0],
        "r_scales": [1.0],
        "starts": ["hanging", "near_upright"],
        "episodes": 10,
        "seeds": [0],
    },
    # every dictionary but the polynomial one, both forms, every controller, short episodes
    # and little data
    "quick": {
        "dictionaries": ["dmd", "edmd-rbf", "dkrc"],
        "forms": ["linear", "bilinear"],
        "controllers": ["lqr", "mpc", "nmpc", "oracle"],
        "horizons": [10],
        "n_lifts": [12],
        "q_scales": [1.0],
        "r_scales": [1.0],
        "starts": ["near_upright"],
        "episodes": 2,
        "seeds": [0],
        "steps": 60,
        "data_episodes": 10,
        "data_steps": 100,
    },
}

# flag -> (spec field, type, nargs, help)
_GRID_FLAGS = (
    ("--env", "env_id", str, None,
     "gymnasium id of a preset with default weights (default Pendulum-v1; its starts apply)"),
    ("--dictionaries", "dictionaries", str, "+", "dmd edmd-poly edmd-rbf dkrc"),
    ("--forms", "forms", str, "+",
     "model forms of koopctl.FORM_REGISTRY: linear bilinear (every dictionary in each)"),
    ("--controllers", "controllers", str, "+", "lqr mpc nmpc oracle"),
    ("--horizons", "horizons", int, "+", "MPC horizons (steps); LQR has none"),
    ("--n-lifts", "n_lifts", int, "+",
     "lift sizes: edmd-rbf uses n_lift-n centres, edmd-poly the closest degree, dmd/dkrc their own"),
    ("--q-scales", "q_scales", float, "+", "multipliers of the env's state weight Q"),
    ("--r-scales", "r_scales", float, "+", "multipliers of the env's input weight R"),
    ("--starts", "starts", str, "+", "the preset's starts (pendulum: reset hanging near_upright)"),
    ("--episodes", "episodes", int, None, "episodes per configuration (seeds seed, seed+1, ...)"),
    ("--seed", "seeds", int, "+", "master seed(s): training data, RBF centres, first episode"),
    ("--steps", "steps", int, None, "episode length (default: the env's time limit)"),
    ("--data-episodes", "data_episodes", int, None,
     "training episodes for DMD/EDMD (default 100, the data the shipped DKRC was trained from)"),
    ("--data-steps", "data_steps", int, None, "steps per training episode (default 200)"),
    ("--dkrc-model", "dkrc_model", str, None,
     "saved DKRC model folder, required for the dkrc dictionary unless --train-dkrc "
     "(the sweep study passes the repository's models/pendulum_dkrc)"),
    ("--dkrc-bilinear-model", "dkrc_bilinear_model", str, None,
     "saved bilinear DKRC model folder for the dkrc rows of form bilinear; without it they "
     "refit the --dkrc-model lift (its u0 kept) in bilinear form on the sweep's training data"),
    ("--dkrc-epochs", "dkrc_epochs", int, None, "epochs when --train-dkrc"),
    ("--mpc-solver", "mpc_solver", str, None, "solver= of LinearMPC (its default otherwise)"),
    ("--nmpc-mode", "nmpc_mode", str, None, "mode= of NonlinearMPC (its default otherwise)"),
    ("--goal-width", "goal_width", float, None,
     "fit A, B weighted towards the goal (KoopmanModel(goal_width=...)); default: plain fit"),
)


def add_sweep_arguments(p: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the sweep flags (shared by ``koopctl sweep`` and the sweep study) to a parser.

    Every grid flag defaults to None, meaning: the preset (``--quick`` or the default study),
    overridden by ``--spec FILE``, overridden by the flags given.
    """
    g = p.add_argument_group("grid (override --spec and the preset)")
    for flag, dest, typ, nargs, help_ in _GRID_FLAGS:
        g.add_argument(flag, dest=dest, type=typ, nargs=nargs, default=None, help=help_)
    g.add_argument("--train-dkrc", dest="train_dkrc", action="store_true", default=None,
                   help="train DKRC lifts of the --n-lifts sizes instead of loading the shipped one")
    r = p.add_argument_group("running")
    r.add_argument("--spec", type=Path, default=None, help="JSON or YAML file of SweepSpec fields")
    r.add_argument("--quick", action="store_true", help="a tiny honest version (≤ 60 s)")
    r.add_argument("--out", type=Path, default=None,
                   help="output folder; rerunning into it resumes (default results/pendulum_mpc_sweep"
                        "[_quick])")
    r.add_argument("--jobs", type=int, default=1, help="joblib worker processes (-1: all cores)")
    r.add_argument("--backend", choices=["local", "dask"], default="local")
    r.add_argument("--scheduler", default=None, help="dask.distributed scheduler address")
    r.add_argument("--on-error", choices=["raise", "record"], default="record",
                   help="record a configuration whose controller cannot be built or fails as a "
                        "row with status 'error: ...' and go on (default), or stop the sweep")
    r.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    r.add_argument("--no-progress", action="store_true", help="no progress bars")
    return p


def spec_from_args(args: argparse.Namespace, defaults: Optional[dict[str, Any]] = None):
    """The :class:`koopctl.sweep.SweepSpec` of parsed sweep flags.

    Precedence: the preset (``--quick`` or the default study) < ``defaults`` (a caller's, e.g. the
    sweep study's DKRC model folder) < ``--spec FILE`` < the flags given.
    """
    from .sweep import SweepSpec

    fields = dict(SWEEP_PRESETS["quick" if args.quick else "default"])
    fields.update(defaults or {})
    if args.spec is not None:
        SweepSpec.from_file(args.spec)  # the file alone must be a valid spec
        fields.update(SweepSpec.read_file(args.spec))  # only the fields it names override
    for _, dest, *_ in _GRID_FLAGS:
        v = getattr(args, dest)
        if v is not None:
            fields[dest] = v
    if args.train_dkrc is not None:
        fields["train_dkrc"] = True
    return SweepSpec.from_dict(fields, where="the sweep flags")


_SHOW = ["dictionary", "form", "controller", "horizon", "n_lift", "q_scale", "r_scale", "start",
         "episodes", "mean_return", "std_return", "success_rate", "median_solve_ms",
         "p95_solve_ms", "solver_failures", "bound_violations", "wall_s"]


def format_summary(summary) -> str:
    """The summary table as text (sorted by start, then mean return, best first).

    Configurations that failed (``status`` other than ``ok``) are listed below the table with
    their error messages.
    """
    import pandas as pd

    df = summary.copy()
    status = df["status"].fillna("") if "status" in df else pd.Series("ok", index=df.index)
    cols = [c for c in _SHOW if c in df]
    df = df.assign(ok=(status == "ok").map({True: "ok", False: "FAILED"}))
    if (status != "ok").any():
        cols.append("ok")
    df = df.sort_values(["start", "mean_return"], ascending=[True, False], na_position="last")
    shown = df[cols].copy()
    shown["dictionary"] = shown["dictionary"].fillna("(true)")
    if "form" in shown:
        shown["form"] = shown["form"].fillna("-")
    for c in ("horizon", "n_lift"):
        shown[c] = shown[c].map(lambda v: "-" if pd.isna(v) else str(int(v)))
    for c in ("q_scale", "r_scale"):
        shown[c] = shown[c].map(lambda v: "-" if pd.isna(v) else f"{v:g}")
    with pd.option_context("display.width", 250, "display.max_columns", 30,
                           "display.max_rows", 1000, "display.float_format", "{:.4g}".format):
        text = shown.to_string(index=False)
    failed = df[status.loc[df.index] != "ok"]
    if len(failed):
        lines = [f"{len(failed)} configuration(s) failed:"]
        for _, r in failed.iterrows():
            label = "(true)" if pd.isna(r["dictionary"]) else r["dictionary"]
            if "form" in r and not pd.isna(r["form"]) and r["form"] != "linear":
                label += f" {r['form']}"
            label += f"/{r['controller']}"
            if not pd.isna(r["horizon"]):
                label += f" L={int(r['horizon'])}"
            lines.append(f"  {label} start={r['start']}: {r['status']}")
        text += "\n\n" + "\n".join(lines)
    return text


def run_sweep_from_args(args: argparse.Namespace, defaults: Optional[dict[str, Any]] = None):
    """Run the sweep of parsed flags, print the summary table, return the summary DataFrame.

    ``defaults``: spec fields below ``--spec`` and the flags (see :func:`spec_from_args`).
    """
    from .sweep import run_sweep

    spec = spec_from_args(args, defaults)
    out = args.out or Path("results") / ("pendulum_mpc_sweep_quick" if args.quick
                                          else "pendulum_mpc_sweep")
    t0 = time.perf_counter()
    summary = run_sweep(spec, out, jobs=args.jobs, backend=args.backend, scheduler=args.scheduler,
                        progress=not args.no_progress, figures=not args.no_figures,
                        on_error=args.on_error)
    wall = time.perf_counter() - t0
    print(format_summary(summary))
    print(f"\n{len(summary)} configurations in {out}/summary.csv ({wall:.1f} s this run; "
          f"episodes.csv, sweep.json, figures alongside)")
    return summary


# ---------------------------------------------------------------------------------- subcommands
def _cmd_sweep(args) -> int:
    run_sweep_from_args(args)
    return 0


def _cmd_collect(args) -> int:
    import koopctl as kc

    env = kc.make_env(args.env)
    episodes = None if args.transitions is not None else args.episodes
    data = kc.collect(env, episodes=episodes, steps=args.steps, seed=args.seed,
                      policy=args.policy, start=args.start, progress=not args.no_progress,
                      transitions=args.transitions)
    path = data.save(args.out)
    print(f"{data} -> {path}")
    return 0


def _cmd_train(args) -> int:
    import koopctl as kc

    from .sweep import build_model

    if args.data is not None:
        data = kc.Dataset.load(args.data)
        env_id = (data.meta.get("env") or {}).get("env_id", args.env)
    else:
        env_id = args.env
        data = kc.collect(kc.make_env(env_id), episodes=args.episodes, steps=args.steps,
                          seed=args.seed)
    env = kc.make_env(env_id)
    t0 = time.perf_counter()
    model = build_model(args.dictionary, args.n_lift, data, env.goal, seed=args.seed,
                        train_dkrc=args.dictionary == "dkrc", dkrc_epochs=args.epochs,
                        form=args.form)
    fit_s = time.perf_counter() - t0
    path = model.save(args.out)
    print(f"{model} fitted in {fit_s:.1f} s on {data.n_transitions} transitions -> {path}")
    return 0


def _cmd_evaluate(args) -> int:
    import numpy as np
    import pandas as pd

    import koopctl as kc

    from .sweep import make_controller, summarize_episodes

    if args.controller != "oracle" and args.model is None:
        raise SystemExit(f"koopctl evaluate: --controller {args.controller} needs --model DIR")
    model = kc.load(args.model) if args.model is not None else None
    env_id = args.env or ((getattr(model, "meta_", {}) or {}).get("env") or {}).get(
        "env_id", "Pendulum-v1")
    env = kc.make_env(env_id)
    ctrl = make_controller(args.controller, model, env, args.horizon, args.q_scale, args.r_scale)
    df, traj = kc.evaluate(env, ctrl, seeds=range(args.seed, args.seed + args.episodes),
                           start=args.start, steps=args.steps, progress=not args.no_progress,
                           return_trajectories=True)
    stats = summarize_episodes(df, [t["solve_ms"] for t in traj])
    with pd.option_context("display.width", 200, "display.float_format", "{:.4g}".format):
        print(df[["seed", "return", "success", "steps_to_success", "solver_failures",
                  "bound_violations", "median_solve_ms", "max_solve_ms"]].to_string(index=False))
    print(" ".join(f"{k}={v:.4g}" if isinstance(v, float) and np.isfinite(v) else f"{k}={v}"
                   for k, v in stats.items()))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        df.to_csv(args.out, index=False)
        print(f"wrote {args.out}")
    return 0


def _learn_model(args, n_state: int):
    """The unfitted model of ``koopctl learn``: a KoopmanModel template or a DKRC trainer."""
    import koopctl as kc

    from .sweep import poly_degree_for

    if args.dictionary == "dkrc":
        kw = {"n_lift": args.n_lift, "form": args.form, "random_state": args.seed,
              "num_threads": args.threads, "progress": False}
        if args.ridge is not None:
            kw["ridge"] = args.ridge
        if args.dkrc_epochs is not None:
            kw["epochs"] = args.dkrc_epochs
        return kc.DKRC(**kw)
    if args.dictionary == "dmd":
        lift = kc.Identity()
    elif args.dictionary == "edmd-poly":
        lift = kc.Polynomial(poly_degree_for(args.n_lift, n_state))
    else:
        if args.n_lift <= n_state:
            raise SystemExit(f"koopctl learn: --n-lift must exceed the state width {n_state} for edmd-rbf")
        lift = kc.RBF(n_centers=args.n_lift - n_state, random_state=args.seed)
    return kc.KoopmanModel(lift, form=args.form, ridge=0.0 if args.ridge is None else args.ridge)


def _cmd_learn(args) -> int:
    import pandas as pd

    import koopctl as kc

    env = kc.make_env(args.env)
    model = _learn_model(args, env.n_state)
    Q, R, bounds, L = env.Q, env.R, env.bounds, args.horizon
    if args.controller == "mpc" and L is None:
        controller = None  # kc.learn's default candidates: LinearMPC (well-conditioned L), LQR
    else:
        L = 30 if L is None else L
        if args.controller == "mpc":
            def controller(m):
                return kc.LinearMPC(m, L, Q, R, bounds)
        else:
            def controller(m):
                return kc.NonlinearMPC(m, L, Q, R, bounds)
        controller.__qualname__ = (f"{_CTRL_CLASS[args.controller]}(model, {L}, env.Q, env.R, "
                                   "env.bounds)")
    evaluation = {"reset": list(range(args.eval_reset))} if args.eval_reset > 0 else {}
    if "hanging" in env.starts and args.eval_hanging > 0:
        evaluation["hanging"] = list(range(args.eval_hanging))
    from .learning import default_validation

    if args.val_reset < 1 or args.val_hanging < 0:
        raise SystemExit("koopctl learn: --val-reset must be >= 1 and --val-hanging >= 0")
    validation = default_validation(env, reset=args.val_reset, hanging=args.val_hanging)
    res = kc.learn(env, model=model, controller=controller, initial_episodes=args.initial_episodes,
                   iterations=args.iterations, episodes_per_iteration=args.episodes_per_iteration,
                   steps=args.steps, seed=args.seed, start=args.start, ou_theta=args.ou_theta,
                   ou_sigma=args.ou_sigma, initial_policy=args.initial_policy,
                   evaluation=evaluation, evaluation_steps=args.eval_steps, validation=validation,
                   max_env_samples=args.max_env_samples, time_limit=args.time_limit,
                   patience=args.patience, fill=not args.no_fill,
                   out=args.out, progress=not args.no_progress, figure=not args.no_figures)
    cols = [c for c in res.history if not c.startswith("std_")]
    with pd.option_context("display.width", 250, "display.max_columns", 30,
                           "display.float_format", "{:.4g}".format):
        print(res.history[cols].to_string(index=False))
    print(f"returned: iteration {res.best_iteration} (first by validation success, solver failures, val_score), "
          f"controller {res.history['controller'].iloc[res.best_iteration]}; stopped: {res.stop_reason} "
          f"({res.stop_message})")
    print(f"wrote {args.out}/history.csv (model/ is the returned model; last_model/, data.npz, "
          "evaluations.csv, validation.csv, learning_curve.png alongside)")
    return 0


_CTRL_CLASS = {"mpc": "LinearMPC", "nmpc": "NonlinearMPC"}


def _add_learn_parser(sub) -> None:
    from .sweep import DICTIONARIES

    g = sub.add_parser("learn", help="learn a model in closed loop: collect with the controller, "
                                     "refit, evaluate, repeat (resumable)")
    g.add_argument("--env", default="Pendulum-v1")
    g.add_argument("--dictionary", choices=list(DICTIONARIES), default="edmd-poly")
    g.add_argument("--n-lift", type=int, default=9,
                   help="lift size (edmd-poly: the closest degree, 9 = degree 2 on the pendulum)")
    g.add_argument("--form", default="bilinear", help="model form (default bilinear)")
    g.add_argument("--controller", choices=list(_CTRL_CLASS), default="mpc")
    g.add_argument("--horizon", type=int, default=None,
                   help="MPC horizon (default: mpc as kc.learn's default candidates, LinearMPC at "
                        "the longest of 30, 25, 20, 15, 10, 5 whose QP is well conditioned and LQR, "
                        "chosen on validation for every fitted model; nmpc 30)")
    g.add_argument("--initial-episodes", type=int, default=20)
    g.add_argument("--initial-policy", choices=["random", "uniform"], default="random",
                   help="base policy of the initial episodes (kc.collect's; default random)")
    g.add_argument("--ridge", type=float, default=None,
                   help="ridge of the least squares (default: the model's, 0 for DMD/EDMD)")
    g.add_argument("--iterations", type=int, default=8)
    g.add_argument("--episodes-per-iteration", type=int, default=5)
    g.add_argument("--steps", type=int, default=100, help="steps per training episode (default 100)")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--start", default="reset", help="start of the training episodes")
    g.add_argument("--ou-theta", type=float, default=0.15)
    g.add_argument("--ou-sigma", type=float, default=0.2)
    g.add_argument("--eval-reset", type=int, default=50, help="evaluation reset seeds 0..K-1 (0: none)")
    g.add_argument("--eval-hanging", type=int, default=20,
                   help="evaluation hanging seeds 0..K-1 (presets with that start)")
    g.add_argument("--eval-steps", type=int, default=None)
    g.add_argument("--val-reset", type=int, default=20,
                   help="validation reset seeds 5000..5000+K-1, which choose the returned model")
    g.add_argument("--val-hanging", type=int, default=10,
                   help="validation hanging seeds 5000..5000+K-1 (presets with that start)")
    g.add_argument("--max-env-samples", type=int, default=None,
                   help="budget of training transitions; the run stops when it is used up")
    g.add_argument("--time-limit", type=float, default=None,
                   help="seconds; no iteration starts that would end past it")
    g.add_argument("--patience", type=int, default=None,
                   help="stop after this many iterations without a better validation score")
    g.add_argument("--no-fill", action="store_true",
                   help="exactly the given episodes per iteration, even when they end early")
    g.add_argument("--dkrc-epochs", type=int, default=None)
    g.add_argument("--threads", type=int, default=1, help="torch threads for DKRC (default 1)")
    g.add_argument("--out", type=Path, default=Path("results/learn"),
                   help="output folder; rerunning into it resumes (default results/learn)")
    g.add_argument("--no-figures", action="store_true")
    g.add_argument("--no-progress", action="store_true")
    g.set_defaults(func=_cmd_learn)


def build_parser() -> argparse.ArgumentParser:
    from .forms import FORM_REGISTRY
    from .sweep import SWEEP_CONTROLLERS, SWEEP_DICTIONARIES

    p = argparse.ArgumentParser(prog="koopctl", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", required=True)

    s = sub.add_parser("sweep", help="run or resume a model × controller sweep")
    add_sweep_arguments(s)
    s.set_defaults(func=_cmd_sweep)

    c = sub.add_parser("collect", help="collect training data (random actor + OU noise)")
    c.add_argument("--env", default="Pendulum-v1")
    c.add_argument("--episodes", type=int, default=40)
    c.add_argument("--transitions", type=int, default=None,
                   help="a transition budget: collect episodes until this many (replaces --episodes)")
    c.add_argument("--steps", type=int, default=200)
    c.add_argument("--seed", type=int, default=0)
    c.add_argument("--policy", choices=["random", "uniform"], default="random")
    c.add_argument("--start", default="reset", help="one of the preset's starts")
    c.add_argument("--out", type=Path, required=True, help=".npz file")
    c.add_argument("--no-progress", action="store_true")
    c.set_defaults(func=_cmd_collect)

    t = sub.add_parser("train", help="fit a DMD/EDMD model (or train DKRC) and save it")
    t.add_argument("--data", type=Path, default=None, help=".npz from `koopctl collect`; "
                   "without it, data are collected with --env/--episodes/--steps/--seed")
    t.add_argument("--env", default="Pendulum-v1")
    t.add_argument("--episodes", type=int, default=40)
    t.add_argument("--steps", type=int, default=200)
    # every sweep lift, the ones registered with koopctl.sweep.register_dictionary too, and dkrc
    t.add_argument("--dictionary", choices=[*SWEEP_DICTIONARIES, "dkrc"], required=True)
    t.add_argument("--n-lift", type=int, default=24)
    t.add_argument("--form", choices=list(FORM_REGISTRY), default="linear",
                   help="model form: linear z+ = Az + Bv, bilinear adds the sum of v_i H_i z")
    t.add_argument("--seed", type=int, default=0)
    t.add_argument("--epochs", type=int, default=None, help="DKRC training epochs")
    t.add_argument("--out", type=Path, required=True, help="model folder")
    t.set_defaults(func=_cmd_train)

    e = sub.add_parser("evaluate", help="run a controller on a saved model in the real env")
    e.add_argument("--model", type=Path, default=None, help="model folder (not for the oracle)")
    # every sweep controller, the ones registered with koopctl.sweep.register_controller too
    e.add_argument("--controller", choices=list(SWEEP_CONTROLLERS), required=True)
    e.add_argument("--horizon", type=int, default=20)
    e.add_argument("--q-scale", type=float, default=1.0)
    e.add_argument("--r-scale", type=float, default=1.0)
    e.add_argument("--start", default="reset",
                   help="one of the preset's starts (default 'reset', which every preset has; "
                        "the pendulum's: reset hanging near_upright)")
    e.add_argument("--episodes", type=int, default=10)
    e.add_argument("--seed", type=int, default=0)
    e.add_argument("--steps", type=int, default=None)
    e.add_argument("--env", default=None, help="default: the model's environment")
    e.add_argument("--out", type=Path, default=None, help="CSV of the episodes")
    e.add_argument("--no-progress", action="store_true")
    e.set_defaults(func=_cmd_evaluate)

    _add_learn_parser(sub)
    return p


def main(argv: Optional[Sequence[str]] = None) -> int:
    """Entry point of the ``koopctl`` console command."""
    from ._validation import KoopctlError

    args = build_parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except KoopctlError as exc:
        print(f"koopctl {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
