"""Achieved-trajectory pool of HGG (paper eqs. 7–8), a fixed-shape ring buffer on device.

Each entry is one finished episode: its initial observation s0 (obs_dim,), its initial achieved
goal m(s0) (3,) and its achieved-goal sequence m(s_0..s_T) (T+1, 3). Only episodes that moved the
object, ‖m(s_T) − m(s_0)‖ > `min_displacement` (0.01 m, the original's test), are admitted: the
others carry no information about which goals the agent can reach. Insertion is masked so the
shapes never change and it can run inside a jitted training cycle; the oldest entries are
overwritten first.
"""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Float

MIN_DISPLACEMENT = 0.01
"""Default admission threshold on ‖m(s_T) − m(s_0)‖, m (the original HGG's 0.01)."""


@struct.dataclass
class TrajectoryPool:
    """Ring buffer of P achieved trajectories of T+1 steps."""

    init_obs: Array  # (P, obs_dim) f32 initial observation s0
    init_goal: Array  # (P, 3) f32 initial achieved goal m(s0)
    achieved: Array  # (P, T+1, 3) f32 achieved goals m(s_t)
    valid: Array  # (P,) bool slot holds a trajectory
    cursor: Array  # () i32 next slot to write
    count: Array  # () i32 number of valid slots (<= P)
    inserted: Array  # () i32 trajectories admitted so far (for logging; may exceed P)

    @property
    def capacity(self) -> int:
        return self.valid.shape[0]

    @property
    def horizon(self) -> int:
        """T: the achieved sequences have T+1 entries."""
        return self.achieved.shape[1] - 1


def init_pool(capacity: int, obs_dim: int, horizon: int, goal_dim: int = 3) -> TrajectoryPool:
    """An empty pool of `capacity` (P) slots for episodes of `horizon` (T) steps."""
    if capacity < 1:
        raise ValueError(f"pool capacity must be >= 1, got {capacity}")
    if horizon < 0 or obs_dim < 1 or goal_dim < 1:
        raise ValueError(f"need horizon >= 0, obs_dim >= 1, goal_dim >= 1, got "
                         f"horizon={horizon}, obs_dim={obs_dim}, goal_dim={goal_dim}")
    return TrajectoryPool(
        init_obs=jnp.zeros((capacity, obs_dim), jnp.float32),
        init_goal=jnp.zeros((capacity, goal_dim), jnp.float32),
        achieved=jnp.zeros((capacity, horizon + 1, goal_dim), jnp.float32),
        valid=jnp.zeros((capacity,), bool),
        cursor=jnp.zeros((), jnp.int32),
        count=jnp.zeros((), jnp.int32),
        inserted=jnp.zeros((), jnp.int32),
    )


def admissible(achieved: Float[Array, "B T1 3"], min_displacement: float = MIN_DISPLACEMENT) -> Array:
    """(B,) bool: finite trajectories whose final achieved goal is > min_displacement from the first."""
    moved = jnp.linalg.norm(achieved[:, -1] - achieved[:, 0], axis=-1) > min_displacement
    finite = jnp.all(jnp.isfinite(achieved), axis=(1, 2))
    return moved & finite


def insert(pool: TrajectoryPool, init_obs: Float[Array, "B obs_dim"], init_goal: Float[Array, "B 3"],
           achieved: Float[Array, "B T1 3"], mask: Array | None = None,
           min_displacement: float = MIN_DISPLACEMENT) -> tuple[TrajectoryPool, Array]:
    """Admit the batch's trajectories that moved the object; oldest slots are overwritten.

    Args:
        pool: the pool.
        init_obs: (B, obs_dim) initial observations.
        init_goal: (B, 3) initial achieved goals.
        achieved: (B, T+1, 3) achieved-goal sequences.
        mask: optional (B,) bool, extra condition (e.g. episodes of this cycle that really ran).
        min_displacement: admission threshold, m.

    Returns:
        (new pool, number admitted ()). When more than P trajectories are admitted at once, only
        the last P of them are kept (in batch order), so that no slot is written twice.
    """
    capacity = pool.capacity
    if achieved.shape[1:] != pool.achieved.shape[1:]:
        raise ValueError(f"achieved has shape {achieved.shape}, pool holds {pool.achieved.shape[1:]}")
    keep = admissible(achieved, min_displacement)
    keep = keep & jnp.all(jnp.isfinite(init_obs), axis=-1) & jnp.all(jnp.isfinite(init_goal), axis=-1)
    if mask is not None:
        keep = keep & mask
    rank = jnp.cumsum(keep) - 1  # (B,) position among admitted
    num = jnp.sum(keep).astype(jnp.int32)
    keep = keep & (rank >= num - capacity)
    slot = (pool.cursor + rank) % capacity
    slot = jnp.where(keep, slot, capacity)  # out of range -> dropped by the scatter
    written = jnp.minimum(num, capacity)
    new = pool.replace(
        init_obs=pool.init_obs.at[slot].set(init_obs.astype(jnp.float32), mode="drop"),
        init_goal=pool.init_goal.at[slot].set(init_goal.astype(jnp.float32), mode="drop"),
        achieved=pool.achieved.at[slot].set(achieved.astype(jnp.float32), mode="drop"),
        valid=pool.valid.at[slot].set(True, mode="drop"),
        cursor=((pool.cursor + num) % capacity).astype(jnp.int32),
        count=jnp.minimum(pool.count + written, capacity).astype(jnp.int32),
        inserted=(pool.inserted + num).astype(jnp.int32),
    )
    return new, num
