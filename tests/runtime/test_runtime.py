"""mpchgg_jax.runtime: the XLA:CPU scheduler workaround, and pinning a process to one CPU core (run
in a child process, so the test session itself keeps all its cores).

The hang the workaround is for has no small version, so its regression test stays in the slow
tier and is not in the heavy tier: the hang showed only at full size, 600 MJX episodes of the MPC
methods in one evaluation call (at 400 episodes, or with the process on one core, the run went
through without the workaround), so a smaller evaluation passes with or without it and checks
nothing. At full size the test is an MJX compile plus 600 closed-loop MJX episodes, and its stall
check (under 0.5 s of CPU per 10 s) cannot tell a hang from a child starved by a busy shared
machine. What CI checks instead is that importing the library sets the flag before JAX starts."""

import os
import subprocess
import sys
import types

import pytest

from mpchgg_jax import runtime

_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"

_CHILD = """
import os, threading
from mpchgg_jax.runtime import pin_to_cpu_core
allowed = os.sched_getaffinity(0)
core = max(allowed)
assert pin_to_cpu_core(core) == allowed
assert os.sched_getaffinity(0) == {core}
seen = []
t = threading.Thread(target=lambda: seen.append(os.sched_getaffinity(0)))
t.start(); t.join()
assert seen == [{core}], seen  # threads started afterwards inherit the mask
try:
    pin_to_cpu_core(10_000)
except ValueError as e:
    assert "10000" in str(e) and str(core) in str(e), e
else:
    raise AssertionError("no error for an unavailable core")
print("ok")
"""


def test_xla_cpu_workaround_adds_the_flag_once_and_yields_to_the_user():
    def apply(env, known=True, accelerator=False):
        return runtime.xla_cpu_workaround(env, known=lambda flag: known, accelerator=lambda: accelerator)

    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert apply(env)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {_FLAG}=false"
    assert not apply(env)  # not twice
    assert env["XLA_FLAGS"].count(_FLAG) == 1
    empty = {}
    assert apply(empty) and empty["XLA_FLAGS"] == f"{_FLAG}=false"
    mine = {"XLA_FLAGS": f"{_FLAG}=true"}  # the user's own setting wins
    assert not apply(mine) and mine["XLA_FLAGS"] == f"{_FLAG}=true"
    off = {"MPCHGG_JAX_XLA_CPU_SCHEDULER": "default"}
    assert not apply(off) and "XLA_FLAGS" not in off
    old = {}  # a jaxlib without the flag: XLA would abort on it, so it is not set
    assert not apply(old, known=False) and "XLA_FLAGS" not in old
    gpu = {}  # a GPU plugin parses the flags with its own table: left alone
    assert not apply(gpu, accelerator=True) and "XLA_FLAGS" not in gpu
    cpu_only = {"JAX_PLATFORMS": "cpu"}  # ... unless JAX is told to use the CPU alone
    assert apply(cpu_only, accelerator=True) and cpu_only["XLA_FLAGS"] == f"{_FLAG}=false"


def test_the_installed_jaxlib_is_searched_for_the_flag():
    assert runtime._xla_knows(_FLAG)  # jaxlib 0.10.2 here has it
    assert not runtime._xla_knows("--xla_cpu_no_such_flag_" + "x" * 12)


def test_accelerator_plugins_are_found_under_jax_plugins(tmp_path, monkeypatch):
    import importlib.util

    real = importlib.util.find_spec

    def fake(name, *a):  # jax_plugins is a namespace package: its folders are the plugins
        if name != "jax_plugins":
            return real(name, *a)
        return types.SimpleNamespace(submodule_search_locations=[str(tmp_path)])

    monkeypatch.setattr(importlib.util, "find_spec", fake)
    assert not runtime._accelerator_plugin_installed()  # an empty namespace
    (tmp_path / "__pycache__").mkdir()
    assert not runtime._accelerator_plugin_installed()
    (tmp_path / "xla_cuda12").mkdir()
    assert runtime._accelerator_plugin_installed()


