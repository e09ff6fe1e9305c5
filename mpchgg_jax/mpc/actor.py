"""The MPC actor of Algorithm 2 (paper §IV-D) as a pure, vmappable policy step.

Per control step: sub-goal = grip + ``subgoal_scale``·a_RL (or the final goal once it is within
``goal_reach``, by default N·Ts·v_max), solve the MPC from the measured grip position/velocity, and

* feasible: play the new plan and reset the fallback counter;
* infeasible: play the next step of the last feasible plan while one is left;
* else (no plan left) the ``no_plan`` rule: 'decelerate' (Algorithm 2: command the current grip
  position) or 'soft' (play this step's slack-minimising plan, which moves out of the keep-out).

``restarts`` (beyond the paper, off in :class:`ActorConfig`): when the warm-started solve is
infeasible, solve the same problem again from other first guesses and keep the best plan (a
feasible one before any infeasible one, then the lowest cost). The warm start is a local method's
only guess, and near a moving obstacle the sub-goal can pull it into a local minimum inside the
keep-out while a plan around it exists (IPOPT from several starts finds one). The starts:
'zero' (no input), 'escape' (full input down the gradient of the slack that the constant-velocity
path of the grip would need) and 'brake' (full input against the grip velocity).

A plan is a start state (p_0, v_0) and inputs a_0 … a_{N−1}, each held for Ts, so its state is known
at any time τ (exact double integrator). ``command`` turns it into an env ``position``-mode target:

* 'paper': ``p(τ) + lead·v(τ)`` at τ = s·Δt + (plan_index + 1)·Ts, s control steps after the
  plan was solved (the original's ``p₁ + v₁/2·0.07``, lead = 0.035 s, tuned for a mocap gripper);
* 'servo': ``p(τ) + (kv/kp)·v(τ) + (m/kp)·a(τ)`` at the middle of the control step,
  τ = (s + ½)·Δt: the inverse of the env's position servo ``F = kp(target − p) − kv·v`` on the
  gripper of mass m, so that the servo produces the plan's acceleration (our gripper is a
  servoed body with a 100 N cap, not a mocap). Identified on the native env: 1.1 mm worst tracking
  error on a ±30 m/s² dodge against 6.9 mm for the 'paper' rule.

With Ts = Δt and ``plan_index`` = 0 the 'paper' rule plays p_k, v_k at fallback step k, as Algorithm 2.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs.scene import gripper_servo
from mpchgg_jax.mpc import problem
from mpchgg_jax.mpc import stall as stall_escape
from mpchgg_jax.mpc.config import MPCConfig
from mpchgg_jax.mpc.restarts import (  # noqa: F401  (the restart helpers stay importable from here)
    RESTART_STARTS,
    _best_of,
    _restarted,
    restart_chunk,
    restart_guesses,
)
from mpchgg_jax.mpc.solver import Solution, solve
from mpchgg_jax.mpc.stall import STALL_ESCAPES, StallState

OBS_GRIP_POS = layout.GRIP_POS
OBS_GRIP_VEL = layout.GRIP_VEL

COMMAND_RULES = ("paper", "servo")
"""How a plan becomes a position target (see the module docstring)."""
NO_PLAN_RULES = ("decelerate", "soft")
"""What the actor plays when the solve is infeasible and no step of a feasible plan is left."""
FINGER_RULES = ("planner", "closed")
"""Where the finger command comes from: the planner's a_RL[3] (paper) or a closed grasp."""
FINGER_CLOSED_COMMAND = 0.0
"""The env's finger command for a closed grasp (every command <= 0 closes; see the env)."""

_KP, _KV, HAND_MASS_EMPTY = gripper_servo(held=False)
SERVO_LEAD = _KV / _KP
"""kv/kp of the env's hand servo, s."""


def servo_inertia(held: bool = True) -> float:
    """m/kp of the env's hand servo (hand, pads and, if held, the cube), s²."""
    kp, _, mass = gripper_servo(held)
    return mass / kp


