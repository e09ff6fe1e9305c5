"""Hindsight goal generation: the cost of paper eq. 8 and the selection of intermediate goals.

Notation (docs/design.md §5): K targets (ŝ0_i, ĝ_i) drawn from the task distribution, P pool trajectories
τ_j = (s0_j, m(s_0^j) .. m(s_T^j)). The cost of giving target i trajectory j is

    w_ij = c·‖m(ŝ0_i) − m(s0_j)‖ + min_t ( ‖ĝ_i − m(s_t^j)‖ − V(s0_j ‖ m(s_t^j)) / L' ),

with V the critic at the actor's action, clipped to [−1/(1−γ), 0] as in the original (so that L
keeps its meaning whatever the collision reward η is) and L' = L / max_dist / (1 − γ). Each target
gets a distinct trajectory by min-cost matching (:mod:`.matching`); its intermediate goal is the
argmin state m(s_t*^j) (eq. 9) plus N(0, σ²) noise on x, y.

V does not depend on the target, so it is evaluated once per (j, t): P·(T+1) critic calls, in
chunks of `value_chunk` trajectories. The K×P×(T+1) residual tensor is never materialised: the
min over t is taken `target_chunk` targets at a time. Everything here is pure and jittable with
static shapes; the config is static.

Inside a jitted training cycle (B envs, K = cfg.num_targets_for(B); the env's initial state is a
function of its reset key only, so a target's ŝ0 is reproduced from its key with another goal):

    k_targets, k_select = jax.random.split(key)
    keys_k = jax.random.split(k_targets, K)
    targets = Targets.from_obs(jax.vmap(env.reset)(keys_k).obs)        # K target tasks
    sel = select_goals(k_select, pool, targets, partial(ddpg.value, agent), cfg, B)
    starts = EpisodeStarts(keys=keys_k[sel.target_index], goals=sel.goals)
    ... run the B episodes from `starts`, then
    pool, _ = insert(pool, episodes.obs[:, 0], episodes.achieved[:, 0], episodes.achieved)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct
from jaxtyping import Array, Float

from mpchgg_jax._checks import integers
from mpchgg_jax.hgg import matching
from mpchgg_jax.hgg.matching import Method
from mpchgg_jax.hgg.pool import MIN_DISPLACEMENT, TrajectoryPool
from mpchgg_jax.rl.config import DDPGConfig

ValueFn = Callable[[Array, Array], Array]
"""value_fn(obs (..., obs_dim), goal (..., 3)) -> V (...): the critic at the actor's action."""

INVALID_COST = 1e9
"""Cost written for invalid pool slots. :func:`matching.assign` replaces it by a data-dependent
finite value, so it never reaches the solver."""


_DEFAULT_DISCOUNT = DDPGConfig.gamma  # the learner's default discount


