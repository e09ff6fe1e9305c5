"""`mpchgg train --distributed`: one run over 2 CPU processes on 127.0.0.1 (Gloo collectives).

The 2-process run must reproduce the 1-process run of the same global batch (8 envs, batch 64,
HGG) cycle by cycle and in its final policy, up to the summation order of the all-reduced
gradients; it must resume on 2 processes; and a killed process must stop the other with an error
well within 60 s, never hang it. The settings parts (SLURM and JAX variables) run in the default tier.
"""

from __future__ import annotations

import atexit
import json
import os
import shutil
import socket
import subprocess
import sys
import tempfile
import textwrap
import time
from pathlib import Path

import pytest

from mpchgg_jax.runtime.distributed import DistributedConfig, DistributedError, first_host, slurm_port

distributed = [pytest.mark.heavy, pytest.mark.distributed]  # the multi-process tests

# A small HGG run: 1 update per cycle (utd 0.8 · 80 steps / batch 64), so a cycle's losses are one
# update's. Only --num-cycles, --eval-every and --checkpoint-every differ between the runs below:
# host-loop settings, so every run compiles the same programs (the session's compile cache serves
# the later ones).
FLAGS = ["train", "cpu", "--task", "Point", "--episode-steps", "10", "--num-envs", "8", "--batch-size", "64",
         "--utd", "0.8", "--warmup-steps", "0", "--eval-episodes", "8", "--replay.size", "2000",
         "--ddpg.hidden", "16", "16", "--algo", "hgg", "--no-progress"]
CYCLES = 3


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _child_env() -> dict:
    env = dict(os.environ, JAX_PLATFORMS="cpu", PYTHONUNBUFFERED="1")
    env.pop("XLA_FLAGS", None)  # one CPU device per process
    for name in list(env):
        if name.startswith(("SLURM_", "JAX_COORDINATOR", "JAX_NUM_PROCESSES", "JAX_PROCESS_ID")):
            del env[name]
    return env


def _cluster_flags(port: int, rank: int, heartbeat: int = 10) -> list[str]:
    return ["--distributed", "--cluster.coordinator", f"127.0.0.1:{port}", "--cluster.num-processes", "2",
            "--cluster.process-id", str(rank), "--cluster.heartbeat-timeout-s", str(heartbeat)]


def _folder(prefix: str) -> Path:
    path = Path(tempfile.mkdtemp(prefix=prefix))
    atexit.register(shutil.rmtree, path, True)
    return path


# The two runs to compare start as the session begins (conftest's BACKGROUND), beside other tests.
_REFERENCE = _folder("mpchgg-dist-ref-")
_TWO = _folder("mpchgg-dist-two-")


def _reference_command():
    argv = [sys.executable, "-m", "mpchgg_jax", *FLAGS, "--num-cycles", str(CYCLES), "--eval-every", "1",
            "--checkpoint-every", "1", "--out", str(_REFERENCE), "--run-name", "run"]
    return argv, _child_env()


# Two processes for 2 cycles, then both resume to 3 cycles: the launcher prints each leg's seconds.
LAUNCH = textwrap.dedent("""
    import json, socket, subprocess, sys, time
    flags, out, cycles = json.loads(sys.argv[1]), sys.argv[2], int(sys.argv[3])

    def port():
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]

    legs = []
    for n, extra in ((cycles - 1, []), (cycles, ["--resume"])):
        p, t0 = port(), time.perf_counter()
        procs = [subprocess.Popen([sys.executable, "-m", "mpchgg_jax", *flags, "--num-cycles", str(n),
                                   "--eval-every", "1", "--checkpoint-every", "1", "--out", out, "--run-name", "run",
                                   "--distributed", "--cluster.coordinator", f"127.0.0.1:{p}",
                                   "--cluster.num-processes", "2", "--cluster.process-id", str(r), *extra],
                                  stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True) for r in range(2)]
        outs = [q.communicate(timeout=600)[0] for q in procs]
        legs.append({"seconds": time.perf_counter() - t0, "returncodes": [q.returncode for q in procs],
                     "outputs": [o[-3000:] for o in outs]})
    print("RESULT" + json.dumps(legs))
""")


def _two_process_command():
    return [sys.executable, "-c", LAUNCH, json.dumps(FLAGS), str(_TWO), str(CYCLES)], _child_env()


