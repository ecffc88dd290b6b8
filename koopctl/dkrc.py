"""DKRC: learn a neural Koopman lift for control (Han, Hao and Vaidya).

This module imports torch only inside :meth:`DKRC.fit` (elsewhere only the closed-loop
learner's DKRC warm start and the RL baselines import it, inside functions too). The result is a
plain :class:`~koopctl.KoopmanModel` whose dictionary is a
:class:`~koopctl.dictionaries.NeuralDictionary` (numpy weights), so it is saved, loaded,
evaluated and turned into CasADi without torch.

The paper's algorithm, and what is kept of it
---------------------------------------------
An MLP ψ_θ (four hidden tanh layers with biases, output width N) lifts the state;
z = Ψ(x) − Ψ(x*) and v = u − u0 with u0 a trained constant. A (N×N) and B (N×m) start random,
are held fixed within an epoch and are refitted at its end by the pseudo-inverse formula
([A, B] = z_{t+1} [z_t; v]†, :func:`koopctl.regression.fit_linear` on the training set), blended
in with rate 0.5 (``ab_update="paper"``). The loss is L = L1 + L2 with

- L1 = linearity residual ‖z_{t+1} − K z_t‖, K = z_{t+1} z_t† (batch least squares), plus the
  controlled residual ‖z_{t+1} − A z_t − B v_t‖;
- L2 = (N − rank ctrb(A, B)) + ‖A‖₁ + ‖B‖₁, with [A, B] the batch's least-squares fit.

Every residual is a mean square divided by the batch variance of each lifted coordinate, so
shrinking the features does not lower the loss (the collapse a plain MLP lift falls into). The
rank is an integer without a gradient: it stays in the reported loss (``rank_deficit``) and a
differentiable surrogate (``w_rank``) pushes the Arnoldi residuals of the Krylov sequence
B, AB, A²B, … above ``rank_tol``, which is what :func:`koopctl.regression.controllability_rank`
counts.

Beyond the paper (all parameters; the defaults are what measured best on Pendulum-v1, see
``studies/dkrc_ablation.py``): the state in the lift (``include_state``), a k-step prediction loss
with a horizon ramped up over the first epochs (``kstep_horizon``, ``kstep_ramp``, ``w_kstep``), and
A, B taken from a differentiable least-squares fit on each batch (``ab_update="lstsq"``, the same
fit :class:`~koopctl.KoopmanModel` makes at the end) or trained by gradient
(``ab_update="gradient"``). Whatever the training mode, the returned model's A, B and C come
from :meth:`KoopmanModel.fit`, the foundation's one regression path, with u0 the trained constant.

Why the defaults (each is one row of the ablation in ``studies/dkrc_ablation.py``; the figures,
with the commit and machine they were measured on, are on the docs' results page "DKRC
training", ``docs/results/dkrc_training.md``, and in ``docs/figures/dkrc_ablation/``):

- the k-step loss is what makes DKRC predict better than EDMD of the same size; one-step
  training (``kstep_horizon=1``) loses that;
- A, B from the batch least squares beat both the paper's frozen-per-epoch matrices and A, B
  trained by gradient, and they are the matrices the returned model will have;
- the state in the lift costs nothing at 10 steps, lowers the one-step error, trains faster and
  rules out the collapse to zero features by construction;
- the rank surrogate at ``rank_tol=1e-6`` leaves accuracy unchanged and keeps (A, B) further
  from losing a controllable direction (a larger smallest Arnoldi residual); a stronger push
  (``rank_tol=1e-2``, ``w_rank=1``) costs accuracy;
- early stopping (patience 6) ends the default training in a few dozen epochs.

Control near the goal (``goal_width``, off by default): trained on the paper's random-policy
data, the lift predicts well on that data's distribution, but a linear controller on it does not
hold the pendulum at the top: the data sits mostly near the bottom, where the torque turns sin θ
the other way, and the fitted C A^k B for sin θ is negative where the exact linearisation's is
positive (``studies/local_response.py``, ``docs/figures/local_response/``). Weighting the final
least squares towards the goal (``KoopmanModel(goal_width=...)``) turns that response positive
but leaves it far too small, and the LQR success from near-upright starts is erratic in the
width, where DMD with the same weights holds; weighting the training as well
(``DKRC(goal_width=...)``) measured no better. The numbers are on the results page
"Controllers" (``docs/results/controllers.md``, ``studies/controller_benchmark.py``).

What limits the linear form: with v entering through a constant B, a linear lift cannot
represent the state-dependent effect of the torque on (cos θ, sin θ) (a bilinear term). On
uncontrolled data the same trainer predicts 10 steps far better than EDMD; with inputs the sin θ
error keeps a floor. Over 50 steps the energy-dependent frequency of the swing (a finite linear
lift has fixed frequencies) leaves every lift, neural or RBF, close to the same error.

``form="bilinear"`` (same defaults; ``models/pendulum_dkrc_bilinear``) removes that floor: its
10-step error is a small fraction of linear EDMD-RBF's and of bilinear EDMD-RBF's of the same
size, on two data seeds (``docs/results/dkrc_training.md``,
``docs/figures/dkrc_ablation/ablation_bilinear.csv``).

Long horizons (an MPC at L = 60 predicts 3 s ahead): trained with ``kstep_horizon=60`` ramped over 20
epochs (``models/pendulum_dkrc_bilinear_long``, ``python studies/train_pendulum_dkrc.py --form
bilinear --long``) the bilinear lift predicts 50 and 60 steps markedly better than the default
20-step training, at the price of a larger 1- and 10-step error: the mean over steps 1..h puts
the gradient where the error is largest, the far steps. ``kstep_weighting="relative"`` weighs
every step by its relative error instead, and a number in [0, 1] blends the two gradients. The
per-epoch ``grad_norm`` and ``clipped`` in ``history_`` show how the gradient through the rollout
behaves as the horizon ramps up.
Measured in ``studies/dkrc_ablation.py`` (the long-horizon rows) and
``studies/prediction_benchmark.py``; closed loop in ``studies/long_horizon_control.py``
(``docs/results/long_horizon.md``).
"""
from __future__ import annotations

import copy
import math
import time
from typing import Any, Optional, Sequence

