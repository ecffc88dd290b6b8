"""References for the MPCs: a constant state, a (T, n) trajectory or a callable of the sample count.

:class:`ReferenceSchedule` validates a reference once, evaluates it over a horizon
r(k), …, r(k + L) at the sample count k since the controller's ``reset()``, and turns it into
the per-stage references of the optimal control problem (:class:`StageReference`): the cost
output's reference at each stage, the input reference (the input that holds r(k + j), from the
steady-state target of :mod:`koopctl.controllers.target`) and the terminal output's reference
(the terminal output at the target state of r(k + L)).

A trajectory shorter than the sample count plus the horizon holds its last row (a trajectory
that ends at rest continues at rest); it must have at least L + 1 rows so that one horizon fits.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional

import numpy as np

from .._validation import ShapeError, as_1d, as_2d

__all__ = ["StageReference", "ReferenceSchedule"]


@dataclass
class StageReference:
    """Per-stage references of an :class:`~koopctl.controllers.OptimalControlProblem` built with
    ``reference=True`` (rows are stages).

    The stage cost becomes (h(s_k) − outputs[k])ᵀ Q (h(s_k) − outputs[k]) + (w_k − inputs[k])ᵀ R
    (w_k − inputs[k]) and the terminal cost (h_T(s_L) − terminal)ᵀ P (h_T(s_L) − terminal).

    Attributes
    ----------
    outputs : ndarray, (L, p)
        References of the cost output h at stages 0 .. L−1.
    inputs : ndarray, (L, m)
        Input references w̄_0 .. w̄_{L−1} (in the problem's input coordinates).
    terminal : ndarray, (p_T,)
        Reference of the terminal output h_T at stage L.
    """

    outputs: np.ndarray
    inputs: np.ndarray
    terminal: np.ndarray

    def check(self, L: int, p: int, m: int, pT: int) -> "StageReference":
        """Validated float copies of the shapes above, or a ShapeError naming the wrong one."""
        Y = np.asarray(self.outputs, dtype=float)
        W = np.asarray(self.inputs, dtype=float)
        T = np.asarray(self.terminal, dtype=float).ravel()
        for name, arr, shape in (("outputs", Y, (L, p)), ("inputs", W, (L, m)), ("terminal", T, (pT,))):
            if arr.shape != shape:
                raise ShapeError(f"StageReference.{name}: expected {shape}, found {arr.shape}")
            if not np.all(np.isfinite(arr)):
                raise ValueError(f"StageReference.{name} contains NaN or inf")
        return StageReference(Y, W, T)

    @staticmethod
    def zeros(L: int, p: int, m: int, pT: int) -> "StageReference":
        """The reference of the problem without one (every output and input at zero)."""
        return StageReference(np.zeros((L, p)), np.zeros((L, m)), np.zeros(pT))


class ReferenceSchedule:
    """A validated reference and its values over a horizon, with the targets of each sample cached.

    Parameters
    ----------
    reference : array_like (n,), array_like (T, n) or callable
        A constant state; a trajectory whose row k is the reference at sample k since reset
        (T ≥ horizon + 1; after its end the last row is held); or a function ``r(k) -> (n,)`` of
        the sample count (called once per sample index, results cached until reset).
    n : int
        State width.
    horizon : int
        L: the schedule evaluates r(k), …, r(k + L).

    Raises
    ------
    ShapeError
        A reference of the wrong width, a trajectory shorter than L + 1 rows, or a callable
        returning the wrong width (at the call).
    ValueError
        NaN or inf.
    """

    def __init__(self, reference: Any, n: int, horizon: int) -> None:
        self.n, self.horizon = n, horizon
        self.kind: str
        self._fun: Optional[Callable[[int], Any]] = None
        self._traj: Optional[np.ndarray] = None
        if callable(reference):
            self.kind = "callable"
            self._fun = reference
        else:
            arr = np.asarray(reference, dtype=float)
            if arr.ndim == 1:
                self.kind = "constant"
                self._traj = as_1d(arr, "reference", n)[None, :]
            elif arr.ndim == 2:
                if arr.shape[1] != n:
                    raise ShapeError(f"reference: a trajectory must be (T, {n}) (rows = samples, "
                                     f"columns = the state), found {arr.shape}")
                if arr.shape[0] < horizon + 1:
                    raise ShapeError(
                        f"reference: a trajectory needs at least horizon + 1 = {horizon + 1} rows "
                        f"(one horizon), found {arr.shape[0]}; give a constant (n,) state, a "
                        "longer trajectory, or a callable of the sample count")
                self.kind = "trajectory"
                self._traj = as_2d(arr, "reference", n)
            else:
                raise ShapeError(f"reference: expected a state ({n},), a trajectory (T, {n}) or a "
                                 f"callable of the sample count, found an array of shape {arr.shape}")
        self.value = reference
        self._cache: dict[int, Any] = {}

    def clear(self) -> None:
        """Forget the cached values and targets (at reset)."""
        self._cache.clear()

    def at(self, k: int) -> np.ndarray:
        """r(k), (n,)."""
        if self.kind == "constant":
            return self._traj[0]
        if self.kind == "trajectory":
            return self._traj[min(k, self._traj.shape[0] - 1)]
        r = np.asarray(self._fun(k), dtype=float)
        if r.shape != (self.n,):
            raise ShapeError(f"reference: the callable returned shape {r.shape} at sample {k}; "
                             f"it must return the state ({self.n},)")
        if not np.all(np.isfinite(r)):
            raise ValueError(f"reference: the callable returned NaN or inf at sample {k}")
        return r

    def _key(self, k: int) -> int:
        if self.kind == "constant":
            return 0
        if self.kind == "trajectory":
            return min(k, self._traj.shape[0] - 1)
        return k

    def targets(self, k: int, solve: Callable[[np.ndarray, np.ndarray, Any], Any]
                ) -> list[tuple[np.ndarray, Any]]:
        """[(r(j), solve(r(j), r(j + 1), previous target)) for j = k .. k + L], each solved once
        and cached.

        ``solve(r, r_next, previous)`` computes the target of r (the next sample's reference
        r_next for a trajectory's feed-forward), warm-started from the previous sample's
        target (None for the first).
        """
        out = []
        prev = None
        for j in range(k, k + self.horizon + 1):
            key = self._key(j)
            if key not in self._cache:
                if self.kind == "callable" and len(self._cache) > 4 * (self.horizon + 1):
                    for old in [q for q in self._cache if q < k]:  # keep the cache small
                        del self._cache[old]
                r = self.at(j)
                self._cache[key] = (r, solve(r, self.at(j + 1), prev))
            out.append(self._cache[key])
            prev = out[-1][1]
        return out


class ReferenceTracker:
    """A controller's reference: the schedule, its targets, and the :class:`StageReference` per sample.

    Built by the MPCs from their ``reference=`` argument; ``stage_reference(k)`` gives the
    references of the problem at sample k since reset:

    - the cost output's reference at stage j: r(k + j) − x* when the cost output is the
      predicted state's deviation x̂ − x* (``output="state"``: LinearMPC on a bilinear model,
      NonlinearMPC), or, when it is the lifted state z with the weight CᵀQC (``output="lift"``:
      LinearMPC on a linear model), the target's z_s corrected along C⁺ so that C z̄ = r − x*
      exactly (the stage cost is then ‖x̂ − r‖²_Q, as for the other controllers);
    - the input reference w̄_j = the target input of r(k + j) (:func:`~koopctl.controllers.model_target`);
    - the terminal reference h_T(s_s) at the target state of r(k + L) (the stage's reference
      when the terminal output is the cost output).

    Parameters
    ----------
    reference : see :class:`ReferenceSchedule`
    model : KoopmanModel
    ocp : OptimalControlProblem
        Built with ``reference=True``.
    prediction : {"lifted", "relift"}
    output : {"state", "lift"}
    Q : ndarray, (n, n)
        The target's weight on x̂ − r.
    method : {"hold", "equilibrium"}
        See :func:`~koopctl.controllers.model_target`.
    consistent : bool
        The cost output's references are the prediction model's own rollout from the first
        stage's target state under the targets' inputs (s_0 = s_s(k), s_{j+1} = f(s_j, w̄_j):
        the stage references h(s_j), the terminal h_T(s_L)) instead of r(k + j). A learned
        lift is not invariant: holding a reference in the lift, the model's prediction drifts
        away from it over the horizon even under the input that holds it for a step, so a
        cost on x̂ − r makes the plan fight the model's own drift and the loop settles off r,
        on the model's own plant too. With the rollout as the reference the plan that holds
        the target costs nothing. The MPCs use it with ``offset_free``, whose input
        disturbance estimate makes the model's holding input the plant's (without it, the
        cost on x̂ − r compensates part of the model error and is kept).
    """

    def __init__(self, reference: Any, model: Any, ocp: Any, prediction: str, output: str,
                 Q: np.ndarray, method: str, consistent: bool = False) -> None:
        from .target import model_target

        self.model, self.ocp, self.output = model, ocp, output
        self.schedule = ReferenceSchedule(reference, model.n_state_, ocp.horizon)
        self.method = method
        self.target = model_target(model, prediction, Q=Q, method=method)
        self._Cpinv = np.linalg.pinv(model.C_) if output == "lift" else None
        self._terminal_is_stage = ocp.terminal_output is ocp.cost_output
        self._hT = ocp.terminal_output
        self.last_targets: list = []
        self.consistent = bool(consistent)
        if self.consistent:
            L = ocp.horizon
            self._roll = ocp.dynamics.mapaccum(L)
            self._h_map = ocp.cost_output.map(L)

    def _solve(self, r: np.ndarray, r_next: np.ndarray, prev: Any) -> Any:
        guess = None if prev is None else (prev.state, prev.input)
        if self.method == "hold":
            return self.target.solve(r, guess=guess, next_reference=r_next)
        return self.target.solve(r, guess=guess)

    def _stage_output(self, r: np.ndarray, sol: Any) -> np.ndarray:
        if self.output == "state":
            return r - self.model.goal_
        z = sol.state
        return z + self._Cpinv @ (r - self.model.goal_ - self.model.C_ @ z)

    def stage_reference(self, k: int) -> StageReference:
        """The problem's references at sample k (uses the cached targets)."""
        pairs = self.schedule.targets(k, self._solve)
        self.last_targets = pairs
        L = self.ocp.horizon
        inputs = np.array([sol.input for _, sol in pairs[:L]])
        if self.consistent:  # the model's own prediction of following the targets
            s0 = np.asarray(pairs[0][1].state, dtype=float)
            S = np.hstack([s0[:, None], np.array(self._roll(s0, inputs.T))])   # (n_s, L + 1)
            outputs = np.array(self._h_map(S[:, :L])).T
            terminal = np.array(self._hT(S[:, L])).ravel()
            return StageReference(outputs, inputs, terminal)
        outputs = np.array([self._stage_output(r, sol) for r, sol in pairs[:L]])
        rL, solL = pairs[L]
        if self._terminal_is_stage:
            terminal = self._stage_output(rL, solL)
        else:
            terminal = np.array(self._hT(solL.state)).ravel()
        return StageReference(outputs, inputs, terminal)
