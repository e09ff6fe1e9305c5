"""Heavy tier: a vmapped training sweep against each setting trained alone, and MPC weight tuning
checked against an independent evaluation of the weights it picks (small sizes: a few compiles
of seconds each on the point env and one planar MPC)."""

import jax
import numpy as np
import pytest

from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.envs.tasks import get_task
from mpchgg_jax.mpc.config import MPCConfig
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.sweeps import learner as sw

pytestmark = pytest.mark.heavy

BASE = TrainConfig(num_envs=4, batch_size=32, utd=1.0, num_cycles=2, warmup_steps=0, eval_every=2,
                   eval_episodes=4, replay=ReplayConfig(size=500), ddpg=DDPGConfig(hidden=(8, 8)))


def test_two_settings_vmapped_equal_each_setting_trained_alone():
    """Two settings (γ 0.9 and 0.98, exploration noise 0.1 and 0.3) as one ``jit(vmap(run))`` give
    the curves of each setting's own ``jit(run)``.

    Float tolerance, not bit equality: the vmapped program is another XLA program (batched matmuls,
    other fusions), so its reductions may round differently; over two cycles the losses stay within
    rtol 1e-4. The settings differ by more than that, so a swapped or ignored setting fails."""
    env = make_point_env("Point", episode_steps=6)
    settings = sw.grid_settings(sw.parse_grid(["ddpg.gamma=0.9,0.98", "ddpg.noise_std=0.1"]))
    settings = [settings[0], {**settings[1], "ddpg.noise_std": 0.3}]
    (group,) = sw.plan(BASE, settings)
    assert len(group.settings) == 2
    keys, hyper = sw.seed_keys([3], 2), sw.stack_hyper(list(group.configs), 1)
    batched = jax.device_get(sw.make_group_run(env, group.cfg)(keys, hyper))
    lone = jax.jit(sw.make_run(env, group.cfg))
    alone = [jax.device_get(lone(keys[n], jax.tree.map(lambda x: x[n], hyper))) for n in range(2)]
    for n, one in enumerate(alone):
        assert bool(one.finite) and bool(batched.finite[n])
        for field in ("critic_loss", "actor_loss", "q_mean", "final_distance", "success"):
            np.testing.assert_allclose(getattr(one.train, field), getattr(batched.train, field)[n],
                                       rtol=1e-4, atol=1e-6, err_msg=f"setting {n}: train.{field}")
        for field in ("success", "final_distance", "episode_return"):
            np.testing.assert_allclose(getattr(one.eval, field), getattr(batched.eval, field)[n],
                                       rtol=1e-4, atol=1e-6, err_msg=f"setting {n}: eval.{field}")
    # The two settings train differently (same seed): each lane holds its own setting.
    a, b = alone[0].train.critic_loss[-1], alone[1].train.critic_loss[-1]
    assert abs(a - b) > 1e-3 * max(abs(a), abs(b)), (a, b)


def test_mpc_weight_tuning_reports_the_score_of_the_weights_it_picks():
    """Three Adam steps on the closed-loop objective of a planar task (3 scenarios, 10 steps of the
    MPC), then independent evaluations of the weights on the same scenarios.

    * The objective tuning reports for the weights it keeps equals ``jit(closed_loop_cost)`` of
      those weights: the same program, so equal up to where exp(log w) is taken (rel 1e-6).
    * A vmapped sweep over a toy grid, another program (rel 2e-3: the closed loop carries the
      rounding on, a feasibility test on max ξ can flip), gives the first iterate's objective for
      the defaults and orders the tracking weight as it must: w_pos = 1e-4 (the input penalty wins,
      the point stays near its start; its tracking term is about K·‖p0 − g‖²) is worst, the
      defaults (10) next, 100 best.
    * The kept weights are better than the defaults (the first iterate) and differ from them."""
    spec = get_task("DynamicSquareObstacles")
    cfg = MPCConfig.from_task(spec)
    steps, clearance = 10, cfg.cube_radius
    scen = sw.closed_loop_scenarios(jax.random.PRNGKey(1), spec, cfg, 3, steps)
    history, tuned, final, _ = sw.tune_mpc_weights(cfg, scen, steps, clearance, iterations=3, lr=0.3)
    assert len(history) == 3 and np.all(np.isfinite(history))
    assert final < history[0] and final == pytest.approx(min(history), rel=1e-6), (history, final)

    evaluate = jax.jit(sw.closed_loop_cost, static_argnums=(2, 3, 4))
    alone, _ = evaluate(tuned, scen, cfg, steps, clearance)
    assert float(alone) == pytest.approx(final, rel=1e-6)

    w = cfg.weights
    default = [float(w.pos), float(w.input), float(w.slack), float(w.terminal_vel)]
    picked = [float(tuned.pos), float(tuned.input), float(tuned.slack), float(tuned.terminal_vel)]
    assert not np.allclose(picked, default, rtol=1e-3), picked
    grid = np.asarray([default, [1e-4] + default[1:], [10 * default[0]] + default[1:]], np.float32)
    values, info = sw.sweep_mpc_weights(cfg, scen, steps, clearance, grid)
    values, info = np.asarray(values), jax.device_get(info)
    assert float(values[0]) == pytest.approx(history[0], rel=2e-3)
    assert values[1] > 1.1 * values[0] and values[0] > values[2], values

    mask = np.array([1.0, 1.0, 0.0])  # planar task: z is frozen
    p0, goal = np.asarray(scen.x0)[:, :3], np.asarray(scen.goal)
    left_at_start = steps * np.mean(np.sum(((p0 - goal) * mask) ** 2, axis=-1))
    assert float(info["tracking"][1]) == pytest.approx(left_at_start, rel=0.05)
    assert float(info["tracking"][0]) < 0.9 * left_at_start  # the defaults move towards the goal