import numpy as np

from ._validation import (
    DependencyNotInstalled,
    ShapeError,
    TrainingDivergedError,
    as_1d,
    check_positive_int,
    deprecated_alias,
    renamed_kwarg,
)
from .data import Dataset
from .dictionaries.neural import NeuralDictionary
from .forms import FORM_REGISTRY, make_form
from .regression import controllability_rank, fit_form, goal_weights

__all__ = ["DKRC"]

_TORCH_HINT = 'DKRC training needs PyTorch; install it with `pip install "koopctl[torch]"`'
_AB_MODES = ("lstsq", "paper", "gradient")
_KSTEP_WEIGHTINGS = ("uniform", "relative")
_ACTIVATIONS = ("tanh", "relu", "sigmoid", "softplus")
_EPS = 1e-12


def _weighted_nmse(E, var, w):
    """Mean over rows, weighted by w (mean 1), of the square error E (rows, k) divided by var (k,)."""
    return (((E**2) / var).mean(dim=1) * w).mean()


def _step_nmse(torch, E, var, w):
    """:func:`_weighted_nmse` of every step at once: E (h, b, k) -> (h,), the same numbers
    (each reduction runs over the same contiguous elements in the same order)."""
    return ((_div_by_var(torch)(E**2, var).mean(dim=2) * w).contiguous()).mean(dim=1)


_DIV_BY_VAR = None


def _div_by_var(torch):
    """E2 (h, b, k) / var (k,), differentiable; the gradient for var adds the steps' parts
    (each autograd's own formula for a division, summed over the batch) one at a time, last
    step first, the order autograd adds them when every step divides on its own."""
    global _DIV_BY_VAR
    if _DIV_BY_VAR is None:
        class DivByVar(torch.autograd.Function):
            @staticmethod
            def forward(ctx, E2, var):
                ctx.save_for_backward(E2, var)
                return E2 / var

            @staticmethod
            def backward(ctx, g):
                E2, var = ctx.saved_tensors
                gE = g / var if ctx.needs_input_grad[0] else None
                gv = None
                if ctx.needs_input_grad[1]:
                    for k in reversed(range(E2.shape[0])):
                        r = (-g[k] * ((E2[k] / var) / var)).sum(0)
                        gv = r if gv is None else gv + r
                return gE, gv

        _DIV_BY_VAR = DivByVar.apply
    return _DIV_BY_VAR


def _torch_cat(torch):
    """Column concatenation of torch blocks, for :meth:`ModelForm.regressors`."""
    return lambda blocks: torch.cat(list(blocks), dim=1)


def _import_torch():
    try:
        import torch
    except ImportError as exc:
        raise DependencyNotInstalled(f"{_TORCH_HINT} ({exc})") from None
    return torch


