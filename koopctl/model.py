"""KoopmanModel: a lift, the lifted step z⁺ = F(z, u − u0) of a model form, and the read-out C."""
from __future__ import annotations

import copy
import os
from pathlib import Path
from typing import Any, Optional

import casadi as ca
import numpy as np

from ._validation import ShapeError, as_1d, as_2d, check_fitted
from .data import Dataset
from .dictionaries.base import Dictionary
from .forms import FORM_REGISTRY, make_form
from .io import register_model_class, save_model
from .regression import (check_enough_samples, controllability_rank, estimate_u0, estimate_u0_local, fit_form, fit_output,
                         goal_weights)

__all__ = ["KoopmanModel"]


@register_model_class
class KoopmanModel:
    """A Koopman model for control in the paper's goal-shifted coordinates.

    With a lift Ψ and a goal x*, the model works in z = Ψ(x) − Ψ(x*) and v = u − u0:

        z_{t+1} = F(z_t, v_t),        x_t ≈ x* + C z_t,

    with F given by the model form (:mod:`koopctl.forms`): ``"linear"`` (the paper's
    F = A z + B v) or ``"bilinear"`` (F = A z + B v + Σᵢ vᵢ Hᵢ z, the Koopman form of a
    control-affine system, whose input matrix B + [H₁z, …, H_m z] depends on the state; at the
    goal it is B). The form's parameters come from one least-squares fit on the training
    transitions (:func:`koopctl.regression.fit_form`), u0 (the input that holds the
    goal) is estimated from the same data unless given (by default from a local affine model
    of the transitions nearest the goal, see :func:`koopctl.regression.estimate_u0_local`), and C solves the paper's constrained
    read-out problem min Σ‖(x_t − x*) − C Ψ(x_t) − c‖ s.t. C Ψ(x*) + c = 0 (the constant c
    lets the read-out be exact when the lift contains the state), which is the same as
    x_t − x* ≈ C z_t.

    Parameters
    ----------
    dictionary : Dictionary
        The lift: ``Identity()`` (DMD), ``Polynomial(...)``, ``RBF(...)`` (EDMD) or a trained
        neural lift (DKRC; see :class:`koopctl.DKRC`). :meth:`fit` fits a copy
        (:attr:`dictionary_`) and leaves this object as it was given, so two models built from
        one dictionary object stay independent.
    ridge : float
        Tikhonov weight in the least squares for the form's parameters; 0 is the pseudo-inverse
        with the rank tolerance :data:`koopctl.regression.RCOND`.
    u0 : None, "local", "lift" or array_like (m,)
        How u0 is found: ``None``/``"local"`` (default) from the transitions nearest the goal;
        ``"lift"`` from an intercept in the lifted regression, the one for which the read-out
        of the drift at the goal vanishes (:func:`koopctl.regression.estimate_u0`); an array
        fixes it (DKRC passes its trained constant).
    goal_width : float, optional
        Weigh the A, B least squares towards the goal: transition t gets the weight
        ``weight_floor + exp(−½ d_t² / goal_width²)``, d_t the distance of x_t from x* in units of
        each state coordinate's standard deviation (:func:`koopctl.regression.goal_weights`).
        None (default) weighs every transition alike. A finite lift with a constant B is
        right on average over the data; a linear controller needs it right near the goal (on
        Pendulum-v1 the unweighted fit gets the sign of the torque's effect wrong at the top,
        where the data is thin; see the README).
    weight_floor : float
        The weight every transition keeps when ``goal_width`` is given.
    form : str
        The model form, a name of :data:`koopctl.forms.FORM_REGISTRY`: ``"linear"`` (default)
        or ``"bilinear"``.

    Attributes
    ----------
    form_ : koopctl.forms.ModelForm
        The fitted form: the lifted step as a CasADi expression, its numpy evaluation and its
        Jacobians (controllers use these, never ``A_`` and ``B_`` by name).
    dictionary_ : Dictionary
        The fitted copy of ``dictionary``.
    A_ : ndarray, (N, N)
    B_ : ndarray, (N, m)
        ∂z⁺/∂z and ∂z⁺/∂v at the goal (z = 0, v = 0), for every form.
    H_ : ndarray, (m, N, N) or None
        The bilinear terms (None for the linear form).
    C_ : ndarray, (n, N)
    u0_ : ndarray, (m,)
    goal_ : ndarray, (n,)
    psi_goal_ : ndarray, (N,)
        Ψ(x*).
    n_state_, n_input_, n_lift_ : int
    dt_ : float or None
        Sample time, from the data set's environment when known.
    fit_info_ : dict
        Training diagnostics: number of transitions, one-step residual RMS in the lift and in the
        state, controllability rank, and the raw constrained read-out ``C_aug`` ([C, c]).
    meta_ : dict
        Provenance (environment, seed, data collection) carried into saved models.
    """

    def __init__(self, dictionary: Dictionary, ridge: float = 0.0, u0: Any = None,
                 goal_width: Optional[float] = None, weight_floor: float = 1e-3,
                 form: str = "linear") -> None:
        self.dictionary = dictionary
        self.ridge = ridge
        self.u0 = u0
        self.goal_width = goal_width
        self.weight_floor = weight_floor
        self.form = form

    # ------------------------------------------------------------------ fitting
    def fit(self, data: Dataset, goal: Any, meta: Optional[dict[str, Any]] = None) -> "KoopmanModel":
        """Fit the lifted linear model to the transitions of ``data``.

        Parameters
        ----------
        data : Dataset
            Training trajectories.
        goal : array_like, (n,)
            The goal state x*, the origin of the lifted coordinates.
        meta : dict, optional
            Extra provenance stored with the model.

        Returns
        -------
        self

        Raises
        ------
        ShapeError
            A goal of the wrong width, or fewer transitions than the regression needs.
        """
        if not isinstance(data, Dataset):
            raise TypeError(f"data must be a koopctl.Dataset, got {type(data).__name__}")
        if not isinstance(self.dictionary, Dictionary):
            raise TypeError(f"dictionary must be a koopctl Dictionary, got {type(self.dictionary).__name__}")
        if self.ridge < 0:
            raise ValueError(f"ridge must be >= 0, got {self.ridge}")
        if not isinstance(self.form, str) or self.form not in FORM_REGISTRY:
            raise ValueError(f"unknown model form {self.form!r}; known forms: "
                             f"{', '.join(sorted(FORM_REGISTRY))}")
        n, m = data.n_state, data.n_input
        goal = as_1d(goal, "goal", size=n)
        X, U, Y = data.snapshots()
        Xs = np.vstack(data.states)
        dictionary = copy.deepcopy(self.dictionary)  # scikit-learn's clone: the given one stays as is
        dictionary.fit(Xs)
        N = dictionary.n_lift_
        form = make_form(self.form, N, m)
        check_enough_samples(X.shape[0], form)
        psi_goal = dictionary.transform(goal[None, :])[0]
        Z = dictionary.transform(X) - psi_goal
        Zn = dictionary.transform(Y) - psi_goal
        # read-out on every state of the data, with an intercept (see class notes)
        Psi = dictionary.transform(Xs)
        C_aug = fit_output(np.hstack([Psi, np.ones((Psi.shape[0], 1))]), Xs - goal,
                           np.append(psi_goal, 1.0))
        C = C_aug[:, :N].copy()
        if self.u0 is None or (isinstance(self.u0, str) and self.u0 == "local"):
            u0 = estimate_u0_local(X, U, Y, goal)
        elif isinstance(self.u0, str) and self.u0 == "lift":
            u0 = estimate_u0(Z, U, Zn, self.ridge, C=C)
        elif isinstance(self.u0, str):
            raise ValueError(f"u0 must be None, 'local', 'lift' or an array, got {self.u0!r}")
        else:
            u0 = as_1d(self.u0, "u0", size=m)
        weights = None
        if self.goal_width is not None:
            sd = Xs.std(axis=0)
            weights = goal_weights(X, goal, np.where(sd > 0, sd, 1.0), self.goal_width,
                                   self.weight_floor)
        form.set_params(fit_form(form, Z, U - u0, Zn, self.ridge, weights=weights))
        self.dictionary_, self.form_ = dictionary, form
        self.C_ = C
        self.u0_, self.goal_, self.psi_goal_ = u0, goal, psi_goal
        self.n_state_, self.n_input_, self.n_lift_ = n, m, N
        env = data.meta.get("env") or {}
        self.dt_ = None if env.get("dt") is None else float(env["dt"])
        A, B = self.A_, self.B_
        Zp = form.step(Z, U - u0)
        res = Zn - Zp
        res_x = Y - (goal + Zp @ self.C_.T)
        self.fit_info_ = {
            "n_transitions": int(X.shape[0]),
            "residual_rms_lift": float(np.sqrt(np.mean(res**2))),
            "residual_rms_state": float(np.sqrt(np.mean(res_x**2))),
            "readout_rms": float(np.sqrt(np.mean((Xs - goal - (Psi - psi_goal) @ self.C_.T) ** 2))),
            "controllability_rank": controllability_rank(A, B),
            "form": self.form,
            "n_regressors": form.n_regressors,
            "goal_width": self.goal_width,
            "weight_floor": self.weight_floor if self.goal_width is not None else None,
            "effective_samples": (None if weights is None
                                  else float(weights.sum() ** 2 / (weights**2).sum())),
            "C_aug": C_aug,
        }
        self.meta_ = {k: v for k, v in data.meta.items() if k in ("env", "seed", "policy", "start",
                                                                   "episodes", "steps", "state_names",
                                                                   "input_names")}
        self.meta_["n_transitions"] = int(X.shape[0])
        self.meta_.update(meta or {})
        return self

    def _check_fitted(self) -> None:
        check_fitted(self, "form_")

    # ------------------------------------------------------------------ the form's parameters
    @property
    def A_(self) -> np.ndarray:
        """∂z⁺/∂z at the goal, (N, N): the form's A."""
        return self._form_param("A")

    @property
    def B_(self) -> np.ndarray:
        """∂z⁺/∂v at the goal, (N, m): the form's B."""
        return self._form_param("B")

    @property
    def H_(self) -> Optional[np.ndarray]:
        """The bilinear terms (m, N, N), or None for a form without them."""
        self._check_fitted()
        return self.form_.params_.get("H")

    def _form_param(self, name: str) -> np.ndarray:
        self._check_fitted()
        return self.form_.params_[name]

    @property
    def is_linear(self) -> bool:
        """Whether the lifted step is linear in (z, v), so that linear MPC on it is exact."""
        self._check_fitted()
        return self.form_.is_linear

    def equilibrium_linearisation(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (N, N), B (N, m)): the lifted step's Jacobians at the goal (z = 0, u = u0).

        What LQR and the DARE terminal weights use; for the linear and bilinear forms these are
        the fitted A and B.
        """
        self._check_fitted()
        return self.form_.equilibrium_linearisation()

    def lift_jacobian(self, x: Any = None) -> np.ndarray:
        """J_Ψ = ∂Ψ/∂x (N, n) at the state ``x`` (n,), the goal by default (CasADi's Jacobian)."""
        self._check_fitted()
        x = self.goal_ if x is None else as_1d(x, "x", size=self.n_state_)
        xs = ca.SX.sym("x", self.n_state_)
        jac = ca.Function("lift_jacobian", [xs], [ca.jacobian(self.dictionary_.casadi(xs), xs)])
        return np.array(jac(x), dtype=float).reshape(self.n_lift_, self.n_state_)

    def state_linearisation(self) -> tuple[np.ndarray, np.ndarray]:
        """(A_x (n, n), B_x (n, m)): the Jacobians of the step through the lift at the goal.

        The model's one-step map on states, x⁺ = x* + C F(Ψ(x) − Ψ(x*), u − u0) (what
        :meth:`step` evaluates), differentiated at (x*, u0): A_x = C A J_Ψ and B_x = C B with
        (A, B) from :meth:`equilibrium_linearisation` and J_Ψ from :meth:`lift_jacobian`. A
        feedback v = −K z(x) gives the state closed loop A_x − B_x K J_Ψ to first order; a
        lifted (A, B) that does not map the lift's tangent directions J_Ψ onto themselves (its
        features do not follow Ψ(x⁺)) can be stable in z while this is not (see
        :class:`koopctl.LQR`).
        """
        A, B = self.equilibrium_linearisation()
        J = self.lift_jacobian()
        return self.C_ @ A @ J, self.C_ @ B

    def linearise(self, Z: Any, U: Any) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians of the lifted step along rows (z_k, u_k): A_k = ∂z⁺/∂z, B_k = ∂z⁺/∂u.

        Parameters
        ----------
        Z : array_like, (k, N)
            Lifted states (goal-shifted).
        U : array_like, (k, m)
            Inputs u (not v).

        Returns
        -------
        A_k : ndarray, (k, N, N)
        B_k : ndarray, (k, N, m)
            For the bilinear form A_k = A + Σᵢ vᵢ Hᵢ and B_k = B + [H₁z_k, …, H_m z_k].
        """
        self._check_fitted()
        Zr, _ = self._rows(Z, "Z", self.n_lift_)
        Ur, _ = self._rows(U, "U", self.n_input_)
        if Ur.shape[0] != Zr.shape[0]:
            raise ShapeError(f"Z has {Zr.shape[0]} rows but U has {Ur.shape[0]}")
        return self.form_.linearise(Zr, Ur - self.u0_)

    # ------------------------------------------------------------------ evaluation
    def _rows(self, X: Any, name: str, width: int) -> tuple[np.ndarray, bool]:
        arr = np.asarray(X, dtype=float)
        single = arr.ndim == 1
        return as_2d(arr[None, :] if single else arr, name, n_cols=width), single

    def lift(self, X: Any) -> np.ndarray:
        """Goal-shifted lifted coordinates z = Ψ(x) − Ψ(x*).

        Parameters
        ----------
        X : array_like, (n_samples, n) or (n,)

        Returns
        -------
        ndarray, (n_samples, N) (or (N,) for a single state)
        """
        self._check_fitted()
        Xr, single = self._rows(X, "X", self.n_state_)
        Z = self.dictionary_.transform(Xr) - self.psi_goal_
        return Z[0] if single else Z

    def output(self, Z: Any) -> np.ndarray:
        """The state read out of lifted coordinates: x = x* + C z. (n_samples, N) -> (n_samples, n)."""
        self._check_fitted()
        Zr, single = self._rows(Z, "Z", self.n_lift_)
        Xo = self.goal_ + Zr @ self.C_.T
        return Xo[0] if single else Xo

    def step_lifted(self, Z: Any, U: Any) -> np.ndarray:
        """One lifted step z⁺ = F(z, u − u0) (the form's). Z (k, N), U (k, m) -> (k, N)."""
        self._check_fitted()
        Zr, single = self._rows(Z, "Z", self.n_lift_)
        Ur, _ = self._rows(U, "U", self.n_input_)
        if Ur.shape[0] != Zr.shape[0]:
            raise ShapeError(f"Z has {Zr.shape[0]} rows but U has {Ur.shape[0]}")
        Zn = self.form_.step(Zr, Ur - self.u0_)
        return Zn[0] if single else Zn

    def step(self, X: Any, U: Any) -> np.ndarray:
        """One step through the lift, x⁺ = x* + C F(z(x), u − u0). X (k, n), U (k, m) -> (k, n)."""
        return self.output(self.step_lifted(self.lift(X), U))

    def predict(self, x0: Any, U: Any) -> np.ndarray:
        """Multi-step prediction rolled forward in the lift from one state.

        Parameters
        ----------
        x0 : array_like, (n,)
        U : array_like, (L, m)

        Returns
        -------
        ndarray, (L + 1, n)
            Row 0 is ``x0``; row k is x* + C z_k with z_{k+1} = F(z_k, u_k − u0).
        """
        self._check_fitted()
        x0 = as_1d(x0, "x0", size=self.n_state_)
        U = np.asarray(U, dtype=float)
        if U.ndim == 1 and self.n_input_ == 1:
            U = U[:, None]
        U = as_2d(U, "U", n_cols=self.n_input_)
        Zs = self.form_.rollout(self.lift(x0), U - self.u0_)
        return np.vstack([x0, self.goal_ + Zs @ self.C_.T])

    # ------------------------------------------------------------------ analysis
    def eigen(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Eigen-decomposition of A (the drift, ∂z⁺/∂z at the goal), sorted by decreasing modulus.

        Returns
        -------
        eigenvalues : ndarray, (N,) complex
        right : ndarray, (N, N) complex
            Column i is a right eigenvector: A v_i = λ_i v_i.
        left : ndarray, (N, N) complex
            Column i is the matching left eigenvector: w_iᴴ A = λ_i w_iᴴ, scaled so w_iᴴ v_i = 1.
        """
        self._check_fitted()
        import scipy.linalg

        lam, W, V = scipy.linalg.eig(self.A_, left=True, right=True)
        order = np.argsort(-np.abs(lam), kind="stable")
        lam, W, V = lam[order], W[:, order], V[:, order]
        scale = np.einsum("ij,ij->j", W.conj(), V)
        W = W / scale.conj()
        return lam, V, W

    def eigenfunctions(self, X: Any) -> np.ndarray:
        """Koopman eigenfunctions φ_i(x) = w_iᴴ z(x) on states X, in the order of :meth:`eigen`.

        For the uncontrolled part of the model, φ_i(x⁺) ≈ λ_i φ_i(x).

        Returns
        -------
        ndarray, (n_samples, N) complex
        """
        _, _, W = self.eigen()
        return self.lift(X) @ W.conj()

    def controllability_rank(self) -> int:
        """Dimension of the controllable subspace of (A, B), the linearisation at the goal."""
        self._check_fitted()
        return controllability_rank(self.A_, self.B_)

    # ------------------------------------------------------------------ CasADi
    def to_casadi(self, symbol: Any = ca.SX) -> dict[str, ca.Function]:
        """The model as named CasADi Functions (column vectors: CasADi's convention).

        Parameters
        ----------
        symbol : casadi.SX or casadi.MX
            The symbol type. MX keeps a network's layers whole matrix operations, which evaluate
            and differentiate several times faster than the scalar SX graph.

        Returns
        -------
        dict
            ``lift``: x (n) -> z (N); ``step_lifted``: (z, u) -> z_next, the form's step;
            ``output``: z -> x; ``step``: (x, u) -> x_next, the step through the lift.
        """
        self._check_fitted()
        n, m, N = self.n_state_, self.n_input_, self.n_lift_
        x = symbol.sym("x", n)
        z = symbol.sym("z", N)
        u = symbol.sym("u", m)
        C = ca.DM(self.C_)
        u0, goal, psi_goal = ca.DM(self.u0_), ca.DM(self.goal_), ca.DM(self.psi_goal_)
        z_of_x = self.dictionary_.casadi(x) - psi_goal
        lift = ca.Function("lift", [x], [z_of_x], ["x"], ["z"])
        step_lifted = ca.Function("step_lifted", [z, u], [self.form_.casadi_step(z, u - u0)],
                                  ["z", "u"], ["z_next"])
        output = ca.Function("output", [z], [goal + ca.mtimes(C, z)], ["z"], ["x"])
        x_next = goal + ca.mtimes(C, self.form_.casadi_step(z_of_x, u - u0))
        step = ca.Function("step", [x, u], [x_next], ["x", "u"], ["x_next"])
        return {"lift": lift, "step_lifted": step_lifted, "output": output, "step": step}

    # ------------------------------------------------------------------ persistence
    def save(self, path: str | os.PathLike) -> Path:
        """Save as a self-describing folder (``model.json`` + ``arrays.npz``); see :func:`koopctl.load`."""
        return save_model(self, path)

    def __repr__(self) -> str:
        form = "" if self.form == "linear" else f", form={self.form!r}"
        if self.__dict__.get("form_") is None:
            return f"KoopmanModel({self.dictionary!r}{form}, not fitted)"
        return (f"KoopmanModel({self.dictionary!r}{form}, n={self.n_state_}, m={self.n_input_}, "
                f"N={self.n_lift_})")
