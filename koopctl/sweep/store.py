"""The sweep's output folder: append-only CSVs, torn-line repair, the metadata file."""
from __future__ import annotations

import csv
import io
import json
import math
import os
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from .common import _FORMAT, _OLD_FORM, SpecError, SUMMARY_COLUMNS
from .spec import SweepSpec
from .grid import Config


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
        from ..io import lock_folder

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
    from ..io import package_versions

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
