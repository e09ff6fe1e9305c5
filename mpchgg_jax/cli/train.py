"""Train the MPC-HGG planner's learner (DDPG + HER, with HGG goal selection by --algo hgg) on a task.

    mpchgg train                          # the small CPU default (Push)
    mpchgg train paper --task DynamicSquareObstacles --seed 1
    mpchgg train cpu --task Point --num-envs 16 --num-cycles 30 --out runs
    mpchgg train --resume --out runs --run-name Push-s0  # continue a run with its saved settings
    mpchgg train --resume --out runs --run-name Push-s0 --num-cycles 300  # ...and extend it
    mpchgg train gpu --task DynamicSquareObstacles --algo hgg --hgg.c 3 --hgg.lipschitz 5

--resume takes every setting from the run folder's args.json (the arguments the run was started
with); flags given with --resume override them. Only the schedule may change on resume
(--num-cycles, --eval-every, --eval-episodes, --checkpoint-every; config.json's "resumes" records
each change and the first cycle it applied to): any other change, such as another task, seed, HGG
or learner setting, or another physics engine (--physics auto picks native MuJoCo on a CPU and MJX
on a GPU), is refused with the differences named.

A new run never replaces an earlier run's files in its folder: continue that run with --resume, or
pass --overwrite to delete them and start afresh.

The run folder holds args.json, config.json, metrics.jsonl/.csv, tb/ (TensorBoard), checkpoints/ (full state,
for --resume), best_policy/ (best test success) and final_policy/.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mpchgg_jax.cli._checks import output_folder
from mpchgg_jax.configs import DDPGConfig, ReplayConfig, TrainConfig, dataclass_from_dict
from mpchgg_jax.goals import HGGConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    """Train DDPG + HER on one task; every learner setting below can be overridden."""

    task: str = "Push"
    """Task: 'Point' (the pure-JAX point env, seconds on a CPU) or a registered MJX task
    (mpchgg_jax.TASKS). A registered name with the prefix 'Point:' runs the point env with that
    task's obstacles."""
    seed: int = 0
    """Seed of the run (the only place a seed becomes a key)."""
    out: Path = Path("runs")
    """Parent folder of the run folder."""
    run_name: str | None = None
    """Run folder name under --out. Default: <task>-s<seed>."""
    resume: bool = False
    """Continue the run folder (--out/--run-name) from its latest checkpoint with the settings saved
    in its args.json, overridden by the flags given (bit-identical to an uninterrupted run)."""
    overwrite: bool = False
    """Start a new run in a run folder that holds an earlier run's files (logs, policies,
    checkpoints): delete them first. Without it such a folder is refused."""
    physics: Literal["auto", "mjx", "native"] = "auto"
    """MJX env physics backend ('auto': native MuJoCo on CPU when available, else MJX)."""
    episode_steps: int | None = None
    """Override the task's episode length T, control steps."""
    progress: bool = True
    """Show a progress bar."""
    algo: Literal["her", "hgg"] = "her"
    """'her': episodes use the task's goals; 'hgg': HGG picks intermediate goals and initial states
    each cycle by bipartite matching against the achieved-trajectory pool (paper Algorithm 1)."""
    hgg: HGGConfig = HGGConfig()
    """HGG settings (used with --algo hgg); max_dist defaults to the task's."""
    train: Annotated[TrainConfig, tyro.conf.arg(name="")] = TrainConfig()
    """Learner and schedule."""