@dataclasses.dataclass(frozen=True, kw_only=True)
class ActorConfig:
    """Algorithm 2 settings around an :class:`MPCConfig`."""

    mpc: MPCConfig
    """The MPC problem and solver."""
    subgoal_scale: float = 0.05
    """Sub-goal = grip + this · a_RL[:3], m."""
    control_dt: float = 0.01
    """Δt, seconds per env control step (a stored plan is advanced by this per step)."""
    command: Literal["paper", "servo"] = "paper"
    """Plan → position target: 'paper' (p + lead·v, the original's rule) or 'servo' (the servo's inverse)."""
    lead: float = 0.035
    """'paper' rule: target = p + lead · v of the played plan state, s."""
    plan_index: int = 0
    """'paper' rule: which plan step a fresh feasible plan plays (0 → p_1, v_1)."""
    servo_lead: float = SERVO_LEAD
    """'servo' rule: kv/kp of the gripper's position servo, s."""
    servo_inertia: float = dataclasses.field(default_factory=servo_inertia)
    """'servo' rule: m/kp of the gripper's position servo (default: hand + pads + held cube), s²."""
    no_plan: Literal["decelerate", "soft"] = "decelerate"
    """Infeasible and no stored plan step left: 'decelerate' (Algorithm 2) or 'soft' (this step's plan)."""
    fallback: bool = True
    """Infeasible solve: replay the last feasible plan while it lasts (Algorithm 2); False: go to the
    ``no_plan`` rule at once."""
    fallback_check: bool = False
    """Before replaying a stored plan (an infeasible solve), check the rest of it against this
    step's obstacle prediction, and use the ``no_plan`` rule instead if it enters a keep-out by more
    than ``mpc.violation_tol`` (False: Algorithm 2, replay without looking). Meant for predictors
    that are wrong in ways the stored plan could not know, such as constant velocity at a reflection."""
    reach: float | None = None
    """Track the final goal itself within this distance, m; None: N·Ts·v_max (Algorithm 2 line 9)."""
    restarts: tuple[Literal["zero", "escape", "brake"], ...] = ()
    """Infeasible warm-started solve: solve again from each of these first guesses and keep the best
    plan (feasible first, then the lowest cost); () (Algorithm 2): no second solve. Only infeasible
    steps pay for them, under ``vmap`` too (the infeasible lanes are solved apart, see ``restart_lanes``)."""
    restart_lanes: int | None = None
    """Under ``vmap``: how many infeasible lanes the restarts solve per pass (as many passes run as
    the infeasible lanes need); None: the whole batch on an accelerator, an eighth of it on the CPU."""
    finger: Literal["planner", "closed"] = "planner"
    """The finger command of the env action: 'planner' passes the given one (a_RL[3] in MPC-HGG:
    "we still need RL action to control the gripper", paper §IV-D) or 'closed' holds the grasp
    (what the MPC-only baseline commands)."""
    stall_escape: Literal["off", "detour", "goal"] = "off"
    """MPC-HGG, when the grip stalls (mpchgg_jax.mpc.stall): 'off' (Algorithm 2), 'detour' (the
    sub-goal passes the blocking obstacle at the end with room, then the planner leads again) or
    'goal' (track the final goal for ``detour_timeout_s``). The MPC baseline never escapes."""
    stall_window_s: float = 0.5
    """A stall: this long without coming ``stall_progress`` closer to the goal, s."""
    stall_progress: float = 0.01
    """Progress toward the goal that resets the stall clock, m."""
    detour_clearance: float = 0.02
    """How far outside the keep-out the detour's corners lie (and how near counts as reached), m."""
    detour_step: float = 0.05
    """Largest sub-goal step toward a detour corner, m (the planner's own is 0.05 per axis)."""
    detour_timeout_s: float = 1.0
    """An escape ends after this long at the latest, s."""

    def __post_init__(self):
        for f in ("subgoal_scale", "control_dt", "stall_window_s", "stall_progress", "detour_clearance",
                  "detour_step", "detour_timeout_s"):
            v = getattr(self, f)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{f} must be a finite number > 0, got {v!r}")
        for f in ("lead", "servo_lead", "servo_inertia"):
            v = getattr(self, f)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{f} must be a finite number >= 0, got {v!r}")
        if not (0 <= self.plan_index < self.mpc.horizon):
            raise ValueError(f"plan_index must be in [0, horizon), got {self.plan_index!r}")
        if self.command not in COMMAND_RULES:
            raise ValueError(f"command must be one of {COMMAND_RULES}, got {self.command!r}")
        if self.no_plan not in NO_PLAN_RULES:
            raise ValueError(f"no_plan must be one of {NO_PLAN_RULES}, got {self.no_plan!r}")
        object.__setattr__(self, "restarts", tuple(self.restarts))
        bad = [r for r in self.restarts if r not in RESTART_STARTS]
        if bad or len(set(self.restarts)) != len(self.restarts):
            raise ValueError(f"restarts must be distinct entries of {RESTART_STARTS}, got {self.restarts!r}")
        if self.restart_lanes is not None and not (isinstance(self.restart_lanes, (int, np.integer))
                                                   and not isinstance(self.restart_lanes, bool)
                                                   and self.restart_lanes >= 1):
            raise ValueError(f"restart_lanes must be None or an integer >= 1, got {self.restart_lanes!r}")
        if self.restart_lanes is not None:
            object.__setattr__(self, "restart_lanes", int(self.restart_lanes))
        if self.stall_escape not in STALL_ESCAPES:
            raise ValueError(f"stall_escape must be one of {STALL_ESCAPES}, got {self.stall_escape!r}")
        if self.finger not in FINGER_RULES:
            raise ValueError(f"finger must be one of {FINGER_RULES}, got {self.finger!r}")
        if self.reach is not None and not (self.reach >= 0 and math.isfinite(self.reach)):
            raise ValueError(f"reach must be None or a finite number >= 0, got {self.reach!r}")

    @property
    def goal_reach(self) -> float:
        """Distance within which the final goal is tracked itself, m."""
        return self.mpc.reach if self.reach is None else float(self.reach)

    @property
    def command_offset(self) -> float:
        """τ of the state a fresh plan plays, s after its start."""
        if self.command == "servo":
            return 0.5 * self.control_dt
        return (self.plan_index + 1) * self.mpc.dt

    @property
    def plan_steps(self) -> int:
        """Control steps a feasible plan can be played for (fresh one included)."""
        span = self.mpc.horizon * self.mpc.dt - self.command_offset
        return int(math.floor(span / self.control_dt + 1e-6)) + 1

    @property
    def since_cap(self) -> int:
        """Where the counter of steps since the last feasible plan stops (≥ plan_steps: no plan left)."""
        return max(self.mpc.horizon, self.plan_steps)

    def replace(self, **overrides) -> ActorConfig:
        """A copy with fields replaced (validated again)."""
        return dataclasses.replace(self, **overrides)


