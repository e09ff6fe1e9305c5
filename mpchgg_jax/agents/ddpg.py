"""DDPG for goal-conditioned policies (paper §III; SPEC §3–4) as pure functions.

``make_ddpg(cfg, obs_size, goal_size, action_size)`` returns a :class:`DDPG` NamedTuple of pure
functions: ``init(key) -> DDPGState``, ``update(state, batch) -> (state, metrics)``,
``act(policy, obs, goal, key, explore)`` and ``update_normaliser(state, obs, goals)``.

Losses (one batch of N transitions, actions in units of the max action):
    y       = clip(r + γ · Q'(o', g, π'(o', g)),  η/(1−γ), 0)          (target networks ')
    L_Q     = mean (Q(o, g, a) − y)²
    L_π     = −mean Q(o, g, π(o, g)) + λ · mean π(o, g)²
Both gradients are taken at the same parameters (as the original), then targets move by
θ' ← ρ θ' + (1 − ρ) θ with ρ = polyak**(1/polyak_span) per update.
"""

from __future__ import annotations

from typing import Any, Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from mpchgg_jax.agents import normaliser as norm
from mpchgg_jax.agents.networks import Actor, Critic
from mpchgg_jax.configs import DDPGConfig

Params = Any


@struct.dataclass
class Transition:
    """A batch of N replayed (possibly relabelled) transitions."""

    obs: jax.Array  # (N, obs) f32
    goal: jax.Array  # (N, 3) f32
    action: jax.Array  # (N, A) f32 in [-1, 1]
    reward: jax.Array  # (N,) f32 (SPEC §3)
    next_obs: jax.Array  # (N, obs) f32


@struct.dataclass
class Policy:
    """What acting needs: the actor and the input normalisers (the policy-only export)."""

    actor: Params
    obs_norm: norm.NormaliserState
    goal_norm: norm.NormaliserState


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
    init: Callable[[jax.Array], DDPGState]
    update: Callable[[DDPGState, Transition], tuple[DDPGState, UpdateMetrics]]
    act: Callable[..., jax.Array]
    policy_action: Callable[[Policy, jax.Array, jax.Array], jax.Array]
    update_normaliser: Callable[[DDPGState, jax.Array, jax.Array], DDPGState]
    value: Callable[[DDPGState, jax.Array, jax.Array], jax.Array]


def make_ddpg(cfg: DDPGConfig, obs_size: int, goal_size: int, action_size: int) -> DDPG:
    actor_net = Actor(hidden=tuple(cfg.hidden), action_size=action_size)
    critic_net = Critic(hidden=tuple(cfg.hidden))
    actor_tx = optax.adam(cfg.actor_lr)
    critic_tx = optax.adam(cfg.critic_lr)
    rho = cfg.polyak_per_update
    q_min = cfg.q_min

    def inputs(obs_norm, goal_norm, obs, goal):
        o = norm.normalise(obs_norm, jnp.clip(obs, -cfg.clip_obs, cfg.clip_obs), cfg.norm_clip, cfg.norm_eps)
        g = norm.normalise(goal_norm, jnp.clip(goal, -cfg.clip_obs, cfg.clip_obs), cfg.norm_clip, cfg.norm_eps)
        return jnp.concatenate([o, g], axis=-1)

    def init(key: jax.Array) -> DDPGState:
        key_actor, key_critic = jax.random.split(key)
        x = jnp.zeros((1, obs_size + goal_size), jnp.float32)
        a = jnp.zeros((1, action_size), jnp.float32)
        actor = actor_net.init(key_actor, x)
        critic = critic_net.init(key_critic, x, a)
        return DDPGState(actor=actor, critic=critic, actor_target=actor, critic_target=critic,
                         actor_opt=actor_tx.init(actor), critic_opt=critic_tx.init(critic),
                         obs_norm=norm.init(obs_size), goal_norm=norm.init(goal_size),
                         updates=jnp.zeros((), jnp.int32))

    def policy_action(policy: Policy, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """Deterministic π(o, g): (..., obs), (..., 3) -> (..., A) in [-1, 1]."""
        return actor_net.apply(policy.actor, inputs(policy.obs_norm, policy.goal_norm, obs, goal))

    def act(policy: Policy, obs: jax.Array, goal: jax.Array, key: jax.Array,
            explore: bool | jax.Array = True, random_eps: float | jax.Array | None = None) -> jax.Array:
        """Action (..., A): with ``explore``, ε-random else π + N(0, σ²), clipped to [-1, 1].

        ``random_eps`` overrides cfg.random_eps (1.0 for the warm-up's random actions).
        """
        eps = cfg.random_eps if random_eps is None else random_eps
        mean = policy_action(policy, obs, goal)
        key_noise, key_coin, key_uniform = jax.random.split(key, 3)
        noisy = jnp.clip(mean + cfg.noise_std * jax.random.normal(key_noise, mean.shape), -1.0, 1.0)
        coin = jax.random.uniform(key_coin, mean.shape[:-1] + (1,)) < eps
        uniform = jax.random.uniform(key_uniform, mean.shape, minval=-1.0, maxval=1.0)
        explored = jnp.where(coin, uniform, noisy)
        return jnp.where(explore, explored, mean)

    def losses(actor, critic, state: DDPGState, batch: Transition):
        x = inputs(state.obs_norm, state.goal_norm, batch.obs, batch.goal)
        x2 = inputs(state.obs_norm, state.goal_norm, batch.next_obs, batch.goal)
        q2 = critic_net.apply(state.critic_target, x2, actor_net.apply(state.actor_target, x2))
        y = jax.lax.stop_gradient(jnp.clip(batch.reward + cfg.gamma * q2, q_min, 0.0))
        q = critic_net.apply(critic, x, batch.action)
        critic_loss = jnp.mean(jnp.square(q - y))
        pi = actor_net.apply(actor, x)
        actor_loss = -jnp.mean(critic_net.apply(jax.lax.stop_gradient(critic), x, pi)) \
            + cfg.action_l2 * jnp.mean(jnp.square(pi))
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
        blend = lambda target, online: rho * target + (1.0 - rho) * online  # noqa: E731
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

        This is HGG's ``value_fn`` (mpchgg_jax.goals): ``partial(ddpg.value, state)``.
        """
        x = inputs(state.obs_norm, state.goal_norm, obs, goal)
        return critic_net.apply(state.critic, x, actor_net.apply(state.actor, x))

    return DDPG(init=init, update=update, act=act, policy_action=policy_action,
                update_normaliser=update_normaliser, value=value)
