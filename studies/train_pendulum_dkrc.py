"""Train the shipped DKRC model of Pendulum-v1 with the trainer's defaults.

Collects random-policy + OU data with koopctl.collect, splits it 70/15/15 by trajectory, trains
koopctl.DKRC with its default settings (early stopping on the validation part), evaluates
multi-step prediction on the test part against EDMD with thin-plate RBFs of the same lift size,
and saves the model (with the exact command, seed, data and scores in its metadata).

    python studies/train_pendulum_dkrc.py                 # writes models/pendulum_dkrc
    python studies/train_pendulum_dkrc.py --form bilinear # writes models/pendulum_dkrc_bilinear
    python studies/train_pendulum_dkrc.py --form bilinear --long
                                  # writes models/pendulum_dkrc_bilinear_long (the lift for L = 60)
    python studies/train_pendulum_dkrc.py --form bilinear --long --kstep-weighting relative --out DIR
                                  # the same with each step weighted by its relative error
                                  # (a number in [0, 1]: that share of it, blended with uniform)
    python studies/train_pendulum_dkrc.py --quick --out /tmp/dkrc_smoke
"""
from __future__ import annotations

import os

# a shared machine: one BLAS thread (numpy's OpenBLAS thrashes when cores are busy); set before numpy
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")

import argparse
import csv
import shlex
import sys
import time
from pathlib import Path

import numpy as np

import koopctl

from koopctl import DKRC
from koopctl.metrics import prediction_rmse

HORIZONS = (1, 10, 50)
#: ``--long``: the trainer settings of the long-horizon model (the 60-step loss ramped up over 20
#: epochs: its 50-step error is what NonlinearMPC at L = 60 needs; studies/dkrc_ablation.py's
#: row "horizon 60"), and its report horizons
LONG = {"kstep_horizon": 60, "kstep_ramp": 20, "epochs": 40}
LONG_HORIZONS = (1, 10, 30, 50, 60)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default=None,
                   help="model folder to write (default models/pendulum_dkrc, with --form bilinear "
                        "models/pendulum_dkrc_bilinear)")
    p.add_argument("--form", choices=["linear", "bilinear"], default="linear",
                   help="model form the lift is trained for and fitted with (default linear)")
    p.add_argument("--seed", type=int, default=0, help="seed of the data, the split and the training")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--steps", type=int, default=200)
    p.add_argument("--long", action="store_true",
                   help="train for long horizons (the LONG settings: the 60-step loss the "
                        "NonlinearMPC at L = 60 needs); default folder name gets a _long suffix")
    p.add_argument("--kstep-weighting", type=_weighting, default=None,
                   help="DKRC's kstep_weighting: 'uniform', 'relative' or the relative weighting's "
                        "share in [0, 1] (default: the --long settings', else the trainer's)")
    p.add_argument("--quick", action="store_true", help="tiny data and training (smoke test)")
    p.add_argument("--no-progress", action="store_true")
    args = p.parse_args(argv)
    if args.out is None:
        args.out = ("models/pendulum_dkrc" + ("" if args.form == "linear" else f"_{args.form}")
                    + ("_long" if args.long else ""))
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])

    episodes, steps = (10, 60) if args.quick else (args.episodes, args.steps)
    env = koopctl.make_env("Pendulum-v1")
    data = koopctl.collect(env, episodes=episodes, steps=steps, seed=args.seed)
    train, val, test = data.split((0.7, 0.15, 0.15), seed=args.seed)

    kw = dict(random_state=args.seed, num_threads=1, progress=not args.no_progress)
    if args.form != "linear":  # only passed when not the default, so the linear run is as before
        kw["form"] = args.form
    if args.long:
        kw.update(LONG)
    if args.kstep_weighting is not None:
        kw["kstep_weighting"] = args.kstep_weighting
    if args.quick:
        kw.update(n_lift=10, hidden=(16, 16, 16, 16), epochs=2, kstep_horizon=5, kstep_ramp=2)
    trainer = DKRC(**kw)
    t0 = time.perf_counter()
    model = trainer.fit(train, val, goal=env.goal, meta={"command": command, "study": "train_pendulum_dkrc"})
    fit_s = time.perf_counter() - t0

    horizons = tuple(h for h in (LONG_HORIZONS if args.long else HORIZONS)
                     if h <= min(u.shape[0] for u in test.inputs))
    N = model.n_lift_
    edmd = koopctl.KoopmanModel(koopctl.RBF(n_centers=N - env.n_state)).fit(train, goal=env.goal)
    references = [("DKRC" if args.form == "linear" else f"DKRC-{args.form}", model),
                  (f"EDMD-RBF{N - env.n_state}+state", edmd)]
    if args.form != "linear":  # the same RBF lift fitted with the same form
        references.append((f"EDMD-RBF{N - env.n_state}+state-{args.form}",
                           koopctl.KoopmanModel(koopctl.RBF(n_centers=N - env.n_state),
                                                form=args.form).fit(train, goal=env.goal)))
    rows = []
    for name, m in references:
        r = prediction_rmse(m, test, horizons)
        for h in horizons:
            rows.append({"model": name, "form": m.form, "N": N, "horizon": h,
                         **{f"rmse_{s}": float(v) for s, v in zip(("cos", "sin", "thetadot"), r[h])},
                         "controllability_rank": m.controllability_rank()})
    model.meta_["evaluation"] = {
        "test_trajectories": test.n_trajectories, "split_seed": args.seed,
        "fit_seconds": round(fit_s, 2), "train_seconds": round(trainer.train_time_, 2),
        "train_cpu_seconds": round(trainer.train_cpu_time_, 2),
        "rmse": [{k: v for k, v in r.items()} for r in rows],
    }
    out = model.save(args.out)
    with open(out / "evaluation.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    print(f"trained in {trainer.train_time_:.1f} s wall, {trainer.train_cpu_time_:.1f} s CPU "
          f"({len(trainer.history_)} epochs, best "
          f"{trainer.best_epoch_}, {trainer.stop_reason_}); saved {out}")
    for r in rows:
        print(f"  {r['model']:>22s} h={r['horizon']:>2d}  rmse [cos, sin, thdot] = "
              f"[{r['rmse_cos']:.3f}, {r['rmse_sin']:.3f}, {r['rmse_thetadot']:.3f}]  "
              f"rank {r['controllability_rank']}")
    by = {(r["model"], r["horizon"]): r for r in rows}
    for h in horizons:  # the target: at most half of linear EDMD-RBF's error at the same N
        d, e = by[(references[0][0], h)], by[(references[1][0], h)]
        print(f"  {references[0][0]} / {references[1][0]} at h={h}: " + ", ".join(
            f"{d[f'rmse_{s}'] / e[f'rmse_{s}']:.2f}" for s in ("cos", "sin", "thetadot")))
    return 0


def _weighting(text):
    """--kstep-weighting: a name, or a number (the relative weighting's share)."""
    if text in ("uniform", "relative"):
        return text
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected 'uniform', 'relative' or a number in [0, 1], got {text!r}") from None


if __name__ == "__main__":
    sys.exit(main())