@struct.dataclass
class ActorState:
    """What Algorithm 2 carries between steps."""

    positions: jax.Array  # (H, 3) f32: last feasible plan's positions p_1..p_N, m
    velocities: jax.Array  # (H, 3) f32: last feasible plan's velocities, m/s
    plan_inputs: jax.Array  # (H, 3) f32: last feasible plan's inputs a_0..a_{N-1}, m/s²
    start: jax.Array  # (6,) f32: last feasible plan's start state [p_0, v_0]
    inputs: jax.Array  # (H, 3) f32: last solve's inputs (warm start), m/s²
    since_feasible: jax.Array  # () i32: control steps since the last feasible plan
    has_plan: jax.Array  # () bool: a feasible plan has been found this episode
    target: jax.Array  # (3,) f32: the last commanded position (NaN before the first finite one), m
    stall: StallState  # the stall escape's state (mpchgg_jax.mpc.stall)


@struct.dataclass
class ActorInfo:
    feasible: jax.Array  # () bool: this step's solve was feasible
    fallback: jax.Array  # () bool: played a step of an older plan
    decelerate: jax.Array  # () bool: no plan left (the no_plan rule acted)
    subgoal: jax.Array  # (3,) the tracked sub-goal, m
    solution: Solution
    escaping: jax.Array  # () bool: the stall escape chose the sub-goal


def init_state(config: ActorConfig) -> ActorState:
    """Empty state at the start of an episode (no plan: the first infeasible step has none left)."""
    H = config.mpc.horizon
    z = jnp.zeros((H, 3), jnp.float32)
    return ActorState(positions=z, velocities=z, plan_inputs=z, start=jnp.zeros((6,), jnp.float32), inputs=z,
                      since_feasible=jnp.asarray(config.since_cap, jnp.int32), has_plan=jnp.asarray(False),
                      target=jnp.full((3,), jnp.nan, jnp.float32), stall=stall_escape.init_stall())


