"""Learning in closed loop: collect with the current controller, refit, validate, repeat; return the best.

:func:`learn` is the model-based learner's loop against a real gymnasium environment:

1. **initial data**: ``initial_episodes`` episodes of the random actor plus Ornstein–Uhlenbeck
   noise (the data :func:`koopctl.collect` gathers; ``initial_policy="uniform"`` for its
   uniform random inputs), and a first fit;
2. each **iteration**: ``episodes_per_iteration`` episodes of the current (latest) controller
   with OU exploration noise added to its input, ``u_t = clip(ctrl(x_t) + h ε_t, low, high)``
   (h the half-width of the bounds, ε_{t+1} = ε_t − θ ε_t + σ ξ_t, ξ_t ~ N(0, I), ε_0 = 0; the
   input applied, after clipping, is the one recorded; the preset's phases are not applied, as
   in :func:`koopctl.collect`); the transitions are added to the data and the model is refitted
   on all of it (a DKRC lift warm-started from its previous weights, ``DKRC(warm_start=True)``);
3. after the first fit and after every iteration, a **validation** of the controller without
   noise, by :func:`koopctl.evaluate`, on the validation seeds, and an **evaluation** the same
   way on the evaluation seeds. Neither is ever trained on.

**Which model is returned.** The model (and its controller) of the iteration that ranks first
on the validation episodes, by three keys in turn: the success rate (``val_success``, the
preset's success test over all validation episodes of the iteration, every start pooled; presets
without a test skip this key), then the solver-failure rate (``val_failure_rate``, failed solves
over the controller's steps; lower is better), then the mean return (``val_score``). A tie on
all three goes to the earlier iteration (fewer samples). Success comes first because a return
averages a few good episodes with a few falls: an iteration whose return is higher but which
fails on more starts is the worse controller to hand over. The evaluation episodes play no part
in that choice, so the evaluation columns of the returned iteration are an unbiased estimate of
what it does: validation and evaluation seeds must be disjoint, and training episodes never
draw either.

**Which controller collects.** Each iteration's training episodes are run by the latest
iteration's controller, unless that one *mostly fails* on validation (success rate below
:data:`MOSTLY_FAILING`, or more than that share of its solves failed) and the best iteration's
does not: then the best iteration's controller collects (``collected_with`` in the history;
−1 for the initial random episodes). A failing controller's episodes are falls from a few
states, with saturated inputs; refitting on them does not repair the model, while the best
controller's noisy episodes reach the task's region again. The model is still refitted on all
the data every iteration.

**Why it stopped** (``LearningResult.stop_reason``, and ``stop_reason`` in the folder's
``learn.json``): ``"iterations"`` (all ``iterations`` done), ``"max_env_samples"`` (the
transition budget is used up), ``"patience"`` (no validation improvement for ``patience``
iterations after the best), ``"time_limit"`` (the next iteration would not finish within
``time_limit`` seconds, judged by the last iteration's duration). The stopping settings are
checked before every iteration after the first; they are not part of a folder's identity, so
a finished run resumes with a larger budget, limit or patience, as with a larger ``iterations``.

**Transitions, not episodes.** Every iteration runs its episodes (``initial_episodes``, then
``episodes_per_iteration``) in full. With ``fill=True`` (default), when early terminations (a
lander crash, a fallen pole) leave an iteration short, more episodes follow until it holds one
closed-loop iteration's transitions, ``episodes_per_iteration × steps`` (the last one cut to the
count). The initial random episodes are topped up to the same amount,
``min(initial_episodes, episodes_per_iteration) × steps``, not to ``initial_episodes × steps``:
random episodes that end early all cover the first few steps after a reset, and filling them to
many times an iteration's data outweighs what the controller's episodes add in the task's region
(the cart-pole swing-up, where 60 asked random episodes became hundreds); one iteration's worth
still gives the first fit enough transitions where random episodes last only a few steps (the
inverted pendulum). Where episodes run their ``steps`` (the pendulum) nothing is added. With
``fill=False`` exactly the asked episodes are run. Either way a
:class:`~koopctl.envs.ShortEpisodesWarning` says when most of an iteration's episodes
terminated much earlier than ``steps`` (the rule of :func:`koopctl.collect`).
``max_env_samples`` caps the total: the iteration that reaches it is cut at it.

**Fitting through the preset.** Every fit is on ``env.prepare_data(data)``, the part of the data
the preset says a model should be fitted on, with u0 = ``env.equilibrium_input`` of that part
where the preset has an estimate: the lander's recipe (upright free flight, the hover input;
the data its random-data model lands with). For presets without these hooks (the pendulum, the
generic preset) that is all the data and the model's own u0. A ``KoopmanModel`` template given
an explicit ``u0`` keeps it. A DKRC trainer with a preset u0 trains its lift on the inputs
centred at u0 and the model is refitted with that u0 (``studies/lunar_lander.py``'s recipe).

``env_samples`` in the history is the number of transitions the learner collected for training,
all of them (validation and evaluation episodes are not counted, as the RL Zoo does not count
its evaluation episodes); ``fit_samples`` is the part ``env.prepare_data`` keeps, the
transitions the model was fitted on (equal to ``env_samples`` for presets without the hook).

**Seeds.** Training episode ``k`` of iteration ``i`` (iteration 0: the initial episodes) draws
everything from ``numpy.random.SeedSequence((seed, i, k))``: the env seed (32 bits, skipping any
evaluation or validation seed of the same start, so the sets are disjoint by construction), the
random actor's weights and the noise. The same arguments give the same run. The default
validation seeds (:func:`default_validation`) lie apart from the default evaluation seeds
(:func:`default_evaluation`) and from the seeds the studies evaluate on.

**Resumable folder** (``out=``), the pattern of :mod:`koopctl.sweep`: ``learn.json`` (settings,
versions, run history with each run's stopping settings, ``stop_reason`` and
``best_iteration``), ``data.npz`` (every training transition), ``evaluations.csv`` and
``validation.csv`` (one row per episode and iteration), ``history.csv`` (one row per finished
iteration: the commit record, rewritten atomically after the other files), ``model/`` (the
best model so far, the one returned; :func:`koopctl.load` reads it), ``last_model/`` (the
latest iteration's, which the loop goes on from), ``learning_curve.png``, and for DKRC
``dkrc_warm.pt`` (the trainer's weights, for the next warm start). Rerunning into the folder
resumes after the last finished iteration (an iteration interrupted half-way runs again, its
episodes and evaluation rows cut away), and gives the rows an uninterrupted run gives; a
larger ``iterations`` (or budget, limit, patience) extends a finished run. A resume with other
settings is refused, naming the setting (folders of format 1, written before validation
existed, are refused: use a new folder); a lock file keeps two learners out of one folder.
"""
from __future__ import annotations

