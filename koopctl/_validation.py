"""Array checks and typed errors, used everywhere in koopctl.

Every public entry point validates its inputs here, once, early. The exceptions subclass
builtins so that ``except ValueError`` in user code keeps working.
"""
from __future__ import annotations

import warnings
from typing import Any, Optional

import numpy as np

__all__ = [
    "KoopctlError",
    "ShapeError",
    "NotFittedError",
    "ModelVersionError",
    "UnknownEnvironmentError",
    "SolverError",
    "TrainingDivergedError",
    "DependencyNotInstalled",
    "KoopctlWarning",
    "TerminalWeightWarning",
    "SolverFailureWarning",
    "ConditioningWarning",
    "as_2d",
    "as_1d",
    "as_square",
    "check_fitted",
    "check_bounds",
    "check_psd",
    "check_positive_int",
    "check_no_kwargs",
    "renamed_kwarg",
    "deprecated_alias",
]


class KoopctlError(Exception):
    """Base class of every error koopctl raises on purpose."""


class ShapeError(KoopctlError, ValueError):
    """An array has the wrong number of dimensions or the wrong width."""


class NotFittedError(KoopctlError, ValueError, AttributeError):
    """A method that needs a fitted object was called before ``fit``."""


class ModelVersionError(KoopctlError, ValueError):
    """A saved model was written by an incompatible version of koopctl."""


class UnknownEnvironmentError(KoopctlError, ValueError):
    """A gymnasium id that is not registered, or whose spaces koopctl cannot handle."""


class SolverError(KoopctlError, RuntimeError):
    """An optimisation solver failed and no fallback was possible."""


class TrainingDivergedError(KoopctlError, FloatingPointError):
    """A training run produced a NaN or infinite loss."""


class DependencyNotInstalled(KoopctlError, ImportError):
    """An optional dependency is missing; the message says how to install it."""


class KoopctlWarning(UserWarning):
    """Base class of every warning koopctl issues on purpose."""


class TerminalWeightWarning(KoopctlWarning):
    """The default terminal weight (the DARE solution) does not exist for this model, and a
    documented fallback was used instead (see :func:`koopctl.controllers.terminal_dare`)."""


class ConditioningWarning(KoopctlWarning):
    """A condensed QP is too ill-conditioned to be solved reliably in double precision (the
    message names the growth of the model's predictions and a horizon that avoids it)."""


class SolverFailureWarning(KoopctlWarning):
    """A controller's solver failed on more than a few percent of its calls, so the fallback
    input was applied that often (see :attr:`koopctl.Controller.failure_rate_`)."""


def _describe(shape: tuple) -> str:
    return "(" + ", ".join(str(s) for s in shape) + (",)" if len(shape) == 1 else ")")


