"""The model-form interface: how the lifted step depends on z and v, written once in CasADi.

A form is linear in its parameters: the lifted step is z⁺ = Wᵀ g(z, v) with g the form's
regressors (a column of the CasADi symbols z and v) and W the stacked parameter matrix that the
one least-squares path (:func:`koopctl.regression.fit_form`) fits. Everything else derives from
the CasADi expression :meth:`ModelForm.casadi_step`: the numpy evaluation, multi-step rollouts,
the Jacobians (A_k, B_k) along a trajectory, and the equilibrium linearisation controllers use.
A new form is one subclass (``name``, the regressor blocks, the parameter layout) plus nothing
else: subclasses register themselves in :data:`FORM_REGISTRY`.
"""
from __future__ import annotations

from typing import Any, Callable, ClassVar, Optional, Sequence

import casadi as ca
import numpy as np

from .._validation import NotFittedError, ShapeError

__all__ = ["ModelForm", "FORM_REGISTRY", "make_form"]

#: Every model form, by name (``KoopmanModel(form=name)``).
FORM_REGISTRY: dict[str, type["ModelForm"]] = {}


class ModelForm:
    """The lifted step z⁺ = F(z, v) of a Koopman model, linear in its parameters.

    Subclasses give ``name``, :meth:`regressor_blocks` (the columns of g(z, v), for numpy,
    torch or CasADi alike) and :meth:`param_layout` (how the rows of the stacked parameter
    matrix W split into named arrays). The parameters are set by :meth:`set_params` (from a
    least-squares fit or a saved model); the form then evaluates itself.

    Parameters
    ----------
    n_lift : int
        N, the width of z.
    n_input : int
        m, the width of v.

    Attributes
    ----------
    params_ : dict of ndarray
        The named parameter arrays (e.g. ``A`` (N, N), ``B`` (N, m), ``H`` (m, N, N)).
    """

    name: ClassVar[str] = "form"

    def __init_subclass__(cls, **kwargs: Any) -> None:
        super().__init_subclass__(**kwargs)
        FORM_REGISTRY[cls.name] = cls

    def __init__(self, n_lift: int, n_input: int) -> None:
        if int(n_lift) < 1:
            raise ValueError(f"a model form needs a lift of at least one function, got n_lift = {n_lift}; "
                             "check the dictionary (its n_features on the data's state width)")
        if int(n_input) < 1:
            raise ValueError(f"a model form needs at least one input, got n_input = {n_input}; koopctl "
                             "models controlled systems: pass the inputs U with shape (k, m), m >= 1 "
                             "(an environment needs a Box action space)")
        self.n_lift, self.n_input = int(n_lift), int(n_input)
        self.params_: Optional[dict[str, np.ndarray]] = None
        self._functions: dict[str, ca.Function] = {}

    # ------------------------------------------------------------------ contract for subclasses
    def regressor_blocks(self, Z: Any, V: Any) -> list[Any]:  # pragma: no cover - abstract
        """The blocks of g(z, v): rows of samples (numpy/torch (k, ·)) or one CasADi column."""
        raise NotImplementedError

    def param_layout(self) -> list[tuple[str, tuple[int, ...]]]:  # pragma: no cover - abstract
        """(name, shape) of each parameter array, in the order of the regressor blocks."""
        raise NotImplementedError

    # ------------------------------------------------------------------ regression side
    @property
    def n_regressors(self) -> int:
        """Length of g(z, v): the number of rows of W."""
        return sum(int(np.prod(s)) // self.n_lift for _, s in self.param_layout())

    def regressors(self, Z: Any, V: Any,
                   concatenate: Callable[[Sequence[Any]], Any] = lambda b: np.concatenate(b, axis=1)
                   ) -> Any:
        """The regressor matrix G (k, p) of samples Z (k, N), V (k, m): z⁺ ≈ G W row by row.

        ``concatenate`` joins the blocks along the columns (numpy by default; DKRC passes
        ``torch.cat(..., dim=1)`` to fit the same form inside its differentiable loss).
        """
        return concatenate(self.regressor_blocks(Z, V))

    def split(self, W: Any) -> dict[str, Any]:
        """Named parameter arrays from the stacked W (p, N) (numpy or torch)."""
        N = self.n_lift
        out, row = {}, 0
        for name, shape in self.param_layout():
            rows = int(np.prod(shape)) // N
            block = W[row: row + rows]
            row += rows
            if len(shape) == 2:
                P = block.T  # (rows, N) -> (N, rows)
            else:  # (k, N, N): block rows k*N + j hold the coefficient of z_j times input k
                P = block.reshape(shape[0], N, N).swapaxes(1, 2)
            # numpy: an array of its own, not a view of W; torch: the view (gradients flow)
            out[name] = P.copy() if isinstance(P, np.ndarray) else P
        return out

    def stack(self, params: Optional[dict[str, np.ndarray]] = None) -> np.ndarray:
        """The inverse of :meth:`split`: W (p, N) from named arrays (default: the form's own)."""
        params = self._params() if params is None else params
        blocks = []
        for name, shape in self.param_layout():
            P = np.asarray(params[name], dtype=float)
            blocks.append(P.T if len(shape) == 2 else P.swapaxes(1, 2).reshape(-1, self.n_lift))
        return np.vstack(blocks)

    def set_params(self, params: dict[str, Any]) -> "ModelForm":
        """Set the parameter arrays, each checked against :meth:`param_layout`; return self."""
        layout = dict(self.param_layout())
        unknown = sorted(set(params) - set(layout))
        missing = sorted(set(layout) - set(params))
        if unknown or missing:
            raise ShapeError(f"{self.name} form: parameters {sorted(layout)} expected; "
                             f"missing {missing}, unknown {unknown}")
        out = {}
        for name, shape in layout.items():
            P = np.asarray(params[name], dtype=float)
            if P.shape != shape:
                raise ShapeError(f"{self.name} form: {name} expected {shape}, found {P.shape}")
            if not np.all(np.isfinite(P)):
                raise ValueError(f"{self.name} form: {name} contains NaN or inf")
            out[name] = P.copy()
        self.params_ = out
        self._functions = {}
        return self

    def _params(self) -> dict[str, np.ndarray]:
        if self.params_ is None:
            raise NotFittedError(f"the {self.name} form has no parameters yet; fit the model first")
        return self.params_

    # ------------------------------------------------------------------ the one definition
    def casadi_step(self, z: Any, v: Any) -> Any:
        """z⁺ = Wᵀ g(z, v) as a CasADi expression of column symbols z (N, 1), v (m, 1) (SX or MX)."""
        W = ca.DM(self.stack())
        return ca.mtimes(W.T, ca.vertcat(*self.regressor_blocks(z, v)))

    def function(self, name: str = "step", symbol: Any = ca.SX) -> ca.Function:
        """``step(z, v) -> z_next`` on SX (default) or MX (whole-matrix operations), built once."""
        key = name if symbol is ca.SX else f"{name}/{symbol.__name__}"
        if key not in self._functions:
            z = symbol.sym("z", self.n_lift)
            v = symbol.sym("v", self.n_input)
            self._functions[key] = ca.Function(name, [z, v], [self.casadi_step(z, v)],
                                               ["z", "v"], ["z_next"])
        return self._functions[key]

    def _cached(self, key: str, build: Callable[[], ca.Function]) -> ca.Function:
        if key not in self._functions:
            if len(self._functions) > 64:  # many different batch sizes: keep the cache small
                self._functions = {k: v for k, v in self._functions.items()
                                   if not k.startswith(("map", "accum", "jacmap"))}
            self._functions[key] = build()
        return self._functions[key]

    def jacobian_function(self) -> ca.Function:
        """``jac(z, v) -> (z_next, ∂z⁺/∂z (N, N), ∂z⁺/∂v (N, m))`` on SX, built once."""
        if "jac" not in self._functions:
            z = ca.SX.sym("z", self.n_lift)
            v = ca.SX.sym("v", self.n_input)
            f = self.casadi_step(z, v)
            self._functions["jac"] = ca.Function(
                "step_jacobian", [z, v], [f, ca.jacobian(f, z), ca.jacobian(f, v)],
                ["z", "v"], ["z_next", "dz", "dv"])
        return self._functions["jac"]

    def _default_step(self) -> bool:
        """Whether the step is the base class's Wᵀ g(z, v) (a subclass may write its own)."""
        return type(self).casadi_step is ModelForm.casadi_step

    def linearisation_function(self) -> Optional[ca.Function]:
        """``lin(z, v) -> (z_next, ∂z⁺/∂z (N, N), ∂z⁺/∂v (N, m))`` on MX, built once.

        The step z⁺ = Wᵀ g(z, v) and its Jacobians Wᵀ ∂g/∂z, Wᵀ ∂g/∂v as dense products of the
        constant Wᵀ with the regressors' sparse Jacobians: the same sums in the same order as
        CasADi's SX Jacobian of the step (the values bit for bit), in a fraction of the scalar
        instructions (see ``studies/nmpc_horizon_speed.py``). None for a form that writes its own
        :meth:`casadi_step` (differentiate :meth:`function` instead).
        """
        if not self._default_step():
            return None
        if "lin/MX" not in self._functions:
            z, v = ca.MX.sym("z", self.n_lift), ca.MX.sym("v", self.n_input)
            Wt = ca.DM(self.stack().T)
            g = ca.vertcat(*self.regressor_blocks(z, v))
            self._functions["lin/MX"] = ca.Function(
                "dynamics_linearisation", [z, v],
                [ca.mtimes(Wt, g), ca.mtimes(Wt, ca.jacobian(g, z)), ca.mtimes(Wt, ca.jacobian(g, v))],
                ["z", "v"], ["z_next", "dz", "dv"])
        return self._functions["lin/MX"]

    def trajectory_linearisation_function(self, L: int) -> Optional[ca.Function]:
        """``lin_L(Z (N, L), V (m, L)) -> (A_all (N, N·L), B_all (N, m·L))`` on MX, built once per L.

        The Jacobians ∂z⁺/∂z and ∂z⁺/∂v at every stage (z_k, v_k) of a trajectory, side by
        side (stage k's in columns k·N .. and k·m ..): what a condensing over the horizon takes.
        This default maps :meth:`linearisation_function` over the stages; a form whose
        Jacobians are cheaper written out overrides :meth:`_trajectory_jacobians` (the bilinear
        form: A + Σᵢ vᵢ Hᵢ elementwise per stage instead of a sparse product). None for a form
        that writes its own :meth:`casadi_step`.
        """
        lin = self.linearisation_function()
        if lin is None:
            return None
        L = int(L)
        key = f"linL/{L}"
        if key not in self._functions:
            Z, V = ca.MX.sym("Z", self.n_lift, L), ca.MX.sym("V", self.n_input, L)
            A, B = self._trajectory_jacobians(Z, V, lin)
            self._functions[key] = ca.Function("trajectory_linearisation", [Z, V], [A, B],
                                               ["Z", "V"], ["A", "B"])
        return self._functions[key]

    def _trajectory_jacobians(self, Z: ca.MX, V: ca.MX, lin: ca.Function) -> tuple[ca.MX, ca.MX]:
        """(A_all, B_all) of :meth:`trajectory_linearisation_function`: the stage Jacobians mapped."""
        _, A, B = lin.map(Z.size2())(Z, V)
        return A, B

    def curvature_function(self) -> Optional[ca.Function]:
        """``curv(z, v, lam) -> ∇²_{(z,v)} λᵀz⁺ ((N + m), (N + m))`` on MX, built once.

        The second derivative of λᵀ Wᵀ g(z, v) = (Wλ)ᵀ g(z, v): one dense product Wλ and the
        regressors' own second derivatives, whose structural zeros the output keeps (a linear
        form has no non-zero, a bilinear one only the z–v cross block, ∂²/∂z∂vᵢ = Hᵢᵀλ; the
        values are those of ``casadi.hessian`` of λᵀ :meth:`function` bit for bit). This is what
        a Newton method on the lifted dynamics needs (the exact Hessian of
        :class:`~koopctl.controllers.sqp.SequentialQP`) without CasADi's generic second
        derivative of the step, whose dense product hides that structure. None for a form that
        writes its own :meth:`casadi_step`.
        """
        if not self._default_step():
            return None
        if "curv/MX" not in self._functions:
            N, m = self.n_lift, self.n_input
            zs, vs = ca.SX.sym("z", N), ca.SX.sym("v", m)
            g = ca.vertcat(*self.regressor_blocks(zs, vs))
            zv = ca.vertcat(zs, vs)
            # the regressors with a second derivative (a bilinear form's v ⊗ z; none of a
            # linear one's): only their rows of Wλ are needed
            curved = [r for r in range(g.numel()) if ca.hessian(g[r], zv)[0].nnz() > 0]
            mus = ca.SX.sym("mu", len(curved))
            hg = ca.Function("regressor_curvature", [zs, vs, mus],
                             [ca.hessian(ca.dot(mus, g[curved]), zv)[0]])
            z, v, lam = ca.MX.sym("z", N), ca.MX.sym("v", m), ca.MX.sym("lam", N)
            # Wλ summed from the last multiplier to the first: the order of CasADi's reverse
            # mode on the SX step, so the values are casadi.hessian's of it bit for bit
            Wc = self.stack()[curved, ::-1].copy()
            mu = ca.mtimes(ca.DM(Wc), lam[::-1]) if curved else ca.MX(0, 1)
            self._functions["curv/MX"] = ca.Function("dynamics_curvature", [z, v, lam],
                                                     [hg(z, v, mu)], ["z", "v", "lam"], ["hess"])
        return self._functions["curv/MX"]

    # ------------------------------------------------------------------ numpy, derived
    def step(self, Z: np.ndarray, V: np.ndarray) -> np.ndarray:
        """Rows z⁺ (k, N) for rows Z (k, N), V (k, m), evaluated through :meth:`function`."""
        k = Z.shape[0]
        if k == 0:
            return np.zeros((0, self.n_lift))
        return np.array(self._cached(f"map{k}", lambda: self.function().map(k))(Z.T, V.T)).T

    def rollout(self, z0: np.ndarray, V: np.ndarray) -> np.ndarray:
        """z_1 .. z_L (L, N) from z0 (N,) under inputs V (L, m) (one mapaccum call)."""
        L = V.shape[0]
        if L == 0:
            return np.zeros((0, self.n_lift))
        return np.array(self._cached(f"accum{L}", lambda: self.function().mapaccum(L))(z0, V.T)).T

    def linearise(self, Z: np.ndarray, V: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Jacobians along rows: (A_k (k, N, N), B_k (k, N, m)) of z⁺ at each (z_k, v_k)."""
        k = Z.shape[0]
        F = self._cached(f"jacmap{k}", lambda: self.jacobian_function().map(k))
        _, Jz, Jv = F(Z.T, V.T)
        N, m = self.n_lift, self.n_input
        Jz = np.array(Jz).reshape(N, k, N).transpose(1, 0, 2)
        Jv = np.array(Jv).reshape(N, k, m).transpose(1, 0, 2)
        return Jz, Jv

    def equilibrium_linearisation(self) -> tuple[np.ndarray, np.ndarray]:
        """(A (N, N), B (N, m)): the Jacobians at the goal, z = 0 and v = 0."""
        Jz, Jv = self.linearise(np.zeros((1, self.n_lift)), np.zeros((1, self.n_input)))
        return Jz[0], Jv[0]

    @property
    def is_linear(self) -> bool:
        """Whether the step is linear in (z, v) jointly (then every linear-MPC path is exact).

        A property of the form's regressors, whatever the parameter values.
        """
        z = ca.SX.sym("z", self.n_lift)
        v = ca.SX.sym("v", self.n_input)
        return bool(ca.is_linear(ca.vertcat(*self.regressor_blocks(z, v)), ca.vertcat(z, v)))

    def __repr__(self) -> str:
        return f"{type(self).__name__}(n_lift={self.n_lift}, n_input={self.n_input})"


def make_form(name: Any, n_lift: int, n_input: int) -> ModelForm:
    """The registered form ``name`` for lifted width N and input width m.

    Raises
    ------
    ValueError
        An unknown form name (the message lists the known ones).
    """
    if not isinstance(name, str) or name not in FORM_REGISTRY:
        raise ValueError(f"unknown model form {name!r}; known forms: {', '.join(sorted(FORM_REGISTRY))}")
    return FORM_REGISTRY[name](n_lift, n_input)
