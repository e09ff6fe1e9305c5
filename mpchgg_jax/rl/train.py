"""The training cycle (paper Algorithm 1 without the HGG step); its host loop is :mod:`mpchgg_jax.rl.loop`.

``make_train(env, cfg)`` returns a :class:`Trainer` of pure, jitted functions:

    state            = trainer.init(key)                         # TrainState
    starts           = trainer.default_starts(state)             # EpisodeStarts(keys (B,2), goals None)
    state, m, eps    = trainer.cycle(state, starts)              # one episode on B envs + updates
    metrics          = trainer.evaluate(state)                   # N deterministic test episodes

A cycle is: reset B envs from ``starts`` (vmapped) → one fixed-length episode (``lax.scan`` over
T steps, exploration noise, random actions during warm-up) → write the B episodes into the
device buffer → merge a HER batch of them into the normaliser → ``updates_per_cycle`` DDPG updates
on HER batches (``lax.scan``). It compiles once; the TrainState (buffer included) is donated.

HGG (mpchgg_jax.hgg) plugs in in one of two ways. Inside the compiled cycle, as a
:class:`GoalHook` given to ``make_train(env, cfg, goal_hook)``: its state (the trajectory pool)
lives in ``TrainState.goals`` and is checkpointed with everything else; ``select`` runs before the
episode and may replace each env's reset key (the initial state is a pure function of the key)
and goal, ``observe`` sees the finished episodes. Or from the host, through ``starts``:

    targets = trainer.initial_states(keys_K)                      # K candidate resets
    sel = select_goals(k, pool, Targets(...), partial(trainer.ddpg.value, state.agent), ...)
    starts = EpisodeStarts(keys=keys_K[sel.target_index], goals=sel.goals)
    state, m, episodes = trainer.cycle(state, starts)              # episodes feed pool.insert

(``train(..., goal_fn=fn)`` calls ``fn(state, starts) -> starts`` before every cycle.)
The env is any object with the env API of mpchgg_jax.envs.env (``reset(key, goal=None)``, ``step``,
``observation_size``, ``action_size``, ``goal_size``, ``spec.episode_steps``,
``spec.distance_threshold``): the MJX env and :mod:`mpchgg_jax.envs.point` both fit.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.rl import her
from mpchgg_jax.rl.config import TrainConfig
from mpchgg_jax.rl.ddpg import DDPG, DDPGState, make_ddpg
from mpchgg_jax.rl.replay import EpisodeBuffer, Episodes, add_episodes, init_buffer, trajectory_energy
from mpchgg_jax.rl.rollout import run_steps


@struct.dataclass
class EpisodeStarts:
    """How the B episodes of a cycle start: the hook where HGG replaces goals and initial states."""

    keys: jax.Array  # (B, 2) u32: env.reset keys (the initial state is a function of the key)
    goals: jax.Array | None  # (B, 3) f32 desired goals, or None for the env's own


@struct.dataclass
class StepCount:
    """A count no run can overflow (up to 2**64): two uint32 words, as JAX runs without 64-bit
    integers by default. ``int(count)`` reads it on the host; :meth:`of` makes one."""

    high: jax.Array  # () u32: the count // 2**32
    low: jax.Array  # () u32: the count % 2**32

    @classmethod
    def of(cls, n: int) -> StepCount:
        n = int(n)
        if not 0 <= n < 2 ** 64:
            raise ValueError(f"a step count must lie in [0, 2**64), got {n}")
        return cls(high=jnp.asarray(n >> 32, jnp.uint32), low=jnp.asarray(n & 0xFFFFFFFF, jnp.uint32))

    def add(self, n: int) -> StepCount:
        """The count plus ``n`` (a Python int in [0, 2**32)), carrying into the high word."""
        if not 0 <= n < 2 ** 32:
            raise ValueError(f"StepCount.add takes 0 <= n < 2**32, got {n}")
        low = self.low + jnp.uint32(n)
        return StepCount(high=self.high + (low < self.low).astype(jnp.uint32), low=low)

    def less_than(self, n: int) -> jax.Array:
        """Whether the count is below ``n`` (a Python int >= 0), as a bool array."""
        high, low = divmod(int(n), 2 ** 32)
        if high >= 2 ** 32:
            return jnp.ones_like(self.low, bool)
        high, low = jnp.uint32(high), jnp.uint32(low)
        return (self.high < high) | ((self.high == high) & (self.low < low))

    def __int__(self) -> int:
        return (int(self.high) << 32) | int(self.low)


@struct.dataclass
class TrainState:
    agent: DDPGState
    buffer: EpisodeBuffer
    key: jax.Array  # (2,) u32: consumed by cycles
    eval_key: jax.Array  # (2,) u32: fixed; evaluation c uses fold_in(eval_key, c)
    cycle: jax.Array  # () i32: cycles done
    env_steps: StepCount  # training env steps done (int(state.env_steps) on the host)
    # (3,) i32: the best evaluation so far as counts: (successes, collision-free successes, test
    # episodes); (-1, -1, 1) before any. Counts, so that equal scores compare equal (see train()).
    best_score: jax.Array
    goals: Any = None  # the GoalHook's state (e.g. HGG's trajectory pool), None without a hook


class GoalHook(NamedTuple):
    """Goal selection run inside the compiled cycle (HGG), its state carried and checkpointed.

    init(key) -> hook state;
    select(key, hook_state, value_fn, starts) -> (hook_state, starts, info): choose each env's
        reset key and goal before the episode; ``value_fn(obs, goal) -> V`` is the current critic at
        the actor's action (HGG's ValueFn); ``info`` is a dict of scalars, logged as goal_<name>;
    observe(hook_state, episodes) -> hook_state: see the cycle's episodes (e.g. pool insertion).
    All three are traced into the cycle, so they must be jittable with static shapes.
    settings: a JSON-ready dict of the hook's settings (e.g. HGG's config), part of a checkpoint's
        fingerprint, so that a run is never resumed with other ones; None if it has none.
    """

    init: Callable[[jax.Array], Any]
    select: Callable[[jax.Array, Any, Callable, EpisodeStarts], tuple[Any, EpisodeStarts, dict]]
    observe: Callable[[Any, Episodes], Any]
    settings: dict | None = None


@struct.dataclass
class CycleMetrics:
    success: jax.Array  # () f32: fraction of training episodes successful at the last step
    final_distance: jax.Array  # () f32: mean final ‖achieved − goal‖, m
    collision_rate: jax.Array  # () f32: fraction of steps that collided
    episode_return: jax.Array  # () f32: mean undiscounted env reward per episode
    nonfinite_physics: jax.Array  # () f32: collected steps whose physics broke down (StepInfo.nonfinite_physics)
    critic_loss: jax.Array  # () f32: mean over the cycle's updates
    actor_loss: jax.Array  # () f32
    q_mean: jax.Array  # () f32
    target_mean: jax.Array  # () f32
    finite: jax.Array  # () bool: every loss of the cycle was finite
    goal_info: dict  # scalars from GoalHook.select ({} without a hook)


@struct.dataclass
class EvalMetrics:
    success: jax.Array  # () f32: fraction of test episodes successful at the last step
    final_distance: jax.Array  # () f32, m
    collision_rate: jax.Array  # () f32: fraction of steps that collided
    episode_return: jax.Array  # () f32
    collision_free_success: jax.Array  # () f32: successful at the last step and no collision in the episode


class Trainer(NamedTuple):
    env: Any
    cfg: TrainConfig
    ddpg: DDPG
    episode_steps: int  # T
    updates_per_cycle: int
    capacity_episodes: int
    init: Callable[..., TrainState]
    default_starts: Callable[[TrainState], EpisodeStarts]
    cycle: Callable[[TrainState, EpisodeStarts], tuple[TrainState, CycleMetrics, Episodes]]
    evaluate: Callable[[TrainState], EvalMetrics]
    initial_states: Callable[[jax.Array, jax.Array | None], Any]
    goal_settings: dict | None = None  # the goal hook's settings (GoalHook.settings)
    mesh: Any = None  # the device mesh the state is split over (make_train's), None for one device

    def with_schedule(self, **fields) -> Trainer:
        """The same compiled functions with other host-loop settings (num_cycles, eval_every,
        checkpoint_every): these never enter the jitted code, so nothing recompiles."""
        allowed = {"num_cycles", "eval_every", "checkpoint_every"}
        bad = sorted(set(fields) - allowed)
        if bad:
            raise ValueError(f"with_schedule changes only {sorted(allowed)}, got {bad}")
        return self._replace(cfg=self.cfg.replace(**fields))

    @property
    def steps_per_cycle(self) -> int:
        return self.cfg.num_envs * self.episode_steps

    @property
    def utd(self) -> float:
        """Replayed samples per collected env step, as run (after rounding the update count)."""
        return self.updates_per_cycle * self.cfg.batch_size / self.steps_per_cycle


def _noisy_observation(key: jax.Array, obs: jax.Array, std: float) -> jax.Array:
    """Gaussian noise on the object position (entries 3:6) and, consistently, object − grip (6:9)."""
    if std <= 0:
        return obs
    noise = std * jax.random.normal(key, obs.shape[:-1] + (3,))
    return obs.at[..., layout.OBJECT_POS].add(noise).at[..., layout.OBJECT_REL].add(noise)


def rollout(env, env_states, action_fn: Callable, key: jax.Array, steps: int):
    """Run B envs for ``steps`` steps with ``action_fn(key, obs) -> (actions (B,A), seen obs (B,obs))``
    through :func:`mpchgg_jax.rl.rollout.run_steps`; returns the final states and the per-step (obs
    seen, achieved, action, collision, reward, success, physics breakdown) stacked as (T, B, ...).
    """
    def policy_step(k, states, carry):
        actions, seen = action_fn(k, states.obs)
        return actions, carry, seen

    def record(states, nxt, actions, seen):
        return (seen, states.obs.achieved_goal, actions, nxt.info.collision, nxt.reward, nxt.info.is_success,
                nxt.info.nonfinite_physics)

    final, _, records = run_steps(env, env_states, policy_step, steps, record, key=key)
    return final, records


def _checked_sizes(env, cfg: TrainConfig, steps: int) -> tuple[int, int]:
    """The replay capacity (episodes) and updates per cycle of ``cfg`` on ``env``; raises ValueError
    for a batch larger than the buffer, a cycle of 2**32 env steps or more (the step count adds it as
    one uint32), or an env whose collision reward is not the learner's."""
    b = cfg.num_envs
    capacity = cfg.replay.capacity_episodes(b, steps)
    if cfg.batch_size > capacity * steps:
        raise ValueError(f"batch_size {cfg.batch_size} exceeds the replay buffer ({capacity * steps} transitions)")
    n_updates = cfg.updates_per_cycle(steps)
    if b * steps >= 2 ** 32:
        raise ValueError(f"num_envs × episode_steps = {b * steps} env steps per cycle must be below 2**32")
    eta = cfg.ddpg.eta
    env_eta = getattr(env, "eta", None)
    if env_eta is not None and float(env_eta) != eta:
        raise ValueError(f"the env's collision reward eta={env_eta!r} differs from the learner's {eta!r}; "
                         "build the env with the same eta")
    return capacity, n_updates


