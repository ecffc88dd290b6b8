"""Episodes in gymnasium: :func:`rollout` (one episode), :func:`collect` (training data) and
:func:`evaluate` (a controller over many seeds, as a DataFrame)."""
from __future__ import annotations

import inspect
import math
import time
import warnings
from collections import Counter
from typing import Any, Callable, Iterable, Optional, Sequence, Union

import numpy as np

from .._validation import SolverFailureWarning, as_1d, check_positive_int
from ..data import Dataset
from .preset import EnvPreset

__all__ = ["rollout", "collect", "evaluate", "ShortEpisodesWarning", "SHORT_EPISODE_FRACTION"]

_VIOLATION_TOL = 1e-9


# ---------------------------------------------------------------------------------- rollout
def _check_preset(env: Any) -> EnvPreset:
    if not isinstance(env, EnvPreset):
        raise TypeError(f"env must be an EnvPreset (from koopctl.make_env), got {type(env).__name__}")
    return env


def rollout(
    env: EnvPreset,
    policy: Callable[[np.ndarray], Any],
    seed: Optional[int],
    steps: Optional[int] = None,
    start: str = "reset",
    phases: bool = True,
) -> dict[str, Any]:
    """Run one episode of ``policy`` in the real environment.

    Each step the policy's input is checked against ``env.bounds`` (the excess is
    recorded) and clipped to the bounds; then, with ``phases``, the preset's phases may replace
    it (:meth:`EnvPreset.apply_phases`: the lander's touchdown cuts the engines near the pad),
    and the result is sent to the env. The policy is called at every step either way. The
    episode ends when the env terminates, when gymnasium's time limit truncates it, or after
    ``steps`` steps.

    Parameters
    ----------
    env : EnvPreset
    policy : callable
        ``policy(state) -> u``, state (n,), u array_like (m,) in preset input coordinates.
    seed : int or None
        Seed of :meth:`EnvPreset.reset`.
    steps : int, optional
        Maximum number of steps; default ``env.max_episode_steps``.
    start : str
        One of ``env.starts``.
    phases : bool
        Apply ``env.phases`` (default); False sends the policy's clipped input at every step.

    Returns
    -------
    dict
        ``states`` (T + 1, n); ``inputs`` (T, m), the inputs actually applied (clipped, and
        replaced where a phase was active); ``raw_inputs`` (T, m), the policy's inputs;
        ``phases`` (T,) list of str, the active phase's name per step ("" for none); ``violations`` (T,), how far each raw input
        lay outside the bounds (0 inside); ``rewards`` (T,); ``terminated``, ``truncated``
        (bool, at the last step); ``infos``, list of T dicts.

    Raises
    ------
    ShapeError, ValueError
        A policy output of the wrong size, or with NaN or inf.
    """
    env = _check_preset(env)
    if not callable(policy):
        raise TypeError(f"policy must be callable, got {type(policy).__name__}")
    T = env.episode_length(steps)
    low, high = env.bounds
    m = env.n_input
    x = env.reset(seed, start=start)
    X, U, Uraw, viol, rewards, infos, active = [x], [], [], [], [], [], []
    terminated = truncated = False
    for t in range(T):
        u_raw = as_1d(policy(x), f"policy output (seed {seed}, step {t})", size=m)
        excess = float(max(0.0, np.max(low - u_raw), np.max(u_raw - high)))
        u = np.clip(u_raw, low, high)
        name = ""
        if phases:
            u, name = env.apply_phases(x, u)
        active.append(name)
        x, r, terminated, truncated, info = env.step(u)
        X.append(x)
        U.append(u)
        Uraw.append(u_raw)
        viol.append(excess)
        rewards.append(r)
        infos.append(info)
        if terminated or truncated:
            break
    return {
        "states": np.asarray(X, dtype=np.float64),
        "inputs": np.asarray(U, dtype=np.float64).reshape(-1, m),
        "raw_inputs": np.asarray(Uraw, dtype=np.float64).reshape(-1, m),
        "violations": np.asarray(viol, dtype=np.float64),
        "rewards": np.asarray(rewards, dtype=np.float64),
        "terminated": bool(terminated),
        "truncated": bool(truncated),
        "infos": infos,
        "phases": active,
    }


