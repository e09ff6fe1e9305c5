"""MPC actor (Algorithm 2), obstacle prediction, and the MPC-only controller in the env."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpchgg_jax
from mpchgg_jax import get_task
from mpchgg_jax.envs.obstacles import obstacle_trajectory, sample_obstacle_params
from mpchgg_jax.mpc import ActorConfig, MPCConfig, init_state, mpc_only_step, prediction, step, step_to_subgoal

SPEC = get_task("DynamicSquareObstacles")
MPC = MPCConfig.from_task(SPEC)
ACTOR = ActorConfig(mpc=MPC)


def _obs(grip, vel, centers, halves, vels):
    obs = np.zeros(SPEC.observation_size, np.float32)
    obs[0:3], obs[20:23] = grip, vel
    for i, (c, h, v) in enumerate(zip(centers, halves, vels)):
        obs[25 + 9 * i: 34 + 9 * i] = np.concatenate([c, h, v])
    return jnp.asarray(obs)


@functools.cache
def _jitted_step():
    return jax.jit(lambda s, o, g, c, h: step_to_subgoal(s, o, g, jnp.float32(0.3), c, h, ACTOR))


def test_subgoal_rule():
    from mpchgg_jax.mpc.actor import subgoal_from_action

    grip = jnp.array([1.3, 1.0, 0.427])
    far = jnp.array([1.3, 0.5, 0.425])
    a = jnp.array([1.0, -0.5, 0.0, 0.0])
    np.testing.assert_allclose(subgoal_from_action(grip, far, a, ACTOR), grip + 0.05 * a[:3])
    near = grip + jnp.array([0.05, -0.05, 0.0])  # 0.071 < N·Ts·v_max = 0.08
    np.testing.assert_allclose(subgoal_from_action(grip, near, a, ACTOR), near)


def test_prediction_true_motion_and_constant_velocity():
    params = sample_obstacle_params(jax.random.key(0), SPEC)
    t = jnp.float32(1.234)
    got = prediction.true_motion(params, t, MPC)
    want, _ = obstacle_trajectory(params, t + MPC.dt * jnp.arange(1, 9, dtype=jnp.float32))
    np.testing.assert_allclose(got, want)
    obs = _obs([1.3, 1.0, 0.427], [0, 0, 0], [[1.2, 0.6, 0.435], [1.4, 0.8, 0.435]],
               [[0.03] * 3] * 2, [[0.5, 0, 0], [-0.7, 0, 0]])
    centers, half = prediction.constant_velocity(obs, MPC)
    assert centers.shape == (8, 2, 3)
    np.testing.assert_allclose(centers[-1, :, 0], [1.2 + 0.08 * 0.5, 1.4 - 0.08 * 0.7], atol=1e-6)
    np.testing.assert_allclose(half, 0.03)


def test_feasible_then_fallback_then_decelerate():
    f = _jitted_step()
    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    grip, vel = np.array([1.3, 0.9, 0.427]), np.array([0.0, -0.3, 0.0])
    obs = _obs(grip, vel, far[0], half, np.zeros((2, 3)))
    goal = jnp.array([1.3, 0.85, 0.427])
    state = init_state(ACTOR)
    action, state, info = f(state, obs, goal, far, half)
    assert bool(info.feasible) and not bool(info.fallback)
    plan_p, plan_v = state.positions, state.velocities
    np.testing.assert_allclose(action[:3], np.clip(plan_p[0] + ACTOR.lead * plan_v[0], MPC.workspace_low, MPC.workspace_high), atol=1e-6)
    assert float(action[3]) == pytest.approx(0.3)  # finger command passed through
    # An obstacle right on the gripper: every solve is infeasible; play the stored plan, then stop.
    on_top = jnp.broadcast_to(jnp.array([[1.3, 0.9, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    for k in range(1, MPC.horizon + 2):
        action, state, info = f(state, obs, goal, on_top, half)
        assert not bool(info.feasible)
        if k < MPC.horizon:
            assert bool(info.fallback)
            want = plan_p[k] + ACTOR.lead * plan_v[k]
            np.testing.assert_allclose(action[:3], np.clip(want, MPC.workspace_low, MPC.workspace_high), atol=1e-6)
        else:
            assert bool(info.decelerate)
            np.testing.assert_allclose(action[:2], grip[:2], atol=1e-6)
    # Feasible again: the counter resets.
    action, state, info = f(state, obs, goal, far, half)
    assert bool(info.feasible) and int(state.since_feasible) == 0


def test_first_step_infeasible_decelerates_and_vmaps():
    half = jnp.full((2, 3), 0.03)
    on_top = jnp.broadcast_to(jnp.array([[1.3, 0.9, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    obs = _obs([1.3, 0.9, 0.427], [0, 0, 0], on_top[0], half, np.zeros((2, 3)))
    rl = jnp.array([0.5, 0.5, 0.0, 1.0])
    goal = jnp.array([1.3, 0.5, 0.425])
    B = 3
    batched = jax.jit(jax.vmap(lambda s, o: step(s, o, goal, rl, on_top, half, ACTOR)))
    states = jax.vmap(lambda _: init_state(ACTOR))(jnp.arange(B))
    action, states, info = batched(states, jnp.stack([obs] * B))
    assert action.shape == (B, 4)
    assert bool(jnp.all(info.decelerate))
    np.testing.assert_allclose(action[:, :2], np.tile([1.3, 0.9], (B, 1)), atol=1e-6)
    np.testing.assert_allclose(action[:, 3], 1.0)


# Closed loop in the env (MPC-only controller, sub-goal = final goal) -----------------------
def _closed_loop(batch: int, steps: int, seed: int, predictor: str = "true"):
    env = mpchgg_jax.make_env("DynamicSquareObstacles", substeps=5, episode_steps=240, action_mode="position")
    mpc = MPCConfig.from_task(env.spec)
    cfg = ActorConfig(mpc=mpc, control_dt=env.spec.control_dt)

    def policy(ast, st):
        if predictor == "true":
            centers, half = prediction.true_motion(st.obstacles, st.time, mpc), st.obstacles.half_size
        else:
            centers, half = prediction.constant_velocity(st.obs.observation, mpc)
        return mpc_only_step(ast, st.obs.observation, st.obs.desired_goal, centers, half, cfg)

    @jax.jit
    def rollout(keys):
        st = jax.vmap(env.reset)(keys)
        ast = jax.vmap(lambda _: init_state(cfg))(keys)

        def body(carry, _):
            st, ast, hit, won = carry
            action, ast, info = jax.vmap(policy)(ast, st)
            st = jax.vmap(env.step)(st, action)
            return (st, ast, hit | st.info.collision, won | st.info.is_success), (action, info.feasible)

        init = (st, ast, jnp.zeros(batch, bool), jnp.zeros(batch, bool))
        (st, ast, hit, won), (actions, feas) = jax.lax.scan(body, init, None, length=steps)
        return hit, won, st.info.is_success, actions, feas

    return rollout(jax.random.split(jax.random.key(seed), batch))


def test_mpc_only_closed_loop_short():
    hit, won, final, actions, feas = _closed_loop(batch=2, steps=40, seed=0)
    assert actions.shape == (40, 2, 4)
    assert bool(jnp.all(jnp.isfinite(actions)))
    assert float(jnp.mean(feas)) > 0.5


@pytest.mark.slow
@pytest.mark.parametrize("predictor", ["true", "constant_velocity"])
def test_mpc_only_closed_loop_square(predictor):
    hit, won, final, actions, feas = _closed_loop(batch=16, steps=240, seed=1, predictor=predictor)
    free = 1.0 - float(jnp.mean(hit))
    print(f"MPC-only DynamicSquareObstacles ({predictor}): collision-free {free:.3f}, "
          f"success at end {float(jnp.mean(final)):.3f}, ever {float(jnp.mean(won)):.3f}, "
          f"feasible solves {float(jnp.mean(feas)):.3f}")
    assert free >= 0.5
