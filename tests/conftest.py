"""Shared, session-scoped compiled environments (an MJX compile costs 15–90 s on a CI core), and
long set-up work started when the session begins (see the end of this file)."""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import os
import shutil
import subprocess
import sys
import tempfile
import warnings

# The CLIs under test turn on JAX's persistent compilation cache (mpchgg_jax.runtime.compile_cache): keep
# the suite's entries in a folder of its own (removed at exit), not in the user's ~/.cache.
if "MPCHGG_JAX_CACHE" not in os.environ:
    os.environ["MPCHGG_JAX_CACHE"] = tempfile.mkdtemp(prefix="mpchgg-test-xla-")
    atexit.register(shutil.rmtree, os.environ["MPCHGG_JAX_CACHE"], True)

import jax
import jax.numpy as jnp
import pytest
from jax.experimental.compilation_cache import compilation_cache

import mpchgg_jax as M

M.runtime.configure()  # the process setup every program using the library makes first

BATCH = 8  # every compiled env test uses this batch size, so each task compiles once


@dataclasses.dataclass
class CompiledEnv:
    env: M.Env
    reset: object  # jit(vmap(env.reset)): keys (B,) -> State
    step: object  # jit(vmap(env.step)): (State, actions (B, 4)) -> State
    batch: int = BATCH

    def keys(self, seed: int):
        return jax.random.split(jax.random.key(seed), self.batch)


def _compiled(name: str, physics: str = "mjx", **kw) -> CompiledEnv:
    env = M.make_env(name, physics=physics, **kw)
    return CompiledEnv(env=env, reset=jax.jit(jax.vmap(env.reset)), step=jax.jit(jax.vmap(env.step)))


def _square_env() -> CompiledEnv:
    """square_env's value, reset and step compiled (by one call each, as the tests call them)."""
    ce = _compiled("DynamicSquareObstacles")
    state = ce.reset(ce.keys(0))
    jax.block_until_ready(ce.step(state, jnp.zeros((ce.batch, ce.env.action_size), jnp.float32)))
    return ce


@pytest.fixture(scope="session")
def square_env(background) -> CompiledEnv:
    """DynamicSquareObstacles (held, welded cube, two moving cubes) at 25 Hz, delta mode, MJX.

    Its XLA compile (about 30–45 s of the CI box's two cores) runs in a child process started with
    the session (see ``PRECOMPILED``); here the executables load from that child's cache."""
    return background.precompiled("square_env")


@pytest.fixture(scope="session")
def push_env() -> CompiledEnv:
    """Push (object on the table, no obstacles) at 25 Hz, delta mode, native C MuJoCo (compiles in
    about a second; the MJX path is covered by ``square_env``)."""
    return _compiled("Push", physics="native")


@pytest.fixture(scope="session")
def square_native() -> CompiledEnv:
    """DynamicSquareObstacles on the native backend, for env logic that does not depend on the engine."""
    return _compiled("DynamicSquareObstacles", physics="native")


# Work started when the session begins --------------------------------------------------------------
# The suite keeps the CI box's two cores only partly busy, so long set-up work that does not depend
# on the tests before it runs beside them, in child processes started as soon as collection ends
# (only for fixtures that a collected test uses):
#  * PRECOMPILED (here): session fixtures whose value a function of this file builds by compiling.
#    The child runs that function with JAX's persistent compilation cache in a folder of its own;
#    the fixture waits for it, then runs the same function with that cache turned on (only while
#    it runs), so that the compiles load the child's executables (same program, same key). Should
#    the child fail, the fixture compiles here, with a warning.
#  * BACKGROUND (a dict in a test module): fixtures whose work is one child process, fixture name
#    -> function giving its (argv, env); the fixture collects it with ``background.result``, which
#    starts the child itself when it was not started early.
PRECOMPILED = {"square_env": _square_env}

_PRECOMPILE = """
import sys
import jax
jax.config.update("jax_compilation_cache_dir", sys.argv[2])
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
import importlib.util
spec = importlib.util.spec_from_file_location('conftest', sys.argv[1] + '/conftest.py')
conftest = importlib.util.module_from_spec(spec)
sys.modules[spec.name] = conftest  # its dataclasses look their module up there
spec.loader.exec_module(conftest)
conftest.PRECOMPILED[sys.argv[3]]()
"""


