"""Least squares for the lifted model: A, B, u0 and the read-out C. One path for every dictionary."""
from __future__ import annotations

from typing import Any, Optional

import numpy as np
import scipy.linalg

from ._validation import ShapeError

__all__ = ["check_enough_samples", "fit_form", "fit_linear", "goal_weights", "RCOND", "estimate_u0", "estimate_u0_local", "fit_output",
           "controllability_rank"]


#: Rank tolerance of the pseudo-inverse: singular values of the regressors below RCOND times the
#: largest are treated as zero. Gymnasium's observations are float32 (relative resolution 6e-8),
#: so a direction that small is rounding, not data. The case that needs it: a Polynomial(2) lift
#: of the pendulum's (cos θ, sin θ) holds the identity cos² + sin² = 1, so in goal coordinates
#: z_cos² + z_sin² ≈ 0 up to float32 rounding, orders of magnitude below the weakest genuine
#: direction of an RBF lift; kept, that direction gives huge entries in A, and a predicted state
#: slightly off the unit circle steps far away (tests/test_forms.py shows both).
RCOND = 1e-7


def check_enough_samples(n_samples: int, form: Any) -> None:
    """Refuse a fit with fewer transitions than the form has regressors (plus one).

    With fewer samples than unknowns per output the least squares has a whole space of exact
    fits: it interpolates the data and says nothing about the dynamics, and the minimum-norm
    answer it returns is an artefact of the pseudo-inverse.

    Raises
    ------
    ShapeError
        Naming the counts and the two remedies: more transitions, or a smaller lift (or the
        linear form, which has N + m regressors instead of (m + 1) N + m).
    """
    need = form.n_regressors + 1
    if n_samples < need:
        smaller = (" or the linear form" if form.name != "linear" else "")
        raise ShapeError(
            f"too few samples for the lift size: {n_samples} transitions for a {form.name} model "
            f"with N={form.n_lift} lifted features and m={form.n_input} inputs, which has "
            f"{form.n_regressors} regressors (need at least {need} transitions). Collect more "
            f"transitions (kc.collect with more episodes or steps) or use a smaller dictionary "
            f"(fewer RBF centres, a lower polynomial degree{smaller})."
        )


def _lstsq(G: np.ndarray, Y: np.ndarray, ridge: float, rcond: Optional[float] = RCOND) -> np.ndarray:
    """argmin_W ‖G W − Y‖² + ridge ‖W‖²: the truncated pseudo-inverse (relative cutoff ``rcond``)
    when ridge is 0, the regularised normal equations otherwise."""
    if ridge < 0:
        raise ValueError(f"ridge must be >= 0, got {ridge}")
    if ridge == 0:
        W, *_ = scipy.linalg.lstsq(G, Y, cond=rcond, lapack_driver="gelsd")
        return W
    k = G.shape[1]
    return scipy.linalg.solve(G.T @ G + ridge * np.eye(k), G.T @ Y, assume_a="pos")


def fit_form(
    form: Any, Z: np.ndarray, V: np.ndarray, Z_next: np.ndarray, ridge: float = 0.0,
    weights: Optional[np.ndarray] = None, rcond: Optional[float] = RCOND,
) -> dict[str, np.ndarray]:
    """Fit a model form's parameters to z_{t+1} ≈ F(z_t, v_t) by (weighted) least squares.

    Every form is linear in its parameters, z⁺ = Wᵀ g(z, v), so this is one least-squares
    problem on the form's regressors G = g(Z, V) (``[z, v]`` linear, ``[z, v, v ⊗ z]``
    bilinear): the paper's ``[A, B] = z_{t+1} [z_t; U]ᵀ ([z_t; U][z_t; U]ᵀ)†`` for the linear
    form, a minimum-norm solution when the regressors are rank deficient. With ``weights`` it
    minimises Σ_t w_t ‖z_{t+1} − F(z_t, v_t)‖² (rows scaled by √w_t).

    Parameters
    ----------
    form : koopctl.forms.ModelForm
        The form (its sizes must match Z and V); its parameters are not changed.
    Z : ndarray, (n_samples, N)
    V : ndarray, (n_samples, m)
    Z_next : ndarray, (n_samples, N)
    ridge : float
        Tikhonov weight; 0 gives the (truncated) pseudo-inverse solution.
    weights : ndarray, (n_samples,), optional
        Non-negative sample weights (see :func:`goal_weights`); None weighs every sample 1.
    rcond : float, optional
        Relative singular-value cutoff of the pseudo-inverse (ridge 0); see :data:`RCOND`.
        None uses LAPACK's machine-precision default.

    Returns
    -------
    dict of ndarray
        The form's named parameters (``A``, ``B`` and, bilinear, ``H`` (m, N, N)).
    """
    if not (Z.shape[0] == V.shape[0] == Z_next.shape[0]) or Z.shape[1] != Z_next.shape[1]:
        raise ShapeError(f"fit_form: inconsistent shapes Z {Z.shape}, V {V.shape}, Z_next {Z_next.shape}")
    if Z.shape[1] != form.n_lift or V.shape[1] != form.n_input:
        raise ShapeError(f"fit_form: the {form.name} form is for N={form.n_lift}, m={form.n_input}; "
                         f"found Z {Z.shape}, V {V.shape}")
    check_enough_samples(Z.shape[0], form)
    G, Y = form.regressors(Z, V), Z_next
    if weights is not None:
        w = np.asarray(weights, dtype=float).reshape(-1)
        if w.size != Z.shape[0]:
            raise ShapeError(f"fit_form: {w.size} weights for {Z.shape[0]} samples")
        if not (np.all(np.isfinite(w)) and np.all(w >= 0) and w.sum() > 0):
            raise ValueError("fit_form: weights must be finite, non-negative and not all zero")
        sw = np.sqrt(w / w.mean())[:, None]
        G, Y = G * sw, Y * sw
    return form.split(_lstsq(G, Y, ridge, rcond))