def subgoal_from_action(grip: jax.Array, goal: jax.Array, rl_action: jax.Array, config: ActorConfig) -> jax.Array:
    """Algorithm 2 lines 8–10: grip + scale·a_RL, or the goal itself once within ``goal_reach``."""
    sub = grip + config.subgoal_scale * jnp.clip(rl_action[:3], -1.0, 1.0)
    return jnp.where(jnp.linalg.norm(goal - grip) <= config.goal_reach, goal, sub)


def plan_state(start: jax.Array, inputs: jax.Array, positions: jax.Array, velocities: jax.Array,
               tau: jax.Array, dt: float):
    """Position, velocity, acceleration (3,) of a plan at τ s after its start (clipped to [0, H·Ts]).

    ``start`` (6,) [p_0, v_0]; ``inputs``, ``positions``, ``velocities`` (H, 3). τ may be batched (K,).
    """
    H = inputs.shape[0]
    tau = jnp.clip(tau, 0.0, H * dt)
    j = jnp.clip(jnp.floor(tau / dt), 0, H - 1).astype(jnp.int32)
    delta = (tau - j * dt)[..., None]
    P = jnp.concatenate([start[None, :3], positions], axis=0)
    V = jnp.concatenate([start[None, 3:], velocities], axis=0)
    a = inputs[j]
    return P[j] + V[j] * delta + 0.5 * a * delta * delta, V[j] + a * delta, a


def _target(p, v, a, config: ActorConfig) -> jax.Array:
    if config.command == "servo":
        return p + config.servo_lead * v + config.servo_inertia * a
    return p + config.lead * v


def _warm_start(inputs: jax.Array, config: ActorConfig) -> jax.Array:
    """Last solve's inputs resampled one control step later (the shifted plan when Ts = Δt)."""
    H, dt = config.mpc.horizon, config.mpc.dt
    idx = np.minimum(np.floor((config.control_dt + dt * np.arange(H)) / dt + 1e-6), H - 1).astype(np.int32)
    return inputs[idx]


def _plan_start(x0: jax.Array, sol: Solution, config: MPCConfig) -> jax.Array:
    v0 = sol.velocities[0] - config.dt * sol.inputs[0]  # v_0 as the solver saw it (planar: v_z = 0)
    return jnp.concatenate([x0[:3], v0])


