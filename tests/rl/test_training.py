"""The training cycle and host loop on the point env: compile once, determinism, resume, NaN, learning."""

import json
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.rl import checkpoint as ckpt
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.rl.train import EpisodeStarts, TrainingDiverged, _noisy_observation, make_train, train


class CountingEnv:
    """The point env, counting how often reset/step are traced (or called eagerly)."""

    def __init__(self, env):
        self._env = env
        self.traces = {"reset": 0, "step": 0}

    def __getattr__(self, name):
        return getattr(self._env, name)

    def reset(self, key, goal=None):
        self.traces["reset"] += 1
        return self._env.reset(key, goal)

    def step(self, state, action):
        self.traces["step"] += 1
        return self._env.step(state, action)


# One setting for every test here (the learning check's), so that each function compiles once.
ENV = CountingEnv(make_point_env("Point", episode_steps=25))
CFG = TrainConfig(num_envs=16, batch_size=128, utd=16.0, num_cycles=30, warmup_steps=800, eval_every=10,
                  eval_episodes=100, checkpoint_every=0, replay=ReplayConfig(size=20_000),
                  ddpg=DDPGConfig(hidden=(64, 64, 64)))
TRAINER = make_train(ENV, CFG)
SHORT = TRAINER.with_schedule(num_cycles=6, eval_every=3, checkpoint_every=2)
B, T = CFG.num_envs, 25
_TIMING = ("wall_s", "env_steps_per_s", "updates_per_s")


def _assert_trees_equal(a, b):
    jax.tree.map(np.testing.assert_array_equal, a, b)


def _rows(path):
    return [{k: v for k, v in json.loads(line).items() if k not in _TIMING}
            for line in (path / "metrics.jsonl").read_text().splitlines()]


def _run(key, n):
    state = TRAINER.init(key)
    for _ in range(n):
        state, metrics, _ = TRAINER.cycle(state, TRAINER.default_starts(state))
    return state, metrics


def test_cycle_compiles_once_and_counts():
    state, _ = _run(jax.random.PRNGKey(0), 1)
    TRAINER.evaluate(state)
    sizes = TRAINER.cycle._cache_size(), TRAINER.evaluate._cache_size()
    traces = dict(ENV.traces)
    for _ in range(3):
        state, metrics, _ = TRAINER.cycle(state, TRAINER.default_starts(state))
        TRAINER.evaluate(state)
    assert (TRAINER.cycle._cache_size(), TRAINER.evaluate._cache_size()) == sizes
    assert ENV.traces == traces  # the env was not traced again
    assert int(state.cycle) == 4 and int(state.env_steps) == 4 * B * T
    assert int(state.agent.updates) == 4 * TRAINER.updates_per_cycle and int(state.buffer.size) == 4 * B
    assert bool(metrics.finite)


