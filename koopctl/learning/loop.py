"""The loop of :func:`learn`, in named steps: check the arguments into a plan, open or resume
the folder, run iterations (collect, fit, score, record) until a stopping rule holds, return
the best iteration. The rules each step applies are in the package notes (:mod:`koopctl.learning`)."""
from __future__ import annotations

import copy
import json
import math
import os
import time
import warnings
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from .._validation import KoopctlError, ShapeError, check_positive_int
from .common import HISTORY_COLUMNS, MOSTLY_FAILING, LearnError, LearningResult, LearnWarning
from .defaults import _default_model, default_controllers, default_evaluation, default_validation
from .exploration import _collect, _fill_target, _short_message
from .figures import plot_learning_curves
from .fitting import _describe_controller, _describe_model, _fit, _is_dkrc
from .selection import _behaviour, _best, _episodes, _key, _pooled, _stop
from .store import _FORMAT, _check_settings, _commit, _dataset, _Folder, _resume, _versions


def learn(
    env: Any,
    model: Any = None,
    controller: Optional[Callable[[Any], Any]] = None,
    initial_episodes: int = 20,
    iterations: int = 8,
    episodes_per_iteration: int = 5,
    steps: Optional[int] = 100,
    seed: int = 0,
    start: str = "reset",
    ou_theta: float = 0.15,
    ou_sigma: float = 0.2,
    initial_ou_theta: float = 0.15,
    initial_ou_sigma: float = 0.2,
    initial_policy: str = "random",
    initial_amplitude: float = 1.0,
    evaluation: Optional[Mapping[str, Sequence[int]]] = None,
    evaluation_steps: Optional[int] = None,
    validation: Optional[Mapping[str, Sequence[int]]] = None,
    max_env_samples: Optional[int] = None,
    time_limit: Optional[float] = None,
    patience: Optional[int] = None,
    fill: bool = True,
    out: Optional[Union[str, os.PathLike]] = None,
    progress: bool = True,
    figure: bool = True,
) -> LearningResult:
    """Learn a Koopman model and its controller in closed loop; return the best on validation.

    See the module notes for the loop, the choice of the returned model, the stopping rules,
    the seeds and the output folder.

    Parameters
    ----------
    env : EnvPreset
        From :func:`koopctl.make_env`.
    model : KoopmanModel, DKRC or mapping of str -> KoopmanModel, optional
        The model to learn, unfitted: a :class:`~koopctl.KoopmanModel` template (a fresh copy is
        fitted on all the data every iteration) or a :class:`~koopctl.DKRC` trainer (a copy with
        ``warm_start=True`` is refitted every iteration, starting from its previous weights; it
        trains on all the data and stops early on it). "All the data" is
        ``env.prepare_data`` of it, with the preset's u0 where it has one (module notes).
        Or several KoopmanModel candidates, ``{name: template}``, in order of preference (e.g.
        an unweighted and a goal-weighted fit): each is fitted every iteration, every candidate
        controller is validated on each fit, and the first (model, controller) pair to rank
        highest is that iteration's (history columns ``model`` and ``controller``); a candidate
        that fails to fit is skipped there (``build_errors``). Each candidate costs one more
        validation per controller candidate and iteration.
        Default ``KoopmanModel(Polynomial(2), form="bilinear")``.
    controller : callable or mapping of str -> callable, optional
        ``controller(model) -> ctrl``, the controller built on each fitted model; or several
        candidates, ``{name: controller}``, in order of preference: every one that builds is
        validated on each fitted model, and the first to rank highest on the validation keys
        is that iteration's controller (history column ``controller``; it collects, and it is
        returned with its model). A candidate that fails to build on a model is skipped
        there, its error recorded (history column ``build_errors``, a LearnWarning at the end).
        Default :func:`~koopctl.learning.default_controllers`: ``LinearMPC`` at the longest
        horizon of 30, 25, 20, 15, 10 whose QP Hessian is conditioned within
        :data:`koopctl.controllers.ocp.CONDITION_LIMIT` (else 5), then ``LQR``.
    initial_episodes : int
        Episodes of the random actor (with OU noise) before the first fit, all run in full;
        with ``fill``, topped up to ``min(initial_episodes, episodes_per_iteration) * steps``
        transitions when they end early.
    iterations : int
        Closed-loop iterations after the first fit (0: the initial fit only); the most the
        run does, it may stop earlier (``max_env_samples``, ``time_limit``, ``patience``).
    episodes_per_iteration : int
        Training episodes of the noisy controller per iteration (with ``fill``: topped up to
        ``episodes_per_iteration * steps`` transitions when they end early). The default
        schedule spends its budget in many small iterations (8 of 5 episodes rather than 4 of
        10, the same transitions): every iteration is a validated candidate, and on the
        pendulum the learned models' quality varies from refit to refit more than it grows
        with the data, so more candidates find a better one (``docs/results/learning.md``).
    steps : int or None
        Steps per training episode (default 100; None: the env's time limit). The defaults,
        20 random episodes and 8 iterations of 5 controller episodes of 100 steps, are 6000
        transitions in all. Why 100 and not the pendulum's 200: ``docs/figures/learning``
        and the README's "Learning in closed loop".
    seed : int
        Seed of the learner: every training episode's env seed, actor and noise (see module notes).
    start : str
        Start of the training episodes, one of ``env.starts``.
    ou_theta, ou_sigma : float
        OU exploration noise added to the controller's input (θ mean reversion per step, σ
        per-step scale in half-widths of the bounds; stationary std σ / sqrt(1 − (1 − θ)²),
        0.38 half-widths at the defaults).
    initial_ou_theta, initial_ou_sigma : float
        The same for the initial random episodes (:func:`koopctl.collect`'s defaults).
    initial_policy : {"random", "uniform"}
        The initial episodes' base policy, as in :func:`koopctl.collect`: an untrained random
        actor (default) or uniform random inputs (the lander recipe's).
    initial_amplitude : float
        Reach of the initial episodes' base policy in (0, 1], as ``amplitude`` in
        :func:`koopctl.collect`: inputs span ``mid ± initial_amplitude * half`` of the bounds
        (default 1, all of them). A fraction keeps the random phase's data near the goal on a
        system that one full push throws far from it (with ``start="near_goal"``).
    evaluation : mapping of start -> seeds, optional
        Evaluation episodes after every fit, run without noise by :func:`koopctl.evaluate`;
        default :func:`default_evaluation` (pendulum: reset seeds 0–49 and hanging 0–19);
        ``{}`` for none. Never trained on, and never used to choose the returned model.
    evaluation_steps : int, optional
        Steps per evaluation and validation episode; default the env's time limit.
    validation : mapping of start -> seeds, optional
        Validation episodes after every fit, run like the evaluation; their success rate,
        solver-failure rate and mean return choose the returned model (and, when the latest
        controller mostly fails, the one that collects). Default :func:`default_validation`
        (reset seeds 5000–5019, hanging 5000–5009 where the preset has it). Must share no
        seed of a start with ``evaluation``; never trained on.
    max_env_samples : int, optional
        Budget of training transitions (``env_samples``): the iteration that reaches it is cut
        there and the run stops (``stop_reason="max_env_samples"``). Default: no budget.
    time_limit : float, optional
        Seconds of wall time (``wall_s``, cumulative over resumed runs, validation and
        evaluation included): an iteration starts only when the time so far plus the last
        iteration's duration fits (``stop_reason="time_limit"``). The first fit always runs.
    patience : int, optional
        Stop when ``patience`` iterations in a row have not produced a better iteration by the
        selection keys (success, failures, ``val_score``)
        (``stop_reason="patience"``). Default: run every iteration.
    fill : bool
        Top up an iteration whose episodes ended early with more episodes, to one closed-loop
        iteration's transitions, ``episodes_per_iteration * steps`` (the initial phase to
        ``min(initial_episodes, episodes_per_iteration) * steps``; module notes); default.
        False: exactly the given episodes. Either way a
        :class:`~koopctl.envs.ShortEpisodesWarning` says when most episodes terminated much
        earlier than ``steps`` (:func:`koopctl.collect`'s rule).
    out : path, optional
        Output folder: written after every iteration, resumed from when it exists.
    progress : bool
        A tqdm bar over iterations.
    figure : bool
        Write ``learning_curve.png`` into ``out`` at the end (needs ``out`` and evaluation).

    Returns
    -------
    LearningResult
        ``model`` and ``controller`` of the best iteration on validation, ``best_iteration``,
        ``stop_reason``, the full ``history``, ``warnings``.

    Warns
    -----
    LearnWarning
        When no closed-loop iteration ranked above the random phase's fit (iteration 0), when
        the returned controller mostly fails on validation (success below
        :data:`~koopctl.learning.MOSTLY_FAILING`), when the preset has no success test (the
        choice then rests on the return alone: ``kc.make_env(..., success=...)`` gives the
        generic preset one), or when candidate controllers failed to build on some iteration's
        model (history column ``build_errors``); each message names its remedies.

    Raises
    ------
    LearnError
        Bad arguments, validation seeds shared with the evaluation, an output folder written
        with other settings or in use; a first fit with fewer transitions than the model needs.
    ValueError
        An env whose training episodes all terminate at their first step (nothing to learn).
    """
    plan = _plan(env, model, controller, initial_episodes=initial_episodes, iterations=iterations,
                 episodes_per_iteration=episodes_per_iteration, steps=steps, seed=seed, start=start,
                 ou_theta=ou_theta, ou_sigma=ou_sigma, initial_ou_theta=initial_ou_theta,
                 initial_ou_sigma=initial_ou_sigma, initial_policy=initial_policy,
                 initial_amplitude=initial_amplitude, evaluation=evaluation,
                 evaluation_steps=evaluation_steps, validation=validation,
                 max_env_samples=max_env_samples, time_limit=time_limit, patience=patience, fill=fill)
    folder = None if out is None else _Folder(Path(out))
    if folder is not None:
        folder.open()
    try:
        state, meta = _start(plan, folder)
        stop = _iterate(plan, state, folder, progress)
        notes = _diagnose(plan, state)
        if folder is not None:
            meta["runs"][-1].update({"finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                     "stop_reason": stop[0], "stop_message": stop[1],
                                     "best_iteration": _best(state.rows), "warnings": notes})
            folder.write_meta(meta)
    finally:
        if folder is not None:
            folder.close()
    for note in notes:
        warnings.warn(note, LearnWarning, stacklevel=2)
    return _result(plan, state, stop, folder, figure, notes)