def as_2d(
    X: Any,
    name: str,
    n_cols: Optional[int] = None,
    min_rows: int = 1,
    allow_1d_row: bool = False,
) -> np.ndarray:
    """Return ``X`` as a finite float64 array of shape (n_rows, n_cols).

    Parameters
    ----------
    X : array_like
        The input.
    name : str
        Its name in error messages.
    n_cols : int, optional
        Required number of columns.
    min_rows : int
        Minimum number of rows.
    allow_1d_row : bool
        Accept a 1-D array as a single row.

    Raises
    ------
    ShapeError
        Wrong number of dimensions, columns or rows.
    ValueError
        NaN or infinite entries, or entries that are not numbers.
    """
    try:
        arr = np.asarray(X, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a numeric array: {exc}") from None
    if arr.ndim == 1 and allow_1d_row:
        arr = arr[None, :]
    if arr.ndim != 2:
        want = f"(n, {n_cols})" if n_cols is not None else "(n_rows, n_cols)"
        raise ShapeError(f"{name}: expected a 2-D array {want}, found shape {_describe(arr.shape)}")
    if n_cols is not None and arr.shape[1] != n_cols:
        raise ShapeError(f"{name}: expected (n, {n_cols}), found {_describe(arr.shape)}")
    if arr.shape[0] < min_rows:
        raise ShapeError(f"{name}: expected at least {min_rows} rows, found {arr.shape[0]}")
    _check_finite(arr, name)
    return arr


def as_1d(x: Any, name: str, size: Optional[int] = None) -> np.ndarray:
    """Return ``x`` as a finite float64 vector, optionally of a given size.

    A scalar is accepted where ``size`` is 1 or not given.
    """
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be numeric: {exc}") from None
    if arr.ndim == 0:
        arr = arr.reshape(1)
    if arr.ndim == 2 and 1 in arr.shape:
        arr = arr.reshape(-1)
    if arr.ndim != 1:
        raise ShapeError(f"{name}: expected a vector, found shape {_describe(arr.shape)}")
    if size is not None and arr.shape[0] != size:
        raise ShapeError(f"{name}: expected ({size},), found {_describe(arr.shape)}")
    _check_finite(arr, name)
    return arr


def as_square(M: Any, name: str, size: int) -> np.ndarray:
    """Return ``M`` as a finite (size, size) float64 matrix; a vector becomes a diagonal."""
    arr = np.asarray(M, dtype=np.float64)
    if arr.ndim == 0:
        arr = arr * np.eye(size)
    elif arr.ndim == 1:
        if arr.shape[0] != size:
            raise ShapeError(f"{name}: expected ({size},) diagonal or ({size}, {size}), found {_describe(arr.shape)}")
        arr = np.diag(arr)
    if arr.shape != (size, size):
        raise ShapeError(f"{name}: expected ({size}, {size}), found {_describe(arr.shape)}")
    _check_finite(arr, name)
    return arr


def _check_finite(arr: np.ndarray, name: str) -> None:
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        kind = "NaN" if np.isnan(arr[tuple(bad)]) else "inf"
        raise ValueError(f"{name} contains {kind} (first at index {tuple(int(i) for i in bad)})")


def check_fitted(obj: Any, attribute: str) -> None:
    """Raise ``NotFittedError`` unless ``obj`` has the learned ``attribute``."""
    if getattr(obj, attribute, None) is None:
        raise NotFittedError(
            f"this {type(obj).__name__} is not fitted yet; call fit(...) before using it"
        )


def check_psd(M: np.ndarray, name: str, definite: bool = False, tol: float = 1e-10) -> np.ndarray:
    """Check that ``M`` is symmetric positive semi-definite (or definite); return it symmetrised."""
    if not np.allclose(M, M.T, atol=1e-10 * max(1.0, np.abs(M).max())):
        raise ValueError(f"{name} must be symmetric")
    M = 0.5 * (M + M.T)
    lam = np.linalg.eigvalsh(M)
    scale = max(1.0, np.abs(lam).max())
    if definite and lam.min() <= tol * scale:
        raise ValueError(f"{name} must be positive definite; its smallest eigenvalue is {lam.min():.3g}")
    if lam.min() < -tol * scale:
        raise ValueError(f"{name} must be positive semi-definite; its smallest eigenvalue is {lam.min():.3g}")
    return M


def check_bounds(bounds: Any, size: int, name: str = "bounds") -> tuple[np.ndarray, np.ndarray]:
    """Validate a pair ``(low, high)`` of vectors of length ``size`` with ``low <= high``.

    Infinite entries are allowed (an unbounded side); NaN is not.
    """
    try:
        low, high = bounds
    except (TypeError, ValueError):
        raise ValueError(f"{name} must be a pair (low, high)") from None
    out = []
    for part, label in ((low, "low"), (high, "high")):
        arr = np.asarray(part, dtype=np.float64).reshape(-1)
        if arr.size == 1 and size > 1:
            arr = np.full(size, arr[0])
        if arr.shape != (size,):
            raise ShapeError(f"{name} {label}: expected ({size},), found {_describe(arr.shape)}")
        if np.any(np.isnan(arr)):
            raise ValueError(f"{name} {label} contains NaN")
        out.append(arr)
    if np.any(out[0] > out[1]):
        i = int(np.argmax(out[0] > out[1]))
        raise ValueError(
            f"infeasible {name}: lower bound {out[0][i]:g} is above upper bound {out[1][i]:g} (input {i})"
        )
    return out[0], out[1]


def check_positive_int(value: Any, name: str, minimum: int = 1) -> int:
    """Return ``value`` as an int, raising if it is not an integer ``>= minimum``."""
    if isinstance(value, bool) or not isinstance(value, (int, np.integer)):
        raise TypeError(f"{name} must be an integer, got {type(value).__name__}")
    if value < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {value}")
    return int(value)


def check_no_kwargs(kwargs: dict, where: str) -> None:
    """Raise ``TypeError`` naming unknown keyword arguments."""
    if kwargs:
        raise TypeError(f"{where} got unexpected keyword argument(s): {', '.join(sorted(kwargs))}")


# ----------------------------------------------------------------------------------- renamed names
def renamed_kwarg(kwargs: dict, old: str, new: str, value: Any, default: Any, where: str,
                  stacklevel: int = 3) -> Any:
    """The value of argument ``new``, or of its old name ``old`` (popped from ``kwargs``) with a
    :class:`DeprecationWarning`.

    ``value`` is what the caller's ``new`` holds and ``default`` its default; the old name given
    together with a non-default ``new`` is a ``TypeError``. The old names work for one release.
    """
    if old not in kwargs:
        return value
    old_value = kwargs.pop(old)
    if value is not default:
        raise TypeError(f"{where}: give {new}= only ({old}= is its old name), not both")
    warnings.warn(f"{where}: {old}= is deprecated and will be removed in the next release; "
                  f"use {new}= (same meaning)", DeprecationWarning, stacklevel=stacklevel)
    return old_value


def deprecated_alias(new: str, old: str, settable: bool = False) -> property:
    """A property ``old`` that reads (and with ``settable`` writes) attribute ``new`` with a
    :class:`DeprecationWarning`, for names renamed in this release."""

    def _warn(obj: Any) -> None:
        warnings.warn(f"{type(obj).__name__}.{old} is deprecated and will be removed in the next "
                      f"release; use .{new} (same meaning)", DeprecationWarning, stacklevel=3)

    def fget(self: Any) -> Any:
        _warn(self)
        return getattr(self, new)

    def fset(self: Any, value: Any) -> None:
        _warn(self)
        setattr(self, new, value)

    return property(fget, fset if settable else None,
                    doc=f"Deprecated name of :attr:`{new}` (warns; removed in the next release).")
