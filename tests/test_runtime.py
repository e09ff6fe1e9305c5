"""mpchgg_jax.runtime: pinning a process to one CPU core (run in a child process, so the test
session itself keeps all its cores)."""

import os
import subprocess
import sys

import pytest

pytestmark = pytest.mark.skipif(not hasattr(os, "sched_setaffinity"), reason="Linux only")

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


def test_pin_to_cpu_core_in_child():
    out = subprocess.run([sys.executable, "-c", _CHILD], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip().endswith("ok")