# ---------------------------------------------------------------------------------- collect
_ACTOR_HIDDEN = 32


def _random_actor(rng: np.random.Generator, n: int, m: int) -> Callable[[np.ndarray], np.ndarray]:
    """An untrained tanh actor n -> 32 -> m with outputs in (-1, 1).

    Weights ~ N(0, 1/fan_in), biases ~ N(0, 0.5²), drawn from ``rng``.
    """
    W1 = rng.normal(0.0, 1.0 / math.sqrt(n), size=(_ACTOR_HIDDEN, n))
    b1 = rng.normal(0.0, 0.5, size=_ACTOR_HIDDEN)
    W2 = rng.normal(0.0, 1.0 / math.sqrt(_ACTOR_HIDDEN), size=(m, _ACTOR_HIDDEN))
    b2 = rng.normal(0.0, 0.5, size=m)

    def actor(x: np.ndarray) -> np.ndarray:
        return np.tanh(W2 @ np.tanh(W1 @ x + b1) + b2)

    return actor


class ShortEpisodesWarning(UserWarning):
    """:func:`collect`'s episodes ended (terminated) much earlier than the steps asked for.

    The data then covers only the first few steps after each reset; the message gives the mean
    length and the remedies (a start near the goal, a stabilising policy, a transition budget).
    """


#: collect warns when the mean length of its terminated episodes is below this fraction of steps
SHORT_EPISODE_FRACTION = 0.5
#: collect raises once this many episodes in a row, from the first, all ended at their first step
_FIRST_STEP_LIMIT = 10


def _policy_kind(policy: Any) -> str:
    """``"random"``, ``"uniform"``, ``"controller"`` (``ctrl(x)``) or ``"policy"`` (``policy(x, rng)``).

    A callable is a controller when it takes exactly one positional argument (a koopctl
    :class:`~koopctl.Controller`'s ``__call__(x)``, a ``lambda x: ...``); with two or more (or
    ``*args``), or when its signature cannot be read, it is ``policy(state, rng)``, as before.
    """
    if isinstance(policy, str):
        if policy in ("random", "uniform"):
            return policy
        raise ValueError(f"policy must be 'random', 'uniform', a controller ctrl(x) or a callable "
                         f"policy(state, rng), got {policy!r}")
    if not callable(policy):
        raise ValueError(f"policy must be 'random', 'uniform', a controller ctrl(x) or a callable "
                         f"policy(state, rng), got {type(policy).__name__}")
    try:
        params = list(inspect.signature(policy).parameters.values())
    except (TypeError, ValueError):
        return "policy"
    P = inspect.Parameter
    if any(p.kind == P.VAR_POSITIONAL for p in params):
        return "policy"
    positional = [p for p in params if p.kind in (P.POSITIONAL_ONLY, P.POSITIONAL_OR_KEYWORD)]
    if len(positional) >= 2:
        return "policy"
    if len(positional) == 1:
        return "controller"
    raise TypeError(f"policy {policy!r} takes no positional argument; give a controller "
                    "ctrl(x) -> u or a policy(state, rng) -> u")


def _episode_policy(policy, rng: np.random.Generator, env: EnvPreset, ou_theta: float,
                    ou_sigma: float, kind: Optional[str] = None,
                    amplitude: float = 1.0) -> Callable[[np.ndarray], np.ndarray]:
    """One episode's data-collection policy: base policy plus OU noise, clipped to the bounds.
    The built-in policies span ``mid ± amplitude * half``; the noise is in half-widths."""
    low, high = env.bounds
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    reach = amplitude * half
    n, m = env.n_state, env.n_input
    kind = _policy_kind(policy) if kind is None else kind
    if kind == "random":
        actor = _random_actor(rng, n, m)

        def base(x):
            return mid + reach * actor(x)
    elif kind == "uniform":
        def base(x):
            return mid + reach * rng.uniform(-1.0, 1.0, size=m)
    elif kind == "controller":
        def base(x):
            return as_1d(policy(x), "controller output", size=m)
    else:
        def base(x):
            return as_1d(policy(x, rng), "policy output", size=m)

    noise = np.zeros(m)

    def pol(x):
        nonlocal noise
        u = base(x) + half * noise
        noise = noise - ou_theta * noise + ou_sigma * rng.standard_normal(m)
        return np.clip(u, low, high)

    return pol


