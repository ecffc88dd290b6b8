"""Adapters to peer tools, for side-by-side comparisons on the same problem (the extra ``peers``).

koopctl never needs these packages: each is imported lazily, by :func:`import_peer`, inside the
adapter that uses it, and a missing one raises :class:`~koopctl.DependencyNotInstalled` with a
one-line message (``studies/peer_benchmark.py`` prints it and skips that peer's rows).

- :class:`DoMPCController`: do-mpc's MPC (IPOPT, its only NLP solver) on a koopctl
  :class:`~koopctl.OptimalControlProblem`, the same dynamics Function, stage and terminal
  weights, outputs, horizon and input bounds that a koopctl MPC solves, behind koopctl's
  controller protocol (state in, bounded input out, ``last_*``), so :func:`koopctl.evaluate`
  runs it on the same seeds as koopctl's own controllers.
- :func:`fit_pykoop_edmd`: pykoop's EDMD (``SplitPipeline`` lifting the state only, the input
  entering linearly, as in koopctl's linear form) on a :class:`~koopctl.Dataset`, returned as
  a :class:`PeerKoopmanModel` that :func:`koopctl.metrics.prediction_rmse` evaluates on the
  same start points as a koopctl model.
- :func:`rl_learning_curve`: a Stable-Baselines3 agent's evaluation return against environment
  samples (checkpoints of one training run), in the columns of
  :attr:`koopctl.LearningResult.history`.
"""
from __future__ import annotations

import importlib
import time
from importlib import metadata
from typing import Any, Mapping, Optional, Sequence

import casadi as ca
import numpy as np

from ._validation import DependencyNotInstalled, ShapeError, as_1d, check_positive_int
from .controllers.base import Controller
from .controllers.ocp import OptimalControlProblem
from .data import Dataset

__all__ = ["PEER_PACKAGES", "import_peer", "peer_versions", "DoMPCController",
           "PeerKoopmanModel", "fit_pykoop_edmd", "feature_mismatch", "rl_learning_curve",
           "plot_step_times", "plot_ident"]

#: distribution name -> import name of every peer the comparisons know
PEER_PACKAGES = {"do-mpc": "do_mpc", "pykoop": "pykoop", "pykoopman": "pykoopman",
                 "stable-baselines3": "stable_baselines3"}

_HINT = {"stable-baselines3": 'pip install "koopctl[rl]"'}


def import_peer(name: str):
    """Import a peer package by its distribution name, or raise with a one-line reason.

    Parameters
    ----------
    name : str
        A key of :data:`PEER_PACKAGES` (``"do-mpc"``, ``"pykoop"``, ``"pykoopman"``,
        ``"stable-baselines3"``).

    Returns
    -------
    module

    Raises
    ------
    DependencyNotInstalled
        The package is missing or fails to import; the message is one line with the import
        error and the install hint.
    ValueError
        ``name`` is not a known peer.
    """
    if name not in PEER_PACKAGES:
        raise ValueError(f"unknown peer {name!r}; known peers: {', '.join(PEER_PACKAGES)}")
    import warnings

    try:
        with warnings.catch_warnings():  # do-mpc warns about its optional ONNX / OPC UA parts
            warnings.simplefilter("ignore")
            return importlib.import_module(PEER_PACKAGES[name])
    except Exception as exc:  # noqa: BLE001 - missing, blocked or broken: all mean "skip"
        reason = " ".join(f"{type(exc).__name__}: {exc}".split())
        hint = _HINT.get(name, 'pip install "koopctl[peers]"')
        raise DependencyNotInstalled(f"{name} is not available ({reason}); {hint}") from None


def peer_versions() -> dict[str, Optional[str]]:
    """Installed version of every peer in :data:`PEER_PACKAGES` (None when not installed)."""
    out = {}
    for dist in PEER_PACKAGES:
        try:
            out[dist] = metadata.version(dist)
        except metadata.PackageNotFoundError:
            out[dist] = None
    return out


