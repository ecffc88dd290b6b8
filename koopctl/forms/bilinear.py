"""The Koopman form of a control-affine system: z⁺ = A z + B v + Σᵢ vᵢ Hᵢ z.

A torque whose effect on the lifted state depends on that state (the pendulum's on cos θ and
sin θ) has no constant B; with the bilinear terms the input matrix is B(z) = B + [H₁z, …, H_m z],
and at the goal (z = 0) it is B. Bruder et al., RA-L 2021; Folkestad and Burdick (Koopman NMPC).
"""
from __future__ import annotations

from typing import Any

import casadi as ca

from .base import ModelForm

__all__ = ["BilinearForm"]


class BilinearForm(ModelForm):
    """z⁺ = A z + B v + Σᵢ vᵢ Hᵢ z; regressors [z, v, v ⊗ z], parameters A, B, H (m, N, N)."""

    name = "bilinear"

    def regressor_blocks(self, Z: Any, V: Any) -> list[Any]:
        if isinstance(Z, (ca.SX, ca.MX, ca.DM)):
            return [Z, V, ca.kron(V, Z)]  # column: v_0 z, v_1 z, ...
        k = Z.shape[0]
        return [Z, V, (V[:, :, None] * Z[:, None, :]).reshape(k, self.n_input * self.n_lift)]

    def param_layout(self) -> list[tuple[str, tuple[int, ...]]]:
        N, m = self.n_lift, self.n_input
        return [("A", (N, N)), ("B", (N, m)), ("H", (m, N, N))]
