"""DKRC landing LunarLanderContinuous-v3 with LQR and MPC (the DKRC paper's lander experiment).

    python studies/lunar_lander.py                   # the README's table: 100 seeds, shipped model
    python studies/lunar_lander.py --train           # train the DKRC lift again (about a minute)
    python studies/lunar_lander.py --train --save-model models/lander_dkrc   # how the shipped
                                                     # model and the README's table were made
    python studies/lunar_lander.py --seeds 20 --no-curve --no-nmpc
    python studies/lunar_lander.py --quick           # seconds, for the tests
    python studies/lunar_lander.py --snippet 2000 3000   # the README snippet (library defaults,
                                                     # shipped model) on seeds 2000-2019, 3000-3019

The study is a thin caller: what makes the lander land lives in the library's lander preset
(``koopctl/envs/lander.py``): the input map, the flight-data cut (``env.prepare_data``), the
hover input (``env.equilibrium_input``, the model's u0) and the touchdown phase (engines off
below ``env.touchdown_y``, applied by ``kc.evaluate``).

Pipeline (every number below is a parameter at the top of this file, recorded in ``study.json``):

1. **Data as in the paper**: five games of random inputs plus Ornstein-Uhlenbeck noise,
   ``kc.collect(env, episodes=5, steps=1000, seed=0, policy="uniform")`` in the preset's input
   coordinates (mean engine powers, see ``kc.make_env``). ``policy="uniform"`` (i.i.d. uniform
   inputs) rather than koopctl's untrained tanh actor: the actor's random biases hold a side
   engine on, the lander tumbles after about 30 steps (|θ| > 0.5 rad) and a game holds about
   80 transitions; uniform inputs average out, games last about 130 steps and about 80 of
   them are upright.
2. **Free flight only** (``env.prepare_data``): each game is cut before its first |θ| > ``env.max_tilt`` (0.5 rad)
   and before its last ``env.end_trim`` (5) steps, where legs and hull hit the ground (crash impulses
   are 30 times a normal step's velocity change). A Koopman model here has a constant input
   matrix, but the main engine's force turns with the hull (ẍ ∝ −sin θ·u1, ÿ ∝ cos θ·u1 − g),
   so a model fitted on a tumbling lander averages thrust over all directions: the vertical
   gain of u1 comes out 0.038 per step on the whole games instead of 0.045 on upright flight
   (true 0.048), and 0.016 on games of the untrained actor. Measured while developing (DMD +
   LQR, seeds 100-109, Q = I): 60 % landed when fitted on the whole games, 100 % on the cut ones.
3. **u0 = hover input** (``env.equilibrium_input``): free flight does not depend on x and y, so the input that holds the
   goal is the one that cancels the mean acceleration of upright flight: a least-squares fit of
   Δ(ẋ, ẏ, θ̇) on (θ, θ̇, u, 1) over the transitions with |θ| < ``env.max_tilt``, u0 = −G⁺c (0.58
   from five games; the true hover power is 0.556). koopctl's default local estimate
   (``u0="local"``, the transitions nearest the goal in all six coordinates) gives
   u0 = (6.7, 0.7) here: the few transitions near the pad are fast descents and crashes.
   The DKRC trainer learns u0 as a constant starting from 0 and leaves it near 0 on this data,
   so it is trained on inputs centred at the hover estimate and the returned model is refitted
   (``kc.KoopmanModel(dkrc_model.dictionary, u0=hover, ridge=RIDGE).fit(all five games)``).
4. **Models**: DKRC (``DKRC_PARAMS``: 4×64 tanh, N = 8, the state in the lift; lift trained on
   four games, validated on the fifth, A, B, C refitted on all five with ridge ``RIDGE``),
   EDMD (degree-2 polynomials plus the state) and DMD (the state), all with the same data, u0
   and ridge.
5. **Controllers**: ``LQR`` (saturated), ``LinearMPC`` (horizon ``MPC_HORIZON``, daqp) and
   ``NonlinearMPC`` through the lift (horizon ``NMPC_HORIZON``, real-time iteration), all
   with the lifted LQR cost-to-go as terminal weight (``terminal="dare"``), with the
   preset's Q, R, input bounds and goal (the pad centre, y = 0). Q = diag(1, 1, 1, 1, 2, 1)
   was chosen with DKRC + LQR on seeds 1000-1059 (Q = I: 90 % landed, 245 ± 71; the
   vertical speed weighted 2: 100 %, 259 ± 18; weighted 3: 100 %, 247 ± 19, slower);
   the table uses seeds 0-99.
6. **Touchdown** (the preset's phase ``"touchdown"``): a lifted model of free flight knows
   nothing of contact. At the goal it holds hover thrust, so a lander whose legs rest on the
   pad keeps firing, Box2D never puts it to sleep and the game is never won (the "no
   touchdown" row, ``kc.evaluate(..., phases=False)``). The preset therefore cuts the engines
   when y ≤ a touchdown height; above it the controller acts. This study uses
   ``TOUCHDOWN_Y`` = 0.02 (13 cm above the pad; ``--touchdown-y``), the height its table was
   made with; the preset's default is 0.015 (``env.touchdown_y``), chosen later on seeds
   1100-1399 (100 % landed there against 98.7-99 % with 0.02). ``--snippet`` uses the preset's
   default. The
   controller is still called in the terminal phase (its warm start stays current and its
   solve time is the one reported). The heuristic and random rows run without the phase.

Reference rows, on the same seeds: gymnasium's heuristic pilot (``kc.envs.HeuristicPilot``:
``heuristic`` from ``gymnasium.envs.box2d.lunar_lander``, fed the 6-D state with legs unknown,
its action turned into preset inputs by ``env.engine_power``, which the modulator passes
through unchanged) and random actions (``kc.envs.RandomPilot``: uniform in the env's action
space, mapped the same way). Published RL (RL Zoo,
LunarLanderContinuous-v2): DDPG 230 ± 92 after 300k steps, SAC 260 ± 66 after 500k.

Also: the identity action map (``action_map="identity"``) with the same pipeline; the learning
curve (score of DKRC + MPC and DMD + MPC against the number of training pairs, ``Dataset.head``
of 40 games collected the same way, on the first ``--curve-seeds`` seeds; rows beyond five games
are labelled so).

Writes into ``--out``: ``episodes.csv`` (one row per game: score, landed, fuel, steps, solve
times, solver failures), ``summary.csv`` (one row per method), ``learning_curve.csv``,
``trajectories.png`` (the paper's figure: 10 DKRC + MPC games from their initial states to the
pad) and ``study.json`` (arguments, parameters, versions, model provenance). ``--snippet``
writes ``snippet.csv`` (one row per seed block and controller) and ``snippet_episodes.csv``.
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Optional

import numpy as np
import pandas as pd

import koopctl as kc
from koopctl.io import package_versions
from koopctl.plots import plot_lander_trajectories

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "models" / "lander_dkrc"

ENV_ID = "LunarLanderContinuous-v3"
GAMES = 5
COLLECT = {"steps": 1000, "seed": 0, "policy": "uniform", "ou_theta": 0.15, "ou_sigma": 0.2}
RIDGE = 1e-2
DKRC_PARAMS = {
    "n_lift": 8, "hidden": [64, 64, 64, 64], "activation": "tanh", "include_state": True,
    "epochs": 60, "lr": 1e-3, "batch_size": 64, "kstep_horizon": 20, "kstep_ramp": 10,
    "ab_update": "lstsq", "w_linearity": 0.1, "w_residual": 1.0, "w_kstep": 1.0, "w_state": 1.0,
    "w_l1": 0.0, "w_rank": 0.1, "ridge": RIDGE, "grad_clip": 1.0, "patience": 10,
    "random_state": 0, "num_threads": 1, "progress": False,
}
EDMD_DEGREE = 2
MPC_HORIZON = 30
NMPC_HORIZON = 20
TOUCHDOWN_Y = 0.02  # this study's touchdown height, kept for its published table (the preset's
# default, 0.015, was chosen later on seeds 1100-1399 and lands more reliably; --touchdown-y)
CURVE_GAMES = 40
CURVE_PAIRS = (100, 200, 300, 400, None, 1000, 2000)  # None: all five games (40 games hold ~3000)


# ---------------------------------------------------------------------------------- data
def lander_data(env, games: int = GAMES) -> tuple[kc.Dataset, kc.Dataset, np.ndarray, dict]:
    """Step 1-3 of the pipeline: ``games`` collected games, their upright free flight, u0, provenance.

    Returns ``(raw, flight, u0, prov)``: the collected games, ``env.prepare_data`` of them, the
    ``env.equilibrium_input`` of the flight data (m,), and the record :func:`train_dkrc` keeps.
    """
    raw = kc.collect(env, episodes=games, **COLLECT)
    data = env.prepare_data(raw)
    prov = {"games": games, "pairs_collected": raw.n_transitions, "pairs": data.n_transitions,
            "collect": COLLECT, "max_tilt": env.max_tilt, "end_trim": env.end_trim}
    return raw, data, env.equilibrium_input(data), prov


def _centred(data: kc.Dataset, u0: np.ndarray) -> kc.Dataset:
    return kc.Dataset.from_trajectories(data.states, [u - u0 for u in data.inputs], meta=data.meta)


# ---------------------------------------------------------------------------------- models
def train_dkrc(env, data: kc.Dataset, u0: np.ndarray, params: dict, meta: dict) -> kc.KoopmanModel:
    """DKRC lift trained on inputs centred at u0 (4/5 train, 1/5 validation), A, B, C refitted."""
    if data.n_trajectories >= 2:
        train, val = data.split((0.8, 0.2), seed=0)
    else:
        train, val = data, None
    trainer = kc.DKRC(**params)
    t0 = time.perf_counter()
    raw = trainer.fit(_centred(train, u0), None if val is None else _centred(val, u0), env.goal)
    info = {k: raw.meta_.get(k) for k in ("best_epoch", "epochs_run", "stop_reason", "train_time_s")}
    info.update(meta)
    info.update({"dkrc_params": params, "trained_u0": raw.u0_.tolist(), "u0": u0.tolist(),
                 "u0_source": "env.equilibrium_input (hover input) of the flight data", "ridge": RIDGE,
                 "train_wall_s": round(time.perf_counter() - t0, 2)})
    return kc.KoopmanModel(raw.dictionary, ridge=RIDGE, u0=u0).fit(data, env.goal, meta=info)


def fit_models(env, data, u0, dkrc_model, edmd: bool = True) -> dict:
    models = {"dkrc": dkrc_model}
    if edmd:
        models["edmd"] = kc.KoopmanModel(kc.Polynomial(degree=EDMD_DEGREE), ridge=RIDGE, u0=u0).fit(data, env.goal)
    models["dmd"] = kc.KoopmanModel(kc.Identity(), ridge=RIDGE, u0=u0).fit(data, env.goal)
    return models


# ---------------------------------------------------------------------------------- controllers
def koopman_controllers(env, model, nmpc: bool) -> dict:
    """LQR, LinearMPC and (with ``nmpc``) NonlinearMPC of the table; touchdown is the preset's."""
    Q, R, bounds = env.Q, env.R, env.bounds
    out = {"lqr": kc.LQR(model, Q, R, bounds),
           "mpc": kc.LinearMPC(model, MPC_HORIZON, Q, R, bounds, solver="daqp",
                                    terminal="dare")}
    if nmpc:  # terminal "dare" pinned: with "stage" (NonlinearMPC's default) DKRC + NMPC landed
        # 0 of seeds 1000-1019 (every game timed out hovering) against 20 of 20 with "dare"
        out["nmpc"] = kc.NonlinearMPC(model, NMPC_HORIZON, Q, R, bounds, mode="rti",
                                           terminal="dare")
    return out