def check_amplitude(amplitude: Any) -> float:
    """The built-in policies' reach, a float in (0, 1] (ValueError naming the range otherwise)."""
    try:
        a = float(amplitude)
    except (TypeError, ValueError):
        raise TypeError(f"amplitude must be a number in (0, 1], got {amplitude!r}") from None
    if not (0.0 < a <= 1.0):
        raise ValueError(f"amplitude must be in (0, 1] (a fraction of the bounds' half-width), "
                         f"got {amplitude!r}")
    return a


def _policy_name(policy: Any, kind: str) -> str:
    if kind in ("random", "uniform"):
        return kind
    name = getattr(policy, "__qualname__", None) or type(policy).__name__
    return f"{'controller' if kind == 'controller' else 'callable'}:{name}"


def collect(
    env: EnvPreset,
    episodes: Optional[int] = None,
    steps: int = 200,
    seed: int = 0,
    policy: Union[str, Callable[..., Any]] = "random",
    ou_theta: float = 0.15,
    ou_sigma: float = 0.2,
    start: str = "reset",
    progress: bool = False,
    transitions: Optional[int] = None,
    amplitude: float = 1.0,
) -> Dataset:
    """Collect training data: a base policy plus Ornstein-Uhlenbeck noise, by episodes or by budget.

    Each episode's input is ``clip(b_t + half * ε_t, low, high)`` where ``mid`` and ``half``
    are the centre and half-width of ``env.bounds``, ``b_t`` the base policy's input
    (``mid + half * a_t`` with ``a_t`` in [-1, 1] for the built-in policies) and ε the OU noise
    ε_{t+1} = ε_t − θ ε_t + σ ξ_t, ξ_t ~ N(0, I), ε_0 = 0 (dt = one step; stationary std
    σ / sqrt(1 − (1 − θ)²) ≈ 0.38 half-widths at the defaults).

    **How much data.** ``episodes=`` collects that many episodes (default 40 when neither is
    given); an episode that terminates early (a lander crash, a pole past its limit) is kept
    shorter, so the data set can be much smaller than ``episodes * steps``. ``transitions=``
    collects episodes until exactly that many transitions are gathered (the last episode is
    cut at the budget), so early termination costs more episodes, not data. Either way a
    :class:`ShortEpisodesWarning` is issued when at least half of the episodes terminated and
    those lasted on average less than half of ``steps`` (:data:`SHORT_EPISODE_FRACTION`); it
    gives the mean length and what to do.

    **Exploration that reaches the task's region.** Where random inputs never get near the
    goal (or leave it at once), the data describes the wrong part of the state space:

    - ``policy="random"`` (or ``"uniform"``) with OU noise: the DKRC paper's data; enough
      where the random inputs keep the system in play (Pendulum-v1, the lander).
    - ``start="near_goal"``: every preset that can set its env's state
      (:meth:`EnvPreset.set_env_state`) starts each episode in a box around the goal
      (:attr:`EnvPreset.near_goal_spread`); with random inputs an unstable system still leaves
      the box within a few steps, so pair it with a transition budget.
    - ``policy=ctrl``, the current controller plus noise: a koopctl :class:`~koopctl.Controller`
      (an LQR on a first DMD model, say) or any ``ctrl(x) -> u``; reset per episode, the OU
      noise added to its input. It keeps the system near the goal while the noise excites it:
      the data a model for stabilisation needs (the iteration :func:`koopctl.learn` runs).

    ``studies/new_system.py`` measures the three on any env id (episode lengths, and which
    model, form and controller hold the task when fitted on each).

    Parameters
    ----------
    env : EnvPreset
    episodes : int, optional
        Number of episodes (default 40). Not together with ``transitions``.
    steps : int
        Steps per episode at most; an episode ends earlier if the env terminates or truncates,
        and the shorter trajectory is kept. The preset's phases are not applied: collection
        explores the dynamics, not the task.
    seed : int
        Master seed. Episode i gets child i of ``numpy.random.SeedSequence(seed)``, which
        seeds the env reset, the actor's weights and the noise; the same seed gives identical
        arrays, and a budget collects the same episodes as ``episodes=`` would, in order. The
        env seeds are recorded in ``meta["env_seeds"]``.
    policy : {"random", "uniform"}, controller or callable
        ``"random"``: an untrained actor, a tanh network n -> 32 -> m with new random weights
        each episode (weights N(0, 1/fan_in), biases N(0, 0.25)), scaled to the bounds.
        ``"uniform"``: i.i.d. uniform inputs on the bounds (a_t ~ U(-1, 1)).
        A callable with one positional argument (a koopctl Controller, ``lambda x: ...``) is a
        controller ``ctrl(x) -> u``: ``ctrl.reset()`` (if it has one) before each episode.
        A callable with two, ``policy(state, rng) -> u``, gets the episode's generator.
        Both return u (m,) in input coordinates; the OU noise is added to it as well (pass
        ``ou_sigma=0`` for the pure policy).
    ou_theta : float
        OU mean reversion per step, in [0, 2).
    ou_sigma : float
        OU noise scale per step, >= 0, in half-widths of the bounds.
    start : str
        One of ``env.starts`` (``"near_goal"`` where the preset can set its state).
    progress : bool
        Show a tqdm progress bar (over episodes, or over transitions with a budget).
    transitions : int, optional
        The transition budget: collect episodes until exactly this many transitions.
    amplitude : float
        Reach of the built-in policies (``"random"``, ``"uniform"``), in (0, 1]: their inputs
        span ``mid ± amplitude * half`` (default 1, the whole bounds); the OU noise is still
        ``ou_sigma`` half-widths. For a system whose full input throws the state out of the
        region where it is nearly linear within a step (InvertedDoublePendulum-v5: the full
        push changes the poles' rates by several rad/s in one step), data at a fraction of the
        bounds describe the goal's neighbourhood that a stabilising controller works in. Not
        applied to a controller or a callable policy.

    Returns
    -------
    Dataset
        ``inputs`` are the inputs actually applied (after clipping). ``meta`` records the env
        (``to_dict``), seed, policy, OU parameters, start, episodes (collected), steps,
        transitions (the budget, or None), state and input names, the env seeds, and
        ``episode_lengths``, ``mean_episode_length``, ``terminated_episodes`` (how many ended
        by termination) and ``short_episodes`` (the warning's text, or None).

    Raises
    ------
    ValueError
        Both ``episodes`` and ``transitions``; bad OU parameters, policy or start; or an env
        whose first 10 episodes (all of them, if fewer) each terminated at its first step (the
        reset state is already terminal: nothing to learn a dynamics model from).
    """
    env = _check_preset(env)
    if episodes is not None and transitions is not None:
        raise ValueError("give episodes= or transitions=, not both (transitions collects episodes "
                         "until the budget is reached)")
    budget = None if transitions is None else check_positive_int(transitions, "transitions")
    episodes = 40 if episodes is None else check_positive_int(episodes, "episodes")
    steps = check_positive_int(steps, "steps")
    seed = check_positive_int(seed, "seed", minimum=0)
    ou_theta = float(ou_theta)
    ou_sigma = float(ou_sigma)
    if not (0.0 <= ou_theta < 2.0):
        raise ValueError(f"ou_theta must be in [0, 2), got {ou_theta}")
    if not (ou_sigma >= 0.0) or not math.isfinite(ou_sigma):
        raise ValueError(f"ou_sigma must be finite and >= 0, got {ou_sigma}")
    kind = _policy_kind(policy)
    policy_name = _policy_name(policy, kind)
    amplitude = check_amplitude(amplitude)
    env.check_start(start)

    from tqdm.auto import tqdm

    seq = np.random.SeedSequence(seed)
    total = episodes if budget is None else budget
    bar = tqdm(total=total, desc=f"collect {env.env_id}", disable=not progress)
    S, U, env_seeds, lengths, term = [], [], [], [], []
    n_trans = 0
    while (len(S) < episodes) if budget is None else (n_trans < budget):
        child = seq.spawn(1)[0]  # successive spawns give the children of spawn(episodes), in order
        env_seed = int(child.generate_state(1, dtype=np.uint32)[0])
        pol = _episode_policy(policy, np.random.default_rng(child), env, ou_theta, ou_sigma, kind,
                              amplitude)
        if kind == "controller" and callable(getattr(policy, "reset", None)):
            policy.reset()
        T = steps if budget is None else min(steps, budget - n_trans)
        out = rollout(env, pol, env_seed, steps=T, start=start, phases=False)
        k = int(out["inputs"].shape[0])  # >= 1: rollout always takes a first step
        S.append(out["states"])
        U.append(out["inputs"])
        env_seeds.append(env_seed)
        lengths.append(k)
        term.append(bool(out["terminated"]))
        n_trans += k
        bar.update(1 if budget is None else k)
        if len(S) == _FIRST_STEP_LIMIT:
            _check_not_all_first_step(env, lengths, term, start, steps)
    bar.close()
    if len(S) < _FIRST_STEP_LIMIT:
        _check_not_all_first_step(env, lengths, term, start, steps)
    short = _short_episodes_message(env, lengths, term, steps, start, kind, budget)
    if short is not None:
        warnings.warn(short, ShortEpisodesWarning, stacklevel=2)
    meta = {
        "env": env.to_dict(),
        "seed": seed,
        "policy": policy_name,
        "ou_theta": ou_theta,
        "ou_sigma": ou_sigma,
        "start": start,
        "episodes": len(S),
        "amplitude": amplitude,
        "steps": steps,
        "transitions": budget,
        "state_names": list(env.state_names),
        "input_names": list(env.input_names),
        "env_seeds": env_seeds,
        "episode_lengths": lengths,
        "mean_episode_length": float(np.mean(lengths)),
        "terminated_episodes": int(sum(term)),
        "short_episodes": short,
    }
    if kind == "random":
        meta["actor"] = {"hidden": _ACTOR_HIDDEN, "activation": "tanh"}
    return Dataset.from_trajectories(S, U, meta=meta)


