"""Reinforcement-learning baselines: a thin adapter over Stable-Baselines3 (the extra ``rl``).

:func:`train_rl` trains DDPG, TD3 or SAC on an :class:`~koopctl.EnvPreset` with the RL Zoo's
published hyperparameters and returns an :class:`RLPolicy`, a controller like every other in
koopctl: ``u = policy(state)``, the input inside ``env.bounds``, ``reset()``, and the
``last_*`` attributes :func:`koopctl.evaluate` reads.

Stable-Baselines3 (and with it torch) is needed to *train* only. The trained actor network is
copied into numpy arrays, layer by layer, with a registry that raises on a layer it does not
know; the policy acts, saves and loads without torch or Stable-Baselines3. A saved policy is a
folder with ``policy.json`` (algorithm, steps, seed, hyperparameters, environment samples used,
training wall time, training episode returns, package versions) and ``actor.npz``.

This module never imports gymnasium: the training environment is ``env_preset.make()``, and the
observation and action maps go through the preset, so the policy sees the preset state (for the
pendulum, the observation itself) and acts in preset input coordinates bounded by
``env_preset.bounds`` (which may be narrower than the env's action space).

Default hyperparameters (rl-baselines3-zoo, ``hyperparams/<algo>.yml``; its benchmark reports the
mean ± std return of the trained deterministic agent):

========  =====================  ====================================================  ==============
algo      environment            settings                                              Zoo result
========  =====================  ====================================================  ==============
ddpg      Pendulum-v1            20k steps, γ 0.98, buffer 2e5, learning_starts 1e4,    −152 ± 94
                                 normal noise σ 0.1, train every episode with as many
                                 gradient steps as env steps, lr 1e-3, net [400, 300]
td3       Pendulum-v1            as DDPG                                               −152 ± 90
sac       Pendulum-v1            20k steps, lr 1e-3, otherwise SB3's defaults          −157 ± 89
ddpg/td3  LunarLanderContinuous  as the pendulum, 3e5 steps                            230 ± 92 (DDPG)
sac       LunarLanderContinuous  5e5 steps, batch 256, lr linear from 7.3e-4,          260 ± 65
                                 buffer 1e6, τ 0.01, γ 0.99, learning_starts 1e4,
                                 net [400, 300]
========  =====================  ====================================================  ==============

Environments the Zoo has no entry for get Stable-Baselines3's own defaults.
"""
from __future__ import annotations

import copy
import json
import os
import time
from pathlib import Path
from typing import Any, Optional, Sequence

import numpy as np

from ._validation import (DependencyNotInstalled, as_1d, check_no_kwargs, check_positive_int,
                          deprecated_alias, renamed_kwarg)
from ._version import __version__
from .io import _jsonable, write_folder

__all__ = ["RLPolicy", "train_rl", "zoo_hyperparams", "ALGOS"]

ALGOS = ("ddpg", "td3", "sac")
FORMAT_VERSION = 1
_SB3_HINT = 'the RL baselines need Stable-Baselines3; install it with `pip install "koopctl[rl]"`'
_POLICY_FILES = ("policy.json", "actor.npz")

# rl-baselines3-zoo hyperparams/{ddpg,td3,sac}.yml (Pendulum-v1, LunarLanderContinuous-v2).
# "noise_type"/"noise_std" are the Zoo's names for the action noise (in SB3's [-1, 1] action
# units); "lin_<x>" is its linear learning-rate schedule from x to 0.
_PENDULUM_DDPG = {
    "n_timesteps": 20000, "gamma": 0.98, "buffer_size": 200000, "learning_starts": 10000,
    "noise_type": "normal", "noise_std": 0.1, "gradient_steps": -1, "train_freq": [1, "episode"],
    "learning_rate": 1e-3, "policy_kwargs": {"net_arch": [400, 300]},
}
_ZOO = {
    ("ddpg", "pendulum"): _PENDULUM_DDPG,
    ("td3", "pendulum"): _PENDULUM_DDPG,
    ("sac", "pendulum"): {"n_timesteps": 20000, "learning_rate": 1e-3},
    ("ddpg", "lander"): {**_PENDULUM_DDPG, "n_timesteps": 300000},
    ("td3", "lander"): {**_PENDULUM_DDPG, "n_timesteps": 300000},
    ("sac", "lander"): {
        "n_timesteps": 500000, "batch_size": 256, "learning_rate": "lin_7.3e-4",
        "buffer_size": 1000000, "ent_coef": "auto", "gamma": 0.99, "tau": 0.01, "train_freq": 1,
        "gradient_steps": 1, "learning_starts": 10000, "policy_kwargs": {"net_arch": [400, 300]},
    },
}
_ZOO_SOURCE = "rl-baselines3-zoo hyperparams/{algo}.yml ({env})"
_ZOO_ENV = {"pendulum": "Pendulum-v1", "lander": "LunarLanderContinuous-v2"}
_NOISE_TYPES = ("normal", "ornstein-uhlenbeck")


