"""The sweep's specification (:class:`SweepSpec`): the grid's axes and the fixed settings, validated."""
from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Optional

import numpy as np

from .common import SpecError, _suggest
from .registry import _dictionary_names, SWEEP_CONTROLLERS


# ---------------------------------------------------------------------------------- the spec
_LIST_FIELDS = ("dictionaries", "forms", "controllers", "horizons", "n_lifts", "q_scales",
                "r_scales", "starts", "seeds")
#: Fields that must match when a sweep resumes into an existing folder (everything but the grid).
_SETTING_FIELDS = ("env_id", "steps", "data_episodes", "data_steps", "dkrc_model", "train_dkrc",
                   "dkrc_epochs", "mpc_solver", "nmpc_mode", "goal_width", "dkrc_bilinear_model")
#: Settings left out of :meth:`SweepSpec.settings` while unset, so sweeps written before they
#: existed resume.
_OPTIONAL_SETTINGS = ("goal_width", "dkrc_bilinear_model")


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
        from ..envs import preset_class
        from ..envs.preset import NEAR_GOAL
        from ..forms import FORM_REGISTRY

        # "near_goal" depends on the preset instance (whether it can set the env's state, e.g.
        # a generic preset on a MuJoCo env): allowed here, checked on the env by run_sweep
        starts = tuple(dict.fromkeys(preset_class(self.env_id).starts + (NEAR_GOAL,)))

        for name, allowed in (("dictionaries", _dictionary_names()), ("forms", tuple(FORM_REGISTRY)),
                              ("controllers", tuple(SWEEP_CONTROLLERS)),
                              ("starts", starts)):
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
        return cls(**cls._checked_keys(d, where))

    @classmethod
    def _checked_keys(cls, d: Any, where: str) -> dict[str, Any]:
        """``d`` itself, once it is a mapping whose keys are all fields of the spec."""
        if not isinstance(d, dict):
            raise SpecError(f"{where} must be a mapping of field names to values, got "
                            f"{type(d).__name__}")
        known = [f.name for f in dataclasses.fields(cls)]
        for key in d:
            if key not in known:
                raise SpecError(f"unknown key {key!r} in {where}{_suggest(key, known)} "
                                f"(known keys: {', '.join(known)})")
        return d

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
        return cls(**cls.read_file(path))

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
        return cls._checked_keys({} if d is None else d, f"spec file {path}")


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
