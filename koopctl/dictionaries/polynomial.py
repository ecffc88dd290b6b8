"""Monomial lifts for EDMD."""
from __future__ import annotations

from itertools import combinations_with_replacement
from typing import Any

import casadi as ca
import numpy as np

from .._validation import check_positive_int
from .base import Dictionary

__all__ = ["Polynomial"]


class Polynomial(Dictionary):
    """All monomials of the state of total degree 2 to ``degree`` (EDMD), after the state itself.

    Parameters
    ----------
    degree : int
        Highest total degree (>= 1; degree 1 is DMD).
    include_state : bool
        Put the state (the degree-1 monomials) first in the lift.

    Notes
    -----
    The constant monomial is left out: in the goal-shifted coordinates z = Ψ(x) − Ψ(x*) it
    is identically zero.
    """

    def __init__(self, degree: int = 3, include_state: bool = True) -> None:
        self.degree = degree
        self.include_state = include_state

    def get_params(self) -> dict[str, Any]:
        return {"degree": self.degree, "include_state": self.include_state}

    def _fit(self, X: np.ndarray) -> None:
        check_positive_int(self.degree, "degree")
        n = X.shape[1]
        low = 2 if self.include_state else 1
        self.powers_ = [
            combo
            for d in range(low, self.degree + 1)
            for combo in combinations_with_replacement(range(n), d)
        ]

    def _n_features(self) -> int:
        return len(self.powers_)

    def get_arrays(self) -> dict[str, np.ndarray]:
        return {}

    def _set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        X = np.zeros((1, self.n_features_in_))
        self._fit(X)

    def _features(self, X: np.ndarray) -> np.ndarray:
        out = np.empty((X.shape[0], len(self.powers_)))
        for j, combo in enumerate(self.powers_):
            out[:, j] = np.prod(X[:, list(combo)], axis=1)
        return out

    def _features_casadi(self, x: ca.SX) -> ca.SX:
        terms = []
        for combo in self.powers_:
            t = x[combo[0]]
            for i in combo[1:]:
                t = t * x[i]
            terms.append(t)
        return ca.vertcat(*terms)
