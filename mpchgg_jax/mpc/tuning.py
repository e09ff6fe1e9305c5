"""MPC weight tuning on a closed-loop point-mass objective: an evaluation grid of weights, and the
weights' gradient through the solver (implicit differentiation), both over the same scenarios.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from mpchgg_jax.envs.tasks import TaskSpec
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig

VMAPPED = frozenset({"ddpg.actor_lr", "ddpg.critic_lr", "ddpg.gamma", "ddpg.polyak", "ddpg.polyak_span",
                     "ddpg.eta", "ddpg.action_l2", "ddpg.noise_std", "ddpg.random_eps"})
"""Keys whose values are per-run data inside one compiled group."""

_SECTIONS = {"ddpg": DDPGConfig, "replay": ReplayConfig, "env": TaskSpec}
_SCHEDULE_ONLY = {"checkpoint_every"}  # host-loop settings that a sweep run does not use


class ClosedLoopScenarios(NamedTuple):
    """Point-mass closed-loop problems: start, goal and the obstacles' true motion over the loop."""

    x0: jax.Array  # (S, 6) start [p (m), v (m/s)]
    goal: jax.Array  # (S, 3) position to reach, m
    centers: jax.Array  # (S, K + H, O, 3) obstacle centres at t0 + dt·(1 … K+H), m
    half_sizes: jax.Array  # (S, O, 3) m


def closed_loop_scenarios(key: jax.Array, spec: TaskSpec, config, num: int, steps: int) -> ClosedLoopScenarios:
    """``num`` problems of a task's obstacle layout: the goal across an obstacle from the start,
    so that tracking it straight collides; obstacles on their true (triangle-wave) motion."""
    from mpchgg_jax.envs.obstacles import obstacle_trajectory, sample_obstacle_params
    from mpchgg_jax.mpc.problem import axis_mask

    mask = jnp.asarray(axis_mask(config), jnp.float32)

    def one(k):
        k_obs, k_t, k_pick, k_dir, k_d0, k_d1 = jax.random.split(k, 6)
        params = sample_obstacle_params(k_obs, spec)
        t0 = jax.random.uniform(k_t, (), minval=0.0, maxval=10.0)
        times = t0 + config.dt * jnp.arange(0, steps + config.horizon + 1, dtype=jnp.float32)
        traj, _ = obstacle_trajectory(params, times)  # (K+H+1, O, 3)
        c = traj[0, jax.random.randint(k_pick, (), 0, spec.num_obstacles)]
        d = jax.random.normal(k_dir, (3,)) * mask
        d = d / jnp.linalg.norm(d)
        p0 = c + d * jax.random.uniform(k_d0, (), minval=0.15, maxval=0.25)
        goal = c - d * jax.random.uniform(k_d1, (), minval=0.10, maxval=0.20)
        return jnp.concatenate([p0, jnp.zeros(3)]), jnp.where(mask > 0, goal, p0), traj[1:], params.half_size

    x0, goal, centers, half = jax.vmap(one)(jax.random.split(key, num))
    return ClosedLoopScenarios(x0=x0, goal=goal, centers=centers, half_sizes=half)


def closed_loop_cost(weights, scen: ClosedLoopScenarios, config, steps: int, clearance: float,
                     clearance_weight: float = 100.0):
    """Mean over scenarios of Σ_k ‖p_k − g‖² + β·Σ_k relu(clearance − d_k)², and the metrics.

    Each of K steps solves the MPC (mpchgg_jax.mpc.solver.solve, weights as data so gradients reach
    them) and applies its first input to the exact double integrator for Ts; d_k is the planar
    distance from the point to the nearest obstacle centre (clearance ~ the keep-out radius).
    """
    from mpchgg_jax.mpc import model, solver
    from mpchgg_jax.mpc.problem import axis_mask

    mask = jnp.asarray(axis_mask(config), jnp.float32)
    H = config.horizon

    def episode(x0, goal, centers, half):
        @jax.checkpoint
        def body(x, k):
            window = jax.lax.dynamic_slice_in_dim(centers, k, H, axis=0)
            sol = solver.solve(x, goal, window, half, config, weights=weights)
            p, v = model.step(x[:3], x[3:], sol.inputs[0], config.dt)
            gap = jnp.min(jnp.linalg.norm((centers[k][:, :] - p) * mask, axis=-1))
            track = jnp.sum(jnp.square((p - goal) * mask))
            pen = jnp.square(jax.nn.relu(clearance - gap))
            return jnp.concatenate([p, v]), (track, pen, gap, sol.feasible)

        _, (track, pen, gap, feas) = jax.lax.scan(body, x0, jnp.arange(steps))
        return (jnp.sum(track) + clearance_weight * jnp.sum(pen),
                {"tracking": jnp.sum(track), "penalty": jnp.sum(pen), "min_gap": jnp.min(gap),
                 "final_distance": jnp.sqrt(track[-1]), "feasible": jnp.mean(feas.astype(jnp.float32))})

    costs, info = jax.vmap(episode)(scen.x0, scen.goal, scen.centers, scen.half_sizes)
    return jnp.mean(costs), jax.tree.map(jnp.mean, info) | {"collided": jnp.mean(info["min_gap"] < clearance)}


def weights_from_log(logw: jax.Array):
    from mpchgg_jax.mpc.config import CostWeights
    w = jnp.exp(logw)
    return CostWeights(pos=w[0], input=w[1], slack=w[2], terminal_vel=w[3])


def tune_mpc_weights(config, scen: ClosedLoopScenarios, steps: int, clearance: float, *,
                     iterations: int = 50, lr: float = 0.05):
    """Adam on log(w_pos, w_input, w_slack, w_terminal_vel) through the differentiable solver.

    Works in float32 and float64: the solver's weight gradients are finite in both and agree
    (tests/mpc/test_mpc_solver.py); a non-finite gradient, should one occur, is zeroed here so the step
    leaves the weights where they were. Inputs held at the a_max bound pass no gradient, so
    scenarios that saturate the input on every step give zero gradients too.

    Returns (history of the objective (iterations,), the tuned CostWeights, its objective, info).
    """
    import optax

    w0 = config.weights
    logw = jnp.log(jnp.stack([w0.pos, w0.input, w0.slack, w0.terminal_vel]))
    loss = lambda lw: closed_loop_cost(weights_from_log(lw), scen, config, steps, clearance)
    tx = optax.adam(lr)

    @jax.jit
    def step(lw, opt):
        (value, _), g = jax.value_and_grad(loss, has_aux=True)(lw)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, opt = tx.update(g, opt, lw)
        return optax.apply_updates(lw, upd), opt, value

    opt = tx.init(logw)
    history = []
    best = (jnp.inf, logw)
    for _ in range(iterations):
        new, opt, value = step(logw, opt)
        if float(value) < float(best[0]):
            best = (value, logw)
        history.append(float(value))
        logw = new
    final, info = jax.jit(loss)(best[1])
    return history, weights_from_log(best[1]), float(final), jax.device_get(info)


def sweep_mpc_weights(config, scen: ClosedLoopScenarios, steps: int, clearance: float, grid: jax.Array):
    """The closed-loop objective of many weight vectors in one vmapped call: grid (W, 4) of
    (w_pos, w_input, w_slack, w_terminal_vel) -> (objective (W,), info of (W,))."""
    fn = lambda w: closed_loop_cost(weights_from_log(jnp.log(w)), scen, config, steps, clearance)
    return jax.jit(jax.vmap(fn))(grid)
