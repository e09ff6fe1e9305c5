"""Kinematic obstacle motion: a triangle wave along x (docs/design.md §2).

The original wrote ``x(t) = c + (2a/π)·asin(sin(2πφ + 2πt/p))`` with ``p = 4a/|v|``. Here the same
path is written with a modulo of the travelled distance, ``s = 4aφ + |v|·t``:

    x(t) = c + d · (a − |((s + a) mod 4a) − 2a|),      ẋ(t) = d · |v| · sign(…)

which is piecewise linear (finite gradients at the reflections, where asin∘sin has an infinite
derivative), well defined for a static obstacle (v = 0, infinite period) and for a = 0 (no room to
move). ``d = ±1`` is the direction. Functions are written for one environment and accept any time,
so the MPC predicts with the same function over its horizon; vmap them for a batch.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.envs.tasks import TaskSpec


@struct.dataclass
class ObstacleParams:
    """Per-episode obstacle parameters of one environment (O obstacles)."""

    center: jax.Array  # (O, 3) f32: centre of the range of motion, m
    half_size: jax.Array  # (O, 3) f32: box half-sizes, m
    amplitude: jax.Array  # (O,) f32: half-range a of the motion along x, m
    speed: jax.Array  # (O,) f32: |v| >= 0, m/s
    direction: jax.Array  # (O,) f32: ±1
    phase: jax.Array  # (O,) f32: φ in [0, 1)


def sample_obstacle_params(key: jax.Array, spec: TaskSpec) -> ObstacleParams:
    """Draw direction ±1, |v| ~ U(speed range) and phase φ ~ U(0, 1) for each obstacle."""
    n = spec.num_obstacles
    center = jnp.asarray([o.center for o in spec.obstacles], jnp.float32).reshape(n, 3)
    half = jnp.asarray([o.half_size for o in spec.obstacles], jnp.float32).reshape(n, 3)
    amp = jnp.asarray([o.amplitude for o in spec.obstacles], jnp.float32).reshape(n)
    lo = jnp.asarray([o.speed[0] for o in spec.obstacles], jnp.float32).reshape(n)
    hi = jnp.asarray([o.speed[1] for o in spec.obstacles], jnp.float32).reshape(n)
    key_dir, key_speed, key_phase = jax.random.split(key, 3)
    direction = jnp.where(jax.random.bernoulli(key_dir, 0.5, (n,)), 1.0, -1.0)
    speed = lo + (hi - lo) * jax.random.uniform(key_speed, (n,))
    phase = jax.random.uniform(key_phase, (n,))
    return ObstacleParams(center=center, half_size=half, amplitude=amp, speed=speed,
                          direction=direction, phase=phase)


def obstacle_state(params: ObstacleParams, t: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Positions and velocities of the obstacles at time ``t`` (s, any real; scalar).

    Returns:
      pos: (O, 3) m; vel: (O, 3) m/s (only x moves).
    """
    a = params.amplitude
    moving = a > 0
    period = jnp.where(moving, 4.0 * a, 1.0)  # a travelled-distance period; 1.0 is a dummy for a = 0
    s = 4.0 * a * params.phase + params.speed * t
    u = jnp.mod(s + a, period) - 2.0 * a
    offset = jnp.where(moving, a - jnp.abs(u), 0.0)
    slope = jnp.where(moving, -jnp.sign(u), 0.0)
    slope = jnp.where(moving & (u == 0), 1.0, slope)  # at the far reflection pick one side
    x = params.center[:, 0] + params.direction * offset
    vx = params.direction * params.speed * slope
    pos = params.center.at[:, 0].set(x)
    vel = jnp.zeros_like(pos).at[:, 0].set(vx)
    return pos, vel


def obstacle_trajectory(params: ObstacleParams, times: jax.Array) -> tuple[jax.Array, jax.Array]:
    """:func:`obstacle_state` at each of ``times`` (T,): positions and velocities (T, O, 3)."""
    return jax.vmap(obstacle_state, in_axes=(None, 0))(params, times)


def constant_velocity_prediction(pos: jax.Array, vel: jax.Array, dt: jax.Array) -> jax.Array:
    """Positions (T, O, 3) predicted from positions and velocities (O, 3) at offsets ``dt`` (T,) s."""
    return pos[None] + dt[:, None, None] * vel[None]
