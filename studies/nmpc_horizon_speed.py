"""NonlinearMPC's time per step against the horizon: interpreted and compiled, side by side in one run.

    python studies/nmpc_horizon_speed.py --out docs/figures/nmpc_horizon_speed   # a few minutes
    python studies/nmpc_horizon_speed.py --no-compile --horizons 30 60 90        # interpreted only
    python studies/nmpc_horizon_speed.py --quick --out /tmp/speed_smoke          # seconds

Rows: ``NonlinearMPC`` (its defaults: the real-time iteration, DAQP) on ``--model`` (default the
long-horizon bilinear DKRC pendulum lift) at every ``--horizons`` L, with the preset's Q, R and
torque bounds, built interpreted and (unless ``--no-compile``) with ``compile=True``. Every build
runs the same episodes (``koopctl.rollout`` in the real environment, seeds 0 .. episodes−1 of
``--start``), alternating build by build within each seed so that all see the same machine load.
Per call: the thread CPU time of the controller call. The first call of an episode (several
initial plans iterated) is reported apart from the warm calls.

Where an interpreted warm call's time goes: at every ``--every``-th state of the interpreted
episodes the real-time iteration's Functions are timed on their own from the plan the call
started from (the linearisation, condensing and QP in one Function, ``transcription.function``,
and of it the stage linearisations along the rollout alone, the mapped
``ocp.linearisations()`` Function; one line-search trial, ``transcription.objective``); the rest
of the call is Python.

Writes into ``--out``: ``steps.csv`` (one row per call), ``summary.csv`` (per horizon and build:
median, p90 and first-call CPU ms, mean return; with the compiled build the speed-up of the
medians), ``parts.csv`` (per horizon: median ms of each part), ``nmpc_horizon_speed.png`` (median
ms against L) and ``run.json`` (arguments, the koopctl commit, versions, load average before and
after).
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

import numpy as np
import pandas as pd

import koopctl as kc

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=ROOT / "models" / "pendulum_dkrc_bilinear_long")
    p.add_argument("--horizons", type=int, nargs="+", default=[30, 60])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default the env's 200)")
    p.add_argument("--start", default="hanging", choices=("reset", "hanging", "near_upright"))
    p.add_argument("--every", type=int, default=10, help="time the parts at every k-th state")
    p.add_argument("--no-compile", action="store_true", help="interpreted builds only")
    p.add_argument("--out", type=Path, default=ROOT / "results" / "nmpc_horizon_speed")
    p.add_argument("--quick", action="store_true", help="tiny settings (seconds)")
    a = p.parse_args(argv)
    if a.quick:
        a.horizons, a.episodes, a.steps, a.every, a.no_compile = [5, 10], 1, 12, 4, True
        a.model = ROOT / "models" / "pendulum_dkrc_bilinear"
    return a


class _Timed:
    """The controller, recording each call's thread CPU time and the OCP state and plan it started from."""

    def __init__(self, ctrl, keep_states: bool):
        self.ctrl, self.keep = ctrl, keep_states
        self.cpu_ms: list[float] = []
        self.starts: list[tuple] = []

    def reset(self):
        self.ctrl.reset()

    def __call__(self, x):
        plan = self.ctrl.plan_
        if self.keep and plan is not None:
            self.starts.append((np.asarray(x, dtype=float).copy(), self.ctrl.model.lift(np.asarray(x, dtype=float)),
                                plan[1] - self.ctrl.model.u0_))
        c0 = time.thread_time()
        u = self.ctrl(x)
        self.cpu_ms.append(1e3 * (time.thread_time() - c0))
        return u


def _median_ms(f, repeats: int = 5) -> float:
    ts = []
    for _ in range(repeats):
        c0 = time.thread_time()
        f()
        ts.append(time.thread_time() - c0)
    return 1e3 * float(np.median(ts))


