"""MPC solver benchmark: latency at batch 1, throughput at large batch, quality vs IPOPT.

For each obstacle layout: random problems (mpchgg_jax.mpc.scenarios), the JAX solve at batch 1
(median and p99 of host-synchronised calls, compile time apart) and at ``--batch`` (solves/s),
CasADi + IPOPT on the same problems in the same run (median per solve) and the ratio, plus the cost
gap to IPOPT for each iteration count of ``--sweep`` (outer×inner) so a user can pick the trade-off,
cold (zero initial guess, like IPOPT) and warm: the actor's next problem (start at the plan's first
state, obstacles one step on) warm-started from the shifted plan, against IPOPT on that problem.
IPOPT's time here is its median over the quality problems; ``benchmarks/mpc_latency.py`` times
both interleaved on the same problems, which is the fairer ratio on a loaded machine.

    python benchmarks/mpc_solver.py [--n 200] [--batch 1024] [--sweep 2x2,3x3,4x4,6x6] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpchgg_jax import get_task
from mpchgg_jax.mpc import MPCConfig, shift_inputs, solve
from mpchgg_jax.mpc.ipopt_reference import compare, reference_solutions, summarise
from mpchgg_jax.mpc.scenarios import random_scenarios

LAYOUTS = ("DynamicSquareObstacles", "DynamicMixedObstacles", "DynamicRectObstacles", "DynamicLiftedObstacles")


def _timed_calls(fn, args_list, repeats):
    times = []
    for r in range(repeats):
        a = args_list[r % len(args_list)]
        t = time.perf_counter()
        jax.block_until_ready(fn(*a))
        times.append(time.perf_counter() - t)
    return np.asarray(times)


def next_problems(sc, sol):
    """The actor's next problem after each solve: start at the plan's first state, obstacles one
    step later (the last one extrapolated), same sub-goal; warm start = the plan shifted one step."""
    x0 = jnp.concatenate([sol.positions[:, 0], sol.velocities[:, 0]], axis=1)
    c = jnp.concatenate([sc.centers[:, 1:], 2 * sc.centers[:, -1:] - sc.centers[:, -2:-1]], axis=1)
    return sc.replace(x0=x0, centers=c), jax.vmap(shift_inputs)(sol.inputs)


def bench_layout(name: str, n: int, batch: int, sweep: list[tuple[int, ...]], repeats: int, seed: int,
                 warm: bool = True) -> list[dict]:
    spec = get_task(name)
    base = MPCConfig.from_task(spec)
    sc = random_scenarios(jax.random.key(seed), spec, base, n)
    ref = reference_solutions(sc, base)
    ipopt_ms = float(np.median(ref["seconds"]) * 1e3)
    big = random_scenarios(jax.random.key(seed + 1), spec, base, batch)
    if warm:  # the warm-started problems: one actor step after the default solve of each
        first = jax.jit(jax.vmap(lambda s: solve(s.x0, s.subgoal, s.centers, s.half_sizes, base)))(sc)
        sc_next, warm_u = next_problems(sc, first)
        ref_next = reference_solutions(sc_next, base)
    rows = []
    for outer, inner, *ls in sweep:
        cfg = base.replace(outer_iterations=outer, inner_iterations=inner,
                           line_search_steps=ls[0] if ls else base.line_search_steps)
        one = jax.jit(lambda x0, g, c, h: solve(x0, g, c, h, cfg))
        many = jax.jit(jax.vmap(lambda s: solve(s.x0, s.subgoal, s.centers, s.half_sizes, cfg)))
        t = time.perf_counter()
        jax.block_until_ready(one(sc.x0[0], sc.subgoal[0], sc.centers[0], sc.half_sizes[0]))
        compile_1 = time.perf_counter() - t
        args = [(sc.x0[k], sc.subgoal[k], sc.centers[k], sc.half_sizes[k]) for k in range(min(n, 64))]
        lat = _timed_calls(one, args, repeats)
        sol = jax.block_until_ready(many(sc))  # the quality batch
        t = time.perf_counter()
        jax.block_until_ready(many(big))  # a new shape: compiles again
        compile_b = time.perf_counter() - t
        bt = _timed_calls(many, [(big,)], 5)
        s = summarise(compare(sc, sol, cfg, reference=ref))
        if warm:
            warm_solve = jax.jit(jax.vmap(lambda s, w: solve(s.x0, s.subgoal, s.centers, s.half_sizes, cfg,
                                                             warm_start=w)))
            sw = summarise(compare(sc_next, warm_solve(sc_next, warm_u), cfg, reference=ref_next))
            s.update({f"warm_{k}": v for k, v in sw.items()})
        rows.append({
            "layout": name, "outer": outer, "inner": inner, "iterations": outer * inner,
            "line_search_steps": cfg.line_search_steps,
            "latency_ms_median": float(np.median(lat) * 1e3), "latency_ms_p99": float(np.percentile(lat, 99) * 1e3),
            "compile_s_batch1": compile_1, "compile_s_batch": compile_b, "batch": batch,
            "throughput_solves_per_s": float(batch / np.median(bt)),
            "ipopt_ms_median": ipopt_ms, "speedup_vs_ipopt_batch1": ipopt_ms / float(np.median(lat) * 1e3),
            **{f"quality_{k}": v for k, v in s.items()},
        })
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=200, help="problems per layout for quality and IPOPT")
    ap.add_argument("--batch", type=int, default=1024, help="batch size of the throughput measurement")
    ap.add_argument("--sweep", default="2x2,3x3,4x4,6x6", help="outer x inner iteration counts, "
                    "optionally x line-search steps (4x4x5: 5 step lengths instead of the default 8)")
    ap.add_argument("--repeats", type=int, default=200, help="batch-1 calls timed")
    ap.add_argument("--layouts", default=",".join(LAYOUTS))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-warm", action="store_true", help="skip the warm-started quality rows")
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args()
    sweep = [tuple(int(x) for x in s.split("x")) for s in args.sweep.split(",")]
    env = {"jax": jax.__version__, "mujoco": mujoco.__version__, "device": str(jax.devices()[0]),
           "backend": jax.default_backend(), "cpu": platform.processor() or platform.machine(),
           "load_avg_start": os.getloadavg()}
    rows = []
    hdr = (f"{'layout':24s} {'it':>7s} {'lat ms':>7s} {'p99':>7s} {'ipopt ms':>8s} {'ratio':>6s} "
           f"{'solves/s':>10s} {'gap med':>8s} {'gap p95':>8s} {'feas|ip':>7s} {'viol ok':>7s} {'diffside':>8s} "
           f"{'warm med':>8s} {'warm p95':>8s} {'wfeas|ip':>8s} {'comp s':>6s}")
    print(hdr)
    for name in args.layouts.split(","):
        for r in bench_layout(name, args.n, args.batch, sweep, args.repeats, args.seed, warm=not args.no_warm):
            r.update(env)
            rows.append(r)
            it = f"{r['outer']}x{r['inner']}x{r['line_search_steps']}"
            print(f"{r['layout']:24s} {it:>7s} {r['latency_ms_median']:7.3f} "
                  f"{r['latency_ms_p99']:7.3f} {r['ipopt_ms_median']:8.2f} {r['speedup_vs_ipopt_batch1']:6.1f} "
                  f"{r['throughput_solves_per_s']:10.0f} {100 * r['quality_gap_median']:7.2f}% "
                  f"{100 * r['quality_gap_p95']:7.2f}% {r['quality_jax_feasible_given_ipopt_feasible']:7.3f} "
                  f"{r['quality_violation_ok_given_ipopt_feasible']:7.3f} "
                  f"{r['quality_different_side_rate']:8.3f} {100 * r.get('quality_warm_gap_median', np.nan):7.2f}% "
                  f"{100 * r.get('quality_warm_gap_p95', np.nan):7.2f}% "
                  f"{r.get('quality_warm_jax_feasible_given_ipopt_feasible', np.nan):8.3f} "
                  f"{r['compile_s_batch1']:6.1f}", flush=True)
    env["load_avg_end"] = os.getloadavg()
    print(f"load average {env['load_avg_start'][0]:.1f} -> {env['load_avg_end'][0]:.1f} on {os.cpu_count()} cores")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": env, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
