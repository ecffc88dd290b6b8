"""The paper's form: z⁺ = A z + B v."""
from __future__ import annotations

from typing import Any

from .base import ModelForm

__all__ = ["LinearForm"]


class LinearForm(ModelForm):
    """z⁺ = A z + B v; regressors [z, v], parameters A (N, N), B (N, m)."""

    name = "linear"

    def regressor_blocks(self, Z: Any, V: Any) -> list[Any]:
        return [Z, V]

    def param_layout(self) -> list[tuple[str, tuple[int, ...]]]:
        N, m = self.n_lift, self.n_input
        return [("A", (N, N)), ("B", (N, m))]