def step_to_subgoal(state: ActorState, observation: jax.Array, subgoal: jax.Array, finger: jax.Array,
                    centers: jax.Array, half_sizes: jax.Array, config: ActorConfig):
    """One actor step towards a given sub-goal.

    Args:
      state: carried :class:`ActorState`.
      observation: (obs_dim,) env observation (grip position [0:3], grip velocity [20:23]).
      subgoal: (3,) m. finger: () the finger command, passed through unless ``config.finger`` is
        'closed'.
      centers: (H, O, 3) predicted obstacle centres at t + k·Ts. half_sizes: (O, 3).

    Returns:
      action (4,) position-mode env action, the new state, an :class:`ActorInfo`.

    A non-finite grip position or velocity (a sensor fault) makes the solve infeasible: the stored
    plan plays while it is usable (it lives in world coordinates), and after it the last commanded
    position is held. The no-plan rules start from the grip, so they are skipped: the soft rule
    would plan from the origin the solver puts in its place. Only when no finite command was given
    yet this episode is the target NaN, which the env's position mode treats as "hold".
    """
    mpc = config.mpc
    Ts = mpc.dt
    grip = observation[OBS_GRIP_POS]
    x0 = jnp.concatenate([grip, observation[OBS_GRIP_VEL]])
    sensed = jnp.all(jnp.isfinite(x0))
    sol = solve(x0, subgoal, centers, half_sizes, mpc, warm_start=_warm_start(state.inputs, config))
    if config.restarts:
        sol = _best_of(sol, x0, subgoal, centers, half_sizes, config)
    feasible = sol.feasible
    since = jnp.where(feasible, 0, state.since_feasible + 1)
    positions = jnp.where(feasible, sol.positions, state.positions)
    velocities = jnp.where(feasible, sol.velocities, state.velocities)
    plan_inputs = jnp.where(feasible, sol.inputs, state.plan_inputs)
    start = jnp.where(feasible, _plan_start(x0, sol, mpc), state.start)
    has_plan = state.has_plan | feasible
    usable = has_plan & (since < config.plan_steps)
    if not config.fallback:
        usable = usable & feasible
    elif config.fallback_check and mpc.num_obstacles:
        # the stored plan at the instants of this step's prediction, t + k·Ts (k = 1 … N), while it lasts
        taus = since * config.control_dt + Ts * jnp.arange(1, mpc.horizon + 1, dtype=jnp.float32)
        future = plan_state(start, plan_inputs, positions, velocities, taus, Ts)[0]
        inside = problem.exact_obstacle_violation(future, centers, half_sizes, mpc)  # (N, O)
        inside = jnp.where((taus <= mpc.horizon * Ts)[:, None], inside, 0.0)
        usable = usable & (feasible | (jnp.max(inside) <= mpc.violation_tol))
    tau = since * config.control_dt + config.command_offset
    p, v, a = plan_state(start, plan_inputs, positions, velocities, tau, Ts)
    target = _target(p, v, a, config)
    if config.no_plan == "soft":
        ps, vs, as_ = plan_state(_plan_start(x0, sol, mpc), sol.inputs, sol.positions, sol.velocities,
                                 jnp.asarray(config.command_offset, jnp.float32), Ts)
        fallback_target = _target(ps, vs, as_, config)
        fallback_target = jnp.where(jnp.all(jnp.isfinite(fallback_target)), fallback_target, grip)
    else:
        fallback_target = grip
    fallback_target = jnp.where(sensed, fallback_target, state.target)
    target = jnp.where(usable, target, fallback_target)
    lo = jnp.asarray(mpc.workspace_low, jnp.float32)
    hi = jnp.asarray(mpc.workspace_high, jnp.float32)
    target = jnp.clip(target, lo, hi)
    target = jnp.where(jnp.all(jnp.isfinite(target)), target, jnp.where(sensed, grip, state.target))
    if config.finger == "closed":
        finger = jnp.asarray(FINGER_CLOSED_COMMAND, jnp.float32)
    action = jnp.concatenate([target, jnp.reshape(finger, (1,)).astype(jnp.float32)])
    new = ActorState(positions=positions, velocities=velocities, plan_inputs=plan_inputs, start=start,
                     inputs=sol.inputs, since_feasible=jnp.minimum(since, config.since_cap).astype(jnp.int32),
                     has_plan=has_plan, target=target, stall=state.stall)
    info = ActorInfo(feasible=feasible, fallback=~feasible & usable, decelerate=~usable, subgoal=subgoal,
                     solution=sol, escaping=jnp.zeros((), bool))
    return action, new, info


def escape_subgoal(state: ActorState, grip: jax.Array, goal: jax.Array, subgoal: jax.Array,
                   centers: jax.Array, half_sizes: jax.Array, config: ActorConfig):
    """``config.stall_escape`` on the planner's ``subgoal`` (3,): (sub-goal, state, escaping ()).

    ``centers`` (H, O, 3) the MPC's obstacle prediction. With 'off' the sub-goal and state pass
    through unchanged."""
    if config.stall_escape == "off":
        return subgoal, state, jnp.zeros((), bool)
    sub, stall, escaping = stall_escape.escape(state.stall, grip, goal, subgoal, centers, half_sizes, config)
    return sub, state.replace(stall=stall), escaping


def step(state: ActorState, observation: jax.Array, goal: jax.Array, rl_action: jax.Array,
         centers: jax.Array, half_sizes: jax.Array, config: ActorConfig):
    """Algorithm 2, one step: the planner's action (4,) in [−1, 1] → a position-mode env action (4,),
    with ``config.stall_escape`` between the planner's sub-goal and the solve."""
    grip = observation[OBS_GRIP_POS]
    sub = subgoal_from_action(grip, goal, rl_action, config)
    sub, state, escaping = escape_subgoal(state, grip, goal, sub, centers, half_sizes, config)
    action, new, info = step_to_subgoal(state, observation, sub, rl_action[3], centers, half_sizes, config)
    return action, new, info.replace(escaping=escaping)


def mpc_only_step(state: ActorState, observation: jax.Array, goal: jax.Array, centers: jax.Array,
                  half_sizes: jax.Array, config: ActorConfig):
    """The MPC-only baseline: the sub-goal is the final goal, fingers held (command 0)."""
    return step_to_subgoal(state, observation, goal, jnp.zeros((), jnp.float32), centers, half_sizes, config)
