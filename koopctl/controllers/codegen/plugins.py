"""QP plugins: which of CasADi's QP plugins generate C here (measured on a small box QP).

A part of a controller that calls a plugin which does not generate stays interpreted
(:func:`~koopctl.controllers.codegen.compile_controller` asks :func:`plugin_generates`).
"""
from __future__ import annotations

from typing import Any, Optional, Sequence

import casadi as ca
import numpy as np

from ..ocp.qp import QP_SOLVER_OPTIONS, _merge, available_qp_solvers
from .build import _NOT_SUPPORTED, compile_function, generate_source


def plugin_generates(solver: str) -> bool:
    """Whether CasADi can generate C for a dense box QP with plugin ``solver`` (no compiling)."""
    return qp_codegen_support([solver], compile=False)[solver]["generates"]


def qp_codegen_support(plugins: Optional[Sequence[str]] = None, compile: bool = True,
                       size: int = 6, seed: int = 0) -> dict[str, dict[str, Any]]:
    """Which QP plugins generate C, compile, and agree with their interpreted call.

    A seeded random dense box QP of ``size`` variables (H = MᵀM + I, g ~ N(0, 1), bounds ±0.5) is
    wrapped in a Function with each plugin of :func:`~koopctl.available_qp_solvers` (the
    stage-wise HPIPM and FATROP excepted), generated, compiled (``compile=True``) and evaluated.

    Returns
    -------
    dict
        plugin -> ``{"generates": bool, "compiles": bool or None, "max_diff": float,
        "note": str}`` (``max_diff``: largest difference of the compiled answer from the
        interpreted one).
    """
    rng = np.random.default_rng(seed)
    M = rng.standard_normal((size, size))
    H = ca.DM(M.T @ M + np.eye(size))
    g_val = rng.standard_normal(size)
    out: dict[str, dict[str, Any]] = {}
    for p in (plugins if plugins is not None else available_qp_solvers()):
        row: dict[str, Any] = {"generates": False, "compiles": None, "max_diff": float("nan"), "note": ""}
        out[p] = row
        if p in ("hpipm", "fatrop"):
            row["note"] = "stage-wise plugin (multiple shooting only), not tried on the dense QP"
            continue
        try:
            opts = _merge(QP_SOLVER_OPTIONS.get(p, {}), {"error_on_fail": False})
            qp = ca.conic(f"qp_{p}", p, {"h": H.sparsity(), "a": ca.Sparsity(0, size)}, opts)
            g = ca.MX.sym("g", size)
            f = ca.Function(f"qp_test_{p}", [g], [qp(h=H, g=g, lbx=-0.5, ubx=0.5)["x"]])
            src, _ = generate_source(f)
        except Exception as exc:  # noqa: BLE001 - record whatever the plugin raised
            row["note"] = f"error: {str(exc).splitlines()[-1][:160]}"
            continue
        row["generates"] = _NOT_SUPPORTED not in src
        if not row["generates"]:
            row["note"] = "CasADi: code generation not supported"
            continue
        if not compile:
            continue
        try:
            fc = compile_function(f)
            row["compiles"] = True
            row["max_diff"] = float(np.abs(np.array(fc(g_val)) - np.array(f(g_val))).max())
        except Exception as exc:  # noqa: BLE001
            row["compiles"] = False
            row["note"] = str(exc).splitlines()[-1][:160]
    return out


_GENERATING: Optional[list[str]] = None


def generating_plugins() -> list[str]:
    """QP plugins of this build whose dense box QP CasADi generates code for (no compiling)."""
    global _GENERATING
    if _GENERATING is None:
        _GENERATING = [p for p, r in qp_codegen_support(compile=False).items() if r["generates"]]
    return list(_GENERATING)
