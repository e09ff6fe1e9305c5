"""The settings of the study (:mod:`mpchgg_jax.eval.study`) and their checks.

:class:`StudyConfig` holds what ``mpchgg reproduce`` takes; :func:`train_config` and
:func:`eval_config` turn it into the training and evaluation settings of each planner (task, η),
and the study's folders follow from it. :func:`check_settings` parses all of them before the first
training, and checks that a planner or evaluation already in the study folder was made with the
same ones (:func:`check_existing_planner`, :func:`check_existing_evaluation`): a study that cannot
run, or would report other work under these settings, stops at once with a :class:`StudyError`.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mpchgg_jax.envs.tasks import EvalTaskName
from mpchgg_jax.eval.protocol import EvalConfig
from mpchgg_jax.runs import PRESETS, RunConfig, check_task


class StudyError(ValueError):
    """A study that cannot run as set (a bad η list or training argument, a study folder holding
    planners or evaluations made with other settings); the message says what to change."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class StudyConfig:
    """The study's settings; the training schedule comes from a training preset (``runs.PRESETS``)."""

    tasks: Annotated[tuple[EvalTaskName, ...], tyro.conf.arg(aliases=("--task",))] = ("all",)
    """Tasks ('all' = the four paper tasks; 'Point:<task>' for CPU smoke runs); --task is the same flag."""
    etas: tuple[float, ...] = (-4.0, -1.0)
    """Collision rewards η of the planners (−1 reproduces the original's effective reward)."""
    preset: Literal["paper", "cpu", "gpu", "gpu-fast"] = "paper"
    """mpchgg train preset (the paper's schedule by default; 'gpu-fast' is the one-GPU study's, with
    its training cycles set per task (GPU_FAST_CYCLES: Square 12, Mixed 20, Rect 18, Lifted 30):
    2–4 min of training and 10–16 s of evaluation per task on an H100)."""
    algo: Literal["her", "hgg"] = "hgg"
    """Planner learner: 'hgg' (DDPG + HER + HGG goal selection, the paper's planner) or plain 'her'."""
    train_args: str = ""
    """Extra mpchgg train arguments in one string, e.g. --train-args="--num-cycles 100 --num-envs 512"."""
    seed: int = 0
    """Training seed; evaluation seed of run 0."""
    methods: tuple[Literal["hgg", "mpc", "mpc_hgg"], ...] = ("hgg", "mpc", "mpc_hgg")
    """Methods evaluated."""
    episodes: Annotated[int, tyro.conf.arg(aliases=("--eval-episodes",))] = 200
    """Evaluation episodes per run; --eval-episodes is the same flag."""
    runs: int = 3
    """Evaluation runs per method."""
    tolerances: tuple[int, ...] = (0, 1, 2)
    """Collision-event tolerances N."""
    predictor: tuple[Literal["true", "constant_velocity"], ...] = ("true", "constant_velocity")
    """MPC obstacle predictors."""
    clock_s: float = 2.4
    """Evaluation episode length, s."""
    physics: Literal["auto", "mjx", "native"] = "auto"
    """Env physics for training and evaluation."""
    out: Path = Path("runs/reproduce")
    """Study folder (train/, eval/, report/, reproduce.tar.gz)."""
    archive: bool = True
    """Pack report/, eval/ and the planners' policy exports into one archive."""
    paper_actor: bool = False
    """Also evaluate MPC-HGG (and MPC) with the paper's actor, Algorithm 2 as written
    (``mpchgg evaluate --actor paper``), into eval/<task>/eta<η>-paper-actor: the report then has a
    'paper-actor' row beside each planner's default-actor row."""
    precompile: Literal["auto", "on", "off"] = "auto"
    """Compile each planner's evaluation programs in a background thread while it trains, with an
    untrained planner of the same architecture. The planner's weights are an argument of those
    programs, so the evaluation of the trained planner then runs on them instead of compiling its
    own. 'auto': on where training runs on an accelerator, whose host cores are then idle; off on a
    CPU, where the compile competes with the training for the same cores (measured on 2 cores:
    66 s against 58 s for a small study)."""


def _eta_tag(eta: float) -> str:
    return f"eta{eta:g}"


