"""Scoring and ranking the iterations: the noise-free validation and evaluation episodes, the
pooled selection keys, the returned (best) iteration, the collecting controller, the stopping rules."""
from __future__ import annotations

import math
from typing import Any, Mapping, Optional, Sequence

from .common import MOSTLY_FAILING


def _episodes(env, ctrl, seeds: Mapping[str, list], steps: int, it: int, prefix: str):
    """Noise-free episodes on ``seeds`` by koopctl.evaluate: (row columns, frames, solver failures)."""
    from ..envs import evaluate

    row, frames, fails = {}, [], 0
    for s, sds in seeds.items():
        df = evaluate(env, ctrl, seeds=sds, start=s, steps=steps, progress=False)
        frames.append(df.assign(iteration=it))
        row[f"{prefix}return_{s}"] = float(df["return"].mean())
        if not prefix:
            row[f"std_{s}"] = float(df["return"].std(ddof=0))
        succ = df["success"]
        row[f"{prefix}success_{s}"] = (float(succ.astype(float).mean())
                                       if succ.notna().all() else float("nan"))
        fails += int(df["solver_failures"].sum())
    return row, frames, fails


def _pooled(frames: Sequence[Any]) -> tuple[float, float, float]:
    """(mean return, success rate, solver-failure rate) over all episodes of ``frames``.

    The success rate is NaN where an episode has no success test (the preset defines none); the
    failure rate is the failed solves over the steps whose input the controller chose.
    """
    import pandas as pd

    df = pd.concat(frames, ignore_index=True)
    succ = df["success"]
    success = float(succ.astype(float).mean()) if succ.notna().all() else float("nan")
    chosen = float((df["steps"] - df.get("phase_steps", 0)).sum())
    failure_rate = float(df["solver_failures"].sum()) / chosen if chosen > 0 else 0.0
    return float(df["return"].mean()), success, failure_rate


def _key(row: Mapping) -> tuple[float, float, float]:
    """The selection key of an iteration, larger is better: validation success rate, then the
    solver-failure rate (lower), then ``val_score``; a NaN entry ranks below every number (a
    success rate is NaN in every row of a preset without a success test, so it then ties)."""
    def num(v, sign=1.0):
        v = float(v)
        return sign * v if math.isfinite(v) else -math.inf

    return (num(row.get("val_success", math.nan)), num(row.get("val_failure_rate", math.nan), -1.0),
            num(row["val_score"]))


def _best(rows: Sequence[Mapping]) -> int:
    """The iteration of the first maximum of :func:`_key` (the last one when no score is finite)."""
    if not any(math.isfinite(float(r["val_score"])) for r in rows):
        return int(rows[-1]["iteration"])
    keys = [_key(r) for r in rows]
    return int(rows[max(range(len(rows)), key=lambda k: (keys[k], -k))]["iteration"])


def _failing(row: Mapping) -> bool:
    """Whether an iteration's controller mostly fails on validation (:data:`MOSTLY_FAILING`)."""
    success = float(row.get("val_success", math.nan))
    failures = float(row.get("val_failure_rate", math.nan))
    return ((math.isfinite(success) and success < MOSTLY_FAILING)
            or (math.isfinite(failures) and failures > MOSTLY_FAILING))


def _behaviour(rows: Sequence[Mapping]) -> int:
    """The iteration whose controller collects the next iteration's training episodes: the
    latest, unless it mostly fails on validation and the best iteration does not."""
    last = int(rows[-1]["iteration"])
    best = _best(rows)
    return best if _failing(rows[-1]) and not _failing(rows[best]) else last


def _stop(rows: Sequence[Mapping], stopping: Mapping) -> Optional[tuple[str, str]]:
    """Why not to start another iteration after ``rows``, as (reason, message), or None."""
    last = rows[-1]
    it = int(last["iteration"])
    if it >= stopping["iterations"]:
        return "iterations", f"all {stopping['iterations']} iterations done"
    budget = stopping["max_env_samples"]
    if budget is not None and int(last["env_samples"]) >= budget:
        return "max_env_samples", f"{int(last['env_samples'])} env samples reached max_env_samples={budget}"
    patience = stopping["patience"]
    best = _best(rows)
    if patience is not None and it - best >= patience:
        b = rows[best]
        return "patience", (f"no iteration ranked above iteration {best} (validation success "
                            f"{float(b.get('val_success', math.nan)):.3g}, failure rate "
                            f"{float(b.get('val_failure_rate', math.nan)):.3g}, val_score "
                            f"{float(b['val_score']):.4g}) in the {it - best} iterations after it "
                            f"(patience={patience})")
    limit = stopping["time_limit"]
    if limit is not None:
        prev = float(rows[-2]["wall_s"]) if len(rows) > 1 else 0.0
        took = float(last["wall_s"]) - prev
        if float(last["wall_s"]) + took > limit:
            return "time_limit", (f"{float(last['wall_s']):.1f} s so far, the last iteration took "
                                  f"{took:.1f} s: another would pass time_limit={limit:g} s")
    return None
