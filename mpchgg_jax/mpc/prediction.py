"""Obstacle prediction over the MPC horizon (paper §IV-C).

Two predictors, both returning the centres at the instants of the planned positions p_1 … p_N,
i.e. ``t + k·Ts`` for k = 1..N, shape (H, O, 3):

* :func:`true_motion` — the environment's own triangle-wave motion (what the original did: the
  simulator's future, reflections included);
* :func:`constant_velocity` — centre + k·Ts·velocity from the observation (what a camera gives).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs.obstacles import ObstacleParams, constant_velocity_prediction, obstacle_trajectory
from mpchgg_jax.mpc.config import MPCConfig

OBS_OBSTACLE_START = layout.OBSTACLES_START
"""Index of the first obstacle entry in the observation (mpchgg_jax.envs.observation)."""


def horizon_offsets(config: MPCConfig) -> jax.Array:
    """(H,) k·Ts for k = 1..N, s."""
    return config.dt * jnp.arange(1, config.horizon + 1, dtype=jnp.float32)


def obstacles_from_observation(observation: jax.Array, num_obstacles: int):
    """Centres, half-sizes and velocities (O, 3) each from a flat observation (obs_dim,)."""
    return layout.obstacles(observation, num_obstacles)


def true_motion(params: ObstacleParams, time: jax.Array, config: MPCConfig) -> jax.Array:
    """(H, O, 3) centres from the environment's obstacle motion at ``time + k·Ts`` (time in s)."""
    pos, _ = obstacle_trajectory(params, time + horizon_offsets(config))
    return pos


def constant_velocity(observation: jax.Array, config: MPCConfig) -> tuple[jax.Array, jax.Array]:
    """(H, O, 3) centres extrapolated at constant velocity from the observation, and (O, 3) half-sizes."""
    center, half, vel = obstacles_from_observation(observation, config.num_obstacles)
    return constant_velocity_prediction(center, vel, horizon_offsets(config)), half