BACKGROUND = {"reference_run": _reference_command, "two_process_run": _two_process_command}


@pytest.fixture(scope="module")
def reference_run(background):
    t0 = time.perf_counter()
    proc = background.result("reference_run", _reference_command, timeout=600)
    assert proc.returncode == 0, proc.stderr[-3000:]
    print(f"1-process run: collected after {time.perf_counter() - t0:.1f} s")
    return _REFERENCE / "run"


@pytest.fixture(scope="module")
def two_process_run(background):
    proc = background.result("two_process_run", _two_process_command, timeout=900)
    assert proc.returncode == 0, proc.stderr[-3000:]
    legs = json.loads([x for x in proc.stdout.splitlines() if x.startswith("RESULT")][-1][len("RESULT"):])
    for leg in legs:
        assert leg["returncodes"] == [0, 0], "\n".join(leg["outputs"])
    print("2-process legs (s): " + ", ".join(f"{leg['seconds']:.1f}" for leg in legs))
    return _TWO / "run", legs


def _rows(run_dir: Path) -> list[dict]:
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines() if line.strip()]


def _weights(policy_dir: Path):
    import flax.serialization
    import numpy as np
    tree = flax.serialization.msgpack_restore((policy_dir / "policy.msgpack").read_bytes())
    import jax
    return {jax.tree_util.keystr(p): np.asarray(x) for p, x in jax.tree_util.tree_flatten_with_path(tree)[0]}


_HOST_TIMES = {"wall_s", "env_steps_per_s", "updates_per_s"}


@pytest.mark.heavy
@pytest.mark.distributed
def test_two_processes_equal_one_process(reference_run, two_process_run):
    import numpy as np
    two_dir, _ = two_process_run
    one, two = _rows(reference_run), _rows(two_dir)
    # process 0 alone logs: one row per cycle, the resumed leg continuing the first one's
    assert [r["cycle"] for r in one] == [r["cycle"] for r in two] == list(range(1, CYCLES + 1))
    worst = 0.0
    for a, b in zip(one, two):
        assert set(a) == set(b)
        for name in sorted(set(a) - _HOST_TIMES):
            x, y = a[name], b[name]
            if isinstance(x, int) or name.startswith(("train_success", "eval_success", "eval_collision")) \
                    or name in ("goal_pool_count", "goal_num_fallback"):
                assert x == y, (a["cycle"], name, x, y)  # counts and fractions of episodes: exact
            else:
                assert y == pytest.approx(x, rel=1e-4, abs=1e-5), (a["cycle"], name, x, y)
                worst = max(worst, abs(x - y))
    w1, w2 = _weights(reference_run / "final_policy"), _weights(two_dir / "final_policy")
    assert w1.keys() == w2.keys()
    param_diff = max(float(np.max(np.abs(w1[k] - w2[k]))) for k in w1)
    assert param_diff < 1e-5, param_diff
    print(f"max |1-process − 2-process|: metrics {worst:.3g}, final policy parameters {param_diff:.3g}")


@pytest.mark.heavy
@pytest.mark.distributed
def test_two_process_run_resumed_and_checkpointed_by_both(two_process_run):
    two_dir, _ = two_process_run
    config = json.loads((two_dir / "config.json").read_text())
    assert [r["first_cycle"] for r in config["resumes"]] == [CYCLES]
    # each process wrote its own half of the buffer into the shared checkpoint
    parts = sorted(p.name for p in (two_dir / "checkpoints" / str(CYCLES) / "state").glob("ocdbt.process_*"))
    assert parts == ["ocdbt.process_0", "ocdbt.process_1"]
    assert json.loads((two_dir / "args.json").read_text())["cluster"]["process_id"] is None  # no rank saved


@pytest.mark.heavy
@pytest.mark.distributed
def test_resume_on_another_process_count_is_refused(two_process_run, tmp_path):
    two_dir, _ = two_process_run
    copy = tmp_path / "run"
    shutil.copytree(two_dir, copy)
    proc = subprocess.run([sys.executable, "-m", "mpchgg_jax", "train", "--resume", "--out", str(tmp_path),
                           "--run-name", "run", "--no-distributed", "--num-cycles", str(CYCLES + 1)],
                          capture_output=True, text=True, env=_child_env(), timeout=300)
    assert proc.returncode != 0
    assert "num_processes" in proc.stderr, proc.stderr[-2000:]