@pytest.mark.heavy
def test_collision_counts_match_a_replay_on_an_obstacle_task():
    """On a task with moving obstacles, the cycle's and the evaluation's success and collision
    figures equal those of the same episodes replayed step by step through env.step."""
    env = make_point_env("DynamicSquareObstacles", episode_steps=11, distance_threshold=0.1)
    cfg = TrainConfig(num_envs=16, batch_size=32, utd=1.0, num_cycles=1, warmup_steps=0, eval_every=1,
                      eval_episodes=64, checkpoint_every=0, replay=ReplayConfig(size=1000),
                      ddpg=DDPGConfig(hidden=(8,)))
    trainer = make_train(env, cfg)
    steps = env.spec.episode_steps
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))

    def replay(keys, actions):  # actions (B, T, 4) -> per-step collisions (B, T), success at the end (B,)
        s, hits = reset(keys), []
        for t in range(steps):
            s = step(s, actions[:, t])
            hits.append(np.asarray(s.info.collision))
        dist = np.linalg.norm(np.asarray(s.obs.achieved_goal - s.obs.desired_goal), axis=-1)
        return np.stack(hits, 1), dist < env.spec.distance_threshold

    state = trainer.init(jax.random.PRNGKey(11))
    starts = trainer.default_starts(state)
    state, m, eps = trainer.cycle(state, starts)
    hits, won = replay(starts.keys, eps.action)
    assert hits.any()  # the noisy training episodes do hit the moving cubes
    np.testing.assert_array_equal(eps.collision, hits)
    assert float(m.collision_rate) == pytest.approx(hits.mean(), abs=1e-6)
    assert float(m.success) == pytest.approx(won.mean(), abs=1e-6)

    # An actor that always drives at full speed towards −y (through the obstacles' lane, ending
    # about at the goals' row): some test episodes collide, some of them still end at the goal.
    actor = jax.tree.map(jnp.zeros_like, state.agent.actor)
    dense = actor["params"]["MLP_0"]
    last = max(dense, key=lambda k: int(k.rsplit("_", 1)[1]))
    dense[last]["bias"] = jnp.asarray([0.0, -10.0, 0.0, 0.0])
    state = state.replace(agent=state.agent.replace(actor=actor))
    e = trainer.evaluate(state)
    # the evaluation's starts: its reset keys, split from the run's eval key and cycle
    key_reset = jax.random.split(jax.random.fold_in(state.eval_key, state.cycle))[0]
    keys = jax.random.split(key_reset, cfg.eval_episodes)
    hits, won = replay(keys, jnp.tile(jnp.tanh(jnp.asarray([0.0, -10.0, 0.0, 0.0])), (cfg.eval_episodes, steps, 1)))
    clean = ~hits.any(1)
    assert (won & ~clean).any() and (won & clean).any()  # both kinds of success occur
    assert float(e.collision_rate) == pytest.approx(hits.mean(), abs=1e-6)
    assert float(e.success) == pytest.approx(won.mean(), abs=1e-6)
    assert float(e.collision_free_success) == pytest.approx((won & clean).mean(), abs=1e-6)
    assert float(e.collision_free_success) < float(e.success)


def test_same_seed_identical_different_seed_differs():
    a, _ = _run(jax.random.PRNGKey(1), 2)
    b, _ = _run(jax.random.PRNGKey(1), 2)
    c, _ = _run(jax.random.PRNGKey(2), 2)
    _assert_trees_equal(a, b)
    assert not np.array_equal(a.agent.actor["params"]["MLP_0"]["Dense_0"]["kernel"],
                              c.agent.actor["params"]["MLP_0"]["Dense_0"]["kernel"])


def test_episodes_hold_the_terminal_observation_and_given_goals():
    state = TRAINER.init(jax.random.PRNGKey(3))
    starts = TRAINER.default_starts(state)
    goals = jnp.stack([jnp.linspace(1.1, 1.5, B), jnp.linspace(0.5, 1.0, B), jnp.full(B, 0.427)], -1)
    keys = np.asarray(starts.keys)
    state, _, eps = TRAINER.cycle(state, EpisodeStarts(keys=starts.keys, goals=goals))
    np.testing.assert_array_equal(eps.goal, goals)
    # The initial state is a function of the reset key: same keys, same starts (HGG relies on this).
    s0 = TRAINER.initial_states(jnp.asarray(keys), goals)
    np.testing.assert_array_equal(eps.achieved[:, 0], s0.obs.achieved_goal)
    # Slot T is the real last observation: achieved goal after the final action.
    assert eps.obs.shape == (B, T + 1, ENV.observation_size)
    np.testing.assert_array_equal(eps.obs[:, -1, 0:3], eps.achieved[:, -1])