def main(argv=None) -> pd.DataFrame:
    a = parse_args(argv)
    env = kc.make_env("Pendulum-v1")
    model = kc.load(a.model)
    load_before = os.getloadavg()
    builds = {}
    for L in a.horizons:
        for compiled in ([False] if a.no_compile else [False, True]):
            t0 = time.perf_counter()
            ctrl = kc.NonlinearMPC(model, L, env.Q, env.R, env.bounds, compile=compiled)
            builds[L, compiled] = (ctrl, time.perf_counter() - t0)
    rows, returns = [], {}
    timed = {k: _Timed(c, keep_states=not k[1]) for k, (c, _) in builds.items()}
    for seed in range(a.episodes):
        for key, t in timed.items():
            t.reset()
            first = len(t.cpu_ms)
            ep = kc.rollout(env, t, seed=seed, steps=a.steps, start=a.start)
            returns.setdefault(key, []).append(float(np.sum(ep["rewards"])))
            for step, ms in enumerate(t.cpu_ms[first:]):
                rows.append({"horizon": key[0], "compiled": key[1], "seed": seed, "step": step,
                             "cpu_ms": ms})
    steps = pd.DataFrame(rows)
    summary, parts = [], []
    for (L, compiled), (ctrl, build_s) in builds.items():
        d = steps[(steps.horizon == L) & (steps.compiled == compiled)]
        warm = d[d.step > 0]
        summary.append({"horizon": L, "compiled": compiled and bool(ctrl.compiled_),
                        "median_cpu_ms": warm.cpu_ms.median(), "p90_cpu_ms": warm.cpu_ms.quantile(0.9),
                        "first_cpu_ms": d[d.step == 0].cpu_ms.median(),
                        "mean_return": float(np.mean(returns[L, compiled])),
                        "build_s": round(build_s, 1)})
        if compiled:
            continue
        tr = ctrl.transcription
        lin = ctrl.ocp.linearisations()["functions"][0].mapaccum("rollout_linearisation", L, [0], [0])
        qp, objective, linearise = [], [], []
        for x, z, W in timed[L, False].starts[:: a.every]:
            Wt = np.ascontiguousarray(W.T)
            qp.append(_median_ms(lambda: tr.function(z, Wt)))
            linearise.append(_median_ms(lambda: lin(z, Wt)))
            objective.append(_median_ms(lambda: tr.objective(z, Wt)))
        call = summary[-1]["median_cpu_ms"]
        parts.append({"horizon": L, "call_ms": call, "rti_function_ms": float(np.median(qp)),
                      "of_it_linearisation_ms": float(np.median(linearise)),
                      "objective_ms": float(np.median(objective)),
                      "python_and_rest_ms": call - float(np.median(qp)) - float(np.median(objective))})
    summary = pd.DataFrame(summary)
    if not a.no_compile:
        for L in a.horizons:
            s = summary[summary.horizon == L].set_index("compiled").median_cpu_ms
            if len(s) == 2:
                summary.loc[summary.horizon == L, "speedup"] = s.iloc[0] / s.iloc[1]
    parts = pd.DataFrame(parts)
    a.out.mkdir(parents=True, exist_ok=True)
    steps.to_csv(a.out / "steps.csv", index=False)
    summary.to_csv(a.out / "summary.csv", index=False)
    parts.to_csv(a.out / "parts.csv", index=False)
    _figure(summary, a.out / "nmpc_horizon_speed.png")
    (a.out / "run.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(a).items()}, "commit": kc.io.source_commit(),
         "versions": kc.io.package_versions(),
         "loadavg_before": load_before, "loadavg_after": os.getloadavg()}, indent=2))
    with pd.option_context("display.width", 160, "display.float_format", "{:.3g}".format):
        print(summary.to_string(index=False))
        print(parts.to_string(index=False))
    print(f"wrote {a.out / 'summary.csv'}")
    return summary


def _figure(summary, path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6))
    for compiled, g in summary.groupby("compiled"):
        g = g.sort_values("horizon")
        ax.plot(g.horizon, g.median_cpu_ms, marker="o",
                label="compiled" if compiled else "interpreted")
    ax.set_xlabel("horizon L (steps)")
    ax.set_ylabel("median CPU ms per step")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main(sys.argv[1:])
