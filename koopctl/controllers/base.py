"""The controller protocol shared by every koopctl controller, and the checks they share."""
from __future__ import annotations

import re
import time
import warnings
from collections import Counter
from typing import Any, Iterable, Mapping, Optional, Union

import numpy as np

from .._validation import (ShapeError, SolverFailureWarning, as_1d, as_square, check_bounds,
                           check_fitted, check_psd)
from ..model import KoopmanModel

__all__ = ["Controller", "TimedController", "FAILURE_WARN_RATE", "FAILURE_WARN_MIN_CALLS", "group_statuses"]

_ON_FAILURE = ("fallback", "raise")

#: A controller whose solves failed on more than this fraction of its calls since
#: :meth:`Controller.reset` (after at least :data:`FAILURE_WARN_MIN_CALLS` calls) issues one
#: :class:`~koopctl.SolverFailureWarning`; :func:`koopctl.evaluate` applies the same rate to
#: all steps of an evaluation.
FAILURE_WARN_RATE = 0.05
#: Calls since reset before a controller judges its own failure rate.
FAILURE_WARN_MIN_CALLS = 20


def group_statuses(statuses: Union[Iterable[Any], Mapping[Any, int]]) -> Counter:
    """Solver statuses counted, those that differ only in their numbers (an iteration, a step
    size) counted together under the first one seen.

    Parameters
    ----------
    statuses : iterable of status, or mapping status -> count

    Returns
    -------
    collections.Counter
        First-seen status (str) -> count, in first-seen order.
    """
    items = statuses.items() if isinstance(statuses, Mapping) else ((s, 1) for s in statuses)
    first: dict[str, str] = {}
    counts: Counter = Counter()
    for status, k in items:
        status = str(status)
        counts[first.setdefault(re.sub(r"[-+]?\d[\d.]*(e[-+]?\d+)?", "#", status), status)] += k
    return counts


def _status_summary(counts: dict[str, int], top: int = 3) -> str:
    """The most frequent statuses as ``'status' ×count`` (:func:`group_statuses`)."""
    ranked = sorted(group_statuses(counts).items(), key=lambda sk: -sk[1])
    text = ", ".join(f"{s!r} ×{k}" for s, k in ranked[:top])
    if len(ranked) > top:
        text += f" and {len(ranked) - top} other statuses ({sum(k for _, k in ranked[top:])} calls)"
    return text


