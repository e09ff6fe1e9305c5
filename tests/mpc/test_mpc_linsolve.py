"""The Newton systems' SPD solve (mpchgg_jax.mpc.linsolve): our own Cholesky routes — the Pallas kernel
(interpreted on the CPU) and the written-out array code ('unrolled') — against the solver library's
Cholesky: values, vmap, gradients, failure, bad input, and the whole MPC solve through each route."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax import get_task
from mpchgg_jax.mpc import MPCConfig, linsolve, solve
from mpchgg_jax.mpc.linsolve import spd_solve
from mpchgg_jax.mpc.scenarios import random_scenarios


def _spd(rng, shape, n, cond_scale=1.0):
    m = rng.normal(size=shape + (n, n))
    a = m @ np.swapaxes(m, -1, -2) + cond_scale * n * np.eye(n)
    return jnp.asarray(a, jnp.float32), jnp.asarray(rng.normal(size=shape + (n,)), jnp.float32)


def _rel(x, y):
    return float(jnp.max(jnp.abs(x - y)) / jnp.max(jnp.abs(y)))


def _solver(method):
    return jax.jit(lambda a, b: spd_solve(a, b, method))


OWN_ROUTES = ["pallas", "unrolled"]


@pytest.mark.parametrize("method,n", [("pallas", 16), ("pallas", 24),
                                      pytest.param("unrolled", 16, marks=pytest.mark.heavy),
                                      pytest.param("unrolled", 24, marks=pytest.mark.slow)])
def test_own_cholesky_solves_the_mpc_sizes(method, n):
    """n = 16 (planar) and 24 (3-D): the residual, and agreement with the library route."""
    a, b = _spd(np.random.default_rng(n), (3, 2), n)
    x = _solver(method)(a, b)
    assert _rel(jnp.einsum("...ij,...j->...i", a, x), b) < 1e-4
    assert _rel(x, _solver("library")(a, b)) < 1e-5


@pytest.mark.parametrize("method", OWN_ROUTES)
def test_own_cholesky_matches_library_and_vmaps(method):
    # Both routes work for any n; a small one keeps the traces short.
    n = 5
    rng = np.random.default_rng(n)
    a, b = _spd(rng, (3, 2), n)
    ref = spd_solve(a, b, "library")
    assert _rel(_solver(method)(a, b), ref) < 1e-5
    # vmap (one call on the stacked systems) and nested vmap give the same numbers
    v1 = jax.jit(jax.vmap(lambda a, b: spd_solve(a, b, method)))(a, b)
    v2 = jax.jit(jax.vmap(jax.vmap(lambda a, b: spd_solve(a, b, method))))(a, b)
    v3 = jax.jit(jax.vmap(lambda b: spd_solve(a[0, 0], b, method)))(b[0])  # unbatched matrix, batched b
    assert _rel(v1, ref) < 1e-5 and _rel(v2, ref) < 1e-5
    assert _rel(v3, spd_solve(jnp.broadcast_to(a[0, 0], (2, n, n)), b[0], "library")) < 1e-5
    # only the lower triangle is read
    junk = a + jnp.triu(jnp.ones_like(a), 1) * 7.0
    assert _rel(_solver(method)(junk, b), ref) < 1e-5


@pytest.mark.parametrize("method", OWN_ROUTES)
def test_own_cholesky_gradients_match_library(method):
    rng = np.random.default_rng(1)
    a, b = _spd(rng, (2, 2), 6)
    loss = lambda m: (lambda a, b: jnp.sum(jnp.sin(3.0 * spd_solve(a, b, m))))
    ga_l, gb_l = jax.jit(jax.grad(loss("library"), argnums=(0, 1)))(a, b)
    ga_p, gb_p = jax.jit(jax.grad(loss(method), argnums=(0, 1)))(a, b)
    assert _rel(gb_p, gb_l) < 1e-5
    # The matrix gradient is defined up to its antisymmetric part (the routes fold it differently):
    # what a symmetric perturbation sees must agree.
    sym = lambda g: 0.5 * (g + jnp.swapaxes(g, -1, -2))
    assert _rel(sym(ga_p), sym(ga_l)) < 1e-4
    # and against a central difference along a symmetric direction
    d = jnp.asarray(rng.normal(size=a.shape), jnp.float32)
    d = sym(d)
    f = jax.jit(loss(method))
    eps = 1e-2
    fd = (f(a + eps * d, b) - f(a - eps * d, b)) / (2 * eps)
    assert float(jnp.sum(ga_p * d)) == pytest.approx(float(fd), rel=2e-2)
    # vmap of grad agrees with grad of the batch
    gv = jax.jit(jax.vmap(jax.grad(loss(method), argnums=1)))(a, b)
    assert _rel(gv, gb_l) < 1e-5


@pytest.mark.parametrize("method", OWN_ROUTES)
def test_not_positive_definite_gives_nan_like_the_library(method):
    a = jnp.asarray(np.diag([1.0, -1.0, 2.0]), jnp.float32)[None]
    b = jnp.ones((1, 3), jnp.float32)
    assert bool(jnp.all(jnp.isnan(_solver(method)(a, b))))
    assert bool(jnp.any(jnp.isnan(_solver("library")(a, b))))


def test_bad_input_and_method_choice(monkeypatch):
    a, b = _spd(np.random.default_rng(0), (2,), 4)
    with pytest.raises(ValueError, match="same leading shape"):
        spd_solve(a, b[:, :3])
    with pytest.raises(ValueError, match="'lu'"):
        spd_solve(a, b, "lu")
    monkeypatch.delenv(linsolve.ENV_VAR, raising=False)
    assert linsolve.resolve_method("auto") == "library"
    monkeypatch.setenv(linsolve.ENV_VAR, "pallas")
    assert linsolve.resolve_method("auto") == "pallas"
    assert linsolve.resolve_method("library") == "library"
    monkeypatch.setenv(linsolve.ENV_VAR, "unrolled")
    assert linsolve.resolve_method("auto") == "unrolled"
    monkeypatch.setenv(linsolve.ENV_VAR, "cusolver")
    with pytest.raises(ValueError, match="cusolver"):
        linsolve.resolve_method("auto")


@pytest.mark.slow  # the own-Cholesky routes are opt-in; their unit tests above run in CI
@pytest.mark.parametrize("method", OWN_ROUTES)
def test_mpc_solve_through_own_cholesky_matches_library(method):
    """The whole solve with an own-Cholesky route: the same plans up to float32 rounding, which the
    line search's discrete choices can amplify on a few problems — so compare costs, not inputs."""
    spec = get_task("DynamicSquareObstacles")
    base = MPCConfig.from_task(spec, outer_iterations=1, inner_iterations=6)  # one loop to trace
    sc = random_scenarios(jax.random.key(5), spec, base, 16)
    out = {}
    for m in ("library", method):
        cfg = base.replace(linear_solver=m)
        out[m] = jax.jit(jax.vmap(lambda s: solve(s.x0, s.subgoal, s.centers, s.half_sizes, cfg)))(sc)
    c_l, c_p = np.asarray(out["library"].cost), np.asarray(out[method].cost)
    rel = np.abs(c_p - c_l) / np.maximum(np.abs(c_l), 1e-3)
    assert np.median(rel) < 1e-3, rel
    assert np.all(np.isfinite(np.asarray(out[method].inputs)))
    assert np.sum(np.asarray(out[method].feasible) != np.asarray(out["library"].feasible)) <= 2


def test_vmap_makes_one_kernel_call_on_the_stacked_systems():
    """vmap must stack the systems into one Pallas call (its own batching rule would instead add a
    grid axis per vmapped element, each padded to a block of 128 systems)."""
    a, b = _spd(np.random.default_rng(2), (300, 2), 4)
    f = jax.vmap(jax.vmap(lambda a, b: spd_solve(a, b, "pallas")))
    text = str(jax.make_jaxpr(f)(a, b))
    assert text.count("pallas_call") == 1, text
    # 600 systems → 5 blocks of 128 lanes in one grid
    assert "grid=(5,)" in text, text
