"""The planners shipped in the package (mpchgg_jax.planners), half-precision policy exports, and
``mpchgg demo`` (heavy tier)."""

from __future__ import annotations

import hashlib
import json
import os
import re
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax import planners
from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.eval import policies as P
from mpchgg_jax.rl import checkpoint as ckpt
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.rl.train import make_train

ROOT = Path(__file__).resolve().parents[2]
PROVENANCE_KEYS = ("task", "command", "seed", "env_steps", "cycle", "train_wall_s", "machine", "date", "commit",
                   "test_success", "dtype", "mpc_hgg")


@pytest.mark.parametrize("task", planners.SHIPPED)
def test_shipped_planner_loads_for_its_task(task):
    directory = planners.shipped(task)
    info = json.loads((directory / "policy.json").read_text())
    assert info["weights_sha256"] == hashlib.sha256((directory / "policy.msgpack").read_bytes()).hexdigest()
    loaded = ckpt.load_policy(directory)  # checks the hash, the shapes and finiteness itself
    env = P.make_eval_env(task, "mpc_hgg")
    assert loaded.info["observation_size"] == env.observation_size
    assert loaded.info["meta"]["task"] == task
    planner, _ = P.load_planner(directory, task, env.observation_size)
    act = planner(jnp.zeros(env.observation_size), jnp.asarray([1.3, 0.75, 0.43]))
    assert act.shape == (4,) and act.dtype == jnp.float32 and bool(jnp.all(jnp.isfinite(act)))
    assert all(x.dtype == np.float32 for x in jax.tree.leaves(loaded.policy))  # acts in float32 whatever the storage


@pytest.mark.parametrize("task", planners.SHIPPED)
def test_shipped_planner_records_its_provenance(task):
    record = planners.provenance(task)
    assert set(PROVENANCE_KEYS) <= set(record), set(PROVENANCE_KEYS) - set(record)
    assert record["task"] == task
    assert record["dtype"] == json.loads((planners.shipped(task) / "policy.json").read_text())["dtype"]
    assert record["test_success"] >= 0.9 and record["mpc_hgg"]["success@0"] >= 0.9


def test_shipped_names_the_tasks_it_has():
    with pytest.raises(ValueError, match="no shipped planner for task 'Push'.*DynamicSquareObstacles"):
        planners.shipped("Push")
    assert planners.SHIPPED == tuple(t for t in ("DynamicSquareObstacles", "DynamicMixedObstacles",
                                                 "DynamicRectObstacles", "DynamicLiftedObstacles")
                                     if t in planners.SHIPPED)  # the paper's order


def test_pyproject_ships_the_planner_files():
    """The wheel carries every file of every shipped planner (tests/test_installed.py installs one)."""
    import tomllib
    data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-data"]
    patterns = data["mpchgg_jax.planners"]
    for task in planners.SHIPPED:
        for f in planners.shipped(task).iterdir():
            rel = f.relative_to(planners.ROOT)
            assert any(rel.match(p) for p in patterns), rel


# Half-precision exports -------------------------------------------------------------------------

@pytest.fixture(scope="module")
def float32_export(tmp_path_factory):
    """An export of a freshly initialised learner on the point env, its normalisers made non-trivial."""
    env = make_point_env("Point")
    cfg = TrainConfig(ddpg=DDPGConfig(hidden=(64, 64)), replay=ReplayConfig(size=1000), num_envs=2,
                      batch_size=16, num_cycles=1, warmup_steps=0, eval_every=1, eval_episodes=2, checkpoint_every=0)
    trainer = make_train(env, cfg)
    policy = trainer.init(jax.random.PRNGKey(0)).agent.policy
    k1, k2 = jax.random.split(jax.random.PRNGKey(1))
    stats = lambda n, k: n.replace(count=jnp.float32(1e6), mean=jax.random.normal(k, n.mean.shape),
                                   m2=jnp.full(n.m2.shape, 2e6, jnp.float32))
    policy = policy.replace(obs_norm=stats(policy.obs_norm, k1), goal_norm=stats(policy.goal_norm, k2))
    out = tmp_path_factory.mktemp("export") / "f32"
    ckpt.export_policy(out, policy, trainer, {"task": "Point"})
    return out, env


def test_float16_export_loads_and_acts_like_the_float32_one(float32_export, tmp_path):
    src, env = float32_export
    half = ckpt.convert_policy(src, tmp_path / "f16", "float16")
    full, small = ckpt.load_policy(src), ckpt.load_policy(half)
    assert small.info["dtype"] == "float16" and full.info["dtype"] == "float32"
    assert small.info["meta"] == full.info["meta"] and small.info["ddpg"] == full.info["ddpg"]
    assert (half / "policy.msgpack").stat().st_size < 0.6 * (src / "policy.msgpack").stat().st_size
    assert all(x.dtype == np.float32 for x in jax.tree.leaves(small.policy))
    # The normalisers are stored as they were (a count of 1e6 has no float16).
    np.testing.assert_array_equal(small.policy.obs_norm.count, full.policy.obs_norm.count)
    np.testing.assert_array_equal(small.policy.obs_norm.mean, full.policy.obs_norm.mean)
    k1, k2 = jax.random.split(jax.random.PRNGKey(2))
    obs = jax.random.normal(k1, (256, env.observation_size)) * 1e3
    goal = jax.random.normal(k2, (256, 3)) * 1e3
    a32, a16 = np.asarray(full.action(obs, goal)), np.asarray(small.action(obs, goal))
    assert np.abs(a32).max() > 0.1  # a non-trivial policy
    np.testing.assert_allclose(a16, a32, atol=5e-3)
    # Back to float32: the float16 values, exactly.
    back = ckpt.load_policy(ckpt.convert_policy(half, tmp_path / "back", "float32"))
    for a, b in zip(jax.tree.leaves(back.policy), jax.tree.leaves(small.policy)):
        np.testing.assert_array_equal(a, b)