def _check_not_all_first_step(env: EnvPreset, lengths: list, term: list, start: str,
                              steps: int) -> None:
    """Raise when every episode so far terminated at its first step (nothing to learn from)."""
    if steps > 1 and all(t and k == 1 for k, t in zip(lengths, term)):
        raise ValueError(
            f"{env.env_id}: each of the first {len(lengths)} episodes (start {start!r}) terminated "
            "at its first step, so the data would hold no dynamics, only reset states; the reset "
            "state is already terminal for these inputs: check the env's reset (its noise scale, "
            "the gymnasium kwargs), start nearer the goal (start='near_goal' where the preset "
            "offers it) or collect with a stabilising controller (policy=ctrl)"
        )


def short_episodes(lengths: Sequence[int], term: Sequence[bool], steps: int
                   ) -> Optional[tuple[int, float]]:
    """The short-episode rule of :class:`ShortEpisodesWarning`, shared with :func:`koopctl.learn`.

    Returns ``(n_terminated, mean_length_of_those)`` when at least half the episodes terminated
    and those averaged under ``SHORT_EPISODE_FRACTION * steps`` steps, else None.
    """
    ended = [k for k, t in zip(lengths, term) if t]
    if not ended or len(ended) < 0.5 * len(lengths):
        return None
    mean = float(np.mean(ended))
    if mean >= SHORT_EPISODE_FRACTION * steps:
        return None
    return len(ended), mean


