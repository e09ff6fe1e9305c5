"""Nothing lost, nothing silently wrong: resume, overwrites, counters, exports and crash paths of
training (mpchgg_jax.rl.train / mpchgg_jax.rl.checkpoint and experiments/train.py)."""

from __future__ import annotations

import json
import os
import random
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpchgg_jax
from mpchgg_jax import cli
from mpchgg_jax.cli import train as train_cli
from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.rl import checkpoint as ckpt
from mpchgg_jax.rl import train as training
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig

ROOT = Path(mpchgg_jax.__file__).resolve().parents[1]  # the checkout under test (its experiments/ too)
TRAIN_PY = ROOT / "experiments" / "train.py"

_TIMING = ("wall_s", "env_steps_per_s", "updates_per_s")


class AlwaysClean:
    """The point env, but every step is a success without collision (so every evaluation of every
    policy scores the same), optionally reporting a physics engine name."""

    def __init__(self, env, physics_name=None):
        self._env = env
        if physics_name is not None:
            self.physics_name = physics_name

    def __getattr__(self, name):
        return getattr(self._env, name)

    def step(self, state, action):
        s = self._env.step(state, action)
        return s.replace(info=s.info.replace(is_success=jnp.ones((), bool), collision=jnp.zeros((), bool)))


# One small setting for the library tests here, so that its functions compile once. Five test
# episodes: all-success, all-collision-free scores 1 + 0.5/5 = 1.1, which float32 rounds up.
ENV = AlwaysClean(make_point_env("Point", episode_steps=10))
CFG = TrainConfig(num_envs=4, batch_size=32, utd=1.0, num_cycles=3, warmup_steps=40, eval_every=1,
                  eval_episodes=5, checkpoint_every=1, replay=ReplayConfig(size=400, min_cycles=2),
                  ddpg=DDPGConfig(hidden=(16,)))
TRAINER = training.make_train(ENV, CFG)
B, T = CFG.num_envs, 10