class DKRC:
    """Deep Koopman Representation for Control: trains a neural lift, returns a KoopmanModel.

    Parameters
    ----------
    n_lift : int
        Lifted width N (the state included when ``include_state``; the network then outputs
        N − n features).
    hidden : sequence of int
        Widths of the hidden layers (the paper: four, tanh, with biases).
    activation : {"tanh", "relu", "sigmoid", "softplus"}
    include_state : bool
        Ψ(x) = [x, NN(x)]: the state is read out exactly and the lift cannot collapse to zero.
    epochs : int
        Largest number of passes over the training windows.
    lr : float
        Adam learning rate.
    batch_size : int
        Trajectory windows per gradient step (each window has ``kstep_horizon + 1`` states).
    kstep_horizon : int
        Largest prediction horizon H of the k-step loss (1 = one-step training only); named
        apart from the controllers' ``horizon`` L. ``horizon=`` is its deprecated old name.
    kstep_ramp : int
        Epochs over which the k-step horizon grows linearly from 1 to H (``horizon_ramp=``,
        deprecated).
    ab_update : {"lstsq", "paper", "gradient"}
        Where the A, B of the controlled and k-step residuals come from: a differentiable
        least-squares fit on each batch; the paper's matrices frozen within an epoch and
        refitted analytically at its end with blend rate ``ab_blend``; or parameters trained
        by gradient (initialised by least squares).
    ab_blend : float
        The paper's rate for blending the refitted A, B in at the end of an epoch.
    w_linearity, w_residual, w_kstep : float
        Weights of the autonomous linearity residual (K = z⁺ z†), the controlled one-step
        residual and the k-step residual (mean over steps 1..h of the lifted rollout error).
    kstep_weighting : {"uniform", "relative"} or float
        How the steps of the k-step (and state) loss share the gradient: ``"uniform"`` (default)
        the plain mean over steps 1..h, where the far steps' larger errors dominate;
        ``"relative"`` each step's error divided by its own detached batch value (times the
        mean's, so the loss value is the same): every horizon counts by its relative error, the
        gradient of ē · mean_k log e_k. A number ``a`` in [0, 1] blends the two,
        (1 − a) · uniform + a · relative (the same loss value, 0 the uniform and 1 the relative
        gradient): the near steps gain weight without the far ones losing all of theirs.
        Measured for long horizons in ``studies/dkrc_ablation.py``.
    w_l1 : float
        Weight of ‖A‖₁ + ‖B‖₁ (mean absolute entries of the batch's least-squares A, B).
    w_rank : float
        Weight of the differentiable controllability surrogate; 0 switches it off.
    rank_tol : float
        Relative Arnoldi residual below which the surrogate counts a direction as lost.
    form : str
        The model form trained for and returned (:mod:`koopctl.forms`): ``"linear"`` (the
        paper's z⁺ = A z + B v) or ``"bilinear"`` (z⁺ = A z + B v + Σᵢ vᵢ Hᵢ z). Every batch fit,
        the k-step rollouts, the epoch refits and the final :class:`KoopmanModel` use it, so the
        lift is trained for the form it will be controlled with.
    goal_width, weight_floor : float
        Weigh training towards the goal: each window (and each transition of the batch and
        final least squares) gets :func:`koopctl.regression.goal_weights` of its first state,
        the same weights :class:`KoopmanModel` uses with these arguments. None (default):
        every window alike, as in the paper.
    ridge : float
        Tikhonov weight of the final :class:`KoopmanModel` least squares (and, floored at a
        tiny relative value, of the batch fits during training).
    grad_clip : float or None
        Largest gradient norm; None disables clipping.
    patience : int
        Stop after this many epochs without a better validation loss; the best weights are kept.
    time_limit : float or None
        Stop (keeping the best weights so far) once training has run this many seconds.
    random_state : int
        Seed of the weights, the initial A, B and the batch order: same seed, same model.
    device : str
        ``"cpu"`` (default) or a CUDA device when asked for and present.
    dtype : {"float64", "float32"}
        Precision of the network; the least-squares fits and rollouts always use float64.
    num_threads : int or None
        torch intra-op threads during ``fit`` (restored afterwards); None leaves torch's setting.
    progress : bool
        Show a tqdm bar over epochs with the loss terms.
    warm_start : bool
        When this trainer has been fitted before, start the next :meth:`fit` from its trained
        network, input standardisation and u0 (scikit-learn's ``warm_start``) instead of new
        random weights; the architecture must match. Used by :func:`koopctl.learn` to refit
        after every closed-loop iteration. False (default): every fit starts afresh.

    Attributes
    ----------
    model_ : KoopmanModel
        The fitted model (also returned by :meth:`fit`).
    history_ : list of dict
        Per-epoch losses: ``epoch``, ``horizon``, ``linearity``, ``residual``, ``kstep``,
        ``l1``, ``rank_surrogate``, ``rank_deficit`` (N − rank of the epoch's least-squares A, B
        on the training set), ``loss`` (the reported total L1 + L2), ``val`` and ``time``; and
        the gradient's health: ``grad_norm`` (mean norm of the whole gradient before clipping)
        and ``clipped`` (fraction of the epoch's steps whose gradient ``grad_clip`` scaled down).
    best_epoch_ : int
    network_ : torch.nn.Sequential
        The trained network (without the input standardisation).
    u0_ : ndarray, (m,)
    train_time_ : float
        Wall-clock seconds spent in training (the loop, without the final regression).
    train_cpu_time_ : float
        CPU seconds of this process in the same span (less sensitive to a busy machine).
    stop_reason_ : str
    """

    def __init__(
        self,
        n_lift: int = 24,
        hidden: Sequence[int] = (64, 64, 64, 64),
        activation: str = "tanh",
        include_state: bool = True,
        epochs: int = 25,
        lr: float = 1e-3,
        batch_size: int = 128,
        kstep_horizon: int = 20,
        kstep_ramp: int = 10,
        ab_update: str = "lstsq",
        ab_blend: float = 0.5,
        w_linearity: float = 0.1,
        w_residual: float = 1.0,
        w_kstep: float = 1.0,
        w_state: float = 1.0,
        kstep_weighting: str = "uniform",
        w_l1: float = 0.0,
        w_rank: float = 0.1,
        rank_tol: float = 1e-6,
        goal_width: Optional[float] = None,
        weight_floor: float = 1e-3,
        ridge: float = 0.0,
        grad_clip: Optional[float] = 1.0,
        patience: int = 6,
        time_limit: Optional[float] = None,
        random_state: int = 0,
        device: str = "cpu",
        dtype: str = "float64",
        num_threads: Optional[int] = None,
        progress: bool = True,
        form: str = "linear",
        warm_start: bool = False,
        **renamed: Any,
    ) -> None:
        kstep_horizon = renamed_kwarg(renamed, "horizon", "kstep_horizon", kstep_horizon, 20, "DKRC")
        kstep_ramp = renamed_kwarg(renamed, "horizon_ramp", "kstep_ramp", kstep_ramp, 10, "DKRC")
        if renamed:
            raise TypeError(f"DKRC() got unexpected keyword argument(s) {', '.join(sorted(renamed))}")
        self.n_lift = n_lift
        self.hidden = hidden
        self.activation = activation
        self.include_state = include_state
        self.epochs = epochs
        self.lr = lr
        self.batch_size = batch_size
        self.kstep_horizon = kstep_horizon
        self.kstep_ramp = kstep_ramp
        self.ab_update = ab_update
        self.ab_blend = ab_blend
        self.w_linearity = w_linearity
        self.w_residual = w_residual
        self.w_kstep = w_kstep
        self.w_state = w_state
        self.kstep_weighting = kstep_weighting
        self.w_l1 = w_l1
        self.w_rank = w_rank
        self.rank_tol = rank_tol
        self.goal_width = goal_width
        self.weight_floor = weight_floor
        self.ridge = ridge
        self.grad_clip = grad_clip
        self.patience = patience
        self.time_limit = time_limit
        self.random_state = random_state
        self.device = device
        self.dtype = dtype
        self.num_threads = num_threads
        self.progress = progress
        self.warm_start = warm_start
        self.form = form

    def get_params(self) -> dict[str, Any]:
        """Constructor arguments (JSON-serialisable), as stored in a trained model's metadata."""
        p = {k: getattr(self, k) for k in (
            "n_lift", "hidden", "activation", "include_state", "epochs", "lr", "batch_size",
            "kstep_horizon", "kstep_ramp", "ab_update", "ab_blend", "w_linearity", "w_residual",
            "w_kstep", "w_state", "w_l1", "w_rank", "rank_tol", "goal_width", "weight_floor",
            "ridge", "grad_clip", "patience", "time_limit", "random_state", "device", "dtype", "num_threads", "form",
            "warm_start")}
        p["hidden"] = [int(h) for h in p["hidden"]]
        # parameters added later appear only when set, so the metadata of models (and the
        # identity of kc.learn folders) trained before them stays the same
        if not (isinstance(self.kstep_weighting, str) and self.kstep_weighting == "uniform"):
            w = self.kstep_weighting
            p["kstep_weighting"] = w if isinstance(w, str) else float(w)
        return p

    #: the constructor arguments renamed in this release: old name -> new name
    RENAMED = {"horizon": "kstep_horizon", "horizon_ramp": "kstep_ramp"}
    horizon = deprecated_alias("kstep_horizon", "horizon", settable=True)
    horizon_ramp = deprecated_alias("kstep_ramp", "horizon_ramp", settable=True)

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> "DKRC":
        """A trainer from recorded constructor arguments (a model's ``meta_["dkrc_params"]``),
        those recorded under the old names (``horizon``, ``horizon_ramp``) included, silently."""
        return cls(**{cls.RENAMED.get(k, k): v for k, v in dict(params).items()})

    def __repr__(self) -> str:
        return "DKRC(" + ", ".join(f"{k}={v!r}" for k, v in self.get_params().items()) + ")"

    # ------------------------------------------------------------------ validation
    def _validate(self, train: Dataset, val: Optional[Dataset], goal: Any):
        for name, d in (("train", train), ("val", val)):
            if d is not None and not isinstance(d, Dataset):
                raise TypeError(f"{name} must be a koopctl.Dataset, got {type(d).__name__}")
        n, m = train.n_state, train.n_input
        if val is not None and (val.n_state, val.n_input) != (n, m):
            raise ShapeError(f"val has n={val.n_state}, m={val.n_input}; train has n={n}, m={m}")
        for d, name in ((train, "train"), (val, "val")):
            if d is None:
                continue
            for i, (x, u) in enumerate(zip(d.states, d.inputs)):
                if not (np.all(np.isfinite(x)) and np.all(np.isfinite(u))):
                    raise ValueError(f"{name} trajectory {i} contains NaN or inf")
        goal = as_1d(goal, "goal", size=n)
        if not isinstance(self.form, str) or self.form not in FORM_REGISTRY:
            raise ValueError(f"unknown model form {self.form!r}; known forms: "
                             f"{', '.join(sorted(FORM_REGISTRY))}")
        N = check_positive_int(self.n_lift, "n_lift")
        if self.include_state and N <= n:
            raise ValueError(f"n_lift={N} leaves no learned features: with include_state it must "
                             f"exceed the state width n={n}")
        need = make_form(self.form, N, m).n_regressors + 1
        if train.n_transitions < need:
            raise ShapeError(
                f"too few samples for the lift size: {train.n_transitions} training transitions "
                f"for a {self.form} model with n_lift={N} and m={m} (need at least {need}); "
                f"collect more data or shrink n_lift")
        if isinstance(self.hidden, (int, np.integer)) or not hasattr(self.hidden, "__iter__"):
            raise TypeError(f"hidden must be a sequence of layer widths such as (64, 64, 64, 64), "
                            f"got {self.hidden!r}")
        hidden = [check_positive_int(h, "hidden width") for h in self.hidden]
        if self.activation not in _ACTIVATIONS:
            raise ValueError(f"activation must be one of {_ACTIVATIONS}, got {self.activation!r}")
        self._relative_share()  # raises on a bad kstep_weighting
        if self.ab_update not in _AB_MODES:
            raise ValueError(f"ab_update must be one of {_AB_MODES}, got {self.ab_update!r}")
        if self.dtype not in ("float64", "float32"):
            raise ValueError(f"dtype must be 'float64' or 'float32', got {self.dtype!r}")
        check_positive_int(self.epochs, "epochs")
        check_positive_int(self.batch_size, "batch_size")
        H = check_positive_int(self.kstep_horizon, "kstep_horizon")
        check_positive_int(self.kstep_ramp, "kstep_ramp")
        check_positive_int(self.patience, "patience")
        check_positive_int(self.random_state, "random_state", minimum=0)
        if not self.lr > 0:
            raise ValueError(f"lr must be positive, got {self.lr}")
        if not 0 < self.ab_blend <= 1:
            raise ValueError(f"ab_blend must be in (0, 1], got {self.ab_blend}")
        if self.goal_width is not None and not self.goal_width > 0:
            raise ValueError(f"goal_width must be positive or None, got {self.goal_width}")
        for w in ("w_linearity", "w_residual", "w_kstep", "w_state", "w_l1", "w_rank",
                  "weight_floor", "ridge"):
            if not getattr(self, w) >= 0:
                raise ValueError(f"{w} must be >= 0, got {getattr(self, w)}")
        longest = max(u.shape[0] for u in train.inputs)
        if H > longest:
            raise ShapeError(f"kstep_horizon={H} exceeds the longest training trajectory ({longest} steps)")
        if val is not None and max(u.shape[0] for u in val.inputs) < H:
            raise ShapeError(f"kstep_horizon={H} exceeds the longest validation trajectory")
        return n, m, N, H, hidden, goal

    # ------------------------------------------------------------------ fit
    def fit(self, train: Dataset, val: Optional[Dataset] = None, goal: Any = None,
            meta: Optional[dict[str, Any]] = None):
        """Train the lift on ``train``, stop early on ``val``, and fit the Koopman model.

        Parameters
        ----------
        train : Dataset
            Training trajectories; windows of ``kstep_horizon + 1`` consecutive states are drawn from
            them.
        val : Dataset, optional
            Validation trajectories for early stopping (the training set when omitted).
        goal : array_like, (n,)
            The goal state x*, origin of the lifted coordinates z.
        meta : dict, optional
            Provenance stored with the model (e.g. the command that trained it); the trainer
            adds its own parameters, the stopping epoch and the training time.

        Returns
        -------
        KoopmanModel
            Fitted by :meth:`KoopmanModel.fit` on ``train`` with the trained lift and u0.

        Raises
        ------
        ShapeError
            Goal of the wrong width, a lift too large for the data, a horizon longer than the
            trajectories.
        ValueError
            NaN or inf in the data, bad parameters.
        TrainingDivergedError
            The loss became NaN or infinite; nothing is returned or written.
        DependencyNotInstalled
            torch is missing.
        """
        if goal is None:
            raise TypeError("fit() needs the goal state: fit(train, val, goal=env.goal)")
        n, m, N, H, hidden, goal = self._validate(train, val, goal)
        torch = _import_torch()
        if self.device != "cpu" and not (str(self.device).startswith("cuda")
                                         and torch.cuda.is_available()):
            raise ValueError(f"device {self.device!r} is not available here; use device='cpu'")
        old_threads = torch.get_num_threads()
        if self.num_threads is not None:
            torch.set_num_threads(check_positive_int(self.num_threads, "num_threads"))
        try:
            self._train(torch, train, val if val is not None else train, goal, n, m, N, H, hidden)
        finally:
            torch.set_num_threads(old_threads)
        from .model import KoopmanModel

        dictionary = self._dictionary().fit(np.vstack(train.states))
        info = {"trainer": "DKRC", "dkrc_params": self.get_params(),
                "best_epoch": self.best_epoch_, "epochs_run": len(self.history_),
                "train_time_s": round(self.train_time_, 3),
                "train_cpu_time_s": round(self.train_cpu_time_, 3), "stop_reason": self.stop_reason_}
        info.update(meta or {})
        self.model_ = KoopmanModel(dictionary, ridge=self.ridge, u0=self.u0_, goal_width=self.goal_width,
                                   weight_floor=self.weight_floor, form=self.form).fit(
                                       train, goal, meta=info)
        return self.model_

    def _dictionary(self) -> NeuralDictionary:
        return NeuralDictionary.from_torch(self.network_, include_state=self.include_state,
                                           shift=self.shift_, scale=self.scale_)

    # ------------------------------------------------------------------ training loop
    def _train(self, torch, train, val, goal, n, m, N, H, hidden) -> None:
        nn = torch.nn
        dev = torch.device(self.device)
        tdt = torch.float64 if self.dtype == "float64" else torch.float32
        f64 = torch.float64
        rng = np.random.default_rng(self.random_state)
        n_out = N - n if self.include_state else N
        form = self._form = make_form(self.form, N, m)

        warm = self.warm_start and getattr(self, "network_", None) is not None
        if warm:  # the previous fit's network sees its own standardisation
            shift = self.shift_
        else:
            Xall = np.vstack(train.states)
            shift = Xall.mean(axis=0)
            scale = Xall.std(axis=0)
            self.shift_ = shift
            self.scale_ = np.where(scale > 0, scale, 1.0)

        # network, seeded independently of torch's global state
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(self.random_state)
            act = {"tanh": nn.Tanh, "relu": nn.ReLU, "sigmoid": nn.Sigmoid,
                   "softplus": nn.Softplus}[self.activation]
            mods, w = [], n
            for h in hidden:
                mods += [nn.Linear(w, h), act()]
                w = h
            mods.append(nn.Linear(w, n_out))
            net = nn.Sequential(*mods).to(device=dev, dtype=tdt)
        if warm:
            net.load_state_dict(self.network_.state_dict())  # raises on another architecture
        u0 = torch.tensor(self.u0_ if warm else np.zeros(m), dtype=f64, device=dev,
                          requires_grad=True)
        shift_t = torch.as_tensor(shift, dtype=tdt, device=dev)
        scale_t = torch.as_tensor(self.scale_, dtype=tdt, device=dev)
        goal_t = torch.as_tensor(goal, dtype=tdt, device=dev)[None, :]

        def lift(X):  # (k, n) in network dtype -> (k, N) float64
            F = net((X - shift_t) / scale_t).to(f64)
            return torch.cat([X.to(f64), F], dim=-1) if self.include_state else F

        params = list(net.parameters()) + [u0]
        W_p = None
        # the paper's A, B (and H): random at the start, then refitted each epoch; they are held
        # as the form's stacked parameter matrix W (p, N), z⁺ = g(z, v) W row by row
        init = {"A": rng.standard_normal((N, N)) / math.sqrt(N),
                "B": rng.standard_normal((N, m)) / math.sqrt(N)}
        if "H" in dict(form.param_layout()):
            init["H"] = rng.standard_normal((m, N, N)) / (N * math.sqrt(m))
        W_fix = torch.as_tensor(form.stack(init), dtype=f64, device=dev)
        if self.ab_update == "gradient":
            with torch.no_grad():
                W0 = self._epoch_fit(torch, lift, train, goal_t, u0, dev, tdt)
            W_p = torch.nn.Parameter(torch.as_tensor(W0, dtype=f64, device=dev))
            params += [W_p]
        opt = torch.optim.Adam(params, lr=self.lr)

        Xw, Uw = self._windows(train, H)
        Xw_t = torch.as_tensor(Xw, dtype=tdt, device=dev)
        Uw_t = torch.as_tensor(Uw, dtype=f64, device=dev)
        Xv, Uv = self._windows(val, H)
        Xv_t = torch.as_tensor(Xv, dtype=tdt, device=dev)
        Uv_t = torch.as_tensor(Uv, dtype=f64, device=dev)
        Ww_t = torch.as_tensor(self._window_weights(Xw, goal), dtype=f64, device=dev)
        Wv_t = torch.as_tensor(self._window_weights(Xv, goal), dtype=f64, device=dev)
        n_win = Xw.shape[0]
        bs = min(self.batch_size, n_win)

        self.history_ = []
        best = (math.inf, None)
        bad_epochs = 0
        self.stop_reason_ = "epochs"
        t_start = time.perf_counter()
        cpu_start = time.process_time()
        bar = None
        if self.progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=self.epochs, desc="DKRC", unit="epoch")
        try:
            for epoch in range(self.epochs):
                h = min(H, 1 + (epoch * (H - 1)) // max(1, self.kstep_ramp))
                order = rng.permutation(n_win)
                sums: dict[str, float] = {}
                n_batches = 0
                net.train()
                for start in range(0, n_win - bs + 1, bs):
                    idx = torch.as_tensor(order[start: start + bs], device=dev)
                    if self.ab_update == "paper":
                        AB = W_fix
                    elif self.ab_update == "gradient":
                        AB = W_p
                    else:
                        AB = None
                    terms = self._loss(torch, lift, Xw_t[idx, : h + 1], Uw_t[idx, :h], Ww_t[idx],
                                       goal_t, u0, h, AB, N)
                    loss = terms["objective"]
                    if not torch.isfinite(loss):
                        raise TrainingDivergedError(
                            f"DKRC training diverged at epoch {epoch}: the loss is "
                            f"{float(loss.detach())} ("
                            + ", ".join(f"{k}={float(v.detach()):.3g}" for k, v in terms.items())
                            + f"); try a smaller lr (now {self.lr}), dtype='float64' or grad_clip")
                    opt.zero_grad()
                    loss.backward()
                    if self.grad_clip is not None:
                        gn = torch.nn.utils.clip_grad_norm_(params, self.grad_clip)
                        if not torch.isfinite(gn):
                            raise TrainingDivergedError(
                                f"DKRC training diverged at epoch {epoch}: the gradient is not finite")
                    else:  # the same norm, read only (nothing is scaled)
                        gn = torch.linalg.vector_norm(torch.stack(
                            [torch.linalg.vector_norm(q.grad) for q in params if q.grad is not None]))
                    opt.step()
                    gn = float(gn)
                    sums["grad_norm"] = sums.get("grad_norm", 0.0) + gn
                    sums["clipped"] = sums.get("clipped", 0.0) + float(
                        self.grad_clip is not None and gn > self.grad_clip)
                    for k, v in terms.items():
                        sums[k] = sums.get(k, 0.0) + float(v.detach())
                    n_batches += 1
                # end of epoch: least-squares A, B on the training set, blend (paper), validate
                net.eval()
                with torch.no_grad():
                    W_ls = self._epoch_fit(torch, lift, train, goal_t, u0, dev, tdt)
                    if self.ab_update == "paper":
                        a = self.ab_blend
                        W_fix = (1 - a) * W_fix + a * torch.as_tensor(W_ls, dtype=f64, device=dev)
                    val_loss = self._val_loss(torch, lift, Xv_t, Uv_t, Wv_t, goal_t, u0, W_ls, n)
                P_ls = form.split(W_ls)
                rank_def = N - controllability_rank(P_ls["A"], P_ls["B"])
                rec = {k: v / max(n_batches, 1) for k, v in sums.items() if k != "objective"}
                rec["rank_deficit"] = float(rank_def)
                # the reported L = L1 + L2, with the integer rank deficit (no gradient) in it
                rec["loss"] = (self.w_linearity * rec["linearity"] + self.w_residual * rec["residual"]
                               + self.w_kstep * rec["kstep"] + self.w_state * rec["state"]
                               + rank_def + self.w_l1 * rec["l1"]
                               + self.w_rank * rec["rank_surrogate"])
                rec.update(epoch=epoch, horizon=h, val=val_loss,
                           time=time.perf_counter() - t_start)
                if not math.isfinite(val_loss):
                    raise TrainingDivergedError(
                        f"DKRC training diverged at epoch {epoch}: the validation loss is {val_loss}; "
                        f"try a smaller lr (now {self.lr})")
                self.history_.append(rec)
                if bar is not None:
                    bar.set_postfix(h=h, lin=f"{rec['linearity']:.2e}", res=f"{rec['residual']:.2e}",
                                    kstep=f"{rec['kstep']:.2e}", rank_def=rank_def,
                                    val=f"{val_loss:.3e}")
                    bar.update(1)
                # early stopping only once the horizon has reached H (val is measured at H)
                if val_loss < best[0]:
                    best = (val_loss, {"net": copy.deepcopy(net.state_dict()),
                                       "u0": u0.detach().clone(), "epoch": epoch})
                    bad_epochs = 0
                elif h >= H:
                    bad_epochs += 1
                    if bad_epochs >= self.patience:
                        self.stop_reason_ = f"no better validation loss in {self.patience} epochs"
                        break
                if self.time_limit is not None and rec["time"] >= self.time_limit:
                    self.stop_reason_ = f"time limit {self.time_limit} s"
                    break
        finally:
            if bar is not None:
                bar.close()
        self.train_time_ = time.perf_counter() - t_start
        self.train_cpu_time_ = time.process_time() - cpu_start
        net.load_state_dict(best[1]["net"])
        self.best_epoch_ = int(best[1]["epoch"])
        self.network_ = net.to(torch.device("cpu")).eval()
        self.u0_ = best[1]["u0"].cpu().numpy().astype(np.float64)

    # ------------------------------------------------------------------ pieces
    @staticmethod
    def _windows(data: Dataset, H: int) -> tuple[np.ndarray, np.ndarray]:
        """All windows of H + 1 states: X (k, H + 1, n), U (k, H, m)."""
        Xs, Us = [], []
        for x, u in zip(data.states, data.inputs):
            T = u.shape[0]
            if T < H:
                continue
            idx = np.arange(T - H + 1)[:, None] + np.arange(H + 1)[None, :]
            Xs.append(x[idx])
            Us.append(u[idx[:, :H]])
        return np.concatenate(Xs), np.concatenate(Us)

    def _window_weights(self, Xw: np.ndarray, goal: np.ndarray) -> np.ndarray:
        """Weight of each window: :func:`goal_weights` of its first state (1 without
        ``goal_width``), the weights :class:`KoopmanModel` gives the same transitions."""
        if self.goal_width is None:
            return np.ones(Xw.shape[0])
        return goal_weights(Xw[:, 0], goal, self.scale_, self.goal_width, self.weight_floor)

    def _lstsq(self, torch, G, Y, w=None):
        """Differentiable ridge least squares W = argmin Σ w_i ‖G_i W − Y_i‖² (+ tiny relative
        ridge)."""
        if w is not None:
            sw = w.sqrt()[:, None]
            G, Y = G * sw, Y * sw
        GtG = G.T @ G
        k = GtG.shape[0]
        lam = max(self.ridge, 0.0) + 1e-10 * torch.trace(GtG).detach() / k
        return torch.linalg.solve(GtG + lam * torch.eye(k, dtype=G.dtype, device=G.device), G.T @ Y)

    def _loss(self, torch, lift, X, U, wts, goal_t, u0, h, AB, N):
        """Loss terms on a batch of windows X (b, H + 1, n), U (b, H, m), weights wts (b,),
        horizon h."""
        b, L1, n = X.shape
        m = U.shape[2]
        Psi = lift(X.reshape(-1, n)).reshape(b, L1, N)
        Z = Psi - lift(goal_t)
        V = U - u0
        Z0 = Z[:, :-1].reshape(-1, N)
        Z1 = Z[:, 1:].reshape(-1, N)
        V0 = V.reshape(-1, m)
        var = Z0.var(dim=0) + _EPS  # per lifted coordinate: shrinking a feature gains nothing
        wts = wts / wts.mean()
        w_rows = wts.repeat_interleave(L1 - 1)  # the window's weight for each of its transitions

        w_fit = w_rows if self.goal_width is not None else None  # (unweighted: the paper's fits)
        form = self._form
        K = self._lstsq(torch, Z0, Z1, w_fit)  # (N, N): Z1 ≈ Z0 K
        W_ls = self._lstsq(torch, form.regressors(Z0, V0, _torch_cat(torch)), Z1, w_fit)
        P_ls = form.split(W_ls)
        A_ls, B_ls = P_ls["A"], P_ls["B"]
        # the named parameters are split out of W once and shared by every term below: the
        # graph then sums their gradients in the order the linear trainer always has (one more
        # slice of W per use changes the float rounding, and models/pendulum_dkrc with it)
        P = P_ls if AB is None else form.split(AB)
        res = Z1
        for part in self._products(Z0, V0, P):
            res = res - part
        terms = {
            "linearity": _weighted_nmse(Z1 - Z0 @ K, var, w_rows),
            "residual": _weighted_nmse(res, var, w_rows),
        }
        # k-step rollout in the lift from the first state of each window, and the state read
        # out of it (the state block of z with include_state, else a batch least-squares C)
        Xd = X.to(Z.dtype)
        Ex = Xd - goal_t.to(Z.dtype)
        var_x = Ex.reshape(-1, n).var(dim=0) + _EPS
        if self.include_state:
            def read(z):
                return z[..., :n]
        else:
            C = self._lstsq(torch, Z.reshape(-1, N), Ex.reshape(-1, n))  # (N, n)

            def read(z):
                return z @ C
        ez, ex = self._rollout_errors(torch, Z, V, Ex, P, read, var, var_x, wts, h)
        acc_z = acc_x = 0.0
        for k in range(h):
            acc_z = acc_z + ez[k]
            acc_x = acc_x + ex[k]
        terms["kstep"] = acc_z / h
        terms["state"] = acc_x / h
        share = self._relative_share()
        kz = self._step_mean(ez, terms["kstep"], share)
        kx = self._step_mean(ex, terms["state"], share)
        l1 = [Pk.abs().mean() for Pk in P_ls.values()]
        terms["l1"] = l1[0]
        for x in l1[1:]:
            terms["l1"] = terms["l1"] + x
        terms["rank_surrogate"] = (self._rank_surrogate(torch, A_ls, B_ls) if self.w_rank > 0
                                   else torch.zeros((), dtype=Z.dtype))
        terms["objective"] = (self.w_linearity * terms["linearity"] + self.w_residual * terms["residual"]
                              + self.w_kstep * kz + self.w_state * kx
                              + self.w_l1 * terms["l1"]
                              + self.w_rank * terms["rank_surrogate"])
        return terms

    def _rollout_errors(self, torch, Z, V, Ex, P, read, var, var_x, wts, h):
        """The k-step errors of a batch: lists ez, ex of h scalars, step k's lifted and state
        error (:func:`_weighted_nmse`) of the rollout from each window's first lifted state.

        Z (b, h + 1, N) and V (b, h, m) are the lifted windows and inputs, Ex (b, h + 1, n) the
        states less the goal, P the form's named parameters, ``read`` the state read-out of z.
        The rollout runs step by step; the errors of all steps are formed at once on the stacked
        (h, b, ·) tensors, a few tensor operations instead of a dozen a step (most of a
        long-horizon batch's time besides the network). The numbers are those of forming the
        errors step by step, and so is the order in which autograd adds up every gradient, which
        decides the round-off: each state enters the errors through a view made right after it,
        so its gradient through the next step still arrives before its errors'; every step
        still takes its own view of the parameters (the rank surrogate's gradient reaches A and
        B first and the steps' are added to it one by one); and var's gradient adds the steps'
        parts last step first (:func:`_div_by_var`). ``tests/test_dkrc.py`` trains both ways
        and compares the models bit for bit.
        """
        Zk, Vk = Z.unbind(1), V.unbind(1)
        z = Zk[0]
        zs, xs = [], []
        for k in range(h):
            z = self._step(z, Vk[k], P)
            zs.append(z.view_as(z))
            xs.append(read(z))
        Tz = torch.stack(Zk[1: h + 1])
        Tx = Ex[:, 1: h + 1].transpose(0, 1).contiguous()
        ez = _step_nmse(torch, torch.stack(zs) - Tz, var, wts).unbind(0)
        ex = _step_nmse(torch, torch.stack(xs) - Tx, var_x, wts).unbind(0)
        return list(ez), list(ex)

    def _relative_share(self) -> float:
        """The share a of the relative step weighting in the k-step loss: 0 for "uniform", 1 for
        "relative", else the number given (checked to lie in [0, 1])."""
        w = self.kstep_weighting
        if isinstance(w, str):
            if w not in _KSTEP_WEIGHTINGS:
                raise ValueError(f"kstep_weighting must be one of {_KSTEP_WEIGHTINGS} or a number "
                                 f"in [0, 1] (the relative weighting's share), got {w!r}")
            return 0.0 if w == "uniform" else 1.0
        if isinstance(w, (bool, np.bool_)) or not isinstance(w, (int, float, np.integer, np.floating)):
            raise TypeError(f"kstep_weighting must be 'uniform', 'relative' or a number in [0, 1], "
                            f"got {type(w).__name__}")
        if not 0.0 <= float(w) <= 1.0:
            raise ValueError(f"kstep_weighting={w} is outside [0, 1]: give the relative "
                             f"weighting's share (0 = 'uniform', 1 = 'relative')")
        return float(w)

    @classmethod
    def _step_mean(cls, errors, mean, share):
        """The k-step loss term from the per-step errors and their plain ``mean``: the mean
        itself (share 0, uniform), :meth:`_relative_mean` (share 1), else
        (1 − share) · mean + share · relative mean — always the mean's value, the gradient
        blended."""
        if share == 0.0:
            return mean
        if share == 1.0:
            # each step's error divided by its own (detached) size, times the mean's: the same
            # value as the uniform mean, but every horizon moves the lift by its relative error
            return cls._relative_mean(errors)
        return (1.0 - share) * mean + share * cls._relative_mean(errors)

    @staticmethod
    def _relative_mean(errors):
        """mean_k e_k · (ē / e_k) with the factor detached: the value of the mean ē, the
        gradient of ē · mean_k log e_k."""
        mean = sum(e.detach() for e in errors) / len(errors)
        out = 0.0
        for e in errors:
            out = out + e * (mean / (e.detach() + _EPS))
        return out / len(errors)

    def _products(self, Z, V, P):
        """The form's step split by regressor block, rows: [Z Aᵀ, V Bᵀ, (v ⊗ z) W_H] for the
        named parameters P (:meth:`ModelForm.split`; torch or numpy)."""
        out = []
        N = self._form.n_lift
        for block, (name, shape) in zip(self._form.regressor_blocks(Z, V), self._form.param_layout()):
            Pk = P[name]
            if len(shape) == 2:
                out.append(block @ Pk.T)
            else:  # (k, N, N) -> the (k N, N) rows of W that multiply v ⊗ z
                out.append(block @ Pk.swapaxes(1, 2).reshape(-1, N))
        return out

    def _step(self, Z, V, W):
        """z⁺ = g(z, v) W for rows Z (b, N), V (b, m): the form's step (torch or numpy).

        ``W`` is the stacked parameter matrix (p, N) or the form's named parameters (a dict from
        :meth:`ModelForm.split`, shared across steps in training).
        """
        P = W if isinstance(W, dict) else self._form.split(W)
        parts = self._products(Z, V, P)
        out = parts[0]
        for p in parts[1:]:
            out = out + p
        return out

    def _rank_surrogate(self, torch, A, B):
        """Differentiable stand-in for N − rank ctrb(A, B), on the Arnoldi residuals.

        :func:`controllability_rank` builds an orthonormal basis of the Krylov space of
        B, AB, A²B, … and counts a new direction when the part of the next vector orthogonal to
        the basis so far has relative size r_j above a tolerance. Here the basis Q is built the
        same way (numpy, no gradient); the residuals r_j are then recomputed from A and B in one
        vectorised expression with Q held fixed, which gives their gradient. The surrogate is
        mean_j max(0, log(rank_tol / r_j)): zero when every direction is reached with a relative
        residual above ``rank_tol``, growing (with a gradient) as directions are being lost.
        """
        N, m = B.shape
        An, Bn = A.detach().cpu().numpy(), B.detach().cpu().numpy()
        Q = np.zeros((N, 0))
        srcs, before = [], []  # source of each candidate (-1 - j: column j of B; k: A q_k)
        queue = [(-1 - j, Bn[:, j]) for j in range(m)]
        while queue and Q.shape[1] < N:
            nxt = []
            for src, v in queue:
                if Q.shape[1] >= N:
                    break
                w = v - Q @ (Q.T @ v)
                w = w - Q @ (Q.T @ w)
                srcs.append(src)
                before.append(Q.shape[1])
                nw = np.linalg.norm(w)
                if nw > 1e-300:
                    Q = np.hstack([Q, (w / nw)[:, None]])
                    nxt.append((Q.shape[1] - 1, An @ Q[:, -1]))
            queue = nxt
        Qt = torch.as_tensor(Q, dtype=A.dtype, device=A.device)
        cols = [B[:, -1 - s] if s < 0 else A @ Qt[:, s] for s in srcs]
        V = torch.stack(cols, dim=1)  # (N, K) the candidate vectors
        mask = torch.as_tensor(np.arange(Q.shape[1])[:, None] < np.array(before)[None, :],
                               dtype=A.dtype, device=A.device)
        R = V - Qt @ (mask * (Qt.T @ V))
        r = R.norm(dim=0) / (V.norm(dim=0) + 1e-300)
        return torch.relu(math.log(self.rank_tol) - torch.log(r + 1e-300)).mean()

    def _epoch_fit(self, torch, lift, train, goal_t, u0, dev, tdt):
        """The form's stacked parameters W (p, N) by :func:`fit_form` on the lifted training set
        (numpy, the model's own path)."""
        X, U, Y = train.snapshots()
        g = lift(goal_t)
        Z = (lift(torch.as_tensor(X, dtype=tdt, device=dev)) - g).cpu().numpy()
        Zn = (lift(torch.as_tensor(Y, dtype=tdt, device=dev)) - g).cpu().numpy()
        if not (np.all(np.isfinite(Z)) and np.all(np.isfinite(Zn))):
            raise TrainingDivergedError(
                "DKRC training diverged: the lifted training states are no longer finite (the "
                f"weights blew up); try a smaller lr (now {self.lr}), grad_clip or dtype='float64'")
        w = (None if self.goal_width is None else
             goal_weights(X, goal_t.cpu().numpy()[0], self.scale_, self.goal_width, self.weight_floor))
        params = fit_form(self._form, Z, U - u0.detach().cpu().numpy(), Zn, self.ridge, weights=w)
        if not self.include_state:  # read-out for the validation loss
            self._C_val = np.linalg.lstsq(Z, X - goal_t.cpu().numpy(), rcond=None)[0]
        return self._form.stack(params)

    def _val_loss(self, torch, lift, X, U, wts, goal_t, u0, W, n) -> float:
        """Mean over steps 1..H of the state prediction error (per-state variance-normalised,
        windows weighted as in training)."""
        wts = wts / wts.mean()
        P = {k: torch.as_tensor(v, dtype=torch.float64, device=X.device)
             for k, v in self._form.split(W).items()}
        b, L1, _ = X.shape
        N = W.shape[1]
        Psi = lift(X.reshape(-1, n)).reshape(b, L1, N)
        Z = Psi - lift(goal_t)
        V = U - u0
        Xs = X.to(torch.float64)
        var_x = Xs.reshape(-1, n).var(dim=0) + _EPS
        z = Z[:, 0]
        acc = 0.0
        for k in range(L1 - 1):
            z = self._step(z, V[:, k], P)
            if self.include_state:
                acc += float(_weighted_nmse(z[:, :n] - Z[:, k + 1, :n], var_x, wts))
            else:
                C = torch.as_tensor(self._C_val, dtype=torch.float64, device=X.device)
                acc += float(_weighted_nmse(z @ C - (Xs[:, k + 1] - goal_t.to(torch.float64)),
                                            var_x, wts))
        return acc / (L1 - 1)