# ---------------------------------------------------------------------------------- imports
def _sb3():
    """Import Stable-Baselines3 lazily, with koopctl's install hint if it is missing."""
    try:
        import stable_baselines3
        from stable_baselines3.common import callbacks, monitor, noise, vec_env  # noqa: F401
    except ImportError as exc:
        raise DependencyNotInstalled(f"{_SB3_HINT} ({exc})") from None
    return stable_baselines3


def _check_algo(algo: Any) -> str:
    if not isinstance(algo, str) or algo.lower() not in ALGOS:
        raise ValueError(f"algo must be one of {list(ALGOS)}, got {algo!r}")
    return algo.lower()


def zoo_hyperparams(env_preset: Any, algo: str = "ddpg") -> tuple[dict[str, Any], str]:
    """The RL Zoo's published hyperparameters for a preset, and where they come from.

    Parameters
    ----------
    env_preset : EnvPreset
    algo : {"ddpg", "td3", "sac"}

    Returns
    -------
    hyperparams : dict
        Zoo-style settings (``n_timesteps`` included; a copy, safe to modify). Empty for an
        environment the Zoo has no entry for.
    source : str
        ``"rl-baselines3-zoo hyperparams/ddpg.yml (Pendulum-v1)"`` or
        ``"stable-baselines3 defaults"``.
    """
    algo = _check_algo(algo)
    kind = getattr(env_preset, "kind", "generic")
    if (algo, kind) in _ZOO:
        return copy.deepcopy(_ZOO[algo, kind]), _ZOO_SOURCE.format(algo=algo, env=_ZOO_ENV[kind])
    return {}, "stable-baselines3 defaults"


# ---------------------------------------------------------------------------------- policy
def _linear(x: np.ndarray, p: dict[str, np.ndarray]) -> np.ndarray:
    return x @ p["weight"].T + p["bias"]


# The actor as numpy, layer by layer; a layer outside this registry raises (see _layers_from_torch).
_LAYERS = {
    "linear": _linear,
    "relu": lambda x, p: np.maximum(x, 0.0),
    "tanh": lambda x, p: np.tanh(x),
    "elu": lambda x, p: np.where(x > 0, x, np.expm1(np.minimum(x, 0.0))),
    "leaky_relu": lambda x, p: np.where(x > 0, x, p["negative_slope"] * x),
}


def _layers_from_torch(module, torch) -> list[dict[str, Any]]:
    """The layers of a ``torch.nn.Sequential`` (or one layer) as numpy dicts."""
    nn = torch.nn
    mods = list(module) if isinstance(module, nn.Sequential) else [module]
    out = []
    for mod in mods:
        if isinstance(mod, nn.Linear):
            b = mod.bias if mod.bias is not None else torch.zeros(mod.out_features)
            # kept in the trained float32 (exact, half the size); the forward pass is float64
            out.append({"type": "linear",
                        "weight": mod.weight.detach().cpu().float().numpy().copy(),
                        "bias": b.detach().cpu().float().numpy().copy()})
        elif isinstance(mod, nn.ReLU):
            out.append({"type": "relu"})
        elif isinstance(mod, nn.Tanh):
            out.append({"type": "tanh"})
        elif isinstance(mod, nn.ELU) and float(mod.alpha) == 1.0:
            out.append({"type": "elu"})
        elif isinstance(mod, nn.LeakyReLU):
            out.append({"type": "leaky_relu", "negative_slope": np.float64(mod.negative_slope)})
        elif isinstance(mod, (nn.Flatten, nn.Identity)):
            continue
        else:
            raise NotImplementedError(
                f"cannot convert the actor layer {mod!r} to numpy; supported: Linear, ReLU, Tanh, "
                f"ELU(alpha=1), LeakyReLU"
            )
    return out


