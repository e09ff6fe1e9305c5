"""The on-device episode ring buffer."""

import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax.rl.replay import Episodes, add_episodes, init_buffer

T = 3


def _episodes(b, value):
    return Episodes(obs=jnp.full((b, T + 1, 2), value, jnp.float32), achieved=jnp.full((b, T + 1, 3), value),
                    goal=jnp.full((b, 3), value), action=jnp.full((b, T, 4), value),
                    collision=jnp.full((b, T), value % 2 == 1))


def test_shapes_and_terminal_slot():
    buf = init_buffer(6, T, 2, 3, 4)
    assert buf.obs.shape == (6, T + 1, 2) and buf.achieved.shape == (6, T + 1, 3)
    assert buf.action.shape == (6, T, 4) and buf.collision.shape == (6, T) and buf.goal.shape == (6, 3)
    assert buf.capacity == 6 and buf.episode_steps == T


def test_ring_overwrites_oldest_and_counts_size():
    buf = init_buffer(6, T, 2, 3, 4)
    for v in range(1, 5):
        buf = add_episodes(buf, _episodes(2, v))
    # Writes of 2: v=1 -> [0,1], v=2 -> [2,3], v=3 -> [4,5], v=4 -> [0,1] again.
    np.testing.assert_array_equal(buf.goal[:, 0], [4, 4, 2, 2, 3, 3])
    np.testing.assert_array_equal(buf.collision[:, 0], [False, False, False, False, True, True])
    assert int(buf.size) == 6 and int(buf.ptr) == 2


def test_capacity_must_be_a_multiple_of_the_batch():
    with pytest.raises(ValueError, match="multiple"):
        add_episodes(init_buffer(5, T, 2, 3, 4), _episodes(2, 1))


def test_trajectory_energy_by_hand():
    from mpchgg_jax.rl.replay import trajectory_energy
    dt = 0.04
    ach = jnp.asarray([[0.0, 0.0, 0.0], [0.0, 0.0, 0.01], [0.0, 0.0, 0.01]])
    # Step 1: lifted 1 cm (g·0.01) at 0.25 m/s (½·0.25²); step 2: at rest (energy falls: clipped to 0).
    expect = 9.81 * 0.01 + 0.5 * 0.25 ** 2
    assert float(trajectory_energy(ach, dt, 0.5)) == pytest.approx(expect, rel=1e-5)
    assert float(trajectory_energy(ach, dt, 0.1)) == pytest.approx(0.1, rel=1e-6)
    assert float(trajectory_energy(jnp.zeros((4, 3)), dt, 0.5)) == 0.0
    assert trajectory_energy(jnp.zeros((2, 5, 4, 3)), dt, 0.5).shape == (2, 5)
