"""Non-finite actions and physics breakdowns: flagged per step, never scored as a clean episode."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpchgg_jax as M
from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.eval import policies as P
from mpchgg_jax.eval import scoring as E

TASK = "DynamicSquareObstacles"


# Point env ------------------------------------------------------------------------------------
@pytest.mark.parametrize("bad", [np.nan, np.inf])
def test_point_nonfinite_position_action_holds_the_point(bad):
    env = make_point_env("Point", action_mode="position")
    step = jax.jit(env.step)
    s = env.reset(jax.random.key(3))
    s = step(s, jnp.array([1.35, 0.80, s.position[2], 0.0]))  # a finite move first: not at the start
    before = np.asarray(s.position)
    for action in ([bad, 0.7, 0.4, 0.0], [bad] * 4):
        s2 = step(s, jnp.asarray(action, jnp.float32))
        assert bool(s2.info.nonfinite_action)
        np.testing.assert_array_equal(np.asarray(s2.position), before)
        np.testing.assert_array_equal(np.asarray(s2.velocity), 0.0)
    # A finite action after it moves again, and is not flagged.
    s3 = step(s, jnp.array([1.20, 0.70, s.position[2], 0.0]))
    assert not bool(s3.info.nonfinite_action) and np.abs(np.asarray(s3.position) - before).max() > 0.01


# Native physics: C MuJoCo's automatic reset ----------------------------------------------------
def _with_qvel(env, state, dof: int, value: float):
    """``state`` with qvel[dof] = value in the native backend's float64 physics state (MuJoCo's
    mjSTATE_FULLPHYSICS layout: time, qpos, qvel, ...)."""
    full = np.asarray(state.data.state).view(np.float64).copy()
    full[1 + env.mj_model.nq + dof] = value
    return state.replace(data=state.data.replace(state=jnp.asarray(full.view(np.uint32))))


@pytest.fixture(scope="module")
def native():
    env = M.make_env(TASK, physics="native", num_threads=1)
    return env, jax.jit(env.step)


@pytest.mark.parametrize("value", [np.nan, 1e9])  # NaN velocity; a finite one whose damping makes qacc huge
def test_native_breakdown_is_flagged(native, value):
    env, step = native
    a = jnp.array([1.0, 0.5, 0.0, -1.0])
    s = env.reset(jax.random.key(0))
    for _ in range(5):
        s = step(s, a)
        assert not bool(s.info.nonfinite_physics)
    grip = np.asarray(s.obs.observation[0:3])
    dof_finger = int(env.mj_model.joint("finger_l").dofadr[0])
    bad = step(_with_qvel(env, s, dof_finger, value), a)
    assert bool(bad.info.nonfinite_physics) and not bool(bad.info.is_success)
    # What the flag reports: C MuJoCo put the env back at its initial pose, mid-episode.
    assert np.abs(np.asarray(bad.obs.observation[0:3]) - np.asarray(env.spec.gripper_start)).max() < 0.01
    assert np.abs(grip - np.asarray(env.spec.gripper_start)).max() > 0.05
    # The flag is per step: the step after it (from the reset state) is clean again.
    assert not bool(step(bad, a).info.nonfinite_physics)


def test_native_bad_start_is_flagged_at_time_zero(native):
    """A bad state right after reset (time 0, where the reset's time would look right) is flagged."""
    env, step = native
    s = env.reset(jax.random.key(1))
    bad = step(_with_qvel(env, s, 0, np.nan), jnp.zeros(4))
    assert bool(bad.info.nonfinite_physics)


# Scoring -------------------------------------------------------------------------------------
def test_score_fails_broken_episodes():
    """Three episodes that reach the goal at step 2 without a collision; the second and third
    have a breakdown (before and after the goal): they are neither successes nor collision-free."""
    T = 6
    success = np.zeros((3, T), bool)
    success[:, 2:] = True
    collision = np.zeros((3, T), bool)
    broken = np.zeros((3, T), bool)
    broken[1, 1] = broken[2, 4] = True
    s = E.score(collision, success, (0, 1), 0.1, broken)
    np.testing.assert_array_equal(np.asarray(s["success@0"]), [True, False, False])
    np.testing.assert_array_equal(np.asarray(s["success@1"]), [True, False, False])
    out = E.summarise(s, (0, 1))
    assert out["success@0"] == pytest.approx(1 / 3)
    assert out["collision_free"] == pytest.approx(1 / 3)
    assert out["nonfinite_physics_episodes"] == 2
    assert out["time_to_goal"] == pytest.approx(0.3)  # the clean episode's (step 2 → 3 steps)


class _BreaksAt:
    """``env`` whose physics state gets a NaN velocity before step ``k`` in the episodes ``mask``
    selects (by the goal's x: a property of the reset, so the runner's batching does not matter)."""

    def __init__(self, env, k: int, x_below: float):
        self._env, self._k, self._x = env, k, x_below

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, state, action):
        hit = (state.step == self._k) & (state.obs.desired_goal[0] < self._x)
        bits = state.data.state
        lo, hi = 2 * (1 + self._env.mj_model.nq), 2 * (1 + self._env.mj_model.nq) + 1  # qvel[0]
        nan_hi = jnp.uint32(0x7FF80000)  # float64 NaN: high word 0x7FF80000, low word 0
        bits = bits.at[lo].set(jnp.where(hit, jnp.uint32(0), bits[lo]))
        bits = bits.at[hi].set(jnp.where(hit, nan_hi, bits[hi]))
        return self._env.step(state.replace(data=state.data.replace(state=bits)), action)