def _rows(run_dir):
    return [{k: v for k, v in json.loads(line).items() if k not in _TIMING}
            for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


# Best policy ---------------------------------------------------------------------------------

def test_best_policy_ties_go_to_the_later_evaluation(tmp_path):
    """Every evaluation scores the same (5 of 5 successes, all collision-free): the best policy is
    the last one evaluated. A stored float32 score that rounds above the float64 one would keep
    the first."""
    assert float(np.float32(1 + 0.5 / 5)) > 1 + 0.5 / 5  # the rounding this guards against
    _, rows = training.train(TRAINER, jax.random.PRNGKey(0), run_dir=tmp_path, progress=False)
    assert [(r["eval_success"], r["eval_collision_free_success"]) for r in rows] == [(1.0, 1.0)] * 3
    info = json.loads((tmp_path / "best_policy" / "policy.json").read_text())
    assert info["meta"]["cycle"] == 3
    loaded = ckpt.load_policy(tmp_path / "best_policy")
    final = ckpt.load_policy(tmp_path / "final_policy")
    jax.tree.map(np.testing.assert_array_equal, loaded.policy, final.policy)


# The env-step counter -------------------------------------------------------------------------

def test_env_step_counter_past_2_31_keeps_warmup_off_and_counts_on():
    """A run whose counter stands just below 2**31 (and then 2**32) steps: the warm-up's random
    actions stay off (the episode's actions are the policy's own, exploration set to zero) and the
    count goes on exactly."""
    state = TRAINER.init(jax.random.PRNGKey(1))
    hyper = state.agent.hyper.replace(random_eps=jnp.zeros_like(state.agent.hyper.random_eps),
                                      noise_std=jnp.zeros_like(state.agent.hyper.noise_std))
    state = state.replace(agent=state.agent.replace(hyper=hyper))
    for start in (2 ** 31 - B * T, 2 ** 32 - 3):
        state = state.replace(env_steps=training.StepCount.of(start))
        for c in (1, 2):
            policy = jax.tree.map(jnp.copy, state.agent.policy)  # the cycle donates the state
            state, _, eps = TRAINER.cycle(state, TRAINER.default_starts(state))
            assert int(state.env_steps) == start + c * B * T
            want = TRAINER.ddpg.policy_action(policy, eps.obs[:, :T], jnp.broadcast_to(eps.goal[:, None], (B, T, 3)))
            np.testing.assert_allclose(eps.action, want, atol=1e-6, err_msg=f"random actions at {start} + {c} cycles")
    # and below the warm-up's end they are random (the check above can fail)
    state = state.replace(env_steps=training.StepCount.of(0))
    policy = jax.tree.map(jnp.copy, state.agent.policy)
    state, _, eps = TRAINER.cycle(state, TRAINER.default_starts(state))
    want = TRAINER.ddpg.policy_action(policy, eps.obs[:, :T], jnp.broadcast_to(eps.goal[:, None], (B, T, 3)))
    assert float(jnp.max(jnp.abs(eps.action - want))) > 0.1


# Settings a resume must keep ----------------------------------------------------------------

def test_resume_on_another_physics_engine_is_refused(tmp_path):
    """The same run with the env's physics resolved to another engine (train.py --physics auto is
    native MuJoCo on a CPU, MJX on a GPU) does not resume; the message names it, old → new."""
    state = TRAINER.init(jax.random.PRNGKey(2))
    native = training.make_train(AlwaysClean(ENV._env, "native"), CFG)
    store = ckpt.CheckpointStore(tmp_path, native)
    store.save(state)
    store.close()
    ckpt.CheckpointStore(tmp_path, native).restore_latest()  # the same engine resumes
    mjx = training.make_train(AlwaysClean(ENV._env, "mjx"), CFG)
    with pytest.raises(ckpt.CheckpointError, match="physics: 'native' → 'mjx'"):
        ckpt.CheckpointStore(tmp_path, mjx).restore_latest()


def test_resume_with_other_hgg_settings_is_refused(tmp_path):
    """HGG's c, L, γ and target count shape the run though not the state: a checkpoint made with
    one value does not resume with another, and the message names each change."""
    from mpchgg_jax.hgg import HGGConfig
    from mpchgg_jax.hgg.hook import hgg_goal_hook

    env = ENV._env

    def trainer(**hgg):
        return training.make_train(env, CFG, goal_hook=hgg_goal_hook(env, HGGConfig(**({"pool_size": 8, "num_targets": 2} | hgg)),
                                                                     CFG.num_envs, gamma=CFG.ddpg.gamma))

    base = trainer()
    store = ckpt.CheckpointStore(tmp_path, base)
    store.save(base.init(jax.random.PRNGKey(4)))
    store.close()
    ckpt.CheckpointStore(tmp_path, trainer()).restore_latest()  # the same settings resume
    for hgg, words in (({"c": 4.0}, "goals.c: 3.0 → 4.0"), ({"lipschitz": 2.0}, "goals.lipschitz: 5.0 → 2.0"),
                       ({"gamma": 0.9}, "goals.gamma: 0.98 → 0.9"), ({"num_targets": 4}, "goals.num_targets: 2 → 4")):
        with pytest.raises(ckpt.CheckpointError, match=words):
            ckpt.CheckpointStore(tmp_path, trainer(**hgg)).restore_latest()


CLI = ["cpu", "--task", "Point:DynamicSquareObstacles", "--episode-steps", "10", "--num-envs", "4",
       "--batch-size", "32", "--utd", "1", "--warmup-steps", "40", "--eval-episodes", "4",
       "--ddpg.hidden", "16", "--replay.size", "400", "--replay.min-cycles", "2", "--no-progress"]


@pytest.mark.heavy
def test_train_cli_refuses_a_resume_with_other_settings_and_records_schedule_changes(tmp_path, capsys):
    """train.py --resume with another HGG c, L, γ or target count, or another seed, is one
    `error:` line naming each change (old → new), before anything runs; a longer --num-cycles is
    taken and recorded in config.json with the first cycle it applied to."""
    where = ["--out", str(tmp_path), "--run-name", "r"]
    run = train_cli.main(CLI + ["--algo", "hgg", "--hgg.pool-size", "8", "--hgg.num-targets", "2",
                                "--num-cycles", "1", "--eval-every", "1"] + where)
    for flags, words in ((["--hgg.c", "4"], "c: 3.0 → 4.0"), (["--hgg.lipschitz", "2"], "lipschitz: 5.0 → 2.0"),
                         (["--hgg.gamma", "0.9"], "gamma: 0.98 → 0.9"), (["--hgg.num-targets", "4"],
                                                                        "num_targets: 2 → 4"),
                         (["--seed", "3"], "seed: 0 → 3")):
        capsys.readouterr()
        with pytest.raises(SystemExit) as e:
            cli.main(["train", "--resume"] + flags + where)
        err = capsys.readouterr().err.strip()
        assert e.value.code == 2 and err.startswith("error: ") and words in err, (flags, err)
        assert "\n" not in err
    assert [r["cycle"] for r in _rows(run)] == [1]
    train_cli.main(["--resume", "--num-cycles", "2"] + where)
    config = json.loads((run / "config.json").read_text())
    assert config["resumes"][-1] == {"first_cycle": 2, "changed": {"num_cycles": {"old": 1, "new": 2}}}
    assert [r["cycle"] for r in _rows(run)] == [1, 2]


@pytest.mark.heavy
def test_train_cli_never_replaces_an_earlier_run_without_overwrite(tmp_path, capsys):
    """A run folder whose earlier run left logs and policies but no checkpoint (killed before its
    first one): a new run there is an `error:` naming the files, which stay as they were;
    --overwrite replaces them."""
    where = ["--out", str(tmp_path), "--run-name", "r"]
    run = train_cli.main(CLI + ["--num-cycles", "2", "--eval-every", "1", "--checkpoint-every", "0"] + where)
    import shutil
    shutil.rmtree(run / "checkpoints")
    before = {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()}
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        cli.main(["train", *CLI, "--num-cycles", "1", "--seed", "5"] + where)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and err.startswith("error: ") and "--overwrite" in err
    assert "metrics.jsonl" in err and "best_policy" in err
    assert {p.relative_to(run): p.read_bytes() for p in run.rglob("*") if p.is_file()} == before
    with pytest.raises(ValueError, match="holds no checkpoint"):
        train_cli.main(["--resume"] + where)
    train_cli.main(CLI + ["--num-cycles", "1", "--eval-every", "1", "--seed", "5", "--overwrite"] + where)
    assert [r["cycle"] for r in _rows(run)] == [1]
    assert json.loads((run / "args.json").read_text())["seed"] == 5


# Crash paths --------------------------------------------------------------------------------

def test_resume_drops_a_torn_last_metrics_line(tmp_path):
    """A process killed mid-write leaves half a row at the end of metrics.jsonl: resume drops it
    with a warning and the run ends with the rows of an uninterrupted one."""
    key = jax.random.PRNGKey(3)
    training.train(TRAINER, key, run_dir=tmp_path / "full", progress=False)
    training.train(TRAINER, key, run_dir=tmp_path / "cut", progress=False, stop_after=2)
    line = json.dumps(_rows(tmp_path / "full")[2])
    with (tmp_path / "cut" / "metrics.jsonl").open("a") as f:
        f.write(line[: len(line) // 2])
    with pytest.warns(UserWarning, match="torn last line"):
        training.train(TRAINER, key, run_dir=tmp_path / "cut", resume=True, progress=False)
    assert _rows(tmp_path / "cut") == _rows(tmp_path / "full")


_EXPORT_CRASHES = textwrap.dedent("""
    import json, sys, types
    from pathlib import Path
    import jax, numpy as np
    from mpchgg_jax.rl import checkpoint as ckpt
    from mpchgg_jax.rl.ddpg import make_ddpg
    from mpchgg_jax.rl.config import DDPGConfig

    cfg = DDPGConfig(hidden=(8,))
    ddpg = make_ddpg(cfg, 10, 3, 4)
    trainer = types.SimpleNamespace(env=types.SimpleNamespace(observation_size=10, goal_size=3, action_size=4),
                                    cfg=types.SimpleNamespace(ddpg=cfg))
    weights = {t: ddpg.init(jax.random.PRNGKey(i)).policy for i, t in enumerate("AB")}
    out = Path(sys.argv[1])
    armed = {"left": None}

    class Crash(Exception):
        pass

    def hook(event, args):  # count the writes and renames in the export folder; fail at the armed one
        if armed["left"] is None or not args or str(out) not in str(args[0]):
            return
        writes = event == "open" and (isinstance(args[1], str) and any(m in args[1] for m in "wax+")
                                      or args[1] is None and args[2] & 3)
        if writes or event == "os.rename":
            armed["left"] -= 1
            if armed["left"] == 0:
                raise Crash(event)

    sys.addaudithook(hook)
    results = []
    for k in range(1, 50):
        d = out / str(k)
        ckpt.export_policy(d, weights["A"], trainer, {"tag": "A"})
        armed["left"] = k
        try:
            ckpt.export_policy(d, weights["B"], trainer, {"tag": "B"})
            crashed = False
        except Crash:
            crashed = True
        armed["left"] = None
        try:
            got = ckpt.load_policy(d)
            tag = got.info["meta"]["tag"]
            same = all(bool(np.array_equal(a, b)) for a, b in
                       zip(jax.tree.leaves(got.policy), jax.tree.leaves(weights[tag])))
            results.append({"crash_at": k, "crashed": crashed, "tag": tag, "weights_match": same})
        except ckpt.CheckpointError as e:
            results.append({"crash_at": k, "crashed": crashed, "error": str(e)})
        if not crashed:
            break
    print(json.dumps(results))
""")


def test_policy_export_interrupted_anywhere_loads_a_matching_pair(tmp_path):
    """An export interrupted at each of its file writes and renames in turn (a crash there):
    load_policy gives the old export or the new one whole, never new weights with the old
    metadata, and never an error."""
    done = subprocess.run([sys.executable, "-c", _EXPORT_CRASHES, str(tmp_path)], capture_output=True, text=True,
                          timeout=300, env={**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"})
    assert done.returncode == 0, done.stderr[-3000:]
    results = json.loads(done.stdout.strip().splitlines()[-1])
    assert len(results) >= 3 and not results[-1]["crashed"] and results[-1]["tag"] == "B"
    bad = [r for r in results if not r.get("weights_match")]
    assert not bad, bad


def _train_proc(args, cache=None, **kw):
    env = {**os.environ, "PYTHONPATH": str(ROOT), "JAX_PLATFORMS": "cpu"}
    if cache is not None:
        env["MPCHGG_JAX_CACHE"] = cache
    return subprocess.Popen([sys.executable, str(TRAIN_PY), *args], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, env=env, **kw)


def _checkpoint_steps(run):
    d = run / "checkpoints"
    return sorted(int(p.name) for p in d.iterdir() if p.name.isdigit()) if d.is_dir() else []


@pytest.mark.heavy
def test_full_disk_during_a_checkpoint_keeps_the_previous_one(tmp_path):
    """train.py whose files may not grow past a few kB (RLIMIT_FSIZE, as on a full disk) fails to
    write its next checkpoint: one `error:` line, the earlier checkpoints kept, and a resume with
    room again loads the previous one and ends with the rows of an uninterrupted run."""
    import resource

    common = CLI + ["--num-cycles", "4", "--eval-every", "1", "--checkpoint-every", "1", "--out", str(tmp_path)]
    clean = _train_proc(common + ["--run-name", "clean"])
    assert clean.wait(timeout=600) == 0, clean.stdout.read()[-3000:]
    run = tmp_path / "full"
    first = _train_proc(common + ["--run-name", "full", "--num-cycles", "2"])
    assert first.wait(timeout=600) == 0, first.stdout.read()[-3000:]
    assert _checkpoint_steps(run) == [1, 2]
    # Room for the logs and policy exports, not for the checkpoint's largest file.
    sizes = {p: p.stat().st_size for p in run.rglob("*") if p.is_file()}
    limit = max(n for p, n in sizes.items() if "checkpoints" not in p.parts) + 2000
    assert max(n for p, n in sizes.items() if "checkpoints" in p.parts) > limit

    def small_disk():
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # the write fails with EFBIG instead of a kill
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    full = _train_proc(["--resume", "--num-cycles", "4", "--out", str(tmp_path), "--run-name", "full"],
                       preexec_fn=small_disk, cache="off")  # the compile cache's files are larger
    out = full.stdout.read()
    assert full.wait(timeout=600) != 0
    assert "error: saving the checkpoint of cycle 3" in out and "are kept" in out, out[-3000:]
    assert _checkpoint_steps(run) == [1, 2]
    again = _train_proc(["--resume", "--num-cycles", "4", "--out", str(tmp_path), "--run-name", "full"])
    assert again.wait(timeout=600) == 0, again.stdout.read()[-3000:]
    assert _rows(run) == _rows(tmp_path / "clean")
    for name in ("best_policy/policy.msgpack", "final_policy/policy.msgpack"):
        assert (run / name).read_bytes() == (tmp_path / "clean" / name).read_bytes(), name


@pytest.mark.heavy
def test_kill_9_at_random_moments_resumes_to_the_uninterrupted_run(tmp_path):
    """experiments/train.py on a point env killed with SIGKILL five times (at seeded random
    moments, and right as a checkpoint or a log row is being written), each time resumed: the run
    ends with the learning metrics (timing columns aside), best and final policies of an
    uninterrupted run."""
    common = CLI + ["--num-cycles", "10", "--eval-every", "2", "--checkpoint-every", "1", "--out", str(tmp_path)]
    clean = _train_proc(common + ["--run-name", "clean"])
    assert clean.wait(timeout=600) == 0, clean.stdout.read()[-3000:]
    run = tmp_path / "killed"
    rng = random.Random(1234)
    triggers = ["random", "checkpoint", "random", "metrics", "random"]
    live_kills = 0
    for trigger in triggers:
        if _checkpoint_steps(run):
            proc = _train_proc(["--resume", "--out", str(tmp_path), "--run-name", "killed"])
        else:  # killed before its first checkpoint: start again
            proc = _train_proc(common + ["--run-name", "killed"] + (["--overwrite"] if run.exists() else []))
        rows_before = (run / "metrics.jsonl").stat().st_size if (run / "metrics.jsonl").exists() else -1
        ckpt_dir = run / "checkpoints"
        deadline = time.time() + 300
        started, last = None, rows_before
        while time.time() < deadline and proc.poll() is None:
            size = (run / "metrics.jsonl").stat().st_size if (run / "metrics.jsonl").exists() else -1
            if started is None and size not in (-1, 0) and size != rows_before:
                started, last = time.time(), size  # training cycles are running
                delay = rng.uniform(0.0, 1.5)
            elif started is not None:
                if trigger == "random" and time.time() - started >= delay:
                    break
                if trigger == "checkpoint" and ckpt_dir.is_dir() and any("tmp" in p.name for p in ckpt_dir.iterdir()):
                    break  # orbax is writing a checkpoint into its temporary folder
                if trigger == "metrics" and size != last:
                    break  # a row was just appended: the csv, TensorBoard and checkpoint writes follow
            time.sleep(0.002)
        if proc.poll() is None:
            live_kills += 1
        proc.send_signal(signal.SIGKILL)
        proc.wait()
        proc.stdout.close()
    assert live_kills >= 4, live_kills
    assert not (run / "final_policy").exists() or _checkpoint_steps(run)[-1:] == [10]
    if _checkpoint_steps(run):
        final = _train_proc(["--resume", "--out", str(tmp_path), "--run-name", "killed"])
    else:
        final = _train_proc(common + ["--run-name", "killed"] + (["--overwrite"] if run.exists() else []))
    assert final.wait(timeout=600) == 0, final.stdout.read()[-3000:]
    assert _rows(run) == _rows(tmp_path / "clean")
    for name in ("best_policy/policy.msgpack", "best_policy/policy.json", "final_policy/policy.msgpack"):
        assert (run / name).read_bytes() == (tmp_path / "clean" / name).read_bytes(), name
