"""DKRC ablation on Pendulum-v1: what each loss term and option changes, in each model form.

Every configuration is the trainer's default with one thing changed, trained on the same data
with the same seed and time budget, once per model form (``--forms``: the lift trained for and
fitted with z⁺ = Az + Bv, or z⁺ = Az + Bv + Σ vᵢHᵢz); EDMD with thin-plate RBFs of the same lift
size, in each form, is the reference. Writes one CSV row per configuration and form: per-state
prediction RMSE on the test trajectories at 1, 10 and 50 steps, the controllability rank of
(A, B) (the linearisation at the goal), epochs and seconds.

    python studies/dkrc_ablation.py --out results/dkrc_ablation          # ~30 min (both forms)
    python studies/dkrc_ablation.py --forms bilinear --only default "no k-step loss (horizon=1)"
    python studies/dkrc_ablation.py --quick --out /tmp/ablation_smoke     # seconds
    python studies/dkrc_ablation.py --forms bilinear --only "horizon 60, step weights 1/2 relative" \
        --save-models results/ablation_models   # keep the model for studies/long_horizon_control.py
"""
from __future__ import annotations

import os

# a shared machine: one BLAS thread (numpy's OpenBLAS thrashes when cores are busy); set before numpy
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import csv
import sys
import time
from pathlib import Path

import numpy as np

import koopctl

from koopctl import DKRC
from koopctl.metrics import prediction_rmse

