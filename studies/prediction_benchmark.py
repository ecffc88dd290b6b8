"""Multi-step prediction accuracy of DMD, EDMD and DKRC lifts on held-out pendulum trajectories.

Every lift is fitted in each model form of ``--forms`` (linear z⁺ = Az + Bv and bilinear
z⁺ = Az + Bv + Σ vᵢHᵢz by default); DKRC is trained (or loaded) for each form, and so is every
extra DKRC model of ``--dkrc-extra`` (by default the shipped long-horizon bilinear model,
``models/pendulum_dkrc_bilinear_long``), retrained from the trainer parameters stored in its
metadata. RMSE is reported at 1, 10, 30, 50 and 60 steps (those up to ``--horizon``), every
horizon over the same start points (those that leave ``--horizon`` steps).

    python studies/prediction_benchmark.py --dkrc load   # the README's table (shipped DKRC models)
    python studies/prediction_benchmark.py               # the same with DKRC retrained (minutes)
    python studies/prediction_benchmark.py --quick       # seconds, for the tests

Writes ``prediction.csv`` (one row per model and horizon: form, per-state RMSE, lift size, fit
time, and for DKRC the ratio of its RMSE to linear EDMD-RBF's at the same lift size) and
``prediction_error.png`` (RMSE against horizon; linear models) and
``prediction_error_<form>.png`` for every other form into ``--out``.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import pandas as pd

import koopctl as kc
from koopctl.metrics import prediction_errors
from koopctl.plots import plot_prediction_error

ROOT = Path(__file__).resolve().parents[1]
#: the horizons of the CSV (those up to --horizon, and --horizon itself)
HORIZONS = (1, 10, 30, 50, 60)


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--episodes", type=int, default=100, help="trajectories collected (default 100)")
    p.add_argument("--steps", type=int, default=200, help="steps per trajectory (default 200)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--horizon", type=int, default=60, help="largest prediction horizon (default 60)")
    p.add_argument("--rbf", type=int, nargs="+", default=[21, 100],
                   help="numbers of thin-plate RBF centres (lift size = centres + 3)")
    p.add_argument("--poly", type=int, nargs="+", default=[3], help="polynomial degrees")
    p.add_argument("--forms", nargs="+", choices=sorted(kc.FORM_REGISTRY), default=["linear", "bilinear"],
                   help="model forms every lift is fitted in (default linear bilinear)")
    p.add_argument("--dkrc", choices=["train", "load", "off"], default="train",
                   help="train DKRC on the same data (default), load the shipped models "
                        "(models/pendulum_dkrc, models/pendulum_dkrc_<form>), or skip")
    p.add_argument("--dkrc-epochs", type=int, default=None, help="override DKRC's default epochs")
    p.add_argument("--dkrc-extra", type=Path, nargs="*", default=[ROOT / "models" / "pendulum_dkrc_bilinear_long"],
                   help="more shipped DKRC model folders: loaded with --dkrc load, retrained from "
                        "their stored trainer parameters with --dkrc train (default: the long-horizon "
                        "bilinear model); none with an empty list")
    p.add_argument("--out", type=Path, default=Path("results/prediction"))
    p.add_argument("--quick", action="store_true", help="tiny settings, for the tests")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.steps, a.horizon, a.rbf, a.poly = 12, 60, 30, [10], [2]
        a.dkrc_epochs = 3 if a.dkrc_epochs is None else a.dkrc_epochs
    return a


def main(argv=None) -> pd.DataFrame:
    a = parse_args(argv)
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=a.episodes, steps=a.steps, seed=a.seed)
    train, val, test = data.split((0.7, 0.15, 0.15), seed=a.seed)
    print(f"data: {data}; train {train.n_transitions}, test {test.n_transitions} transitions")

    candidates = [("DMD", kc.Identity)]
    candidates += [(f"EDMD-poly{d}", lambda d=d: kc.Polynomial(d)) for d in a.poly]
    candidates += [(f"EDMD-RBF{k}", lambda k=k: kc.RBF(n_centers=k, random_state=a.seed)) for k in a.rbf]
    models, rows, curves = {}, [], {}

    def fit(label, dictionary, form):
        t = time.perf_counter()
        models[label] = kc.KoopmanModel(dictionary, form=form).fit(train, goal=env.goal)
        models[label].fit_seconds = time.perf_counter() - t

    for form in a.forms:
        for label, make in candidates:
            fit(_label(label, form), make(), form)
    dkrc_same = {}  # DKRC label -> the linear EDMD-RBF label of the same lift size
    jobs = []  # (label stem, form, shipped folder, trainer parameters or None for the defaults)
    for form in (a.forms if a.dkrc != "off" and hasattr(kc, "DKRC") else []):
        jobs.append(("DKRC", form, ROOT / "models" / ("pendulum_dkrc" + ("" if form == "linear" else f"_{form}")), None))
    for folder in (a.dkrc_extra if a.dkrc != "off" and hasattr(kc, "DKRC") else []):
        if not (Path(folder) / "model.json").exists():
            print(f"skipping --dkrc-extra {folder}: no model folder there")
            continue
        shipped = kc.load(folder)
        if shipped.form in a.forms:
            params = kc.DKRC.from_params(shipped.meta_["dkrc_params"]).get_params()
            jobs.append((f"DKRC-{Path(folder).name.rsplit('_', 1)[-1]}", shipped.form, Path(folder), params))
    for stem, form, folder, params in jobs:
        t = time.perf_counter()
        if a.dkrc == "load":
            m = kc.load(folder)
            if m.form != form:
                raise ValueError(f"{folder} is a {m.form} model, expected {form}")
        else:
            kw = dict(params) if params is not None else {}
            kw.update(random_state=a.seed, num_threads=1, progress=False)
            if form != "linear":
                kw["form"] = form
            if a.dkrc_epochs is not None:
                kw["epochs"] = a.dkrc_epochs
            if a.quick and params is not None:  # the extra model's horizon cut to the tiny data
                kw.update(kstep_horizon=min(kw["kstep_horizon"], 10), kstep_ramp=2)
            m = kc.DKRC(**kw).fit(train, val, goal=env.goal)
        m.fit_seconds = time.perf_counter() - t
        label = _label(f"{stem} (N={m.n_lift_})", form)
        models[label] = m
        same = f"EDMD-RBF{m.n_lift_ - 3}"
        if m.n_lift_ > 3:
            for f in {"linear", *a.forms}:
                if _label(same, f) not in models:
                    fit(_label(same, f), kc.RBF(n_centers=m.n_lift_ - 3, random_state=a.seed), f)
            dkrc_same[label] = same

    names = env.state_names
    # persistence: predict that the state stays where it is
    class _Persist:
        def lift(self, X):
            return np.asarray(X)
        def step_lifted(self, Z, U):
            return Z
        def output(self, Z):
            return Z
    all_models = {"persistence": _Persist(), **models}
    horizons = sorted({h for h in HORIZONS if h <= a.horizon} | {a.horizon})
    for label, m in all_models.items():
        err = prediction_errors(m, test, a.horizon, stride=10)
        with np.errstate(over="ignore", invalid="ignore"):
            rmse = np.sqrt(np.mean(err**2, axis=1))  # (L, n)
        curves[label] = rmse
        for h in horizons:
            row = {"model": label, "form": getattr(m, "form", ""),
                   "n_lift": getattr(m, "n_lift_", 3), "horizon": h,
                   "fit_s": round(getattr(m, "fit_seconds", 0.0), 3)}
            row.update({f"rmse_{s}": rmse[h - 1, i] for i, s in enumerate(names)})
            row["rmse_mean"] = float(np.sqrt(np.mean(rmse[h - 1] ** 2)))
            rows.append(row)
    # DKRC's error as a fraction of linear EDMD-RBF's at the same lift size (the target)
    for row in rows:
        ref = dkrc_same.get(row["model"])
        if ref is None:
            continue
        rmse_ref = curves[ref][row["horizon"] - 1]
        row["ratio_reference"] = ref
        for i, s in enumerate(names):
            row[f"ratio_{s}"] = row[f"rmse_{s}"] / rmse_ref[i]
    df = pd.DataFrame(rows)
    a.out.mkdir(parents=True, exist_ok=True)
    df.to_csv(a.out / "prediction.csv", index=False)
    finite = {k: np.where(np.isfinite(v), v, np.nan) for k, v in curves.items()}
    for form in a.forms:
        keep = {k: v for k, v in finite.items()
                if k == "persistence" or getattr(all_models[k], "form", None) == form}
        png = "prediction_error.png" if form == "linear" else f"prediction_error_{form}.png"
        plot_prediction_error(keep, a.out / png, state_names=names,
                              title=f"Multi-step prediction error on held-out trajectories ({form} form)")
    (a.out / "prediction_meta.json").write_text(json.dumps(
        {"args": {k: str(v) for k, v in vars(a).items()}, "versions": kc.io.package_versions(),
         "data": repr(data)}, indent=2))
    with pd.option_context("display.width", 160, "display.float_format", "{:.4g}".format):
        print(df.to_string(index=False))
    print(f"wrote {a.out / 'prediction.csv'} and the prediction_error PNGs in {a.out}")
    return df


def _label(name: str, form: str) -> str:
    """A model's row label: the lift's name, with the form appended unless it is linear."""
    return name if form == "linear" else f"{name} {form}"


if __name__ == "__main__":
    main(sys.argv[1:])