@dataclasses.dataclass(frozen=True, kw_only=True)
class HGGConfig:
    """Hindsight goal generation (docs/design.md §5, paper eqs. 8–9). Original values by default."""

    max_dist: float | None = None
    """Largest start-to-goal distance of the task, m; scales L'. None: take the task's
    TaskSpec.max_goal_distance (see :meth:`resolve`), which must happen before selection."""
    pool_size: int = 1000
    """P, trajectories kept in the pool. Keep P >= 4·K so the matching has room to choose."""
    num_targets: int = 256
    """Upper bound on K: K = min(B, num_targets) targets per cycle, each goal replicated over B/K envs."""
    c: float = 3.0
    """Weight of the initial-state distance ‖m(ŝ0) − m(s0)‖, per m of distance (> 0)."""
    lipschitz: float = 5.0
    """L of eq. 7 (> 0); the value term is divided by L' = L / max_dist / (1 − γ)."""
    gamma: float | None = None
    """Discount of the critic, for V's clip [−1/(1−γ), 0] and L'. Default: the learner's
    ``ddpg.gamma`` (filled in by :meth:`resolve`; 0.98, DDPG's default, where it was not given)."""
    goal_noise: float = 0.05
    """Std of the Gaussian noise added to the intermediate goal's x and y, m."""
    min_displacement: float = MIN_DISPLACEMENT
    """Pool admission: ‖m(s_T) − m(s_0)‖ must exceed this, m."""
    fallback: bool = True
    """While fewer than K trajectories are usable, give the remaining targets their own goal
    (as the original did). Without it, K > P is an error."""
    target_chunk: int = 16
    """Targets per chunk of the min over time: memory target_chunk·P·(T+1) floats."""
    value_chunk: int = 256
    """Pool trajectories per chunk of critic evaluations: value_chunk·(T+1) critic inputs."""
    matching: Method = "hungarian"
    """Assignment solver: 'hungarian' (optax, on device) or 'scipy' (host callback: an exact
    cross-check that stalls the device; not faster inside jit on the CPU host measured)."""

    def __post_init__(self):
        if not (self.c > 0 and math.isfinite(self.c)):
            raise ValueError(f"HGG c must be > 0 and finite, got c={self.c}")
        if not (self.lipschitz > 0 and math.isfinite(self.lipschitz)):
            raise ValueError(f"HGG L must be > 0 and finite, got lipschitz={self.lipschitz}")
        if self.max_dist is not None and not (self.max_dist > 0 and math.isfinite(self.max_dist)):
            raise ValueError(f"HGG max_dist must be > 0 and finite, got max_dist={self.max_dist}")
        if self.gamma is not None and not 0.0 < self.gamma < 1.0:
            raise ValueError(f"HGG gamma must be in (0, 1), got gamma={self.gamma}")
        if not self.goal_noise >= 0:
            raise ValueError(f"HGG goal_noise must be >= 0, got goal_noise={self.goal_noise}")
        if not self.min_displacement >= 0:
            raise ValueError(f"HGG min_displacement must be >= 0, got {self.min_displacement}")
        integers(self, "pool_size", "num_targets", "target_chunk", "value_chunk")
        for name in ("pool_size", "num_targets", "target_chunk", "value_chunk"):
            if getattr(self, name) < 1:
                raise ValueError(f"HGG {name} must be >= 1, got {name}={getattr(self, name)}")
        if self.matching not in ("hungarian", "scipy"):
            raise ValueError(f"HGG matching must be 'hungarian' or 'scipy', got matching={self.matching!r}")
        if self.num_targets > self.pool_size and not self.fallback:
            raise ValueError(f"HGG needs K <= P without fallback, got num_targets (K)={self.num_targets} "
                             f"> pool_size (P)={self.pool_size}")

    @property
    def lipschitz_scaled(self) -> float:
        """L' = L / max_dist / (1 − γ)."""
        if self.max_dist is None:
            raise ValueError("HGGConfig.max_dist is None: call cfg.resolve(task_spec) first")
        return self.lipschitz / self.max_dist / (1.0 - self.discount)

    @property
    def value_bounds(self) -> tuple[float, float]:
        """The clipping range of V, [−1/(1−γ), 0]."""
        return (-1.0 / (1.0 - self.discount), 0.0)

    @property
    def discount(self) -> float:
        """γ: ``gamma``, or DDPG's default discount where it was left None and not resolved."""
        return _DEFAULT_DISCOUNT if self.gamma is None else self.gamma

    def num_targets_for(self, num_envs: int) -> int:
        """K = min(B, num_targets); raises when K > P and fallback is off."""
        k = min(num_envs, self.num_targets)
        if k > self.pool_size and not self.fallback:
            raise ValueError(f"HGG needs K <= P without fallback, got K={k} > P={self.pool_size}")
        return k

    @classmethod
    def for_task(cls, spec, **overrides) -> HGGConfig:
        """Config with max_dist from a TaskSpec (its max_goal_distance)."""
        return cls(max_dist=spec.max_goal_distance, **overrides)

    def resolve(self, spec, gamma: float | None = None) -> HGGConfig:
        """This config, with what was left None filled in: max_dist from the TaskSpec, and gamma
        from ``gamma`` (the learner's discount; HGG's value estimate must use the critic's γ)."""
        out = self
        if out.max_dist is None:
            out = dataclasses.replace(out, max_dist=spec.max_goal_distance)
        if out.gamma is None and gamma is not None:
            out = dataclasses.replace(out, gamma=float(gamma))
        return out


