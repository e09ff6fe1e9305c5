"""The multi-objective sparse reward of the paper, applied for real (docs/design.md §3)."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def goal_distance(achieved: jax.Array, goal: jax.Array) -> jax.Array:
    """Euclidean distance over the last axis (..., 3) -> (...)."""
    return jnp.linalg.norm(achieved - goal, axis=-1)


def compute_reward(achieved: jax.Array, goal: jax.Array, collided: jax.Array, eta: float | jax.Array,
                   threshold: float | jax.Array = 0.05) -> jax.Array:
    """r = η if the step collided, 0 if the goal is reached, −1 otherwise.

    Args:
      achieved: (..., 3) achieved goal (object position) after the step, m.
      goal: (..., 3) (possibly relabelled) desired goal, m.
      collided: (...) bool, whether the step had an obstacle collision.
      eta: collision reward, η <= −1 (η = −1 reproduces the original's effective reward).
      threshold: success distance, m.
    Returns:
      (...) f32 reward.
    """
    reached = goal_distance(achieved, goal) < threshold
    base = jnp.where(reached, 0.0, -1.0)
    return jnp.where(collided, jnp.asarray(eta, jnp.float32), base).astype(jnp.float32)
