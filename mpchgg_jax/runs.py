"""One training run from its settings: the task's env, the trainer, the run folder.

:class:`RunConfig` is every setting of a run (``mpchgg train``'s flags; :data:`PRESETS` its named
schedules), and :func:`train_run` runs it into its run folder (``out/run_name``), or resumes it
there. Settings that cannot run raise :class:`RunError` (a ValueError) with the message; the
library parses no command line.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mpchgg_jax.envs.tasks import TaskName
from mpchgg_jax.hgg import HGGConfig
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.runtime.distributed import DistributedConfig


class RunError(ValueError):
    """A run that cannot start as set (an unknown task, a run folder holding another run, nothing
    to resume); the message says what to change."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class RunConfig:
    """Train DDPG + HER on one task; every learner setting below can be overridden."""

    task: TaskName = "Push"
    """Task: 'Point' (the pure-JAX point env, seconds on a CPU) or a registered MJX task
    (mpchgg_jax.TASKS). A registered name with the prefix 'Point:' runs the point env with that
    task's obstacles."""
    seed: int = 0
    """Seed of the run (the only place a seed becomes a key)."""
    seeds: tuple[int, ...] = ()
    """Train these seeds together instead of --seed, as one compiled program (the cycle vmapped
    over the seeds; MJX or the point env: 'auto' physics becomes 'mjx'). Seed s's run goes to
    <run-name>-s<s> (default <task>-s<s>), a folder like a one-seed run's, which
    --run-name <name>-s<s> alone can resume; --resume with the same --seeds resumes them together."""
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
    total_env_steps: int | None = None
    """Run length in env steps, instead of --num-cycles: the fewest cycles of num_envs × T steps
    that reach it (the run folder's args.json records the cycles)."""
    progress: bool = True
    """Show a progress bar."""
    algo: Literal["her", "hgg"] = "her"
    """'her': episodes use the task's goals; 'hgg': HGG picks intermediate goals and initial states
    each cycle by bipartite matching against the achieved-trajectory pool (paper Algorithm 1)."""
    hgg: HGGConfig = HGGConfig()
    """HGG settings (used with --algo hgg); max_dist defaults to the task's."""
    train: Annotated[TrainConfig, tyro.conf.arg(name="")] = TrainConfig()
    """Learner and schedule."""
    distributed: bool = False
    """One run over several processes (one per node or GPU, e.g. launched by srun): the envs, the
    replay buffer and each learner batch split across every process' devices (num_envs, batch_size
    and eval_episodes must divide by their count); process 0 writes the logs; --resume needs the
    same process count. The process group comes from --cluster.* or the environment (JAX_*,
    SLURM_*): see docs/cluster.md."""
    cluster: DistributedConfig = DistributedConfig()
    """The process group of --distributed (unset fields from the environment)."""


PRESETS = {
    "cpu": ("Small CPU default (the README's main job): Push, 32 envs, batch 1024, UTD 32, 150 cycles (240k "
            "steps). On the 2-core CPU (native physics): test success 0.78 at 160k steps (4 min), 0.98 at 192k.",
            RunConfig(task="Push", train=TrainConfig(num_envs=32, batch_size=1024, utd=32.0, num_cycles=150,
                                                 warmup_steps=5000, eval_every=10, eval_episodes=50,
                                                 checkpoint_every=10, replay=ReplayConfig(size=200_000)))),
    "paper": ("The original's schedule: 50 episodes per cycle, 400 cycles (1M steps), UTD ≈ 102, batch 256.",
              RunConfig(task="DynamicSquareObstacles",
                   train=TrainConfig(num_envs=50, batch_size=256, utd=102.4, num_cycles=400,
                                     warmup_steps=10_000, eval_every=20, eval_episodes=100,
                                     checkpoint_every=20, replay=ReplayConfig(size=500_000)))),
    "gpu": ("Many envs, large batches (one GPU): 1024 envs, batch 4096, UTD 32, 20 cycles (1M steps). "
            "Push on an H100: test success 0.94 at 717k steps (131 s), 0.99 at 1M (183 s with compile).",
            RunConfig(task="Push", physics="mjx",
                 train=TrainConfig(num_envs=1024, batch_size=4096, utd=32.0, num_cycles=20,
                                   warmup_steps=10_000, eval_every=2, eval_episodes=100, checkpoint_every=5,
                                   replay=ReplayConfig(size=1_000_000, min_cycles=5),
                                   ddpg=DDPGConfig()))),
    "gpu-fast": ("The study's GPU schedule (mpchgg reproduce --preset gpu-fast, which sets the cycles per task): "
                 "256 envs, batch 4096, UTD 256 (800 updates per cycle), 20 cycles (256k steps). On an H100 "
                 "with HGG (training wall-clock in mpchgg reproduce, compiles included): DynamicSquareObstacles "
                 "1.00 test success at 10 cycles (12 cycles: 109 s), DynamicMixedObstacles 1.00 at 12 (20 "
                 "cycles: 111 s), "
                 "DynamicRectObstacles 0.92 at 14 (124 s), DynamicLiftedObstacles 0.79 at 28 (30 cycles: 235 s).",
                 RunConfig(task="DynamicSquareObstacles", physics="mjx", algo="hgg",
                      train=TrainConfig(num_envs=256, batch_size=4096, utd=256.0, num_cycles=20,
                                        warmup_steps=10_000, eval_every=2, eval_episodes=100, checkpoint_every=5,
                                        replay=ReplayConfig(size=1_000_000, min_cycles=5),
                                        ddpg=DDPGConfig()))),
}