@pytest.mark.heavy
def test_resume_after_kill_equals_uninterrupted_run(tmp_path):
    key = jax.random.PRNGKey(4)
    full, _ = train(SHORT, key, run_dir=tmp_path / "full", progress=False)
    # "Killed" after cycle 5: cycle 5 was logged but its state lost; the checkpoint is cycle 4.
    train(SHORT, key, run_dir=tmp_path / "killed", progress=False, stop_after=5)
    store = ckpt.CheckpointStore(tmp_path / "killed" / "checkpoints", TRAINER)
    assert store.steps()[-1] == 4
    store.close()
    sizes = SHORT.cycle._cache_size(), SHORT.evaluate._cache_size()
    resumed, _ = train(SHORT, jax.random.PRNGKey(999), run_dir=tmp_path / "killed", resume=True, progress=False)
    assert (SHORT.cycle._cache_size(), SHORT.evaluate._cache_size()) == sizes  # a restored state does not recompile
    _assert_trees_equal(full, resumed)
    with pytest.raises(ValueError, match="already holds checkpoints"):  # a fresh run never mixes with an old one
        train(SHORT, key, run_dir=tmp_path / "full", progress=False)
    assert _rows(tmp_path / "full") == _rows(tmp_path / "killed")
    for name in ("config.json", "metrics.csv", "best_policy/policy.json", "final_policy/policy.msgpack"):
        assert (tmp_path / "killed" / name).exists(), name
    # best_policy is the highest test success, ties to the higher collision-free success, then the later cycle.
    evals = [r for r in map(json.loads, (tmp_path / "full" / "metrics.jsonl").read_text().splitlines())
             if "eval_success" in r]
    want = max(evals, key=lambda r: (r["eval_success"], r["eval_collision_free_success"], r["cycle"]))
    assert json.loads((tmp_path / "full" / "best_policy" / "policy.json").read_text())["meta"]["cycle"] == want["cycle"]
    # The policy export reproduces the trained actor.
    loaded = ckpt.load_policy(tmp_path / "full" / "final_policy")
    obs, goal = jnp.ones((3, ENV.observation_size)), jnp.ones((3, 3))
    np.testing.assert_array_equal(loaded.action(obs, goal), TRAINER.ddpg.policy_action(full.agent.policy, obs, goal))
    with pytest.raises(AssertionError, match="shape"):  # an observation of another task's layout
        loaded.action(jnp.ones((3, ENV.observation_size + 9)), goal)
    with pytest.raises(AssertionError, match="shape"):  # one goal fewer than observations
        loaded.action(obs, jnp.ones((2, 3)))


@pytest.mark.heavy
def test_nan_loss_stops_naming_the_cycle_and_keeps_last_checkpoint(tmp_path):
    trainer = SHORT

    def poison(state, starts):  # a goal hook (as HGG's) that feeds NaN goals from cycle 5 on
        g = jnp.full((B, 3), jnp.where(state.cycle >= 4, jnp.nan, 0.5))
        return starts.replace(goals=g)

    with pytest.raises(TrainingDiverged, match="cycle 5"):
        train(trainer, jax.random.PRNGKey(5), run_dir=tmp_path, goal_fn=poison, progress=False)
    store = ckpt.CheckpointStore(tmp_path / "checkpoints", trainer)
    assert store.steps()[-1] == 4
    state = store.restore_latest()
    assert int(state.cycle) == 4
    np.testing.assert_array_equal(state.buffer.goal[:4 * B], np.full((4 * B, 3), 0.5, np.float32))
    # Saving a non-finite state is refused; one written anyway is refused on restore.
    bad = state.replace(agent=state.agent.replace(critic=jax.tree.map(lambda x: x * jnp.nan, state.agent.critic)))
    with pytest.raises(ckpt.CheckpointError, match="non-finite"):
        store.save(bad)
    store.manager.save(7, args=ckpt.ocp.args.Composite(state=ckpt.ocp.args.StandardSave(bad),
                                                       meta=ckpt.ocp.args.JsonSave(ckpt.fingerprint(trainer))))
    store.manager.wait_until_finished()
    with pytest.raises(ckpt.CheckpointError, match="non-finite"):
        store.restore(7)
    with pytest.raises(ckpt.CheckpointError, match=r"non-finite.*Older checkpoints: cycles \[.*4\].*from cycle 4"):
        store.restore_latest()
    store.close()


