"""The sweep: spec validation, grid collapse, resume after interruption, torn lines, joblib, Dask,
the study through runpy and the ``koopctl`` command.

Most tests use a stand-in controller (energy pumping far from upright, PD near it) and no model,
so they exercise the machinery in seconds; the study and CLI tests use the real controllers.
"""
import csv
import json
import os
import runpy
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from koopctl import sweep as ks
from koopctl.sweep import SpecError, SweepSpec, expand_grid, run_sweep

ROOT = Path(__file__).resolve().parents[1]
STUDY = ROOT / "studies" / "pendulum_mpc_sweep.py"
TIMING = {"wall_s", "model_s", "build_s", "median_solve_ms", "p95_solve_ms", "max_solve_ms"}


# ---------------------------------------------------------------------------------- stand-ins
class EnergyShaping:
    """Stand-in controller: pump energy towards the upright level, PD near upright."""

    def __init__(self, env, gain=1.0):
        self.env, self.gain = env, gain
        self.last_success = True

    def reset(self):
        pass

    def __call__(self, x):
        th, thd = np.arctan2(x[1], x[0]), x[2]
        if abs(th) < 0.6:
            u = -(self.gain * 10.0 * th + 2.0 * thd)
        else:
            u = -3.0 * self.env.energy(x)[0] * thd
        return np.clip([u], -2.0, 2.0)


def no_model(config, settings, env):
    return None


def standin_factory(config, model, env, settings):
    # q_scale changes the PD gain and the horizon a damping term, so configurations differ
    ctrl = EnergyShaping(env, gain=(config.q_scale or 1.0) * (1.0 + 0.01 * (config.horizon or 0)))
    return ctrl


class _Boom(RuntimeError):
    pass


def exploding_factory(after):
    calls = {"n": 0}

    def factory(config, model, env, settings):
        calls["n"] += 1
        if calls["n"] > after:
            raise _Boom(f"simulated interruption after {after} configurations")
        return standin_factory(config, model, env, settings)

    return factory


def small_spec(**kw):
    base = dict(dictionaries=["dmd", "edmd-rbf"], controllers=["lqr", "mpc", "oracle"],
                horizons=[5, 10], n_lifts=[10], starts=["near_upright"], episodes=2, steps=30)
    base.update(kw)
    return SweepSpec(**base)


def run_standin(spec, out, **kw):
    kw.setdefault("progress", False)
    kw.setdefault("figures", False)
    return run_sweep(spec, out, model_factory=no_model, controller_factory=standin_factory, **kw)


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.reader(f))


def deterministic(df):
    keep = [c for c in df.columns if c not in TIMING]
    return df[keep].sort_values(["config_id"] + (["episode"] if "episode" in df else [])) \
        .reset_index(drop=True)


def check_exactly_once(out, spec):
    configs = expand_grid(spec, 3)
    s = pd.read_csv(out / "summary.csv")
    e = pd.read_csv(out / "episodes.csv")
    assert sorted(s["config_id"]) == sorted(c.config_id for c in configs)
    assert not s["config_id"].duplicated().any()
    assert len(e) == len(configs) * spec.episodes
    assert not e.duplicated(["config_id", "episode"]).any()
    for path in (out / "summary.csv", out / "episodes.csv"):
        assert path.read_bytes().endswith(b"\n")
    return s, e


# ---------------------------------------------------------------------------------- the spec
@pytest.mark.parametrize("kw, words", [
    ({"dictionaries": ["dmd", "koopman"]}, ["dictionary", "'koopman'"]),
    ({"controllers": ["lqr", "mcp"]}, ["controller", "'mcp'", "did you mean 'mpc'"]),
    ({"horizons": [10, 0]}, ["horizons", "positive", "0"]),
    ({"horizons": [-5]}, ["horizons", "-5"]),
    ({"q_scales": [0.0]}, ["q_scales", "> 0"]),
    ({"r_scales": [float("nan")]}, ["r_scales", "nan"]),
    ({"r_scales": ["big"]}, ["r_scales", "'big'"]),
    ({"starts": ["upside_down"]}, ["start", "'upside_down'"]),
    ({"episodes": 0}, ["episodes", "positive"]),
    ({"n_lifts": [1], "dictionaries": ["edmd-rbf"]}, ["n_lifts", "edmd-rbf", ">= n + 1"]),
    ({"dictionaries": ["dkrc"]}, ["dkrc", "dkrc_model=FOLDER"]),  # no default reaching into models/
    ({"starts": ["hanging"], "env_id": "MountainCarContinuous-v0"},
     ["'hanging'", "MountainCarContinuous-v0", "'reset'"]),
    ({"horizons": []}, ["horizons", "empty"]),
    ({"dictionaries": ["dkrc"], "dkrc_model": "/nonexistent/model"}, ["dkrc", "/nonexistent/model"]),
    ({"goal_width": -1.0}, ["goal_width", "> 0"]),
    ({"forms": ["linear", "bilnear"]},
     ["form", "'bilnear'", "did you mean 'bilinear'", "FORM_REGISTRY"]),
    ({"forms": []}, ["forms", "empty"]),
])
def test_bad_spec_names_the_problem(kw, words):
    with pytest.raises(SpecError) as err:
        SweepSpec(**{"dictionaries": ["dmd"], **kw})
    for w in words:
        assert w in str(err.value)


