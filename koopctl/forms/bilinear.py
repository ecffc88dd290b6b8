"""The Koopman form of a control-affine system: z⁺ = A z + B v + Σᵢ vᵢ Hᵢ z.

A torque whose effect on the lifted state depends on that state (the pendulum's on cos θ and
sin θ) has no constant B; with the bilinear terms the input matrix is B(z) = B + [H₁z, …, H_m z],
and at the goal (z = 0) it is B. Bruder et al., RA-L 2021; Folkestad and Burdick (Koopman NMPC).
"""
from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np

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

    def _trajectory_jacobians(self, Z: ca.MX, V: ca.MX, lin: ca.Function) -> tuple[ca.MX, ca.MX]:
        """A_k = A + Σᵢ v_{k,i} Hᵢ for every stage as elementwise operations (side by side), and
        B_k = B + [H₁z_k, …] as m products [B_i Hᵢ] [1; Z]: the products and sums of the stage
        Jacobians Wᵀ ∂g (:meth:`~koopctl.forms.ModelForm.linearisation_function`) in the same
        order, so the same values bit for bit, without a product per stage."""
        N, m, L = self.n_lift, self.n_input, Z.size2()
        P = self._params()
        Ad, Hd = ca.DM(P["A"]), [ca.DM(Hi) for Hi in P["H"]]
        stages = []
        for k in range(L):
            Ak = Ad
            for i in range(m):
                Ak = Ak + V[i, k] * Hd[i]
            stages.append(Ak)
        A = ca.horzcat(*stages)
        ZZ = ca.vertcat(ca.DM.ones(1, L), Z)
        cols = [ca.mtimes(ca.DM(np.hstack([P["B"][:, i:i + 1], P["H"][i]])), ZZ) for i in range(m)]
        if m == 1:
            return A, cols[0]
        B = ca.horzcat(*[cols[i][:, k] for k in range(L) for i in range(m)])
        return A, B
