"""MPC solver: config validation, closed form, IPOPT reference, warm start, gradients, bad input."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax import PAPER_TASKS, get_task
from mpchgg_jax.mpc import CostWeights, MPCConfig, shift_inputs, solve
from mpchgg_jax.mpc.model import rollout_matrices
from mpchgg_jax.mpc.scenarios import random_scenarios

LAYOUTS = ("DynamicSquareObstacles", "DynamicMixedObstacles", "DynamicRectObstacles", "DynamicLiftedObstacles")


@functools.cache
def batched_solver(config: MPCConfig):
    return jax.jit(jax.vmap(lambda s: solve(s.x0, s.subgoal, s.centers, s.half_sizes, config)))


@functools.cache
def single_solver(config: MPCConfig):
    return jax.jit(lambda x0, g, c, h, w: solve(x0, g, c, h, config, warm_start=w))


# Config ------------------------------------------------------------------------------------
@pytest.mark.parametrize("field,value", [("horizon", 0), ("horizon", -3), ("dt", 0.0), ("dt", -0.01),
                                         ("a_max", -1.0), ("w_pos", -1.0), ("w_slack", 0.0),
                                         ("outer_iterations", 0), ("alpha", float("nan")),
                                         ("gradient", "adjoint"), ("linear_solver", "lu"), ("horizon", 8.0),
                                         ("inner_iterations", True)])
def test_config_rejects_bad_values(field, value):
    with pytest.raises(ValueError, match=str(value) if value == value else "nan"):
        MPCConfig(**{field: value})


def test_config_takes_numpy_integers():
    cfg = MPCConfig(horizon=np.int64(6), outer_iterations=np.int32(2))
    assert (cfg.horizon, cfg.outer_iterations) == (6, 2) and type(cfg.horizon) is int


def test_solve_names_the_argument_of_a_wrong_shape():
    cfg = MPCConfig.from_task(get_task("DynamicSquareObstacles"))  # H = 8, O = 2
    H, O = cfg.horizon, cfg.num_obstacles
    x0, goal, centers, half = jnp.zeros(6), jnp.zeros(3), jnp.ones((H, O, 3)), jnp.full((O, 3), 0.03)
    solve(x0, goal, centers, half, cfg)  # the right shapes pass
    bad = {"obstacle_centers": (x0, goal, jnp.swapaxes(centers, 0, 1), half, None),  # as many numbers
           "half_sizes": (x0, goal, centers, half.ravel(), None),
           "x0": (x0[:3], goal, centers, half, None),
           "subgoal": (x0, jnp.zeros((4, 3)), centers, half, None),  # a batch, not vmapped
           "warm_start": (x0, goal, centers, half, jnp.zeros((H - 1, 3)))}
    for name, (a, g, c, h, w) in bad.items():
        with pytest.raises(ValueError, match=f"{name} must have shape.*vmap"):
            solve(a, g, c, h, cfg, warm_start=w)


def test_config_rejects_inverted_bounds_and_bad_shapes():
    with pytest.raises(ValueError, match="inverted"):
        MPCConfig(workspace_low=(1.0, 0.0, 0.0), workspace_high=(0.0, 1.0, 1.0))
    with pytest.raises(ValueError, match="sphere"):
        MPCConfig(shapes=("sphere",))
    with pytest.raises(ValueError, match="margins"):
        MPCConfig(shapes=("rect",), margins=((0.0, 0.0),))


@pytest.mark.parametrize("name", PAPER_TASKS)
def test_config_from_task(name):
    from mpchgg_jax.mpc.config import TASK_MPC
    spec = get_task(name)
    cfg = MPCConfig.from_task(spec)
    own = TASK_MPC[name]
    assert cfg.w_pos == own.w_pos and cfg.w_slack == own.w_slack and cfg.cube_radius == own.cube_radius
    assert cfg.shapes == tuple(o.shape for o in spec.obstacles)
    assert cfg.margins == tuple(own.margin_of.get(o.name, (0.0, 0.0, 0.0)) for o in spec.obstacles)
    assert cfg.planar == spec.planar and cfg.workspace_low == spec.workspace_low
    assert cfg.reach == pytest.approx(0.08)
    hash(cfg)  # static argument of jit


# Closed form -------------------------------------------------------------------------------
def test_unconstrained_quadratic_matches_closed_form():
    cfg = MPCConfig(shapes=(), planar=False, a_max=1e3, v_max=1e3)
    x0 = np.array([0.3, -0.2, 0.1, 0.4, -0.3, 0.2])
    goal = np.array([0.35, -0.15, 0.05])
    steps, mp, mv = rollout_matrices(cfg.horizon, cfg.dt)
    # Least squares in a (per axis): w_pos‖P a + b‖² + w_in‖a/a_max‖² + w_v‖V_N a + v0‖².
    a_ref = np.zeros((cfg.horizon, 3))
    for ax in range(3):
        b = x0[ax] + steps * x0[3 + ax] - goal[ax]
        A = np.vstack([np.sqrt(cfg.w_pos) * mp, np.sqrt(cfg.w_input) / cfg.a_max * np.eye(cfg.horizon),
                       np.sqrt(cfg.w_terminal_vel) * mv[-1:]])
        rhs = -np.concatenate([np.sqrt(cfg.w_pos) * b, np.zeros(cfg.horizon), np.sqrt(cfg.w_terminal_vel) * x0[3 + ax:4 + ax]])
        a_ref[:, ax] = np.linalg.lstsq(A, rhs, rcond=None)[0]
    sol = solve(jnp.asarray(x0, jnp.float32), jnp.asarray(goal, jnp.float32), jnp.zeros((cfg.horizon, 0, 3)),
                jnp.zeros((0, 3)), cfg)
    np.testing.assert_allclose(np.asarray(sol.inputs), a_ref, rtol=2e-3, atol=2e-3 * np.abs(a_ref).max())
    assert bool(sol.feasible)


# Against IPOPT -----------------------------------------------------------------------------
def _ipopt_check(name: str, n: int, seed: int):
    from mpchgg_jax.mpc.ipopt_reference import compare, summarise

    spec = get_task(name)
    cfg = MPCConfig.from_task(spec)
    sc = random_scenarios(jax.random.key(seed), spec, cfg, n)
    sol = batched_solver(cfg)(sc)
    stats = compare(sc, sol, cfg)
    s = summarise(stats)
    print(name, s)
    # Input bounds hold always (projection), velocities/workspace whenever the plan is called feasible.
    assert np.all(stats["jax_max_abs_input"] <= cfg.a_max * (1 + 1e-6))
    assert np.all(np.isfinite(stats["jax_cost"]))
    assert np.all(stats["jax_violation"][stats["jax_feasible"]] <= cfg.violation_tol)
    return s


@pytest.mark.parametrize("name", [n if n == "DynamicSquareObstacles" else pytest.param(n, marks=pytest.mark.heavy)
                                  for n in LAYOUTS])
def test_matches_ipopt_small(name):
    s = _ipopt_check(name, n=24, seed=7)
    assert s["gap_median"] <= 0.02
    assert s["jax_feasible_given_ipopt_feasible"] >= 0.8


@pytest.mark.slow
@pytest.mark.parametrize("name", LAYOUTS)
def test_matches_ipopt_full(name):
    s = _ipopt_check(name, n=250, seed=11)
    assert s["gap_median"] <= 0.02
    assert s["gap_p95"] <= 0.10
    assert s["violation_ok_given_ipopt_feasible"] >= 0.95


# Warm start, batching ----------------------------------------------------------------------
@pytest.mark.heavy
def test_warm_start_needs_fewer_iterations():
    spec = get_task("DynamicSquareObstacles")
    full = MPCConfig.from_task(spec)
    short = full.replace(outer_iterations=1, inner_iterations=1)
    sc = random_scenarios(jax.random.key(3), spec, full, 16)
    sol = batched_solver(full)(sc)
    # The next problem: obstacles one step later, start at the plan's first state.
    nxt_x0 = jnp.concatenate([sol.positions[:, 0], sol.velocities[:, 0]], axis=1)
    nxt_c = jnp.concatenate([sc.centers[:, 1:], 2 * sc.centers[:, -1:] - sc.centers[:, -2:-1]], axis=1)
    solve_short = jax.jit(jax.vmap(lambda x, g, c, h, w: solve(x, g, c, h, short, warm_start=w)))
    ref = batched_solver(full)(sc.replace(x0=nxt_x0, centers=nxt_c)).cost
    cold = solve_short(nxt_x0, sc.subgoal, nxt_c, sc.half_sizes, jnp.zeros_like(sol.inputs)).cost
    warm = solve_short(nxt_x0, sc.subgoal, nxt_c, sc.half_sizes, jax.vmap(shift_inputs)(sol.inputs)).cost
    floor = jnp.maximum(jnp.abs(ref), 1e-2)
    assert float(jnp.median((warm - ref) / floor)) < float(jnp.median((cold - ref) / floor))
    assert float(jnp.median((warm - ref) / floor)) <= 0.02


def test_vmap_equals_single_solves():
    spec = get_task("DynamicSquareObstacles")
    cfg = MPCConfig.from_task(spec)
    sc = random_scenarios(jax.random.key(5), spec, cfg, 24)
    batch = batched_solver(cfg)(sc)
    f = single_solver(cfg)
    for k in range(3):
        one = f(sc.x0[k], sc.subgoal[k], sc.centers[k], sc.half_sizes[k], None)
        # f32 reductions differ between the batched and single programs and the step selection is
        # discrete, so the inputs may differ along flat directions; the solution quality may not.
        assert float(one.cost) == pytest.approx(float(batch.cost[k]), rel=1e-2, abs=1e-3)
        assert bool(one.feasible) == bool(batch.feasible[k])


# Gradients ---------------------------------------------------------------------------------
def _grad_case(dtype):
    """One obstacle close enough to be active (moving), one far away."""
    x0 = jnp.array([1.30, 0.95, 0.427, 0.1, -0.2, 0.0], dtype)
    goal = jnp.array([1.36, 0.88, 0.427], dtype)
    c = jnp.array([[1.40, 0.83, 0.435], [1.10, 0.60, 0.435]], dtype)
    vel = jnp.array([[-0.3, 0.0, 0.0], [0.0, 0.0, 0.0]], dtype)
    t = 0.01 * jnp.arange(1, 9, dtype=dtype)
    return x0, goal, c[None] + t[:, None, None] * vel[None], jnp.full((2, 3), 0.03, dtype)


@pytest.mark.parametrize("gradient,outer,inner", [pytest.param("unrolled", 2, 3, marks=pytest.mark.heavy),
                                                  ("implicit", 4, 4)])
def test_grad_matches_finite_differences_x64(gradient, outer, inner):
    # 'unrolled' differentiates the finite-iteration solver, so it matches the finite differences of
    # that same solver at any iteration count; 'implicit' is the sensitivity of the optimum, so it
    # matches once the solve has converged (x64, default iterations).
    with jax.enable_x64(True):
        spec = get_task("DynamicSquareObstacles")
        cfg = MPCConfig.from_task(spec, outer_iterations=outer, inner_iterations=inner, gradient=gradient)
        x0, goal, centers, half = _grad_case(jnp.float64)

        def f(goal, centers, w_pos):
            w = cfg.weights
            w = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), w).replace(pos=w_pos)
            sol = solve(x0, goal, centers, half, cfg, weights=w)
            return sol.cost + sol.inputs[0, 0] + sol.inputs[0, 1]

        w0 = jnp.asarray(cfg.w_pos, jnp.float64)
        g_goal, g_cen, g_w = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(goal, centers, w0)
        f = jax.jit(f)
        h = 1e-6
        tol = dict(rtol=1e-4, atol=1e-4) if gradient == "unrolled" else dict(rtol=1e-3, atol=1e-3)
        for i in (0, 1):
            e = jnp.zeros(3).at[i].set(h)
            fd = (f(goal + e, centers, w0) - f(goal - e, centers, w0)) / (2 * h)
            np.testing.assert_allclose(float(g_goal[i]), float(fd), **tol)
        e = jnp.zeros_like(centers).at[:, 0, 0].set(h)
        fd = (f(goal, centers + e, w0) - f(goal, centers - e, w0)) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(g_cen[:, 0, 0])), float(fd), **tol)
        fd = (f(goal, centers, w0 + h) - f(goal, centers, w0 - h)) / (2 * h)
        np.testing.assert_allclose(float(g_w), float(fd), **tol)
        assert float(jnp.abs(jnp.sum(g_cen[:, 0, 0]))) > 0  # the active obstacle does move the plan


@pytest.mark.parametrize("gradient", ["implicit", pytest.param("unrolled", marks=pytest.mark.heavy)])
def test_weight_gradients_finite_in_float32_and_match_float64(gradient):
    """The weight-tuning gradient (d cost and d first input / d log-weights) in f32 is finite and
    equals the x64 one. (The earlier solver's reverse pass through an unrolled conjugate-gradient
    solve gave NaN here: once CG converged, rz and pᵀAp underflowed and the guarded divisions had
    derivatives ~1e30, i.e. inf·0.)"""
    spec = get_task("DynamicSquareObstacles")
    cfg = MPCConfig.from_task(spec, gradient=gradient)

    def grad_at(dtype):
        x0, goal, centers, half = _grad_case(dtype)

        def f(logw):
            w = jnp.exp(logw)
            weights = CostWeights(pos=w[0], input=w[1], slack=w[2], terminal_vel=w[3])
            sol = solve(x0, goal, centers, half, cfg, weights=weights)
            return sol.cost + sol.inputs[0, 0] / cfg.a_max

        return np.asarray(jax.jit(jax.grad(f))(jnp.log(jnp.array([10.0, 0.01, 100.0, 0.1], dtype))))

    g32 = grad_at(jnp.float32)
    with jax.enable_x64(True):
        g64 = grad_at(jnp.float64)
    assert np.all(np.isfinite(g32))
    np.testing.assert_allclose(g32, g64, rtol=2e-3, atol=1e-5)
    assert np.abs(g64).max() > 0


# Bad input ---------------------------------------------------------------------------------
def test_bad_input_gives_finite_infeasible_plan():
    spec = get_task("DynamicSquareObstacles")
    cfg = MPCConfig.from_task(spec)
    f = single_solver(cfg)
    x0 = jnp.array([1.3, 0.6, 0.427, 0.0, 0.0, 0.0])
    goal = jnp.array([1.3, 0.5, 0.427])
    half = jnp.full((2, 3), 0.03)
    inside = jnp.broadcast_to(jnp.array([[1.3, 0.62, 0.435], [1.3, 0.9, 0.435]]), (8, 2, 3))
    nan_c = inside.at[3, 0, 0].set(jnp.nan)
    for x, g, c in ((x0, goal, inside), (x0, goal, nan_c), (x0.at[4].set(jnp.inf), goal, inside),
                    (x0, jnp.array([9.0, -9.0, 0.427]), inside)):
        sol = f(x, g, c, half, None)
        assert not bool(sol.feasible)
        for leaf in jax.tree.leaves(sol):
            assert np.all(np.isfinite(np.asarray(leaf)))
        assert float(jnp.max(jnp.abs(sol.inputs))) <= cfg.a_max


def test_task_mpc_settings_follow_the_task_by_name():
    """The MPC's per-task settings (the controller's, not the env's): the documented values, the
    same for a '-pushed' variant and for the point env with the task's obstacles; defaults for a
    task without its own; bad values refused."""
    from mpchgg_jax.envs.point import make_point_env
    from mpchgg_jax.mpc.config import LIFTED_BAR_MARGIN_Z, TaskMPC, task_mpc

    lifted = MPCConfig.from_task(get_task("DynamicLiftedObstacles"))
    assert (lifted.w_pos, lifted.w_slack) == (390.0, 1000.0)
    assert lifted.margins == ((0.0, 0.0, 0.0), (0.075, 0.07, 0.02), (0.055, 0.05, LIFTED_BAR_MARGIN_Z))
    mixed = MPCConfig.from_task(get_task("DynamicMixedObstacles"))
    assert MPCConfig.from_task(get_task("DynamicMixedObstacles-pushed")) == mixed
    assert MPCConfig.from_task(make_point_env("DynamicMixedObstacles").spec).margins == mixed.margins
    assert task_mpc(get_task("Push")) == TaskMPC()
    with pytest.raises(ValueError, match="w_slack"):
        TaskMPC(w_slack=0.0)
    with pytest.raises(ValueError, match="margins"):
        TaskMPC(margins=(("o", (0.0, -1.0, 0.0)),))
