"""Shared, session-scoped compiled environments (an MJX compile costs 15–90 s on a CI core)."""

from __future__ import annotations

import atexit
import dataclasses
import os
import shutil
import tempfile

# The CLIs under test turn on JAX's persistent compilation cache (mpchgg_jax.compile_cache): keep
# the suite's entries in a folder of its own (removed at exit), not in the user's ~/.cache.
if "MPCHGG_JAX_CACHE" not in os.environ:
    os.environ["MPCHGG_JAX_CACHE"] = tempfile.mkdtemp(prefix="mpchgg-test-xla-")
    atexit.register(shutil.rmtree, os.environ["MPCHGG_JAX_CACHE"], True)

import jax  # noqa: E402
import pytest  # noqa: E402

import mpchgg_jax as M  # noqa: E402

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


@pytest.fixture(scope="session")
def square_env() -> CompiledEnv:
    """DynamicSquareObstacles (held, welded cube, two moving cubes) at 25 Hz, delta mode, MJX."""
    return _compiled("DynamicSquareObstacles")


@pytest.fixture(scope="session")
def push_env() -> CompiledEnv:
    """Push (object on the table, no obstacles) at 25 Hz, delta mode, native C MuJoCo (compiles in
    about a second; the MJX path is covered by ``square_env``)."""
    return _compiled("Push", physics="native")


@pytest.fixture(scope="session")
def square_native() -> CompiledEnv:
    """DynamicSquareObstacles on the native backend, for env logic that does not depend on the engine."""
    return _compiled("DynamicSquareObstacles", physics="native")
