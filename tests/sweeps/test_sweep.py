"""Sweeps: spec errors before any compile, grouping by shape, the CLI (table, JSON, plots, a
diverged trial, a failing group, restart skips finished groups), vmapped run = lone run."""

import json

import jax
import numpy as np
import pytest

from mpchgg_jax.cli import sweep as sweep_cli
from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.sweeps import learner as sw

BASE = TrainConfig(num_envs=8, batch_size=64, utd=1.0, num_cycles=2, warmup_steps=0, eval_every=2,
                   eval_episodes=8, replay=ReplayConfig(size=2000), ddpg=DDPGConfig(hidden=(8, 8)))
TINY = ["--num-envs", "8", "--batch-size", "64", "--utd", "1", "--num-cycles", "2",
        "--warmup-steps", "0", "--eval-every", "2", "--eval-episodes", "8",
        "--replay.size", "2000", "--ddpg.hidden", "8", "8", "--seeds", "2"]


@pytest.mark.parametrize("entry, words", [
    ("ddpg.gama=0.9", ["ddpg.gama", "gama"]),
    ("learning_rate=1e-3", ["learning_rate"]),
    ("ddpg.gamma=abc", ["ddpg.gamma", "abc"]),
    ("num_envs=3.5", ["num_envs", "3.5"]),
    ("ddpg.hidden=64xq", ["ddpg.hidden"]),
    ("replay.priority=best", ["replay.priority"]),
    ("ddpg=1", ["ddpg"]),
])
def test_bad_keys_and_types_name_the_key(entry, words):
    with pytest.raises(sw.SweepSpecError) as e:
        sw.parse_grid([entry])
    assert all(w in str(e.value) for w in words), str(e.value)


def test_invalid_value_is_caught_by_the_config_before_compiling():
    settings = sw.grid_settings(sw.parse_grid(["ddpg.gamma=0.9,1.0"]))
    with pytest.raises(sw.SweepSpecError, match="gamma"):
        sw.plan(BASE, settings)


def test_values_group_together_and_shapes_apart():
    grid = sw.parse_grid(["ddpg.hidden=8x8,16x16", "ddpg.gamma=0.9,0.98", "ddpg.actor_lr=1e-3,3e-4",
                          "ddpg.eta=-1,-4", "env.episode_steps=10"])
    assert grid["ddpg.hidden"] == [(8, 8), (16, 16)] and grid["ddpg.eta"] == [-1.0, -4.0]
    groups = sw.plan(BASE, sw.grid_settings(grid))
    assert len(groups) == 2 and [len(g.settings) for g in groups] == [8, 8]
    assert {g.cfg.ddpg.hidden for g in groups} == {(8, 8), (16, 16)}
    assert all(g.env_overrides == {"episode_steps": 10} for g in groups)
    assert all(g.cfg.ddpg.gamma == BASE.ddpg.gamma for g in groups)  # vmapped keys stay per setting
    hyper = sw.stack_hyper(list(groups[0].configs), repeats=3)
    assert hyper.gamma.shape == (24,) and float(hyper.gamma[0]) == pytest.approx(0.9)
    assert float(hyper.q_min[0]) == pytest.approx(-1.0 / 0.1)


def test_groups_split_into_trials_of_at_most_n_settings():
    groups = sw.plan(BASE, sw.grid_settings(sw.parse_grid(["ddpg.hidden=8x8,16x16", "ddpg.gamma=0.9,0.95,0.98"])))
    chunks = sw.split_groups(groups, 2)
    assert [c.settings for c in chunks] == [(0, 1), (2,), (3, 4), (5,)]
    assert all(c.static == g.static for c, g in zip(chunks, [groups[0]] * 2 + [groups[1]] * 2))
    assert [c.configs[0].ddpg.gamma for c in chunks] == [0.9, 0.98, 0.9, 0.98]
    settings = sw.grid_settings(sw.parse_grid(["ddpg.gamma=0.9,0.9"]))  # equal settings, distinct trials
    assert len({c.fingerprint([0], settings) for c in sw.split_groups(sw.plan(BASE, settings), 1)}) == 2
    assert sw.split_groups(groups, 0) == groups
    with pytest.raises(sw.SweepSpecError):
        sw.split_groups(groups, -1)


