"""The training cycle (paper Algorithm 1 without the HGG step) and the host loop around it.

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

import csv
import dataclasses
import functools
import io
import json
import shutil
import time
import warnings
from collections.abc import Callable
from fractions import Fraction
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.rl import her
from mpchgg_jax.rl.config import TrainConfig, config_to_dict
from mpchgg_jax.rl.ddpg import DDPG, DDPGState, make_ddpg
from mpchgg_jax.rl.replay import EpisodeBuffer, Episodes, add_episodes, init_buffer, trajectory_energy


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
    """Run B envs for ``steps`` steps with ``action_fn(key, obs) -> (actions (B,A), seen obs (B,obs))``.

    Returns the final states and the per-step (obs seen, achieved, action, collision, reward,
    success, physics breakdown) stacked as (T, B, ...). ``env_states`` is batched (B leading).
    """
    step = jax.vmap(env.step)

    def body(states, k):
        actions, seen = action_fn(k, states.obs)
        nxt = step(states, actions)
        out = (seen, states.obs.achieved_goal, actions, nxt.info.collision, nxt.reward, nxt.info.is_success,
               nxt.info.nonfinite_physics)
        return nxt, out

    return jax.lax.scan(body, env_states, jax.random.split(key, steps))


def make_train(env, cfg: TrainConfig, goal_hook: GoalHook | None = None, *, mesh=None) -> Trainer:
    """Build the jitted pure functions of a run of ``cfg`` on ``env`` (see the module docstring).

    ``goal_hook``: optional in-jit goal selection (HGG), applied to the ``starts`` of every cycle.
    ``mesh``: a 1-D device mesh (:func:`mpchgg_jax.runtime.sharding.data_mesh`): the envs, the buffer's
    episodes and every learner batch are split across its devices, the agent replicated
    (data-parallel gradients); num_envs, batch_size and eval_episodes must divide by its size.
    """
    from mpchgg_jax.runtime import warn_if_unconfigured
    warn_if_unconfigured()
    spec = env.spec
    steps = int(spec.episode_steps)
    threshold = float(spec.distance_threshold)
    b = cfg.num_envs
    obs_size, goal_size, action_size = int(env.observation_size), int(env.goal_size), int(env.action_size)
    ddpg = make_ddpg(cfg.ddpg, obs_size, goal_size, action_size)
    capacity = cfg.replay.capacity_episodes(b, steps)
    if cfg.batch_size > capacity * steps:
        raise ValueError(f"batch_size {cfg.batch_size} exceeds the replay buffer ({capacity * steps} transitions)")
    n_updates = cfg.updates_per_cycle(steps)
    if b * steps >= 2 ** 32:
        raise ValueError(f"num_envs × episode_steps = {b * steps} env steps per cycle must be below 2**32")
    prioritise = cfg.replay.priority == "energy"
    eta = cfg.ddpg.eta
    env_eta = getattr(env, "eta", None)
    if env_eta is not None and float(env_eta) != eta:
        raise ValueError(f"the env's collision reward eta={env_eta!r} differs from the learner's {eta!r}; "
                         "build the env with the same eta")
    reset = jax.vmap(env.reset)
    if mesh is not None:
        from mpchgg_jax.runtime import sharding as shd
        shd.check_divisible(mesh, num_envs=b, batch_size=cfg.batch_size, eval_episodes=cfg.eval_episodes)
        along = functools.partial(shd.constrain_leading, mesh=mesh)
        pin = functools.partial(shd.constrain_state, mesh=mesh)
    else:
        along = pin = lambda tree: tree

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
                            energy=trajectory_energy(achieved, float(spec.control_dt), cfg.replay.energy_clip))
        final_dist = jnp.linalg.norm(final.obs.achieved_goal - final.obs.desired_goal, axis=-1)
        stats = dict(success=jnp.mean(success[-1].astype(jnp.float32)), final_distance=jnp.mean(final_dist),
                     collision_rate=jnp.mean(collision.astype(jnp.float32)),
                     episode_return=jnp.mean(jnp.sum(reward, axis=0)),
                     nonfinite_physics=jnp.sum(broken.astype(jnp.float32)))
        return episodes, stats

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

    return Trainer(env=env, cfg=cfg, ddpg=ddpg, episode_steps=steps, updates_per_cycle=n_updates,
                   capacity_episodes=capacity, init=jax.jit(init), default_starts=jax.jit(default_starts),
                   cycle=jax.jit(cycle, donate_argnums=0), evaluate=jax.jit(evaluate),
                   initial_states=jax.jit(initial_states),
                   goal_settings=None if goal_hook is None else goal_hook.settings, mesh=mesh)


# Host loop -----------------------------------------------------------------------------------

class TrainingDiverged(FloatingPointError):
    """A non-finite loss: the run stops, the last good checkpoint is left as it was."""


_COLUMNS = ("cycle", "env_steps", "updates", "wall_s", "env_steps_per_s", "updates_per_s", "train_success",
            "train_final_distance", "train_collision_rate", "train_episode_return", "critic_loss", "actor_loss",
            "q_mean", "target_mean", "eval_success", "eval_final_distance", "eval_collision_rate",
            "eval_episode_return", "eval_collision_free_success")


def read_metrics(path: str | Path) -> list[dict]:
    """The rows of a metrics.jsonl. A torn last line (the writing process was killed mid-line) is
    dropped with a warning; a damaged line before the last raises ValueError naming it."""
    path = Path(path)
    lines = path.read_text().split("\n")
    rows = []
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rows.append(json.loads(line))
        except json.JSONDecodeError as e:
            if i == len(lines) - 1:  # no newline after it: the write was cut short
                warnings.warn(f"{path}: dropped its torn last line ({len(line)} characters; the process "
                              "writing it was interrupted)", stacklevel=2)
                continue
            raise ValueError(f"{path}: line {i + 1} is not a JSON row ({e})") from e
    return rows


TAGS = {"cycle": "train/cycle", "updates": "train/updates", "wall_s": "train/wall_s",
        "env_steps_per_s": "train/env_steps_per_s", "updates_per_s": "train/updates_per_s",
        "train_success": "train/success", "train_final_distance": "train/final_distance",
        "train_collision_rate": "train/collision_rate", "train_episode_return": "train/episode_return",
        "critic_loss": "losses/critic", "actor_loss": "losses/actor", "q_mean": "losses/q_mean",
        "target_mean": "losses/target_mean", "goal_distance": "hgg/goal_distance"}
"""TensorBoard / Weights & Biases tag of each metrics column (the columns of metrics.jsonl keep
their names). Columns not listed go by prefix: ``eval_<x>`` → ``eval/<x>``, ``goal_<x>`` (the goal
hook's, HGG's) → ``hgg/<x>``, ``mpc_<x>`` → ``mpc/<x>``; any other → ``train/<name>``. The step of
every scalar is the run's env steps so far (``env_steps``)."""