PRESETS = {
    "cpu": ("Small CPU default (the README's main job): Push, 32 envs, batch 1024, UTD 32, 150 cycles (240k "
            "steps). On the 2-core CPU (native physics): test success 0.78 at 160k steps (4 min), 0.98 at 192k.",
            Args(task="Push", train=TrainConfig(num_envs=32, batch_size=1024, utd=32.0, num_cycles=150,
                                                 warmup_steps=5000, eval_every=10, eval_episodes=50,
                                                 checkpoint_every=10, replay=ReplayConfig(size=200_000)))),
    "paper": ("The original's schedule: 50 episodes per cycle, 400 cycles (1M steps), UTD ≈ 102, batch 256.",
              Args(task="DynamicSquareObstacles",
                   train=TrainConfig(num_envs=50, batch_size=256, utd=102.4, num_cycles=400,
                                     warmup_steps=10_000, eval_every=20, eval_episodes=100,
                                     checkpoint_every=20, replay=ReplayConfig(size=500_000)))),
    "gpu": ("Many envs, large batches (one GPU): 1024 envs, batch 4096, UTD 32, 20 cycles (1M steps). "
            "Push on an H100: test success 0.94 at 717k steps (131 s), 0.99 at 1M (183 s with compile).",
            Args(task="Push", physics="mjx",
                 train=TrainConfig(num_envs=1024, batch_size=4096, utd=32.0, num_cycles=20,
                                   warmup_steps=10_000, eval_every=2, eval_episodes=100, checkpoint_every=5,
                                   replay=ReplayConfig(size=1_000_000, min_cycles=5),
                                   ddpg=DDPGConfig()))),
    "gpu-fast": ("The study's GPU schedule (reproduce.py --preset gpu-fast, which sets the cycles per task): "
                 "256 envs, batch 4096, UTD 256 (800 updates per cycle), 20 cycles (256k steps). On an H100 "
                 "with HGG (training wall-clock in reproduce.py, compiles included): DynamicSquareObstacles "
                 "1.00 test success at 10 cycles (12 cycles: 109 s), DynamicMixedObstacles 1.00 at 12 (20 "
                 "cycles: 111 s), "
                 "DynamicRectObstacles 0.92 at 14 (124 s), DynamicLiftedObstacles 0.79 at 28 (30 cycles: 235 s).",
                 Args(task="DynamicSquareObstacles", physics="mjx", algo="hgg",
                      train=TrainConfig(num_envs=256, batch_size=4096, utd=256.0, num_cycles=20,
                                        warmup_steps=10_000, eval_every=2, eval_episodes=100, checkpoint_every=5,
                                        replay=ReplayConfig(size=1_000_000, min_cycles=5),
                                        ddpg=DDPGConfig()))),
}


def make_task_env(args: Args):
    """The env of ``args.task`` with the learner's collision reward."""
    from mpchgg_jax.sweep import EnvFactory
    overrides = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    return EnvFactory(task=args.task, physics=args.physics)(overrides, args.train)


def run_dir_of(args: Args) -> Path:
    return args.out / (args.run_name or f"{args.task.replace(':', '-')}-s{args.seed}")


HELP = (__doc__ + "\nPresets (the first argument; default cpu):\n"
        + "\n".join(f"- {name}: {text}" for name, (text, _) in PRESETS.items())
        + "\n\nThe defaults below are the cpu preset's; `train.py PRESET --help` shows another preset's.")


def check_task(args: Args) -> None:
    """SystemExit naming the task (or its --episode-steps) when the env cannot be built: checked on
    the spec alone, so before any model is built or compiled."""
    from mpchgg_jax.sweep import EnvFactory  # noqa: PLC0415
    overrides = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    try:
        EnvFactory(task=args.task, physics=args.physics).spec(overrides)
    except ValueError as e:
        raise SystemExit(f"error: {e}") from None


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
    args = _cli(lambda: tyro.extras.overridable_config_cli(PRESETS, args=argv, description=__doc__))
    saved_file = run_dir_of(args) / "args.json"
    if not args.resume or not saved_file.exists():
        check_task(args)
        return args
    try:
        saved = dataclass_from_dict(Args, json.loads(saved_file.read_text()))
    except (ValueError, TypeError, KeyError) as e:
        raise SystemExit(f"{saved_file}: cannot read the saved settings ({e}); resume with every flag "
                         "given and without that file") from e
    # the flags given on this command line, parsed over the saved settings instead of the preset's
    flags = argv[1:] if argv[0] in PRESETS else argv
    args = _cli(lambda: tyro.cli(Args, default=dataclasses.replace(saved, resume=True, overwrite=False), args=flags,
                                 description=__doc__))
    if run_dir_of(args) != saved_file.parent:
        raise SystemExit(f"--resume of {saved_file.parent}: the saved settings name another run folder "
                         f"({run_dir_of(args)}); pass --run-name")
    check_task(args)
    return args


# Args fields that do not alter the run (where it is written, how it is shown, what to do with an
# earlier run), or that the checkpoint fingerprint covers in its own terms: the learner config
# (less its schedule), HGG's settings (when HGG runs) and the physics engine as resolved.
_NOT_RUN_SETTINGS = {"out", "run_name", "resume", "overwrite", "progress", "physics", "train", "hgg"}


