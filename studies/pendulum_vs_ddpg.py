"""DKRC against reinforcement learning: the DKRC paper's comparison with DDPG, on the pendulum.

    python studies/pendulum_vs_ddpg.py                # the README's table (shipped policies)
    python studies/pendulum_vs_ddpg.py --retrain      # retrain DDPG (20k steps, RL Zoo settings)
    python studies/pendulum_vs_ddpg.py --algos ddpg td3 sac
    python studies/pendulum_vs_ddpg.py --lander --lander-steps 50000
    python studies/pendulum_vs_ddpg.py --lander-only --methods rl lqr mpc nmpc   # the lander table
    python studies/pendulum_vs_ddpg.py --quick        # seconds, for the tests

Methods, each run by ``koopctl.evaluate`` in the real gymnasium environment on the same seeds
(``--episodes`` of them, from ``--seed-offset``) and from each start in ``--starts``:

- the RL policies (``--algos``, default DDPG), Stable-Baselines3 with the RL Zoo's published
  Pendulum-v1 hyperparameters (Zoo: DDPG −152 ± 94 after 20k steps). A policy is loaded from
  ``models/pendulum_<algo>`` when that folder holds one trained with the asked algorithm,
  steps and seed; otherwise it is trained. A trained policy is saved there if the folder holds
  no policy yet or ``--retrain`` is given, else into ``<out>/policies`` (never in ``--quick``);
- DKRC + LinearMPC (horizon ``--horizon``) and DKRC + NonlinearMPC (horizon
  ``--nmpc-horizon``, default 60, terminal ``--nmpc-terminal``, default "stage": the best DKRC
  configuration of ``studies/controller_benchmark.py``) on the shipped model
  ``models/pendulum_dkrc`` (``--dkrc load``; ``--dkrc train`` fits a new one on freshly
  collected data);
- the bilinear DKRC model ``models/pendulum_dkrc_bilinear`` (``--dkrc-bilinear-model``; N = 24,
  z⁺ = Az + Bv + vHz) with its default controllers at ``--bilinear-horizon`` (default 30):
  ``NonlinearMPC(model, 30, env.Q, env.R, env.bounds)`` and ``LinearMPC`` (the same
  arguments; for a bilinear model it solves the QP along the model's rollout of its last plan),
  in the rows "DKRC bilinear + ..." (``--methods mpc`` / ``nmpc``; skipped when the folder has
  no model);
- with ``--dkrc-budgets 5 20``: DKRC trained in the study on 5 and 20 freshly collected games
  (200 steps each), with the same controllers: how much data DKRC needs;
- the oracle: MPC on the true pendulum model (needs no training data);
- with ``--methods learn`` (in the default): the closed-loop Koopman learners of
  :func:`koopctl.learn` (``--learners edmd dkrc``: EDMD ``Polynomial(2)`` and DKRC, both
  bilinear, with LinearMPC L = 30; the learner's defaults, 6000 environment samples), once per
  learner seed in ``--learn-seeds`` (default 0 1), each into its resumable folder
  ``<out>/learn/<learner>_seed<s>``, evaluated on reset seeds = the evaluation seeds and hanging
  seeds = the first 20 of them; the summary gets the iteration each learner returns (the best
  on its validation seeds), with every sample the run collected;
- DDPG's learning curve: the policy after every ``--curve-every`` steps of the same training
  (``train_rl(checkpoints=...)``), evaluated on the learners' evaluation seeds. It is kept next
  to the shipped policy (``models/pendulum_ddpg/learning_curve.csv``) and recomputed (a DDPG
  retraining) only when missing or made with other seeds; ``learning_curves.png`` puts it and
  the learners' curves on the same axes (return against environment samples).

Samples and training time: for RL, the environment transitions SB3 trained on and the wall time
of ``learn``; for DKRC, the transitions of its training set (``meta_["n_transitions"]``), all
transitions collected (training, validation and test), and the trainer's wall time as recorded
in the model.

Writes into ``--out``: ``summary.csv`` (one row per method and start), ``episodes.csv`` (one row
per episode), ``phase_<start>.png`` (the paper's figure: trajectories in (θ, θ̇) over the energy
level lines, RL left, the best DKRC row right) and ``comparison.json`` (arguments, versions, training
records). With ``--lander`` the same for LunarLanderContinuous-v3, into ``<out>/lander``
(``--lander-only``: the lander alone), on seeds ``--seed-offset`` … ``+ --lander-episodes``:

- DDPG as above with the Zoo's LunarLanderContinuous settings but ``--lander-steps`` (default
  50000; the Zoo trains 300000), the step count in the method name, e.g. "DDPG (50000 steps)";
  policy in ``models/lander_ddpg``;
- the DKRC rows as ``studies/lunar_lander.py`` makes them, from the library's lander preset:
  the model ``models/lander_dkrc`` (``--dkrc train`` and ``--dkrc-budgets``: the recipe that
  model records in its metadata, i.e. games of uniform inputs cut to upright free flight by
  ``env.prepare_data``, u0 = ``env.equilibrium_input``, the hover input), and the controllers
  LQR (``--methods lqr``, lander only), LinearMPC (horizon 30, daqp) and NonlinearMPC (horizon
  20, real-time iteration), all with ``terminal="dare"``; ``kc.evaluate`` applies the preset's
  touchdown phase, at the table's height ``LANDER_TOUCHDOWN_Y`` (engines off below y = 0.02),
  without which a lifted model of free flight
  hovers over the pad and never lands. ``--horizon`` and ``--nmpc-mode`` are the
  pendulum's; there is no oracle and no phase figure. DKRC's environment samples are the
  transitions of the five collected games (``pairs_collected``), its training samples the
  upright free-flight pairs the model is fitted on;
- with ``--methods learn``: the closed-loop learners on the lander (``--lander-learners dmd
  dkrc``), each the lander recipe inside :func:`koopctl.learn`: DMD (``Identity``, ridge 0.01)
  or DKRC with the shipped model's ``dkrc_params``, linear form, the table's LinearMPC (L = 30,
  daqp, terminal "dare"); ``kc.learn`` fits every model on ``env.prepare_data`` with u0 =
  ``env.equilibrium_input`` (the recipe above). Five games of uniform random inputs, then four
  iterations of two controller episodes of 400 steps (``LANDER_LEARN``); evaluated on the
  table's seeds with the table's touchdown, the lander's own success test (landed between the
  flags). Folders ``<out>/lander/learn/<learner>_seed<s>``, figure
  ``<out>/lander/learning_curves.png`` and ``learning_curves.csv``; the learners' returned
  iterations join the lander summary.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import pandas as pd

import koopctl as kc
from koopctl.baselines import ALGOS, RLPolicy, train_rl
from koopctl.plots import plot_phase_comparison

ROOT = Path(__file__).resolve().parents[1]


LANDER_MPC_HORIZON = 30  # studies/lunar_lander.py's MPC_HORIZON and NMPC_HORIZON
LANDER_NMPC_HORIZON = 20
LANDER_TOUCHDOWN_Y = 0.02  # the lander table's touchdown height (the preset's default is 0.015)


_CONTROLLER_NAMES = {"lqr": "LQR", "mpc": "LinearMPC", "nmpc": "NonlinearMPC"}

#: the lander learners' schedule: the recipe's five games of uniform inputs (episodes end at a crash,
#: about 120 steps), then 4 iterations of 2 controller episodes of 400 steps (a landing takes ~390)
LANDER_LEARN = {"initial_episodes": 5, "initial_policy": "uniform", "iterations": 4,
                "episodes_per_iteration": 2, "steps": 400}


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--algos", nargs="+", choices=ALGOS, default=["ddpg"], help="RL algorithms (default ddpg)")
    p.add_argument("--steps", type=int, default=20000, help="RL training steps (default 20000, the Zoo's)")
    p.add_argument("--seed", type=int, default=0, help="seed of RL training and of DKRC data/training")
    p.add_argument("--retrain", action="store_true", help="train the RL policies even if a saved one matches")
    p.add_argument("--episodes", type=int, default=50, help="evaluation episodes per method and start")
    p.add_argument("--seeds", type=int, nargs="+", default=None, help="explicit evaluation seeds")
    p.add_argument("--seed-offset", type=int, default=0, help="first evaluation seed (default 0)")
    p.add_argument("--starts", nargs="+", default=["reset", "hanging"], help="pendulum starts")
    p.add_argument("--horizon", type=int, default=20, help="horizon of the DKRC MPCs (default 20)")
    p.add_argument("--oracle-horizon", type=int, default=60, help="horizon of the oracle MPC (default 60)")
    p.add_argument("--nmpc-mode", choices=["rti", "converged"], default="rti")
    p.add_argument("--nmpc-horizon", type=int, default=60,
                   help="horizon of the DKRC NonlinearMPC (default 60)")
    p.add_argument("--nmpc-terminal", choices=["stage", "dare"], default="stage",
                   help="terminal weight of the DKRC NonlinearMPC (default 'stage': Q on the "
                        "final state; the best DKRC row of studies/controller_benchmark.py)")
    p.add_argument("--methods", nargs="+", default=["rl", "mpc", "nmpc", "oracle", "learn"],
                   choices=["rl", "lqr", "mpc", "nmpc", "oracle", "learn"],
                   help="which rows to run (lqr: the lander only)")
    p.add_argument("--dkrc", choices=["auto", "load", "train"], default="auto",
                   help="load models/pendulum_dkrc (auto: if present, else train)")
    p.add_argument("--dkrc-model", type=Path, default=ROOT / "models" / "pendulum_dkrc")
    p.add_argument("--dkrc-bilinear-model", type=Path, default=ROOT / "models" / "pendulum_dkrc_bilinear",
                   help="the bilinear DKRC model of the 'DKRC bilinear' rows")
    p.add_argument("--bilinear-horizon", type=int, default=30,
                   help="horizon of the bilinear DKRC rows' LinearMPC and NonlinearMPC (default 30)")
    p.add_argument("--dkrc-episodes", type=int, default=40, help="episodes collected for --dkrc train")
    p.add_argument("--dkrc-epochs", type=int, default=None, help="override DKRC's default epochs")
    p.add_argument("--dkrc-budgets", type=int, nargs="*", default=[],
                   help="also train DKRC in the study on this many games each (e.g. 5 20), "
                        "for the sample-efficiency question")
    p.add_argument("--policy-dir", type=Path, default=ROOT / "models",
                   help="where RL policies are looked up and saved (<dir>/pendulum_<algo>, <dir>/lander_<algo>)")
    p.add_argument("--lander", action="store_true", help="also run the comparison on LunarLanderContinuous-v3")
    p.add_argument("--lander-only", action="store_true", help="run the lander comparison alone")
    p.add_argument("--lander-steps", type=int, default=50000,
                   help="RL training steps on the lander (the Zoo uses 300000; default 50000)")
    p.add_argument("--lander-episodes", type=int, default=50, help="evaluation episodes on the lander (50)")
    p.add_argument("--lander-dkrc-model", type=Path, default=ROOT / "models" / "lander_dkrc")
    p.add_argument("--learners", nargs="+", choices=["edmd", "dkrc"], default=["edmd", "dkrc"],
                   help="closed-loop learners (pendulum, --methods learn)")
    p.add_argument("--lander-learners", nargs="+", choices=["dmd", "dkrc"], default=["dmd", "dkrc"],
                   help="closed-loop learners on the lander (--lander, --methods learn)")
    p.add_argument("--learn-seeds", type=int, nargs="+", default=[0, 1], help="learner seeds")
    p.add_argument("--learn-iterations", type=int, default=None, help="default: kc.learn's")
    p.add_argument("--curve-every", type=int, default=2000,
                   help="DDPG learning curve: a checkpoint every this many steps (default 2000)")
    p.add_argument("--threads", type=int, default=1, help="torch threads for training (default 1)")
    p.add_argument("--out", type=Path, default=Path("results/pendulum_vs_ddpg"))
    p.add_argument("--quick", action="store_true", help="tiny settings, for the tests")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    a.lander = a.lander or a.lander_only
    a.hyperparams = None
    a.episode_steps = None
    if a.quick:
        a.steps, a.episodes, a.horizon, a.oracle_horizon = 400, 2, 8, 10
        a.nmpc_horizon = 8
        a.hyperparams = {"learning_starts": 200, "policy_kwargs": {"net_arch": [32, 32]}}
        a.episode_steps = 60
        a.dkrc_episodes, a.dkrc_epochs = 12, 3 if a.dkrc_epochs is None else a.dkrc_epochs
        a.lander_steps, a.lander_episodes = 300, 1
        a.curve_every = 200
        a.bilinear_horizon = 8
        a.learn_kw = {"initial_episodes": 2, "iterations": 1, "episodes_per_iteration": 1,
                      "steps": 60, "evaluation_steps": 60}
        a.lander_learn_kw = {**LANDER_LEARN, "initial_episodes": 2, "iterations": 1,
                             "episodes_per_iteration": 1, "steps": 60, "evaluation_steps": 60}
    else:
        a.learn_kw = {}
        a.lander_learn_kw = dict(LANDER_LEARN)
    if a.learn_iterations is not None:
        a.learn_kw["iterations"] = a.lander_learn_kw["iterations"] = a.learn_iterations
    a.eval_seeds = a.seeds if a.seeds is not None else list(range(a.seed_offset, a.seed_offset + a.episodes))
    return a


# ---------------------------------------------------------------------------------- training
def _matches(meta: dict, algo: str, steps: int, seed: int, env) -> bool:
    return (meta.get("algo") == algo and meta.get("steps") == steps and meta.get("seed") == seed
            and meta.get("env", {}).get("env_id") == env.env_id)


def get_policy(env, tag: str, algo: str, steps: int, a) -> tuple[RLPolicy, str]:
    """Load the saved policy if it matches the asked settings, else train (and maybe save) one."""
    shipped = a.policy_dir / f"{tag}_{algo}"
    if not a.quick and not a.retrain and (shipped / "policy.json").is_file():
        pol = RLPolicy.load(shipped)
        if _matches(pol.meta, algo, steps, a.seed, env) and "overrides" not in pol.meta.get("hyperparams_source", ""):
            return pol, f"loaded {shipped}"
        print(f"{shipped} holds a policy with other settings; training a new one")
    pol = train_rl(env, algo, steps=steps, seed=a.seed, hyperparams=a.hyperparams,
                   progress=not a.no_progress, num_threads=a.threads)
    if a.quick or ((shipped / "policy.json").is_file() and not a.retrain):
        dest = a.out / "policies" / f"{tag}_{algo}"
    else:
        dest = shipped
    pol.save(dest)
    return pol, f"trained ({pol.meta['train_time_s']:.0f} s), saved to {dest}"


def train_dkrc(env, a, episodes: int, steps: int):
    """A DKRC model fitted on ``episodes`` freshly collected games (70/15/15 split by game).

    On the lander: ``studies/lunar_lander.py``'s pipeline (``steps`` is its ``COLLECT``'s).
    """
    if getattr(env, "kind", "") == "lander":
        return train_lander_dkrc(env, a, episodes)
    data = kc.collect(env, episodes=episodes, steps=steps, seed=a.seed)
    train, val, _ = data.split((0.7, 0.15, 0.15), seed=a.seed)
    kw = {"random_state": a.seed, "num_threads": a.threads, "progress": not a.no_progress}
    if a.dkrc_epochs is not None:
        kw["epochs"] = a.dkrc_epochs
    t0 = time.perf_counter()
    model = kc.DKRC(**kw).fit(train, val, goal=env.goal)
    model.meta_.setdefault("train_time_s", round(time.perf_counter() - t0, 3))
    model.meta_["n_transitions_collected"] = data.n_transitions  # training + validation + test
    return model, f"trained on {data}"


def train_lander_dkrc(env, a, games: int):
    """A lander DKRC model made with the recipe the shipped model records, on ``games`` games.

    That recipe is ``studies/lunar_lander.py --train``'s: games collected with its settings
    (``meta["collect"]``), cut to upright free flight (``env.prepare_data``), u0 = the hover
    input (``env.equilibrium_input``); the DKRC lift (``meta["dkrc_params"]``) trained on the
    inputs centred at u0 (4/5 of the games, 1/5 validation), then A, B, C refitted with that u0.
    """
    recipe = kc.load(a.lander_dkrc_model).meta_
    raw = kc.collect(env, episodes=games, **recipe["collect"])
    data = env.prepare_data(raw)
    u0 = env.equilibrium_input(data)
    params = dict(kc.DKRC.from_params(recipe["dkrc_params"]).get_params(), random_state=a.seed,
                  num_threads=a.threads, progress=not a.no_progress)
    if a.dkrc_epochs is not None:
        params["epochs"] = a.dkrc_epochs

    def centred(d):
        return kc.Dataset.from_trajectories(d.states, [u - u0 for u in d.inputs], meta=d.meta)

    train, val = data.split((0.8, 0.2), seed=0) if data.n_trajectories >= 2 else (data, None)
    t0 = time.perf_counter()
    lift = kc.DKRC(**params).fit(centred(train), None if val is None else centred(val), env.goal)
    info = {"games": games, "pairs_collected": raw.n_transitions, "pairs": data.n_transitions,
            "collect": recipe["collect"], "dkrc_params": params, "u0": u0.tolist(),
            **{k: lift.meta_.get(k) for k in ("best_epoch", "epochs_run", "stop_reason", "train_time_s")},
            "train_wall_s": round(time.perf_counter() - t0, 2)}
    model = kc.KoopmanModel(lift.dictionary, ridge=recipe["ridge"], u0=u0).fit(data, env.goal, meta=info)
    return model, (f"trained with {a.lander_dkrc_model}'s recipe on {games} games "
                   f"({data.n_transitions} of {raw.n_transitions} pairs in upright free flight)")


def get_dkrc(env, model_path: Path, a, episodes: int, steps: int):
    """The DKRC model: loaded from ``model_path`` or trained on freshly collected data."""
    if a.dkrc == "load" or (a.dkrc == "auto" and (model_path / "model.json").is_file()):
        return kc.load(model_path), f"loaded {model_path}"
    return train_dkrc(env, a, episodes, steps)


def _dkrc_samples(model) -> tuple[int, int | None, float | None]:
    meta = model.meta_
    n_train = int(meta.get("n_transitions") or model.fit_info_.get("n_transitions"))
    collected = meta.get("n_transitions_collected", meta.get("pairs_collected"))  # pendulum, lander
    if collected is None and meta.get("episodes") and meta.get("steps"):
        # every transition collected (exact unless episodes ended early, as lander crashes do)
        collected = int(meta["episodes"]) * int(meta["steps"])
    t = meta.get("train_time_s")
    return n_train, collected, None if t is None else float(t)


# ---------------------------------------------------------------------------------- comparison
def build_methods(env, tag: str, a, rl_steps: int, dkrc_path: Path, dkrc_episodes: int,
                  dkrc_steps: int) -> tuple[list[dict], dict]:
    """Every method as {name, ctrl, env_samples, train_samples, train_time_s}, plus records."""
    methods, records = [], {}
    if "rl" in a.methods:
        for algo in a.algos:
            pol, how = get_policy(env, tag, algo, rl_steps, a)
            print(f"{algo}: {pol} — {how}")
            name = algo.upper() if tag == "pendulum" else f"{algo.upper()} ({rl_steps} steps)"
            methods.append({"method": name, "family": "rl", "ctrl": pol,
                            "env_samples": pol.meta["env_samples"], "train_samples": pol.meta["env_samples"],
                            "train_time_s": pol.meta["train_time_s"]})
            records[name] = {k: v for k, v in pol.meta.items() if k != "env"} | {"how": how}
    lander = tag == "lander"
    want = [m for m in ("lqr", "mpc", "nmpc") if m in a.methods]
    if "lqr" in want and not lander:
        print("lqr: a DKRC + LQR row is run on the lander only; skipped on the pendulum")
        want.remove("lqr")
    dkrcs = []
    if want:
        dkrcs.append(("DKRC", *get_dkrc(env, dkrc_path, a, dkrc_episodes, dkrc_steps)))
        for b in a.dkrc_budgets:
            dkrcs.append((f"DKRC[{b} games]", *train_dkrc(env, a, b, dkrc_steps)))
        bil = a.dkrc_bilinear_model
        if not lander and (bil / "model.json").is_file():
            dkrcs.append(("DKRC bilinear", kc.load(bil), f"loaded {bil}"))
        elif not lander:
            print(f"DKRC bilinear: no model at {bil}; its rows are skipped")
    for label, model, how in dkrcs:
        print(f"{label}: {model} — {how}")
        if model is None:
            continue
        n_train, collected, t = _dkrc_samples(model)
        records[label] = {"how": how, "n_lift": model.n_lift_, "train_samples": n_train,
                          "env_samples_collected": collected, "train_time_s": t,
                          "meta": {k: v for k, v in model.meta_.items() if k in (
                              "seed", "episodes", "steps", "policy", "best_epoch", "epochs_run",
                              "stop_reason", "train_time_s", "games", "pairs", "pairs_collected",
                              "u0", "train_wall_s")},
                          "form": getattr(model, "form", "linear")}
        if label == "DKRC bilinear":
            records[label]["controllers"] = (
                f"LinearMPC and NonlinearMPC(model, {a.bilinear_horizon}, env.Q, env.R, "
                f"env.bounds), their defaults")
        Q, R, bounds = env.Q, env.R, env.bounds
        if lander:  # studies/lunar_lander.py's controllers; the preset adds the touchdown phase
            built = {"lqr": kc.LQR(model, Q, R, bounds),
                     "mpc": kc.LinearMPC(model, LANDER_MPC_HORIZON, Q, R, bounds, solver="daqp",
                                         terminal="dare"),
                     "nmpc": kc.NonlinearMPC(model, LANDER_NMPC_HORIZON, Q, R, bounds, mode="rti",
                                             terminal="dare")}
            records[label]["controllers"] = (
                f"LQR, LinearMPC (horizon {LANDER_MPC_HORIZON}, daqp), NonlinearMPC (horizon "
                f"{LANDER_NMPC_HORIZON}, rti), terminal 'dare'; the preset's touchdown phase "
                f"(engines off at y <= {env.phases[0].when.threshold})")
        for key in want:
            name = f"{label} + {_CONTROLLER_NAMES[key]}"
            if lander:
                ctrl = built[key]
            elif label == "DKRC bilinear":  # the bilinear model's default controllers
                ctrl = getattr(kc, _CONTROLLER_NAMES[key])(model, a.bilinear_horizon, Q, R, bounds)
            else:
                cls = getattr(kc, _CONTROLLER_NAMES[key])
                if key == "mpc":
                    ctrl = cls(model, a.horizon, Q, R, bounds)
                else:
                    ctrl = cls(model, a.nmpc_horizon, Q, R, bounds, mode=a.nmpc_mode,
                               terminal=a.nmpc_terminal)
            records[label].setdefault("controller_settings", {})[name] = {
                "class": type(ctrl).__name__, "horizon": getattr(getattr(ctrl, "ocp", None), "horizon", None)}
            methods.append({"method": name, "family": "dkrc", "ctrl": ctrl,
                            "env_samples": collected if collected is not None else n_train,
                            "train_samples": n_train, "train_time_s": t})
    if "oracle" in a.methods and getattr(env, "kind", "") == "pendulum":
        methods.append({"method": "Oracle MPC (true model)", "family": "oracle",
                        "ctrl": kc.OracleMPC(env, horizon=a.oracle_horizon),
                        "env_samples": 0, "train_samples": 0, "train_time_s": 0.0})
    return methods, records


def run(env, tag: str, out: Path, a, rl_steps: int, seeds: list[int], starts: list[str],
        dkrc_path: Path, dkrc_episodes: int, dkrc_steps: int) -> pd.DataFrame:
    methods, records = build_methods(env, tag, a, rl_steps, dkrc_path, dkrc_episodes, dkrc_steps)
    rows, episodes, trajs = [], [], {}
    for meth in methods:
        for start in starts:
            t0 = time.perf_counter()
            df, tr = kc.evaluate(env, meth["ctrl"], seeds=seeds, start=start, steps=a.episode_steps,
                                 progress=not a.no_progress, return_trajectories=True)
            wall = time.perf_counter() - t0
            trajs[meth["method"], start] = tr
            episodes.append(df.assign(method=meth["method"]))
            succ = df["success"].astype(float)
            rows.append({
                "method": meth["method"], "start": start, "episodes": len(df),
                "mean_return": df["return"].mean(), "std_return": df["return"].std(ddof=0),
                "success_rate": succ.mean(),
                "mean_steps_to_success": pd.to_numeric(df["steps_to_success"], errors="coerce").mean(),
                "env_samples": meth["env_samples"], "train_samples": meth["train_samples"],
                "train_time_s": meth["train_time_s"],
                "median_solve_ms": df["median_solve_ms"].median(),
                "solver_failures": int(df["solver_failures"].sum()),
                "bound_violations": int(df["bound_violations"].sum()),
                "eval_wall_s": round(wall, 1),
            })
            r = rows[-1]
            print(f"{r['method']:<28} {start:<8} return {r['mean_return']:8.1f} ± {r['std_return']:6.1f}  "
                  f"success {r['success_rate']:.0%}  ({wall:.0f} s)")
    summary = pd.DataFrame(rows)
    out.mkdir(parents=True, exist_ok=True)
    summary.to_csv(out / "summary.csv", index=False)
    if episodes:
        pd.concat(episodes, ignore_index=True).to_csv(out / "episodes.csv", index=False)
    else:  # only learners (--methods learn): they append to a fresh file, not to an old run's
        (out / "episodes.csv").unlink(missing_ok=True)
    if tag == "pendulum" and methods:
        rl = [m["method"] for m in methods if m["family"] == "rl"]
        dk = [m["method"] for m in methods if m["family"] == "dkrc"]
        for start in starts:
            at = summary[summary.start == start].set_index("method")
            # the paper: RL left, DKRC right (the DKRC row with the best mean return, so named)
            best = [max(dk, key=lambda n: at.loc[n, "mean_return"])] if dk else []
            panels = {}
            for name in rl[:1] + best:
                r = at.loc[name]
                tag_ = " (best DKRC row)" if name in best and len(dk) > 1 else ""
                panels[f"{name}{tag_}: return {r.mean_return:.0f}, success {r.success_rate:.0%}"] = \
                    trajs[name, start]
            if panels:
                plot_phase_comparison(env, panels, out / f"phase_{start}.png",
                                      title=f"Pendulum from start '{start}': first {min(10, len(seeds))} "
                                            f"of {len(seeds)} evaluation episodes")
    (out / "comparison.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(a).items()}, "env": env.to_dict(), "seeds": seeds,
         "starts": starts, "versions": kc.io.package_versions(), "training": records},
        indent=2, default=str))
    return summary


# ---------------------------------------------------------------------------------- closed loop
def learner_evaluation(seeds: list[int]) -> dict[str, list[int]]:
    """The learners' evaluation seeds: reset = the study's seeds, hanging = the first 20 of them."""
    return {"reset": list(seeds), "hanging": list(seeds)[:20]}


def _learners(env, tag: str, a) -> list[tuple[str, str, object, object]]:
    """(folder name, label, unfitted model, controller factory) of every closed-loop learner."""
    Q, R, bounds = env.Q, env.R, env.bounds
    out = []
    if tag == "lander":  # the lander table's LinearMPC and the shipped model's recipe
        recipe = kc.load(a.lander_dkrc_model).meta_

        def controller(m):
            return kc.LinearMPC(m, LANDER_MPC_HORIZON, Q, R, bounds, solver="daqp", terminal="dare")

        controller.__qualname__ = (f"LinearMPC(model, {LANDER_MPC_HORIZON}, env.Q, env.R, "
                                   f"env.bounds, solver='daqp', terminal='dare')")
        for name in a.lander_learners:
            for s in a.learn_seeds:
                if name == "dmd":
                    model, label = kc.KoopmanModel(kc.Identity(), ridge=recipe["ridge"]), "DMD"
                else:
                    kw = {k: v for k, v in
                          kc.DKRC.from_params(recipe["dkrc_params"]).get_params().items()
                          if k not in ("random_state", "num_threads", "progress")}
                    kw.update(random_state=s, num_threads=a.threads)
                    if a.dkrc_epochs is not None:
                        kw["epochs"] = a.dkrc_epochs
                    model, label = kc.DKRC(**kw), "DKRC"
                out.append((f"{name}_seed{s}", f"{label} closed loop (seed {s})", model, controller, s))
        return out

    def controller(m):
        return kc.LinearMPC(m, 30, Q, R, bounds)

    controller.__qualname__ = "LinearMPC(model, 30, env.Q, env.R, env.bounds)"
    for name in a.learners:
        for s in a.learn_seeds:
            if name == "edmd":
                model = kc.KoopmanModel(kc.Polynomial(2), form="bilinear")
                label = f"EDMD closed loop (seed {s})"
            else:
                kw = {"form": "bilinear", "random_state": s, "num_threads": a.threads}
                if a.dkrc_epochs is not None:
                    kw["epochs"] = a.dkrc_epochs
                model = kc.DKRC(**kw)
                label = f"DKRC closed loop (seed {s})"
            out.append((f"{name}_seed{s}", label, model, controller, s))
    return out


def run_learners(env, a, tag: str = "pendulum", out: Path | None = None,
                 seeds: list[int] | None = None) -> tuple[list[dict], dict, pd.DataFrame]:
    """The closed-loop learners: summary rows (the returned iteration, best on validation), their
    histories by label, and that iteration's evaluation episodes (``episodes.csv`` rows, with
    ``method``).

    Pendulum: evaluated on reset = the study's seeds and hanging = the first 20 of them, the
    learner's defaults. Lander: on ``seeds`` from reset, with ``LANDER_LEARN``'s schedule.
    """
    out = a.out if out is None else out
    if tag == "lander":
        ev, kw = {"reset": list(seeds)}, a.lander_learn_kw
    else:
        ev, kw = learner_evaluation(a.eval_seeds), a.learn_kw
    rows, curves, episodes = [], {}, []
    for folder, label, model, controller, s in _learners(env, tag, a):
        t0 = time.perf_counter()
        res = kc.learn(env, model=model, controller=controller, seed=s, evaluation=ev,
                       out=out / "learn" / folder, progress=not a.no_progress, **kw)
        h = res.history
        curves[label] = h
        last = h.iloc[res.best_iteration]  # the returned model: best on the validation seeds
        print(f"{label}: {int(h.env_samples.iloc[-1])} samples, iteration {res.best_iteration}: " + ", ".join(
            f"{st} {last[f'return_{st}']:.1f} / {last[f'success_{st}']:.0%}" for st in ev)
            + f" ({time.perf_counter() - t0:.0f} s this run)")
        for st, sds in ev.items():
            g = res.evaluations[(res.evaluations.iteration == last.iteration)
                                & (res.evaluations.start == st)]
            episodes.append(g.drop(columns="iteration").assign(method=f"{label} + LinearMPC"))
            rows.append({
                "method": f"{label} + LinearMPC", "start": st, "episodes": len(sds),
                "mean_return": last[f"return_{st}"], "std_return": last[f"std_{st}"],
                "success_rate": last[f"success_{st}"],
                "mean_steps_to_success": pd.to_numeric(g["steps_to_success"], errors="coerce").mean(),
                "env_samples": int(h.env_samples.iloc[-1]),
                "train_samples": int(last.get("fit_samples", last.env_samples)),
                "train_time_s": round(float(h["fit_s"].sum()), 1),
                "median_solve_ms": g["median_solve_ms"].median(),
                "solver_failures": int(g["solver_failures"].sum()),
                "bound_violations": int(g["bound_violations"].sum()),
                "eval_wall_s": round(float(h["eval_s"].iloc[-1]), 1),
            })
    return rows, curves, (pd.concat(episodes, ignore_index=True) if episodes else pd.DataFrame())


def _append_episodes(path: Path, more: pd.DataFrame) -> None:
    if len(more):
        old = pd.read_csv(path) if path.is_file() else pd.DataFrame()
        pd.concat([old, more], ignore_index=True).to_csv(path, index=False)


def write_curves(curves: dict, out: Path, title: str, references: dict | None = None) -> Path:
    """``learning_curves.png`` and ``learning_curves.csv`` (one row per curve point, ``method``)."""
    from koopctl.learning import plot_learning_curves

    plot_learning_curves(curves, out / "learning_curves.png", references=references, title=title)
    pd.concat([h.assign(method=k) for k, h in curves.items()], ignore_index=True).to_csv(
        out / "learning_curves.csv", index=False)
    return out / "learning_curves.png"


def ddpg_curve(env, a) -> pd.DataFrame:
    """DDPG's return against environment samples on the learners' evaluation seeds.

    Read from ``<policy-dir>/pendulum_ddpg/learning_curve.csv`` when it was made with these seeds,
    steps and checkpoints; otherwise DDPG is retrained with checkpoints (the same training as the
    shipped policy: the checkpoints read nothing random) and each checkpoint evaluated.
    """
    ev = learner_evaluation(a.eval_seeds)
    marks = list(range(a.curve_every, a.steps + 1, a.curve_every))
    tag = json.dumps({"evaluation": ev, "steps": a.steps, "seed": a.seed, "checkpoints": marks},
                     sort_keys=True)
    shipped = a.policy_dir / "pendulum_ddpg"
    path = shipped / "learning_curve.csv"
    if not a.quick and path.is_file():
        df = pd.read_csv(path)
        if "settings" in df and df["settings"].iloc[0] == tag:
            print(f"DDPG learning curve: loaded {path}")
            return df
    t0 = time.perf_counter()
    pol = train_rl(env, "ddpg", steps=a.steps, seed=a.seed, hyperparams=a.hyperparams,
                   progress=not a.no_progress, num_threads=a.threads, checkpoints=marks)
    train_s = time.perf_counter() - t0
    rows = []
    for k, p in pol.checkpoints:
        row = {"env_samples": k}
        for st, seeds in ev.items():
            df = kc.evaluate(env, p, seeds=seeds, start=st, steps=a.episode_steps, progress=False)
            row[f"return_{st}"] = df["return"].mean()
            row[f"std_{st}"] = df["return"].std(ddof=0)
            row[f"success_{st}"] = df["success"].astype(float).mean()
        rows.append(row)
    df = pd.DataFrame(rows).assign(train_time_s=round(train_s, 1), settings=tag)
    same = False
    if not a.quick and (shipped / "policy.json").is_file():
        import numpy as np

        X = np.random.default_rng(0).normal(size=(256, env.n_state))
        same = bool(np.array_equal(RLPolicy.load(shipped).act(X), pol.act(X)))
    dest = path if same else a.out / "ddpg_learning_curve.csv"
    dest.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(dest, index=False)
    print(f"DDPG learning curve: retrained in {train_s:.0f} s, final policy "
          f"{'equals' if same else 'differs from'} the shipped one; wrote {dest}")
    return df


def main(argv=None) -> pd.DataFrame:
    a = parse_args(argv)
    parts, written = [], []
    if not a.lander_only:
        env = kc.make_env("Pendulum-v1")
        summary = run(env, "pendulum", a.out, a, a.steps, a.eval_seeds, a.starts, a.dkrc_model,
                      a.dkrc_episodes, 200 if not a.quick else 60)
        if "learn" in a.methods:
            t0 = time.perf_counter()
            rows, curves, eps = run_learners(env, a)
            summary = pd.concat([summary, pd.DataFrame(rows)], ignore_index=True)
            summary.to_csv(a.out / "summary.csv", index=False)
            _append_episodes(a.out / "episodes.csv", eps)
            print(f"closed-loop learners: {time.perf_counter() - t0:.0f} s")
            if "rl" in a.methods:
                t0 = time.perf_counter()
                curves = {"DDPG (SB3, RL Zoo settings)": ddpg_curve(env, a), **curves}
                print(f"DDPG learning curve: {time.perf_counter() - t0:.0f} s")
            written.append(write_curves(
                curves, a.out, "Pendulum-v1: evaluation return against environment samples",
                references={"target −150": -150.0}))
        parts.append(summary.assign(env=env.env_id))
        written.append(a.out / "summary.csv")
    if a.lander:
        lander = kc.make_env("LunarLanderContinuous-v3",
                             phases=[kc.envs.LanderPreset.touchdown_phase(LANDER_TOUCHDOWN_Y)])
        seeds = list(range(a.seed_offset, a.seed_offset + a.lander_episodes))
        recipe = kc.load(a.lander_dkrc_model).meta_  # the paper's five games, as the model was made
        lsum = run(lander, "lander", a.out / "lander", a, a.lander_steps, seeds, ["reset"],
                   a.lander_dkrc_model, int(recipe["games"]), int(recipe["collect"]["steps"]))
        if "learn" in a.methods:
            rows, curves, eps = run_learners(lander, a, "lander", a.out / "lander", seeds)
            lsum = pd.concat([lsum, pd.DataFrame(rows)], ignore_index=True)
            lsum.to_csv(a.out / "lander" / "summary.csv", index=False)
            _append_episodes(a.out / "lander" / "episodes.csv", eps)
            written.append(write_curves(
                curves, a.out / "lander",
                f"{lander.env_id}\nseeds {seeds[0]}–{seeds[-1]}, touchdown at y = {LANDER_TOUCHDOWN_Y}"))
        parts.append(lsum.assign(env=lander.env_id))
        written.append(a.out / "lander" / "summary.csv")
    summary = pd.concat(parts, ignore_index=True)
    cols = ["method", "start", "mean_return", "std_return", "success_rate", "env_samples",
            "train_samples", "train_time_s"]
    with pd.option_context("display.width", 160, "display.float_format", "{:.4g}".format):
        print(summary[[c for c in ["env", *cols] if c in summary]].to_string(index=False))
    print("wrote " + ", ".join(map(str, written)))
    return summary


if __name__ == "__main__":
    main(sys.argv[1:])
