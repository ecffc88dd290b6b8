"""Compiled against interpreted controllers on Pendulum-v1, side by side in one run.

    python studies/compiled_controllers.py                 # 5 episodes per row (a few minutes)
    python studies/compiled_controllers.py --quick         # seconds, for the tests
    python studies/compiled_controllers.py --episodes 10 --start hanging --out results/mine

Rows: the shipped DKRC lifts (``models/pendulum_dkrc``, linear, and
``models/pendulum_dkrc_bilinear``, bilinear; N = 24) × ``LQR``, ``LinearMPC`` and
``NonlinearMPC`` (real-time iteration) at ``--horizon`` (default 30) with the preset's Q, R and
torque bounds and each controller's defaults (QP plugin DAQP), plus ``LinearMPC`` and
``NonlinearMPC`` with ``solver="qrqp"`` (``--solvers``). Every row is built twice, interpreted
and with ``compile=True``, and both run the same episodes (``koopctl.evaluate`` in the real
environment, seeds 0 .. episodes−1 of ``--start``), alternating episode by episode so that both
see the same machine load. Per step: the thread CPU time of the controller call
(``cpu_ms``) and its wall time (``last_solve_time``).

Writes into ``--out``: ``steps.csv`` (one row per controller call: model, controller, solver,
compiled, seed, step, cpu_ms, wall_ms, u), ``summary.csv`` (per row: median CPU and wall ms of
each build, the speed-up of the medians, the median CPU time of the exported C step
(``ctrl.export``, built with :data:`koopctl.controllers.codegen.DEFAULT_FLAGS` and run by its
own ``main.c`` over the interpreted episodes' states: the step without Python), mean returns, the
largest difference of the applied inputs and of the returns between the two builds, build
seconds, cold and from the cache), ``targets.csv`` (issue 14's
targets, measured), ``qp_plugins.csv`` (:func:`koopctl.controllers.codegen.qp_codegen_support`:
which QP plugins generate code, compile, and agree with their interpreted call) and ``run.json``
(arguments, versions, compiler, flags, load average before and after).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np
import pandas as pd

import koopctl as kc
from koopctl.io import package_versions
from koopctl.controllers import codegen

ROOT = Path(__file__).resolve().parents[1]


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=ROOT / "results" / "compiled_controllers")
    p.add_argument("--episodes", type=int, default=5)
    p.add_argument("--steps", type=int, default=None, help="steps per episode (default the env's 200)")
    p.add_argument("--start", default="reset", choices=("reset", "hanging", "near_upright"))
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--controllers", nargs="*", default=["LQR", "LinearMPC", "NonlinearMPC"])
    p.add_argument("--solvers", nargs="*", default=["daqp", "qrqp"],
                   help="QP plugins for the MPC rows (LQR has none)")
    p.add_argument("--dkrc", type=Path, default=ROOT / "models" / "pendulum_dkrc")
    p.add_argument("--dkrc-bilinear", type=Path, default=ROOT / "models" / "pendulum_dkrc_bilinear")
    p.add_argument("--skip-plugins", action="store_true", help="skip the QP plugin table")
    p.add_argument("--quick", action="store_true", help="tiny settings (seconds)")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.steps, a.horizon = 1, 15, 8
        a.solvers = a.solvers[:1]
    return a


def make(kind: str, model, env, a, solver: str, compile: bool):
    Q, R, b = env.Q, env.R, env.bounds
    if kind == "LQR":
        return kc.LQR(model, Q, R, b, compile=compile)
    if kind == "LinearMPC":
        return kc.LinearMPC(model, a.horizon, Q, R, b, solver=solver, compile=compile)
    if kind == "NonlinearMPC":
        return kc.NonlinearMPC(model, a.horizon, Q, R, b, solver=solver, compile=compile)
    raise ValueError(f"unknown controller {kind!r}")


def exported_step_us(ctrl, states: np.ndarray, folder: Path) -> float:
    """Median CPU µs per call of the exported C step (``ctrl.export``), built with the compiler's
    optimising flags, run over ``states`` (T, n) by its own ``main.c`` (plan fed back)."""
    ctrl.export(folder)
    libs = (folder / "build_args.txt").read_text().split()
    subprocess.run([codegen.find_compiler(), *codegen.DEFAULT_FLAGS, "-o", "step", "main.c",
                    "koopctl_step.c", *libs], cwd=folder, check=True, capture_output=True)
    text = "\n".join(" ".join("%.17g" % v for v in x) for x in states) + "\n"
    r = subprocess.run(["./step", "--time"], cwd=folder, input=text, capture_output=True, text=True,
                       check=True)
    return float(r.stderr.split("median_us")[1].split()[0])


def run(a: argparse.Namespace) -> dict[str, pd.DataFrame]:
    a.out.mkdir(parents=True, exist_ok=True)
    env = kc.make_env("Pendulum-v1")
    load0 = os.getloadavg()
    models = [(name, kc.load(path)) for name, path in (("DKRC", a.dkrc), ("DKRC bilinear", a.dkrc_bilinear))
              if (Path(path) / "model.json").exists()]
    steps_rows, summary = [], []
    seeds = list(range(a.episodes))
    for mname, model in models:
        for kind in a.controllers:
            for solver in (["-"] if kind == "LQR" else a.solvers):
                t0 = time.perf_counter()
                interp = kc.controllers.TimedController(make(kind, model, env, a, solver, False))
                t_int = time.perf_counter() - t0
                t0 = time.perf_counter()
                comp = kc.controllers.TimedController(make(kind, model, env, a, solver, True))
                t_comp = time.perf_counter() - t0
                t0 = time.perf_counter()
                make(kind, model, env, a, solver, True)    # the same again: the cached libraries
                t_cached = time.perf_counter() - t0
                rets, inputs = {False: [], True: []}, {False: [], True: []}
                states = []
                for seed in seeds:
                    for flag, ctrl in ((False, interp), (True, comp)):
                        n0 = len(ctrl.cpu_ms)
                        df, trajs = kc.evaluate(env, ctrl, seeds=[seed], start=a.start, steps=a.steps,
                                                progress=False, return_trajectories=True)
                        U = np.asarray(trajs[0]["inputs"], dtype=float)
                        if not flag:
                            states.append(np.asarray(trajs[0]["states"], dtype=float)[:-1])
                        rets[flag].append(float(df["return"].iloc[0]))
                        inputs[flag].append(U)
                        for k, (c, w) in enumerate(zip(ctrl.cpu_ms[n0:], ctrl.wall_ms[n0:])):
                            steps_rows.append(dict(model=mname, controller=kind, solver=solver,
                                                   compiled=flag, seed=seed, step=k, cpu_ms=c,
                                                   wall_ms=w, u=float(U[k, 0])))
                du = max(float(np.abs(ui[:min(len(ui), len(uc))] - uc[:min(len(ui), len(uc))]).max())
                         for ui, uc in zip(inputs[False], inputs[True]))
                with tempfile.TemporaryDirectory(prefix="koopctl_export_") as tmp:
                    c_us = exported_step_us(interp.ctrl, np.vstack(states), Path(tmp))
                ci, cc = np.median(interp.cpu_ms), np.median(comp.cpu_ms)
                wi, wc = np.median(interp.wall_ms), np.median(comp.wall_ms)
                summary.append(dict(
                    model=mname, controller=kind, solver=solver, N=model.n_lift_,
                    horizon=np.nan if kind == "LQR" else a.horizon, episodes=len(seeds),
                    steps=len(comp.cpu_ms), compiled=comp.ctrl.compiled_,
                    compiled_parts="; ".join(comp.ctrl.compiled_parts_),
                    interp_cpu_ms=ci, compiled_cpu_ms=cc, speedup_cpu=ci / cc,
                    interp_wall_ms=wi, compiled_wall_ms=wc, speedup_wall=wi / wc,
                    exported_c_cpu_ms=c_us / 1e3,
                    interp_return=float(np.mean(rets[False])), compiled_return=float(np.mean(rets[True])),
                    max_return_diff=float(np.max(np.abs(np.subtract(rets[False], rets[True])))),
                    max_input_diff=du, build_s_interp=t_int, build_s_compiled=t_comp,
                    build_s_compiled_cached=t_cached))
                print(f"{mname:14s} {kind:12s} {solver:5s} CPU ms {ci:.3f} -> {cc:.3f} "
                      f"({ci / cc:.1f}x)  wall {wi:.3f} -> {wc:.3f}  exported C {c_us / 1e3:.3f}  "
                      f"|du| {du:.1e}  build {t_comp:.1f} s (cached {t_cached:.1f} s)", flush=True)
    steps = pd.DataFrame(steps_rows)
    summ = pd.DataFrame(summary)
    steps.to_csv(a.out / "steps.csv", index=False)
    summ.to_csv(a.out / "summary.csv", index=False)
    targets = []
    for _, r in summ.iterrows():
        if r.controller == "NonlinearMPC":
            targets.append(dict(model=r.model, solver=r.solver, target="NonlinearMPC compiled median CPU ms",
                                goal="<= 1", measured=r.compiled_cpu_ms, met=bool(r.compiled_cpu_ms <= 1)))
            targets.append(dict(model=r.model, solver=r.solver, target="NonlinearMPC speed-up (CPU medians)",
                                goal=">= 5", measured=r.speedup_cpu, met=bool(r.speedup_cpu >= 5)))
        if r.controller == "LinearMPC":
            targets.append(dict(model=r.model, solver=r.solver, target="LinearMPC speed-up (CPU medians)",
                                goal=">= 3", measured=r.speedup_cpu, met=bool(r.speedup_cpu >= 3)))
        if r.controller != "LQR":
            targets.append(dict(model=r.model, solver=r.solver, target=f"{r.controller} inputs unchanged",
                                goal="<= 1e-6", measured=r.max_input_diff, met=bool(r.max_input_diff <= 1e-6)))
    targ = pd.DataFrame(targets)
    targ.to_csv(a.out / "targets.csv", index=False)
    out = {"steps": steps, "summary": summ, "targets": targ}
    if not a.skip_plugins:
        plug = pd.DataFrame([dict(plugin=p, **r) for p, r in codegen.qp_codegen_support().items()])
        plug.to_csv(a.out / "qp_plugins.csv", index=False)
        out["plugins"] = plug
    versions = package_versions()
    run_info = dict(args={k: str(v) for k, v in vars(a).items()}, seeds=seeds, versions=versions,
                    compiler=codegen.find_compiler(), flags=list(codegen._flags()),
                    cache=str(codegen.cache_dir()), python=platform.python_version(),
                    machine=platform.machine(), loadavg_before=load0, loadavg_after=os.getloadavg())
    (a.out / "run.json").write_text(json.dumps(run_info, indent=2))
    return out


def main(argv=None) -> dict[str, pd.DataFrame]:
    a = parse_args(argv)
    if codegen.find_compiler() is None:
        raise SystemExit("no C compiler found: the compiled rows cannot be built")
    return run(a)


if __name__ == "__main__":
    main()
