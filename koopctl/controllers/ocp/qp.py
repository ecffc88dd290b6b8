"""QP and NLP plugin options, the zero-copy call of a CasADi Function, and the box-QP
certificate, shared by every transcription of :mod:`koopctl.controllers.ocp`.

Box-QP answers are certified: the solution w of min ½wᵀHw + gᵀw, lo ≤ w ≤ hi is optimal iff
w = Π_[lo,hi](w − (Hw + g)), so the residual of that fixed point (scaled) is computed after
every QP solve and a solve whose residual exceeds ``kkt_tol`` is reported as failed, whatever
the plugin's own status says (some plugins return wrong or loose answers quietly).
"""
from __future__ import annotations

from typing import Any, Optional

import casadi as ca
import numpy as np

from ..constraints import augment_qp, merit_weight, qp_residual

#: Default options per QP plugin (merged under the user's ``solver_options``). Tolerances are
#: tightened where the plugin's defaults are loose on the condensed pendulum QPs: at their
#: default tolerances OSQP and PROXQP return box-QP residuals far above ``kkt_tol``, and DAQP at
#: its default primal tolerance occasionally reports "success" with a residual the certificate
#: rejects, never at 1e-9 (at the same speed; the plugins compared:
#: ``docs/figures/controller_benchmark/qp_solvers.csv``).
QP_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "daqp": {"daqp": {"primal_tol": 1e-9}},
    "qpoases": {"printLevel": "none", "sparse": False, "hessian_type": "posdef"},
    "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "max_iter": 100000}},
    "piqp": {"piqp": {"verbose": False}},
    "proxqp": {"proxqp": {"verbose": False, "eps_abs": 1e-9}},
    "highs": {"highs": {"output_flag": False}},
    "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
    "ipqp": {"print_iter": False, "print_header": False, "print_info": False},
    "superscs": {"superscs": {"verbose": 0}},
    "hpipm": {"hpipm": {}},
    "fatrop": {},
}

#: Default options per NLP plugin (merged under the user's ``solver_options``).
NLP_SOLVER_OPTIONS: dict[str, dict[str, Any]] = {
    "ipopt": {"print_time": False,
              "ipopt": {"print_level": 0, "sb": "yes", "max_iter": 200, "tol": 1e-8}},
    "sqpmethod": {"print_time": False, "print_header": False, "print_iteration": False,
                  "print_status": False, "qpsol": "qrqp",
                  "qpsol_options": {"print_iter": False, "print_header": False,
                                    "print_info": False, "error_on_fail": False}},
    "fatrop": {"print_time": False, "fatrop": {"print_level": 0}},
}

_STAGEWISE_ONLY = ("hpipm", "fatrop")  # need the stage structure: multiple shooting only


# ----------------------------------------------------------------------------------- helpers
def _merge(defaults: dict[str, Any], user: Optional[dict[str, Any]]) -> dict[str, Any]:
    """Merge user options over defaults, one level deep for nested plugin dictionaries."""
    out = {k: (dict(v) if isinstance(v, dict) else v) for k, v in defaults.items()}
    for k, v in (user or {}).items():
        if isinstance(v, dict) and isinstance(out.get(k), dict):
            out[k].update(v)
        else:
            out[k] = v
    return out


class _Buffered:
    """Call a CasADi Function through its zero-copy buffer (a small fraction of the overhead of
    an ordinary call, which converts every argument to a DM).

    Inputs and outputs are dense numpy vectors in CasADi's column-major order; a (rows = time)
    C-ordered array of shape (T, n) is exactly the column-major vector of the n × T matrix.
    """

    def __init__(self, f: ca.Function) -> None:
        for i in range(f.n_in()):
            if f.nnz_in(i) != f.numel_in(i):
                raise ValueError(f"{f.name()}: input {f.name_in(i)} is not dense")
        for i in range(f.n_out()):
            if f.nnz_out(i) != f.numel_out(i):
                raise ValueError(f"{f.name()}: output {f.name_out(i)} is not dense")
        self.f = f
        self._buf, self._eval = f.buffer()
        self.args = [np.zeros(f.nnz_in(i)) for i in range(f.n_in())]
        self.res = [np.zeros(f.nnz_out(i)) for i in range(f.n_out())]
        for i, a in enumerate(self.args):
            self._buf.set_arg(i, memoryview(a))
        for i, r in enumerate(self.res):
            self._buf.set_res(i, memoryview(r))

    def __call__(self, *args: np.ndarray) -> list[np.ndarray]:
        for a, v in zip(self.args, args):
            a[:] = np.ravel(v)
        self._eval()
        return self.res

    def stats(self) -> dict[str, Any]:
        return self._buf.stats()


