"""One projected Gauss–Newton step of the MPC solve (:mod:`mpchgg_jax.mpc.solver`) and the closed-form
pieces it is made of.

This holds the scaled problem on the moving axes (:class:`_Data`, relative to the start position),
its constant rollout matrices (:class:`_Consts`), the linear bounds and obstacle gaps, the
augmented-Lagrangian merit, its gradient and Gauss–Newton Hessians in closed form
(:func:`_gn_parts`), and the step itself (:func:`_newton_step`): a projected Newton direction
globalised by scoring every step length of three directions in one batched merit evaluation. The
fixed-count loops around it, the implicit gradient and the :class:`~mpchgg_jax.mpc.solver.Solution`
are the solver's.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from mpchgg_jax.mpc import linsolve, model
from mpchgg_jax.mpc.config import CostWeights, MPCConfig

_EPS_ACTIVE = 0.05  # width of the bound-active set in u = a/a_max
_NEAR = 0.3  # constraints with 1 − h ≥ −_NEAR count as nearly active in the boundary-following model


class _Data(struct.PyTreeNode):
    """Problem data on the d moving axes, relative to the start position (better f32 resolution)."""

    v0: jax.Array  # (d,) m/s
    goal: jax.Array  # (d,) relative, m
    centers: jax.Array  # (H, O, d) relative, m
    keepout: jax.Array  # (O, d) 'rect' denominators h + m, m
    low: jax.Array  # (d,) relative workspace corner, m
    high: jax.Array  # (d,)
    weights: CostWeights


class _Consts:
    """Constant matrices of the scaled problem (numpy, cast at trace time)."""

    def __init__(self, config: MPCConfig, dtype):
        H = config.horizon
        steps, mp, mv = model.rollout_matrices(H, config.dt)
        mp, mv = mp * config.a_max, mv * config.a_max
        f = lambda x: jnp.asarray(x, dtype)
        self.steps = f(steps[:, None])  # (H, 1) s
        self.mp = f(mp)  # (H, H) m per unit u
        self.mv = f(mv)  # (H, H) m/s per unit u
        # (2H, H, H): M[k, i] M[k, j] for the position rows, then the velocity rows.
        self.kron = f(np.concatenate([np.einsum("ki,kj->kij", mp, mp), np.einsum("ki,kj->kij", mv, mv)]))
        self.kdiag = f(np.concatenate([mp * mp, mv * mv]))  # (2H, H): M[k, i]²
        last = np.zeros((H, 1))
        last[-1] = 1.0
        self.last = f(last)  # (H, 1) selects v_N
        self.is_rect = [s == "rect" for s in config.shapes]


# Small axes (d ≤ 3 coordinates, O obstacles) are summed and maximised by explicit Python loops:
# XLA keeps elementwise chains in one fused kernel, while every reduction starts a new one, and at
# batch 1 the solve's time is the number of kernels it launches.
def _sum(xs):
    out = xs[0]
    for x in xs[1:]:
        out = out + x
    return out


def _rollout(u, data: _Data, k: _Consts):
    """(…, H, d) scaled inputs → relative positions and velocities (…, H, d)."""
    p = k.steps * data.v0 + jnp.einsum("kj,...jd->...kd", k.mp, u)
    v = data.v0 + jnp.einsum("kj,...jd->...kd", k.mv, u)
    return p, v


def _bounds(p, v, data: _Data, config: MPCConfig):
    """(4, …, H, d) scaled linear constraints c ≤ 0: v ≤ v_max, −v ≤ v_max, p ≤ high, −p ≤ −low."""
    s = 1.0 / config.reach
    return jnp.stack([(v - config.v_max) / config.v_max, (-v - config.v_max) / config.v_max,
                      (p - data.high) * s, (data.low - p) * s])


def _gaps(p, data: _Data, config: MPCConfig, k: _Consts, with_normal: bool):
    """Per obstacle i: gap 1 − h_i(p_k) (…, H) (> 0: inside) and, optionally, ∂gap/∂p (…, H, d)."""
    r2 = config.cube_radius ** 2
    out = []
    for i, rect in enumerate(k.is_rect):
        delta = [p[..., a] - data.centers[:, i, a] for a in range(p.shape[-1])]
        if not rect:
            gap = 1.0 - _sum([x * x for x in delta]) / r2
            normal = [(-2.0 / r2) * x for x in delta] if with_normal else None
        else:
            x = [jnp.abs(dx) / data.keepout[i, a] for a, dx in enumerate(delta)]
            top = x[0]
            for xa in x[1:]:
                top = jnp.maximum(top, xa)
            e = [jnp.exp(config.alpha * (xa - top)) for xa in x]
            z = _sum(e)
            w = [ea / z for ea in e]
            smax = _sum([wa * xa for wa, xa in zip(w, x)])
            gap = 1.0 - smax
            normal = ([-(wa * (1.0 + config.alpha * (xa - smax))) * jnp.sign(dx) / data.keepout[i, a]
                       for a, (wa, xa, dx) in enumerate(zip(w, x, delta))] if with_normal else None)
        out.append((gap, None if normal is None else jnp.stack(normal, -1)))
    return out


def _max_gap(gaps):
    """(…, H) the largest gap over obstacles and (…, H, d) its normal (None without normals)."""
    g, n = gaps[0]
    for gi, ni in gaps[1:]:
        if n is not None:
            n = jnp.where((gi > g)[..., None], ni, n)
        g = jnp.maximum(g, gi)
    return g, n


def _merit(u, p, v, lam, rho, data: _Data, config: MPCConfig, k: _Consts):
    """Augmented-Lagrangian merit (up to a constant) of scaled inputs ``u`` (…, H, d) with their
    positions and velocities → (…)."""
    w = data.weights
    e = p - data.goal
    per = w.pos * e * e + w.input * u * u + w.terminal_vel * k.last * v * v  # (…, H, d)
    lam = lam.reshape(lam.shape[:1] + (1,) * (p.ndim - 2) + lam.shape[1:])  # (4, [1,] H, d)
    sh = jnp.maximum(0.0, _bounds(p, v, data, config) + lam / rho)
    per = _sum([per[..., a] for a in range(per.shape[-1])]) + (0.5 * rho) * _sum(
        [sh[i, ..., a] * sh[i, ..., a] for i in range(4) for a in range(per.shape[-1])])  # (…, H)
    if config.num_obstacles:
        xi = jnp.maximum(0.0, _max_gap(_gaps(p, data, config, k, with_normal=False))[0])  # (…, H)
        per = per + w.slack * xi * xi
    return jnp.sum(per, -1)


def _merit_u(u, lam, rho, data, config, k):
    p, v = _rollout(u, data, k)
    return _merit(u, p, v, lam, rho, data, config, k)


def _cho_solve(a, b, diag, method):
    """Solve SPD a x = b for a stack (…, n, n) with known diagonal, Jacobi-scaled first."""
    s = jax.lax.rsqrt(diag)
    return s * linsolve.spd_solve(a * s[..., :, None] * s[..., None, :], s * b, method)


def _gn_parts(u, p, v, lam, rho, data: _Data, config: MPCConfig, k: _Consts):
    """Gradient (H, d) of the merit, two Gauss–Newton Hessians (2, n, n) and their diagonals (2, n),
    in closed form: the merit's own, and one that also has the curvature of every nearly active
    constraint (as if its hinge were active) — it keeps a step that approaches an obstacle or bound
    from outside from diving through it, since the plain model cannot see a constraint before it is
    violated."""
    H, d = u.shape
    w = data.weights
    e = p - data.goal
    sh = _bounds(p, v, data, config) + lam / rho  # (4, H, d)
    val = jnp.maximum(sh, 0.0)
    sp, sv = 1.0 / config.reach, 1.0 / config.v_max
    gp = 2.0 * w.pos * e + rho * sp * (val[2] - val[3])  # (H, d)
    gv = rho * sv * (val[0] - val[1]) + 2.0 * w.terminal_vel * k.last * v
    act = [(sh[i] > 0).astype(u.dtype) for i in range(4)]
    near = [(sh[i] >= -_NEAR).astype(u.dtype) for i in range(4)]
    dp = jnp.stack([2.0 * w.pos + rho * sp * sp * (act[2] + act[3]),
                    2.0 * w.pos + rho * sp * sp * (near[2] + near[3])])  # (2, H, d)
    dv = jnp.stack([rho * sv * sv * (act[0] + act[1]), rho * sv * sv * (near[0] + near[1])]) \
        + 2.0 * w.terminal_vel * k.last
    eye = np.eye(d)
    wp = dp[..., None] * eye  # (2, H, d, d)
    if config.num_obstacles:
        gaps = _gaps(p, data, config, k, with_normal=True)
        g, n = _max_gap(gaps)
        hinge = jnp.maximum(0.0, g)
        gp = gp + (2.0 * w.slack) * hinge[:, None] * n
        outer = lambda m: m[:, :, None] * m[:, None, :]
        wp = wp + (2.0 * w.slack) * jnp.stack([
            (hinge > 0).astype(u.dtype)[:, None, None] * outer(n),
            _sum([(gi >= -_NEAR).astype(u.dtype)[:, None, None] * outer(ni) for gi, ni in gaps])])
    wv = dv[..., None] * eye
    grad = jnp.sum(k.mp[:, :, None] * gp[:, None, :] + k.mv[:, :, None] * gv[:, None, :], 0) + 2.0 * w.input * u
    wall = jnp.concatenate([wp, wv], axis=1)  # (2, 2H, d, d)
    hess = jnp.einsum("kij,skab->siajb", k.kron, wall)  # (2, H, d, H, d)
    hess = hess.reshape(2, H * d, H * d) + (2.0 * w.input) * np.eye(H * d)
    wdiag = jnp.diagonal(wall, axis1=-2, axis2=-1)  # (2, 2H, d)
    diag = jnp.sum(k.kdiag[None, :, :, None] * wdiag[:, :, None, :], 1).reshape(2, H * d) + 2.0 * w.input
    return grad, hess, diag


def _newton_step(u, p, v, lam, rho, data: _Data, config: MPCConfig, k: _Consts):
    """One projected Gauss–Newton step with a fixed-width backtracking; returns the new u, p, v.

    Three directions are tried: Gauss–Newton on the merit; Gauss–Newton with the curvature of the
    nearly active constraints added (see :func:`_gn_parts`); and a diagonally scaled gradient step.
    All step lengths of all three are scored in one batched merit evaluation; the best wins (the
    current point is a candidate, so the merit never increases).
    """
    shape = u.shape
    x = u.ravel()
    grad, hess, hd = _gn_parts(u, p, v, lam, rho, data, config, k)
    g = grad.ravel()
    diag = hd[0]
    # Bertsekas' projected Newton: variables within eps of a bound that the gradient pushes
    # outwards are held out of the Newton system and take a diagonally scaled gradient step
    # instead (onto the bound after clipping); the others take the reduced Newton step.
    pg = x - jnp.clip(x - g / diag, -1.0, 1.0)
    eps = jnp.minimum(_EPS_ACTIVE, jnp.max(jnp.abs(pg)))
    held = ((x <= -1.0 + eps) & (g > 0)) | ((x >= 1.0 - eps) & (g < 0))
    free = (~held).astype(x.dtype)
    n = x.shape[0]
    eye = np.eye(n)
    red_diag = (1.0 - free) + free * ((1.0 + config.damping) * hd + 1e-9)  # (2, n)
    reduced = hess * (free[:, None] * free[None, :]) * (1.0 - eye) + red_diag[:, :, None] * eye
    step = (-_cho_solve(reduced, jnp.broadcast_to(free * g, (2, n)), red_diag, config.linear_solver)
            - (1.0 - free) * g / diag)
    step = jnp.where(jnp.isfinite(step), step, -g / diag)
    dirs = jnp.concatenate([step, (-g / hd[1])[None]])  # (3, n)
    lengths = np.asarray([2.0 ** -i for i in range(config.line_search_steps)])
    cands = jnp.clip(x + lengths[None, :, None] * dirs[:, None, :], -1.0, 1.0).reshape((-1,) + shape)
    cands = jnp.concatenate([u[None], cands])
    cp, cv = _rollout(cands, data, k)
    merits = _merit(cands, cp, cv, lam, rho, data, config, k)
    best = jnp.argmin(jnp.where(jnp.isfinite(merits), merits, jnp.inf))
    return cands[best], cp[best], cv[best]
