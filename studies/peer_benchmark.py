"""koopctl against its peers on the same models, data and seeds, side by side in one run.

    python studies/peer_benchmark.py                    # all three comparisons (see below)
    python studies/peer_benchmark.py --parts mpc        # one of them: mpc, ident, learning
    python studies/peer_benchmark.py --quick            # seconds, for the tests

The peers are optional (``pip install "koopctl[peers]"``: do-mpc and pykoop; Stable-Baselines3
comes with ``koopctl[rl]``); a missing one is skipped with a one-line message.

- ``mpc``: the same lifted model, cost, input bounds and horizon (``--horizon``, default 30) in
  do-mpc (``do_mpc.model.Model("discrete")`` with the model's CasADi step, IPOPT: its default;
  on the linear model also IPOPT told that the problem is a QP: ``qp_friendly``) and in
  koopctl's ``LinearMPC``, ``NonlinearMPC`` (real-time iteration; and converged with IPOPT on
  the bilinear model) and their ``compile=True`` builds. do-mpc solves the
  ``OptimalControlProblem`` of koopctl's NonlinearMPC (``koopctl.peers.DoMPCController``), so
  both solve one problem: stage cost (Cz)ᵀQ(Cz) + vᵀRv, terminal weight equal to the stage
  weight (``terminal="stage"``), v = u − u0 in the torque bounds, z⁺ = F(z, v). Models: a
  linear EDMD (21 thin-plate RBFs + state, N = 24, fitted here on ``--episodes`` games of
  ``kc.collect``) and the shipped bilinear DKRC ``models/pendulum_dkrc_bilinear`` (N = 24).
  Pendulum-v1 from ``hanging`` on ``--seeds`` (default 9100–9104); every controller runs every
  seed, seed by seed in turn, so all see the same machine load. Per step: wall and thread CPU
  time of the controller call (``kc.controllers.TimedController``; median, p95); per row: return, success, solver failures, the
  speed ratio against do-mpc's default on the same model. Before the episodes, a check that
  both solve the same problem: the first plan from a state near the goal (where the problem has
  one minimum), koopctl's converged solve against do-mpc's, and the objective of do-mpc's plan
  evaluated by koopctl's formulation.
- ``ident``: koopctl's EDMD (``KoopmanModel(Polynomial(d))``, linear form) against pykoop's
  EDMD (``SplitPipeline`` with ``PolynomialLiftingFn(d)`` on the state, ``Edmd``) and
  pykoopman's EDMDc (skipped when pykoopman does not import) on the same training games and
  the same monomials (checked: the two lifts agree to round-off), scored by
  ``koopctl.metrics.prediction_rmse`` on the same held-out games: fit time (median of
  ``--fit-repeats``) and 10- and 50-step prediction RMSE per state.
- ``learning``: koopctl's closed-loop learner (``kc.learn``) against SB3's DDPG, SAC and TD3
  at equal environment samples, on the same evaluation seeds (reset 0–49, hanging 0–19) and on
  the same axes. The curves already in the repository are read, not recomputed: DDPG's from
  ``models/pendulum_ddpg/learning_curve.csv``, the learners' from
  ``docs/figures/learning/learning_curve.csv`` (EDMD Polynomial(2) bilinear + LinearMPC) and
  ``dkrc_nmpc30_learning_curve.csv`` (DKRC bilinear + NonlinearMPC); SAC and TD3 (the RL Zoo's
  Pendulum settings, 20 000 steps, a checkpoint every 2000) are trained once and kept in
  ``<out>/rl_learning_curves.csv``, retrained only when missing or made with other settings.

Writes into ``--out`` (default ``docs/figures/peers``): ``mpc_steps.csv`` (one row per
controller call), ``mpc_episodes.csv``, ``mpc_summary.csv``, ``mpc_same_problem.csv``,
``mpc_step_time.png`` (time per step, log axis); ``ident.csv``, ``ident_rmse.png``;
``learning_curves.csv``, ``learning_at_equal_samples.csv``, ``learning_curves.png``; and per
comparison ``run_<part>.json`` (arguments, the version of every peer and package, the commit,
wall and CPU seconds, load averages).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

import koopctl as kc
from koopctl import peers
from koopctl.metrics import prediction_rmse

ROOT = Path(__file__).resolve().parents[1]
PARTS = ("mpc", "ident", "learning")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--parts", nargs="+", choices=PARTS, default=list(PARTS))
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "peers")
    p.add_argument("--seeds", type=int, nargs="+", default=list(range(9100, 9105)))
    p.add_argument("--start", default="hanging", choices=("reset", "hanging", "near_upright"))
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default the env's 200)")
    p.add_argument("--episodes", type=int, default=100, help="games of kc.collect for the EDMD fits")
    p.add_argument("--test-episodes", type=int, default=20, help="held-out games for the RMSE")
    p.add_argument("--degrees", type=int, nargs="+", default=[2, 3], help="polynomial degrees (ident)")
    p.add_argument("--fit-repeats", type=int, default=5)
    p.add_argument("--bilinear-model", type=Path, default=ROOT / "models" / "pendulum_dkrc_bilinear")
    p.add_argument("--no-compile", action="store_true", help="skip the compile=True rows")
    p.add_argument("--rl-algos", nargs="*", default=["sac", "td3"], choices=["sac", "td3"],
                   help="RL agents trained here for the learning curves (DDPG's is read)")
    p.add_argument("--rl-steps", type=int, default=20000)
    p.add_argument("--curve-every", type=int, default=2000)
    p.add_argument("--retrain-rl", action="store_true")
    p.add_argument("--no-progress", action="store_true")
    p.add_argument("--quick", action="store_true", help="tiny settings, for the tests")
    a = p.parse_args(argv)
    a.eval_seeds = {"reset": list(range(50)), "hanging": list(range(20))}
    a.rl_hyperparams = None
    if a.quick:
        a.seeds, a.horizon, a.steps = a.seeds[:1], 5, 12
        a.episodes, a.test_episodes, a.degrees, a.fit_repeats = 8, 3, [2], 1
        a.no_compile = True
        a.rl_algos, a.rl_steps, a.curve_every = a.rl_algos[:1], 400, 200
        a.rl_hyperparams = {"learning_starts": 100, "policy_kwargs": {"net_arch": [16, 16]}}
        a.eval_seeds = {"reset": [0], "hanging": [0]}
    return a


def _say(msg: str) -> None:
    print(msg, flush=True)


def _skip(exc: Exception) -> None:
    _say(f"skip: {exc}")


# ---------------------------------------------------------------------------------------- mpc
def _models(env, a):
    """(label, model) of the MPC comparison: a linear EDMD fitted here and the shipped bilinear DKRC."""
    data = kc.collect(env, episodes=a.episodes, steps=200 if not a.quick else 40, seed=0)
    out = [("EDMD-RBF21 linear", kc.KoopmanModel(kc.RBF(n_centers=21, random_state=0))
            .fit(data, goal=env.goal))]
    if (a.bilinear_model / "model.json").is_file():
        out.append(("DKRC bilinear (shipped)", kc.load(a.bilinear_model)))
    else:
        _say(f"skip: no bilinear DKRC model at {a.bilinear_model}")
    return out


def _controllers(env, model, a) -> list[tuple[str, str, object]]:
    """(tool, controller label, controller) rows for one model; do-mpc solves NonlinearMPC's OCP."""
    Q, R, b, L = env.Q, env.R, env.bounds, a.horizon
    kw = dict(terminal="stage")
    rows = []
    compiles = (False,) if a.no_compile else (False, True)
    for comp in compiles:
        tag = " compiled" if comp else ""
        rows.append(("koopctl", f"LinearMPC{tag}", kc.LinearMPC(model, L, Q, R, b, compile=comp, **kw)))
        rows.append(("koopctl", f"NonlinearMPC rti{tag}",
                     kc.NonlinearMPC(model, L, Q, R, b, prediction="lifted", compile=comp, **kw)))
    ref = kc.NonlinearMPC(model, L, Q, R, b, prediction="lifted", mode="converged", **kw)
    if not model.is_linear:
        rows.append(("koopctl", "NonlinearMPC converged (IPOPT)", ref))
    try:
        lift = model.to_casadi()["lift"]
        t0 = time.perf_counter()
        rows.append(("do-mpc", "do-mpc default (IPOPT)",
                     peers.DoMPCController(ref.ocp, state_map=lift, u0=model.u0_)))
        _say(f"  do-mpc built in {time.perf_counter() - t0:.1f} s")
        if ref.ocp.is_linear_quadratic:
            rows.append(("do-mpc", "do-mpc qp_friendly (IPOPT)",
                         peers.DoMPCController(ref.ocp, state_map=lift, u0=model.u0_, qp_friendly=True)))
    except kc.DependencyNotInstalled as exc:
        _skip(exc)
    return rows, ref