# ---------------------------------------------------------------------------------- evaluation
def play(env, ctrl, seeds, method: str, model: str, controller: str, data_label: str,
         pairs: Optional[int], progress: bool, steps: Optional[int], phases: bool = True):
    """Episodes of one method: evaluate's columns plus fuel, method labels and per-step solve times."""
    t0 = time.perf_counter()
    df, trajs = kc.evaluate(env, ctrl, seeds=seeds, progress=progress, steps=steps,
                            return_trajectories=True, phases=phases)
    fuel_main, fuel_side = [], []
    for tr in trajs:
        P = env.engine_power(env.replay_actions(tr["inputs"]))
        fuel_main.append(float(P[:, 0].sum()))
        fuel_side.append(float(np.abs(P[:, 1]).sum()))
    df.insert(0, "method", method)
    df.insert(1, "model", model)
    df.insert(2, "controller", controller)
    df.insert(3, "data", data_label)
    df.insert(4, "train_pairs", pairs)
    df["fuel_main"] = fuel_main  # Σ main-engine power (the env charges 0.3 per unit)
    df["fuel_side"] = fuel_side  # Σ |side-engine power| (0.03 per unit)
    df["fuel_penalty"] = 0.3 * df["fuel_main"] + 0.03 * df["fuel_side"]
    ms = np.concatenate([tr["solve_ms"] for tr in trajs])
    print(f"{method:34s} {df['return'].mean():7.1f} ± {df['return'].std():5.1f}  landed "
          f"{100 * df['success'].mean():5.1f} %  steps {df['steps'].mean():5.0f}  "
          f"median {np.median(ms):.3f} ms  ({time.perf_counter() - t0:.0f} s)", flush=True)
    return df, trajs, ms


