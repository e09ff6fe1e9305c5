"""The Ray Tune sweep backend on a local two-worker Ray instance: results come back per trial, a
failing trial is reported while the rest continue, a restarted sweep skips finished trials (on
either backend), spec errors stop the sweep before Ray starts."""

import sys

import numpy as np
import pytest

ray = pytest.importorskip("ray", reason='Ray Tune is an optional extra: pip install -e ".[sweep]"')
pytest.importorskip("ray.tune", reason='Ray Tune is an optional extra: pip install -e ".[sweep]"')

from mpchgg_jax.cli import sweep as sweep_cli  # noqa: E402  (after the optional extra's importorskip)
from mpchgg_jax.sweeps import ray_backend as tune_backend  # noqa: E402  (after the optional extra's importorskip)

pytestmark = pytest.mark.heavy  # Ray start-up and sweeps through the command line

TINY = ["--num-envs", "8", "--batch-size", "64", "--utd", "1", "--num-cycles", "2",
        "--warmup-steps", "0", "--eval-every", "2", "--eval-episodes", "8",
        "--replay.size", "2000", "--ddpg.hidden", "8", "8", "--seeds", "2", "--no-plots"]


@pytest.fixture(scope="module")
def local_ray():
    """Two CPUs: two trials at a time (one CPU each)."""
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    # Test-module functions are not importable in the workers: ship them by value.
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])
    yield
    ray.shutdown()


def _square_or_raise(x):
    if x == "boom":
        raise ValueError("injected trial failure")
    return {"square": x * x}


@pytest.mark.slow  # ~14 s of Tune start-up; the CLI test below covers the same path
def test_trials_report_results_and_a_failure(local_ray, tmp_path):
    seen = {}
    tune_backend.run_trials([3, "boom", 5], _square_or_raise, on_done=lambda i, r, e: seen.__setitem__(i, (r, e)),
                            storage_path=tmp_path, log=lambda s: None)
    assert seen[0] == ({"square": 9}, None) and seen[2] == ({"square": 25}, None)
    assert seen[1][0] is None and "ValueError" in seen[1][1] and "injected trial failure" in seen[1][1], seen[1]
    assert ray.is_initialized()  # an instance it did not start is left running


def test_cli_spec_error_before_ray(local_ray, tmp_path, capsys):
    from mpchgg_jax.cli import run_command

    assert run_command("sweep", ["--backend", "ray", "--grid", "ddpg.gama=0.9", "--out", str(tmp_path)] + TINY) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("error: ") and "ddpg.gama" in err[-1]
    assert not (tmp_path / "groups").exists()


class _FailingFactory(sweep_cli.sw.EnvFactory):
    """An env factory whose env for episode_steps 11 raises when built, i.e. in the worker: the
    settings check up front passes it (bad settings never reach Ray)."""

    def __call__(self, env_overrides, cfg):
        if env_overrides.get("episode_steps") == 11:
            raise ValueError("injected failure building the env of episode_steps 11")
        return super().__call__(env_overrides, cfg)


def test_cli_ray_sweep_failure_and_restart(local_ray, tmp_path, monkeypatch):
    # Two trials at once: episode_steps 10 (fine; actor lr 1e30 diverges) and 11 (its env raises in the worker).
    monkeypatch.setattr(sweep_cli.sw, "EnvFactory", _FailingFactory)
    argv = ["--backend", "ray", "--out", str(tmp_path),
            "--grid", "env.episode_steps=10,11", "ddpg.actor_lr=1e-3,1e30"] + TINY
    logs = []
    res = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=argv), log=logs.append)
    by = {(t["setting"], t["seed"]): t for t in res["trials"]}
    assert by[0, 0]["status"] == by[0, 1]["status"] == "ok" and by[0, 0]["final_success"] is not None
    assert by[1, 0]["status"] == "diverged"
    assert by[2, 0]["status"] == by[3, 1]["status"] == "failed" and "episode_steps" in by[2, 0]["error"]
    assert len(list((tmp_path / "groups").glob("*.json"))) == 1  # failed trials are not recorded as done
    assert (tmp_path / "results.json").stat().st_size > 0 and "± " in (tmp_path / "table.md").read_text()

    # Restart on the local backend: the finished trial is skipped, the failed one retried.
    logs.clear()
    again = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=argv[2:] + ["--backend", "local"]),
                                log=logs.append)
    assert sum("skipped" in m for m in logs) == 1 and sum("FAILED" in m for m in logs) == 1, logs
    assert again["trials"][:4] == res["trials"][:4]


@pytest.mark.slow
def test_cli_ray_chunks_equal_the_local_group(local_ray, tmp_path):
    """One setting per trial (two trials of one group, run at once) gives the rows of the local, unchunked group."""
    grid = ["--grid", "ddpg.gamma=0.9,0.98", "env.episode_steps=10"] + TINY
    ray_res = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=[
        "--backend", "ray", "--settings-per-trial", "1", "--out", str(tmp_path / "ray")] + grid), log=lambda s: None)
    local = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=["--out", str(tmp_path / "local")] + grid),
                                log=lambda s: None)
    assert len(list((tmp_path / "ray" / "groups").glob("*.json"))) == 2
    for a, b in zip(ray_res["trials"], local["trials"]):
        assert (a["setting"], a["seed"], a["status"]) == (b["setting"], b["seed"], b["status"])
        np.testing.assert_allclose(a["train_success"], b["train_success"], atol=1e-6)
