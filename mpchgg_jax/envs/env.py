"""The environment API (playground-style): ``reset(key, goal=None) -> State``, ``step(state, action)``.

Unbatched; vmap outside. One env, two action modes (docs/design.md §2):
- ``delta`` (the RL planner): a ∈ [−1, 1]⁴, commanded target += action_scale · a[:3], clipped to the
  workspace and to ``max_lead`` of the hand; a[3] the finger command.
- ``position`` (the MPC actor): a[:3] is the commanded target in metres; a[3] the finger command.
Finger command: target opening = closed + (open − closed) · clip(a[3], 0, 1), so a[3] ≤ 0 squeezes
(like Fetch's clamped finger control); ignored where the gripper is blocked. Planar tasks ignore z.

Observation (docs/design.md §2; velocities in m/s, so the same physical state gives the same numbers at any
control rate): grip pos (3), object pos (3), object − grip (3), finger openings (2), object rotation
(3, xyz Euler), object linear velocity relative to the grip (3), object angular velocity (3), grip
velocity (3), finger velocities (2), then per obstacle centre (3), half-size (3), velocity (3).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from flax import struct

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs import scene
from mpchgg_jax.envs.obstacles import ObstacleParams, obstacle_state, sample_obstacle_params
from mpchgg_jax.envs.physics import MjxPhysics
from mpchgg_jax.envs.reward import compute_reward, goal_distance
from mpchgg_jax.envs.tasks import TASKS, TaskSpec, get_task

ACTION_MODES = ("delta", "position")
PHYSICS = ("auto", "mjx", "native")


@struct.dataclass
class Observation:
    observation: jax.Array  # (obs_dim,) f32
    achieved_goal: jax.Array  # (3,) f32: object position
    desired_goal: jax.Array  # (3,) f32


@struct.dataclass
class StepInfo:
    collision: jax.Array  # () bool: an obstacle had a penetrating contact in some substep
    object_lost: jax.Array  # () bool: held object farther than object_lost_distance from the grip
    is_success: jax.Array  # () bool: ‖object − goal‖ < threshold
    nonfinite_action: jax.Array  # () bool: the action had NaN/inf and was replaced by "hold"
    # () bool: the physics broke down in this step: a non-finite state (MJX), or C MuJoCo's automatic
    # reset to the initial pose on a non-finite or huge position/velocity/acceleration (native)
    nonfinite_physics: jax.Array


@struct.dataclass
class State:
    data: Any  # physics state (backend specific; mjx.Data for MJX)
    obs: Observation
    reward: jax.Array  # () f32
    done: jax.Array  # () bool: end of the fixed-length episode
    truncated: jax.Array  # () bool: time limit reached (equal to done here)
    step: jax.Array  # () i32: control steps taken
    time: jax.Array  # () f32: simulated time, s
    target: jax.Array  # (3,) f32: commanded grip target, m
    obstacles: ObstacleParams
    key: jax.Array  # PRNG key for the next reset
    info: StepInfo
    extras: dict = struct.field(default_factory=dict)  # wrapper data (terminal observation, ...)


def _quat_to_euler(q: jax.Array) -> jax.Array:
    """Unit quaternion (w, x, y, z) → xyz Euler angles (roll, pitch, yaw), rad."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    roll = jnp.arctan2(2 * (w * x + y * z), 1 - 2 * (x * x + y * y))
    pitch = jnp.arcsin(jnp.clip(2 * (w * y - z * x), -1.0, 1.0))
    yaw = jnp.arctan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))
    return jnp.stack([roll, pitch, yaw])