# Training cycles per task on the gpu-fast schedule (256 envs × 50 steps per cycle, UTD 256), from
# the H100 runs of that schedule (docs/benchmarks.md, "The same schedule on an H100"): each task
# trained and evaluated in 126–258 s. Rect's 18 cycles come from the CPU, where MPC-HGG went 0.987 ->
# 0.992 from 14 to 18 (within noise, for ~25 s more on the GPU); Lifted's planner needs about 28
# cycles (358k steps; MPC-HGG 0.64 at 22 on the CPU). --train-args="--num-cycles N" overrides.
GPU_FAST_CYCLES = {"DynamicSquareObstacles": 12, "DynamicMixedObstacles": 20, "DynamicRectObstacles": 18,
                   "DynamicLiftedObstacles": 30}


def train_config(args: StudyConfig, task: str, eta: float) -> tuple[str, RunConfig]:
    """The name and settings of planner (task, η): the ``--preset`` schedule (with gpu-fast's cycles
    per task), the study's task, learner, seed, η, physics and folder, then ``--train-args`` over
    them. Raises ValueError (or the parser's error) for settings that cannot run."""
    name = f"{task.replace(':', '-')}-{_eta_tag(eta)}"
    base = PRESETS[args.preset][1]
    schedule = ({"num_cycles": GPU_FAST_CYCLES[task]}
                if args.preset == "gpu-fast" and task in GPU_FAST_CYCLES else {})
    train = dataclasses.replace(base.train, ddpg=dataclasses.replace(base.train.ddpg, eta=eta), **schedule)
    config = dataclasses.replace(base, task=task, algo=args.algo, seed=args.seed, out=args.out / "train",
                                 run_name=name, physics=args.physics, progress=False, train=train)
    if args.train_args.strip():
        try:
            config = tyro.cli(RunConfig, default=config, args=shlex.split(args.train_args), prog="--train-args",
                              description="train settings of every planner")
        except SystemExit as e:  # tyro's own parse error (it has shown why on stderr)
            raise StudyError(f"train_args {args.train_args!r}: not valid training flags (see mpchgg train "
                             "--help)") from e
    return name, config


def _eval_dir(args: StudyConfig, task: str, eta: float, actor: str = "default") -> Path:
    tag = _eta_tag(eta) + ("" if actor == "default" else f"-{actor}-actor")
    return args.out / "eval" / task.replace(":", "-") / tag


def eval_config(args: StudyConfig, task: str, eta: float, run_dir: Path, first: bool,
                actor: str = "default") -> EvalConfig | None:
    """The evaluation settings of planner (task, η) from ``run_dir`` with the MPC ``actor``'s rules
    (None when there is nothing to evaluate: MPC alone has no planner, and only the first η runs
    it; HGG alone has no actor, so only the default actor's evaluation runs it). Raises ValueError
    for settings that cannot run."""
    methods = list(args.methods) if first else [m for m in args.methods if m != "mpc"]
    if actor != "default":
        methods = [m for m in methods if m != "hgg"]
    if not methods:
        return None
    variant = f"eta={eta:g}" + ("" if actor == "default" else f" {actor}-actor")
    return EvalConfig(tasks=(task,), methods=tuple(methods), predictor=tuple(args.predictor),
                      tolerances=tuple(args.tolerances), episodes=args.episodes, runs=args.runs, seed=args.seed,
                      checkpoint=str(run_dir), variant=variant, clock_s=args.clock_s, physics=args.physics,
                      actor=actor, out=_eval_dir(args, task, eta, actor))


def _actors(args: StudyConfig) -> tuple[str, ...]:
    return ("default", "paper") if args.paper_actor else ("default",)


# Keys of a planner's saved args.json that may differ from this study's without changing the planner.
_IGNORED_KEYS = {"out", "run_name", "resume", "overwrite", "progress"}


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out |= _flat(v, f"{prefix}{k}.")
        else:
            out[f"{prefix}{k}"] = v
    return out


