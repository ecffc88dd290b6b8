"""The grid: a spec expanded into distinct :class:`Config` objects, irrelevant axes collapsed."""
from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

from .common import _OLD_FORM, SpecError
from .registry import _controller_entry, SWEEP_DICTIONARIES
from .spec import _int, SweepSpec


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
