"""Projected Gauss–Newton with an augmented Lagrangian: the MPC solve in fixed-count ``lax`` loops.

Why this shape (issue 4, "what is known about the difficulty"): a fixed-step projected gradient on
this NLP either crawls or diverges because the input Hessian (~1e-5 in m/s²) and the slack weight
(100–1000) differ by eight orders of magnitude. Here

* the inputs are scaled to ``u = a / a_max ∈ [−1, 1]`` and the slack is eliminated exactly
  (see :mod:`mpchgg_jax.mpc.problem`), so the decision vector is just ``u (H, 3)``;
* the objective is a sum of squared residuals — tracking, effort and terminal velocity (linear in
  u), ``√w_ξ·ξ_k(u)`` (the obstacle part) and the augmented-Lagrangian terms of the velocity and
  workspace bounds (linear in u) — so its Gauss–Newton Hessian ``2JᵀJ`` is the exact, constant
  Hessian of the quadratic part plus a PSD curvature term for the obstacles: a Newton-quality step
  at gradient cost (H·3 = 24 variables, one 24×24 Cholesky);
* the input box is kept by projection: a projected Newton step (Bertsekas) on the variables that
  are not held at a bound, globalised by trying the step lengths 1, ½, …, and 0 and keeping the
  best (a fixed-width backtracking with no while loop, so it never ascends and stays differentiable);
* the velocity/workspace multipliers and penalty are updated ``outer_iterations`` times.

Everything runs in ``lax.scan`` with fixed counts, so the solve is jittable, vmappable and
reverse-mode differentiable (gradients flow through the unrolled iterations).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax.mpc import model, problem
from mpchgg_jax.mpc.config import CostWeights, MPCConfig

_FAR = 1.0e3
_EPS_ACTIVE = 0.05  # width of the bound-active set in u = a/a_max
_NEAR = 0.3  # obstacle constraints with 1 − h ≥ −_NEAR count as nearly active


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


class _Data(struct.PyTreeNode):
    """Problem data in coordinates relative to the start position (better f32 resolution)."""

    v0: jax.Array  # (3,)
    goal: jax.Array  # (3,) relative
    centers: jax.Array  # (H, O, 3) relative
    half_sizes: jax.Array  # (O, 3)
    low: jax.Array  # (3,) relative workspace corner
    high: jax.Array  # (3,)
    weights: CostWeights


def _rollout(u, data: _Data, config: MPCConfig):
    return model.rollout(jnp.zeros_like(data.v0), data.v0, u * config.a_max, config.dt)


def _bound_constraints(p, v, data: _Data, config: MPCConfig) -> jax.Array:
    """(4, H, 3) scaled linear constraints c ≤ 0: v ≤ v_max, −v ≤ v_max, p ≤ high, −p ≤ −low."""
    scale_p = 1.0 / config.reach
    return jnp.stack([(v - config.v_max) / config.v_max, (-v - config.v_max) / config.v_max,
                      (p - data.high) * scale_p, (data.low - p) * scale_p])


def _residuals(u, lam, rho, data: _Data, config: MPCConfig, with_model_rows: bool = False):
    """Residual vector r(u) with Σ r² = augmented-Lagrangian merit (up to a constant in u).

    With ``with_model_rows`` also returns the quadratic rows alone, every bound and obstacle
    constraint row without its hinge, and which of those are nearly active: the model of the
    boundary-following step (see :func:`_newton_step`).
    """
    mask = jnp.asarray(problem.axis_mask(config), u.dtype)
    w = data.weights
    p, v = _rollout(u, data, config)
    parts = [jnp.sqrt(w.pos) * ((p - data.goal) * mask).ravel(),
             jnp.sqrt(w.input) * (u * mask).ravel(),
             jnp.sqrt(w.terminal_vel) * (v[-1] * mask)]
    quad = jnp.concatenate(parts)
    shifted = (jnp.sqrt(0.5 * rho) * (_bound_constraints(p, v, data, config) + lam / rho) * mask).ravel()
    bounds = jnp.maximum(0.0, shifted)
    if config.num_obstacles:
        gap = 1.0 - problem.constraint_values(p, data.centers, data.half_sizes, config)  # (H, O)
        hinge = jnp.sqrt(w.slack) * jnp.maximum(0.0, jnp.max(gap, axis=-1))
        model_rows = jnp.concatenate([shifted, jnp.sqrt(w.slack) * gap.ravel()])
        near = jnp.concatenate([shifted >= -_NEAR * jnp.sqrt(0.5 * rho),
                                gap.ravel() >= -_NEAR])
    else:
        hinge = jnp.zeros((0,), u.dtype)
        model_rows, near = shifted, shifted >= -_NEAR * jnp.sqrt(0.5 * rho)
    if with_model_rows:
        return (jnp.concatenate([quad, bounds, hinge]), quad, model_rows), near
    return jnp.concatenate([quad, bounds, hinge])


def _merit(u, lam, rho, data, config):
    r = _residuals(u, lam, rho, data, config)
    return jnp.sum(r * r)


def _pcg(a: jax.Array, b: jax.Array, iterations: int) -> jax.Array:
    """Solve the SPD system a·x = b (n ≤ ~30) by Jacobi-preconditioned conjugate gradients.

    Matmul-only on purpose: LAPACK custom calls (Cholesky) inside the vmapped iteration loop hung
    the XLA CPU runtime at batch ≥ 256 (jax 0.10.2), and n iterations are exact in exact arithmetic.
    """
    inv_diag = 1.0 / jnp.diagonal(a)

    def body(_, carry):
        x, r, z, p, rz = carry
        ap = a @ p
        alpha = rz / jnp.maximum(p @ ap, 1e-30)
        x = x + alpha * p
        r = r - alpha * ap
        z = inv_diag * r
        rz_new = r @ z
        p = z + (rz_new / jnp.maximum(rz, 1e-30)) * p
        return x, r, z, p, rz_new

    z0 = inv_diag * b
    init = (jnp.zeros_like(b), b, z0, z0, b @ z0)
    return jax.lax.fori_loop(0, iterations, body, init)[0]


def _newton_step(u, lam, rho, data: _Data, config: MPCConfig):
    """One projected Gauss–Newton step with a fixed-width backtracking.

    Two directions are tried. The plain one is Gauss–Newton on the merit; at a plan that just
    touches an obstacle its hinge is inactive, so that model cannot see the obstacle and its step
    dives in (every step length is rejected and the solve stalls). The second direction also
    linearises every obstacle constraint within ``_NEAR`` of being active as if it were active —
    a step that slides along the keep-out boundary. The best candidate of both is kept.
    """
    shape = u.shape
    x = u.ravel()
    fun = lambda y: _residuals(y.reshape(shape), lam, rho, data, config, with_model_rows=True)
    jac, near = jax.jacfwd(fun, has_aux=True)(x)
    rows, _ = fun(x)
    free_axis = jnp.broadcast_to(jnp.asarray(problem.axis_mask(config), x.dtype), shape).ravel() > 0

    def direction(r, j, grad):
        # Bertsekas' projected Newton: variables within eps of a bound that the gradient pushes
        # outwards are held out of the Newton system and take a diagonally scaled gradient step
        # instead (onto the bound after clipping); the others take the reduced Newton step.
        hess = 2.0 * j.T @ j
        diag = jnp.diagonal(hess)
        pg = x - jnp.clip(x - grad / (diag + 1e-12), -1.0, 1.0)
        eps = jnp.minimum(_EPS_ACTIVE, jnp.max(jnp.abs(pg)))
        held = ((x <= -1.0 + eps) & (grad > 0)) | ((x >= 1.0 - eps) & (grad < 0))
        free = (~held & free_axis).astype(x.dtype)
        reduced = hess * free[:, None] * free[None, :]
        reduced = reduced + jnp.diag((1.0 - free) + free * (config.damping * diag + 1e-9))
        g = 2.0 * j.T @ r
        d = -_pcg(reduced, free * g, 2 * x.shape[0])
        d = d - (held & free_axis).astype(x.dtype) * grad / (diag + 1e-12)
        return jnp.where(jnp.isfinite(d), d, -jnp.where(free_axis, grad, 0.0))  # a failed factorisation: gradient

    (r_n, quad, model_rows), (j_n, j_quad, j_model) = rows, jac
    grad = 2.0 * j_n.T @ r_n
    near = near.astype(x.dtype)
    r_c = jnp.concatenate([quad, model_rows * near])
    j_c = jnp.concatenate([j_quad, j_model * near[:, None]])
    dirs = [direction(r_n, j_n, grad), direction(r_c, j_c, grad)]
    dirs.append(-jnp.where(free_axis, grad, 0.0) / (jnp.max(jnp.abs(jnp.diagonal(2.0 * j_n.T @ j_n))) + 1e-12))
    steps = jnp.asarray([2.0 ** -i for i in range(config.line_search_steps)], x.dtype)
    cands = [x[None]] + [jnp.clip(x[None] + steps[:, None] * d[None], -1.0, 1.0) for d in dirs]
    cands = jnp.concatenate(cands)
    merits = jax.vmap(lambda c: _merit(c.reshape(shape), lam, rho, data, config))(cands)
    merits = jnp.where(jnp.isfinite(merits), merits, jnp.inf)
    best = jnp.argmin(merits)
    return cands[best].reshape(shape)


def _optimise(u0, data: _Data, config: MPCConfig):
    dtype = u0.dtype
    lam0 = jnp.zeros((4,) + u0.shape, dtype)

    def inner(carry, _):
        u, lam, rho = carry
        return (_newton_step(u, lam, rho, data, config), lam, rho), None

    def outer(carry, _):
        (u, lam, rho), _ = jax.lax.scan(inner, carry, None, length=config.inner_iterations)
        p, v = _rollout(u, data, config)
        c = _bound_constraints(p, v, data, config)
        lam = jnp.maximum(0.0, lam + rho * c)
        rho = jnp.minimum(rho * config.penalty_growth, config.penalty_max)
        return (u, lam, rho), None

    init = (u0, lam0, jnp.asarray(config.penalty_init, dtype))
    (u, _, _), _ = jax.lax.scan(outer, init, None, length=config.outer_iterations)
    return u


def _clamp(a, data: _Data, config: MPCConfig):
    """Clamp each input, in order, so that the next velocity and position stay inside their bounds
    where the input bound allows it (velocity first, then the workspace)."""
    mask = jnp.asarray(problem.axis_mask(config), a.dtype) > 0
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
        lo = jnp.where(ok1, lo1, jnp.where(ok2, v_lo, -config.a_max))
        hi = jnp.where(ok1, hi1, jnp.where(ok2, v_hi, config.a_max))
        ak = jnp.where(mask, jnp.clip(a[k], lo, hi), 0.0)
        p, v = model.step(p, v, ak, dt)
        out.append(ak)
    return jnp.stack(out)


def solve(x0: jax.Array, subgoal: jax.Array, obstacle_centers: jax.Array, half_sizes: jax.Array,
          config: MPCConfig, warm_start: jax.Array | None = None,
          weights: CostWeights | None = None) -> Solution:
    """Solve one MPC problem (SPEC §6) from plain arrays. Never raises inside jit; vmap for a batch.

    Args:
      x0: (6,) start state [p (m), v (m/s)]; planar configs ignore v_z.
      subgoal: (3,) the position to track, m (planar: its z is ignored).
      obstacle_centers: (H, O, 3) predicted obstacle centres at the instants of p_1 … p_N, m.
      half_sizes: (O, 3) obstacle half-sizes, m (used by 'rect' obstacles).
      config: the static problem and solver settings.
      warm_start: (H, 3) initial inputs, m/s² (e.g. :func:`shift_inputs` of the last plan);
        default zeros. Projected onto the input box.
      weights: cost weights as arrays (differentiable); default ``config.weights``.

    Returns:
      A :class:`Solution`. ``feasible`` is False (and the plan finite) for non-finite inputs,
      a start inside an obstacle, or any plan that needs slack > ``config.slack_tol``.
    """
    H, O = config.horizon, config.num_obstacles
    dtype = jnp.result_type(x0.dtype, jnp.float32) if jnp.issubdtype(x0.dtype, jnp.floating) else jnp.float32
    x0 = jnp.asarray(x0, dtype)
    subgoal = jnp.asarray(subgoal, dtype)
    centers = jnp.asarray(obstacle_centers, dtype).reshape(H, O, 3)
    half_sizes = jnp.asarray(half_sizes, dtype).reshape(O, 3)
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
    data = _Data(v0=v0, goal=(subgoal - p0) * mask, centers=centers - p0, half_sizes=half_sizes,
                 low=jnp.asarray(config.workspace_low, dtype) - p0,
                 high=jnp.asarray(config.workspace_high, dtype) - p0, weights=weights)

    u0 = jnp.zeros((H, 3), dtype) if warm_start is None else jnp.asarray(warm_start, dtype) / config.a_max
    u0 = jnp.clip(jnp.where(jnp.isfinite(u0), u0, 0.0), -1.0, 1.0) * mask
    u = _optimise(u0, data, config)
    a = u * config.a_max
    if config.clamp_bounds:
        a = _clamp(a, data, config)
    a = jnp.where(jnp.all(jnp.isfinite(a)), a, 0.0)
    p, v = model.rollout(jnp.zeros_like(v0), v0, a, config.dt)
    slack = problem.required_slack(p, data.centers, half_sizes, config)
    total = problem.cost(p, v, a, slack, data.goal, weights, config)
    # Exact violations (the workspace is checked in the relative frame the plan lives in).
    mask_b = mask > 0
    v_in = jnp.max(jnp.where(mask_b, jnp.maximum(0.0, jnp.abs(a) - config.a_max), 0.0))
    v_vel = jnp.max(jnp.where(mask_b, jnp.maximum(0.0, jnp.abs(v) - config.v_max), 0.0))
    v_ws = jnp.max(jnp.where(mask_b, jnp.maximum(0.0, jnp.maximum(p - data.high, data.low - p)), 0.0))
    viol = jnp.maximum(jnp.maximum(v_in, v_vel), v_ws)
    if O:
        viol = jnp.maximum(viol, jnp.max(problem.exact_obstacle_violation(p, data.centers, half_sizes, config)))
    max_slack = jnp.max(slack)
    feasible = finite & (max_slack <= config.slack_tol) & (viol <= config.violation_tol) & jnp.isfinite(total)
    return Solution(positions=p + p0, velocities=v, inputs=a, slack=slack, cost=total,
                    max_violation=viol, max_slack=max_slack, feasible=feasible)