def fit_linear(
    Z: np.ndarray, V: np.ndarray, Z_next: np.ndarray, ridge: float = 0.0,
    weights: Optional[np.ndarray] = None, rcond: Optional[float] = RCOND,
) -> tuple[np.ndarray, np.ndarray]:
    """Fit z_{t+1} ≈ A z_t + B v_t: :func:`fit_form` with the linear form.

    Parameters
    ----------
    Z, V, Z_next, ridge, weights, rcond
        As for :func:`fit_form`.

    Returns
    -------
    A : ndarray, (N, N)
    B : ndarray, (N, m)
    """
    from .forms import LinearForm

    if Z.ndim != 2 or V.ndim != 2:
        raise ShapeError(f"fit_linear: Z and V must be 2-D, found {Z.shape}, {V.shape}")
    p = fit_form(LinearForm(Z.shape[1], V.shape[1]), Z, V, Z_next, ridge, weights, rcond)
    return p["A"], p["B"]


def goal_weights(
    X: np.ndarray, goal: np.ndarray, scale: np.ndarray, width: float, floor: float = 1e-3
) -> np.ndarray:
    """Sample weights that concentrate a fit on the states near the goal.

    ``w_t = floor + exp(−½ d_t² / width²)`` with d_t the distance of x_t from the goal in units of
    ``scale`` (each coordinate's standard deviation over the data). A finite lift with a constant
    B cannot be right everywhere (on the pendulum the torque turns sin θ one way at the top and
    the other way at the bottom); these weights decide where it is right: around the goal, where
    a linear controller works.

    Parameters
    ----------
    X : ndarray, (n_samples, n)
    goal : ndarray, (n,)
    scale : ndarray, (n,)
        Positive per-coordinate scale.
    width : float
        Width of the Gaussian, in units of ``scale``; > 0.
    floor : float
        Weight every sample keeps, >= 0 (keeps the far states from being ignored entirely).

    Returns
    -------
    ndarray, (n_samples,)
    """
    if not width > 0:
        raise ValueError(f"goal width must be positive, got {width}")
    if not floor >= 0:
        raise ValueError(f"weight floor must be >= 0, got {floor}")
    scale = np.asarray(scale, dtype=float)
    if np.any(scale <= 0):
        raise ValueError("goal_weights: scale must be positive")
    d2 = (((np.asarray(X) - goal) / scale) ** 2).sum(axis=1)
    return floor + np.exp(-0.5 * d2 / width**2)


def estimate_u0(
    Z: np.ndarray,
    U: np.ndarray,
    Z_next: np.ndarray,
    ridge: float = 0.0,
    C: Optional[np.ndarray] = None,
) -> np.ndarray:
    """The constant input u0 that holds the goal z = 0 at rest.

    Fits z_{t+1} ≈ A z_t + B u_t + c. Without ``C`` it returns the least-squares u0 with
    B u0 + c ≈ 0 in the lift, ``u0 = −B† c``; with a read-out ``C`` it asks that the *state*
    stays at the goal, C (B u0 + c) ≈ 0, i.e. ``u0 = −(C B)† C c`` — which ignores drift in
    lifted coordinates that the read-out does not see (an RBF of a linear system, say).

    Returns
    -------
    ndarray, (m,)
    """
    n = Z.shape[0]
    N, m = Z.shape[1], U.shape[1]
    W = _lstsq(np.hstack([Z, U, np.ones((n, 1))]), Z_next, ridge)
    B, c = W[N: N + m].T, W[N + m]
    if C is None:
        return -np.linalg.pinv(B) @ c
    return -np.linalg.pinv(C @ B) @ (C @ c)


