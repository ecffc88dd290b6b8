"""The learner's error type, result, history columns and constants, shared by its modules."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from .._validation import KoopctlError, KoopctlWarning
from ..data import Dataset

#: History columns before the per-start ``return_<start>``, ``std_<start>``, ``success_<start>``
#: (evaluation) and ``val_return_<start>``, ``val_success_<start>`` (validation).
HISTORY_COLUMNS = ["iteration", "episodes", "env_samples", "fit_samples", "new_samples", "train_return",
                   "collect_s", "fit_s", "val_s", "eval_s", "wall_s", "n_lift", "solver_failures",
                   "val_score", "val_success", "val_failure_rate", "collected_with", "controller",
                   "model", "improved", "build_errors"]

#: A controller "mostly fails" on validation below this success rate or above this solver-failure
#: rate; the next iteration then collects with the best iteration's controller (module notes).
MOSTLY_FAILING = 0.5

#: Why :func:`learn` stopped (``LearningResult.stop_reason``); see the module notes.
STOP_REASONS = ("iterations", "max_env_samples", "patience", "time_limit")

#: First seed of :func:`default_validation` (apart from evaluation seeds 0–49 and the studies' 1000+).
VALIDATION_SEED0 = 5000


class LearnError(KoopctlError, ValueError):
    """Arguments or an output folder that :func:`learn` cannot run with; raised before any work
    (or at the first fit, when its data is too small for the model)."""


class LearnWarning(KoopctlWarning):
    """A learning run whose result cannot be trusted to do the task: no closed-loop iteration
    ranked above the random phase's fit, the returned controller mostly fails on validation,
    the preset has no success test (the choice then rests on the return alone), or candidate
    controllers failed to build on some iteration's model (and were skipped). The messages
    are also in :attr:`LearningResult.warnings` and the folder's ``learn.json``."""


@dataclass
class LearningResult:
    """What :func:`learn` returns.

    Attributes
    ----------
    model : KoopmanModel
        The model of the best iteration on the validation episodes (:attr:`best_iteration`):
        with several model candidates, the one chosen on that iteration (history ``model``).
    data : Dataset
        Every training transition, in the order collected (``episode_ids`` count from 0;
        ``meta["env_seeds"]``, ``meta["iterations"]`` give each episode's env seed and iteration).
    history : pandas.DataFrame
        One row per iteration (0: the initial fit): ``iteration``, ``episodes`` (training
        episodes so far), ``env_samples`` (training transitions collected), ``fit_samples``
        (those ``env.prepare_data`` keeps, fitted on), ``new_samples``,
        ``train_return`` (mean return of this iteration's training episodes, noise included),
        ``collect_s``, ``fit_s``, ``eval_s``, ``wall_s`` (seconds; wall_s cumulative over
        iterations), ``n_lift``, ``solver_failures`` (evaluation and validation steps),
        ``val_s`` (validation seconds), ``val_score`` (mean return over the iteration's
        validation episodes), ``val_success`` (their success rate, NaN without a success
        test), ``val_failure_rate`` (their solver-failure rate), the three selection keys;
        ``collected_with`` (the iteration whose controller ran this iteration's training
        episodes, −1 for the random ones), ``controller`` (the name of the candidate controller
        chosen on this iteration's model: the one that ranks first on validation), ``model``
        (the name of the model candidate chosen with it, ``"model"`` for a single template),
        ``improved`` (whether the iteration ranks above every earlier one, iteration 0 always
        True), ``build_errors`` (the candidates that failed to build on this iteration's model,
        or model candidates that failed to fit, and were skipped, as JSON
        ``{name: "ErrorType: message"}``; empty when all built), per
        evaluation start ``return_<start>``
        (mean), ``std_<start>``, ``success_<start>`` (rate), and per validation start
        ``val_return_<start>``, ``val_success_<start>``.
    evaluations : pandas.DataFrame
        :func:`koopctl.evaluate`'s rows for every iteration and evaluation start, with ``iteration``.
    controller : callable
        The controller built on :attr:`model`.
    out : Path or None
        The output folder.
    best_iteration : int
        The iteration whose model is returned: the first to rank highest by
        (``val_success``, lower ``val_failure_rate``, ``val_score``) (module notes).
    stop_reason : str
        One of :data:`STOP_REASONS`.
    stop_message : str
        The same in a sentence, with the numbers.
    validation : pandas.DataFrame
        :func:`koopctl.evaluate`'s rows of the validation episodes, with ``iteration`` (and
        ``controller``, the candidate that ran them, when there is more than one candidate, and
        ``model``, when there is more than one model candidate).
    last_model : KoopmanModel
        The model of the last iteration (the one the loop would go on from; with several model
        candidates, the one chosen there).
    warnings : list of str
        The :class:`LearnWarning` messages of the run (empty when none was raised).
    """

    model: Any
    data: Dataset
    history: Any
    evaluations: Any
    controller: Any
    out: Optional[Path] = None
    best_iteration: int = 0
    stop_reason: str = "iterations"
    stop_message: str = ""
    validation: Any = None
    last_model: Any = None
    warnings: list = field(default_factory=list)
