"""Controller benchmark on Pendulum-v1: DMD / EDMD-RBF / DKRC × LQR / LinearMPC / NonlinearMPC,
plus the true-model oracle, all in one run on the same seeds; and the QP plugins measured.

    python studies/controller_benchmark.py                  # the full benchmark (about an hour)
    python studies/controller_benchmark.py --quick          # seconds, for the tests
    python studies/controller_benchmark.py --out results/controller_benchmark --episodes 50

Rows (``koopctl.evaluate`` in the real gymnasium environment, every row on the same seeds):

- models: DMD (``Identity``), EDMD (``RBF(21)`` + state, N = 24) and EDMD-poly
  (``Polynomial(2)``, N = 9) fitted here on ``--data-episodes`` games of 200 steps collected
  with ``koopctl.collect`` (seed ``--seed``), in each model form of ``--forms`` (linear rows are
  named ``DMD``, bilinear rows ``DMD bilinear``), and DKRC loaded from ``--dkrc`` (default
  ``models/pendulum_dkrc``) and, bilinear, from ``--dkrc-bilinear`` (default
  ``models/pendulum_dkrc_bilinear``) when those folders exist;
- controllers: ``LQR`` (saturated), ``LinearMPC`` (condensed QP, default solver; one
  time-varying QP per sample on a bilinear model) and ``NonlinearMPC`` (default mode:
  real-time iteration; on a bilinear model the default lifted prediction), horizon
  ``--horizon``, the preset's Q, R and torque bounds, each with its defaults;
- extra bilinear rows: ``LinearMPC (schedule=frozen)`` for every bilinear model, and
  ``NonlinearMPC (prediction=relift)`` for bilinear DKRC (the state re-lifted every stage);
- extra DKRC rows, all with ``terminal="stage"`` (Q on the final state error; the default
  lifted-DARE terminal weight is dominated by a weakly controllable lifted mode of this model):
  ``NonlinearMPC`` at ``--horizon``, at the horizons ``--extra-nmpc-horizons`` (default 60),
  and in ``"converged"`` mode (IPOPT to convergence, the reference for the real-time
  iteration; single shooting, exact Hessian) on the first ``--converged-episodes`` seeds of
  each start (default 2; its ``episodes`` column says how many);
- goal-weighted rows (``--goal-widths``; none with ``--goal-widths`` and no value): each model
  refitted by ``KoopmanModel(..., goal_width=w)`` (the same lift and u0, A and B by least
  squares weighted towards the goal), with ``LQR`` and ``LinearMPC``. The width is chosen per
  model among ``--goal-widths`` by the LQR success rate (then mean return) on near-upright
  starts with the seeds ``--select-seeds`` (1000 .. 1049, disjoint from the evaluation seeds);
  the choice and every candidate's score are in ``run.json``;
- the linear reference: the exact linearisation of Pendulum-v1 at the top in (θ, θ̇), with
  ``LQR`` and ``LinearMPC`` on the same Q, R and bounds: what a perfect linear predictor can do;
- the oracle: ``OracleMPC`` (true model, the env's cost, horizon ``--oracle-horizon``), and
  reference rows ``OracleMPC (cost=..., L=...)`` for every other combination of
  ``--oracle-costs`` (``env``: the env's exact cost; ``preset``: the Koopman controllers' own
  cost, the preset's Q and R on the state error) and ``--oracle-horizons``: what a perfect model
  does with that cost and horizon.

Starts: ``reset`` (gymnasium's, seeds 0 .. episodes−1), ``hanging`` (θ = π ± 0.1 at rest, seeds
0 .. hanging−1) and ``near_upright`` (|θ| ≤ 0.5, |θ̇| ≤ 1, seeds 0 .. episodes−1), each shifted
by ``--seed-offset`` (100: a second seed set, 100 .. 149 and 100 .. 119).

Latency is reported twice: ``median_solve_ms`` is the controllers' own ``last_solve_time`` (wall
time of the call, what ``evaluate`` records) and ``median_cpu_ms`` the thread CPU time of the
same calls. On a shared machine the two differ (the CPU time is what the computation costs;
the wall time adds waiting for a core); the load average is recorded in ``run.json``.

The QP table (``qp_solvers.csv``; skip with ``--skip-solvers``) solves the DKRC (else EDMD)
model's condensed QP at horizon ``--horizon`` along ten closed-loop trajectories (five from
``reset``, five from ``near_upright``, warm, in order) with every QP plugin this CasADi build
ships (success = plugin status and the box-QP certificate; |du| only over successful solves), and (not with ``--quick``) the sparse multiple-shooting QP of the same
problem from five of the states with HPIPM, FATROP, OSQP (capped at 10 000 iterations), qpOASES
and DAQP, comparing every answer with qpOASES on the condensed QP (an exact active-set method):
median and max time, success rate, largest box-QP optimality residual and largest input
difference.

Writes into ``--out``: ``episodes.csv`` (one row per episode), ``summary.csv`` (one row per
model × controller × start: mean return, success rate, median/max solve ms, median CPU ms, ratio
of the median latency to the oracle's, failures and bound violations), ``targets.csv`` (the
issue's targets, measured), ``qp_solvers.csv``, ``controller_benchmark.png`` and ``run.json``
(arguments, seeds, models, package versions, load average).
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
from koopctl.io import package_versions

ROOT = Path(__file__).resolve().parents[1]
STARTS = ("reset", "hanging", "near_upright")
CONTROLLERS = ("LQR", "LinearMPC", "NonlinearMPC")


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "controller_benchmark")
    p.add_argument("--quick", action="store_true", help="tiny settings, for the tests")
    p.add_argument("--episodes", type=int, default=50, help="seeds for 'reset' and 'near_upright'")
    p.add_argument("--hanging", type=int, default=20, help="seeds for 'hanging'")
    p.add_argument("--steps", type=int, default=None, help="steps per episode (env default 200)")
    p.add_argument("--horizon", type=int, default=30, help="horizon of LinearMPC and NonlinearMPC")
    p.add_argument("--oracle-horizon", type=int, default=60)
    p.add_argument("--oracle-horizons", nargs="*", type=int, default=[],
                   help="extra oracle rows at these horizons (each cost of --oracle-costs)")
    p.add_argument("--oracle-costs", nargs="+", default=["env"], choices=["env", "preset"],
                   help="costs of the extra oracle rows")
    p.add_argument("--data-episodes", type=int, default=100, help="games collected for DMD/EDMD")
    p.add_argument("--rbf-centers", type=int, default=21)
    p.add_argument("--seed", type=int, default=0, help="seed of the data collection and RBF centres")
    p.add_argument("--dkrc", type=Path, default=ROOT / "models" / "pendulum_dkrc")
    p.add_argument("--dkrc-bilinear", type=Path, default=ROOT / "models" / "pendulum_dkrc_bilinear")
    p.add_argument("--models", nargs="+", default=["DMD", "EDMD", "EDMD-poly", "DKRC"],
                   choices=["DMD", "EDMD", "EDMD-poly", "DKRC"])
    p.add_argument("--forms", nargs="+", default=["linear", "bilinear"],
                   choices=sorted(kc.FORM_REGISTRY), help="model forms of every model")
    p.add_argument("--seed-offset", type=int, default=0,
                   help="first evaluation seed of every start (100: the second seed set)")
    p.add_argument("--controllers", nargs="+", default=list(CONTROLLERS))
    p.add_argument("--starts", nargs="+", default=list(STARTS), choices=STARTS)
    p.add_argument("--extra-nmpc-horizons", nargs="*", type=int, default=[60],
                   help="extra DKRC + NonlinearMPC rows at these horizons")
    p.add_argument("--converged-episodes", type=int, default=2,
                   help="DKRC + NonlinearMPC in 'converged' mode (IPOPT) on the first K seeds of "
                        "each start (0: no such row); about 0.4 s per step")
    p.add_argument("--goal-widths", nargs="*", type=float, default=[0.3, 0.5, 0.7, 1.0, 1.5],
                   help="candidate goal_width of the goal-weighted rows (none: no such rows)")
    p.add_argument("--select-seeds", type=int, default=50,
                   help="near-upright seeds 1000 .. 1000+K-1 that choose the goal width")
    p.add_argument("--no-linear-reference", action="store_true")
    p.add_argument("--no-oracle", action="store_true")
    p.add_argument("--skip-solvers", action="store_true", help="do not measure the QP plugins")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.hanging, a.steps = 2, 1, 25
        a.horizon, a.oracle_horizon = 8, 15
        a.data_episodes, a.rbf_centers = 8, 6
        a.extra_nmpc_horizons, a.converged_episodes = [12], 1
        a.goal_widths, a.select_seeds = a.goal_widths[-2:], 2
    return a


# ----------------------------------------------------------------------------------- models
def form_name(name: str, form: str) -> str:
    """Row name of a model in a form: 'DMD' (linear), 'DMD bilinear'."""
    return name if form == "linear" else f"{name} {form}"


def build_models(a, env) -> dict[str, kc.KoopmanModel]:
    models: dict[str, kc.KoopmanModel] = {}
    lifts = {"DMD": lambda: kc.Identity(),
             "EDMD": lambda: kc.RBF(n_centers=a.rbf_centers, random_state=a.seed),
             "EDMD-poly": lambda: kc.Polynomial(2)}
    need_data = any(m in a.models for m in lifts)
    data = None
    if need_data or a.goal_widths:
        data = kc.collect(env, episodes=a.data_episodes, steps=200 if not a.quick else 60,
                          seed=a.seed)
    for name in [n for n in a.models if n in lifts]:
        for form in a.forms:
            models[form_name(name, form)] = kc.KoopmanModel(lifts[name](), form=form).fit(
                data, env.goal)
    if "DKRC" in a.models:
        for form, path in (("linear", a.dkrc), ("bilinear", a.dkrc_bilinear)):
            if form not in a.forms:
                continue
            if (path / "model.json").exists():
                models[form_name("DKRC", form)] = kc.load(path)
            else:
                print(f"no DKRC model at {path}; skipping the {form} DKRC rows", file=sys.stderr)
    SELECTION.clear()
    if a.goal_widths:
        for name in [n for n in models if n in ("DMD", "EDMD", "DKRC")]:
            models[f"{name} (goal-weighted)"] = goal_weighted(models[name], data, a, env, name)
    return models


SELECTION: dict = {}  # model -> the goal-width candidates and their scores (into run.json)


def goal_weighted(model, data, a, env, name):
    """The model's lift and u0 refitted with goal weights; the width chosen on other seeds.

    DKRC was trained on its own split of the paper's data (``models/pendulum_dkrc``); the refit
    uses the same collection as DMD and EDMD (seed ``--seed``), which for the shipped DKRC
    model is the data it was trained on (seed 0, 100 games) when ``--data-episodes`` is 100.
    """
    scores, fitted = [], {}
    for w in a.goal_widths:
        m = fitted[w] = kc.KoopmanModel(model.dictionary, u0=model.u0_, goal_width=w).fit(
            data, env.goal)
        try:
            df = kc.evaluate(env, kc.LQR(m, env.Q, env.R, bounds=env.bounds),
                             seeds=range(1000, 1000 + a.select_seeds), start="near_upright",
                             steps=a.steps, progress=False)
            scores.append({"goal_width": w, "success_rate": float(df["success"].mean()),
                           "mean_return": float(df["return"].mean())})
        except kc.SolverError as exc:  # no stabilising Riccati solution for this width
            scores.append({"goal_width": w, "success_rate": -1.0, "mean_return": -np.inf,
                           "error": str(exc).splitlines()[0]})
    best = max(scores, key=lambda r: (r["success_rate"], r["mean_return"]))
    SELECTION[name] = {"chosen_goal_width": best["goal_width"], "candidates": scores}
    print(f"{name}: goal_width {best['goal_width']} chosen on near-upright seeds 1000+ "
          f"(LQR success {best['success_rate']:.2f})", flush=True)
    return fitted[best["goal_width"]]


class LinearReference:
    """The exact linearisation of Pendulum-v1 at the top, in (θ, θ̇), as a 2-state model, and a
    controller on it that reads θ = atan2(sin θ, cos θ) from the observation."""

    def __init__(self, env, kind, a):
        A, B = kc.controllers.pendulum_linearisation(env.params)
        rng = np.random.default_rng(0)
        X = rng.normal(size=(40, 2))
        U = rng.normal(size=(40, 1))
        data = kc.Dataset.from_trajectories([np.vstack([x, A @ x + B @ u]) for x, u in zip(X, U)],
                                            [u[None, :] for u in U])
        self.model = kc.KoopmanModel(kc.Identity(), u0=np.zeros(1)).fit(data, np.zeros(2))
        Q = np.diag([env.Q[1, 1], env.Q[2, 2]])  # θ² ≈ (1 − cos θ)² + sin² θ near the top
        b = env.bounds
        self.ctrl = (kc.LQR(self.model, Q, env.R, bounds=b) if kind == "LQR" else
                     kc.LinearMPC(self.model, a.horizon, Q, env.R, bounds=b))
        self.n_lift_ = 2

    def reset(self):
        self.ctrl.reset()

    def __call__(self, x):
        return self.ctrl(np.array([np.arctan2(x[1], x[0]), x[2]]))

    def __getattr__(self, name):
        return getattr(self.ctrl, name)


def make_controller(kind: str, model, a, env, horizon=None, **kw):
    b = env.bounds
    L = a.horizon if horizon is None else horizon
    if kind == "LQR":
        return kc.LQR(model, env.Q, env.R, bounds=b)
    if kind == "LinearMPC":
        return kc.LinearMPC(model, L, env.Q, env.R, bounds=b, **kw)
    if kind == "NonlinearMPC":
        return kc.NonlinearMPC(model, L, env.Q, env.R, bounds=b, **kw)
    raise ValueError(f"unknown controller {kind!r}; choose from {CONTROLLERS}")


def seeds_for(start: str, a, limit=None) -> list[int]:
    n = a.hanging if start == "hanging" else a.episodes
    return list(range(a.seed_offset, a.seed_offset + (n if limit is None else min(n, limit))))


def jobs_for(a, models) -> list[dict]:
    """(model, row label, controller factory, horizon, seed limit) of every row."""
    jobs = [dict(model=name, label=kind, make=(lambda k=kind, m=models[name]:
                                                   make_controller(k, m, a, ENV[0])),
                 horizon=np.nan if kind == "LQR" else a.horizon, limit=None)
            for name in models for kind in a.controllers
            if not (name.endswith("(goal-weighted)") and kind == "NonlinearMPC")]
    for name, model in models.items():
        if model.is_linear or "LinearMPC" not in a.controllers:
            continue
        jobs.append(dict(model=name, label="LinearMPC (schedule=frozen)", horizon=a.horizon,
                         limit=None, make=lambda m=model: make_controller(
                             "LinearMPC", m, a, ENV[0], schedule="frozen")))
        if name.startswith("DKRC") and "NonlinearMPC" in a.controllers:
            jobs.append(dict(model=name, label="NonlinearMPC (prediction=relift)",
                             horizon=a.horizon, limit=None, make=lambda m=model: make_controller(
                                 "NonlinearMPC", m, a, ENV[0], prediction="relift")))
    if not a.no_linear_reference:
        jobs += [dict(model="exact linearisation", label=kind, limit=None,
                      horizon=np.nan if kind == "LQR" else a.horizon,
                      make=lambda k=kind: LinearReference(ENV[0], k, a))
                 for kind in ("LQR", "LinearMPC")]
    if "DKRC" in models:
        m = models["DKRC"]
        st = dict(terminal="stage")
        jobs.append(dict(model="DKRC", label="NonlinearMPC (terminal=stage)", horizon=a.horizon,
                         limit=None,
                         make=lambda: make_controller("NonlinearMPC", m, a, ENV[0], **st)))
        for L in a.extra_nmpc_horizons:
            jobs.append(dict(model="DKRC", label=f"NonlinearMPC (terminal=stage, L={L})",
                             horizon=L, limit=None,
                             make=lambda L=L: make_controller("NonlinearMPC", m, a, ENV[0], L,
                                                              **st)))
        if a.converged_episodes > 0:
            jobs.append(dict(model="DKRC", label="NonlinearMPC (terminal=stage, converged IPOPT)",
                             horizon=a.horizon, limit=a.converged_episodes,
                             make=lambda: make_controller("NonlinearMPC", m, a, ENV[0],
                                                          mode="converged", **st)))
    if not a.no_oracle:
        jobs.append(dict(model="true model", label="OracleMPC", horizon=a.oracle_horizon,
                         limit=None, make=lambda: kc.OracleMPC(ENV[0], horizon=a.oracle_horizon)))
        for cost in a.oracle_costs:
            for L in sorted(set(a.oracle_horizons) | ({a.oracle_horizon} if cost != "env" else set())):
                if cost == "env" and L == a.oracle_horizon:
                    continue
                jobs.append(dict(model="true model", label=f"OracleMPC (cost={cost}, L={L})",
                                 horizon=L, limit=None,
                                 make=lambda L=L, c=cost: kc.OracleMPC(ENV[0], horizon=L, cost=c)))
    return jobs


ENV: list = []  # the preset, shared by the factories above


# ----------------------------------------------------------------------------------- runs
def run_rows(a, env, models) -> pd.DataFrame:
    ENV[:] = [env]
    rows = []
    for job in jobs_for(a, models):
        name, kind = job["model"], job["label"]
        t0 = time.perf_counter()
        ctrl = job["make"]()
        build_s = time.perf_counter() - t0
        for start in a.starts:
            timed = kc.controllers.TimedController(ctrl)
            df = kc.evaluate(env, timed, seeds=seeds_for(start, a, job["limit"]), start=start,
                             steps=a.steps, progress=not a.no_progress)
            cpu = np.asarray(timed.cpu_ms)
            df.insert(0, "model", name)
            df.insert(1, "controller", kind)
            df["N"] = models[name].n_lift_ if name in models else np.nan
            df["horizon"] = job["horizon"]
            df["build_s"] = build_s
            # per-episode CPU medians, aligned with evaluate's rows
            lens = df["steps"].to_numpy()
            edges = np.concatenate([[0], np.cumsum(lens)])
            df["median_cpu_ms"] = [float(np.median(cpu[edges[i]:edges[i + 1]]))
                                   for i in range(len(lens))]
            df["max_cpu_ms"] = [float(np.max(cpu[edges[i]:edges[i + 1]])) for i in range(len(lens))]
            rows.append(df)
            print(f"{name:10s} {kind:30s} {start:12s} return {df['return'].mean():8.1f}  success "
                  f"{df['success'].mean():.2f}  median {df['median_solve_ms'].median():7.3f} ms "
                  f"(cpu {df['median_cpu_ms'].median():7.3f})  failures {df['solver_failures'].sum()}",
                  flush=True)
    return pd.concat(rows, ignore_index=True)


def summarise(ep: pd.DataFrame) -> pd.DataFrame:
    g = ep.groupby(["model", "controller", "start"], sort=False)
    s = g.agg(episodes=("seed", "size"), N=("N", "first"), horizon=("horizon", "first"),
              mean_return=("return", "mean"), std_return=("return", "std"),
              success_rate=("success", "mean"), median_solve_ms=("median_solve_ms", "median"),
              max_solve_ms=("max_solve_ms", "max"), median_cpu_ms=("median_cpu_ms", "median"),
              max_cpu_ms=("max_cpu_ms", "max"), solver_failures=("solver_failures", "sum"),
              bound_violations=("bound_violations", "sum"), build_s=("build_s", "first"))
    s = s.reset_index()
    oracle = s[s["controller"] == "OracleMPC"].set_index("start")
    for col, ref in (("latency_ratio_to_oracle", "median_solve_ms"),
                     ("cpu_ratio_to_oracle", "median_cpu_ms")):
        s[col] = [row[ref] / oracle.loc[row["start"], ref] if row["start"] in oracle.index
                  else np.nan for _, row in s.iterrows()]
    return s


def targets(s: pd.DataFrame, a) -> pd.DataFrame:
    """The issue's targets, measured (nothing is relaxed here)."""

    def get(model, ctrl, start, col):
        r = s[(s["model"] == model) & (s["controller"] == ctrl) & (s["start"] == start)]
        return float(r[col].iloc[0]) if len(r) else np.nan

    stage = "NonlinearMPC (terminal=stage)"
    rows = [
        ("DKRC+NonlinearMPC mean return from reset", ">= -145",
         get("DKRC", "NonlinearMPC", "reset", "mean_return"), lambda v: v >= -145),
        ("DKRC+NonlinearMPC (terminal=stage) mean return from reset", ">= -145",
         get("DKRC", stage, "reset", "mean_return"), lambda v: v >= -145),
        ("DKRC+NonlinearMPC swing-up from hanging (success rate)", "1.0 (all starts)",
         get("DKRC", "NonlinearMPC", "hanging", "success_rate"), lambda v: v >= 1.0),
        ("DKRC+NonlinearMPC (terminal=stage) swing-up from hanging (success rate)",
         "1.0 (all starts)", get("DKRC", stage, "hanging", "success_rate"), lambda v: v >= 1.0),
        ("DKRC+LinearMPC near-upright success rate", ">= 0.95",
         get("DKRC", "LinearMPC", "near_upright", "success_rate"), lambda v: v >= 0.95),
        ("DKRC (goal-weighted)+LinearMPC near-upright success rate", ">= 0.95",
         get("DKRC (goal-weighted)", "LinearMPC", "near_upright", "success_rate"),
         lambda v: v >= 0.95),
        ("exact linearisation+LinearMPC near-upright success rate (the linear ceiling)",
         "reference", get("exact linearisation", "LinearMPC", "near_upright", "success_rate"),
         lambda v: True),
        (f"DKRC+LinearMPC median solve ms (L={a.horizon}, near_upright)", "<= 0.2",
         get("DKRC", "LinearMPC", "near_upright", "median_solve_ms"), lambda v: v <= 0.2),
        ("DKRC+NonlinearMPC median solve ms (reset)", "<= 10",
         get("DKRC", "NonlinearMPC", "reset", "median_solve_ms"), lambda v: v <= 10),
        ("DKRC+NonlinearMPC median CPU ms (reset)", "<= 10",
         get("DKRC", "NonlinearMPC", "reset", "median_cpu_ms"), lambda v: v <= 10),
        ("DKRC+NonlinearMPC (terminal=stage) median solve ms (reset)", "<= 10",
         get("DKRC", stage, "reset", "median_solve_ms"), lambda v: v <= 10),
        ("Oracle mean return from reset (reference -128.4)", "~ -128.4",
         get("true model", "OracleMPC", "reset", "mean_return"), lambda v: v >= -135),
        ("Oracle mean return from hanging (reference -295)", "~ -295",
         get("true model", "OracleMPC", "hanging", "mean_return"), lambda v: v >= -300),
    ]
    # the bilinear form (model-form issue): every bilinear model's rows
    oracle_hang = get("true model", "OracleMPC", "hanging", "mean_return")
    for name in dict.fromkeys(s["model"]):
        if not name.endswith(" bilinear"):
            continue
        lm, nm = "LinearMPC", "NonlinearMPC"
        rows += [
            (f"{name}+LinearMPC swing-up from hanging (success rate)", "1.0",
             get(name, lm, "hanging", "success_rate"), lambda v: v >= 1.0),
            (f"{name}+LinearMPC near-upright success rate", ">= 0.98",
             get(name, lm, "near_upright", "success_rate"), lambda v: v >= 0.98),
            (f"{name}+LinearMPC median solve ms (hanging)", "<= 1",
             get(name, lm, "hanging", "median_solve_ms"), lambda v: v <= 1.0),
            (f"{name}+NonlinearMPC mean return from reset", ">= -145",
             get(name, nm, "reset", "mean_return"), lambda v: v >= -145),
            (f"{name}+NonlinearMPC swing-up from hanging (success rate)", "1.0",
             get(name, nm, "hanging", "success_rate"), lambda v: v >= 1.0),
            (f"{name}+NonlinearMPC mean return from hanging", ">= 1.15 x oracle "
             f"({1.15 * oracle_hang:.0f})", get(name, nm, "hanging", "mean_return"),
             lambda v, o=oracle_hang: np.isfinite(o) and v >= 1.15 * o),
            (f"{name}+NonlinearMPC median solve ms (reset, L={a.horizon})", "<= 5",
             get(name, nm, "reset", "median_solve_ms"), lambda v: v <= 5.0),
            (f"{name}+LQR near-upright success rate", ">= 0.90",
             get(name, "LQR", "near_upright", "success_rate"), lambda v: v >= 0.90),
        ]
    return pd.DataFrame([{"target": t, "wanted": w, "measured": v,
                          "met": (bool(ok(v)) if np.isfinite(v) else None)}
                         for t, w, v, ok in rows])


