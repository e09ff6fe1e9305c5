"""The three evaluated methods behind one interface (docs/design.md §7, paper §V, Algorithm 2).

* ``hgg`` — the trained planner acts directly (delta actions) at its training rate (25 Hz);
* ``mpc`` — the MPC actor tracks the final goal (position actions) at 100 Hz;
* ``mpc_hgg`` — the planner is queried **every** control step at 100 Hz, its action becomes the
  sub-goal grip + 0.05·a_RL (or the goal once it is within N·Ts·v_max), and the MPC actor turns it
  into a position action with the fallback rules of Algorithm 2. The planner was trained at 25 Hz;
  its observation is in m/s, so the same physical state gives it the same numbers at 100 Hz.

A policy is a pair of pure functions on **one** env (vmap outside)::

    policy = make_policy("mpc_hgg", spec, planner=planner, predictor="true", control_dt=0.01)
    carry = policy.init()
    action, carry, info = policy.step(carry, env_state)     # info: PolicyInfo

``env_state`` is any state of the env API of mpchgg_jax.envs.env (the MJX/native env or the point env): the
policy reads ``obs.observation``, ``obs.desired_goal`` and, for the true-motion predictor,
``obstacles`` and ``time`` (the simulator's future obstacle motion, as the original did).

:func:`make_episode_runner` runs all episodes of a run as one jitted, vmapped ``lax.scan`` and
returns an :class:`EpisodeRecord` (per-step flags, paths, sub-goals, plans, predictions).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax import mpc
from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs.tasks import TaskSpec, parse_task_name

# Planners and their checkpoints live in eval/planners.py; the names stay reachable here.
from mpchgg_jax.eval.planners import (  # noqa: F401  (re-exported)
    ParametricPlanner,
    Planner,
    _train_hint,
    checkpoint_task,
    load_planner,
    random_planner,
    resolve_policy_dir,
)
from mpchgg_jax.eval.scoring import PAPER_CLOCK_S, steps_for_clock
from mpchgg_jax.mpc import prediction
from mpchgg_jax.mpc.actor import NO_PLAN_RULES, servo_inertia, subgoal_from_action

METHODS = ("hgg", "mpc", "mpc_hgg")
"""The evaluated methods (docs/design.md §7)."""
PREDICTORS = ("true", "constant_velocity")
"""Obstacle predictors of the MPC: the simulator's true future motion (paper) or constant velocity."""
HGG_RATE_HZ = 25.0
"""The planner's training (and HGG evaluation) control rate."""
MPC_RATE_HZ = 100.0
"""The MPC and MPC-HGG evaluation control rate."""
ACTOR_DEFAULTS: dict = {"no_plan": "soft", "finger": "closed", "fallback_check": True, "restarts": ("escape", "brake"),
                        "stall_escape": "detour"}