def _placement(mesh, cfg: TrainConfig):
    """``(along, pin)``: constraints that split a batch along ``mesh`` (leading axis) and place a
    TrainState as the trainer keeps it; both the identity without a mesh."""
    if mesh is None:
        return (lambda tree: tree,) * 2
    from mpchgg_jax.runtime import sharding as shd
    shd.check_divisible(mesh, num_envs=cfg.num_envs, batch_size=cfg.batch_size, eval_episodes=cfg.eval_episodes)
    return functools.partial(shd.constrain_leading, mesh=mesh), functools.partial(shd.constrain_state, mesh=mesh)


def _make_collect(env, ddpg: DDPG, cfg: TrainConfig, steps: int, along: Callable,
                  initial_states: Callable) -> Callable:
    """The cycle's exploring episodes: ``collect(state, starts, key) -> (episodes, stats)``, one
    episode of ``steps`` steps on each of the B envs from ``starts`` (random actions during the warm-up)."""
    def collect(state: TrainState, starts: EpisodeStarts, key: jax.Array):
        key_act, key_noise = jax.random.split(key)
        states0 = along(initial_states(along(starts.keys), starts.goals))
        warm = state.env_steps.less_than(cfg.warmup_steps)
        hp = state.agent.hyper
        random_eps = jnp.where(warm, 1.0, hp.random_eps)
        policy = state.agent.policy

        def action_fn(k, obs):
            k_noise, k_act = jax.random.split(k)
            seen = _noisy_observation(k_noise, obs.observation, cfg.obs_noise_std)
            keys = jax.random.split(k_act, seen.shape[0])
            act = jax.vmap(lambda o, g, kk: ddpg.act(policy, o, g, kk, True, random_eps, hp.noise_std))
            return act(seen, obs.desired_goal, keys), seen

        final, (seen, achieved, actions, collision, reward, success, broken) = rollout(env, states0, action_fn,
                                                                                      key_act, steps)
        last_seen = _noisy_observation(key_noise, final.obs.observation, cfg.obs_noise_std)
        tb = lambda x: jnp.swapaxes(x, 0, 1)
        achieved = jnp.concatenate([tb(achieved), final.obs.achieved_goal[:, None]], axis=1)
        episodes = Episodes(obs=jnp.concatenate([tb(seen), last_seen[:, None]], axis=1), achieved=achieved,
                            goal=states0.obs.desired_goal, action=tb(actions), collision=tb(collision),
                            energy=trajectory_energy(achieved, float(env.spec.control_dt), cfg.replay.energy_clip))
        final_dist = jnp.linalg.norm(final.obs.achieved_goal - final.obs.desired_goal, axis=-1)
        stats = dict(success=jnp.mean(success[-1].astype(jnp.float32)), final_distance=jnp.mean(final_dist),
                     collision_rate=jnp.mean(collision.astype(jnp.float32)),
                     episode_return=jnp.mean(jnp.sum(reward, axis=0)),
                     nonfinite_physics=jnp.sum(broken.astype(jnp.float32)))
        return episodes, stats

    return collect