def test_random_search_draws_typed_values_in_range():
    space = sw.parse_random(["ddpg.actor_lr=log:1e-4:1e-2", "num_envs=choice:8,16", "ddpg.polyak_span=int:5:10"])
    settings = sw.random_settings(jax.random.PRNGKey(0), space, 20)
    assert all(1e-4 <= s["ddpg.actor_lr"] <= 1e-2 and s["num_envs"] in (8, 16) and 5 <= s["ddpg.polyak_span"] <= 10
               and isinstance(s["ddpg.polyak_span"], int) for s in settings)
    assert settings == sw.random_settings(jax.random.PRNGKey(0), space, 20)
    # Drawn, not pinned: the 20 draws spread over each range (log-uniform: over the decades).
    lr = np.log10([s["ddpg.actor_lr"] for s in settings])
    assert lr.max() - lr.min() > 1.0 and len(set(lr)) == 20
    assert {s["num_envs"] for s in settings} == {8, 16}
    assert len({s["ddpg.polyak_span"] for s in settings}) >= 4
    assert settings != sw.random_settings(jax.random.PRNGKey(1), space, 20)
    with pytest.raises(sw.SweepSpecError, match="num_envs"):
        sw.parse_random(["num_envs=log:1:4"])


def test_cli_spec_error_exits_before_compiling(tmp_path, capsys):
    from mpchgg_jax.cli import run_command

    with pytest.raises(sw.SweepSpecError, match="ddpg.gama"):  # the library refuses it ...
        sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=["--grid", "ddpg.gama=0.9", "--out",
                                                                     str(tmp_path)] + TINY))
    # ... and the command line says so in one line with the usage exit status
    assert run_command("sweep", ["--grid", "ddpg.gama=0.9", "--out", str(tmp_path)] + TINY) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and "ddpg.gama" in err[-1]
    assert not (tmp_path / "groups").exists()


@pytest.mark.heavy
def test_cli_sweep_table_json_plots_failures_and_restart(tmp_path, monkeypatch):
    real = sw.make_group_run
    calls = []

    def flaky(env, cfg, goal_hook=None):
        calls.append(cfg.ddpg.hidden)
        if cfg.ddpg.hidden == (4, 4):
            raise RuntimeError("injected group failure")
        return real(env, cfg, goal_hook)

    monkeypatch.setattr(sw, "make_group_run", flaky)
    argv = ["--grid", "ddpg.hidden=8x8,4x4", "ddpg.actor_lr=1e-3,1e30", "--out", str(tmp_path)] + TINY
    res = sweep_cli.main(argv)
    by = {(t["setting"], t["seed"]): t for t in res["trials"]}
    # settings: 0 (8x8, 1e-3), 1 (8x8, 1e30), 2 (4x4, 1e-3), 3 (4x4, 1e30)
    assert by[0, 0]["status"] == by[0, 1]["status"] == "ok"
    assert by[1, 0]["status"] == "diverged"  # lr 1e30: non-finite losses, reported, others unaffected
    assert by[2, 0]["status"] == "failed" and "injected" in by[2, 0]["error"]
    summary = {r["setting"]: r for r in res["summary"]}
    assert summary[0]["ok"] == 2 and summary[0]["mean"] is not None and summary[1]["mean"] is None
    assert len(by[0, 0]["eval_success"]) == 1 and len(by[0, 0]["train_success"]) == 2
    for name in ("results.json", "table.md", "final_success.png", "curves.png"):
        assert (tmp_path / name).stat().st_size > 0, name
    # The file holds what the call returned; the table shows each setting's mean ± std of it.
    np.testing.assert_equal(json.loads((tmp_path / "results.json").read_text()), json.loads(json.dumps(res)))
    ok = [t["final_success"] for t in res["trials"] if t["setting"] == 0]
    assert summary[0]["mean"] == pytest.approx(np.mean(ok)) and summary[0]["std"] == pytest.approx(np.std(ok))
    table = (tmp_path / "table.md").read_text().splitlines()[2:]
    assert len(table) == 4 and table[0].endswith(f"| {summary[0]['mean']:.3f} ± {summary[0]['std']:.3f} | 2/2 |")
    for line, r in zip(table, res["summary"]):
        assert line.startswith(f"| {r['setting']} |") and line.endswith(f"| {r['ok']}/{r['runs']} |"), line
        assert ("failed" in line) == (r["mean"] is None), line
    assert len(list((tmp_path / "groups").glob("*.json"))) == 1  # the failed group is not recorded as done

    calls.clear()
    again = sweep_cli.main(argv)  # restart: the finished group is skipped, the failed one retried
    assert calls == [(4, 4)]
    assert again["trials"][:4] == res["trials"][:4]
    np.testing.assert_equal(again["summary"][0]["mean"], res["summary"][0]["mean"])