def test_float16_export_is_checked_like_any_other(float32_export, tmp_path):
    src, _ = float32_export
    half = ckpt.convert_policy(src, tmp_path / "f16", "float16")
    info = json.loads((half / "policy.json").read_text())
    assert info["weights_sha256"] == hashlib.sha256((half / "policy.msgpack").read_bytes()).hexdigest()
    (half / "policy.json").write_text(json.dumps({**info, "dtype": "float32"}))  # the weights are float16
    with pytest.raises(ckpt.CheckpointError, match="other shapes or dtypes.*float32"):
        ckpt.load_policy(half)
    (half / "policy.json").write_text(json.dumps({**info, "dtype": "bfloat16"}))
    with pytest.raises(ckpt.CheckpointError, match="dtype 'bfloat16'"):
        ckpt.load_policy(half)
    with pytest.raises(ckpt.CheckpointError, match="dtype must be one of"):
        ckpt.convert_policy(src, tmp_path / "bad", "int8")
    ckpt.convert_policy(src, tmp_path / "f16b", "float16")
    blob = bytearray((tmp_path / "f16b" / "policy.msgpack").read_bytes())
    blob[-3] ^= 0xFF
    (tmp_path / "f16b" / "policy.msgpack").write_bytes(bytes(blob))
    with pytest.raises(ckpt.CheckpointError, match="not the one policy.json describes"):
        ckpt.load_policy(tmp_path / "f16b")


# mpchgg demo --------------------------------------------------------------------------------------

DEMO_TASK = "DynamicSquareObstacles"
DEMO_EPISODES = 16
DEMO_BOUND = 0.7
"""MPC-HGG success at N=0 that the shipped planner clearly passes on the demo's 16 episodes and a
random planner clearly fails (measured: docs/benchmarks.md §11)."""


def _success(text: str) -> float:
    row = next(line for line in text.splitlines() if line.startswith(f"| {DEMO_TASK} | MPC-HGG"))
    return float(re.split(r"\s*\|\s*", row)[5].split()[0])  # 'success N=0' as 'mean ± std'


@pytest.mark.heavy
def test_demo_prints_the_row_and_the_method_works():
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    done = subprocess.run([sys.executable, "-m", "mpchgg_jax", "demo", "--task", DEMO_TASK, "--episodes",
                           str(DEMO_EPISODES)], capture_output=True, text=True, timeout=600, env=env)
    assert done.returncode == 0, done.stdout[-3000:] + done.stderr[-3000:]
    assert "paper N=0/1/2" in done.stdout and "1.00 / 1.00 / 1.00" in done.stdout  # next to the paper's
    assert _success(done.stdout) >= DEMO_BOUND, done.stdout


def _with_weights(src: Path, dst: Path, policy) -> Path:
    """A copy of the export ``src`` holding ``policy``'s weights (float32) instead of its own."""
    import flax.serialization
    dst.mkdir(parents=True)
    blob = flax.serialization.to_bytes(jax.device_get(policy))
    info = json.loads((src / "policy.json").read_text())
    info.update(dtype="float32", weights_sha256=hashlib.sha256(blob).hexdigest())
    (dst / "policy.msgpack").write_bytes(blob)
    (dst / "policy.json").write_text(json.dumps(info))
    return dst


@pytest.mark.heavy
def test_a_random_planner_fails_the_demo_bound(tmp_path):
    """The bound means something: MPC-HGG with an untrained planner of the shipped architecture, on
    the demo's episodes, stays clearly below it."""
    import dataclasses

    from mpchgg_jax.demo import DemoConfig, eval_config
    from mpchgg_jax.eval import report as R
    from mpchgg_jax.eval.protocol import evaluate
    src = planners.shipped(DEMO_TASK)
    loaded = ckpt.load_policy(src)
    rand = P.random_planner(jax.random.PRNGKey(0), loaded.info["observation_size"], config=loaded.config)
    out = _with_weights(src, tmp_path / "random", rand.params.replace(obs_norm=loaded.policy.obs_norm,
                                                                      goal_norm=loaded.policy.goal_norm))
    cfg = dataclasses.replace(eval_config(DemoConfig(task=DEMO_TASK, episodes=DEMO_EPISODES)), checkpoint=str(out))
    results, _ = evaluate(cfg)
    (entry,) = results["entries"]
    assert entry["mean"]["success@0"] < DEMO_BOUND - 0.2, R.markdown_table(results)
