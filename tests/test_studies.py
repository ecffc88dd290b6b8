"""Studies smoke-tested end to end with tiny settings (through runpy, as a user runs them).

A test checks a study's output files, never a function inside a study: library behaviour is
reached through ``koopctl`` only.
"""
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


def test_local_response_quick(tmp_path):
    run_study("local_response.py", "--quick", "--out", tmp_path)
    df = pd.read_csv(tmp_path / "local_response.csv")
    assert {"exact linearisation", "DMD", "EDMD-RBF21"} <= set(df["model"])
    assert (tmp_path / "local_response.png").stat().st_size > 10_000
    # the exact linearisation's impulse response in closed form: h_0 = 3 dt², h_1 = (1+15dt²)3dt² + 3dt²
    ex = df[df["model"] == "exact linearisation"]["impulse"].to_numpy()
    dt = 0.05
    np.testing.assert_allclose(ex[:2], [3 * dt**2, (1 + 15 * dt**2) * 3 * dt**2 + dt * 3 * dt],
                               rtol=1e-12)
    # the CSV's impulse response of each model equals the difference of two of that model's own
    # rollouts (library code only: the study's quick data and fits, redone here)
    import koopctl as kc

    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=8, steps=60, seed=0)
    train, _, _ = data.split((0.7, 0.15, 0.15), seed=0)
    K = int(df["k"].max()) + 1
    for weighting, gw in (("plain", None), ("goal_width=1", 1.0)):
        m = kc.KoopmanModel(kc.Identity(), goal_width=gw).fit(train, env.goal)
        U0 = np.tile(m.u0_, (K, 1))
        U1 = U0.copy()
        U1[0] += 1.0
        diff = m.predict(env.goal, U1)[1:, 1] - m.predict(env.goal, U0)[1:, 1]
        row = df[(df["model"] == "DMD") & (df["weighting"] == weighting)]
        np.testing.assert_allclose(row["impulse"].to_numpy(), diff, atol=1e-10)


def test_new_system_quick(tmp_path):
    pytest.importorskip("mujoco")
    run_study("new_system.py", "--quick", "--out", tmp_path)
    ex = pd.read_csv(tmp_path / "exploration.csv").set_index("data")
    assert {"random", "near_goal", "controller", "near_goal+controller", "recommended"} <= set(ex.index)
    assert (ex.loc[["random", "near_goal", "controller"], "transitions"] == 300).all()  # budgets
    # random inputs tip the pole within a few steps; the controller plus noise keeps it up
    assert ex.loc["random", "mean_episode_length"] < 10 < ex.loc["controller", "mean_episode_length"]
    assert ex.loc["near_goal+controller", "transitions"] == 600
    assert ex.loc["recommended", "transitions"] == 300  # the controller data
    s = pd.read_csv(tmp_path / "summary.csv")
    assert len(s) == 3 and set(s["controller"]) == {"LQR", "LinearMPC", "NonlinearMPC"}
    ep = pd.read_csv(tmp_path / "episodes.csv")
    assert (ep["steps"] == 30).all()  # --quick evaluates 30 steps from one seed
    assert (tmp_path / "summary.png").stat().st_size > 5_000


def test_new_system_quick_generic_preset(tmp_path):
    import json

    kwargs = {"goal": [0.45, 0.0], "Q": [10.0, 1.0], "R": [0.1]}
    run_study("new_system.py", "--quick", "--env", "MountainCarContinuous-v0", "--env-kwargs",
              json.dumps(kwargs), "--amplitude", "0.5", "--goal-width", "1.0", "--out", tmp_path)
    ex = pd.read_csv(tmp_path / "exploration.csv").set_index("data")
    assert "near_goal" not in ex.index and ex.loc["random", "transitions"] == 300  # no state setter
    s = pd.read_csv(tmp_path / "summary.csv")
    assert set(s["controller"]) == {"LQR", "LinearMPC", "NonlinearMPC"}
    run = json.loads((tmp_path / "run.json").read_text())
    assert run["env"]["goal"] == [0.45, 0.0] and run["args"]["goal_width"] == 1.0


def test_inverted_double_pendulum_quick(tmp_path):
    pytest.importorskip("mujoco")
    run_study("inverted_double_pendulum.py", "recipe", "--quick", "--out", tmp_path)
    df = pd.read_csv(tmp_path / "recipe_idx_0.csv")
    assert {"case", "set", "mean_steps", "min_steps", "success", "failure_rate"} <= set(df.columns)
    assert set(df["set"]) == {"A", "B"}
    # the first stage's LQR does not hold; the second stage's goal-weighted DMD + LQR does
    first = df[df.case.str.startswith("LQR on DMD")]
    assert (first["mean_steps"] < 1000).all()
    held = df[df.case == "DMD gw=0.5 linear LQR"]
    assert len(held) == 2 and (held["min_steps"] == 1000).all() and (held["success"] == 1).all()
    assert (tmp_path / "recipe_idx_0.png").stat().st_size > 5_000


