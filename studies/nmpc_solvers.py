"""Converged nonlinear MPC: NonlinearMPC's SQP (mode="sqp") against IPOPT and CasADi's sqpmethod.

    python studies/nmpc_solvers.py                       # the full run (about half an hour)
    python studies/nmpc_solvers.py --quick               # seconds, for the tests
    python studies/nmpc_solvers.py --compile             # also mode="sqp" with compile=True

Every row is one model × solver, run in closed loop in the real environment (``kc.rollout``,
the same seeds for every solver), horizon ``--horizon`` (30), the preset's Q, R and input bounds,
``terminal="stage"`` for every row (the trig cart-pole state has no stabilising DARE solution):

- models: the shipped ``models/pendulum_dkrc_bilinear`` (``--dkrc-bilinear``, when it exists),
  EDMD ``RBF(--centres)`` in both forms on Pendulum-v1, and bilinear EDMD ``RBF(--centres)`` on
  CartPoleSwingUp-v0 (when its package is installed; skip with ``--skip-cartpole``), fitted here
  on ``kc.collect`` data (seed ``--seed``);
- solvers: ``rti`` (mode="rti": one Gauss–Newton step a sample, not converged; the speed
  reference), ``sqp`` (mode="sqp": the exact-Hessian SQP iterated to convergence from the
  shifted plan), ``sqp compiled`` (with ``--compile``), ``sqp gauss-newton``
  (``hessian="gauss-newton"``), ``ipopt`` (mode="converged", single shooting, exact Hessian,
  the default options), ``ipopt warm`` (the same with ``warm_start_init_point`` and
  ``mu_init=1e-4``: the shifted plan as a primal warm start) and ``sqpmethod`` (CasADi's SQP
  plugin on the same single-shooting NLP, qrqp QPs).

Per step the thread CPU time of the controller call (``cpu_ms``; the wall time is recorded too)
and its iterations (QP steps for the SQPs, NLP iterations for IPOPT and sqpmethod) are recorded;
the first sample of every episode (several initial plans, no warm start) is reported apart from
the warm samples. Writes into ``--out``: ``steps.csv`` (one row per step), ``summary.csv``
(model × solver: median and p95 CPU ms of the warm samples, first-sample ms, median / p95 / max
iterations, success rate, mean return over the complete episodes, the failed steps' statuses
with their counts (statuses differing only in numbers counted together), build seconds), ``nmpc_solvers.png`` and ``run.json`` (arguments, commit,
versions, load).

Caps, for models where a solver takes minutes a step (IPOPT on a poorly fitted cart-pole
lift): ``--ipopt-max-iter`` / ``--ipopt-max-cpu`` set IPOPT's ``max_iter`` / ``max_cpu_time``
for the ipopt rows (a capped solve is a failure, its fallback applied; the row's ``ipopt_cap``
names the cap), and ``--row-time-cap`` stops a row's episodes after that many wall seconds
(``capped``, ``steps_run`` and ``complete_episodes`` say how far it got; a cut episode has no
return).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import numpy as np
import pandas as pd

import koopctl as kc
from koopctl.controllers.base import group_statuses
from koopctl.io import package_versions

IPOPT_WARM = {"ipopt": {"warm_start_init_point": "yes", "mu_init": 1e-4,
                        "warm_start_bound_push": 1e-6, "warm_start_mult_bound_push": 1e-6}}
SOLVERS = {
    "rti": dict(mode="rti"),
    "sqp": dict(mode="sqp"),
    "sqp compiled": dict(mode="sqp", compile=True),
    "sqp gauss-newton": dict(mode="sqp", hessian="gauss-newton"),
    "sqpmethod": dict(mode="converged", solver="sqpmethod"),
    "ipopt warm": dict(mode="converged", solver_options=IPOPT_WARM),
    "ipopt": dict(mode="converged"),
}


class _OutOfTime(Exception):
    """The row's time budget (``--row-time-cap``) is spent: the episode stops here."""


