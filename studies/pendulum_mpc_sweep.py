"""Closed-loop control of the pendulum: Koopman dictionary × model form × controller × horizon ×
weights × start.

    python studies/pendulum_mpc_sweep.py                  # the default study (≤ 10 min, 2 cores)
    python studies/pendulum_mpc_sweep.py --quick          # a miniature, for the tests (≤ 60 s)
    python studies/pendulum_mpc_sweep.py --jobs 2         # two worker processes
    python studies/pendulum_mpc_sweep.py --forms bilinear --controllers mpc --horizons 30
    python studies/pendulum_mpc_sweep.py --dkrc-bilinear-model models/pendulum_dkrc_bilinear
    python studies/pendulum_mpc_sweep.py --spec grid.yaml --out results/my_sweep
    python studies/pendulum_mpc_sweep.py --backend dask --scheduler tcp://127.0.0.1:8786

Every configuration runs ``--episodes`` episodes of the real gymnasium pendulum with reset seeds
``seed, seed + 1, ...``. Writes into ``--out``: ``episodes.csv`` (one row per configuration and
episode), ``summary.csv`` (one row per configuration), ``sweep.json`` (package versions and the
full parameters), ``trajectories/`` and the figures (heat map of mean return, phase portrait
over energy level lines, state against time in 3-D). Rerunning into the same folder resumes: the
finished configurations are skipped. Prints the summary table at the end.

Grid values come from the preset (the default study or ``--quick``), then ``--spec FILE``, then
the flags given; the DKRC models are the repository's ``models/pendulum_dkrc`` (linear rows) and
``models/pendulum_dkrc_bilinear`` (bilinear rows) unless a spec file, ``--dkrc-model`` or
``--dkrc-bilinear-model`` names another. The default grid has both model forms (``--forms linear
bilinear``); its bilinear DKRC rows refit the shipped lift in bilinear form on the sweep's
training data unless ``--dkrc-bilinear-model FOLDER`` names a saved bilinear DKRC model (none is
used unless named). See ``--help`` and :mod:`koopctl.sweep` for what each axis means.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from koopctl.cli import add_sweep_arguments, run_sweep_from_args

#: the repository's shipped DKRC pendulum models, linear and bilinear (a --spec file,
#: --dkrc-model or --dkrc-bilinear-model overrides them)
DKRC_MODEL = Path(__file__).resolve().parents[1] / "models" / "pendulum_dkrc"
DKRC_BILINEAR_MODEL = Path(__file__).resolve().parents[1] / "models" / "pendulum_dkrc_bilinear"


def parse_args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_sweep_arguments(p)
    return p.parse_args(argv)


def main(argv=None):
    return run_sweep_from_args(parse_args(argv), defaults={
        "dkrc_model": str(DKRC_MODEL), "dkrc_bilinear_model": str(DKRC_BILINEAR_MODEL)})


if __name__ == "__main__":
    main(sys.argv[1:])
