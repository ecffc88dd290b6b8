"""koopctl: CasADi-based optimal control for Koopman representations of nonlinear systems."""
from ._validation import (
    DependencyNotInstalled,
    KoopctlError,
    ModelVersionError,
    NotFittedError,
    ShapeError,
    SolverError,
    SolverFailureWarning,
    ConditioningWarning,
    KoopctlWarning,
    TerminalWeightWarning,
    TrainingDivergedError,
    UnknownEnvironmentError,
)
from ._version import __version__
from .controllers import (LQR, Controller, LinearMPC, NonlinearMPC, OptimalControlProblem, OracleMPC,
                          TrueModelMPC, available_qp_solvers)
from .data import Dataset
from .baselines import RLPolicy, train_rl
from .dictionaries import RBF, Dictionary, Identity, NeuralDictionary, Polynomial
from .dkrc import DKRC
from .forms import FORM_REGISTRY, ModelForm
from .envs import EnvPreset, collect, evaluate, make_env, rollout
from .envs import Phase, register_preset  # noqa: F401  (kc.envs holds the rest of the registry)
from .io import load
from .learning import LearnError, LearningResult, LearnWarning, learn
from .model import KoopmanModel
from .sweep import SpecError, SweepSpec, load_results, run_sweep

__all__ = [
    "__version__",
    "Dataset", "ModelForm", "FORM_REGISTRY", "Dictionary", "Identity", "Polynomial", "RBF", "NeuralDictionary", "KoopmanModel",
    "load", "DKRC", "train_rl", "RLPolicy", "SweepSpec", "SpecError", "run_sweep", "load_results",
    "Controller", "LQR", "LinearMPC", "NonlinearMPC", "OracleMPC", "TrueModelMPC", "OptimalControlProblem",
    "available_qp_solvers",
    "EnvPreset", "make_env", "collect", "rollout", "evaluate",
    "learn", "LearningResult", "LearnError", "LearnWarning",
    "KoopctlError", "ShapeError", "NotFittedError", "ModelVersionError", "UnknownEnvironmentError",
    "SolverError", "TrainingDivergedError", "DependencyNotInstalled",
    "KoopctlWarning", "TerminalWeightWarning", "SolverFailureWarning", "ConditioningWarning",
]