# ---------------------------------------------------------------------------------- the steps
@dataclass
class _Plan:
    """:func:`learn`'s arguments, checked, and what follows from them (read by every step)."""

    env: Any
    template: Any                 # the (first) KoopmanModel template or the DKRC trainer as given
    models: dict                  # name -> template, the model candidates in preference order
    controllers: dict             # name -> controller(model), the candidates in preference order
    trainer: Any                  # the warm-starting copy of a DKRC trainer, else None
    initial_episodes: int
    episodes_per_iteration: int
    steps: int
    seed: int
    start: str
    noise: tuple                  # ((θ, σ) of the random phase, (θ, σ) of the iterations)
    initial_policy: str
    initial_amplitude: float
    evaluation: dict
    validation: dict
    evaluation_steps: int
    fill: bool
    forbidden: frozenset          # env seeds training episodes must not draw
    settings: dict                # a folder's identity (learn.json "settings")
    stopping: dict                # the stopping settings (not part of the identity)


@dataclass
class _State:
    """What the loop has so far: the training episodes, one history row per finished
    iteration, the episode frames, the latest and the best model."""

    S: list = field(default_factory=list)
    U: list = field(default_factory=list)
    env_seeds: list = field(default_factory=list)
    ep_iter: list = field(default_factory=list)
    rows: list = field(default_factory=list)
    evals: list = field(default_factory=list)
    vals: list = field(default_factory=list)
    fitted: Any = None
    best_model: Any = None

    def dataset(self, plan: _Plan, keep: Optional[Sequence[int]] = None):
        """The training data (of the episodes ``keep``, default all) as a Dataset."""
        if keep is None:
            return _dataset(self.S, self.U, self.env_seeds, self.ep_iter, plan.env, plan.settings)
        return _dataset([self.S[k] for k in keep], [self.U[k] for k in keep],
                        [self.env_seeds[k] for k in keep], [self.ep_iter[k] for k in keep],
                        plan.env, plan.settings)


