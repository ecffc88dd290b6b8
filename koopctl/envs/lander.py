"""The LunarLanderContinuous-v3 preset: the DKRC paper's 6-D state, mean-power inputs, touchdown.

Everything that makes a lifted linear model land the lander lives here, so the library alone
lands it (``kc.evaluate(env, kc.LinearMPC(kc.load("models/lander_dkrc"), 30, env.Q, env.R,
env.bounds))``):

- **the input map** (:meth:`LanderPreset.to_action`): inputs are mean engine powers, produced
  below the engines' 50 % minimum by a sigma-delta modulator, so force and fuel are linear in u;
- **the touchdown phase** (:meth:`LanderPreset.default_phases`): engines off below y = 0.015;
- **the flight-data cut** (:meth:`LanderPreset.prepare_data`): games cut to upright free flight;
- **the hover input** (:meth:`LanderPreset.equilibrium_input`): the model's u0.

:class:`HeuristicPilot` (gymnasium's own pilot) and :class:`RandomPilot` are reference
controllers speaking the preset's inputs.
"""
from __future__ import annotations

import math
from typing import Any, Optional

import numpy as np

from .._validation import UnknownEnvironmentError, as_1d, as_2d
from ..data import Dataset
from . import _gym
from .preset import EnvPreset, Phase

__all__ = ["LanderPreset", "HeuristicPilot", "RandomPilot"]


class _SigmaDelta:
    """First-order sigma-delta (pulse-density) modulator for one engine of the lander.

    The engine can deliver a thrust fraction of 0 or anything in [``lo``, 1] (with a sign for
    the side engines); a requested mean fraction ``u`` with |u| < ``lo`` is produced as a
    deterministic pulse train. Each step the carried error e is added to the request,
    d = u + e, quantised to the nearest deliverable level q (0 for |d| < lo/2, ±lo for
    lo/2 <= |d| < lo, d itself up to ±1 above), and e <- d − q. |e| <= lo/2 always, so the
    running mean of q tracks u with an error that shrinks as 1/steps, and for |u| >= lo the
    output is u itself (once any earlier error has been paid out).
    """

    def __init__(self, lo: float, signed: bool) -> None:
        self.lo = float(lo)
        self.signed = bool(signed)
        self.error = 0.0

    def reset(self) -> None:
        self.error = 0.0

    def __call__(self, u: float) -> float:
        d = u + self.error
        a = abs(d)
        if a < 0.5 * self.lo:
            q = 0.0
        elif a < self.lo:
            q = self.lo
        else:
            q = min(a, 1.0)
        q = math.copysign(q, d) if self.signed else q
        self.error = d - q
        return q


