"""Projected Gauss–Newton with an augmented Lagrangian: the MPC solve in fixed-count ``lax`` loops.

Why this shape: a fixed-step projected gradient on
this NLP either crawls or diverges because the input Hessian (~1e-5 in m/s²) and the slack weight
(100–1000) differ by eight orders of magnitude. Here

* the inputs are scaled to ``u = a / a_max ∈ [−1, 1]``, only the axes that move are variables
  (planar: x, y), and the slack is eliminated exactly (see :mod:`mpchgg_jax.mpc.problem`), so the
  decision vector is ``u (H, d)``, d = 2 or 3;
* the dynamics are linear, so ``p = p_free + M_p u`` and ``v = v_0 + M_v u`` with constant
  matrices: the objective is a sum of squares — tracking, effort and terminal velocity (linear in
  u), ``√w_ξ·ξ_k(u)`` (the obstacle part) and the augmented-Lagrangian terms of the velocity and
  workspace bounds (linear in u) — whose Gauss–Newton Hessian is written in closed form as
  ``Σ_k M[k]ᵀM[k] ⊗ W_k`` with a d×d weight ``W_k`` per stage (diagonal for the quadratic and bound
  rows, plus ``n nᵀ`` for the obstacle normal ``n``): no autodiff Jacobians in the loop, and a
  Newton-quality step from one small Cholesky;
* the input box is kept by projection: a projected Newton step (Bertsekas) on the variables that
  are not held at a bound, globalised by trying the step lengths 1, ½, …, and 0 on every direction
  at once (one batched merit evaluation) and keeping the best, so it never ascends;
* the velocity/workspace multipliers and penalty are updated ``outer_iterations`` times.

Everything runs in ``lax.scan`` with fixed counts (``MPCConfig.unroll`` unrolls them), so the solve is
jittable and vmappable. At batch 1 on the CPU the time is the number of XLA kernels launched, not
arithmetic: small axes (coordinates, obstacles) are summed by Python loops so their elementwise
chains fuse, and the chosen candidate's positions and velocities are carried instead of recomputed.

Gradients (``MPCConfig.gradient``): ``"implicit"`` (default) differentiates the converged plan by
the implicit function theorem — at the solution the free inputs satisfy ∇_u L(u*, θ) = 0 (L the
augmented-Lagrangian merit with the final multipliers; inputs held at a bound have du = 0), so
``du*/dθ = −H_FF⁻¹ ∂²L/∂u_F∂θ`` with the exact Hessian ``H`` — one n×n solve in the backward pass
instead of the reverse sweep through every iteration. ``"unrolled"`` differentiates through the
iterations themselves (the sensitivity of the finite-iteration solver, not of the optimum).

This module holds :func:`solve` (its inputs made finite and relative, the plan checked exactly),
the loops, the implicit gradient and the bound clamp; one Gauss–Newton step and the closed-form
pieces it is made of (merit, gradient, Hessians) are in :mod:`mpchgg_jax.mpc.gauss_newton`.
"""

from __future__ import annotations

from functools import partial
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.mpc import model, problem
from mpchgg_jax.mpc.config import CostWeights, MPCConfig
from mpchgg_jax.mpc.gauss_newton import (  # noqa: F401  (the step's pieces, re-exported: benchmarks time them)
    _EPS_ACTIVE,
    _NEAR,
    _bounds,
    _cho_solve,
    _Consts,
    _Data,
    _gaps,
    _gn_parts,
    _max_gap,
    _merit,
    _merit_u,
    _newton_step,
    _rollout,
    _sum,
)

_FAR = 1.0e3


@struct.dataclass
class Solution:
    """Result of one MPC solve (H horizon). Positions are absolute (world frame)."""

    positions: jax.Array  # (H, 3) f32: planned p_1 … p_N, m
    velocities: jax.Array  # (H, 3) f32: planned v_1 … v_N, m/s
    inputs: jax.Array  # (H, 3) f32: planned a_0 … a_{N−1}, m/s²
    slack: jax.Array  # (H,) f32: ξ_1 … ξ_N (the smallest that satisfies the obstacle constraints)
    cost: jax.Array  # () f32: NLP objective of this plan
    max_violation: jax.Array  # () f32: exact violation of the hard constraints (problem.exact_violation)
    max_slack: jax.Array  # () f32: max_k ξ_k
    feasible: jax.Array  # () bool: max ξ ≤ slack_tol, violation ≤ violation_tol, finite inputs