#: name -> changes to the defaults
CONFIGS = {
    "default": {},
    "no rank surrogate (w_rank=0)": {"w_rank": 0.0},
    "strong rank surrogate (tol 1e-2)": {"w_rank": 1.0, "rank_tol": 1e-2},
    "paper L1 weight (w_linearity=1)": {"w_linearity": 1.0},
    "paper L2 norms (w_l1=1)": {"w_l1": 1.0},
    "no state in lift": {"include_state": False},
    "no k-step loss (horizon=1)": {"kstep_horizon": 1},
    "A,B by gradient": {"ab_update": "gradient"},
    "A,B frozen per epoch (paper)": {"ab_update": "paper"},
    "paper algorithm": {"ab_update": "paper", "include_state": False, "kstep_horizon": 1,
                        "w_kstep": 0.0, "w_state": 0.0, "w_rank": 0.0, "w_linearity": 1.0,
                        "w_l1": 1.0},
}
#: long-horizon rows (issue 20): what limits training for the 40-60-step horizons of an MPC at
#: L = 60 — the loss horizon and its ramp, the lift size, the weighting of far steps, and (data
#: changes, keys starting with "_") the length of the training trajectories
LONG_CONFIGS = {
    "horizon 40": {"kstep_horizon": 40, "kstep_ramp": 15, "epochs": 35},
    "horizon 60": {"kstep_horizon": 60, "kstep_ramp": 20, "epochs": 40},
    "horizon 60, no ramp": {"kstep_horizon": 60, "kstep_ramp": 1, "epochs": 40},
    "horizon 60, relative step weights": {"kstep_horizon": 60, "kstep_ramp": 20, "epochs": 40,
                                          "kstep_weighting": "relative"},
    "horizon 60, relative step weights, 50 epochs": {"kstep_horizon": 60, "kstep_ramp": 20,
                                                     "epochs": 50, "kstep_weighting": "relative"},
    "horizon 60, step weights 1/2 relative": {"kstep_horizon": 60, "kstep_ramp": 20, "epochs": 40,
                                              "kstep_weighting": 0.5},
    "horizon 60, step weights 3/4 relative": {"kstep_horizon": 60, "kstep_ramp": 20, "epochs": 40,
                                              "kstep_weighting": 0.75},
    "horizon 60, N=32": {"kstep_horizon": 60, "kstep_ramp": 20, "epochs": 40, "n_lift": 32},
    "horizon 60, 100-step trajectories": {"kstep_horizon": 60, "kstep_ramp": 20, "epochs": 40,
                                          "_steps": 100},
}
CONFIGS.update(LONG_CONFIGS)
HORIZONS = (1, 10, 30, 50, 60)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="results/dkrc_ablation", help="folder for ablation.csv")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--time-limit", type=float, default=None,
                   help="cap on training seconds per configuration (default: the epoch budget only)")
    p.add_argument("--only", nargs="*", help="run only these configuration names")
    p.add_argument("--forms", nargs="+", choices=sorted(koopctl.FORM_REGISTRY),
                   default=["linear", "bilinear"], help="model forms (default linear bilinear)")
    p.add_argument("--save-models", type=Path, default=None,
                   help="also save every trained model to this folder (one subfolder per "
                        "configuration and form), e.g. for studies/long_horizon_control.py --models")
    p.add_argument("--progress", action="store_true", help="show each training's epoch bar (tqdm)")
    p.add_argument("--quick", action="store_true", help="tiny data and training (smoke test)")
    args = p.parse_args(argv)

    env = koopctl.make_env("Pendulum-v1")
    episodes, steps = (10, 60) if args.quick else (100, 200)
    data = koopctl.collect(env, episodes=episodes, steps=steps, seed=args.seed)
    train, val, test = data.split((0.7, 0.15, 0.15), seed=args.seed)
    base = dict(random_state=args.seed, num_threads=1, progress=args.progress, time_limit=args.time_limit)
    if args.quick:
        base.update(n_lift=10, hidden=(16, 16), epochs=2, kstep_horizon=5, kstep_ramp=2, time_limit=None)
    horizons = tuple(h for h in HORIZONS if h <= min(u.shape[0] for u in test.inputs))

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    configs = {k: v for k, v in CONFIGS.items() if not args.only or k in args.only}
    N = None
    for form in args.forms:
        for name, change in configs.items():
            kw = {**base, **{k: v for k, v in change.items() if not k.startswith("_")}}
            if form != "linear":
                kw["form"] = form
            if change.get("kstep_horizon") == 1:
                kw["kstep_ramp"] = 1
            if args.quick:  # the long rows cut to the tiny data and budget
                kw.update(kstep_horizon=min(kw.get("kstep_horizon", 5), 5), epochs=2,
                          kstep_ramp=min(kw.get("kstep_ramp", 2), 2),
                          n_lift=min(kw.get("n_lift", 10), 12))
            tr, va = train, val
            if "_steps" in change:  # the same transitions, in shorter trajectories
                tr, va = (_chunks(d, min(change["_steps"], steps)) for d in (train, val))
            trainer = DKRC(**kw)
            t0 = time.perf_counter()
            model = trainer.fit(tr, va, goal=env.goal)
            N = model.n_lift_
            if args.save_models is not None:
                model.save(args.save_models / _slug(f"{name} {form}"))
            rows.append(_row(name, model, test, horizons, time.perf_counter() - t0,
                             len(trainer.history_), change, trainer.train_cpu_time_))
            print(_fmt(rows[-1], horizons), flush=True)
    if N is not None:
        for form in dict.fromkeys(["linear", *args.forms]):  # linear EDMD-RBF: the target's reference
            t0 = time.perf_counter()
            edmd = koopctl.KoopmanModel(koopctl.RBF(n_centers=N - env.n_state), form=form).fit(
                train, goal=env.goal)
            rows.append(_row(f"EDMD-RBF (N={N})", edmd, test, horizons, time.perf_counter() - t0, 0, {}))
            print(_fmt(rows[-1], horizons), flush=True)
    with open(out / "ablation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"wrote {out / 'ablation.csv'}")
    return 0


def _slug(text):
    """A folder name for a configuration: letters, digits and '-' ('horizon 60, N=32 bilinear'
    -> 'horizon-60-N-32-bilinear')."""
    return "-".join("".join(c if c.isalnum() else " " for c in text).split())


def _chunks(data, steps):
    """The same transitions as trajectories of ``steps`` transitions each (a shorter last piece
    is dropped): what data of shorter episodes gives the windows of a long loss horizon."""
    X, U = [], []
    for x, u in zip(data.states, data.inputs):
        for t in range(0, u.shape[0] - steps + 1, steps):
            X.append(x[t: t + steps + 1])
            U.append(u[t: t + steps])
    return koopctl.Dataset.from_trajectories(X, U, meta=data.meta)


def _row(name, model, test, horizons, seconds, epochs, change, cpu=float("nan")):
    r = prediction_rmse(model, test, horizons)
    row = {"config": name, "form": model.form, "change": repr(change), "N": model.n_lift_,
           "controllability_rank": model.controllability_rank(), "epochs": epochs,
           "min_arnoldi_residual": float(f"{_min_arnoldi_residual(model.A_, model.B_):.3g}"),
           "seconds": round(seconds, 1), "cpu_seconds": round(cpu, 1)}
    for h in horizons:
        for s, v in zip(("cos", "sin", "thetadot"), r[h]):
            row[f"rmse{h}_{s}"] = round(float(v), 4)
    return row


def _min_arnoldi_residual(A, B):
    """Smallest relative residual of a new direction in the Krylov basis of (A, B): how close the
    pair is to losing controllability (what koopctl's controllability_rank thresholds)."""
    N = A.shape[0]
    Q = np.zeros((N, 0))
    queue, worst = list(B.T), 1.0
    while queue and Q.shape[1] < N:
        nxt = []
        for v in queue:
            if Q.shape[1] >= N:
                break
            w = v - Q @ (Q.T @ v)
            w = w - Q @ (Q.T @ w)
            r = np.linalg.norm(w) / max(np.linalg.norm(v), 1e-300)
            worst = min(worst, r)
            if r > 1e-14:
                Q = np.hstack([Q, (w / np.linalg.norm(w))[:, None]])
                nxt.append(A @ Q[:, -1])
        queue = nxt
    return worst


def _fmt(row, horizons):
    parts = [f"{row['config']:<34s} {row['form']:<8s} rank {row['controllability_rank']:>3d} "
             f"(min r {row['min_arnoldi_residual']:.1e})  {row['seconds']:>6.1f}s"]
    for h in horizons:
        parts.append(f"h{h}=[" + ", ".join(f"{row[f'rmse{h}_{s}']:.3f}" for s in ("cos", "sin", "thetadot")) + "]")
    return "  ".join(parts)


if __name__ == "__main__":
    sys.exit(main())