def same_problem(env, model, ref, a) -> list[dict]:
    """koopctl's converged plan against do-mpc's from states near the goal, and do-mpc's objective
    evaluated by koopctl's formulation (the same problem gives the same value)."""
    dm = peers.DoMPCController(ref.ocp, state_map=model.to_casadi()["lift"], u0=model.u0_)
    cost = ref.ocp.stage_costs()
    rows = []
    for i, dth in enumerate((0.3, -0.5)):
        x = np.array([np.cos(dth), np.sin(dth), 0.5 * (-1) ** i])
        ref.reset(), dm.reset()
        uk, ud = ref(x), dm(x)
        _, Uk = ref.plan_
        _, Ud = dm.plan_
        z0 = dm.ocp_state(x)
        Jd = float(cost(ref.ocp.rollout(z0, Ud - model.u0_).T, (Ud - model.u0_).T))
        Jk = float(cost(ref.ocp.rollout(z0, Uk - model.u0_).T, (Uk - model.u0_).T))
        rows.append({"state": np.round(x, 4).tolist(), "u_koopctl": float(uk[0]), "u_dompc": float(ud[0]),
                     "max_plan_diff": float(np.abs(Uk - Ud).max()),
                     "objective_koopctl": Jk, "objective_dompc_by_koopctl": Jd,
                     "objective_dompc_own": dm.objective(),
                     "status_koopctl": ref.last_status, "status_dompc": dm.last_status})
    ref.reset()
    return rows