def _actor_layers(model, algo: str, torch) -> list[dict[str, Any]]:
    """The deterministic actor of a trained SB3 model, squashed to [-1, 1], as numpy layers.

    DDPG/TD3: ``actor.mu`` (ending in tanh). SAC: ``tanh(actor.mu(actor.latent_pi(obs)))``, the
    mode of its squashed Gaussian (what ``predict(deterministic=True)`` returns).
    """
    from stable_baselines3.common.torch_layers import FlattenExtractor

    actor = model.actor
    if not isinstance(actor.features_extractor, FlattenExtractor):
        raise NotImplementedError(
            f"only the flat MLP policy is supported, found the features extractor "
            f"{type(actor.features_extractor).__name__}"
        )
    if algo == "sac":
        if getattr(actor, "use_sde", False):
            raise NotImplementedError("SAC with use_sde=True is not supported by RLPolicy")
        layers = _layers_from_torch(actor.latent_pi, torch) + _layers_from_torch(actor.mu, torch)
        layers.append({"type": "tanh"})
    else:
        layers = _layers_from_torch(actor.mu, torch)
        if not layers or layers[-1]["type"] != "tanh":
            raise NotImplementedError("expected the DDPG/TD3 actor to end in tanh (squash_output)")
    return layers


class RLPolicy:
    """A trained RL actor as a koopctl controller: state (n,) in, bounded input (m,) out.

    Build one with :func:`train_rl` or :meth:`load`. The actor runs in numpy (float64 arithmetic
    on the trained float32 weights, stored as they are), so acting needs neither torch nor
    Stable-Baselines3; it agrees with SB3's ``predict(obs, deterministic=True)`` to float32
    round-off.

    The network's output a ∈ [-1, 1]^m (tanh) is mapped affinely onto the preset's bounds,
    u = low + (a + 1)(high − low)/2, as SB3 does; the final clip to the bounds only removes
    round-off (the map cannot leave them).

    Attributes
    ----------
    algo : str
        ``"ddpg"``, ``"td3"`` or ``"sac"``.
    n_state, n_input : int
    bounds_ : tuple of ndarray, ((m,), (m,))
        ``(low, high)`` of the input, as on every koopctl controller (``action_bounds``: its
        deprecated name).
    meta : dict
        Training record: ``algo``, ``env`` (the preset's ``to_dict``), ``steps`` (asked for),
        ``env_samples`` (environment transitions used), ``train_time_s`` (wall time of
        ``learn``), ``seed``, ``hyperparams``, ``hyperparams_source``, ``train_episode_returns``,
        ``versions``.
    sb3_model : object or None
        The Stable-Baselines3 model right after :func:`train_rl` (None after :meth:`load`).
    last_success : bool
        Always True (a forward pass cannot fail).
    last_status : str
    last_iterations : int
        0: no solver iterations.
    last_solve_time : float
        Wall time of the last call, seconds.
    """

    def __init__(self, layers: list[dict[str, Any]], bounds: tuple[Any, Any] = None,
                 meta: dict[str, Any] = None, **renamed: Any) -> None:
        bounds = renamed_kwarg(renamed, "action_bounds", "bounds", bounds, None, "RLPolicy")
        check_no_kwargs(renamed, "RLPolicy")
        if bounds is None or meta is None:
            raise TypeError("RLPolicy needs the input bounds (bounds=(low, high)) and meta")
        self._layers = layers
        low, high = (np.asarray(b, dtype=np.float64).reshape(-1) for b in bounds)
        self.bounds_ = (low, high)
        self.meta = dict(meta)
        self.algo = str(self.meta.get("algo", "?"))
        first = next(l for l in layers if l["type"] == "linear")
        last = next(l for l in reversed(layers) if l["type"] == "linear")
        self.n_state = int(first["weight"].shape[1])
        self.n_input = int(last["weight"].shape[0])
        if low.shape != (self.n_input,) or high.shape != (self.n_input,):
            raise ValueError(f"bounds must be two ({self.n_input},) vectors")
        self.sb3_model = None
        self.checkpoints: list = []  # (environment steps, RLPolicy) from train_rl(checkpoints=...)
        self.reset()

    action_bounds = deprecated_alias("bounds_", "action_bounds")

    def __repr__(self) -> str:
        return (f"RLPolicy({self.algo!r}, n_state={self.n_state}, n_input={self.n_input}, "
                f"env_samples={self.meta.get('env_samples')})")

    # ------------------------------------------------------------------ controller protocol
    def reset(self) -> None:
        """Nothing is carried between samples; resets the status attributes."""
        self.last_success = True
        self.last_status = "not called"
        self.last_iterations = 0
        self.last_solve_time = 0.0

    def actor(self, X: Any) -> np.ndarray:
        """The actor's squashed output a ∈ [-1, 1]^m for states in rows.

        Parameters
        ----------
        X : array_like, (T, n)

        Returns
        -------
        ndarray, (T, m)
        """
        from ._validation import as_2d

        # float32 first: the network was trained on (and SB3 feeds it) float32 observations
        h = as_2d(X, "X", n_cols=self.n_state).astype(np.float32).astype(np.float64)
        for layer in self._layers:
            h = _LAYERS[layer["type"]](h, layer)
        return h

    def act(self, X: Any) -> np.ndarray:
        """Inputs for states in rows, inside :attr:`bounds_`; (T, n) -> (T, m)."""
        low, high = self.bounds_
        a = self.actor(X)
        return np.clip(low + 0.5 * (a + 1.0) * (high - low), low, high)

    def __call__(self, x: Any) -> np.ndarray:
        """The input for state ``x`` (n,); returns (m,) inside :attr:`bounds_`."""
        t0 = time.perf_counter()
        x = as_1d(x, "state", size=self.n_state)
        u = self.act(x[None, :])[0]
        self.last_success, self.last_status, self.last_iterations = True, "ok", 0
        self.last_solve_time = time.perf_counter() - t0
        return u

    # ------------------------------------------------------------------ save / load
    def save(self, path: str | os.PathLike) -> Path:
        """Write the policy to the folder ``path`` (``policy.json`` + ``actor.npz``).

        Written beside its destination and renamed into place; an existing policy folder at
        ``path`` is replaced, any other non-empty folder is left alone (FileExistsError).
        """
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists() and not (path / "policy.json").exists() and any(path.iterdir()):
            raise FileExistsError(f"{path} exists and is not a koopctl RL policy folder; not overwriting it")
        arrays, spec = {}, []
        for i, layer in enumerate(self._layers):
            entry = {"type": layer["type"]}
            for k, v in layer.items():
                if k == "type":
                    continue
                if isinstance(v, np.ndarray):
                    arrays[f"layer{i}/{k}"] = v
                    entry[k] = f"layer{i}/{k}"
                else:
                    entry[k] = float(v)
            spec.append(entry)
        doc = {
            "format_version": FORMAT_VERSION,
            "class": "RLPolicy",
            "n_state": self.n_state,
            "n_input": self.n_input,
            "action_bounds": [self.bounds_[0].tolist(), self.bounds_[1].tolist()],  # file key kept
            "layers": spec,
            **{k: v for k, v in self.meta.items() if k not in ("layers", "action_bounds")},
        }
        return write_folder(path, {"policy.json": doc}, {"actor.npz": arrays})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "RLPolicy":
        """Load a policy saved by :meth:`save` (needs neither torch nor Stable-Baselines3).

        Raises
        ------
        FileNotFoundError
            No policy folder at ``path``.
        ModelVersionError
            Written in another format version.
        """
        from ._validation import ModelVersionError

        path = Path(path)
        if not (path / "policy.json").is_file():
            raise FileNotFoundError(f"no koopctl RL policy at {path} (expected {path / 'policy.json'})")
        with open(path / "policy.json") as f:
            doc = json.load(f)
        if doc.get("format_version") != FORMAT_VERSION or doc.get("class") != "RLPolicy":
            written = doc.get("versions", {}).get("koopctl", "an unknown version")
            raise ModelVersionError(
                f"{path} was written by koopctl {written} as {doc.get('class')!r} format "
                f"{doc.get('format_version')}; this koopctl {__version__} reads RLPolicy format "
                f"{FORMAT_VERSION}"
            )
        with np.load(path / "actor.npz", allow_pickle=False) as f:
            arrays = {k: f[k] for k in f.files}
        layers = []
        for entry in doc["layers"]:
            if entry["type"] not in _LAYERS:
                raise ValueError(f"{path}: unknown layer type {entry['type']!r}")
            layer = {"type": entry["type"]}
            for k, v in entry.items():
                if k != "type":
                    layer[k] = arrays[v] if isinstance(v, str) else np.float64(v)
            layers.append(layer)
        meta = {k: v for k, v in doc.items()
                if k not in ("format_version", "class", "n_state", "n_input", "action_bounds", "layers")}
        meta["versions_saved"] = meta.pop("versions", {})
        pol = cls(layers, tuple(doc["action_bounds"]), meta)
        if (pol.n_state, pol.n_input) != (doc["n_state"], doc["n_input"]):
            raise ValueError(f"{path}: stored layers do not match the stored sizes")
        return pol


