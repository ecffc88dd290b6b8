"""Save and load Koopman models as self-describing folders."""
from __future__ import annotations

import copy
import json
import os
import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from ._validation import ModelVersionError, check_fitted
from ._version import __version__

__all__ = ["save_model", "load", "FORMAT_VERSION", "package_versions", "source_commit", "lock_folder"]

#: Bumped whenever the folder layout or the meaning of a stored array changes. Format 2 (koopctl
#: 0.3) stores the model form and its parameters as ``form/<name>``; format 1 (linear models
#: only, A and B at the top level) still loads.
FORMAT_VERSION = 2
_READABLE_FORMATS = (1, 2)
_MODEL_FILES = ("model.json", "arrays.npz")


def package_versions() -> dict[str, str]:
    """Versions of Python and of the packages whose behaviour a result depends on."""
    from importlib import metadata

    out = {"python": platform.python_version(), "koopctl": __version__}
    for name in ("numpy", "scipy", "casadi", "gymnasium", "torch", "control", "pandas"):
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            pass
    return out


def source_commit() -> str | None:
    """The git commit of the koopctl source that runs (None outside a git checkout).

    Studies record it beside :func:`package_versions`, so a CSV names the code that measured it.
    """
    import subprocess

    try:
        out = subprocess.run(["git", "-C", str(Path(__file__).resolve().parent), "rev-parse", "HEAD"],
                             capture_output=True, text=True, timeout=10)
    except (OSError, subprocess.SubprocessError):
        return None
    return out.stdout.strip() if out.returncode == 0 and out.stdout.strip() else None


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    return obj


#: The model class :func:`load_model` builds; :mod:`koopctl.model` registers
#: :class:`~koopctl.KoopmanModel` here when it is imported (the model imports this module, never
#: the other way round, so the two form no import circle).
MODEL_CLASSES: dict[str, type] = {}


def register_model_class(cls: type) -> type:
    """Register the class :func:`load_model` builds (by its name); returns ``cls``."""
    MODEL_CLASSES[cls.__name__] = cls
    return cls


def save_model(model: Any, path: str | os.PathLike) -> Path:
    """Write a fitted :class:`~koopctl.KoopmanModel` to the folder ``path``.

    The folder holds ``model.json`` (format version, koopctl and package versions, the
    dictionary's class and parameters, the model form, sizes, dt, environment, seed and
    provenance) and ``arrays.npz`` (the form's parameters as ``form/A``, ``form/B`` (and
    ``form/H``), C, u0, the goal, Ψ(goal) and the dictionary's learned arrays).
    The folder is written beside its destination and renamed into place, so an interrupted save
    leaves no half-written model; an existing model folder at ``path`` is replaced.
    """
    check_fitted(model, "form_")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.exists() and not (path / "model.json").exists():
        if any(path.iterdir()):
            raise FileExistsError(f"{path} exists and is not a koopctl model folder; not overwriting it")
    dict_arrays = model.dictionary_.get_arrays()
    arrays = {
        "C": model.C_, "u0": model.u0_, "goal": model.goal_, "psi_goal": model.psi_goal_,
        **{f"form/{k}": np.asarray(v) for k, v in model.form_.params_.items()},
        **{f"dictionary/{k}": np.asarray(v) for k, v in dict_arrays.items()},
    }
    meta = {
        "format_version": FORMAT_VERSION,
        "class": type(model).__name__,
        "versions": package_versions(),
        "form": model.form_.name,
        "dictionary": model.dictionary_.get_config(),
        "ridge": model.ridge,
        "goal_width": model.goal_width,
        "weight_floor": model.weight_floor,
        "n_state": model.n_state_,
        "n_input": model.n_input_,
        "n_lift": model.n_lift_,
        "dt": model.dt_,
        "fit_info": {k: v for k, v in model.fit_info_.items() if k != "C_aug"},
        "meta": model.meta_,
        "arrays": sorted(arrays),
    }
    return write_folder(path, {"model.json": meta}, {"arrays.npz": arrays})