"""Actor rules of :func:`default_actor_config` where they differ from :class:`mpchgg_jax.mpc.ActorConfig`
(whose defaults are Algorithm 2 and the original code). Five departures from the paper, chosen by
ablation (docs/benchmarks.md §7, docs/design.md §8):

* ``no_plan='soft'`` (MPC-HGG on DynamicSquareObstacles, 2 × 150 episodes): with no feasible plan
  step left, play this step's slack-minimising plan instead of stopping ('decelerate'): a stopped
  gripper is where a 0.6–0.9 m/s obstacle runs into it (every collision event of the paper's rule
  started in that branch).
* ``finger='closed'`` (MPC-HGG on DynamicLiftedObstacles, 200 × 3 episodes: 0.997 instead of 0.59
  at N = 0; Rect 0.993 against 0.995, the blocked-gripper tasks unchanged): the actor holds the
  grasp, as the MPC baseline does, instead of passing the planner's finger command (paper: "we
  still need RL action to control the gripper"). At 100 Hz under the MPC the Lifted planner's
  a_RL[3] is positive in 27 % of the steps and above 0.19 — fingers open past the cube's faces —
  in 14 %; the cube then slips in the grasp (largest cube–grip distance per episode: median 2.0 cm,
  against 0.3 cm with closed fingers; 1.5–2 cm down at the bar contacts) or is dropped (8–56 cm from
  the grip in every failed episode; ``benchmarks/diagnose.py episodes --finger planner``, 48
  episodes). No task needs the fingers to open: the cube starts in the grasp and success is the
  cube at the goal.
* ``fallback_check=True`` (MPC-HGG, 200 × 3 episodes per task, seed 3000): an infeasible solve
  replays the stored plan only while this step's obstacle prediction leaves it clear, else the
  no-plan rule acts. With the true-motion predictor the success rates are unchanged on all four
  tasks (0.998 / 0.998 / 0.993 / 1.000 on Square / Mixed / Rect / Lifted, checked or not); with the
  constant-velocity predictor they rise from 0.977 / 0.970 / 0.953 / 0.86 to 0.998 / 0.998 / 0.988
  / 0.995: a stored plan made with a straight-line prediction runs into a cube that has reflected
  since (on Lifted 0.12 of 0.15 collision events per episode began on a replayed step).
* ``restarts=('escape', 'brake')`` (MPC-HGG, 200 × 3 episodes, CPU seed 3000 and H100 seed 0): an
  infeasible warm-started solve is solved again from two more first guesses (full input away from
  the obstacle the grip is heading into, and full braking) and the best plan is kept. Rect's
  remaining collisions came after a run of infeasible solves near the bar's end where IPOPT from
  other starts found a clear plan: the sub-goal had pulled the warm start into a local minimum
  inside the keep-out. MPC-HGG on Rect went from 0.982–0.993 to 0.997–1.000 on three planners,
  and stayed at 0.997–1.000 on the other tasks. The MPC baseline on Mixed drops from 0.61 to 0.49
  (more time-outs, no collisions either way) and on Lifted rises from 0.01 to 0.37. Only
  infeasible steps pay for the two extra solves, under ``vmap`` too (the infeasible lanes are
  gathered and solved apart, ``ActorConfig.restart_lanes``): a CPU evaluation of 400 episodes took
  1.05× the time without restarts on Square and 3.7× on Lifted (53 % infeasible steps), where
  solving them on every lane took 2.2× and 4.2×.
* ``stall_escape='detour'`` (MPC-HGG, 200 × 3 episodes per planner, docs/benchmarks.md §7): a grip
  stalled against a static obstacle's keep-out is routed round that obstacle's open end
  (:mod:`mpchgg_jax.mpc.stall`): five Mixed planners 0.953–0.972 → 0.990–0.997, where every miss
  was a stall behind the shifted rectangle; on the other tasks it never acted."""
MPC_DEFAULTS: dict = {"dt": 0.02}
"""MPC problem settings of :func:`default_actor_config` where they differ from the task's docs/design.md §6 values.
Departure: stage length Ts = 0.02 s instead of 0.01 (horizon N = 8 kept, so the same solve cost): the
MPC sees 0.16 s ahead instead of 0.08 s (an obstacle at 0.9 m/s covers 7 cm in 0.08 s, less than the
11 cm keep-out radius), and the original plan → target rule p_1 + 0.035·v_1 then leads the servoed
gripper by 20 ms of plan. A plan is played by time, so one control step (0.01 s) advances half a stage.
Iterations stay at :func:`mpchgg_jax.mpc.solve`'s 4 outer × 4 inner. Fewer are faster and nearly as
good, because the actor warm-starts every solve from its shifted last plan: 2 × 4 takes the batch-1
actor step from 0.42 to 0.30 ms on the CPU with MPC-HGG unchanged on Square (1.000 vs 0.996) and
Mixed, but 0.983 against 0.990 on Rect and, with the closed-finger actor, 0.983 against 0.995 on
Lifted (200 × 3 episodes each); pass
``outer_iterations=2`` (``mpchgg evaluate --outer-iterations 2``) for the faster actor."""
PAPER_ACTOR: dict = {"no_plan": "decelerate", "finger": "planner", "fallback_check": False, "restarts": (),
                     "stall_escape": "off"}
