"""Heavy tier: the Ray Tune sweep backend against the local one. A sweep cut into one-setting
trials and run on a local two-CPU Ray instance (bound to 127.0.0.1 only) gives the rows of the
same sweep run locally as one group."""


import pytest

ray = pytest.importorskip("ray", reason='Ray Tune is an optional extra: pip install -e ".[sweep]"')
pytest.importorskip("ray.tune", reason='Ray Tune is an optional extra: pip install -e ".[sweep]"')

from mpchgg_jax.cli import sweep as sweep_cli  # noqa: E402  (after the optional extra's importorskip)

pytestmark = pytest.mark.heavy

SMALL = ["--task", "Point", "--num-envs", "8", "--batch-size", "64", "--utd", "1",
         "--num-cycles", "2", "--warmup-steps", "0", "--eval-every", "1",
         "--eval-episodes", "16", "--replay.size", "2000", "--ddpg.hidden", "8", "8",
         "--seeds", "2", "--no-plots"]
# ε = 1 acts at random while training, ε = 0 follows the policy (plus noise); a goal counts as
# reached within 0.25 m, so that success rates are fractions that tell runs apart, not all zero.
GRID = ["--grid", "ddpg.random_eps=0.0,1.0", "env.distance_threshold=0.25", "env.episode_steps=12"]
CURVES = ("train_success", "eval_success", "eval_collision_rate")


@pytest.fixture(scope="module")
def loopback_ray():
    """A local Ray instance of two CPUs, every server on 127.0.0.1 only, no dashboard.

    On Linux Ray swaps a loopback node address for the machine's routable one, and its servers
    then listen on every interface, unless its cluster mode is off: off here (the setting's name
    says Windows and macOS; it is read by this process and by the Ray processes it starts)."""
    from ray._private import ray_constants

    if ray.is_initialized():
        ray.shutdown()
    mp = pytest.MonkeyPatch()
    mp.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
    mp.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)
    try:
        for attempt in (1, 2):  # Ray gives its raylet 30 s to register: a loaded machine can miss that once
            try:
                ray.init(address="local", num_cpus=2, include_dashboard=False, log_to_driver=False,
                         _node_ip_address="127.0.0.1")
                break
            except Exception as e:
                ray.shutdown()
                if attempt == 2 or "timed out during startup" not in str(e):
                    raise
        yield
    finally:
        ray.shutdown()
        mp.undo()


def test_ray_one_setting_trials_equal_the_local_group(loopback_ray, tmp_path):
    """Two settings × two seeds: two Ray trials of one setting each (run at once), against one local
    group of both. The group and the trials are different programs (vmap over 4 runs, over 2), so
    this holds as long as no success flag flips on float rounding: the rows must be equal. The two
    settings' rows differ, so rows that a trial mixed up or dropped fail."""
    assert [n["NodeManagerAddress"] for n in ray.nodes()] == ["127.0.0.1"]
    psutil = pytest.importorskip("psutil")  # a dependency of Ray
    mine = {p.pid for p in psutil.Process().children(recursive=True)}
    listening = [c.laddr for c in psutil.net_connections("inet") if c.status == psutil.CONN_LISTEN and c.pid in mine]
    assert listening and all(a.ip in ("127.0.0.1", "::ffff:127.0.0.1") for a in listening), listening

    local = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=["--out", str(tmp_path / "local")]
                                                   + GRID + SMALL), log=lambda s: None)
    assert len(list((tmp_path / "local" / "groups").glob("*.json"))) == 1
    key = lambda t: (t["setting"], t["seed"])
    by_local = {key(t): t for t in local["trials"]}
    rows = lambda s: [by_local[s, r][c] for r in (0, 1) for c in CURVES]
    assert rows(0) != rows(1), (rows(0), rows(1))
    assert any(x > 0 for r in (0, 1) for x in by_local[0, r]["train_success"] + by_local[1, r]["train_success"])

    logs = []
    ray_res = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=[
        "--backend", "ray", "--settings-per-trial", "1", "--out", str(tmp_path / "ray")] + GRID + SMALL),
        log=logs.append)
    assert ray.is_initialized()  # an instance the sweep did not start is left running
    assert any("2 trial(s)" in m for m in logs), logs
    assert len(list((tmp_path / "ray" / "groups").glob("*.json"))) == 2
    assert len(ray_res["trials"]) == len(local["trials"]) == 4
    by_ray = {key(t): t for t in ray_res["trials"]}
    assert set(by_ray) == set(by_local)
    for k, a in by_ray.items():
        b = by_local[k]
        assert a["status"] == b["status"] == "ok", (k, a, b)
        for curve in CURVES:
            assert a[curve] == b[curve], (k, curve, a[curve], b[curve])
        assert len(a["eval_success"]) == 2 and len(a["train_success"]) == 2
    assert [r["mean"] for r in ray_res["summary"]] == [r["mean"] for r in local["summary"]]
