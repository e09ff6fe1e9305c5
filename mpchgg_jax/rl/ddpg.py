"""DDPG for goal-conditioned policies (paper §III; docs/design.md §3–4) as pure functions.

``make_ddpg(cfg, obs_size, goal_size, action_size)`` returns a :class:`DDPG` NamedTuple of pure
functions: ``init(key) -> DDPGState``, ``update(state, batch) -> (state, metrics)``,
``act(policy, obs, goal, key, explore)`` and ``update_normaliser(state, obs, goals)``.

Losses (one batch of N transitions, actions in units of the max action):
    y       = clip(r + γ · Q'(o', g, π'(o', g)),  η/(1−γ), 0)          (target networks ')
    L_Q     = mean (Q(o, g, a) − y)²
    L_π     = −mean Q(o, g, π(o, g)) + λ · mean π(o, g)²
Both gradients are taken at the same parameters (as the original), then targets move by
θ' ← ρ θ' + (1 − ρ) θ with ρ = polyak**(1/polyak_span) per update.

The settings that do not change shapes (γ, ρ, η, λ, exploration, learning rates) are *data*: a
:class:`DDPGHyper` in the state (learning rates in the ``optax.inject_hyperparams`` optimiser
states), so runs with different values vmap into one compiled function (mpchgg_jax.sweeps.learner).
``init(key)`` takes them from the config; ``init(key, hyper)`` from a (possibly traced) ``hyper``.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mpchgg_jax.rl import normaliser as norm
from mpchgg_jax.rl.config import DDPGConfig
from mpchgg_jax.rl.networks import Actor, Critic

Params = Any


@struct.dataclass
class Transition:
    """A batch of N replayed (possibly relabelled) transitions."""

    obs: jax.Array  # (N, obs) f32
    goal: jax.Array  # (N, 3) f32
    action: jax.Array  # (N, A) f32 in [-1, 1]
    reward: jax.Array  # (N,) f32 (docs/design.md §3)
    next_obs: jax.Array  # (N, obs) f32


@struct.dataclass
class Policy:
    """What acting needs: the actor and the input normalisers (the policy-only export)."""

    actor: Params
    obs_norm: norm.NormaliserState
    goal_norm: norm.NormaliserState


@struct.dataclass
class DDPGHyper:
    """The learner settings that are values, not shapes (one run's; vmapped in a sweep).

    Built on the host by :func:`hyper_from_config` (derived values in float64, then f32), so a run
    with the config's values is bit-identical to one with them as Python constants.
    """

    actor_lr: jax.Array  # () f32: Adam learning rate written into actor_opt at init
    critic_lr: jax.Array  # () f32: Adam learning rate written into critic_opt at init
    gamma: jax.Array  # () f32: discount γ
    rho: jax.Array  # () f32: target factor per update, polyak**(1/polyak_span)
    eta: jax.Array  # () f32: collision reward η (HER's relabelled reward)
    q_min: jax.Array  # () f32: η/(1−γ), the target's lower clip
    action_l2: jax.Array  # () f32: actor action penalty λ
    noise_std: jax.Array  # () f32: exploration Gaussian std (units of the max action)
    random_eps: jax.Array  # () f32: exploration probability of a uniform action


def hyper_from_config(cfg: DDPGConfig) -> DDPGHyper:
    """The :class:`DDPGHyper` of a (validated) config."""
    f = lambda v: jnp.asarray(v, jnp.float32)
    return DDPGHyper(actor_lr=f(cfg.actor_lr), critic_lr=f(cfg.critic_lr), gamma=f(cfg.gamma),
                     rho=f(cfg.polyak_per_update), eta=f(cfg.eta), q_min=f(cfg.q_min),
                     action_l2=f(cfg.action_l2), noise_std=f(cfg.noise_std), random_eps=f(cfg.random_eps))


@struct.dataclass
class DDPGState:
    actor: Params
    critic: Params
    actor_target: Params
    critic_target: Params
    actor_opt: optax.OptState
    critic_opt: optax.OptState
    obs_norm: norm.NormaliserState
    goal_norm: norm.NormaliserState
    updates: jax.Array  # () i32: gradient updates done
    hyper: DDPGHyper = None  # this run's value settings (see DDPGHyper)

    @property
    def policy(self) -> Policy:
        return Policy(actor=self.actor, obs_norm=self.obs_norm, goal_norm=self.goal_norm)


@struct.dataclass
class UpdateMetrics:
    critic_loss: jax.Array  # () f32
    actor_loss: jax.Array  # () f32
    q_mean: jax.Array  # () f32: mean Q(o, g, a) of the batch
    target_mean: jax.Array  # () f32: mean clipped target y


class DDPG(NamedTuple):
    init: Callable[..., DDPGState]
    update: Callable[[DDPGState, Transition], tuple[DDPGState, UpdateMetrics]]
    act: Callable[..., jax.Array]
    policy_action: Callable[[Policy, jax.Array, jax.Array], jax.Array]
    update_normaliser: Callable[[DDPGState, jax.Array, jax.Array], DDPGState]
    value: Callable[[DDPGState, jax.Array, jax.Array], jax.Array]


def make_ddpg(cfg: DDPGConfig, obs_size: int, goal_size: int, action_size: int) -> DDPG:
    """The learner of ``cfg`` for these observation, goal and action sizes: a :class:`DDPG` of pure
    functions (see the module docstring).

    Long because its six functions are closures over the same two networks, their optimisers and
    ``cfg``, which the :class:`DDPG` tuple hands out together; apart, each would take them all.
    """
    actor_net = Actor(hidden=tuple(cfg.hidden), action_size=action_size)
    critic_net = Critic(hidden=tuple(cfg.hidden))
    # Learning rates live in the optimiser states, so that they can differ between vmapped runs.
    actor_tx = optax.inject_hyperparams(optax.adam)(learning_rate=cfg.actor_lr)
    critic_tx = optax.inject_hyperparams(optax.adam)(learning_rate=cfg.critic_lr)

    def inputs(obs_norm, goal_norm, obs, goal):
        o = norm.normalise(obs_norm, jnp.clip(obs, -cfg.clip_obs, cfg.clip_obs), cfg.norm_clip, cfg.norm_eps)
        g = norm.normalise(goal_norm, jnp.clip(goal, -cfg.clip_obs, cfg.clip_obs), cfg.norm_clip, cfg.norm_eps)
        return jnp.concatenate([o, g], axis=-1)

    def with_lr(opt_state, lr):
        return opt_state._replace(hyperparams={**opt_state.hyperparams, "learning_rate": lr})

    def init(key: jax.Array, hyper: DDPGHyper | None = None) -> DDPGState:
        """Fresh networks and optimisers; ``hyper`` (default: the config's) may be traced."""
        hyper = hyper_from_config(cfg) if hyper is None else hyper
        key_actor, key_critic = jax.random.split(key)
        x = jnp.zeros((1, obs_size + goal_size), jnp.float32)
        a = jnp.zeros((1, action_size), jnp.float32)
        actor = actor_net.init(key_actor, x)
        critic = critic_net.init(key_critic, x, a)
        return DDPGState(actor=actor, critic=critic, actor_target=actor, critic_target=critic,
                         actor_opt=with_lr(actor_tx.init(actor), hyper.actor_lr),
                         critic_opt=with_lr(critic_tx.init(critic), hyper.critic_lr),
                         obs_norm=norm.init(obs_size), goal_norm=norm.init(goal_size),
                         updates=jnp.zeros((), jnp.int32), hyper=hyper)

    def policy_action(policy: Policy, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """Deterministic π(o, g): (..., obs), (..., 3) -> (..., A) in [-1, 1]."""
        return actor_net.apply(policy.actor, inputs(policy.obs_norm, policy.goal_norm, obs, goal))

    def act(policy: Policy, obs: jax.Array, goal: jax.Array, key: jax.Array,
            explore: bool | jax.Array = True, random_eps: float | jax.Array | None = None,
            noise_std: float | jax.Array | None = None) -> jax.Array:
        """Action (..., A): with ``explore``, ε-random else π + N(0, σ²), clipped to [-1, 1].

        ``random_eps`` overrides cfg.random_eps (1.0 for the warm-up's random actions);
        ``noise_std`` overrides cfg.noise_std (a run's DDPGHyper value).
        """
        eps = cfg.random_eps if random_eps is None else random_eps
        sigma = cfg.noise_std if noise_std is None else noise_std
        mean = policy_action(policy, obs, goal)
        key_noise, key_coin, key_uniform = jax.random.split(key, 3)
        noisy = jnp.clip(mean + sigma * jax.random.normal(key_noise, mean.shape), -1.0, 1.0)
        coin = jax.random.uniform(key_coin, mean.shape[:-1] + (1,)) < eps
        uniform = jax.random.uniform(key_uniform, mean.shape, minval=-1.0, maxval=1.0)
        explored = jnp.where(coin, uniform, noisy)
        return jnp.where(explore, explored, mean)

    def losses(actor, critic, state: DDPGState, batch: Transition):
        x = inputs(state.obs_norm, state.goal_norm, batch.obs, batch.goal)
        x2 = inputs(state.obs_norm, state.goal_norm, batch.next_obs, batch.goal)
        q2 = critic_net.apply(state.critic_target, x2, actor_net.apply(state.actor_target, x2))
        hp = state.hyper
        y = jax.lax.stop_gradient(jnp.clip(batch.reward + hp.gamma * q2, hp.q_min, 0.0))
        q = critic_net.apply(critic, x, batch.action)
        critic_loss = jnp.mean(jnp.square(q - y))
        pi = actor_net.apply(actor, x)
        actor_loss = -jnp.mean(critic_net.apply(jax.lax.stop_gradient(critic), x, pi)) \
            + hp.action_l2 * jnp.mean(jnp.square(pi))
        return critic_loss, actor_loss, q, y

    def update(state: DDPGState, batch: Transition) -> tuple[DDPGState, UpdateMetrics]:
        def critic_fn(critic):
            critic_loss, _, q, y = losses(state.actor, critic, state, batch)
            return critic_loss, (q, y)

        def actor_fn(actor):
            return losses(actor, state.critic, state, batch)[1]

        (critic_loss, (q, y)), critic_grads = jax.value_and_grad(critic_fn, has_aux=True)(state.critic)
        actor_loss, actor_grads = jax.value_and_grad(actor_fn)(state.actor)
        critic_step, critic_opt = critic_tx.update(critic_grads, state.critic_opt, state.critic)
        actor_step, actor_opt = actor_tx.update(actor_grads, state.actor_opt, state.actor)
        critic = optax.apply_updates(state.critic, critic_step)
        actor = optax.apply_updates(state.actor, actor_step)
        rho = state.hyper.rho
        blend = lambda target, online: rho * target + (1.0 - rho) * online
        new = state.replace(
            actor=actor, critic=critic, actor_opt=actor_opt, critic_opt=critic_opt,
            actor_target=jax.tree.map(blend, state.actor_target, actor),
            critic_target=jax.tree.map(blend, state.critic_target, critic),
            updates=state.updates + 1)
        return new, UpdateMetrics(critic_loss=critic_loss, actor_loss=actor_loss, q_mean=jnp.mean(q),
                                  target_mean=jnp.mean(y))

    def update_normaliser(state: DDPGState, obs: jax.Array, goals: jax.Array) -> DDPGState:
        """Merge observations (..., obs) and goals (..., 3) into the input statistics."""
        return state.replace(obs_norm=norm.update(state.obs_norm, jnp.clip(obs, -cfg.clip_obs, cfg.clip_obs)),
                             goal_norm=norm.update(state.goal_norm, jnp.clip(goals, -cfg.clip_obs, cfg.clip_obs)))

    def value(state: DDPGState, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """V(o, g) = Q(o, g, π(o, g)) (online networks, normalisation included): (...,obs),(...,3) -> (...).

        This is HGG's ``value_fn`` (mpchgg_jax.hgg): ``partial(ddpg.value, state)``.
        """
        x = inputs(state.obs_norm, state.goal_norm, obs, goal)
        return critic_net.apply(state.critic, x, actor_net.apply(state.actor, x))

    return DDPG(init=init, update=update, act=act, policy_action=policy_action,
                update_normaliser=update_normaliser, value=value)