def _plan(env, model, controller, *, initial_episodes, iterations, episodes_per_iteration, steps,
          seed, start, ou_theta, ou_sigma, initial_ou_theta, initial_ou_sigma, initial_policy,
          initial_amplitude, evaluation, evaluation_steps, validation, max_env_samples, time_limit,
          patience, fill) -> _Plan:
    """Check every argument (raising :class:`LearnError` before any work) into a :class:`_Plan`."""
    from ..envs.episodes import _check_preset

    env = _check_preset(env)
    models = _check_models(_default_model() if model is None else model)
    template = next(iter(models.values()))
    controllers = _check_controllers(default_controllers(env) if controller is None else controller)
    try:
        initial_episodes = check_positive_int(initial_episodes, "initial_episodes")
        iterations = check_positive_int(iterations, "iterations", minimum=0)
        episodes_per_iteration = check_positive_int(episodes_per_iteration, "episodes_per_iteration")
        seed = check_positive_int(seed, "seed", minimum=0)
        steps = env.episode_length(steps)
        evaluation_steps = env.episode_length(evaluation_steps)
        env.check_start(start)
        if max_env_samples is not None:
            max_env_samples = check_positive_int(max_env_samples, "max_env_samples")
        if patience is not None:
            patience = check_positive_int(patience, "patience")
    except (TypeError, ValueError) as exc:
        raise LearnError(str(exc)) from None
    if time_limit is not None:
        try:
            time_limit = float(time_limit)
        except (TypeError, ValueError):
            raise LearnError(f"time_limit must be a number of seconds, got {time_limit!r}") from None
        if not (math.isfinite(time_limit) and time_limit > 0):
            raise LearnError(f"time_limit must be finite and > 0 seconds, got {time_limit}; "
                             "pass None for no limit")
    if not isinstance(fill, (bool, np.bool_)):
        raise LearnError(f"fill must be True or False, got {fill!r}")
    fill = bool(fill)
    for name, v in (("ou_theta", ou_theta), ("initial_ou_theta", initial_ou_theta)):
        if not 0.0 <= float(v) < 2.0:
            raise LearnError(f"{name} must be in [0, 2), got {v}")
    for name, v in (("ou_sigma", ou_sigma), ("initial_ou_sigma", initial_ou_sigma)):
        if not (math.isfinite(float(v)) and float(v) >= 0.0):
            raise LearnError(f"{name} must be finite and >= 0, got {v}")
    if initial_policy not in ("random", "uniform"):
        raise LearnError(f"initial_policy must be 'random' or 'uniform', got {initial_policy!r}")
    from ..envs.episodes import check_amplitude

    try:
        initial_amplitude = check_amplitude(initial_amplitude)
    except (TypeError, ValueError) as exc:
        raise LearnError(f"initial_{exc}") from None
    ev = _check_seeds(env, default_evaluation(env) if evaluation is None else evaluation,
                      "evaluation", allow_empty=True)
    val = _check_seeds(env, default_validation(env) if validation is None else validation,
                       "validation", allow_empty=False)
    for s in sorted(set(ev) & set(val)):
        shared = sorted(set(ev[s]) & set(val[s]))
        if shared:
            raise LearnError(f"validation and evaluation share {s!r} seeds {shared[:5]}"
                             f"{' ...' if len(shared) > 5 else ''}: the returned model would be "
                             "chosen on the evaluation episodes; pass validation= seeds disjoint "
                             "from evaluation=")
    settings = {
        "env": env.to_dict(),
        "model": (_describe_model(template) if _SINGLE_MODEL in models else
                  {k: _describe_model(m) for k, m in models.items()}),
        "controller": (_describe_controller(controller) if callable(controller) else
                       {k: _describe_controller(f) for k, f in controllers.items()}),
        "initial_episodes": initial_episodes,
        "episodes_per_iteration": episodes_per_iteration, "steps": steps, "seed": seed,
        "start": start, "ou_theta": float(ou_theta), "ou_sigma": float(ou_sigma),
        "initial_ou_theta": float(initial_ou_theta), "initial_ou_sigma": float(initial_ou_sigma),
        "initial_policy": initial_policy, "initial_amplitude": initial_amplitude,
        "evaluation": ev, "evaluation_steps": evaluation_steps,
        "validation": val, "fill": fill,
    }
    trainer = None
    if _is_dkrc(template):
        trainer = copy.deepcopy(template)
        trainer.warm_start = True
        trainer.progress = False
    return _Plan(
        env=env, template=template, models=models, controllers=controllers, trainer=trainer,
        initial_episodes=initial_episodes, episodes_per_iteration=episodes_per_iteration,
        steps=steps, seed=seed, start=start,
        noise=((float(initial_ou_theta), float(initial_ou_sigma)), (float(ou_theta), float(ou_sigma))),
        initial_policy=initial_policy, initial_amplitude=initial_amplitude, evaluation=ev,
        validation=val,
        evaluation_steps=evaluation_steps, fill=fill,
        forbidden=frozenset(ev.get(start, ())) | frozenset(val.get(start, ())),
        settings=settings,
        stopping={"iterations": iterations, "max_env_samples": max_env_samples,
                  "time_limit": time_limit, "patience": patience})