@struct.dataclass
class Targets:
    """K target tasks (ŝ0_i, ĝ_i) sampled from the task distribution (e.g. fresh env resets)."""

    init_obs: Array  # (K, obs_dim) f32 ŝ0 (kept for the caller: episodes start from it)
    init_goal: Array  # (K, 3) f32 m(ŝ0), initial achieved goal
    goal: Array  # (K, 3) f32 ĝ, desired goal

    @classmethod
    def from_obs(cls, obs) -> Targets:
        """From a (K-batched) env observation with .observation, .achieved_goal, .desired_goal."""
        return cls(init_obs=obs.observation, init_goal=obs.achieved_goal, goal=obs.desired_goal)


@struct.dataclass
class Selection:
    """Intermediate goals for one cycle (output of :func:`select_goals`)."""

    goals: Array  # (B, 3) f32 intermediate goal of each env, noise included
    target_index: Array  # (B,) i32 target whose initial state each env starts from
    target_goals: Array  # (K, 3) f32 goal of each target before noise (pool state, or ĝ on fallback)
    pool_index: Array  # (K,) i32 matched pool trajectory, -1 on fallback
    time_index: Array  # (K,) i32 argmin step t* in that trajectory, -1 on fallback
    matched: Array  # (K,) bool target got a pool trajectory
    num_fallback: Array  # () i32 targets given their own goal ĝ
    num_nonfinite: Array  # () i32 non-finite critic values (valid pool entries) replaced before clipping
    match_cost: Array  # () f32 summed eq.-8 cost over matched targets
    goal_distance: Array  # () f32 mean ‖goal − ĝ‖ over envs (noise included): the curriculum's distance


def pool_values(pool: TrajectoryPool, value_fn: ValueFn, cfg: HGGConfig) -> tuple[Array, Array]:
    """Clipped V(s0_j ‖ m(s_t^j)) for every pool entry and step.

    Returns:
        values (P, T+1) f32 in [−1/(1−γ), 0], and the number of non-finite raw values among valid
        entries (). NaN and −inf become the lower bound (pessimistic), +inf the upper one.
    """
    lo, hi = cfg.value_bounds

    def one(args):
        obs, achieved = args  # (obs_dim,), (T+1, 3)
        obs_t = jnp.broadcast_to(obs, (achieved.shape[0],) + obs.shape)
        v = value_fn(obs_t, achieved)
        # A critic head of shape (..., 1) is accepted too; anything else fails here, at trace time.
        return jnp.reshape(v, achieved.shape[:-1]).astype(jnp.float32)

    raw = jax.lax.map(one, (pool.init_obs, pool.achieved), batch_size=cfg.value_chunk)
    bad = ~jnp.isfinite(raw) & pool.valid[:, None]  # (P, T+1)
    values = jnp.nan_to_num(raw, nan=lo, posinf=hi, neginf=lo)
    return jnp.clip(values, lo, hi), jnp.sum(bad).astype(jnp.int32)


def _residual(goal: Array, achieved: Array, values: Array, lipschitz_scaled: float) -> Array:
    """‖ĝ − m(s_t)‖ − V/L' for one target goal (3,) against achieved (..., T+1, 3) -> (..., T+1)."""
    goal = jnp.reshape(goal, (1,) * (achieved.ndim - 1) + goal.shape)
    return jnp.linalg.norm(achieved - goal, axis=-1) - values / lipschitz_scaled


def cost_matrix(pool: TrajectoryPool, targets: Targets, values: Float[Array, "P T1"],
                cfg: HGGConfig) -> Float[Array, "K P"]:
    """The K×P cost w_ij of eq. 8; invalid pool slots get INVALID_COST.

    Args:
        pool: the trajectory pool.
        targets: K target tasks.
        values: (P, T+1) clipped critic values from :func:`pool_values`.
        cfg: HGG config (c, L', chunk size).
    """
    lip = cfg.lipschitz_scaled

    def row(args):
        init_goal, goal = args  # (3,), (3,)
        start = cfg.c * jnp.linalg.norm(pool.init_goal - init_goal[None, :], axis=-1)  # (P,)
        return start + jnp.min(_residual(goal, pool.achieved, values, lip), axis=-1)

    cost = jax.lax.map(row, (targets.init_goal.astype(jnp.float32), targets.goal.astype(jnp.float32)),
                       batch_size=cfg.target_chunk)
    return jnp.where(pool.valid[None, :], cost, INVALID_COST)