class Controller:
    """State in, bounded input out (do-mpc's ``make_step``, as a callable).

    ``u = ctrl(x)`` maps a state x (n,) to an input u (m,) inside the controller's bounds.
    After each call ``last_success`` (bool), ``last_status`` (str), ``last_iterations`` (int)
    and ``last_solve_time`` (seconds: the wall time of the whole call, from state to input,
    lift and bookkeeping included) describe it. :meth:`reset` forgets everything carried
    between samples (warm starts, plans) and is called at the start of every episode.

    A failed solve is never applied as an answer: the controller applies its documented
    fallback input, sets ``last_success`` False, and counts it in ``n_failures_`` (since the
    last reset). Once more than :data:`FAILURE_WARN_RATE` of at least
    :data:`FAILURE_WARN_MIN_CALLS` calls since reset have failed, one
    :class:`~koopctl.SolverFailureWarning` says so (a controller that fails every step does
    not run on silently).

    Attributes
    ----------
    n_state, n_input : int
    last_success : bool
    last_status : str
    last_iterations : int
    last_solve_time : float
    n_calls_ : int
        Calls since the last :meth:`reset`.
    n_failures_ : int
        Calls since the last reset whose solve failed (``last_success`` False), so that the
        fallback input was applied.
    failure_rate_ : float
        ``n_failures_ / n_calls_`` (0 before the first call).
    failure_statuses_ : dict of str to int
        The ``last_status`` of each failed call since the last reset, with how many calls
        ended with it (the warning names these, not the status of the call that raised it).
    compiled_ : bool
        The per-step work runs as compiled C (``compile=True``).
    """

    n_state: int
    n_input: int
    #: True when the per-step work runs as compiled C (``compile=True``; see
    #: :mod:`koopctl.controllers.codegen`), and the names of the compiled parts.
    compiled_: bool = False
    compiled_parts_: tuple = ()

    def _init_status(self) -> None:
        self.last_success = True
        self.last_status = "not called"
        self.last_iterations = 0
        self.last_solve_time = 0.0
        self.n_calls_ = 0
        self.n_failures_ = 0
        self._failure_warned = False
        self._failures_by_status: Counter = Counter()

    @property
    def failure_rate_(self) -> float:
        """Fraction of the calls since the last reset whose solve failed (0 before any call)."""
        n = getattr(self, "n_calls_", 0)
        return self.n_failures_ / n if n else 0.0

    @property
    def failure_statuses_(self) -> dict[str, int]:
        """Status -> number of the failed calls since the last reset that ended with it."""
        return dict(getattr(self, "_failures_by_status", {}))

    def _count(self) -> None:
        """Count the call just made and warn once per reset when too many have failed."""
        self.n_calls_ = getattr(self, "n_calls_", 0) + 1
        if not self.last_success:
            self.n_failures_ = getattr(self, "n_failures_", 0) + 1
            if not hasattr(self, "_failures_by_status"):
                self._failures_by_status = Counter()
            self._failures_by_status[str(self.last_status)] += 1
        if (not getattr(self, "_failure_warned", False) and self.n_calls_ >= FAILURE_WARN_MIN_CALLS
                and self.n_failures_ > FAILURE_WARN_RATE * self.n_calls_):
            self._failure_warned = True
            warnings.warn(
                f"{type(self).__name__}: {self.n_failures_} of {self.n_calls_} solves since reset "
                f"failed ({100 * self.failure_rate_:.0f} %), and the fallback input was applied "
                f"each time (statuses of the failed solves: {_status_summary(self.failure_statuses_)}). "
                "Remedies: read failure_statuses_ and last_status; a "
                "shorter horizon or a better-conditioned model (unstable lifted modes make the "
                "condensed QP ill-conditioned over a long horizon), another solver=..., or "
                "on_failure='raise' to stop at the first failure",
                SolverFailureWarning, stacklevel=3)

    def reset(self) -> None:
        """Forget warm starts and plans; call at the start of each episode."""
        self._init_status()

    def __call__(self, x: Any) -> np.ndarray:
        """The input for state ``x``.

        Parameters
        ----------
        x : array_like, (n,)

        Returns
        -------
        ndarray, (m,)
            Always inside the controller's input bounds.

        Raises
        ------
        ShapeError, ValueError
            A state of the wrong size, or with NaN or inf.
        SolverError
            The solver failed and the controller was built with ``on_failure="raise"``.
        """
        t0 = time.perf_counter()
        x = as_1d(x, "state", self.n_state)
        u = self._control(x)
        self.last_solve_time = time.perf_counter() - t0
        self._count()
        return u

    def _control(self, x: np.ndarray) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError

    # ------------------------------------------------------------------ protocol (koopctl.controllers.protocol)
    def sample_functions(self) -> dict[str, Any]:
        """The CasADi Functions one sample calls, by label, in call order (label -> :class:`~koopctl.controllers.protocol.SamplePart`).

        What ``compile=True`` compiles (:func:`~koopctl.controllers.codegen.compile_controller`);
        the labels become :attr:`compiled_parts_`. None by default: a controller without
        Functions cannot be compiled.
        """
        return {}

    def use_compiled(self, calls: dict[str, Any]) -> None:
        """Call these (compiled twins of :meth:`sample_functions`, by label; any subset) instead.

        Raises
        ------
        ValueError
            A label the controller does not publish.
        """
        if calls:
            raise ValueError(f"{type(self).__name__} publishes no sample functions; got {sorted(calls)}")

    def interpreted_parts(self) -> list[str]:
        """Warnings naming per-sample work that can never be compiled (an NLP solver); none by default."""
        return []

    def step_spec(self, name: str = "koopctl_step") -> Any:
        """One control step as one CasADi Function with named ports (:class:`~koopctl.controllers.protocol.StepSpec`).

        What :meth:`export` writes as C.

        Raises
        ------
        NotImplementedError
            The controller (or its mode) has no one-Function step.
        """
        raise NotImplementedError(f"no one-Function step for {type(self).__name__}")

    def export(self, folder: Any, name: str = "koopctl_step") -> Any:
        """Write one control step as self-contained C (source, header, ``main.c``, Makefile, README).

        See :func:`koopctl.controllers.codegen.export_controller`; returns the folder (a Path).
        """
        from .codegen import export_controller

        return export_controller(self, folder, name)


class TimedController:
    """Wrap a controller and record the cost of every call, for benchmarks.

    ``cpu_ms`` holds the thread CPU time of each call (what the computation costs, less
    sensitive to a shared machine) and ``wall_ms`` the controller's own ``last_solve_time``
    (what :func:`koopctl.evaluate` records); everything else (``reset``, ``last_success``, …) is
    the wrapped controller's.

    Parameters
    ----------
    ctrl : Controller
        Any controller following the protocol (state in, input out, ``last_solve_time``).
    """

    def __init__(self, ctrl: Any) -> None:
        self.ctrl = ctrl
        self.cpu_ms: list[float] = []
        self.wall_ms: list[float] = []

    def reset(self) -> None:
        self.ctrl.reset()

    def __call__(self, x: Any) -> np.ndarray:
        t0 = time.thread_time()
        u = self.ctrl(x)
        self.cpu_ms.append(1e3 * (time.thread_time() - t0))
        self.wall_ms.append(1e3 * float(getattr(self.ctrl, "last_solve_time", np.nan)))
        return u

    def __getattr__(self, name: str) -> Any:  # last_success, last_status, last_iterations, ...
        if name == "ctrl":  # (not yet set: during unpickling)
            raise AttributeError(name)
        return getattr(self.ctrl, name)