def shift_inputs(inputs: jax.Array) -> jax.Array:
    """Warm start: the previous plan's inputs shifted one step, last one repeated. (H, 3) → (H, 3)."""
    return jnp.concatenate([inputs[1:], inputs[-1:]], axis=0)


def _axes(config: MPCConfig) -> slice:
    """The moving axes: x, y (planar) or x, y, z."""
    return slice(0, 2 if config.planar else 3)


def _run(u0, data: _Data, config: MPCConfig):
    """Fixed-count AL outer loop around projected Gauss–Newton steps. Returns (u, λ, ρ) where u was
    last optimised with the returned λ, ρ (what the implicit gradient needs)."""
    k = _Consts(config, u0.dtype)
    unroll = bool(config.unroll)

    def inner(carry, _):
        u, p, v, lam, rho = carry
        return _newton_step(u, p, v, lam, rho, data, config, k) + (lam, rho), None

    def outer(carry, _):
        u, p, v, lam, rho = carry
        lam = jnp.maximum(0.0, lam + rho * _bounds(p, v, data, config))
        rho = jnp.minimum(rho * config.penalty_growth, config.penalty_max)
        return jax.lax.scan(inner, (u, p, v, lam, rho), None, length=config.inner_iterations,
                            unroll=unroll)[0], None

    p0, v0 = _rollout(u0, data, k)
    carry = (u0, p0, v0, jnp.zeros((4,) + u0.shape, u0.dtype), jnp.asarray(config.penalty_init, u0.dtype))
    carry = jax.lax.scan(inner, carry, None, length=config.inner_iterations, unroll=unroll)[0]
    if config.outer_iterations > 1:
        carry = jax.lax.scan(outer, carry, None, length=config.outer_iterations - 1, unroll=unroll)[0]
    u, _, _, lam, rho = carry
    return u, lam, rho


def _optimise(u0, data: _Data, config: MPCConfig):
    if config.gradient == "unrolled":
        return _run(u0, data, config)[0]
    return _implicit(config, u0, data)


def _implicit_vjp(config: MPCConfig, res, u_bar):
    """Backward pass of the implicit gradient: solve H_FF w = ū_F, θ̄ = −(∂²L/∂θ∂u) w."""
    u, lam, rho, data = res
    k = _Consts(config, u.dtype)
    shape = u.shape
    grad_u = lambda x, dd: jax.grad(lambda y: _merit_u(y.reshape(shape), lam, rho, dd, config, k))(x)
    x = u.ravel()
    hess = jax.jacfwd(grad_u)(x, data)
    free = (jnp.abs(x) < 1.0 - 1e-6).astype(x.dtype)
    hd = jnp.abs(jnp.diagonal(hess))
    reduced = hess * (free[:, None] * free[None, :]) + jnp.diag((1.0 - free) + free * (1e-6 * hd + 1e-12))
    w = free * jnp.linalg.solve(reduced, free * u_bar.ravel())
    w = jnp.where(jnp.all(jnp.isfinite(w)), w, 0.0)
    _, vjp = jax.vjp(lambda dd: grad_u(x, dd), data)
    (d_bar,) = vjp(-w)
    return jnp.zeros_like(u), d_bar


@partial(jax.custom_vjp, nondiff_argnums=(0,))
def _implicit(config: MPCConfig, u0, data: _Data):
    return _run(u0, data, config)[0]


def _implicit_fwd(config, u0, data):
    u, lam, rho = _run(u0, data, config)
    return u, (u, lam, rho, data)


_implicit.defvjp(_implicit_fwd, _implicit_vjp)