def _short_episodes_message(env: EnvPreset, lengths: list, term: list, steps: int, start: str,
                            kind: str, budget: Optional[int]) -> Optional[str]:
    """The ShortEpisodesWarning text when terminated episodes are much shorter than ``steps``."""
    short = short_episodes(lengths, term, steps)
    if short is None:
        return None
    n_ended, mean = short
    if budget is None:
        size = (f"the data set has {sum(lengths)} transitions instead of {len(lengths) * steps}; "
                "pass transitions= to collect by a budget")
    else:
        size = f"the budget of {budget} transitions took {len(lengths)} episodes"
    return (
        f"{env.env_id}: {n_ended} of {len(lengths)} episodes terminated early, after "
        f"{mean:.1f} steps on average of the {steps} asked (policy {kind!r}, start {start!r}); "
        f"{size}. The data covers only the first steps after each reset: start near the goal "
        "(start='near_goal' where the preset offers it), collect with a stabilising controller "
        "plus noise (policy=ctrl, e.g. an LQR on a DMD model of this data)"
        + (", or smaller random inputs (amplitude=0.1: a full push may throw the state out of "
           "the goal's neighbourhood in one step)" if kind in ("random", "uniform") else "")
    )


# ---------------------------------------------------------------------------------- evaluate
def evaluate(
    env: EnvPreset,
    ctrl: Callable[[np.ndarray], Any],
    seeds: Iterable[int] = range(50),
    start: str = "reset",
    steps: Optional[int] = None,
    progress: bool = True,
    return_trajectories: bool = False,
    phases: bool = True,
    obs_noise: Any = 0.0,
    obs_seed: int = 0,
    state_constraints: Optional[tuple[Any, Any]] = None,
):
    """Run a controller in the real gymnasium environment, one episode per seed.

    Controller protocol: ``ctrl.reset()`` (if it exists) at the start of each episode, then
    ``u = ctrl(state)`` each step, u (m,) in preset input coordinates. After each call the
    optional attributes ``last_success`` (bool, default True), ``last_status`` (str),
    ``last_iterations`` (int) and ``last_solve_time`` (seconds; default the measured wall time
    of the call) are read, so a plain callable works too.

    A step whose ``last_success`` is False (the controller's solver failed and it applied its
    fallback input) is counted in ``solver_failures`` and ``failure_rate``; when more than
    :data:`koopctl.controllers.base.FAILURE_WARN_RATE` of all steps of the evaluation failed,
    one :class:`~koopctl.SolverFailureWarning` says so (the controller's own per-episode
    warning is folded into it).

    An input outside ``env.bounds`` by more than 1e-9 is counted as a bound violation;
    it is then clipped to the bounds before it is sent, so the env always receives a valid
    action (the recorded ``inputs`` are the clipped ones).

    State constraints G x ≤ h (``state_constraints``, else the controller's published
    ``state_constraints_``, as the MPCs' ``state_bounds``/``state_constraints`` set it) are
    measured on the env's own states after each step (not the model's prediction): a state
    with max_j (G x − h)_j > 1e-9 is a state violation.

    Parameters
    ----------
    env : EnvPreset
    ctrl : callable
        ``ctrl(state) -> u``.
    seeds : iterable of int
        Seeds of the episodes' resets.
    start : str
        One of ``env.starts``.
    steps : int, optional
        Maximum steps per episode; default ``env.max_episode_steps``.
    progress : bool
        Show a tqdm progress bar over episodes.
    return_trajectories : bool
        Also return the trajectories.
    phases : bool
        Apply the preset's phases (default; see :func:`rollout`). False runs the controller
        alone (on the lander: no touchdown, so every Koopman controller hovers above the pad).
    obs_noise : float or array_like (n,)
        Standard deviation of Gaussian measurement noise (per state entry, or one for all):
        the controller is called with the observation x_t + σ ε_t, ε_t ~ N(0, I), while the
        env runs on, and the return, success, phases and recorded ``states`` are computed from,
        the true state. 0 (default) calls the controller with the true state, bit for bit as
        without the argument.
    obs_seed : int
        Seeds the noise: episode ``seed`` draws from ``numpy.random.default_rng([obs_seed,
        seed])``, so a run is reproducible and each episode's noise is its own.
    state_constraints : pair (array_like (r, n), array_like (r,)), optional
        Rows (G, h), G x ≤ h, to measure the states against (for instance an unconstrained
        controller against the limits of a constrained one); default the controller's
        ``state_constraints_`` (None: no rows, zero violations).

    Returns
    -------
    df : pandas.DataFrame
        One row per episode with columns ``seed``, ``start``, ``return`` (sum of env rewards),
        ``success``, ``steps_to_success`` (None where the env has no success criterion or the
        episode failed), ``steps``, ``terminated``, ``truncated``, ``bound_violations``,
        ``max_violation``, ``state_violations`` (states after a step outside the state rows),
        ``max_state_violation`` (the largest max_j (G x − h)_j over those states, 0 inside or
        without rows), ``max_slack`` (the largest ``last_slack`` the controller reported, NaN
        when it reports none), ``phase_steps`` (steps whose input a phase set),
        ``solver_failures`` (steps with ``last_success`` False), ``failure_rate``
        (``solver_failures`` over the steps whose input the controller chose), ``failure_statuses`` (``status:count`` of those steps), ``mean_iterations``,
        ``median_solve_ms``, ``max_solve_ms`` and ``final_<state name>`` for each state entry.
    trajectories : list of dict, only if ``return_trajectories``
        Per episode: ``seed``, ``states`` (T + 1, n), ``inputs`` (T, m), ``raw_inputs`` (T, m),
        ``rewards`` (T,), ``solve_ms`` (T,), ``phases`` (T,), ``observations`` (T, n) (what the
        controller was called with: the states plus the noise).

    Raises
    ------
    ShapeError, ValueError
        ``obs_noise`` of the wrong size, negative or not finite.
    """
    import pandas as pd

    from ..controllers.base import FAILURE_WARN_RATE

    env = _check_preset(env)
    if not callable(ctrl):
        raise TypeError(f"ctrl must be callable, got {type(ctrl).__name__}")
    env.check_start(start)
    seeds = [check_positive_int(s, "seed", minimum=0) for s in seeds]
    if not seeds:
        raise ValueError("evaluate needs at least one seed")
    if steps is not None:
        steps = check_positive_int(steps, "steps")
    noise = _obs_noise(obs_noise, env.n_state)
    obs_seed = check_positive_int(obs_seed, "obs_seed", minimum=0)
    state_rows = _state_rows(env, ctrl, state_constraints)

    rows, trajectories = [], []
    with warnings.catch_warnings():
        # the controller's own failure warning, once per episode, is folded into one below
        warnings.filterwarnings("ignore", category=SolverFailureWarning)
        calls = _evaluate_episodes(env, ctrl, seeds, start, steps, progress, return_trajectories,
                                   phases, rows, trajectories, noise, obs_seed, state_rows)
    df = pd.DataFrame(rows)
    n_steps, n_fail = int(sum(calls)), int(df["solver_failures"].sum())
    if n_steps and n_fail > FAILURE_WARN_RATE * n_steps:
        worst = Counter()
        for fs in df["failure_statuses"]:
            for item in filter(None, fs.split(";")):
                k, _, v = item.rpartition(":")
                worst[k] += int(v)
        top = ", ".join(f"{k} ({v})" for k, v in worst.most_common(3))
        warnings.warn(
            f"evaluate {env.env_id}: the controller's solver failed on {n_fail} of its {n_steps} calls "
            f"({100 * n_fail / n_steps:.0f} %) over {len(df)} episodes, and its fallback input was "
            f"applied there (statuses: {top}); see the failure_rate column. Remedies: a shorter "
            "horizon or a better-conditioned model, another solver, or on_failure='raise'",
            SolverFailureWarning, stacklevel=2)
    return (df, trajectories) if return_trajectories else df