def test_mismatched_and_corrupt_checkpoints_give_clear_errors(tmp_path):
    state, _ = _run(jax.random.PRNGKey(6), 1)
    store = ckpt.CheckpointStore(tmp_path / "ck", TRAINER)
    store.save(state)
    store.close()
    other = make_train(ENV, CFG.replace(ddpg=DDPGConfig(hidden=(16, 16))))  # never compiled: restore checks first
    with pytest.raises(ckpt.CheckpointError, match="another setting.*hidden"):
        ckpt.CheckpointStore(tmp_path / "ck", other).restore_latest()
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint"):
        ckpt.CheckpointStore(tmp_path / "empty", TRAINER).restore_latest()
    for f in (tmp_path / "ck" / "1").rglob("*"):
        if f.is_file():
            f.write_bytes(b"\x00garbage")
    with pytest.raises(ckpt.CheckpointError, match="damaged"):
        ckpt.CheckpointStore(tmp_path / "ck", TRAINER).restore_latest()
    ckpt.export_policy(tmp_path / "pol", state.agent.policy, TRAINER)
    (tmp_path / "pol" / "policy.msgpack").write_bytes(b"\x93garbage")
    with pytest.raises(ckpt.CheckpointError, match="damaged"):
        ckpt.load_policy(tmp_path / "pol")
    # Finite but impossible statistics (a negative M2: NaN after the square root) are refused too.
    policy = state.agent.policy
    ckpt.export_policy(tmp_path / "neg", policy.replace(obs_norm=policy.obs_norm.replace(m2=-policy.obs_norm.m2 - 1.0)),
                       TRAINER)
    with pytest.raises(ckpt.CheckpointError, match="negative normaliser statistics.*obs_norm"):
        ckpt.load_policy(tmp_path / "neg")
    info = json.loads((tmp_path / "neg" / "policy.json").read_text())
    del info["ddpg"]
    (tmp_path / "neg" / "policy.json").write_text(json.dumps(info))
    with pytest.raises(ckpt.CheckpointError, match="lacks or mangles"):
        ckpt.load_policy(tmp_path / "neg")


@pytest.mark.heavy
def test_point_env_learns_in_thirty_cycles():
    """CI learning check: success of the deterministic policy rises by a margin with a fixed seed
    (its wall-clock is the training benchmark's to time, not a test's)."""
    t0 = time.perf_counter()
    trainer = TRAINER
    state = trainer.init(jax.random.PRNGKey(0))
    before = float(trainer.evaluate(state).success)
    state, rows = train(trainer, jax.random.PRNGKey(0), progress=False)
    after = rows[-1]["eval_success"]
    elapsed = time.perf_counter() - t0
    print(f"point env: success {before:.2f} -> {after:.2f} in {elapsed:.1f}s; "
          f"curve {[(r['env_steps'], r['eval_success']) for r in rows if 'eval_success' in r]}")
    assert before <= 0.15
    assert after >= before + 0.45


# The point env: the env API of mpchgg_jax.envs.env, docs/design.md §3 reward, collisions ------------------------------------

POINT_OBSTACLES = make_point_env("DynamicSquareObstacles", episode_steps=10)