_TAG_PREFIXES = (("eval_", "eval/"), ("goal_", "hgg/"), ("mpc_", "mpc/"))


def tag_of(column: str) -> str:
    """The TensorBoard / Weights & Biases tag of a metrics column (see :data:`TAGS`)."""
    if column in TAGS:
        return TAGS[column]
    for prefix, namespace in _TAG_PREFIXES:
        if column.startswith(prefix):
            return namespace + column[len(prefix):]
    return "train/" + column


def tagged_scalars(row: dict) -> dict[str, float]:
    """The scalars of a metrics row under their tags (:func:`tag_of`), ``env_steps`` left out (it
    is their step)."""
    return {tag_of(k): v for k, v in row.items()
            if k != "env_steps" and isinstance(v, (int, float)) and not isinstance(v, bool)}


class RunLog:
    """metrics.jsonl, metrics.csv (rows keyed by cycle) and TensorBoard events (tags of
    :func:`tag_of`, against env steps) in a run folder; with ``wandb`` set, the same scalars in a
    Weights & Biases run of project ``wandb_project`` (its files under WANDB_DIR, else the run folder)."""

    def __init__(self, run_dir: Path, resume_cycle: int | None = None, *, resume_env_steps: int | None = None,
                 wandb: bool = False, wandb_project: str = "mpchgg_jax", wandb_config: dict | None = None):
        from mpchgg_jax.rl.checkpoint import write_atomic

        self.dir = Path(run_dir)
        self.dir.mkdir(parents=True, exist_ok=True)
        self.jsonl = self.dir / "metrics.jsonl"
        self.csv = self.dir / "metrics.csv"
        self.wandb = None
        if wandb:
            self.wandb = _start_wandb(self.dir, wandb_project, wandb_config, resume_cycle is not None)
        rows = []
        if resume_cycle is not None and self.jsonl.exists():
            # Rows past the checkpoint were lost with the killed process' state: drop them.
            rows = [r for r in read_metrics(self.jsonl) if r["cycle"] <= resume_cycle]
        # Rewritten whole and atomically: a kill now leaves the old logs.
        write_atomic(self.jsonl, "".join(json.dumps(r) + "\n" for r in rows))
        text = io.StringIO(newline="")
        w = csv.DictWriter(text, fieldnames=_COLUMNS, restval="", extrasaction="ignore")
        w.writeheader()
        w.writerows(rows)
        write_atomic(self.csv, text.getvalue())
        from tensorboardX import SummaryWriter
        # On resume, TensorBoard drops the events written after the checkpoint (steps past its env steps).
        purge = None if resume_cycle is None else int(resume_env_steps or 0) + 1
        self.tb = SummaryWriter(str(self.dir / "tb"), purge_step=purge)

    def write(self, row: dict) -> None:
        with self.jsonl.open("a") as f:
            f.write(json.dumps(row) + "\n")
        with self.csv.open("a", newline="") as f:
            csv.DictWriter(f, fieldnames=_COLUMNS, restval="", extrasaction="ignore").writerow(row)
        step = int(row["env_steps"])
        scalars = tagged_scalars(row)
        for tag, v in scalars.items():
            self.tb.add_scalar(tag, v, step)
        if self.wandb is not None:
            self.wandb.log(scalars, step=step)

    def close(self) -> None:
        self.tb.close()
        if self.wandb is not None:
            self.wandb.finish()
            self.wandb = None


