"""Evaluate HGG, MPC and MPC-HGG with the paper's protocol and write the table and figures.

    mpchgg evaluate --methods mpc --tasks DynamicSquareObstacles --episodes 50 --runs 1
    mpchgg evaluate --checkpoint 'runs/{task}-s0' --tasks all --out runs/eval
    mpchgg evaluate --tasks Point:DynamicSquareObstacles --checkpoint runs/Point-DynamicSquareObstacles-s0
    mpchgg evaluate --actor paper --variant paper-actor ...   # Algorithm 2 as written

The MPC actor's defaults are ``mpchgg_jax.eval.policies.ACTOR_DEFAULTS`` / ``MPC_DEFAULTS`` (documented
departures from the paper: the soft no-plan rule, closed fingers, a checked fallback, restarts and
Ts = 0.02 s); ``--actor paper`` is Algorithm 2 as written, and the flags below override either.

All methods run on the same physical clock (2.4 s): HGG at 25 Hz (60 steps, delta actions), MPC and
MPC-HGG at 100 Hz (240 steps, position actions). Every run resets its episodes from the same keys for
every method (paired comparison). Every tolerance N is scored from the same rollouts. MPC and
MPC-HGG with both predictors share one compiled rollout (the choice is data), so a task compiles
twice: HGG and the MPC family; and every run of every method of one of these two groups is one
vmapped batch (up to ``--max-batch`` episodes per call). The MPC methods run with each
``--predictor``; HGG has no predictor.
``--checkpoint`` is a policy export or a run folder holding best_policy/; ``{task}`` in it is
replaced by the task name (':' → '-').

Each task's results are saved in ``--out``/tasks/ as soon as it finishes. A rerun with the same
settings into the same ``--out`` resumes: the finished tasks are read back, not run again. A
folder that holds an evaluation with other settings (another protocol or actor, or a planner whose
weights have changed since) is refused, naming the differences: pass another ``--out``, or
``--overwrite`` to replace it. results.json's meta records, per task, a SHA-256 of the planner's
weights file and of the settings that shape the results (``fingerprint``).
"""

from __future__ import annotations

import dataclasses
import sys
from pathlib import Path
from typing import Annotated

import tyro

from mpchgg_jax.cli._checks import output_folder
from mpchgg_jax.envs.tasks import EvalTaskName
from mpchgg_jax.eval.protocol import (  # noqa: F401  (the engine, in the library; these names stay importable here)
    CompiledEvaluation,
    EvalConfig,
    EvaluationError,
    actor_overrides,
    check_out,
    expand_tasks,
    fingerprint,
    nonfinite_warning,
    precompile,
)
from mpchgg_jax.eval.protocol import evaluate as _evaluate


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args(EvalConfig):
    """Evaluation protocol settings (the paper's protocol by default)."""

    tasks: Annotated[tuple[EvalTaskName, ...], tyro.conf.arg(aliases=("--task",))] = ("all",)
    """Tasks: registered names, 'all' (the four paper tasks), or 'Point:<task>' (the point env, for
    smoke runs); --task is the same flag."""

    out: Path = Path("runs/eval")
    """Folder for results.json, results.md and the figures (and tasks/, the per-task results, saved
    as each task finishes: a rerun into it resumes)."""


def evaluate(args: EvalConfig, compiled: CompiledEvaluation | None = None) -> tuple[dict, dict]:
    """:func:`mpchgg_jax.eval.protocol.evaluate`, printing a line per result."""
    return _evaluate(args, compiled=compiled, log=lambda line: print(line, flush=True), argv=sys.argv[1:])


def main(argv: list[str] | None = None, compiled: CompiledEvaluation | None = None) -> dict:
    """The command line: parse ``argv``, evaluate (on ``compiled``'s programs where given), write
    the report into ``--out``; returns the results."""
    args = tyro.cli(Args, args=argv, description=__doc__)
    expand_tasks(args.tasks)  # a bad task name is reported before the folder is made
    # Checked before the rollouts: the full protocol takes hours.
    output_folder(args.out)
    from mpchgg_jax.runtime.compile_cache import enable as enable_compile_cache
    enable_compile_cache()
    from mpchgg_jax.eval import report as R
    results, episodes = evaluate(args, compiled)
    paths = R.write_report(args.out, results, episodes, figures=args.figures)
    print(R.markdown_table(results))
    print(f"wrote {paths['json']}, {paths['markdown'].name} and {len(paths['figures'])} figures")
    return results


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(argv)
    return 0
