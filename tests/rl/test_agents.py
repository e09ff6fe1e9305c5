"""DDPG pieces: configs, normaliser, networks, exploration, the update's targets and Polyak step."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax.rl import normaliser as norm
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.rl.ddpg import Transition, make_ddpg

OBS, GOAL, ACT = 7, 3, 4
CFG = DDPGConfig(hidden=(32, 32))
DDPG = make_ddpg(CFG, OBS, GOAL, ACT)
UPDATE = jax.jit(DDPG.update)
INIT = jax.jit(DDPG.init)
ACT_FN = jax.jit(DDPG.act, static_argnums=(4,))


# Configs ---------------------------------------------------------------------------------------

@pytest.mark.parametrize("gamma", [0.0, 1.0, 1.5, -0.1])
def test_gamma_outside_unit_interval_rejected_with_value(gamma):
    with pytest.raises(ValueError, match=f"gamma.*{gamma!r}"):
        DDPGConfig(gamma=gamma)


@pytest.mark.parametrize("eta", [-0.5, 0.0, 2.0])
def test_eta_above_minus_one_rejected_with_value(eta):
    with pytest.raises(ValueError, match=f"eta.*{eta!r}"):
        DDPGConfig(eta=eta)


def test_batch_larger_than_buffer_rejected_with_value():
    with pytest.raises(ValueError, match="batch_size 5000"):
        TrainConfig(batch_size=5000, num_envs=2, replay=ReplayConfig(size=1000, min_cycles=1))


@pytest.mark.parametrize("make, words", [
    (lambda: TrainConfig(num_envs=2.5), "num_envs must be an integer, got 2.5"),
    (lambda: TrainConfig(num_cycles=True), "num_cycles must be an integer, got True"),
    (lambda: ReplayConfig(size=1e5), "size must be an integer"),
    (lambda: DDPGConfig(hidden=(64, 8.5)), "hidden widths must be integers"),
    (lambda: DDPGConfig(polyak_span=2.0), "polyak_span must be an integer"),
])
def test_counts_must_be_integers(make, words):
    with pytest.raises(ValueError, match=words):
        make()


def test_numpy_integer_counts_are_stored_as_int():
    cfg = TrainConfig(num_envs=np.int64(4), batch_size=np.int32(64), ddpg=DDPGConfig(hidden=(np.int64(8),)))
    assert (cfg.num_envs, cfg.batch_size, cfg.ddpg.hidden) == (4, 64, (8,)) and type(cfg.num_envs) is int


def test_configs_are_frozen_and_keyword_only():
    with pytest.raises(dataclasses.FrozenInstanceError):
        CFG.gamma = 0.5  # type: ignore[misc]
    with pytest.raises(TypeError):
        DDPGConfig((256,))  # type: ignore[misc]


def test_polyak_per_update_composes_to_the_original():
    cfg = DDPGConfig()
    assert cfg.polyak_per_update ** cfg.polyak_span == pytest.approx(0.95)
    assert cfg.q_min == pytest.approx(-4.0 / 0.02)


def test_replay_capacity_scales_with_envs():
    r = ReplayConfig(size=500_000, min_cycles=20)
    assert r.capacity_episodes(1, 50) == 10_000
    assert r.capacity_episodes(4096, 50) == 20 * 4096
    assert r.capacity_episodes(3, 50) % 3 == 0


# Normaliser ------------------------------------------------------------------------------------

def test_normaliser_equals_numpy_mean_std():
    rng = np.random.default_rng(0)
    chunks = [rng.normal(3.0, 2.0, size=(n, 5)).astype(np.float32) for n in (1, 17, 256, 3)]
    state = norm.init(5)
    for c in chunks:
        state = norm.update(state, jnp.asarray(c))
    data = np.concatenate(chunks).astype(np.float64)
    np.testing.assert_allclose(state.mean, data.mean(0), rtol=1e-5)
    np.testing.assert_allclose(norm.std(state, 1e-6), data.std(0), rtol=1e-5)
    x = rng.normal(size=(4, 5)).astype(np.float32)
    expect = np.clip((x - data.mean(0)) / data.std(0), -5, 5)
    np.testing.assert_allclose(norm.normalise(state, x, 5.0, 1e-6), expect, rtol=1e-4, atol=1e-5)


def test_normaliser_clips_and_floors_std():
    state = norm.update(norm.init(2), jnp.zeros((10, 2)))
    np.testing.assert_allclose(norm.std(state, 0.01), [0.01, 0.01], rtol=1e-6)
    np.testing.assert_array_equal(norm.normalise(state, jnp.asarray([1.0, -1.0]), 5.0, 0.01), [5.0, -5.0])


def test_normaliser_float32_accurate_at_1e8_samples():
    # 1e8 samples with a large offset: naive float32 sums would have lost the variance entirely.
    mean, sd, chunk, n_chunks = 1000.0, 0.5, 100_000, 1000

    def body(state, key):
        x = mean + sd * jax.random.normal(key, (chunk, 1))
        naive = (jnp.sum(x), jnp.sum(x * x))
        return norm.update(state, x), naive

    state, (s1, s2) = jax.jit(lambda k: jax.lax.scan(body, norm.init(1), jax.random.split(k, n_chunks)))(
        jax.random.PRNGKey(0))
    assert float(state.count) == pytest.approx(1e8, rel=1e-6)
    # Statistical error of the sample mean is sd/1e4 = 5e-5; of the std about 3.5e-5.
    assert float(state.mean[0]) == pytest.approx(mean, abs=3e-4)
    assert float(norm.std(state, 1e-6)[0]) == pytest.approx(sd, rel=1e-3)
    naive_var = float(jnp.sum(s2)) / 1e8 - (float(jnp.sum(s1)) / 1e8) ** 2
    print('naive float32 variance', naive_var, 'true', sd ** 2)


# Networks, acting --------------------------------------------------------------------------------

def _batch(key, n=64, reward=None):
    k = jax.random.split(key, 5)
    return Transition(obs=jax.random.normal(k[0], (n, OBS)), goal=jax.random.normal(k[1], (n, GOAL)),
                      action=jax.random.uniform(k[2], (n, ACT), minval=-1, maxval=1),
                      reward=-jnp.ones(n) if reward is None else reward, next_obs=jax.random.normal(k[3], (n, OBS)))


def test_same_key_same_init_different_keys_differ():
    a, b, c = (INIT(jax.random.PRNGKey(s)) for s in (0, 0, 1))
    jax.tree.map(np.testing.assert_array_equal, a, b)
    assert not np.array_equal(a.actor["params"]["MLP_0"]["Dense_0"]["kernel"],
                              c.actor["params"]["MLP_0"]["Dense_0"]["kernel"])


def test_actor_bounded_and_exploration_clipped():
    state = INIT(jax.random.PRNGKey(0))
    obs = 100.0 * jax.random.normal(jax.random.PRNGKey(1), (512, OBS))
    goal = jnp.zeros((512, GOAL))
    det = ACT_FN(state.policy, obs, goal, jax.random.PRNGKey(2), False)
    np.testing.assert_array_equal(det, DDPG.policy_action(state.policy, obs, goal))
    noisy = ACT_FN(state.policy, obs, goal, jax.random.PRNGKey(2), True)
    assert noisy.shape == (512, ACT) and float(jnp.max(jnp.abs(noisy))) <= 1.0
    assert not np.allclose(noisy, det)
    uniform = ACT_FN(state.policy, obs, goal, jax.random.PRNGKey(3), True, 1.0)
    # All-random actions: mean ~0 and spread ~ U(-1,1)'s std 0.577 whatever the actor says.
    assert abs(float(jnp.mean(uniform))) < 0.05 and float(jnp.std(uniform)) == pytest.approx(0.577, abs=0.03)


def test_target_q_clipped_to_eta_over_one_minus_gamma_and_zero():
    state = INIT(jax.random.PRNGKey(0))
    n = 64
    _, m_hi = UPDATE(state, _batch(jax.random.PRNGKey(1), n, reward=jnp.full(n, 100.0)))
    _, m_lo = UPDATE(state, _batch(jax.random.PRNGKey(1), n, reward=jnp.full(n, -1e6)))
    assert float(m_hi.target_mean) == 0.0
    assert float(m_lo.target_mean) == pytest.approx(CFG.q_min)


def test_update_moves_targets_by_polyak_per_update():
    # Targets that differ from the online networks in every weight (another init, shifted by 0.5),
    # so a no-op update cannot pass:
    # target' = ρ·target + (1 − ρ)·online_after_update for the actor and the critic alike.
    state = INIT(jax.random.PRNGKey(0))
    other = INIT(jax.random.PRNGKey(7))
    shift = lambda tree: jax.tree.map(lambda x: x + 0.5, tree)
    state = state.replace(actor_target=shift(other.actor), critic_target=shift(other.critic))
    new, metrics = UPDATE(state, _batch(jax.random.PRNGKey(1)))
    rho = CFG.polyak ** (1.0 / CFG.polyak_span)
    leaves = jax.tree.leaves
    for name in ("actor", "critic"):
        target, online = leaves(getattr(state, f"{name}_target")), leaves(getattr(new, name))
        got = leaves(getattr(new, f"{name}_target"))
        assert len(got) == len(target) == len(online) > 0
        for t, o, g, o0 in zip(target, online, got, leaves(getattr(state, name))):
            t, o, g = (np.asarray(x, np.float64) for x in (t, o, g))
            assert not np.allclose(o, o0)  # the online network moved
            # the step (1 − ρ)·(online − target) is about 1e-3 here, far above the tolerance
            assert np.abs((1 - rho) * (o - t)).mean() > 10 * (1e-6 + 1e-5 * np.abs(g).max())
            np.testing.assert_allclose(g, rho * t + (1 - rho) * o, rtol=1e-5, atol=1e-6)
    assert int(new.updates) == 1 and np.isfinite(float(metrics.critic_loss))


@pytest.mark.heavy
def test_critic_learns_a_constant_return():
    # With r = −1 everywhere the fixed point is −1/(1−γ)·(1−γ^∞) ≈ −50: the critic must move towards it.
    state = INIT(jax.random.PRNGKey(0))
    batch = _batch(jax.random.PRNGKey(1), 256)
    step = jax.jit(lambda s: jax.lax.scan(lambda s, _: UPDATE(s, batch), s, None, length=300))
    state, m = step(state)
    print("q_mean", m.q_mean[0], m.q_mean[-1])
    assert float(m.q_mean[-1]) < float(m.q_mean[0]) - 1.0
    assert float(m.q_mean[-1]) >= CFG.q_min