def _start_wandb(run_dir: Path, project: str, config: dict | None, resume: bool):
    """A Weights & Biases run for ``run_dir`` (its id kept in run_dir/wandb_id, so that a resumed
    run continues it); WANDB_MODE (e.g. offline) and WANDB_DIR are wandb's own."""
    import os
    import secrets

    try:
        import wandb
    except ImportError:
        raise ValueError("Weights & Biases logging (--wandb) needs the wandb package: pip install wandb") from None
    from mpchgg_jax.rl.checkpoint import write_atomic

    id_file = run_dir / "wandb_id"
    run_id = id_file.read_text().strip() if resume and id_file.exists() else None
    if run_id is None:
        run_id = secrets.token_hex(8)
        write_atomic(id_file, run_id)
    return wandb.init(project=project, name=run_dir.name, id=run_id, resume="allow", config=config,
                      dir=os.environ.get("WANDB_DIR") or str(run_dir))


RUN_FILES = ("config.json", "metrics.jsonl", "metrics.csv", "tb", "checkpoints", "best_policy", "final_policy",
             "wandb_id", "wandb")
"""What :func:`train` writes into a run folder."""


def run_files(run_dir: str | Path) -> list[str]:
    """The names of :data:`RUN_FILES` present in ``run_dir`` (an empty checkpoints/ aside): an earlier
    run's, which a new run there would replace."""
    run_dir = Path(run_dir)
    found = []
    for name in RUN_FILES:
        p = run_dir / name
        if p.is_dir() and name == "checkpoints" and not any(p.iterdir()):
            continue
        if p.exists() or p.is_symlink():
            found.append(name)
    return found


