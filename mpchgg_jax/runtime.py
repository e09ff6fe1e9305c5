"""Process settings for latency measurements on the CPU.

At batch 1 the MPC solve is a few hundred tiny XLA kernels, and XLA:CPU runs them on a worker
thread while the calling thread waits. On a small or shared machine the two threads land on
different cores, and the wake-ups between them cost more than the arithmetic: on the project's 2-core
box the solve's median was 0.71 ms unpinned and 0.22 ms with the process on one core
(``benchmarks/RESULTS.md``, "Batch-1 latency and the CPU core"). A control loop that needs the
latency should pin its process, as real-time code does anyway.
"""

from __future__ import annotations

import os


def pin_to_cpu_core(core: int) -> set[int]:
    """Restrict this process (and every thread it starts afterwards, XLA's included) to one core.

    Call it before JAX runs its first computation: XLA's CPU worker threads are created then and
    inherit the mask. Returns the previous set of allowed cores. Raises ``ValueError`` for a core
    this process may not use, and ``NotImplementedError`` where the OS has no affinity call.
    """
    if not hasattr(os, "sched_setaffinity"):
        raise NotImplementedError("CPU affinity is not available on this platform (Linux only)")
    allowed = os.sched_getaffinity(0)
    if core not in allowed:
        raise ValueError(f"CPU core {core} is not available to this process; allowed: {sorted(allowed)}")
    os.sched_setaffinity(0, {core})
    return allowed