#: the name of a single ``controller=`` callable in the history's ``controller`` column
_SINGLE = "controller"


def _check_controllers(controller: Any) -> dict:
    """``controller=`` as ``{name: controller(model)}``: one callable, or a non-empty mapping."""
    if callable(controller):
        return {_SINGLE: controller}
    if not isinstance(controller, Mapping) or not controller:
        raise LearnError("controller must be callable as controller(model), or a non-empty mapping "
                         f"of name -> controller(model), got {type(controller).__name__}")
    for name, f in controller.items():
        if not isinstance(name, str) or not name:
            raise LearnError(f"controller names must be non-empty str, got {name!r}")
        if not callable(f):
            raise LearnError(f"controller {name!r} must be callable as controller(model), got "
                             f"{type(f).__name__}")
    return dict(controller)


#: the name of a single ``model=`` template in the history's ``model`` column
_SINGLE_MODEL = "model"


def _check_models(model: Any) -> dict:
    """``model=`` as ``{name: template}``: one unfitted KoopmanModel or DKRC, or a non-empty
    mapping of KoopmanModel templates (a DKRC trainer warm-starts from its own previous fit,
    so it is learned alone)."""
    from ..model import KoopmanModel

    if isinstance(model, KoopmanModel) or _is_dkrc(model):
        return {_SINGLE_MODEL: model}
    if not isinstance(model, Mapping):
        raise LearnError(f"model must be an unfitted koopctl.KoopmanModel or koopctl.DKRC, or a "
                         f"mapping of name -> KoopmanModel, got {type(model).__name__}")
    if not model:
        raise LearnError("model must be a non-empty mapping of name -> KoopmanModel; give one "
                         "template, or leave model=None for the default")
    for name, m in model.items():
        if not isinstance(name, str) or not name:
            raise LearnError(f"model names must be non-empty str, got {name!r}")
        if _is_dkrc(m):
            raise LearnError(f"model {name!r} is a DKRC trainer: it warm-starts from its own "
                             "previous fit, so it is learned alone; pass it as model=DKRC(...), "
                             "not among model candidates")
        if not isinstance(m, KoopmanModel):
            raise LearnError(f"model {name!r} must be an unfitted koopctl.KoopmanModel, got "
                             f"{type(m).__name__}")
    return dict(model)