def summarize(df: pd.DataFrame, ms: np.ndarray) -> dict:
    return {
        "method": df["method"].iloc[0], "model": df["model"].iloc[0],
        "controller": df["controller"].iloc[0], "data": df["data"].iloc[0],
        "train_pairs": df["train_pairs"].iloc[0], "episodes": len(df),
        "mean_return": df["return"].mean(), "std_return": df["return"].std(),
        "landed_pct": 100 * df["success"].mean(),
        "crashed_or_out_pct": 100 * (df["terminated"] & ~df["success"]).mean(),
        "timeout_pct": 100 * df["truncated"].mean(),
        "mean_steps": df["steps"].mean(), "mean_fuel_main": df["fuel_main"].mean(),
        "mean_fuel_side": df["fuel_side"].mean(), "mean_fuel_penalty": df["fuel_penalty"].mean(),
        "median_solve_ms": float(np.median(ms)), "max_solve_ms": float(np.max(ms)),
        "solver_failures": int(df["solver_failures"].sum()),
        "bound_violations": int(df["bound_violations"].sum()),
    }


# ---------------------------------------------------------------------------------- main
def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    g = p.add_mutually_exclusive_group()
    g.add_argument("--train", action="store_true", help="train the DKRC lift (default: load)")
    g.add_argument("--load", type=Path, default=None,
                   help=f"load a DKRC model folder (default {SHIPPED.relative_to(ROOT)})")
    p.add_argument("--seeds", type=int, default=100, help="games per method, seeds 0..N-1 (100)")
    p.add_argument("--curve-seeds", type=int, default=20, help="games per learning-curve point (20)")
    p.add_argument("--no-curve", action="store_true", help="skip the learning curve")
    p.add_argument("--no-nmpc", action="store_true", help="skip the nonlinear MPC rows")
    p.add_argument("--no-extras", action="store_true",
                   help="skip the identity-map and no-touchdown rows")
    p.add_argument("--save-model", type=Path, default=None,
                   help="with --train: also save the model here (e.g. models/lander_dkrc)")
    p.add_argument("--out", type=Path, default=Path("results/lunar_lander"))
    p.add_argument("--snippet", type=int, nargs="+", default=None, metavar="FIRST_SEED",
                   help="only run the README snippet (library defaults, the model of --load or "
                        "the shipped one) on --snippet-seeds seeds from each FIRST_SEED")
    p.add_argument("--snippet-seeds", type=int, default=20, help="seeds per --snippet block (20)")
    p.add_argument("--touchdown-y", type=float, default=TOUCHDOWN_Y,
                   help=f"touchdown height of the table's rows (default {TOUCHDOWN_Y})")
    p.add_argument("--quick", action="store_true", help="tiny settings, for the tests")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    a.games, a.dkrc_params, a.steps = GAMES, dict(DKRC_PARAMS), None
    a.curve_games, a.curve_pairs = CURVE_GAMES, CURVE_PAIRS
    if a.quick:
        a.train, a.load = True, None
        a.games, a.seeds, a.curve_seeds, a.steps = 3, 1, 1, 40
        a.dkrc_params.update(hidden=[8, 8], epochs=2, kstep_horizon=5, kstep_ramp=1, patience=1)
        a.curve_games, a.curve_pairs = 3, (None,)
    return a