# ------------------------------------------------------------------------------------- do-mpc
class DoMPCController(Controller):
    """do-mpc's MPC solving a koopctl :class:`~koopctl.OptimalControlProblem`, as a controller.

    The do-mpc model is ``do_mpc.model.Model("discrete")`` with state s (the OCP's state) and
    input w, ``s⁺ = ocp.dynamics(s, w)``; the objective is do-mpc's
    Σ_{k<L} lterm(s_k, w_k) + mterm(s_L) with lterm = h(s)ᵀQh(s) + wᵀRw and
    mterm = h_T(s)ᵀPh_T(s) (h, h_T, Q, R, P the OCP's), no Δu penalty, and the OCP's input
    bounds: the problem the koopctl MPC built on the same ``ocp`` solves. do-mpc transcribes it
    by multiple shooting and solves it with IPOPT, warm-started from its previous solution (its
    default). At the first call after :meth:`reset` the guess is the measured state held over
    the horizon and w = 0 (do-mpc's ``set_initial_guess``).

    Parameters
    ----------
    ocp : OptimalControlProblem
        The problem, e.g. ``ctrl.ocp`` of a :class:`~koopctl.NonlinearMPC` or
        :class:`~koopctl.LinearMPC`.
    state_map : casadi.Function, optional
        x (n, 1) -> s (n_s, 1): the OCP's state from the measured state (for a lifted OCP the
        model's lift, ``model.to_casadi()["lift"]``). Default: the identity.
    u0 : array_like, (m,), optional
        Applied input u = u0 + w_0 (the model's ``u0_``); default zeros.
    nlpsol_opts : dict, optional
        do-mpc's ``settings.nlpsol_opts`` (IPOPT options, e.g. ``{"ipopt.hessian_constant":
        "yes"}`` for a QP); IPOPT's output is suppressed either way.
    qp_friendly : bool
        For a linear-quadratic OCP: tell IPOPT that the Hessian and the constraint Jacobians
        are constant (``hessian_constant``, ``jac_c_constant``, ``jac_d_constant``), so it
        evaluates them once per solve. Refused (ValueError) for a problem that is not a QP.

    Attributes
    ----------
    mpc : do_mpc.controller.MPC
    bounds_ : tuple of ndarray
        ``(low, high)`` in u.
    """

    def __init__(self, ocp: OptimalControlProblem, state_map: Optional[ca.Function] = None,
                 u0: Any = None, nlpsol_opts: Optional[Mapping[str, Any]] = None,
                 qp_friendly: bool = False) -> None:
        if not isinstance(ocp, OptimalControlProblem):
            raise TypeError(f"ocp must be a koopctl OptimalControlProblem, got {type(ocp).__name__}")
        do_mpc = import_peer("do-mpc")
        ns, m = ocp.n_state, ocp.n_input
        if state_map is not None:
            if not isinstance(state_map, ca.Function):
                raise TypeError(f"state_map must be a casadi.Function, got {type(state_map).__name__}")
            if state_map.size_out(0) != (ns, 1):
                raise ShapeError(f"state_map must return the OCP's state ({ns}, 1); it returns "
                                 f"{state_map.size_out(0)}")
            self.n_state = state_map.size1_in(0)
        else:
            self.n_state = ns
        self.n_input = m
        self.ocp = ocp
        self._map = state_map
        self._u0 = np.zeros(m) if u0 is None else as_1d(u0, "u0", m)
        lo, hi = ocp.bounds
        self.bounds_ = (self._u0 + lo, self._u0 + hi)
        opts = dict(nlpsol_opts or {})
        if qp_friendly:
            if not ocp.is_linear_quadratic:
                raise ValueError("qp_friendly=True needs a linear-quadratic problem (linear "
                                 "dynamics and affine outputs); this ocp is not one")
            opts.update({"ipopt.hessian_constant": "yes", "ipopt.jac_c_constant": "yes",
                         "ipopt.jac_d_constant": "yes"})
        self.qp_friendly = bool(qp_friendly)

        model = do_mpc.model.Model("discrete", "SX")
        s = model.set_variable("_x", "s", shape=(ns, 1))
        w = model.set_variable("_u", "w", shape=(m, 1))
        model.set_rhs("s", ocp.dynamics(s, w))
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        st = mpc.settings
        st.n_horizon = ocp.horizon
        st.t_step = 1.0
        st.store_full_solution = False
        st.store_lagr_multiplier = False
        st.nlpsol_opts.update(opts)
        st.supress_ipopt_output()
        y = ocp.cost_output(s)
        yT = ocp.terminal_output(s)
        lterm = ca.bilin(ca.DM(ocp.Q), y, y) + ca.bilin(ca.DM(ocp.R), w, w)
        mterm = ca.bilin(ca.DM(ocp.P), yT, yT)
        mpc.set_objective(mterm=mterm, lterm=lterm)
        mpc.set_rterm(w=0.0)
        for side, val in (("lower", lo), ("upper", hi)):
            if np.any(np.isfinite(val)):
                mpc.bounds[side, "_u", "w"] = val
        mpc.setup()
        self.mpc = mpc
        self._fresh = True
        self._init_status()

    def reset(self) -> None:
        """Forget the warm start and do-mpc's stored history; call at the start of each episode."""
        self._init_status()
        self._fresh = True

    def ocp_state(self, x: Any) -> np.ndarray:
        """The OCP's state s (n_s,) for a measured state x (n,)."""
        x = as_1d(x, "state", self.n_state)
        return x.copy() if self._map is None else np.array(self._map(x)).ravel()

    def _control(self, x: np.ndarray) -> np.ndarray:
        s0 = self.ocp_state(x)[:, None]
        mpc = self.mpc
        if self._fresh:
            mpc.reset_history()
            mpc.x0 = s0
            mpc.u0 = np.zeros((self.n_input, 1))
            mpc.set_initial_guess()
            self._fresh = False
        w = np.asarray(mpc.make_step(s0), dtype=float).ravel()
        stats = mpc.solver_stats
        self.last_success = bool(stats.get("success", False))
        self.last_status = str(stats.get("return_status", ""))
        self.last_iterations = int(stats.get("iter_count", -1))
        lo, hi = self.ocp.bounds
        return self._u0 + np.clip(w, lo, hi)  # IPOPT's interior point: round-off at the bounds

    def objective(self) -> float:
        """do-mpc's own NLP objective at its last solution (the value IPOPT minimised)."""
        mpc = self.mpc
        f = ca.Function("f", [mpc.nlp["x"], mpc.nlp["p"]], [mpc.nlp["f"]])
        return float(f(mpc.opt_x_num.cat, mpc.opt_p_num.cat))

    @property
    def plan_(self) -> tuple[np.ndarray, np.ndarray]:
        """The last solution: S (L+1, n_s) predicted OCP states and U (L, m) inputs u."""
        opt = self.mpc.opt_x_num
        L = self.ocp.horizon
        S = np.hstack([np.array(opt["_x", k, 0, -1]) for k in range(L + 1)]).T
        W = np.hstack([np.array(opt["_u", k, 0]) for k in range(L)]).T
        return S, W + self._u0

    def __repr__(self) -> str:
        return (f"DoMPCController(horizon={self.ocp.horizon}, n_s={self.ocp.n_state}, "
                f"qp_friendly={self.qp_friendly})")


