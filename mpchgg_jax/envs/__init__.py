"""Environments: task specs, scene generation, obstacle motion, physics backends, the env API."""
from mpchgg_jax.envs.tasks import PAPER_TASKS, TASKS, ObstacleSpec, TaskSpec, get_task
from mpchgg_jax.envs.obstacles import ObstacleParams, obstacle_state, obstacle_trajectory, sample_obstacle_params
from mpchgg_jax.envs.env import Env, Observation, State, StepInfo, make_env
