"""Running mean/std normaliser with merged (Chan et al.) statistics.

A naive float32 sum / sum-of-squares loses all precision after ~10⁷ samples (the squares cancel).
Here each update merges a batch's own (count, mean, M2) into the running ones (Chan, Golub &
LeVeque's parallel form of Welford's update), which stays accurate in float32 at 10⁸ samples and
beyond: the mean moves by δ·n_b/n and M2 grows by M2_b + δ²·n_a·n_b/n, all well scaled.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct


@struct.dataclass
class NormaliserState:
    # The count is float32: it loses integer exactness above 2^24, but only the ratio n_b / n is
    # used, which keeps its relative precision (and an int32 count would overflow at 2·10⁹).
    count: jax.Array  # () f32
    mean: jax.Array  # (D,) f32
    m2: jax.Array  # (D,) f32: sum of squared deviations from the mean


def init(size: int) -> NormaliserState:
    return NormaliserState(count=jnp.zeros((), jnp.float32), mean=jnp.zeros((size,), jnp.float32),
                           m2=jnp.zeros((size,), jnp.float32))


def update(state: NormaliserState, x: jax.Array) -> NormaliserState:
    """Merge a batch ``x`` (N, D) (any leading axes are flattened) into the statistics."""
    x = x.reshape(-1, state.mean.shape[0]).astype(jnp.float32)
    n_b = jnp.asarray(x.shape[0], jnp.float32)
    mean_b = jnp.mean(x, axis=0)
    m2_b = jnp.sum(jnp.square(x - mean_b), axis=0)
    n = state.count + n_b
    delta = mean_b - state.mean
    frac = n_b / n
    mean = state.mean + delta * frac
    m2 = state.m2 + m2_b + jnp.square(delta) * state.count * frac
    return NormaliserState(count=n, mean=mean, m2=m2)


def std(state: NormaliserState, eps: float = 0.01) -> jax.Array:
    """Population standard deviation (D,), at least ``eps``; ``eps`` before any data."""
    var = state.m2 / jnp.maximum(state.count, 1.0)
    return jnp.maximum(jnp.sqrt(var), eps)


def normalise(state: NormaliserState, x: jax.Array, clip: float = 5.0, eps: float = 0.01) -> jax.Array:
    """(x − mean) / std, clipped to ± ``clip``; x (..., D)."""
    return jnp.clip((x - state.mean) / std(state, eps), -clip, clip)
