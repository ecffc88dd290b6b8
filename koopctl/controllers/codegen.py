"""Compiled controllers: C code generation of the per-step CasADi Functions, and a step exported as C.

Every controller's per-sample work is a handful of CasADi Functions (the lift, the condensed or
scheduled QP, the real-time iteration's linearisation, condensing and QP, the line search's
objective), called through :class:`~koopctl.controllers.ocp._Buffered`. :func:`compile_function`
turns one of them into its compiled twin: ``casadi.CodeGenerator`` writes C, the system C
compiler (``$KOOPCTL_CC``, ``$CC``, else ``cc``, ``gcc`` or ``clang`` on PATH) builds a shared
library, and ``casadi.external`` loads it back. Libraries are cached in ``$KOOPCTL_CACHE`` (default
``~/.cache/koopctl``), named by a SHA-256 of the generated source (which holds every model array
and setting as literals), the compiler and its flags, so a second build of the same controller
only generates and hashes (tens of milliseconds) and a changed model or setting never reuses a
stale library. :func:`compile_controller` swaps a controller's Functions for their twins
(``compile=True`` on :class:`~koopctl.LQR`, :class:`~koopctl.LinearMPC`,
:class:`~koopctl.NonlinearMPC`). Without a compiler it warns and the controller runs as before,
``compiled_`` False.

QP plugins: ``qrqp`` (CasADi's own, self-contained C) and ``daqp`` (the default; the generated code
calls DAQP's C library, which the CasADi wheel ships with its headers) generate code here; so do
``osqp`` and ``highs`` in CasADi 3.8 (they link the wheel's libosqp / libhighs);
:func:`qp_codegen_support` measures it for every plugin of this build. A plugin that does not
generate (qpOASES, PIQP, ProxQP, ipqp, SuperSCS) leaves the QP transcription interpreted; the lift
and the rollouts around it are still compiled.

A compiled QP does not report the plugin's status; its return flag and the box-QP certificate
(:func:`~koopctl.controllers.box_qp_residual`, computed inside every transcription) decide
success, so an answer that is not optimal to ``kkt_tol`` is still rejected.

:func:`export_controller` (``ctrl.export(folder)``) writes one control step as a single generated
C Function with a header, a ``main.c`` that runs it on states read from stdin, a ``Makefile`` and a
README of the arguments.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
import warnings
from pathlib import Path
from typing import Any, Optional, Sequence

import casadi as ca
import numpy as np

from .._validation import KoopctlError
from .ocp import QP_SOLVER_OPTIONS, _Buffered, _merge

__all__ = [
    "CompilerNotFound",
    "find_compiler",
    "cache_dir",
    "generate_source",
    "compile_function",
    "compile_controller",
    "qp_codegen_support",
    "export_controller",
    "step_function",
]

#: Default compiler flags (override with ``$KOOPCTL_CFLAGS``, space-separated). ``-ffp-contract=off``
#: keeps every multiply and add separately rounded (no fused multiply-add), so the compiled
#: Functions return the interpreted ones' numbers bit for bit; ``-march=native`` lets the
#: matrix-vector loops use the machine's vector width. If the compiler refuses these flags the
#: build is retried with ``-O2``.
DEFAULT_FLAGS: tuple[str, ...] = ("-O3", "-march=native", "-ffp-contract=off")

# CasADi's dense product kernel (casadi_mtimes_dense, non-transposed branch) runs its innermost
# loop over a row of x with stride nrow_x, a dependent chain of adds that no compiler vectorises
# without reassociating. Swapped for the axpy order (innermost loop down a column of x): every
# z[j] receives the same products in the same order, so results are bitwise identical, and the
# loop vectorises. Measured here on the DKRC relift RTI Function (N = 24, L = 30): 1.9 ms with
# CasADi's kernel at -O3, 1.1 ms with this one (-O3 -march=native), 2.2 ms interpreted.
_MTIMES_OLD = """  } else {
    for (i=0; i<ncol_y; ++i) {
      for (j=0; j<nrow_x; ++j) {
        for (k=0; k<ncol_x; ++k) {
          z[j + i*nrow_x] += x[j + k*nrow_x] * y[k + i*ncol_x];
        }
      }
    }
  }"""
_MTIMES_NEW = """  } else {
    /* koopctl: axpy loop order (same products, same order per z[j]; vectorises) */
    for (i=0; i<ncol_y; ++i) {
      casadi_real* zi = z + i*nrow_x;
      for (k=0; k<ncol_x; ++k) {
        const casadi_real* xk = x + k*nrow_x;
        casadi_real a = y[k + i*ncol_x];
        for (j=0; j<nrow_x; ++j) zi[j] += xk[j] * a;
      }
    }
  }"""

_CASADI_DIR = Path(ca.__file__).resolve().parent
_CACHE_FORMAT = "koopctl-codegen-1"  # part of every cache key; change it when the build changes
_NOT_SUPPORTED = "#error Code generation not supported"
#: header included by generated code -> (extra include folder or None, library to link)
_PLUGIN_LIBS = {
    "daqp/api.h": (None, "daqp"),
    "osqp/osqp.h": (None, "osqp"),
    "highs_c_api.h": ("highs", "highs"),
}


class CompilerNotFound(KoopctlError, RuntimeError):
    """No C compiler on PATH (set ``$KOOPCTL_CC`` or ``$CC``, or install gcc/clang)."""


# ----------------------------------------------------------------------------------- compiler, cache
def find_compiler() -> Optional[str]:
    """The C compiler used: ``$KOOPCTL_CC``, ``$CC``, else the first of cc, gcc, clang on PATH (or None)."""
    for var in ("KOOPCTL_CC", "CC"):
        cmd = (os.environ.get(var) or "").strip()
        if cmd and len(cmd.split()) == 1:   # a wrapper with arguments ("ccache gcc") is not used
            path = shutil.which(cmd)
            if path:
                return path
    for name in ("cc", "gcc", "clang"):
        path = shutil.which(name)
        if path:
            return path
    return None


def cache_dir() -> Path:
    """Folder of compiled libraries: ``$KOOPCTL_CACHE``, else ``~/.cache/koopctl`` (created)."""
    d = Path(os.environ.get("KOOPCTL_CACHE") or Path.home() / ".cache" / "koopctl")
    d.mkdir(parents=True, exist_ok=True)
    return d


def _flags() -> tuple[str, ...]:
    env = os.environ.get("KOOPCTL_CFLAGS")
    return tuple(env.split()) if env else DEFAULT_FLAGS


def generate_source(f: ca.Function, name: Optional[str] = None, header: bool = False,
                    folder: Optional[Path] = None) -> tuple[str, Optional[str]]:
    """C source (and header) of ``f`` as generated by ``casadi.CodeGenerator``.

    Returns ``(source, header or None)``; with ``folder`` the files ``name.c`` (and ``name.h``)
    are left there.
    """
    name = name or f.name()
    with tempfile.TemporaryDirectory(prefix="koopctl_gen_") as tmp:
        out = Path(folder) if folder is not None else Path(tmp)
        cg = ca.CodeGenerator(f"{name}.c", {"with_header": bool(header)})
        cg.add(f)
        cg.generate(str(out) + os.sep)
        src = (out / f"{name}.c").read_text().replace(_MTIMES_OLD, _MTIMES_NEW)
        if folder is not None:
            (out / f"{name}.c").write_text(src)
        hdr = (out / f"{name}.h").read_text() if header else None
    return src, hdr


def _machine() -> str:
    """The CPU model (``-march=native`` code is only valid on the CPU it was built for)."""
    import platform

    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return platform.machine() + line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine() + platform.processor()


def _link_args(source: str) -> list[str]:
    """Include and library arguments for what the generated code needs (CasADi's bundled solvers)."""
    args = [f"-I{_CASADI_DIR / 'include'}"]
    libs = []
    for hdr, (inc, lib) in _PLUGIN_LIBS.items():
        if hdr in source:
            if inc:
                args.append(f"-I{_CASADI_DIR / 'include' / inc}")
            libs.append(f"-l{lib}")
    if libs:
        args += [f"-L{_CASADI_DIR}", f"-Wl,-rpath,{_CASADI_DIR}"] + libs
    return args + ["-lm"]


def compile_function(f: ca.Function, flags: Optional[Sequence[str]] = None,
                     cache: Optional[Path] = None) -> ca.Function:
    """The compiled twin of ``f``: generated C, built with the system compiler, loaded back.

    The shared library is cached under :func:`cache_dir` (or ``cache``) by a SHA-256 of the
    generated source, the compiler, its flags and the CasADi version; a cached library is loaded
    without compiling.

    Raises
    ------
    CompilerNotFound
        No C compiler.
    ValueError
        ``f`` calls a Function CasADi cannot generate code for (e.g. a qpOASES QP).
    RuntimeError
        The compiler failed (its output is in the message).
    """
    cc = find_compiler()
    if cc is None:
        raise CompilerNotFound("no C compiler found (cc, gcc, clang on PATH, or $KOOPCTL_CC / $CC)")
    src, _ = generate_source(f)
    if _NOT_SUPPORTED in src:
        bad = src.split(_NOT_SUPPORTED, 1)[1].split("\n", 1)[0].strip()
        raise ValueError(f"{f.name()}: CasADi cannot generate code for {bad}")
    flags = tuple(_flags() if flags is None else flags)
    link = _link_args(src)
    key = hashlib.sha256("\n".join([_CACHE_FORMAT, src, cc, *flags, *link, ca.__version__,
                                    _machine()]).encode()).hexdigest()[:20]
    folder = Path(cache) if cache is not None else cache_dir()
    folder.mkdir(parents=True, exist_ok=True)
    # The library's symbol (and CasADi's prefix of its helpers) carries the key, so libraries
    # of two models' Functions of one name never export the same symbols into one process.
    symbol = f"{f.name()}_{key}"
    lib = folder / f"{symbol}.so"
    if lib.exists():
        try:
            return ca.external(symbol, str(lib))
        except RuntimeError:  # a damaged or foreign file under this name: build it again
            lib.unlink(missing_ok=True)
    if not lib.exists():
        xs = f.mx_in()
        renamed = ca.Function(symbol, xs, f.call(xs), f.name_in(), f.name_out())
        src, _ = generate_source(renamed)
        fd, tmp_c = tempfile.mkstemp(suffix=".c", prefix=f"{f.name()}_", dir=folder)
        tmp_so = tmp_c[:-2] + ".so"
        try:
            with os.fdopen(fd, "w") as fh:
                fh.write(src)
            cmd = [cc, *flags, "-fPIC", "-shared", tmp_c, "-o", tmp_so, *link]
            res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0 and tuple(flags) == DEFAULT_FLAGS:
                cmd = [cc, "-O2", "-fPIC", "-shared", tmp_c, "-o", tmp_so, *link]
                res = subprocess.run(cmd, capture_output=True, text=True)
            if res.returncode != 0:
                raise RuntimeError(f"compiling {f.name()} failed ({' '.join(cmd)}):\n{res.stderr[-4000:]}")
            os.replace(tmp_so, lib)  # atomic: concurrent builds of one key never see half a file
        finally:
            for p in (tmp_c, tmp_so):
                if os.path.exists(p):
                    os.remove(p)
    return ca.external(symbol, str(lib))


class _CompiledBuffered(_Buffered):
    """A compiled twin called through its buffer; ``stats()`` reports the generated code's return flag.

    Generated code keeps no solver statistics: ``success`` is the return flag (0 unless a
    generated QP reports a failure), ``return_status`` says it was compiled, and the callers'
    box-QP certificate decides whether the answer is accepted.
    """

    def __init__(self, f: ca.Function, interpreted: ca.Function) -> None:
        super().__init__(f)
        self.interpreted = interpreted

    def stats(self) -> dict[str, Any]:
        ret = int(self._buf.ret())
        return {"success": ret == 0,
                "return_status": "compiled" if ret == 0 else f"compiled (return flag {ret})"}


def _twin(buffered: Optional[_Buffered]) -> Optional[_Buffered]:
    if buffered is None:
        return None
    f = buffered.interpreted if isinstance(buffered, _CompiledBuffered) else buffered.f
    return _CompiledBuffered(compile_function(f), f)


# ----------------------------------------------------------------------------------- QP plugins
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
    from .ocp import available_qp_solvers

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


# ----------------------------------------------------------------------------------- controllers
def compile_controller(ctrl: Any) -> bool:
    """Swap a controller's per-step Functions for compiled twins; sets ``compiled_`` and ``compiled_parts_``.

    ``compiled_`` is True when the whole per-step work is compiled (the transcription's QP
    included); ``compiled_parts_`` names what was. For an MPC whose sample is one Function
    (LinearMPC; NonlinearMPC in RTI mode, single shooting, one SQP step) every sample after the
    first is then one compiled call (:class:`_FusedSample`): lift, shift, linearisation or
    schedule, QP, certificate and line search, with Python only storing the plan (the Python
    overhead of the separate calls was about 20 µs a sample, more than the compiled work of a
    linear model's LinearMPC). Without a compiler, or for a QP plugin that
    cannot be generated, a warning says so and the rest runs interpreted.
    """
    from .lqr import LQR
    from .mpc import LinearMPC, NonlinearMPC

    ctrl.compiled_ = False
    ctrl.compiled_parts_ = ()
    if find_compiler() is None:
        warnings.warn(f"{type(ctrl).__name__}(compile=True): no C compiler found (cc, gcc, clang, "
                      "$KOOPCTL_CC or $CC); running interpreted", RuntimeWarning, stacklevel=3)
        return False
    parts: list[str] = []
    whole = True

    def swap(obj: Any, attr: str, label: str) -> None:
        buf = getattr(obj, attr, None)
        if buf is not None:
            setattr(obj, attr, _twin(buf))
            parts.append(label)

    swap(ctrl, "_lift", "lift")
    if isinstance(ctrl, LQR):
        # only the lift: the gain product stays numpy's. A compiled u0 − K z (one call with the
        # lift, 0.005 ms less) sums in another order than numpy's BLAS, 7e-13 apart, and a
        # swing-up's closed loop amplified that to 0.37 in the input within 200 steps
        pass
    elif isinstance(ctrl, (LinearMPC, NonlinearMPC)):
        ocp = ctrl.ocp
        if ocp._f_buf is None:
            ocp._f_buf = _Buffered(ocp.dynamics)
        swap(ocp, "_f_buf", "dynamics")
        if isinstance(ctrl, LinearMPC):
            swap(ctrl, "_rollout", "schedule rollout")
            tr, label = ctrl.qp, type(ctrl.qp).__name__
        elif ctrl.mode == "rti":
            tr, label = ctrl.transcription, "RealTimeIteration"
            swap(tr, "_objective", "line-search objective")
        elif ctrl.mode == "sqp":
            # SequentialQP: its data (rollout, gradient, Hessian), line-search objective and QP
            # are compiled; the iteration around them stays Python (no fused sample)
            sq, tr, label = ctrl.transcription, None, None
            swap(sq, "_data", "SQP data")
            swap(sq, "_objective", "line-search objective")
            if plugin_generates(sq.solver):
                swap(sq, "_qp", f"SequentialQP ({sq.solver})")
            else:
                whole = False
                warnings.warn(f"NonlinearMPC(mode='sqp', compile=True): CasADi cannot generate "
                              f"code for the QP plugin {sq.solver!r} ({', '.join(generating_plugins())} "
                              "can); the QP stays interpreted", RuntimeWarning, stacklevel=3)
        else:
            tr, label = None, None
            whole = False
            warnings.warn("NonlinearMPC(mode='converged', compile=True): the NLP solver is not "
                          "generated; only the lift and the dynamics are compiled", RuntimeWarning,
                          stacklevel=3)
        if tr is not None:
            if plugin_generates(tr.solver):
                swap(tr, "_call", f"{label} ({tr.solver})")
                try:
                    _check_steppable(ctrl)
                except NotImplementedError:
                    pass
                else:   # from the second sample on: the whole sample in one compiled call
                    ctrl._control = _FusedSample(ctrl, ctrl._control)
                    parts.append("fused sample")
            else:
                whole = False
                warnings.warn(f"{type(ctrl).__name__}(compile=True): CasADi cannot generate code for "
                              f"the QP plugin {tr.solver!r} ({', '.join(generating_plugins())} can); "
                              f"the {label} stays interpreted", RuntimeWarning, stacklevel=3)
    else:
        raise TypeError(f"compile=True is not supported for {type(ctrl).__name__}")
    ctrl.compiled_ = whole
    ctrl.compiled_parts_ = tuple(parts)
    return whole


_GENERATING: Optional[list[str]] = None


def generating_plugins() -> list[str]:
    """QP plugins of this build whose dense box QP CasADi generates code for (no compiling)."""
    global _GENERATING
    if _GENERATING is None:
        _GENERATING = [p for p, r in qp_codegen_support(compile=False).items() if r["generates"]]
    return list(_GENERATING)


# ----------------------------------------------------------------------------------- export
def _fun(buf: Any) -> ca.Function:
    """The interpreted CasADi Function behind a (possibly compiled) buffered call."""
    return buf.interpreted if isinstance(buf, _CompiledBuffered) else buf.f


def _finite(*vs: ca.MX) -> ca.MX:
    """1 when every entry of every ``v`` is finite (0·NaN and 0·inf are NaN, and NaN == 0 is false)."""
    return ca.sum1(ca.vertcat(*[ca.vec(v) for v in vs]) * 0) == 0


def _clip(W: ca.MX, lo: np.ndarray, hi: np.ndarray) -> ca.MX:
    L = W.size2()
    return ca.fmin(ca.fmax(W, ca.repmat(ca.DM(lo), 1, L)), ca.repmat(ca.DM(hi), 1, L))


def _box_residual(H, g, w, lo, hi) -> ca.MX:
    r = w - ca.fmin(ca.fmax(w - (ca.mtimes(H, w) + g), lo), hi)
    return ca.norm_inf(r) / (1 + ca.norm_inf(g))


def _check_steppable(ctrl: Any) -> None:
    from .lqr import LQR
    from .mpc import LinearMPC, NonlinearMPC

    if getattr(ctrl, "estimator", None) is not None:  # (its sample runs the estimator in Python)
        raise NotImplementedError("no one-Function step for an offset-free MPC yet (its sample "
                                  "updates the disturbance estimate first); compile=True compiles "
                                  "its per-sample Functions, the estimator runs in numpy")
    if isinstance(ctrl, (LQR, LinearMPC)):
        return
    if isinstance(ctrl, NonlinearMPC):
        if ctrl.mode != "rti" or ctrl.shooting != "single" or ctrl.sqp_iterations != 1:
            raise NotImplementedError("a one-Function step exists for NonlinearMPC(mode='rti', "
                                      "shooting='single', sqp_iterations=1) only")
        return
    raise NotImplementedError(f"no one-Function step for {type(ctrl).__name__}")


def _mpc_step_graph(ctrl: Any, x: ca.MX, Wl: ca.MX) -> tuple[ca.MX, ca.MX, ca.MX, ca.MX]:
    """The sample of an MPC from state x and linearisation / warm-start plan Wl (m, L), in v = u − u0.

    Returns (W, ok, kkt_residual, S): the new plan (m, L) and its predicted states (n_s, L+1) in
    the OCP's coordinates when ok, else Wl projected onto the bounds (the Python controller's
    fallback) and S undefined.
    """
    from .mpc import LinearMPC

    ocp = ctrl.ocp
    m, L = ctrl.n_input, ocp.horizon
    lo, hi = ocp.input_bounds
    Wfb = _clip(Wl, lo, hi)
    if isinstance(ctrl, LinearMPC):
        z0 = _fun(ctrl._lift)(x)
        qp = ctrl.qp
        if not ctrl.time_varying:
            W, g, r = _fun(qp._call)(z0, Wl)
            ok = ca.logic_and(r <= qp.kkt_tol, _finite(W, g))
            Wc = _clip(W, lo, hi)
            N = ocp.n_state
            S = ca.reshape(ca.DM(qp._c0) + ca.mtimes(ca.DM(qp._Phi), z0) + ca.mtimes(ca.DM(qp._Gam), ca.vec(Wc)),
                           N, L + 1)
        else:
            if ctrl.schedule == "frozen" or L == 1:
                sched = ca.repmat(z0, 1, L)
            else:
                sched = ca.horzcat(z0, _fun(ctrl._rollout)(z0, Wl[:, :L - 1]))
            W, S, _, r = _fun(qp._call)(z0, sched, Wl)
            ok = ca.logic_and(r <= qp.kkt_tol, _finite(W, S))
            Wc = _clip(W, lo, hi)
        return ca.if_else(ok, Wc, Wfb), ok, r, S
    tr = ctrl.transcription
    n_s = ocp.n_state
    s0 = _fun(ctrl._lift)(x) if ctrl.prediction == "lifted" else x
    S, W, H, g, dW, _, J_lin = _fun(tr._call)(s0, Wl)
    wl = ca.vec(Wl)
    r = _box_residual(H, g, dW, ca.DM(tr.lbx) - wl, ca.DM(tr.ubx) - wl)
    ok = ca.logic_and(r <= tr.kkt_tol, _finite(S, W, dW, g))
    if not ctrl.line_search:
        return ca.if_else(ok, _clip(W, lo, hi), Wfb), ok, r, S
    search = _line_search_function(tr, ctrl.ocp, n_s, m, L)
    res = search(s0, Wl, dW, J_lin, ca.fmin(ca.dot(g, dW), 0))
    n_w, n_S = L * m, n_s * (L + 1)
    ok = ca.logic_and(ok, res[n_w + n_S] == 1)
    return (ca.if_else(ok, ca.reshape(res[:n_w], m, L), Wfb), ok, r,
            ca.reshape(res[n_w:n_w + n_S], n_s, L + 1))


def _line_search_function(tr: Any, ocp: Any, n_s: int, m: int, L: int, k: int = 0) -> ca.Function:
    """RealTimeIteration.step's Armijo backtracking as nested CasADi switches.

    ``search(s0, W_lin, dW, J_lin, slope) -> [vec(W); vec(S); found]`` tries α = 2^-k, 2^-k-1,
    ... ≥ 1/64 (the step's ``min_step``; ``armijo`` = 1e-4): W = clip(W_lin + α dW), S its
    rollout and J its exact objective, accepted when J is finite and
    J ≤ J_lin + armijo α slope + 1e-9 (1 + |J_lin|). Each smaller α is a branch of a switch,
    evaluated only when the larger one was refused (each branch is a Function of the search's
    own inputs, so nothing before the search is evaluated again).
    """
    armijo, min_step = 1e-4, 1.0 / 64   # RealTimeIteration.step's defaults
    lo, hi = ocp.input_bounds
    s0 = ca.MX.sym("s0", n_s)
    Wl = ca.MX.sym("W_lin", m, L)
    dW = ca.MX.sym("dW", L * m)
    J_lin = ca.MX.sym("J_lin")
    slope = ca.MX.sym("slope")
    ins = [s0, Wl, dW, J_lin, slope]
    alpha = 0.5 ** k
    if alpha < min_step:
        return ca.Function(f"line_search_{k}", ins, [ca.vertcat(ca.vec(Wl), ca.DM.zeros(n_s * (L + 1)), 0)])
    Wt = _clip(Wl + alpha * ca.reshape(dW, m, L), lo, hi)
    St, Jt = _fun(tr._objective)(s0, Wt)
    accept = ca.logic_and(Jt - Jt == 0,
                          Jt <= J_lin + armijo * alpha * slope + 1e-9 * (1 + ca.fabs(J_lin)))
    Wts, Sts = ca.MX.sym("W_trial", m, L), ca.MX.sym("S_trial", n_s, L + 1)
    take = ca.Function(f"line_search_take_{k}", ins + [Wts, Sts],
                       [ca.vertcat(ca.vec(Wts), ca.vec(Sts), 1)])
    nxt = _line_search_function(tr, ocp, n_s, m, L, k + 1)
    smaller = ca.Function(f"line_search_next_{k}", ins + [Wts, Sts], [nxt(*ins)])
    switch = ca.Function.if_else(f"line_search_switch_{k}", take, smaller)
    return ca.Function(f"line_search_{k}", ins, [switch(accept, *ins, Wt, St)])


def step_function(ctrl: Any, name: str = "koopctl_step") -> ca.Function:
    """One control step of ``ctrl`` as a single CasADi Function (what :func:`export_controller` generates).

    - :class:`~koopctl.LQR`: ``name(x) -> u``, u = clip(u0 − K z(x)).
    - :class:`~koopctl.LinearMPC` and :class:`~koopctl.NonlinearMPC` (``mode="rti"``, single
      shooting, one SQP step per sample): ``name(x, U_prev, shift) -> (u, U, ok, kkt_residual)``.
      ``U_prev`` (m, L) is the previous plan in input units (columns = time; in C the array
      ``U[k*m + j]``); with ``shift`` = 1 it is moved one sample forward (drop the first input,
      repeat the last) and used as the warm start / linearisation plan, exactly as the Python
      controller does with its own plan; with ``shift`` = 0 it is used as it is (calling
      again at the same state with the returned plan then iterates: SQP steps, or the
      bilinear schedule's fixed point). ``U`` is the new plan, ``ok`` 1 when the QP answer
      passed the box-QP certificate (and, for the RTI, the line search found a step); when
      ``ok`` is 0, u and U are the (shifted) previous plan projected onto the bounds, the
      Python controller's fallback. A plan of u0 everywhere is the Python controller's state
      after :meth:`reset` for a linear model's LinearMPC.

    Raises
    ------
    NotImplementedError
        A controller or mode without an exported step (OracleMPC, ``mode="converged"``,
        multiple shooting, ``sqp_iterations`` > 1).
    """
    from .lqr import LQR

    _check_steppable(ctrl)
    n, m = ctrl.n_state, ctrl.n_input
    lo_u, hi_u = ctrl.bounds_
    x = ca.MX.sym("x", n)
    if isinstance(ctrl, LQR):
        z = _fun(ctrl._lift)(x)
        u = ca.fmin(ca.fmax(ca.DM(ctrl._u0) - ca.mtimes(ca.DM(ctrl.K_), z), ca.DM(lo_u)), ca.DM(hi_u))
        return ca.Function(name, [x], [u], ["x"], ["u"])
    L = ctrl.ocp.horizon
    u0 = ca.repmat(ca.DM(ctrl._u0), 1, L)
    Up = ca.MX.sym("U_prev", m, L)
    shift = ca.MX.sym("shift")
    Wp = Up - u0
    Wsh = ca.horzcat(Wp[:, 1:], Wp[:, L - 1]) if L > 1 else Wp
    Wn, ok, r, _ = _mpc_step_graph(ctrl, x, ca.if_else(shift, Wsh, Wp))
    U = Wn + u0
    return ca.Function(name, [x, Up, shift], [U[:, 0], U, ok, r],
                       ["x", "U_prev", "shift"], ["u", "U", "ok", "kkt_residual"])


def _sample_function(ctrl: Any) -> ca.Function:
    """The steady-state sample in the controller's own coordinates, for the compiled fast path.

    ``sample(x, W_prev) -> (W, ok, kkt_residual, S)``: W_prev (m, L) the stored plan in v, shifted
    inside; W and S the new plan and its predicted states when ok.
    """
    m, L = ctrl.n_input, ctrl.ocp.horizon
    x = ca.MX.sym("x", ctrl.n_state)
    Wp = ca.MX.sym("W_prev", m, L)
    Wsh = ca.horzcat(Wp[:, 1:], Wp[:, L - 1]) if L > 1 else Wp
    W, ok, r, S = _mpc_step_graph(ctrl, x, Wsh)
    return ca.Function("mpc_sample", [x, Wp], [W, ok, r, S], ["x", "W_prev"],
                       ["W", "ok", "kkt_residual", "S"])


class _FusedSample:
    """A compiled MPC's sample as one compiled call, from the second sample after a reset on.

    At the first sample (no plan) the controller's own ``_control`` runs (its initial
    iterations, on the compiled Functions). After that, one call of the compiled
    :func:`_sample_function` does the lift, the shift, the schedule or linearisation, the QP,
    the certificate and the line search; Python only stores the plan. A sample that is not
    certified goes through the controller's ``_fallback`` as before.
    """

    def __init__(self, ctrl: Any, control: Any) -> None:
        self.ctrl = ctrl
        self.control = control
        f = _sample_function(ctrl)
        self.call = _CompiledBuffered(compile_function(f), f)
        self.m, self.L = ctrl.n_input, ctrl.ocp.horizon
        self.n_s = ctrl.ocp.n_state
        self.sqp = type(ctrl).__name__ == "NonlinearMPC"
        self.kkt_tol = (ctrl.transcription if self.sqp else ctrl.qp).kkt_tol

    def __call__(self, x: np.ndarray) -> np.ndarray:
        c = self.ctrl
        if c._plan_W is None:
            return self.control(x)
        W, ok, r, S = self.call(x, c._plan_W)
        c.last_kkt_residual = float(r[0])
        c.last_iterations = 1 if self.sqp else -1
        if ok[0] == 1.0 and self.call._buf.ret() == 0:
            c._plan_W = W.reshape(self.L, self.m).copy()
            c._plan_S = S.reshape(self.L + 1, self.n_s).copy()
            c.last_success = True
            c.last_status = "compiled"
            return c._u0 + c._plan_W[0]
        return c._fallback(f"compiled sample rejected (box-QP residual {float(r[0]):.1e}, "
                           f"kkt_tol {self.kkt_tol:.0e}, or no descent)", c._shifted())


_MAIN_C = r"""/* Runs {name}: one control step of a koopctl {cls}, generated by koopctl {version}.
 *
 *   {name}_demo < states.txt            closed loop over the states given, the plan fed back
 *   {name}_demo --plan < lines.txt      each line: the state, then the previous plan (plan mode)
 *   {name}_demo --time < states.txt     also report the CPU time per call (stderr)
 *
 * Prints one line per state: u, then (MPC) the flag ok, the box-QP residual and the new plan
 * (residual -1 when the generated QP solver returned a failure flag and the shifted plan was used).
 */
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>
#include "{name}.h"

#define MAX_TIMED 100000
static double call_us[MAX_TIMED];

static int cmp_double(const void* a, const void* b) {{
  double d = *(const double*)a - *(const double*)b;
  return (d > 0) - (d < 0);
}}

#define N_STATE {n}
#define N_INPUT {m}
#define HORIZON {L}      /* 0: no plan (LQR) */

static const casadi_real U0[N_INPUT > 0 ? N_INPUT : 1] = {{{u0}}};

int main(int argc, char** argv) {{
  int plan_mode = 0, timed = 0, n_timed = 0;
  for (int a = 1; a < argc; ++a) {{
    if (strcmp(argv[a], "--plan") == 0) plan_mode = 1;
    if (strcmp(argv[a], "--time") == 0) timed = 1;
  }}
  casadi_int sz_arg, sz_res, sz_iw, sz_w;
  {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  const casadi_real* arg[sz_arg];
  casadi_real* res[sz_res];
  casadi_int iw[sz_iw > 0 ? sz_iw : 1];
  casadi_real w[sz_w > 0 ? sz_w : 1];
  casadi_real x[N_STATE], u[N_INPUT];
#if HORIZON > 0
  casadi_real plan[HORIZON * N_INPUT], plan_new[HORIZON * N_INPUT], ok, resid, shift = 1.0;
  for (int k = 0; k < HORIZON; ++k)
    for (int j = 0; j < N_INPUT; ++j) plan[k * N_INPUT + j] = U0[j];   /* the state after reset */
#endif
  {name}_incref();
  int mem = {name}_checkout();
  for (;;) {{
    for (int i = 0; i < N_STATE; ++i)
      if (scanf("%lf", &x[i]) != 1) goto done;
#if HORIZON > 0
    if (plan_mode)
      for (int i = 0; i < HORIZON * N_INPUT; ++i)
        if (scanf("%lf", &plan[i]) != 1) goto done;
    arg[0] = x; arg[1] = plan; arg[2] = &shift;
    res[0] = u; res[1] = plan_new; res[2] = &ok; res[3] = &resid;
#else
    arg[0] = x; res[0] = u;
#endif
    clock_t t0 = clock();
    int flag = {name}(arg, res, iw, w, mem);
    if (timed && n_timed < MAX_TIMED) call_us[n_timed++] = 1e6 * (double)(clock() - t0) / CLOCKS_PER_SEC;
    if (flag) {{
#if HORIZON > 0
      /* the generated QP solver reported a failure (outputs not written): apply the previous
         plan shifted by one sample, as the Python controller's fallback does */
      for (int k = 0; k < HORIZON; ++k)
        for (int j = 0; j < N_INPUT; ++j)
          plan_new[k * N_INPUT + j] = plan[(k + 1 < HORIZON ? k + 1 : k) * N_INPUT + j];
      for (int j = 0; j < N_INPUT; ++j) u[j] = plan_new[j];
      ok = 0.0;
      resid = -1.0;
#else
      fprintf(stderr, "{name} failed\n");
      return 1;
#endif
    }}
    for (int j = 0; j < N_INPUT; ++j) printf("%.17g ", u[j]);
#if HORIZON > 0
    printf("%d %.17g", (int)ok, resid);
    for (int i = 0; i < HORIZON * N_INPUT; ++i) printf(" %.17g", plan_new[i]);
    memcpy(plan, plan_new, sizeof plan);
#endif
    printf("\n");
  }}
done:
  if (timed && n_timed > 0) {{
    qsort(call_us, n_timed, sizeof(double), cmp_double);
    fprintf(stderr, "calls %d median_us %.1f max_us %.1f\n", n_timed, call_us[n_timed / 2],
            call_us[n_timed - 1]);
  }}
  {name}_release(mem);
  {name}_decref();
  return 0;
}}
"""

_README = """# {name}: one control step of a koopctl {cls}

Generated by koopctl {version} (CasADi {casadi}) from `{repr}`.

| file | what |
|---|---|
| `{name}.c`, `{name}.h` | the step, as generated by `casadi.CodeGenerator` (no dependency but the C standard library{deps}) |
| `main.c` | an example program: reads states from stdin, prints inputs |
| `Makefile` | `make` builds `{name}_demo` with `cc` |
| `build_args.txt` | the compiler arguments the step needs, one a line (for build scripts) |
{extra_files}
Build: `{build}`

## The function

`int {name}(const casadi_real** arg, casadi_real** res, casadi_int* iw, casadi_real* w, int mem)`,
CasADi's calling convention: `{name}_work` gives the sizes of `arg`, `res`, `iw`, `w`;
`{name}_checkout` / `{name}_release` a memory slot (`{name}_incref` / `{name}_decref` around them);
the return value is 0 on success; nonzero means the generated QP solver failed and the outputs
were not written (`main.c` then applies the previous plan shifted by one sample, as the Python
controller does). `casadi_real` is `double`. Matrices are dense, column-major.

Inputs:

{inputs}

Outputs:

{outputs}

Units: the state x and the input u are the model's own (those of the data it was fitted on; for
the Pendulum-v1 preset x = [cos θ, sin θ, θ̇] with θ̇ in rad/s and u the torque in N·m). Bounds:
u ∈ [{lo}, {hi}].

{notes}
"""


def _io_table(f: ca.Function, descr: dict[str, str], sizes_in: bool) -> str:
    rows = []
    n_io = f.n_in() if sizes_in else f.n_out()
    for i in range(n_io):
        nm = f.name_in(i) if sizes_in else f.name_out(i)
        sz = f.size_in(i) if sizes_in else f.size_out(i)
        idx = "arg" if sizes_in else "res"
        rows.append(f"- `{idx}[{i}]` `{nm}` ({sz[0]} × {sz[1]}): {descr.get(nm, '')}")
    return "\n".join(rows)


def export_controller(ctrl: Any, folder: Any, name: str = "koopctl_step") -> Path:
    """Write one control step of ``ctrl`` as C: source, header, ``main.c``, ``Makefile``, README.

    The step is :func:`step_function` generated as one C Function. For a DAQP QP the DAQP
    headers and static library shipped with CasADi are copied next to it, so the folder builds
    with ``cc`` alone; qrqp needs nothing (CasADi generates its source).

    Returns
    -------
    Path
        The folder.
    """
    import koopctl

    from .lqr import LQR

    if not name.isidentifier():
        raise ValueError(f"name must be a C identifier, got {name!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    f = step_function(ctrl, name)
    src, _ = generate_source(f, name, header=True, folder=folder)
    if _NOT_SUPPORTED in src:
        bad = src.split(_NOT_SUPPORTED, 1)[1].split("\n", 1)[0].strip()
        for ext in (".c", ".h"):
            (folder / f"{name}{ext}").unlink(missing_ok=True)
        raise ValueError(f"CasADi cannot generate code for {bad}; build the controller with "
                         f"solver='daqp' or 'qrqp' to export it")
    n, m = ctrl.n_state, ctrl.n_input
    L = 0 if isinstance(ctrl, LQR) else ctrl.ocp.horizon
    u0 = ctrl._u0
    (folder / "main.c").write_text(_MAIN_C.format(
        name=name, cls=type(ctrl).__name__, version=koopctl.__version__, n=n, m=m, L=L,
        u0=", ".join(repr(float(v)) for v in u0)))
    libs, extra_files, deps = [], "", ""
    if "daqp/api.h" in src:
        dst = folder / "daqp"
        dst.mkdir(exist_ok=True)
        for h in (_CASADI_DIR / "include" / "daqp").glob("*.h"):
            shutil.copy2(h, dst / h.name)
        shutil.copy2(_CASADI_DIR / "libdaqpstat.a", folder / "libdaqpstat.a")
        libs = ["-I.", "libdaqpstat.a"]
        deps = " and DAQP, the QP solver, whose headers and static library are copied here"
        extra_files = "| `daqp/`, `libdaqpstat.a` | DAQP's headers and static library (MIT licence), copied from the CasADi wheel |\n"
    else:
        for hdr, (inc, lib) in _PLUGIN_LIBS.items():
            if hdr in src:
                libs += [f"-I{_CASADI_DIR / 'include'}"]
                if inc:
                    libs.append(f"-I{_CASADI_DIR / 'include' / inc}")
                libs += [f"-L{_CASADI_DIR}", f"-Wl,-rpath,{_CASADI_DIR}", f"-l{lib}"]
                deps = f" and the {lib} library shipped with CasADi (linked from its install folder)"
    build = " ".join(["cc", "-O2", "-o", f"{name}_demo", "main.c", f"{name}.c", *libs, "-lm"])
    make_cmd = " ".join(["$(CC)", "$(CFLAGS)", "-o", f"{name}_demo", "main.c", f"{name}.c", *libs, "-lm"])
    (folder / "Makefile").write_text(f"CC ?= cc\nCFLAGS ?= -O2\n\n{name}_demo: main.c {name}.c {name}.h\n"
                                     f"\t{make_cmd}\n")
    (folder / "build_args.txt").write_text("\n".join(libs + ["-lm"]) + "\n")  # for scripts
    lo, hi = ctrl.bounds_
    descr_in = {"x": "the measured state (n,)",
                "U_prev": "the previous plan, inputs u over the horizon, column k = stage k "
                          "(in C: `U_prev[k*m + j]`); u0 everywhere after a reset",
                "shift": "1: shift `U_prev` one sample forward first (every sample); 0: use it as it is"}
    descr_out = {"u": "the input to apply, inside the bounds",
                 "U": "the new plan (feed it back as `U_prev` next sample)",
                 "ok": "1 if the QP answer was certified (box-QP residual ≤ kkt_tol) and, for the RTI, "
                       "the line search accepted a step; 0: u and U are the shifted previous plan",
                 "kkt_residual": "the box-QP optimality residual of the QP answer"}
    if L:
        notes = ("The plan is state carried between samples: keep `U` and pass it back as `U_prev` "
                 "with `shift` = 1. The Python controller's first sample after `reset()` is not "
                 "part of the step: LinearMPC on a linear model starts from u0 everywhere (the "
                 "same as Python); on a bilinear model Python iterates the schedule up to "
                 "`initial_iterations` times, and NonlinearMPC iterates up to `initial_iterations` "
                 "SQP steps from `n_starts` plans. In C, iterate at the first state by calling "
                 "the step with `shift` = 0 and the returned plan, or start from a plan computed "
                 "in Python (`ctrl.plan_[1]`).")
    else:
        notes = "LQR: the lift, the gain and the saturation; no state between samples."
    (folder / "README.md").write_text(_README.format(
        name=name, cls=type(ctrl).__name__, version=koopctl.__version__, casadi=ca.__version__,
        repr=repr(ctrl), deps=deps, extra_files=extra_files, build=build,
        inputs=_io_table(f, descr_in, True), outputs=_io_table(f, descr_out, False),
        lo=", ".join(f"{v:g}" for v in lo), hi=", ".join(f"{v:g}" for v in hi), notes=notes))
    return folder
