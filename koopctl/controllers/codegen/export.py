"""Export: one control step of a controller (``step_spec()``, named ports) as a C folder.

:func:`export_controller` writes the generated source and header, a ``main.c`` written from
the ports alone, a ``Makefile``, ``build_args.txt`` and a README of the arguments.
"""
from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from ..._version import __version__
from .build import _CASADI_DIR, _NOT_SUPPORTED, _PLUGIN_LIBS, generate_source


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