def run_mpc(env, a) -> pd.DataFrame:
    from tqdm.auto import tqdm

    try:
        peers.import_peer("do-mpc")
        have_dompc = True
    except kc.DependencyNotInstalled as exc:
        _skip(exc)
        have_dompc = False
    step_rows, ep_rows, summ, checks = [], [], [], []
    for label, model in _models(env, a):
        _say(f"{label}: {model}")
        t0 = time.perf_counter()
        rows, ref = _controllers(env, model, a)
        build_s = time.perf_counter() - t0
        if have_dompc:
            for r in same_problem(env, model, ref, a):
                checks.append({"model": label, **r})
                _say(f"  same problem from {r['state']}: u koopctl {r['u_koopctl']:+.6f}, do-mpc "
                     f"{r['u_dompc']:+.6f}, plan diff {r['max_plan_diff']:.1e}, objective "
                     f"{r['objective_koopctl']:.6g} vs {r['objective_dompc_by_koopctl']:.6g}")
        timed = [(tool, name, kc.controllers.TimedController(c)) for tool, name, c in rows]
        bar = tqdm(total=len(a.seeds) * len(timed), desc=f"mpc {label}", disable=a.no_progress)
        for s in a.seeds:  # seed by seed, every controller in turn: the same machine load
            for tool, name, c in timed:
                n0 = len(c.wall_ms)
                df, tr = kc.evaluate(env, c, seeds=[s], start=a.start, steps=a.steps,
                                     progress=False, return_trajectories=True)
                r = df.iloc[0]
                ep_rows.append({"model": label, "tool": tool, "controller": name, "seed": s,
                                "return": float(r["return"]), "success": bool(r["success"]),
                                "solver_failures": int(r["solver_failures"]), "steps": int(r["steps"])})
                for k, (w, cpu) in enumerate(zip(c.wall_ms[n0:], c.cpu_ms[n0:])):
                    step_rows.append({"model": label, "tool": tool, "controller": name, "seed": s,
                                      "step": k, "wall_ms": w, "cpu_ms": cpu,
                                      "u": float(tr[0]["inputs"][k, 0])})
                bar.update()
        bar.close()
        for tool, name, c in timed:
            ep = [e for e in ep_rows if e["model"] == label and e["controller"] == name]
            w, cpu = np.array(c.wall_ms), np.array(c.cpu_ms)
            summ.append({"model": label, "tool": tool, "controller": name, "horizon": a.horizon,
                         "episodes": len(ep), "mean_return": float(np.mean([e["return"] for e in ep])),
                         "success_rate": float(np.mean([e["success"] for e in ep])),
                         "solver_failures": int(sum(e["solver_failures"] for e in ep)),
                         "median_wall_ms": float(np.median(w)), "p95_wall_ms": float(np.percentile(w, 95)),
                         "median_cpu_ms": float(np.median(cpu)), "p95_cpu_ms": float(np.percentile(cpu, 95)),
                         "compiled": bool(getattr(c.ctrl, "compiled_", False))})
        _say(f"  built every controller in {build_s:.0f} s")
    summary = pd.DataFrame(summ)
    for label in summary.model.unique():
        at = summary.model == label
        base = summary[at & (summary.controller == "do-mpc default (IPOPT)")]
        if len(base):
            b = base.iloc[0]
            summary.loc[at, "speedup_wall_vs_dompc"] = b.median_wall_ms / summary.loc[at, "median_wall_ms"]
            summary.loc[at, "speedup_cpu_vs_dompc"] = b.median_cpu_ms / summary.loc[at, "median_cpu_ms"]
            summary.loc[at, "return_vs_dompc"] = summary.loc[at, "mean_return"] / b.mean_return - 1.0
    a.out.mkdir(parents=True, exist_ok=True)
    pd.DataFrame(step_rows).to_csv(a.out / "mpc_steps.csv", index=False)
    pd.DataFrame(ep_rows).to_csv(a.out / "mpc_episodes.csv", index=False)
    summary.to_csv(a.out / "mpc_summary.csv", index=False)
    pd.DataFrame(checks).to_csv(a.out / "mpc_same_problem.csv", index=False)
    peers.plot_step_times(pd.DataFrame(step_rows), summary, a.out / "mpc_step_time.png",
                          title=f"Pendulum-v1 from '{a.start}', seeds {a.seeds[0]}–{a.seeds[-1]}, "
                                f"L = {a.horizon}: time per step (log axis)")
    cols = ["model", "controller", "mean_return", "success_rate", "median_wall_ms", "p95_wall_ms",
            "median_cpu_ms", "speedup_cpu_vs_dompc"]
    with pd.option_context("display.width", 200, "display.float_format", "{:.4g}".format):
        _say(summary[[c for c in cols if c in summary]].to_string(index=False))
    return summary


