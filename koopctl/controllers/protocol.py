"""What a controller publishes so that tools (compilation, export) work on it without reaching inside.

A controller (:class:`~koopctl.controllers.Controller`) that implements these methods gets
``compile=True`` and :meth:`~koopctl.controllers.Controller.export` from
:mod:`koopctl.controllers.codegen`, which imports no controller class, switches on no type and
reads no underscore attribute:

- ``sample_functions() -> dict[str, SamplePart]``: every CasADi Function one sample calls, by
  label, in call order (the labels become ``compiled_parts_``). The label ``"fused sample"``
  holds a whole steady-state sample as one Function, when the controller has one.
- ``use_compiled(calls)``: call these (compiled twins, by the same labels, any subset) instead.
  A call is :class:`Call`-like: ``call(*arrays) -> list of arrays`` and ``stats()``.
- ``interpreted_parts() -> list[str]``: why some per-sample work can never be compiled (an NLP
  solver), as warning texts.
- ``step_spec(name) -> StepSpec``: one control step as one Function with named ports (what
  ``export`` writes as C); raises ``NotImplementedError`` when there is none.
- ``plan_`` and ``set_plan(S, U)``: the plan carried between samples, and its setter.

Transcriptions and :class:`~koopctl.controllers.OptimalControlProblem` publish their own
Functions the same way (``sample_functions`` / ``use_compiled`` keyed by role), so a controller
maps its labels onto the parts it is built from. The contract for helpers adding inputs to a
step (a reference, a disturbance estimate) is: declare them as :class:`StepPort` of kind
``"measured"``; codegen passes every port through by name.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Optional, Protocol

import casadi as ca

__all__ = ["SamplePart", "StepPort", "StepSpec", "Call", "INPUT_KINDS", "OUTPUT_KINDS"]

#: Kinds of a step's input ports: read every sample (the state first), carried between samples
#: (the plan; columns = time), or fixed.
INPUT_KINDS = ("measured", "carried", "constant")
#: Kinds of a step's output ports: the control input, a carried value fed back, the success
#: flag (1 ok), the optimality residual, anything else.
OUTPUT_KINDS = ("input", "carried", "flag", "residual", "other")


class Call(Protocol):
    """A callable CasADi Function: dense numpy vectors in (column-major), dense vectors out."""

    def __call__(self, *args: Any) -> list: ...

    def stats(self) -> dict[str, Any]: ...


@dataclass(frozen=True)
class SamplePart:
    """One CasADi Function a controller calls every sample.

    Attributes
    ----------
    function : casadi.Function
        The interpreted Function (what gets generated and compiled).
    qp_plugin : str or None
        The CasADi QP plugin the Function calls, if any: a plugin that cannot be generated as C
        leaves the part interpreted.
    """

    function: ca.Function
    qp_plugin: Optional[str] = None


@dataclass(frozen=True)
class StepPort:
    """A named input or output of a controller's one-Function step (see :class:`StepSpec`).

    Attributes
    ----------
    name : str
        The Function's input or output name (a C-friendly identifier).
    kind : str
        Inputs: one of :data:`INPUT_KINDS`; outputs: one of :data:`OUTPUT_KINDS`.
    description : str
        One line for the exported README.
    value : ndarray or None
        ``"carried"`` input: its value after a reset; ``"constant"``: its value.
    pair : str or None
        ``"carried"`` input: the output that feeds it back the next sample.
    """

    name: str
    kind: str
    description: str = ""
    value: Any = None
    pair: Optional[str] = None


@dataclass(frozen=True)
class StepSpec:
    """A controller's control step as one CasADi Function with named ports, plus notes.

    Attributes
    ----------
    function : casadi.Function
        Inputs and outputs named and ordered as ``inputs`` and ``outputs``.
    inputs, outputs : tuple of StepPort
    notes : str
        How to use the step (for the exported README).
    """

    function: ca.Function
    inputs: tuple
    outputs: tuple
    notes: str = ""

    def __post_init__(self) -> None:
        f = self.function
        if [p.name for p in self.inputs] != list(f.name_in()):
            raise ValueError(f"step ports {[p.name for p in self.inputs]} do not match the "
                             f"Function's inputs {f.name_in()}")
        if [p.name for p in self.outputs] != list(f.name_out()):
            raise ValueError(f"step ports {[p.name for p in self.outputs]} do not match the "
                             f"Function's outputs {f.name_out()}")
        for p in self.inputs:
            if p.kind not in INPUT_KINDS:
                raise ValueError(f"input port {p.name}: kind must be one of {INPUT_KINDS}, got {p.kind!r}")
            if p.kind == "carried" and p.pair not in f.name_out():
                raise ValueError(f"carried input {p.name}: pair must name an output, got {p.pair!r}")
        for p in self.outputs:
            if p.kind not in OUTPUT_KINDS:
                raise ValueError(f"output port {p.name}: kind must be one of {OUTPUT_KINDS}, got {p.kind!r}")
