"""The sweep's names, CSV columns and error type, shared by its modules."""
from __future__ import annotations

import difflib
from typing import Iterable
from .._validation import KoopctlError



#: The built-in dictionary and controller names (the registries below may hold more).
DICTIONARIES = ("dmd", "edmd-poly", "edmd-rbf", "dkrc")
CONTROLLERS = ("lqr", "mpc", "nmpc", "oracle")
#: The pendulum preset's starts (kept for reference; a spec is checked against its env's starts).
STARTS = ("reset", "hanging", "near_upright")
_BACKENDS = ("local", "dask")
#: sweep.json's format: 2 added the ``form`` column (a folder of format 1 is migrated on resume).
_FORMAT = 2
#: The model form of configurations written before the ``form`` axis existed.
_OLD_FORM = "linear"

CONFIG_COLUMNS = ["config_id", "dictionary", "form", "controller", "horizon", "n_lift",
                  "q_scale", "r_scale", "start", "episodes", "seed"]
#: Columns of ``episodes.csv`` before the ``final_<state>`` columns of the environment.
EPISODE_COLUMNS = CONFIG_COLUMNS + [
    "episode", "episode_seed", "return", "success", "steps_to_success", "steps", "terminated",
    "truncated", "bound_violations", "max_violation", "solver_failures", "failure_statuses",
    "mean_iterations", "median_solve_ms", "max_solve_ms",
]
#: Columns of ``summary.csv``.
SUMMARY_COLUMNS = CONFIG_COLUMNS + [
    "mean_return", "std_return", "min_return", "max_return", "success_rate",
    "median_steps_to_success", "median_solve_ms", "p95_solve_ms", "max_solve_ms",
    "solver_failures", "bound_violations", "steps", "model_s", "build_s", "wall_s", "status",
]


class SpecError(KoopctlError, ValueError):
    """A sweep spec (or spec file, or output folder) that cannot be run; raised before any work."""


def _suggest(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(str(word), list(choices), n=1, cutoff=0.5)
    return f"; did you mean {close[0]!r}?" if close else ""
