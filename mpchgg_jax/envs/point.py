"""A tiny pure-JAX goal-reaching env with exactly the env API of mpchgg_jax/envs/env.py.

A held cube (the "point") follows a commanded target with a first-order lag; the target moves by
``action_scale · a[:3]`` per step (delta mode), stays within ``max_lead`` of the cube and inside the
workspace. A task's kinematic obstacles move as in the real env (``obstacle_state``) and a step
collides when the cube's box overlaps an obstacle's box (no contact forces: the flag only). It has
no physics, so the learner, HER and HGG can be tested in seconds on a CPU; it is not a stand-in
for the MJX env's dynamics.

Observation layout is docs/design.md §2's (25 + 9·O entries), with the entries a point does not have (the
fingers, rotation, object-relative terms) left at zero.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs.obstacles import ObstacleParams, obstacle_state, sample_obstacle_params
from mpchgg_jax.envs.reward import compute_reward, goal_distance
from mpchgg_jax.envs.tasks import HELD_Z, OBJECT_HALF, TaskSpec, get_task


@struct.dataclass
class GoalObs:
    observation: jax.Array  # (obs,) f32
    achieved_goal: jax.Array  # (3,) f32
    desired_goal: jax.Array  # (3,) f32


@struct.dataclass
class StepInfo:
    collision: jax.Array  # () bool: the cube overlaps an obstacle after this step
    object_lost: jax.Array  # () bool: always False here (the cube is held)
    is_success: jax.Array  # () bool: ‖achieved − goal‖ < threshold
    nonfinite_action: jax.Array  # () bool: the action had a NaN/inf and was replaced by "hold"
    nonfinite_physics: jax.Array  # () bool: always False here (no physics engine)


@struct.dataclass
class PointState:
    obs: GoalObs
    reward: jax.Array  # () f32 (docs/design.md §3)
    done: jax.Array  # () bool: never terminates early
    truncated: jax.Array  # () bool: step == episode_steps
    step: jax.Array  # () i32
    obstacles: ObstacleParams
    time: jax.Array  # () f32, s
    target: jax.Array  # (3,) f32: commanded target, m
    info: StepInfo
    position: jax.Array  # (3,) f32: cube centre, m
    velocity: jax.Array  # (3,) f32, m/s


POINT_SPEC = TaskSpec(name="Point", gripper_start=(1.30, 0.75, HELD_Z), goal_center=(1.30, 0.75, HELD_Z),
                      goal_range=(0.20, 0.30, 0.0), episode_steps=50)
"""The obstacle-free point task: random start and goal over most of the table."""


class PointEnv:
    """reset(key, goal=None) / step(state, action), unbatched; vmap outside."""

    def __init__(self, spec: TaskSpec, *, start_range: tuple[float, float, float] = (0.20, 0.30, 0.0),
                 lag: float = 0.6, eta: float = -4.0, action_mode: str = "delta"):
        if action_mode not in ("delta", "position"):
            raise ValueError(f"action_mode must be 'delta' or 'position', got {action_mode!r}")
        if not 0.0 < lag <= 1.0:
            raise ValueError(f"lag must lie in (0, 1], got {lag!r}")
        self.spec = spec
        self.name = spec.name
        self.action_mode = action_mode
        self.start_range = tuple(float(x) for x in start_range)
        self.lag = float(lag)
        self.eta = float(eta)
        self.observation_size = spec.observation_size
        self.action_size = spec.action_size
        self.goal_size = spec.goal_size

    def _observe(self, pos, vel, goal, obstacles: ObstacleParams, t) -> GoalObs:
        ob_pos, ob_vel = obstacle_state(obstacles, t)
        zeros = jnp.zeros
        # the point is both gripper and object: no fingers, no rotation, no relative motion
        observation = layout.compose(grip_pos=pos, object_pos=pos, fingers=zeros(2), object_rot=zeros(3),
                                     object_vel=zeros(3), object_ang=zeros(3), grip_vel=vel, finger_vel=zeros(2),
                                     obstacle_centres=ob_pos, obstacle_half=obstacles.half_size, obstacle_vel=ob_vel)
        return GoalObs(observation=observation, achieved_goal=pos, desired_goal=goal)

    def _collides(self, pos, obstacles: ObstacleParams, t) -> jax.Array:
        ob_pos, _ = obstacle_state(obstacles, t)
        gap = jnp.abs(pos[None] - ob_pos) - obstacles.half_size - OBJECT_HALF
        return jnp.any(jnp.all(gap < 0, axis=-1))

    def reset(self, key: jax.Array, goal: jax.Array | None = None) -> PointState:
        spec = self.spec
        key_start, key_goal, key_obstacles = jax.random.split(key, 3)
        low = jnp.asarray(spec.workspace_low, jnp.float32)
        high = jnp.asarray(spec.workspace_high, jnp.float32)
        start = jnp.asarray(spec.gripper_start, jnp.float32) + jnp.asarray(self.start_range, jnp.float32) \
            * jax.random.uniform(key_start, (3,), minval=-1.0, maxval=1.0)
        start = jnp.clip(start, low, high)
        sampled = jnp.asarray(spec.goal_center, jnp.float32) + jnp.asarray(spec.goal_range, jnp.float32) \
            * jax.random.uniform(key_goal, (3,), minval=-1.0, maxval=1.0)
        goal = sampled if goal is None else jnp.asarray(goal, jnp.float32)
        obstacles = sample_obstacle_params(key_obstacles, spec)
        t = jnp.zeros((), jnp.float32)
        vel = jnp.zeros(3, jnp.float32)
        success = goal_distance(start, goal) < spec.distance_threshold
        false = jnp.zeros((), bool)
        return PointState(obs=self._observe(start, vel, goal, obstacles, t), reward=jnp.zeros((), jnp.float32),
                          done=false, truncated=false, step=jnp.zeros((), jnp.int32), obstacles=obstacles,
                          time=t, target=start, info=StepInfo(collision=false, object_lost=false,
                                                              is_success=success, nonfinite_action=false,
                                                              nonfinite_physics=false),
                          position=start, velocity=vel)

    def step(self, state: PointState, action: jax.Array) -> PointState:
        spec = self.spec
        action = jnp.asarray(action, jnp.float32)
        nonfinite = ~jnp.all(jnp.isfinite(action))
        # "Hold", as in the real env: no move in delta mode, the current position in position mode.
        hold = jnp.zeros_like(action)
        if self.action_mode == "position":
            hold = hold.at[:3].set(state.position)
        action = jnp.where(nonfinite, hold, action)
        low = jnp.asarray(spec.workspace_low, jnp.float32)
        high = jnp.asarray(spec.workspace_high, jnp.float32)
        if self.action_mode == "delta":
            target = state.target + spec.action_scale * jnp.clip(action[:3], -1.0, 1.0)
            target = jnp.clip(target, state.position - spec.max_lead, state.position + spec.max_lead)
        else:
            target = action[:3]
        if spec.planar:
            target = target.at[2].set(state.position[2])
        target = jnp.clip(target, low, high)
        pos = state.position + self.lag * (target - state.position)
        vel = (pos - state.position) / spec.control_dt
        t = state.time + spec.control_dt
        collision = self._collides(pos, state.obstacles, t)
        goal = state.obs.desired_goal
        step = state.step + 1
        reward = compute_reward(pos, goal, collision, self.eta, spec.distance_threshold)
        info = StepInfo(collision=collision, object_lost=jnp.zeros((), bool),
                        is_success=goal_distance(pos, goal) < spec.distance_threshold, nonfinite_action=nonfinite,
                        nonfinite_physics=jnp.zeros((), bool))
        return state.replace(obs=self._observe(pos, vel, goal, state.obstacles, t), reward=reward,
                             truncated=step >= spec.episode_steps, step=step, time=t, target=target, info=info,
                             position=pos, velocity=vel)


def make_point_env(name: str = "Point", **overrides) -> PointEnv:
    """The point env on task ``name`` ("Point", or any registered task for its obstacles).

    ``overrides``: TaskSpec fields, plus the PointEnv options start_range, lag, eta, action_mode.
    """
    options = {k: overrides.pop(k) for k in ("start_range", "lag", "eta", "action_mode") if k in overrides}
    spec = POINT_SPEC.replace(**overrides) if name == "Point" else get_task(name, **overrides)
    if name != "Point":
        options.setdefault("start_range", (0.0, 0.0, 0.0))
    return PointEnv(spec, **options)