@pytest.mark.parametrize("name, text, words", [
    ("spec.json", '{"dictionaries": ["dmd"], "horizon": [10]}', ["unknown key 'horizon'", "horizons"]),
    ("spec.yaml", "dictionaries: [dmd]\nepisdoes: 3\n", ["unknown key 'episdoes'", "episodes"]),
    ("spec.yml", "dictionaries: [dmd]\ncontrollers: [lqr, pid]\n", ["controller", "'pid'"]),
    ("spec.json", '{"dictionaries": ["dmd"], ', ["cannot parse spec file"]),
    ("spec.yaml", "- just\n- a list\n", ["mapping"]),
    ("spec.toml", "dictionaries = ['dmd']", [".json, .yaml or .yml"]),
])
def test_bad_spec_file_names_the_problem(tmp_path, name, text, words):
    path = tmp_path / name
    path.write_text(text)
    with pytest.raises(SpecError) as err:
        SweepSpec.from_file(path)
    for w in words:
        assert w in str(err.value)


def test_unreadable_spec_file(tmp_path):
    with pytest.raises(SpecError, match="cannot read spec file .*missing.yaml"):
        SweepSpec.from_file(tmp_path / "missing.yaml")
    with pytest.raises(SpecError, match="cannot read spec file"):
        SweepSpec.from_file(tmp_path)  # a directory


def test_spec_file_roundtrip(tmp_path):
    spec = small_spec(q_scales=[0.5, 2.0])
    (tmp_path / "s.json").write_text(json.dumps(spec.to_dict()))
    (tmp_path / "s.yaml").write_text("dictionaries: dmd\nhorizons: [10, 20]\nepisodes: 3\n")
    assert SweepSpec.from_file(tmp_path / "s.json") == spec
    y = SweepSpec.from_file(tmp_path / "s.yaml")
    assert y.dictionaries == ("dmd",) and y.horizons == (10, 20) and y.episodes == 3


def test_cli_precedence_preset_spec_flags(tmp_path):
    from koopctl.cli import add_sweep_arguments, spec_from_args
    import argparse

    (tmp_path / "s.yaml").write_text("dictionaries: [dmd]\nhorizons: [7, 8]\n")
    p = add_sweep_arguments(argparse.ArgumentParser())
    spec = spec_from_args(p.parse_args(["--quick", "--spec", str(tmp_path / "s.yaml"),
                                        "--horizons", "9"]))
    assert spec.dictionaries == ("dmd",)          # from the file
    assert spec.horizons == (9,)                  # the flag wins over the file
    assert spec.steps == 60 and spec.episodes == 2  # the quick preset, untouched by the file


def test_bad_spec_fails_before_any_work(tmp_path):
    from koopctl.cli import main

    bad = tmp_path / "bad.json"
    bad.write_text('{"dictionaries": ["dmd"], "controllers": ["lqr"], "horizons": [-1]}')
    out = tmp_path / "out"
    assert main(["sweep", "--spec", str(bad), "--out", str(out), "--no-progress"]) == 2
    assert not out.exists()
    assert main(["sweep", "--quick", "--q-scales", "0", "--out", str(out)]) == 2
    assert not out.exists()
    with pytest.raises(SpecError, match="backend"):
        run_standin(small_spec(), out, backend="spark")
    with pytest.raises(SpecError, match="scheduler"):
        run_standin(small_spec(), out, backend="dask")
    with pytest.raises(SpecError, match="jobs"):
        run_standin(small_spec(), out, jobs=0)
    assert not out.exists()


# ---------------------------------------------------------------------------------- the grid
def test_grid_collapses_irrelevant_axes():
    spec = SweepSpec(dictionaries=["dmd", "edmd-poly", "edmd-rbf"],
                     controllers=["lqr", "mpc", "oracle"], horizons=[5, 10], n_lifts=[20, 24, 30],
                     starts=["hanging"], episodes=1)
    configs = expand_grid(spec, 3)
    ids = [c.config_id for c in configs]
    assert len(ids) == len(set(ids)) == len(set(configs))
    lqr = [c for c in configs if c.controller == "lqr"]
    assert all(c.horizon is None for c in lqr)
    # dmd: one lift (3); poly: 20, 24 -> degree 3 (19), 30 -> degree 4 (34); rbf: 20, 24, 30
    assert sorted((c.dictionary, c.n_lift) for c in lqr) == [
        ("dmd", 3), ("edmd-poly", 19), ("edmd-poly", 34),
        ("edmd-rbf", 20), ("edmd-rbf", 24), ("edmd-rbf", 30)]
    oracle = [c for c in configs if c.controller == "oracle"]
    assert [(c.dictionary, c.n_lift, c.horizon, c.q_scale) for c in oracle] == [
        (None, None, 5, None), (None, None, 10, None)]
    assert len(configs) == 6 + 6 * 2 + 2
    assert ks.poly_degree_for(9, 3) == 2 and ks.poly_degree_for(14, 3) == 2 and ks.poly_degree_for(15, 3) == 3
    assert ks.poly_degree_for(27, 6) == 2 and ks.poly_degree_for(60, 6) == 3  # C(8,2)-1, C(9,3)-1 = 83


