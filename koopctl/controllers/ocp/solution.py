"""What every transcription returns (:class:`OCPSolution`) and the checks of a plan they share."""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import casadi as ca
import numpy as np

from ..._validation import ShapeError, check_bounds, deprecated_alias

if TYPE_CHECKING:  # hints only: a transcription never imports the problem at run time
    from .problem import OptimalControlProblem


#: Names of the reference inputs appended to every transcription's Function when the problem
#: has ``reference=True`` (see :meth:`OptimalControlProblem.reference_symbols`).
REFERENCE_NAMES = ["Y_ref", "W_ref", "yT_ref"]


@dataclass
class OCPSolution:
    """The result of one solve of an :class:`OptimalControlProblem` (rows are time steps).

    Attributes
    ----------
    W : ndarray, (L, m)
        Planned inputs w_0 .. w_{L-1}.
    S : ndarray, (L + 1, n)
        Predicted states s_0 .. s_L (for a real-time iteration: the linearised prediction).
    cost : float
        Objective value (for a real-time iteration: the Gauss–Newton model's value).
    success : bool
        The solver reported success and, for QPs, the box-QP residual is within ``kkt_tol``.
    status : str
        The solver's return status (with the reason when koopctl rejects an answer).
    iterations : int
        Solver iterations (−1 when the plugin does not report them).
    solve_time : float
        Wall time of the solver call, seconds.
    kkt_residual : float
        :func:`box_qp_residual` of the QP answer (NaN for NLP solves); with state rows the
        certificate of the QP with general constraints
        (:func:`~koopctl.controllers.constraints.qp_residual`).
    slack : float
        The largest violation of the state rows by the predicted states S (0 when they hold or
        there are none): the slack the plan uses.
    extra : dict
        Multipliers for warm starts and other solver-specific data.
    """

    W: np.ndarray
    S: np.ndarray
    cost: float
    success: bool
    status: str
    iterations: int
    solve_time: float
    kkt_residual: float = float("nan")
    extra: dict = field(default_factory=dict)
    slack: float = 0.0


def _slack(ocp: "OptimalControlProblem", S: np.ndarray) -> float:
    """The largest state-row violation of the prediction S (L+1, n) (0 without rows)."""
    return 0.0 if ocp.constraints is None else ocp.constraints.slack(S)


def _input_guess(W_guess: Any, ocp: "OptimalControlProblem") -> np.ndarray:
    """W_guess (L, m) as a float array (zeros when None), its shape checked."""
    L, m = ocp.horizon, ocp.n_input
    W = np.zeros((L, m)) if W_guess is None else np.asarray(W_guess, dtype=float)
    if W.shape != (L, m):
        raise ShapeError(f"W_guess: expected ({L}, {m}), found {W.shape}")
    return W


class _InputBox:
    """The input box a transcription enforces, settable between solves (per-sample bounds).

    Every transcription starts with the problem's ``bounds``. One built with
    ``variable_bounds=True`` takes the box as two more inputs of its CasADi Functions
    (``lbw``, ``ubw``, (m, 1) each: the same box at every stage), so that
    :meth:`set_bounds` can move it between samples without rebuilding (an offset-free MPC
    moves it by its disturbance estimate). Built without (the default), its Functions are
    unchanged and :meth:`set_bounds` raises. (``set_input_bounds`` is the deprecated name of
    :meth:`set_bounds`.)
    """

    def _init_input_box(self, ocp: "OptimalControlProblem", variable_bounds: bool) -> None:
        self.variable_bounds = bool(variable_bounds)
        self._box_m, self._box_L = ocp.n_input, ocp.horizon
        self._set_box(*ocp.bounds)

    def _set_box(self, lo: np.ndarray, hi: np.ndarray) -> None:
        self.input_box = (np.array(lo, dtype=float), np.array(hi, dtype=float))
        self.lbx, self.ubx = np.tile(self.input_box[0], self._box_L), np.tile(self.input_box[1], self._box_L)

    def set_bounds(self, low: Any, high: Any) -> None:
        """Enforce ``low ≤ w_k ≤ high`` (each (m,)) at every stage from the next solve on.

        Raises
        ------
        ValueError
            The transcription was built without ``variable_bounds=True``, or low > high.
        ShapeError
            Bounds of the wrong size.
        """
        if not self.variable_bounds:
            raise ValueError(f"{type(self).__name__} was built with fixed input bounds; build it with "
                             "variable_bounds=True to set them between solves")
        self._set_box(*check_bounds((low, high), self._box_m, "bounds"))

    set_input_bounds = deprecated_alias("set_bounds", "set_input_bounds")

    def _box_inputs(self) -> tuple[list, Any, Any]:
        """(extra Function inputs, lower, upper bound of vec(W) (L·m)): symbols or constants."""
        import casadi as ca

        if not self.variable_bounds:
            return [], ca.DM(self.lbx), ca.DM(self.ubx)
        lbw, ubw = ca.MX.sym("lbw", self._box_m), ca.MX.sym("ubw", self._box_m)
        return [lbw, ubw], ca.repmat(lbw, self._box_L, 1), ca.repmat(ubw, self._box_L, 1)

    def _box_args(self) -> tuple:
        """The values of the extra inputs of :meth:`_box_inputs` for the current box."""
        return self.input_box if self.variable_bounds else ()


def _check_input_bounds(W: np.ndarray, ocp: "OptimalControlProblem", ok: bool, status: str,
                        bound_tol: float, box: Any = None) -> tuple[bool, str]:
    """Reject an NLP answer whose inputs leave the box (default the problem's) by more than
    ``bound_tol`` (relative)."""
    lo, hi = ocp.bounds if box is None else box
    excess = float(max(0.0, np.max(lo - W), np.max(W - hi)))
    scale = 1.0 + np.max(np.abs(np.r_[lo, hi][np.isfinite(np.r_[lo, hi])]), initial=0.0)
    if ok and excess > bound_tol * scale:
        return False, f"{status} (rejected: input bound exceeded by {excess:.1e})"
    return ok, status


def _nlp_rows(ocp, x, J, S):
    """The NLP's state rows GJ s_k − ε ≤ h0 (k = 1..L) on the states S (n, L+1) (symbolic).

    Returns (x with the slacks appended, J + soft Σε + ½μ Σε², (g, lbg, ubg), slack count,
    slack lower and upper bounds).
    """
    from ..constraints import SLACK_CURVATURE

    con = ocp.constraints
    L, r, ns = ocp.horizon, con.n_rows, con.n_slack
    V = ca.mtimes(ca.DM(con.GJ), S[:, 1:])                   # r × L
    g = ca.vec(V)                                            # stage by stage
    if ns:
        e = type(x).sym("slack", ns)
        g = g - ca.repmat(e, L, 1)
        x = ca.vertcat(x, e)
        J = J + con.soft * ca.sum1(e) + 0.5 * SLACK_CURVATURE * con.soft * ca.sumsqr(e)
    return (x, J, (g, np.full(L * r, -np.inf), np.tile(con.h0, L)), ns, np.zeros(ns),
            np.full(ns, np.inf))


def _refuse_stage_cost(ocp: "OptimalControlProblem", transcription: str) -> None:
    """Raise if ``ocp`` has a general stage cost, which ``transcription`` (a Gauss–Newton or
    quadratic model of the cost) cannot represent."""
    if getattr(ocp, "stage_cost", None) is not None:
        raise ValueError(
            f"{transcription} needs the quadratic stage cost (its Hessian is Gauss–Newton); a "
            "general stage_cost is solved by sequential_qp, single_shooting or multiple_shooting")
