"""Where a batched MPC solve spends its time (the GPU's 4096-batch solve against a 2 ms target).

Times, at each batch size, the whole solve and the pieces one projected Gauss–Newton step is made
of, each jitted and vmapped alone on the same random problems: the closed-form gradient and
Hessians (``_gn_parts``), the two Cholesky solves (``_cho_solve`` on the (2, n, n) systems), and
the batched merit of the line-search candidates (rollout + merit), for each linear solver asked for
(``--linear-solvers library,unrolled,pallas``: the solver library's Cholesky against our own, written
out or as the Pallas kernel). ``steps × (parts)`` next to the
whole solve says which piece to work on. Host-synchronised medians; compile time apart.

    python benchmarks/mpc_parts.py [--task DynamicSquareObstacles] [--batches 1,256,4096] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax import get_task
from mpchgg_jax.mpc import MPCConfig, solve
from mpchgg_jax.mpc import solver as S
from mpchgg_jax.mpc.scenarios import random_scenarios


def _median_ms(fn, args, repeats: int) -> tuple[float, float]:
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    compile_s = time.perf_counter() - t
    ts = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        ts.append(time.perf_counter() - t)
    return float(np.median(ts) * 1e3), compile_s


def _data(sc, config: MPCConfig):
    """The solver's internal problem data of each scenario, as :func:`solve` builds it."""
    return jax.vmap(lambda x0, g, c, h: S._prepare(x0, g, c, h, config).data)(sc.x0, sc.subgoal, sc.centers,
                                                                             sc.half_sizes)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="DynamicSquareObstacles")
    ap.add_argument("--batches", default="1,256,4096")
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--linear-solvers", default="auto",
                    help="comma-separated MPCConfig.linear_solver values to time, e.g. library,pallas")
    ap.add_argument("--iterations", default="",
                    help="also time the whole solve at these OUTERxINNER counts, comma-separated, e.g. 3x4 "
                         "(the smallest count that has cost gap p95 ≤ 10 %% and exact violation ≤ 1e-3 on ≥ 99 %% against IPOPT); OUTERxINNERxL also sets "
                         "the line search's L step lengths (3x4x5)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    spec = get_task(args.task)
    solvers = args.linear_solvers.split(",")
    base = MPCConfig.from_task(spec, horizon=8)
    k = S._Consts(base, jnp.float32)
    steps = base.outer_iterations * base.inner_iterations
    extra = [tuple(int(n) for n in c.split("x")) for c in args.iterations.split(",") if c]
    if any(len(c) not in (2, 3) or min(c) < 1 for c in extra):
        ap.error(f"--iterations wants OUTERxINNER[xL] counts >= 1, e.g. 3x4 or 3x4x5; got {args.iterations!r}")
    rows = []
    print(f"device {jax.devices()[0]}, jax {jax.__version__}, {args.task}, H={base.horizon}, "
          f"{base.outer_iterations}x{base.inner_iterations} = {steps} Newton steps")
    print(f"{'linear solver':>13} {'batch':>6} {'solve ms':>9} {'gn_parts':>9} {'cholesky':>9} {'merit':>9} {'newton step':>11} "
          f"{'steps x step':>12} {'compile s':>9}  (ms, medians; the whole solve's compile)")
    for solver_name, b in [(m, int(x)) for m in solvers for x in args.batches.split(",")]:
        config = base.replace(linear_solver=solver_name)
        sc = random_scenarios(jax.random.key(0), spec, config, b)
        data = _data(sc, config)
        d = 2 if config.planar else 3
        u = jnp.zeros((b, config.horizon, d), jnp.float32)
        lam = jnp.zeros((b, 4, config.horizon, d), jnp.float32)
        rho = jnp.full((b,), config.penalty_init, jnp.float32)
        whole = jax.jit(jax.vmap(lambda x0, g, c, h: solve(x0, g, c, h, config).inputs))
        t_solve, c_solve = _median_ms(whole, (sc.x0, sc.subgoal, sc.centers, sc.half_sizes), args.repeats)

        def pv(u, dd):
            return S._rollout(u, dd, k)

        parts = jax.jit(jax.vmap(lambda u, lam, rho, dd: S._gn_parts(u, *pv(u, dd), lam, rho, dd, config, k)))
        t_parts, _ = _median_ms(parts, (u, lam, rho, data), args.repeats)
        grad, hess, hd = parts(u, lam, rho, data)
        chol = jax.jit(jax.vmap(lambda a, g, dg: S._cho_solve(a, jnp.broadcast_to(g.ravel(), dg.shape), dg,
                                                                 config.linear_solver)))
        t_chol, _ = _median_ms(chol, (hess, grad, hd), args.repeats)
        n_cand = 1 + 3 * config.line_search_steps
        cands = jnp.zeros((b, n_cand, config.horizon, d), jnp.float32)
        merit = jax.jit(jax.vmap(lambda c, lam, rho, dd: S._merit(c, *S._rollout(c, dd, k), lam, rho, dd, config, k)))
        t_merit, _ = _median_ms(merit, (cands, lam, rho, data), args.repeats)
        newton = jax.jit(jax.vmap(lambda u, lam, rho, dd: S._newton_step(u, *pv(u, dd), lam, rho, dd, config, k)[0]))
        t_newton, _ = _median_ms(newton, (u, lam, rho, data), args.repeats)
        row = {"linear_solver": solver_name, "batch": b, "solve_ms": t_solve, "solve_compile_s": c_solve, "gn_parts_ms": t_parts,
               "cholesky_ms": t_chol, "merit_ms": t_merit, "newton_step_ms": t_newton,
               "steps": steps, "steps_x_newton_ms": steps * t_newton}
        for counts in extra:
            o, i = counts[:2]
            cfg = config.replace(outer_iterations=o, inner_iterations=i)
            if len(counts) == 3:
                cfg = cfg.replace(line_search_steps=counts[2])
            tag = "x".join(map(str, counts))
            fn = jax.jit(jax.vmap(lambda x0, g, c, h, cfg=cfg: solve(x0, g, c, h, cfg).inputs))
            row[f"solve_ms_{tag}"], row[f"solve_compile_s_{tag}"] = _median_ms(
                fn, (sc.x0, sc.subgoal, sc.centers, sc.half_sizes), args.repeats)
        rows.append(row)
        print(f"{solver_name:>13} {b:>6} {t_solve:>9.3f} {t_parts:>9.3f} {t_chol:>9.3f} {t_merit:>9.3f} {t_newton:>11.3f} "
              f"{steps * t_newton:>12.3f} {c_solve:>9.1f}"
              + "".join(f"  solve {t}: {row[f'solve_ms_{t}']:.3f} ms" for t in ("x".join(map(str, c)) for c in extra)))
        _write(args.json, rows, args.task)  # after every row: a run stopped at its time limit keeps them
    print("Each piece alone pays its own launch and transfer; the solve fuses them inside one loop, so "
          "the columns are shares to compare, not a sum.")


def _write(path, rows, task):
    if path:
        with open(path, "w") as f:
            json.dump({"device": str(jax.devices()[0]), "backend": jax.default_backend(), "jax": jax.__version__,
                       "task": task, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