def test_models_built_once_per_key(tmp_path):
    built = []

    def counting_model(config, settings, env):
        built.append(config.model_key)
        return None

    ks._CACHE.clear()
    spec = small_spec(episodes=1, steps=5, q_scales=[1.0, 2.0], forms=["linear", "bilinear"])
    run_sweep(spec, tmp_path / "o", model_factory=counting_model,
              controller_factory=standin_factory, progress=False, figures=False)
    keys = {c.model_key for c in expand_grid(spec, 3) if c.model_key}
    assert sorted(built) == sorted(keys)
    assert {k[1] for k in keys} == {"linear", "bilinear"}  # the form is part of the cache key


# ---------------------------------------------------------------------------------- results
def test_schema_and_finite_numbers(tmp_path):
    spec = small_spec()
    s = run_standin(spec, tmp_path / "o")
    for col in ["config_id", "dictionary", "form", "controller", "horizon", "n_lift", "q_scale", "r_scale",
                "start", "episodes", "mean_return", "std_return", "success_rate", "median_solve_ms",
                "p95_solve_ms", "solver_failures", "bound_violations", "seed", "wall_s"]:
        assert col in s.columns
    num = ["mean_return", "std_return", "success_rate", "median_solve_ms", "p95_solve_ms",
           "solver_failures", "bound_violations", "wall_s"]
    assert np.isfinite(s[num].to_numpy(dtype=float)).all()
    assert s.loc[s.controller == "lqr", "horizon"].isna().all()
    assert s.loc[s.controller == "oracle", "dictionary"].isna().all()
    e = pd.read_csv(tmp_path / "o" / "episodes.csv")
    assert list(e.columns[:len(ks.EPISODE_COLUMNS)]) == ks.EPISODE_COLUMNS
    # the summary agrees with its episodes, and episode seeds are seed, seed + 1, ...
    g = e.groupby("config_id")
    assert np.allclose(g["return"].mean().loc[s.config_id], s["mean_return"])
    assert (g["episode_seed"].apply(list).apply(lambda v: v == [0, 1])).all()
    meta = json.loads((tmp_path / "o" / "sweep.json").read_text())
    assert meta["spec"] == spec.to_dict() and "numpy" in meta["versions"]
    t = ks.load_trajectories(tmp_path / "o", s.config_id[0])
    assert len(t) == 2 and t[0]["states"].shape == (31, 3)


def test_resume_after_exception_runs_each_config_once(tmp_path):
    spec = small_spec()
    out = tmp_path / "o"
    with pytest.raises(_Boom):
        run_sweep(spec, out, model_factory=no_model, controller_factory=exploding_factory(3),
                  progress=False, figures=False)
    assert len(pd.read_csv(out / "summary.csv")) == 3
    first = set(pd.read_csv(out / "summary.csv")["config_id"])
    ran = []

    def tracking(config, model, env, settings):
        ran.append(config.config_id)
        return standin_factory(config, model, env, settings)

    run_sweep(spec, out, model_factory=no_model, controller_factory=tracking, progress=False,
              figures=False)
    assert not first & set(ran)
    check_exactly_once(out, spec)
    meta = json.loads((out / "sweep.json").read_text())
    assert [h["skipped"] for h in meta["history"]] == [0, 3]