def remove_run_files(run_dir: str | Path) -> list[str]:
    """Delete the :data:`RUN_FILES` of an earlier run in ``run_dir`` (nothing else there); returns
    the names removed."""
    run_dir = Path(run_dir)
    gone = []
    for name in RUN_FILES:
        p = run_dir / name
        if p.is_dir() and not p.is_symlink():
            shutil.rmtree(p)
        elif p.exists() or p.is_symlink():
            p.unlink()
        else:
            continue
        gone.append(name)
    return gone


def _read_json(path: Path) -> dict | None:
    try:
        out = json.loads(path.read_text())
    except (OSError, ValueError):
        return None
    return out if isinstance(out, dict) else None


def _is_better_or_equal(score: tuple[int, int, int], best: tuple[int, int, int]) -> bool:
    """Whether the evaluation ``(successes, collision-free successes, episodes)`` ranks at or above
    ``best``: test success first, ties to the higher collision-free success. The rank is the exact
    rational s/N + c/(2N²) (the tie-break below one episode's share of the success, so it never
    reorders success itself); exact, so that an equal later evaluation ties."""
    if best[0] < 0:
        return True
    rank = lambda k, j, n: Fraction(2 * n * k + j, 2 * n * n)
    return rank(*score) >= rank(*best)


def _scalars(prefix: str, metrics) -> dict:
    return {f"{prefix}{f.name}": float(getattr(metrics, f.name)) for f in dataclasses.fields(metrics)
            if f.name not in ("finite", "goal_info")}


