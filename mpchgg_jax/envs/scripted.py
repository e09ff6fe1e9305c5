"""Scripted delta-mode controllers that show the tasks are solvable (and give rollouts to look at).

``carry_policy``: straight line to the goal with the held cube, waiting before each obstacle row
until the row's obstacles are predicted (constant velocity, from the observation) to stay clear of
the crossing corridor. ``push_policy``: go behind the object (opposite to the goal), then push it
through to the goal. Both read only the observation and goal, like a learned policy.
``bar_crossing_contacts``: a C MuJoCo check that Lifted's held cube can be carried over the bar at
the workspace's top without touching it (the reason for the Lifted z-limit departure).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs.tasks import TaskSpec

_CROSS_TIME = 0.35  # s: how far ahead a row crossing must be clear
_ROW_CLEARANCE = 0.075  # m: grip-to-row-centre distance (beyond the obstacle's half-size) where we wait
_X_CLEARANCE = 0.07  # m: lateral margin beyond the obstacle's half-size


def _delta(spec: TaskSpec, grip: jax.Array, target: jax.Array, finger: float) -> jax.Array:
    a = jnp.clip((target - grip) / spec.action_scale, -1.0, 1.0)
    return jnp.concatenate([a, jnp.full((1,), finger, jnp.float32)])


def carry_policy(spec: TaskSpec, obs: jax.Array, goal: jax.Array) -> jax.Array:
    """Delta action (4,) for held-object tasks."""
    grip = obs[layout.GRIP_POS]
    target = goal
    if spec.num_obstacles:
        centre, half, vel = layout.obstacles(obs, spec.num_obstacles)
        taus = jnp.linspace(0.0, _CROSS_TIME, 8)
        future_x = centre[None, :, 0] + taus[:, None] * vel[None, :, 0]  # (8, O)
        lateral_clear = jnp.all(jnp.abs(future_x - grip[0]) > half[None, :, 0] + _X_CLEARANCE, axis=0)
        # Rows still ahead (toward the goal in y) and close enough that we must decide now.
        ahead = (grip[1] - centre[:, 1]) * jnp.sign(grip[1] - goal[1]) > 0
        gap = jnp.abs(grip[1] - centre[:, 1]) - half[:, 1]
        near = gap < _ROW_CLEARANCE + 0.02
        blocked = ahead & near & ~lateral_clear & (gap > 0.0)
        hold_y = jnp.max(jnp.where(blocked, centre[:, 1] + half[:, 1] + _ROW_CLEARANCE, -jnp.inf))
        y = jnp.where(jnp.any(blocked), jnp.maximum(hold_y, jnp.minimum(grip[1], goal[1] + 1.0)), goal[1])
        # Over a static bar (Lifted): lift while near it, in y.
        z = goal[2]
        if not spec.planar:
            z = jnp.where(jnp.any((gap < 0.08) & (half[:, 2] > 0)), spec.workspace_high[2], goal[2])
        target = jnp.stack([goal[0], y, z])
    return _delta(spec, grip, target, -1.0)


def push_policy(spec: TaskSpec, obs: jax.Array, goal: jax.Array) -> jax.Array:
    """Delta action (4,) for pushed-object tasks (blocked gripper)."""
    grip, obj = obs[layout.GRIP_POS], obs[layout.OBJECT_POS]
    to_goal = goal[:2] - obj[:2]
    direction = to_goal / (jnp.linalg.norm(to_goal) + 1e-6)
    behind = obj[:2] - 0.065 * direction
    # Reach the spot behind the object first; then push through it toward the goal.
    aligned = jnp.linalg.norm(grip[:2] - behind) < 0.02
    lateral = jnp.abs(jnp.cross(jnp.append(direction, 0.0), jnp.append(grip[:2] - obj[:2], 0.0))[2])
    on_line = (lateral < 0.015) & (jnp.dot(grip[:2] - obj[:2], direction) < 0)
    # Grip-to-object-centre distance when a pad face touches the cube: pad (0.035) + half cube.
    xy = jnp.where(aligned | on_line, goal[:2] - 0.06 * direction, behind)
    there = jnp.linalg.norm(obj[:2] - goal[:2]) < 0.5 * spec.distance_threshold
    xy = jnp.where(there, grip[:2], xy)  # stop pushing once the object is at the goal
    return _delta(spec, grip, jnp.concatenate([xy, grip[2:3]]), -1.0)


def scripted_policy(spec: TaskSpec):
    """The scripted controller for a task: ``policy(obs (obs_dim,), goal (3,)) -> action (4,)``."""
    fn = carry_policy if spec.held else push_policy
    return lambda obs, goal: fn(spec, obs, goal)


def bar_crossing_contacts(spec: TaskSpec) -> tuple[int, float]:
    """Carry the held cube over Lifted's static bar at the workspace's top (the moving obstacles
    parked far away, C MuJoCo): (control steps with a penetrating bar contact, final cube y)."""
    import mujoco
    import numpy as np

    from mpchgg_jax.envs import scene
    m = scene.build_model(spec)
    d = mujoco.MjData(m)
    d.qpos[3:5] = scene.OBJECT_HALF
    jo = m.joint("object").qposadr[0]
    bar = m.geom("obstacle2").id
    for name in ("obstacle0", "obstacle1"):  # parked 1 m above the table
        d.mocap_pos[m.body(name).mocapid[0]] += np.array([0.0, 0.0, 1.0])
    mujoco.mj_forward(m, d)
    g0, top = np.asarray(spec.gripper_start), spec.workspace_high[2]
    target, hits = g0.copy(), 0
    for _ in range(60):
        grip = d.site("grip").xpos.copy()
        # up to the top; across the bar (y 0.60) at the top; down once past it
        want = np.array([1.3, grip[1] - 0.05 if grip[2] > top - 0.006 or grip[1] < 0.53 else grip[1],
                         top if grip[1] > 0.53 else spec.goal_center[2]])
        target = np.clip(np.clip(want, spec.workspace_low, spec.workspace_high),
                         grip - spec.max_lead, grip + spec.max_lead)
        d.ctrl[:3] = target - g0
        d.ctrl[3:] = scene.closed_finger_target(spec)
        hit = False
        for _ in range(spec.substeps):
            mujoco.mj_step(m, d)
            hit |= any(c.dist < 0 and bar in (c.geom1, c.geom2) for c in d.contact[:d.ncon])
        hits += hit
    return hits, float(d.qpos[jo + 1])
