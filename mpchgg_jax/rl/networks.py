"""Actor and critic MLPs (docs/design.md §4): 3×256 ReLU, tanh actor; inputs already normalised."""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp


class MLP(nn.Module):
    """ReLU MLP with a linear output layer."""

    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden:
            x = nn.relu(nn.Dense(width)(x))
        return nn.Dense(self.out)(x)


class Actor(nn.Module):
    """π(o, g) in [-1, 1]^A (units of the max action)."""

    hidden: Sequence[int]
    action_size: int

    @nn.compact
    def __call__(self, obs_goal: jax.Array) -> jax.Array:
        """(..., obs + goal) normalised inputs -> (..., A)."""
        return jnp.tanh(MLP(self.hidden, self.action_size)(obs_goal))


class Critic(nn.Module):
    """Q(o, g, a): one scalar per input."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs_goal: jax.Array, action: jax.Array) -> jax.Array:
        """(..., obs + goal), (..., A) -> (...)."""
        return MLP(self.hidden, 1)(jnp.concatenate([obs_goal, action], axis=-1))[..., 0]
