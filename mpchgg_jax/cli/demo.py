"""Evaluate MPC-HGG with a planner shipped in the package and print its table row next to the
paper's: about a minute on a CPU, nothing to train first.

    mpchgg demo                                    # DynamicSquareObstacles, 50 episodes
    mpchgg demo --task all                         # every shipped planner
    mpchgg demo --task DynamicMixedObstacles --episodes 200 --runs 3   # the paper's protocol

The planners are in mpchgg_jax/planners/<task>/ (mpchgg_jax.planners.shipped(task)), each with
provenance.json: how it was trained and what MPC-HGG scored with it on 200 episodes × 3 runs.
"""

from __future__ import annotations

import time

import tyro

from mpchgg_jax.demo import DemoConfig, run_demo

Args = DemoConfig


def main(args: Args) -> dict:
    from mpchgg_jax import planners
    from mpchgg_jax.eval import report as R
    from mpchgg_jax.runtime.compile_cache import enable as enable_compile_cache
    enable_compile_cache()
    t0 = time.perf_counter()
    for task in args.tasks:
        p = planners.provenance(task)
        print(f"{task}: shipped planner ({p['dtype']}, {p['env_steps']} env steps, test success "
              f"{p['test_success']:.2f}); MPC-HGG on {args.episodes} episodes × {args.runs} run(s), "
              f"{args.predictor} motion predictor", flush=True)
    results = run_demo(args, log=lambda line: print(line, flush=True))
    print()
    print(R.markdown_table(results))
    print(f"\n{time.perf_counter() - t0:.0f} s")
    return results


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(parse_args(argv))
    return 0
