"""Do the MPC's own Cholesky routes give the library route's plans on this machine?

``auto`` picks the linear-solver library's Cholesky. ``unrolled`` and ``pallas`` are faster on a GPU
at large batches (`mpc_parts.py`). Before ``auto`` may pick one of them there, its whole solves
have to agree with the library route's on the same random problems. They cannot match bit for bit:
rounding can tip the line search's discrete choice. So this compares what a user sees:
- the largest relative difference of the Newton-system solutions on random SPD stacks;
- the first planned input, |Δa₀| / a_max, as the median and the 99th percentile over problems;
- the cost ratio against the library route (median and p99 of |ratio − 1|);
- how often the feasibility flags agree.
Prints one row per route and task, and writes JSON.

    python benchmarks/mpc_routes.py [--routes unrolled,pallas] [--tasks DynamicSquareObstacles,...]
                                    [--batch 4096] [--json PATH]
"""

from __future__ import annotations

import argparse
import json

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax import PAPER_TASKS, get_task
from mpchgg_jax.mpc import MPCConfig, solve
from mpchgg_jax.mpc.linsolve import METHODS, spd_solve
from mpchgg_jax.mpc.scenarios import random_scenarios


def _spd_rel_diff(route: str, n: int, batch: int) -> float:
    r = np.random.default_rng(0)
    m = r.normal(size=(batch, 2, n, n))
    a = jnp.asarray(m @ m.transpose(0, 1, 3, 2) + n * np.eye(n), jnp.float32)
    b = jnp.asarray(r.normal(size=(batch, 2, n)), jnp.float32)
    x0, x1 = spd_solve(a, b, "library"), spd_solve(a, b, route)
    return float(jnp.max(jnp.abs(x0 - x1)) / jnp.max(jnp.abs(x0)))


def _solves(task: str, route: str, batch: int, seed: int):
    spec = get_task(task)
    config = MPCConfig.from_task(spec).replace(linear_solver=route)
    sc = random_scenarios(jax.random.key(seed), spec, config, batch)
    sol = jax.jit(jax.vmap(lambda x0, g, c, h: solve(x0, g, c, h, config)))(sc.x0, sc.subgoal, sc.centers,
                                                                             sc.half_sizes)
    return config, jax.device_get(sol)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--routes", default="unrolled", help="comma-separated MPCConfig.linear_solver values "
                    "to compare with 'library', e.g. unrolled,pallas")
    ap.add_argument("--tasks", default=",".join(PAPER_TASKS), help="comma-separated task names")
    ap.add_argument("--batch", type=int, default=4096, help="random problems per task")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    routes = [r for r in args.routes.split(",") if r]
    bad = [r for r in routes if r not in METHODS or r in ("auto", "library")]
    if bad or not routes:
        ap.error(f"--routes wants some of {[m for m in METHODS if m not in ('auto', 'library')]}, got {args.routes!r}")
    if args.batch < 1:
        ap.error(f"--batch must be >= 1, got {args.batch}")
    try:  # a bad name fails here, before any compile
        tasks = [get_task(t).name for t in args.tasks.split(",") if t]
    except ValueError as e:
        ap.error(str(e))

    print(f"device {jax.devices()[0]}, jax {jax.__version__}, {args.batch} random problems per task, seed {args.seed}")
    print(f"{'route':>9} {'task':>24} {'spd rel diff':>12} {'|da0|/amax p50':>14} {'p99':>9} "
          f"{'|cost ratio-1| p50':>18} {'p99':>9} {'feasible agree':>14}")
    rows, refs = [], {}
    for route in routes:
        spd = max(_spd_rel_diff(route, n, min(args.batch, 1024)) for n in (16, 24))
        for task in tasks:
            if task not in refs:  # the library route's solves, once per task for every route
                refs[task] = _solves(task, "library", args.batch, args.seed)
            config, ref = refs[task]
            _, sol = _solves(task, route, args.batch, args.seed)
            da0 = np.max(np.abs(sol.inputs[:, 0] - ref.inputs[:, 0]), -1) / config.a_max
            ratio = np.abs(sol.cost / np.maximum(ref.cost, 1e-6) - 1.0)
            row = {"route": route, "task": task, "batch": args.batch, "spd_rel_diff": spd,
                   "da0_p50": float(np.median(da0)), "da0_p99": float(np.percentile(da0, 99)),
                   "cost_ratio_p50": float(np.median(ratio)), "cost_ratio_p99": float(np.percentile(ratio, 99)),
                   "feasible_agree": float(np.mean(sol.feasible == ref.feasible)),
                   "nonfinite": int(np.sum(~np.isfinite(sol.inputs).all(axis=(-1, -2))))}
            rows.append(row)
            print(f"{route:>9} {task:>24} {spd:>12.2e} {row['da0_p50']:>14.2e} {row['da0_p99']:>9.2e} "
                  f"{row['cost_ratio_p50']:>18.2e} {row['cost_ratio_p99']:>9.2e} {row['feasible_agree']:>14.4f}")
            if args.json:
                with open(args.json, "w") as f:
                    json.dump({"device": str(jax.devices()[0]), "backend": jax.default_backend(),
                               "jax": jax.__version__, "rows": rows}, f, indent=1)
    return rows


if __name__ == "__main__":
    main()
