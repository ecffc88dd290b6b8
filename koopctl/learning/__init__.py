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

**Which controller, on each model.** ``controller=`` may name several candidates,
``{name: controller(model)}`` (default :func:`default_controllers`: the LinearMPC of the
conditioning rule, then the LQR). Every candidate that builds on an iteration's model runs the
validation episodes; the first to rank highest by the same three keys is that iteration's
controller (history column ``controller``; ``validation.csv`` holds every candidate's
episodes, with a ``controller`` column), and the iteration's keys, evaluation, hand-over and
return are its. The horizon and the controller are thus measured on each fitted model rather
than set by a rule: a lift can be well conditioned at a long horizon yet predict badly over it
(its plans fall) while its goal linearisation holds (the inverted-pendulum notes of issue 17).
A single callable is one candidate (the run is as before).

**Which model, on each iteration.** ``model=`` may also name several KoopmanModel templates,
``{name: template}`` (an unweighted and a goal-weighted fit, two dictionaries): each is fitted on
all the data every iteration, and every (model, controller) pair runs the validation episodes;
the first pair to rank highest (models outer, controllers inner) is the iteration's (history
columns ``model`` and ``controller``), the same way a controller is chosen on one model. Which
fit serves a system is then measured rather than set for it (a goal-weighted fit that a hold
task needs costs a swing-up task its multi-step predictions far from the goal; the learngw
notes of issue 17). A DKRC trainer, which warm-starts from its own previous fit, is learned
alone.

**Which controller collects.** Each iteration's training episodes are run by the latest
iteration's controller, unless that one *mostly fails* on validation (success rate below
:data:`MOSTLY_FAILING`, or more than that share of its solves failed) and the best iteration's
does not: then the best iteration's controller collects (``collected_with`` in the history;
−1 for the initial random episodes). A failing controller's episodes are falls from a few
states, with saturated inputs; refitting on them does not repair the model, while the best
controller's noisy episodes reach the task's region again. The model is still refitted on all
the data every iteration.

**When the result cannot be trusted** a :class:`LearnWarning` says so at the end of the run,
naming remedies (the messages are also in :attr:`LearningResult.warnings` and in the folder's
``learn.json`` run record): no closed-loop iteration ranked above iteration 0, the fit on the
random phase's data (the history's ``improved`` column is False after row 0), unless that one
already succeeded on every validation episode; the returned
controller succeeded in fewer than :data:`MOSTLY_FAILING` of the validation episodes; the preset
has no success test (``val_success`` NaN: the choice rests on the return alone, which cannot
tell a controller that does the task from one that does not).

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

**Modules.** :mod:`~koopctl.learning.loop` (:func:`learn`, in named steps),
:mod:`~koopctl.learning.exploration` (the training episodes, their seeds and noise, the fill),
:mod:`~koopctl.learning.fitting` (each iteration's fit), :mod:`~koopctl.learning.selection`
(validation, the ranking, the collecting controller, the stopping rules),
:mod:`~koopctl.learning.store` (the folder), :mod:`~koopctl.learning.defaults` (seeds, model,
controller), :mod:`~koopctl.learning.figures` (the learning curve),
:mod:`~koopctl.learning.common` (error, result, constants).
"""
from __future__ import annotations

from .common import (  # noqa: F401
    HISTORY_COLUMNS,
    MOSTLY_FAILING,
    STOP_REASONS,
    VALIDATION_SEED0,
    LearnError,
    LearningResult,
    LearnWarning,
)
from .defaults import (  # noqa: F401
    _DEFAULT_HORIZONS,
    _default_controller,
    _default_model,
    _lqr_controller,
    default_controllers,
    default_evaluation,
    default_validation,
)
from .exploration import _collect, _episode_seed, _fill_target, _noisy, _short_message  # noqa: F401
from .figures import plot_learning_curves
from .fitting import _describe_controller, _describe_model, _fit, _is_dkrc  # noqa: F401
from .loop import _check_controllers, _check_seeds, _diagnose, learn  # noqa: F401
from .selection import _behaviour, _best, _episodes, _failing, _key, _pooled, _stop  # noqa: F401
from .store import (  # noqa: F401
    _ADDED_SETTINGS,
    _FORMAT,
    _atomic_write,
    _check_settings,
    _commit,
    _csv_bytes,
    _dataset,
    _Folder,
    _resume,
    _versions,
)

__all__ = ["learn", "LearningResult", "LearnError", "LearnWarning", "default_controllers",
           "default_evaluation", "default_validation", "plot_learning_curves", "HISTORY_COLUMNS", "STOP_REASONS"]
