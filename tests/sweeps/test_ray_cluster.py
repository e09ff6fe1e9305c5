"""The Ray sweep backend on a Ray cluster started apart from the sweep: `ray start --head` and one
worker node (`ray start --address`), every server of both on 127.0.0.1, the sweep connecting with
--ray-address host:port. One-CPU trials land on both nodes; the rows equal the local backend's; a
trial whose first run fails is run again (--ray-max-failures) and its result kept.

Keeping Ray on the loopback address: on Linux Ray swaps a loopback node address for the machine's
routable one (and some of its servers then listen on every interface) unless its cluster mode is
off (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0, as in test_heavy_ray.py); but with it off, `ray start
--address` refuses to add a worker node. The worker node is therefore started by `ray start` with
that one check of its command line lifted (_RAY_START below), everything else as the user's
`ray start --address=HEAD --node-ip-address=127.0.0.1` does it.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

ray = pytest.importorskip("ray", reason='Ray Tune is an optional extra: pip install -e ".[sweep]"')
pytest.importorskip("ray.tune", reason='Ray Tune is an optional extra: pip install -e ".[sweep]"')
psutil = pytest.importorskip("psutil")  # a dependency of Ray

from mpchgg_jax.cli import sweep as sweep_cli  # noqa: E402  (after the optional extra's importorskip)
from mpchgg_jax.sweeps import ray_backend as tune_backend  # noqa: E402  (after the optional extra's importorskip)

pytestmark = [pytest.mark.heavy, pytest.mark.distributed]

_RAY_START = textwrap.dedent("""
    import sys, types
    from ray._private import ray_constants
    from ray.scripts import scripts
    # `ray start --address` refuses worker nodes while cluster mode is off; only that check sees this
    cli = types.ModuleType("ray_constants")
    cli.__dict__.update(vars(ray_constants))
    cli.ENABLE_RAY_CLUSTER = True
    scripts.ray_constants = cli
    sys.argv = ["ray"] + sys.argv[1:]
    scripts.main()