# -------------------------------------------------------------------------------------- ident
def run_ident(env, a) -> pd.DataFrame:
    train = kc.collect(env, episodes=a.episodes, steps=200 if not a.quick else 60, seed=0)
    test = kc.collect(env, episodes=a.test_episodes, steps=200 if not a.quick else 60, seed=1)
    horizons = (10, 50) if not a.quick else (5, 10)
    rows = []

    def score(tool, deg, model, fit_s, note=""):
        rmse = prediction_rmse(model, test, horizons=horizons, stride=10)
        row = {"tool": tool, "dictionary": f"Polynomial({deg})", "n_lift": int(model.n_lift_),
               "fit_ms": 1e3 * fit_s, "note": note}
        for h in horizons:
            for name, v in zip(env.state_names, rmse[h]):
                row[f"rmse{h}_{name}"] = float(v)
            row[f"rmse{h}_mean"] = float(np.mean(rmse[h]))
        rows.append(row)
        _say(f"  {tool:<10} Polynomial({deg}) N={row['n_lift']:<3} fit {row['fit_ms']:8.1f} ms  " + "  ".join(
            f"{h}-step RMSE {row[f'rmse{h}_mean']:.4f}" for h in horizons) + (f"  ({note})" if note else ""))

    for deg in a.degrees:
        times, model = [], None
        for _ in range(a.fit_repeats):
            t0 = time.perf_counter()
            model = kc.KoopmanModel(kc.Polynomial(deg)).fit(train, goal=env.goal)
            times.append(time.perf_counter() - t0)
        score("koopctl", deg, model, float(np.median(times)))
        try:
            fits = [peers.fit_pykoop_edmd(train, order=deg) for _ in range(a.fit_repeats)]
            pk = fits[-1]
            X = np.vstack(test.states)
            same = peers.feature_mismatch(pk.lift(X), model.dictionary_.transform(X))
            score("pykoop", deg, pk, float(np.median([f.fit_time_s for f in fits])),
                  note=f"lift equals koopctl's to {same:.1e}")
        except kc.DependencyNotInstalled as exc:
            _skip(exc)
        try:
            peers.import_peer("pykoopman")
            _say("skip: pykoopman imports here, but koopctl.peers has no pykoopman adapter yet "
                 "(pykoopman could not be installed beside koopctl's pins when it was written)")
        except kc.DependencyNotInstalled as exc:
            _skip(exc)
    df = pd.DataFrame(rows)
    a.out.mkdir(parents=True, exist_ok=True)
    df.to_csv(a.out / "ident.csv", index=False)
    peers.plot_ident(df, horizons, env.state_names, a.out / "ident_rmse.png",
                     title=f"Pendulum-v1: {a.episodes} training games, {a.test_episodes} held-out games")
    return df


