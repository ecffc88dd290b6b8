"""The dictionary (lift) interface shared by DMD, EDMD and DKRC."""
from __future__ import annotations

from typing import Any, ClassVar

import casadi as ca
import numpy as np

from .._validation import NotFittedError, ShapeError, as_2d

__all__ = ["Dictionary", "DICTIONARY_REGISTRY", "dictionary_from_config", "standardisation",
           "STD_FLOOR"]

#: The smallest scale :func:`standardisation` gives a state entry, as a fraction of that entry's
#: root-mean-square value on the training data. An entry that hardly varies on the data (cos θ of
#: a pole that stayed near the top) would otherwise be divided by its tiny standard deviation,
#: and a state outside the data (the pole hanging) would land thousands of units away.
STD_FLOOR = 1e-2


def standardisation(X: np.ndarray, floor: float = STD_FLOOR) -> tuple[np.ndarray, np.ndarray]:
    """Shift and scale that standardise each state entry on the data: s = (x − shift) / scale.

    ``shift`` is the mean of each column and ``scale`` its standard deviation, floored at
    ``floor`` times the column's root-mean-square value (see :data:`STD_FLOOR`); a column that is
    zero on every sample gets scale 1.

    Parameters
    ----------
    X : ndarray, (n_samples, n)
    floor : float
        Relative floor, >= 0.

    Returns
    -------
    shift : ndarray, (n,)
    scale : ndarray, (n,)
        Positive.
    """
    if not floor >= 0:
        raise ValueError(f"the standardisation floor must be >= 0, got {floor}")
    shift = X.mean(axis=0)
    scale = np.maximum(X.std(axis=0), floor * np.sqrt(np.mean(X**2, axis=0)))
    return shift, np.where(scale > 0, scale, 1.0)

#: Every concrete dictionary class, by name; used to rebuild saved models.
DICTIONARY_REGISTRY: dict[str, type["Dictionary"]] = {}


class Dictionary:
    """A lift Ψ: R^n -> R^N evaluated on numpy arrays and as a CasADi expression.

    Subclasses implement :meth:`_fit`, :meth:`_features` (numpy, rows are samples) and
    :meth:`_features_casadi` (one sample as an SX column), plus :meth:`get_params` and the
    learned arrays in :meth:`get_arrays` / :meth:`_set_arrays`. The base class prepends the state
    itself when ``include_state`` is true, validates every input once, and keeps numeric and
    symbolic evaluation on one definition.

    Attributes
    ----------
    n_features_in_ : int
        The state width n, set by :meth:`fit`.
    n_lift_ : int
        The lifted width N, set by :meth:`fit`.
    """

    include_state: bool = True
    name: ClassVar[str] = "dictionary"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        DICTIONARY_REGISTRY[cls.__name__] = cls

    # ------------------------------------------------------------------ contract for subclasses
    def _fit(self, X: np.ndarray) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def _n_features(self) -> int:  # pragma: no cover - abstract
        raise NotImplementedError

    def _features(self, X: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    def _features_casadi(self, x: ca.SX) -> ca.SX:  # pragma: no cover - abstract
        raise NotImplementedError

    def get_params(self) -> dict[str, Any]:
        """Constructor arguments, JSON-serialisable."""
        raise NotImplementedError  # pragma: no cover

    def get_arrays(self) -> dict[str, np.ndarray]:
        """Learned arrays (empty for a dictionary that learns nothing)."""
        return {}

    def _set_arrays(self, arrays: dict[str, np.ndarray]) -> None:
        """Restore learned arrays written by :meth:`get_arrays`."""

    # ------------------------------------------------------------------ public API
    def fit(self, X: Any) -> "Dictionary":
        """Learn what the lift needs from states ``X`` of shape (n_samples, n); return self."""
        X = as_2d(X, "X", min_rows=1)
        self.n_features_in_ = X.shape[1]
        self._fit(X)
        self.n_lift_ = (self.n_features_in_ if self.include_state else 0) + self._n_features()
        if self.n_lift_ < 1:
            raise ShapeError(f"{type(self).__name__} produces an empty lift")
        return self

    @property
    def is_fitted(self) -> bool:
        """Whether :meth:`fit` has run."""
        return getattr(self, "n_lift_", None) is not None

    def _check(self, X: Any) -> np.ndarray:
        if not self.is_fitted:
            raise NotFittedError(
                f"this {type(self).__name__} is not fitted yet; call fit(X) before using it"
            )
        return as_2d(X, "X", n_cols=self.n_features_in_, allow_1d_row=False)

    def transform(self, X: Any) -> np.ndarray:
        """Evaluate Ψ on each row.

        Parameters
        ----------
        X : array_like, (n_samples, n)

        Returns
        -------
        ndarray, (n_samples, N)
        """
        X = self._check(X)
        F = self._features(X)
        return np.hstack([X, F]) if self.include_state else F

    def casadi(self, x: ca.SX | ca.MX) -> ca.SX:
        """Ψ(x) as a CasADi expression of a column symbol ``x`` of size (n, 1); returns (N, 1)."""
        if not self.is_fitted:
            raise NotFittedError(f"this {type(self).__name__} is not fitted yet")
        if x.shape != (self.n_features_in_, 1):
            raise ShapeError(f"x: expected a ({self.n_features_in_}, 1) symbol, found {x.shape}")
        parts = [x] if self.include_state else []
        if self._n_features() > 0:
            parts.append(self._features_casadi(x))
        return ca.vertcat(*parts)

    def casadi_function(self) -> ca.Function:
        """Ψ as a CasADi Function ``psi(x) -> psi`` built on an SX symbol."""
        x = ca.SX.sym("x", self.n_features_in_)
        return ca.Function("psi", [x], [self.casadi(x)], ["x"], ["psi"])

    def get_config(self) -> dict[str, Any]:
        """The JSON part of a saved dictionary: class, parameters and fitted widths."""
        return {
            "class": type(self).__name__,
            "params": self.get_params(),
            "n_features_in": int(self.n_features_in_) if self.is_fitted else None,
            "n_lift": int(self.n_lift_) if self.is_fitted else None,
        }

    def restore(self, n_features_in: int, arrays: dict[str, np.ndarray], n_lift: int) -> "Dictionary":
        """Make this new dictionary the saved, fitted one: its input width, the learned arrays
        of :meth:`get_arrays` and its lift width, checked against each other; returns self.

        Raises
        ------
        ValueError
            The arrays give another lift width than ``n_lift``.
        """
        self.n_features_in_ = int(n_features_in)
        self._set_arrays(arrays)
        self.n_lift_ = int(n_lift)
        expected = (self.n_features_in_ if self.include_state else 0) + self._n_features()
        if expected != self.n_lift_:
            raise ValueError(f"saved {type(self).__name__} has lift width {self.n_lift_}, its "
                             f"arrays give {expected}")
        return self

    def __repr__(self) -> str:
        args = ", ".join(f"{k}={v!r}" for k, v in self.get_params().items())
        return f"{type(self).__name__}({args})"


def dictionary_from_config(config: dict[str, Any], arrays: dict[str, np.ndarray]) -> Dictionary:
    """Rebuild a fitted dictionary from :meth:`Dictionary.get_config` and its arrays."""
    cls_name = config.get("class")
    if cls_name not in DICTIONARY_REGISTRY:
        raise ValueError(
            f"unknown dictionary class {cls_name!r}; known: {', '.join(sorted(DICTIONARY_REGISTRY))}"
        )
    obj = DICTIONARY_REGISTRY[cls_name](**config["params"])
    return obj.restore(config["n_features_in"], arrays, config["n_lift"])