def use_calls(owner: Any, calls: dict[str, Any], attributes: dict[str, str]) -> None:
    """Install (compiled) ``calls`` on ``owner`` by role: ``attributes`` maps each role that
    ``owner.sample_functions()`` publishes to the owner's attribute holding its buffered call.

    Raises
    ------
    ValueError
        A role the owner does not publish.
    """
    unknown = sorted(set(calls) - set(attributes))
    if unknown:
        raise ValueError(f"{type(owner).__name__}.use_compiled: unknown part(s) {unknown}; it "
                         f"publishes {sorted(attributes)}")
    for role, call in calls.items():
        setattr(owner, attributes[role], call)


def block_diagonal(M: Any, k: int) -> ca.DM:
    """k copies of the matrix M (r, c) on the diagonal, as a sparse DM (k·r, k·c).

    The condensed QPs weight the stacked stage outputs by I_k ⊗ Q. As a dense DM (what
    ``ca.DM(np.kron(np.eye(k), Q))`` gives: numpy's zeros become stored entries) every product
    with it costs (k·r)² per column where the block structure needs r² · k, and at L = 60 that
    product was the larger part of the condensing; the values are the same (only exact zeros are
    left out of the sums).
    """
    block = ca.sparsify(ca.DM(np.atleast_2d(np.asarray(M, dtype=float))))
    if k <= 0:
        return ca.DM(0, 0)
    return ca.diagcat(*([block] * int(k)))


def box_qp_residual(H: np.ndarray, g: np.ndarray, w: np.ndarray, lo: np.ndarray,
                    hi: np.ndarray) -> float:
    """Scaled optimality residual of w for min ½wᵀHw + gᵀw s.t. lo ≤ w ≤ hi (H positive definite).

    Returns ‖w − Π(w − (Hw + g))‖∞ / (1 + ‖g‖∞), zero exactly at the unique minimiser; it also
    counts any bound violation of w.
    """
    r = w - np.minimum(np.maximum(w - (H @ w + g), lo), hi)
    return float(np.abs(r).max(initial=0.0) / (1.0 + np.abs(g).max(initial=0.0)))


def _stat_iterations(stats: dict[str, Any]) -> int:
    it = stats.get("iter_count", -1)
    try:
        return int(it)
    except (TypeError, ValueError):
        return -1


def _certify(stats: dict[str, Any], resid: float, kkt_tol: float, finite: bool = True
             ) -> tuple[bool, str]:
    """(success, status) of a box QP: the plugin's success, a finite answer and the box-QP
    residual within ``kkt_tol`` (NaN fails too); the status says why an answer was rejected."""
    solved = bool(stats.get("success", False))
    ok = solved and finite and resid <= kkt_tol
    status = _stat_status(stats)
    if solved and not ok:
        status = (f"{status} (rejected: box-QP residual {resid:.1e} > kkt_tol {kkt_tol:.0e})"
                  if finite else f"{status} (rejected: non-finite answer)")
    return ok, status


def _box_residual_mx(w: ca.MX, H: Any, g: ca.MX, lb: Any, ub: Any) -> ca.MX:
    """:func:`box_qp_residual` as a CasADi expression (evaluated inside a QP's Function).

    CasADi's fmin, fmax and norm_inf drop NaN (as C's fmin does), so a NaN answer would have a
    zero residual and be certified; the residual is NaN (never within a tolerance) unless
    Σw + Σg is finite.
    """
    r = w - ca.fmin(ca.fmax(w - (ca.mtimes(H, w) + g), lb), ub)
    finite = ca.fabs(ca.sum1(w) + ca.sum1(g)) < np.inf
    return ca.if_else(finite, ca.norm_inf(r) / (1 + ca.norm_inf(g)), np.nan)


def _prestabilised_answer_mx(qp: ca.Function, H: Any, g: Any, M: Any, off: Any, lb: Any, ub: Any
                             ) -> tuple[Any, Any]:
    """Solve a pre-stabilised QP (min ½νᵀHν + gᵀν s.t. lb ≤ Mν + off ≤ ub, v = Mν + off) with
    the plugin ``qp`` inside a Function: (v, residual).

    The certificate is the box-QP optimality of v with the constraint multipliers as −∇_v J,
    plus the stationarity of the ν-problem, scaled by 1 + ‖g‖∞ (NaN unless finite, as in
    :func:`_box_residual_mx`).
    """
    sol = qp(h=H, g=g, a=M, lba=lb - off, uba=ub - off, x0=ca.DM.zeros(M.size2()))
    nu, lam = sol["x"], sol["lam_a"]
    w = ca.mtimes(M, nu) + off
    stat = ca.norm_inf(ca.mtimes(H, nu) + g + ca.mtimes(M.T, lam) + sol["lam_x"])
    comp = ca.norm_inf(w - ca.fmin(ca.fmax(w + lam, lb), ub))
    finite = ca.fabs(ca.sum1(w) + ca.sum1(g) + ca.sum1(lam)) < np.inf
    return w, ca.if_else(finite, ca.fmax(stat, comp) / (1 + ca.norm_inf(g)), np.nan)


