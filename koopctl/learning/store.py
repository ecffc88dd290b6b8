"""The resumable output folder: settings check, lock, the atomic per-iteration commit, the resume."""
from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from ..data import Dataset
from .common import LearnError
from .selection import _best

#: Folder format: 2 added the validation episodes (format-1 folders are refused).
_FORMAT = 2


def _atomic_write(path: Path, data: bytes) -> None:
    from ..sweep.store import _atomic_write as write

    write(path, data)


class _Folder:
    def __init__(self, out: Path):
        self.out = out
        self._lock = None

    def open(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        from ..io import lock_folder

        self._lock = lock_folder(self.out, LearnError, "learner")

    def close(self) -> None:
        if self._lock is not None:
            self._lock.close()
            self._lock = None

    def read_meta(self) -> dict:
        path = self.out / "learn.json"
        if not path.exists():
            return {}
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise LearnError(f"cannot read {path}: {exc}; use a new output folder") from None

    def write_meta(self, meta: dict) -> None:
        _atomic_write(self.out / "learn.json", (json.dumps(meta, indent=2, default=str) + "\n").encode())


#: settings added after a folder format was first written, with the value older folders ran with
_ADDED_SETTINGS = {"initial_policy": "random", "validation": None, "fill": False,
                   "initial_amplitude": 1.0}


def _check_settings(old: dict, new: dict, out: Path) -> None:
    fmt = old.get("format", 1)
    old = old.get("settings")
    if old is None:
        return
    if fmt < _FORMAT:
        raise LearnError(f"{out} was written by an older learner (folder format {fmt}, without "
                         f"validation episodes); it cannot be resumed: use a new output folder")
    old = {**_ADDED_SETTINGS, **old}
    old["model"] = _renamed_model(old.get("model"))
    new = json.loads(json.dumps(new, default=str))
    diff = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    if diff:
        k = diff[0]
        raise LearnError(f"{out} holds a run with {k}={old.get(k)!r}, this one has {k}={new.get(k)!r} "
                         f"(differing settings: {', '.join(diff)}); resume only with the same "
                         f"settings, or use a new output folder")


def _renamed_model(described: Any) -> Any:
    """A DKRC description written before its arguments' renames (``DKRC.RENAMED``), in the new
    names, so that such a folder still resumes."""
    if not (isinstance(described, str) and described.startswith("DKRC({")):
        return described
    from ..dkrc import DKRC

    params = json.loads(described[len("DKRC("):-1])
    return "DKRC(" + json.dumps({DKRC.RENAMED.get(k, k): v for k, v in params.items()},
                                sort_keys=True) + ")"


def _csv_bytes(df) -> bytes:
    return df.to_csv(index=False, lineterminator="\n").encode()


def _dataset(S, U, env_seeds, ep_iter, env, settings) -> Dataset:
    meta = {"env": env.to_dict(), "seed": settings["seed"], "policy": "closed-loop learner",
            "start": settings["start"], "episodes": len(S), "steps": settings["steps"],
            "state_names": list(env.state_names), "input_names": list(env.input_names),
            "env_seeds": list(env_seeds), "iterations": list(ep_iter)}
    return Dataset.from_trajectories(S, U, meta=meta)


def _versions() -> dict:
    from ..io import package_versions

    return package_versions()


def _commit(out: Path, data: Dataset, model, best_model, trainer, rows, evals, vals) -> None:
    """Write one finished iteration: data, models, warm-start weights, episodes, then history."""
    import pandas as pd

    data.save(out / "data.npz")
    model.save(out / "last_model")
    if best_model is model or not (out / "model").exists():
        best_model.save(out / "model")
    if trainer is not None:
        import torch

        tmp = out / ".dkrc_warm.pt.tmp"
        torch.save({"network": trainer.network_, "shift": trainer.shift_, "scale": trainer.scale_,
                    "u0": trainer.u0_}, tmp)
        os.replace(tmp, out / "dkrc_warm.pt")
    if evals:
        _atomic_write(out / "evaluations.csv", _csv_bytes(pd.concat(evals, ignore_index=True)))
    _atomic_write(out / "validation.csv", _csv_bytes(pd.concat(vals, ignore_index=True)))
    _atomic_write(out / "history.csv", _csv_bytes(pd.DataFrame(rows)))  # the commit record


def _resume(out: Path, trainer):
    """Finished iterations of a folder: (rows, evaluation frames, validation frames, S, U,
    env seeds, iterations, last model, best model); the models only for a DKRC trainer."""
    import pandas as pd

    hist = out / "history.csv"
    if not hist.exists():
        return [], [], [], [], [], [], [], None, None
    history = pd.read_csv(hist)
    if history.empty:
        return [], [], [], [], [], [], [], None, None
    rows = history.to_dict("records")
    for r in rows:  # "" reads back as NaN; folders written before the column have none
        if not isinstance(r.get("build_errors"), str):
            r["build_errors"] = ""
    last = rows[-1]
    if not (out / "data.npz").exists():
        raise LearnError(f"{out}: history.csv has iterations but data.npz is missing; use a new "
                         "output folder")
    data = Dataset.load(out / "data.npz")
    n_ep = int(last["episodes"])
    if data.n_trajectories < n_ep:
        raise LearnError(f"{out}: data.npz holds {data.n_trajectories} episodes, history.csv "
                         f"{n_ep}; use a new output folder")
    # episodes of an interrupted iteration (written before its history row) are cut away
    S = [x for x in data.states[:n_ep]]
    U = [u for u in data.inputs[:n_ep]]
    env_seeds = list(data.meta["env_seeds"][:n_ep])
    ep_iter = list(data.meta["iterations"][:n_ep])

    def frames(name):
        if not (out / name).exists():
            return []
        df = pd.read_csv(out / name)
        df = df[df["iteration"] <= int(last["iteration"])]
        return [g for _, g in df.groupby("iteration", sort=True)]

    fitted = best_model = None
    if trainer is not None:
        import torch

        from ..io import load

        warm = torch.load(out / "dkrc_warm.pt", weights_only=False)
        trainer.network_, trainer.shift_, trainer.scale_, trainer.u0_ = (
            warm["network"], warm["shift"], warm["scale"], warm["u0"])
        fitted = load(out / "last_model")
        best_model = fitted if _best(rows) == int(last["iteration"]) else load(out / "model")
    return (rows, frames("evaluations.csv"), frames("validation.csv"), S, U, env_seeds, ep_iter,
            fitted, best_model)