# ---------------------------------------------------------------------------------- training
def _vec_env(env_preset, sb3):
    """A one-env SB3 VecEnv over ``env_preset.make()`` that speaks preset states and inputs.

    Observations go through ``env_preset.observe`` (also the ``terminal_observation`` SB3 uses
    to bootstrap at time limits), actions are preset inputs in ``env_preset.bounds``
    mapped by ``env_preset.to_action`` (a stateful map, such as the lander's engine modulator, is
    restarted with each episode through ``env_preset.reset_action_map``). The Monitor records the
    training episodes' returns.
    """
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv, VecEnvWrapper

    raw = DummyVecEnv([lambda: Monitor(env_preset.make())])
    Box = type(raw.action_space)
    low, high = env_preset.bounds
    act_space = Box(low=low.astype(np.float32), high=high.astype(np.float32), dtype=np.float32)
    n = env_preset.n_state
    obs_space = Box(low=-np.inf, high=np.inf, shape=(n,), dtype=np.float32)

    # a stateful input map (the lander's sigma-delta engines) restarts with every episode
    restart = getattr(env_preset, "reset_action_map", None) or (lambda: None)

    class PresetVecEnv(VecEnvWrapper):
        def _obs(self, obs):
            return np.asarray(env_preset.observe(np.asarray(obs, dtype=np.float64)),
                              dtype=np.float32).reshape(-1, n)

        def reset(self):
            restart()
            return self._obs(self.venv.reset())

        def step_async(self, actions):
            acts = np.asarray(actions, dtype=np.float64).reshape(self.num_envs, -1)
            env_acts = np.stack([env_preset.to_action(a) for a in acts]).astype(np.float32)
            self.venv.step_async(env_acts)

        def step_wait(self):
            obs, rewards, dones, infos = self.venv.step_wait()
            if np.any(dones):  # DummyVecEnv has reset the env already
                restart()
            for info in infos:
                if "terminal_observation" in info:
                    info["terminal_observation"] = self._obs(info["terminal_observation"])[0]
            return self._obs(obs), rewards, dones, infos

    return PresetVecEnv(raw, observation_space=obs_space, action_space=act_space), raw


