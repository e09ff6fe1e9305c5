"""Each compiled program is traced once: the training cycle (with HGG's goal selection inside), the
training's test evaluation, the evaluation's episode runner and the MPC solve, called again and
again with new data of the same shapes, never retrace (a retrace is a recompile: minutes per cycle
on the study's sizes). ``chex.assert_max_traces`` wraps the very functions the library jits."""

from __future__ import annotations

import chex
import jax
import jax.numpy as jnp
import pytest

from mpchgg_jax import get_task, mpc
from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.eval import policies as P
from mpchgg_jax.hgg import HGGConfig
from mpchgg_jax.hgg.hook import hgg_goal_hook
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.rl.train import make_train

TASK = "DynamicSquareObstacles"


def _once(jitted, **jit_kw):
    """``jitted``'s own function, jitted again under a trace counter that allows one trace."""
    chex.clear_trace_counter()
    return jax.jit(chex.assert_max_traces(jitted.__wrapped__, n=1), **jit_kw)


@pytest.mark.parametrize("algo", ["her", pytest.param("hgg", marks=pytest.mark.heavy)])
def test_training_cycle_and_test_evaluation_trace_once(algo):
    env = make_point_env(TASK)
    cfg = TrainConfig(num_envs=4, batch_size=32, utd=1.0, num_cycles=4, warmup_steps=0, eval_every=1,
                      eval_episodes=4, replay=ReplayConfig(size=2_000), ddpg=DDPGConfig(hidden=(8, 8)))
    hook = hgg_goal_hook(env, HGGConfig(pool_size=16, num_targets=16), cfg.num_envs, gamma=cfg.ddpg.gamma) \
        if algo == "hgg" else None
    trainer = make_train(env, cfg, goal_hook=hook)
    cycle = _once(trainer.cycle, donate_argnums=0)
    evaluate = _once(trainer.evaluate)
    state = trainer.init(jax.random.key(0))
    for _ in range(3):  # the carried state comes back in the structure, dtypes and shapes it went in
        state, metrics, _ = cycle(state, trainer.default_starts(state))
        evaluation = evaluate(state)
    chex.assert_tree_all_finite((metrics.critic_loss, evaluation.success))


@pytest.mark.heavy
def test_episode_runner_traces_once_over_keys_and_weights():
    env = P.make_eval_env(f"Point:{TASK}", "mpc_hgg", clock_s=0.2)
    cfg = DDPGConfig(hidden=(8, 8))
    planner = P.random_planner(jax.random.key(0), env.observation_size, config=cfg)
    runner = P.make_episode_runner(env, P.make_policy("mpc_hgg", env.spec, planner=planner), 3)
    run = _once(runner._fn)
    other = jax.tree.map(lambda x: x + 0.01, planner.params)  # another checkpoint of the same architecture
    for i, params in enumerate([planner.params, other, planner.params]):
        rec = run(jax.random.key(i), None, params)
    chex.assert_shape(rec.grip, (3, None, 3))


def test_mpc_solve_traces_once_over_problems():
    cfg = mpc.MPCConfig.from_task(get_task(TASK))
    h, o = cfg.horizon, 2
    chex.clear_trace_counter()

    def solve_one(x0, subgoal, centres, half):
        return mpc.solve(x0, subgoal, centres, half, cfg)

    solve = jax.jit(chex.assert_max_traces(solve_one, n=1))
    key = jax.random.key(0)
    for _ in range(3):
        k1, k2, k3, key = jax.random.split(key, 4)
        x0 = jnp.concatenate([jnp.array([1.3, 0.6, 0.43]) + 0.02 * jax.random.normal(k1, (3,)), jnp.zeros(3)])
        centres = jnp.array([1.3, 0.9, 0.43]) + 0.05 * jax.random.normal(k2, (h, o, 3))
        sol = solve(x0, jnp.array([1.3, 1.0, 0.43]) + 0.01 * jax.random.normal(k3, (3,)), centres,
                    jnp.full((o, 3), 0.05))
    chex.assert_shape(sol.inputs, (h, 3))
    chex.assert_tree_all_finite(sol.inputs)
