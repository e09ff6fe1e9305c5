"""The MPC NLP of :class:`~mpchgg_jax.mpc.config.MPCConfig`: cost, obstacle constraints, violations.

Shapes: H horizon, O obstacles. Positions ``p (H, 3)`` are p_1 … p_N, obstacle centres
``centers (H, O, 3)`` are the predicted centres at the same instants, ``half_sizes (O, 3)``.

Slack elimination: for fixed inputs the optimal slack of stage k is the smallest one that satisfies
every obstacle constraint, ``ξ_k = max(0, max_i 1 − h_i(p_k))`` (the cost increases with ξ). The
solver works on the inputs alone with ``w_slack ξ_k(a)²`` in the cost, which is the same NLP.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.mpc.config import CostWeights, MPCConfig


def axis_mask(config: MPCConfig) -> np.ndarray:
    """(3,) 1 for the axes that move (x, y; and z unless planar)."""
    return np.array([1.0, 1.0, 0.0 if config.planar else 1.0])


def _keepout_sizes(half_sizes: jax.Array, config: MPCConfig) -> jax.Array:
    """(O, 3) denominators hx+mx, … of the 'rect' ratios."""
    return half_sizes + jnp.asarray(config.margins, half_sizes.dtype).reshape(-1, 3)


def _ratios(p: jax.Array, centers: jax.Array, half_sizes: jax.Array, config: MPCConfig):
    """Per stage and obstacle: squared distance ratio to the cube radius and the box ratios.

    Returns (H, O) ‖Δ‖²/r² and (H, O, 3) |Δ_i|/(h_i+m_i) (z entry set to 0 when planar).
    """
    mask = jnp.asarray(axis_mask(config), p.dtype)
    delta = (p[:, None, :] - centers) * mask
    circle = jnp.sum(delta * delta, -1) / config.cube_radius ** 2
    box = jnp.abs(delta) / _keepout_sizes(half_sizes, config)[None]
    return circle, box


def smooth_max(x: jax.Array, alpha: float, mask: jax.Array | None = None) -> jax.Array:
    """S_α(x) = Σ x_i e^{αx_i} / Σ e^{αx_i} over the last axis (paper eq. 9); masked entries left out."""
    logits = alpha * x
    if mask is not None:
        logits = jnp.where(mask > 0, logits, -jnp.inf)
    w = jax.nn.softmax(logits, axis=-1)
    return jnp.sum(w * jnp.where(mask > 0, x, 0.0) if mask is not None else w * x, axis=-1)


def constraint_values(p, centers, half_sizes, config: MPCConfig) -> jax.Array:
    """(H, O) h_i(p_k): ≥ 1 is clear. Circle/sphere ‖Δ‖²/r² for 'cube', S_α of the ratios for 'rect'."""
    circle, box = _ratios(p, centers, half_sizes, config)
    mask = jnp.asarray(axis_mask(config), p.dtype)
    rect = smooth_max(box, config.alpha, mask)
    is_rect = jnp.asarray([s == "rect" for s in config.shapes])
    return jnp.where(is_rect[None], rect, circle)


def required_slack(p, centers, half_sizes, config: MPCConfig) -> jax.Array:
    """(H,) the smallest ξ_k ≥ 0 with h_i(p_k) ≥ 1 − ξ_k for all obstacles."""
    if config.num_obstacles == 0:
        return jnp.zeros(p.shape[:1], p.dtype)
    return jnp.maximum(0.0, jnp.max(1.0 - constraint_values(p, centers, half_sizes, config), axis=-1))


def exact_obstacle_violation(p, centers, half_sizes, config: MPCConfig) -> jax.Array:
    """(H, O) how far p_k is inside the true keep-out region, as a fraction of its size.

    'cube': 1 − ‖Δ‖/r; 'rect': 1 − max_i |Δ_i|/(h_i+m_i) (the exact box, not the smooth max);
    clipped at 0. Since S_α ≤ max and √(1−ξ) ≥ 1−ξ, this is at most the required slack.
    """
    circle, box = _ratios(p, centers, half_sizes, config)
    v_circle = 1.0 - jnp.sqrt(circle)
    v_rect = 1.0 - jnp.max(box, axis=-1)
    is_rect = jnp.asarray([s == "rect" for s in config.shapes])
    return jnp.maximum(0.0, jnp.where(is_rect[None], v_rect, v_circle))


def bound_violations(p, v, a, config: MPCConfig) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Largest violation of the input (m/s²), velocity (m/s) and workspace (m) bounds; 0 if none."""
    mask = jnp.asarray(axis_mask(config), p.dtype)
    lo = jnp.asarray(config.workspace_low, p.dtype)
    hi = jnp.asarray(config.workspace_high, p.dtype)
    va = jnp.max(jnp.maximum(0.0, jnp.abs(a) - config.a_max) * mask)
    vv = jnp.max(jnp.maximum(0.0, jnp.abs(v) - config.v_max) * mask)
    vp = jnp.max(jnp.maximum(0.0, jnp.maximum(p - hi, lo - p)) * mask)
    return va, vv, vp


def exact_violation(p, v, a, centers, half_sizes, config: MPCConfig) -> jax.Array:
    """() the largest violation of any hard constraint: obstacles (fraction of the keep-out size),
    velocity (m/s), workspace (m), inputs (m/s²). 0 when the plan is clear of everything."""
    va, vv, vp = bound_violations(p, v, a, config)
    out = jnp.maximum(jnp.maximum(va, vv), vp)
    if config.num_obstacles:
        out = jnp.maximum(out, jnp.max(exact_obstacle_violation(p, centers, half_sizes, config)))
    return out


def cost(p, v, a, slack, goal, weights: CostWeights, config: MPCConfig) -> jax.Array:
    """() the NLP objective (paper eq. 7) of a plan with the given slack (H,)."""
    mask = jnp.asarray(axis_mask(config), p.dtype)
    e = (p - goal[None]) * mask
    an = a / config.a_max
    return (weights.pos * jnp.sum(e * e) + weights.input * jnp.sum(an * an)
            + weights.slack * jnp.sum(slack * slack) + weights.terminal_vel * jnp.sum(v[-1] ** 2))
