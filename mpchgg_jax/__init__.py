"""mpchgg_jax: MPC-HGG (DDPG + HER + HGG planner, projected-gradient MPC actor) in JAX."""
from mpchgg_jax import runtime as _runtime

# Importing changes no process setting: call mpchgg_jax.runtime.configure() first (see runtime.py).
_runtime.quiet_mjx_import()  # MJX prints a line per missing optional GPU package
from mpchgg_jax.envs.env import Env, State, make_env  # noqa: E402  (after MJX's import is quietened)
from mpchgg_jax.envs.tasks import PAPER_TASKS, TASKS, TaskSpec, get_task  # noqa: E402  (likewise)

__all__ = ["TASKS", "PAPER_TASKS", "TaskSpec", "get_task", "make_env", "Env", "State"]
__version__ = "0.1.0"
