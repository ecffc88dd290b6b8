"""Radial basis function lifts for EDMD."""
from __future__ import annotations

from typing import Any, Optional

import casadi as ca
import numpy as np

from .._validation import ShapeError, check_positive_int
from .base import STD_FLOOR, Dictionary, standardisation

__all__ = ["RBF"]

_KERNELS = ("thin_plate", "gaussian")
_TINY = 1e-300


class RBF(Dictionary):
    """Radial basis functions centred on states drawn from the training data (EDMD).

    Distances are measured after scaling each state coordinate by its standard deviation in
    the training data (floored for entries that hardly vary; see
    :func:`~koopctl.dictionaries.base.standardisation`), so a velocity in rad/s and a cosine
    weigh alike.

    Parameters
    ----------
    n_centers : int
        Number of basis functions.
    kernel : {"thin_plate", "gaussian"}
        ``thin_plate``: r² log r (the choice of Korda and Mezić); ``gaussian``: exp(−(r/width)²).
    width : float, optional
        Gaussian width in scaled units; the median distance between centres by default.
    include_state : bool
        Put the state itself first in the lift.
    random_state : int, optional
        Seed for choosing the centres.
    standardize : bool
        Scale the distances as above (default); False measures them in the raw state units.
    std_floor : float
        The floor of the scale, as a fraction of each entry's root-mean-square value.

    Attributes
    ----------
    centers_ : ndarray, (n_centers, n)
    scale_ : ndarray, (n,)
        The per-entry scale of the distances (ones when ``standardize`` is false).
    width_ : float
    """

    def __init__(
        self,
        n_centers: int = 60,
        kernel: str = "thin_plate",
        width: Optional[float] = None,
        include_state: bool = True,
        random_state: Optional[int] = 0,
        standardize: bool = True,
        std_floor: float = STD_FLOOR,
    ) -> None:
        self.n_centers = n_centers
        self.kernel = kernel
        self.width = width
        self.include_state = include_state
        self.random_state = random_state
        self.standardize = standardize
        self.std_floor = std_floor

    def get_params(self) -> dict[str, Any]:
        return {
            "n_centers": self.n_centers,
            "kernel": self.kernel,
            "width": self.width,
            "include_state": self.include_state,
            "random_state": self.random_state,
            "standardize": self.standardize,
            "std_floor": self.std_floor,
        }

    def _fit(self, X: np.ndarray) -> None:
        check_positive_int(self.n_centers, "n_centers")
        if self.kernel not in _KERNELS:
            raise ValueError(f"unknown kernel {self.kernel!r}; choose one of {_KERNELS}")
        unique = np.unique(X, axis=0)
        if unique.shape[0] < self.n_centers:
            raise ShapeError(
                f"RBF needs at least n_centers={self.n_centers} distinct states to place its "
                f"centres, the data has {unique.shape[0]}"
            )
        rng = np.random.default_rng(self.random_state)
        if not isinstance(self.standardize, (bool, np.bool_)):
            raise TypeError(f"standardize must be True or False, got {self.standardize!r}")
        self.scale_ = (standardisation(X, self.std_floor)[1] if self.standardize
                       else np.ones(X.shape[1]))
        self.centers_ = unique[rng.choice(unique.shape[0], self.n_centers, replace=False)]
        if self.kernel == "gaussian":
            if self.width is None:
                C = self.centers_ / self.scale_
                d = np.sqrt(((C[:, None, :] - C[None, :, :]) ** 2).sum(-1))
                self.width_ = float(np.median(d[np.triu_indices(len(C), 1)])) if len(C) > 1 else 1.0
            else:
                if not self.width > 0:
                    raise ValueError(f"width must be positive, got {self.width}")
                self.width_ = float(self.width)
        else:
            self.width_ = 1.0

    def _n_features(self) -> int:
        return self.centers_.shape[0]

    def get_arrays(self) -> dict[str, np.ndarray]:
        return {"centers": self.centers_, "scale": self.scale_, "width": np.array(self.width_)}

    def _set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        self.centers_ = np.asarray(arrays["centers"], dtype=float)
        self.scale_ = np.asarray(arrays["scale"], dtype=float)
        self.width_ = float(arrays["width"])

    def _kernel_np(self, r2: np.ndarray) -> np.ndarray:
        if self.kernel == "thin_plate":
            return 0.5 * r2 * np.log(np.maximum(r2, _TINY))
        return np.exp(-r2 / self.width_**2)

    def _features(self, X: np.ndarray) -> np.ndarray:
        D = (X[:, None, :] - self.centers_[None, :, :]) / self.scale_
        return self._kernel_np((D**2).sum(-1))

    def _features_casadi(self, x: ca.SX) -> ca.SX:
        out = []
        inv = 1.0 / self.scale_
        for c in self.centers_:
            d = (x - ca.DM(c)) * ca.DM(inv)
            r2 = ca.sumsqr(d)
            if self.kernel == "thin_plate":
                out.append(0.5 * r2 * ca.log(ca.fmax(r2, _TINY)))
            else:
                out.append(ca.exp(-r2 / self.width_**2))
        return ca.vertcat(*out)