def _clamp(a, data: _Data, config: MPCConfig):
    """Clamp each input (H, d), in order, so that the next velocity and position stay inside their
    bounds where the input bound allows it (velocity first, then the workspace).

    The clamp limits are constants to the gradient (stop_gradient): a clamped input has zero
    derivative, an unclamped one passes it through. Differentiating the limits themselves (they
    depend on the earlier inputs) made XLA's fused reverse pass ~10x slower than the whole solve.
    """
    dt = config.dt
    p = jnp.zeros_like(data.v0)
    v = data.v0
    out = []
    for k in range(a.shape[0]):
        v_lo = jnp.maximum(-config.a_max, (-config.v_max - v) / dt)
        v_hi = jnp.minimum(config.a_max, (config.v_max - v) / dt)
        p_lo = (data.low - p - dt * v) / (0.5 * dt * dt)
        p_hi = (data.high - p - dt * v) / (0.5 * dt * dt)
        lo1, hi1 = jnp.maximum(v_lo, p_lo), jnp.minimum(v_hi, p_hi)
        ok1, ok2 = lo1 <= hi1, v_lo <= v_hi
        lo = jax.lax.stop_gradient(jnp.where(ok1, lo1, jnp.where(ok2, v_lo, -config.a_max)))
        hi = jax.lax.stop_gradient(jnp.where(ok1, hi1, jnp.where(ok2, v_hi, config.a_max)))
        ak = jnp.clip(a[k], lo, hi)
        p, v = model.step(p, v, ak, dt)
        out.append(ak)
    return jnp.stack(out)


class _Prepared(NamedTuple):
    data: _Data
    dtype: Any
    p0: jax.Array
    v0: jax.Array
    subgoal: jax.Array
    rel_c: jax.Array
    half_sizes: jax.Array
    low: jax.Array
    high: jax.Array
    mask: jax.Array
    finite: jax.Array
    weights: CostWeights


def _check_shapes(config: MPCConfig, **arrays) -> None:
    """Raise ValueError naming the first argument of :func:`solve` whose shape is not one problem's.

    Shapes are static, so this runs at trace time and costs nothing in the compiled solve. It is
    strict on purpose: (O, H, 3) obstacle centres hold as many numbers as (H, O, 3) ones, and a
    reshape would quietly give every stage another obstacle's position.
    """
    H, O = config.horizon, config.num_obstacles
    expected = {"x0": (6,), "subgoal": (3,), "obstacle_centers": (H, O, 3), "half_sizes": (O, 3), "warm_start": (H, 3)}
    labels = {"x0": "(6,) [p, v]", "subgoal": "(3,)", "obstacle_centers": f"(H, O, 3) = {(H, O, 3)}",
              "half_sizes": f"(O, 3) = {(O, 3)}", "warm_start": f"(H, 3) = {(H, 3)}"}
    for name, value in arrays.items():
        shape = tuple(jnp.shape(value))
        if shape != expected[name]:
            raise ValueError(f"mpc.solve: {name} must have shape {labels[name]} for this config (horizon {H}, "
                             f"{O} obstacles), got {shape}; solve takes one problem: vmap it for a batch")


def _prepare(x0, subgoal, obstacle_centers, half_sizes, config: MPCConfig,
             weights: CostWeights | None = None) -> _Prepared:
    """:func:`solve`'s inputs made finite and relative to the start, and the solver's problem data."""
    axes = _axes(config)
    x0 = jnp.asarray(x0)
    _check_shapes(config, x0=x0, subgoal=subgoal, obstacle_centers=obstacle_centers, half_sizes=half_sizes)
    dtype = jnp.result_type(x0.dtype, jnp.float32) if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.float32
    x0 = jnp.asarray(x0, dtype)
    subgoal = jnp.asarray(subgoal, dtype)
    centers = jnp.asarray(obstacle_centers, dtype)
    half_sizes = jnp.asarray(half_sizes, dtype)
    weights = config.weights if weights is None else weights
    weights = jax.tree.map(lambda w: jnp.asarray(w, dtype), weights)
    mask = jnp.asarray(problem.axis_mask(config), dtype)

    finite = (jnp.all(jnp.isfinite(x0)) & jnp.all(jnp.isfinite(subgoal)) & jnp.all(jnp.isfinite(centers))
              & jnp.all(jnp.isfinite(half_sizes)))
    x0 = jnp.where(jnp.isfinite(x0), x0, 0.0)
    p0, v0 = x0[:3], x0[3:] * mask
    subgoal = jnp.where(jnp.isfinite(subgoal), subgoal, p0)
    centers = jnp.where(jnp.isfinite(centers), centers, p0 + _FAR)
    half_sizes = jnp.where(jnp.isfinite(half_sizes), half_sizes, 0.01)
    rel_c = centers - p0
    low = jnp.asarray(config.workspace_low, dtype) - p0
    high = jnp.asarray(config.workspace_high, dtype) - p0
    keepout = half_sizes + jnp.asarray(config.margins, dtype).reshape(-1, 3)
    data = _Data(v0=v0[axes], goal=(subgoal - p0)[axes], centers=rel_c[..., axes], keepout=keepout[:, axes],
                 low=low[axes], high=high[axes], weights=weights)
    return _Prepared(data=data, dtype=dtype, p0=p0, v0=v0, subgoal=subgoal, rel_c=rel_c, half_sizes=half_sizes,
                     low=low, high=high, mask=mask, finite=finite, weights=weights)


