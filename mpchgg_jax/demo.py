"""The first run: MPC-HGG with a shipped planner (:mod:`mpchgg_jax.planners`), scored as in the
paper's table, in about a minute on a CPU.

:func:`run_demo` evaluates MPC-HGG (the planner's sub-goals tracked by the MPC actor, true obstacle
motion) with :func:`mpchgg_jax.eval.protocol.evaluate` on a few episodes and returns the results in
``mpchgg_jax.eval.report``'s format; it writes nothing. ``mpchgg demo`` is its command line. The full
protocol is ``mpchgg evaluate --checkpoint <planners.shipped(task)>`` (200 episodes × 3 runs).
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from mpchgg_jax.planners import ROOT, SHIPPED, shipped

DemoTask = Literal[(*SHIPPED, "all")]
"""A task with a shipped planner, or 'all' (every one)."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class DemoConfig:
    """What the demo evaluates (MPC-HGG with the shipped planners)."""

    task: DemoTask = "DynamicSquareObstacles"
    """Task whose shipped planner is evaluated; 'all': every shipped one (about a minute each)."""
    episodes: int = 50
    """Episodes per run (one vmapped batch)."""
    runs: int = 1
    """Runs (seeds); mean ± std over runs. The paper's protocol is 200 episodes × 3 runs."""
    seed: int = 0
    """Seed of run 0; run r uses fold_in(key(seed), r)."""
    predictor: Literal["true", "constant_velocity"] = "true"
    """Obstacle predictor of the MPC actor (true motion is the paper's table)."""
    tolerances: tuple[int, ...] = (0, 1, 2)
    """Collision-event tolerances N of the success rates."""
    physics: Literal["auto", "mjx", "native"] = "auto"
    """Env physics backend ('auto': native C MuJoCo on CPU, MJX on GPU)."""

    def __post_init__(self):
        if self.episodes < 1 or self.runs < 1:
            raise ValueError(f"episodes and runs must be >= 1, got {self.episodes}, {self.runs}")

    @property
    def tasks(self) -> tuple[str, ...]:
        return SHIPPED if self.task == "all" else (self.task,)


def eval_config(config: DemoConfig):
    """The :class:`mpchgg_jax.eval.protocol.EvalConfig` of the demo (no output folder)."""
    from mpchgg_jax.eval.protocol import EvalConfig
    for task in config.tasks:
        shipped(task)  # a missing planner is named before anything compiles
    return EvalConfig(methods=("mpc_hgg",), tasks=config.tasks, tolerances=config.tolerances,
                      predictor=(config.predictor,), episodes=config.episodes, runs=config.runs,
                      seed=config.seed, checkpoint=str(ROOT / "{task}"), variant="shipped",
                      physics=config.physics, out=None, figures=False)


def run_demo(config: DemoConfig, log=None) -> dict:
    """Evaluate MPC-HGG with the shipped planner of each of ``config.tasks``; returns the results
    (``mpchgg_jax.eval.report.markdown_table`` draws the table). ``log``: called with one line per
    result (default: silent)."""
    from mpchgg_jax.eval.protocol import evaluate
    results, _ = evaluate(eval_config(config), log=log)
    return results


__all__ = ["DemoConfig", "DemoTask", "eval_config", "run_demo"]