def select_goals(key: Array, pool: TrajectoryPool, targets: Targets, value_fn: ValueFn,
                 cfg: HGGConfig, num_envs: int) -> Selection:
    """HGG's intermediate goals for a cycle of `num_envs` (B) episodes (paper Algorithm 1).

    Targets are matched one-to-one to pool trajectories by min total eq.-8 cost; each matched
    target's goal is the argmin state of its trajectory (eq. 9). Env b runs target
    `target_index[b]` (contiguous blocks of about B/K envs): it should start from that target's
    initial state ŝ0 with `goals[b]`, which carries its own N(0, σ²) noise on x, y. While fewer
    than K trajectories are usable, the unmatched targets keep their own goal ĝ (noise added as
    well, as in the original) and are counted in `num_fallback`.

    Args:
        key: PRNG key for the goal noise.
        pool: trajectory pool (P slots).
        targets: K target tasks, K = cfg.num_targets_for(B) as a rule (any K <= B works).
        value_fn: value_fn(obs (..., obs_dim), goal (..., 3)) -> (...), the critic at the actor's
            action, normalisation included. Called inside this function, so it may close over
            traced parameters when select_goals runs inside a jitted cycle.
        cfg: HGG config (static).
        num_envs: B (static).

    Returns:
        A :class:`Selection`.
    """
    num_targets = targets.goal.shape[0]
    if not 1 <= num_targets <= num_envs:
        raise ValueError(f"need 1 <= K <= B, got K={num_targets} targets for B={num_envs} envs")
    if num_targets > pool.capacity and not cfg.fallback:
        raise ValueError(f"HGG needs K <= P without fallback, got K={num_targets} > P={pool.capacity}")

    values, num_nonfinite = pool_values(pool, value_fn, cfg)
    cost = cost_matrix(pool, targets, values, cfg)
    match = matching.assign(cost, pool.valid, method=cfg.matching)

    j = jnp.maximum(match.col, 0)  # (K,)
    res = jax.vmap(_residual, in_axes=(0, 0, 0, None))(
        targets.goal.astype(jnp.float32), pool.achieved[j], values[j], cfg.lipschitz_scaled)  # (K, T+1)
    t_star = jnp.argmin(res, axis=-1)
    pool_goal = pool.achieved[j, t_star]  # (K, 3)
    matched = match.matched
    target_goals = jnp.where(matched[:, None], pool_goal, targets.goal.astype(jnp.float32))

    target_index = (jnp.arange(num_envs) * num_targets) // num_envs
    noise = cfg.goal_noise * jax.random.normal(key, (num_envs, 2), jnp.float32)
    goals = target_goals[target_index]
    goals = goals.at[:, :2].add(noise)
    dist = jnp.linalg.norm(goals - targets.goal[target_index].astype(jnp.float32), axis=-1)

    return Selection(
        goals=goals,
        target_index=target_index.astype(jnp.int32),
        target_goals=target_goals,
        pool_index=jnp.where(matched, match.col, -1).astype(jnp.int32),
        time_index=jnp.where(matched, t_star, -1).astype(jnp.int32),
        matched=matched,
        num_fallback=(num_targets - match.num_matched).astype(jnp.int32),
        num_nonfinite=num_nonfinite,
        match_cost=match.total_cost,
        goal_distance=jnp.mean(dist),
    )


def selection_metrics(sel: Selection, pool: TrajectoryPool) -> dict[str, Array]:
    """Scalars to log each cycle (the curriculum's distance to the targets among them)."""
    return {
        "hgg/goal_distance": sel.goal_distance,
        "hgg/num_fallback": sel.num_fallback,
        "hgg/num_nonfinite_values": sel.num_nonfinite,
        "hgg/match_cost": sel.match_cost,
        "hgg/pool_count": pool.count,
        "hgg/mean_time_index": jnp.sum(jnp.maximum(sel.time_index, 0)) / jnp.maximum(jnp.sum(sel.matched), 1),
    }
