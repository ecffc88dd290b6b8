"""Oracles: the one formulation with an environment's true equations instead of a learned model.

- :class:`TrueModelMPC`: any preset whose :meth:`~koopctl.EnvPreset.true_dynamics` is known
  (the cart-pole's; a user's own preset), with the preset's Q, R, goal and input bounds, i.e.
  exactly the cost every Koopman controller minimises: what a perfect model achieves with that
  cost and horizon.
- :class:`OracleMPC`: Pendulum-v1 in [θ, θ̇] with the env's exact cost and swing-up guesses.
"""
from __future__ import annotations

import math
from typing import Any, Optional, Union

import casadi as ca
import numpy as np

from .._validation import check_positive_int
from .mpc import _PlanController, _check_terminal

__all__ = ["OracleMPC", "TrueModelMPC", "pendulum_dynamics"]

_PARAMS = ("g", "m", "l", "max_speed", "max_torque", "dt")


def _softplus(x: ca.SX, beta: float) -> ca.SX:
    """(1/β) log(1 + exp(βx)), evaluated without overflow."""
    bx = beta * x
    return (ca.fmax(bx, 0) + ca.log1p(ca.exp(-ca.fabs(bx)))) / beta


def pendulum_dynamics(params: dict[str, float], sharpness: float = 20.0) -> ca.Function:
    """Pendulum-v1's step as a CasADi Function ``f(s, u) -> s_next`` with s = [θ, θ̇].

    θ̇⁺ = clip(θ̇ + (3g/(2l) sin θ + 3/(m l²) u) dt, ±max_speed), θ⁺ = θ + θ̇⁺ dt (gymnasium's
    semi-implicit Euler). The clip is replaced by the smooth
    c(ω) = ω − sp(ω − M) + sp(−ω − M), sp(y) = log(1 + e^{βy})/β, β = ``sharpness``: it equals
    the clip to within e^{−β·d}/β at a distance d inside the bound (2e-10 one rad/s inside for
    β = 20) and is exactly odd, so the upright rest stays an equilibrium.

    Parameters
    ----------
    params : dict
        ``g, m, l, max_speed, dt`` (``EnvPreset.params`` of Pendulum-v1).
    sharpness : float
        β, in s/rad.
    """
    missing = [k for k in ("g", "m", "l", "max_speed", "dt") if k not in params]
    if missing:
        raise ValueError(f"pendulum parameters missing: {', '.join(missing)}")
    g, m, l, M, dt = (float(params[k]) for k in ("g", "m", "l", "max_speed", "dt"))
    s = ca.SX.sym("s", 2)
    u = ca.SX.sym("u", 1)
    th, thd = s[0], s[1]
    w = thd + (3 * g / (2 * l) * ca.sin(th) + 3.0 / (m * l**2) * u) * dt
    w = w - _softplus(w - M, sharpness) + _softplus(-w - M, sharpness)
    return ca.Function("pendulum", [s, u], [ca.vertcat(th + w * dt, w)], ["s", "u"], ["s_next"])


def pendulum_linearisation(params: dict[str, float]) -> tuple[np.ndarray, np.ndarray]:
    """The Jacobians (A (2, 2), B (2, 1)) of :func:`pendulum_dynamics` at the upright rest.

    s = [θ, θ̇] and u: A = [[1 + a·dt, dt], [a, 1]], B = [[b·dt], [b]] with a = 3g/(2l)·dt and
    b = 3/(m l²)·dt (the smooth speed clip has slope 1 to within e^{−β·max_speed} there).

    Parameters
    ----------
    params : dict
        As for :func:`pendulum_dynamics`.
    """
    f = pendulum_dynamics(params)
    s, u = ca.SX.sym("s", 2), ca.SX.sym("u", 1)
    jac = ca.Function("linearisation", [s, u], [ca.jacobian(f(s, u), s), ca.jacobian(f(s, u), u)])
    A, B = jac(np.zeros(2), np.zeros(1))
    return np.array(A), np.array(B)


def _angle_normalize(th):
    """Gymnasium's angle_normalize, ((θ + π) mod 2π) − π, in CasADi (derivative 1 between jumps)."""
    return th - 2 * math.pi * ca.floor((th + math.pi) / (2 * math.pi))


