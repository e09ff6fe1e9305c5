"""Episode replay buffer in device memory: ``[capacity, T+1, ...]`` arrays and a ring pointer.

Slot ``t`` of ``obs`` / ``achieved`` is the state before action ``t``; slot ``T`` is the true
terminal observation of the episode (nothing is auto-reset inside an episode, so it is kept).
``collision[t]`` is the env's collision flag of step t (after action t), which every relabelled
reward keeps (docs/design.md §3). Episodes are written B at a time; capacity is a multiple of B, so a write
never wraps inside a block.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Episodes:
    """B complete episodes of T steps (what one training cycle collects)."""

    obs: jax.Array  # (B, T+1, obs) f32
    achieved: jax.Array  # (B, T+1, 3) f32: achieved goal (object position), m
    goal: jax.Array  # (B, 3) f32: the episode's desired goal, m
    action: jax.Array  # (B, T, A) f32 in [-1, 1]
    collision: jax.Array  # (B, T) bool: step t collided
    energy: jax.Array | None = None  # (B,) f32 trajectory energy (EBP), None for zeros


@struct.dataclass
class EpisodeBuffer:
    obs: jax.Array  # (N, T+1, obs) f32
    achieved: jax.Array  # (N, T+1, 3) f32
    goal: jax.Array  # (N, 3) f32
    action: jax.Array  # (N, T, A) f32
    collision: jax.Array  # (N, T) bool
    energy: jax.Array  # (N,) f32: trajectory energy, for energy-based prioritisation (EBP)
    ptr: jax.Array  # () i32: next episode slot to write
    size: jax.Array  # () i32: episodes stored (<= N)

    @property
    def capacity(self) -> int:
        return self.obs.shape[0]

    @property
    def episode_steps(self) -> int:
        return self.action.shape[1]


def init_buffer(capacity: int, episode_steps: int, obs_size: int, goal_size: int,
                action_size: int) -> EpisodeBuffer:
    """An empty buffer of ``capacity`` episodes of ``episode_steps`` steps."""
    n, t = capacity, episode_steps
    return EpisodeBuffer(obs=jnp.zeros((n, t + 1, obs_size), jnp.float32),
                         achieved=jnp.zeros((n, t + 1, goal_size), jnp.float32),
                         goal=jnp.zeros((n, goal_size), jnp.float32),
                         action=jnp.zeros((n, t, action_size), jnp.float32),
                         collision=jnp.zeros((n, t), bool), energy=jnp.zeros((n,), jnp.float32),
                         ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def add_episodes(buffer: EpisodeBuffer, episodes: Episodes) -> EpisodeBuffer:
    """Write B episodes at the ring pointer (capacity must be a multiple of B)."""
    b = episodes.goal.shape[0]
    if buffer.capacity % b:
        raise ValueError(f"buffer capacity {buffer.capacity} is not a multiple of the batch of {b} episodes")

    def put(store, new):
        start = (buffer.ptr,) + (0,) * (store.ndim - 1)
        return jax.lax.dynamic_update_slice(store, new.astype(store.dtype), start)

    return buffer.replace(obs=put(buffer.obs, episodes.obs), achieved=put(buffer.achieved, episodes.achieved),
                          goal=put(buffer.goal, episodes.goal), action=put(buffer.action, episodes.action),
                          collision=put(buffer.collision, episodes.collision),
                          energy=put(buffer.energy, jnp.zeros((b,)) if episodes.energy is None else episodes.energy),
                          ptr=(buffer.ptr + b) % buffer.capacity,
                          size=jnp.minimum(buffer.size + b, buffer.capacity))


def trajectory_energy(achieved: jax.Array, dt: float, clip: float, gravity: float = 9.81) -> jax.Array:
    """Energy-based prioritisation's trajectory energy (Zhao & Tresp 2018), per unit mass.

    E_t = g·(z_t − z_0) + ½‖v_t‖² of the achieved goal (v by finite differences over ``dt``), and
    the trajectory's energy is Σ_t clip(E_{t+1} − E_t, 0, clip): the work done on the object.

    Args:
      achieved: (..., T+1, 3) achieved goals, m.
      dt: control step, s.
      clip: per-transition clip of the energy increase, J/kg.
    Returns:
      (...) f32.
    """
    vel = jnp.diff(achieved, axis=-2) / dt  # (..., T, 3): velocity reached at step t+1
    potential = gravity * (achieved[..., 1:, 2] - achieved[..., :1, 2])
    energy = potential + 0.5 * jnp.sum(jnp.square(vel), axis=-1)  # (..., T)
    energy = jnp.concatenate([jnp.zeros_like(energy[..., :1]), energy], axis=-1)  # at rest at t = 0
    return jnp.sum(jnp.clip(jnp.diff(energy, axis=-1), 0.0, clip), axis=-1)