def _sb3_kwargs(hp: dict[str, Any], algo_cls, m: int) -> dict[str, Any]:
    """Zoo-style settings -> keyword arguments of the SB3 constructor (unknown ones raise)."""
    import inspect

    from stable_baselines3.common.noise import NormalActionNoise, OrnsteinUhlenbeckActionNoise

    hp = copy.deepcopy(hp)  # SB3 writes into policy_kwargs (DDPG adds n_critics=1)
    hp.pop("n_timesteps", None)
    hp.pop("policy", None)
    kw: dict[str, Any] = {}
    noise_type, noise_std = hp.pop("noise_type", None), hp.pop("noise_std", None)
    if noise_type is not None:
        if noise_type not in _NOISE_TYPES:
            raise ValueError(f"noise_type must be one of {list(_NOISE_TYPES)}, got {noise_type!r}")
        sigma = float(0.1 if noise_std is None else noise_std) * np.ones(m)
        Noise = NormalActionNoise if noise_type == "normal" else OrnsteinUhlenbeckActionNoise
        kw["action_noise"] = Noise(mean=np.zeros(m), sigma=sigma)
    elif noise_std is not None:
        raise ValueError("noise_std needs noise_type ('normal' or 'ornstein-uhlenbeck')")
    lr = hp.get("learning_rate")
    if isinstance(lr, str):
        if not lr.startswith("lin_"):
            raise ValueError(f"learning_rate must be a number or 'lin_<x>', got {lr!r}")
        lr0 = float(lr[4:])
        hp["learning_rate"] = lambda progress_remaining: progress_remaining * lr0
    if isinstance(hp.get("train_freq"), list):
        hp["train_freq"] = tuple(hp["train_freq"])
    allowed = set(inspect.signature(algo_cls.__init__).parameters) - {
        "self", "policy", "env", "seed", "device", "verbose", "tensorboard_log", "_init_setup_model"}
    unknown = sorted(set(hp) - allowed)
    if unknown:
        raise TypeError(
            f"{algo_cls.__name__} got unexpected hyperparameter(s): {', '.join(unknown)} "
            f"(allowed: n_timesteps, noise_type, noise_std and {', '.join(sorted(allowed))})"
        )
    kw.update(hp)
    return kw