@pytest.mark.slow
def test_vmapped_run_equals_the_lone_run():
    env = make_point_env("Point", episode_steps=10)
    settings = sw.grid_settings(sw.parse_grid(["ddpg.gamma=0.9,0.98", "ddpg.noise_std=0.1,0.3"]))
    (group,) = sw.plan(BASE, settings)
    keys, hyper = sw.seed_keys([0, 1], 4), sw.stack_hyper(list(group.configs), 2)
    batched = sw.make_group_run(env, group.cfg)(keys, hyper)
    lone = jax.jit(sw.make_run(env, group.cfg))
    for n in (0, 5):
        one = lone(keys[n], jax.tree.map(lambda x: x[n], hyper))
        np.testing.assert_allclose(one.train.critic_loss, batched.train.critic_loss[n], rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(one.eval.final_distance, batched.eval.final_distance[n], rtol=1e-4, atol=1e-6)
    # Different settings on the same seed differ.
    assert float(batched.train.critic_loss[0, -1]) != float(batched.train.critic_loss[2, -1])


@pytest.mark.slow
def test_mpc_weight_gradients_reach_the_closed_loop_objective():
    from mpchgg_jax.envs.tasks import get_task
    from mpchgg_jax.mpc.config import MPCConfig

    spec = get_task("DynamicSquareObstacles")
    cfg = MPCConfig.from_task(spec)
    scen = sw.closed_loop_scenarios(jax.random.PRNGKey(0), spec, cfg, 4, 5)
    history, tuned, final, info = sw.tune_mpc_weights(cfg, scen, 5, cfg.cube_radius, iterations=3, lr=0.2)
    assert np.all(np.isfinite(history)) and final <= history[0] + 1e-6  # the best iterate is kept
    grid = np.asarray([[10.0, 0.01, 100.0, 0.1], [30.0, 0.01, 300.0, 0.1]], np.float32)
    values, _ = sw.sweep_mpc_weights(cfg, scen, 5, cfg.cube_radius, grid)
    assert values.shape == (2,) and float(values[0]) == pytest.approx(history[0], rel=1e-4)


def test_cli_ray_backend_without_ray_says_how_to_install(tmp_path, monkeypatch):
    from mpchgg_jax.sweeps import ray_backend as tune_backend
    monkeypatch.setattr(tune_backend, "available", lambda: False)
    with pytest.raises(sw.SweepSpecError, match=r"\.\[sweep\]"):
        sweep_cli.main(["--backend", "ray", "--grid", "ddpg.gamma=0.9", "--out", str(tmp_path)] + TINY)
    with pytest.raises(sw.SweepSpecError, match="ddpg.gama"):  # spec errors still come first
        sweep_cli.main(["--backend", "ray", "--grid", "ddpg.gama=0.9", "--out", str(tmp_path)] + TINY)


def test_sweep_keys_take_the_flag_spelling_too():
    """A key written as its command-line flag (ddpg.actor-lr) is the config field (ddpg.actor_lr)."""
    assert sw.parse_grid(["ddpg.actor-lr=1e-3,3e-4"]) == {"ddpg.actor_lr": [1e-3, 3e-4]}
    assert sw.parse_random(["ddpg.actor-lr=log:1e-4:1e-2"]) == {"ddpg.actor_lr": ("log", 1e-4, 1e-2)}
    with pytest.raises(sw.SweepSpecError, match="given twice"):
        sw.parse_grid(["ddpg.actor-lr=1e-3", "ddpg.actor_lr=3e-4"])
