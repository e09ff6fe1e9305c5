"""Stall escape for the MPC actor: notice that the grip makes no progress, and route the sub-goal
around the obstacle that blocks it.

Why: the planner is trained without the MPC's keep-out. Where a static obstacle leaves a gap to
the workspace edge that the gripper fits through but the keep-out does not (DynamicMixedObstacles'
rectangle shifted to one side), the planner's sub-goals lead into that gap, the MPC holds the grip
at the keep-out's edge, and nothing re-routes: every failed MPC-HGG episode on Mixed is such a
stall. Off in :class:`~mpchgg_jax.mpc.actor.ActorConfig` (Algorithm 2 has none); 'detour' in the
evaluation's default actor (:data:`mpchgg_jax.eval.policies.ACTOR_DEFAULTS`).

The rule, per control step (everything is ``jnp.where``: fixed shapes, no branches):

* **Stall.** ``count`` counts the steps since the grip last came ``stall_progress`` m closer to
  the goal; at ``stall_window_s`` of them (and farther from the goal than the actor's ``goal_reach``,
  where it tracks the goal itself) the grip has stalled.
* **Detour** (``stall_escape='detour'``). The blocking obstacle is the static one (the MPC's
  prediction does not move it) whose keep-out box (``keepout_extent``) is nearest to the grip, if
  the grip is against it (within :data:`CONTACT_M`): a moving obstacle clears the way by itself.
  The face the grip is against gives the axis to pass it along, in the horizontal plane; against
  a top or bottom face (a 3-D task's bar) there is no detour, since the way is over it. Each end
  of that axis offers a pass: the keep-out's corner (pushed out by ``detour_clearance``) on the
  grip's side, then, if the goal lies across the obstacle, the corner on the goal's side. A pass
  whose corners lie outside the workspace is refused (that is the blocked end); of the others the
  shorter path grip → corners → goal is taken. If neither pass of that face has room (the grip in
  the corner between the blocked end's keep-out and the workspace edge, a hair past the end), the
  passes along the obstacle's other face are taken instead. The sub-goal then moves toward the
  current corner by at most ``detour_step`` per step. The planner takes over again once the grip
  is past the last corner, within ``goal_reach`` of the goal, or after ``detour_timeout_s``.
* **Goal** (``stall_escape='goal'``, the ablation's plain alternative): for ``detour_timeout_s``
  the sub-goal is the final goal, as the MPC baseline tracks it.

Shapes: H horizon, O obstacles; positions (3,) in m.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from flax import struct

STALL_ESCAPES = ("off", "detour", "goal")
"""What the actor does when the grip stalls: nothing (Algorithm 2), a detour, or track the goal."""

_PLANE = 2  # the detour passes obstacles in the horizontal (x, y) plane
STATIC_M = 1e-3
"""An obstacle whose predicted centre moves less than this over the horizon is static, m."""
CONTACT_M = 0.05
"""The grip is against a keep-out when it is within this of the keep-out box, m."""


@struct.dataclass
class StallState:
    """What the stall escape carries between control steps."""

    ref: jax.Array  # () f32: grip–goal distance at the last progress, m
    count: jax.Array  # () i32: control steps since then
    phase: jax.Array  # () i32: 0 the planner; 1 to the near corner; 2 to the far corner
    obstacle: jax.Array  # () i32: the obstacle being passed
    along: jax.Array  # () i32: the axis (0 x, 1 y) along which the detour passes it
    end: jax.Array  # () f32: ±1, the end of the obstacle along that axis
    side: jax.Array  # () f32: ±1, the grip's side of the obstacle on the other axis
    cross: jax.Array  # () bool: the goal lies across the obstacle (the far corner is visited)
    steps: jax.Array  # () i32: control steps into this escape


def init_stall() -> StallState:
    """No stall seen yet (the first step sets the reference distance)."""
    f, i = jnp.float32, jnp.int32
    return StallState(ref=jnp.asarray(jnp.inf, f), count=jnp.zeros((), i), phase=jnp.zeros((), i),
                      obstacle=jnp.zeros((), i), along=jnp.zeros((), i), end=jnp.ones((), f),
                      side=jnp.ones((), f), cross=jnp.zeros((), bool), steps=jnp.zeros((), i))


def keepout_extent(half_sizes: jax.Array, mpc) -> jax.Array:
    """(O, 3) half-extents of each obstacle's keep-out as a box: half-size + margins for 'rect'
    obstacles, the keep-out radius on every axis for 'cube' ones (the circle's bounding square)."""
    rect = half_sizes + jnp.asarray(mpc.margins, half_sizes.dtype).reshape(-1, 3)
    is_rect = jnp.asarray([s == "rect" for s in mpc.shapes])[:, None]
    return jnp.where(is_rect, rect, jnp.full_like(rect, mpc.cube_radius))


def _corners(center, extent, along, end, side, clearance):
    """The near (grip's side) and far corners (3,) of a pass at ``end`` of the obstacle."""
    axes = jnp.arange(3)
    other = 1 - along
    e = extent + clearance
    near = center + jnp.where(axes == along, end * e, 0.0) + jnp.where(axes == other, side * e, 0.0)
    far = center + jnp.where(axes == along, end * e, 0.0) - jnp.where(axes == other, side * e, 0.0)
    return near, far


def _in_workspace(p, mpc) -> jax.Array:
    lo = jnp.asarray(mpc.workspace_low, jnp.float32)[:_PLANE]
    hi = jnp.asarray(mpc.workspace_high, jnp.float32)[:_PLANE]
    return jnp.all((p[:_PLANE] >= lo) & (p[:_PLANE] <= hi))


def plan_detour(grip: jax.Array, goal: jax.Array, centers: jax.Array, half_sizes: jax.Array, config,
                static: jax.Array | None = None):
    """The pass around the obstacle that blocks the grip (see the module docstring).

    Args: ``grip``, ``goal`` (3,); ``centers`` (O, 3) the obstacles now; ``half_sizes`` (O, 3);
    ``config`` an :class:`~mpchgg_jax.mpc.actor.ActorConfig`; ``static`` (O,) bool, the obstacles
    that may block (None: all). Only a static obstacle makes a dead end: a moving one clears the
    way by itself, and waiting for it is the MPC's business.

    Returns: ``(ok, obstacle, along, end, side, cross)``: ``ok`` False when the grip is not within
    :data:`CONTACT_M` of a (static) obstacle's keep-out, when neither end of it has room inside the
    workspace, or (3-D tasks) when the grip is above or below
    it, where the way is over it, not round it.
    """
    mpc = config.mpc
    ext = keepout_extent(half_sizes, mpc)
    axes = 2 if mpc.planar else 3
    d = (grip[None] - centers)[:, :axes] / ext[:, :axes]  # (O, axes) offsets in keep-out units
    ratio = jnp.max(jnp.abs(d), axis=-1)
    if static is not None:
        ratio = jnp.where(static, ratio, jnp.inf)
    j = jnp.argmin(ratio)
    gap = jnp.max(jnp.abs(grip - centers[j])[:axes] - ext[j, :axes])  # to the keep-out box, m (< 0: inside)
    against = jnp.isfinite(ratio[j]) & (gap <= CONTACT_M)
    facing = jnp.argmax(jnp.abs(d[j]))  # the axis of the face the grip is against
    facing_z = facing >= _PLANE  # above or below it: the way is over it, the planner's to find
    facing = jnp.minimum(facing, _PLANE - 1)

    def length(along, end, side, cross):
        near, far = _corners(centers[j], ext[j], along, end, side, config.detour_clearance)
        near, far = near.at[2].set(grip[2]), far.at[2].set(grip[2])  # the detour keeps the grip's height
        path = jnp.linalg.norm(near - grip) + jnp.where(
            cross, jnp.linalg.norm(far - near) + jnp.linalg.norm(goal - far), jnp.linalg.norm(goal - near))
        room = _in_workspace(near, mpc) & (~cross | _in_workspace(far, mpc))
        return jnp.where(room, path, jnp.inf)

    def option(facing):  # the pass along the face across ``facing``: its shorter end and length
        along = (1 - facing).astype(jnp.int32)
        side = jnp.where(d[j, facing] >= 0, 1.0, -1.0)
        cross = jnp.sign(goal[facing] - centers[j, facing]) == -side
        lengths = jnp.stack([length(along, -1.0, side, cross), length(along, 1.0, side, cross)])
        return jnp.min(lengths), along, jnp.where(lengths[1] < lengths[0], 1.0, -1.0), side, cross

    # The grip in the corner between a keep-out's blocked end and the workspace edge is a hair past
    # the end, so the nearest face is the end face, whose passes both lie outside the workspace; it
    # is then the other face's pass, round the far end, that leads out.
    first, other = option(facing), option(1 - facing)
    pick = jnp.isfinite(first[0]) | ~jnp.isfinite(other[0])
    best, along, end, side, cross = (jnp.where(pick, a, b) for a, b in zip(first, other, strict=True))
    ok = jnp.isfinite(best) & ~facing_z & against
    return ok, j.astype(jnp.int32), along, end, side, cross


def escape(stall: StallState, grip: jax.Array, goal: jax.Array, subgoal: jax.Array, centers: jax.Array,
           half_sizes: jax.Array, config) -> tuple[jax.Array, StallState, jax.Array]:
    """One control step of the stall escape.

    Args: ``stall`` the carried :class:`StallState`; ``grip``, ``goal``, ``subgoal`` (3,) the grip,
    the final goal and the planner's sub-goal; ``centers`` (H, O, 3) the MPC's obstacle prediction
    (its first instant stands for now; an obstacle it does not move is static); ``half_sizes``
    (O, 3); ``config`` an :class:`~mpchgg_jax.mpc.actor.ActorConfig` (its ``stall_escape`` is not
    'off').

    Returns: the sub-goal to track (3,), the new :class:`StallState`, and whether this step escapes.
    A non-finite grip (a sensor fault) neither counts as progress nor as a stall.
    """
    mode = config.stall_escape
    window = max(1, math.ceil(config.stall_window_s / config.control_dt - 1e-9))
    timeout = max(1, math.ceil(config.detour_timeout_s / config.control_dt - 1e-9))
    sensed = jnp.all(jnp.isfinite(grip))
    dist = jnp.linalg.norm(goal - grip)
    near_goal = dist <= config.goal_reach
    mpc = config.mpc
    ext = keepout_extent(half_sizes, mpc) if mpc.num_obstacles else None
    if mpc.num_obstacles:
        static = jnp.max(jnp.linalg.norm(centers - centers[:1], axis=-1), axis=0) <= STATIC_M  # (O,)
        centers = centers[0]

    # the escape under way: advance its phase, or end it
    active = stall.phase > 0
    steps = jnp.where(active, stall.steps + 1, 0)
    if mode == "detour" and mpc.num_obstacles:
        c, e = centers[stall.obstacle], ext[stall.obstacle]
        near, far = _corners(c, e, stall.along, stall.end, stall.side, config.detour_clearance)
        past_end = stall.end * (grip[stall.along] - c[stall.along]) >= e[stall.along]
        other = 1 - stall.along
        across = -stall.side * (grip[other] - c[other]) >= e[other]
        at_near = jnp.linalg.norm((grip - near)[:_PLANE]) <= config.detour_clearance
        at_far = jnp.linalg.norm((grip - far)[:_PLANE]) <= config.detour_clearance
        phase = jnp.where((stall.phase == 1) & (past_end | at_near), jnp.where(stall.cross, 2, 0), stall.phase)
        phase = jnp.where((phase == 2) & (across | at_far), 0, phase)
    else:
        phase = stall.phase
    phase = jnp.where(active & ((steps >= timeout) | near_goal), 0, phase)
    ended = active & (phase == 0)

    # the stall detector (only while the planner leads)
    progress = (dist < stall.ref - config.stall_progress) | near_goal | ended | ~jnp.isfinite(stall.ref)
    ref = jnp.where(sensed & (progress | active), dist, stall.ref)
    count = jnp.where(progress | active | ~sensed, 0, stall.count + 1)
    start = ~active & (count >= window)
    new = stall.replace(ref=ref, count=jnp.where(start, 0, count), phase=phase, steps=steps)
    if mode == "detour" and mpc.num_obstacles:
        ok, j, along, end, side, cross = plan_detour(grip, goal, centers, half_sizes, config, static)
        go = start & ok & sensed
        new = new.replace(phase=jnp.where(go, 1, new.phase), obstacle=jnp.where(go, j, new.obstacle),
                          along=jnp.where(go, along, new.along), end=jnp.where(go, end, new.end),
                          side=jnp.where(go, side, new.side), cross=jnp.where(go, cross, new.cross),
                          steps=jnp.where(go, 0, new.steps))
        c, e = centers[new.obstacle], ext[new.obstacle]
        near, far = _corners(c, e, new.along, new.end, new.side, config.detour_clearance)
        corner = jnp.where(new.phase == 2, far, near)
        corner = corner.at[2].set(grip[2])
        step = corner - grip
        n = jnp.linalg.norm(step)
        toward = grip + step * jnp.minimum(1.0, config.detour_step / jnp.maximum(n, 1e-9))
    elif mode == "goal":
        new = new.replace(phase=jnp.where(start & sensed, 1, new.phase), steps=jnp.where(start, 0, new.steps))
        toward = goal
    else:
        toward = subgoal
    escaping = new.phase > 0
    return jnp.where(escaping, toward, subgoal), new, escaping
