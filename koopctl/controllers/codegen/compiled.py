"""compile=True: compile the Functions a controller publishes and hand their twins back.

Works through the public protocol of :mod:`koopctl.controllers.protocol` only
(``sample_functions()``, ``use_compiled()``, ``interpreted_parts()``); imports no controller
class. A compiled QP does not report the plugin's status: its return flag and the box-QP
certificate computed inside every transcription decide success.
"""
from __future__ import annotations

import warnings
from typing import Any

import casadi as ca

from ..ocp.qp import _Buffered
from .build import compile_function, find_compiler
from .plugins import generating_plugins, plugin_generates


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
