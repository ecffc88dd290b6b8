"""Episodes in gymnasium: :func:`rollout` (one episode), :func:`collect` (training data) and
:func:`evaluate` (a controller over many seeds, as a DataFrame)."""
from __future__ import annotations

import math
import time
from collections import Counter
from typing import Any, Callable, Iterable, Optional, Union

import numpy as np

from .._validation import as_1d, check_positive_int
from ..data import Dataset
from .preset import EnvPreset

__all__ = ["rollout", "collect", "evaluate"]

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

    Each step the policy's input is checked against ``env.action_bounds`` (the excess is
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
    T = env._episode_steps(steps)
    low, high = env.action_bounds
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


def _episode_policy(policy, rng: np.random.Generator, env: EnvPreset, ou_theta: float,
                    ou_sigma: float) -> Callable[[np.ndarray], np.ndarray]:
    """One episode's data-collection policy: base policy plus OU noise, clipped to the bounds."""
    low, high = env.action_bounds
    mid, half = 0.5 * (low + high), 0.5 * (high - low)
    n, m = env.n_state, env.n_input
    if policy == "random":
        actor = _random_actor(rng, n, m)

        def base(x):
            return mid + half * actor(x)
    elif policy == "uniform":
        def base(x):
            return mid + half * rng.uniform(-1.0, 1.0, size=m)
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


