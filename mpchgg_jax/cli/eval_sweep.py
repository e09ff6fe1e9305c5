"""Evaluation sweeps: MPC and actor settings over one fixed trained planner.

    mpchgg eval-sweep --checkpoint runs/issue7-cpu-eval/planner_DynamicSquareObstacles_her_cpu \\
        --grid mpc.w_slack=30,100,300,1000 mpc.cube_radius=0.09,0.11,0.13 --episodes 32
    mpchgg eval-sweep --checkpoint 'runs/{task}-s0' --grid mpc.horizon=8,12 mpc.w_pos=10,30
    mpchgg eval-sweep --grid method=mpc predictor=true,constant_velocity mpc.w_slack=100,1000

Keys (mpchgg_jax.sweeps.evaluation): ``mpc.<MPCConfig field>``, ``mpc.margin_scale``,
``actor.<ActorConfig field>``, ``method`` (mpc | mpc_hgg, default mpc_hgg), ``predictor`` (true |
constant_velocity, default true), ``no_plan``. Keys the actor uses only as array data (the cost
weights, radius, margins, α, lead, method, predictor) are vmapped: all their values in one compiled
evaluation; the others (horizon, iteration counts, dt, no_plan) make one compiled group per
combination. Every setting is scored on the same episodes (the same reset keys), with the
evaluation protocol on the MPC clock (100 Hz, ``--clock-s``): success at each tolerance N,
collision events per episode, the fraction of infeasible MPC steps, and the median latency of one
batch-1 actor step (planner + prediction + solve + Algorithm 2) of each group.

Unknown keys, values of the wrong type and invalid settings stop the sweep before anything
compiles; a group that raises is reported and the others go on. Output: ``--out``/results.json
and table.md. After every group the rows so far go to ``--out``/partial.json, so an interrupted
sweep run again with the same arguments skips the groups it has (``--no-resume`` starts over).
"""

from __future__ import annotations

import sys

import tyro

from mpchgg_jax.cli._checks import failed_groups_status
from mpchgg_jax.sweeps.eval_runner import EvalSweepConfig, run_eval_sweep

Args = EvalSweepConfig  # the command line's settings are the sweep's


def main(argv: list[str] | None = None) -> dict:
    """The sweep; returns the results (failed groups included: see :func:`exit_status`)."""
    args = tyro.cli(Args, args=argv, description=__doc__)
    from mpchgg_jax.runtime.compile_cache import enable as enable_compile_cache
    enable_compile_cache()
    return run_eval_sweep(args, log=lambda line: print(line, flush=True),
                          argv=sys.argv[1:] if argv is None else list(argv))


def exit_status(results: dict) -> int:
    """1 when a group failed (see :func:`mpchgg_jax.cli._checks.failed_groups_status`), else 0."""
    failed = [f"group {g['group']}: {g['error']}" for g in results["groups"] if "error" in g]
    return failed_groups_status(failed, len(results["groups"]))


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    return exit_status(main(argv))
