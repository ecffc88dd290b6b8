"""Issue 18 on the shipped models: state constraints, reference tracking, offset-free control.

    python studies/constrained_tracking.py                         # every part
    python studies/constrained_tracking.py --parts velocity lander # some parts
    python studies/constrained_tracking.py --quick                 # seconds, for the tests

A thin caller of the public API: every part is one function below, registered in ``PARTS`` by
``@part``, that runs its controllers through ``kc.evaluate`` and writes ``<part>.csv`` (one row
per episode), ``<part>_summary.csv`` and ``<part>.png`` into ``--out``; ``run_<parts>.json``
records the arguments, seeds and versions. Every part runs on two seed sets (``--seed-sets``, ``--seeds``
episodes each).

- ``velocity``: Pendulum-v1 swing-up from hanging on the shipped bilinear DKRC model
  (``models/pendulum_dkrc_bilinear``) with the speed bound |θ̇| ≤ V as a hard state constraint
  (``state_bounds``, with the back-off ``--backoff`` on the prediction), for each V of
  ``--speeds``, by ``NonlinearMPC`` (real-time iteration) and ``LinearMPC`` (the bilinear lift's
  scheduled QP), each beside the same controller without the constraint, episode by episode
  in one run (so the per-step times are side by side). The measured |θ̇| is the env's, not the
  model's prediction. A third row per V asks whether any swing-up exists under that bound: the
  true model (``env.true_dynamics()``) in the same formulation, multiple shooting, IPOPT, over
  ``--feasibility-horizon`` steps from hanging, several initial plans.
- ``lander``: LunarLanderContinuous-v3 with the shipped DKRC model (``models/lander_dkrc``),
  ``LinearMPC`` and ``NonlinearMPC`` (L = 30, the README snippet's) with the tilt bound
  |θ| ≤ ``--tilt``, beside the same controllers without it.
- ``tracking``: Pendulum-v1 from near upright (``--track-start``, default the preset's
  ``"near_goal"``: |θ| ≤ 0.3 rad, |θ̇| ≤ 0.5 rad/s) on the shipped bilinear DKRC model
  (``models/pendulum_dkrc_bilinear``) tracking θ_r(t) = A sin(2π t / T) (``--track-amplitude``,
  ``--track-period``; as the reference (cos θ_r, sin θ_r, θ̇_r), a callable of the sample count),
  by ``NonlinearMPC`` and ``LinearMPC`` (the bilinear lift's scheduled QP) at their own
  horizons (``--track-horizon``, ``--track-lmpc-horizon``), terminal weight ``"stage"``; the RMS
  angle error after the first ``--track-skip`` seconds, per episode, on the seed sets
  (``--seed-sets``, ``--seeds`` episodes each).
- ``stagecost``: ``NonlinearMPC`` (L = ``--horizon``, real-time iteration) from reset with the
  env's own cost (``env.stage_cost()``: θ² + 0.1 θ̇² + 0.001 u²) as its ``stage_cost`` beside
  the quadratic default, episode by episode in one run (so the per-step times are side by
  side), on ``--stagecost-seed-sets`` of ``--stagecost-seeds`` episodes.
- ``mismatch``: the shipped bilinear DKRC model (trained at g = 10) on Pendulum-v1 at each g
  of ``--gravities`` (10: the model's own plant; 11: a mismatch), holding the constant
  θ_r = ``--theta-ref`` (as (cos θ_r, sin θ_r, 0)) from ``--mismatch-start`` by
  ``NonlinearMPC`` and ``LinearMPC`` at the tracking part's horizons (terminal ``"stage"``),
  each with and without ``offset_free=True``, without and with the measurement noise
  ``--obs-noise`` (``kc.evaluate(obs_noise=)``, seeded by the episode's seed); the
  steady-state error is the mean of θ − θ_r over the last ``--settle-window`` seconds
  (``held_pct``: episodes whose RMS error there is below 0.1 rad). Then the
  swing-up from hanging (goal upright, ``NonlinearMPC`` L = ``--horizon``) with the noise, with
  and without ``offset_free``, at each g: the success rates side by side. ``--mismatch-seeds``
  episodes per seed set.
"""
from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Callable