def train(trainer: Trainer, key: jax.Array, *, run_dir: str | Path | None = None, resume: bool = False,
          goal_fn: Callable[[TrainState, EpisodeStarts], EpisodeStarts] | None = None,
          progress: bool = True, stop_after: int | None = None, meta: dict | None = None,
          state: TrainState | None = None, compile_ahead: bool | None = None, overwrite: bool = False,
          settings: dict | None = None) -> tuple[TrainState, list[dict]]:
    """Run ``cfg.num_cycles`` cycles with evaluations, logs, checkpoints and the best policy kept.

    Args:
      trainer: from :func:`make_train`.
      key: PRNG key of the run (ignored when resuming: the checkpoint holds the RNG state).
      run_dir: run folder (config.json, metrics.*, tb/, checkpoints/, best_policy/, final_policy/;
        with ``cfg.log.wandb`` a Weights & Biases run too); None keeps everything in memory.
      resume: continue from the latest checkpoint in ``run_dir`` (bit-identical to an
        uninterrupted run on the same machine). The checkpoint must have been made with the same
        settings but the schedule ones (:data:`mpchgg_jax.rl.checkpoint.RESUMABLE`, such as
        ``num_cycles``); config.json's ``resumes`` records each resumption, the first cycle it ran
        and the schedule settings it changed (old, new).
      goal_fn: optional hook ``fn(state, starts) -> starts`` run before every cycle (HGG).
      progress: show a tqdm bar.
      stop_after: stop after this cycle (as a kill would; for tests).
      meta: extra JSON written into the policy exports (e.g. the task name).
      state: start from this state instead of ``trainer.init(key)``.
      compile_ahead: before the first cycle, compile the cycle and the test evaluation at once, in
        two threads (otherwise the evaluation compiles at the first test, after the cycle's
        compile). None: on with an accelerator, whose host has cores to spare; off on the CPU,
        where both compiles share the cores the run uses.
      overwrite: a new run (not ``resume``) in a ``run_dir`` holding an earlier run's files deletes
        them first; without it, that is a ValueError naming them.
      settings: the caller's own settings (JSON-ready), part of the checkpoints' fingerprint, so
        that a resume with other ones is refused (e.g. `mpchgg train`'s task and seed).
    Returns:
      The final state and the logged rows.
    Raises:
      TrainingDiverged: a loss became non-finite (the message names the cycle).
    """
    from mpchgg_jax.rl import checkpoint as ckpt
    from mpchgg_jax.runtime import distributed as dist

    cfg = trainer.cfg
    # Several processes (mpchgg_jax.runtime.distributed): all of them run the cycles and write the
    # checkpoints together; process 0 alone writes config.json, the logs and the policies.
    main = dist.is_main_process()
    run_dir = Path(run_dir) if run_dir is not None else None
    meta = dict(meta or {})
    meta.setdefault("env", ckpt.env_name(trainer.env))
    if resume and run_dir is None:
        raise ValueError("resume needs a run_dir")
    if run_dir is not None and not resume and run_files(run_dir):
        if overwrite:
            if main:
                remove_run_files(run_dir)
        else:
            earlier = run_files(run_dir)
            probe = ckpt.CheckpointStore(run_dir / "checkpoints", trainer) if "checkpoints" in earlier else None
            steps = probe.steps() if probe is not None else []
            if probe is not None:
                probe.close()
            held = f"checkpoints (cycles {steps})" if steps else "an earlier run's files"
            raise ValueError(f"{run_dir} already holds {held}: {', '.join(earlier)}; resume it, start the new "
                             "run in another folder, or pass overwrite=True to replace it")
    if run_dir is not None:
        dist.barrier("train:folder-checked")  # no process finds the files another one writes next
    store = ckpt.CheckpointStore(run_dir / "checkpoints", trainer, settings=settings) if run_dir is not None else None
    if resume:
        state = store.restore_latest()
    if state is None:
        state = trainer.init(key)
    start_cycle = int(state.cycle)
    log = None
    if run_dir is not None and main:
        run_dir.mkdir(parents=True, exist_ok=True)
        config = {"train": config_to_dict(cfg), "meta": meta, "episode_steps": trainer.episode_steps,
                  "updates_per_cycle": trainer.updates_per_cycle, "utd": trainer.utd,
                  "capacity_episodes": trainer.capacity_episodes, "resumes": []}
        if resume:
            before = _read_json(run_dir / "config.json")
            changed = None  # unknown without the earlier config.json
            if before is not None:
                config["resumes"] = list(before.get("resumes") or [])
                was = before.get("train") or {}
                changed = {k: {"old": was.get(k), "new": getattr(cfg, k)} for k in ckpt.RESUMABLE
                           if was.get(k) != getattr(cfg, k)}
            config["resumes"].append({"first_cycle": start_cycle + 1, "changed": changed})
        ckpt.write_atomic(run_dir / "config.json", json.dumps(config, indent=2))
        log = RunLog(run_dir, resume_cycle=start_cycle if resume else None, resume_env_steps=int(state.env_steps),
                     wandb=cfg.log.wandb, wandb_project=cfg.log.wandb_project, wandb_config=config)

    rows: list[dict] = []
    bar = None
    if progress and main:
        from tqdm.auto import tqdm
        bar = tqdm(total=cfg.num_cycles, initial=start_cycle, unit="cycle", dynamic_ncols=True)
    last = stop_after if stop_after is not None else cfg.num_cycles
    t_run = time.perf_counter()
    if compile_ahead is None:
        compile_ahead = jax.default_backend() != "cpu"
    try:
        if compile_ahead and start_cycle < min(last, cfg.num_cycles):
            _compile_in_parallel(trainer, state)
        for c in range(start_cycle, min(last, cfg.num_cycles)):
            t0 = time.perf_counter()
            starts = trainer.default_starts(state)
            if goal_fn is not None:
                starts = goal_fn(state, starts)
            state, m, _ = trainer.cycle(state, starts)
            jax.block_until_ready(m)
            dt = time.perf_counter() - t0
            cycle_no = c + 1
            if not bool(m.finite):
                where = f"; last good checkpoint in {store.directory}" if store is not None else ""
                raise TrainingDiverged(f"non-finite loss in cycle {cycle_no} (critic {float(m.critic_loss)}, "
                                       f"actor {float(m.actor_loss)}){where}")
            row = {"cycle": cycle_no, "env_steps": int(state.env_steps), "updates": int(state.agent.updates),
                   "wall_s": time.perf_counter() - t_run, "env_steps_per_s": trainer.steps_per_cycle / dt,
                   "updates_per_s": trainer.updates_per_cycle / dt}
            row.update({("train_" + k if not k.startswith(("critic", "actor", "q_", "target")) else k): v
                        for k, v in _scalars("", m).items()})
            row.update({f"goal_{k}": float(v) for k, v in m.goal_info.items() if jnp.ndim(v) == 0})
            if cycle_no % cfg.eval_every == 0 or cycle_no == cfg.num_cycles:
                e = trainer.evaluate(state)
                row.update(_scalars("eval_", e))
                # Best = highest test success; ties go to the higher collision-free success, then to
                # the later checkpoint (measured: on Mixed the first checkpoint at 1.0 (352k steps) gave
                # MPC-HGG 0.93, a later one at 1.0 (616k) 0.99). Compared as exact counts (the
                # fractions are k/N in float32, exact to round back for N < 2**23).
                n = cfg.eval_episodes
                score = (round(row["eval_success"] * n), round(row["eval_collision_free_success"] * n), n)
                if _is_better_or_equal(score, tuple(int(x) for x in jax.device_get(state.best_score))):
                    state = state.replace(best_score=_like(state.best_score, score))
                    if run_dir is not None and main:
                        ckpt.export_policy(run_dir / "best_policy", state.agent.policy, trainer,
                                           {**meta, "cycle": cycle_no, "eval_success": row["eval_success"]})
            rows.append(row)
            if log is not None:
                log.write(row)
            if bar is not None:
                post = {"sps": f"{row['env_steps_per_s']:.0f}", "succ": f"{row['train_success']:.2f}"}
                if "eval_success" in row:
                    post["test"] = f"{row['eval_success']:.2f}"
                bar.set_postfix(post)
                bar.update(1)
            save_now = cfg.checkpoint_every > 0 and cycle_no % cfg.checkpoint_every == 0
            if store is not None and (save_now or cycle_no == cfg.num_cycles):
                store.save(state)
        if run_dir is not None and main and int(state.cycle) == cfg.num_cycles:
            ckpt.export_policy(run_dir / "final_policy", state.agent.policy, trainer,
                               {**meta, "cycle": int(state.cycle)})
    finally:
        if bar is not None:
            bar.close()
        if log is not None:
            log.close()
        if store is not None:
            store.close()
    return state, rows


