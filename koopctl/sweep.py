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
"""
from __future__ import annotations

import csv
import dataclasses
import difflib
import hashlib
import io
import json
import math
import os
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Iterable, Iterator, Optional, Sequence

import numpy as np

from ._validation import KoopctlError

__all__ = [
    "SweepSpec", "Config", "SpecError", "run_sweep", "expand_grid", "run_config",
    "build_model", "make_controller", "summarize_episodes", "load_results",
    "load_trajectories", "make_figures",
    "DICTIONARIES", "CONTROLLERS", "STARTS", "EPISODE_COLUMNS", "SUMMARY_COLUMNS",
    "poly_degree_for", "SweepController", "SWEEP_CONTROLLERS", "register_controller",
    "SweepDictionary", "SWEEP_DICTIONARIES", "register_dictionary",
]

#: The built-in dictionary and controller names (the registries below may hold more).
DICTIONARIES = ("dmd", "edmd-poly", "edmd-rbf", "dkrc")
CONTROLLERS = ("lqr", "mpc", "nmpc", "oracle")
#: The pendulum preset's starts (kept for reference; a spec is checked against its env's starts).
STARTS = ("reset", "hanging", "near_upright")
_BACKENDS = ("local", "dask")
#: sweep.json's format: 2 added the ``form`` column (a folder of format 1 is migrated on resume).
_FORMAT = 2
#: The model form of configurations written before the ``form`` axis existed.
_OLD_FORM = "linear"

CONFIG_COLUMNS = ["config_id", "dictionary", "form", "controller", "horizon", "n_lift",
                  "q_scale", "r_scale", "start", "episodes", "seed"]
#: Columns of ``episodes.csv`` before the ``final_<state>`` columns of the environment.
EPISODE_COLUMNS = CONFIG_COLUMNS + [
    "episode", "episode_seed", "return", "success", "steps_to_success", "steps", "terminated",
    "truncated", "bound_violations", "max_violation", "solver_failures", "failure_statuses",
    "mean_iterations", "median_solve_ms", "max_solve_ms",
]
#: Columns of ``summary.csv``.
SUMMARY_COLUMNS = CONFIG_COLUMNS + [
    "mean_return", "std_return", "min_return", "max_return", "success_rate",
    "median_steps_to_success", "median_solve_ms", "p95_solve_ms", "max_solve_ms",
    "solver_failures", "bound_violations", "steps", "model_s", "build_s", "wall_s", "status",
]


class SpecError(KoopctlError, ValueError):
    """A sweep spec (or spec file, or output folder) that cannot be run; raised before any work."""


# ---------------------------------------------------------------------------------- registries
@dataclass(frozen=True)
class SweepController:
    """How a sweep builds a controller (an entry of :data:`SWEEP_CONTROLLERS`).

    Attributes
    ----------
    build : callable
        ``build(model, env, horizon, Q, R, bounds, options) -> controller`` with Q, R the
        preset's weights scaled by the configuration's ``q_scale``, ``r_scale``, ``bounds`` the
        preset's input bounds and ``options`` the sweep's controller settings
        (``{"mpc_solver": ..., "nmpc_mode": ...}``); ``model`` is None when ``model`` is False,
        ``horizon`` None when ``horizon`` is False.
    horizon : bool
        The controller takes a horizon (the grid's ``horizons`` axis applies to it).
    model : bool
        The controller needs a Koopman model (the ``dictionaries``, ``forms``, ``n_lifts``,
        ``q_scales`` and ``r_scales`` axes apply); False for a true-model reference.
    """

    build: Callable[..., Any]
    horizon: bool = True
    model: bool = True


@dataclass(frozen=True)
class SweepDictionary:
    """How a sweep builds a lift (an entry of :data:`SWEEP_DICTIONARIES`).

    Attributes
    ----------
    build : callable
        ``build(n_lift, n_state, seed) -> Dictionary``: the lift of a configuration (fitted by
        the sweep as ``KoopmanModel(lift, goal_width=..., form=...)``).
    size : callable
        ``size(n_lift, n_state) -> int``: the lift width N that configuration has (the grid's
        ``n_lift`` column; configurations of equal size collapse).
    """

    build: Callable[..., Any]
    size: Callable[[Optional[int], int], int]


#: Sweep controllers by name: the built-ins ``lqr``, ``mpc``, ``nmpc``, ``oracle`` and any
#: :func:`register_controller` added. A spec's ``controllers`` are names of this table.
SWEEP_CONTROLLERS: dict[str, SweepController] = {}
#: Sweep lifts by name: ``dmd``, ``edmd-poly``, ``edmd-rbf`` and any :func:`register_dictionary`
#: added (``dkrc``, a trained network rather than a fixed lift, is built by :func:`build_model`).
SWEEP_DICTIONARIES: dict[str, SweepDictionary] = {}


def _register(table: dict[str, Any], kind: str, name: Any, entry: Any) -> None:
    if not isinstance(name, str) or not name.strip() or name != name.strip():
        raise ValueError(f"a sweep {kind} name must be a non-empty string without surrounding "
                         f"spaces, got {name!r}")
    if name in table or (kind == "dictionary" and name == "dkrc"):
        raise ValueError(f"a sweep {kind} named {name!r} is already registered; choose another name")
    table[name] = entry


def register_controller(name: str, build: Callable[..., Any], *, horizon: bool = True,
                        model: bool = True) -> None:
    """Add a controller to the sweep (and so to every spec) under ``name``; see :class:`SweepController`.

    Raises
    ------
    ValueError
        The name is taken (names are never overwritten) or not a clean string.
    TypeError
        ``build`` is not callable.
    """
    if not callable(build):
        raise TypeError(f"build must be callable, got {type(build).__name__}")
    _register(SWEEP_CONTROLLERS, "controller", name, SweepController(build, bool(horizon), bool(model)))


def register_dictionary(name: str, build: Callable[..., Any],
                        size: Callable[[Optional[int], int], int]) -> None:
    """Add a lift to the sweep under ``name``; see :class:`SweepDictionary`.

    Raises
    ------
    ValueError
        The name is taken (``dkrc`` included) or not a clean string.
    TypeError
        ``build`` or ``size`` is not callable.
    """
    if not callable(build) or not callable(size):
        raise TypeError("build and size must be callable")
    _register(SWEEP_DICTIONARIES, "dictionary", name, SweepDictionary(build, size))


def _controller_entry(name: str) -> SweepController:
    if name not in SWEEP_CONTROLLERS:
        raise SpecError(f"unknown controller {name!r}{_suggest(name, SWEEP_CONTROLLERS)}")
    return SWEEP_CONTROLLERS[name]


def _dictionary_names() -> tuple:
    return tuple(SWEEP_DICTIONARIES) + ("dkrc",)


# ---------------------------------------------------------------------------------- the spec
_LIST_FIELDS = ("dictionaries", "forms", "controllers", "horizons", "n_lifts", "q_scales",
                "r_scales", "starts", "seeds")
#: Fields that must match when a sweep resumes into an existing folder (everything but the grid).
_SETTING_FIELDS = ("env_id", "steps", "data_episodes", "data_steps", "dkrc_model", "train_dkrc",
                   "dkrc_epochs", "mpc_solver", "nmpc_mode", "goal_width", "dkrc_bilinear_model")
#: Settings left out of :meth:`SweepSpec.settings` while unset, so sweeps written before they
#: existed resume.
_OPTIONAL_SETTINGS = ("goal_width", "dkrc_bilinear_model")


def _suggest(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""


@dataclass(frozen=True)
class SweepSpec:
    """The grid of a sweep and the settings it runs with.

    Build one directly, with :meth:`from_dict` or with :meth:`from_file` (JSON or YAML); every
    check runs in the constructor and raises :class:`SpecError` naming the field and the value.
    List fields accept a single value too.

    Parameters
    ----------
    dictionaries : sequence of {"dmd", "edmd-poly", "edmd-rbf", "dkrc"}
    forms : sequence of str
        Model forms, names of :data:`koopctl.FORM_REGISTRY` (``"linear"``: z⁺ = A z + B v,
        ``"bilinear"``: z⁺ = A z + B v + Σᵢ vᵢ Hᵢ z); every dictionary is fitted in each form
        (see the module notes for DKRC). Default: linear only.
    controllers : sequence of {"lqr", "mpc", "nmpc", "oracle"}
    horizons : sequence of int >= 1
        MPC horizons L (steps); not used by LQR.
    n_lifts : sequence of int
        Requested lift sizes (see the module notes for how each dictionary resolves them).
    q_scales, r_scales : sequence of float > 0
        The controllers use ``q_scale * env.Q`` and ``r_scale * env.R``.
    starts : sequence of str
        Start distributions of :meth:`koopctl.EnvPreset.reset`, among the preset's ``starts``
        (the pendulum's: "reset", "hanging", "near_upright"; every preset has "reset").
    episodes : int >= 1
        Episodes per configuration, with reset seeds ``seed, seed + 1, ...``.
    seeds : sequence of int >= 0
        Master seeds: the seed of the training data, the RBF centres and the first episode.
    env_id : str
        The gymnasium environment; a preset with default goal, Q and R (see the module notes).
    steps : int, optional
        Episode length; the environment's time limit by default.
    data_episodes, data_steps : int
        Training data for DMD and EDMD (and DKRC when trained): :func:`koopctl.collect` with
        these sizes and the configuration's seed. The defaults, 100 × 200 with seed 0, are the
        collection the shipped DKRC model was trained from (it used a 70 % split of it; DMD and
        EDMD are fitted on all of it).
    dkrc_model : str, optional
        Folder of the saved DKRC model; required when ``dictionaries`` has "dkrc" and
        ``train_dkrc`` is not set (e.g. ``models/pendulum_dkrc`` of the repository), unless
        the only form is bilinear and ``dkrc_bilinear_model`` is given.
    dkrc_bilinear_model : str, optional
        Folder of a saved *bilinear* DKRC model, used for the "dkrc" rows of form "bilinear".
        Without it those rows refit the lift of ``dkrc_model`` (its u0 kept) in bilinear form
        on the sweep's training data.
    train_dkrc : bool
        Train a DKRC lift of each requested size instead of loading ``dkrc_model``.
    dkrc_epochs : int, optional
        Training epochs when ``train_dkrc`` (DKRC's default otherwise).
    mpc_solver : str, optional
        ``solver=`` of :class:`koopctl.LinearMPC` (its default otherwise).
    nmpc_mode : str, optional
        ``mode=`` of :class:`koopctl.NonlinearMPC` (its default otherwise).
    goal_width : float, optional
        Fit every model's A and B by least squares weighted towards the goal
        (``KoopmanModel(goal_width=...)``; a loaded or trained DKRC lift is refitted that way on
        the sweep's training data, its u0 kept). None (default): the plain fit.
    """

    dictionaries: tuple[str, ...] = ("dmd", "edmd-rbf", "dkrc")
    forms: tuple[str, ...] = ("linear",)
    controllers: tuple[str, ...] = ("lqr", "mpc")
    horizons: tuple[int, ...] = (20,)
    n_lifts: tuple[int, ...] = (24,)
    q_scales: tuple[float, ...] = (1.0,)
    r_scales: tuple[float, ...] = (1.0,)
    starts: tuple[str, ...] = ("hanging",)
    episodes: int = 5
    seeds: tuple[int, ...] = (0,)
    env_id: str = "Pendulum-v1"
    steps: Optional[int] = None
    data_episodes: int = 100
    data_steps: int = 200
    dkrc_model: Optional[str] = None
    train_dkrc: bool = False
    dkrc_epochs: Optional[int] = None
    mpc_solver: Optional[str] = None
    nmpc_mode: Optional[str] = None
    goal_width: Optional[float] = None
    dkrc_bilinear_model: Optional[str] = None

    def __post_init__(self) -> None:
        set_ = lambda k, v: object.__setattr__(self, k, v)  # noqa: E731 (frozen dataclass)
        for name in _LIST_FIELDS:
            value = getattr(self, name)
            if isinstance(value, (str, int, float)) or value is None:
                value = (value,)
            try:
                value = tuple(value)
            except TypeError:
                raise SpecError(f"{name} must be a list, got {value!r}") from None
            if not value:
                raise SpecError(f"{name} is empty; give at least one value")
            set_(name, tuple(dict.fromkeys(value)))  # drop repeats, keep order
        if not isinstance(self.env_id, str) or not self.env_id:
            raise SpecError(f"env_id must be a gymnasium id string, got {self.env_id!r}")
        from .envs import preset_class
        from .forms import FORM_REGISTRY

        for name, allowed in (("dictionaries", _dictionary_names()), ("forms", tuple(FORM_REGISTRY)),
                              ("controllers", tuple(SWEEP_CONTROLLERS)),
                              ("starts", preset_class(self.env_id).starts)):
            for v in getattr(self, name):
                if v not in allowed:
                    where = (f" of {self.env_id}" if name == "starts" else
                             " (koopctl.FORM_REGISTRY)" if name == "forms" else "")
                    raise SpecError(
                        f"unknown {name[:-1] if name != 'dictionaries' else 'dictionary'} {v!r} "
                        f"in {name}{_suggest(v, allowed)} (expected one of {list(allowed)}{where})"
                    )
        set_("horizons", tuple(_int(v, "horizons", 1) for v in self.horizons))
        set_("n_lifts", tuple(_int(v, "n_lifts", 1) for v in self.n_lifts))
        set_("seeds", tuple(_int(v, "seeds", 0) for v in self.seeds))
        for name in ("q_scales", "r_scales"):
            set_(name, tuple(_scale(v, name) for v in getattr(self, name)))
        set_("episodes", _int(self.episodes, "episodes", 1))
        set_("data_episodes", _int(self.data_episodes, "data_episodes", 1))
        set_("data_steps", _int(self.data_steps, "data_steps", 1))
        if self.steps is not None:
            set_("steps", _int(self.steps, "steps", 1))
        if self.dkrc_epochs is not None:
            set_("dkrc_epochs", _int(self.dkrc_epochs, "dkrc_epochs", 1))
        if self.goal_width is not None:
            set_("goal_width", _scale(self.goal_width, "goal_width"))
        if not isinstance(self.train_dkrc, bool):
            raise SpecError(f"train_dkrc must be true or false, got {self.train_dkrc!r}")
        for name in ("mpc_solver", "nmpc_mode"):
            v = getattr(self, name)
            if v is not None and (not isinstance(v, str) or not v):
                raise SpecError(f"{name} must be a string, got {v!r}")
        for name in ("dkrc_model", "dkrc_bilinear_model"):
            if getattr(self, name) is not None:
                set_(name, str(getattr(self, name)))
        if "edmd-rbf" in self.dictionaries:
            small = [v for v in self.n_lifts if v < 2]
            if small:
                raise SpecError(
                    f"n_lifts {small} too small for edmd-rbf: the lift is the state (n) plus "
                    f"n_lift - n RBF centres, so n_lift must be >= n + 1 (>= 2)"
                )
        uses_dkrc_file = "dkrc" in self.dictionaries and not self.train_dkrc
        only_own_bilinear = (self.forms == ("bilinear",) and self.dkrc_bilinear_model is not None)
        if uses_dkrc_file and self.dkrc_bilinear_model is not None:
            path = Path(self.dkrc_bilinear_model)
            try:
                form = json.loads((path / "model.json").read_text()).get("form", "linear")
            except (OSError, ValueError) as exc:
                raise SpecError(f"dkrc_bilinear_model={path} is not a saved model: {exc}") from None
            if form != "bilinear":
                raise SpecError(f"dkrc_bilinear_model={path} holds a {form!r} model, not a "
                                f"bilinear one")
        if uses_dkrc_file and not only_own_bilinear:
            if self.dkrc_model is None:
                raise SpecError(
                    "dictionary 'dkrc' needs dkrc_model=FOLDER, a saved DKRC model for "
                    f"{self.env_id} (e.g. models/pendulum_dkrc of the repository), or set "
                    "train_dkrc, or leave 'dkrc' out of dictionaries"
                )
            path = self.dkrc_path
            if not (path / "model.json").is_file():
                raise SpecError(
                    f"dictionary 'dkrc' needs a saved model, but {path} has no model.json; give "
                    f"dkrc_model=FOLDER, set train_dkrc, or leave 'dkrc' out of dictionaries"
                )

    # ------------------------------------------------------------------ views
    @property
    def dkrc_path(self) -> Optional[Path]:
        """The DKRC model folder this spec uses (None if it names none)."""
        return None if self.dkrc_model is None else Path(self.dkrc_model)

    def settings(self) -> dict[str, Any]:
        """The fixed (non-grid) settings; a resume must use the same ones."""
        out = {k: getattr(self, k) for k in _SETTING_FIELDS}
        out["dkrc_model"] = None if self.dkrc_path is None else str(self.dkrc_path.resolve())
        if self.dkrc_bilinear_model is not None:
            out["dkrc_bilinear_model"] = str(Path(self.dkrc_bilinear_model).resolve())
        for k in _OPTIONAL_SETTINGS:  # absent while unset, so sweeps written before them resume
            if out[k] is None:
                del out[k]
        return out

    def dkrc_fingerprint(self, which: str = "dkrc_model") -> Optional[str]:
        """SHA-1 of a DKRC model's files when the grid loads it (else None).

        ``which``: ``"dkrc_model"`` or ``"dkrc_bilinear_model"``.
        """
        folder = getattr(self, which)
        if "dkrc" not in self.dictionaries or self.train_dkrc or folder is None:
            return None
        h = hashlib.sha1()
        for name in ("model.json", "arrays.npz"):
            path = Path(folder) / name
            if path.is_file():
                h.update(path.read_bytes())
        return h.hexdigest()[:16]

    def to_dict(self) -> dict[str, Any]:
        """Every field, JSON-serialisable (lists for the grid axes)."""
        return {f.name: (list(v) if isinstance(v := getattr(self, f.name), tuple) else v)
                for f in dataclasses.fields(self)}

    def replace(self, **changes: Any) -> "SweepSpec":
        """A copy with some fields changed (validated again)."""
        return self.from_dict({**self.to_dict(), **changes})

    @classmethod
    def from_dict(cls, d: dict[str, Any], where: str = "spec") -> "SweepSpec":
        """Build a spec from a dict, rejecting keys that are not fields (with a suggestion)."""
        if not isinstance(d, dict):
            raise SpecError(f"{where} must be a mapping of field names to values, got "
                            f"{type(d).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        for key in d:
            if key not in known:
                raise SpecError(f"unknown key {key!r} in {where}{_suggest(key, known)} "
                                f"(known keys: {', '.join(known)})")
        return cls(**d)

    @classmethod
    def from_file(cls, path: str | os.PathLike) -> "SweepSpec":
        """Read a spec from a JSON (``.json``) or YAML (``.yaml``, ``.yml``) file.

        Fields the file does not mention take their defaults.

        Raises
        ------
        SpecError
            The file cannot be read or parsed, is not a mapping, has an unknown key or a bad
            value; the message names the file and the problem.
        """
        return cls.from_dict(cls.read_file(path), where=f"spec file {path}")

    @classmethod
    def read_file(cls, path: str | os.PathLike) -> dict[str, Any]:
        """The mapping in a spec file, with its keys checked (values are checked by the spec).

        Raises
        ------
        SpecError
            As :meth:`from_file`, for everything but the values.
        """
        path = Path(path)
        try:
            text = path.read_text()
        except (OSError, UnicodeDecodeError) as exc:
            raise SpecError(f"cannot read spec file {path}: {exc}") from None
        suffix = path.suffix.lower()
        try:
            if suffix == ".json":
                d = json.loads(text)
            elif suffix in (".yaml", ".yml"):
                import yaml

                d = yaml.safe_load(text)
            else:
                raise SpecError(f"spec file {path} must end in .json, .yaml or .yml")
        except SpecError:
            raise
        except Exception as exc:  # json.JSONDecodeError, yaml.YAMLError
            raise SpecError(f"cannot parse spec file {path}: {exc}") from None
        d = {} if d is None else d
        where = f"spec file {path}"
        if not isinstance(d, dict):
            raise SpecError(f"{where} must be a mapping of field names to values, got "
                            f"{type(d).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        for key in d:
            if key not in known:
                raise SpecError(f"unknown key {key!r} in {where}{_suggest(key, known)} "
                                f"(known keys: {', '.join(known)})")
        return d


def _int(v: Any, name: str, minimum: int) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)):
        if isinstance(v, float) and v.is_integer():
            v = int(v)
        else:
            raise SpecError(f"{name} must be integers, got {v!r}")
    if v < minimum:
        what = "positive" if minimum == 1 else f">= {minimum}"
        raise SpecError(f"{name} must be {what}, got {v}")
    return int(v)


def _scale(v: Any, name: str) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float, np.number)):
        raise SpecError(f"{name} must be numbers, got {v!r}")
    v = float(v)
    if not math.isfinite(v) or v <= 0:
        raise SpecError(f"{name} must be finite and > 0, got {v}")
    return v


# ---------------------------------------------------------------------------------- the grid
@dataclass(frozen=True)
class Config:
    """One configuration of a sweep (one row of ``summary.csv``).

    ``dictionary``, ``form``, ``n_lift``, ``q_scale`` and ``r_scale`` are None for the oracle
    (which uses the true model and the env's own cost), ``horizon`` is None for LQR; ``n_lift``
    is the lift size actually used; ``form`` is the model form (a name of
    :data:`koopctl.FORM_REGISTRY`).
    """

    dictionary: Optional[str]
    controller: str
    horizon: Optional[int]
    n_lift: Optional[int]
    q_scale: Optional[float]
    r_scale: Optional[float]
    start: str
    episodes: int
    seed: int
    form: Optional[str] = "linear"

    @property
    def config_id(self) -> str:
        """A stable 12-hex-digit hash of the fields.

        ``form`` enters the hash only when it is not "linear" (or None, the oracle's), so a
        linear configuration keeps the id it had before the form axis existed and a sweep
        folder written then resumes without running it again.
        """
        fields = dataclasses.asdict(self)
        if fields["form"] in (None, _OLD_FORM):
            del fields["form"]
        blob = json.dumps(fields, sort_keys=True)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]

    @property
    def model_key(self) -> Optional[tuple]:
        """(dictionary, form, n_lift, seed): the model this configuration needs (None for the
        oracle)."""
        return None if self.dictionary is None else (self.dictionary, self.form, self.n_lift,
                                                     self.seed)

    def label(self) -> str:
        d = self.dictionary or "true"
        f = "" if self.form in (None, _OLD_FORM) else f" {self.form}"
        h = "" if self.horizon is None else f" L={self.horizon}"
        return f"{d}{f}/{self.controller}{h}"


def _n_poly(n: int, d: int) -> int:
    return math.comb(n + d, d) - 1


def poly_degree_for(n_lift: int, n_state: int) -> int:
    """The polynomial degree d >= 2 whose lift size C(n + d, d) − 1 is closest to ``n_lift``."""
    best, d = 2, 2
    while _n_poly(n_state, d) < n_lift:
        d += 1
        if abs(_n_poly(n_state, d) - n_lift) < abs(_n_poly(n_state, best) - n_lift):
            best = d
    return best


def _dkrc_folder(spec: SweepSpec, form: str) -> Optional[str]:
    """The saved DKRC model a loaded-DKRC configuration of ``form`` uses (before any refit)."""
    if form == "bilinear" and spec.dkrc_bilinear_model is not None:
        return spec.dkrc_bilinear_model
    return spec.dkrc_model


def _dkrc_size(spec: SweepSpec, form: str) -> int:
    with open(Path(_dkrc_folder(spec, form)) / "model.json") as f:
        return int(json.load(f)["n_lift"])


def expand_grid(spec: SweepSpec, n_state: int) -> list[Config]:
    """All distinct configurations of ``spec``, irrelevant axes collapsed, in a stable order.

    The order groups configurations that share a model (seed, dictionary, form, n_lift), so a
    worker's cache is used well. ``n_state`` is the environment's state width n (``env.n_state``).

    Raises
    ------
    SpecError
        An edmd-rbf lift size that is not larger than n.
    """
    n_state = _int(n_state, "n_state", 1)
    if "edmd-rbf" in spec.dictionaries:
        small = [v for v in spec.n_lifts if v <= n_state]
        if small:
            raise SpecError(
                f"n_lifts {small} too small for edmd-rbf: the lift is the state (n = {n_state} "
                f"for {spec.env_id}) plus n_lift - {n_state} RBF centres, so n_lift must be "
                f">= {n_state + 1}"
            )
    loaded = "dkrc" in spec.dictionaries and not spec.train_dkrc
    dkrc_n = {f: _dkrc_size(spec, f) for f in spec.forms} if loaded else {}
    out = []
    for seed in spec.seeds:
        for dictionary, form, n_lift in ((d, f, n) for d in spec.dictionaries
                                         for f in spec.forms for n in spec.n_lifts):
            if dictionary in SWEEP_DICTIONARIES:
                n = SWEEP_DICTIONARIES[dictionary].size(n_lift, n_state)
            else:  # dkrc
                n = n_lift if spec.train_dkrc else dkrc_n[form]
            for controller in spec.controllers:
                entry = _controller_entry(controller)
                if not entry.model:
                    continue
                for horizon in spec.horizons:
                    for q in spec.q_scales:
                        for r in spec.r_scales:
                            for start in spec.starts:
                                out.append(Config(dictionary, controller,
                                                  horizon if entry.horizon else None,
                                                  n, q, r, start, spec.episodes, seed, form))
        for controller in spec.controllers:
            if _controller_entry(controller).model:
                continue
            for horizon in spec.horizons:
                for start in spec.starts:
                    # the oracle's cost is the env's own: no dictionary, lift, or weight scales
                    out.append(Config(None, controller, horizon, None, None, None, start,
                                      spec.episodes, seed, None))
    return list(dict.fromkeys(out))


# ---------------------------------------------------------------------------------- building
def build_model(dictionary: str, n_lift: Optional[int], data, goal, seed: int = 0,
                dkrc_model: Optional[str | os.PathLike] = None, train_dkrc: bool = False,
                dkrc_epochs: Optional[int] = None, goal_width: Optional[float] = None,
                form: str = "linear",
                dkrc_bilinear_model: Optional[str | os.PathLike] = None):
    """Fit (or load) one Koopman model of a sweep.

    Parameters
    ----------
    dictionary : {"dmd", "edmd-poly", "edmd-rbf", "dkrc"}
    n_lift : int or None
        The resolved lift size (see the module notes); ignored by ``dmd`` and a loaded DKRC.
    data : Dataset or None
        Training data (unused, may be None, for a loaded DKRC model used as saved).
    goal : array_like, (n,)
    seed : int
        ``random_state`` of the RBF centres and of DKRC training.
    dkrc_model : path, optional
        DKRC folder to load; required for ``"dkrc"`` unless ``train_dkrc`` (or ``form`` is
        "bilinear" and ``dkrc_bilinear_model`` is given).
    goal_width : float, optional
        Goal-weighted A, B (see :class:`SweepSpec`); a DKRC lift is refitted on ``data``.
    form : str
        The model form (a name of :data:`koopctl.FORM_REGISTRY`): DMD and EDMD are fitted as
        ``KoopmanModel(lift, form=form)``, a trained DKRC as ``DKRC(form=form)``. A loaded DKRC
        model is used as saved when its form is ``form``; otherwise its lift (and u0) is
        refitted in ``form`` on ``data``: ``KoopmanModel(model.dictionary, u0=model.u0_,
        form=form).fit(data, goal)``.
    dkrc_bilinear_model : path, optional
        A saved bilinear DKRC model, loaded instead of ``dkrc_model`` when ``form="bilinear"``.

    Returns
    -------
    KoopmanModel
    """
    from .io import load
    from .model import KoopmanModel

    def refit(model, fit_data):  # a DKRC lift and its u0 kept; A, B (H) in `form`, goal-weighted
        if goal_width is None and model.form == form:
            return model
        if fit_data is None:
            why = ("goal_width refits" if goal_width is not None else
                   f"a {model.form} DKRC model used in form {form!r} is refitted, which refits")
            raise ValueError(f"{why} the DKRC model and needs training data")
        return KoopmanModel(model.dictionary, u0=model.u0_, goal_width=goal_width,
                            form=form).fit(fit_data, goal)

    if dictionary == "dkrc" and not train_dkrc:
        folder = dkrc_bilinear_model if (form == "bilinear" and dkrc_bilinear_model is not None) \
            else dkrc_model
        if folder is None:
            raise ValueError("dictionary 'dkrc' without train_dkrc needs dkrc_model=FOLDER")
        return refit(load(folder), data)
    if data is None:
        raise ValueError(f"dictionary {dictionary!r} needs training data")
    n = data.n_state
    if dictionary in SWEEP_DICTIONARIES:
        lift = SWEEP_DICTIONARIES[dictionary].build(n_lift, n, seed)
    elif dictionary == "dkrc":
        from .dkrc import DKRC

        train, val = data.split((0.8, 0.2), seed=seed)
        kw: dict[str, Any] = {"random_state": seed, "form": form}
        if n_lift is not None:
            kw["n_lift"] = n_lift
        if dkrc_epochs is not None:
            kw["epochs"] = dkrc_epochs
        return refit(DKRC(**kw).fit(train, val, goal=goal), train)
    else:
        raise SpecError(f"unknown dictionary {dictionary!r}{_suggest(dictionary, _dictionary_names())}")
    return KoopmanModel(lift, goal_width=goal_width, form=form).fit(data, goal=goal)


def make_controller(controller: str, model, env, horizon: Optional[int] = None,
                    q_scale: float = 1.0, r_scale: float = 1.0, mpc_solver: Optional[str] = None,
                    nmpc_mode: Optional[str] = None):
    """Build a controller of :mod:`koopctl.controllers` with weights ``q_scale·Q``, ``r_scale·R``.

    ``controller`` is a name of :data:`SWEEP_CONTROLLERS` (built in: :data:`CONTROLLERS`);
    ``model`` is ignored by the oracle, ``horizon`` by LQR.
    """
    entry = _controller_entry(controller)
    Q = (q_scale or 1.0) * np.asarray(env.Q, dtype=float)
    R = (r_scale or 1.0) * np.asarray(env.R, dtype=float)
    if entry.horizon and horizon is None:
        raise ValueError(f"controller {controller!r} needs a horizon")
    return entry.build(model if entry.model else None, env, horizon if entry.horizon else None,
                       Q, R, env.action_bounds, {"mpc_solver": mpc_solver, "nmpc_mode": nmpc_mode})


# the built-in lifts and controllers (the libraries are imported when one is built)
def _identity(n_lift: Optional[int], n_state: int, seed: int) -> Any:
    from .dictionaries import Identity

    return Identity()


def _polynomial(n_lift: Optional[int], n_state: int, seed: int) -> Any:
    from .dictionaries import Polynomial

    return Polynomial(poly_degree_for(n_lift, n_state))


def _rbf(n_lift: Optional[int], n_state: int, seed: int) -> Any:
    from .dictionaries import RBF

    if n_lift is None or n_lift <= n_state:
        raise ValueError(f"edmd-rbf needs n_lift > {n_state}, got {n_lift}")
    return RBF(n_centers=n_lift - n_state, random_state=seed)


def _lqr(model, env, horizon, Q, R, bounds, options):
    from .controllers import LQR

    return LQR(model, Q, R, bounds)


def _linear_mpc(model, env, horizon, Q, R, bounds, options):
    from .controllers import LinearMPC

    kw = {} if options.get("mpc_solver") is None else {"solver": options["mpc_solver"]}
    return LinearMPC(model, horizon, Q, R, bounds, **kw)


def _nonlinear_mpc(model, env, horizon, Q, R, bounds, options):
    from .controllers import NonlinearMPC

    kw = {} if options.get("nmpc_mode") is None else {"mode": options["nmpc_mode"]}
    return NonlinearMPC(model, horizon, Q, R, bounds, **kw)


def _oracle(model, env, horizon, Q, R, bounds, options):
    from .controllers import OracleMPC

    return OracleMPC(env, horizon=horizon)  # the env's exact cost: Q and R do not apply


register_dictionary("dmd", _identity, lambda n_lift, n_state: n_state)
register_dictionary("edmd-poly", _polynomial,
                    lambda n_lift, n_state: _n_poly(n_state, poly_degree_for(n_lift, n_state)))
register_dictionary("edmd-rbf", _rbf, lambda n_lift, n_state: n_lift)
register_controller("lqr", _lqr, horizon=False)
register_controller("mpc", _linear_mpc)
register_controller("nmpc", _nonlinear_mpc)
register_controller("oracle", _oracle, model=False)


#: Per-process caches (each joblib or Dask worker has its own): models and training data.
_CACHE: dict[tuple, Any] = {}
_CACHE_LOCK = threading.RLock()  # re-entrant: a model build fetches cached data


def _cached(key: tuple, build: Callable[[], Any]) -> tuple[Any, float]:
    """The cached value for ``key`` (built once per process) and the seconds spent building it."""
    with _CACHE_LOCK:
        if key in _CACHE:
            return _CACHE[key], 0.0
        t0 = time.perf_counter()
        value = build()
        _CACHE[key] = value
        return value, time.perf_counter() - t0


def _default_model_factory(config: Config, settings: dict[str, Any], env):
    """(config, settings, env) -> model: data collected once per seed, model fitted once per key."""
    from .envs import collect

    data = None
    goal_width = settings.get("goal_width")
    bilinear_model = settings.get("dkrc_bilinear_model")
    as_saved = (config.form == "linear" or (config.form == "bilinear" and bilinear_model))
    if not (config.dictionary == "dkrc" and not settings["train_dkrc"] and goal_width is None
            and as_saved):
        data, _ = _cached(("data", _settings_key(settings), config.seed), lambda: collect(
            env, episodes=settings["data_episodes"], steps=settings["data_steps"], seed=config.seed))
    return build_model(config.dictionary, config.n_lift, data, env.goal, seed=config.seed,
                       dkrc_model=settings["dkrc_model"], train_dkrc=settings["train_dkrc"],
                       dkrc_epochs=settings["dkrc_epochs"], goal_width=goal_width,
                       form=config.form, dkrc_bilinear_model=bilinear_model)


def _default_controller_factory(config: Config, model, env, settings: dict[str, Any]):
    return make_controller(config.controller, model, env, config.horizon, config.q_scale,
                           config.r_scale, settings["mpc_solver"], settings["nmpc_mode"])


def _factory_key(f: Callable) -> str:
    qual = getattr(f, "__qualname__", None)
    return f"{getattr(f, '__module__', '')}.{qual}" if qual else repr(f)


def _settings_key(settings: dict[str, Any]) -> str:
    return json.dumps(settings, sort_keys=True, default=str)


# ---------------------------------------------------------------------------------- one run
def run_config(config: Config, settings: dict[str, Any],
               model_factory: Optional[Callable] = None,
               controller_factory: Optional[Callable] = None,
               progress: bool = False) -> dict[str, Any]:
    """Run one configuration: build (or reuse) its model, build its controller, run the episodes.

    Parameters
    ----------
    config : Config
    settings : dict
        :meth:`SweepSpec.settings`.
    model_factory : callable, optional
        ``(config, settings, env) -> model``; default: :func:`build_model` on data from
        :func:`koopctl.collect`. Its result is cached per (dictionary, form, n_lift, seed).
    controller_factory : callable, optional
        ``(config, model, env, settings) -> controller``; default :func:`make_controller`.
    progress : bool
        A tqdm bar over the episodes.

    Returns
    -------
    dict
        ``config_id``, ``summary`` (dict, one summary row), ``episodes`` (list of dicts) and
        ``trajectories`` (``states`` and ``inputs``: lists of arrays, one per episode).
    """
    from tqdm.auto import tqdm

    from .envs import evaluate, make_env

    t_start = time.perf_counter()
    env = make_env(settings["env_id"])
    try:
        model, model_s = None, 0.0
        if config.model_key is not None:
            mf = model_factory or _default_model_factory
            model, model_s = _cached(
                ("model", _settings_key(settings), _factory_key(mf), *config.model_key),
                lambda: mf(config, settings, env))
        t0 = time.perf_counter()
        ctrl = (controller_factory or _default_controller_factory)(config, model, env, settings)
        build_s = time.perf_counter() - t0
        frames, states, inputs, solve_ms = [], [], [], []
        seeds = range(config.seed, config.seed + config.episodes)
        for s in tqdm(seeds, desc=config.label(), leave=False, disable=not progress,
                      position=1, unit="ep"):
            df, traj = evaluate(env, ctrl, seeds=[s], start=config.start, steps=settings["steps"],
                                progress=False, return_trajectories=True)
            frames.append(df)
            states.append(traj[0]["states"])
            inputs.append(traj[0]["inputs"])
            solve_ms.append(np.asarray(traj[0]["solve_ms"], dtype=float))
    finally:
        env.close()
    import pandas as pd

    ep = pd.concat(frames, ignore_index=True)
    base = {"config_id": config.config_id, **dataclasses.asdict(config)}
    episodes = []
    for i, row in enumerate(ep.to_dict("records")):
        out = {**base, "episode": i, "episode_seed": int(row.pop("seed"))}
        row.pop("start", None)
        out.update(row)
        episodes.append(out)
    summary = {**base, **summarize_episodes(ep, solve_ms),
               "model_s": float(model_s), "build_s": float(build_s),
               "wall_s": float(time.perf_counter() - t_start), "status": "ok"}
    return {"config_id": config.config_id, "summary": summary, "episodes": episodes,
            "trajectories": {"states": states, "inputs": inputs}}


def summarize_episodes(episodes, solve_ms: Sequence[np.ndarray]) -> dict[str, Any]:
    """The summary statistics of one configuration's episodes.

    Parameters
    ----------
    episodes : pandas.DataFrame
        :func:`koopctl.evaluate`'s rows, one per episode.
    solve_ms : sequence of ndarray
        Per-step solve times (ms) of each episode; pooled over all steps of all episodes for the
        median, 95th percentile and maximum.

    Returns
    -------
    dict
        ``mean_return``, ``std_return`` (population std, ddof=0, so one episode gives 0),
        ``min_return``, ``max_return``, ``success_rate``, ``median_steps_to_success`` (over the
        successful episodes; NaN if none), ``median_solve_ms``, ``p95_solve_ms``,
        ``max_solve_ms``, ``solver_failures`` and ``bound_violations`` (summed over episodes),
        ``failure_rate`` (``solver_failures`` / ``steps``) and ``steps`` (total env steps).
    """
    import pandas as pd

    ms = np.concatenate([np.asarray(m, dtype=float) for m in solve_ms]) if len(solve_ms) else \
        np.array([np.nan])
    returns = episodes["return"].to_numpy(dtype=float)
    succ = episodes["success"]
    sts = pd.to_numeric(episodes["steps_to_success"], errors="coerce")
    return {
        "mean_return": float(returns.mean()),
        "std_return": float(returns.std(ddof=0)),
        "min_return": float(returns.min()),
        "max_return": float(returns.max()),
        "success_rate": float(np.mean([bool(v) for v in succ])) if succ.notna().all() else np.nan,
        "median_steps_to_success": float(sts.median()) if sts.notna().any() else np.nan,
        "median_solve_ms": float(np.median(ms)),
        "p95_solve_ms": float(np.percentile(ms, 95)),
        "max_solve_ms": float(ms.max()),
        "solver_failures": int(episodes["solver_failures"].sum()),
        "failure_rate": (float(episodes["solver_failures"].sum() / episodes["steps"].sum())
                         if episodes["steps"].sum() else np.nan),
        "bound_violations": int(episodes["bound_violations"].sum()),
        "steps": int(episodes["steps"].sum()),
    }


def _run_task(config, settings, model_factory, controller_factory, progress=False,
              on_error="raise"):
    """Worker entry point (a module-level function, so joblib and Dask can ship it).

    With ``on_error="record"`` an exception becomes a summary row with NaN statistics and
    ``status = "error: <type>: <message>"`` (and no episode rows), which counts as finished.
    """
    t0 = time.perf_counter()
    try:
        return run_config(config, settings, model_factory, controller_factory, progress=progress)
    except Exception as exc:
        if on_error != "record":
            raise
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())[:300]
        summary = {"config_id": config.config_id, **dataclasses.asdict(config),
                   **{c: np.nan for c in SUMMARY_COLUMNS if c not in CONFIG_COLUMNS},
                   "wall_s": time.perf_counter() - t0, "status": f"error: {msg}"}
        return {"config_id": config.config_id, "summary": summary, "episodes": [],
                "trajectories": None}


# ---------------------------------------------------------------------------------- storage
def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, (bool, np.bool_)):
        return "True" if v else "False"
    if isinstance(v, (float, np.floating)):
        v = float(v)
        return "" if math.isnan(v) else repr(v)
    if isinstance(v, np.integer):
        return str(int(v))
    # one record per physical line: the torn-line repair relies on it
    return str(v).replace("\r", " ").replace("\n", " ")


def _csv_lines(rows: Sequence[dict], columns: Sequence[str]) -> str:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    for row in rows:
        w.writerow([_fmt(row.get(c)) for c in columns])
    return buf.getvalue()


def _atomic_write(path: Path, data: bytes) -> None:
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(path.parent)


def _fsync_dir(path: Path) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _old_columns(columns: Sequence[str]) -> list[str]:
    """The columns a sweep wrote before the ``form`` axis (format 1 of ``sweep.json``)."""
    return [c for c in columns if c != "form"]


def _repair_csv(path: Path, columns: Sequence[str]) -> tuple[list[list[str]], int, bool]:
    """Read a CSV written by :class:`_Store`, cutting a torn tail.

    Returns (rows, lines dropped, migrated). A file that does not end in a newline is cut back
    to its last newline; a last line whose number of fields differs from the header is dropped
    too. A file written before the ``form`` column (its header is ``columns`` without "form")
    is migrated: every row gets form "linear" (empty for the oracle's rows, which have no
    dictionary), the only form there was, and keeps its config_id (a linear configuration's
    id does not depend on the form). The file is rewritten atomically only if something was
    dropped or migrated. Any other header raises SpecError.
    """
    raw = path.read_bytes()
    dropped = 0
    if raw and not raw.endswith(b"\n"):
        raw = raw[: raw.rfind(b"\n") + 1]
        dropped += 1
    text = raw.decode("utf-8", errors="replace")
    rows = list(csv.reader(io.StringIO(text)))
    header_ok = migrate = False
    if rows:
        header_ok = rows[0] == list(columns)
        migrate = not header_ok and rows[0] == _old_columns(columns)
        if not (header_ok or migrate):
            raise SpecError(
                f"{path} has columns {rows[0]} but this sweep writes {list(columns)}; use a new "
                f"output folder"
            )
    header = rows[0] if rows else list(columns)
    body = rows[1:] if (header_ok or migrate) else []
    while body and len(body[-1]) != len(header):
        body.pop()
        dropped += 1
    bad = [i for i, r in enumerate(body) if len(r) != len(header)]
    if bad:
        raise SpecError(f"{path}: line {bad[0] + 2} has {len(body[bad[0]])} fields, expected "
                        f"{len(header)}; the file was edited by hand or by another program")
    if migrate:
        at, d = list(columns).index("form"), header.index("dictionary")
        body = [r[:at] + [_OLD_FORM if r[d] else ""] + r[at:] for r in body]
    if dropped or migrate or not header_ok:
        _atomic_write(path, (_csv_lines([dict(zip(columns, columns))], columns)
                             + _csv_lines([dict(zip(columns, r)) for r in body], columns)).encode())
    return body, dropped, migrate


class _Store:
    """The output folder: lock, repair on open, append-only CSVs with fsync per configuration."""

    def __init__(self, out: Path, episode_columns: list[str]) -> None:
        self.out = out
        self.episode_columns = episode_columns
        self.summary_path = out / "summary.csv"
        self.episodes_path = out / "episodes.csv"
        self.traj_dir = out / "trajectories"
        self._lock_file = None
        self.repaired: dict[str, int] = {}
        self.migrated: list[str] = []  # files given the form column on open

    def open(self) -> set[str]:
        """Lock the folder, repair the CSVs and return the ids of finished configurations."""
        self.out.mkdir(parents=True, exist_ok=True)
        self.traj_dir.mkdir(exist_ok=True)
        from .io import lock_folder

        self._lock_file = lock_folder(self.out, SpecError, "sweep")
        done: set[str] = set()
        if self.summary_path.exists():
            body, dropped, migrated = _repair_csv(self.summary_path, SUMMARY_COLUMNS)
            self.repaired["summary.csv"] = dropped
            if migrated:
                self.migrated.append("summary.csv")
            done = {r[0] for r in body}
        else:
            _atomic_write(self.summary_path, _csv_lines([dict(zip(SUMMARY_COLUMNS, SUMMARY_COLUMNS))],
                                                        SUMMARY_COLUMNS).encode())
        if self.episodes_path.exists():
            body, dropped, migrated = _repair_csv(self.episodes_path, self.episode_columns)
            if migrated:
                self.migrated.append("episodes.csv")
            keep = [r for r in body if r[0] in done]
            orphans = len(body) - len(keep)
            if orphans:
                cols = self.episode_columns
                _atomic_write(self.episodes_path,
                              (_csv_lines([dict(zip(cols, cols))], cols)
                               + _csv_lines([dict(zip(cols, r)) for r in keep], cols)).encode())
            self.repaired["episodes.csv"] = dropped + orphans
        else:
            cols = self.episode_columns
            _atomic_write(self.episodes_path, _csv_lines([dict(zip(cols, cols))], cols).encode())
        return done

    def append(self, result: dict[str, Any]) -> None:
        """Write one finished configuration: trajectories, episode rows, then the summary row."""
        cid = result["config_id"]
        traj = result.get("trajectories")
        if traj is not None:
            tmp = self.traj_dir / f".{cid}.tmp.npz"
            arrays = {}
            for i, (x, u) in enumerate(zip(traj["states"], traj["inputs"])):
                arrays[f"states_{i}"] = np.asarray(x)
                arrays[f"inputs_{i}"] = np.asarray(u)
            np.savez(tmp, **arrays)
            os.replace(tmp, self.traj_dir / f"{cid}.npz")
        for path, text in ((self.episodes_path, _csv_lines(result["episodes"], self.episode_columns)),
                           (self.summary_path, _csv_lines([result["summary"]], SUMMARY_COLUMNS))):
            with open(path, "a", encoding="utf-8") as f:
                f.write(text)
                f.flush()
                os.fsync(f.fileno())

    def close(self) -> None:
        if self._lock_file is not None:
            self._lock_file.close()
            self._lock_file = None


def _check_meta(out: Path, spec: SweepSpec) -> dict[str, Any]:
    """Read ``sweep.json`` (if any) and refuse a resume whose fixed settings differ."""
    path = out / "sweep.json"
    if not path.exists():
        return {}
    try:
        meta = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise SpecError(f"cannot read {path}: {exc}; use a new output folder") from None
    fmt = meta.get("format", 1)
    if not isinstance(fmt, int) or fmt > _FORMAT:
        raise SpecError(f"{path} is in sweep format {fmt!r}; this koopctl reads formats up to "
                        f"{_FORMAT}; use a new output folder or a newer koopctl")
    old = meta.get("settings", {})
    new = json.loads(json.dumps(spec.settings()))
    diff = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    for which, key in (("dkrc_model", "dkrc_fingerprint"),
                       ("dkrc_bilinear_model", "dkrc_bilinear_fingerprint")):
        fp_old, fp_new = meta.get(key), spec.dkrc_fingerprint(which)
        if fp_old and fp_new and fp_old != fp_new:
            raise SpecError(
                f"{out} holds results of another DKRC model (fingerprint {fp_old}) than the one "
                f"in {getattr(spec, which)} now ({fp_new}); use a new output folder"
            )
    if diff:
        k = diff[0]
        raise SpecError(
            f"{out} holds a sweep run with {k}={old.get(k)!r}, this spec has {k}={new.get(k)!r} "
            f"(differing settings: {', '.join(diff)}); resume only with the same settings, or "
            f"use a new output folder"
        )
    return meta


def _write_meta(out: Path, spec: SweepSpec, old: dict[str, Any], configs: list[Config],
                run_info: dict[str, Any]) -> None:
    from .io import package_versions

    history = list(old.get("history", []))
    history.append(run_info)
    meta = {
        "format": _FORMAT,
        "settings": spec.settings(),
        "spec": spec.to_dict(),
        "dkrc_fingerprint": spec.dkrc_fingerprint() or old.get("dkrc_fingerprint"),
        "dkrc_bilinear_fingerprint": (spec.dkrc_fingerprint("dkrc_bilinear_model")
                                      or old.get("dkrc_bilinear_fingerprint")),
        "versions": package_versions(),
        "n_configs": len(configs),
        "episode_seeds": "seed, seed + 1, ..., seed + episodes - 1",
        "history": history,
    }
    _atomic_write(out / "sweep.json", (json.dumps(meta, indent=2, default=str) + "\n").encode())


# ---------------------------------------------------------------------------------- driver
def _iter_local(pending, settings, mf, cf, jobs, progress, on_error) -> Iterator[dict]:
    if jobs == 1:
        for cfg in pending:
            yield _run_task(cfg, settings, mf, cf, progress, on_error)
        return
    from joblib import Parallel, delayed

    par = Parallel(n_jobs=jobs, return_as="generator_unordered")
    yield from par(delayed(_run_task)(cfg, settings, mf, cf, False, on_error) for cfg in pending)


def _iter_dask(pending, settings, mf, cf, scheduler, on_error) -> Iterator[dict]:
    try:
        from dask.distributed import Client, as_completed
    except ImportError as exc:
        from ._validation import DependencyNotInstalled

        raise DependencyNotInstalled(
            'backend="dask" needs dask.distributed; install it with `pip install "koopctl[dask]"`'
        ) from exc
    own = not isinstance(scheduler, Client)
    client = Client(scheduler) if own else scheduler
    futures = []
    try:
        futures = [client.submit(_run_task, cfg, settings, mf, cf, False, on_error, pure=False,
                                 key=f"koopctl-sweep-{cfg.config_id}-{os.getpid()}-{time.time_ns()}")
                   for cfg in pending]
        for fut in as_completed(futures):
            yield fut.result()
            fut.release()
    finally:
        for fut in futures:
            fut.cancel()
        if own:
            client.close()


def run_sweep(
    spec: SweepSpec,
    out: str | os.PathLike,
    jobs: int = 1,
    backend: str = "local",
    scheduler: Any = None,
    progress: bool = True,
    figures: bool = True,
    model_factory: Optional[Callable] = None,
    controller_factory: Optional[Callable] = None,
    on_error: str = "raise",
):
    """Run (or resume) a sweep into the folder ``out``; return the summary DataFrame.

    Parameters
    ----------
    spec : SweepSpec
    out : path
        Output folder. Configurations already in its ``summary.csv`` are skipped (see the module
        notes for the guarantee).
    jobs : int
        Worker processes for ``backend="local"`` (joblib/loky); 1 runs in this process, -1 all
        cores.
    backend : {"local", "dask"}
    scheduler : str or dask.distributed.Client
        The scheduler address (``"tcp://host:8786"``) or a client, for ``backend="dask"``. The
        workers must be able to import koopctl. The driver writes the results as they complete.
    progress : bool
        tqdm bars: over configurations, and over episodes when ``jobs=1`` locally.
    figures : bool
        Write the figures next to the CSV at the end (see :func:`make_figures`).
    model_factory, controller_factory : callable, optional
        Replace the model and controller builders (see :func:`run_config`); they must be
        picklable (module-level functions) for ``jobs > 1`` or Dask.
    on_error : {"raise", "record"}
        ``"raise"``: an exception in a configuration stops the sweep (finished configurations
        stay written; a rerun resumes). ``"record"``: it is written as a summary row with
        ``status = "error: ..."`` and NaN statistics, and the sweep goes on.

    Returns
    -------
    pandas.DataFrame
        ``summary.csv`` after the run (all finished configurations, old and new).

    Raises
    ------
    SpecError
        Bad arguments, an output folder written with other settings or in use; raised before
        any configuration runs.
    """
    from tqdm.auto import tqdm

    if not isinstance(spec, SweepSpec):
        raise SpecError(f"spec must be a SweepSpec, got {type(spec).__name__}")
    if backend not in _BACKENDS:
        raise SpecError(f"unknown backend {backend!r}{_suggest(backend, _BACKENDS)} "
                        f"(expected one of {list(_BACKENDS)})")
    if backend == "dask" and scheduler is None:
        raise SpecError('backend="dask" needs scheduler=ADDRESS (e.g. "tcp://127.0.0.1:8786")')
    if backend == "local" and scheduler is not None:
        raise SpecError('scheduler is only used with backend="dask"')
    if on_error not in ("raise", "record"):
        raise SpecError(f"on_error must be 'raise' or 'record', got {on_error!r}")
    if isinstance(jobs, bool) or not isinstance(jobs, int) or jobs == 0 or jobs < -1:
        raise SpecError(f"jobs must be a positive integer or -1, got {jobs!r}")
    from .envs import make_env

    try:
        env = make_env(spec.env_id)
    except Exception as exc:
        raise SpecError(f"env_id {spec.env_id!r}: {exc}") from None
    try:
        bad = [s for s in spec.starts if s not in env.starts]
        if bad:
            raise SpecError(f"starts {bad} are not defined for {spec.env_id} "
                            f"(it has {list(env.starts)})")
        episode_columns = EPISODE_COLUMNS + [f"final_{s}" for s in env.state_names]
        configs = expand_grid(spec, n_state=env.n_state)
    finally:
        env.close()

    out = Path(out)
    old_meta = _check_meta(out, spec)
    store = _Store(out, episode_columns)
    done = store.open()
    try:
        pending = [c for c in configs if c.config_id not in done]
        settings = spec.settings()
        run_info = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "backend": backend,
                    "jobs": jobs, "scheduler": None if scheduler is None else str(scheduler),
                    "configs": len(configs), "skipped": len(configs) - len(pending),
                    "repaired_lines": dict(store.repaired)}
        if store.migrated:
            run_info["migrated"] = f"form column added to {', '.join(store.migrated)} (format 1)"
        _write_meta(out, spec, old_meta, configs, run_info)
        t0 = time.perf_counter()
        bar = tqdm(total=len(configs), initial=len(configs) - len(pending), desc="sweep",
                   unit="config", disable=not progress, position=0)
        try:
            if backend == "dask":
                results = _iter_dask(pending, settings, model_factory, controller_factory,
                                     scheduler, on_error)
            else:
                results = _iter_local(pending, settings, model_factory, controller_factory,
                                      jobs, progress and jobs == 1, on_error)
            for res in results:
                store.append(res)
                s = res["summary"]
                bar.set_postfix_str(f"{_label(s)} " + (f"return {s['mean_return']:.0f}"
                                    if s["status"] == "ok" else "error"))
                bar.update(1)
        finally:
            bar.close()
        run_info["finished"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        run_info["wall_s"] = round(time.perf_counter() - t0, 3)
        run_info["ran"] = len(pending)
        _write_meta(out, spec, old_meta, configs, run_info)
    finally:
        store.close()
    summary = load_results(out)["summary"]
    if figures and len(summary):
        make_figures(out, env_id=spec.env_id)
    return summary


def _missing(v: Any) -> bool:
    return v is None or (isinstance(v, float) and math.isnan(v)) or v == ""


def _label(s: dict) -> str:
    """``dictionary(n_lift) form/controller L=horizon`` of a summary row (``true`` for the
    oracle's model; the form only when it is not linear)."""
    d = "true" if _missing(s.get("dictionary")) else s["dictionary"]
    h = s.get("horizon")
    n = s.get("n_lift")
    f = s.get("form")
    lift = "" if _missing(n) or d in ("true", "dmd") else f"({int(n)})"
    form = "" if _missing(f) or f == _OLD_FORM else f" {f}"
    return f"{d}{lift}{form}/{s['controller']}" + ("" if _missing(h) else f" L={int(h)}")


def load_results(out: str | os.PathLike) -> dict[str, Any]:
    """Read a sweep folder: ``{"summary": DataFrame, "episodes": DataFrame, "meta": dict}``."""
    import pandas as pd

    out = Path(out)
    meta_path = out / "sweep.json"
    return {
        "summary": pd.read_csv(out / "summary.csv"),
        "episodes": pd.read_csv(out / "episodes.csv"),
        "meta": json.loads(meta_path.read_text()) if meta_path.exists() else {},
    }


def load_trajectories(out: str | os.PathLike, config_id: str) -> list[dict[str, np.ndarray]]:
    """The saved episodes of one configuration: a list of ``{"states", "inputs"}``."""
    path = Path(out) / "trajectories" / f"{config_id}.npz"
    with np.load(path) as f:
        n = sum(1 for k in f.files if k.startswith("states_"))
        return [{"states": f[f"states_{i}"], "inputs": f[f"inputs_{i}"]} for i in range(n)]


def make_figures(out: str | os.PathLike, env_id: str = "Pendulum-v1") -> list[Path]:
    """Write the sweep's figures into ``out``.

    - ``heatmap_return_<start>.png``: mean return, dictionary and form × horizon, one panel
      per controller (:func:`koopctl.plots.plot_return_heatmap`; rows "edmd-rbf (N=24)" for
      the linear form, "edmd-rbf bilinear (N=24)"), one file per start.
    - ``phase_portrait.png`` and ``trajectories_3d.png``: the episodes (the first 10 in 3-D)
      of the Koopman configuration with the highest mean return from the ``hanging`` start
      (else the first start), and ``phase_portrait_dkrc.png``, ``trajectories_3d_dkrc.png``
      for the best DKRC configuration when that is another one (the paper's figures are of
      DKRC) (:func:`koopctl.plots.plot_phase_portrait`,
      :func:`koopctl.plots.plot_trajectories_3d`).
    - ``phase_comparison.png``: that best Koopman configuration beside the best oracle one,
      over the same level lines (:func:`koopctl.plots.plot_phase_comparison`), when the sweep
      has an oracle row.
    """
    from . import plots
    from .envs import make_env

    out = Path(out)
    summary = load_results(out)["summary"]
    written = []
    for start, part in summary.groupby("start", sort=False):
        n = int(part["episodes"].iloc[0])
        written.append(plots.plot_return_heatmap(
            part, out / f"heatmap_return_{start}.png",
            title=f"Mean return over {n} episode{'s' * (n != 1)} per configuration, start '{start}'"))
    summary = summary[summary["status"] == "ok"]
    if not len(summary):
        return written
    env = make_env(env_id)
    try:
        if env.kind != "pendulum":
            return written
        starts = list(summary["start"].unique())
        start = "hanging" if "hanging" in starts else starts[0]
        part = summary[summary["start"] == start]
        koopman = part[part["dictionary"].notna()]
        picks = [("", koopman if len(koopman) else part)]
        dkrc = part[part["dictionary"] == "dkrc"]
        if len(dkrc):
            picks.append(("_dkrc", dkrc))
        oracle = part[part["dictionary"].isna()]
        if len(koopman) and len(oracle):
            panels = {}
            for pick in (koopman, oracle):
                best = pick.loc[pick["mean_return"].idxmax()]
                panels[f"{_label(best.to_dict())}: mean return {best['mean_return']:.0f}, "
                       f"success {100 * best['success_rate']:.0f} %"] = load_trajectories(
                           out, best["config_id"])
            written.append(plots.plot_phase_comparison(
                env, panels, out / "phase_comparison.png",
                title=f"The best Koopman configuration and the oracle, start '{start}'"))
        chosen = set()
        for suffix, pick in picks:
            best = pick.loc[pick["mean_return"].idxmax()]
            if best["config_id"] in chosen:
                continue
            chosen.add(best["config_id"])
            trajs = load_trajectories(out, best["config_id"])
            label = _label(best.to_dict())
            n = len(trajs)
            written.append(plots.plot_phase_portrait(
                env, trajs, out / f"phase_portrait{suffix}.png",
                title=f"{label}, start '{start}': {n} episode{'s' * (n != 1)} "
                      f"(mean return {best['mean_return']:.0f})"))
            k = min(10, n)
            written.append(plots.plot_trajectories_3d(
                env, trajs[:10], out / f"trajectories_3d{suffix}.png",
                title=f"{label}, start '{start}': {k} game{'s' * (k != 1)}, coloured by energy"))
    finally:
        env.close()
    return written
