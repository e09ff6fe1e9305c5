"""Environments: task specs, scene generation, obstacle motion, physics backends, the env API."""
from mpchgg_jax.envs import observation
from mpchgg_jax.envs.brax_view import (
                                       BraxView,
                                       ResamplingAutoReset,
                                       VmapView,
                                       ensure_jax_compat_for_brax,
                                       wrap_for_training,
)
from mpchgg_jax.envs.brax_view import State as BraxState
from mpchgg_jax.envs.env import Env, Observation, State, StepInfo, make_env
from mpchgg_jax.envs.obstacles import ObstacleParams, obstacle_state, obstacle_trajectory, sample_obstacle_params
from mpchgg_jax.envs.scene import gripper_servo
from mpchgg_jax.envs.tasks import PAPER_TASKS, TASKS, ObstacleSpec, TaskSpec, get_task, parse_task_name

__all__ = ["PAPER_TASKS", "TASKS", "ObstacleSpec", "TaskSpec", "get_task", "ObstacleParams", "obstacle_state",
           "obstacle_trajectory", "sample_obstacle_params", "Env", "Observation", "State", "StepInfo", "make_env",
           "BraxView", "BraxState", "ResamplingAutoReset", "VmapView", "wrap_for_training",
           "ensure_jax_compat_for_brax", "observation", "gripper_servo", "parse_task_name"]