def _chosen(candidates: Mapping[str, Any], row: Mapping, column: str) -> Any:
    """The candidate named in ``row[column]`` (the history's ``model`` or ``controller``; older
    rows without the column: the first)."""
    name = row.get(column)
    if not isinstance(name, str) or name not in candidates:
        name = next(iter(candidates))
    return candidates[name]


def _check_seeds(env, seeds: Any, name: str, allow_empty: bool) -> dict[str, list[int]]:
    """A start -> seeds mapping, validated: known starts, non-negative int seeds, none empty."""
    if not isinstance(seeds, Mapping):
        raise LearnError(f"{name} must be a mapping of start -> seeds, e.g. {{'reset': [0, 1]}}, "
                         f"got {type(seeds).__name__}")
    out = {}
    for k, v in seeds.items():
        try:
            env.check_start(str(k))
            out[str(k)] = [check_positive_int(s, f"{name} seed", minimum=0) for s in v]
        except (TypeError, ValueError) as exc:
            raise LearnError(f"{name}: {exc}") from None
        if not out[str(k)]:
            raise LearnError(f"{name} start {k!r} has no seeds; give seeds or leave the start out")
    if not out and not allow_empty:
        raise LearnError(f"{name} has no start: the returned model is chosen on it; give e.g. "
                         f"{{'reset': [5000, 5001, 5002]}} or leave {name}=None for the default")
    return out


def _start(plan: _Plan, folder: Optional[_Folder]) -> tuple[_State, dict]:
    """A fresh state, or the finished iterations of ``folder`` (settings checked, the models
    refitted or loaded) with this run appended to its ``learn.json``; returns (state, meta)."""
    state = _State()
    meta = {} if folder is None else folder.read_meta()
    if folder is None:
        return state, meta
    _check_settings(meta, plan.settings, folder.out)
    (state.rows, state.evals, state.vals, state.S, state.U, state.env_seeds, state.ep_iter,
     state.fitted, state.best_model) = _resume(folder.out, plan.trainer)
    if state.rows and state.fitted is None:  # a KoopmanModel template: refit on the data (deterministic)
        state.fitted, _ = _fit(_chosen(plan.models, state.rows[-1], "model"), None, state.dataset(plan), plan.env)
        b = _best(state.rows)
        keep = [k for k, i in enumerate(state.ep_iter) if i <= b]
        state.best_model = (state.fitted if b == state.rows[-1]["iteration"] else
                            _fit(_chosen(plan.models, state.rows[b], "model"), None, state.dataset(plan, keep),
                                 plan.env)[0])
    run = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"),
           "resumed_after": len(state.rows) - 1 if state.rows else None, **plan.stopping}
    meta = {"format": _FORMAT, "settings": plan.settings,
            "versions": _versions(), "runs": list(meta.get("runs", [])) + [run]}
    folder.write_meta(meta)
    return state, meta


