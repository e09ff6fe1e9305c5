"""Batched episodes of an evaluated method: :func:`make_episode_runner` builds one jitted, vmapped
``lax.scan`` over E episodes that records what the protocol scores and the figures draw
(:class:`EpisodeRecord`). The planner's weights are an argument of the compiled program, so
another checkpoint of the same architecture runs on it without a recompile. The names are also
reachable from :mod:`mpchgg_jax.eval.policies`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.mpc import prediction
from mpchgg_jax.rl.rollout import run_steps

if TYPE_CHECKING:  # annotations only: eval.policies re-exports this module's names
    from mpchgg_jax.eval.policies import Policy


@struct.dataclass
class EpisodeRecord:
    """E episodes of T control steps (index 0 of the paths is the reset state)."""

    collision: jax.Array  # (E, T) bool
    success: jax.Array  # (E, T) bool: goal reached after step t
    nonfinite: jax.Array  # (E, T) bool: the action had NaN/inf
    action: jax.Array  # (E, T, 4) f32: the env action played
    rl_action: jax.Array  # (E, T, 4) f32: the planner's action (zeros for mpc)
    feasible: jax.Array  # (E, T) bool
    fallback: jax.Array  # (E, T) bool
    decelerate: jax.Array  # (E, T) bool
    since_feasible: jax.Array  # (E, T) i32
    max_slack: jax.Array  # (E, T) f32
    subgoal: jax.Array  # (E, T, 3) f32, m
    plan: jax.Array  # (E, T, H, 3) f32, m
    predicted: jax.Array  # (E, T, H, O, 3) f32, m
    grip: jax.Array  # (E, T+1, 3) f32, m
    achieved: jax.Array  # (E, T+1, 3) f32, m
    obstacle_pos: jax.Array  # (E, T+1, O, 3) f32, m
    goal: jax.Array  # (E, 3) f32, m
    qpos: Any = None  # (E, T+1, nq) physics positions (for rendering), None for an env without physics
    nonfinite_physics: Any = None  # (E, T) bool: the physics broke down in step t (StepInfo.nonfinite_physics)
    escaping: Any = None  # (E, T) bool: the actor's stall escape chose step t's sub-goal


def _obstacle_pos(observation: jax.Array, num_obstacles: int) -> jax.Array:
    return prediction.obstacles_from_observation(observation, num_obstacles)[0]


def _typed_keys(keys: jax.Array, shape: tuple) -> jax.Array:
    """Typed PRNG keys (``jax.random.key``); legacy uint32 ``PRNGKey`` data of ``shape + (2,)`` is
    wrapped (env.reset takes both kinds, so the runner does too)."""
    if not jax.dtypes.issubdtype(keys.dtype, jax.dtypes.prng_key) and keys.shape == shape + (2,):
        return jax.random.wrap_key_data(keys)
    return keys


def make_episode_runner(env, policy: Policy, num_episodes: int, num_steps: int | None = None,
                        num_groups: int | None = None):
    """``run(key, options=None) -> EpisodeRecord``: E episodes reset from ``key``, one jitted vmapped scan.

    ``options`` goes to ``policy.init`` (the :class:`MPCMode` of a :func:`make_mpc_family` policy).
    The env must be on the policy's control rate and action mode (see :func:`make_eval_env`).

    With ``num_groups=G`` the runner is ``run(keys, options) -> EpisodeRecord`` with ``keys`` of shape
    (G,) and ``options`` stacked along a leading G axis (or None): G groups of E episodes — group g
    resets the episodes of ``run(keys[g], options[g])`` and plays them in its mode — run as **one**
    batch of G·E episodes; every record field gets a leading (G, E). On a GPU this costs about what
    one group costs (the evaluation batches its runs and MPC methods this way); on a CPU the same as
    G calls. The trajectories match the separate runs' up to float rounding, which depends on the
    batch size and which a closed loop can amplify: a seed reproduces a result at the same batching.

    Long because the episode scan, its grouped form and the two entry points are closures over the
    same env, policy and sizes, which the returned runner carries into one traced program.
    """
    from mpchgg_jax.runtime import warn_if_unconfigured
    warn_if_unconfigured()
    if getattr(env, "action_mode", policy.action_mode) != policy.action_mode:
        raise ValueError(f"method {policy.method!r} needs an env in {policy.action_mode!r} mode, "
                         f"got {env.action_mode!r}")
    if abs(env.spec.control_dt - policy.control_dt) > 1e-9:
        raise ValueError(f"method {policy.method!r} runs at {policy.control_dt} s per step, the env at "
                         f"{env.spec.control_dt} s (build it with make_eval_env)")
    if num_groups is not None and int(num_groups) < 1:
        raise ValueError(f"num_groups must be >= 1, got {num_groups!r}")
    if int(num_episodes) < 1:
        raise ValueError(f"num_episodes must be >= 1, got {num_episodes!r}")
    steps = env.spec.episode_steps if num_steps is None else int(num_steps)
    if steps < 1:
        raise ValueError(f"num_steps must be >= 1, got {num_steps!r}")
    E, O = int(num_episodes), env.spec.num_obstacles

    physics = getattr(env, "physics", None)
    qpos = (lambda s: None) if physics is None else jax.vmap(lambda s: physics.qpos(s.data))

    def rollout(episode_keys: jax.Array, options, params) -> EpisodeRecord:
        """M episodes, one per key; ``options`` has a leading M axis (or is None)."""
        states = jax.vmap(env.reset)(episode_keys)
        if options is None:
            carry = jax.vmap(lambda _: policy.init(None))(jnp.arange(episode_keys.shape[0]))
        else:
            carry = jax.vmap(policy.init)(options)

        def policy_step(_, s, pc):
            return jax.vmap(lambda c, e: policy.step(c, e, params))(pc, s)

        def record(_, s, action, info):
            bad = getattr(s.info, "nonfinite_physics", jnp.zeros_like(s.info.collision))
            return (s.info.collision, s.info.is_success, s.info.nonfinite_action, action, info,
                    s.obs.observation[:, layout.GRIP_POS], s.obs.achieved_goal,
                    jax.vmap(lambda o: _obstacle_pos(o, O))(s.obs.observation), qpos(s), bad)

        _, _, (coll, succ, nonfin, action, info, grip, ach, opos, qp, bad) = run_steps(
            env, states, policy_step, steps, record, carry=carry)
        tb = lambda x: jnp.swapaxes(x, 0, 1)
        cat = lambda first, rest: jnp.concatenate([first[:, None], tb(rest)], axis=1)
        o0 = states.obs.observation
        return EpisodeRecord(
            collision=tb(coll), success=tb(succ), nonfinite=tb(nonfin), action=tb(action),
            rl_action=tb(info.rl_action), feasible=tb(info.feasible), fallback=tb(info.fallback),
            decelerate=tb(info.decelerate),
            since_feasible=tb(info.since_feasible), max_slack=tb(info.max_slack), subgoal=tb(info.subgoal),
            plan=tb(info.plan), predicted=tb(info.predicted), grip=cat(o0[:, layout.GRIP_POS], grip),
            achieved=cat(states.obs.achieved_goal, ach),
            obstacle_pos=cat(jax.vmap(lambda o: _obstacle_pos(o, O))(o0), opos), goal=states.obs.desired_goal,
            qpos=None if qp is None else cat(qpos(states), qp), nonfinite_physics=tb(bad),
            escaping=tb(info.escaping))

    def grouped(keys: jax.Array, options, params) -> EpisodeRecord:
        """len(keys) groups of E episodes; ``options`` stacked along the same leading axis (or None)."""
        g = keys.shape[0]
        episode_keys = jax.vmap(lambda k: jax.random.split(k, E))(keys).reshape(g * E)
        per_episode = None if options is None else jax.tree.map(lambda x: jnp.repeat(x, E, axis=0), options)
        return jax.tree.map(lambda x: x.reshape((g, E) + x.shape[1:]), rollout(episode_keys, per_episode, params))

    if num_groups is None:
        def run(key: jax.Array, options=None, params=None) -> EpisodeRecord:
            key = _typed_keys(key, ())
            one = None if options is None else jax.tree.map(lambda x: jnp.asarray(x)[None], options)
            return jax.tree.map(lambda x: x[0], grouped(key[None], one, params))

        return EpisodeRunner(jax.jit(run), policy.params)

    G = int(num_groups)

    def run_groups(keys: jax.Array, options=None, params=None) -> EpisodeRecord:
        keys = _typed_keys(keys, (G,))
        if keys.shape != (G,):
            raise ValueError(f"run_groups needs {G} keys, got shape {keys.shape}")
        return grouped(keys, options, params)

    return EpisodeRunner(jax.jit(run_groups), policy.params)


class EpisodeRunner:
    """What :func:`make_episode_runner` returns: ``run(key_or_keys, options=None) -> EpisodeRecord``.

    The planner's weights (``policy.params``) go into the jitted program as an argument: the program
    does not depend on which checkpoint is evaluated. ``params=`` on a call evaluates other weights
    of the same architecture without recompiling. ``lower(...).compile()`` compiles ahead of time
    like ``jax.jit``'s, and the compiled callable takes the same arguments.
    """

    def __init__(self, fn, params):
        self._fn, self.params = fn, params

    def __call__(self, keys: jax.Array, options=None, params=None) -> EpisodeRecord:
        return self._fn(keys, options, self.params if params is None else params)

    def lower(self, keys: jax.Array, options=None, params=None) -> _LoweredRunner:
        return _LoweredRunner(self._fn.lower(keys, options, self.params if params is None else params), self.params)


class _LoweredRunner:
    def __init__(self, lowered, params):
        self._lowered, self._params = lowered, params

    def as_text(self) -> str:
        return self._lowered.as_text()

    def compile(self) -> Callable[..., EpisodeRecord]:
        compiled, default = self._lowered.compile(), self._params

        def run(keys, options=None, params=None):
            return compiled(keys, options, default if params is None else params)

        return run