def _progress_callback(total: int, desc: str):
    from stable_baselines3.common.callbacks import BaseCallback
    from tqdm.auto import tqdm

    class TqdmCallback(BaseCallback):
        def _on_training_start(self):
            self.bar = tqdm(total=total, desc=desc)

        def _on_step(self):
            self.bar.update(self.training_env.num_envs)
            return True

        def _on_training_end(self):
            self.bar.close()

    return TqdmCallback()


def _checkpoint_callback(marks: list, snaps: list, algo: str, torch):
    """Copy the actor (as numpy layers) into ``snaps`` once the step count has reached each mark.

    Taken at the start of a rollout (after the training on the steps so far) and at the end of
    training, so a checkpoint at k steps is the actor trained on the first k' ≥ k steps (k' = k
    when k is a multiple of the training frequency, as 200-step episodes are for the pendulum).
    """
    from stable_baselines3.common.callbacks import BaseCallback

    class CheckpointCallback(BaseCallback):
        # at the start of a rollout the actor has been trained on every step collected so far
        def _snap(self):
            while marks and self.num_timesteps >= marks[0]:
                snaps.append((int(self.num_timesteps), _actor_layers(self.model, algo, torch)))
                marks.pop(0)

        def _on_rollout_start(self):
            self._snap()

        def _on_training_end(self):
            self._snap()

        def _on_step(self):
            return True

    return CheckpointCallback()


