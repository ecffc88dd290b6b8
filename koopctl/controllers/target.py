"""The steady-state target: the state and input that hold a reference, computed from the model.

A reference r for the predicted state is held at steady state by a pair (s_s, w_s) with

    s_s = f(s_s, w_s [, d])          (an equilibrium of the prediction model)
    y(s_s [, d]) = r                  (its predicted state is the reference)

where f is the prediction model in the optimal control problem's coordinates (for a Koopman
model z⁺ = F(z, v), z = Ψ(x) − Ψ(x*), v = u − u0; or the re-lifted step x⁺ = x* + C F(Ψ(x) −
Ψ(x*), v)), y its read-out of the predicted state (x̂ = x* + C z, or x itself) and d an optional
constant disturbance (an offset-free estimator's). A lift of width N has N + m unknowns and
N + n equations, so the pair exists only for some references. :class:`SteadyStateTarget`
therefore solves the weighted least-squares problem

    min_{s, w}  ½‖y(s) − r‖²_Q + ½‖w‖²_R    s.t.  f(s, w [, d]) − s = 0,

exact (y = r) whenever r can be held, and otherwise the steady state whose predicted state is
closest to r in the Q-norm; the small input weight R only breaks ties (several inputs holding
the same state). It is solved by Newton's method on the KKT conditions with the Gauss–Newton
Hessian of the objective (exact for a linear model in one step; a bilinear model or a re-lifted
step needs a few), each step a least-squares solve of the KKT system so that a singular one (an
eigenvalue of the model at 1 that the input cannot reach) still has the minimum-norm answer.

The MPCs (``reference=`` on :class:`~koopctl.LinearMPC` and :class:`~koopctl.NonlinearMPC`) use
it for the input reference w_s and the terminal reference s_s, so tracking a reachable constant
reference has no steady-state offset on a perfect model. The contract for other callers (an
offset-free estimator's disturbance) is in the class docstring.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional

import casadi as ca
import numpy as np

from .._validation import ShapeError, as_1d, as_square, check_positive_int, check_psd

__all__ = ["SteadyStateTarget", "HoldTarget", "TargetSolution", "model_target", "TARGET_METHODS"]

#: Target computations of :func:`model_target`.
TARGET_METHODS = ("hold", "equilibrium")


def _settings(Q: Any, R: Any, p: int, m: int, max_iterations: Any, tol: Any
              ) -> tuple[np.ndarray, np.ndarray, int, float]:
    """The targets' checked weights (Q (p, p) on the output, default I; R (m, m) on the input,
    default 1e-8 I), iteration limit and tolerance."""
    Q = np.eye(p) if Q is None else check_psd(as_square(Q, "Q", p), "Q")
    R = 1e-8 * np.eye(m) if R is None else check_psd(as_square(R, "R", m), "R", definite=True)
    return Q, R, check_positive_int(max_iterations, "max_iterations"), float(tol)


def _disturbance(disturbance: Any, nd: int, what: str, absent: str) -> np.ndarray:
    """The disturbance (nd,) a target problem is solved for, checked against its width;
    ``absent`` says why ``what`` takes none and how to build one that does."""
    if nd == 0 and disturbance is not None:
        raise ValueError(f"{what} {absent}; drop disturbance=")
    if nd and disturbance is None:
        raise ValueError(f"{what} needs disturbance= ({nd},) (zeros for none)")
    return np.zeros(0) if nd == 0 else as_1d(disturbance, "disturbance", nd)


@dataclass
class TargetSolution:
    """A steady-state target (see :class:`SteadyStateTarget`).

    Attributes
    ----------
    state : ndarray, (n_s,)
        s_s, in the problem's coordinates (z for a lifted prediction, x for a re-lifted one).
    input : ndarray, (m,)
        w_s, in the problem's coordinates (v = u − u0 for a Koopman model).
    output : ndarray, (p,)
        y(s_s): the predicted state at the target (equals the reference when it can be held).
    error : ndarray, (p,)
        ``output − reference``.
    residual : float
        ‖f(s_s, w_s) − s_s‖∞ at the answer (the steady-state equation's residual).
    success : bool
        The residual is within ``tol`` and the last Newton step was below ``tol``.
    iterations : int
        Newton steps taken.
    """

    state: np.ndarray
    input: np.ndarray
    output: np.ndarray
    error: np.ndarray
    residual: float
    success: bool
    iterations: int


class SteadyStateTarget:
    """The steady state and input that hold a reference: ``SteadyStateTarget(f, y).solve(r)``.

    Built once (the CasADi Jacobians), called for every reference. Contract:

    - ``dynamics`` is a CasADi Function ``f(s, w) -> s_next`` or, with a disturbance,
      ``f(s, w, d) -> s_next`` (an input disturbance is ``F(s, w + d)``).
    - ``output`` is a Function ``y(s) -> ŷ`` or ``y(s, d) -> ŷ`` (an output disturbance is
      ``x* + C s + d``); when None, y(s) = s.
    - :meth:`solve` takes the reference r (p,), the disturbance d (the width of the extra input
      of ``dynamics`` and/or ``output``; required when either has one, refused otherwise) and an
      optional initial guess; it returns a :class:`TargetSolution` (s_s, w_s, y(s_s), …).
    - The target minimises ½‖y(s) − r‖²_Q + ½‖w‖²_R subject to s = f(s, w, d): exact when r
      can be held (``error`` ≈ 0), the Q-closest steady state otherwise. Input bounds are not
      imposed; a target outside the bounds is returned as is (compare ``input`` with the
      bounds: such a reference cannot be held).

    Parameters
    ----------
    dynamics : casadi.Function
        ``(s, w[, d]) -> s_next``, s (n_s, 1), w (m, 1), d (n_d, 1).
    output : casadi.Function, optional
        ``(s[, d]) -> y`` (p, 1); default the identity (p = n_s).
    Q : array_like, (p, p) or (p,), optional
        Weight on y − r (PSD); default the identity.
    R : array_like, (m, m) or (m,), optional
        Weight on w (positive definite); default 1e-8 · I (a tie-breaker only).
    max_iterations : int
        Most Newton steps.
    tol : float
        Convergence: the step (∞-norm) and the steady-state residual.

    Raises
    ------
    TypeError, ShapeError
        A dynamics or output that is not a casadi.Function of the sizes above.
    """

    def __init__(self, dynamics: ca.Function, output: Optional[ca.Function] = None, Q: Any = None,
                 R: Any = None, max_iterations: int = 30, tol: float = 1e-10) -> None:
        if not isinstance(dynamics, ca.Function):
            raise TypeError(f"dynamics must be a casadi.Function, got {type(dynamics).__name__}")
        if dynamics.n_in() not in (2, 3) or dynamics.n_out() != 1:
            raise ShapeError(f"dynamics must map (s, w[, d]) -> s_next; it has {dynamics.n_in()} "
                             f"inputs and {dynamics.n_out()} outputs")
        ns, m = dynamics.size1_in(0), dynamics.size1_in(1)
        if dynamics.size_out(0) != (ns, 1):
            raise ShapeError(f"dynamics must return s_next ({ns}, 1), found {dynamics.size_out(0)}")
        nd = dynamics.size1_in(2) if dynamics.n_in() == 3 else 0
        if output is None:
            s = ca.SX.sym("s", ns)
            output = ca.Function("identity", [s], [s], ["s"], ["y"])
        if not isinstance(output, ca.Function):
            raise TypeError(f"output must be a casadi.Function, got {type(output).__name__}")
        if output.n_in() not in (1, 2) or output.n_out() != 1 or output.size_in(0) != (ns, 1):
            raise ShapeError(f"output must map s ({ns}, 1)[, d] -> y (p, 1); found "
                             f"{output.n_in()} inputs, the first {output.size_in(0)}")
        nd_out = output.size1_in(1) if output.n_in() == 2 else 0
        if nd and nd_out and nd != nd_out:
            raise ShapeError(f"the disturbance inputs of dynamics ({nd}) and output ({nd_out}) "
                             "differ in width")
        self.n_state, self.n_input = ns, m
        self.n_disturbance = max(nd, nd_out)
        p = output.size1_out(0)
        self.n_output = p
        self.Q, self.R, self.max_iterations, self.tol = _settings(Q, R, p, m, max_iterations, tol)
        X = ca.MX if (dynamics.is_a("MXFunction") or output.is_a("MXFunction")) else ca.SX
        s, w, d = X.sym("s", ns), X.sym("w", m), X.sym("d", self.n_disturbance)
        f = dynamics(s, w, d) if nd else dynamics(s, w)
        y = output(s, d) if nd_out else output(s)
        self.function = ca.Function(
            "steady_state_linearisation", [s, w, d],
            [f - s, ca.jacobian(f, s) - ca.DM.eye(ns), ca.jacobian(f, w), y, ca.jacobian(y, s)],
            ["s", "w", "d"], ["gap", "A_gap", "B", "y", "Jy"])

    def solve(self, reference: Any, disturbance: Any = None, guess: Optional[tuple[Any, Any]] = None
              ) -> TargetSolution:
        """The target for reference r (p,) and disturbance d (n_d,), from ``guess`` = (s, w).

        Parameters
        ----------
        reference : array_like, (p,)
        disturbance : array_like, (n_d,), optional
            Required exactly when ``dynamics`` or ``output`` takes one.
        guess : pair of array_like ((n_s,), (m,)), optional
            Newton's starting point; default zeros (the goal of a goal-shifted Koopman model).

        Returns
        -------
        TargetSolution

        Raises
        ------
        ShapeError, ValueError
            A reference or disturbance of the wrong width, a disturbance given to a problem
            without one (or missing), NaN or inf.
        """
        ns, m, p, nd = self.n_state, self.n_input, self.n_output, self.n_disturbance
        r = as_1d(reference, "reference", p)
        d = _disturbance(disturbance, nd, "this target problem", "has no disturbance input "
                         "(build it with dynamics (s, w, d) or output (s, d) to use one)")
        if guess is None:
            s, w = np.zeros(ns), np.zeros(m)
        else:
            s, w = as_1d(guess[0], "guess state", ns).copy(), as_1d(guess[1], "guess input", m).copy()
        Q, R = self.Q, self.R
        K = np.zeros((ns + m + ns, ns + m + ns))
        rhs = np.zeros(ns + m + ns)
        step, it, gap = np.inf, 0, np.full(ns, np.inf)
        for it in range(1, self.max_iterations + 1):
            gap, Ag, B, y, Jy = (np.array(v) for v in self.function(s, w, d))
            gap, y = gap.ravel(), y.ravel()
            # KKT of min ½‖y + Jy δs − r‖²_Q + ½‖w + δw‖²_R s.t. gap + Ag δs + B δw = 0
            K[:ns, :ns] = Jy.T @ Q @ Jy
            K[ns:ns + m, ns:ns + m] = R
            K[:ns, ns + m:] = Ag.T
            K[ns:ns + m, ns + m:] = B.T
            K[ns + m:, :ns] = Ag
            K[ns + m:, ns:ns + m] = B
            K[ns + m:, ns + m:] = 0.0
            rhs[:ns] = -Jy.T @ Q @ (y - r)
            rhs[ns:ns + m] = -R @ w
            rhs[ns + m:] = -gap
            sol = np.linalg.lstsq(K, rhs, rcond=None)[0]
            ds, dw = sol[:ns], sol[ns:ns + m]
            if not np.all(np.isfinite(sol)):
                break
            s, w = s + ds, w + dw
            step = float(max(np.abs(ds).max(initial=0.0), np.abs(dw).max(initial=0.0)))
            if step <= self.tol * (1.0 + float(np.abs(s).max(initial=0.0))):
                break
        gap, _, _, y, _ = (np.array(v) for v in self.function(s, w, d))
        gap, y = gap.ravel(), y.ravel()
        resid = float(np.abs(gap).max(initial=0.0))
        scale = 1.0 + float(np.abs(s).max(initial=0.0))
        ok = bool(np.isfinite(resid) and resid <= 1e3 * self.tol * scale
                  and step <= 1e3 * self.tol * scale)
        return TargetSolution(state=s, input=w, output=y, error=y - r, residual=resid, success=ok,
                              iterations=it)


class HoldTarget:
    """The input that holds the predicted state at a reference: the lift-consistent target.

    For a Koopman model the target state is the reference itself, lifted (z_s = Ψ(x_s) − Ψ(x*),
    on the lift's manifold, as every state the MPC starts from), and the target input is the one
    that keeps the model there for a step, in the least-squares sense:

        x_s = r − d_y,    w_s = argmin_w ½‖x* + C F(z_s, w + d_u) − x_s‖²_Q + ½‖w‖²_R,

    (d_u an input disturbance, d_y an output disturbance, zero without one). When r is an
    equilibrium of the model this is exactly the steady state of :class:`SteadyStateTarget`
    (``residual`` = 0); otherwise ``residual`` = ‖x̂⁺ − x_s‖∞ says how far the model drifts from
    r under w_s in one step. It is the default of the MPCs because a learned lift's equilibria
    need not lie on its manifold: see :func:`model_target`. Gauss–Newton in w, exact in one step
    for a model form affine in the input (linear and bilinear).

    Use :func:`model_target` to build one; :meth:`solve` has the contract of
    :meth:`SteadyStateTarget.solve` (``guess`` is used for the input only).
    """

    def __init__(self, step: ca.Function, lift: ca.Function, n_state: int, n_input: int,
                 disturbance: Optional[str], Q: Any = None, R: Any = None,
                 prediction: str = "lifted", max_iterations: int = 10, tol: float = 1e-10) -> None:
        n, m = n_state, n_input
        self.n_input, self.n_output = m, n
        self.n_disturbance = {None: 0, "input": m, "output": n}[disturbance]
        self.disturbance = disturbance
        self.prediction = prediction
        self.n_state = lift.size1_out(0) if prediction == "lifted" else n
        self.Q, self.R, self.max_iterations, self.tol = _settings(Q, R, n, m, max_iterations, tol)
        X = ca.MX if (step.is_a("MXFunction") or lift.is_a("MXFunction")) else ca.SX
        x, w, d = X.sym("x", n), X.sym("w", m), X.sym("d", self.n_disturbance)
        wd = w + d if disturbance == "input" else w
        xn = step(x, wd)
        e = xn - x
        z = lift(x) if prediction == "lifted" else x
        self.function = ca.Function("hold_linearisation", [x, w, d], [e, ca.jacobian(e, w), z],
                                    ["x", "w", "d"], ["drift", "J", "s"])

    def solve(self, reference: Any, disturbance: Any = None, guess: Optional[tuple[Any, Any]] = None,
              next_reference: Any = None) -> TargetSolution:
        """The hold target for reference r (n,) (and disturbance d); see :meth:`SteadyStateTarget.solve`.

        With ``next_reference`` r⁺ (n,) (a trajectory's next sample) the input is the one that
        moves the model's prediction from r to r⁺ in a step, argmin_w ½‖x̂⁺(r, w) − r⁺‖²_Q +
        ½‖w‖²_R (the feed-forward of the trajectory; ``error`` and ``residual`` then refer to
        r⁺); r⁺ = r is the hold target.
        """
        n, m, nd = self.n_output, self.n_input, self.n_disturbance
        r = as_1d(reference, "reference", n)
        r_next = r if next_reference is None else as_1d(next_reference, "next_reference", n)
        d = _disturbance(disturbance, nd, "this target", "has no disturbance "
                         "(model_target(..., disturbance='input' or 'output') has one)")
        xs = r - d if self.disturbance == "output" else r
        shift = r_next - r  # the step's target: x̂⁺ = x_s + (r⁺ − r)
        w = np.zeros(m) if guess is None else as_1d(guess[1], "guess input", m).copy()
        Q, R = self.Q, self.R
        it, step = 0, np.inf
        for it in range(1, self.max_iterations + 1):
            e, J, _ = (np.array(v) for v in self.function(xs, w, d))
            e = e.ravel() - shift
            dw = -np.linalg.lstsq(J.T @ Q @ J + R, J.T @ Q @ e + R @ w, rcond=None)[0]
            if not np.all(np.isfinite(dw)):
                break
            w = w + dw
            step = float(np.abs(dw).max(initial=0.0))
            if step <= self.tol * (1.0 + float(np.abs(w).max(initial=0.0))):
                break
        e, _, s = (np.array(v).ravel() for v in self.function(xs, w, d))
        out = xs + e + (d if self.disturbance == "output" else 0.0)
        resid = float(np.abs(e - shift).max(initial=0.0))
        ok = bool(np.all(np.isfinite(out)) and step <= 1e3 * self.tol * (1.0 + np.abs(w).max()))
        return TargetSolution(state=s, input=w, output=out, error=out - r_next, residual=resid,
                              success=ok, iterations=it)


def model_target(model: Any, prediction: str = "lifted", Q: Any = None, R: Any = None,
                 disturbance: Optional[str] = None, method: str = "hold") -> Any:
    """The steady-state target of a fitted Koopman model, in its MPCs' coordinates.

    Two computations (``method``):

    - ``"hold"`` (default, :class:`HoldTarget`): the target state is the reference lifted,
      z_s = Ψ(r) − Ψ(x*) (``"relift"``: x_s = r), and the target input the least-squares input
      that keeps the model's prediction at r for a step.
    - ``"equilibrium"`` (:class:`SteadyStateTarget`): an exact equilibrium of the prediction
      model, the Q-closest to r.

    Both agree when r is an equilibrium of the model (a perfect model and a reachable constant
    reference: then the MPC has no steady-state offset). They differ for a learned lift: its
    lifted equilibria z = F(z, v) need not lie on the manifold z = Ψ(x) − Ψ(x*). On the shipped
    bilinear DKRC pendulum model the lifted equilibrium closest to θ = 0.3 rad stays at the goal
    (a lifted mode at 0.9995 dominates the model's DC gain, which then moves cos θ, not sin θ),
    and the re-lifted one leaves the unit circle with θ̇ ≠ 0; the hold target's input is the
    model's torque for holding 0.3 rad. For a reference that is not an equilibrium (a
    trajectory), the MPCs pass the next sample's reference (``next_reference``): the hold
    target's input is then the model's feed-forward from r(k) to r(k + 1) (exact on a perfect
    model for a trajectory it can follow); ``"equilibrium"`` holds each sample's reference
    quasi-statically instead.

    Parameters
    ----------
    model : KoopmanModel
    prediction : {"lifted", "relift"}
        ``"lifted"``: s = z = Ψ(x) − Ψ(x*), f(z, v) the model form's step, y = x* + C z.
        ``"relift"``: s = x, f(x, v) = x* + C F(Ψ(x) − Ψ(x*), v), y = x.
        In both, w = v = u − u0, so the target input is u0 + ``solution.input``.
    Q : array_like, (n, n) or (n,), optional
        Weight on x̂ − r (default the identity).
    R : array_like, (m, m) or (m,), optional
        Tie-breaking input weight (default 1e-8 · I).
    disturbance : {None, "input", "output"}
        ``"input"``: f(s, v + d), d (m,); ``"output"``: y = x̂ + d, d (n,). ``solve`` then
        takes ``disturbance=d``.
    method : {"hold", "equilibrium"}

    Returns
    -------
    HoldTarget or SteadyStateTarget
        ``solve(r[, disturbance=d])`` with the reference r (n,) in state units returns a
        :class:`TargetSolution`.
    """
    from .base import check_model, model_functions

    model = check_model(model)
    if prediction not in ("lifted", "relift"):
        raise ValueError(f"prediction must be 'lifted' or 'relift', got {prediction!r}")
    if disturbance not in (None, "input", "output"):
        raise ValueError(f"disturbance must be None, 'input' or 'output', got {disturbance!r}")
    if method not in TARGET_METHODS:
        raise ValueError(f"method must be one of {TARGET_METHODS}, got {method!r}")
    n, m, N = model.n_state_, model.n_input_, model.n_lift_
    goal, u0, C = model.goal_, model.u0_, model.C_
    fns = model_functions(model)
    xs, vs = ca.MX.sym("x", n), ca.MX.sym("v", m)
    relift = ca.Function("dynamics", [xs, vs], [fns["step"](xs, vs + ca.DM(u0))], ["x", "v"],
                         ["x_next"])
    if method == "hold":
        return HoldTarget(relift, fns["lift"], n, m, disturbance, Q=Q, R=R, prediction=prediction)
    if prediction == "lifted":
        F = model.form_.function("dynamics")
        s = ca.SX.sym("z", N)
        y_expr = ca.DM(goal) + ca.mtimes(ca.DM(C), s)
    else:
        F = relift
        s = ca.MX.sym("x", n)
        y_expr = s
    X = type(s)
    w = X.sym("v", m)
    if disturbance == "input":
        d = X.sym("d", m)
        dyn = ca.Function("dynamics", [s, w, d], [F(s, w + d)], ["s", "w", "d"], ["s_next"])
        out = ca.Function("output", [s], [y_expr], ["s"], ["y"])
    elif disturbance == "output":
        d = X.sym("d", n)
        dyn = F
        out = ca.Function("output", [s, d], [y_expr + d], ["s", "d"], ["y"])
    else:
        dyn = F
        out = ca.Function("output", [s], [y_expr], ["s"], ["y"])
    return SteadyStateTarget(dyn, out, Q=Q, R=R)