class _Job:
    def __init__(self, argv, env):
        self.stdout, self.stderr = tempfile.TemporaryFile(), tempfile.TemporaryFile()
        self.proc = subprocess.Popen(argv, stdout=self.stdout, stderr=self.stderr, env=env)
        self.done: subprocess.CompletedProcess | None = None

    def wait(self, timeout: float) -> subprocess.CompletedProcess:
        """Wait (at most ``timeout`` s from now, else kill it and raise); exit status and output."""
        if self.done is None:
            try:
                self.proc.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.kill()
                raise
            self.done = subprocess.CompletedProcess(self.proc.args, self.proc.returncode, self._read(self.stdout),
                                                    self._read(self.stderr))
            self._close()
        return self.done

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._close()

    def _close(self) -> None:
        self.stdout.close()
        self.stderr.close()

    @staticmethod
    def _read(stream) -> str:
        stream.seek(0)
        return stream.read().decode(errors="replace")


@contextlib.contextmanager
def _persistent_cache(path: str):
    """JAX's persistent compilation cache in ``path`` for the compiles inside; as before after."""
    before = jax.config.jax_compilation_cache_dir
    jax.config.update("jax_compilation_cache_dir", path)
    compilation_cache.reset_cache()  # the cache object reads the folder once, at its first use
    try:
        yield
    finally:
        jax.config.update("jax_compilation_cache_dir", before)
        compilation_cache.reset_cache()


class Background:
    def __init__(self):
        self.jobs: dict[str, _Job] = {}
        self.caches: dict[str, str] = {}

    def start(self, name: str, command) -> None:
        """Start the child ``command()`` = (argv, env) under ``name`` (once)."""
        if name not in self.jobs:
            self.jobs[name] = _Job(*command())

    def result(self, name: str, command, timeout: float) -> subprocess.CompletedProcess:
        """The child's exit status and output, waiting at most ``timeout`` s from now."""
        self.start(name, command)
        return self.jobs[name].wait(timeout)

    def precompile(self, name: str) -> None:
        """Start the child that compiles PRECOMPILED[name] into a cache folder of its own (once)."""
        if name in self.jobs:
            return
        cache = self.caches[name] = tempfile.mkdtemp(prefix=f"mpchgg-test-{name}-")
        atexit.register(shutil.rmtree, cache, True)
        here = os.path.dirname(os.path.abspath(__file__))
        self.start(name, lambda: ([sys.executable, "-c", _PRECOMPILE, here, cache, name], dict(os.environ)))

    def precompiled(self, name: str, timeout: float = 900):
        """PRECOMPILED[name]()'s value, its compiles loaded from the child's cache when it has one."""
        build = PRECOMPILED[name]
        if name not in self.jobs:
            return build()
        try:
            child = self.jobs[name].wait(timeout)
        except subprocess.TimeoutExpired:
            child = None
        if child is None or child.returncode != 0:
            why = "timed out" if child is None else f"failed:\n{child.stderr[-2000:]}"
            warnings.warn(f"the child compiling {name} {why}; compiling in the test process", stacklevel=2)
            return build()
        cache = self.caches[name]
        entries = set(os.listdir(cache))
        with _persistent_cache(cache):
            value = build()
        if set(os.listdir(cache)) - entries:  # a compile here wrote its own entry: a cache miss
            warnings.warn(f"{name}: the child's executables did not match, compiled in the test process",
                          stacklevel=2)
        return value

    def stop(self) -> None:
        for job in self.jobs.values():
            job.kill()


_BACKGROUND = Background()


def pytest_collection_finish(session):
    if session.config.option.collectonly:
        return
    for item in session.items:
        used = set(getattr(item, "fixturenames", ()))
        for name in sorted(used & set(PRECOMPILED)):
            _BACKGROUND.precompile(name)
        jobs = getattr(getattr(item, "module", None), "BACKGROUND", {})
        for name in sorted(used & set(jobs)):
            _BACKGROUND.start(name, jobs[name])


def pytest_sessionfinish(session, exitstatus):
    _BACKGROUND.stop()  # children of tests that did not run (-x, Ctrl-C)


@pytest.fixture(scope="session")
def background() -> Background:
    return _BACKGROUND
