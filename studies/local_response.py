"""Why lifted linear controllers lose the pendulum at the top: the input response near the goal.

    python studies/local_response.py                  # models fitted here + models/pendulum_dkrc
    python studies/local_response.py --quick          # seconds, for the tests

A linear controller near the goal acts on what its model says an input does there. For a
lifted model that is the impulse response of sin θ (≈ θ near the top) to a unit torque,
h_k = [C A^k B]_{sin θ}, k = 0, 1, …, and the free response of sin θ from a state a little off
the top. This study computes both for DMD, EDMD (RBF + state) and the shipped DKRC lift, each as
fitted (every transition weighted alike) and goal-weighted (``KoopmanModel(goal_width=w)``),
against the exact linearisation of Pendulum-v1 at the top (semi-implicit Euler, the env's step).

Writes into ``--out``: ``local_response.csv`` (model, weighting, k, impulse and free response)
and ``local_response.png``.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import pandas as pd

import koopctl as kc

ROOT = Path(__file__).resolve().parents[1]


def responses(model: kc.KoopmanModel, x0: np.ndarray, K: int) -> tuple[np.ndarray, np.ndarray]:
    """Impulse response [C A^k B]_sin and free response [C A^k z(x0)]_sin for k < K."""
    A, B, C = model.A_, model.B_, model.C_
    z = model.lift(x0)
    imp, free = [], []
    Ak = np.eye(A.shape[0])
    for _ in range(K):
        imp.append(float((C @ Ak @ B)[1, 0]))
        free.append(float((C @ Ak @ z)[1]))
        Ak = A @ Ak
    return np.array(imp), np.array(free)


def main(argv=None) -> pd.DataFrame:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=ROOT / "results" / "local_response")
    p.add_argument("--dkrc", type=Path, default=ROOT / "models" / "pendulum_dkrc")
    p.add_argument("--goal-width", type=float, default=1.0)
    p.add_argument("--theta0", type=float, default=0.1, help="start of the free response (rad)")
    p.add_argument("--steps", type=int, default=30, help="k = 0 .. steps − 1")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--quick", action="store_true")
    a = p.parse_args(argv)
    if a.quick:
        a.episodes, a.steps = 8, 10
    a.out.mkdir(parents=True, exist_ok=True)

    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=a.episodes, steps=200 if not a.quick else 60, seed=0)
    train, _, _ = data.split((0.7, 0.15, 0.15), seed=0)
    lifts = {"DMD": (kc.Identity(), None),
             "EDMD-RBF21": (kc.RBF(n_centers=21 if not a.quick else 4, random_state=0), None)}
    if (a.dkrc / "model.json").exists() and not a.quick:
        dkrc = kc.load(a.dkrc)
        lifts["DKRC"] = (dkrc.dictionary, dkrc.u0_)
    x0 = np.array([np.cos(a.theta0), np.sin(a.theta0), 0.0])
    A, B = kc.controllers.pendulum_linearisation(env.params)  # in (θ, θ̇)
    k = np.arange(a.steps)
    rows = [pd.DataFrame({"model": "exact linearisation", "weighting": "-", "k": k,
                          "impulse": [float((np.linalg.matrix_power(A, i) @ B)[0, 0]) for i in k],
                          "free": [float((np.linalg.matrix_power(A, i) @ [a.theta0, 0.0])[0])
                                   for i in k]})]
    for name, (dic, u0) in lifts.items():
        for weighting, gw in (("plain", None), (f"goal_width={a.goal_width:g}", a.goal_width)):
            m = kc.KoopmanModel(dic, u0=u0, goal_width=gw).fit(train, env.goal)
            imp, free = responses(m, x0, a.steps)
            rows.append(pd.DataFrame({"model": name, "weighting": weighting, "k": k,
                                      "impulse": imp, "free": free}))
    df = pd.concat(rows, ignore_index=True)
    df.to_csv(a.out / "local_response.csv", index=False)

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharex=True)
    for (name, weighting), g in df.groupby(["model", "weighting"], sort=False):
        style = dict(color="k", lw=2.5) if name == "exact linearisation" else dict(
            ls="-" if weighting == "plain" else "--")
        for ax, col in zip(axes, ("impulse", "free")):
            ax.plot(g["k"], g[col], label=f"{name} ({weighting})", **style)
    axes[0].set_title("sin θ after a unit torque impulse at k = 0")
    axes[1].set_title(f"sin θ from θ = {a.theta0} rad at rest, no input")
    for ax in axes:
        ax.axhline(0, color="0.6", lw=0.8)
        ax.set_xlabel("step k (dt = 0.05 s)")
        ax.set_ylim(-1, 1.5)
    axes[0].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(a.out / "local_response.png", dpi=120)
    plt.close(fig)
    first = df[df["k"] <= min(9, a.steps - 1)].groupby(["model", "weighting"], sort=False)
    print(first["impulse"].apply(lambda s: np.round(s.to_numpy()[::3], 3)).to_string())
    print(f"wrote {a.out}")
    return df


if __name__ == "__main__":
    main(sys.argv[1:])