def solve(x0: jax.Array, subgoal: jax.Array, obstacle_centers: jax.Array, half_sizes: jax.Array,
          config: MPCConfig, warm_start: jax.Array | None = None,
          weights: CostWeights | None = None) -> Solution:
    """Solve one MPC problem (paper §IV-C) from plain arrays; vmap for a batch. Never raises on values
    inside jit (only on shapes, at trace time).

    Args:
      x0: (6,) start state [p (m), v (m/s)]; planar configs ignore v_z.
      subgoal: (3,) the position to track, m (planar: its z is ignored).
      obstacle_centers: (H, O, 3) predicted obstacle centres at the instants of p_1 … p_N, m.
      half_sizes: (O, 3) obstacle half-sizes, m (used by 'rect' obstacles).
      config: the static problem and solver settings.
      warm_start: (H, 3) initial inputs, m/s² (e.g. :func:`shift_inputs` of the last plan);
        default zeros. Projected onto the input box.
      weights: cost weights as arrays (differentiable); default ``config.weights``.

    Raises:
      ValueError (at trace time) when an argument's shape is not the one above.

    Differentiable in every array argument (``config.gradient``); with 'implicit' the warm start
    gets a zero gradient (the optimum does not depend on it).

    Returns:
      A :class:`Solution`. ``feasible`` is False (and the plan finite) for non-finite inputs,
      a start inside an obstacle, or any plan that needs slack > ``config.slack_tol``.
    """
    H, O = config.horizon, config.num_obstacles
    axes = _axes(config)
    pr = _prepare(x0, subgoal, obstacle_centers, half_sizes, config, weights)
    data, dtype, p0, v0, subgoal, rel_c = pr.data, pr.dtype, pr.p0, pr.v0, pr.subgoal, pr.rel_c
    half_sizes, low, high, mask, finite, weights = pr.half_sizes, pr.low, pr.high, pr.mask, pr.finite, pr.weights

    if warm_start is not None:
        _check_shapes(config, warm_start=warm_start)
    u0 = jnp.zeros((H, 3), dtype) if warm_start is None else jnp.asarray(warm_start, dtype) / config.a_max
    u0 = jnp.clip(jnp.where(jnp.isfinite(u0), u0, 0.0), -1.0, 1.0)[:, axes]
    u = _optimise(u0, data, config)
    a_d = u * config.a_max
    if config.clamp_bounds:
        a_d = _clamp(a_d, data, config)
    a = jnp.zeros((H, 3), dtype).at[:, axes].set(a_d)
    a = jnp.where(jnp.all(jnp.isfinite(a)), a, 0.0)
    p, v = model.rollout(jnp.zeros_like(v0), v0, a, config.dt)
    goal = (subgoal - p0) * mask
    slack = problem.required_slack(p, rel_c, half_sizes, config)
    total = problem.cost(p, v, a, slack, goal, weights, config)
    # Exact violations (the workspace is checked in the relative frame the plan lives in).
    mask_b = mask > 0
    v_in = jnp.max(jnp.where(mask_b, jnp.maximum(0.0, jnp.abs(a) - config.a_max), 0.0))
    v_vel = jnp.max(jnp.where(mask_b, jnp.maximum(0.0, jnp.abs(v) - config.v_max), 0.0))
    v_ws = jnp.max(jnp.where(mask_b, jnp.maximum(0.0, jnp.maximum(p - high, low - p)), 0.0))
    viol = jnp.maximum(jnp.maximum(v_in, v_vel), v_ws)
    if O:
        viol = jnp.maximum(viol, jnp.max(problem.exact_obstacle_violation(p, rel_c, half_sizes, config)))
    max_slack = jnp.max(slack)
    feasible = finite & (max_slack <= config.slack_tol) & (viol <= config.violation_tol) & jnp.isfinite(total)
    return Solution(positions=p + p0, velocities=v, inputs=a, slack=slack, cost=total,
                    max_violation=viol, max_slack=max_slack, feasible=feasible)