def _make_evaluate(env, ddpg: DDPG, cfg: TrainConfig, steps: int, reset: Callable, along: Callable) -> Callable:
    """The test evaluation: ``evaluate(state) -> EvalMetrics`` over ``cfg.eval_episodes``
    deterministic episodes of ``steps`` steps, reset from the state's evaluation key and cycle."""
    def evaluate(state: TrainState) -> EvalMetrics:
        n = cfg.eval_episodes
        key_reset, key_run = jax.random.split(jax.random.fold_in(state.eval_key, state.cycle))
        states0 = along(reset(along(jax.random.split(key_reset, n))))
        policy = state.agent.policy

        def action_fn(k, obs):
            return ddpg.policy_action(policy, obs.observation, obs.desired_goal), obs.observation

        final, (_, _, _, collision, reward, success, _) = rollout(env, states0, action_fn, key_run, steps)
        dist = jnp.linalg.norm(final.obs.achieved_goal - final.obs.desired_goal, axis=-1)
        clean = ~jnp.any(collision, axis=0)
        return EvalMetrics(success=jnp.mean(success[-1].astype(jnp.float32)), final_distance=jnp.mean(dist),
                           collision_rate=jnp.mean(collision.astype(jnp.float32)),
                           episode_return=jnp.mean(jnp.sum(reward, axis=0)),
                           collision_free_success=jnp.mean(jnp.logical_and(success[-1] > 0, clean).astype(jnp.float32)))

    return evaluate