@pytest.mark.heavy
@pytest.mark.distributed
@pytest.mark.parametrize("victim", [1, 0])
def test_a_killed_process_stops_the_other(victim, tmp_path, reference_run, two_process_run):
    """Kill one process mid-training (process 0 holds the coordinator): the other ends with an error
    within 60 s. (After the equality runs, whose compiled programs the session's cache holds.)"""
    port = _free_port()
    logs = [open(tmp_path / f"p{r}.log", "w+") for r in range(2)]
    argv = [sys.executable, "-m", "mpchgg_jax", *FLAGS, "--num-cycles", "100000", "--eval-every", "100000",
            "--checkpoint-every", "100000", "--out", str(tmp_path), "--run-name", "run"]
    procs = [subprocess.Popen(argv + _cluster_flags(port, r), stdout=logs[r], stderr=subprocess.STDOUT,
                              env=_child_env()) for r in range(2)]
    try:
        metrics = tmp_path / "run" / "metrics.jsonl"
        deadline = time.monotonic() + 300
        while not (metrics.exists() and metrics.read_text().count("\n") >= 2):  # in the loop: 2 cycles done
            assert all(p.poll() is None for p in procs), [open(f.name).read()[-2000:] for f in logs]
            assert time.monotonic() < deadline, "the 2-process run did not reach its second cycle"
            time.sleep(0.2)
        survivor = procs[1 - victim]
        procs[victim].kill()
        t0 = time.monotonic()
        try:
            code = survivor.wait(timeout=60)
        except subprocess.TimeoutExpired:
            pytest.fail(f"process {1 - victim} still running 60 s after process {victim} was killed")
        stopped = time.monotonic() - t0
        text = open(logs[1 - victim].name).read()
        assert code != 0
        message = [line for line in text.splitlines() if "most likely because another process died" in line
                   or "another task died" in line]
        assert message, text[-3000:]
        print(f"killed process {victim}: process {1 - victim} stopped after {stopped:.1f} s (exit {code}): "
              f"{message[0][:300]}")
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait()
        for f in logs:
            f.close()


# Settings (default tier) -------------------------------------------------------------------------

def test_settings_from_slurm_variables():
    env = {"SLURM_NTASKS": "4", "SLURM_PROCID": "3", "SLURM_JOB_ID": "4100",
           "SLURM_STEP_NODELIST": "gpu[07-08,11]", "SLURM_NODELIST": "other01"}
    cfg = DistributedConfig.from_env(env)
    assert (cfg.coordinator, cfg.num_processes, cfg.process_id) == ("gpu07:61444", 4, 3)
    # flags over the environment; JAX's variables over SLURM's
    cfg = DistributedConfig.from_env(dict(env, JAX_PROCESS_ID="1", JAX_COORDINATOR_PORT="5000"), num_processes=2)
    assert (cfg.coordinator, cfg.num_processes, cfg.process_id) == ("gpu07:5000", 2, 1)


def test_settings_from_jax_variables():
    env = {"JAX_COORDINATOR_ADDRESS": "10.0.0.5:1234", "JAX_NUM_PROCESSES": "2", "JAX_PROCESS_ID": "0",
           "JAX_LOCAL_DEVICE_IDS": "0,1"}
    cfg = DistributedConfig.from_env(env)
    assert (cfg.coordinator, cfg.num_processes, cfg.process_id, cfg.local_device_ids) == ("10.0.0.5:1234", 2, 0, (0, 1))


@pytest.mark.parametrize("nodes, host", [("node001", "node001"), ("node001,host2", "node001"),
                                         ("node[001-015],host2", "node001"), ("node[007,009-015]", "node007"),
                                         ("a-b[3-4]", "a-b3")])
def test_first_host_of_a_slurm_node_list(nodes, host):
    assert first_host(nodes) == host


def test_missing_settings_are_named():
    with pytest.raises(DistributedError, match="coordinator, num_processes, process_id"):
        DistributedConfig.from_env({})
    with pytest.raises(ValueError, match="process_id 2 must be below num_processes 2"):
        DistributedConfig(num_processes=2, process_id=2)
    with pytest.raises(ValueError, match="host:port"):
        DistributedConfig(coordinator="nohost")
    assert slurm_port({}) == 61440