def test_point_env_follows_the_env_api_and_reward():
    env = POINT_OBSTACLES
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    keys = jax.random.split(jax.random.PRNGKey(7), 64)
    s = reset(keys)
    assert s.obs.observation.shape == (64, env.spec.observation_size) == (64, 25 + 9 * 2)
    assert s.obs.achieved_goal.shape == s.obs.desired_goal.shape == (64, 3)
    goals = jnp.tile(jnp.asarray([[1.3, 0.5, 0.427]]), (64, 1))
    s_goal = reset(keys, goals)
    np.testing.assert_array_equal(s_goal.obs.observation, s.obs.observation)  # start independent of goal
    np.testing.assert_array_equal(s_goal.obs.desired_goal, goals)
    collided, rewards = 0, set()
    for _t in range(env.spec.episode_steps):  # drive straight through the obstacles' lane
        s = step(s, jnp.tile(jnp.asarray([[0.0, -1.0, 0.0, 0.0]]), (64, 1)))
        # the reward written out: η on a collided step (whether or not at the goal), else 0 within
        # the threshold of the goal, else −1
        dist = np.linalg.norm(np.asarray(s.obs.achieved_goal) - np.asarray(s.obs.desired_goal), axis=-1)
        expect = np.where(np.asarray(s.info.collision), env.eta,
                          np.where(dist < env.spec.distance_threshold, 0.0, -1.0))
        np.testing.assert_array_equal(s.reward, expect.astype(np.float32))
        rewards.update(np.unique(expect).tolist())
        collided += int(jnp.sum(s.info.collision))
        assert bool(jnp.all(jnp.isfinite(s.obs.observation)))
    assert collided > 0 and {env.eta, -1.0} <= rewards  # some episodes hit a moving cube
    assert bool(jnp.all(s.truncated)) and int(s.step[0]) == env.spec.episode_steps
    nan = step(s, jnp.full((64, 4), jnp.nan))
    assert bool(jnp.all(nan.info.nonfinite_action)) and bool(jnp.all(jnp.isfinite(nan.obs.observation)))
    # Goals on an obstacle's row, within a wide threshold: steps at the goal that collide get η.
    near = make_point_env("DynamicSquareObstacles", episode_steps=10, distance_threshold=0.15)
    step = jax.jit(jax.vmap(near.step))
    s = jax.jit(jax.vmap(near.reset))(keys, jnp.tile(jnp.asarray([[1.3, 0.8, 0.427]]), (64, 1)))
    kinds = set()
    for _t in range(near.spec.episode_steps):
        s = step(s, jnp.tile(jnp.asarray([[0.0, -1.0, 0.0, 0.0]]), (64, 1)))
        hit = np.asarray(s.info.collision)
        at_goal = np.linalg.norm(np.asarray(s.obs.achieved_goal) - np.asarray(s.obs.desired_goal), axis=-1) < 0.15
        expect = np.where(hit, near.eta, np.where(at_goal, 0.0, -1.0)).astype(np.float32)
        np.testing.assert_array_equal(s.reward, expect)
        kinds |= set(zip(hit.tolist(), at_goal.tolist()))
    assert kinds == {(False, False), (False, True), (True, False), (True, True)}


def test_observation_noise_moves_object_position_and_relative_together():
    obs = jnp.zeros((5, 43))
    noisy = _noisy_observation(jax.random.PRNGKey(8), obs, 0.01)
    np.testing.assert_array_equal(noisy[:, 3:6], noisy[:, 6:9])
    assert float(jnp.std(noisy[:, 3:6])) > 0.003
    np.testing.assert_array_equal(noisy[:, :3], 0.0)
    np.testing.assert_array_equal(noisy[:, 9:], 0.0)
    assert _noisy_observation(jax.random.PRNGKey(8), obs, 0.0) is obs


# The HGG hook: mpchgg_jax.hgg inside the compiled cycle -------------------------------------------

def _hgg_hook(env, num_envs):
    """A GoalHook running HGG (pool, eq.-8 matching, goal selection) inside the cycle."""
    from mpchgg_jax.hgg import HGGConfig, Targets, init_pool, insert, select_goals
    from mpchgg_jax.rl.train import GoalHook

    hcfg = HGGConfig(max_dist=env.spec.max_goal_distance, pool_size=32, num_targets=4)
    k = min(num_envs, hcfg.num_targets)

    def init(key):
        return init_pool(hcfg.pool_size, env.observation_size, env.spec.episode_steps)

    def select(key, pool, value_fn, starts):
        keys = starts.keys[:k]  # K candidate target tasks
        s0 = jax.vmap(env.reset)(keys)
        targets = Targets(init_obs=s0.obs.observation, init_goal=s0.obs.achieved_goal, goal=s0.obs.desired_goal)
        sel = select_goals(key, pool, targets, value_fn, hcfg, num_envs)
        return pool, EpisodeStarts(keys=keys[sel.target_index], goals=sel.goals), \
            {"fallback": sel.num_fallback, "distance": sel.goal_distance}

    def observe(pool, episodes):
        return insert(pool, episodes.obs[:, 0], episodes.achieved[:, 0], episodes.achieved)[0]

    return GoalHook(init=init, select=select, observe=observe)