def test_cartpole_swingup_quick(tmp_path):
    pytest.importorskip("gymnasium_cartpole_swingup")
    run_study("cartpole_swingup.py", "--quick", "--out", tmp_path, "--seed-offset", 7)
    df = pd.read_csv(tmp_path / "cartpole_swingup.csv")
    assert {"configuration", "success_rate", "mean_return", "return_ratio_to_true",
            "solver_failures", "env_samples", "horizon", "seed_offset"} <= set(df.columns)
    assert df["configuration"].iloc[0] == "TrueModelMPC"
    assert {"dmd linear + LinearMPC", "edmd-poly2 bilinear + NonlinearMPC"} <= set(df["configuration"])
    assert any(c.startswith("kc.learn") for c in df["configuration"])
    assert (df["horizon"] == 5).all() and (df["seed_offset"] == 7).all()
    ep = pd.read_csv(tmp_path / "cartpole_swingup_episodes.csv")
    assert set(ep["seed"]) == {7, 8}
    # the summary is the mean of the episode rows
    mean = ep.groupby("configuration")["return"].mean()
    np.testing.assert_allclose(df.set_index("configuration")["mean_return"].dropna(),
                               mean.loc[df.set_index("configuration")["mean_return"].dropna().index])
    ref = df.loc[0, "mean_return"]
    np.testing.assert_allclose(df["return_ratio_to_true"], df["mean_return"] / ref)
    assert (tmp_path / "cartpole_swingup.png").stat().st_size > 10_000


def test_lift_scaling_quick(tmp_path):
    run_study("lift_scaling.py", "--quick", "--out", tmp_path)
    fits = pd.read_csv(tmp_path / "fits.csv")
    assert {"DMD", "poly2", "RBF8"} <= set(fits["lift"])
    assert set(fits["standardize"]) == {False, True}
    # DMD's lift is the state: the state closed loop is the lifted closed loop, the gain lifted
    dmd = fits[fits["lift"] == "DMD"]
    np.testing.assert_allclose(dmd["auto_rho_state"], dmd["auto_rho_lifted"], rtol=1e-9)
    assert (dmd["auto_gain"] == "lifted").all()
    # a standardised polynomial lift is the raw one in other coordinates: same numerical rank
    poly = fits[fits["lift"] == "poly2"].set_index(["form", "standardize"])["rank"]
    for form in ("linear", "bilinear"):
        assert poly[(form, True)] == poly[(form, False)]
    summary = pd.read_csv(tmp_path / "summary.csv")
    assert {"LQR", "LinearMPC"} <= set(summary["controller"])
    assert (tmp_path / "summary.png").stat().st_size > 10_000


def test_nmpc_solvers_quick(tmp_path):
    run_study("nmpc_solvers.py", "--quick", "--out", tmp_path)
    s = pd.read_csv(tmp_path / "summary.csv")
    assert {"rti", "sqp", "ipopt", "ipopt warm", "sqpmethod"} <= set(s["solver"])
    assert {"median_cpu_ms", "p95_cpu_ms", "median_iterations", "mean_return"} <= set(s.columns)
    steps = pd.read_csv(tmp_path / "steps.csv")
    assert len(steps) == len(s) * 4                               # --quick: 1 episode of 4 steps
    # the converged solvers agree: the same closed loop, so the same return
    conv = s[s.solver.isin(["sqp", "ipopt"])].groupby("model")["mean_return"]
    assert (conv.max() - conv.min()).max() < 1e-3
    assert (tmp_path / "nmpc_solvers.png").stat().st_size > 10_000


def test_nmpc_solvers_caps(tmp_path):
    """IPOPT capped at 2 iterations fails every step (named as such); a row time cap of 0 s
    stops the row after its first call (no complete episode, so no return)."""
    with pytest.raises(SystemExit):   # --quick skips the cart-pole: no model left
        run_study("nmpc_solvers.py", "--quick", "--out", tmp_path / "none", "--skip-pendulum")
    run_study("nmpc_solvers.py", "--quick", "--out", tmp_path / "ipopt", "--solvers", "ipopt",
              "--ipopt-max-iter", "2")
    s = pd.read_csv(tmp_path / "ipopt" / "summary.csv")
    assert (s["ipopt_cap"] == "max_iter=2").all() and (s["success_rate"] == 0).all()
    assert s["failure_statuses"].str.fullmatch("Maximum_Iterations_Exceeded ×4").all()
    run_study("nmpc_solvers.py", "--quick", "--out", tmp_path / "cap", "--solvers", "rti",
              "--row-time-cap", "0")
    s = pd.read_csv(tmp_path / "cap" / "summary.csv")
    assert s["capped"].all() and (s["steps_run"] == 1).all() and (s["complete_episodes"] == 0).all()
    assert s["mean_return"].isna().all()


