"""The ``mpchgg`` command: one console command with a subcommand per tool.

    mpchgg train --task Point --num-cycles 3        # or: python -m mpchgg_jax train ...
    mpchgg evaluate --help

Each subcommand is a shell over the library: it parses its flags, calls the library and prints.
"""

from __future__ import annotations

import importlib
import sys

# subcommand -> (module under mpchgg_jax.cli, one line for ``mpchgg --help``)
COMMANDS: dict[str, tuple[str, str]] = {
    "train": ("train", "train the planner's learner (DDPG + HER, HGG with --algo hgg) on a task"),
    "evaluate": ("evaluate", "evaluate HGG, MPC and MPC-HGG; write the results table and figures"),
    "reproduce": ("reproduce", "the whole study: train the planners, evaluate every method, write a report"),
    "sweep": ("sweep", "hyperparameter sweeps of the learner (grid or random), seeds batched"),
    "eval-sweep": ("eval_sweep", "evaluation sweeps of MPC and actor settings over one trained planner"),
    "render": ("render", "render an episode of a task and policy: a video or GIF and a picture"),
    "report": ("report", "merge evaluation results into one report next to the paper's numbers"),
    "rollout": ("rollout", "roll out the scripted (or random) controller on every task, with statistics"),
}
_ALIASES = {"eval_sweep": "eval-sweep"}


def usage() -> str:
    width = max(map(len, COMMANDS))
    return "\n".join(["usage: mpchgg <command> [flags...]   (mpchgg <command> --help for its flags)", "",
                      "commands:", *(f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items())])


def run_command(name: str, argv: list[str]) -> int:
    """Run subcommand ``name`` on ``argv``; returns its exit status."""
    module = importlib.import_module(f"mpchgg_jax.cli.{COMMANDS[name][0]}")
    prog, sys.argv[0] = sys.argv[0], f"mpchgg {name}"  # tyro names the program after argv[0]
    try:
        return module.run(argv)
    finally:
        sys.argv[0] = prog


def main(argv: list[str] | None = None) -> None:
    """The ``mpchgg`` console command (``argv`` default: ``sys.argv[1:]``); exits with its status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage())
        sys.exit(0 if argv else 2)
    name = _ALIASES.get(argv[0], argv[0])
    if name not in COMMANDS:
        print(f"error: unknown command {argv[0]!r}; valid: {', '.join(COMMANDS)}", file=sys.stderr)
        sys.exit(2)
    sys.exit(run_command(name, argv[1:]))
