"""Training episodes of one iteration: the per-episode seeds, the controller with OU exploration
noise, the top-up of short iterations (``fill``) and the short-episode warning's text."""
from __future__ import annotations

from typing import Any, Callable, Optional

import numpy as np

from .common import LearnError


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
    from .._validation import as_1d

    low, high = env.bounds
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
             target: Optional[int] = None, budget: Optional[int] = None, amplitude: float = 1.0):
    """Training episodes of one iteration: (states, inputs, env seeds, returns, terminated).

    ``episodes`` episodes, then (``target``, the fill) more episodes until ``target``
    transitions are in (the last one cut to the count). ``budget`` (transitions left) caps all.
    """
    from ..envs import rollout
    from ..envs.episodes import _FIRST_STEP_LIMIT, _check_not_all_first_step, _episode_policy

    S, U, seeds, returns, term = [], [], [], [], []
    n = 0
    k = 0
    while k < episodes or (target is not None and n < target):
        if budget is not None and n >= budget:
            break
        env_seed, rng = _episode_seed(seed, iteration, k, forbidden)
        k += 1
        if ctrl is None:  # the initial episodes: kc.collect's random actor and OU noise
            pol = _episode_policy(initial_policy, rng, env, theta, sigma, amplitude=amplitude)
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


def _short_message(env, it: int, lengths: list, term: list, steps: int, episodes: int,
                   fill: bool) -> Optional[str]:
    """The ShortEpisodesWarning text, by :func:`koopctl.collect`'s rule: most episodes terminated,
    after fewer than ``SHORT_EPISODE_FRACTION * steps`` steps on average."""
    from ..envs.episodes import short_episodes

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
            "iterations, or start='near_goal' where the preset offers it, reach further"
            + ("; smaller random inputs (initial_amplitude=0.1) keep the random phase nearer the "
               "goal" if it == 0 else ""))
