"""Environments: presets, rollouts, data collection and evaluation in gymnasium.

The only subpackage of koopctl that imports gymnasium (lazily, inside functions), so the rest of
the library (models, controllers, saved models) works without it.

- :mod:`.preset`: :class:`EnvPreset`, the wrapper (state map, action map, goal, weights, bounds,
  dt, starts, success test, :class:`Phase` s in which the task sets the input) and its hooks;
- :mod:`.episodes`: :func:`rollout`, :func:`collect`, :func:`evaluate`;
- :mod:`.registry`: :func:`register_preset` and :func:`make_env`;
- one file per preset: :mod:`.pendulum` (Pendulum-v1), :mod:`.lander`
  (LunarLanderContinuous-v3), :mod:`.cartpole` (CartPoleSwingUp-v0), :mod:`.inverted_pendulum`
  (InvertedPendulum-v5, MuJoCo), :mod:`.generic` (any environment with flat Box spaces).
"""
from .episodes import ShortEpisodesWarning, collect, evaluate, rollout
from .cartpole import CartPolePreset
from .generic import GenericPreset
from .inverted_pendulum import InvertedPendulumPreset
from .lander import HeuristicPilot, LanderPreset, RandomPilot
from .pendulum import PendulumPreset
from .preset import EnvPreset, Phase
from .registry import make_env, preset_class, register_preset, registered_presets, unregister_preset

__all__ = [
    "EnvPreset", "Phase", "ShortEpisodesWarning", "make_env", "collect", "rollout", "evaluate",
    "register_preset", "unregister_preset", "registered_presets", "preset_class",
    "GenericPreset", "PendulumPreset", "CartPolePreset", "InvertedPendulumPreset", "LanderPreset",
    "HeuristicPilot", "RandomPilot",
]
