"""Data parallelism on a CPU split into 2 devices (chex.set_n_cpu_devices, in a subprocess: the
split must precede JAX's first computation)."""

import json
import os
import sys
import textwrap

import pytest

pytestmark = pytest.mark.heavy  # training in child processes on forced CPU devices

SCRIPT = textwrap.dedent("""
    import json
    import chex
    chex.set_n_cpu_devices(2)
    import jax, jax.numpy as jnp, numpy as np
    from mpchgg_jax.runtime import sharding as shd
    from mpchgg_jax.rl.ddpg import Transition, make_ddpg
    from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
    from mpchgg_jax.envs.point import make_point_env
    from mpchgg_jax.rl.train import make_train

    out = {"devices": jax.device_count()}
    mesh = shd.data_mesh()
    # One DDPG update on a global batch of 64: split over 2 devices vs one device.
    ddpg = make_ddpg(DDPGConfig(hidden=(32, 32)), 31, 3, 4)

    @jax.jit  # one compile for the inputs (op by op, they cost several seconds of dispatch)
    def inputs():
        k_init, k_o, k_g, k_a, k_r, k_n = jax.random.split(jax.random.PRNGKey(0), 6)
        state = ddpg.init(k_init)
        state = ddpg.update_normaliser(state, jax.random.normal(k_o, (256, 31)), jax.random.normal(k_g, (256, 3)))
        n = 64
        batch = Transition(obs=jax.random.normal(k_o, (n, 31)), goal=jax.random.normal(k_g, (n, 3)),
                           action=jax.random.uniform(k_a, (n, 4), minval=-1, maxval=1),
                           reward=-(jax.random.uniform(k_r, (n,)) < 0.7).astype(jnp.float32),
                           next_obs=jax.random.normal(k_n, (n, 31)))
        return state, batch

    state, batch = inputs()
    dev0 = jax.devices()[0]
    one, m1 = jax.jit(ddpg.update)(jax.device_put(state, dev0), jax.device_put(batch, dev0))
    sharded_batch = shd.shard_batch(batch, mesh)
    out["batch_devices"] = len(sharded_batch.obs.sharding.device_set)
    two, m2 = shd.sharded_update(ddpg, mesh)(state, sharded_batch)
    diffs = jax.tree.map(lambda a, b: float(jnp.max(jnp.abs(a - b))), jax.device_get(one), jax.device_get(two))
    out["update_max_diff"] = max(jax.tree.leaves(diffs))
    out["loss_diff"] = abs(float(m1.critic_loss) - float(m2.critic_loss))
    out["param_devices"] = min(len(x.sharding.device_set) for x in jax.tree.leaves(two.critic))

    # A short sharded training run (the update above is the equivalence check; this one must run,
    # keep the buffer split and compile once).
    env = make_point_env("Point", episode_steps=10)
    cfg = TrainConfig(num_envs=8, batch_size=64, utd=2.0, num_cycles=2, warmup_steps=0, eval_every=2,
                      eval_episodes=8, replay=ReplayConfig(size=2000), ddpg=DDPGConfig(hidden=(16, 16)))
    rows = {}
    for name, m in (("sharded", mesh), ("single", None)):
        tr = make_train(env, cfg, mesh=m)
        st = tr.init(jax.random.PRNGKey(1))
        for _ in range(2):
            st, met, _ = tr.cycle(st, tr.default_starts(st))
        ev = tr.evaluate(st)
        rows[name] = {"critic_loss": float(met.critic_loss), "finite": bool(met.finite),
                      "success": float(ev.success), "final_distance": float(ev.final_distance),
                      "train_success": float(met.success), "updates": int(st.agent.updates),
                      "buffer_devices": len(st.buffer.obs.sharding.device_set),
                      "compiles": tr.cycle._cache_size()}
    out["train"] = rows
    print("RESULT" + json.dumps(out))
""")


def _command():
    env = dict(os.environ, JAX_PLATFORMS="cpu")
    return [sys.executable, "-c", SCRIPT], env


# conftest.py starts the child when the session begins, so that it runs beside the tests before these.
BACKGROUND = {"two_devices": _command}


@pytest.fixture(scope="module")
def two_devices(background):
    proc = background.result("two_devices", _command, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    line = [x for x in proc.stdout.splitlines() if x.startswith("RESULT")][-1]
    return json.loads(line[len("RESULT"):])


def test_one_update_on_two_devices_matches_one_device(two_devices):
    r = two_devices
    assert r["devices"] == 2 and r["batch_devices"] == 2 and r["param_devices"] == 2  # params replicated on both
    # Same global batch: only the summation order of the mean-reduced gradient differs.
    assert r["update_max_diff"] < 1e-5, r
    assert r["loss_diff"] < 1e-5, r


def test_short_sharded_training_run(two_devices):
    sharded, single = two_devices["train"]["sharded"], two_devices["train"]["single"]
    assert sharded["finite"] and sharded["buffer_devices"] == 2 and sharded["compiles"] == 1
    assert sharded["updates"] == single["updates"] == 2 * 2
    # The same run on one device: the same episodes and losses (up to the gradient's summation order).
    assert sharded["train_success"] == single["train_success"] and sharded["success"] == single["success"]
    assert sharded["critic_loss"] == pytest.approx(single["critic_loss"], rel=1e-4, abs=1e-6)
    assert sharded["final_distance"] == pytest.approx(single["final_distance"], rel=1e-4, abs=1e-6)