def test_torn_last_lines_and_orphan_rows_are_repaired(tmp_path):
    spec = small_spec()
    out = tmp_path / "o"
    ref = deterministic(run_standin(spec, tmp_path / "ref"))
    run_standin(spec, out)
    # simulate a kill in the middle of writing the last configuration: its summary row is torn
    # halfway, and the episode file ends in a torn line after the (orphaned) complete rows
    s_text = (out / "summary.csv").read_text().splitlines(keepends=True)
    last = s_text[-1]
    (out / "summary.csv").write_text("".join(s_text[:-1]) + last[: len(last) // 2])
    with open(out / "episodes.csv", "a") as f:
        f.write("abc123,dmd,lq")
    run_standin(spec, out)
    s, e = check_exactly_once(out, spec)
    assert deterministic(s).drop(columns="status").equals(ref.drop(columns="status"))
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["history"][-1]["repaired_lines"] == {"summary.csv": 1, "episodes.csv": 3}
    # a last line with the wrong number of fields (a kill right after a comma-free newline)
    with open(out / "summary.csv", "a") as f:
        f.write("deadbeef,dmd\n")
    run_standin(spec, out)
    check_exactly_once(out, spec)


def test_resume_refuses_other_settings(tmp_path):
    run_standin(small_spec(), tmp_path / "o")
    with pytest.raises(SpecError, match="steps=30.*steps=40"):
        run_standin(small_spec(steps=40), tmp_path / "o")
    # a larger grid with the same settings resumes and only runs the new configurations
    s = run_standin(small_spec(horizons=[5, 10, 15]), tmp_path / "o")
    assert len(s) == len(expand_grid(small_spec(horizons=[5, 10, 15]), 3))


def test_folder_lock(tmp_path):
    store = ks._Store(tmp_path / "o", ks.EPISODE_COLUMNS)
    store.open()
    try:
        with pytest.raises(SpecError, match="in use"):
            run_standin(small_spec(), tmp_path / "o")
    finally:
        store.close()


def test_on_error_record(tmp_path):
    spec = small_spec(controllers=["lqr"], dictionaries=["dmd"])
    s = run_sweep(spec, tmp_path / "o", model_factory=no_model,
                  controller_factory=exploding_factory(0), progress=False, figures=False,
                  on_error="record")
    assert len(s) == 1 and s.status[0].startswith("error: _Boom: simulated")
    assert len(pd.read_csv(tmp_path / "o" / "episodes.csv")) == 0


_KILL_SCRIPT = """
import sys, time
import numpy as np
sys.path.insert(0, {tests!r})
from test_sweep import EnergyShaping, no_model, small_spec
from koopctl.sweep import run_sweep

class Slow(EnergyShaping):
    def __call__(self, x):
        time.sleep(0.004)
        return super().__call__(x)

def factory(config, model, env, settings):
    return Slow(env)

run_sweep(small_spec(), {out!r}, model_factory=no_model, controller_factory=factory,
          progress=False, figures=False)
"""


def test_resume_after_sigkill(tmp_path):
    out = tmp_path / "o"
    script = tmp_path / "run.py"
    script.write_text(_KILL_SCRIPT.format(tests=str(Path(__file__).parent), out=str(out)))
    proc = subprocess.Popen([sys.executable, str(script)], cwd=tmp_path)
    try:
        deadline = time.time() + 60
        while time.time() < deadline:
            if (out / "summary.csv").exists() and len(read_rows(out / "summary.csv")) >= 3:
                break
            time.sleep(0.05)
        assert proc.poll() is None, "the sweep finished before it could be killed"
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.wait(30)
    n_before = len(read_rows(out / "summary.csv")) - 1
    assert 2 <= n_before < len(expand_grid(small_spec(), 3))
    run_standin(small_spec(), out)
    check_exactly_once(out, small_spec())


# ---------------------------------------------------------------------------------- parallel
def test_joblib_two_jobs_equal_rows(tmp_path):
    spec = small_spec()
    one = run_standin(spec, tmp_path / "one")
    two = run_standin(spec, tmp_path / "two", jobs=2)
    assert deterministic(one).equals(deterministic(two))
    e1 = deterministic(pd.read_csv(tmp_path / "one" / "episodes.csv"))
    e2 = deterministic(pd.read_csv(tmp_path / "two" / "episodes.csv"))
    assert e1.equals(e2)


def _real_controllers_available():
    try:
        import koopctl.controllers as C

        return all(hasattr(C, n) for n in ("LQR", "LinearMPC"))
    except ImportError:
        return False


@pytest.mark.parametrize("which", ["standin", "real"])
def test_dask_rows_equal_local(tmp_path, which):
    distributed = pytest.importorskip("dask.distributed")
    if which == "standin":
        spec = small_spec()
        factories = {"model_factory": no_model, "controller_factory": standin_factory}
    else:
        if not _real_controllers_available():
            pytest.skip("koopctl.controllers has not landed yet")
        spec = small_spec(dictionaries=["dmd"], controllers=["lqr", "mpc"], horizons=[5],
                          episodes=2, data_episodes=4, data_steps=50)
        factories = {}
    common = dict(progress=False, figures=False, **factories)
    local = run_sweep(spec, tmp_path / "local", **common)
    # threads in this process, talking TCP on loopback
    with distributed.LocalCluster(n_workers=1, threads_per_worker=2, processes=False,
                                  protocol="tcp://", host="127.0.0.1",
                                  dashboard_address=None) as cluster:
        remote = run_sweep(spec, tmp_path / "dask", backend="dask",
                           scheduler=cluster.scheduler_address, **common)
    assert deterministic(local).equals(deterministic(remote))
    e1 = deterministic(pd.read_csv(tmp_path / "local" / "episodes.csv"))
    e2 = deterministic(pd.read_csv(tmp_path / "dask" / "episodes.csv"))
    assert e1.equals(e2)
    meta = json.loads((tmp_path / "dask" / "sweep.json").read_text())
    assert meta["history"][-1]["backend"] == "dask"


# ---------------------------------------------------------------------------------- figures
def test_figures_from_a_sweep(tmp_path):
    spec = small_spec(starts=["near_upright", "hanging"], steps=60)
    run_standin(spec, tmp_path / "o", figures=True)
    for name in ["heatmap_return_near_upright.png", "heatmap_return_hanging.png",
                 "phase_portrait.png", "trajectories_3d.png", "phase_comparison.png"]:
        assert (tmp_path / "o" / name).stat().st_size > 10_000


# ---------------------------------------------------------------------------------- real controllers
needs_controllers = pytest.mark.skipif(not _real_controllers_available(),
                                       reason="koopctl.controllers has not landed yet")


@needs_controllers
def test_study_through_runpy_tiny(tmp_path, monkeypatch, capsys):
    out = tmp_path / "study"
    monkeypatch.setattr(sys, "argv", [str(STUDY), "--quick", "--dictionaries", "dmd",
                                      "--controllers", "lqr", "mpc", "--episodes", "1",
                                      "--steps", "30", "--out", str(out), "--no-progress"])
    runpy.run_path(str(STUDY), run_name="__main__")
    printed = capsys.readouterr().out
    assert "mean_return" in printed and "lqr" in printed and "bilinear" in printed
    s = pd.read_csv(out / "summary.csv")
    assert len(s) == 4 and (s.status == "ok").all()  # the quick preset has both forms
    assert sorted(s["form"]) == ["bilinear", "bilinear", "linear", "linear"]
    num = ["mean_return", "std_return", "success_rate", "median_solve_ms", "p95_solve_ms",
           "solver_failures", "bound_violations", "wall_s"]
    assert np.isfinite(s[num].to_numpy(dtype=float)).all()
    e = pd.read_csv(out / "episodes.csv")
    assert len(e) == 4 and np.isfinite(e["return"]).all()
    assert (out / "heatmap_return_near_upright.png").exists()


@pytest.mark.slow
@needs_controllers
def test_study_quick_through_runpy(tmp_path, monkeypatch, capsys):
    out = tmp_path / "quick"
    monkeypatch.setattr(sys, "argv", [str(STUDY), "--quick", "--out", str(out), "--no-progress"])
    t0 = time.perf_counter()
    runpy.run_path(str(STUDY), run_name="__main__")
    assert time.perf_counter() - t0 < 60
    s = pd.read_csv(out / "summary.csv")
    assert (s.status == "ok").all() and np.isfinite(s["mean_return"]).all()
    for name in ["phase_portrait.png", "trajectories_3d.png"]:
        assert (out / name).exists()


@needs_controllers
def test_cli_collect_train_evaluate(tmp_path, capsys):
    from koopctl.cli import main

    data = tmp_path / "d.npz"
    assert main(["collect", "--episodes", "4", "--steps", "50", "--out", str(data),
                 "--no-progress"]) == 0
    assert main(["train", "--data", str(data), "--dictionary", "edmd-rbf", "--n-lift", "8",
                 "--out", str(tmp_path / "m")]) == 0
    assert main(["evaluate", "--model", str(tmp_path / "m"), "--controller", "lqr",
                 "--start", "near_upright", "--episodes", "1", "--steps", "20",
                 "--out", str(tmp_path / "e.csv"), "--no-progress"]) == 0
    e = pd.read_csv(tmp_path / "e.csv")
    assert len(e) == 1 and np.isfinite(e["return"]).all()
    assert "mean_return=" in capsys.readouterr().out


def test_goal_width_setting_refits_every_model(tmp_path):
    import koopctl as kc
    from koopctl.sweep import build_model

    assert "goal_width" not in SweepSpec(dictionaries=["dmd"]).settings()  # old sweeps resume
    assert SweepSpec(dictionaries=["dmd"], goal_width=1).settings()["goal_width"] == 1.0
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=6, steps=40, seed=0)
    plain = build_model("dmd", None, data, env.goal)
    weighted = build_model("dmd", None, data, env.goal, goal_width=0.5)
    same = kc.KoopmanModel(kc.Identity(), goal_width=0.5).fit(data, env.goal)
    assert weighted.goal_width == 0.5 and not np.allclose(weighted.B_, plain.B_)
    np.testing.assert_array_equal(weighted.B_, same.B_)
    # a saved DKRC-like model: the lift and u0 kept, A and B refitted with the weights
    saved = kc.KoopmanModel(kc.RBF(n_centers=4, random_state=0), u0=np.array([0.1])).fit(data, env.goal)
    folder = saved.save(tmp_path / "m")
    refit = build_model("dkrc", None, data, env.goal, dkrc_model=folder, goal_width=0.5)
    np.testing.assert_array_equal(refit.u0_, saved.u0_)
    ref = kc.KoopmanModel(saved.dictionary, u0=saved.u0_, goal_width=0.5).fit(data, env.goal)
    np.testing.assert_allclose(refit.B_, ref.B_, atol=1e-12)
    with pytest.raises(ValueError, match="needs training data"):
        build_model("dkrc", None, None, env.goal, dkrc_model=folder, goal_width=0.5)


def test_edmd_rbf_size_is_checked_against_the_env_state_width():
    spec = SweepSpec(dictionaries=["edmd-rbf"], controllers=["lqr"], n_lifts=[6])
    assert [c.n_lift for c in expand_grid(spec, 3)] == [6]
    with pytest.raises(SpecError, match="n = 6.*>= 7"):
        expand_grid(spec, 6)


def test_a_sweep_runs_on_the_lander_preset(tmp_path):
    """Not pendulum-only: DMD + LQR on LunarLanderContinuous-v3 with its own start and state."""
    pytest.importorskip("Box2D")
    spec = SweepSpec(env_id="LunarLanderContinuous-v3", dictionaries=["dmd"], controllers=["lqr"],
                     starts=["reset"], episodes=1, steps=20, data_episodes=2, data_steps=50)
    s = run_sweep(spec, tmp_path / "o", progress=False, figures=False)
    assert list(s["status"]) == ["ok"] and list(s["n_lift"]) == [6]
    e = pd.read_csv(tmp_path / "o" / "episodes.csv")
    assert {"final_x", "final_y", "final_omega"} <= set(e.columns) and e["steps"].iloc[0] == 20


# ---------------------------------------------------------------------------------- model forms
def test_grid_expands_over_forms():
    linear = small_spec(forms=["linear"])
    both = small_spec(forms=["linear", "bilinear"])
    assert SweepSpec(dictionaries=["dmd"]).forms == ("linear",)  # the default: linear only
    a, b = expand_grid(linear, 3), expand_grid(both, 3)
    koop = [c for c in a if c.dictionary is not None]
    assert len(b) == len(a) + len(koop)  # every Koopman configuration once per form
    assert {c.form for c in koop} == {"linear"}
    assert sorted((c.dictionary, c.controller, c.horizon, c.n_lift) for c in b if c.form == "bilinear") \
        == sorted((c.dictionary, c.controller, c.horizon, c.n_lift) for c in koop)
    oracle = [c for c in b if c.controller == "oracle"]
    assert len(oracle) == 2 and all(c.form is None for c in oracle)  # no model, no form
    # linear and oracle ids are the ones written before the form axis; bilinear ids differ
    assert {c.config_id for c in b if c.form != "bilinear"} == {c.config_id for c in a}
    assert len({c.config_id for c in b}) == len(b)
    old = ks.Config("dmd", "lqr", None, 3, 1.0, 1.0, "hanging", 5, 0)  # id pinned from koopctl 0.3
    assert old.config_id == "6d1602b8f8f3"
    assert ks.Config("dmd", "lqr", None, 3, 1.0, 1.0, "hanging", 5, 0, "bilinear").config_id \
        != old.config_id
    assert "bilinear" in ks.Config("edmd-rbf", "mpc", 10, 10, 1.0, 1.0, "hanging", 1, 0,
                                   "bilinear").label()


def test_cli_forms_flag_and_evaluate_start_default():
    import argparse

    from koopctl.cli import SWEEP_PRESETS, add_sweep_arguments, build_parser, spec_from_args

    assert SWEEP_PRESETS["default"]["forms"] == ["linear", "bilinear"]
    p = add_sweep_arguments(argparse.ArgumentParser())
    spec = spec_from_args(p.parse_args(["--quick", "--dictionaries", "dmd", "--forms", "bilinear"]))
    assert spec.forms == ("bilinear",)
    with pytest.raises(SpecError, match="'quadratic'"):
        spec_from_args(p.parse_args(["--quick", "--dictionaries", "dmd", "--forms", "quadratic"]))
    args = build_parser().parse_args(["evaluate", "--controller", "lqr", "--model", "m"])
    assert args.start == "reset"  # every preset has it


def test_a_bilinear_sweep_row_fits_a_bilinear_model(tmp_path):
    import koopctl as kc

    seen = {}

    def recording(config, model, env, settings):
        seen[config.config_id] = model
        return ks.make_controller(config.controller, model, env, config.horizon)

    ks._CACHE.clear()
    spec = SweepSpec(dictionaries=["edmd-rbf"], forms=["linear", "bilinear"], controllers=["lqr"],
                     n_lifts=[6], starts=["near_upright"], episodes=1, steps=10,
                     data_episodes=4, data_steps=50)
    s = run_sweep(spec, tmp_path / "o", controller_factory=recording, progress=False,
                  figures=False)
    assert sorted(s["form"]) == ["bilinear", "linear"] and (s["status"] == "ok").all()
    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=4, steps=50, seed=0)
    direct = kc.KoopmanModel(kc.RBF(n_centers=3, random_state=0), form="bilinear").fit(data, env.goal)
    row = s[s["form"] == "bilinear"].iloc[0]
    model = seen[row["config_id"]]
    assert model.form == "bilinear" and model.H_.shape == (1, 6, 6)
    np.testing.assert_array_equal(model.H_, direct.H_)
    np.testing.assert_array_equal(model.B_, direct.B_)
    assert seen[s[s["form"] == "linear"].iloc[0]["config_id"]].H_ is None
    e = pd.read_csv(tmp_path / "o" / "episodes.csv")
    assert sorted(e["form"]) == ["bilinear", "linear"]


