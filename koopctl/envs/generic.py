"""The generic preset: any gymnasium environment with flat Box spaces.

State = observation, input = action, bounds = the action space (or the caller's, inside it);
``goal``, ``Q`` and ``R`` must be given to :func:`koopctl.make_env`. dt is the unwrapped env's
``dt`` (or CartPole's ``tau``) where it has one, else None: MountainCarContinuous-v0, for one,
has no time step, and nothing in koopctl needs one (models and controllers work per step). No
success test and no phases, unless a subclass registered with
:func:`koopctl.envs.register_preset` adds them.
"""
from __future__ import annotations

from .preset import EnvPreset

__all__ = ["GenericPreset"]


class GenericPreset(EnvPreset):
    """Any gymnasium id with flat Box observation and action spaces; goal, Q and R required."""

    kind = "generic"