def _stat_status(stats: dict[str, Any]) -> str:
    st = stats.get("return_status", "")
    if not isinstance(st, str) or not st:
        st = f"{stats.get('unified_return_status', 'unknown')} ({st})"
    return st


#: Condition number of the condensed Hessian above which :class:`CondensedQP` pre-stabilises
#: (``prestabilise="auto"``): on z⁺ = λz + v condensed over 30 steps, DAQP's certified answers
#: agree with qpOASES' closely up to about this condition number and drift apart a few orders
#: above it; near 1/eps the Hessian formed in double precision is indefinite and DAQP fails
#: every solve.
CONDITION_LIMIT = 1e10
"""Condition number of a condensed QP's Hessian above which it is pre-stabilised or warned about."""
_COND_PRESTABILISE = CONDITION_LIMIT


def _condition(H: np.ndarray) -> float:
    """2-norm condition number of a symmetric matrix (inf when it is not positive definite)."""
    ev = np.linalg.eigvalsh(H)
    return float(ev[-1] / ev[0]) if ev.size and ev[0] > 0 else float("inf")


def available_qp_solvers() -> list[str]:
    """QP plugins of :data:`QP_SOLVER_OPTIONS` that this CasADi build can load."""
    return [p for p in QP_SOLVER_OPTIONS if ca.has_conic(p)]


def _constrained_step(ocp, H, g, Gam, S_base, lbx, ubx, S_lin, make_qp):
    """The step QP in δW of a linearised problem with the state rows (RTI and SQP).

    With the predicted states vec(S) = S_base + Γ δW (S_base ((L+1) n, 1): the linearisation
    plan plus the free response), the rows GJ s_k ≤ h0 (k = 1..L) are affine in δW; the QP is
    augmented by the slacks (:func:`~koopctl.controllers.constraints.augment_qp`) and solved by
    the plugin ``make_qp(h_sparsity, a_sparsity)`` builds. Returns a dict of MX: ``dW``, the
    certificate ``resid``, ``pen_qp`` (soft Σε of the step), ``pen_lin`` (the penalty at the
    plan S_lin (n, L+1)), ``lam_rows`` (the rows' multipliers, stage by stage), ``rho`` (the
    line search's merit weight, :func:`~koopctl.controllers.constraints.merit_weight`), and
    the plugin ``qp``.
    """
    con = ocp.constraints
    L, m = ocp.horizon, ocp.n_input
    Lm = L * m
    Ar, br = con.condensed_rows(Gam, S_base, L)
    aug = augment_qp(con, H, g, Ar, br, L)
    qp = make_qp(aug["h"].sparsity(), aug["a"].sparsity())
    lbx_a = ca.vertcat(lbx, ca.DM(aug["lbe"]))
    ubx_a = ca.vertcat(ubx, ca.DM(aug["ube"]))
    sol = qp(h=aug["h"], g=aug["g"], a=aug["a"], lba=aug["lba"], uba=aug["uba"],
             lbx=lbx_a, ubx=ubx_a, x0=ca.DM.zeros(Lm + aug["ns"]))
    x = sol["x"]
    resid = qp_residual(x, aug["h"], aug["g"], aug["a"], aug["lba"], aug["uba"], lbx_a, ubx_a,
                        sol["lam_a"], sol["lam_x"], Lm)
    pen_qp = con.soft * ca.sum1(x[Lm:]) if aug["ns"] else ca.MX(0)
    row_sums = ca.sum2(ca.reshape(sol["lam_a"], con.n_rows, L))
    return {"dW": x[:Lm], "resid": resid, "pen_qp": pen_qp, "pen_lin": con.penalty(S_lin),
            "lam_rows": sol["lam_a"], "rho": merit_weight(con.soft, row_sums), "qp": qp}


def gamma_blocks_times(blocks: Any, dW: Any, n: int, m: int, L: int) -> Any:
    """Γ δW ((L+1)·n, 1) from the blocks [Γ_1, ..., Γ_L] of ``condense_function(gamma="blocks")``.

    Row block k is Γ_k δW[:k·m] (row block 0 is a structural zero): the same products summed
    in the same order as the block lower triangular Γ times δW, so the values are bit for bit
    those of ``mtimes(Gamma, dW)``.
    """
    out, col = [ca.MX(n, 1)], 0
    for k in range(1, L + 1):
        out.append(ca.mtimes(blocks[:, col:col + k * m], dW[:k * m]))
        col += k * m
    return ca.vertcat(*out)