def make_task_env(args: RunConfig):
    """The env of ``args.task`` with the learner's collision reward."""
    from mpchgg_jax.sweeps.learner import EnvFactory
    overrides = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    return EnvFactory(task=args.task, physics=args.physics)(overrides, args.train)


def run_dir_of(args: RunConfig) -> Path:
    return args.out / (args.run_name or f"{args.task.replace(':', '-')}-s{args.seed}")


def check_task(args: RunConfig) -> None:
    """RunError naming the task (or its episode length) when the env cannot be built: checked on
    the spec alone, so before any model is built or compiled."""
    from mpchgg_jax.sweeps.learner import EnvFactory
    overrides = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    try:
        EnvFactory(task=args.task, physics=args.physics).spec(overrides)
    except ValueError as e:
        raise RunError(str(e)) from None


# RunConfig fields that do not alter the run (where it is written, how it is shown, what to do with an
# earlier run), or that the checkpoint fingerprint covers in its own terms: the learner config
# (less its schedule), HGG's settings (when HGG runs) and the physics engine as resolved.
_NOT_RUN_SETTINGS = {"out", "run_name", "resume", "overwrite", "progress", "physics", "train", "hgg",
                     "total_env_steps",
                     # how many seeds share the program: each seed's own run is a one-seed run
                     "seeds",
                     # how the processes find each other; their count enters the settings in train_run
                     "distributed", "cluster"}


def run_settings(args: RunConfig) -> dict:
    """Every other RunConfig field (task, seed, algo, ...; a new field is covered as it is added): the
    settings a resume must keep, for the checkpoint fingerprint."""
    return {f.name: getattr(args, f.name) for f in dataclasses.fields(args) if f.name not in _NOT_RUN_SETTINGS}