import numpy as np
import pandas as pd

import koopctl as kc
from koopctl.io import package_versions

ROOT = Path(__file__).resolve().parents[1]
PENDULUM_MODEL = ROOT / "models" / "pendulum_dkrc_bilinear"
LANDER_MODEL = ROOT / "models" / "lander_dkrc"

#: part name -> function(args) -> {table name: DataFrame}
PARTS: dict[str, Callable[[argparse.Namespace], dict[str, pd.DataFrame]]] = {}


def part(fn: Callable) -> Callable:
    """Register a part under its function's name (``--parts`` chooses among them)."""
    PARTS[fn.__name__] = fn
    return fn


def seed_sets(a: argparse.Namespace) -> list[tuple[str, list[int]]]:
    return [(f"{s}-{s + a.seeds - 1}", list(range(s, s + a.seeds))) for s in a.seed_sets]


def _timed_episode(env, ctrl, seed: int, start: str, steps, rows_ref: np.ndarray, h_ref: np.ndarray):
    """One episode through kc.evaluate: (row dict, trajectory), the states measured against
    the rows (rows_ref, h_ref) whether or not the controller imposes them."""
    df, tr = kc.evaluate(env, ctrl, seeds=[seed], start=start, steps=steps, progress=False,
                         return_trajectories=True, state_constraints=(rows_ref, h_ref))
    return df.iloc[0].to_dict(), tr[0]


def _summary(df: pd.DataFrame, keys: list[str], measure: str) -> pd.DataFrame:
    g = df.groupby(keys, sort=False)
    out = g.agg(episodes=("seed", "size"), success_pct=("success", lambda s: 100 * s.mean()),
                mean_return=("return", "mean"), max_measure=(measure, "max"),
                state_violations=("state_violations", "sum"),
                max_state_violation=("max_state_violation", "max"),
                max_slack=("max_slack", "max"), solver_failures=("solver_failures", "sum"),
                median_step_ms=("median_solve_ms", "median")).reset_index()
    return out.rename(columns={"max_measure": f"max_{measure}"})


def _time_ratio(summ: pd.DataFrame, group: list[str]) -> pd.Series:
    """Each constrained row's median step time over its unconstrained twin's (same group)."""
    free = summ[~summ["constrained"]].set_index(group)["median_step_ms"]
    return summ.apply(lambda r: r["median_step_ms"] / free.get(tuple(r[k] for k in group), np.nan)
                      if r["constrained"] else 1.0, axis=1)


# ----------------------------------------------------------------------------------- velocity
def _feasible_swing_up(env, V: float, L: int, starts: int) -> dict:
    """The true model's OCP from hanging with |θ̇| ≤ V (hard, no slack): the closest to upright."""
    from koopctl.controllers import OptimalControlProblem

    ocp = OptimalControlProblem(env.true_dynamics(), L, env.Q, env.R, equilibrium=env.goal,
                                bounds=env.bounds, terminal=1e3 * np.eye(3),
                                state_bounds=([-np.inf, -np.inf, -V], [np.inf, np.inf, V]),
                                soft=None)
    ms = ocp.multiple_shooting(solver_options={"ipopt": {"max_iter": 3000}})
    x0 = np.array([-1.0, 0.0, 0.0])
    best = np.inf
    hi = float(env.bounds[1][0])
    for k in range(starts):  # bang-bang pumping plans of different periods as initial guesses
        period = 1.5 + 0.5 * k
        W0 = hi * np.sign(np.sin(np.arange(L) * env.dt * 2 * np.pi / period + 0.1))[:, None]
        sol = ms.solve(x0, W_guess=W0)
        if sol.success:
            th = np.arctan2(sol.S[-1, 1], sol.S[-1, 0])
            best = min(best, abs(float(th)))
    return {"final_abs_theta": best, "swing_up_exists": bool(best < 0.1)}


