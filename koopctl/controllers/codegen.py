"""Compiled controllers: C code generation of the per-step CasADi Functions, and a step exported as C.

Works on any controller through the public protocol of :mod:`koopctl.controllers.protocol`; this
module imports no controller class and reads no controller internals. A controller publishes
the CasADi Functions one sample calls (``sample_functions()``: the lift, the condensed or
scheduled QP, the real-time iteration's linearisation, condensing and QP, the line search's
objective, ...) and takes their compiled twins back (``use_compiled``). :func:`compile_function`
turns one Function into its compiled twin: ``casadi.CodeGenerator`` writes C, the system C
compiler (``$KOOPCTL_CC``, ``$CC``, else ``cc``, ``gcc`` or ``clang`` on PATH) builds a shared
library, and ``casadi.external`` loads it back. Libraries are cached in ``$KOOPCTL_CACHE`` (default
``~/.cache/koopctl``), named by a SHA-256 of the generated source (which holds every model array
and setting as literals), the compiler and its flags, so a second build of the same controller
only generates and hashes and a changed model or setting never reuses a stale library.
:func:`compile_controller` compiles what a controller publishes (``compile=True`` on
:class:`~koopctl.LQR`, :class:`~koopctl.LinearMPC`, :class:`~koopctl.NonlinearMPC`). Without a
compiler it warns and the controller runs as before, ``compiled_`` False.

QP plugins: ``qrqp`` (CasADi's own, self-contained C) and ``daqp`` (the default; the generated code
calls DAQP's C library, which the CasADi wheel ships with its headers) generate code here; so do
``osqp`` and ``highs`` in CasADi 3.8 (they link the wheel's libosqp / libhighs);
:func:`qp_codegen_support` measures it for every plugin of this build. A plugin that does not
generate (qpOASES, PIQP, ProxQP, ipqp, SuperSCS) leaves the parts that call it interpreted; the
lift and the rollouts around it are still compiled.

A compiled QP does not report the plugin's status; its return flag and the box-QP certificate
(:func:`~koopctl.controllers.box_qp_residual`, computed inside every transcription) decide
success, so an answer that is not optimal to ``kkt_tol`` is still rejected.

:func:`export_controller` (``ctrl.export(folder)``) writes a controller's one-Function step
(``step_spec()``: named ports) as generated C with a header, a ``main.c`` written from the ports
that runs it on lines read from stdin, a ``Makefile`` and a README of the arguments.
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
from .._version import __version__
from .ocp.qp import QP_SOLVER_OPTIONS, _Buffered, _merge, available_qp_solvers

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
# loop vectorises (the speed-up is measured by studies/compiled_controllers.py).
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
    """Compile the Functions a controller publishes; sets ``compiled_`` and ``compiled_parts_``.

    Works on any controller that follows :mod:`koopctl.controllers.protocol`: every
    :class:`~koopctl.controllers.protocol.SamplePart` of ``ctrl.sample_functions()`` is compiled
    (:func:`compile_function`) and handed back through ``ctrl.use_compiled``, by label.
    ``compiled_`` is True when the whole per-step work is compiled (no part left interpreted);
    ``compiled_parts_`` names what was, in the controller's order. A controller that publishes a
    ``"fused sample"`` (LinearMPC; NonlinearMPC in RTI mode, single shooting, one SQP step)
    calls it from the second sample after a reset on, one compiled call per sample (lift, shift,
    linearisation or schedule, QP, certificate and line search), which saves the Python
    overhead of the separate calls. Without a compiler, for a part calling a QP plugin that
    cannot be generated, or for parts the controller declares interpreted
    (``ctrl.interpreted_parts()``), a warning says so and the rest runs interpreted.

    Raises
    ------
    TypeError
        The controller publishes nothing to compile.
    """
    ctrl.compiled_ = False
    ctrl.compiled_parts_ = ()
    who = type(ctrl).__name__
    if find_compiler() is None:
        warnings.warn(f"{who}(compile=True): no C compiler found (cc, gcc, clang, "
                      "$KOOPCTL_CC or $CC); running interpreted", RuntimeWarning, stacklevel=3)
        return False
    parts = ctrl.sample_functions()
    interpreted = list(ctrl.interpreted_parts())
    if not parts and not interpreted:
        raise TypeError(f"compile=True is not supported for {who}: it publishes no sample functions")
    whole = not interpreted
    calls: dict[str, Any] = {}
    refused: dict[str, list[str]] = {}
    for label, part in parts.items():
        if part.qp_plugin is not None and not plugin_generates(part.qp_plugin):
            refused.setdefault(part.qp_plugin, []).append(label)
            continue
        calls[label] = _CompiledBuffered(compile_function(part.function), part.function)
    ctrl.use_compiled(calls)
    for msg in interpreted:
        warnings.warn(msg, RuntimeWarning, stacklevel=3)
    for plugin, labels in refused.items():
        whole = False
        warnings.warn(f"{who}(compile=True): CasADi cannot generate code for the QP plugin "
                      f"{plugin!r} ({', '.join(generating_plugins())} can); {', '.join(labels)} "
                      f"{'stays' if len(labels) == 1 else 'stay'} interpreted", RuntimeWarning,
                      stacklevel=3)
    ctrl.compiled_ = whole
    ctrl.compiled_parts_ = tuple(calls)
    return whole


_GENERATING: Optional[list[str]] = None


def generating_plugins() -> list[str]:
    """QP plugins of this build whose dense box QP CasADi generates code for (no compiling)."""
    global _GENERATING
    if _GENERATING is None:
        _GENERATING = [p for p, r in qp_codegen_support(compile=False).items() if r["generates"]]
    return list(_GENERATING)


# ----------------------------------------------------------------------------------- export
def step_function(ctrl: Any, name: str = "koopctl_step") -> ca.Function:
    """One control step of ``ctrl`` as a single CasADi Function (what :func:`export_controller` generates).

    ``ctrl.step_spec(name).function`` (see :mod:`koopctl.controllers.protocol`):

    - :class:`~koopctl.LQR`: ``name(x) -> u``, u = clip(u0 − K z(x)).
    - :class:`~koopctl.LinearMPC` and :class:`~koopctl.NonlinearMPC` (``mode="rti"``, single
      shooting, one SQP step per sample): ``name(x, U_prev, shift) -> (u, U, ok, kkt_residual)``
      (see :meth:`~koopctl.LinearMPC.step_spec`).

    Raises
    ------
    NotImplementedError
        A controller or mode without an exported step (OracleMPC, ``mode="converged"``,
        multiple shooting, ``sqp_iterations`` > 1).
    """
    return ctrl.step_spec(name).function


def _c_values(v: Any, size: int) -> str:
    """A C initialiser list of ``size`` doubles (column-major) from a port's value (zeros if None)."""
    a = np.zeros(size) if v is None else np.asarray(v, dtype=float).ravel(order="F")
    if a.size != size:
        raise ValueError(f"a port's value has {a.size} entries, its Function input {size}")
    return ", ".join(repr(float(x)) for x in a)