# ------------------------------------------------------------------------------------- pykoop
class PeerKoopmanModel:
    """A peer's fitted linear Koopman model z⁺ = A z + B u, x = retract(z), on batches.

    It has the ``lift``, ``step_lifted`` and ``output`` that
    :func:`koopctl.metrics.prediction_errors` rolls forward, so a peer's prediction is scored
    on exactly the start points and inputs of a koopctl model.

    Attributes
    ----------
    A_ : ndarray, (N, N)
    B_ : ndarray, (N, m)
    n_lift_ : int
    fit_time_s : float
        Wall time of the peer's ``fit``.
    estimator : object
        The peer's fitted estimator.
    """

    def __init__(self, estimator: Any, lift, output, A: np.ndarray, B: np.ndarray,
                 fit_time_s: float) -> None:
        self.estimator = estimator
        self._lift, self._output = lift, output
        self.A_, self.B_ = A, B
        self.n_lift_ = A.shape[0]
        self.fit_time_s = float(fit_time_s)

    def lift(self, X: Any) -> np.ndarray:
        """Lifted states Z (k, N) of states X (k, n)."""
        return self._lift(np.asarray(X, dtype=float))

    def step_lifted(self, Z: Any, U: Any) -> np.ndarray:
        """One step in the lift: Z (k, N), U (k, m) -> (k, N)."""
        return np.asarray(Z) @ self.A_.T + np.asarray(U) @ self.B_.T

    def output(self, Z: Any) -> np.ndarray:
        """States X (k, n) read out of lifted states Z (k, N)."""
        return self._output(np.asarray(Z))


def _episodes_matrix(data: Dataset) -> np.ndarray:
    """pykoop's layout: one row per time step, [episode, x (n), u (m)], the last state dropped."""
    rows = []
    for i, (x, u) in enumerate(zip(data.states, data.inputs)):
        rows.append(np.hstack([np.full((u.shape[0], 1), float(i)), x[:-1], u]))
    return np.vstack(rows)