def _iterate(plan: _Plan, state: _State, folder: Optional[_Folder], progress: bool) -> tuple[str, str]:
    """Run iterations until a stopping rule holds (checked before each one after the first);
    commit each to ``folder``; return the rule as (reason, message)."""
    from tqdm.auto import tqdm

    bar = tqdm(total=plan.stopping["iterations"] + 1, initial=len(state.rows),
               desc=f"learn {plan.env.env_id}", unit="iter", disable=not progress)
    try:
        while True:
            stop = _stop(state.rows, plan.stopping) if state.rows else None
            if stop is not None:
                return stop
            data, row_ev = _iteration(plan, state)
            if folder is not None:
                _commit(folder.out, data, state.fitted, state.best_model, plan.trainer,
                        state.rows, state.evals, state.vals)
            row = state.rows[-1]
            bar.set_postfix_str(f"samples {row['env_samples']}, val {row['val_score']:.0f}, "
                                + ", ".join(f"{s} {row_ev[f'return_{s}']:.0f}" for s in plan.evaluation))
            bar.update(1)
    finally:
        bar.close()


def _iteration(plan: _Plan, state: _State):
    """One iteration: collect, refit on all the data, validate and evaluate, append the history
    row (and make the model the best one when it ranks first). Returns (data, evaluation row)."""
    it = len(state.rows)
    wall0 = state.rows[-1]["wall_s"] if state.rows else 0.0
    t0 = time.perf_counter()
    behaviour, new, rets = _collect_step(plan, state, it)
    data = state.dataset(plan)
    t1 = time.perf_counter()
    fits, fit_data, errors = _fit_step(plan, data, it)
    t2 = time.perf_counter()
    (mname, state.fitted, name, ctrl, row_val, frames_val, fails_val, frames_all,
     build_errors) = _choose(plan, fits, it)
    errors.update(build_errors)
    t3 = time.perf_counter()
    row_ev, frames, fails = _episodes(plan.env, ctrl, plan.evaluation, plan.evaluation_steps, it, "")
    t4 = time.perf_counter()
    score, success, failure_rate = _pooled(frames_val)
    row = {"iteration": it, "episodes": len(state.S), "env_samples": data.n_transitions,
           "fit_samples": fit_data.n_transitions, "new_samples": new,
           "train_return": float(np.mean(rets)), "collect_s": round(t1 - t0, 3),
           "fit_s": round(t2 - t1, 3), "val_s": round(t3 - t2, 3),
           "eval_s": round(t4 - t3, 3), "wall_s": round(wall0 + (t4 - t0), 3),
           "n_lift": int(state.fitted.n_lift_), "solver_failures": fails + fails_val,
           "val_score": score, "val_success": success,
           "val_failure_rate": failure_rate, "collected_with": behaviour, "controller": name,
           "model": mname, "improved": True, "build_errors": json.dumps(errors) if errors else "",
           **row_ev, **row_val}
    state.rows.append(row)
    state.evals += frames
    state.vals += frames_all
    if _best(state.rows) == it:
        state.best_model = state.fitted
    else:
        row["improved"] = False
    return data, row_ev