class _TrueModelPlan(_PlanController):
    """The multi-start first solve and the accept/fallback tail shared by the true-model MPCs."""

    def _best_first_solve(self, s0: np.ndarray, guesses: Any) -> tuple[Any, int]:
        """Solve from each first guess (no plan yet): the cheapest success, else the last answer,
        and the iterations summed over the solves."""
        best, sol, iters = None, None, 0
        for W0 in guesses:
            sol = self.transcription.solve(s0, self.ocp.rollout(s0, W0), W0)
            iters += max(sol.iterations, 0)
            if sol.success and (best is None or sol.cost < best.cost):
                best = sol
        return (best if best is not None else sol), iters

    def _finish(self, sol: Any, iters: int, shifted: Any) -> np.ndarray:
        """Record the iterations; fall back on a failed solve, else accept the plan clipped to the
        bounds (removing IPOPT's bound relaxation, ≤ 1e-6)."""
        self.last_iterations = int(iters)
        if not sol.success:
            return self._fallback(sol.status, shifted)
        sol.W = np.clip(sol.W, self._v_lo, self._v_hi)
        return self._accept(sol)


class OracleMPC(_TrueModelPlan):
    """MPC with the true Pendulum-v1 model and the environment's exact cost (an upper reference).

    Each sample solves, from the observed state converted to s = [θ, θ̇],

        min Σ_{k<L} angle_normalize(θ_k)² + 0.1 θ̇_k² + 0.001 u_k² + terminal
        s.t. s_{k+1} = f(s_k, u_k) (:func:`pendulum_dynamics`), −max_torque ≤ u_k ≤ max_torque,

    by multiple shooting and an NLP plugin (IPOPT by default), warm-started with the previous
    plan shifted by one sample. The stage cost is exactly the env's negative reward, so the
    horizon-L cost is the return the plan predicts. At the first sample after :meth:`reset` the
    problem is solved from ``n_starts`` initial guesses and the lowest-cost converged solution
    is kept, since swing-up problems have several local minima. The guesses are rollouts of
    simple policies on the true model: energy pumping with an upright LQR catch, the same after
    a quarter-second push either way, zero torque, and a half-second push against the current
    velocity. The observed angle is unwrapped to the plan's, so the warm start stays consistent
    when the pendulum passes through θ = ±π.

    Fallback on failure: the previous plan shifted; with none, zero torque.

    Parameters
    ----------
    env : EnvPreset
        A Pendulum-v1 preset (:func:`koopctl.make_env`); ``env.params`` gives the physics and
        ``env.bounds`` the input bounds.
    horizon : int
        Horizon L in samples (60 = 3 s).
    solver : str
        NLP plugin.
    solver_options : dict, optional
        Merged over :data:`~koopctl.controllers.NLP_SOLVER_OPTIONS`.
    terminal : {"dare", "none", "stage"} or array_like (2, 2)
        ``"dare"``: the DARE cost-to-go of the dynamics linearised upright, with the stage
        weights, applied to the wrapped output [angle_normalize(θ), θ̇]; ``"none"``: no terminal
        cost (the env has none); ``"stage"``: the stage weight; a matrix: weight on the wrapped
        output.
    n_starts : int
        Initial guesses tried at the first sample (1 to 5).
    on_failure : {"fallback", "raise"}
    cost : {"env", "preset"}
        ``"env"`` (default): the env's exact cost above. ``"preset"``: the preset's Q and R on
        its state error [cos θ − 1, sin θ, θ̇] and the input, the cost every Koopman controller
        minimises; with it the oracle measures what a perfect model achieves with that cost
        and horizon (``studies/controller_benchmark.py``, ``--oracle-costs``).

    Attributes
    ----------
    ocp : OptimalControlProblem
    transcription : MultipleShooting
    bounds_ : tuple of ndarray
    plan_ : tuple of ndarray or None
        Last plan (S (L+1, 2) with S = [θ, θ̇], U (L, 1)).
    """

    def __init__(
        self,
        env: Any,
        horizon: int = 60,
        solver: str = "ipopt",
        solver_options: Optional[dict[str, Any]] = None,
        terminal: Union[str, Any] = "dare",
        n_starts: int = 5,
        on_failure: str = "fallback",
        cost: str = "env",
    ) -> None:
        from .ocp import OptimalControlProblem

        params = getattr(env, "params", None)
        if getattr(env, "kind", None) != "pendulum" or not isinstance(params, dict) or any(
                k not in params for k in _PARAMS):
            raise ValueError("OracleMPC needs a Pendulum-v1 preset from koopctl.make_env "
                             f"(with params {', '.join(_PARAMS)}); got {env!r}; for another "
                             "preset with known equations use koopctl.TrueModelMPC(env)")
        horizon = check_positive_int(horizon, "horizon")
        self.n_starts = check_positive_int(n_starts, "n_starts")
        if self.n_starts > 5:
            raise ValueError(f"n_starts must be at most 5, got {self.n_starts}")
        terminal = _check_terminal(terminal)
        self.env_params = dict(params)
        self.n_state, self.n_input = 3, 1
        low, high = (np.asarray(b, dtype=float).reshape(1) for b in env.bounds)
        self.bounds_ = (low, high)
        if cost not in ("env", "preset"):
            raise ValueError(f"cost must be 'env' or 'preset', got {cost!r}")
        self.cost = cost
        f = pendulum_dynamics(params)
        s = ca.SX.sym("s", 2)
        wrapped = ca.Function("wrapped_state", [s], [ca.vertcat(_angle_normalize(s[0]), s[1])],
                              ["s"], ["y"])
        if cost == "env":
            h = wrapped
            Q, R = np.diag([1.0, 0.1]), np.array([[0.001]])
        else:  # the preset's weights on its state error [cos θ − 1, sin θ, θ̇] (the Koopman cost)
            h = ca.Function("preset_cost_output", [s], [ca.vertcat(ca.cos(s[0]) - 1, ca.sin(s[0]),
                                                                   s[1])], ["s"], ["y"])
            Q = np.asarray(env.Q, dtype=float)
            R = np.asarray(env.R, dtype=float)
        if isinstance(terminal, str) and terminal == "dare":
            # the DARE weight of the upright linearisation, applied to the wrapped output (whose
            # Jacobian upright is I): on the raw state a plan that goes over the top the other way
            # (θ → 2π) would pay (2π)²·P₁₁ at the end
            P = OptimalControlProblem(f, horizon, Q, R, cost_output=h, terminal="dare").P
            term_kw = dict(terminal=P, terminal_output=wrapped)
        elif isinstance(terminal, str):
            term_kw = dict(terminal=terminal)
        else:
            term_kw = dict(terminal=terminal, terminal_output=wrapped)
        ocp = OptimalControlProblem(f, horizon, Q, R, cost_output=h, bounds=(low, high),
                                    **term_kw)
        self.transcription = ocp.multiple_shooting(solver=solver, solver_options=solver_options)
        # upright LQR gain, used only inside the swing-up guesses of the first sample
        self._K = OptimalControlProblem(f, 1, Q, R, cost_output=h, terminal="dare").dare.K
        self._setup_plan(ocp, np.zeros(1), on_failure)

    @staticmethod
    def to_phase(x: np.ndarray) -> np.ndarray:
        """Observed state [cos θ, sin θ, θ̇] (3,) -> [θ, θ̇] (2,) with θ in [−π, π]."""
        return np.array([math.atan2(x[1], x[0]), x[2]])

    def _policy_rollout(self, s0: np.ndarray, push: float, n_push: int, L: int) -> np.ndarray:
        """Inputs (L, 1) of a swing-up policy simulated on the true model (numpy, exact clip).

        ``push`` · max torque for ``n_push`` steps, then energy pumping (dE/dt = u θ̇, so
        u = ±max·sign(θ̇) drives the energy E = ½(ml²/3)θ̇² − mg(l/2)(1 − cos θ) towards 0,
        its upright value) and, near the top, the upright LQR gain.
        """
        p = self.env_params
        g, m, l, M, dt = p["g"], p["m"], p["l"], p["max_speed"], p["dt"]
        umax = float(self.bounds_[1][0])
        umin = float(self.bounds_[0][0])
        th, thd = float(s0[0]), float(s0[1])
        U = np.empty((L, 1))
        for k in range(L):
            thn = (th + math.pi) % (2 * math.pi) - math.pi
            E = 0.5 * (m * l**2 / 3.0) * thd**2 - m * g * (l / 2.0) * (1.0 - math.cos(th))
            if k < n_push:
                u = push * (umax if push > 0 else -umin)
            elif abs(thn) < 0.6 and abs(thd) < 4.0:
                u = float(-(self._K @ np.array([thn, thd]))[0])
            else:
                u = (umax if thd >= 0 else umin) * (1.0 if E < 0 else -1.0)
            u = min(max(u, umin), umax)
            U[k, 0] = u
            thd = min(max(thd + (3 * g / (2 * l) * math.sin(th) + 3.0 / (m * l**2) * u) * dt, -M), M)
            th = th + thd * dt
        return U

    def _guesses(self, s0: np.ndarray, L: int) -> list[np.ndarray]:
        """Initial guesses for the first sample: swing-up policies of both directions, zero torque."""
        half = max(1, int(round(0.25 / self.env_params["dt"])))
        cands = [self._policy_rollout(s0, 0.0, 0, L),
                 self._policy_rollout(s0, 1.0, half, L),
                 self._policy_rollout(s0, -1.0, half, L),
                 np.zeros((L, 1)),
                 self._policy_rollout(s0, 1.0, 2 * half, L) if s0[1] < 0
                 else self._policy_rollout(s0, -1.0, 2 * half, L)]
        return cands[: self.n_starts]

    def _control(self, x: np.ndarray) -> np.ndarray:
        ocp = self.ocp
        s0 = self.to_phase(x)
        if self._plan_W is None:
            shifted = None
            sol, iters = self._best_first_solve(s0, self._guesses(s0, ocp.horizon))
        else:
            shifted = self._shifted()
            S0, W0 = shifted
            # unwrap the measured angle to the plan's branch, so the warm start is consistent
            s0[0] += 2 * math.pi * round((S0[0, 0] - s0[0]) / (2 * math.pi))
            sol = self.transcription.solve(s0, S0, W0)
            iters = sol.iterations
        return self._finish(sol, iters, shifted)

    def __repr__(self) -> str:
        return f"OracleMPC(horizon={self.ocp.horizon}, solver={self.transcription.solver!r})"