def _main_c(spec: Any, name: str, cls: str, version: str) -> str:
    """``main.c`` for a step, written from its ports alone (see :mod:`koopctl.controllers.protocol`).

    Each line of stdin holds the ``"measured"`` inputs in order (with ``--plan`` then the
    ``"carried"`` ones); ``"constant"`` inputs keep their value, carried ones start at theirs
    and are fed back from their paired output. One line is printed per sample: the outputs that
    are not carried, in order, then the carried ones. When the generated code returns a
    failure flag (outputs not written) each carried output is its input shifted one column
    (time) forward, each ``"input"`` output the first column of the first carried output,
    ``"flag"`` outputs 0 and ``"residual"`` outputs −1 (the Python controllers' fallback).
    """
    f = spec.function
    ins, outs = list(spec.inputs), list(spec.outputs)
    idx_out = {p.name: j for j, p in enumerate(outs)}
    decl, read_measured, read_carried, bind, feed, fail, prints = [], [], [], [], [], [], []
    for i, p in enumerate(ins):
        size = f.nnz_in(i)
        init = _c_values(p.value, size) if p.kind != "measured" else "0"
        decl.append(f"static casadi_real in_{p.name}[{size}] = {{{init}}};  /* {p.kind} */")
        loop = (f"    for (int i = 0; i < {size}; ++i)\n"
                f"      if (scanf(\"%lf\", &in_{p.name}[i]) != 1) goto done;")
        if p.kind == "measured":
            read_measured.append(loop)
        elif p.kind == "carried":
            read_carried.append(loop)
        bind.append(f"    arg[{i}] = in_{p.name};")
    carried = [p for p in ins if p.kind == "carried"]
    for j, p in enumerate(outs):
        decl.append(f"static casadi_real out_{p.name}[{f.nnz_out(j)}];  /* {p.kind} */")
        bind.append(f"    res[{j}] = out_{p.name};")
    for p in carried:
        i = [q.name for q in ins].index(p.name)
        rows, cols = f.size_in(i)
        feed.append(f"    memcpy(in_{p.name}, out_{p.pair}, sizeof in_{p.name});")
        fail.append(f"      for (int k = 0; k < {cols}; ++k)\n"
                    f"        for (int j = 0; j < {rows}; ++j)\n"
                    f"          out_{p.pair}[k * {rows} + j] = in_{p.name}[(k + 1 < {cols} ? k + 1 : k) * {rows} + j];")
    if carried:
        first = carried[0].pair
        for j, p in enumerate(outs):
            if p.kind == "input":
                fail.append(f"      for (int j = 0; j < {f.nnz_out(j)}; ++j) out_{p.name}[j] = out_{first}[j];")
            elif p.kind == "flag":
                fail.append(f"      out_{p.name}[0] = 0.0;")
            elif p.kind == "residual":
                fail.append(f"      out_{p.name}[0] = -1.0;")
        on_fail = ("      /* the generated QP solver reported a failure (outputs not written): apply "
                   "the\n         carried values shifted by one sample, as the Python controller's "
                   "fallback does */\n" + "\n".join(fail))
    else:
        on_fail = f"      fprintf(stderr, \"{name} failed\\n\");\n      return 1;"
    printed = [p for p in outs if p.kind != "carried"] + [p for p in outs if p.kind == "carried"]
    for p in printed:
        prints.append(f"    for (int i = 0; i < {f.nnz_out(idx_out[p.name])}; ++i) "
                      f"printf(\"%s%.17g\", sep, out_{p.name}[i]), sep = \" \";")
    measured = ", ".join(p.name for p in ins if p.kind == "measured")
    return _MAIN_C.format(
        name=name, cls=cls, version=version, measured=measured or "nothing",
        carried=", ".join(p.name for p in carried) or "none",
        printed=", ".join(p.name for p in printed), decl="\n".join(decl),
        read_measured="\n".join(read_measured), read_carried="\n".join(read_carried) or "    ;",
        bind="\n".join(bind), on_fail=on_fail, prints="\n".join(prints),
        feed="\n".join(feed) or "    ;")


