"""The identity lift Ψ(x) = x: DMD with control."""
from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

from .base import Dictionary

__all__ = ["Identity"]


class Identity(Dictionary):
    """Ψ(x) = x, so the Koopman model is DMD with control (a linear model of the state)."""

    include_state = True

    def __init__(self) -> None:
        pass

    def get_params(self) -> dict[str, Any]:
        return {}

    def _fit(self, X: np.ndarray) -> None:
        pass

    def _n_features(self) -> int:
        return 0

    def _features(self, X: np.ndarray) -> np.ndarray:
        return np.empty((X.shape[0], 0))

    def _features_casadi(self, x: ca.SX) -> ca.SX:  # pragma: no cover - never called (no features)
        return ca.SX(0, 1)
