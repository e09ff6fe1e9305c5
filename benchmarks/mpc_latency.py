"""MPC latency: one solve at batch 1 next to CasADi + IPOPT, the whole Algorithm 2 actor
step at batch 1, solve throughput against batch size, and forward vs forward + backward.

Compile time is reported apart; every call is host-synchronised (``block_until_ready``). IPOPT is
timed on the same batch-1 problems in the same run, interleaved with the JAX calls (one problem
each in turn) so both see the same machine load; every row carries its IPOPT figure and the ratio.
On a machine without CasADi (the GPU box) pass ``--no-ipopt``: the rows then carry no reference.

    python benchmarks/mpc_latency.py [--task DynamicSquareObstacles] [--batches 1,16,256,4096]
                                     [--outer 4 --inner 4] [--horizon 8] [--no-ipopt] [--json PATH]
"""

from __future__ import annotations

import argparse
import json

from mpchgg_jax.mpc import linsolve
from mpchgg_jax.mpc.latency import LatencyConfig, format_table, measure
from mpchgg_jax.runtime import pin_to_cpu_core


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="DynamicSquareObstacles")
    ap.add_argument("--batches", default="1,16,256,4096", help="comma-separated batch sizes (up to 65536)")
    ap.add_argument("--outer", type=int, default=None, help="outer iterations (default: config default)")
    ap.add_argument("--inner", type=int, default=None, help="inner iterations")
    ap.add_argument("--line-search", type=int, default=None, help="line-search steps")
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--linear-solver", default="auto", choices=linsolve.METHODS,
                    help="MPCConfig.linear_solver (auto: the library route; pallas and unrolled: our own "
                         "Cholesky, for the GPU)")
    ap.add_argument("--repeats", type=int, default=20, help="batch-1 JAX calls per problem")
    ap.add_argument("--ipopt", type=int, default=50, help="problems timed at batch 1 (IPOPT and JAX)")
    ap.add_argument("--no-ipopt", action="store_true", help="skip the CasADi + IPOPT reference")
    ap.add_argument("--cpu-core", type=int, default=None,
                    help="pin the process to this CPU core before JAX starts (batch-1 latency without "
                         "cross-core wake-ups; see mpchgg_jax.runtime)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    if args.cpu_core is not None:
        try:
            pin_to_cpu_core(args.cpu_core)
        except (ValueError, NotImplementedError) as e:
            ap.error(str(e))
    cfg = LatencyConfig(task=args.task, batches=tuple(int(x) for x in args.batches.split(",")),
                        horizon=args.horizon, outer_iterations=args.outer, inner_iterations=args.inner,
                        line_search_steps=args.line_search, linear_solver=args.linear_solver,
                        repeats=args.repeats, problems=args.ipopt, ipopt=not args.no_ipopt, cpu_core=args.cpu_core)
    result = measure(cfg)
    print(format_table(result))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
