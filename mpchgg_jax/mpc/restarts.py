"""Restarts of the MPC actor (``ActorConfig.restarts``): when the warm-started solve is infeasible,
solve the same problem again from other first guesses and keep the best plan — a feasible one
before any infeasible one, then the lowest cost. The first guesses are in :func:`restart_guesses`;
:func:`_best_of` pays for them only on infeasible steps, under ``vmap`` too. The reasons are in
:mod:`mpchgg_jax.mpc.actor`'s docstring.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import jax
import jax.numpy as jnp

from mpchgg_jax.mpc import problem
from mpchgg_jax.mpc.solver import Solution, solve

if TYPE_CHECKING:
    from mpchgg_jax.mpc.actor import ActorConfig

RESTART_STARTS = ("zero", "escape", "brake")
"""First guesses a restart may use (see :func:`restart_guesses`)."""


def restart_guesses(x0: jax.Array, centers: jax.Array, half_sizes: jax.Array, config: ActorConfig) -> jax.Array:
    """(K, H, 3) the first guesses of ``config.restarts`` (inputs held over the horizon, m/s²).

    'escape' is −∇ of Σ_k ξ_k² along the grip's constant-velocity path (the path shifted as a
    whole), scaled to a_max; 'brake' is −v/‖v‖ · a_max; either falls back to zero input where its
    direction is undefined (no slack needed, or at rest)."""
    mpc = config.mpc
    H = mpc.horizon
    mask = jnp.asarray(problem.axis_mask(mpc), jnp.float32)
    x0 = jnp.where(jnp.isfinite(x0), x0, 0.0)
    p, v = x0[:3], x0[3:] * mask
    times = mpc.dt * jnp.arange(1, H + 1, dtype=jnp.float32)

    def unit(d):
        n = jnp.linalg.norm(d)
        return jnp.where(n > 1e-9, d / jnp.maximum(n, 1e-9), 0.0)

    guesses = []
    for name in config.restarts:
        if name == "zero":
            d = jnp.zeros((3,), jnp.float32)
        elif name == "brake":
            d = -unit(v)
        else:
            def need(shift):
                path = (p + shift)[None] + times[:, None] * v[None]
                return jnp.sum(problem.required_slack(path, centers, half_sizes, mpc) ** 2)
            g = jax.grad(need)(jnp.zeros((3,), jnp.float32)) * mask if mpc.num_obstacles else jnp.zeros((3,))
            d = -unit(jnp.where(jnp.isfinite(g), g, 0.0))
        guesses.append(jnp.broadcast_to(d * mpc.a_max, (H, 3)))
    return jnp.stack(guesses)


def _restarted(sol: Solution, x0, subgoal, centers, half_sizes, config: ActorConfig) -> Solution:
    """The best of ``sol`` and the solves from :func:`restart_guesses` (one problem, unconditionally)."""
    mpc = config.mpc
    guesses = restart_guesses(x0, centers, half_sizes, config)
    more = jax.vmap(lambda w: solve(x0, subgoal, centers, half_sizes, mpc, warm_start=w))(guesses)
    every = jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), sol, more)
    cost = jnp.where(jnp.isfinite(every.cost), every.cost, jnp.inf)
    i = jnp.argmin(jnp.where(every.feasible, cost, jnp.inf))
    i = jnp.where(jnp.any(every.feasible), i, jnp.argmin(cost))
    return jax.tree.map(lambda a: a[i], every)


def restart_chunk(batch: int, config: ActorConfig, backend: str | None = None) -> int:
    """Lanes per pass of the batched restarts (see :func:`_best_of`): ``config.restart_lanes``, or
    by default the whole batch on an accelerator (one pass costs about one solve there, whatever
    its width) and an eighth of it on the CPU (whose cost grows with the lanes solved)."""
    if config.restart_lanes is not None:
        return max(1, min(batch, config.restart_lanes))
    backend = jax.default_backend() if backend is None else backend
    return batch if backend != "cpu" else max(1, -(-batch // 8))


def _best_of(sol: Solution, x0, subgoal, centers, half_sizes, config: ActorConfig) -> Solution:
    """``sol`` if feasible, else the best of it and the solves from :func:`restart_guesses`.

    Unbatched this is a ``lax.cond``. Under ``vmap`` a cond turns into a select, which would solve
    the restarts on every lane, so a batching rule takes over: the infeasible lanes are gathered,
    ``restart_chunk`` at a time, in a ``while_loop`` that runs as many passes as they need, and their
    picks are scattered back. Every infeasible lane gets its restarts, however many there are, so a
    lane's result does not depend on the other lanes (up to float rounding of the batch width), and
    a batch with no infeasible lane pays for none."""

    @jax.custom_batching.custom_vmap
    def pick(sol, x0, subgoal, centers, half_sizes):
        return jax.lax.cond(sol.feasible, lambda: sol,
                            lambda: _restarted(sol, x0, subgoal, centers, half_sizes, config))

    @pick.def_vmap
    def pick_batched(axis_size, in_batched, sol, x0, subgoal, centers, half_sizes):
        args = (sol, x0, subgoal, centers, half_sizes)
        args = jax.tree.map(lambda a, b: a if b else jnp.broadcast_to(a, (axis_size, *jnp.shape(a))),
                            args, tuple(in_batched))
        sol = args[0]
        k = restart_chunk(axis_size, config)
        need = ~sol.feasible
        count = jnp.sum(need.astype(jnp.int32))
        order = jnp.argsort(~need, stable=True).astype(jnp.int32)  # infeasible lanes first
        passes = -(-axis_size // k)
        order = jnp.concatenate([order, jnp.zeros((passes * k - axis_size,), jnp.int32)])

        def body(carry):
            i, out = carry
            slot = i * k + jnp.arange(k, dtype=jnp.int32)
            lanes = jax.lax.dynamic_slice(order, (i * k,), (k,))
            part = jax.tree.map(lambda a: a[lanes], args)
            best = jax.vmap(lambda *a: _restarted(*a, config))(*part)
            dest = jnp.where(slot < count, lanes, axis_size)  # lanes past the count: dropped
            out = jax.tree.map(lambda o, b: o.at[dest].set(b, mode="drop"), out, best)
            return i + 1, out

        _, out = jax.lax.while_loop(lambda c: c[0] * k < count, body, (jnp.int32(0), sol))
        return out, jax.tree.map(lambda _: True, out)

    return pick(sol, x0, subgoal, centers, half_sizes)