def _obs_noise(obs_noise: Any, n: int) -> Optional[np.ndarray]:
    """The measurement noise's standard deviations (n,), or None for none."""
    sd = np.asarray(obs_noise, dtype=np.float64)
    if sd.ndim == 0:
        sd = np.full(n, float(sd))
    sd = as_1d(sd, "obs_noise", n)
    if np.any(sd < 0):
        raise ValueError(f"obs_noise must be >= 0 (standard deviations), got {sd}")
    return None if not np.any(sd > 0) else sd


def _state_rows(env: EnvPreset, ctrl: Any, state_constraints: Any
                ) -> Optional[tuple[np.ndarray, np.ndarray]]:
    """The rows (G (r, n), h (r,)) :func:`evaluate` measures: given, else the controller's."""
    from ..controllers.constraints import constraint_rows

    if state_constraints is None:
        state_constraints = getattr(ctrl, "state_constraints_", None)
    if state_constraints is None:
        return None
    return constraint_rows(None, state_constraints, env.n_state)


def _state_violation(X: np.ndarray, rows: Optional[tuple[np.ndarray, np.ndarray]]
                     ) -> tuple[int, float]:
    """(states of X (T, n) outside the rows by more than the tolerance, the largest excess ≥ 0)."""
    if rows is None or X.shape[0] == 0:
        return 0, 0.0
    G, h = rows
    excess = (X @ G.T - h).max(axis=1)
    return int(np.sum(excess > _VIOLATION_TOL)), float(max(0.0, excess.max()))