"""Actor rules that undo :data:`ACTOR_DEFAULTS`: with :data:`PAPER_MPC`, Algorithm 2 as written
(``mpchgg evaluate --actor paper``)."""
PAPER_MPC: dict = {"dt": 0.01}
"""The paper's stage length Ts = 0.01 s, undoing :data:`MPC_DEFAULTS`."""

def _planner_params(planner) -> Any:
    return planner.params if isinstance(planner, ParametricPlanner) else None


def _act(planner, params, obs, goal):
    """The planner's action with ``params`` (the runner's argument) where it takes them."""
    if params is None or not isinstance(planner, ParametricPlanner):
        a = planner(obs, goal)
    else:
        a = planner.apply(params, obs, goal)
    if jnp.shape(a) != (4,):  # static: checked while tracing
        raise ValueError(f"the planner must return one action of shape (4,) [dx, dy, dz, finger] per "
                         f"observation, got shape {jnp.shape(a)}")
    return a


@struct.dataclass
class PolicyInfo:
    """What one policy step did (MPC fields are neutral for ``hgg``)."""

    rl_action: jax.Array  # (4,) f32: the planner's action (zeros for mpc)
    subgoal: jax.Array  # (3,) f32: the MPC's tracked sub-goal, m (the planner's target for hgg)
    feasible: jax.Array  # () bool: this step's MPC solve was feasible (True for hgg)
    fallback: jax.Array  # () bool: played a step of an older feasible plan
    decelerate: jax.Array  # () bool: no feasible plan step left (the no_plan rule chose the action)
    since_feasible: jax.Array  # () i32: control steps since the last feasible plan, after this step
    plan: jax.Array  # (H, 3) f32: this step's solved plan positions p_1..p_N, m
    predicted: jax.Array  # (H, O, 3) f32: predicted obstacle centres at t + k·Ts, m
    max_slack: jax.Array  # () f32: max ξ of this solve
    escaping: jax.Array  # () bool: the actor's stall escape chose the sub-goal (ActorConfig.stall_escape)


class Policy(NamedTuple):
    """An evaluated method: ``init() -> carry``, ``step(carry, env_state[, params]) -> (action, carry,
    info)``. ``params`` are the planner's weights (:class:`ParametricPlanner`; None: its own)."""

    method: str
    predictor: str
    action_mode: str  # the env action mode it needs: 'delta' (hgg) or 'position' (mpc, mpc_hgg)
    control_dt: float  # s per control step it is meant to run at
    horizon: int  # H of the MPC (for the record shapes)
    actor_config: mpc.ActorConfig | None
    init: Callable[..., Any]  # init(options=None) -> carry of one env
    step: Callable[..., tuple[jax.Array, Any, PolicyInfo]]
    params: Any = None  # the planner's weights, passed to step by make_episode_runner (None: none)


def default_actor_config(spec: TaskSpec, control_dt: float = 1.0 / MPC_RATE_HZ, *,
                         actor_overrides: dict | None = None, **mpc_overrides) -> mpc.ActorConfig:
    """The actor of a task at ``control_dt``: MPC defaults from the task spec (docs/design.md §6) with
    ``mpc_overrides`` (MPCConfig fields), the actor rules of :data:`ACTOR_DEFAULTS` with
    ``actor_overrides`` (ActorConfig fields), and the servo inertia of the task's gripper load."""
    kw = dict(ACTOR_DEFAULTS, servo_inertia=servo_inertia(spec.held))
    kw.update(actor_overrides or {})
    mpc_kw = dict(MPC_DEFAULTS)
    mpc_kw.update(mpc_overrides)
    return mpc.ActorConfig(mpc=mpc.MPCConfig.from_task(spec, **mpc_kw), control_dt=control_dt, **kw)


def actor_summary(config: mpc.ActorConfig) -> dict:
    """The settings of an actor that the evaluation varies, as plain JSON values (for results and tables)."""
    m = config.mpc
    return {"command": config.command, "no_plan": config.no_plan, "finger": config.finger,
            "fallback": config.fallback, "fallback_check": config.fallback_check, "lead": config.lead,
            "reach": config.goal_reach, "restarts": list(config.restarts), "stall_escape": config.stall_escape,
            "horizon": m.horizon, "stage_dt": m.dt, "lookahead_s": m.horizon * m.dt,
            "iterations": f"{m.outer_iterations}x{m.inner_iterations}", "cube_radius": m.cube_radius,
            "w_slack": m.w_slack, "w_pos": m.w_pos, "subgoal_scale": config.subgoal_scale}