@pytest.mark.heavy
def test_evaluation_counts_breakdowns_as_failures():
    """Through the episode runner: episodes whose physics broke down are counted, and none of them
    is a success or collision-free, though the env puts them back at a clean start."""
    env = P.make_eval_env(TASK, "hgg", physics="native", clock_s=0.4)  # 10 steps at 25 Hz
    x_split = env.spec.goal_center[0]
    broken_env = _BreaksAt(env, 3, x_split)
    planner = P.random_planner(jax.random.key(0), env.observation_size)
    policy = P.make_policy("hgg", env.spec, planner=planner)
    E_ = 8
    rec = P.make_episode_runner(broken_env, policy, E_)(jax.random.key(5))
    goals_left = np.asarray(rec.goal[:, 0]) < x_split
    assert 0 < goals_left.sum() < E_
    np.testing.assert_array_equal(np.asarray(rec.nonfinite_physics).any(axis=1), goals_left)
    np.testing.assert_array_equal(np.asarray(rec.nonfinite_physics).sum(axis=1), goals_left.astype(int))
    out = E.summarise_record(rec, (0,), env.spec.control_dt, uses_mpc=False)
    assert out["nonfinite_physics"] == goals_left.sum()
    assert out["nonfinite_physics_episodes"] == goals_left.sum()
    clean = E.score(rec.collision, rec.success, (0,), env.spec.control_dt)
    free = np.asarray(clean["events"]) == 0
    assert out["collision_free"] == pytest.approx(np.mean(free & ~goals_left))
    assert out["success@0"] == pytest.approx(np.mean(np.asarray(clean["success@0"]) & ~goals_left))
    # Collision-free as the env recorded them, so the broken ones would have counted as clean.
    assert (free & goals_left).any()


# MJX ------------------------------------------------------------------------------------------
@pytest.mark.heavy
def test_mjx_nonfinite_state_is_flagged():
    env = M.make_env(TASK, physics="mjx")
    step = jax.jit(env.step)
    a = jnp.array([1.0, 0.5, 0.0, -1.0])
    s = step(env.reset(jax.random.key(0)), a)
    assert not bool(s.info.nonfinite_physics)
    s_nan = s.replace(data=s.data.replace(qvel=s.data.qvel.at[0].set(jnp.nan)))
    bad = step(s_nan, a)
    assert bool(bad.info.nonfinite_physics) and not bool(bad.info.is_success)
    assert not bool(bad.info.collision)  # what the flag catches: a NaN state has no contacts
    assert bool(step(bad, a).info.nonfinite_physics)  # MJX stays non-finite: every later step says so