def collect(
    env: EnvPreset,
    episodes: int = 40,
    steps: int = 200,
    seed: int = 0,
    policy: Union[str, Callable[[np.ndarray, np.random.Generator], Any]] = "random",
    ou_theta: float = 0.15,
    ou_sigma: float = 0.2,
    start: str = "reset",
    progress: bool = False,
) -> Dataset:
    """Collect training data: a random policy plus Ornstein-Uhlenbeck noise (the DKRC paper's).

    Each episode's input is ``clip(mid + half * (a_t + ε_t), low, high)`` where ``mid`` and
    ``half`` are the centre and half-width of ``env.action_bounds``, ``a_t`` the base policy's
    output in [-1, 1] and ε the OU noise ε_{t+1} = ε_t − θ ε_t + σ ξ_t, ξ_t ~ N(0, I), ε_0 = 0
    (dt = one step; stationary std σ / sqrt(1 − (1 − θ)²) ≈ 0.38 half-widths at the defaults).

    Parameters
    ----------
    env : EnvPreset
    episodes : int
        Number of episodes.
    steps : int
        Steps per episode; an episode ends earlier if the env terminates (a lander crash) or
        truncates, and the shorter trajectory is kept. The preset's phases are not applied:
        collection explores the dynamics, not the task.
    seed : int
        Master seed. Episode i gets its own child seed (``numpy.random.SeedSequence(seed)``),
        which seeds the env reset, the actor's weights and the noise; the same seed gives
        identical arrays. The env seeds are recorded in ``meta["env_seeds"]``.
    policy : {"random", "uniform"} or callable
        ``"random"``: an untrained actor, a tanh network n -> 32 -> m with new random weights
        each episode (weights N(0, 1/fan_in), biases N(0, 0.25)), scaled to the bounds.
        ``"uniform"``: i.i.d. uniform inputs on the bounds (a_t ~ U(-1, 1)).
        A callable ``policy(state, rng) -> u`` returns u (m,) in input coordinates; the OU noise
        is added to it as well (pass ``ou_sigma=0`` for the pure policy).
    ou_theta : float
        OU mean reversion per step, in [0, 2).
    ou_sigma : float
        OU noise scale per step, >= 0, in half-widths of the bounds.
    start : str
        One of ``env.starts``.
    progress : bool
        Show a tqdm progress bar over episodes.

    Returns
    -------
    Dataset
        ``inputs`` are the inputs actually applied (after clipping). ``meta`` records the env
        (``to_dict``), seed, policy, OU parameters, start, episodes, steps, state and input
        names, and the env seeds.
    """
    env = _check_preset(env)
    episodes = check_positive_int(episodes, "episodes")
    steps = check_positive_int(steps, "steps")
    seed = check_positive_int(seed, "seed", minimum=0)
    ou_theta = float(ou_theta)
    ou_sigma = float(ou_sigma)
    if not (0.0 <= ou_theta < 2.0):
        raise ValueError(f"ou_theta must be in [0, 2), got {ou_theta}")
    if not (ou_sigma >= 0.0) or not math.isfinite(ou_sigma):
        raise ValueError(f"ou_sigma must be finite and >= 0, got {ou_sigma}")
    if callable(policy):
        policy_name = f"callable:{getattr(policy, '__qualname__', type(policy).__name__)}"
    elif policy in ("random", "uniform"):
        policy_name = policy
    else:
        raise ValueError(f"policy must be 'random', 'uniform' or a callable, got {policy!r}")
    env._check_start(start)

    from tqdm.auto import tqdm

    S, U, env_seeds = [], [], []
    for child in tqdm(np.random.SeedSequence(seed).spawn(episodes), desc=f"collect {env.env_id}",
                      disable=not progress):
        env_seed = int(child.generate_state(1, dtype=np.uint32)[0])
        pol = _episode_policy(policy, np.random.default_rng(child), env, ou_theta, ou_sigma)
        out = rollout(env, pol, env_seed, steps=steps, start=start, phases=False)
        S.append(out["states"])
        U.append(out["inputs"])
        env_seeds.append(env_seed)
    meta = {
        "env": env.to_dict(),
        "seed": seed,
        "policy": policy_name,
        "ou_theta": ou_theta,
        "ou_sigma": ou_sigma,
        "start": start,
        "episodes": episodes,
        "steps": steps,
        "state_names": list(env.state_names),
        "input_names": list(env.input_names),
        "env_seeds": env_seeds,
    }
    if policy == "random":
        meta["actor"] = {"hidden": _ACTOR_HIDDEN, "activation": "tanh"}
    return Dataset.from_trajectories(S, U, meta=meta)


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
):
    """Run a controller in the real gymnasium environment, one episode per seed.

    Controller protocol: ``ctrl.reset()`` (if it exists) at the start of each episode, then
    ``u = ctrl(state)`` each step, u (m,) in preset input coordinates. After each call the
    optional attributes ``last_success`` (bool, default True), ``last_status`` (str),
    ``last_iterations`` (int) and ``last_solve_time`` (seconds; default the measured wall time
    of the call) are read, so a plain callable works too.

    An input outside ``env.action_bounds`` by more than 1e-9 is counted as a bound violation;
    it is then clipped to the bounds before it is sent, so the env always receives a valid
    action (the recorded ``inputs`` are the clipped ones).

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

    Returns
    -------
    df : pandas.DataFrame
        One row per episode with columns ``seed``, ``start``, ``return`` (sum of env rewards),
        ``success``, ``steps_to_success`` (None where the env has no success criterion or the
        episode failed), ``steps``, ``terminated``, ``truncated``, ``bound_violations``,
        ``max_violation``, ``phase_steps`` (steps whose input a phase set),
        ``solver_failures`` (steps with ``last_success`` False), ``failure_statuses`` (``status:count`` of those steps), ``mean_iterations``,
        ``median_solve_ms``, ``max_solve_ms`` and ``final_<state name>`` for each state entry.
    trajectories : list of dict, only if ``return_trajectories``
        Per episode: ``seed``, ``states`` (T + 1, n), ``inputs`` (T, m), ``raw_inputs`` (T, m),
        ``rewards`` (T,), ``solve_ms`` (T,), ``phases`` (T,).
    """
    import pandas as pd
    from tqdm.auto import tqdm

    env = _check_preset(env)
    if not callable(ctrl):
        raise TypeError(f"ctrl must be callable, got {type(ctrl).__name__}")
    env._check_start(start)
    seeds = [check_positive_int(s, "seed", minimum=0) for s in seeds]
    if not seeds:
        raise ValueError("evaluate needs at least one seed")
    if steps is not None:
        steps = check_positive_int(steps, "steps")

    rows, trajectories = [], []
    for s in tqdm(seeds, desc=f"evaluate {env.env_id}", disable=not progress):
        solve_ms, ok_flags, statuses, iters = [], [], [], []

        def pol(x):
            t0 = time.perf_counter()
            u = ctrl(x)
            wall = time.perf_counter() - t0
            st = getattr(ctrl, "last_solve_time", None)
            solve_ms.append(1e3 * (wall if st is None else float(st)))
            ok_flags.append(bool(getattr(ctrl, "last_success", True)))
            statuses.append(str(getattr(ctrl, "last_status", "")))
            it = getattr(ctrl, "last_iterations", None)
            iters.append(np.nan if it is None else float(it))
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
            "phase_steps": int(sum(bool(p) for p in out["phases"])),
            "solver_failures": int(sum(not ok for ok in ok_flags)),
            "failure_statuses": ";".join(f"{k}:{v}" for k, v in sorted(fails.items())),
            "mean_iterations": float(np.nanmean(iters)) if np.any(np.isfinite(iters)) else np.nan,
            "median_solve_ms": float(np.median(ms)),
            "max_solve_ms": float(ms.max()),
        }
        row.update({f"final_{name}": float(v) for name, v in zip(env.state_names, X[-1])})
        rows.append(row)
        if return_trajectories:
            trajectories.append({
                "seed": s, "states": X, "inputs": out["inputs"], "raw_inputs": out["raw_inputs"],
                "rewards": out["rewards"], "solve_ms": ms, "phases": out["phases"],
            })
    df = pd.DataFrame(rows)
    return (df, trajectories) if return_trajectories else df
