"""The MPC actor of Algorithm 2 (paper §IV-D) as a pure, vmappable policy step.

Per control step: sub-goal = grip + ``subgoal_scale``·a_RL (or the final goal once it is within
N·Ts·v_max), solve the MPC from the measured grip position/velocity, and

* feasible: play the new plan's first step and reset the fallback counter;
* infeasible: play the next step of the last feasible plan while one is left;
* else decelerate: command the current grip position.

A plan step (p, v) becomes an env ``position``-mode target ``p + lead·v`` (the original used
``p₁ + v₁/2·0.07``, i.e. lead = 0.035 s, tuned for a mocap gripper; see :class:`ActorConfig`).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.mpc.config import MPCConfig
from mpchgg_jax.mpc.solver import Solution, shift_inputs, solve

OBS_GRIP_POS = slice(0, 3)
OBS_GRIP_VEL = slice(20, 23)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ActorConfig:
    """Algorithm 2 settings around an :class:`MPCConfig`."""

    mpc: MPCConfig
    """The MPC problem and solver."""
    subgoal_scale: float = 0.05
    """Sub-goal = grip + this · a_RL[:3], m."""
    control_dt: float = 0.01
    """Seconds per env control step (the fallback advances the stored plan by this)."""
    lead: float = 0.035
    """Position target = p + lead · v of the played plan step, s."""
    plan_index: int = 0
    """Which plan step a fresh feasible plan plays (0 → p_1, v_1)."""

    def __post_init__(self):
        for f in ("subgoal_scale", "control_dt"):
            v = getattr(self, f)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{f} must be a finite number > 0, got {v!r}")
        if not (self.lead >= 0 and math.isfinite(self.lead)):
            raise ValueError(f"lead must be a finite number >= 0, got {self.lead!r}")
        if not (0 <= self.plan_index < self.mpc.horizon):
            raise ValueError(f"plan_index must be in [0, horizon), got {self.plan_index!r}")

    @property
    def steps_per_control(self) -> int:
        """Plan stages per control step (≥ 1)."""
        return max(1, round(self.control_dt / self.mpc.dt))


@struct.dataclass
class ActorState:
    """What Algorithm 2 carries between steps."""

    positions: jax.Array  # (H, 3) f32: last feasible plan's positions, m
    velocities: jax.Array  # (H, 3) f32: last feasible plan's velocities, m/s
    inputs: jax.Array  # (H, 3) f32: last solve's inputs (warm start), m/s²
    since_feasible: jax.Array  # () i32: control steps since the last feasible plan
    has_plan: jax.Array  # () bool: a feasible plan has been found this episode


@struct.dataclass
class ActorInfo:
    feasible: jax.Array  # () bool: this step's solve was feasible
    fallback: jax.Array  # () bool: played a step of an older plan
    decelerate: jax.Array  # () bool: no plan left, commanded the current position
    subgoal: jax.Array  # (3,) the tracked sub-goal, m
    solution: Solution


def init_state(config: ActorConfig) -> ActorState:
    """Empty state at the start of an episode (no plan: the first infeasible step decelerates)."""
    H = config.mpc.horizon
    z = jnp.zeros((H, 3), jnp.float32)
    return ActorState(positions=z, velocities=z, inputs=z, since_feasible=jnp.asarray(H, jnp.int32),
                      has_plan=jnp.asarray(False))


def subgoal_from_action(grip: jax.Array, goal: jax.Array, rl_action: jax.Array, config: ActorConfig) -> jax.Array:
    """Algorithm 2 lines 8–10: grip + scale·a_RL, or the goal itself once within N·Ts·v_max."""
    sub = grip + config.subgoal_scale * jnp.clip(rl_action[:3], -1.0, 1.0)
    return jnp.where(jnp.linalg.norm(goal - grip) <= config.mpc.reach, goal, sub)


def step_to_subgoal(state: ActorState, observation: jax.Array, subgoal: jax.Array, finger: jax.Array,
                    centers: jax.Array, half_sizes: jax.Array, config: ActorConfig):
    """One actor step towards a given sub-goal.

    Args:
      state: carried :class:`ActorState`.
      observation: (obs_dim,) env observation (grip position [0:3], grip velocity [20:23]).
      subgoal: (3,) m. finger: () the finger command passed through.
      centers: (H, O, 3) predicted obstacle centres at t + k·Ts. half_sizes: (O, 3).

    Returns:
      action (4,) position-mode env action, the new state, an :class:`ActorInfo`.
    """
    mpc = config.mpc
    H = mpc.horizon
    grip = observation[OBS_GRIP_POS]
    x0 = jnp.concatenate([grip, observation[OBS_GRIP_VEL]])
    sol = solve(x0, subgoal, centers, half_sizes, mpc, warm_start=shift_inputs(state.inputs))
    feasible = sol.feasible
    since = jnp.where(feasible, 0, state.since_feasible + 1)
    positions = jnp.where(feasible, sol.positions, state.positions)
    velocities = jnp.where(feasible, sol.velocities, state.velocities)
    has_plan = state.has_plan | feasible
    index = config.plan_index + since * config.steps_per_control
    usable = has_plan & (index < H)
    k = jnp.clip(index, 0, H - 1)
    target = positions[k] + config.lead * velocities[k]
    target = jnp.where(usable, target, grip)
    lo = jnp.asarray(mpc.workspace_low, jnp.float32)
    hi = jnp.asarray(mpc.workspace_high, jnp.float32)
    target = jnp.clip(target, lo, hi)
    target = jnp.where(jnp.all(jnp.isfinite(target)), target, grip)
    action = jnp.concatenate([target, jnp.reshape(finger, (1,)).astype(jnp.float32)])
    new = ActorState(positions=positions, velocities=velocities, inputs=sol.inputs,
                     since_feasible=jnp.minimum(since, H).astype(jnp.int32), has_plan=has_plan)
    info = ActorInfo(feasible=feasible, fallback=~feasible & usable, decelerate=~usable, subgoal=subgoal,
                     solution=sol)
    return action, new, info


def step(state: ActorState, observation: jax.Array, goal: jax.Array, rl_action: jax.Array,
         centers: jax.Array, half_sizes: jax.Array, config: ActorConfig):
    """Algorithm 2, one step: the planner's action (4,) in [−1, 1] → a position-mode env action (4,)."""
    sub = subgoal_from_action(observation[OBS_GRIP_POS], goal, rl_action, config)
    return step_to_subgoal(state, observation, sub, rl_action[3], centers, half_sizes, config)


def mpc_only_step(state: ActorState, observation: jax.Array, goal: jax.Array, centers: jax.Array,
                  half_sizes: jax.Array, config: ActorConfig):
    """The MPC-only baseline: the sub-goal is the final goal, fingers held (command 0)."""
    return step_to_subgoal(state, observation, goal, jnp.zeros((), jnp.float32), centers, half_sizes, config)