@part
def velocity(a: argparse.Namespace) -> dict[str, pd.DataFrame]:
    env = kc.make_env("Pendulum-v1")
    model = kc.load(PENDULUM_MODEL)
    Q, R, b = env.Q, env.R, env.bounds
    build = {
        "NonlinearMPC": lambda **kw: kc.NonlinearMPC(model, a.horizon, Q, R, b, **kw),
        "LinearMPC": lambda **kw: kc.LinearMPC(model, a.horizon, Q, R, b, **kw),
    }
    rows, feas, traces = [], [], {}
    from tqdm.auto import tqdm

    sets = seed_sets(a)
    total = len(a.speeds) * len(build) * sum(len(s) for _, s in sets)
    bar = tqdm(total=total, desc="velocity", disable=not a.progress)
    for V in a.speeds:
        G, h = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]), np.array([V, V])
        for name, make in build.items():
            bounds = ([-np.inf, -np.inf, -V], [np.inf, np.inf, V])
            ctrls = [(False, None, make())] + [
                (True, soft, make(state_bounds=bounds, backoff=a.backoff, soft=soft))
                for soft in a.softs]
            for label, seeds in sets:
                for s in seeds:  # the controllers alternate: per-step times side by side
                    for constrained, soft, ctrl in ctrls:
                        row, tr = _timed_episode(env, ctrl, s, "hanging", a.steps, G, h)
                        speed = np.abs(tr["states"][1:, 2])
                        rows.append(dict(part="velocity", controller=name, speed_bound=V,
                                         constrained=constrained,
                                         soft=soft if constrained else np.nan,
                                         backoff=a.backoff if constrained else 0.0,
                                         seed_set=label, **row,
                                         max_abs_thetadot=float(speed.max())))
                        if (s == seeds[0] and label == sets[0][0]
                                and (not constrained or soft == a.softs[0])):
                            traces[(V, name, constrained)] = tr["states"][:, 2]
                    bar.update()
        feas.append(dict(speed_bound=V, horizon=a.feasibility_horizon,
                         **_feasible_swing_up(env, V, a.feasibility_horizon, a.feasibility_starts)))
    bar.close()
    env.close()
    df = pd.DataFrame(rows)
    df["soft"] = df["soft"].fillna(-1.0)  # a group key (−1: no constraint)
    keys = ["controller", "speed_bound", "constrained", "soft", "seed_set"]
    summ = _summary(df, keys, "max_abs_thetadot")
    summ["step_time_ratio"] = _time_ratio(summ, ["controller", "speed_bound", "seed_set"])
    summ["target_speed"] = summ["max_max_abs_thetadot"] <= summ["speed_bound"] + 1e-3
    summ = summ.merge(pd.DataFrame(feas)[["speed_bound", "swing_up_exists", "final_abs_theta"]],
                      on="speed_bound", how="left")
    df.to_csv(a.out / "velocity.csv", index=False)
    summ.to_csv(a.out / "velocity_summary.csv", index=False)
    pd.DataFrame(feas).to_csv(a.out / "velocity_feasibility.csv", index=False)
    _plot_traces(traces, a.out / "velocity.png", env.dt, "θ̇ [rad/s]",
                 "Pendulum-v1 from hanging, first seed: |θ̇| ≤ V (dashed) and without")
    print(summ.round(3).to_string(index=False), flush=True)
    return {"velocity": df, "velocity_summary": summ, "velocity_feasibility": pd.DataFrame(feas)}