def make_train(env, cfg: TrainConfig, goal_hook: GoalHook | None = None, *, mesh=None) -> Trainer:
    """Build the jitted pure functions of a run of ``cfg`` on ``env`` (see the module docstring).

    ``goal_hook``: optional in-jit goal selection (HGG), applied to the ``starts`` of every cycle.
    ``mesh``: a 1-D device mesh (:func:`mpchgg_jax.runtime.sharding.data_mesh`): the envs, the buffer's
    episodes and every learner batch are split across its devices, the agent replicated
    (data-parallel gradients); num_envs, batch_size and eval_episodes must divide by its size.
    """
    from mpchgg_jax.runtime import warn_if_unconfigured
    warn_if_unconfigured()
    steps, threshold = int(env.spec.episode_steps), float(env.spec.distance_threshold)
    b = cfg.num_envs
    obs_size, goal_size, action_size = int(env.observation_size), int(env.goal_size), int(env.action_size)
    ddpg = make_ddpg(cfg.ddpg, obs_size, goal_size, action_size)
    capacity, n_updates = _checked_sizes(env, cfg, steps)
    prioritise = cfg.replay.priority == "energy"
    reset = jax.vmap(env.reset)
    along, pin = _placement(mesh, cfg)

    def init(key: jax.Array, hyper=None) -> TrainState:
        """A fresh run; ``hyper`` (a DDPGHyper, default the config's) may be traced (sweeps vmap it)."""
        key_agent, key_train, key_eval = jax.random.split(key, 3)
        return pin(TrainState(agent=ddpg.init(key_agent, hyper),
                          buffer=init_buffer(capacity, steps, obs_size, goal_size, action_size),
                          key=key_train, eval_key=key_eval, cycle=jnp.zeros((), jnp.int32),
                          env_steps=StepCount.of(0), best_score=jnp.asarray([-1, -1, 1], jnp.int32),
                          goals=None if goal_hook is None else goal_hook.init(jax.random.fold_in(key, 0x60A1))))

    def default_starts(state: TrainState) -> EpisodeStarts:
        # A stream apart from the cycle's own splits of state.key.
        return EpisodeStarts(keys=jax.random.split(jax.random.fold_in(state.key, 0x5EED), b), goals=None)

    def initial_states(keys: jax.Array, goals: jax.Array | None = None):
        return reset(keys) if goals is None else reset(keys, goals)

    collect = _make_collect(env, ddpg, cfg, steps, along, initial_states)

    def cycle(state: TrainState, starts: EpisodeStarts):
        key, key_collect, key_norm, key_updates = jax.random.split(state.key, 4)
        goals, goal_info = state.goals, {}
        if goal_hook is not None:
            value_fn = functools.partial(ddpg.value, state.agent)
            goals, starts, goal_info = goal_hook.select(jax.random.fold_in(state.key, 0x60A1), goals,
                                                        value_fn, starts)
        episodes, stats = collect(state, starts, key_collect)
        if goal_hook is not None:
            goals = goal_hook.observe(goals, episodes)
        buffer = add_episodes(state.buffer, episodes)
        # The normaliser sees what the learner sees: a HER batch of the new episodes (as the original).
        fresh = EpisodeBuffer(obs=episodes.obs, achieved=episodes.achieved, goal=episodes.goal,
                              action=episodes.action, collision=episodes.collision, energy=episodes.energy,
                              ptr=jnp.zeros((), jnp.int32), size=jnp.asarray(b, jnp.int32))
        eta_run = state.agent.hyper.eta  # the run's η (a sweep's may differ from the env's)
        norm_batch = her.sample(key_norm, fresh, b * steps, cfg.replay.her_ratio, eta_run, threshold)
        agent = ddpg.update_normaliser(state.agent, norm_batch.obs, norm_batch.goal)

        def update(agent, k):
            batch = along(her.sample(k, buffer, cfg.batch_size, cfg.replay.her_ratio, eta_run, threshold, prioritise))
            return ddpg.update(agent, batch)

        agent, um = jax.lax.scan(update, agent, jax.random.split(key_updates, n_updates),
                                 unroll=min(cfg.update_unroll, n_updates))
        finite = jnp.all(jnp.isfinite(um.critic_loss)) & jnp.all(jnp.isfinite(um.actor_loss))
        metrics = CycleMetrics(critic_loss=jnp.mean(um.critic_loss), actor_loss=jnp.mean(um.actor_loss),
                               q_mean=jnp.mean(um.q_mean), target_mean=jnp.mean(um.target_mean),
                               finite=finite, goal_info=dict(goal_info), **stats)
        new = state.replace(agent=agent, buffer=buffer, key=key, cycle=state.cycle + 1,
                            env_steps=state.env_steps.add(b * steps), goals=goals)
        return pin(new), metrics, episodes

    evaluate = _make_evaluate(env, ddpg, cfg, steps, reset, along)

    return Trainer(env=env, cfg=cfg, ddpg=ddpg, episode_steps=steps, updates_per_cycle=n_updates,
                   capacity_episodes=capacity, init=jax.jit(init), default_starts=jax.jit(default_starts),
                   cycle=jax.jit(cycle, donate_argnums=0), evaluate=jax.jit(evaluate),
                   initial_states=jax.jit(initial_states),
                   goal_settings=None if goal_hook is None else goal_hook.settings, mesh=mesh)


# The host loop lives in rl/loop.py; its names stay reachable here (imported last: it imports
# this module's types).
from mpchgg_jax.rl.loop import (  # noqa: E402, F401  (re-exported; after the types rl.loop imports)
    _COLUMNS,
    _TAG_PREFIXES,
    RUN_FILES,
    TAGS,
    RunLog,
    TrainingDiverged,
    _compile_in_parallel,
    _is_better_or_equal,
    _like,
    _read_json,
    _scalars,
    _start_wandb,
    finite_tree,
    read_metrics,
    remove_run_files,
    run_files,
    summarise,
    tag_of,
    tagged_scalars,
    train,
)
