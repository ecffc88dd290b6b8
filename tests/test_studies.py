"""Studies smoke-tested end to end with tiny settings (through runpy, as a user runs them)."""
import runpy
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

STUDIES = Path(__file__).resolve().parents[1] / "studies"


def run_study(name, *args):
    old = sys.argv
    sys.argv = [str(STUDIES / name), *map(str, args)]
    try:
        runpy.run_path(str(STUDIES / name), run_name="__main__")
    finally:
        sys.argv = old


def test_prediction_benchmark_quick(tmp_path):
    run_study("prediction_benchmark.py", "--quick", "--out", tmp_path)
    df = pd.read_csv(tmp_path / "prediction.csv")
    assert {"model", "n_lift", "horizon", "fit_s", "rmse_cos_theta", "rmse_mean"} <= set(df.columns)
    assert {"persistence", "DMD"} <= set(df["model"])
    assert np.isfinite(df.loc[df.horizon == 1, "rmse_mean"]).all()
    # the lifted models beat persistence one step ahead
    one = df[df.horizon == 1].set_index("model")["rmse_mean"]
    assert (one.drop("persistence") < one["persistence"]).all()
    assert (tmp_path / "prediction_error.png").stat().st_size > 10_000