SNIPPET_CONTROLLERS = {
    # exactly what the README shows: the preset's Q, R and bounds, library defaults otherwise
    "LQR": lambda m, env: kc.LQR(m, env.Q, env.R, env.bounds),
    "LinearMPC(30)": lambda m, env: kc.LinearMPC(m, 30, env.Q, env.R, env.bounds),
    "NonlinearMPC(30)": lambda m, env: kc.NonlinearMPC(m, 30, env.Q, env.R, env.bounds),
    "NonlinearMPC(20)": lambda m, env: kc.NonlinearMPC(m, 20, env.Q, env.R, env.bounds),
}


def snippet(a) -> pd.DataFrame:
    """The README snippet on unseen seeds: ``kc.evaluate(env, kc.LinearMPC(model, 30, env.Q, ...))``."""
    env = kc.make_env(ENV_ID)
    path = a.load or SHIPPED
    model = kc.load(path)
    rows, episodes = [], []
    for first in a.snippet:
        seeds = list(range(first, first + a.snippet_seeds))
        for name, build in SNIPPET_CONTROLLERS.items():
            if a.no_nmpc and name.startswith("Nonlinear"):
                continue
            t0 = time.perf_counter()
            df = kc.evaluate(env, build(model, env), seeds=seeds, progress=not a.no_progress,
                             steps=a.steps)
            df.insert(0, "controller", name)
            episodes.append(df)
            rows.append({"controller": name, "seeds": f"{seeds[0]}-{seeds[-1]}", "model": str(path),
                         "episodes": len(df), "mean_return": df["return"].mean(),
                         "std_return": df["return"].std(), "landed_pct": 100 * df["success"].mean(),
                         "mean_steps": df["steps"].mean(),
                         "median_solve_ms": float(df["median_solve_ms"].median()),
                         "solver_failures": int(df["solver_failures"].sum()),
                         "bound_violations": int(df["bound_violations"].sum()),
                         "wall_s": round(time.perf_counter() - t0, 1)})
            print(f"{name:18s} seeds {rows[-1]['seeds']}: {rows[-1]['mean_return']:7.1f} ± "
                  f"{rows[-1]['std_return']:5.1f}, landed {rows[-1]['landed_pct']:5.1f} %", flush=True)
    env.close()
    summary = pd.DataFrame(rows)
    summary.to_csv(a.out / "snippet.csv", index=False)
    pd.concat(episodes, ignore_index=True).to_csv(a.out / "snippet_episodes.csv", index=False)
    print(summary.round(2).to_string(index=False))
    return summary