def _like(old: jax.Array, value) -> jax.Array:
    """``value`` as an int32 array placed as ``old`` is: a process-spanning ``old`` (several
    processes) gets a global array of the same sharding, so that the next cycle neither recompiles
    nor mixes one process' array into a global computation."""
    if old.is_fully_addressable:
        return jnp.asarray(value, jnp.int32)
    return jax.device_put(np.asarray(value, np.int32), old.sharding)


def _compile_in_parallel(trainer: Trainer, state: TrainState) -> None:
    """Compile ``trainer.cycle`` and ``trainer.evaluate`` for ``state`` in two threads; the jitted
    calls then find the executables (the same lowering). A failure here is left to the real call
    to raise, with its ordinary traceback."""
    import threading

    starts = trainer.default_starts(state)  # a goal hook may change the values, not the shapes
    jobs = [lambda: trainer.cycle.lower(state, starts).compile(), lambda: trainer.evaluate.lower(state).compile()]

    def run(job):
        try:
            job()
        except Exception:  # noqa: BLE001  (the call in the loop reports it)
            pass

    threads = [threading.Thread(target=run, args=(j,), daemon=True) for j in jobs]
    for t in threads:
        t.start()
    for t in threads:
        t.join()


def summarise(rows: list[dict]) -> str:
    """One line per evaluation: cycle, env steps, wall-clock, test success."""
    lines = []
    for r in rows:
        if "eval_success" in r:
            lines.append(f"cycle {r['cycle']:5d}  steps {r['env_steps']:9d}  wall {r['wall_s']:7.1f}s  "
                         f"test success {r['eval_success']:.3f}  train success {r['train_success']:.3f}")
    return "\n".join(lines)


def finite_tree(tree) -> bool:
    """Whether every floating leaf of ``tree`` is finite."""
    leaves = [np.asarray(x) for x in jax.tree.leaves(tree)]
    return all(bool(np.all(np.isfinite(x))) for x in leaves if np.issubdtype(x.dtype, np.floating))

