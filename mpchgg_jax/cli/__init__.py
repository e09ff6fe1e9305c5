"""The ``mpchgg`` command: one console command with a subcommand per tool.

    mpchgg train --task Point --num-cycles 3        # or: python -m mpchgg_jax train ...
    mpchgg evaluate --help

Each subcommand is a shell over the library: it parses its flags, calls the library and prints.
Every bad input (a flag tyro cannot parse, a setting the library refuses, an unknown task or preset,
an output folder that cannot be written) ends the command with one line ``error: <message>`` on
stderr and exit status 2 (:data:`EXIT_USAGE`). Set ``MPCHGG_TRACEBACK=1`` to see the traceback of
a refused setting instead.
"""

from __future__ import annotations

import contextlib
import importlib
import os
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
    "bench": ("bench", "time the MPC: a solve against IPOPT, the actor step, throughput against batch size"),
    "rollout": ("rollout", "roll out the scripted (or random) controller on every task, with statistics"),
    "demo": ("demo", "MPC-HGG with a shipped trained planner: the table row in about a minute on a CPU"),
}
_ALIASES = {"eval_sweep": "eval-sweep"}

EXIT_USAGE = 2
"""The exit status of every bad input, in every subcommand (argparse's and tyro's)."""


class UsageError(Exception):
    """A command line that cannot run; its message becomes the ``error:`` line."""


def _library_errors() -> tuple[type[BaseException], ...]:
    """The exceptions by which the library refuses an input: ValueError (the configs' checks, the
    project's CheckpointError and SweepSpecError are ValueErrors too) and missing input files."""
    return (ValueError, FileNotFoundError, UsageError)


def _one_line(message) -> str:
    text = " ".join(str(message).split())
    return text.removeprefix("error:").strip() or "invalid input"


def _tyro_message(event) -> str:
    """One line for a parse failure that tyro would draw as a box."""
    from tyro import _errors as E

    def name(arg) -> str:
        return arg.display_name().replace("__tyro-dummy-inner__", "value").replace("__tyro_dummy_inner__", "value")

    if isinstance(event, E.InvalidChoice):
        return f"{name(event.argument)}: invalid choice {event.value!r}; valid: {', '.join(map(str, event.choices))}"
    if isinstance(event, E.UnrecognizedArgs):
        return f"unrecognized arguments: {' '.join(event.tokens)} (see {event.prog} --help)"
    if isinstance(event, E.MissingArgs):
        return "missing arguments: " + ", ".join(name(a.arg) for a in event.missing_arguments)
    if isinstance(event, E.InstantiationFailure):
        where = f"{name(event.argument)}: " if event.argument is not None else ""
        return f"{where}{event.message}"
    if isinstance(event, E.BadValue) and getattr(event, "offending_value", None) is not None:
        return f"{name(event.argument)}: bad value {event.offending_value!r}"
    try:
        title, contents = E._render(event)
    except Exception:  # noqa: BLE001  (an event type this module does not know)
        return f"cannot parse the command line (see {event.prog} --help)"
    return "; ".join(str(part) for part in [title, *contents] if str(part).strip())


def _raise_usage(event) -> None:
    raise UsageError(_tyro_message(event))


@contextlib.contextmanager
def _tyro_errors_as_exceptions():
    """Turn tyro's parse errors (a box on stderr and SystemExit(2)) into :class:`UsageError`."""
    try:
        from tyro import _errors
        hook = _errors.on_parse_error(_raise_usage)
    except (ImportError, AttributeError):  # a tyro without parse-error hooks: its box is shown
        hook = contextlib.nullcontext()
    with hook:
        yield


def fail(message) -> int:
    """Print ``error: <message>`` (one line) on stderr; returns :data:`EXIT_USAGE`."""
    print(f"error: {_one_line(message)}", file=sys.stderr, flush=True)
    return EXIT_USAGE


def usage() -> str:
    width = max(map(len, COMMANDS))
    return "\n".join(["usage: mpchgg <command> [flags...]   (mpchgg <command> --help for its flags)", "",
                      "commands:", *(f"  {name:<{width}}  {text}" for name, (_, text) in COMMANDS.items())])


def run_command(name: str, argv: list[str]) -> int:
    """Run subcommand ``name`` on ``argv``; returns its exit status."""
    from mpchgg_jax import runtime
    runtime.configure()  # before JAX starts a backend
    module = importlib.import_module(f"mpchgg_jax.cli.{COMMANDS[name][0]}")
    prog, sys.argv[0] = sys.argv[0], f"mpchgg {name}"  # tyro names the program after argv[0]
    try:
        with _tyro_errors_as_exceptions():
            return module.run(argv)
    except SystemExit as e:
        if e.code is None or isinstance(e.code, int):
            return e.code or 0  # --help (0), a sweep with failed groups (1), an interruption (130)
        return fail(e.code)  # a tool's own refusal, raised as SystemExit("error: ...")
    except _library_errors() as e:
        if os.environ.get("MPCHGG_TRACEBACK"):
            raise
        return fail(e)
    finally:
        sys.argv[0] = prog


def main(argv: list[str] | None = None) -> None:
    """The ``mpchgg`` console command (``argv`` default: ``sys.argv[1:]``); exits with its status."""
    argv = sys.argv[1:] if argv is None else list(argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(), file=sys.stdout if argv else sys.stderr)
        sys.exit(0 if argv else EXIT_USAGE)
    name = _ALIASES.get(argv[0], argv[0])
    if name not in COMMANDS:
        sys.exit(fail(f"unknown command {argv[0]!r}; valid: {', '.join(COMMANDS)}"))
    sys.exit(run_command(name, argv[1:]))