def test_dkrc_forms_loaded_refitted_or_own_bilinear_model(tmp_path):
    """A loaded DKRC: linear as saved; bilinear refits its lift (u0 kept) or loads its own model."""
    import koopctl as kc
    from koopctl.sweep import build_model

    env = kc.make_env("Pendulum-v1")
    data = kc.collect(env, episodes=6, steps=40, seed=0)
    saved = kc.KoopmanModel(kc.RBF(n_centers=4, random_state=0), u0=np.array([0.1])).fit(data, env.goal)
    lin = saved.save(tmp_path / "lin")
    own = kc.KoopmanModel(kc.RBF(n_centers=5, random_state=1), u0=np.array([0.2]),
                          form="bilinear").fit(data, env.goal).save(tmp_path / "bil")
    as_saved = build_model("dkrc", None, None, env.goal, dkrc_model=lin)
    assert as_saved.form == "linear"
    refit = build_model("dkrc", None, data, env.goal, dkrc_model=lin, form="bilinear")
    ref = kc.KoopmanModel(saved.dictionary, u0=saved.u0_, form="bilinear").fit(data, env.goal)
    assert refit.form == "bilinear"
    np.testing.assert_array_equal(refit.u0_, saved.u0_)
    np.testing.assert_allclose(refit.H_, ref.H_, atol=1e-12)
    with pytest.raises(ValueError, match="needs training data"):
        build_model("dkrc", None, None, env.goal, dkrc_model=lin, form="bilinear")
    loaded = build_model("dkrc", None, None, env.goal, dkrc_model=lin, form="bilinear",
                         dkrc_bilinear_model=own)
    np.testing.assert_array_equal(loaded.H_, kc.load(own).H_)
    weighted = build_model("dkrc", None, data, env.goal, dkrc_model=lin, form="bilinear",
                           dkrc_bilinear_model=own, goal_width=0.5)
    ref = kc.KoopmanModel(kc.load(own).dictionary, u0=kc.load(own).u0_, form="bilinear",
                          goal_width=0.5).fit(data, env.goal)
    np.testing.assert_allclose(weighted.H_, ref.H_, atol=1e-12)
    # the spec: a bilinear model that is not bilinear is refused; sizes come from each folder
    with pytest.raises(SpecError, match="not a bilinear one"):
        SweepSpec(dictionaries=["dkrc"], forms=["bilinear"], dkrc_bilinear_model=str(lin))
    spec = SweepSpec(dictionaries=["dkrc"], forms=["linear", "bilinear"], controllers=["lqr"],
                     dkrc_model=str(lin), dkrc_bilinear_model=str(own))
    assert sorted((c.form, c.n_lift) for c in expand_grid(spec, 3)) == [("bilinear", 8),
                                                                         ("linear", 7)]
    assert SweepSpec(dictionaries=["dkrc"], forms=["bilinear"], dkrc_bilinear_model=str(own)) \
        .dkrc_model is None  # no linear rows: no linear model needed
    assert "dkrc_bilinear_model" in spec.settings()
    assert "dkrc_bilinear_model" not in SweepSpec(dictionaries=["dmd"]).settings()  # old sweeps resume