# ----------------------------------------------------------------------------------- QP plugins
def qp_solvers(a, env, models) -> pd.DataFrame:
    import casadi as ca

    linear = [n for n, m in models.items() if m.is_linear]
    if not linear:
        return pd.DataFrame()
    name = "DKRC" if "DKRC" in models else linear[0]
    model = models[name]
    b = env.bounds
    # state sequences: closed-loop trajectories of LinearMPC (qpOASES) from reset and
    # near-upright starts; every plugin then solves them in order (warm, as in closed loop), and
    # each answer is compared with qpOASES's from a cold start at the same state
    ref_ctrl = kc.LinearMPC(model, a.horizon, env.Q, env.R, bounds=b, solver="qpoases")
    n_traj = 2 if a.quick else 5
    trajs = []
    for st in ("reset", "near_upright"):
        _, tr = kc.evaluate(env, ref_ctrl, seeds=range(n_traj), start=st, steps=a.steps,
                            progress=False, return_trajectories=True)
        trajs += [t["states"][:-1] for t in tr]
    ref = []
    for traj in trajs:
        r = []
        for x in traj:
            ref_ctrl.reset()
            r.append(ref_ctrl(x).copy())
        ref.append(np.array(r))
    states = [x for traj in trajs for x in traj]
    plugins = [p for p in kc.available_qp_solvers() if p not in ("hpipm", "fatrop")]
    rows = []
    for p in plugins:
        try:
            ctrl = kc.LinearMPC(model, a.horizon, env.Q, env.R, bounds=b, solver=p)
        except Exception as exc:  # noqa: BLE001 - a plugin that cannot even be built is a row too
            rows.append({"plugin": p, "formulation": "condensed", "error": str(exc).splitlines()[0]})
            continue
        ms, cpu, ok, du, res = [], [], [], [], []
        for traj, rtraj in zip(trajs, ref):
            ctrl.reset()
            for x, ur in zip(traj, rtraj):
                t0 = time.thread_time()
                u = ctrl(x)
                cpu.append(1e3 * (time.thread_time() - t0))
                ms.append(1e3 * ctrl.last_solve_time)
                ok.append(ctrl.last_success)
                du.append(float(np.abs(u - ur).max()) if ctrl.last_success else np.nan)
                res.append(ctrl.last_kkt_residual)
        rows.append({"plugin": p, "formulation": "condensed", "model": name, "N": model.n_lift_,
                     "horizon": a.horizon, "n_problems": len(ms),
                     "median_ms": np.median(ms), "max_ms": np.max(ms),
                     "median_cpu_ms": np.median(cpu), "success_rate": np.mean(ok),
                     "max_kkt_residual": np.nanmax(res),
                     "max_du_vs_qpoases": np.nanmax(du) if np.any(np.isfinite(du)) else np.nan})
        print(f"QP {p:10s} condensed   median {np.median(ms):8.3f} ms  success {np.mean(ok):.3f}  "
              f"max |du| {rows[-1]['max_du_vs_qpoases']:.1e}", flush=True)
    ref = np.vstack(ref)
    # the sparse multiple-shooting QP (states kept), for the structure-exploiting plugins
    fns = model.to_casadi()
    z = ca.SX.sym("z", model.n_lift_)
    v = ca.SX.sym("v", model.n_input_)
    f = ca.Function("f", [z, v], [fns["step_lifted"](z, v + ca.DM(model.u0_))])
    ocp = kc.OptimalControlProblem(f, a.horizon, model.C_.T @ env.Q @ model.C_, env.R,
                                   bounds=(b[0] - model.u0_, b[1] - model.u0_))
    lift = fns["lift"]
    sparse = () if a.quick else ("hpipm", "fatrop", "osqp", "qpoases", "daqp")
    for p in sparse:
        if not ca.has_conic(p):
            continue
        # OSQP needs ~1e5 iterations on this ill-conditioned sparse QP; cap it so a row ends
        opts = {"osqp": {"max_iter": 10000}} if p == "osqp" else None
        try:
            ms_qp = ocp.multiple_shooting(solver=p, solver_options=opts)
        except Exception as exc:  # noqa: BLE001
            rows.append({"plugin": p, "formulation": "multiple shooting",
                         "error": str(exc).splitlines()[0]})
            continue
        ms, cpu, ok, du = [], [], [], []
        for x, ur in zip(states[::max(1, len(states) // 5)][:5], ref[::max(1, len(states) // 5)][:5]):
            z0 = np.array(lift(x)).ravel()
            t0 = time.thread_time()
            sol = ms_qp.solve(z0)
            cpu.append(1e3 * (time.thread_time() - t0))
            ms.append(1e3 * sol.solve_time)
            ok.append(sol.success)
            du.append(float(np.abs(sol.W[0] + model.u0_ - ur).max()))
        rows.append({"plugin": p, "formulation": "multiple shooting", "model": name,
                     "N": model.n_lift_, "horizon": a.horizon, "n_problems": len(ms),
                     "median_ms": np.median(ms), "max_ms": np.max(ms),
                     "median_cpu_ms": np.median(cpu), "success_rate": np.mean(ok),
                     "max_kkt_residual": np.nan, "max_du_vs_qpoases": np.max(du)})
        print(f"QP {p:10s} multi-shoot median {np.median(ms):8.3f} ms  success {np.mean(ok):.2f}  "
              f"max |du| {np.max(du):.1e}", flush=True)
    return pd.DataFrame(rows)


# ----------------------------------------------------------------------------------- figure
def figure(s: pd.DataFrame, out: Path) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    starts = [st for st in STARTS if st in set(s["start"])]
    s = s.copy()
    s["row"] = np.where(s["controller"] == "OracleMPC", "Oracle",
                        s["model"] + " + " + s["controller"])
    order = list(dict.fromkeys(s["row"]))
    fig, axes = plt.subplots(1, 2, figsize=(12, 0.45 * len(order) + 1.8),
                             gridspec_kw={"width_ratios": [2, 1]})
    y = np.arange(len(order))
    h = 0.8 / len(starts)
    for i, st in enumerate(starts):
        d = s[s["start"] == st].set_index("row").reindex(order)
        axes[0].barh(y + i * h, d["mean_return"], height=h, label=st)
    axes[0].set_yticks(y + 0.4 - h / 2, order)
    axes[0].invert_yaxis()
    axes[0].set_xlabel("mean return (higher is better)")
    axes[0].legend(title="start", loc="lower left", fontsize=8)
    lat = s.groupby("row", sort=False)[["median_solve_ms", "median_cpu_ms"]].median().reindex(order)
    axes[1].barh(y - 0.2, lat["median_solve_ms"], height=0.4, label="wall (last_solve_time)")
    axes[1].barh(y + 0.2, lat["median_cpu_ms"], height=0.4, label="thread CPU")
    axes[1].set_xscale("log")
    axes[1].set_yticks(y, [""] * len(order))
    axes[1].invert_yaxis()
    axes[1].set_xlabel("median latency per step (ms, log)")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    path = out / "controller_benchmark.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main(argv=None) -> int:
    a = parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    load0 = os.getloadavg()
    t0 = time.time()
    env = kc.make_env("Pendulum-v1")
    models = build_models(a, env)
    ep = run_rows(a, env, models)
    ep.to_csv(a.out / "episodes.csv", index=False)
    s = summarise(ep)
    s.to_csv(a.out / "summary.csv", index=False)
    t = targets(s, a)
    t.to_csv(a.out / "targets.csv", index=False)
    if not a.skip_solvers and models:
        qp_solvers(a, env, models).to_csv(a.out / "qp_solvers.csv", index=False)
    png = figure(s, a.out)
    run = {
        "command": " ".join([Path(sys.argv[0]).name] + (argv if argv is not None else sys.argv[1:])),
        "args": {k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
        "seeds": {st: seeds_for(st, a) for st in a.starts},
        "models": {k: {"dictionary": repr(m.dictionary), "form": m.form, "N": m.n_lift_,
                       "meta": {kk: vv for kk, vv in m.meta_.items() if kk in ("seed", "episodes", "steps")}}
                   for k, m in models.items()},
        "goal_width_selection": SELECTION,
        "versions": package_versions(),
        "commit": kc.io.source_commit(),
        "cpu_count": os.cpu_count(),
        "loadavg_start": load0,
        "loadavg_end": os.getloadavg(),
        "wall_s": time.time() - t0,
    }
    (a.out / "run.json").write_text(json.dumps(run, indent=2, default=str))
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(s[["model", "controller", "start", "mean_return", "success_rate", "median_solve_ms",
                 "median_cpu_ms", "latency_ratio_to_oracle", "solver_failures"]].to_string(index=False))
        print(t.to_string(index=False))
    print(f"wrote {a.out} ({png.name})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