@pytest.mark.heavy
def test_hgg_goal_hook_runs_inside_the_cycle_and_is_checkpointed(tmp_path):
    env = make_point_env("Point", episode_steps=10)
    cfg = TrainConfig(num_envs=8, batch_size=64, utd=2.0, num_cycles=4, warmup_steps=0, eval_every=2,
                      eval_episodes=8, checkpoint_every=2, replay=ReplayConfig(size=2000),
                      ddpg=DDPGConfig(hidden=(32, 32)))
    trainer = make_train(env, cfg, goal_hook=_hgg_hook(env, cfg.num_envs))
    state, rows = train(trainer, jax.random.PRNGKey(9), run_dir=tmp_path, progress=False)
    assert trainer.cycle._cache_size() == 1
    assert int(state.goals.inserted) > 0 and int(state.goals.count) > 0  # the pool saw the episodes
    assert "goal_fallback" in rows[0] and rows[0]["goal_fallback"] == 4  # empty pool: every target falls back
    assert rows[-1]["goal_fallback"] < 4  # later cycles match pool trajectories
    restored = ckpt.CheckpointStore(tmp_path / "checkpoints", trainer).restore_latest()
    _assert_trees_equal(restored.goals, state.goals)


@pytest.mark.slow
def test_sigkilled_cli_run_resumes_to_the_uninterrupted_result(tmp_path):
    """A real kill -9 of experiments/train.py mid-run, then --resume: same policy and log as a clean run."""
    import os
    import signal
    import subprocess
    import sys
    from pathlib import Path

    script = Path(__file__).resolve().parents[2] / "experiments" / "train.py"
    common = [sys.executable, str(script), "cpu", "--task", "Point", "--episode-steps", "25", "--num-envs", "16",
              "--batch-size", "128", "--utd", "16", "--num-cycles", "60", "--warmup-steps", "800",
              "--eval-every", "10", "--eval-episodes", "50", "--checkpoint-every", "5", "--ddpg.hidden", "64", "64",
              "--no-progress", "--out", str(tmp_path)]
    subprocess.run(common + ["--run-name", "clean"], check=True, capture_output=True)
    proc = subprocess.Popen(common + ["--run-name", "killed"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    ckpts = tmp_path / "killed" / "checkpoints"
    deadline = time.time() + 300
    while time.time() < deadline:
        done = [int(p.name) for p in ckpts.glob("*") if p.name.isdigit()] if ckpts.exists() else []
        if done and max(done) >= 15:
            break
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert not (tmp_path / "killed" / "final_policy").exists(), "the run finished before the kill"
    subprocess.run(common + ["--run-name", "killed", "--resume"], check=True, capture_output=True)
    for name in ("final_policy/policy.msgpack", "best_policy/policy.msgpack"):
        assert (tmp_path / "clean" / name).read_bytes() == (tmp_path / "killed" / name).read_bytes(), name
    assert _rows(tmp_path / "clean") == _rows(tmp_path / "killed")


@pytest.mark.heavy
def test_train_cli_with_hgg_logs_the_curriculum(tmp_path):
    """experiments/train.py --algo hgg: the HGG hook runs in the cycle and its metrics are logged."""
    import json

    from mpchgg_jax.cli import train as train_cli

    run = train_cli.main(["cpu", "--task", "Point", "--algo", "hgg", "--episode-steps", "10", "--num-envs", "8",
                          "--batch-size", "64", "--utd", "2", "--num-cycles", "3", "--eval-every", "3",
                          "--eval-episodes", "8", "--warmup-steps", "0", "--ddpg.hidden", "32", "32",
                          "--hgg.pool-size", "16", "--hgg.num-targets", "4", "--no-progress", "--out", str(tmp_path)])
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert len(rows) == 3 and all("goal_distance" in r and "goal_pool_count" in r for r in rows)
    assert rows[0]["goal_num_fallback"] == 4  # the empty pool falls back for every target


@pytest.mark.heavy
def test_train_cli_resume_takes_the_saved_settings_and_extends_the_run(tmp_path):
    """--resume with only the run folder named: the saved args.json supplies every setting (here a
    non-default task, algo and network), a given --num-cycles extends the run, args.json keeps the
    start's arguments, and a flag the checkpoint cannot take is refused naming the difference."""
    import json

    from mpchgg_jax.cli import train as train_cli

    where = ["--out", str(tmp_path), "--run-name", "r", "--no-progress"]
    run = train_cli.main(["cpu", "--task", "Point", "--algo", "hgg", "--episode-steps", "10", "--num-envs", "8",
                          "--batch-size", "64", "--utd", "2", "--num-cycles", "2", "--eval-every", "2",
                          "--eval-episodes", "8", "--warmup-steps", "0", "--checkpoint-every", "1",
                          "--ddpg.hidden", "32", "32", "--hgg.pool-size", "16", "--hgg.num-targets", "4"] + where)
    started = (run / "args.json").read_text()
    assert train_cli.main(["--resume", "--num-cycles", "3"] + where) == run
    rows = [json.loads(line) for line in (run / "metrics.jsonl").read_text().splitlines()]
    assert [r["cycle"] for r in rows] == [1, 2, 3]
    assert all("goal_distance" in r for r in rows)  # still HGG, as saved
    assert json.loads((run / "config.json").read_text())["train"]["num_cycles"] == 3
    assert (run / "args.json").read_text() == started
    with pytest.raises(ValueError, match="hidden"):
        train_cli.main(["--resume", "--num-cycles", "4", "--ddpg.hidden", "16", "16"] + where)
    with pytest.raises(ValueError, match="nothing to resume"):
        train_cli.main(["--resume", "--out", str(tmp_path), "--run-name", "never-started", "--task", "Point"])
    assert not (tmp_path / "never-started").exists()
    with pytest.raises(ValueError, match="already holds a run"):  # starting again over a run
        train_cli.main(["cpu", "--task", "Point"] + where)
    assert (run / "args.json").read_text() == started


@pytest.mark.heavy
def test_compile_ahead_compiles_cycle_and_evaluation_once_and_changes_nothing(caplog):
    """compile_ahead compiles the cycle and the test evaluation before the first cycle, in two
    threads; the loop's calls then find those executables (no second compile), and the run is the
    one without it."""
    trainer = make_train(ENV, CFG.replace(num_envs=8, num_cycles=2, eval_every=1, eval_episodes=8,
                                          warmup_steps=0, ddpg=DDPGConfig(hidden=(16,))))
    # the global setting (the context manager's is thread-local, and the compiles run in threads)
    jax.config.update("jax_log_compiles", True)
    try:
        with caplog.at_level("WARNING"):
            _, ahead = train(trainer, jax.random.PRNGKey(3), progress=False, compile_ahead=True)
    finally:
        jax.config.update("jax_log_compiles", False)
    compiles = [(r.getMessage(), r.threadName) for r in caplog.records if r.getMessage().startswith("Compiling ")]
    for name in ("cycle", "evaluate"):
        # once, and in a helper thread (ahead of the loop), not again by the loop's call
        threads = [t for m, t in compiles if m.startswith(f"Compiling jit({name})")]
        assert len(threads) == 1 and threads[0] != "MainThread", (name, compiles)
    _, plain = train(trainer, jax.random.PRNGKey(3), progress=False, compile_ahead=False)
    drop = lambda rows: [{k: v for k, v in r.items() if k not in _TIMING} for r in rows]
    assert drop(ahead) == drop(plain)