def _clean_env(**extra):
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MPCHGG_JAX_XLA_CPU_SCHEDULER")}
    return env | extra


def test_importing_the_library_leaves_xla_flags_alone_and_stdout_empty():
    code = ("import os, mpchgg_jax, jax; from mpchgg_jax import envs, policies, training; "
            "jax.numpy.ones(1).block_until_ready(); print(repr(os.environ.get('XLA_FLAGS')))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=_clean_env())
    assert out.returncode == 0, out.stderr
    assert out.stdout == "None\n"  # no flag set, and nothing else printed (no "Failed to import warp")


def test_configure_sets_the_flag_before_jax_starts():
    code = ("import os, mpchgg_jax.runtime as r; assert r.configure(); import jax; "
            "jax.numpy.ones(1).block_until_ready(); print(os.environ['XLA_FLAGS'])")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=_clean_env())
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == f"{_FLAG}=false"


_WARN_CHILD = """
import os, sys, warnings
os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # a small CPU machine: one core
import jax
import mpchgg_jax.runtime as r
from mpchgg_jax.rl.config import TrainConfig
from mpchgg_jax.envs.point import make_point_env
from mpchgg_jax.rl.train import make_train
if sys.argv[1] == "configure":
    r.configure()
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    make_train(make_point_env(), TrainConfig(num_envs=2, batch_size=8, utd=1.0, warmup_steps=0))
    make_train(make_point_env(), TrainConfig(num_envs=2, batch_size=8, utd=1.0, warmup_steps=0))
print(sum("configure()" in str(w.message) for w in caught))
"""


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")
@pytest.mark.parametrize(("mode", "warnings"), [("plain", 1), ("configure", 0)])
def test_a_small_cpu_without_configure_gets_one_warning(mode, warnings):
    """A library user on one core with the CPU backend who skipped configure() is told once (two
    trainers built, one warning); after configure() there is none."""
    out = subprocess.run([sys.executable, "-c", _WARN_CHILD, mode], capture_output=True, text=True, timeout=120,
                         env=_clean_env(JAX_PLATFORMS="cpu"))
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().splitlines()[-1] == str(warnings)


@pytest.mark.slow
def test_mjx_evaluation_of_600_episodes_finishes_on_the_cpu(tmp_path):
    """The hang the workaround is for: without it, this waited forever on the 2-core box (7 of 7
    tries, every XLA thread idle); with it, ~1 min. The command line calls
    mpchgg_jax.runtime.configure(), which applies it. A stall of the child's CPU time fails it
    (checked: with ``MPCHGG_JAX_XLA_CPU_SCHEDULER=default`` in the child's environment it fails)."""
    import time

    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "MPCHGG_JAX_XLA_CPU_SCHEDULER")}
    env["MPCHGG_JAX_CACHE"] = "off"
    proc = subprocess.Popen([sys.executable, "-m", "mpchgg_jax", "evaluate", "--tasks", "DynamicRectObstacles", "--methods", "mpc",
                             "--predictor", "true", "--episodes", "200", "--runs", "3", "--physics", "mjx",
                             "--clock-s", "0.2", "--out", str(tmp_path)], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    tick = os.sysconf("SC_CLK_TCK")
    last, still = 0, 0
    while proc.poll() is None:
        time.sleep(10)
        try:
            with open(f"/proc/{proc.pid}/stat") as f:
                ticks = sum(int(x) for x in f.read().rsplit(")", 1)[1].split()[11:13])
        except FileNotFoundError:  # it has just ended
            break
        # A hung child still wakes now and then (a few % of a core): under 0.5 s of CPU in 10 s is a stall.
        still = still + 1 if ticks - last < tick // 2 else 0
        last = ticks
        if still >= 4:
            proc.kill()
            pytest.fail("the evaluation used under 0.5 s of CPU per 10 s for 40 s: the XLA:CPU hang")
    assert proc.returncode == 0, proc.stderr.read()[-2000:]
    assert (tmp_path / "results.json").is_file()


@pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")
def test_pin_to_cpu_core_in_child():
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
