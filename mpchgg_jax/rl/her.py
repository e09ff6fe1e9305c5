"""Hindsight experience replay, 'future' strategy, with the multi-objective reward (docs/design.md §3).

For each of N samples: an episode e ~ U{0..size−1}, a step t ~ U{0..T−1}; with probability
``her_ratio`` the goal is replaced by the achieved goal of a later step of the same episode,
t_f = t + 1 + ⌊u·(T − t)⌋ ∈ [t+1, T], u ~ U[0, 1). The reward is recomputed for the (relabelled)
goal with the *stored* collision flag of step t:

    r = compute_reward(achieved[e, t+1], g, collision[e, t], η, threshold)

so a relabelled transition that collided still gets η (the original dropped it).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.envs.reward import compute_reward
from mpchgg_jax.rl.ddpg import Transition
from mpchgg_jax.rl.replay import EpisodeBuffer


@struct.dataclass
class HERDraws:
    """The random numbers behind one HER batch (exposed so a reference can reuse them)."""

    episode: jax.Array  # (N,) i32
    t: jax.Array  # (N,) i32
    relabel: jax.Array  # (N,) bool
    future_u: jax.Array  # (N,) f32 in [0, 1)


def draw(key: jax.Array, size: jax.Array, episode_steps: int, batch_size: int, her_ratio: float,
         energy: jax.Array | None = None) -> HERDraws:
    """The random choices of :func:`sample` for ``size`` stored episodes.

    With ``energy`` (capacity,) episodes are drawn with probability ∝ energy (EBP; uniform among
    the stored ones while all energies are 0), else uniformly.
    """
    key_ep, key_t, key_her, key_future = jax.random.split(key, 4)
    if energy is None:
        episode = jax.random.randint(key_ep, (batch_size,), 0, jnp.maximum(size, 1))
    else:
        # Inverse CDF, O(capacity + N log capacity); Gumbel-max would draw N × capacity numbers.
        stored = jnp.arange(energy.shape[0]) < jnp.maximum(size, 1)
        weight = jnp.where(stored, jnp.maximum(energy, 0.0) + 1e-8, 0.0)
        cdf = jnp.cumsum(weight)
        u = jax.random.uniform(key_ep, (batch_size,)) * cdf[-1]
        episode = jnp.searchsorted(cdf, u, side="right").astype(jnp.int32)
        episode = jnp.minimum(episode, jnp.maximum(size, 1) - 1)
    t = jax.random.randint(key_t, (batch_size,), 0, episode_steps)
    relabel = jax.random.uniform(key_her, (batch_size,)) < her_ratio
    future_u = jax.random.uniform(key_future, (batch_size,))
    return HERDraws(episode=episode, t=t, relabel=relabel, future_u=future_u)


def future_index(t: jax.Array, future_u: jax.Array, episode_steps: int) -> jax.Array:
    """t_f = t + 1 + ⌊u·(T − t)⌋, clamped to T against rounding at u → 1."""
    offset = jnp.floor(future_u * (episode_steps - t)).astype(jnp.int32)
    return jnp.minimum(t + 1 + offset, episode_steps)


def sample(key: jax.Array, buffer: EpisodeBuffer, batch_size: int, her_ratio: float, eta: float,
           threshold: float, prioritise: bool = False) -> Transition:
    """A batch of N = ``batch_size`` HER-relabelled transitions from ``buffer`` (jittable).

    ``prioritise``: draw episodes ∝ their stored trajectory energy (EBP) instead of uniformly.
    """
    steps = buffer.episode_steps
    d = draw(key, buffer.size, steps, batch_size, her_ratio, buffer.energy if prioritise else None)
    e, t = d.episode, d.t
    t_future = future_index(t, d.future_u, steps)
    goal = jnp.where(d.relabel[:, None], buffer.achieved[e, t_future], buffer.goal[e])
    reward = compute_reward(buffer.achieved[e, t + 1], goal, buffer.collision[e, t], eta, threshold)
    return Transition(obs=buffer.obs[e, t], goal=goal, action=buffer.action[e, t], reward=reward,
                      next_obs=buffer.obs[e, t + 1])
