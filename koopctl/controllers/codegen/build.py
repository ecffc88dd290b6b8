"""Build and cache: C source of a CasADi Function, the system compiler, and the library cache.

:func:`compile_function` turns one Function into its compiled twin: ``casadi.CodeGenerator``
writes C (:func:`generate_source`, with CasADi's dense product kernel in a vectorising loop
order), the system C compiler (:func:`find_compiler`) builds a shared library, and
``casadi.external`` loads it back. Libraries are cached in :func:`cache_dir`, named by a SHA-256
of the generated source (which holds every model array and setting as literals), the compiler,
its flags, the CasADi version and the CPU, so a second build of the same Function only generates
and hashes and a changed model or setting never reuses a stale library.
"""
from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Optional, Sequence

import casadi as ca

from ..._validation import KoopctlError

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
# loop vectorises (the speed-up is measured by studies/compiled_controllers.py). Four columns of
# z at a time share each load of a column of x (the condensing's Γ_{k+1} = A_k Γ_k products at
# long horizons; studies/nmpc_horizon_speed.py); each z[j] still sums the same products in the
# same order.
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
    /* koopctl: axpy loop order (same products, same order per z[j]; vectorises), four
       columns of z per pass over x */
    for (i=0; i+4<=ncol_y; i+=4) {
      casadi_real *z0 = z + i*nrow_x, *z1 = z0 + nrow_x, *z2 = z1 + nrow_x, *z3 = z2 + nrow_x;
      const casadi_real *y0 = y + i*ncol_x, *y1 = y0 + ncol_x, *y2 = y1 + ncol_x,
                        *y3 = y2 + ncol_x;
      for (k=0; k<ncol_x; ++k) {
        const casadi_real* xk = x + k*nrow_x;
        casadi_real a0 = y0[k], a1 = y1[k], a2 = y2[k], a3 = y3[k];
        for (j=0; j<nrow_x; ++j) {
          casadi_real xv = xk[j];
          z0[j] += xv * a0; z1[j] += xv * a1; z2[j] += xv * a2; z3[j] += xv * a3;
        }
      }
    }
    for (; i<ncol_y; ++i) {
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
