"""The one optimal control formulation of koopctl, in CasADi, and its transcriptions.

:class:`OptimalControlProblem` states the finite-horizon problem

    minimise    Σ_{k=0}^{L-1} ( h(s_k)ᵀ Q h(s_k) + w_kᵀ R w_k ) + h_T(s_L)ᵀ P h_T(s_L)
    subject to  s_{k+1} = f(s_k, w_k),   s_0 = ŝ,   w_lo ≤ w_k ≤ w_hi,   [s_lo ≤ s_k ≤ s_hi, k ≥ 1]

for any dynamics Function ``f(s, w) -> s_next``, cost output ``h`` and terminal output ``h_T``.
It knows nothing about Koopman models: a lifted linear step, the step through a lift, or a
true-model step all plug in the same way. Six transcriptions are built from it, each once,
then called every sample with a warm start:

- :meth:`OptimalControlProblem.condensed_qp` (:mod:`.condensed_qp`) — linear dynamics and
  affine outputs only: the states are eliminated (condensing), leaving a dense box-constrained
  QP in the inputs solved through CasADi's ``conic`` interface. The Hessian and the map
  s0 -> gradient are computed once at build time; an ill-conditioned one is pre-stabilised.
- :meth:`OptimalControlProblem.scheduled_qp` (:mod:`.scheduled_qp`) — dynamics
  s⁺ = A s + B(s) w + f0 (a linear drift and an input matrix that depends on the state, such
  as a bilinear model): the input matrix is evaluated along a given state schedule, which
  makes the problem a linear time-varying QP, condensed every sample from precomputed powers
  of A (output Markov parameters).
- :meth:`OptimalControlProblem.real_time_iteration` (:mod:`.real_time_iteration`) — any smooth
  dynamics: one Gauss–Newton SQP step per call on the condensed QP of the problem linearised
  along a given plan (the real-time iteration of Diehl et al., as in acados): along the
  rollout of the plan's inputs (single shooting, optional Armijo line search on the exact
  objective) or along given plan states with their gaps (multiple shooting).
- :meth:`OptimalControlProblem.sequential_qp` (:mod:`koopctl.controllers.sqp`) — the same
  condensed step with the exact Hessian, iterated to convergence.
- :meth:`OptimalControlProblem.multiple_shooting` (:mod:`.multiple_shooting`) — states × time
  and inputs × time decision variables, interleaved stage by stage ``[s_0, w_0, s_1, w_1, ...,
  s_L]``, solved by an NLP plugin (IPOPT by default) or, for a linear-quadratic problem, by a
  QP plugin (the interleaving is the layout HPIPM and FATROP expect).
- :meth:`OptimalControlProblem.single_shooting` (:mod:`.single_shooting`) — inputs × time
  decision variables only, the states by rollout, an NLP plugin.

Every transcription exposes a CasADi Function with named inputs and outputs (``.function``)
and a ``solve`` (``step`` for the real-time iteration) method that returns an
:class:`OCPSolution` with rows = time steps. The Functions are called through their zero-copy
buffers (:mod:`.qp`).

HPIPM segfaulted on a dense condensed QP here (it needs the stage structure), so HPIPM and
FATROP are accepted only by :meth:`OptimalControlProblem.multiple_shooting`.

Box-QP answers are certified (:func:`box_qp_residual`, :mod:`.qp`): a solve whose residual
exceeds ``kkt_tol`` is reported as failed, whatever the plugin's own status says.

Layout: :mod:`.problem` (the problem), :mod:`.solution` (:class:`OCPSolution` and the plan
checks the transcriptions share), :mod:`.riccati` (DARE), :mod:`.qp` (plugin options, buffered
calls, the box-QP certificate, the conditioning limit), and one module per transcription. A
transcription module never imports :mod:`.problem` at run time (only for type hints); the
problem imports the transcriptions to build them.
"""
from .qp import (
    _COND_PRESTABILISE,
    _STAGEWISE_ONLY,
    CONDITION_LIMIT,
    NLP_SOLVER_OPTIONS,
    QP_SOLVER_OPTIONS,
    _box_residual_mx,
    _Buffered,
    _certify,
    _condition,
    _merge,
    _stat_iterations,
    _stat_status,
    available_qp_solvers,
    box_qp_residual,
)
from .riccati import (
    _UNREACHABLE,
    DareSolution,
    _dare_attempts,
    _dare_on_stabilisable_part,
    _describe_modes,
    solve_dare,
    terminal_dare,
    unstable_modes,
)
from .solution import OCPSolution, _check_input_bounds, _input_guess, _slack
from .condensed_qp import CondensedQP, _propagation
from .scheduled_qp import ScheduledQP
from .real_time_iteration import RealTimeIteration
from .multiple_shooting import MultipleShooting
from .single_shooting import SingleShooting
from .problem import OptimalControlProblem

__all__ = [
    "OptimalControlProblem",
    "OCPSolution",
    "CondensedQP",
    "RealTimeIteration",
    "MultipleShooting",
    "SingleShooting",
    "ScheduledQP",
    "DareSolution",
    "solve_dare",
    "terminal_dare",
    "unstable_modes",
    "QP_SOLVER_OPTIONS",
    "NLP_SOLVER_OPTIONS",
    "box_qp_residual",
]