def _fit_step(plan: _Plan, data, it: int):
    """The iteration's fits, one per model candidate: (``{name: fitted}``, the data fitted on,
    ``{name: "Type: message"}`` of the candidates that failed to fit and were skipped). A first
    fit on too few transitions for every candidate is a LearnError naming the learner's
    settings that give more (a later one cannot be: data only grows)."""
    fits, errors, fit_data, first = {}, {}, None, None
    for name, template in plan.models.items():
        try:
            fits[name], fit_data = _fit(template, plan.trainer, data, plan.env)
        except (KoopctlError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
            if len(plan.models) == 1:
                first = exc
                break
            first = exc if first is None else first
            errors[name] = " ".join(f"{type(exc).__name__}: {exc}".split())
    if fits:
        return fits, fit_data, errors
    if it != 0 or not isinstance(first, ShapeError) or "too few samples" not in str(first):
        raise first
    raise LearnError(
        f"the first fit on {plan.env.env_id} has {data.n_transitions} transitions from "
        f"{data.n_trajectories} random episodes (initial_episodes={plan.initial_episodes}, "
        f"steps={plan.steps}{', fill=True' if plan.fill else ', fill=False'}), too few for "
        f"the model: {first} In kc.learn: raise initial_episodes or steps (with fill=True the "
        f"random phase is topped up to min(initial_episodes, episodes_per_iteration) × steps "
        f"transitions), or pass a smaller model") from None


def _choose(plan: _Plan, fits: Mapping[str, Any], it: int):
    """Build every candidate controller on every fitted model candidate, validate each pair,
    and return the first pair to rank highest: (model name, model, controller name, controller,
    its row columns, its frames, its solver failures, the frames of every pair, the build
    errors). Pairs run in order, models outer, so a tie goes to the first model, then the
    first controller. A controller that fails to build is skipped (when there are other pairs)
    and its error recorded, ``{name: "Type: message"}`` (``"model/controller"`` with several
    model candidates; as JSON in the history's ``build_errors``, a LearnWarning at the end);
    the history's keys are the chosen pair's."""
    many_models = len(plan.models) > 1
    many = len(plan.controllers) > 1 or len(fits) > 1
    best, frames_all, errors = None, [], {}
    for mname, model in fits.items():
        for name, make in plan.controllers.items():
            label = f"{mname}/{name}" if many_models else name
            try:
                ctrl = make(model)
            except (KoopctlError, ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:
                if not many:
                    raise
                errors[label] = " ".join(f"{type(exc).__name__}: {exc}".split())
                continue
            row_val, frames_val, fails_val = _episodes(plan.env, ctrl, plan.validation,
                                                       plan.evaluation_steps, it, "val_")
            if len(plan.controllers) > 1:
                frames_val = [f.assign(controller=name) for f in frames_val]
            if many_models:
                frames_val = [f.assign(model=mname) for f in frames_val]
            frames_all += frames_val
            score, success, failure_rate = _pooled(frames_val)
            key = _key({"val_success": success, "val_failure_rate": failure_rate, "val_score": score})
            if best is None or key > best[0]:
                best = (key, mname, model, name, ctrl, row_val, frames_val, fails_val)
    if best is None:
        raise LearnError(f"no candidate controller builds on iteration {it}'s model"
                         f"{'s' if many_models else ''}: "
                         + "; ".join(f"{k}: {v}" for k, v in errors.items())
                         + "; give controller= candidates that build on it")
    return (*best[1:], frames_all, errors)


def _collect_step(plan: _Plan, state: _State, it: int) -> tuple[int, int, list]:
    """Iteration ``it``'s training episodes (random at 0, else the collecting controller with
    noise), appended to ``state``; returns (collecting iteration, new transitions, returns)."""
    from ..envs.episodes import ShortEpisodesWarning

    behaviour = -1 if it == 0 else _behaviour(state.rows)
    ctrl = None
    if it > 0:
        model = state.fitted if behaviour == state.rows[-1]["iteration"] else state.best_model
        ctrl = _chosen(plan.controllers, state.rows[behaviour], "controller")(model)
    n_ep = plan.initial_episodes if it == 0 else plan.episodes_per_iteration
    th, sg = plan.noise[0] if it == 0 else plan.noise[1]
    have = int(sum(u.shape[0] for u in state.U))
    budget = plan.stopping["max_env_samples"]
    left = None if budget is None else budget - have
    s_, u_, seeds_, rets, term = _collect(plan.env, ctrl, it, n_ep, plan.steps, plan.seed, plan.start,
                                          plan.forbidden, th, sg, plan.initial_policy,
                                          _fill_target(plan.fill, n_ep, plan.episodes_per_iteration,
                                                       plan.steps), left, plan.initial_amplitude)
    new = int(sum(u.shape[0] for u in u_))
    short = _short_message(plan.env, it, [u.shape[0] for u in u_], term, plan.steps, n_ep, plan.fill)
    if short is not None:  # stacklevel: the caller of learn (learn → _iterate → _iteration → here)
        warnings.warn(short, ShortEpisodesWarning, stacklevel=5)
    state.S += s_
    state.U += u_
    state.env_seeds += seeds_
    state.ep_iter += [it] * len(s_)
    return behaviour, new, rets


def _diagnose(plan: _Plan, state: _State) -> list[str]:
    """The LearnWarning messages of a finished run (see :class:`LearnWarning`)."""
    rows, env = state.rows, plan.env
    best = _best(rows)
    b = rows[best]
    notes = []
    success = float(b.get("val_success", math.nan))
    if not math.isfinite(success):
        notes.append(
            f"kc.learn on {env.env_id}: the preset has no success test, so the returned iteration "
            f"({best}, val_score {float(b['val_score']):.4g}) was chosen on the return alone and "
            "nothing checks that any controller does the task; give the preset one: "
            "kc.make_env(env_id, ..., success='survived') (the episode lasts the env's time "
            "limit) or success='module:function' (an importable success(states, infos) -> "
            "(bool, steps or None)) for the generic preset, or a subclass of kc.EnvPreset with "
            "that success method, registered with kc.envs.register_preset(env_id, cls)")
    if len(rows) > 1 and best == 0 and not success == 1.0:  # (all held from the start: no alarm)
        notes.append(
            f"kc.learn on {env.env_id}: no closed-loop iteration ranked above iteration 0 (the "
            f"fit on the random phase's data) in {len(rows) - 1} iterations, so the closed loop "
            "added nothing the validation can see; try more exploration (ou_sigma), training "
            "episodes that start near the goal (start='near_goal' where the preset offers it), "
            "another model (a smaller or linear lift) or controller, or more initial_episodes")
    failed = _build_failures(rows)
    if failed:
        notes.append(
            f"kc.learn on {env.env_id}: candidate controllers failed to build and were skipped "
            "(model candidates that failed to fit, too; history column build_errors): "
            + "; ".join(f"{name} on iteration(s) {', '.join(map(str, its))} (first: {text})"
                        for name, (its, text) in failed.items())
            + ". Fix or drop the candidate (controller={name: factory}), or check the model "
            "it failed on")
    if math.isfinite(success) and success < MOSTLY_FAILING:
        notes.append(
            f"kc.learn on {env.env_id}: the returned controller (iteration {best}, "
            f"{b.get('controller', _SINGLE)}) succeeded in {success:.0%} of the validation "
            "episodes; it mostly fails. Try other controllers (controller={name: factory}: "
            "candidates chosen on validation), another model (a goal-weighted fit, goal_width=), "
            "more iterations or data, training episodes that start near the goal "
            "(start='near_goal') with smaller random inputs (initial_amplitude=0.1), or a state "
            "without observation entries that are no state of the dynamics "
            "(kc.make_env(..., state_indices=...) for the generic preset)")
    return notes


def _build_failures(rows) -> dict:
    """``{candidate: ([iterations], first error text)}`` from the history's ``build_errors``."""
    out: dict = {}
    for r in rows:
        text = r.get("build_errors")
        if not isinstance(text, str) or not text:  # none, or a resumed row written before the column
            continue
        for name, err in json.loads(text).items():
            if name in out:
                out[name][0].append(int(r["iteration"]))
            else:
                out[name] = ([int(r["iteration"])], err)
    return out


def _result(plan: _Plan, state: _State, stop: tuple[str, str], folder: Optional[_Folder],
            figure: bool, notes: list) -> LearningResult:
    """The LearningResult of the best iteration (and the learning curve in ``folder``)."""
    import pandas as pd

    reason, message = stop
    history = pd.DataFrame(state.rows)
    history = history[[c for c in HISTORY_COLUMNS if c in history] +
                      [c for c in history if c not in HISTORY_COLUMNS]]
    evaluations = pd.concat(state.evals, ignore_index=True) if state.evals else pd.DataFrame()
    validation_rows = pd.concat(state.vals, ignore_index=True)
    data = state.dataset(plan)
    if folder is not None and figure and plan.evaluation:
        plot_learning_curves({"learner": history}, folder.out / "learning_curve.png",
                             starts=list(plan.evaluation), title=f"Closed-loop learning on {plan.env.env_id}")
    best = _best(state.rows)
    return LearningResult(state.best_model, data, history, evaluations,
                          _chosen(plan.controllers, state.rows[best], "controller")(state.best_model),
                          None if folder is None else folder.out, best_iteration=best,
                          stop_reason=reason, stop_message=message, validation=validation_rows,
                          last_model=state.fitted, warnings=list(notes))