# ----------------------------------------------------------------------------------- learning
def _rl_curves(env, a) -> dict[str, pd.DataFrame]:
    """SAC / TD3 learning curves: read from <out>/rl_learning_curves.csv when made with these
    settings, else trained (and written there)."""
    path = a.out / "rl_learning_curves.csv"
    tag = json.dumps({"evaluation": a.eval_seeds, "steps": a.rl_steps, "every": a.curve_every,
                      "seed": 0, "hyperparams": a.rl_hyperparams}, sort_keys=True)
    old = pd.read_csv(path) if path.is_file() and not a.quick else pd.DataFrame()
    curves = {}
    try:
        peers.import_peer("stable-baselines3")
    except kc.DependencyNotInstalled as exc:
        _skip(exc)
        return {algo: g.drop(columns=["algo", "settings"]) for algo, g in old.groupby("algo")
                if algo in a.rl_algos and (g.settings == tag).all()} if len(old) else {}
    for algo in a.rl_algos:
        g = old[(old.algo == algo) & (old.settings == tag)] if len(old) else old
        if len(g) and not a.retrain_rl:
            _say(f"{algo.upper()} learning curve: read {path}")
            curves[algo] = g.drop(columns=["algo", "settings"])
            continue
        t0 = time.perf_counter()
        curves[algo] = peers.rl_learning_curve(
            env, algo, a.rl_steps, a.curve_every, a.eval_seeds, seed=0,
            hyperparams=a.rl_hyperparams, episode_steps=60 if a.quick else None,
            progress=not a.no_progress)
        _say(f"{algo.upper()} learning curve: trained and evaluated in {time.perf_counter() - t0:.0f} s")
    if curves:
        keep = old[~old.algo.isin(list(curves))] if len(old) else old
        new = pd.concat([keep] + [c.assign(algo=k, settings=tag) for k, c in curves.items()],
                        ignore_index=True)
        a.out.mkdir(parents=True, exist_ok=True)
        new.to_csv(path, index=False)
    return curves


