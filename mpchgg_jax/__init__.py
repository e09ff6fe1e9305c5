"""mpchgg_jax: MPC-HGG (DDPG + HER + HGG planner, projected-gradient MPC actor) in JAX."""
from mpchgg_jax.envs.tasks import PAPER_TASKS, TASKS, TaskSpec, get_task

__all__ = ["TASKS", "PAPER_TASKS", "TaskSpec", "get_task"]
__version__ = "0.1.0"
