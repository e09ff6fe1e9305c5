"""The observation layout, named: the one place that knows where each quantity sits.

Every env's ``observation`` (the MuJoCo tasks and the point env) is the flat (25 + 9·O,) f32 vector
of the original code's Fetch layout, with the moving obstacles appended (docs/design.md §2):

==========  =========  ===========================================================
slice       name       quantity
==========  =========  ===========================================================
0:3         GRIP_POS   gripper (grip site) position, m
3:6         OBJECT_POS object position, m
6:9         OBJECT_REL object position − gripper position, m
9:11        FINGERS    finger joint positions, m
11:14       OBJECT_ROT object orientation (Euler angles), rad
14:17       OBJECT_VEL object linear velocity relative to the gripper, m/s
17:20       OBJECT_ANG object angular velocity, rad/s
20:23       GRIP_VEL   gripper linear velocity, m/s
23:25       FINGER_VEL finger joint velocities, m/s
25:25+9·O   obstacles  per obstacle: centre (3), half-size (3), velocity (3)
==========  =========  ===========================================================

Read an observation through these names (``obs[GRIP_POS]``, :func:`obstacles`), never through
literal indices. The functions work on one observation or a batch (leading axes are kept).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

GRIP_POS = slice(0, 3)
OBJECT_POS = slice(3, 6)
OBJECT_REL = slice(6, 9)
FINGERS = slice(9, 11)
OBJECT_ROT = slice(11, 14)
OBJECT_VEL = slice(14, 17)
OBJECT_ANG = slice(17, 20)
GRIP_VEL = slice(20, 23)
FINGER_VEL = slice(23, 25)
OBSTACLES_START = 25
"""Index of the first obstacle entry."""
OBSTACLE_WIDTH = 9
"""Entries per obstacle: centre, half-size, velocity."""

BASE_SIZE = OBSTACLES_START
"""Entries before the obstacles."""


def size(num_obstacles: int) -> int:
    """The observation length with ``num_obstacles`` obstacles."""
    return BASE_SIZE + OBSTACLE_WIDTH * int(num_obstacles)


def obstacle_block(observation: jax.Array, num_obstacles: int) -> jax.Array:
    """(..., O, 9) per-obstacle entries (centre, half-size, velocity) of ``observation`` (..., obs)."""
    end = OBSTACLES_START + OBSTACLE_WIDTH * int(num_obstacles)
    block = observation[..., OBSTACLES_START:end]
    return block.reshape(block.shape[:-1] + (int(num_obstacles), OBSTACLE_WIDTH))


def obstacles(observation: jax.Array, num_obstacles: int) -> tuple[jax.Array, jax.Array, jax.Array]:
    """(centres, half-sizes, velocities), each (..., O, 3), of ``observation`` (..., obs)."""
    block = obstacle_block(observation, num_obstacles)
    return block[..., 0:3], block[..., 3:6], block[..., 6:9]


def compose(*, grip_pos, object_pos, fingers, object_rot, object_vel, object_ang, grip_vel, finger_vel,
            obstacle_centres=None, obstacle_half=None, obstacle_vel=None) -> jax.Array:
    """One observation (obs,) f32 from its parts (unbatched; ``object_rel`` is derived). The obstacle
    arrays are (O, 3) each, or None for a task without obstacles."""
    parts = [grip_pos, object_pos, object_pos - grip_pos, fingers, object_rot, object_vel, object_ang, grip_vel,
             finger_vel]
    if obstacle_centres is not None:
        parts.append(jnp.concatenate([obstacle_centres, obstacle_half, obstacle_vel], axis=-1).reshape(-1))
    return jnp.concatenate(parts).astype(jnp.float32)
