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

Files: :mod:`~koopctl.controllers.codegen.build` (C source, compiler, cache,
:func:`compile_function`), :mod:`~koopctl.controllers.codegen.plugins` (which QP plugins
generate), :mod:`~koopctl.controllers.codegen.compiled` (:func:`compile_controller`) and
:mod:`~koopctl.controllers.codegen.export` (:func:`export_controller`); every name is
importable from ``koopctl.controllers.codegen`` as before.
"""
from __future__ import annotations

from .build import (
    _CACHE_FORMAT,
    _CASADI_DIR,
    _MTIMES_NEW,
    _MTIMES_OLD,
    _NOT_SUPPORTED,
    _PLUGIN_LIBS,
    DEFAULT_FLAGS,
    CompilerNotFound,
    _flags,
    _link_args,
    _machine,
    cache_dir,
    compile_function,
    find_compiler,
    generate_source,
)
from .plugins import generating_plugins, plugin_generates, qp_codegen_support
from .compiled import _CompiledBuffered, compile_controller
from .export import _MAIN_C, _README, _c_values, _io_table, _main_c, export_controller, step_function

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
