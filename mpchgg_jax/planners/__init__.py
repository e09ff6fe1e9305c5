"""Trained planners that ship with the package: one small policy export per paper task.

Each one is a folder ``mpchgg_jax/planners/<task>/`` holding a policy export (``policy.json`` and
``policy.msgpack``, read by :func:`mpchgg_jax.rl.checkpoint.load_policy`; the actor's weights stored
in the dtype its policy.json names, acting in float32) and ``provenance.json``: how it was trained
(command, seed, env steps, wall-clock, machine, date, commit, test success) and what MPC-HGG
scored with it.

    from mpchgg_jax import planners
    planners.SHIPPED                          # the tasks with a shipped planner
    path = planners.shipped("DynamicSquareObstacles")
    mpchgg evaluate --task DynamicSquareObstacles --methods mpc_hgg --checkpoint <path>

``mpchgg demo`` evaluates MPC-HGG with them in about a minute on a CPU.
"""

from __future__ import annotations

import json
from pathlib import Path

SHIPPED: tuple[str, ...] = ("DynamicSquareObstacles", "DynamicMixedObstacles", "DynamicRectObstacles",
                             "DynamicLiftedObstacles")
"""The tasks with a shipped planner, in the paper's order."""

ROOT = Path(__file__).resolve().parent
"""The folder holding one export folder per shipped task."""


def shipped(task: str) -> Path:
    """The policy export folder of ``task``'s shipped planner (a ``--checkpoint`` for the
    evaluation tools). Raises ValueError naming :data:`SHIPPED` for a task without one."""
    if task not in SHIPPED:
        raise ValueError(f"no shipped planner for task {task!r}; shipped: {', '.join(SHIPPED)} "
                         "(train one with mpchgg train --task <task> --algo hgg)")
    directory = ROOT / task
    if not (directory / "policy.json").is_file():
        raise FileNotFoundError(f"the shipped planner of {task} is missing from {directory} "
                                "(an install without the package data): reinstall mpchgg_jax")
    return directory


def provenance(task: str) -> dict:
    """The training record of ``task``'s shipped planner (its provenance.json)."""
    return json.loads((shipped(task) / "provenance.json").read_text())


__all__ = ["SHIPPED", "ROOT", "shipped", "provenance"]
