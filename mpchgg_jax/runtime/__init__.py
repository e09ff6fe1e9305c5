"""Process settings for the CPU: an XLA scheduler workaround, and pinning for latency measurements.

XLA:CPU's concurrency-optimised scheduler hangs some of our programs on a 2-core machine: the
evaluation of the MPC methods with MJX physics at 600 episodes per call waited forever with every
XLA thread idle (7 of 7 tries; 400 episodes, or the process on one core, ran through). With
``--xla_cpu_enable_concurrency_optimized_scheduler=false`` the same runs finished (5 of 5;
``docs/limitations.md``).
Call :func:`configure` once, first thing (before JAX starts a backend: XLA reads its flags once,
then): it applies :func:`xla_cpu_workaround`, which adds that flag to ``XLA_FLAGS`` unless the flag
is set there already, ``MPCHGG_JAX_XLA_CPU_SCHEDULER=default``, the installed
jaxlib does not have the flag (XLA aborts on an unknown one), or an accelerator plugin is
installed (GPU machines; unless ``JAX_PLATFORMS=cpu``). It affects
CPU programs only. Every ``mpchgg`` command calls it; importing ``mpchgg_jax`` does not, and a
library user on a small CPU machine who has not called it gets a warning pointing at it when the
first trainer or evaluation runner is built (:func:`warn_if_unconfigured`).

At batch 1 the MPC solve is a few hundred tiny XLA kernels, and XLA:CPU runs them on a worker
thread while the calling thread waits. On a small or shared machine the two threads land on
different cores, and the wake-ups between them cost more than the arithmetic: on the project's 2-core
box the solve's median was 0.71 ms unpinned and 0.22 ms with the process on one core
(``docs/benchmarks.md``, "MPC latency"). A control loop that needs the
latency should pin its process, as real-time code does anyway.
"""

from __future__ import annotations

import contextlib
import importlib.util
import io
import mmap
import os
import sys
from pathlib import Path

_SCHEDULER_FLAG = "--xla_cpu_enable_concurrency_optimized_scheduler"


def _xla_knows(flag: str) -> bool:
    """Whether the installed jaxlib defines the XLA flag (an unknown flag in ``XLA_FLAGS`` aborts the
    process when JAX starts). Looks for its name in jaxlib's shared libraries, which the loader has
    mapped already once jax is imported (about 10 ms for the 330 MB library)."""
    spec = importlib.util.find_spec("jaxlib")
    if spec is None or not spec.submodule_search_locations:
        return False
    needle = flag.lstrip("-").encode()
    libs = sorted(Path(next(iter(spec.submodule_search_locations))).glob("*.so"),
                  key=lambda p: (p.name != "libjax_common.so", p.name))
    for lib in libs:
        try:
            with open(lib, "rb") as f, mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                if m.find(needle) >= 0:
                    return True
        except (OSError, ValueError):
            continue
    return False


def _accelerator_plugin_installed() -> bool:
    """Whether a PJRT plugin (``jax_plugins.*``: CUDA, ROCm, TPU...) is installed. A plugin parses
    ``XLA_FLAGS`` with its own flag table, which this module does not search."""
    spec = importlib.util.find_spec("jax_plugins")
    if spec is None or not spec.submodule_search_locations:
        return False
    return any(p.is_dir() and not p.name.startswith(("_", "."))
               for loc in spec.submodule_search_locations for p in Path(loc).iterdir())


def xla_cpu_workaround(environ=os.environ, known=None, accelerator=None) -> bool:
    """Add ``--xla_cpu_enable_concurrency_optimized_scheduler=false`` to ``XLA_FLAGS`` (see the
    module's docstring); returns whether it did. It does nothing when the flag is already in
    ``XLA_FLAGS`` (the user's choice wins), when ``MPCHGG_JAX_XLA_CPU_SCHEDULER=default``, when
    the installed jaxlib does not know the flag (``known``: a predicate on the flag's name,
    default: look it up in jaxlib), or when an accelerator plugin is installed and
    ``JAX_PLATFORMS`` is not ``cpu`` (``accelerator``: a predicate, default: look for
    ``jax_plugins``): the hang was seen on CPU-only machines, and a plugin that did not know the
    flag would abort the process."""
    flags = environ.get("XLA_FLAGS", "")
    if environ.get("MPCHGG_JAX_XLA_CPU_SCHEDULER", "") == "default" or _SCHEDULER_FLAG in flags:
        return False
    if environ.get("JAX_PLATFORMS", "") != "cpu" and (accelerator or _accelerator_plugin_installed)():
        return False
    if not (known or _xla_knows)(_SCHEDULER_FLAG):
        return False
    environ["XLA_FLAGS"] = f"{flags} {_SCHEDULER_FLAG}=false".strip()
    return True


def quiet_mjx_import() -> None:
    """Import ``mujoco.mjx`` with the lines it prints on stdout about its optional GPU packages
    (``Failed to import warp``, ``Failed to import mujoco_warp``) dropped; anything else it prints
    passes. ``mpchgg_jax`` calls it when imported, so that a tool's stdout holds its own output."""
    buf = io.StringIO()
    try:
        with contextlib.redirect_stdout(buf):
            import mujoco.mjx  # noqa: F401  (imported here so that the lines it prints are caught)
    except ImportError:
        pass  # the code that needs MJX reports it
    finally:
        sys.stdout.write("".join(line for line in buf.getvalue().splitlines(keepends=True)
                                 if not line.startswith(("Failed to import warp", "Failed to import mujoco_warp"))))


_configured = False
_warned = False


def configure(environ=os.environ) -> bool:
    """The process setup for the library: the XLA:CPU scheduler workaround (see the module's
    docstring). Call it before JAX runs its first computation (XLA reads ``XLA_FLAGS`` once); every
    ``mpchgg`` command does. Returns whether it changed ``XLA_FLAGS``."""
    global _configured
    _configured = True
    return xla_cpu_workaround(environ)


def warn_if_unconfigured(environ=os.environ) -> None:
    """Warn once when this process runs on a small CPU (at most 4 cores, the CPU backend) without
    :func:`configure` and without the scheduler flag in ``XLA_FLAGS``: larger evaluations can hang
    there. Called where the library builds a trainer or an evaluation runner."""
    global _warned
    if _configured or _warned or _SCHEDULER_FLAG in environ.get("XLA_FLAGS", "") \
            or environ.get("MPCHGG_JAX_XLA_CPU_SCHEDULER", "") == "default":
        return
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    if cores > 4:
        return
    import jax
    if jax.default_backend() != "cpu":
        return
    _warned = True
    import warnings
    warnings.warn(f"mpchgg_jax on a {cores}-core CPU: XLA:CPU's default scheduler can hang large "
                  "evaluations here; call mpchgg_jax.runtime.configure() first thing in the program "
                  "(before JAX runs anything), or set MPCHGG_JAX_XLA_CPU_SCHEDULER=default to silence "
                  "this", RuntimeWarning, stacklevel=3)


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
