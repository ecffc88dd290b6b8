"""Monomial lifts for EDMD."""
from __future__ import annotations

from itertools import combinations_with_replacement
from typing import Any

import casadi as ca
import numpy as np

from .._validation import check_positive_int
from .base import STD_FLOOR, Dictionary, standardisation

__all__ = ["Polynomial"]


class Polynomial(Dictionary):
    """All monomials of the state of total degree 2 to ``degree`` (EDMD), after the state itself.

    Parameters
    ----------
    degree : int
        Highest total degree (>= 1; degree 1 is DMD).
    include_state : bool
        Put the state (the degree-1 monomials) first in the lift.
    standardize : bool
        Take the monomials of the standardised state s = (x − ``shift_``) / ``scale_`` (each entry's
        mean and standard deviation on the training data, floored for entries that hardly vary;
        :func:`~koopctl.dictionaries.base.standardisation`) instead of the raw state. The state
        itself, when included, stays raw, so the lift still contains it exactly. With all
        degrees up to ``degree`` the two lifts span the same functions (up to a constant, which
        the goal-shifted coordinates drop); what changes is the conditioning: raw monomials of
        entries that differ by orders of magnitude, or sit far from zero, give regressors whose
        weak directions the rank cut-off :data:`koopctl.regression.RCOND` and the DARE's
        regularisation treat as noise. Off by default: where the regressors are rank deficient
        (cos² + sin² = 1 in a lift of a pendulum's (cos θ, sin θ)) the minimum-norm fit depends
        on the coordinates, and on Pendulum-v1 the raw lift's fit swings up from hanging at
        least as often (``studies/lift_scaling.py``). A model saved before this option existed
        loads raw.

    Attributes
    ----------
    shift_, scale_ : ndarray, (n,)
        The standardisation (zeros and ones when ``standardize`` is false).

    Notes
    -----
    The constant monomial is left out: in the goal-shifted coordinates z = Ψ(x) − Ψ(x*) it
    is identically zero.
    """

    def __init__(self, degree: int = 3, include_state: bool = True, standardize: bool = False,
                 std_floor: float = STD_FLOOR) -> None:
        self.degree = degree
        self.include_state = include_state
        self.standardize = standardize
        self.std_floor = std_floor

    def get_params(self) -> dict[str, Any]:
        return {"degree": self.degree, "include_state": self.include_state,
                "standardize": self.standardize, "std_floor": self.std_floor}

    def _fit(self, X: np.ndarray) -> None:
        check_positive_int(self.degree, "degree")
        if not isinstance(self.standardize, (bool, np.bool_)):
            raise TypeError(f"standardize must be True or False, got {self.standardize!r}")
        n = X.shape[1]
        if self.standardize:
            self.shift_, self.scale_ = standardisation(X, self.std_floor)
        else:
            self.shift_, self.scale_ = np.zeros(n), np.ones(n)
        self._powers(n)

    def _powers(self, n: int) -> None:
        low = 2 if self.include_state else 1
        self.powers_ = [
            combo
            for d in range(low, self.degree + 1)
            for combo in combinations_with_replacement(range(n), d)
        ]

    def _n_features(self) -> int:
        return len(self.powers_)

    def get_arrays(self) -> dict[str, np.ndarray]:
        return {"shift": self.shift_, "scale": self.scale_} if self.standardize else {}

    def _set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        n = self.n_features_in_
        if "shift" in arrays and "scale" in arrays:
            self.shift_ = np.asarray(arrays["shift"], dtype=float).reshape(n)
            self.scale_ = np.asarray(arrays["scale"], dtype=float).reshape(n)
            self.standardize = True
        else:  # written without standardisation (or before it existed): raw monomials, as then
            self.standardize = False
            self.shift_, self.scale_ = np.zeros(n), np.ones(n)
        self._powers(n)

    def _features(self, X: np.ndarray) -> np.ndarray:
        if self.standardize:
            X = (X - self.shift_) / self.scale_
        out = np.empty((X.shape[0], len(self.powers_)))
        for j, combo in enumerate(self.powers_):
            out[:, j] = np.prod(X[:, list(combo)], axis=1)
        return out

    def _features_casadi(self, x: ca.SX) -> ca.SX:
        if self.standardize:
            x = (x - ca.DM(self.shift_)) / ca.DM(self.scale_)
        terms = []
        for combo in self.powers_:
            t = x[combo[0]]
            for i in combo[1:]:
                t = t * x[i]
            terms.append(t)
        return ca.vertcat(*terms)
