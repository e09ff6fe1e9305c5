"""The one batched rollout: :func:`run_steps` is the ``lax.scan`` over control steps that the
training cycle's exploring episodes, its test evaluation (:mod:`mpchgg_jax.rl.train`), the
evaluation protocol's episodes (:mod:`mpchgg_jax.eval.runner`) and :func:`rollout` all run; each
brings its own policy step and what it records of a step.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs.env import Env, State


def run_steps(env, states, policy_step: Callable, steps: int, record: Callable, *, carry: Any = None,
              key: jax.Array | None = None):
    """``steps`` control steps of B envs (``states`` batched, B leading), as one ``lax.scan``.

    Each step: ``actions, carry, extra = policy_step(k, states, carry)`` (``k`` the step's key, split
    from ``key``, or None without one), ``nxt = vmap(env.step)(states, actions)``, and
    ``record(states, nxt, actions, extra)`` is kept. Returns the final states, the final ``carry``
    and the records stacked with T leading.
    """
    step = jax.vmap(env.step)

    def body(c, k):
        s, pc = c
        actions, pc, extra = policy_step(k, s, pc)
        nxt = step(s, actions)
        return (nxt, pc), record(s, nxt, actions, extra)

    xs = None if key is None else jax.random.split(key, steps)
    (final, carry), records = jax.lax.scan(body, (states, carry), xs, length=steps)
    return final, carry, records


@struct.dataclass
class Trajectory:
    """Per-step records of B envs over T steps (index 0 is the state after the first action)."""

    grip: jax.Array  # (B, T+1, 3) m, index 0 = reset
    achieved_goal: jax.Array  # (B, T+1, 3) m
    desired_goal: jax.Array  # (B, 3) m
    obstacle_pos: jax.Array  # (B, T+1, O, 3) m
    action: jax.Array  # (B, T, 4)
    reward: jax.Array  # (B, T)
    collision: jax.Array  # (B, T) bool
    object_lost: jax.Array  # (B, T) bool
    is_success: jax.Array  # (B, T) bool
    qpos: jax.Array  # (B, T+1, nq) physics positions (for rendering)


def rollout(env: Env, policy: Callable[[jax.Array, jax.Array], jax.Array], key: jax.Array,
            num_envs: int, num_steps: int | None = None) -> tuple[State, Trajectory]:
    """Reset ``num_envs`` envs from ``key`` and run ``policy(obs, goal) -> action`` for T steps."""
    steps = env.spec.episode_steps if num_steps is None else int(num_steps)
    keys = jax.random.split(key, num_envs)
    state0 = jax.vmap(env.reset)(keys)

    def obst(s: State) -> jax.Array:
        return layout.obstacles(s.obs.observation, env.spec.num_obstacles)[0]

    def policy_step(_, state: State, carry):
        return jax.vmap(policy)(state.obs.observation, state.obs.desired_goal), carry, None

    def record(_, state: State, action, __):
        return (state.obs.observation[:, layout.GRIP_POS], state.obs.achieved_goal, obst(state), action, state.reward,
                state.info.collision, state.info.object_lost, state.info.is_success, qpos(state))

    qpos = jax.vmap(lambda s: env.physics.qpos(s.data))
    final, _, recs = run_steps(env, state0, policy_step, steps, record)
    grip, ag, op, action, reward, coll, lost, succ, qp = (jnp.swapaxes(r, 0, 1) for r in recs)
    cat = lambda first, rest: jnp.concatenate([first[:, None], rest], axis=1)
    traj = Trajectory(grip=cat(state0.obs.observation[:, layout.GRIP_POS], grip),
                      achieved_goal=cat(state0.obs.achieved_goal, ag),
                      desired_goal=state0.obs.desired_goal, obstacle_pos=cat(obst(state0), op), action=action,
                      reward=reward, collision=coll, object_lost=lost, is_success=succ,
                      qpos=cat(qpos(state0), qp))
    return final, traj


def episode_stats(traj: Trajectory) -> dict[str, float]:
    """Success at the last step, ever-success, collision events/steps, object lost."""
    coll = traj.collision
    onsets = coll & ~jnp.concatenate([jnp.zeros_like(coll[:, :1]), coll[:, :-1]], axis=1)
    return {
        "final_success": float(jnp.mean(traj.is_success[:, -1])),
        "any_success": float(jnp.mean(jnp.any(traj.is_success, axis=1))),
        "collision_free": float(jnp.mean(~jnp.any(coll, axis=1))),
        "collision_events": float(jnp.mean(jnp.sum(onsets, axis=1))),
        "collision_steps": float(jnp.mean(jnp.sum(coll, axis=1))),
        "object_lost": float(jnp.mean(jnp.any(traj.object_lost, axis=1))),
    }