def fit_pykoop_edmd(data: Dataset, order: int = 2, alpha: float = 0.0) -> PeerKoopmanModel:
    """pykoop's EDMD with a polynomial lift of the state, the input entering linearly.

    ``pykoop.KoopmanPipeline(lifting_functions=[("split", SplitPipeline(
    lifting_functions_state=[("pl", PolynomialLiftingFn(order))], lifting_functions_input=None))],
    regressor=Edmd(alpha))``: the lift is the state followed by its monomials of degree 2 to
    ``order`` (koopctl's :class:`~koopctl.Polynomial` with the same degree), no constant, and
    z⁺ = A z + B u is fitted in the raw (not goal-shifted) lift.

    Parameters
    ----------
    data : Dataset
        Training trajectories.
    order : int
        Highest total degree of the monomials.
    alpha : float
        Tikhonov weight of pykoop's ``Edmd``.

    Returns
    -------
    PeerKoopmanModel

    Raises
    ------
    DependencyNotInstalled
        pykoop is missing.
    """
    pykoop = import_peer("pykoop")
    if not isinstance(data, Dataset):
        raise TypeError(f"data must be a koopctl.Dataset, got {type(data).__name__}")
    order = check_positive_int(order, "order")
    n, m = data.n_state, data.n_input
    X = _episodes_matrix(data)
    kp = pykoop.KoopmanPipeline(
        lifting_functions=[("split", pykoop.SplitPipeline(
            lifting_functions_state=[("pl", pykoop.PolynomialLiftingFn(order=order))],
            lifting_functions_input=None))],
        regressor=pykoop.Edmd(alpha=float(alpha)))
    t0 = time.perf_counter()
    kp.fit(X, n_inputs=m, episode_feature=True)
    fit_s = time.perf_counter() - t0
    N = kp.n_states_out_
    coef = np.asarray(kp.regressor_.coef_)  # (N + m, N): z⁺ᵀ = [zᵀ uᵀ] coef
    A, B = coef[:N].T, coef[N:].T

    def lift(Xs):
        return kp.lift_state(Xs, episode_feature=False)

    def output(Z):
        return kp.retract_state(Z, episode_feature=False)

    if B.shape != (N, m):
        raise ShapeError(f"pykoop's coefficients have an unexpected shape {coef.shape}")
    return PeerKoopmanModel(kp, lift, output, A, B, fit_s)


def feature_mismatch(F1: Any, F2: Any) -> float:
    """How far two lifts are from holding the same features in any order.

    Parameters
    ----------
    F1, F2 : array_like, (k, N)
        The two lifts evaluated on the same k states.

    Returns
    -------
    float
        max over the columns of F1 of the smallest max-abs difference to a column of F2, and the
        same the other way round (0 when the columns are the same set); inf for other widths.
    """
    F1, F2 = np.asarray(F1, dtype=float), np.asarray(F2, dtype=float)
    if F1.ndim != 2 or F1.shape != F2.shape:
        return float("inf")
    D = np.abs(F1[:, :, None] - F2[:, None, :]).max(axis=0)  # (N, N)
    return float(max(D.min(axis=1).max(), D.min(axis=0).max()))