# ----------------------------------------------------------------------------------- shared checks
def check_model(model: Any) -> KoopmanModel:
    """A fitted :class:`~koopctl.KoopmanModel`, or a clear error."""
    if not isinstance(model, KoopmanModel):
        raise TypeError(f"model must be a fitted koopctl.KoopmanModel, got {type(model).__name__}")
    check_fitted(model, "form_")
    return model


def state_weights(model: KoopmanModel, Q: Any, R: Any, Q_lift: Any = None
                  ) -> tuple[Optional[np.ndarray], Optional[np.ndarray], np.ndarray]:
    """Validate the weights: (Q (n, n) or None, Q_lift (N, N) or None, R (m, m)); exactly one of Q, Q_lift."""
    n, m, N = model.n_state_, model.n_input_, model.n_lift_
    if (Q is None) == (Q_lift is None):
        raise ValueError("give exactly one of Q (a state weight, (n, n)) and Q_lift (a weight in the "
                         "lift, (N, N))")
    Qs = None if Q is None else check_psd(as_square(Q, "Q", n), "Q")
    Ql = None if Q_lift is None else check_psd(as_square(Q_lift, "Q_lift", N), "Q_lift")
    if R is None:
        raise ValueError("R (the input weight, (m, m)) is required")
    Rs = check_psd(as_square(R, "R", m), "R", definite=True)
    return Qs, Ql, Rs


def input_bounds(bounds: Any, m: int) -> tuple[np.ndarray, np.ndarray]:
    """(low, high) of the input u, each (m,); unbounded when ``bounds`` is None."""
    if bounds is None:
        return np.full(m, -np.inf), np.full(m, np.inf)
    return check_bounds(bounds, m, "bounds")


def check_on_failure(on_failure: str) -> str:
    if on_failure not in _ON_FAILURE:
        raise ValueError(f"on_failure must be one of {_ON_FAILURE}, got {on_failure!r}")
    return on_failure


def check_dim(x: np.ndarray, size: int, name: str) -> np.ndarray:
    if x.shape != (size,):
        raise ShapeError(f"{name}: expected ({size},), found {x.shape}")
    return x


def model_functions(model: KoopmanModel) -> dict[str, Any]:
    """The model's CasADi Functions ``lift`` (x -> z), ``step`` ((x, u) -> x_next) and
    ``step_lifted`` ((z, u) -> z_next), on MX.

    These are ``model.to_casadi(ca.MX)``: the same expressions as the SX ``model.to_casadi()``
    (z = Ψ(x) − Ψ(x*), x⁺ = x* + C F(z, u − u0) with F the model form's step), built on MX
    symbols so a network's layers stay whole matrix operations: the step of a neural lift and
    its Jacobian evaluate several times faster on MX than as the scalar SX graph (time
    ``model_functions(model)["step"]`` against ``model.to_casadi()["step"]`` on a DKRC model to
    see it on your machine). They are checked against the SX Functions at the goal and at states
    around it; a dictionary that cannot be written on MX falls back to the SX Functions
    unchanged.
    """
    import casadi as ca

    ref = model.to_casadi()
    n, m = model.n_state_, model.n_input_
    try:
        fns = model.to_casadi(ca.MX)
        rng = np.random.default_rng(0)
        scale = max(1.0, float(np.abs(model.goal_).max()))
        for k in range(4):
            xt = model.goal_ + (0.0 if k == 0 else 0.3 * scale) * rng.standard_normal(n)
            ut = model.u0_ + (0.0 if k == 0 else 0.3) * rng.standard_normal(m)
            a, b = np.array(fns["step"](xt, ut)), np.array(ref["step"](xt, ut))
            za, zb = np.array(fns["lift"](xt)), np.array(ref["lift"](xt))
            tol = 1e-9 * (1.0 + np.abs(b).max() + np.abs(zb).max())
            if np.abs(a - b).max() > tol or np.abs(za - zb).max() > tol:
                raise ValueError("MX and SX model functions disagree")
        return fns
    except Exception:  # noqa: BLE001 - any failure: use the model's own SX Functions
        return ref
