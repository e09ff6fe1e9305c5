"""HGG as a training-cycle goal hook (paper Algorithm 1): select goals, run, grow the pool.

Each cycle: K target tasks (ŝ0, ĝ) are fresh env resets from the cycle's start keys; the eq.-8
matching against the pool picks, for each, a pool trajectory and its argmin state as the
intermediate goal (plus noise); the B envs start from their target's own initial state (its reset
key) with that goal; after the episode the cycle's trajectories enter the pool (those that moved
the object). Everything is traced into the compiled cycle and the pool is checkpointed with it.
"""

from __future__ import annotations

import dataclasses

import jax

from mpchgg_jax.hgg.pool import init_pool, insert
from mpchgg_jax.hgg.selection import HGGConfig, Targets, select_goals, selection_metrics


def hgg_goal_hook(env, cfg: HGGConfig, num_envs: int, gamma: float | None = None):
    """A :class:`mpchgg_jax.rl.train.GoalHook` running HGG for ``num_envs`` envs of ``env``; ``gamma``
    (the learner's discount) fills in ``cfg.gamma`` where that was left None."""
    from mpchgg_jax.rl.train import EpisodeStarts, GoalHook

    cfg = cfg.resolve(env.spec, gamma)
    k = cfg.num_targets_for(num_envs)
    reset = jax.vmap(env.reset)

    def init(key):
        del key
        return init_pool(cfg.pool_size, env.observation_size, env.spec.episode_steps)

    def select(key, pool, value_fn, starts):
        keys = starts.keys[:k]
        s0 = reset(keys)
        targets = Targets(init_obs=s0.obs.observation, init_goal=s0.obs.achieved_goal, goal=s0.obs.desired_goal)
        sel = select_goals(key, pool, targets, value_fn, cfg, num_envs)
        # Logged by the cycle as goal_<name>: goal_distance, goal_num_fallback, goal_pool_count, ...
        info = {name.split("/", 1)[-1].removeprefix("goal_"): value
                for name, value in selection_metrics(sel, pool).items()}
        return pool, EpisodeStarts(keys=keys[sel.target_index], goals=sel.goals), info

    def observe(pool, episodes):
        return insert(pool, episodes.obs[:, 0], episodes.achieved[:, 0], episodes.achieved,
                      min_displacement=cfg.min_displacement)[0]

    # The settings as resolved (max_dist, gamma filled in): a checkpoint's fingerprint holds them.
    return GoalHook(init=init, select=select, observe=observe, settings=dataclasses.asdict(cfg))