def _make_pre_form_folder(out):
    """Turn a linear-only sweep folder into what koopctl wrote before the form axis (format 1)."""
    for name in ("summary.csv", "episodes.csv"):
        rows = read_rows(out / name)
        i = rows[0].index("form")
        with open(out / name, "w", newline="") as f:
            csv.writer(f, lineterminator="\n").writerows([r[:i] + r[i + 1:] for r in rows])
    meta = json.loads((out / "sweep.json").read_text())
    meta["format"] = 1
    meta["spec"].pop("forms")
    (out / "sweep.json").write_text(json.dumps(meta))


def test_resume_of_a_folder_written_before_the_form_axis(tmp_path):
    old_spec, new_spec = small_spec(), small_spec(forms=["linear", "bilinear"])
    out = tmp_path / "o"
    ref = deterministic(run_standin(new_spec, tmp_path / "ref"))
    run_standin(old_spec, out)
    _make_pre_form_folder(out)
    assert "form" not in read_rows(out / "summary.csv")[0]
    # a kill in the middle of the old sweep's last append: a torn summary line
    text = (out / "summary.csv").read_text()
    (out / "summary.csv").write_text(text[: len(text) - 20])
    n_old = len(read_rows(out / "summary.csv")) - 2  # the header and the torn row
    ran = []

    def tracking(config, model, env, settings):
        if len(ran) == 3 and not interrupted:
            interrupted.append(True)
            raise _Boom("interrupted during the resume")
        ran.append(config.config_id)
        return standin_factory(config, model, env, settings)

    interrupted = []
    with pytest.raises(_Boom):
        run_sweep(new_spec, out, model_factory=no_model, controller_factory=tracking,
                  progress=False, figures=False)
    s = pd.read_csv(out / "summary.csv")
    assert len(s) == n_old + 3  # every finished row kept, old and new
    assert list(read_rows(out / "summary.csv")[0]) == ks.SUMMARY_COLUMNS
    assert list(read_rows(out / "episodes.csv")[0][:len(ks.EPISODE_COLUMNS)]) == ks.EPISODE_COLUMNS
    # the old rows are linear (the oracle's have no form)
    old_ids = {c.config_id for c in expand_grid(old_spec, 3)}
    migrated = s[s["config_id"].isin(old_ids)]
    assert (migrated.loc[migrated.dictionary.notna(), "form"] == "linear").all()
    assert migrated.loc[migrated.dictionary.isna(), "form"].isna().all()
    meta = json.loads((out / "sweep.json").read_text())
    assert meta["format"] == 2 and "form column" in meta["history"][-1]["migrated"]
    run_sweep(new_spec, out, model_factory=no_model, controller_factory=tracking, progress=False,
              figures=False)
    s, e = check_exactly_once(out, new_spec)
    # each configuration ran once over the two resumes: the new ones and the torn old one
    assert len(ran) == len(set(ran)) == len(expand_grid(new_spec, 3)) - n_old
    assert len(old_ids & set(ran)) == 1
    assert deterministic(s).drop(columns="status").equals(ref.drop(columns="status"))
    assert (e.loc[e.dictionary.notna(), "form"].isin(["linear", "bilinear"])).all()