def estimate_u0_local(
    X: np.ndarray, U: np.ndarray, Y: np.ndarray, goal: np.ndarray, fraction: float = 0.1
) -> np.ndarray:
    """The input that holds the goal, from the transitions that start nearest to it.

    Fits the local affine model x_{t+1} − x* ≈ F (x_t − x*) + G u_t + c on the ``fraction`` of
    transitions whose start is nearest to the goal (distances in units of each coordinate's
    standard deviation) and returns ``u0 = −G† c``: the input for which the goal is a fixed
    point of that model. Unlike an intercept in the lift, it is not biased by how well the
    lift fits far from the goal.

    Parameters
    ----------
    X, Y : ndarray, (n_samples, n)
        States and successor states.
    U : ndarray, (n_samples, m)
    goal : ndarray, (n,)
    fraction : float
        Share of the transitions used, in (0, 1]; at least n + m + 1 of them.

    Returns
    -------
    ndarray, (m,)
    """
    if not 0 < fraction <= 1:
        raise ValueError(f"fraction must be in (0, 1], got {fraction}")
    n, m = X.shape[1], U.shape[1]
    k = min(X.shape[0], max(int(np.ceil(fraction * X.shape[0])), 4 * (n + m + 1)))
    scale = X.std(axis=0)
    scale = np.where(scale > 0, scale, 1.0)
    d = (((X - goal) / scale) ** 2).sum(axis=1)
    near = np.argsort(d, kind="stable")[:k]
    G = np.hstack([X[near] - goal, U[near], np.ones((k, 1))])
    W = _lstsq(G, Y[near] - goal, 0.0)
    Gu, c = W[n: n + m].T, W[n + m]
    return -np.linalg.pinv(Gu) @ c


def fit_output(Phi: np.ndarray, E: np.ndarray, phi_goal: np.ndarray) -> np.ndarray:
    """Equality-constrained least squares for the read-out: min ‖E − Φ Cᵀ‖ s.t. C φ* = 0.

    Solved in the null space of φ*ᵀ: every row of C is written as ``N w`` with the columns of
    ``N`` an orthonormal basis of {c : cᵀφ* = 0}, which makes the constraint hold to round-off.

    Parameters
    ----------
    Phi : ndarray, (n_samples, K)
        Regressors (lifted states).
    E : ndarray, (n_samples, n)
        Targets (states, shifted so that the goal is 0).
    phi_goal : ndarray, (K,)
        The lifted goal φ*.

    Returns
    -------
    C : ndarray, (n, K)
    """
    phi_goal = np.asarray(phi_goal, dtype=float).reshape(-1)
    if Phi.shape[1] != phi_goal.size or Phi.shape[0] != E.shape[0]:
        raise ShapeError(f"fit_output: inconsistent shapes Phi {Phi.shape}, E {E.shape}, phi* {phi_goal.shape}")
    if np.linalg.norm(phi_goal) == 0:
        W = _lstsq(Phi, E, 0.0)
        return W.T
    Nb = scipy.linalg.null_space(phi_goal[None, :])
    W = _lstsq(Phi @ Nb, E, 0.0)
    return (Nb @ W).T


def controllability_rank(A: np.ndarray, B: np.ndarray, tol: Optional[float] = None) -> int:
    """Dimension of the controllable subspace of (A, B).

    Built as an orthonormal Krylov basis of [B, AB, A²B, …] with re-orthogonalisation, which
    stays well conditioned where the raw controllability matrix (powers of A up to N−1) does
    not; equal to ``rank(ctrb(A, B))`` when that is computable.

    Parameters
    ----------
    A : ndarray, (N, N)
    B : ndarray, (N, m)
    tol : float, optional
        Relative threshold for a new direction; ``N * eps * 1e3`` by default.
    """
    N = A.shape[0]
    if A.shape != (N, N) or B.shape[0] != N:
        raise ShapeError(f"controllability_rank: A {A.shape} and B {B.shape} do not fit")
    tol = N * np.finfo(float).eps * 1e3 if tol is None else tol
    scale = max(np.linalg.norm(B), 1e-300)
    basis = np.zeros((N, 0))
    block = B / scale
    for _ in range(N):
        new = []
        for v in block.T:
            w = v - basis @ (basis.T @ v)
            w = w - basis @ (basis.T @ w)
            for q in new:
                w = w - q * (q @ w)
            nw = np.linalg.norm(w)
            if nw > tol * max(1.0, np.linalg.norm(v)):
                new.append(w / nw)
        if not new:
            break
        Q = np.array(new).T
        basis = np.hstack([basis, Q])
        if basis.shape[1] >= N:
            break
        block = A @ Q
    return int(min(basis.shape[1], N))
