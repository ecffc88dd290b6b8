"""Running configurations (one, locally with joblib, or on Dask) and the sweep driver :func:`run_sweep`."""
from __future__ import annotations

import dataclasses
import os
import time
from pathlib import Path
from typing import Any, Callable, Iterator, Optional, Sequence

import numpy as np

from .common import _BACKENDS, CONFIG_COLUMNS, EPISODE_COLUMNS, SpecError, _suggest, SUMMARY_COLUMNS
from .spec import SweepSpec
from .grid import Config, expand_grid
from .factories import _cached, _default_controller_factory, _default_model_factory, _factory_key, _settings_key
from .store import _check_meta, _Store, _write_meta
from .figures import _label, load_results, make_figures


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

    from ..envs import evaluate, make_env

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
        from .._validation import DependencyNotInstalled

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
    from ..envs import make_env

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
