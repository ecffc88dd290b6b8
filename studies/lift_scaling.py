"""Raw against standardised polynomial lifts, and the LQR gain's state block, side by side.

    python studies/lift_scaling.py                          # Pendulum-v1, seeds 0-19 per start
    python studies/lift_scaling.py --seed-offset 100        # the second seed set
    python studies/lift_scaling.py --env InvertedPendulum-v5 --starts reset --controllers LQR
    python studies/lift_scaling.py --quick                  # seconds, for the tests

For every ``Polynomial(degree, standardize=...)`` of ``--degrees``, raw and standardised, in each
form of ``--forms``, fitted on ``--episodes`` games of ``kc.collect`` (seed ``--seed``; for a
preset with a ``"near_goal"`` start, ``--near-goal`` more games from there), and for
``Identity()`` and ``RBF(--rbf-centers)`` as references:

- the fit (``fits.csv``): the condition number and numerical rank of the regressors (relative
  cut-off ``koopctl.regression.RCOND``), the number of eigenvalues of the lifted A and of the
  state linearisation A_x (:meth:`KoopmanModel.state_linearisation`) outside the unit circle;
- the LQR gains (``fits.csv``): for ``gain="lifted"`` and the default ``gain="auto"``, which gain
  was used, max |K|, the spectral radius of the lifted closed loop A − B K and of the model's
  state closed loop A_x − B_x K J_Ψ (or the error when the gain does not build);
- closed loop (``episodes.csv``, ``summary.csv``): each controller of ``--controllers`` (``LQR``
  with its defaults, ``LinearMPC`` at ``--horizon``) with the preset's Q, R and bounds, through
  ``kc.evaluate`` on seeds ``--seed-offset`` + 0 .. ``--seeds``−1 of every start in ``--starts``.

Writes ``fits.csv``, ``episodes.csv``, ``summary.csv``, ``summary.png`` and ``run.json`` into
``--out``.
"""
from __future__ import annotations

import argparse
import json
import os
import warnings
from pathlib import Path

os.environ.setdefault("OMP_NUM_THREADS", "1")

import numpy as np  # noqa: E402
import pandas as pd  # noqa: E402

import koopctl as kc  # noqa: E402
from koopctl.io import package_versions  # noqa: E402
from koopctl.regression import RCOND  # noqa: E402