def check_existing_planner(name: str, run_dir: Path, wanted) -> None:
    """A planner already in the study folder (finished, to be skipped, or interrupted, to be resumed)
    must have been started with the settings this study would train it with, or the study would
    silently report another planner (say, another --seed) under these settings. Raises StudyError
    naming each difference; an interrupted run may differ in its cycle count (a resume extends it)."""
    saved_file = run_dir / "args.json"
    if not saved_file.is_file():
        return
    try:
        saved = _flat(json.loads(saved_file.read_text()))
    except (OSError, ValueError) as e:
        raise StudyError(f"planner {name}: cannot read {saved_file} ({e}); move the folder away or "
                         "pass another --out") from None
    now = _flat(json.loads(json.dumps(dataclasses.asdict(wanted), default=str)))
    ignored = _IGNORED_KEYS | ({"train.num_cycles"} if not (run_dir / "final_policy" / "policy.json").is_file()
                               else set())
    diffs = [f"{k}: {saved.get(k, '(unset)')!r} there, {now.get(k, '(unset)')!r} here"
             for k in sorted(set(saved) | set(now)) if k not in ignored and saved.get(k) != now.get(k)]
    if diffs:
        raise StudyError(f"planner {name} in {run_dir} was trained with other settings than this study's "
                         f"({'; '.join(diffs)}); pass another --out, or the same settings as before")


def check_existing_evaluation(name: str, eval_dir: Path, wanted) -> None:
    """An evaluation already in the study folder (to be skipped) must have run this study's protocol
    (episodes, runs, seed, clock, physics, methods, predictors, tolerances); raises StudyError naming
    each difference. The planner's weights and the actor's settings are compared once the planner
    is trained (:func:`evaluate_task`): an evaluation of other ones is run again."""
    path = eval_dir / "results.json"
    if not path.is_file():  # an interrupted evaluation: its finished tasks hold its settings
        path = next(iter(sorted((eval_dir / "tasks").glob("*.json"))), None) if (eval_dir / "tasks").is_dir() else None
        if path is None:
            return
    try:
        done = json.loads(path.read_text())
        if "settings" in done and "meta" not in done:
            done = {"meta": done["settings"] | {"predictors": done["settings"]["predictor"]},
                    "tolerances": done["settings"]["tolerances"]}
        meta = done["meta"]
        there = {"episodes": meta["episodes"], "runs": meta["runs"], "seed": meta["seed"],
                 "clock_s": meta["clock_s"], "physics": meta["physics"], "methods": sorted(meta["methods"]),
                 "predictors": sorted(meta["predictors"]), "tolerances": list(done["tolerances"])}
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise StudyError(f"planner {name}: cannot read {path} ({type(e).__name__}: {e}); move it away "
                         "or pass another --out") from None
    here = {"episodes": wanted.episodes, "runs": wanted.runs, "seed": wanted.seed, "clock_s": wanted.clock_s,
            "physics": wanted.physics, "methods": sorted(wanted.methods), "predictors": sorted(wanted.predictor),
            "tolerances": list(wanted.tolerances)}
    diffs = [f"{k}: {there[k]!r} there, {here[k]!r} here" for k in here if there[k] != here[k]]
    if diffs:
        raise StudyError(f"the evaluation of planner {name} in {eval_dir} ran another protocol than this "
                         f"study's ({'; '.join(diffs)}); pass another --out, or the same settings as before")


def check_settings(args: StudyConfig, tasks: list[str]) -> None:
    """Parse `mpchgg train`'s and `mpchgg evaluate`'s arguments of every (task, η), as the study will pass them,
    before the first training: a bad η, --train-args or evaluation setting then fails at once
    instead of after hours of training; so does a planner or evaluation already in ``--out`` that
    was made with other settings (it would be skipped). Raises StudyError naming the planner."""
    tags = [_eta_tag(eta) for eta in args.etas]
    if len(set(tags)) != len(tags):
        raise StudyError(f"--etas {' '.join(f'{e:g}' for e in args.etas)} names a planner twice")
    for task in tasks:
        for i, eta in enumerate(args.etas):
            name = f"{task.replace(':', '-')}-{_eta_tag(eta)}"
            try:
                name, train = train_config(args, task, eta)
                check_task(train)
                evaluations = {actor: eval_config(args, task, eta, args.out / "train" / name, first=i == 0,
                                                  actor=actor) for actor in _actors(args)}
            except ValueError as e:
                raise StudyError(f"planner {name}: {e}") from None
            check_existing_planner(name, args.out / "train" / name, train)
            for actor, evaluation in evaluations.items():
                if evaluation is not None:
                    check_existing_evaluation(name, _eval_dir(args, task, eta, actor), evaluation)