class _Timed:
    """A controller wrapper that records every call's thread CPU time, wall time and status,
    and stops the row (raises :class:`_OutOfTime` before a call after the first) once
    ``budget`` wall seconds have passed since ``start()``."""

    def __init__(self, ctrl, budget=None):
        self.ctrl, self.rows, self.budget, self.t0 = ctrl, [], budget, time.perf_counter()

    def start(self):
        self.t0 = time.perf_counter()

    def out_of_time(self):
        return self.budget is not None and time.perf_counter() - self.t0 > self.budget

    def reset(self):
        self.ctrl.reset()

    def __call__(self, x):
        if self.rows and self.out_of_time():   # (every row makes at least one call)
            raise _OutOfTime
        c0, w0 = time.thread_time(), time.perf_counter()
        u = self.ctrl(x)
        self.rows.append(dict(cpu_ms=1e3 * (time.thread_time() - c0),
                              wall_ms=1e3 * (time.perf_counter() - w0),
                              iterations=self.ctrl.last_iterations, success=self.ctrl.last_success,
                              status=self.ctrl.last_status))
        return u


def _models(a):
    """(name, env, model) of every benchmark model."""
    out = []
    if not a.skip_pendulum:
        pend = kc.make_env("Pendulum-v1")
        data = kc.collect(pend, episodes=a.data_episodes, steps=200 if not a.quick else 60,
                          seed=a.seed)
        if a.dkrc_bilinear and Path(a.dkrc_bilinear).exists():
            m = kc.load(a.dkrc_bilinear)
            out.append((f"pendulum DKRC bilinear (N={m.n_lift_})", pend, m))
        for form in ("linear", "bilinear"):
            m = kc.KoopmanModel(kc.RBF(a.centres, random_state=a.seed), form=form).fit(data, pend.goal)
            out.append((f"pendulum RBF{a.centres} {form} (N={m.n_lift_})", pend, m))
    if not a.skip_cartpole:
        try:
            cp = kc.make_env("CartPoleSwingUp-v0")
        except (kc.DependencyNotInstalled, kc.UnknownEnvironmentError) as exc:
            print(f"skipping the cart-pole: {exc}")
        else:
            cdata = kc.collect(cp, episodes=a.data_episodes, steps=100, seed=a.seed)
            m = kc.KoopmanModel(kc.RBF(a.centres, random_state=a.seed), form="bilinear").fit(
                cdata, cp.goal)
            out.append((f"cart-pole RBF{a.centres} bilinear (N={m.n_lift_})", cp, m))
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="results/nmpc_solvers")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--centres", type=int, default=60)
    p.add_argument("--episodes", type=int, default=2)
    p.add_argument("--steps", type=int, default=60)
    p.add_argument("--data-episodes", type=int, default=40)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seed-offset", type=int, default=0, help="episode seeds start here")
    p.add_argument("--solvers", nargs="+", default=None, choices=list(SOLVERS))
    p.add_argument("--compile", action="store_true", help="add the 'sqp compiled' rows")
    p.add_argument("--dkrc-bilinear", default="models/pendulum_dkrc_bilinear")
    p.add_argument("--skip-cartpole", action="store_true")
    p.add_argument("--skip-pendulum", action="store_true", help="the cart-pole rows only")
    p.add_argument("--ipopt-max-iter", type=int, default=None,
                   help="IPOPT's max_iter for the ipopt rows (default: IPOPT's own, 3000)")
    p.add_argument("--ipopt-max-cpu", type=float, default=None,
                   help="IPOPT's max_cpu_time in seconds a solve for the ipopt rows")
    p.add_argument("--row-time-cap", type=float, default=None,
                   help="wall seconds per model × solver row; the row's episodes stop there")
    a = p.parse_args(argv)
    if a.quick:
        a.horizon, a.centres, a.episodes, a.steps, a.data_episodes = 8, 8, 1, 4, 6
        a.dkrc_bilinear, a.skip_cartpole = None, True
    solvers = a.solvers or [s for s in SOLVERS if s != "sqp compiled" or a.compile]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    seeds = list(range(a.seed_offset, a.seed_offset + a.episodes))
    rows, summary = [], []
    try:
        from tqdm import tqdm
    except ImportError:  # pragma: no cover
        def tqdm(x, **_):
            return x
    models = _models(a)
    if not models:
        p.error("no model to run: --skip-pendulum with the cart-pole skipped (--skip-cartpole, "
                "--quick, or its package not installed)")
    jobs = [(mn, env, m, s) for mn, env, m in models for s in solvers]
    cap, commit = _ipopt_cap(a), kc.io.source_commit()   # (the commit when the run starts)
    for mname, env, model, sname in tqdm(jobs, desc="model × solver"):
        t0 = time.perf_counter()
        kw = dict(SOLVERS[sname])
        if cap and sname.startswith("ipopt"):
            opts = kw.get("solver_options", {})
            kw["solver_options"] = {**opts, "ipopt": {**opts.get("ipopt", {}), **cap}}
        ctrl = kc.NonlinearMPC(model, a.horizon, env.Q, env.R, bounds=env.bounds,
                               terminal="stage", **kw)
        build_s = time.perf_counter() - t0
        timed = _Timed(ctrl, a.row_time_cap)
        timed.start()
        returns, capped = [], False
        for seed in seeds:
            timed.reset()
            start = len(timed.rows)
            try:
                ep = kc.rollout(env, timed, seed=seed, steps=a.steps)
                returns.append(float(np.sum(ep["rewards"])))
            except _OutOfTime:  # the row's budget is spent: this episode is cut, no return
                capped = True
            for t, r in enumerate(timed.rows[start:]):
                rows.append(dict(model=mname, solver=sname, seed=seed, t=t, **r))
            if capped:
                break
        df = pd.DataFrame([r for r in rows if r["model"] == mname and r["solver"] == sname])
        warm = df[df.t > 0] if (df.t > 0).any() else df
        fails = group_statuses(df.status[~df.success.astype(bool)])
        summary.append(dict(
            model=mname, solver=sname, horizon=a.horizon,
            median_cpu_ms=warm.cpu_ms.median(), p95_cpu_ms=warm.cpu_ms.quantile(0.95),
            max_cpu_ms=warm.cpu_ms.max(), median_wall_ms=warm.wall_ms.median(),
            first_cpu_ms=df[df.t == 0].cpu_ms.median(),
            median_iterations=warm.iterations.median(), p95_iterations=warm.iterations.quantile(0.95),
            max_iterations=int(warm.iterations.max()), success_rate=float(df.success.mean()),
            mean_return=float(np.mean(returns)) if returns else float("nan"),
            episodes=len(seeds), steps=a.steps, steps_run=len(df),
            complete_episodes=len(returns), capped=capped,
            ipopt_cap=(", ".join(f"{k}={v:g}" for k, v in cap.items())
                       if cap and sname.startswith("ipopt") else ""),
            failure_statuses="; ".join(f"{k} ×{v}" for k, v in fails.most_common()),
            build_s=build_s, compiled=bool(getattr(ctrl, "compiled_", False))))
        # written after every row, so an interrupted run keeps what it measured
        pd.DataFrame(rows).to_csv(out / "steps.csv", index=False)
        pd.DataFrame(summary).to_csv(out / "summary.csv", index=False)
    s = pd.DataFrame(summary)
    with pd.option_context("display.width", 200, "display.max_columns", 20):
        print(s[["model", "solver", "median_cpu_ms", "p95_cpu_ms", "first_cpu_ms", "median_iterations",
                 "p95_iterations", "success_rate", "mean_return", "steps_run"]].round(2).to_string(index=False))
    _plot(pd.DataFrame(rows), out / "nmpc_solvers.png", a.horizon)
    meta = dict(args=vars(a), seeds=seeds, solvers=solvers, koopctl=kc.__version__,
                platform=platform.platform(), load_average=os.getloadavg(),
                ipopt_warm_options=IPOPT_WARM, ipopt_cap=cap, commit=commit,
                versions=package_versions())
    (out / "run.json").write_text(json.dumps(meta, indent=2, default=str))
    return s