def parse(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--env", default="Pendulum-v1")
    p.add_argument("--out", default="results/lift_scaling")
    p.add_argument("--episodes", type=int, default=100, help="games collected from reset")
    p.add_argument("--near-goal", type=int, default=0, help="games from the near_goal start")
    p.add_argument("--steps", type=int, default=200, help="steps per collected game")
    p.add_argument("--seed", type=int, default=0, help="data seed")
    p.add_argument("--degrees", type=int, nargs="+", default=[2, 3])
    p.add_argument("--rbf-centers", type=int, default=21)
    p.add_argument("--forms", nargs="+", default=["bilinear", "linear"])
    p.add_argument("--controllers", nargs="+", default=["LinearMPC", "LQR"])
    p.add_argument("--horizon", type=int, default=30)
    p.add_argument("--starts", nargs="+", default=None, help="default: every start of the preset")
    p.add_argument("--seeds", type=int, default=20, help="seeds per start")
    p.add_argument("--seed-offset", type=int, default=0)
    p.add_argument("--eval-steps", type=int, default=None, help="default: the env's time limit")
    p.add_argument("--quick", action="store_true", help="tiny settings (seconds)")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.steps, a.degrees, a.rbf_centers = 8, 60, [2], 8
        a.horizon, a.seeds, a.eval_steps = 5, 1, 20
        a.starts = a.starts or ["reset"]
    return a


def _rho(M):
    return float(np.max(np.abs(np.linalg.eigvals(M))))


def _n_unstable(M):
    return int(np.sum(np.abs(np.linalg.eigvals(M)) > 1.0))


def fit_row(model, data, env):
    Z = np.vstack([model.lift(x[:-1]) for x in data.states])
    V = np.vstack(data.inputs) - model.u0_
    sv = np.linalg.svd(model.form_.regressors(Z, V), compute_uv=False)
    A, B = model.equilibrium_linearisation()
    Ax, Bx = model.state_linearisation()
    J = model.lift_jacobian()
    row = {"cond_regressors": sv[0] / sv[-1], "rank": int(np.sum(sv > RCOND * sv[0])),
           "n_regressors": sv.size, "unstable_A": _n_unstable(A), "unstable_A_x": _n_unstable(Ax)}
    for gain in ("lifted", "auto"):
        try:
            c = kc.LQR(model, env.Q, env.R, bounds=env.bounds, gain=gain)
        except kc.SolverError as exc:
            row[f"{gain}_error"] = str(exc)[:120]
            continue
        row.update({f"{gain}_gain": c.gain_, f"{gain}_max_abs_K": float(np.abs(c.K_).max()),
                    f"{gain}_rho_lifted": _rho(A - B @ c.K_),
                    f"{gain}_rho_state": _rho(Ax - Bx @ c.K_ @ J)})
    return row


def main(argv=None):
    a = parse(argv)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    env = kc.make_env(a.env)
    data = kc.collect(env, episodes=a.episodes, steps=a.steps, seed=a.seed)
    if a.near_goal:
        near = kc.collect(env, episodes=a.near_goal, steps=a.steps, seed=a.seed + 1, start="near_goal")
        data = kc.Dataset.from_trajectories(data.states + near.states, data.inputs + near.inputs)
    starts = a.starts or list(env.starts)
    seeds = range(a.seed_offset, a.seed_offset + a.seeds)
    lifts = {"DMD": lambda s: kc.Identity(),
             **{f"poly{d}": (lambda s, d=d: kc.Polynomial(d, standardize=s)) for d in a.degrees},
             f"RBF{a.rbf_centers}": lambda s: kc.RBF(a.rbf_centers, random_state=a.seed, standardize=s)}
    combos = [(name, std, form) for name in lifts for std in (False, True) for form in a.forms
              if not (name == "DMD" and std)]
    from tqdm.auto import tqdm

    fits, episodes = [], []
    for name, std, form in tqdm(combos, desc="lifts"):
        model = kc.KoopmanModel(lifts[name](std), form=form).fit(data, goal=env.goal)
        key = {"lift": name, "standardize": std, "form": form, "n_lift": model.n_lift_}
        fits.append({**key, **fit_row(model, data, env)})
        for cname in a.controllers:
            try:
                ctrl = (kc.LQR(model, env.Q, env.R, bounds=env.bounds) if cname == "LQR"
                        else kc.LinearMPC(model, a.horizon, env.Q, env.R, env.bounds))
            except kc.SolverError as exc:
                episodes.append({**key, "controller": cname, "error": str(exc)[:120]})
                continue
            for start in starts:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    df = kc.evaluate(env, ctrl, seeds=seeds, start=start, steps=a.eval_steps,
                                     progress=False)
                for r in df.to_dict("records"):
                    episodes.append({**key, "controller": cname, "start": start, **r})
    fits = pd.DataFrame(fits)
    ep = pd.DataFrame(episodes)
    fits.to_csv(out / "fits.csv", index=False)
    ep.to_csv(out / "episodes.csv", index=False)
    ok = ep[ep["start"].notna()] if "start" in ep else ep.iloc[:0]
    agg = {"return": ("return", "mean"), "steps": ("steps", "mean"), "episodes": ("return", "size")}
    if "success" in ok:
        agg["success"] = ("success", "mean")
    summary = ok.groupby(["lift", "standardize", "form", "controller", "start"], sort=False).agg(**agg)
    summary.reset_index().to_csv(out / "summary.csv", index=False)
    print(fits.to_string(index=False))
    print(summary.to_string())

    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 4))
    s = summary.reset_index()
    labels = [f"{r.lift}{' std' if r.standardize else ''} {r.form[:3]} {r.controller} {r.start}"
              for r in s.itertuples()]
    col = "success" if "success" in s else "return"
    ax.bar(range(len(s)), s[col], color=["C1" if v else "C0" for v in s["standardize"]])
    ax.set_xticks(range(len(s)), labels, rotation=90, fontsize=6)
    ax.set_ylabel(col)
    ax.set_title(f"{a.env}: raw (blue) and standardised (orange) lifts, seeds from {a.seed_offset}")
    fig.tight_layout()
    fig.savefig(out / "summary.png", dpi=120)
    (out / "run.json").write_text(json.dumps({"args": vars(a), "versions": package_versions(),
                                              "n_transitions": data.n_transitions}, indent=2))


if __name__ == "__main__":
    main()
