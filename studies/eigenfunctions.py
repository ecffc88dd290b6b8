"""The DKRC paper's eigenfunction figure for Pendulum-v1.

Trains two DKRC models, one on uncontrolled data (u = 0, free swinging from random starts) and
one on controlled data (random policy + OU noise), and plots the dominant Koopman eigenfunctions
φ_i(x) = w_iᴴ z(x) of each model's A over a (θ, θ̇) grid as 3-D surfaces, real and imaginary
parts side by side (rows: models; columns: Re φ₁, Im φ₁, Re φ₂, Im φ₂; φ₁ has the largest |λ|,
φ₂ is the leading oscillatory one, the complex λ of largest modulus). Each eigenfunction is scaled so that its
largest value on the grid is 1 and real (an eigenvector is defined up to a complex factor).

Writes eigenfunctions.png, eigenfunctions.csv (every grid value) and the two models
(models/uncontrolled, models/controlled) to --out; --reuse loads those models instead of training.

    python studies/eigenfunctions.py --out results/eigenfunctions
    python studies/eigenfunctions.py --quick --out /tmp/eig_smoke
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
from pathlib import Path

import numpy as np

import koopctl

from koopctl import DKRC


def _zero_policy(state, rng):
    return np.zeros(1)


def _dominant(model, X):
    """φ₁, the eigenfunction of the largest |λ|, and φ₂, the leading oscillatory one (the
    complex λ of largest modulus; the next real one when A has no complex eigenvalue), each
    normalised on X so that its largest value is 1 and real."""
    lam, _, _ = model.eigen()
    Phi = model.eigenfunctions(X)
    complex_ = [i for i in range(1, len(lam)) if lam[i].imag > 1e-9]
    picked = [0, complex_[0] if complex_ else 1]
    out = []
    for i in picked:
        phi = Phi[:, i]
        j = int(np.argmax(np.abs(phi)))
        phi = phi / phi[j] if abs(phi[j]) > 0 else phi
        out.append((lam[i], phi))
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--out", default="results/eigenfunctions")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--grid", type=int, default=41, help="points per axis of the (θ, θ̇) grid")
    p.add_argument("--quick", action="store_true")
    p.add_argument("--reuse", action="store_true", help="load the models saved in --out by a previous run")
    args = p.parse_args(argv)
    command = "python " + " ".join(shlex.quote(a) for a in [sys.argv[0], *(argv if argv is not None else sys.argv[1:])])

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    env = koopctl.make_env("Pendulum-v1")
    episodes, steps = (10, 60) if args.quick else (100, 200)
    kw = dict(random_state=args.seed, num_threads=1, progress=False)
    if args.quick:
        kw.update(n_lift=10, hidden=(16, 16), epochs=2, kstep_horizon=5, kstep_ramp=2)
    datasets = {
        "uncontrolled (u = 0)": koopctl.collect(env, episodes=episodes, steps=steps, seed=args.seed,
                                                policy=_zero_policy, ou_sigma=0.0),
        "controlled (random + OU)": koopctl.collect(env, episodes=episodes, steps=steps,
                                                    seed=args.seed),
    }
    n = args.grid
    th = np.linspace(-np.pi, np.pi, n)
    thd = np.linspace(-8.0, 8.0, n)
    TH, THD = np.meshgrid(th, thd)
    X = np.column_stack([np.cos(TH).ravel(), np.sin(TH).ravel(), THD.ravel()])

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = {}
    for name, data in datasets.items():
        folder = out / "models" / name.split()[0]
        if args.reuse and (folder / "model.json").is_file():
            model = koopctl.load(folder)
        else:
            train, val, _ = data.split((0.7, 0.15, 0.15), seed=args.seed)
            # with u = 0 there is nothing to control: no controllability surrogate
            extra = {"w_rank": 0.0} if name.startswith("uncontrolled") else {}
            model = DKRC(**kw, **extra).fit(train, val, goal=env.goal, meta={"command": command})
            model.save(folder)
        results[name] = _dominant(model, X)
        print(name, "eigenvalues", [f"{l:.4f}" for l, _ in results[name]], flush=True)

    with open(out / "eigenfunctions.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["model", "eigenfunction", "lambda_re", "lambda_im", "theta", "thetadot",
                    "phi_re", "phi_im"])
        for name, efs in results.items():
            for k, (lam, phi) in enumerate(efs, start=1):
                for t, td, v in zip(TH.ravel(), THD.ravel(), phi):
                    w.writerow([name, k, f"{lam.real:.6g}", f"{lam.imag:.6g}", f"{t:.6g}",
                                f"{td:.6g}", f"{v.real:.6g}", f"{v.imag:.6g}"])

    ncol = 2 * max(len(e) for e in results.values())
    fig = plt.figure(figsize=(4.2 * ncol, 4.0 * len(results)))
    for r, (name, efs) in enumerate(results.items()):
        for k, (lam, phi) in enumerate(efs):
            for c, (part, vals) in enumerate((("Re", phi.real), ("Im", phi.imag))):
                ax = fig.add_subplot(len(results), ncol, r * ncol + 2 * k + c + 1, projection="3d")
                ax.plot_surface(TH, THD, vals.reshape(TH.shape), cmap="viridis", linewidth=0,
                                antialiased=True)
                ax.set_xlabel("θ [rad]")
                ax.set_ylabel("θ̇ [rad/s]")
                ax.set_title(f"{name}\n{part} φ{k + 1}, λ = {lam.real:.3f}{lam.imag:+.3f}i",
                             fontsize=9)
                ax.view_init(elev=30, azim=-60)
    fig.suptitle("Dominant Koopman eigenfunctions of DKRC models, Pendulum-v1 "
                 f"(seed {args.seed})", fontsize=12)
    fig.tight_layout()
    fig.savefig(out / "eigenfunctions.png", dpi=110)
    print(f"wrote {out / 'eigenfunctions.png'} and {out / 'eigenfunctions.csv'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
