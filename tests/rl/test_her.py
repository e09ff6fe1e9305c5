"""HER 'future' relabelling: docs/design.md §3 rewards (collision kept), future indices, a reference loop."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax.rl import her
from mpchgg_jax.rl.replay import Episodes, add_episodes, init_buffer

T, OBS, ETA, THR = 5, 4, -4.0, 0.05
SAMPLE = jax.jit(her.sample, static_argnums=(2,), static_argnames=("her_ratio", "eta", "threshold", "prioritise"))


def _buffer(achieved, goal, collision, obs=None):
    """A buffer holding hand-built episodes: achieved (E, T+1, 3), goal (E, 3), collision (E, T)."""
    achieved = jnp.asarray(achieved, jnp.float32)
    e = achieved.shape[0]
    if obs is None:  # obs encode (episode, step) so every sampled row can be traced back
        obs = jnp.stack(jnp.meshgrid(jnp.arange(e), jnp.arange(T + 1), indexing="ij"), -1).astype(jnp.float32)
        obs = jnp.concatenate([obs, jnp.zeros((e, T + 1, OBS - 2))], -1)
    eps = Episodes(obs=obs, achieved=achieved, goal=jnp.asarray(goal, jnp.float32),
                   action=jnp.zeros((e, T, 4)), collision=jnp.asarray(collision, bool))
    return add_episodes(init_buffer(e, T, OBS, 3, 4), eps)


def _reward_by_definition(achieved_next, goal, collided):
    if collided:
        return ETA
    return 0.0 if np.linalg.norm(np.asarray(achieved_next) - np.asarray(goal)) < THR else -1.0


def test_rewards_equal_the_definition_reached_collision_both():
    # Episode 0: the object sits on the goal the whole time; steps 1 and 3 collide.
    # Episode 1: the object never reaches the goal; step 2 collides.
    goal = np.array([[1.0, 1.0, 0.4], [0.0, 0.0, 0.4]])
    ach = np.zeros((2, T + 1, 3))
    ach[0] = goal[0]
    ach[1] = np.array([1.0, 0.0, 0.4]) + np.linspace(0, 0.1, T + 1)[:, None] * np.array([0, 1, 0])
    coll = np.zeros((2, T), bool)
    coll[0, [1, 3]] = True
    coll[1, 2] = True
    buf = _buffer(ach, goal, coll)
    batch = SAMPLE(jax.random.PRNGKey(0), buf, 2000, her_ratio=0.0, eta=ETA, threshold=THR)
    e = np.asarray(batch.obs[:, 0]).astype(int)
    t = np.asarray(batch.obs[:, 1]).astype(int)
    expect = np.array([_reward_by_definition(ach[i, j + 1], goal[i], coll[i, j]) for i, j in zip(e, t)])
    np.testing.assert_array_equal(batch.reward, expect)
    kinds = {(ei, bool(coll[ei, ti])) for ei, ti in zip(e, t)}
    assert kinds == {(0, False), (0, True), (1, False), (1, True)}  # reached, reached+collided, neither, collided
    assert set(np.unique(expect)) == {0.0, -1.0, ETA}


def test_relabelled_collision_keeps_eta():
    ach = np.zeros((1, T + 1, 3))
    coll = np.ones((1, T), bool)
    buf = _buffer(ach, np.array([[5.0, 5.0, 5.0]]), coll)
    batch = SAMPLE(jax.random.PRNGKey(1), buf, 500, her_ratio=1.0, eta=ETA, threshold=THR)
    # Every relabelled goal is reached (the object never moved) yet every step collided: η, not 0.
    np.testing.assert_array_equal(batch.reward, np.full(500, ETA))


def test_future_goals_come_from_later_steps_of_the_same_episode():
    e_count = 6
    # Achieved goal encodes (episode, step) exactly: x = episode, y = step.
    ach = np.stack(np.meshgrid(np.arange(e_count), np.arange(T + 1), indexing="ij"), -1).astype(np.float32)
    ach = np.concatenate([ach, np.zeros((e_count, T + 1, 1))], -1)
    goal = np.full((e_count, 3), -100.0)
    buf = _buffer(ach, goal, np.zeros((e_count, T), bool))
    batch = SAMPLE(jax.random.PRNGKey(2), buf, 4000, her_ratio=1.0, eta=ETA, threshold=THR)
    e = np.asarray(batch.obs[:, 0]).astype(int)
    t = np.asarray(batch.obs[:, 1]).astype(int)
    g = np.asarray(batch.goal)
    np.testing.assert_array_equal(g[:, 0], e)  # same episode
    assert np.all(g[:, 1] >= t + 1) and np.all(g[:, 1] <= T)  # strictly later, up to the terminal slot
    assert set(np.unique(g[:, 1] - t)) == set(range(1, T + 1))  # every offset occurs
    np.testing.assert_array_equal(batch.next_obs[:, 1], t + 1)


def test_her_ratio_is_respected():
    buf = _buffer(np.zeros((3, T + 1, 3)), np.full((3, 3), 9.0), np.zeros((3, T), bool))
    batch = SAMPLE(jax.random.PRNGKey(3), buf, 10_000, her_ratio=0.8, eta=ETA, threshold=THR)
    frac = float(jnp.mean(jnp.all(batch.goal == 0.0, axis=-1)))
    assert frac == pytest.approx(0.8, abs=0.02)


def _reference(key, buf, n, ratio):
    """A plain-Python reading of HER 'future' on the same random draws."""
    d = jax.device_get(her.draw(key, buf.size, T, n, ratio))
    obs, ach, goal, act, coll = (np.asarray(x) for x in (buf.obs, buf.achieved, buf.goal, buf.action, buf.collision))
    rows = {"obs": [], "goal": [], "action": [], "reward": [], "next_obs": []}
    for i in range(n):
        e, t = int(d.episode[i]), int(d.t[i])
        g = goal[e]
        if bool(d.relabel[i]):
            tf = min(t + 1 + int(np.floor(float(d.future_u[i]) * (T - t))), T)
            g = ach[e, tf]
        rows["obs"].append(obs[e, t])
        rows["goal"].append(g)
        rows["action"].append(act[e, t])
        rows["reward"].append(_reward_by_definition(ach[e, t + 1], g, coll[e, t]))
        rows["next_obs"].append(obs[e, t + 1])
    return {k: np.asarray(v) for k, v in rows.items()}


def test_jitted_sampler_equals_python_reference_on_the_same_key():
    key = jax.random.PRNGKey(4)
    k_ach, k_goal, k_coll, k_obs, k_sample = jax.random.split(key, 5)
    e_count = 8
    ach = 0.06 * jnp.cumsum(jax.random.normal(k_ach, (e_count, T + 1, 3)), axis=1)
    goal = 0.1 * jax.random.normal(k_goal, (e_count, 3))
    coll = jax.random.bernoulli(k_coll, 0.3, (e_count, T))
    obs = jax.random.normal(k_obs, (e_count, T + 1, OBS))
    buf = _buffer(ach, goal, coll, obs)
    batch = SAMPLE(k_sample, buf, 300, her_ratio=0.8, eta=ETA, threshold=THR)
    ref = _reference(k_sample, buf, 300, 0.8)
    for name in ("obs", "goal", "action", "reward", "next_obs"):
        np.testing.assert_array_equal(np.asarray(getattr(batch, name)), ref[name], err_msg=name)


def test_energy_prioritisation_draws_episodes_by_energy():
    buf = _buffer(np.zeros((4, T + 1, 3)), np.zeros((4, 3)), np.zeros((4, T), bool))
    buf = buf.replace(energy=jnp.asarray([0.0, 1.0, 3.0, 0.0]))
    d = her.draw(jax.random.PRNGKey(5), buf.size, T, 20_000, 0.8, buf.energy)
    freq = np.bincount(np.asarray(d.episode), minlength=4) / 20_000
    np.testing.assert_allclose(freq, [0.0, 0.25, 0.75, 0.0], atol=0.015)
    # Only stored episodes are drawn, and all-zero energies mean uniform over them.
    half = buf.replace(size=jnp.asarray(2, jnp.int32), energy=jnp.zeros(4))
    d = her.draw(jax.random.PRNGKey(6), half.size, T, 4000, 0.8, half.energy)
    assert set(np.unique(np.asarray(d.episode))) == {0, 1}
    batch = SAMPLE(jax.random.PRNGKey(7), buf, 64, her_ratio=0.8, eta=ETA, threshold=THR, prioritise=True)
    assert set(np.unique(np.asarray(batch.obs[:, 0]).astype(int))) <= {1, 2}