def main(argv=None) -> pd.DataFrame:
    a = parse(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    if a.snippet:
        return snippet(a)
    progress = not a.no_progress
    seeds = list(range(a.seeds))
    env = kc.make_env(ENV_ID, phases=[kc.envs.LanderPreset.touchdown_phase(a.touchdown_y)])
    raw, data, u0, prov = lander_data(env, a.games)
    label = f"{a.games} games"
    print(f"data: {a.games} games, {raw.n_transitions} pairs collected, {data.n_transitions} in "
          f"upright free flight; hover input u0 = {np.round(u0, 4).tolist()}")
    if a.train:
        dkrc = train_dkrc(env, data, u0, a.dkrc_params, prov)
        source = "trained"
        if a.save_model is not None and not a.quick:
            dkrc.save(a.save_model)
        dkrc.save(a.out / "lander_dkrc")
    else:
        path = a.load or SHIPPED
        dkrc = kc.load(path)
        source = f"loaded {path}"
    print(f"DKRC: {source}, N = {dkrc.n_lift_}, u0 = {np.round(dkrc.u0_, 4).tolist()}, "
          f"best epoch {dkrc.meta_.get('best_epoch')}, {dkrc.meta_.get('n_transitions')} pairs")

    rows, episodes, figure_trajs = [], [], None

    def run(ctrl, method, model, controller, env_=env, data_label=label, pairs=data.n_transitions,
            seeds_=seeds, phases=True):
        df, trajs, ms = play(env_, ctrl, seeds_, method, model, controller, data_label, pairs,
                             progress, a.steps, phases)
        episodes.append(df)
        rows.append(summarize(df, ms))
        return trajs

    run(kc.envs.HeuristicPilot(env), "heuristic (gymnasium)", "-", "heuristic", data_label="-",
        pairs=0, phases=False)
    run(kc.envs.RandomPilot(env), "random actions", "-", "random", data_label="-", pairs=0,
        phases=False)
    models = fit_models(env, data, u0, dkrc)
    for name, model in models.items():
        for cname, ctrl in koopman_controllers(env, model, nmpc=not a.no_nmpc).items():
            trajs = run(ctrl, f"{name} + {cname}", name, cname)
            if name == "dkrc" and cname == "mpc":
                figure_trajs = trajs

    if not a.no_extras:
        mpc = koopman_controllers(env, dkrc, nmpc=False)["mpc"]
        run(mpc, "dkrc + mpc, no touchdown", "dkrc", "mpc (no touchdown)", phases=False)
        # the identity action map, same pipeline
        env_id = kc.make_env(ENV_ID, action_map="identity",
                             phases=[kc.envs.LanderPreset.touchdown_phase(a.touchdown_y)])
        _, data_i, u0_i, _ = lander_data(env_id, a.games)
        print(f"identity map: {data_i.n_transitions} pairs, hover input u0 = "
              f"{np.round(u0_i, 4).tolist()} (true hover action 0.111)")
        dkrc_i = train_dkrc(env_id, data_i, u0_i, a.dkrc_params, {"action_map": "identity"})
        for name, model in fit_models(env_id, data_i, u0_i, dkrc_i, edmd=False).items():
            for cname, ctrl in koopman_controllers(env_id, model, nmpc=False).items():
                run(ctrl, f"{name} + {cname}, identity map", name, cname, env_=env_id,
                    data_label=f"{a.games} games, identity map", pairs=data_i.n_transitions)
        env_id.close()

    summary = pd.DataFrame(rows)
    pd.concat(episodes, ignore_index=True).to_csv(a.out / "episodes.csv", index=False)
    summary.to_csv(a.out / "summary.csv", index=False)

    curve = None
    if not a.no_curve:
        curve = learning_curve(env, a, progress)
        curve.to_csv(a.out / "learning_curve.csv", index=False)

    if figure_trajs is not None:
        plot_lander_trajectories(env, figure_trajs[:10], a.out / "trajectories.png",
                                 title=f"DKRC + linear MPC: 10 games ({label}, "
                                       f"{data.n_transitions} pairs)")
    meta = {"argv": vars(a), "env": env.to_dict(), "versions": package_versions(),
            "dkrc_source": source, "dkrc_meta": dkrc.meta_,
            "u0": u0.tolist(), "parameters": {
                "COLLECT": COLLECT, "MAX_TILT": env.max_tilt, "END_TRIM": env.end_trim,
                "RIDGE": RIDGE, "EDMD_DEGREE": EDMD_DEGREE, "MPC_HORIZON": MPC_HORIZON,
                "NMPC_HORIZON": NMPC_HORIZON, "TOUCHDOWN_Y": a.touchdown_y}}
    (a.out / "study.json").write_text(json.dumps(meta, indent=2, default=str))
    with pd.option_context("display.width", 200, "display.max_columns", 30):
        print(summary[["method", "mean_return", "std_return", "landed_pct", "mean_steps",
                       "mean_fuel_penalty", "median_solve_ms", "solver_failures"]].round(2).to_string())
        if curve is not None:
            print(curve.round(2).to_string())
    env.close()
    return summary


def learning_curve(env, a, progress: bool) -> pd.DataFrame:
    """DKRC + MPC and DMD + MPC against the number of upright free-flight training pairs."""
    pool_raw = kc.collect(env, episodes=a.curve_games, **COLLECT)  # its first games are the main data
    pool = env.prepare_data(pool_raw)
    five = env.prepare_data(kc.Dataset.from_trajectories(pool_raw.states[: a.games],
                                                         pool_raw.inputs[: a.games], meta=pool_raw.meta))
    seeds = list(range(a.curve_seeds))
    rows = []
    for n in a.curve_pairs:
        n = five.n_transitions if n is None else n
        if n > pool.n_transitions:
            continue
        d = pool.head(n)
        games = len({int(e) for e in d.episode_ids})
        tag = f"{games} games" + (" (beyond five games)" if games > GAMES else "")
        u0 = env.equilibrium_input(d)
        dkrc = train_dkrc(env, d, u0, a.dkrc_params, {"learning_curve_pairs": n})
        dmd = kc.KoopmanModel(kc.Identity(), ridge=RIDGE, u0=u0).fit(d, env.goal)
        for name, model in (("dkrc", dkrc), ("dmd", dmd)):
            ctrl = koopman_controllers(env, model, nmpc=False)["mpc"]
            df, _, ms = play(env, ctrl, seeds, f"{name} + mpc, {n} pairs", name, "mpc", tag, n,
                             progress, a.steps)
            rows.append({"pairs": n, "games": games, "label": tag, "model": name,
                         "u0_main": u0[0], "best_epoch": model.meta_.get("best_epoch"),
                         "episodes": len(df), "mean_return": df["return"].mean(),
                         "std_return": df["return"].std(), "landed_pct": 100 * df["success"].mean(),
                         "median_solve_ms": float(np.median(ms))})
    return pd.DataFrame(rows)


if __name__ == "__main__":
    main()
