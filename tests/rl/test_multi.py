"""Several seeds in one compiled program (mpchgg_jax.rl.multi, ``mpchgg train --seeds``): each
seed's run matches the same seed trained alone, its folder is a one-seed run's, the runs resume
together as if never stopped, and what cannot run together is refused before anything changes."""

from __future__ import annotations

import dataclasses
import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from mpchgg_jax import load_policy
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.runs import RunConfig, RunError, run_settings, seed_runs, train_run, train_seeds

# The point env with Square's obstacles and HGG: the vmapped cycle holds the goal hook too.
ARGS = RunConfig(task="Point:DynamicSquareObstacles", algo="hgg", progress=False, seeds=(0, 1),
                 train=TrainConfig(num_envs=4, batch_size=32, utd=2.0, num_cycles=4, warmup_steps=100,
                                   eval_every=2, eval_episodes=4, checkpoint_every=2,
                                   replay=ReplayConfig(size=2000, min_cycles=1), ddpg=DDPGConfig(hidden=(16,))))
LEARNED = ("critic_loss", "actor_loss", "q_mean", "train_final_distance", "goal_distance")


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    """Seeds 0 and 1 for 4 cycles in one program; the same stopped after 2 and resumed to 4; seed 1
    alone for 4 cycles."""
    root = tmp_path_factory.mktemp("multi")
    whole = dataclasses.replace(ARGS, out=root / "whole")
    dirs, rows, _ = train_seeds(whole)
    split = dataclasses.replace(ARGS, out=root / "split")
    train_seeds(dataclasses.replace(split, train=dataclasses.replace(ARGS.train, num_cycles=2)))
    split_dirs, _, _ = train_seeds(dataclasses.replace(split, resume=True))
    alone, alone_rows, _ = train_run(dataclasses.replace(ARGS, seeds=(), seed=1, out=root / "alone"))
    return {"dirs": dirs, "rows": rows, "split": split_dirs, "alone": alone, "alone_rows": alone_rows, "root": root}


def test_each_seed_matches_its_run_alone(runs):
    together, alone = runs["rows"][1], runs["alone_rows"]
    assert [r["cycle"] for r in together] == [1, 2, 3, 4]
    for a, b in zip(together, alone, strict=True):
        assert a["env_steps"] == b["env_steps"] and a["updates"] == b["updates"]
        for k in LEARNED + ("eval_final_distance",):
            if k in b:
                assert a[k] == pytest.approx(b[k], rel=1e-4, abs=1e-6), (a["cycle"], k)
    # ...and the two seeds are two runs, not one run twice
    assert not np.allclose([r["critic_loss"] for r in runs["rows"][0]], [r["critic_loss"] for r in together])
    p_multi = load_policy(runs["dirs"][1] / "final_policy")
    p_alone = load_policy(runs["alone"] / "final_policy")
    obs = np.full((int(p_alone.info["observation_size"]),), 0.1, np.float32)
    goal = np.asarray([1.3, 0.7, 0.42], np.float32)
    np.testing.assert_allclose(np.asarray(p_multi.action(obs, goal)), np.asarray(p_alone.action(obs, goal)),
                               atol=1e-4)


def test_seed_folders_are_one_seed_runs(runs):
    for seed, d in zip((0, 1), runs["dirs"], strict=True):
        assert d.name == f"Point-DynamicSquareObstacles-s{seed}"
        for name in ("args.json", "config.json", "metrics.csv", "checkpoints", "best_policy", "final_policy"):
            assert (d / name).exists(), name
        saved = json.loads((d / "args.json").read_text())
        assert saved["seed"] == seed and saved["seeds"] == [] and saved["run_name"] == d.name
        assert json.loads((d / "best_policy" / "policy.json").read_text())["meta"]["seed"] == seed


def test_resumed_together_as_if_never_stopped(runs):
    for d_whole, d_split in zip(runs["dirs"], runs["split"], strict=True):
        a, b = _rows(d_whole), _rows(d_split)
        assert [r["cycle"] for r in b] == [1, 2, 3, 4]
        for x, y in zip(a, b, strict=True):
            for k in LEARNED + ("eval_success",):
                if k in x:
                    assert x[k] == y[k], (x["cycle"], k)
        assert json.loads((d_split / "config.json").read_text())["resumes"][0]["first_cycle"] == 3


def test_runs_at_different_cycles_are_refused_untouched(runs):
    root = runs["root"] / "uneven"
    shutil.copytree(runs["root"] / "split", root)
    one = seed_runs(dataclasses.replace(ARGS, out=root))[1]
    shutil.rmtree(root / one.run_name / "checkpoints" / "4")  # seed 1 now ends at cycle 2
    before = (root / one.run_name / "config.json").read_text()
    with pytest.raises(RunError, match="different cycles"):
        train_seeds(dataclasses.replace(ARGS, out=root, resume=True,
                                        train=dataclasses.replace(ARGS.train, num_cycles=6)))
    assert (root / one.run_name / "config.json").read_text() == before


@pytest.mark.parametrize("change, message", [
    (dict(seeds=(3, 3)), "twice"),
    (dict(task="DynamicSquareObstacles", physics="native"), "native"),
    (dict(distributed=True), "--distributed"),
])
def test_what_cannot_run_together_is_refused(tmp_path, change, message):
    with pytest.raises(RunError, match=message):
        train_seeds(dataclasses.replace(ARGS, out=tmp_path, **change))
    assert not any(tmp_path.iterdir())


def test_seed_runs_names_and_physics():
    runs = seed_runs(dataclasses.replace(ARGS, task="DynamicMixedObstacles", physics="auto", run_name="mix",
                                         seeds=(2, 5)))
    assert [(r.seed, r.run_name, r.physics, r.seeds) for r in runs] == [(2, "mix-s2", "mjx", ()), (5, "mix-s5", "mjx", ())]
    # a checkpoint's fingerprint leaves the seed count out: runs checkpointed before --seeds existed
    # (no such setting) still resume, and a seed of a multi-seed program resumes as a plain run
    assert "seeds" not in run_settings(runs[0]) and run_settings(runs[0])["seed"] == 2
