"""Parameter sweeps of Koopman model × controller: the grid, the runners (joblib, Dask), the CSV.

A :class:`SweepSpec` names the grid: dictionaries (``dmd``, ``edmd-poly``, ``edmd-rbf``,
``dkrc``), model forms (``linear``, ``bilinear``: :data:`koopctl.FORM_REGISTRY`), controllers (``lqr``, ``mpc``, ``nmpc``, ``oracle``), horizons, lift sizes, scales of
the env's weights Q and R, start distributions, the number of episodes and the seeds.
:func:`run_sweep` expands it into :class:`Config` objects, runs each one as
:func:`koopctl.evaluate` on ``episodes`` seeds ``seed, seed + 1, ...`` and writes, into one
output folder:

``episodes.csv``   one row per configuration and episode
``summary.csv``    one row per configuration (mean and std of the return, success rate,
                   pooled median and 95th percentile of the per-step solve time, counts of
                   solver failures and bound violations, wall time)
``sweep.json``     package versions, the full spec, the fixed settings and the run history
``trajectories/``  one ``<config_id>.npz`` per configuration (states and inputs per episode)
``*.png``          the heat map of mean return, the phase portrait and the 3-D figure

**Any preset.** ``env_id`` is any id :func:`koopctl.make_env` builds without extra arguments
(a preset with default goal, Q and R: Pendulum-v1, LunarLanderContinuous-v3, or one registered
with :func:`koopctl.envs.register_preset`); ``starts`` are that preset's (``EnvPreset.starts``),
and ``dkrc_model`` is an explicit folder (no default: the shipped models live in the
repository, not in the installed package). The oracle is the pendulum's true model only.

**Which axes matter to whom.** LQR has no horizon and the oracle (an MPC on the true pendulum
model with the env's own cost) has no dictionary, no lift and no weight scales; those fields are left empty (NaN in pandas) and the
configurations that differ only in them collapse into one. The lift size ``n_lift`` is resolved
to the size that is actually used, which is what the CSV reports:

- ``dmd``: the state itself, n_lift = n (the preset's state width); the requested sizes are
  ignored.
- ``edmd-rbf``: the state plus ``n_lift − n`` thin-plate RBFs, centres drawn with
  ``random_state=seed``. Needs n_lift > n.
- ``edmd-poly``: the state plus all monomials of degree 2..d; the degree d ≥ 2 is the one whose
  lift size C(n + d, d) − 1 is closest to the request (ties go to the lower degree). For the
  pendulum the sizes are 9, 19, 34, 55, 83, ... (d = 2, 3, 4, 5, 6), so a request of 24 gives
  d = 3 and n_lift = 19; two requests that give the same degree collapse.
- ``dkrc``: the size of the saved model in ``dkrc_model`` (required), unless ``train_dkrc`` is set, in which case a DKRC lift of each requested size is trained on
  the sweep's data.

DMD and EDMD are fitted on ``data_episodes`` × ``data_steps`` transitions collected by
:func:`koopctl.collect` with the configuration's seed. Models are built once per
(dictionary, form, n_lift, seed) and cached in each worker process.

**Model forms.** Every dictionary is fitted in every form of ``forms``: DMD and EDMD as
``KoopmanModel(lift, form=form)``, a trained DKRC as ``DKRC(form=form)`` (the lift is trained
for the form). A loaded DKRC: the linear rows use ``dkrc_model`` as saved; the bilinear rows
load ``dkrc_bilinear_model`` when it is given, and otherwise refit the lift of ``dkrc_model``
(its u0 kept) in bilinear form on the sweep's training data,
``KoopmanModel(model.dictionary, u0=model.u0_, form="bilinear").fit(data, goal)`` (the lift
was trained for the linear form; a lift trained for the bilinear one may do better). With
``goal_width`` every model, in either form, is fitted goal-weighted. The oracle has no form
(the column is empty). The controllers take either form (``LinearMPC`` solves one
time-varying QP per sample on a bilinear model).

**Resume guarantee.** The two CSV files are append-only. When a configuration finishes, the
driver (the only writer) appends its trajectories file (written to a temporary name and renamed,
so it is whole or absent), then its episode rows to ``episodes.csv`` and flushes and fsyncs,
then its single summary row to ``summary.csv`` and flushes and fsyncs; only then is the
configuration reported finished. The summary row is the commit record: a configuration is
finished if and only if its row is in ``summary.csv``. On resume the driver (1) drops a torn last
line (a file that does not end in a newline is cut back to its last newline, and a last line
with the wrong number of fields is dropped), (2) drops episode rows of configurations with no
summary row (a kill between the two appends), rewriting ``episodes.csv`` through a temporary file
and an atomic rename, and (3) skips every configuration with a summary row. A kill at any moment
therefore loses at most the configurations that were running, each of which then runs again
exactly once. A lock file (``fcntl.flock``, released by the OS when the process dies) keeps two
drivers out of one folder, and a resume with different fixed settings (environment, episode
length, training data, DKRC model, solver options) is refused, naming the setting.

**Folders written before the form axis** (``sweep.json`` format 1, no ``form`` column)
resume: a linear configuration's id does not depend on the form (it enters the hash only when
it is not "linear"), so on open both CSVs get the column, "linear" in every Koopman row (empty
for the oracle), each rewritten through a temporary file and an atomic rename; the finished
configurations are skipped as before, and only the new (bilinear) ones run. A folder of a
format newer than this koopctl's is refused.

Layout: :mod:`.common` (names, CSV columns, :class:`SpecError`), :mod:`.registry` (the
controllers and lifts a spec may name: :func:`register_controller`,
:func:`register_dictionary`), :mod:`.spec` (:class:`SweepSpec`), :mod:`.grid` (:class:`Config`,
:func:`expand_grid`), :mod:`.factories` (models and controllers of a configuration, the
built-in registrations, the per-process cache), :mod:`.runner` (:func:`run_config`,
:func:`run_sweep`, joblib and Dask), :mod:`.store` (the output folder), :mod:`.figures`
(:func:`load_results`, :func:`make_figures`).
"""
from .common import (  # noqa: F401
    DICTIONARIES,
    CONTROLLERS,
    STARTS,
    _BACKENDS,
    _FORMAT,
    _OLD_FORM,
    CONFIG_COLUMNS,
    EPISODE_COLUMNS,
    SUMMARY_COLUMNS,
    SpecError,
    _suggest,
)
from .registry import (  # noqa: F401
    SweepController,
    SweepDictionary,
    SWEEP_CONTROLLERS,
    SWEEP_DICTIONARIES,
    _register,
    register_controller,
    register_dictionary,
    _controller_entry,
    _dictionary_names,
)
from .spec import (  # noqa: F401
    _LIST_FIELDS,
    _SETTING_FIELDS,
    _OPTIONAL_SETTINGS,
    SweepSpec,
    _int,
    _scale,
)
from .grid import (  # noqa: F401
    Config,
    _dkrc_folder,
    _dkrc_size,
    expand_grid,
)
from .factories import (  # noqa: F401
    _n_poly,
    poly_degree_for,
    build_model,
    make_controller,
    _identity,
    _polynomial,
    _rbf,
    _lqr,
    _linear_mpc,
    _nonlinear_mpc,
    _oracle,
    _CACHE,
    _CACHE_LOCK,
    _cached,
    _default_model_factory,
    _default_controller_factory,
    _factory_key,
    _settings_key,
)
from .store import (  # noqa: F401
    _fmt,
    _csv_lines,
    _atomic_write,
    _fsync_dir,
    _old_columns,
    _repair_csv,
    _Store,
    _check_meta,
    _write_meta,
)
from .figures import (  # noqa: F401
    _missing,
    _label,
    load_results,
    load_trajectories,
    make_figures,
)
from .runner import (  # noqa: F401
    run_config,
    summarize_episodes,
    _run_task,
    _iter_local,
    _iter_dask,
    run_sweep,
)

__all__ = [
    "SweepSpec", "Config", "SpecError", "run_sweep", "expand_grid", "run_config",
    "build_model", "make_controller", "summarize_episodes", "load_results",
    "load_trajectories", "make_figures",
    "DICTIONARIES", "CONTROLLERS", "STARTS", "EPISODE_COLUMNS", "SUMMARY_COLUMNS",
    "poly_degree_for", "SweepController", "SWEEP_CONTROLLERS", "register_controller",
    "SweepDictionary", "SWEEP_DICTIONARIES", "register_dictionary",
]
