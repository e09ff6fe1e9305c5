"""MPC latency: one solve at batch 1 beside CasADi + IPOPT on the same problems, the whole
Algorithm-2 actor step at batch 1, and solve throughput (forward, forward + backward) against batch
size. ``mpchgg bench`` is its command line; ``benchmarks/mpc_latency.py`` the same for scripts.

Compile time is reported apart; every call is host-synchronised (``block_until_ready``). IPOPT is
timed on the same batch-1 problems in the same run, interleaved with the JAX calls (one problem
each in turn) so both see the same machine load, and every row carries its ratio to IPOPT. Without
CasADi (``pip install casadi``) or with ``ipopt=False`` the rows carry the paper's 3 ms per step as
their only reference.
"""

from __future__ import annotations

import dataclasses
import importlib.util
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.envs import observation as layout
from mpchgg_jax.envs.obstacles import sample_obstacle_params
from mpchgg_jax.envs.tasks import TaskName, TaskSpec, get_task
from mpchgg_jax.mpc import linsolve, prediction
from mpchgg_jax.mpc.actor import init_state, step
from mpchgg_jax.mpc.config import MPCConfig
from mpchgg_jax.mpc.scenarios import random_scenarios
from mpchgg_jax.mpc.solver import solve


@dataclasses.dataclass(frozen=True, kw_only=True)
class LatencyConfig:
    """What to time."""

    task: TaskName = "DynamicSquareObstacles"
    """The task whose obstacle layout and MPC settings the problems take."""
    batches: tuple[int, ...] = (1, 16, 256, 4096)
    """Batch sizes of the throughput rows."""
    horizon: int = 8
    """MPC horizon N."""
    outer_iterations: int | None = None
    """Augmented-Lagrangian outer iterations (default: the config's)."""
    inner_iterations: int | None = None
    """Gauss–Newton steps per outer iteration (default: the config's)."""
    line_search_steps: int | None = None
    """Line-search steps (default: the config's)."""
    linear_solver: str = "auto"
    """MPCConfig.linear_solver: 'auto' (the library route), 'unrolled' or 'pallas' (own Cholesky)."""
    repeats: int = 20
    """Batch-1 calls timed per problem."""
    problems: int = 50
    """Batch-1 problems timed (each by IPOPT and by the JAX solve)."""
    ipopt: bool = True
    """Time CasADi + IPOPT on the same problems as the reference (skipped where CasADi is missing)."""
    cpu_core: int | None = None
    """The core the process was pinned to (recorded only; pin with runtime.pin_to_cpu_core)."""

    def __post_init__(self):
        if not self.batches or min(self.batches) < 1:
            raise ValueError(f"batches must be >= 1, got {self.batches}")
        if self.repeats < 1 or self.problems < 1 or self.horizon < 1:
            raise ValueError(f"repeats, problems and horizon must be >= 1, got {self.repeats}, {self.problems}, "
                             f"{self.horizon}")
        if self.linear_solver not in linsolve.METHODS:
            raise ValueError(f"linear_solver must be one of {linsolve.METHODS}, got {self.linear_solver!r}")


PAPER_STEP_MS = 3.0  # the paper's "< 3 ms per timestep"
TARGET_STEP_MS = 0.3  # target: actor step at batch 1 on the CPU


def _stats(timed) -> dict:
    """Wall-clock statistics and the median process CPU time (all threads; on an oversubscribed
    machine the wall time includes waiting for a core, the CPU time does not)."""
    wall, cpu = timed
    s = np.asarray(wall) * 1e3
    return {"ms_median": float(np.median(s)), "ms_p10": float(np.percentile(s, 10)),
            "ms_p99": float(np.percentile(s, 99)), "ms_min": float(s.min()), "calls": int(s.size),
            "cpu_ms_median": float(np.median(cpu) * 1e3)}


