"""Random MPC problems of a task's obstacle layout, for tests and benchmarks.

Starts are drawn half uniformly in the workspace and half just outside the keep-out region of a
randomly chosen obstacle (a ratio of 1.0–1.6 of its size), velocities up to 0.7·v_max, sub-goals
half like the planner's (grip + 0.05·U[−1, 1]³) and half across the chosen obstacle (through its
centre, 0.05–0.15 m away), obstacles at a random time of a random episode (true motion).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.envs.obstacles import obstacle_trajectory, sample_obstacle_params
from mpchgg_jax.envs.tasks import TaskSpec
from mpchgg_jax.mpc.config import MPCConfig
from mpchgg_jax.mpc.problem import axis_mask


@struct.dataclass
class Scenario:
    x0: jax.Array  # (6,) start state
    subgoal: jax.Array  # (3,)
    centers: jax.Array  # (H, O, 3) predicted centres at p_1 … p_N
    half_sizes: jax.Array  # (O, 3)


def random_scenario(key: jax.Array, spec: TaskSpec, config: MPCConfig) -> Scenario:
    """One random problem (vmap over keys for many)."""
    k_obs, k_t, k_near, k_pick, k_dir, k_ratio, k_uni, k_vel, k_goal_kind, k_goal, k_far = jax.random.split(key, 11)
    mask = jnp.asarray(axis_mask(config), jnp.float32)
    params = sample_obstacle_params(k_obs, spec)
    t0 = jax.random.uniform(k_t, (), minval=0.0, maxval=10.0)
    times = t0 + config.dt * jnp.arange(0, config.horizon + 1, dtype=jnp.float32)
    traj, _ = obstacle_trajectory(params, times)  # (H+1, O, 3)
    lo, hi = jnp.asarray(spec.workspace_low), jnp.asarray(spec.workspace_high)
    uniform = lo + (hi - lo) * jax.random.uniform(k_uni, (3,))
    i = jax.random.randint(k_pick, (), 0, spec.num_obstacles)
    c = traj[0, i]
    direction = jax.random.normal(k_dir, (3,)) * mask
    direction = direction / jnp.linalg.norm(direction)
    ratio = jax.random.uniform(k_ratio, (), minval=1.0, maxval=1.6)
    is_rect = jnp.asarray([s == "rect" for s in config.shapes])[i]
    size = params.half_size[i] + jnp.asarray(config.margins)[i]
    box_scale = 1.0 / jnp.max(jnp.where(mask > 0, jnp.abs(direction) / size, 0.0))
    dist = ratio * jnp.where(is_rect, box_scale, config.cube_radius)
    near = c + dist * direction
    near = jnp.where(mask > 0, near, uniform)
    p0 = jnp.where(jax.random.bernoulli(k_near), near, uniform)
    p0 = jnp.clip(p0, lo, hi)
    v0 = config.v_max * 0.7 * jax.random.uniform(k_vel, (3,), minval=-1.0, maxval=1.0) * mask
    rl_goal = p0 + 0.05 * jax.random.uniform(k_goal, (3,), minval=-1.0, maxval=1.0) * mask
    across = c - direction * jax.random.uniform(k_far, (), minval=0.05, maxval=0.15)
    subgoal = jnp.where(jax.random.bernoulli(k_goal_kind), rl_goal, jnp.where(mask > 0, across, p0))
    return Scenario(x0=jnp.concatenate([p0, v0]), subgoal=subgoal, centers=traj[1:],
                    half_sizes=params.half_size)


def random_scenarios(key: jax.Array, spec: TaskSpec, config: MPCConfig, n: int) -> Scenario:
    """``n`` random problems, batched on the leading axis."""
    return jax.vmap(lambda k: random_scenario(k, spec, config))(jax.random.split(key, n))