def _plot_traces(traces: dict, path: Path, dt: float, ylabel: str, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    bounds = sorted({k[0] for k in traces})
    names = sorted({k[1] for k in traces})
    fig, axes = plt.subplots(len(bounds), len(names), figsize=(5 * len(names), 3 * len(bounds)),
                             squeeze=False, sharex=True)
    for i, V in enumerate(bounds):
        for j, name in enumerate(names):
            ax = axes[i][j]
            for constrained, style in ((False, "0.6"), (True, "C0")):
                y = traces.get((V, name, constrained))
                if y is not None:
                    ax.plot(np.arange(len(y)) * dt, y, color=style,
                            label="constrained" if constrained else "unconstrained")
            ax.axhline(V, ls="--", color="C3")
            ax.axhline(-V, ls="--", color="C3")
            ax.set_title(f"{name}, bound {V:g}")
            ax.set_ylabel(ylabel)
            ax.legend(fontsize=7)
    for ax in axes[-1]:
        ax.set_xlabel("t [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------- lander
@part
def lander(a: argparse.Namespace) -> dict[str, pd.DataFrame]:
    env = kc.make_env("LunarLanderContinuous-v3")
    model = kc.load(LANDER_MODEL)
    Q, R, b = env.Q, env.R, env.bounds
    i_th = list(env.state_names).index("theta")
    lo, hi = np.full(env.n_state, -np.inf), np.full(env.n_state, np.inf)
    lo[i_th], hi[i_th] = -a.tilt, a.tilt
    G = np.zeros((2, env.n_state))
    G[0, i_th], G[1, i_th] = 1.0, -1.0
    h = np.array([a.tilt, a.tilt])
    build = {
        "LinearMPC": lambda **kw: kc.LinearMPC(model, a.horizon, Q, R, b, **kw),
        "NonlinearMPC": lambda **kw: kc.NonlinearMPC(model, a.horizon, Q, R, b, **kw),
    }
    build = {k: v for k, v in build.items() if k in a.lander_controllers}
    from tqdm.auto import tqdm

    sets = seed_sets(a)
    bar = tqdm(total=len(build) * sum(len(s) for _, s in sets), desc="lander",
               disable=not a.progress)
    rows, traces = [], {}
    for name, make in build.items():
        con, free = make(state_bounds=(lo, hi), backoff=a.tilt_backoff), make()
        for label, seeds in sets:
            for s in seeds:
                for constrained, ctrl in ((False, free), (True, con)):
                    row, tr = _timed_episode(env, ctrl, s, "reset", a.lander_steps, G, h)
                    tilt = np.abs(tr["states"][1:, i_th])
                    rows.append(dict(part="lander", controller=name, tilt_bound=a.tilt,
                                     constrained=constrained, seed_set=label, **row,
                                     max_abs_theta=float(tilt.max())))
                    if s == seeds[0] and label == sets[0][0]:
                        traces[(a.tilt, name, constrained)] = tr["states"][:, i_th]
                bar.update()
    bar.close()
    env.close()
    df = pd.DataFrame(rows)
    keys = ["controller", "tilt_bound", "constrained", "seed_set"]
    summ = _summary(df, keys, "max_abs_theta")
    summ["step_time_ratio"] = _time_ratio(summ, ["controller", "tilt_bound", "seed_set"])
    df.to_csv(a.out / "lander.csv", index=False)
    summ.to_csv(a.out / "lander_summary.csv", index=False)
    _plot_traces(traces, a.out / "lander.png", 1.0 / 50, "θ [rad]",
                 "LunarLanderContinuous-v3, first seed: |θ| ≤ tilt (dashed) and without")
    print(summ.round(3).to_string(index=False), flush=True)
    return {"lander": df, "lander_summary": summ}


# ----------------------------------------------------------------------------------- tracking
def sine_reference(dt: float, amplitude: float, period: float) -> Callable[[int], np.ndarray]:
    """r(k) = (cos θ_r, sin θ_r, θ̇_r) at t = k dt, θ_r(t) = amplitude · sin(2π t / period)."""
    w = 2 * np.pi / period

    def ref(k: int) -> np.ndarray:
        t = k * dt
        th = amplitude * np.sin(w * t)
        return np.array([np.cos(th), np.sin(th), amplitude * w * np.cos(w * t)])

    return ref


def _angle_errors(states: np.ndarray, ref: Callable[[int], np.ndarray]) -> np.ndarray:
    """θ − θ_r at every recorded state (wrapped into [−π, π))."""
    R = np.array([ref(k) for k in range(len(states))])
    e = np.arctan2(states[:, 1], states[:, 0]) - np.arctan2(R[:, 1], R[:, 0])
    return (e + np.pi) % (2 * np.pi) - np.pi


@part
def tracking(a: argparse.Namespace) -> dict[str, pd.DataFrame]:
    env = kc.make_env("Pendulum-v1")
    model = kc.load(PENDULUM_MODEL)
    ref = sine_reference(env.dt, a.track_amplitude, a.track_period)
    skip = int(round(a.track_skip / env.dt))
    horizons = {"NonlinearMPC": a.track_horizon, "LinearMPC": a.track_lmpc_horizon}
    build = {
        "NonlinearMPC": lambda: kc.NonlinearMPC(model, a.track_horizon, env.Q, env.R,
                                                env.bounds, terminal="stage", reference=ref),
        "LinearMPC": lambda: kc.LinearMPC(model, a.track_lmpc_horizon, env.Q, env.R,
                                          env.bounds, terminal="stage", reference=ref),
    }
    from tqdm.auto import tqdm

    sets = seed_sets(a)
    bar = tqdm(total=len(build) * sum(len(s) for _, s in sets), desc="tracking",
               disable=not a.progress)
    rows, traces = [], {}
    for name, make in build.items():
        ctrl = make()
        for label, seeds in sets:
            for s in seeds:
                df, tr = kc.evaluate(env, ctrl, seeds=[s], start=a.track_start, steps=a.steps,
                                     progress=False, return_trajectories=True)
                e = _angle_errors(tr[0]["states"], ref)[skip:]
                rows.append(dict(part="tracking", controller=name, horizon=horizons[name],
                                 seed_set=label, **df.iloc[0].to_dict(),
                                 rms_angle_error=float(np.sqrt(np.mean(e ** 2))),
                                 max_angle_error=float(np.abs(e).max())))
                if s == seeds[0] and label == sets[0][0]:
                    traces[name] = tr[0]["states"]
                bar.update()
    bar.close()
    env.close()
    df = pd.DataFrame(rows)
    g = df.groupby(["controller", "seed_set"], sort=False)
    summ = g.agg(episodes=("seed", "size"), max_rms_angle_error=("rms_angle_error", "max"),
                 mean_rms_angle_error=("rms_angle_error", "mean"),
                 max_angle_error=("max_angle_error", "max"),
                 solver_failures=("solver_failures", "sum"),
                 median_step_ms=("median_solve_ms", "median")).reset_index()
    df.to_csv(a.out / "tracking.csv", index=False)
    summ.to_csv(a.out / "tracking_summary.csv", index=False)
    _plot_tracking(traces, ref, env.dt, a.out / "tracking.png")
    print(summ.round(4).to_string(index=False), flush=True)
    return {"tracking": df, "tracking_summary": summ}


def _plot_tracking(traces: dict, ref: Callable[[int], np.ndarray], dt: float, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 3.2))
    T = max(len(X) for X in traces.values())
    R = np.array([ref(k) for k in range(T)])
    t = np.arange(T) * dt
    ax.plot(t, np.arctan2(R[:, 1], R[:, 0]), "k--", label="θ_r")
    for name, X in traces.items():
        ax.plot(t[:len(X)], np.arctan2(X[:, 1], X[:, 0]), label=name)
    ax.set_xlabel("t [s]")
    ax.set_ylabel("θ [rad]")
    ax.set_title("Pendulum-v1, shipped bilinear DKRC model: tracking θ_r, first seed")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------- stage cost
@part
def stagecost(a: argparse.Namespace) -> dict[str, pd.DataFrame]:
    env = kc.make_env("Pendulum-v1")
    model = kc.load(PENDULUM_MODEL)
    build = {
        "quadratic": lambda: kc.NonlinearMPC(model, a.horizon, env.Q, env.R, env.bounds),
        "env": lambda: kc.NonlinearMPC(model, a.horizon, env.Q, env.R, env.bounds,
                                       stage_cost=env.stage_cost()),
    }
    from tqdm.auto import tqdm

    sets = [(f"{s}-{s + a.stagecost_seeds - 1}", list(range(s, s + a.stagecost_seeds)))
            for s in a.stagecost_seed_sets]
    bar = tqdm(total=sum(len(s) for _, s in sets), desc="stagecost", disable=not a.progress)
    ctrls = {name: kc.controllers.TimedController(make()) for name, make in build.items()}
    rows = []
    for label, seeds in sets:
        for s in seeds:
            for name, ctrl in ctrls.items():  # episode by episode: the times side by side
                n0 = len(ctrl.cpu_ms)
                df = kc.evaluate(env, ctrl, seeds=[s], start="reset", steps=a.steps, progress=False)
                rows.append(dict(part="stagecost", cost=name, horizon=a.horizon, seed_set=label,
                                 **df.iloc[0].to_dict(),
                                 median_cpu_ms=float(np.median(ctrl.cpu_ms[n0:]))))
            bar.update()
    bar.close()
    env.close()
    df = pd.DataFrame(rows)
    g = df.groupby(["cost", "seed_set"], sort=False)
    summ = g.agg(episodes=("seed", "size"), mean_return=("return", "mean"),
                 success_pct=("success", lambda s: 100 * s.mean()),
                 solver_failures=("solver_failures", "sum"),
                 median_step_ms=("median_solve_ms", "median"),
                 median_cpu_ms=("median_cpu_ms", "median")).reset_index()
    df.to_csv(a.out / "stagecost.csv", index=False)
    summ.to_csv(a.out / "stagecost_summary.csv", index=False)
    _plot_stagecost(df, a.out / "stagecost.png")
    print(summ.round(2).to_string(index=False), flush=True)
    return {"stagecost": df, "stagecost_summary": summ}


def _plot_stagecost(df: pd.DataFrame, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sets = list(dict.fromkeys(df["seed_set"]))
    fig, axes = plt.subplots(1, len(sets), figsize=(4.5 * len(sets), 3.2), squeeze=False)
    for ax, label in zip(axes[0], sets):
        sub = df[df["seed_set"] == label]
        names = list(dict.fromkeys(sub["cost"]))
        ax.boxplot([sub[sub["cost"] == c]["return"] for c in names], showfliers=True)
        ax.set_xticks(range(1, len(names) + 1), names)
        ax.set_title(f"reset seeds {label}")
        ax.set_ylabel("episode return")
    fig.suptitle("NonlinearMPC, shipped bilinear DKRC model: stage cost")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------- mismatch
def _angle_error(states: np.ndarray, theta_r: float, last: int) -> tuple[float, float]:
    """(mean θ − θ_r, RMS of θ − θ_r) over the last ``last`` states of an episode."""
    th = np.arctan2(states[-last:, 1], states[-last:, 0])
    return float(np.mean(th) - theta_r), float(np.sqrt(np.mean((th - theta_r) ** 2)))


@part
def mismatch(a: argparse.Namespace) -> dict[str, pd.DataFrame]:
    model = kc.load(PENDULUM_MODEL)
    th_r = a.theta_ref
    ref = np.array([np.cos(th_r), np.sin(th_r), 0.0])
    horizons = {"NonlinearMPC": a.track_horizon, "LinearMPC": a.track_lmpc_horizon}

    def hold(kind: str, env, offset_free: bool):
        cls = kc.NonlinearMPC if kind == "NonlinearMPC" else kc.LinearMPC
        return kc.controllers.TimedController(cls(
            model, horizons[kind], env.Q, env.R, env.bounds, terminal="stage",
            reference=ref, offset_free=offset_free))

    def swing(env, offset_free: bool):
        return kc.controllers.TimedController(kc.NonlinearMPC(
            model, a.horizon, env.Q, env.R, env.bounds, offset_free=offset_free))

    cases = [("hold", kind, g, of, sigma) for g in a.gravities for kind in horizons
             for sigma in (0.0, a.obs_noise) for of in (False, True)]
    cases += [("swing-up", "NonlinearMPC", g, of, a.obs_noise) for g in a.gravities
              for of in (False, True)]
    sets = [(f"{s}-{s + a.mismatch_seeds - 1}", list(range(s, s + a.mismatch_seeds)))
            for s in a.seed_sets]
    from tqdm.auto import tqdm

    bar = tqdm(total=len(cases) * sum(len(s) for _, s in sets), desc="mismatch",
               disable=not a.progress)
    rows, traces = [], {}
    for task, kind, g, of, sigma in cases:
        env = kc.make_env("Pendulum-v1", g=g)
        last = max(1, int(round(a.settle_window / env.dt)))
        ctrl = hold(kind, env, of) if task == "hold" else swing(env, of)
        start = a.mismatch_start if task == "hold" else "hanging"
        target = th_r if task == "hold" else 0.0
        for label, seeds in sets:
            for s in seeds:
                n0 = len(ctrl.cpu_ms)
                df, tr = kc.evaluate(env, ctrl, seeds=[s], start=start, steps=a.mismatch_steps,
                                     progress=False, return_trajectories=True, obs_noise=sigma,
                                     obs_seed=s)
                row = df.iloc[0].to_dict()
                err, rms = _angle_error(tr[0]["states"], target, last)
                d = ctrl.disturbance_
                rows.append(dict(part="mismatch", task=task, controller=kind,
                                 horizon=horizons[kind] if task == "hold" else a.horizon,
                                 gravity=g, offset_free=of, obs_noise=sigma, theta_ref=target,
                                 seed_set=label, seed=s, ss_error=err, abs_ss_error=abs(err),
                                 rms_error=rms, d_hat=np.nan if d is None else float(d[0]),
                                 success=row["success"], ret=row["return"],
                                 solver_failures=row["solver_failures"],
                                 median_cpu_ms=float(np.median(ctrl.cpu_ms[n0:]))))
                if s == seeds[0] and label == sets[0][0] and task == "hold" and sigma == 0.0:
                    traces[(g, kind, of)] = tr[0]["states"]
                bar.update()
        env.close()
    bar.close()
    df = pd.DataFrame(rows)
    keys = ["task", "controller", "gravity", "obs_noise", "offset_free", "seed_set"]
    summ = df.groupby(keys, sort=False).agg(
        episodes=("seed", "size"), mean_abs_ss_error=("abs_ss_error", "mean"),
        max_abs_ss_error=("abs_ss_error", "max"), mean_ss_error=("ss_error", "mean"),
        mean_d_hat=("d_hat", "mean"), success_pct=("success", lambda s: 100 * s.mean()),
        held_pct=("rms_error", lambda s: 100 * (s < 0.1).mean()),
        mean_return=("ret", "mean"), solver_failures=("solver_failures", "sum"),
        median_cpu_ms=("median_cpu_ms", "median")).reset_index()
    df.to_csv(a.out / "mismatch.csv", index=False)
    summ.to_csv(a.out / "mismatch_summary.csv", index=False)
    _plot_mismatch(traces, a.out / "mismatch.png", 0.05, th_r)
    print(summ.round(4).to_string(index=False), flush=True)
    return {"mismatch": df, "mismatch_summary": summ}


def _plot_mismatch(traces: dict, path: Path, dt: float, th_r: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    gs = sorted({k[0] for k in traces})
    fig, axes = plt.subplots(1, len(gs), figsize=(5.5 * len(gs), 3.4), squeeze=False, sharey=True)
    for ax, g in zip(axes[0], gs):
        for (gg, kind, of), X in traces.items():
            if gg == g:
                ax.plot(np.arange(len(X)) * dt, np.arctan2(X[:, 1], X[:, 0]), lw=1,
                        ls="-" if of else "--", label=f"{kind}, offset_free={of}")
        ax.axhline(th_r, color="k", lw=0.8, ls=":")
        ax.set_title(f"Pendulum-v1 g = {g:g}, model of g = 10, first seed", fontsize=9)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("θ [rad]")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


# ----------------------------------------------------------------------------------- main
def parse(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--parts", nargs="*", default=None, choices=sorted(PARTS),
                   help="parts to run (default: all)")
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "figures" / "constrained_tracking")
    p.add_argument("--quick", action="store_true", help="tiny settings (seconds, for the tests)")
    p.add_argument("--seeds", type=int, default=20, help="episodes per seed set")
    p.add_argument("--seed-sets", type=int, nargs="*", default=[0, 1000],
                   help="first seed of each set")
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--steps", type=int, default=None, help="steps per pendulum episode")
    p.add_argument("--speeds", type=float, nargs="*", default=[5.0, 5.5],
                   help="speed bounds V of the velocity part, rad/s")
    p.add_argument("--backoff", type=float, default=0.1,
                   help="tightening of |θ̇| ≤ V on the prediction, rad/s")
    p.add_argument("--softs", type=float, nargs="*", default=[kc.controllers.constraints.DEFAULT_SOFT, 300.0],
                   help="penalty weights of the constrained rows (the first one is plotted)")
    p.add_argument("--feasibility-horizon", type=int, default=100)
    p.add_argument("--feasibility-starts", type=int, default=3)
    p.add_argument("--tilt", type=float, default=0.4, help="lander tilt bound, rad")
    p.add_argument("--tilt-backoff", type=float, default=0.03)
    p.add_argument("--lander-steps", type=int, default=None)
    p.add_argument("--lander-controllers", nargs="*", default=["LinearMPC", "NonlinearMPC"],
                   choices=["LinearMPC", "NonlinearMPC"])
    p.add_argument("--track-horizon", type=int, default=10, help="NonlinearMPC's, tracking part")
    p.add_argument("--track-lmpc-horizon", type=int, default=5, help="LinearMPC's, tracking part")
    p.add_argument("--track-start", default="near_goal",
                   help="start of the tracking episodes (Pendulum-v1's near_goal or near_upright)")
    p.add_argument("--track-amplitude", type=float, default=0.3, help="rad")
    p.add_argument("--track-period", type=float, default=4.0, help="s")
    p.add_argument("--track-skip", type=float, default=1.0, help="s left out of the RMS")
    p.add_argument("--stagecost-seeds", type=int, default=50, help="episodes per seed set")
    p.add_argument("--stagecost-seed-sets", type=int, nargs="*", default=[0, 1000],
                   help="first seed of each stagecost seed set")
    p.add_argument("--gravities", type=float, nargs="*", default=[10.0, 11.0],
                   help="mismatch: the env's g (the shipped model was trained at 10)")
    p.add_argument("--theta-ref", type=float, default=0.3, help="mismatch: the held angle, rad")
    p.add_argument("--obs-noise", type=float, default=0.01, help="mismatch: measurement noise σ")
    p.add_argument("--settle-window", type=float, default=2.0,
                   help="mismatch: the last seconds of an episode the steady state is read from")
    p.add_argument("--mismatch-steps", type=int, default=200)
    p.add_argument("--mismatch-seeds", type=int, default=10, help="episodes per seed set")
    p.add_argument("--mismatch-start", default="near_goal",
                   help="start of the hold episodes (Pendulum-v1's near_upright or near_goal)")
    p.add_argument("--no-progress", dest="progress", action="store_false")
    a = p.parse_args(argv)
    if a.quick:
        a.seeds, a.seed_sets, a.steps, a.lander_steps = 1, [0, 1000], 40, 60
        a.speeds, a.feasibility_horizon, a.feasibility_starts = [5.0], 30, 1
        a.stagecost_seeds, a.stagecost_seed_sets = 1, [0, 1000]
        a.mismatch_seeds, a.mismatch_steps, a.gravities = 1, 30, [11.0]
        a.horizon, a.progress = 10, False
    a.parts = a.parts or list(PARTS)
    return a


def main(argv=None) -> dict[str, pd.DataFrame]:
    a = parse(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    results = {}
    for name in a.parts:
        results.update(PARTS[name](a))
    versions = package_versions()
    info = dict(args={k: (str(v) if isinstance(v, Path) else v) for k, v in vars(a).items()},
                seed_sets={label: seeds for label, seeds in seed_sets(a)}, versions=versions,
                python=platform.python_version(), machine=platform.machine(),
                wall_s=round(time.perf_counter() - t0, 1))
    # one record per set of parts, so that parts run separately do not overwrite each other's
    (a.out / f"run_{'_'.join(a.parts)}.json").write_text(json.dumps(info, indent=2, default=str))
    return results


if __name__ == "__main__":
    main()