class LanderPreset(EnvPreset):
    """LunarLanderContinuous-v3 (or LunarLander-v3 with ``continuous=True``).

    Notes
    -----
    **State and goal.** State ``[x, y, θ, ẋ, ẏ, θ̇]`` = observation entries
    ``[0, 1, 4, 2, 3, 5]`` in the env's normalised units (legs dropped; θ̇ is in units of
    0.4 rad/s, as the env reports it). Goal zeros(6): the observation puts the pad centre at
    x = 0 and subtracts the pad height plus the leg length from y, so a landed lander reads
    y ≈ 0 (slightly below: the legs compress).
    dt = 1/FPS = 0.02 s, 1000 steps. ``params`` holds gravity, wind settings, dt and the flag
    positions ``helipad_x_obs`` (±0.2) in observation units.

    *Inputs and the action map.* The DKRC paper's inputs are u1 ∈ [0, 1] (main engine) and
    u2 ∈ [−1, 1] (side engines, sign = side). gymnasium fires the main engine only for
    a0 > 0, at power (a0 + 1)/2 ∈ (0.5, 1], and a side engine only for |a1| > 0.5, at power
    |a1| ∈ (0.5, 1]: below 50 % an engine cannot run. With ``action_map="pdm"`` (default) the
    input is the mean engine power, bounds [0, 1] × [−1, 1], and :meth:`to_action` runs a
    deterministic first-order sigma-delta modulator per engine (stateful, reset with each
    episode by :meth:`reset`): a request of at least 50 % is sent as that power, a smaller one as
    pulses of 50 % (and off) whose running sum stays within a quarter pulse of the requested
    sum. The engines' mean force, and the env's fuel charge (0.3 per unit of main power,
    0.03 per unit of side power, per step), are then linear in u, which is what a lifted
    linear model assumes. With ``action_map="identity"`` the input is the env action itself,
    bounds the action space [−1, 1]²: the force jumps from 0 to 50 % at a0 = 0 and a linear fit
    straddles that jump. Fitted on random-input games (upright flight,
    ``studies/lunar_lander.py``), the "pdm" map's main-engine gain and hover input come out
    close to the true power's, while the identity map's fit puts the jump into the intercept
    (a hover input far from the true one) and its controllers hold the lander above the pad
    (``docs/results/lander.md``).
    :meth:`engine_power` turns env actions into the powers gymnasium applies (so a pilot
    that speaks env actions, like gymnasium's heuristic, can be fed through the map
    unchanged), :meth:`replay_actions` the inputs of an episode into the actions sent.
    ``bounds`` and ``evaluate``'s bound violations are in these input coordinates.

    *Dynamics are stochastic.* gymnasium's reset ignores options and pushes the lander with
    a random force (initial ẋ up to ±0.8); every engine firing moves the impulse point by a
    random dispersion, so one step's main-engine impulse varies by ±50 % in size and ±25 %
    sideways. Only seeds make episodes repeatable.

    *Goal, u0 and contact.* A lifted model of free flight knows no contact forces. At the goal
    the model's input u0 is the hover power (about 0.56), which holds a lander whose legs
    just touch the pad; a lander resting on the pad is held by the ground for any input below
    that, and it only counts as landed (+100, the episode ends) once Box2D puts it to sleep,
    which any engine firing prevents. A controller that tracks the goal therefore never
    lands by itself: the preset's phase ``"touchdown"`` cuts the engines once y <= 0.015 (10 cm
    above the pad; :attr:`touchdown_y`), in every :func:`koopctl.rollout` and
    :func:`koopctl.evaluate` (``phases=()`` in make_env, or ``phases=False`` in evaluate, turns
    it off: then every Koopman controller hovers above the pad). u0 is the hover input of
    :meth:`equilibrium_input`. Default weights ``Q = diag(1, 1, 1, 1, 2,
    1)`` (the vertical speed weighted twice: a slower, gentler descent; chosen with DKRC +
    LQR on seeds 1000-1059, see the study) and ``R = 0.1 I₂``.

    *Training data.* :meth:`prepare_data` cuts games to upright free flight and
    :meth:`equilibrium_input` estimates the hover input from them; a model for the controllers
    above is fitted as::

        flight = env.prepare_data(kc.collect(env, episodes=5, steps=1000, seed=0,
                                             policy="uniform"))
        model = kc.KoopmanModel(kc.Identity(), u0=env.equilibrium_input(flight),
                                ridge=1e-2).fit(flight, goal=env.goal)

    Option (a make_env keyword): ``action_map`` ``"pdm"`` (default) or ``"identity"``.
    """

    action_maps = ("pdm", "identity")
    # 8-D obs [x, y, vx, vy, angle, angvel, leg1, leg2] -> 6-D state [x, y, θ, vx, vy, ω]
    _obs_index = np.array([0, 1, 4, 2, 3, 5])
    # gymnasium's LunarLander: the main engine fires for a0 > 0 at power (a0 + 1)/2 in (0.5, 1];
    # the side engines fire for |a1| > 0.5 at power |a1| in (0.5, 1]. An action a hair above a
    # threshold (_ON_EPS) gives power 0.5 (to float32 precision).
    _MIN_POWER = 0.5
    _ON_EPS = 1e-6

    kind = "lander"
    default_goal = (0.0,) * 6
    default_Q = tuple(tuple(float(v) for v in row) for row in np.diag([1.0, 1.0, 1.0, 1.0, 2.0, 1.0]))
    default_R = ((0.1, 0.0), (0.0, 0.1))
    options = {"action_map": "pdm"}
    #: height (observation units; 0.015 is 10 cm above the pad) below which the engines are cut.
    #: Chosen with the shipped DKRC model (LQR and LinearMPC(30)) among 0.01-0.03: higher cuts let
    #: the lander fall further, touch down on one leg and tip onto its hull (docs/results/lander.md).
    touchdown_y = 0.015
    #: the free-flight envelope models are fitted in (rad), and steps trimmed at each game's end
    max_tilt = 0.5
    end_trim = 5

    # ------------------------------------------------------------------ construction
    @classmethod
    def gym_target(cls, env_id, gym_kwargs, options):
        _gym.require_box2d()
        kwargs = dict(gym_kwargs)
        if options.get("action_map") not in cls.action_maps:
            raise ValueError(f"make_env({env_id!r}): action_map must be one of "
                             f"{list(cls.action_maps)}, got {options.get('action_map')!r}")
        if env_id == "LunarLanderContinuous-v3":
            if kwargs.get("continuous", True) is not True:
                raise ValueError("LunarLanderContinuous-v3 is continuous; do not pass continuous=False")
            return "LunarLander-v3", {**kwargs, "continuous": True}
        if not kwargs.get("continuous", False):
            raise UnknownEnvironmentError(
                f"{env_id}: the action space is Discrete (Discrete(4)); koopctl needs Box "
                "observation and action spaces; pass continuous=True or use "
                "'LunarLanderContinuous-v3'"
            )
        return env_id, kwargs

    def setup(self, env) -> None:
        from gymnasium.envs.box2d import lunar_lander as ll

        un = env.unwrapped
        self.dt = 1.0 / ll.FPS
        env.reset(seed=0)  # the helipad is laid out in reset
        half_w = ll.VIEWPORT_W / ll.SCALE / 2
        self.params = {
            "gravity": float(un.gravity),
            "enable_wind": bool(un.enable_wind),
            "wind_power": float(un.wind_power),
            "turbulence_power": float(un.turbulence_power),
            "dt": self.dt,
            "helipad_x_obs": (float((un.helipad_x1 - half_w) / half_w),
                              float((un.helipad_x2 - half_w) / half_w)),
        }
        self.state_names = ["x", "y", "theta", "vx", "vy", "omega"]
        self.input_names = ["main", "lateral"]
        self._modulators = self._new_modulators()

    @property
    def action_map(self) -> str:
        """``"pdm"`` (inputs are mean engine powers) or ``"identity"`` (inputs are env actions)."""
        return self.options["action_map"]

    def input_space(self, env):
        if self.action_map == "pdm":  # inputs are mean engine powers, not env actions
            return np.array([0.0, -1.0]), np.array([1.0, 1.0])
        return super().input_space(env)

    def default_phases(self) -> tuple[Phase, ...]:
        """Touchdown: engines off once y <= :attr:`touchdown_y` (see the class notes)."""
        return (self.touchdown_phase(),)

    @classmethod
    def touchdown_phase(cls, height: Optional[float] = None) -> Phase:
        """The phase ``"touchdown"``: zero input while y <= ``height`` (default :attr:`touchdown_y`)."""
        return Phase.below("touchdown", index=1,
                           threshold=cls.touchdown_y if height is None else float(height),
                           input=np.zeros(2))

    def _new_modulators(self) -> tuple[_SigmaDelta, _SigmaDelta]:
        # the smallest powers the env delivers for the "just on" actions of _power_to_action
        main_lo = (1.0 + self._ON_EPS) / 2.0
        side_lo = self._MIN_POWER + self._ON_EPS
        return (_SigmaDelta(main_lo, signed=False), _SigmaDelta(side_lo, signed=True))

    def reset_action_map(self) -> None:
        """Reset the pulse-density modulators (done by :meth:`reset` at every episode start)."""
        for mod in getattr(self, "_modulators", ()):
            mod.reset()

    def reset_env(self, env, seed, start):
        self.reset_action_map()
        return super().reset_env(env, seed, start)

    def state_map(self, O):
        return O[:, self._obs_index].copy()

    def state_bounds(self, env):
        """The observation space's bounds of the selected entries (the state map is a selection)."""
        space = env.observation_space
        return (np.asarray(space.low, dtype=float)[self._obs_index],
                np.asarray(space.high, dtype=float)[self._obs_index])

    @classmethod
    def _power_to_action(cls, main: float, side: float) -> np.ndarray:
        """Engine powers (0 or [0.5, 1]; side signed) -> the env action that produces them."""
        a0 = -1.0 if main <= 0.0 else max(2.0 * main - 1.0, cls._ON_EPS)
        if side == 0.0:
            a1 = 0.0
        else:
            a1 = math.copysign(max(abs(side), cls._MIN_POWER + cls._ON_EPS), side)
        return np.array([a0, a1])

    def to_action(self, u):
        """Map an input ``[main, lateral]`` to the env action.

        ``action_map="pdm"`` (default): u is the mean engine power, main in [0, 1], lateral in
        [−1, 1] (sign = side), and a sigma-delta modulator (stateful, reset by :meth:`reset`)
        turns requests below the engines' 50 % minimum into pulses of 50 %, so the power
        averaged over a few steps is u. Inputs outside [0, 1] × [−1, 1] are clipped to it.
        ``action_map="identity"``: u is the env action itself.

        Parameters
        ----------
        u : array_like, (2,)

        Returns
        -------
        ndarray, (2,), float64
        """
        u = as_1d(u, "u", size=2)
        if self.action_map == "identity":
            return u.copy()
        main = self._modulators[0](float(np.clip(u[0], 0.0, 1.0)))
        side = self._modulators[1](float(np.clip(u[1], -1.0, 1.0)))
        return self._power_to_action(main, side)

    @staticmethod
    def engine_power(actions: Any) -> np.ndarray:
        """The engine powers gymnasium applies for env actions, as in ``LunarLander.step``.

        Parameters
        ----------
        actions : array_like, (T, 2)
            Env actions (after :meth:`to_action`).

        Returns
        -------
        ndarray, (T, 2)
            Main power (0 for a0 <= 0, else (clip(a0, 0, 1) + 1)/2) and signed side power
            (0 for |a1| <= 0.5, else sign(a1) clip(|a1|, 0.5, 1)); the env's fuel penalty per
            step is 0.3 main + 0.03 |side|.
        """
        A = np.clip(as_2d(actions, "actions", n_cols=2, allow_1d_row=True), -1.0, 1.0)
        main = np.where(A[:, 0] > 0.0, (np.clip(A[:, 0], 0.0, 1.0) + 1.0) * 0.5, 0.0)
        side = np.where(np.abs(A[:, 1]) > 0.5, np.sign(A[:, 1]) * np.clip(np.abs(A[:, 1]), 0.5, 1.0),
                        0.0)
        return np.column_stack([main, side])

    def replay_actions(self, inputs: Any) -> np.ndarray:
        """The env actions an episode's inputs produced, replayed through a fresh action map.

        The modulator is deterministic and reset at each episode start, so this reproduces the
        actions sent by :meth:`step` exactly; the live modulator is not touched.

        Parameters
        ----------
        inputs : array_like, (T, 2)
            The episode's inputs (``rollout(...)["inputs"]``).

        Returns
        -------
        ndarray, (T, 2)
        """
        U = as_2d(inputs, "inputs", n_cols=2, allow_1d_row=True)
        if self.action_map == "identity":
            return U.copy()
        mods = self._new_modulators()
        return np.array([self._power_to_action(mods[0](float(np.clip(u[0], 0.0, 1.0))),
                                               mods[1](float(np.clip(u[1], -1.0, 1.0))))
                         for u in U]).reshape(-1, 2)

    def augment_info(self, info):
        lander = self._env.unwrapped
        info["lander_awake"] = bool(lander.lander.awake)
        info["lander_crashed"] = bool(lander.game_over)
        info["legs_contact"] = (bool(lander.legs[0].ground_contact),
                                bool(lander.legs[1].ground_contact))
        return info

    def success(self, states, infos=None):
        """Success: the episode ended with the lander at rest between the flags, without crashing.

        That is, in the final info from :meth:`step`: ``lander_awake`` is False (Box2D put the
        body to sleep, which is what terminates the env with +100) and ``lander_crashed`` is
        False, and the final x lies within the flags (``params["helipad_x_obs"]``, ±0.2 in
        observation units). ``steps_to_success`` is the episode length T.

        Raises
        ------
        ValueError
            Without the infos of :meth:`step`, which carry the lander's awake flag.
        """
        X = as_2d(states, "states", n_cols=6)
        if isinstance(infos, dict):
            info = infos
        elif infos:
            info = infos[-1]
        else:
            info = None
        if info is None or "lander_awake" not in info:
            raise ValueError(
                "lander success needs the final info returned by EnvPreset.step "
                "(with key 'lander_awake')"
            )
        x1, x2 = self.params["helipad_x_obs"]
        ok = (not info["lander_awake"]) and (not info.get("lander_crashed", False)) \
            and (x1 <= X[-1, 0] <= x2)
        return (True, X.shape[0] - 1) if ok else (False, None)

    # ------------------------------------------------------------------ training data
    def prepare_data(self, data: Dataset, max_tilt: Optional[float] = None,
                     end_trim: Optional[int] = None) -> Dataset:
        """Each game cut before its first |θ| > ``max_tilt`` and before its last ``end_trim`` steps.

        A Koopman model has a constant input matrix, but the main engine's force turns with the
        hull (ẍ ∝ −sin θ·u1, ÿ ∝ cos θ·u1 − g), so a model fitted on a tumbling lander averages
        thrust over all directions: the vertical gain of u1 came out 0.038 per step on whole
        games instead of 0.045 on upright flight (true 0.048). The last steps of a game are
        ground contact (crash impulses are 30 times a normal step's velocity change). Games
        that keep 5 states or fewer are dropped.

        Parameters
        ----------
        data : Dataset
            Games collected with this preset, states (T + 1, 6).
        max_tilt : float, optional
            rad; default :attr:`max_tilt` (0.5).
        end_trim : int, optional
            Default :attr:`end_trim` (5); not trimmed from games of ``end_trim + 5`` steps or less.

        Returns
        -------
        Dataset
            ``meta`` is the input's plus ``flight_filter`` = {max_tilt, end_trim}.

        Raises
        ------
        ValueError
            If no game keeps more than 5 upright free-flight states.
        """
        max_tilt = self.max_tilt if max_tilt is None else float(max_tilt)
        end_trim = self.end_trim if end_trim is None else int(end_trim)
        S, U = [], []
        for x, u in zip(data.states, data.inputs):
            x = as_2d(x, "states", n_cols=6)
            T = u.shape[0] - end_trim if u.shape[0] > end_trim + 5 else u.shape[0]
            tilted = np.flatnonzero(np.abs(x[: T + 1, 2]) > max_tilt)
            k = int(tilted[0]) if tilted.size else T + 1  # states kept
            if k > 5:
                S.append(x[:k])
                U.append(u[: k - 1])
        if not S:
            raise ValueError("no game keeps more than 5 upright free-flight states")
        meta = dict(data.meta)
        meta["flight_filter"] = {"max_tilt": max_tilt, "end_trim": end_trim}
        return Dataset.from_trajectories(S, U, meta=meta)

    def equilibrium_input(self, data: Dataset, max_tilt: Optional[float] = None) -> np.ndarray:
        """The hover input: the one that cancels the mean acceleration of upright free flight, (2,).

        Free flight does not depend on x and y, so a least-squares fit
        Δ(ẋ, ẏ, θ̇) ≈ F (θ, θ̇) + G u + c over the transitions with |θ| < ``max_tilt`` gives
        u0 = −G⁺ c (0.58 from five games of :meth:`prepare_data`; the true hover power is 0.556).
        The local estimate of :class:`koopctl.KoopmanModel` (transitions nearest the goal in all
        six coordinates) gives nonsense here, (6.7, 0.7): the few transitions near the pad are
        fast descents and crashes.

        Parameters
        ----------
        data : Dataset
        max_tilt : float, optional
            Default :attr:`max_tilt`.

        Returns
        -------
        ndarray, (2,)

        Raises
        ------
        ValueError
            With fewer than 10 upright transitions.
        """
        max_tilt = self.max_tilt if max_tilt is None else float(max_tilt)
        X, U, Y = data.snapshots()
        sel = np.abs(X[:, 2]) < max_tilt
        if sel.sum() < 10:
            raise ValueError(f"only {int(sel.sum())} upright transitions; cannot estimate the hover input")
        G = np.hstack([X[sel][:, [2, 5]], U[sel], np.ones((int(sel.sum()), 1))])
        W = np.linalg.lstsq(G, (Y - X)[sel][:, 3:], rcond=None)[0]
        m = U.shape[1]
        return -np.linalg.pinv(W[2: 2 + m].T) @ W[2 + m]