# ------------------------------------------------------------------------------ RL learning curve
def rl_learning_curve(env: Any, algo: str, steps: int, every: int,
                      evaluation: Mapping[str, Sequence[int]], seed: int = 0,
                      hyperparams: Optional[dict[str, Any]] = None,
                      episode_steps: Optional[int] = None, progress: bool = False,
                      num_threads: Optional[int] = 1):
    """An SB3 agent's evaluation return against environment samples, from one training run.

    :func:`koopctl.train_rl` with a checkpoint every ``every`` steps (the checkpoints read
    nothing random, so the final policy is the one trained without them); each checkpoint's
    deterministic actor is run by :func:`koopctl.evaluate` from each start on its seeds.

    Parameters
    ----------
    env : EnvPreset
    algo : {"ddpg", "td3", "sac"}
    steps : int
        Training steps (environment samples).
    every : int
        Checkpoint spacing in environment samples.
    evaluation : mapping of start -> seeds
        e.g. ``{"reset": range(50), "hanging": range(20)}``.
    seed : int
    hyperparams : dict, optional
        Overrides of the RL Zoo settings (see :func:`koopctl.train_rl`).
    episode_steps : int, optional
        Evaluation episode length (default the env's).
    progress : bool
    num_threads : int, optional
        torch threads while training.

    Returns
    -------
    pandas.DataFrame
        One row per checkpoint: ``env_samples``, ``return_<start>``, ``std_<start>``,
        ``success_<start>``, and ``train_time_s`` (the whole training's wall time).
    """
    import pandas as pd

    from .baselines import train_rl
    from .envs import evaluate

    steps = check_positive_int(steps, "steps")
    every = check_positive_int(every, "every")
    marks = list(range(every, steps + 1, every))
    pol = train_rl(env, algo, steps=steps, seed=seed, hyperparams=hyperparams, progress=progress,
                   num_threads=num_threads, checkpoints=marks)
    rows = []
    for k, p in pol.checkpoints:
        row = {"env_samples": int(k)}
        for st, seeds in evaluation.items():
            df = evaluate(env, p, seeds=list(seeds), start=st, steps=episode_steps, progress=False)
            row[f"return_{st}"] = float(df["return"].mean())
            row[f"std_{st}"] = float(df["return"].std(ddof=0))
            row[f"success_{st}"] = float(df["success"].astype(float).mean())
        rows.append(row)
    return pd.DataFrame(rows).assign(train_time_s=round(float(pol.meta["train_time_s"]), 1))


# ------------------------------------------------------------------------------------- figures
def plot_step_times(steps, summary, path, title: Optional[str] = None):
    """Time per controller call on a log axis, one panel per model, wall and CPU time.

    Parameters
    ----------
    steps : pandas.DataFrame
        One row per call: ``model``, ``controller``, ``wall_ms``, ``cpu_ms``.
    summary : pandas.DataFrame
        One row per (model, controller) with ``mean_return`` and ``success_rate``.
    path : path-like
        PNG to write.
    """
    from .plots import _plt, _save

    plt = _plt()
    models = list(dict.fromkeys(summary["model"]))
    fig, axes = plt.subplots(1, len(models), figsize=(6.6 * len(models), 0.55 * summary.groupby("model").size().max() + 1.8),
                             squeeze=False)
    for ax, mod in zip(axes[0], models):
        rows = summary[summary.model == mod].reset_index(drop=True)
        for i, r in rows.iterrows():
            st = steps[(steps.model == mod) & (steps.controller == r.controller)]
            for off, col, c in ((-0.17, "wall_ms", "C0"), (0.17, "cpu_ms", "C1")):
                v = st[col].to_numpy()
                ax.boxplot([v], positions=[i + off], vert=False, widths=0.28, showfliers=False,
                           whis=(5, 95), patch_artist=True,
                           boxprops={"facecolor": c, "alpha": 0.6}, medianprops={"color": "k"})
        ax.set_xscale("log")
        ax.set_yticks(range(len(rows)))
        ax.set_yticklabels([f"{r.controller}\nreturn {r.mean_return:.0f}, {100 * r.success_rate:.0f} % up"
                            for r in rows.itertuples()], fontsize=7)
        ax.invert_yaxis()
        ax.set_xlabel("ms per step (box: quartiles, whiskers 5–95 %; blue wall, orange CPU)")
        ax.set_title(mod, fontsize=9)
        ax.grid(True, which="both", axis="x", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_ident(df, horizons: Sequence[int], state_names: Sequence[str], path,
               title: Optional[str] = None):
    """Multi-step prediction RMSE per state and tool, one panel per horizon (log axis).

    Parameters
    ----------
    df : pandas.DataFrame
        One row per (tool, dictionary) with ``rmse<h>_<state>`` columns.
    """
    from .plots import _plt, _save

    plt = _plt()
    fig, axes = plt.subplots(1, len(horizons), figsize=(5.4 * len(horizons), 3.6), squeeze=False)
    labels = [f"{r.tool}\n{r.dictionary}" for r in df.itertuples()]
    width = 0.8 / max(1, len(state_names))
    for ax, h in zip(axes[0], horizons):
        for j, name in enumerate(state_names):
            ax.bar(np.arange(len(df)) + (j - (len(state_names) - 1) / 2) * width,
                   df[f"rmse{h}_{name}"], width, label=name)
        ax.set_xticks(np.arange(len(df)))
        ax.set_xticklabels(labels, fontsize=7)
        ax.set_yscale("log")
        ax.set_title(f"{h}-step prediction RMSE", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(True, axis="y", which="both", alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)