def predict_obstacles(env_state, config: mpc.MPCConfig, predictor: str) -> tuple[jax.Array, jax.Array]:
    """(H, O, 3) predicted centres and (O, 3) half-sizes of one env state."""
    if predictor == "true":
        return prediction.true_motion(env_state.obstacles, env_state.time, config), env_state.obstacles.half_size
    if predictor == "constant_velocity":
        return prediction.constant_velocity(env_state.obs.observation, config)
    raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")


def _resolve_actor(spec: TaskSpec, control_dt: float, actor_config: mpc.ActorConfig | None,
                   no_plan: str | None) -> mpc.ActorConfig:
    """The actor of a policy: ``actor_config`` (default :func:`default_actor_config`), its no-plan
    rule replaced by ``no_plan`` if given (validated by ActorConfig), checked against the task."""
    if actor_config is None:
        actor_config = default_actor_config(spec, control_dt)
    if no_plan is not None:
        actor_config = actor_config.replace(no_plan=no_plan)
    if actor_config.mpc.num_obstacles != spec.num_obstacles:
        raise ValueError(f"the MPC config has {actor_config.mpc.num_obstacles} obstacles, task {spec.name!r} "
                         f"has {spec.num_obstacles}")
    return actor_config


def make_policy(method: str, spec: TaskSpec, *, planner: Planner | None = None, predictor: str = "true",
                control_dt: float | None = None, actor_config: mpc.ActorConfig | None = None,
                no_plan: str | None = None) -> Policy:
    """One of :data:`METHODS` as a :class:`Policy` on one env.

    Args:
      method: 'hgg', 'mpc' or 'mpc_hgg'.
      spec: the task (its MPC defaults, obstacle count).
      planner: π(obs, goal) -> (4,) — needed by 'hgg' and 'mpc_hgg'.
      predictor: 'true' or 'constant_velocity' (MPC methods).
      control_dt: s per control step; default 1/25 for hgg, 1/100 for the MPC methods.
      actor_config: the MPC actor; default :func:`default_actor_config` at ``control_dt``.
      no_plan: replaces the actor's no-plan rule, one of :data:`NO_PLAN_RULES` ('decelerate' is
        Algorithm 2); None keeps ``actor_config.no_plan``.
    """
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    if predictor not in PREDICTORS:
        raise ValueError(f"predictor must be one of {PREDICTORS}, got {predictor!r}")
    if method in ("hgg", "mpc_hgg") and planner is None:
        raise ValueError(f"method {method!r} needs a planner (a trained policy); 'mpc' does not")
    if control_dt is None:
        control_dt = 1.0 / (HGG_RATE_HZ if method == "hgg" else MPC_RATE_HZ)
    actor_config = _resolve_actor(spec, control_dt, actor_config, no_plan)
    H, O = actor_config.mpc.horizon, spec.num_obstacles

    if method == "hgg":
        def init(options=None):
            return jnp.zeros((), jnp.int32)

        def step(carry, env_state, params=None):
            obs, goal = env_state.obs.observation, env_state.obs.desired_goal
            a = jnp.clip(_act(planner, params, obs, goal), -1.0, 1.0).astype(jnp.float32)
            true = jnp.ones((), bool)
            info = PolicyInfo(rl_action=a, subgoal=obs[layout.GRIP_POS] + spec.action_scale * a[:3], feasible=true,
                              fallback=~true, decelerate=~true, since_feasible=jnp.zeros((), jnp.int32),
                              plan=jnp.zeros((H, 3), jnp.float32), predicted=jnp.zeros((H, O, 3), jnp.float32),
                              max_slack=jnp.zeros((), jnp.float32), escaping=~true)
            return a, carry + 1, info

        return Policy(method=method, predictor=predictor, action_mode="delta", control_dt=float(control_dt),
                      horizon=H, actor_config=None, init=init, step=step, params=_planner_params(planner))

    def init(options=None):
        return mpc.init_state(actor_config)

    def step(carry: mpc.ActorState, env_state, params=None):
        obs, goal = env_state.obs.observation, env_state.obs.desired_goal
        centers, half = predict_obstacles(env_state, actor_config.mpc, predictor)
        if method == "mpc":
            rl = jnp.zeros((4,), jnp.float32)
            action, carry, ai = mpc.mpc_only_step(carry, obs, goal, centers, half, actor_config)
        else:
            rl = jnp.clip(_act(planner, params, obs, goal), -1.0, 1.0).astype(jnp.float32)
            action, carry, ai = mpc.step(carry, obs, goal, rl, centers, half, actor_config)
        info = PolicyInfo(rl_action=rl, subgoal=ai.subgoal, feasible=ai.feasible, fallback=ai.fallback,
                          decelerate=ai.decelerate, since_feasible=carry.since_feasible,
                          plan=ai.solution.positions, predicted=centers, max_slack=ai.solution.max_slack,
                          escaping=ai.escaping)
        return action, carry, info

    return Policy(method=method, predictor=predictor, action_mode="position", control_dt=float(control_dt),
                  horizon=H, actor_config=actor_config, init=init, step=step,
                  params=_planner_params(planner) if method == "mpc_hgg" else None)