def run_learning(env, a) -> pd.DataFrame:
    from koopctl.learning import plot_learning_curves

    curves = {}
    ddpg = ROOT / "models" / "pendulum_ddpg" / "learning_curve.csv"
    if ddpg.is_file():
        curves["DDPG (SB3, RL Zoo)"] = pd.read_csv(ddpg).drop(columns=["settings"])
    for algo, c in _rl_curves(env, a).items():
        curves[f"{algo.upper()} (SB3, RL Zoo)"] = c
    fig = ROOT / "docs" / "figures" / "learning"
    for f in ("learning_curve.csv", "dkrc_nmpc30_learning_curve.csv"):
        if (fig / f).is_file():
            h = pd.read_csv(fig / f)
            for (learner, seed), g in h.groupby(["learner", "seed"], sort=False):
                curves[f"koopctl: {learner}"] = g.reset_index(drop=True)
    rows = []
    samples = sorted({int(s) for c in curves.values() for s in c["env_samples"]})
    for label, c in curves.items():
        for s in samples:
            at = c[c.env_samples == s]
            if len(at):
                r = at.iloc[0]
                rows.append({"method": label, "env_samples": s,
                             **{k: float(r[k]) for k in ("return_reset", "success_reset", "return_hanging",
                                                         "success_hanging") if k in r}})
    eq = pd.DataFrame(rows)
    a.out.mkdir(parents=True, exist_ok=True)
    pd.concat([c.assign(method=k) for k, c in curves.items()], ignore_index=True).to_csv(
        a.out / "learning_curves.csv", index=False)
    eq.to_csv(a.out / "learning_at_equal_samples.csv", index=False)
    plot_learning_curves(curves, a.out / "learning_curves.png", references={"target −150": -150.0},
                         title="Pendulum-v1: koopctl's learner and SB3 agents, return against environment samples\n"
                               "(reset seeds 0–49, hanging seeds 0–19)")
    common = [s for s in (2000, 4000, 6000) if (eq.env_samples == s).sum() > 1]
    with pd.option_context("display.width", 200, "display.float_format", "{:.4g}".format):
        _say(eq[eq.env_samples.isin(common)].to_string(index=False))
    return eq


# ---------------------------------------------------------------------------------------- main
def main(argv=None) -> dict:
    a = parse_args(argv)
    env = kc.make_env("Pendulum-v1")
    out = {}
    for part, fn in (("mpc", run_mpc), ("ident", run_ident), ("learning", run_learning)):
        if part in a.parts:
            _say(f"== {part}")
            load0, t0, c0 = os.getloadavg(), time.perf_counter(), time.process_time()
            out[part] = fn(env, a)
            run = {"part": part, "args": {k: str(v) for k, v in vars(a).items()},
                   "commit": (kc.io.source_commit() or "unknown"), "peers": peers.peer_versions(),
                   "versions": kc.io.package_versions(),
                   "wall_s": round(time.perf_counter() - t0, 1),
                   "process_cpu_s": round(time.process_time() - c0, 1),
                   "loadavg_before": load0, "loadavg_after": os.getloadavg(),
                   "cpu_count": os.cpu_count()}
            a.out.mkdir(parents=True, exist_ok=True)
            (a.out / f"run_{part}.json").write_text(json.dumps(run, indent=2, default=str))
            _say(f"== {part}: {run['wall_s']:.0f} s ({run['process_cpu_s']:.0f} s CPU)")
    _say(f"wrote {a.out}")
    return out


if __name__ == "__main__":
    main(sys.argv[1:])