""")

SMALL = ["--task", "Point", "--num-envs", "8", "--batch-size", "64", "--utd", "1",
         "--num-cycles", "2", "--warmup-steps", "0", "--eval-every", "1",
         "--eval-episodes", "16", "--replay.size", "2000", "--ddpg.hidden", "8", "8",
         "--seeds", "2", "--no-plots"]
GRID = ["--grid", "ddpg.random_eps=0.0,1.0", "env.distance_threshold=0.25", "env.episode_steps=12"]
CURVES = ("train_success", "eval_success", "eval_collision_rate")


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _cluster_processes(session_root: str) -> list:
    """The processes of the cluster under ``session_root`` (their command lines name it, or their
    parent's do), by id."""
    found = []
    for p in psutil.process_iter(["pid", "cmdline", "environ"]):
        try:
            cmd = " ".join(p.info["cmdline"] or [])
            env = p.info["environ"] or {}
        except (psutil.Error, TypeError):
            continue
        if session_root in cmd or env.get("RAY_TMPDIR") == session_root:
            found.append(p)
    return found


@pytest.fixture(scope="module")
def ray_cluster():
    """Head (1 CPU) + one worker node (1 CPU), started by `ray start`, on 127.0.0.1; yields the
    head's address. Stopped by killing its processes by id (`ray stop` would stop every Ray of the
    machine)."""
    if ray.is_initialized():
        ray.shutdown()
    root = tempfile.mkdtemp(prefix="rc-", dir="/tmp")  # short: Ray's socket paths have a length limit
    env = dict(os.environ, RAY_TMPDIR=root, RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER="0", RAY_USAGE_STATS_ENABLED="0")
    port = _free_port()
    address = f"127.0.0.1:{port}"
    mp = pytest.MonkeyPatch()
    try:
        subprocess.run(["ray", "start", "--head", "--node-ip-address=127.0.0.1", f"--port={port}", "--num-cpus=1",
                        "--include-dashboard=false", "--disable-usage-stats"], env=env, check=True,
                       capture_output=True, timeout=180)
        subprocess.run([sys.executable, "-c", _RAY_START, "start", f"--address={address}",
                        "--node-ip-address=127.0.0.1", "--num-cpus=1", "--disable-usage-stats"], env=env,
                       check=True, capture_output=True, timeout=180)
        # This process drives the sweeps: its Ray driver stays on loopback as well.
        from ray._private import ray_constants
        mp.setenv("RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER", "0")
        mp.setattr(ray_constants, "ENABLE_RAY_CLUSTER", False)
        yield address, root
    finally:
        if ray.is_initialized():
            ray.shutdown()
        mp.undo()
        for sig_kill in (False, True):
            procs = _cluster_processes(root)
            for p in procs:
                try:
                    p.kill() if sig_kill else p.terminate()
                except psutil.Error:
                    pass
            psutil.wait_procs(procs, timeout=10)


def test_cluster_is_two_nodes_on_loopback(ray_cluster):
    address, root = ray_cluster
    ray.init(address=address, log_to_driver=False)
    try:
        nodes = [n for n in ray.nodes() if n["Alive"]]
        assert [n["NodeManagerAddress"] for n in nodes] == ["127.0.0.1", "127.0.0.1"]
        assert ray.cluster_resources().get("CPU") == 2
    finally:
        ray.shutdown()
    pids = {p.pid for p in _cluster_processes(root)}
    listening = [c.laddr for c in psutil.net_connections("inet") if c.status == psutil.CONN_LISTEN and c.pid in pids]
    assert listening and all(a.ip in ("127.0.0.1", "::ffff:127.0.0.1") for a in listening), listening


def test_sweep_on_the_cluster_equals_the_local_backend(ray_cluster, tmp_path):
    """Two one-setting trials of one CPU each (so one per node, at once) against one local group."""
    address, _ = ray_cluster
    local = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=["--out", str(tmp_path / "local")]
                                                   + GRID + SMALL), log=lambda s: None)
    logs = []
    t0 = time.perf_counter()
    res = sweep_cli.run_sweep(sweep_cli.tyro.cli(sweep_cli.Args, args=[
        "--backend", "ray", "--ray-address", address, "--ray-cpus-per-trial", "1", "--settings-per-trial", "1",
        "--out", str(tmp_path / "ray")] + GRID + SMALL), log=logs.append)
    print(f"cluster sweep: {time.perf_counter() - t0:.1f} s")
    assert not ray.is_initialized()  # the sweep connected, and let go of the cluster at the end
    assert any("2 trial(s) on a cluster with 2 CPU" in m for m in logs), logs
    key = lambda t: (t["setting"], t["seed"])
    by_local, by_ray = {key(t): t for t in local["trials"]}, {key(t): t for t in res["trials"]}
    assert set(by_ray) == set(by_local) and len(by_ray) == 4
    assert [by_local[0, r]["train_success"] for r in (0, 1)] != [by_local[1, r]["train_success"] for r in (0, 1)]
    for k, a in by_ray.items():
        b = by_local[k]
        assert a["status"] == b["status"] == "ok", (k, a, b)
        for curve in CURVES:
            assert a[curve] == b[curve], (k, curve, a[curve], b[curve])
    assert [r["mean"] for r in res["summary"]] == [r["mean"] for r in local["summary"]]


def _fail_first_run(arg):
    """Trial function: its first run in a fresh marker folder dies (as a lost worker would end it),
    the next run returns the answer; records the node of every run."""
    import ray as ray_
    folder, x = arg
    runs = sorted(Path(folder).glob(f"{x}-run-*"))
    (Path(folder) / f"{x}-run-{len(runs)}").write_text(ray_.get_runtime_context().get_node_id())
    if not runs:
        os._exit(1)  # the worker process dies mid-trial
    return {"square": x * x}


def test_a_trial_whose_worker_dies_is_run_again(ray_cluster, tmp_path):
    address, _ = ray_cluster
    ray.cloudpickle.register_pickle_by_value(sys.modules[__name__])  # test functions ship by value
    marks = tmp_path / "marks"
    marks.mkdir()
    seen = {}
    tune_backend.run_trials([(str(marks), 3), (str(marks), 4)], _fail_first_run, address=address,
                            on_done=lambda i, r, e: seen.__setitem__(i, (r, e)), storage_path=tmp_path / "tune",
                            max_failures=1, ship_code=False, log=lambda s: None)
    assert seen == {0: ({"square": 9}, None), 1: ({"square": 16}, None)}, seen
    assert sorted(p.name for p in marks.iterdir()) == ["3-run-0", "3-run-1", "4-run-0", "4-run-1"]
    # without a retry, the same death is reported as the trial's failure
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    seen.clear()
    tune_backend.run_trials([(str(fresh), 5)], _fail_first_run, address=address,
                            on_done=lambda i, r, e: seen.__setitem__(i, (r, e)), storage_path=tmp_path / "tune2",
                            max_failures=0, ship_code=False, log=lambda s: None)
    assert seen[0][0] is None and seen[0][1], seen