def _ipopt_cap(a):
    """IPOPT options that cap a solve (``--ipopt-max-iter``, ``--ipopt-max-cpu``), or {}."""
    cap = {}
    if a.ipopt_max_iter is not None:
        cap["max_iter"] = int(a.ipopt_max_iter)
    if a.ipopt_max_cpu is not None:
        cap["max_cpu_time"] = float(a.ipopt_max_cpu)
    return cap


def _plot(df, path, horizon):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    models = list(dict.fromkeys(df.model))
    fig, axes = plt.subplots(1, len(models), figsize=(4.2 * len(models), 3.8), squeeze=False)
    for ax, mname in zip(axes[0], models):
        d = df[(df.model == mname) & (df.t > 0)]
        names = list(dict.fromkeys(d.solver))
        ax.boxplot([d[d.solver == s].cpu_ms.clip(lower=1e-3) for s in names], whis=(5, 95),
                   showfliers=False)
        ax.set_xticks(range(1, len(names) + 1), names, rotation=60, ha="right", fontsize=8)
        ax.set_yscale("log")
        ax.axhline(50, color="r", lw=0.8, ls="--")
        ax.set_title(mname, fontsize=9)
        ax.set_ylabel(f"CPU ms per step (L = {horizon}; box 25–75 %, whiskers 5–95 %)", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