# ---------------------------------------------------------------------------------- pilots
class HeuristicPilot:
    """gymnasium's heuristic lander pilot on the 6-D state (legs unknown), as preset inputs.

    Its env action is turned into engine powers by :meth:`LanderPreset.engine_power`, which the
    ``"pdm"`` map passes through unchanged.

    Parameters
    ----------
    env : LanderPreset
    """

    def __init__(self, env: LanderPreset) -> None:
        if not isinstance(env, LanderPreset):
            raise TypeError(f"HeuristicPilot needs a lander preset, got {type(env).__name__}")
        from gymnasium.envs.box2d.lunar_lander import heuristic

        self._heuristic = heuristic
        self._env = env
        self._gym = env.make()  # the heuristic reads only env.unwrapped.continuous

    def reset(self) -> None:
        """Nothing to reset (the pilot is memoryless)."""

    def __call__(self, x: Any) -> np.ndarray:
        x = as_1d(x, "x", size=6)
        obs = np.array([x[0], x[1], x[3], x[4], x[2], x[5], 0.0, 0.0])
        a = self._heuristic(self._gym, obs)
        return self._env.engine_power(a)[0] if self._env.action_map == "pdm" else np.asarray(a, float)


class RandomPilot:
    """Uniform random env actions (as ``action_space.sample()``), as preset inputs.

    Episode k (counted by :meth:`reset`) draws from ``numpy.random.default_rng([seed, k])``.

    Parameters
    ----------
    env : LanderPreset
    seed : int
    """

    def __init__(self, env: LanderPreset, seed: int = 0) -> None:
        if not isinstance(env, LanderPreset):
            raise TypeError(f"RandomPilot needs a lander preset, got {type(env).__name__}")
        self._env = env
        self._seed = int(seed)
        self._episode = -1
        self.reset()

    def reset(self) -> None:
        """Start the next episode's random stream."""
        self._episode += 1
        self._rng = np.random.default_rng([self._seed, self._episode])

    def __call__(self, x: Any) -> np.ndarray:
        a = self._rng.uniform(-1.0, 1.0, size=2)
        return self._env.engine_power(a)[0] if self._env.action_map == "pdm" else a
