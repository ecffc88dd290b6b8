"""The learner's defaults: the validation and evaluation seeds, the model, and the controller
(a LinearMPC whose horizon follows the fitted model's conditioning)."""
from __future__ import annotations

import warnings
from typing import Any, Callable

from .._validation import check_positive_int
from .common import VALIDATION_SEED0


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
    """``KoopmanModel(Polynomial(2), form="bilinear")``, fitted unweighted (no ``goal_width``).

    Not goal-weighted on purpose: the default LinearMPC swings the pendulum up by planning
    through the model far from the goal, which a goal-weighted fit gives up. With
    ``goal_width`` 0.5, 1 or 2 (in units of the data's spread) as the default, the Pendulum-v1
    learner (seeds 7, 0-3) scored no better from reset and held fewer hanging starts, though
    InvertedDoublePendulum-v5 needs such a fit (learngw findings of issue 17); a system that
    needs it passes ``model=KoopmanModel(..., goal_width=...)``.
    """
    from ..dictionaries import Polynomial
    from ..model import KoopmanModel

    return KoopmanModel(Polynomial(2), form="bilinear")


_DEFAULT_HORIZONS = (30, 25, 20, 15, 10, 5)


def _default_controller(env) -> Callable[[Any], Any]:
    """``LinearMPC(model, L, env.Q, env.R, env.bounds)`` at the longest L of
    :data:`_DEFAULT_HORIZONS` whose condensed Hessian is conditioned within
    :data:`~koopctl.controllers.ocp.CONDITION_LIMIT`.

    A lift with unstable modes makes the Hessian grow like ρ(A)^{2L}; past the limit the QP is
    not positive definite in double precision and most solves fail (seen on the
    InvertedPendulum-v5 refits' bilinear QP at L = 30; ``docs/results/learning.md``). The
    horizon then shortens with the model, never per environment. A QP that is within the limit
    only after its pre-stabilisation (``transcription.prestabilised``) does not count: it solves, but on
    those refits its long plans held the pole in fewer validation episodes than the shorter
    horizon's (learner findings of issue 17), so the horizon keeps following the open-loop
    conditioning.
    """
    from ..controllers import LinearMPC
    from ..controllers.ocp import CONDITION_LIMIT
    from .._validation import ConditioningWarning

    def controller(model):
        for L in _DEFAULT_HORIZONS[:-1]:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", ConditioningWarning)
                ctrl = LinearMPC(model, L, env.Q, env.R, env.bounds)
            qp = ctrl.transcription
            if qp.condition_number <= CONDITION_LIMIT and not getattr(qp, "prestabilised", False):
                return ctrl
        return LinearMPC(model, _DEFAULT_HORIZONS[-1], env.Q, env.R, env.bounds)

    controller.__qualname__ = ("LinearMPC(model, L, env.Q, env.R, env.bounds), L the longest of "
                               f"{_DEFAULT_HORIZONS} conditioned within 1e10 without pre-stabilisation")
    return controller


def _lqr_controller(env) -> Callable[[Any], Any]:
    """``LQR(model, env.Q, env.R, env.bounds)``."""
    from ..controllers import LQR

    def controller(model):
        return LQR(model, env.Q, env.R, env.bounds)

    controller.__qualname__ = "LQR(model, env.Q, env.R, env.bounds)"
    return controller


def default_controllers(env) -> dict[str, Callable[[Any], Any]]:
    """The candidate controllers :func:`~koopctl.learning.learn` validates on every fitted
    model when no ``controller`` is given, in order of preference (a tie goes to the first).

    ``"LinearMPC"``: ``LinearMPC(model, L, env.Q, env.R, env.bounds)`` at the longest L
    of 30, 25, 20, 15, 10 whose condensed QP is conditioned within
    :data:`koopctl.controllers.ocp.CONDITION_LIMIT` (else 5). It plans through the model's
    multi-step predictions, so it reaches states far from the goal (the pendulum's swing-up).
    ``"LQR"``: ``LQR(model, env.Q, env.R, env.bounds)``, the model's step linearised at
    the goal, which needs the model right near the goal only. A lift that predicts one step
    well but drifts over several (a polynomial lift fitted on short episodes that end in falls)
    can hold a pole with the LQR and fail with every horizon of the MPC; which of the two a
    fitted model serves is measured on the validation episodes, never assumed per environment.

    Parameters
    ----------
    env : EnvPreset

    Returns
    -------
    dict of str -> callable
        ``name -> controller(model)``.
    """
    return {"LinearMPC": _default_controller(env), "LQR": _lqr_controller(env)}
