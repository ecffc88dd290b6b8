"""A neural-network lift (DKRC) stored as numpy arrays, evaluated in numpy and as CasADi SX.

The network is a list of layer specs, applied in order to one state (a row in numpy, a column
in CasADi). Each spec is a dict with a ``"type"`` and the arrays that type needs::

    [{"type": "standardize", "shift": (n,), "scale": (n,)},    # (x - shift) / scale
     {"type": "linear", "W": (h, n), "b": (h,)},                # W x + b (torch's layout)
     {"type": "tanh"},
     ...
     {"type": "linear", "W": (N_out, h), "b": (N_out,)}]

Both evaluations go through :data:`LAYER_TYPES`, a registry {layer type -> numpy function,
CasADi function, arrays it needs}; a spec of a type that is not registered is rejected with the
list of known types (the way do-mpc's ONNX conversion treats an unknown operator). The CasADi
translation is plain SX arithmetic, not a callback, so CasADi sees and differentiates the whole
graph. This module does not import torch: a trained DKRC model loads, predicts and controls
without it. :meth:`NeuralDictionary.from_torch` reads a ``torch.nn.Sequential`` by duck typing.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Optional, Sequence

import casadi as ca
import numpy as np

from .._validation import ShapeError
from .base import Dictionary

__all__ = ["NeuralDictionary", "LayerType", "LAYER_TYPES", "UnknownLayerError"]


class UnknownLayerError(ValueError):
    """A layer spec names a type that :data:`LAYER_TYPES` does not know."""


@dataclass(frozen=True)
class LayerType:
    """How one kind of layer is evaluated.

    Attributes
    ----------
    arrays : tuple of str
        Names of the arrays a spec of this type carries.
    numpy : callable (spec, X (k, w_in)) -> (k, w_out)
    casadi : callable (spec, x SX (w_in, 1)) -> SX (w_out, 1)
    width : callable (spec, w_in) -> w_out; raises ShapeError when the spec does not fit w_in.
    """

    arrays: tuple[str, ...]
    numpy: Callable[[dict, np.ndarray], np.ndarray]
    casadi: Callable[[dict, ca.SX], ca.SX]
    width: Callable[[dict, int], int]


def _same_width(spec: dict, w: int) -> int:
    return w


def _linear_width(spec: dict, w: int) -> int:
    W, b = spec["W"], spec["b"]
    if W.ndim != 2 or W.shape[1] != w or b.shape != (W.shape[0],):
        raise ShapeError(
            f"linear layer: expected W (out, {w}) and b (out,), found W {W.shape} and b {b.shape}"
        )
    return W.shape[0]


def _standardize_width(spec: dict, w: int) -> int:
    if spec["shift"].shape != (w,) or spec["scale"].shape != (w,):
        raise ShapeError(f"standardize layer: expected shift and scale of shape ({w},), found "
                         f"{spec['shift'].shape} and {spec['scale'].shape}")
    if np.any(spec["scale"] == 0):
        raise ValueError("standardize layer: scale has a zero entry")
    return w


def _elementwise(f_np: Callable, f_ca: Callable) -> LayerType:
    return LayerType((), lambda s, X: f_np(X), lambda s, x: f_ca(x), _same_width)


#: Registry of layer types: name -> :class:`LayerType`. Add an entry to support a new layer.
LAYER_TYPES: dict[str, LayerType] = {
    "linear": LayerType(
        ("W", "b"),
        lambda s, X: X @ s["W"].T + s["b"],
        lambda s, x: ca.mtimes(ca.DM(s["W"]), x) + ca.DM(s["b"]),
        _linear_width,
    ),
    "standardize": LayerType(
        ("shift", "scale"),
        lambda s, X: (X - s["shift"]) / s["scale"],
        lambda s, x: (x - ca.DM(s["shift"])) / ca.DM(s["scale"]),
        _standardize_width,
    ),
    "tanh": _elementwise(np.tanh, ca.tanh),
    "relu": _elementwise(lambda X: np.maximum(X, 0.0), lambda x: ca.fmax(x, 0)),
    "sigmoid": _elementwise(lambda X: 1.0 / (1.0 + np.exp(-X)), lambda x: 1 / (1 + ca.exp(-x))),
    "softplus": _elementwise(lambda X: np.logaddexp(0.0, X), lambda x: ca.log1p(ca.exp(-ca.fabs(x))) + ca.fmax(x, 0)),
    "identity": _elementwise(lambda X: X, lambda x: x),
}

# torch module class name -> layer type, for from_torch (duck typing; no torch import)
_TORCH_NAMES = {"Linear": "linear", "Tanh": "tanh", "ReLU": "relu", "Sigmoid": "sigmoid",
                "Softplus": "softplus", "Identity": "identity"}


def _layer_type(spec: Any, i: int) -> LayerType:
    if not isinstance(spec, dict) or "type" not in spec:
        raise ValueError(f"layer {i}: expected a dict with a 'type' key, got {spec!r:.80}")
    t = spec["type"]
    if t not in LAYER_TYPES:
        raise UnknownLayerError(
            f"layer {i}: unknown layer type {t!r}; known types: {', '.join(sorted(LAYER_TYPES))} "
            f"(register a new one in koopctl.dictionaries.neural.LAYER_TYPES)"
        )
    return LAYER_TYPES[t]


class NeuralDictionary(Dictionary):
    """A lift Ψ(x) = [x, NN(x)] (or NN(x)) with the network stored as numpy arrays.

    The network is already trained (by :class:`koopctl.DKRC`, or taken from torch with
    :meth:`from_torch`); :meth:`fit` only checks that it accepts states of the data's width.

    Parameters
    ----------
    layers : sequence of dict
        Layer specs applied in order, e.g. ``{"type": "linear", "W": (out, in), "b": (out,)}``,
        ``{"type": "tanh"}``, ``{"type": "standardize", "shift": (n,), "scale": (n,)}``; see
        :data:`LAYER_TYPES`. Arrays are copied as float64. Specs without their arrays are
        accepted (that is how a saved model is rebuilt) but must get them before use.
    include_state : bool
        Put the state itself first in the lift: Ψ(x) = [x, NN(x)].

    Raises
    ------
    UnknownLayerError
        A spec of an unregistered type.
    """

    name = "neural"

    def __init__(self, layers: Sequence[dict], include_state: bool = True) -> None:
        self.include_state = include_state
        self.layers = []
        for i, spec in enumerate(layers):
            lt = _layer_type(spec, i)
            out = {"type": spec["type"]}
            for key, val in spec.items():
                if key == "type":
                    continue
                if key not in lt.arrays:
                    raise ValueError(f"layer {i} ({spec['type']}): unexpected entry {key!r}; "
                                     f"expected {list(lt.arrays) or 'none'}")
                out[key] = np.array(val, dtype=np.float64)
            self.layers.append(out)

    # ------------------------------------------------------------------ construction helpers
    @classmethod
    def from_torch(cls, module: Any, include_state: bool = True,
                   shift: Optional[Any] = None, scale: Optional[Any] = None) -> "NeuralDictionary":
        """Copy a ``torch.nn.Sequential`` of Linear and activation layers (read by class name).

        Parameters
        ----------
        module : torch.nn.Sequential (or any iterable of modules)
        include_state : bool
        shift, scale : array_like (n,), optional
            Input standardisation (x − shift) / scale put in front of the network.

        Raises
        ------
        UnknownLayerError
            A module whose class is not Linear, Tanh, ReLU, Sigmoid, Softplus or Identity.
        """
        layers: list[dict] = []
        if shift is not None or scale is not None:
            n = np.size(shift if shift is not None else scale)
            layers.append({"type": "standardize",
                           "shift": np.zeros(n) if shift is None else shift,
                           "scale": np.ones(n) if scale is None else scale})
        for i, mod in enumerate(module):
            kind = type(mod).__name__
            if kind not in _TORCH_NAMES:
                raise UnknownLayerError(
                    f"module {i}: cannot translate torch layer {kind}; supported: "
                    f"{', '.join(sorted(_TORCH_NAMES))}"
                )
            spec: dict[str, Any] = {"type": _TORCH_NAMES[kind]}
            if kind == "Linear":
                W = mod.weight.detach().cpu().double().numpy()
                b = (mod.bias.detach().cpu().double().numpy() if mod.bias is not None
                     else np.zeros(W.shape[0]))
                spec.update(W=W, b=b)
            layers.append(spec)
        return cls(layers, include_state=include_state)

    # ------------------------------------------------------------------ Dictionary contract
    def get_params(self) -> dict[str, Any]:
        return {"layers": [{"type": s["type"]} for s in self.layers],
                "include_state": self.include_state}

    def get_arrays(self) -> dict[str, np.ndarray]:
        return {f"{i}.{k}": v for i, s in enumerate(self.layers) for k, v in s.items() if k != "type"}

    def _set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        for i, s in enumerate(self.layers):
            for k in LAYER_TYPES[s["type"]].arrays:
                key = f"{i}.{k}"
                if key not in arrays:
                    raise ValueError(f"saved NeuralDictionary lacks array {key!r}")
                s[k] = np.array(arrays[key], dtype=np.float64)
        self._out_width = self._check_network(self.n_features_in_)

    def _check_network(self, n: int) -> int:
        if not self.layers:
            raise ValueError("NeuralDictionary needs at least one layer")
        w = n
        for i, s in enumerate(self.layers):
            lt = _layer_type(s, i)
            missing = [k for k in lt.arrays if k not in s]
            if missing:
                raise ValueError(f"layer {i} ({s['type']}) has no {', '.join(missing)}")
            try:
                w = lt.width(s, w)
            except ShapeError as exc:
                raise ShapeError(f"layer {i}: {exc}") from None
        return w

    def _fit(self, X: np.ndarray) -> None:
        self._out_width = self._check_network(X.shape[1])

    def _n_features(self) -> int:
        return self._out_width

    def _features(self, X: np.ndarray) -> np.ndarray:
        H = X
        for i, s in enumerate(self.layers):
            H = LAYER_TYPES[s["type"]].numpy(s, H)
        return H

    def _features_casadi(self, x: ca.SX) -> ca.SX:
        h = x
        for i, s in enumerate(self.layers):
            h = _layer_type(s, i).casadi(s, h)
        return h

    def __repr__(self) -> str:
        kinds = "-".join(s["type"] if s["type"] != "linear" else f"linear{s['W'].shape[0]}"
                         if "W" in s else "linear" for s in self.layers)
        return f"NeuralDictionary({kinds}, include_state={self.include_state})"
