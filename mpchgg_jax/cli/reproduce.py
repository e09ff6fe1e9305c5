"""The whole study: train the planners, evaluate HGG / MPC / MPC-HGG, write one report folder.

    mpchgg reproduce --tasks all --out runs/reproduce             # the paper study (GPU)
    mpchgg reproduce --tasks DynamicSquareObstacles --preset gpu-fast --etas -4
                                       # one task, one planner: ~2 min on an H100 (train 109 s, evaluate 10 s)
    mpchgg reproduce --tasks Point:DynamicSquareObstacles --preset cpu \\
        --train-args="--num-cycles 3 --eval-every 3" --episodes 4 --runs 1      # a CPU smoke run

The command line of mpchgg_jax.eval.study.run_study, which trains with mpchgg train's engine and
evaluates with mpchgg evaluate's, in one process. Per task and collision
reward η (default −4 and −1) it trains a planner with the ``--preset`` schedule into
``out/train/<task>-eta<η>`` (its policy-only export ``best_policy/`` is what is evaluated: the best
checkpoint by test success), then evaluates into ``out/eval/<task>/eta<η>``: all methods
for the first η, the planner methods (hgg, mpc_hgg) for the others (MPC alone has no planner).
Everything is resumable per task: a finished training (``final_policy/``) or evaluation
(``results.json``) is skipped, an interrupted training is resumed from its checkpoint (its
``wall.json`` adds up the wall-clock of every segment), an interrupted evaluation from its finished
tasks. One made with other settings (another --seed, schedule or evaluation protocol) stops the
study before any work, naming the differences: pass another ``--out`` for another study. An
evaluation is tied to the planner's weights and the MPC actor's settings (their hashes are in its
results.json): one whose planner has changed since, or whose actor settings differ (new library
defaults), is run again. At the end
the results of every task are merged into ``out/report`` (table next to the paper, bar charts,
Fig.-7-like pictures, wall-clock per task) and packed into ``out/reproduce.tar.gz``.
"""

from __future__ import annotations

import sys

import tyro

from mpchgg_jax.eval.study import StudyConfig, run_study

Args = StudyConfig  # the command line's settings are the study's


def main(argv: list[str] | None = None) -> str:
    args = tyro.cli(Args, args=argv, description=__doc__)
    try:
        return run_study(args, log=lambda line: print(line, flush=True),
                         argv=sys.argv[1:] if argv is None else list(argv))
    except KeyboardInterrupt:
        print("\n[reproduce] interrupted; to continue, run the same reproduce command again (finished steps "
              "are skipped, an interrupted training resumes from its last checkpoint)", file=sys.stderr)
        raise SystemExit(130) from None


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(argv)
    return 0