_TM_TERMINALS = ("stage", "none", "dare")


class TrueModelMPC(_TrueModelPlan):
    """MPC with a preset's true equations in the one formulation, with the preset's own cost.

    Each sample solves, from the observed state x (the preset's state coordinates),

        min Σ_{k<L} (x_k − x*)ᵀ Q (x_k − x*) + (u_k − u0)ᵀ R (u_k − u0) + terminal
        s.t. x_{k+1} = f(x_k, u_k) (``env.true_dynamics()``), u_lo ≤ u_k ≤ u_hi,

    with x* = ``env.goal``, Q, R = ``env.Q``, ``env.R`` and the bounds ``env.bounds``
    unless given: the problem :class:`~koopctl.NonlinearMPC` (``prediction="relift"``) solves
    with a learned model, so at the same horizon and terminal term the two differ only in
    the model. Solved by an NLP plugin (IPOPT by default) in multiple shooting (or single
    shooting), warm-started with the previous plan shifted by one sample. At the first
    sample after :meth:`reset` it is solved from ``n_starts`` input plans and the cheapest
    converged solution is kept (a swing-up problem has several local minima): v = 0, each
    finite bound held, then the bounds alternated in blocks of a quarter, an eighth of the
    horizon (bang-bang pumping of either phase).

    Fallback on failure: the previous plan shifted; with none, u0 projected onto the bounds.

    Parameters
    ----------
    env : EnvPreset
        A preset whose ``true_dynamics()`` returns a CasADi Function ``f(x, u) -> x_next``.
    horizon : int
        Horizon L in samples.
    Q, R : array_like, optional
        Weights on x − x* and u − u0; default ``env.Q``, ``env.R``.
    bounds : pair of array_like ((m,), (m,)), optional
        Input bounds; default ``env.bounds``.
    terminal : {"stage", "none", "dare"} or array_like (n, n)
        ``"stage"`` (default): Q on x_L − x*; ``"none"``; ``"dare"``: the DARE cost-to-go of
        f linearised at (x*, u0), which fails (``SolverError``) where the linearisation has a
        mode that is not stabilisable, such as the unit-norm constraint of a (sin θ, cos θ)
        pair; a matrix: P on x_L − x*.
    u0 : array_like (m,), optional
        The input that holds the goal, f(x*, u0) = x*; default zeros.
    solver : str
        NLP plugin.
    solver_options : dict, optional
        Merged over :data:`~koopctl.controllers.NLP_SOLVER_OPTIONS`.
    shooting : {"multiple", "single"}
        The transcription (:class:`~koopctl.controllers.MultipleShooting` or
        :class:`~koopctl.controllers.SingleShooting`).
    n_starts : int
        Input plans tried at the first sample (1 to 7, in the order above).
    on_failure : {"fallback", "raise"}

    Attributes
    ----------
    ocp : OptimalControlProblem
    transcription : MultipleShooting or SingleShooting
    bounds_ : tuple of ndarray
    plan_ : tuple of ndarray or None
        Last plan (X (L+1, n), U (L, m)).

    Raises
    ------
    ValueError
        A preset without true dynamics (``true_dynamics()`` is None), or bad options.
    """

    def __init__(
        self,
        env: Any,
        horizon: int = 30,
        Q: Any = None,
        R: Any = None,
        bounds: Optional[tuple[Any, Any]] = None,
        terminal: Union[str, Any] = "stage",
        u0: Any = None,
        solver: str = "ipopt",
        solver_options: Optional[dict[str, Any]] = None,
        shooting: str = "multiple",
        n_starts: int = 5,
        on_failure: str = "fallback",
    ) -> None:
        from .._validation import as_1d
        from .base import input_bounds
        from .ocp import OptimalControlProblem

        get = getattr(env, "true_dynamics", None)
        f = get() if callable(get) else None
        if f is None:
            raise ValueError(
                f"TrueModelMPC needs a preset whose true_dynamics() returns a CasADi Function "
                f"f(x, u) -> x_next; {env!r} has none (write EnvPreset.true_dynamics in your "
                "preset, or use a learned model with NonlinearMPC)")
        if not isinstance(f, ca.Function):
            raise TypeError(f"true_dynamics() must return a casadi.Function, got {type(f).__name__}")
        horizon = check_positive_int(horizon, "horizon")
        self.n_starts = check_positive_int(n_starts, "n_starts")
        if self.n_starts > 7:
            raise ValueError(f"n_starts must be at most 7, got {self.n_starts}")
        if isinstance(terminal, str) and terminal not in _TM_TERMINALS:
            raise ValueError(f"terminal must be one of {_TM_TERMINALS} or a matrix, got {terminal!r}")
        if shooting not in ("multiple", "single"):
            raise ValueError(f"shooting must be 'multiple' or 'single', got {shooting!r}")
        self.shooting = shooting
        goal = as_1d(env.goal, "env.goal")
        n = goal.shape[0]
        m = int(np.asarray(env.R).shape[0])
        self.n_state, self.n_input = n, m
        u0 = np.zeros(m) if u0 is None else as_1d(u0, "u0", m)
        self.bounds_ = input_bounds(env.bounds if bounds is None else bounds, m)
        Q = env.Q if Q is None else Q
        R = env.R if R is None else R
        x = ca.SX.sym("x", n)
        v = ca.SX.sym("v", m)
        fv = ca.Function("dynamics", [x, v], [f(x, v + ca.DM(u0))], ["x", "v"], ["x_next"])
        if isinstance(terminal, str):
            term_kw = dict(terminal=terminal)
        else:
            term_kw = dict(terminal=terminal)
        ocp = OptimalControlProblem(fv, horizon, Q, R, equilibrium=goal,
                                    bounds=(self.bounds_[0] - u0, self.bounds_[1] - u0),
                                    **term_kw)
        if shooting == "multiple":
            self.transcription = ocp.multiple_shooting(solver=solver, solver_options=solver_options)
        else:
            self.transcription = ocp.single_shooting(solver=solver, solver_options=solver_options)
        self._setup_plan(ocp, u0, on_failure)

    def _first_guesses(self) -> list[np.ndarray]:
        """Input plans (L, m) for the first sample (see the class docstring)."""
        L, m = self.ocp.horizon, self.n_input
        lo, hi = self._v_lo, self._v_hi
        cands = [np.zeros((L, m))]
        finite = bool(np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)))
        if finite:
            cands += [np.tile(hi, (L, 1)), np.tile(lo, (L, 1))]
            for block in (max(1, L // 4), max(1, L // 8)):
                k = (np.arange(L) // block) % 2
                cands.append(np.where(k[:, None] == 0, hi, lo))
                cands.append(np.where(k[:, None] == 0, lo, hi))
        return cands[: self.n_starts]

    def _control(self, x: np.ndarray) -> np.ndarray:
        shifted = None
        if self._plan_W is None:
            sol, iters = self._best_first_solve(x, self._first_guesses())
        else:
            shifted = self._shifted()
            S0, W0 = shifted
            sol = self.transcription.solve(x, S0, W0)
            iters = max(sol.iterations, 0)
        return self._finish(sol, iters, shifted)

    def __repr__(self) -> str:
        return (f"TrueModelMPC(horizon={self.ocp.horizon}, solver={self.transcription.solver!r}, "
                f"shooting={self.shooting!r})")