_MAIN_C = r"""/* Runs {name}: one control step of a koopctl {cls}, generated by koopctl {version}.
 *
 *   {name}_demo < lines.txt           closed loop: each line the measured inputs ({measured}),
 *                                     the carried values ({carried}) fed back
 *   {name}_demo --plan < lines.txt    each line: the measured inputs, then the carried values
 *   {name}_demo --time < lines.txt    also report the CPU time per call (stderr)
 *
 * Prints one line per sample: {printed}
 * (on a failure flag of the generated QP solver: the carried values shifted by one sample,
 * flag 0 and residual -1).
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

{decl}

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
  {name}_incref();
  int mem = {name}_checkout();
  for (;;) {{
{read_measured}
    if (plan_mode) {{
{read_carried}
    }}
{bind}
    clock_t t0 = clock();
    int flag = {name}(arg, res, iw, w, mem);
    if (timed && n_timed < MAX_TIMED) call_us[n_timed++] = 1e6 * (double)(clock() - t0) / CLOCKS_PER_SEC;
    if (flag) {{
{on_fail}
    }}
    const char* sep = "";
{prints}
    printf("\n");
{feed}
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

    The step is the controller's ``step_spec(name)`` (see :mod:`koopctl.controllers.protocol`)
    generated as one C Function; ``main.c`` and the README's tables are written from its ports. For a DAQP QP the DAQP
    headers and static library shipped with CasADi are copied next to it, so the folder builds
    with ``cc`` alone; qrqp needs nothing (CasADi generates its source).

    Returns
    -------
    Path
        The folder.
    """
    if not name.isidentifier():
        raise ValueError(f"name must be a C identifier, got {name!r}")
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    spec = ctrl.step_spec(name)
    f = spec.function
    src, _ = generate_source(f, name, header=True, folder=folder)
    if _NOT_SUPPORTED in src:
        bad = src.split(_NOT_SUPPORTED, 1)[1].split("\n", 1)[0].strip()
        for ext in (".c", ".h"):
            (folder / f"{name}{ext}").unlink(missing_ok=True)
        raise ValueError(f"CasADi cannot generate code for {bad}; build the controller with "
                         f"solver='daqp' or 'qrqp' to export it")
    (folder / "main.c").write_text(_main_c(spec, name, type(ctrl).__name__, __version__))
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
    (folder / "README.md").write_text(_README.format(
        name=name, cls=type(ctrl).__name__, version=__version__, casadi=ca.__version__,
        repr=repr(ctrl), deps=deps, extra_files=extra_files, build=build,
        inputs=_io_table(f, {p.name: p.description for p in spec.inputs}, True),
        outputs=_io_table(f, {p.name: p.description for p in spec.outputs}, False),
        lo=", ".join(f"{v:g}" for v in lo), hi=", ".join(f"{v:g}" for v in hi), notes=spec.notes))
    return folder