def train_rl(
    env_preset: Any,
    algo: str = "ddpg",
    steps: int = 20000,
    seed: int = 0,
    hyperparams: Optional[dict[str, Any]] = None,
    progress: bool = True,
    num_threads: Optional[int] = None,
    checkpoints: Sequence[int] = (),
) -> RLPolicy:
    """Train DDPG, TD3 or SAC with Stable-Baselines3 on a preset; return the policy.

    Parameters
    ----------
    env_preset : EnvPreset
        From :func:`koopctl.make_env`; trained on ``env_preset.make()`` (see the module notes).
    algo : {"ddpg", "td3", "sac"}
    steps : int
        Environment steps (transitions) to train on: SB3's ``total_timesteps``.
    seed : int
        Seeds the networks, the replay sampling, the exploration noise and the env's first
        reset (SB3's ``seed``); the same seed gives the same policy on the same machine.
    hyperparams : dict, optional
        Overrides of the Zoo defaults (:func:`zoo_hyperparams`), in the Zoo's names: any SB3
        constructor argument plus ``noise_type`` / ``noise_std``; ``n_timesteps`` is ignored
        (``steps`` rules). Unknown names raise TypeError.
    progress : bool
        Show a tqdm bar over environment steps.
    num_threads : int, optional
        torch intra-op threads during training (restored afterwards); None leaves torch's setting.
    checkpoints : sequence of int
        Environment-step counts at which a copy of the actor is kept (for a learning curve:
        evaluate each with :func:`koopctl.evaluate`); they read nothing random, so the trained
        policy is the same with or without them.

    Returns
    -------
    RLPolicy
        With ``meta["env_samples"]`` (transitions collected, = ``steps``) and
        ``meta["train_time_s"]`` (wall time of ``learn``); the SB3 model is kept in
        ``sb3_model``, and ``checkpoints`` is a list of (environment steps, RLPolicy), one per
        reached entry of ``checkpoints``.

    Raises
    ------
    DependencyNotInstalled
        Stable-Baselines3 (or torch) is missing; the message says ``pip install "koopctl[rl]"``.
    """
    algo = _check_algo(algo)
    steps = check_positive_int(steps, "steps")
    seed = check_positive_int(seed, "seed", minimum=0)
    if hyperparams is not None and not isinstance(hyperparams, dict):
        raise TypeError(f"hyperparams must be a dict, got {type(hyperparams).__name__}")
    if not (callable(getattr(env_preset, "make", None)) and hasattr(env_preset, "bounds")):
        raise TypeError(f"env_preset must be an EnvPreset (koopctl.make_env), got {type(env_preset).__name__}")
    sb3 = _sb3()
    import torch

    algo_cls = {"ddpg": sb3.DDPG, "td3": sb3.TD3, "sac": sb3.SAC}[algo]
    hp, source = zoo_hyperparams(env_preset, algo)
    if hyperparams:
        hp.update(copy.deepcopy(hyperparams))
        source += " with overrides " + json.dumps(_jsonable(hyperparams), sort_keys=True)
    hp.pop("n_timesteps", None)
    kwargs = _sb3_kwargs(hp, algo_cls, env_preset.n_input)

    old_threads = torch.get_num_threads()
    if num_threads is not None:
        torch.set_num_threads(check_positive_int(num_threads, "num_threads"))
    venv, raw = _vec_env(env_preset, sb3)
    marks = sorted({check_positive_int(c, "checkpoint") for c in checkpoints})
    snaps: list = []
    try:
        model = algo_cls("MlpPolicy", venv, seed=seed, device="cpu", verbose=0, **kwargs)
        cbs = [_progress_callback(steps, f"{algo} {env_preset.env_id}")] if progress else []
        if marks:
            cbs.append(_checkpoint_callback(marks, snaps, algo, torch))
        cb = None if not cbs else (cbs[0] if len(cbs) == 1 else sb3.common.callbacks.CallbackList(cbs))
        t0 = time.perf_counter()
        model.learn(total_timesteps=steps, callback=cb, progress_bar=False)
        train_time = time.perf_counter() - t0
        layers = _actor_layers(model, algo, torch)
    finally:
        torch.set_num_threads(old_threads)
        venv.close()
    from .io import package_versions

    monitor = raw.envs[0]
    meta = {
        "algo": algo,
        "env": env_preset.to_dict(),
        "steps": steps,
        "env_samples": int(model.num_timesteps),
        "train_time_s": round(train_time, 3),
        "seed": seed,
        "hyperparams": hp,
        "hyperparams_source": source,
        "train_episode_returns": [round(float(r), 3) for r in monitor.get_episode_rewards()],
        "versions": {**package_versions(), "stable_baselines3": sb3.__version__},
    }
    policy = RLPolicy(layers, env_preset.bounds, _jsonable(meta))
    policy.sb3_model = model
    policy.checkpoints = [(k, RLPolicy(ls, env_preset.bounds,
                                       _jsonable({**meta, "env_samples": k, "checkpoint": k})))
                          for k, ls in snaps]
    return policy