def test_a_folder_of_a_newer_format_is_refused(tmp_path):
    out = tmp_path / "o"
    run_standin(small_spec(), out)
    meta = json.loads((out / "sweep.json").read_text())
    meta["format"] = 99
    (out / "sweep.json").write_text(json.dumps(meta))
    with pytest.raises(SpecError, match="format 99"):
        run_standin(small_spec(), out)


def test_figures_label_the_forms(tmp_path):
    from koopctl import plots

    spec = small_spec(forms=["linear", "bilinear"], controllers=["lqr", "mpc"], horizons=[5])
    s = run_standin(spec, tmp_path / "o", figures=True)
    assert (tmp_path / "o" / "heatmap_return_near_upright.png").stat().st_size > 10_000
    labels = {}
    real = plots._save

    def capture(fig, path, dpi=130):
        labels[Path(path).name] = [t.get_text() for t in fig.axes[0].get_yticklabels()]
        return real(fig, path, dpi)

    import unittest.mock as mock
    with mock.patch.object(plots, "_save", capture):
        plots.plot_return_heatmap(s, tmp_path / "h.png")
    assert labels["h.png"] == ["dmd (N=3)", "dmd bilinear (N=3)", "edmd-rbf (N=10)",
                               "edmd-rbf bilinear (N=10)"]
    assert ks._label({"dictionary": "edmd-rbf", "form": "bilinear", "n_lift": 10,
                      "controller": "mpc", "horizon": 5}) == "edmd-rbf(10) bilinear/mpc L=5"