def _timed(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return wall, cpu


def _compile_s(fn, args):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def _env(args: LatencyConfig, mpc: MPCConfig) -> dict:
    try:
        import mujoco
        mj = mujoco.__version__
    except ImportError:  # pragma: no cover
        mj = None
    return {"jax": jax.__version__, "mujoco": mj, "device": str(jax.devices()[0]), "backend": jax.default_backend(),
            "cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(), "task": args.task,
            "horizon": mpc.horizon, "outer": mpc.outer_iterations, "inner": mpc.inner_iterations,
            "line_search_steps": mpc.line_search_steps, "gradient": mpc.gradient, "unroll": mpc.unroll,
            "linear_solver": mpc.linear_solver,
            "cpu_core": args.cpu_core}


def measure(args: LatencyConfig) -> dict:
    """Time the MPC as ``args`` sets; returns ``{"env": machine and settings, "rows": [...]}``, each
    row with its median / p10 / p99 ms, compile seconds and its ratio to the references."""
    from mpchgg_jax.eval.policies import default_actor_config

    spec = get_task(args.task)
    kw = {"horizon": args.horizon, "linear_solver": args.linear_solver}
    for name, val in (("outer_iterations", args.outer_iterations), ("inner_iterations", args.inner_iterations),
                      ("line_search_steps", args.line_search_steps)):
        if val:
            kw[name] = val
    mpc = MPCConfig.from_task(spec, **kw)
    # The actor step is the evaluation's default actor (mpchgg_jax.eval.policies.default_actor_config: its
    # stage length and warm-started iteration count), with --outer/--inner/--horizon if given.
    actor = default_actor_config(spec, **kw)
    env = _env(args, mpc)
    env["load_avg_start"] = os.getloadavg()
    solve_row, ipopt_ms = _solve_row(args, spec, mpc)
    rows = [solve_row, *_actor_rows(args, spec, actor, ipopt_ms), *_throughput_rows(args, spec, mpc, ipopt_ms)]
    env["load_avg_end"] = os.getloadavg()
    for r in rows:
        r.update(env)
    return {"env": env, "rows": rows}


def _solve_row(args: LatencyConfig, spec: TaskSpec, mpc: MPCConfig) -> tuple[dict, float | None]:
    """One solve at batch 1 over ``args.problems`` problems, interleaved with IPOPT on the same ones
    (where asked for and CasADi is there); returns the row and IPOPT's median ms (None without it)."""
    n = max(args.problems, 1)
    sc = random_scenarios(jax.random.key(1), spec, mpc, n)
    one = jax.jit(lambda x0, g, c, h: solve(x0, g, c, h, mpc))
    probs = [(sc.x0[k], sc.subgoal[k], sc.centers[k], sc.half_sizes[k]) for k in range(n)]
    comp = _compile_s(one, probs[0])
    ref = None
    if args.ipopt and importlib.util.find_spec("casadi") is not None:
        from mpchgg_jax.mpc.ipopt_reference import IpoptReference
        ref = IpoptReference(mpc)
        scn = jax.tree.map(np.asarray, sc)
    jax_t, jax_c, ip_t = [], [], []
    for k in range(n):
        if ref is not None:
            ip_t.append(ref.solve(scn.x0[k], scn.subgoal[k], scn.centers[k], scn.half_sizes[k]).seconds)
        w, c = _timed(one, probs[k], args.repeats)
        jax_t += w
        jax_c += c
    ipopt_ms = float(np.median(ip_t) * 1e3) if ip_t else None
    row = {"what": "solve", "batch": 1, "compile_s": comp, **_stats((jax_t, jax_c))}
    if ipopt_ms:
        row.update(ipopt_ms_median=ipopt_ms, ipopt_ms_p10=float(np.percentile(ip_t, 10) * 1e3),
                   speedup_vs_ipopt=ipopt_ms / row["ms_median"])
    return row, ipopt_ms


def _actor_rows(args: LatencyConfig, spec: TaskSpec, actor, ipopt_ms: float | None) -> list[dict]:
    """The whole actor step at batch 1: prediction (true motion) + solve + fallback + conversion, as
    the default actor runs it; beside it the same without its plan check and without its stall
    escape, and a step from inside an obstacle with and without its restarts (each gap is that
    part's cost)."""
    from mpchgg_jax.eval.policies import actor_summary

    params = sample_obstacle_params(jax.random.key(0), spec)
    obs = (jnp.zeros(spec.observation_size).at[layout.GRIP_POS].set(jnp.asarray(spec.gripper_start))
           .at[layout.GRIP_VEL].set(jnp.array([0.0, -0.4, 0.0])))
    goal = jnp.asarray(spec.goal_center)
    rl = jnp.array([0.0, -1.0, 0.0, 0.0])
    t0 = jnp.float32(0.5)

    # The default actor checks a stored plan before replaying it (fallback_check); the same step
    # without the check (Algorithm 2's replay) is timed beside it, so the check's cost is the gap.
    variants = [("actor_step", actor, obs)]
    if actor.fallback_check:
        variants.append(("actor_step_unchecked", dataclasses.replace(actor, fallback_check=False), obs))
    if actor.stall_escape != "off":
        # The stall escape's detector runs on every step: its cost is the gap to the same step without it.
        variants.append(("actor_step_no_stall_escape", dataclasses.replace(actor, stall_escape="off"), obs))
    if actor.restarts:
        # The restarts run only when the warm-started solve is infeasible: time that case too (the
        # grip inside obstacle 0), with and without them, so their cost on such a step is the gap.
        inside = obs.at[layout.GRIP_POS].set(prediction.true_motion(params, t0, actor.mpc)[0, 0])
        variants += [("actor_step_infeasible", actor, inside),
                     ("actor_step_infeasible_no_restarts", dataclasses.replace(actor, restarts=()), inside)]
    rows = []
    for what, cfg, o in variants:
        @jax.jit
        def actor_step(state, obs, t, cfg=cfg):
            centers = prediction.true_motion(params, t, cfg.mpc)
            return step(state, obs, goal, rl, centers, params.half_size, cfg)

        st = init_state(cfg)
        comp = _compile_s(actor_step, (st, o, t0))
        # A state holding a plan, as after a feasible step: the fallback path has something to check.
        st = actor_step(st, obs, t0)[1]
        row = {"what": what, "batch": 1, "compile_s": comp,
               **_stats(_timed(actor_step, (st, o, t0), args.repeats * 10)),
               "paper_ms": PAPER_STEP_MS, "target_ms": TARGET_STEP_MS, "actor": actor_summary(cfg)}
        row["ratio_vs_paper"] = PAPER_STEP_MS / row["ms_median"]
        if ipopt_ms:
            row.update(ipopt_ms_median=ipopt_ms, speedup_vs_ipopt=ipopt_ms / row["ms_median"])
        rows.append(row)
    return rows


def _throughput_rows(args: LatencyConfig, spec: TaskSpec, mpc: MPCConfig, ipopt_ms: float | None) -> list[dict]:
    """Throughput against batch size: forward and forward + backward of Σ(cost + a_0,x / a_max) with
    respect to the sub-goals, the obstacle centres and the cost weights."""
    def objective(s, w):
        sol = jax.vmap(lambda x0, g, c, h, w: solve(x0, g, c, h, mpc, weights=w))(
            s.x0, s.subgoal, s.centers, s.half_sizes, w)
        return jnp.sum(sol.cost + sol.inputs[:, 0, 0] / mpc.a_max)

    fwd = jax.jit(objective)
    fwd_bwd = jax.jit(jax.grad(lambda g, c, w, s: objective(s.replace(subgoal=g, centers=c), w), argnums=(0, 1, 2)))
    rows = []
    for b in args.batches:
        sb = random_scenarios(jax.random.key(b), spec, mpc, b)
        wb = jax.tree.map(lambda x: jnp.full((b,), x), mpc.weights)
        reps = max(3, min(20, int(2e4 // b)))
        runs = (("forward", fwd, (sb, wb)), ("forward+backward", fwd_bwd, (sb.subgoal, sb.centers, wb, sb)))
        for name, fn, a in runs:
            comp = _compile_s(fn, a)
            r = {"what": name, "batch": b, "compile_s": comp, **_stats(_timed(fn, a, reps))}
            r["solves_per_s"] = b / (r["ms_median"] * 1e-3)
            if ipopt_ms:
                r.update(ipopt_solves_per_s=1e3 / ipopt_ms, speedup_vs_ipopt=r["solves_per_s"] * ipopt_ms * 1e-3)
            rows.append(r)
    fb = {(r["what"], r["batch"]): r["ms_median"] for r in rows}
    for r in rows:
        if r["what"] == "forward+backward":
            r["backward_over_forward"] = r["ms_median"] / fb[("forward", r["batch"])]
    return rows


def format_table(result: dict) -> str:
    """The rows of :func:`measure` as the printed table, each with its reference."""
    env, rows = result["env"], result["rows"]
    pinned = f"pinned to core {env['cpu_core']}" if env["cpu_core"] is not None else "not pinned"
    lines = [f"device {env['device']} ({env['backend']}), jax {env['jax']}, {env['task']}, H={env['horizon']}, "
             f"{env['outer']}x{env['inner']} iterations, gradient={env['gradient']}, "
             f"load {env['load_avg_start'][0]:.1f} -> {env['load_avg_end'][0]:.1f}, {pinned}",
             f"{'what':33s} {'batch':>6s} {'ms med':>8s} {'ms p10':>8s} {'ms p99':>8s} {'cpu ms':>8s} "
             f"{'solves/s':>10s} {'compile s':>9s}  reference"]
    for r in rows:
        ref_s = ""
        if r["what"] == "solve" and "speedup_vs_ipopt" in r:
            ref_s = f"IPOPT {r['ipopt_ms_median']:.3f} ms/solve: {r['speedup_vs_ipopt']:.1f}x faster"
        elif r["what"].startswith("actor_step"):
            ref_s = (f"paper < {PAPER_STEP_MS} ms: {r['ratio_vs_paper']:.1f}x under; target {TARGET_STEP_MS} ms "
                     f"(actor {r['actor']['iterations']} iterations, Ts {r['actor']['stage_dt']} s)")
            if "speedup_vs_ipopt" in r:
                ref_s += f"; IPOPT solve alone {r['speedup_vs_ipopt']:.1f}x slower"
        elif "speedup_vs_ipopt" in r:
            ref_s = f"{r['speedup_vs_ipopt']:.1f}x IPOPT's solves/s"
        if "backward_over_forward" in r:
            ref_s += f"  (backward/forward {r['backward_over_forward']:.2f}x)"
        sps = f"{r['solves_per_s']:10.0f}" if "solves_per_s" in r else f"{'':10s}"
        lines.append(f"{r['what']:33s} {r['batch']:6d} {r['ms_median']:8.3f} {r['ms_p10']:8.3f} {r['ms_p99']:8.3f} "
                     f"{r['cpu_ms_median']:8.3f} {sps} {r['compile_s']:9.1f}  {ref_s}")
    return "\n".join(lines)