def _evaluate_episodes(env, ctrl, seeds, start, steps, progress, return_trajectories, phases,
                       rows, trajectories, noise=None, obs_seed=0, state_rows=None) -> list[int]:
    """:func:`evaluate`'s episode loop: appends one row (and trajectory) per seed; returns the
    number of controller calls of each episode."""
    from tqdm.auto import tqdm

    calls = []
    for s in tqdm(seeds, desc=f"evaluate {env.env_id}", disable=not progress):
        solve_ms, ok_flags, statuses, iters, observed, slacks = [], [], [], [], [], []
        rng = None if noise is None else np.random.default_rng([obs_seed, s])

        def pol(x):
            if rng is not None:
                x = x + noise * rng.standard_normal(x.shape[0])
            observed.append(x)
            t0 = time.perf_counter()
            u = ctrl(x)
            wall = time.perf_counter() - t0
            st = getattr(ctrl, "last_solve_time", None)
            solve_ms.append(1e3 * (wall if st is None else float(st)))
            ok_flags.append(bool(getattr(ctrl, "last_success", True)))
            statuses.append(str(getattr(ctrl, "last_status", "")))
            it = getattr(ctrl, "last_iterations", None)
            iters.append(np.nan if it is None else float(it))
            slacks.append(float(getattr(ctrl, "last_slack", np.nan)))
            return u

        if callable(getattr(ctrl, "reset", None)):
            ctrl.reset()
        out = rollout(env, pol, s, steps=steps, start=start, phases=phases)
        X = out["states"]
        try:
            success, steps_to = env.success(X, out["infos"])
        except NotImplementedError:
            success, steps_to = None, None
        fails = Counter(st for st, ok in zip(statuses, ok_flags) if not ok)
        ms = np.asarray(solve_ms)
        n_state_viol, max_state_viol = _state_violation(X[1:], state_rows)
        row = {
            "seed": s,
            "start": start,
            "return": float(out["rewards"].sum()),
            "success": success,
            "steps_to_success": steps_to,
            "steps": int(out["inputs"].shape[0]),
            "terminated": out["terminated"],
            "truncated": out["truncated"],
            "bound_violations": int(np.sum(out["violations"] > _VIOLATION_TOL)),
            "max_violation": float(out["violations"].max()),
            "state_violations": n_state_viol,
            "max_state_violation": max_state_viol,
            "max_slack": float(np.nanmax(slacks)) if np.any(np.isfinite(slacks)) else np.nan,
            "phase_steps": int(sum(bool(p) for p in out["phases"])),
            "solver_failures": int(sum(not ok for ok in ok_flags)),
            "failure_rate": float(sum(not ok for ok in ok_flags) / max(1, len(ok_flags))),
            "failure_statuses": ";".join(f"{k}:{v}" for k, v in sorted(fails.items())),
            "mean_iterations": float(np.nanmean(iters)) if np.any(np.isfinite(iters)) else np.nan,
            "median_solve_ms": float(np.median(ms)),
            "max_solve_ms": float(ms.max()),
        }
        row.update({f"final_{name}": float(v) for name, v in zip(env.state_names, X[-1])})
        rows.append(row)
        calls.append(len(ok_flags))
        if return_trajectories:
            trajectories.append({
                "seed": s, "states": X, "inputs": out["inputs"], "raw_inputs": out["raw_inputs"],
                "rewards": out["rewards"], "solve_ms": ms, "phases": out["phases"],
                "observations": np.asarray(observed, dtype=np.float64).reshape(-1, env.n_state),
            })
    return calls