class Env:
    """A task's environment. Build with :func:`make_env`."""

    def __init__(self, spec: TaskSpec, *, action_mode: str = "delta", eta: float = -4.0,
                 physics: str = "auto", num_threads: int | None = None):
        if action_mode not in ACTION_MODES:
            raise ValueError(f"action_mode must be one of {ACTION_MODES}, got {action_mode!r}")
        if not (eta <= -1.0 and math.isfinite(eta)):
            raise ValueError(f"eta (collision reward) must be a finite number <= -1, got {eta!r}")
        if physics not in PHYSICS:
            raise ValueError(f"physics must be one of {PHYSICS}, got {physics!r}")
        self.spec = spec
        self.action_mode = action_mode
        self.eta = float(eta)
        self.mjcf = scene.build_mjcf(spec)
        self.mj_model = mujoco.MjModel.from_xml_string(self.mjcf)
        names = [o.name for o in spec.obstacles]
        if physics == "auto":
            physics = "native" if jax.default_backend() == "cpu" and _native_available() else "mjx"
        self.physics_name = physics
        if physics == "native":
            from mpchgg_jax.envs.native import NativePhysics
            self.physics = NativePhysics(self.mj_model, names, num_threads=num_threads, mjcf=self.mjcf)
        else:
            self.physics = MjxPhysics(self.mj_model, names)
        m = self.mj_model
        self._mocap_obstacles = np.asarray([m.body(n).mocapid[0] for n in names], np.int32)
        self._mocap_goal = int(m.body("goal").mocapid[0])
        self._obj_qpos = int(m.joint("object").qposadr[0])
        self._obj_qvel = int(m.joint("object").dofadr[0])
        self._grip0 = jnp.asarray(spec.gripper_start, jnp.float32)
        self._ws_low = jnp.asarray(spec.workspace_low, jnp.float32)
        self._ws_high = jnp.asarray(spec.workspace_high, jnp.float32)
        self._goal_center = jnp.asarray(spec.goal_center, jnp.float32)
        self._goal_range = jnp.asarray(spec.goal_range, jnp.float32)

    # Sizes -----------------------------------------------------------------------------------
    @property
    def observation_size(self) -> int:
        return self.spec.observation_size

    @property
    def action_size(self) -> int:
        return self.spec.action_size

    @property
    def goal_size(self) -> int:
        return self.spec.goal_size

    @property
    def dt(self) -> float:
        """Seconds per control step."""
        return self.spec.control_dt

    # Pieces ----------------------------------------------------------------------------------
    def sample_goal(self, key: jax.Array) -> jax.Array:
        """A goal from the task's goal distribution, (3,) m."""
        return self._goal_center + self._goal_range * jax.random.uniform(key, (3,), minval=-1.0, maxval=1.0)

    def _mocap(self, obstacle_pos: jax.Array, goal: jax.Array) -> jax.Array:
        mocap = jnp.zeros((self.mj_model.nmocap, 3), jnp.float32).at[self._mocap_goal].set(goal)
        if len(self._mocap_obstacles):
            mocap = mocap.at[self._mocap_obstacles].set(obstacle_pos)
        return mocap

    def _observe(self, data, obstacles: ObstacleParams, t: jax.Array, goal: jax.Array) -> Observation:
        qpos, qvel = self.physics.qpos(data), self.physics.qvel(data)
        i, j = self._obj_qpos, self._obj_qvel
        grip = self._grip0 + qpos[0:3]  # qpos[0:3]: the gripper's slide joints (the scene's layout)
        grip_vel = qvel[0:3]
        obj = qpos[i:i + 3]
        pos = vel = half = None
        if self.spec.num_obstacles:
            pos, vel = obstacle_state(obstacles, t)
            half = obstacles.half_size
        observation = layout.compose(grip_pos=grip, object_pos=obj, fingers=qpos[3:5],
                                     object_rot=_quat_to_euler(qpos[i + 3:i + 7]), object_vel=qvel[j:j + 3] - grip_vel,
                                     object_ang=qvel[j + 3:j + 6], grip_vel=grip_vel, finger_vel=qvel[3:5],
                                     obstacle_centres=pos, obstacle_half=half, obstacle_vel=vel)
        return Observation(observation=observation, achieved_goal=obj.astype(jnp.float32),
                           desired_goal=goal.astype(jnp.float32))

    def _info(self, obs: Observation, collided: jax.Array, nonfinite: jax.Array,
              bad_physics: jax.Array) -> StepInfo:
        lost = jnp.linalg.norm(obs.observation[layout.OBJECT_REL]) > self.spec.object_lost_distance
        # A broken-down step is never a success (a NaN distance would read as "not reached" anyway;
        # a reset state could sit at the goal).
        success = goal_distance(obs.achieved_goal, obs.desired_goal) < self.spec.distance_threshold
        return StepInfo(collision=collided, object_lost=lost & self.spec.held, is_success=success & ~bad_physics,
                        nonfinite_action=nonfinite, nonfinite_physics=bad_physics)

    def _finger_ctrl(self, command: jax.Array) -> jax.Array:
        if self.spec.blocked_gripper:
            return jnp.full((2,), scene.closed_finger_target(self.spec), jnp.float32)
        width = scene.FINGER_CLOSED + (scene.FINGER_OPEN - scene.FINGER_CLOSED) * jnp.clip(command, 0.0, 1.0)
        return jnp.stack([width, width])

    # API -------------------------------------------------------------------------------------
    def reset(self, key: jax.Array, goal: jax.Array | None = None) -> State:
        """A new episode. The initial state depends on ``key`` only (not on ``goal``), so a target
        task's initial state is reproduced from its key with another goal."""
        spec = self.spec
        key_goal, key_obj, key_obst, key_next = jax.random.split(key, 4)
        sampled = self.sample_goal(key_goal)
        if goal is not None and jnp.shape(goal) != (3,):
            raise ValueError(f"reset's goal must have shape (3,), got {jnp.shape(goal)}; vmap reset for a batch")
        goal = sampled if goal is None else jnp.asarray(goal, jnp.float32)
        obj = jnp.asarray(spec.object_start_position, jnp.float32)
        jitter = jax.random.uniform(key_obj, (3,), minval=-1.0, maxval=1.0)
        obj = obj + jnp.asarray(spec.object_start_range, jnp.float32) * jitter
        obstacles = sample_obstacle_params(key_obst, spec)
        finger0 = scene.OBJECT_HALF if spec.held else scene.FINGER_CLOSED
        qpos = jnp.zeros((self.mj_model.nq,), jnp.float32)
        qpos = qpos.at[3:5].set(finger0)
        qpos = qpos.at[self._obj_qpos:self._obj_qpos + 3].set(obj)
        qpos = qpos.at[self._obj_qpos + 3].set(1.0)
        qvel = jnp.zeros((self.mj_model.nv,), jnp.float32)
        t0 = jnp.zeros((), jnp.float32)
        obst_pos = obstacle_state(obstacles, t0)[0] if spec.num_obstacles else jnp.zeros((0, 3))
        data = self.physics.init(qpos, qvel, self._mocap(obst_pos, goal))
        obs = self._observe(data, obstacles, t0, goal)
        false = jnp.zeros((), bool)
        return State(data=data, obs=obs, reward=jnp.zeros((), jnp.float32), done=false, truncated=false,
                     step=jnp.zeros((), jnp.int32), time=t0, target=self._grip0, obstacles=obstacles,
                     key=key_next, info=self._info(obs, false, false, false))

    def _target(self, state: State, action: jax.Array) -> jax.Array:
        grip = state.obs.observation[layout.GRIP_POS]
        if self.action_mode == "delta":
            target = state.target + self.spec.action_scale * jnp.clip(action[:3], -1.0, 1.0)
            target = jnp.clip(target, self._ws_low, self._ws_high)
            target = jnp.clip(target, grip - self.spec.max_lead, grip + self.spec.max_lead)
        else:
            target = jnp.clip(action[:3], self._ws_low, self._ws_high)
        if self.spec.planar:
            target = target.at[2].set(self._grip0[2])
        return target

    def step(self, state: State, action: jax.Array) -> State:
        """One control step (``spec.substeps`` physics steps), obstacles moved every substep."""
        action = jnp.asarray(action)
        if action.shape != (self.action_size,):
            raise ValueError(f"action must have shape ({self.action_size},) for one env "
                             f"(vmap for a batch), got {action.shape}")
        action = action.astype(jnp.float32)
        nonfinite = ~jnp.all(jnp.isfinite(action))
        hold = (jnp.zeros((4,), jnp.float32) if self.action_mode == "delta"
                else jnp.concatenate([state.obs.observation[layout.GRIP_POS], jnp.zeros((1,), jnp.float32)]))
        action = jnp.where(nonfinite, hold, action)
        target = self._target(state, action)
        ctrl = jnp.concatenate([target - self._grip0, self._finger_ctrl(action[3])])
        dt = self.spec.timestep
        times = state.time + dt * jnp.arange(self.spec.substeps, dtype=jnp.float32)
        goal = state.obs.desired_goal
        if self.spec.num_obstacles:
            obst_seq = jax.vmap(lambda t: obstacle_state(state.obstacles, t)[0])(times)
        else:
            obst_seq = jnp.zeros((self.spec.substeps, 0, 3), jnp.float32)
        mocap_seq = jax.vmap(lambda p: self._mocap(p, goal))(obst_seq)
        data, collided, bad = self.physics.step(state.data, ctrl, mocap_seq)
        collided = jnp.any(collided)
        t = state.time + self.spec.control_dt
        obs = self._observe(data, state.obstacles, t, goal)
        reward = compute_reward(obs.achieved_goal, goal, collided, self.eta, self.spec.distance_threshold)
        step = state.step + 1
        done = step >= self.spec.episode_steps
        return state.replace(data=data, obs=obs, reward=reward, done=done, truncated=done, step=step,
                             time=t, target=target, info=self._info(obs, collided, nonfinite, bad))

    def compute_reward(self, achieved, goal, collided):
        """docs/design.md §3 reward with this env's η and threshold (vmappable)."""
        return compute_reward(achieved, goal, collided, self.eta, self.spec.distance_threshold)


def _native_available() -> bool:
    try:
        import mpchgg_jax.envs.native  # noqa: F401  (only whether it imports)
    except ImportError:
        return False
    return True


_ENV_KWARGS = {"action_mode", "eta", "physics", "num_threads"}


def make_env(name: str, **overrides) -> Env:
    """The environment of a registered task (:data:`mpchgg_jax.TASKS`).

    Args:
      name: task name.
      **overrides: TaskSpec fields (e.g. ``substeps=5, episode_steps=240``) and env settings:
        ``action_mode`` ('delta' | 'position'), ``eta`` (collision reward, <= −1, default −4),
        ``physics`` ('auto' | 'mjx' | 'native'), ``num_threads`` (native backend).
    """
    env_kwargs = {k: overrides.pop(k) for k in list(overrides) if k in _ENV_KWARGS}
    spec = get_task(name, **overrides)
    return Env(spec, **env_kwargs)


__all__ = ["Env", "State", "Observation", "StepInfo", "make_env", "TASKS", "ACTION_MODES"]