import copy
import json
import math
import os
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Mapping, Optional, Sequence, Union

import numpy as np

from ._validation import KoopctlError, check_positive_int
from .data import Dataset

__all__ = ["learn", "LearningResult", "LearnError", "default_evaluation",
           "default_validation", "plot_learning_curves", "HISTORY_COLUMNS", "STOP_REASONS"]

_FORMAT = 2
#: History columns before the per-start ``return_<start>``, ``std_<start>``, ``success_<start>``
#: (evaluation) and ``val_return_<start>``, ``val_success_<start>`` (validation).
HISTORY_COLUMNS = ["iteration", "episodes", "env_samples", "fit_samples", "new_samples", "train_return",
                   "collect_s", "fit_s", "val_s", "eval_s", "wall_s", "n_lift", "solver_failures",
                   "val_score", "val_success", "val_failure_rate", "collected_with"]

#: A controller "mostly fails" on validation below this success rate or above this solver-failure
#: rate; the next iteration then collects with the best iteration's controller (module notes).
MOSTLY_FAILING = 0.5

#: Why :func:`learn` stopped (``LearningResult.stop_reason``); see the module notes.
STOP_REASONS = ("iterations", "max_env_samples", "patience", "time_limit")

#: First seed of :func:`default_validation` (apart from evaluation seeds 0–49 and the studies' 1000+).
VALIDATION_SEED0 = 5000


class LearnError(KoopctlError, ValueError):
    """Arguments or an output folder that :func:`learn` cannot run with; raised before any work."""