def run_settings(args: Args) -> dict:
    """Every other Args field (task, seed, algo, ...; a new field is covered as it is added): the
    settings a resume must keep, for the checkpoint fingerprint."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(args) if f.name not in _NOT_RUN_SETTINGS}


def build_trainer(args: Args):
    """The task's env and the compiled-cycle Trainer these settings train (HGG's goal hook inside
    the cycle with ``--algo hgg``)."""
    from mpchgg_jax.training import make_train

    env = make_task_env(args)
    hook = None
    if args.algo == "hgg":
        from mpchgg_jax.goals.hook import hgg_goal_hook
        hook = hgg_goal_hook(env, args.hgg, args.train.num_envs, gamma=args.train.ddpg.gamma)
    return make_train(env, args.train, goal_hook=hook)


def main(argv: list[str] | None = None) -> Path:
    args = parse_args(sys.argv[1:] if argv is None else argv)
    import jax

    from mpchgg_jax.compile_cache import enable as enable_compile_cache
    enable_compile_cache()

    from mpchgg_jax.checkpoint import CheckpointError, write_atomic
    from mpchgg_jax.training import remove_run_files, run_files, summarise, train

    run_dir = run_dir_of(args)
    ckpts = run_dir / "checkpoints"
    has_ckpts = ckpts.is_dir() and any(ckpts.iterdir())
    if args.resume and args.overwrite:
        raise SystemExit("error: --resume continues a run, --overwrite replaces it: pass one of them")
    if args.resume and not has_ckpts:
        raise SystemExit(f"error: nothing to resume: {ckpts} holds no checkpoint (start the run without --resume"
                         + (", with --overwrite to replace the earlier run's files)" if run_dir.is_dir() else ")"))
    earlier = (["args.json"] if (run_dir / "args.json").exists() else []) + (run_files(run_dir) if run_dir.is_dir() else [])
    if not args.resume and earlier and not args.overwrite:
        if has_ckpts:
            raise SystemExit(f"error: {run_dir} already holds a run: continue it with --resume, pass another "
                             "--run-name / --out, or --overwrite to replace it")
        raise SystemExit(f"error: {run_dir} holds an earlier run's files ({', '.join(earlier)}) and no checkpoint "
                         "to resume: pass --overwrite to replace them, or another --run-name / --out")

    output_folder(run_dir, "--out/--run-name")  # before the compile, which takes minutes
    if not args.resume and earlier:
        remove_run_files(run_dir)
        (run_dir / "args.json").unlink(missing_ok=True)
        print(f"--overwrite: removed the earlier run's {', '.join(earlier)} from {run_dir}", file=sys.stderr)
    try:
        trainer = build_trainer(args)
        print(f"task {args.task}: B={args.train.num_envs} envs × T={trainer.episode_steps} steps per cycle, "
              f"{trainer.updates_per_cycle} updates of batch {args.train.batch_size} per cycle (UTD {trainer.utd:.2f}), "
              f"buffer {trainer.capacity_episodes} episodes; {args.algo.upper()}; device {jax.devices()[0].device_kind}; run {run_dir}")
        if not (args.resume and (run_dir / "args.json").exists()):
            # the arguments the run was started with (kept on resume: config.json records what ran last)
            saved = dataclasses.asdict(dataclasses.replace(args, overwrite=False))
            write_atomic(run_dir / "args.json", json.dumps(saved, indent=2, default=str))
        t0 = time.perf_counter()
        _, rows = train(trainer, jax.random.PRNGKey(args.seed), run_dir=run_dir, resume=args.resume,
                        progress=args.progress, meta={"task": args.task, "seed": args.seed, "algo": args.algo},
                        settings=run_settings(args))
    except CheckpointError as e:
        raise SystemExit(f"error: {e}") from e
    except KeyboardInterrupt:
        # train() closes its logs and checkpoint store on the way out; what is left is what to do next
        steps = sorted(int(p.name) for p in ckpts.iterdir() if p.name.isdigit()) if ckpts.is_dir() else []
        print("\ninterrupted; " + (f"the last checkpoint is cycle {steps[-1]}; continue with --resume" if steps
                                   else "no checkpoint was saved yet: start the run again"), file=sys.stderr)
        raise SystemExit(130) from None
    print(summarise(rows))
    print(f"done in {time.perf_counter() - t0:.1f}s: {run_dir}")
    return run_dir


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(argv)
    return 0