def with_total_env_steps(args: RunConfig) -> RunConfig:
    """``args`` with ``total_env_steps`` turned into ``train.num_cycles`` (the fewest cycles of
    ``num_envs`` episodes that reach it) and cleared; ``args`` itself when it is None."""
    if args.total_env_steps is None:
        return args
    if isinstance(args.total_env_steps, bool) or not isinstance(args.total_env_steps, int) \
            or args.total_env_steps < 1:
        raise RunError(f"total_env_steps must be an integer >= 1, got {args.total_env_steps!r}")
    from mpchgg_jax.sweeps.learner import EnvFactory
    overrides = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    steps = EnvFactory(task=args.task, physics=args.physics).spec(overrides).episode_steps
    per_cycle = args.train.num_envs * steps
    cycles = -(-args.total_env_steps // per_cycle)
    return dataclasses.replace(args, total_env_steps=None, train=dataclasses.replace(args.train, num_cycles=cycles))


def build_trainer(args: RunConfig):
    """The task's env and the compiled-cycle Trainer these settings train (HGG's goal hook inside
    the cycle with ``--algo hgg``)."""
    from mpchgg_jax.rl.train import make_train

    env = make_task_env(args)
    hook = None
    if args.algo == "hgg":
        from mpchgg_jax.hgg.hook import hgg_goal_hook
        hook = hgg_goal_hook(env, args.hgg, args.train.num_envs, gamma=args.train.ddpg.gamma)
    if args.distributed:  # split over every process' devices (mpchgg_jax.runtime.distributed)
        from mpchgg_jax.runtime.distributed import global_mesh
        return make_train(env, args.train, goal_hook=hook, mesh=global_mesh())
    return make_train(env, args.train, goal_hook=hook)


def _join_process_group(args: RunConfig) -> None:
    """``--distributed``: join the process group (once per process) before JAX runs anything."""
    from mpchgg_jax.runtime import distributed as dist
    if args.hgg.matching == "scipy" and args.algo == "hgg":
        raise RunError("--distributed runs HGG's matching on the devices: use --hgg.matching hungarian "
                       "(scipy's solver runs on one host)")
    if not dist.is_initialized():
        try:
            dist.initialize(args.cluster)
        except dist.DistributedError as e:
            raise RunError(str(e)) from None


def _check_run_folder(args: RunConfig) -> tuple[Path, list[str]]:
    """The run folder of ``args`` and the earlier run's files in it; RunError where the folder
    cannot take the run (resume without checkpoints, a new run over an earlier one's files)."""
    run_dir = run_dir_of(args)
    ckpts = run_dir / "checkpoints"
    has_ckpts = ckpts.is_dir() and any(ckpts.iterdir())
    if args.resume and args.overwrite:
        raise RunError("--resume continues a run, --overwrite replaces it: pass one of them")
    if args.resume and not has_ckpts:
        raise RunError(f"nothing to resume: {ckpts} holds no checkpoint (start the run without --resume"
                         + (", with --overwrite to replace the earlier run's files)" if run_dir.is_dir() else ")"))
    from mpchgg_jax.rl.train import run_files
    earlier = ((["args.json"] if (run_dir / "args.json").exists() else [])
               + (run_files(run_dir) if run_dir.is_dir() else []))
    if not args.resume and earlier and not args.overwrite:
        if has_ckpts:
            raise RunError(f"{run_dir} already holds a run: continue it with --resume, pass another "
                             "--run-name / --out, or --overwrite to replace it")
        raise RunError(f"{run_dir} holds an earlier run's files ({', '.join(earlier)}) and no checkpoint "
                         "to resume: pass --overwrite to replace them, or another --run-name / --out")
    return run_dir, earlier


def _clear_run_folder(args: RunConfig, run_dir: Path, earlier: list[str], log) -> None:
    """--overwrite: delete the earlier run's files (process 0, after every process has looked)."""
    from mpchgg_jax.rl.train import remove_run_files
    from mpchgg_jax.runtime import distributed as dist
    dist.barrier("run:folder-checked")  # every process has looked before process 0 changes it
    if not args.resume and earlier and dist.is_main_process():
        remove_run_files(run_dir)
        (run_dir / "args.json").unlink(missing_ok=True)
        log(f"--overwrite: removed the earlier run's {', '.join(earlier)} from {run_dir}")


def _save_args(args: RunConfig, run_dir: Path) -> None:
    """The arguments the run was started with (kept on resume: config.json records what ran last),
    without the process group's addresses and ranks (each launch, and each process, has its own)."""
    from mpchgg_jax.rl.checkpoint import write_atomic
    from mpchgg_jax.runtime import distributed as dist
    if not (args.resume and (run_dir / "args.json").exists()) and dist.is_main_process():
        saved = dataclasses.asdict(dataclasses.replace(args, overwrite=False, cluster=DistributedConfig()))
        write_atomic(run_dir / "args.json", json.dumps(saved, indent=2, default=str))


def _describe(args: RunConfig, trainer, where: str) -> str:
    import jax
    return (f"task {args.task}: B={args.train.num_envs} envs × T={trainer.episode_steps} steps per cycle, "
            f"{trainer.updates_per_cycle} updates of batch {args.train.batch_size} per cycle "
            f"(UTD {trainer.utd:.2f}), buffer {trainer.capacity_episodes} episodes; {args.algo.upper()}; "
            f"device {jax.devices()[0].device_kind}; {where}")


def train_run(args: RunConfig, *, log=None, check_folder=None) -> tuple[Path, list[dict], float]:
    """Train (or, with ``args.resume``, continue) the run ``args`` sets into its run folder; returns
    (the run folder, the metrics rows, the seconds the training took). ``log``: called with a line
    per stage (default: silent); ``check_folder``: called with the run folder before the compile
    (say, to check it can be written). KeyboardInterrupt propagates once the logs and checkpoints
    are closed (a later ``resume=True`` continues from the last checkpoint)."""
    log = log or (lambda line: None)
    check_folder = check_folder or (lambda path: path.mkdir(parents=True, exist_ok=True))
    from mpchgg_jax.runtime import distributed as dist
    if args.distributed:
        _join_process_group(args)
        if not dist.is_main_process():
            log = lambda line: None
    import jax

    from mpchgg_jax.rl.checkpoint import CheckpointError
    from mpchgg_jax.rl.train import train

    if args.seeds:
        raise RunError("train_run trains one seed: train_seeds trains --seeds")
    run_dir, earlier = _check_run_folder(args)
    check_folder(run_dir)  # before the compile, which takes minutes
    _clear_run_folder(args, run_dir, earlier, log)
    try:
        trainer = build_trainer(args)
        log(_describe(args, trainer, f"run {run_dir}")
              + (f"; {jax.process_count()} processes, {jax.device_count()} devices" if args.distributed else ""))
        _save_args(args, run_dir)
        settings = run_settings(args)
        if jax.process_count() > 1:  # the buffer's split: a resume needs the same count
            settings["num_processes"] = jax.process_count()
        t0 = time.perf_counter()
        _, rows = train(trainer, jax.random.PRNGKey(args.seed), run_dir=run_dir, resume=args.resume,
                        progress=args.progress, meta={"task": args.task, "seed": args.seed, "algo": args.algo},
                        settings=settings)
    except CheckpointError as e:
        raise RunError(str(e)) from e
    except jax.errors.JaxRuntimeError as e:
        if args.distributed and jax.process_count() > 1:
            raise dist.lost_process_error(e) from e
        raise
    return run_dir, rows, time.perf_counter() - t0


def seed_runs(args: RunConfig) -> list[RunConfig]:
    """The one-seed runs of ``args.seeds``: seed s in <run-name or task>-s<s>, MJX for 'auto'."""
    base = args.run_name or args.task.replace(":", "-")
    point = args.task.split(":", 1)[0] == "Point"
    physics = "mjx" if args.physics == "auto" and not point else args.physics
    return [dataclasses.replace(args, seeds=(), seed=s, run_name=f"{base}-s{s}", physics=physics) for s in args.seeds]


def train_seeds(args: RunConfig, *, log=None, check_folder=None) -> tuple[list[Path], list[list[dict]], float]:
    """Train (or, with ``args.resume``, continue) the runs of ``args.seeds`` together, as one
    compiled program (:func:`mpchgg_jax.rl.multi.train_many`); returns their run folders, their
    metrics rows and the seconds the training took. ``log`` and ``check_folder`` as in
    :func:`train_run`."""
    log = log or (lambda line: None)
    check_folder = check_folder or (lambda path: path.mkdir(parents=True, exist_ok=True))
    if not args.seeds:
        raise RunError("train_seeds needs seeds (--seeds)")
    if len(set(args.seeds)) != len(args.seeds):
        raise RunError(f"--seeds names a seed twice: {list(args.seeds)}")
    if args.distributed:
        raise RunError("--seeds trains its runs in one process: drop --distributed")
    runs = seed_runs(args)
    if runs[0].physics == "native" and args.task.split(":", 1)[0] != "Point":
        raise RunError("--seeds vmaps the runs, which the native C physics cannot: use --physics mjx")
    folders = [_check_run_folder(r) for r in runs]  # every folder checked before any is changed
    for r, (run_dir, earlier) in zip(runs, folders, strict=True):
        check_folder(run_dir)
        _clear_run_folder(r, run_dir, earlier, log)
    import jax

    from mpchgg_jax.rl.checkpoint import CheckpointError
    from mpchgg_jax.rl.multi import train_many
    dirs = [d for d, _ in folders]
    try:
        trainer = build_trainer(runs[0])  # the seed never reaches the compiled program
        log(_describe(runs[0], trainer, f"{len(runs)} seeds in one program; runs {', '.join(map(str, dirs))}"))
        for r, d in zip(runs, dirs, strict=True):
            _save_args(r, d)
        t0 = time.perf_counter()
        _, rows = train_many(trainer, [jax.random.PRNGKey(r.seed) for r in runs], run_dirs=dirs,
                             resume=args.resume, progress=args.progress,
                             metas=[{"task": r.task, "seed": r.seed, "algo": r.algo} for r in runs],
                             settings=[run_settings(r) for r in runs])
    except CheckpointError as e:
        raise RunError(str(e)) from e
    except ValueError as e:
        if isinstance(e, RunError):
            raise
        raise RunError(str(e)) from e
    return dirs, rows, time.perf_counter() - t0
