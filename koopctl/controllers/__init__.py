"""Controllers: one optimal control formulation (the ocp/ subpackage), and LQR, linear MPC, nonlinear MPC and
true-model oracles built on it (:class:`OracleMPC` for Pendulum-v1, :class:`TrueModelMPC` for
any preset with ``true_dynamics()``). Every controller maps a state to a bounded input,
``u = ctrl(x)``, and reports its last solve in ``last_success``, ``last_status``,
``last_iterations`` and ``last_solve_time``.
"""
from .base import Controller, TimedController
from .estimation import DisturbanceEstimator
from .lqr import LQR
from .mpc import LinearMPC, NonlinearMPC
from .ocp import (
    NLP_SOLVER_OPTIONS,
    QP_SOLVER_OPTIONS,
    CondensedQP,
    DareSolution,
    MultipleShooting,
    OCPSolution,
    OptimalControlProblem,
    RealTimeIteration,
    ScheduledQP,
    SingleShooting,
    available_qp_solvers,
    box_qp_residual,
    solve_dare,
    terminal_dare,
    unstable_modes,
)
from .sqp import SequentialQP
from .target import HoldTarget, SteadyStateTarget, TargetSolution, model_target
from .oracle import OracleMPC, TrueModelMPC, pendulum_dynamics, pendulum_linearisation

__all__ = [
    "Controller", "TimedController", "DisturbanceEstimator", "LQR", "LinearMPC", "NonlinearMPC", "OracleMPC", "TrueModelMPC",
    "OptimalControlProblem", "OCPSolution", "CondensedQP", "RealTimeIteration", "MultipleShooting",
    "SingleShooting", "ScheduledQP", "SequentialQP",
    "DareSolution", "solve_dare", "terminal_dare", "unstable_modes", "box_qp_residual",
    "available_qp_solvers", "pendulum_dynamics",
    "pendulum_linearisation",
    "QP_SOLVER_OPTIONS", "NLP_SOLVER_OPTIONS",
    "SteadyStateTarget", "HoldTarget", "TargetSolution", "model_target",
]