def test_mountain_car_quick(tmp_path):
    run_study("mountain_car.py", "--quick", "--out", tmp_path)
    s = pd.read_csv(tmp_path / "summary.csv")
    assert list(s["controller"]) == ["zero force", "LQR", 'LQR(gain="lifted")', "LinearMPC(5)",
                                     "NonlinearMPC(5)"]
    ep = pd.read_csv(tmp_path / "episodes.csv")
    assert len(ep) == 5 and (ep["steps"] == 30).all()
    assert (tmp_path / "position.png").stat().st_size > 10_000
    # the zero-force row is the env's own return: -0.1 u² per step with u = 0, and no flag
    assert s["mean_return"].iloc[0] == 0.0 and s["flag_pct"].iloc[0] == 0.0


def test_long_horizon_control_quick(tmp_path):
    run_study("long_horizon_control.py", "--quick", "--no-progress", "--out", tmp_path)
    df = pd.read_csv(tmp_path / "closed_loop.csv")
    # one row per controller (NonlinearMPC with its one terminal, LinearMPC) and start
    assert len(df) == 4 and set(df["controller"]) == {"NonlinearMPC", "LinearMPC"}
    assert set(df["start"]) == {"reset", "hanging"} and (df["episodes"] == 1).all()
    assert np.isfinite(df["mean_return"]).all() and (df["mean_return"] < 0).all()
    assert (df["cpu_ms_per_step"] > 0).all()
    assert (tmp_path / "closed_loop.png").stat().st_size > 10_000


def test_nmpc_horizon_speed_quick(tmp_path):
    run_study("nmpc_horizon_speed.py", "--quick", "--out", tmp_path)
    s = pd.read_csv(tmp_path / "summary.csv")
    assert list(s["horizon"]) == [5, 10] and not s["compiled"].any()
    assert (s["median_cpu_ms"] > 0).all() and np.isfinite(s["mean_return"]).all()
    steps = pd.read_csv(tmp_path / "steps.csv")
    assert len(steps) == 2 * 12                              # --quick: 1 episode of 12 steps per L
    parts = pd.read_csv(tmp_path / "parts.csv")
    assert (parts[["rti_function_ms", "objective_ms"]] > 0).all().all()
    assert (tmp_path / "nmpc_horizon_speed.png").stat().st_size > 10_000


def test_constrained_tracking_quick(tmp_path):
    run_study("constrained_tracking.py", "--quick", "--out", tmp_path, "--parts", "velocity",
              "lander")
    summ = pd.read_csv(tmp_path / "velocity_summary.csv")
    assert set(summ["controller"]) == {"NonlinearMPC", "LinearMPC"}
    assert set(summ["constrained"]) == {True, False}
    ep = pd.read_csv(tmp_path / "velocity.csv")
    # the CSV's speed column is the env's |θ̇|, and the violation column measures it
    over = (ep["max_abs_thetadot"] - ep["speed_bound"]).clip(lower=0)
    np.testing.assert_allclose(ep["max_state_violation"], over, atol=1e-12)
    feas = pd.read_csv(tmp_path / "velocity_feasibility.csv")
    assert not feas["swing_up_exists"].any()   # |θ̇| ≤ 5 admits no swing-up (short horizon here)
    lander = pd.read_csv(tmp_path / "lander_summary.csv")
    assert len(lander) == 8 and (tmp_path / "lander.png").stat().st_size > 10_000
    assert (tmp_path / "velocity.png").stat().st_size > 10_000


def test_constrained_tracking_reference_parts_quick(tmp_path):
    """The tracking and stagecost parts of studies/constrained_tracking.py in seconds."""
    run_study("constrained_tracking.py", "--quick", "--parts", "tracking", "stagecost",
              "--out", tmp_path)
    tr = pd.read_csv(tmp_path / "tracking_summary.csv")
    assert set(tr["controller"]) == {"NonlinearMPC", "LinearMPC"}
    assert np.isfinite(tr["max_rms_angle_error"]).all()
    sc = pd.read_csv(tmp_path / "stagecost_summary.csv")
    assert set(sc["cost"]) == {"quadratic", "env"} and len(sc) == 4
    for name in ("tracking.png", "stagecost.png", "tracking.csv", "stagecost.csv"):
        assert (tmp_path / name).is_file()


def test_constrained_tracking_mismatch_quick(tmp_path):
    """The mismatch part of studies/constrained_tracking.py in seconds."""
    run_study("constrained_tracking.py", "--quick", "--parts", "mismatch", "--out", tmp_path)
    summ = pd.read_csv(tmp_path / "mismatch_summary.csv")
    assert set(summ["task"]) == {"hold", "swing-up"}
    assert set(summ["offset_free"]) == {True, False}
    assert set(summ["controller"]) == {"NonlinearMPC", "LinearMPC"}
    ep = pd.read_csv(tmp_path / "mismatch.csv")
    assert ep.loc[ep["offset_free"], "d_hat"].notna().all()
    assert ep.loc[~ep["offset_free"], "d_hat"].isna().all()
    assert (tmp_path / "mismatch.png").stat().st_size > 10_000