@struct.dataclass
class MPCMode:
    """Which MPC method a :func:`make_mpc_family` policy runs (data, so one compile serves all four)."""

    use_planner: jax.Array  # () bool: MPC-HGG (sub-goals from the planner) or MPC toward the final goal
    constant_velocity: jax.Array  # () bool: constant-velocity predictor or the true obstacle motion


def mpc_mode(method: str, predictor: str) -> MPCMode:
    """The :class:`MPCMode` of ('mpc' | 'mpc_hgg', 'true' | 'constant_velocity')."""
    if method not in ("mpc", "mpc_hgg") or predictor not in PREDICTORS:
        raise ValueError(f"mpc_mode needs method 'mpc'/'mpc_hgg' and predictor in {PREDICTORS}, got "
                         f"{method!r}, {predictor!r}")
    return MPCMode(use_planner=jnp.asarray(method == "mpc_hgg"),
                   constant_velocity=jnp.asarray(predictor == "constant_velocity"))


@struct.dataclass
class FamilyCarry:
    actor: mpc.ActorState
    mode: MPCMode


def make_mpc_family(spec: TaskSpec, *, planner: Planner | None = None, control_dt: float = 1.0 / MPC_RATE_HZ,
                    actor_config: mpc.ActorConfig | None = None, no_plan: str | None = None) -> Policy:
    """MPC and MPC-HGG with either predictor as **one** policy, the choice an :class:`MPCMode` given to
    ``init(mode)``: the same computation as :func:`make_policy` ('mpc' / 'mpc_hgg'), compiled once.

    Both predictions are computed and one is selected; without a planner ``use_planner`` must be False.
    """
    actor_config = _resolve_actor(spec, control_dt, actor_config, no_plan)
    H = actor_config.mpc.horizon

    def init(mode: MPCMode | None = None):
        mode = mpc_mode("mpc_hgg" if planner is not None else "mpc", "true") if mode is None else mode
        return FamilyCarry(actor=mpc.init_state(actor_config), mode=mode)

    def step(carry: FamilyCarry, env_state, params=None):
        obs, goal = env_state.obs.observation, env_state.obs.desired_goal
        mode = carry.mode
        c_true, h_true = predict_obstacles(env_state, actor_config.mpc, "true")
        c_cv, h_cv = predict_obstacles(env_state, actor_config.mpc, "constant_velocity")
        centers = jnp.where(mode.constant_velocity, c_cv, c_true)
        half = jnp.where(mode.constant_velocity, h_cv, h_true)
        if planner is None:
            rl = jnp.zeros((4,), jnp.float32)
            use = jnp.zeros((), bool)
        else:
            rl = jnp.where(mode.use_planner, jnp.clip(_act(planner, params, obs, goal), -1.0, 1.0),
                           0.0).astype(jnp.float32)
            use = mode.use_planner
        grip = obs[layout.GRIP_POS]
        planned, actor, escaping = mpc.escape_subgoal(carry.actor, grip, goal,
                                                      subgoal_from_action(grip, goal, rl, actor_config),
                                                      centers, half, actor_config)
        sub = jnp.where(use, planned, goal)
        finger = jnp.where(use, rl[3], 0.0).astype(jnp.float32)
        action, actor, ai = mpc.step_to_subgoal(actor, obs, sub, finger, centers, half, actor_config)
        info = PolicyInfo(rl_action=rl, subgoal=ai.subgoal, feasible=ai.feasible, fallback=ai.fallback,
                          decelerate=ai.decelerate, since_feasible=actor.since_feasible,
                          plan=ai.solution.positions, predicted=centers, max_slack=ai.solution.max_slack,
                          escaping=escaping & use)
        return action, FamilyCarry(actor=actor, mode=mode), info

    return Policy(method="mpc_family", predictor="mode", action_mode="position", control_dt=float(control_dt),
                  horizon=H, actor_config=actor_config, init=init, step=step, params=_planner_params(planner))