@dataclass
class LearningResult:
    """What :func:`learn` returns.

    Attributes
    ----------
    model : KoopmanModel
        The model of the best iteration on the validation episodes (:attr:`best_iteration`).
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
        episodes, −1 for the random ones), per evaluation start ``return_<start>``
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
        :func:`koopctl.evaluate`'s rows of the validation episodes, with ``iteration``.
    last_model : KoopmanModel
        The model of the last iteration (the one the loop would go on from).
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


# ---------------------------------------------------------------------------------- defaults
def default_evaluation(env) -> dict[str, list[int]]:
    """The evaluation seeds: reset seeds 0–49, and hanging seeds 0–19 where the preset has that start.

    ``"hanging"`` is the DKRC paper's swing-up start (the pendulum's); other presets get the
    50 reset seeds only.
    """
    ev = {"reset": list(range(50))}
    if "hanging" in env.starts:
        ev["hanging"] = list(range(20))
    return ev


def default_validation(env, reset: int = 20, hanging: int = 10) -> dict[str, list[int]]:
    """The validation seeds: reset seeds 5000 … 5000 + reset − 1, and as many hanging seeds
    (``hanging`` of them) where the preset has that start.

    Disjoint from :func:`default_evaluation` (0–49) and from the seeds the studies and the
    README evaluate on (1000 onwards, below 5000), so a final evaluation there stays held out.

    Parameters
    ----------
    env : EnvPreset
    reset, hanging : int
        Number of reset and hanging seeds (>= 1 reset; hanging 0 for none).

    Returns
    -------
    dict of str -> list of int
    """
    reset = check_positive_int(reset, "reset")
    hanging = check_positive_int(hanging, "hanging", minimum=0)
    val = {"reset": list(range(VALIDATION_SEED0, VALIDATION_SEED0 + reset))}
    if "hanging" in env.starts and hanging:
        val["hanging"] = list(range(VALIDATION_SEED0, VALIDATION_SEED0 + hanging))
    return val


def _default_model():
    from .dictionaries import Polynomial
    from .model import KoopmanModel

    return KoopmanModel(Polynomial(2), form="bilinear")


_DEFAULT_HORIZONS = (30, 25, 20, 15, 10, 5)


def _default_controller(env) -> Callable[[Any], Any]:
    """``LinearMPC(model, L, env.Q, env.R, env.action_bounds)`` at the longest L of
    :data:`_DEFAULT_HORIZONS` whose condensed Hessian is conditioned within
    :data:`~koopctl.controllers.ocp.CONDITION_LIMIT`.

    A lift with unstable modes makes the Hessian grow like ρ(A)^{2L}; past the limit the QP is
    not positive definite in double precision and most solves fail (on InvertedPendulum-v5 the
    refits' bilinear QP at L = 30 failed 67–93 % of its solves; see the issue-17 notes). The
    horizon then shortens with the model, never per environment. A QP that is within the limit
    only after its pre-stabilisation (``qp.prestabilised``) does not count: it solves, but on
    those refits its long plans held the pole in fewer validation episodes than the shorter
    horizon's (learner findings of issue 17), so the horizon keeps following the open-loop
    conditioning.
    """
    from .controllers import LinearMPC
    from .controllers.ocp import CONDITION_LIMIT
    from ._validation import ConditioningWarning

    def controller(model):
        for L in _DEFAULT_HORIZONS[:-1]:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConditioningWarning)
                ctrl = LinearMPC(model, L, env.Q, env.R, env.action_bounds)
            qp = ctrl.qp
            if qp.condition_number <= CONDITION_LIMIT and not getattr(qp, "prestabilised", False):
                return ctrl
        return LinearMPC(model, _DEFAULT_HORIZONS[-1], env.Q, env.R, env.action_bounds)

    controller.__qualname__ = ("LinearMPC(model, L, env.Q, env.R, env.action_bounds), L the longest of "
                               f"{_DEFAULT_HORIZONS} conditioned within 1e10 without pre-stabilisation")
    return controller


# ---------------------------------------------------------------------------------- episodes
def _episode_seed(seed: int, iteration: int, k: int, forbidden: frozenset) -> tuple[int, Any]:
    """(env seed, numpy Generator) of training episode k of ``iteration``; env seed not in ``forbidden``."""
    ss = np.random.SeedSequence((seed, iteration, k))
    words = ss.generate_state(8, dtype=np.uint32)
    env_seed = next((int(w) for w in words if int(w) not in forbidden), None)
    if env_seed is None:  # pragma: no cover - 8 draws from 2**32 all among the evaluation seeds
        raise LearnError(f"no training env seed outside the evaluation seeds for {(seed, iteration, k)}")
    return env_seed, np.random.default_rng(ss)


def _noisy(ctrl: Callable, env, rng, theta: float, sigma: float) -> Callable:
    """``clip(ctrl(x) + h ε, low, high)`` with OU noise ε (in half-widths h of the bounds)."""
    from ._validation import as_1d

    low, high = env.action_bounds
    half = 0.5 * (high - low)
    m = env.n_input
    eps = np.zeros(m)

    def policy(x):
        nonlocal eps
        u = as_1d(ctrl(x), "controller output", size=m) + half * eps
        eps = eps - theta * eps + sigma * rng.standard_normal(m)
        return np.clip(u, low, high)

    return policy


def _collect(env, ctrl, iteration: int, episodes: int, steps: int, seed: int, start: str,
             forbidden: frozenset, theta: float, sigma: float, initial_policy: str = "random",
             target: Optional[int] = None, budget: Optional[int] = None):
    """Training episodes of one iteration: (states, inputs, env seeds, returns, terminated).

    ``episodes`` episodes, then (``target``, the fill) more episodes until ``target``
    transitions are in (the last one cut to the count). ``budget`` (transitions left) caps all.
    """
    from .envs import rollout
    from .envs.episodes import _FIRST_STEP_LIMIT, _check_not_all_first_step, _episode_policy

    S, U, seeds, returns, term = [], [], [], [], []
    n = 0
    k = 0
    while k < episodes or (target is not None and n < target):
        if budget is not None and n >= budget:
            break
        env_seed, rng = _episode_seed(seed, iteration, k, forbidden)
        k += 1
        if ctrl is None:  # the initial episodes: kc.collect's random actor and OU noise
            pol = _episode_policy(initial_policy, rng, env, theta, sigma)
        else:
            if callable(getattr(ctrl, "reset", None)):
                ctrl.reset()
            pol = _noisy(ctrl, env, rng, theta, sigma)
        T = steps if k <= episodes else min(steps, target - n)  # a top-up episode is cut to the target
        if budget is not None:
            T = min(T, budget - n)
        out = rollout(env, pol, env_seed, steps=T, start=start, phases=False)
        S.append(out["states"])
        U.append(out["inputs"])
        seeds.append(env_seed)
        returns.append(float(out["rewards"].sum()))
        term.append(bool(out["terminated"]))
        n += out["inputs"].shape[0]
        if k == _FIRST_STEP_LIMIT:
            _check_not_all_first_step(env, [u.shape[0] for u in U], term, start, steps)
    if k < _FIRST_STEP_LIMIT:
        _check_not_all_first_step(env, [u.shape[0] for u in U], term, start, steps)
    return S, U, seeds, returns, term


def _fill_target(fill: bool, episodes: int, episodes_per_iteration: int, steps: int) -> Optional[int]:
    """Transitions an iteration of ``episodes`` episodes is topped up to (None: no fill): one
    closed-loop iteration's worth, ``min(episodes, episodes_per_iteration) * steps`` (module notes)."""
    return min(episodes, episodes_per_iteration) * steps if fill else None


# ---------------------------------------------------------------------------------- fitting
def _is_dkrc(model) -> bool:
    from .dkrc import DKRC

    return isinstance(model, DKRC)


def _fit(template, trainer, data: Dataset, env):
    """Fit a fresh copy of a KoopmanModel template, or the (warm-started) DKRC trainer.

    On ``env.prepare_data(data)``, with u0 = ``env.equilibrium_input`` of it where the preset
    has one (see the module notes). Returns (model, the data it was fitted on).
    """
    from .model import KoopmanModel

    fit_data = env.prepare_data(data)
    u0 = env.equilibrium_input(fit_data)
    if trainer is not None:
        if u0 is None:
            return trainer.fit(fit_data, None, goal=env.goal), fit_data
        u0 = np.asarray(u0, dtype=np.float64)
        centred = Dataset.from_trajectories(fit_data.states, [u - u0 for u in fit_data.inputs],
                                            meta=fit_data.meta)
        lift = trainer.fit(centred, None, goal=env.goal)
        meta = {**lift.meta_, "u0_source": "env.equilibrium_input of env.prepare_data(data)",
                "trained_u0": np.asarray(trainer.u0_).tolist()}
        model = KoopmanModel(lift.dictionary, ridge=trainer.ridge, u0=u0,
                             goal_width=trainer.goal_width, weight_floor=trainer.weight_floor,
                             form=trainer.form).fit(fit_data, env.goal, meta=meta)
        return model, fit_data
    model = copy.deepcopy(template)
    if u0 is not None and model.u0 is None:
        model.u0 = np.asarray(u0, dtype=np.float64)
    return model.fit(fit_data, goal=env.goal), fit_data


def _describe_model(model) -> str:
    if _is_dkrc(model):
        p = model.get_params()
        p.pop("num_threads", None)
        return "DKRC(" + json.dumps(p, sort_keys=True) + ")"
    return repr(model)


def _describe_controller(controller) -> str:
    return getattr(controller, "__qualname__", None) or repr(controller)


# ---------------------------------------------------------------------------------- the folder
def _atomic_write(path: Path, data: bytes) -> None:
    from .sweep import _atomic_write as write

    write(path, data)


class _Folder:
    def __init__(self, out: Path):
        self.out = out
        self._lock = None

    def open(self) -> None:
        self.out.mkdir(parents=True, exist_ok=True)
        from .io import lock_folder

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
_ADDED_SETTINGS = {"initial_policy": "random", "validation": None, "fill": False}


def _check_settings(old: dict, new: dict, out: Path) -> None:
    fmt = old.get("format", 1)
    old = old.get("settings")
    if old is None:
        return
    if fmt < _FORMAT:
        raise LearnError(f"{out} was written by an older learner (folder format {fmt}, without "
                         f"validation episodes); it cannot be resumed: use a new output folder")
    old = {**_ADDED_SETTINGS, **old}
    new = json.loads(json.dumps(new, default=str))
    diff = [k for k in sorted(set(old) | set(new)) if old.get(k) != new.get(k)]
    if diff:
        k = diff[0]
        raise LearnError(f"{out} holds a run with {k}={old.get(k)!r}, this one has {k}={new.get(k)!r} "
                         f"(differing settings: {', '.join(diff)}); resume only with the same "
                         f"settings, or use a new output folder")


def _csv_bytes(df) -> bytes:
    return df.to_csv(index=False, lineterminator="\n").encode()


# ---------------------------------------------------------------------------------- learn
def learn(
    env: Any,
    model: Any = None,
    controller: Optional[Callable[[Any], Any]] = None,
    initial_episodes: int = 20,
    iterations: int = 4,
    episodes_per_iteration: int = 10,
    steps: Optional[int] = 100,
    seed: int = 0,
    start: str = "reset",
    ou_theta: float = 0.15,
    ou_sigma: float = 0.2,
    initial_ou_theta: float = 0.15,
    initial_ou_sigma: float = 0.2,
    initial_policy: str = "random",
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
    model : KoopmanModel or DKRC, optional
        The model to learn, unfitted: a :class:`~koopctl.KoopmanModel` template (a fresh copy is
        fitted on all the data every iteration) or a :class:`~koopctl.DKRC` trainer (a copy with
        ``warm_start=True`` is refitted every iteration, starting from its previous weights; it
        trains on all the data and stops early on it). "All the data" is
        ``env.prepare_data`` of it, with the preset's u0 where it has one (module notes).
        Default ``KoopmanModel(Polynomial(2), form="bilinear")``.
    controller : callable, optional
        ``controller(model) -> ctrl``, the controller built on each fitted model. Default
        ``LinearMPC(model, L, env.Q, env.R, env.action_bounds)`` with L the longest of
        30, 25, 20, 15, 10 whose QP Hessian is conditioned within
        :data:`koopctl.controllers.ocp.CONDITION_LIMIT` (else 5): a lift with unstable modes
        makes longer QPs unsolvable (``result.controller.ocp.horizon`` is the one chosen).
    initial_episodes : int
        Episodes of the random actor (with OU noise) before the first fit, all run in full;
        with ``fill``, topped up to ``min(initial_episodes, episodes_per_iteration) * steps``
        transitions when they end early.
    iterations : int
        Closed-loop iterations after the first fit (0: the initial fit only); the most the
        run does, it may stop earlier (``max_env_samples``, ``time_limit``, ``patience``).
    episodes_per_iteration : int
        Training episodes of the noisy controller per iteration (with ``fill``: topped up to
        ``episodes_per_iteration * steps`` transitions when they end early).
    steps : int or None
        Steps per training episode (default 100; None: the env's time limit). The defaults,
        20 random episodes and 4 iterations of 10 controller episodes of 100 steps, are 6000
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
        ``stop_reason``, the full ``history``.

    Raises
    ------
    LearnError
        Bad arguments, validation seeds shared with the evaluation, an output folder written
        with other settings or in use.
    ValueError
        An env whose training episodes all terminate at their first step (nothing to learn).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    from .envs.episodes import ShortEpisodesWarning, _check_preset

    env = _check_preset(env)
    template = _default_model() if model is None else model
    from .model import KoopmanModel

    if not (isinstance(template, KoopmanModel) or _is_dkrc(template)):
        raise LearnError(f"model must be an unfitted koopctl.KoopmanModel or koopctl.DKRC, got "
                         f"{type(template).__name__}")
    make_ctrl = _default_controller(env) if controller is None else controller
    if not callable(make_ctrl):
        raise LearnError(f"controller must be callable as controller(model), got {type(make_ctrl).__name__}")
    try:
        initial_episodes = check_positive_int(initial_episodes, "initial_episodes")
        iterations = check_positive_int(iterations, "iterations", minimum=0)
        episodes_per_iteration = check_positive_int(episodes_per_iteration, "episodes_per_iteration")
        seed = check_positive_int(seed, "seed", minimum=0)
        steps = env._episode_steps(steps)
        evaluation_steps = env._episode_steps(evaluation_steps)
        env._check_start(start)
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
    forbidden = frozenset(ev.get(start, ())) | frozenset(val.get(start, ()))
    settings = {
        "env": env.to_dict(), "model": _describe_model(template),
        "controller": _describe_controller(make_ctrl), "initial_episodes": initial_episodes,
        "episodes_per_iteration": episodes_per_iteration, "steps": steps, "seed": seed,
        "start": start, "ou_theta": float(ou_theta), "ou_sigma": float(ou_sigma),
        "initial_ou_theta": float(initial_ou_theta), "initial_ou_sigma": float(initial_ou_sigma),
        "initial_policy": initial_policy, "evaluation": ev, "evaluation_steps": evaluation_steps,
        "validation": val, "fill": fill,
    }
    stopping = {"iterations": iterations, "max_env_samples": max_env_samples,
                "time_limit": time_limit, "patience": patience}
    trainer = None
    if _is_dkrc(template):
        trainer = copy.deepcopy(template)
        trainer.warm_start = True
        trainer.progress = False

    folder = None if out is None else _Folder(Path(out))
    S: list = []
    U: list = []
    env_seeds: list[int] = []
    ep_iter: list[int] = []
    rows: list[dict] = []
    evals: list = []
    vals: list = []
    fitted = best_model = None
    if folder is not None:
        folder.open()
    try:
        meta = {} if folder is None else folder.read_meta()
        if folder is not None:
            _check_settings(meta, settings, folder.out)
            rows, evals, vals, S, U, env_seeds, ep_iter, fitted, best_model = _resume(folder.out, trainer)
            if rows and fitted is None:  # a KoopmanModel template: refit on the data (deterministic)
                data = _dataset(S, U, env_seeds, ep_iter, env, settings)
                fitted, _ = _fit(template, None, data, env)
                b = _best(rows)
                keep = [k for k, i in enumerate(ep_iter) if i <= b]
                best_model = fitted if b == rows[-1]["iteration"] else _fit(
                    template, None, _dataset([S[k] for k in keep], [U[k] for k in keep],
                                             [env_seeds[k] for k in keep], [ep_iter[k] for k in keep],
                                             env, settings), env)[0]
            run = {"started": time.strftime("%Y-%m-%dT%H:%M:%S"), "resumed_after": len(rows) - 1
                   if rows else None, **stopping}
            meta = {"format": _FORMAT, "settings": settings,
                    "versions": _versions(), "runs": list(meta.get("runs", [])) + [run]}
            folder.write_meta(meta)
        wall0 = rows[-1]["wall_s"] if rows else 0.0
        bar = tqdm(total=iterations + 1, initial=len(rows), desc=f"learn {env.env_id}",
                   unit="iter", disable=not progress)
        try:
            while True:
                it = len(rows)
                stop = _stop(rows, stopping) if rows else None
                if stop is not None:
                    break
                t0 = time.perf_counter()
                behaviour = -1 if it == 0 else _behaviour(rows)
                ctrl = (None if it == 0 else
                        make_ctrl(fitted if behaviour == rows[-1]["iteration"] else best_model))
                n_ep = initial_episodes if it == 0 else episodes_per_iteration
                th, sg = ((initial_ou_theta, initial_ou_sigma) if it == 0 else (ou_theta, ou_sigma))
                have = int(sum(u.shape[0] for u in U))
                left = None if max_env_samples is None else max_env_samples - have
                s_, u_, seeds_, rets, term = _collect(env, ctrl, it, n_ep, steps, seed, start,
                                                      forbidden, float(th), float(sg),
                                                      initial_policy,
                                                      _fill_target(fill, n_ep, episodes_per_iteration,
                                                                   steps), left)
                new = int(sum(u.shape[0] for u in u_))
                short = _short_message(env, it, [u.shape[0] for u in u_], term, steps, n_ep, fill)
                if short is not None:
                    warnings.warn(short, ShortEpisodesWarning, stacklevel=2)
                S += s_
                U += u_
                env_seeds += seeds_
                ep_iter += [it] * len(s_)
                data = _dataset(S, U, env_seeds, ep_iter, env, settings)
                t1 = time.perf_counter()
                fitted, fit_data = _fit(template, trainer, data, env)
                t2 = time.perf_counter()
                ctrl = make_ctrl(fitted)
                row_val, frames_val, fails_val = _episodes(env, ctrl, val, evaluation_steps, it, "val_")
                t3 = time.perf_counter()
                row_ev, frames, fails = _episodes(env, ctrl, ev, evaluation_steps, it, "")
                t4 = time.perf_counter()
                score, success, failure_rate = _pooled(frames_val)
                row = {"iteration": it, "episodes": len(S), "env_samples": data.n_transitions,
                       "fit_samples": fit_data.n_transitions, "new_samples": new,
                       "train_return": float(np.mean(rets)), "collect_s": round(t1 - t0, 3),
                       "fit_s": round(t2 - t1, 3), "val_s": round(t3 - t2, 3),
                       "eval_s": round(t4 - t3, 3), "wall_s": round(wall0 + (t4 - t0), 3),
                       "n_lift": int(fitted.n_lift_), "solver_failures": fails + fails_val,
                       "val_score": score, "val_success": success,
                       "val_failure_rate": failure_rate, "collected_with": behaviour,
                       **row_ev, **row_val}
                wall0 = row["wall_s"]
                rows.append(row)
                evals += frames
                vals += frames_val
                if _best(rows) == it:
                    best_model = fitted
                if folder is not None:
                    _commit(folder.out, data, fitted, best_model, trainer, rows, evals, vals)
                bar.set_postfix_str(f"samples {row['env_samples']}, val {row['val_score']:.0f}, "
                                    + ", ".join(f"{s} {row_ev[f'return_{s}']:.0f}" for s in ev))
                bar.update(1)
        finally:
            bar.close()
        reason, message = stop
        best = _best(rows)
        if folder is not None:
            meta["runs"][-1].update({"finished": time.strftime("%Y-%m-%dT%H:%M:%S"),
                                     "stop_reason": reason, "stop_message": message,
                                     "best_iteration": best})
            folder.write_meta(meta)
    finally:
        if folder is not None:
            folder.close()
    history = pd.DataFrame(rows)
    history = history[[c for c in HISTORY_COLUMNS if c in history] +
                       [c for c in history if c not in HISTORY_COLUMNS]]
    evaluations = pd.concat(evals, ignore_index=True) if evals else pd.DataFrame()
    validation_rows = pd.concat(vals, ignore_index=True)
    data = _dataset(S, U, env_seeds, ep_iter, env, settings)
    if folder is not None and figure and ev:
        plot_learning_curves({"learner": history}, folder.out / "learning_curve.png",
                             starts=list(ev), title=f"Closed-loop learning on {env.env_id}")
    return LearningResult(best_model, data, history, evaluations, make_ctrl(best_model),
                          None if folder is None else folder.out, best_iteration=best,
                          stop_reason=reason, stop_message=message, validation=validation_rows,
                          last_model=fitted)


def _check_seeds(env, seeds: Any, name: str, allow_empty: bool) -> dict[str, list[int]]:
    """A start -> seeds mapping, validated: known starts, non-negative int seeds, none empty."""
    if not isinstance(seeds, Mapping):
        raise LearnError(f"{name} must be a mapping of start -> seeds, e.g. {{'reset': [0, 1]}}, "
                         f"got {type(seeds).__name__}")
    out = {}
    for k, v in seeds.items():
        try:
            env._check_start(str(k))
            out[str(k)] = [check_positive_int(s, f"{name} seed", minimum=0) for s in v]
        except (TypeError, ValueError) as exc:
            raise LearnError(f"{name}: {exc}") from None
        if not out[str(k)]:
            raise LearnError(f"{name} start {k!r} has no seeds; give seeds or leave the start out")
    if not out and not allow_empty:
        raise LearnError(f"{name} has no start: the returned model is chosen on it; give e.g. "
                         f"{{'reset': [5000, 5001, 5002]}} or leave {name}=None for the default")
    return out


def _episodes(env, ctrl, seeds: Mapping[str, list], steps: int, it: int, prefix: str):
    """Noise-free episodes on ``seeds`` by koopctl.evaluate: (row columns, frames, solver failures)."""
    from .envs import evaluate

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


def _short_message(env, it: int, lengths: list, term: list, steps: int, episodes: int,
                   fill: bool) -> Optional[str]:
    """The ShortEpisodesWarning text, by :func:`koopctl.collect`'s rule: most episodes terminated,
    after fewer than ``SHORT_EPISODE_FRACTION * steps`` steps on average."""
    from .envs.episodes import short_episodes

    short = short_episodes(lengths, term, steps)
    if short is None:
        return None
    n_ended, mean = short
    size = (f"fill=True ran {len(lengths)} episodes for the {sum(lengths)} transitions" if fill
            else f"the iteration has {sum(lengths)} transitions instead of {episodes * steps}; "
                 "fill=True runs more episodes until the count is reached")
    return (f"learn on {env.env_id}, iteration {it}: {n_ended} of {len(lengths)} training "
            f"episodes terminated early, after {mean:.1f} steps on average of steps={steps}; "
            f"{size}. The data covers only the first steps after each reset; the closed-loop "
            "iterations, or start='near_goal' where the preset offers it, reach further")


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


def _dataset(S, U, env_seeds, ep_iter, env, settings) -> Dataset:
    meta = {"env": env.to_dict(), "seed": settings["seed"], "policy": "closed-loop learner",
            "start": settings["start"], "episodes": len(S), "steps": settings["steps"],
            "state_names": list(env.state_names), "input_names": list(env.input_names),
            "env_seeds": list(env_seeds), "iterations": list(ep_iter)}
    return Dataset.from_trajectories(S, U, meta=meta)


def _versions() -> dict:
    from .io import package_versions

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

        from .io import load

        warm = torch.load(out / "dkrc_warm.pt", weights_only=False)
        trainer.network_, trainer.shift_, trainer.scale_, trainer.u0_ = (
            warm["network"], warm["shift"], warm["scale"], warm["u0"])
        fitted = load(out / "last_model")
        best_model = fitted if _best(rows) == int(last["iteration"]) else load(out / "model")
    return (rows, frames("evaluations.csv"), frames("validation.csv"), S, U, env_seeds, ep_iter,
            fitted, best_model)


# ---------------------------------------------------------------------------------- figure
def plot_learning_curves(curves: Mapping[str, Any], path: Union[str, os.PathLike],
                         starts: Optional[Sequence[str]] = None, title: Optional[str] = None,
                         references: Optional[Mapping[str, float]] = None) -> Path:
    """Return (and success rate) against environment samples, one panel per evaluation start.

    Parameters
    ----------
    curves : mapping of label -> DataFrame
        Histories with ``env_samples`` and ``return_<start>`` (and optionally
        ``success_<start>``) columns: :attr:`LearningResult.history`, or an RL learner's
        evaluation during training in the same columns.
    path : path-like
        PNG to write.
    starts : sequence of str, optional
        The starts to plot (default: every ``return_<start>`` column of the first curve).
    references : mapping of label -> float, optional
        Horizontal reference lines (e.g. a target return) drawn on the first panel.
    """
    from .plots import _plt, _save

    plt = _plt()
    first = next(iter(curves.values()))
    if starts is None:
        starts = [c[len("return_"):] for c in first.columns if c.startswith("return_")]
    fig, axes = plt.subplots(2, len(starts), figsize=(5.2 * len(starts), 6.4), sharex=True,
                             squeeze=False)
    for j, s in enumerate(starts):
        ax, ax2 = axes[0, j], axes[1, j]
        for label, h in curves.items():
            if f"return_{s}" not in h:
                continue
            line, = ax.plot(h["env_samples"], h[f"return_{s}"], marker="o", ms=3.5, lw=1.6,
                            label=label)
            if f"success_{s}" in h:
                ax2.plot(h["env_samples"], 100 * h[f"success_{s}"], marker="o", ms=3.5, lw=1.6,
                         color=line.get_color(), label=label)
        if j == 0:
            for name, v in (references or {}).items():
                ax.axhline(v, color="k", ls="--", lw=1.0)
                ax.annotate(name, (ax.get_xlim()[0], v), fontsize=7, va="bottom")
        ax.set_title(f"start '{s}'")
        ax.set_ylabel("mean evaluation return")
        ax2.set_ylabel("success rate (%)")
        ax2.set_xlabel("environment samples (training transitions)")
        ax2.set_ylim(-5, 105)
        for a in (ax, ax2):
            a.grid(True, alpha=0.3)
    axes[0, -1].legend(fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
