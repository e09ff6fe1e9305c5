"""Point-mass double integrator (paper eq. 4), exactly discretised and unrolled over the horizon.

Notation: H = horizon N, inputs ``a: (H, 3)`` (a_0 … a_{N−1}, m/s²), states after each input
``p, v: (H, 3)`` (p_1 … p_N). With constant acceleration over each step Ts::

    p_k = p_0 + k·Ts·v_0 + Ts² Σ_{j<k} (k − j − ½) a_j,      v_k = v_0 + Ts Σ_{j<k} a_j

so a rollout is two small matrix products with constant lower-triangular matrices (no scan: the
horizon is short, and an unrolled product keeps the solver's iteration body small).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def rollout_matrices(horizon: int, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Constant matrices of the exact discretisation.

    Returns:
      steps: (H,) k·Ts for k = 1..H (multiplies v_0 in p_k), s.
      pos: (H, H) Ts²(k − j − ½) for j < k, else 0 (maps a_j to p_k), s².
      vel: (H, H) Ts for j < k, else 0 (maps a_j to v_k), s.
    """
    k = np.arange(1, horizon + 1)[:, None]
    j = np.arange(horizon)[None, :]
    lower = j < k
    pos = np.where(lower, dt * dt * (k - j - 0.5), 0.0)
    vel = np.where(lower, dt, 0.0)
    return (dt * np.arange(1, horizon + 1)).astype(np.float64), pos, vel


def rollout(p0: jax.Array, v0: jax.Array, a: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """Positions and velocities (H, 3) after each input of ``a`` (H, 3), from p0, v0 (3,)."""
    steps, mp, mv = rollout_matrices(a.shape[0], dt)
    dtype = a.dtype
    p = p0[None] + jnp.asarray(steps, dtype)[:, None] * v0[None] + jnp.asarray(mp, dtype) @ a
    v = v0[None] + jnp.asarray(mv, dtype) @ a
    return p, v


def step(p: jax.Array, v: jax.Array, a: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """One exact step of the double integrator (any leading shape, last axis 3)."""
    return p + dt * v + 0.5 * dt * dt * a, v + dt * a