# Environments on the same clock -------------------------------------------------------------

def method_env_overrides(method: str, spec: TaskSpec, clock_s: float = PAPER_CLOCK_S,
                         hgg_rate_hz: float = HGG_RATE_HZ, mpc_rate_hz: float = MPC_RATE_HZ) -> dict:
    """make_env overrides putting ``method`` on the shared clock: substeps, episode_steps, action_mode."""
    rate = hgg_rate_hz if method == "hgg" else mpc_rate_hz
    substeps = round(1.0 / (rate * spec.timestep))
    if substeps < 1 or abs(substeps * spec.timestep * rate - 1.0) > 1e-6:
        raise ValueError(f"{rate} Hz is not a whole number of {spec.timestep} s physics steps")
    return dict(substeps=substeps, episode_steps=steps_for_clock(substeps * spec.timestep, clock_s),
                action_mode="delta" if method == "hgg" else "position")


def make_eval_env(task: str, method: str, *, clock_s: float = PAPER_CLOCK_S, physics: str = "auto",
                  hgg_rate_hz: float = HGG_RATE_HZ, mpc_rate_hz: float = MPC_RATE_HZ):
    """The env of ``task`` for ``method`` on the shared clock.

    ``task`` is a registered task, or ``'Point:<task>'`` for the pure-JAX point env with that
    task's obstacles (seconds on a CPU; for tests and smoke runs, not for results).
    """
    from mpchgg_jax.envs.tasks import get_task
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    point, name = parse_task_name(task, bare_point=False)
    if point:
        from mpchgg_jax.envs.point import make_point_env
        base = get_task(name) if name != "Point" else make_point_env("Point").spec
        return make_point_env(name, **method_env_overrides(method, base, clock_s, hgg_rate_hz, mpc_rate_hz))
    from mpchgg_jax import make_env
    spec = get_task(task)
    return make_env(task, physics=physics, **method_env_overrides(method, spec, clock_s, hgg_rate_hz, mpc_rate_hz))


__all__ = ["METHODS", "PREDICTORS", "Policy", "PolicyInfo", "EpisodeRecord", "MPCMode", "make_policy",
           "ParametricPlanner", "EpisodeRunner",
           "make_mpc_family", "mpc_mode", "NO_PLAN_RULES", "make_eval_env",
           "make_episode_runner", "method_env_overrides", "load_planner", "random_planner", "default_actor_config",
           "predict_obstacles", "resolve_policy_dir", "checkpoint_task", "actor_summary", "ACTOR_DEFAULTS",
           "MPC_DEFAULTS"]


# The batched episode runner lives in eval/runner.py; its names stay reachable here (imported
# last: it imports this module's policies).
from mpchgg_jax.eval.runner import (  # noqa: E402, F401  (re-exported; after the names it imports)
    EpisodeRecord,
    EpisodeRunner,
    _LoweredRunner,
    _obstacle_pos,
    _typed_keys,
    make_episode_runner,
)
