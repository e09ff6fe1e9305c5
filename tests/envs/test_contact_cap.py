"""MJX's contact cap changes the dynamics but never hides an obstacle collision."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpchgg_jax as M

# The cube on the table: its table contacts penetrate (about 0.1 mm) at every substep, so a cap of 4
# contacts per dimension can keep those and drop a shallower obstacle contact.
TASK = "DynamicSquareObstacles-pushed"


def _ram(spec, obs):
    """Full speed at the nearest obstacle's centre, 0.1 s ahead (into the obstacles at every angle)."""
    grip = obs[0:3]
    o = obs[25:].reshape(spec.num_obstacles, 9)
    future = o[:, 0:3] + 0.1 * o[:, 6:9]
    near = jnp.argmin(jnp.linalg.norm(future - grip, axis=1))
    a = jnp.clip((future[near] - grip) / spec.action_scale, -1.0, 1.0)
    return jnp.concatenate([a, -jnp.ones((1,), jnp.float32)])


@pytest.mark.heavy
def test_capped_flag_matches_uncapped_on_the_same_states():
    """Drive the capped env into the obstacles; from every state it visits, one step of the capped
    and of the uncapped env (the same physical state and action) must agree on the collision flag."""
    capped = M.make_env(TASK, physics="mjx", mjx_max_contacts=4)
    full = M.make_env(TASK, physics="mjx", mjx_max_contacts=-1)
    assert capped.spec.max_contacts == 4 and full.spec.max_contacts == -1

    def episode(key):
        s_c = capped.reset(key)
        template = full.reset(key).data

        def body(s, _):
            a = _ram(capped.spec, s.obs.observation)
            d = s.data
            same = template.replace(qpos=d.qpos, qvel=d.qvel, act=d.act, qacc_warmstart=d.qacc_warmstart,
                                    ctrl=d.ctrl, mocap_pos=d.mocap_pos, time=d.time)
            n_c = capped.step(s, a)
            n_u = full.step(s.replace(data=same), a)
            return n_c, (n_c.info.collision, n_u.info.collision)

        return jax.lax.scan(body, s_c, None, length=capped.spec.episode_steps)[1]

    flag_c, flag_u = map(np.asarray, jax.jit(jax.vmap(episode))(jax.random.split(jax.random.key(1), 4)))
    assert flag_u.sum() >= 20, "the rollout must collide"
    np.testing.assert_array_equal(flag_c, flag_u)

