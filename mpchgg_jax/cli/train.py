"""Train the MPC-HGG planner's learner (DDPG + HER, with HGG goal selection by --algo hgg) on a task.

    mpchgg train                          # the small CPU default (Push)
    mpchgg train paper --task DynamicSquareObstacles --seed 1
    mpchgg train cpu --task Point --num-envs 16 --num-cycles 30 --out runs
    mpchgg train --resume --out runs --run-name Push-s0  # continue a run with its saved settings
    mpchgg train --resume --out runs --run-name Push-s0 --num-cycles 300  # ...and extend it
    mpchgg train gpu --task DynamicSquareObstacles --algo hgg --hgg.c 3 --hgg.lipschitz 5
    mpchgg train gpu-fast --task DynamicMixedObstacles --seeds 0 1 2   # three seeds in one program

--resume takes every setting from the run folder's args.json (the arguments the run was started
with); flags given with --resume override them. Only the schedule may change on resume
(--num-cycles, --eval-every, --eval-episodes, --checkpoint-every; config.json's "resumes" records
each change and the first cycle it applied to): any other change, such as another task, seed, HGG
or learner setting, or another physics engine (--physics auto picks native MuJoCo on a CPU and MJX
on a GPU), is refused with the differences named.

--seeds S1 S2 ... trains several seeds as one compiled program (on a GPU, one program with S
times the work, rather than S processes time-sharing the card): seed s's run goes to
<run-name>-s<s> (default <task>-s<s>), a folder like a one-seed run's; resume them together with
--resume and the same --seeds, or one alone with --resume --run-name <name>-s<s>.

A new run never replaces an earlier run's files in its folder: continue that run with --resume, or
pass --overwrite to delete them and start afresh.

The run folder holds args.json, config.json, metrics.jsonl/.csv, tb/ (TensorBoard), checkpoints/ (full state,
for --resume), best_policy/ (best test success) and final_policy/.
"""

from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import tyro

from mpchgg_jax.cli._checks import output_folder
from mpchgg_jax.rl.config import dataclass_from_dict
from mpchgg_jax.runs import (  # noqa: F401  (the run's settings and engine, in the library)
    PRESETS,
    RunConfig,
    RunError,
    build_trainer,
    check_task,
    make_task_env,
    run_dir_of,
    run_settings,
    seed_runs,
    train_run,
    train_seeds,
    with_total_env_steps,
)

Args = RunConfig  # the command line's settings are the run's


HELP = (__doc__ + "\nPresets (the first argument; default cpu):\n"
        + "\n".join(f"- {name}: {text}" for name, (text, _) in PRESETS.items())
        + "\n\nThe defaults below are the cpu preset's; `mpchgg train PRESET --help` shows another preset's.")


def _cli(parse):
    """``parse()`` with the configs' ValueErrors (a nested config's, which tyro shows as a traceback)
    as one line."""
    try:
        return parse()
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


def parse_args(argv: list[str]) -> Args:
    """The preset CLI; with --resume, the run folder's saved args.json overridden by the flags given.
    Settings that cannot run (a bad value, an unknown task) raise SystemExit before anything is built."""
    argv = list(argv)
    if argv and argv[0] in ("-h", "--help"):
        # tyro's own top level would list the preset names only; the README promises every setting
        tyro.cli(Args, default=PRESETS["cpu"][1], args=["--help"], description=HELP)
    if argv and not argv[0].startswith("-") and argv[0] not in PRESETS:
        raise SystemExit(f"error: unknown preset {argv[0]!r}; valid: {', '.join(PRESETS)} (the first argument; "
                         "default cpu)")
    if not argv or argv[0] not in PRESETS:
        argv = ["cpu"] + argv  # the CPU preset is the default
    if any(a.startswith("--total-env-steps") for a in argv) and any(a.startswith("--num-cycles") for a in argv):
        raise SystemExit("error: --num-cycles and --total-env-steps both set the run length: pass one of them")
    args = _cli(lambda: tyro.extras.overridable_config_cli(PRESETS, args=argv, description=__doc__))
    saved_file = _folder(args) / "args.json"
    if not args.resume or not saved_file.exists():
        _cli(lambda: check_task(args))
        return _cli(lambda: with_total_env_steps(args))
    try:
        saved = dataclass_from_dict(Args, json.loads(saved_file.read_text()))
    except (ValueError, TypeError, KeyError) as e:
        raise SystemExit(f"{saved_file}: cannot read the saved settings ({e}); resume with every flag "
                         "given and without that file") from e
    # the flags given on this command line, parsed over the saved settings instead of the preset's
    flags = argv[1:] if argv[0] in PRESETS else argv
    if args.seeds:  # the first seed's one-seed settings, back under the seeds' common name
        saved = dataclasses.replace(saved, seeds=args.seeds, run_name=args.run_name)
    args = _cli(lambda: tyro.cli(Args, default=dataclasses.replace(saved, resume=True, overwrite=False), args=flags,
                                 description=__doc__))
    if _folder(args) != saved_file.parent:
        raise SystemExit(f"--resume of {saved_file.parent}: the saved settings name another run folder "
                         f"({run_dir_of(args)}); pass --run-name")
    _cli(lambda: check_task(args))
    return _cli(lambda: with_total_env_steps(args))


def _folder(args: Args) -> Path:
    """The run folder, or with --seeds the first seed's (whose args.json a --resume reads)."""
    return run_dir_of(seed_runs(args)[0] if args.seeds else args)


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    from mpchgg_jax.runtime.compile_cache import enable as enable_compile_cache
    enable_compile_cache()
    from mpchgg_jax.rl.train import summarise

    run_dir = _folder(args)
    check = lambda path: output_folder(path, "--out/--run-name")
    try:
        if args.seeds:
            dirs, runs_rows, seconds = train_seeds(args, log=print, check_folder=check)
            for d, rows in zip(dirs, runs_rows, strict=True):
                print(f"{d}:\n{summarise(rows)}")
            print(f"done in {seconds:.1f}s: {len(dirs)} seeds")
            return dirs[0]
        run_dir, rows, seconds = train_run(args, log=print, check_folder=check)
    except KeyboardInterrupt:
        # train() closes its logs and checkpoint store on the way out; what is left is what to do next
        ckpts = run_dir / "checkpoints"
        steps = sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit()) if ckpts.is_dir() else []
        print("\ninterrupted; " + (f"the last checkpoint is cycle {steps[-1]}; continue with --resume" if steps
                                   else "no checkpoint was saved yet: start the run again"), file=sys.stderr)
        raise SystemExit(130) from None
    from mpchgg_jax.runtime.distributed import is_main_process
    if is_main_process():  # with --distributed every process has the same rows: one summary
        print(summarise(rows))
        print(f"done in {seconds:.1f}s: {run_dir}")
    return run_dir


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(argv)
    return 0