def test_a_results_folder_has_one_writer(tmp_path):
    from koopctl.io import lock_folder

    first = lock_folder(tmp_path, SpecError, "sweep")
    with pytest.raises(SpecError, match="in use by another sweep"):
        lock_folder(tmp_path, SpecError, "sweep")
    first.close()
    lock_folder(tmp_path, SpecError, "sweep").close()  # released: the next writer may open it


def test_near_goal_start_is_checked_on_the_env_not_the_preset_class(tmp_path):
    from koopctl.envs import preset_class

    # the pendulum's near_goal start comes from its instance (set_env_state), not its class
    spec = SweepSpec(env_id="Pendulum-v1", dictionaries=["dmd"], starts=["near_goal", "hanging"])
    assert spec.starts == ("near_goal", "hanging")
    assert "near_goal" not in preset_class("Pendulum-v1").starts
    with pytest.raises(SpecError, match="unknown start 'neargoal'.*did you mean 'near_goal'"):
        SweepSpec(env_id="Pendulum-v1", dictionaries=["dmd"], starts=["neargoal"])
    pytest.importorskip("Box2D")
    lander = SweepSpec(env_id="LunarLanderContinuous-v3", dictionaries=["dmd"], starts=["near_goal"])
    with pytest.raises(SpecError, match=r"starts \['near_goal'\] are not defined for LunarLander"):
        run_sweep(lander, out=tmp_path)