def lock_folder(out: Path, error: type, what: str):
    """An exclusive lock on ``out/.lock`` for one writer of a results folder (a sweep, a learner).

    Returns the open lock file (close it to release the lock). A folder another process holds
    raises ``error`` naming ``what`` holds it; on a system without ``fcntl`` no lock is taken.
    """
    out = Path(out)
    handle = open(out / ".lock", "w")
    try:
        import fcntl

        fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except ImportError:  # pragma: no cover - not POSIX
        pass
    except OSError:
        handle.close()
        raise error(f"{out} is in use by another {what} (it holds {out / '.lock'})") from None
    return handle


def write_folder(path: Path, json_files: dict[str, Any], npz_files: dict[str, dict]) -> Path:
    """Write a folder of JSON documents and npz archives atomically, replacing ``path``.

    The folder is written beside its destination (mode 0755) and renamed into place, so an
    interrupted write leaves the old folder or none, never a half-written one.
    """
    path = Path(path)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        tmp.chmod(0o755)  # mkdtemp makes it private; a model folder is an ordinary folder
        for name, doc in json_files.items():
            with open(tmp / name, "w") as f:
                json.dump(_jsonable(doc), f, indent=2, sort_keys=True)
        for name, arrays in npz_files.items():
            np.savez(tmp / name, **arrays)
        if path.exists():
            old = path.with_name(f".{path.name}.old")
            if old.exists():
                shutil.rmtree(old)
            os.replace(path, old)
            os.replace(tmp, path)
            shutil.rmtree(old)
        else:
            os.replace(tmp, path)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return path


def load(path: str | os.PathLike):
    """Load a model saved by :meth:`KoopmanModel.save`.

    Needs neither torch nor gymnasium, whatever the dictionary.

    Raises
    ------
    FileNotFoundError
        No model folder at ``path``.
    ModelVersionError
        The folder was written in a format version this koopctl does not read.
    ValueError
        An unknown model form, or stored arrays that do not match the stored sizes.
    """
    from .dictionaries import dictionary_from_config
    from .forms import make_form

    KoopmanModel = MODEL_CLASSES["KoopmanModel"]
    path = Path(path)
    if not (path / "model.json").is_file():
        raise FileNotFoundError(f"no koopctl model at {path} (expected {path / 'model.json'})")
    with open(path / "model.json") as f:
        meta = json.load(f)
    fv = meta.get("format_version")
    if fv not in _READABLE_FORMATS:
        written = meta.get("versions", {}).get("koopctl", "an unknown version")
        raise ModelVersionError(
            f"{path} was written by koopctl {written} in model format {fv}; this koopctl "
            f"{__version__} reads formats {', '.join(map(str, _READABLE_FORMATS))}. Re-fit or "
            f"re-save the model with a matching koopctl."
        )
    with np.load(path / "arrays.npz", allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    dict_arrays = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("dictionary/")}
    dictionary = dictionary_from_config(meta["dictionary"], dict_arrays)
    n, m, N = int(meta["n_state"]), int(meta["n_input"]), int(meta["n_lift"])
    if fv == 1:  # linear models, A and B at the top level
        form_name, params = "linear", {"A": arrays["A"], "B": arrays["B"]}
    else:
        form_name = meta.get("form")
        params = {k.split("/", 1)[1]: v for k, v in arrays.items() if k.startswith("form/")}
    try:
        form = make_form(form_name, N, m)
        form.set_params(params)
    except ValueError as exc:  # ShapeError or ValueError, kept as raised, with the folder named
        raise type(exc)(f"{path}: {exc}") from None
    if dictionary.n_lift_ != N or arrays["C"].shape != (n, N):
        raise ValueError(f"{path}: stored arrays do not match the stored sizes")
    model = KoopmanModel(dictionary, ridge=meta.get("ridge", 0.0), goal_width=meta.get("goal_width"),
                         weight_floor=meta.get("weight_floor", 1e-3), form=form_name)
    model.dictionary_, model.form_ = copy.deepcopy(dictionary), form
    model.C_ = arrays["C"]
    model.u0_, model.goal_, model.psi_goal_ = arrays["u0"], arrays["goal"], arrays["psi_goal"]
    model.u0 = model.u0_
    model.n_state_, model.n_input_, model.n_lift_ = n, m, N
    model.dt_ = meta.get("dt")
    model.fit_info_ = dict(meta.get("fit_info", {}))
    model.meta_ = dict(meta.get("meta", {}))
    model.meta_["versions_saved"] = meta.get("versions", {})
    model.meta_["format_version_saved"] = fv
    return model
