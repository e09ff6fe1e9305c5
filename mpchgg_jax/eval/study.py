"""The study: train the planners, evaluate HGG / MPC / MPC-HGG, merge one report folder.

:func:`run_study` is the whole paper study as a function (``mpchgg reproduce`` is its command line).
Per task and collision reward η (default −4 and −1) it trains a planner with the ``preset`` schedule
into ``out/train/<task>-eta<η>`` (its policy-only export ``best_policy/`` is what is evaluated: the
best checkpoint by test success), then evaluates into ``out/eval/<task>/eta<η>``: all methods for
the first η, the planner methods (hgg, mpc_hgg) for the others (MPC alone has no planner).

Everything is resumable per task: a finished training (``final_policy/``) or evaluation
(``results.json``) is skipped, an interrupted training is resumed from its checkpoint (its
``wall.json`` adds up the wall-clock of every segment), an interrupted evaluation from its finished
tasks. One made with other settings (another seed, schedule or evaluation protocol) stops the study
before any work with a :class:`StudyError` naming the differences. An evaluation is tied to the
planner's weights and the MPC actor's settings (their hashes are in its results.json): one whose
planner has changed since, or whose actor settings differ (new library defaults), is run again. At
the end the results of every task are merged into ``out/report`` (table next to the paper, bar
charts, episode pictures, wall-clock per task) and, with ``archive``, packed into
``out/reproduce.tar.gz``.

The training and the evaluation are the library's own :func:`mpchgg_jax.runs.train_run` and
:func:`mpchgg_jax.eval.protocol.evaluate`, called in-process; an evaluation compiles in a background
thread while its planner trains (``precompile``) through :func:`mpchgg_jax.eval.protocol.precompile`.
"""

from __future__ import annotations

import dataclasses
import json
import shlex
import tarfile
import threading
import time
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mpchgg_jax._checks import ensure_output_folder
from mpchgg_jax.envs.tasks import EvalTaskName
from mpchgg_jax.eval.protocol import (
    CompiledEvaluation,
    EvalConfig,
    EvaluationError,
    check_out,
    evaluate,
    expand_tasks,
    fingerprint,
    precompile,
)
from mpchgg_jax.rl.checkpoint import write_atomic
from mpchgg_jax.runs import PRESETS, RunConfig, check_task, train_run


class StudyError(ValueError):
    """A study that cannot run as set (a bad η list or training argument, a study folder holding
    planners or evaluations made with other settings); the message says what to change."""


def _silent(line: str) -> None:
    del line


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


def train_task(args: StudyConfig, task: str, eta: float, *, log=_silent) -> tuple[Path, float]:
    """Train (or resume, or skip) one planner; returns its run folder and the wall-clock spent now.
    KeyboardInterrupt propagates once the segment is recorded (a rerun resumes the training)."""
    from mpchgg_jax.rl.train import summarise

    name, config = train_config(args, task, eta)
    run_dir = args.out / "train" / name
    if (run_dir / "final_policy" / "policy.json").is_file():
        log(f"[reproduce] {name}: trained already, skipping")
        return run_dir, 0.0
    resume = (run_dir / "checkpoints").is_dir() and any((run_dir / "checkpoints").iterdir())
    # a planner folder of this study's own that holds files but no checkpoint yet (its training
    # stopped before the first one) starts again from scratch
    restart = not resume and run_dir.is_dir() and any(run_dir.iterdir())
    config = dataclasses.replace(config, resume=resume, overwrite=restart)
    log(f"[reproduce] train {name}" + (" --resume (from its last checkpoint)" if resume else
                                          " --overwrite (it stopped before its first checkpoint)" if restart else ""))
    t0 = time.perf_counter()
    finished = False
    try:
        _, rows, _ = train_run(config, log=log, check_folder=lambda path: ensure_output_folder(path, "out"))
        finished = True
        log(summarise(rows))
    finally:
        wall = time.perf_counter() - t0
        if run_dir.is_dir():
            _add_segment(run_dir / "wall.json", wall, resume, finished)
    return run_dir, wall



def _add_segment(path: Path, wall: float, resumed: bool, finished: bool) -> None:
    """Record one training segment in wall.json: ``segments`` (each one's wall-clock, whether it
    resumed and whether it ran to its end) and ``train_s``, their total. A fresh start begins a new
    list; a resume adds to the one there."""
    segments = []
    if resumed:
        try:
            segments = list(json.loads(path.read_text())["segments"])
        except (OSError, ValueError, KeyError, TypeError):
            segments = []  # none recorded (or an older file): this segment starts the list
    segments.append({"train_s": wall, "resumed": resumed, "finished": finished})
    write_atomic(path, json.dumps({"train_s": sum(s["train_s"] for s in segments), "segments": segments}))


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


class Precompiling:
    """An evaluation compiling in a background thread (:func:`start_precompile`)."""

    def __init__(self, work):
        self.compiled: CompiledEvaluation | None = None

        def target():
            self.compiled = work()

        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def result(self) -> CompiledEvaluation | None:
        """Wait for the compile; its programs, or None where it failed."""
        self.thread.join()
        return self.compiled


def start_precompile(args: StudyConfig, task: str, eta: float, first: bool, *, log=_silent) -> Precompiling | None:
    """Compile the evaluation of (task, η) in a daemon thread with an untrained planner of the
    architecture the training will export (see ``StudyConfig.precompile``); None when there is nothing to do."""
    import jax

    from mpchgg_jax.eval import policies as P

    wanted = args.precompile == "on" or (args.precompile == "auto" and jax.default_backend() != "cpu")
    if not wanted or (_eval_dir(args, task, eta) / "results.json").is_file():
        return None
    # Settings errors are not caught: check_settings has passed these already, so one here is a bug.
    name, train = train_config(args, task, eta)
    eval_args = eval_config(args, task, eta, args.out / "train" / name, first)
    if eval_args is None:
        return None
    ddpg_config = train.train.ddpg
    obs = P.make_eval_env(task, "hgg", clock_s=args.clock_s, physics=args.physics).observation_size
    planner = P.random_planner(jax.random.key(0), obs, config=ddpg_config)

    def work():
        t0 = time.perf_counter()
        try:
            compiled = precompile(eval_args, {task: planner}, {task: ddpg_config})
        except Exception as e:  # noqa: BLE001  (an optimisation only: the evaluation compiles itself)
            log(f"[reproduce] precompile of {task} failed ({type(e).__name__}: {e}); the evaluation will "
                  "compile instead")
            return None
        log(f"[reproduce] precompiled {task} evaluation in the background: "
              + ", ".join(f"{k.split('/')[-1]} {v:.1f}s" for k, v in compiled.seconds.items())
              + f" ({time.perf_counter() - t0:.1f}s)")
        return compiled

    return Precompiling(work)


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


def _saved_fingerprint(path: Path):
    try:
        return json.loads(path.read_text())["meta"]["fingerprint"]
    except (OSError, ValueError, KeyError, TypeError):
        return None


def evaluate_task(args: StudyConfig, task: str, eta: float, run_dir: Path, first: bool,
                  compiled: CompiledEvaluation | None = None, *, log=_silent,
                  argv: list[str] | None = None, actor: str = "default") -> tuple[Path, float]:
    """Evaluate one planner (on ``compiled``'s programs where given), or skip an evaluation of these
    very weights and settings; one of other weights or actor settings (a retrained planner, new
    library defaults) is run again."""
    from mpchgg_jax.eval import report as R

    eval_dir = _eval_dir(args, task, eta, actor)
    config = eval_config(args, task, eta, run_dir, first, actor)
    if config is None:
        return eval_dir, 0.0
    if (eval_dir / "results.json").is_file() or (eval_dir / "tasks").is_dir():
        fp = fingerprint(config)
        try:
            check_out(config, fp)  # an interrupted evaluation of the same: resumed
            resumable, why = True, "made with other planner weights or actor settings"
        except EvaluationError as e:
            resumable, why = False, str(e)
        finished = (eval_dir / "results.json").is_file()
        if finished and resumable and _saved_fingerprint(eval_dir / "results.json") == fp:
            log(f"[reproduce] {eval_dir}: evaluated already, skipping")
            return eval_dir, 0.0
        if finished or not resumable:
            log(f"[reproduce] {eval_dir}: {why}; evaluating again")
            config = dataclasses.replace(config, overwrite=True)
    log(f"[reproduce] evaluate {task} η={eta:g} ({actor} actor): {', '.join(config.methods)} into {eval_dir}")
    ensure_output_folder(eval_dir, "out")
    t0 = time.perf_counter()
    results, episodes = evaluate(config, compiled=compiled, log=log, argv=argv)
    R.write_report(eval_dir, results, episodes, figures=config.figures)
    log(R.markdown_table(results))
    return eval_dir, time.perf_counter() - t0


def _wall(path: Path, key: str) -> float | None:
    try:
        return float(json.loads(path.read_text())[key])
    except (OSError, KeyError, ValueError):
        return None


def run_study(args: StudyConfig, *, log=_silent, argv: list[str] | None = None) -> Path:
    """Train, evaluate and report the study ``args`` sets; returns its report folder.

    ``log``: called with each progress line (default: silent); ``argv``: the command line to record
    in each evaluation's results (None for a library call). Raises :class:`StudyError` (or the
    library's other ValueErrors) for settings that cannot run, before any training;
    KeyboardInterrupt propagates (a rerun with the same settings continues where it stopped)."""
    from mpchgg_jax.eval import report as R
    from mpchgg_jax.runtime import compile_cache as compile_cache

    tasks = expand_tasks(args.tasks)
    check_settings(args, tasks)
    ensure_output_folder(args.out, "out")
    compile_cache.enable()
    walls = {}
    for task in tasks:
        for i, eta in enumerate(args.etas):
            # Each planner's evaluation compiles while it trains (later η's skip the MPC baseline, so
            # their MPC-family batch, and program, differ from the first's).
            background = start_precompile(args, task, eta, first=i == 0, log=log)
            run_dir, t_train = train_task(args, task, eta, log=log)
            # its compiles are the evaluation's; waiting costs what compiling would
            compiled = background.result() if background is not None else None
            eval_dir, t_eval = evaluate_task(args, task, eta, run_dir, first=i == 0, compiled=compiled, log=log,
                                             argv=argv)
            if t_eval:
                write_atomic(eval_dir / "wall.json", json.dumps({"eval_s": t_eval}))
            walls[f"{task} η={eta:g}"] = {"train_s": _wall(run_dir / "wall.json", "train_s"),
                                          "eval_s": _wall(eval_dir / "wall.json", "eval_s")}
            for actor in _actors(args)[1:]:
                other_dir, t_other = evaluate_task(args, task, eta, run_dir, first=i == 0, log=log, argv=argv,
                                                   actor=actor)
                if t_other:
                    write_atomic(other_dir / "wall.json", json.dumps({"eval_s": t_other}))
    results, sources, figures = [], [], []
    for task in tasks:
        for eta, actor in ((eta, actor) for eta in args.etas for actor in _actors(args)):
            d = _eval_dir(args, task, eta, actor)
            if not (d / "results.json").is_file():
                continue
            results.append(R.load_results(d / "results.json"))
            sources.append(str(d / "results.json"))
            if actor == "default":
                # every planner's episode picture, named with its η (mpchgg evaluate names it by task only)
                figures += [(p, f"{p.stem}_{_eta_tag(eta)}{p.suffix}") for p in sorted(d.glob("episode_*.png"))]
    try:
        merged = R.merge_results(results, sources=sources)
    except ValueError as e:
        raise StudyError(f"cannot merge the evaluations: {e}") from None
    merged["meta"].update({"study": dataclasses.asdict(args) | {"out": str(args.out)}, "wall_clock": walls})
    diffs = R.paper_differences(merged)
    rows = ["| task / planner | train (s) | evaluate (s) |", "|---|---|---|"]
    rows += [f"| {k} | {v['train_s'] if v['train_s'] is None else round(v['train_s'], 1)} | "
             f"{v['eval_s'] if v['eval_s'] is None else round(v['eval_s'], 1)} |" for k, v in walls.items()]
    notes = "\n".join(["## Wall-clock per task", "", *rows, "",
                       "## Success rates differing from the paper's by more than 0.1 (true-motion predictor)", "",
                       *([f"- {d}" for d in diffs] or ["- none"])])
    report_dir = args.out / "report"
    # Episode pictures come from the per-task evaluation folders (records are not kept in JSON).
    named = []
    for f, name in figures:
        dst = report_dir / name
        report_dir.mkdir(parents=True, exist_ok=True)
        dst.write_bytes(f.read_bytes())
        named.append(dst)
    paths = R.write_report(report_dir, merged, None, extra_figures=named, notes=notes)
    log(R.markdown_table(merged))
    log(notes)
    if args.archive:
        archive = args.out / "reproduce.tar.gz"
        with tarfile.open(archive, "w:gz") as tar:
            tar.add(report_dir, arcname="report")
            tar.add(args.out / "eval", arcname="eval")
            for p in sorted((args.out / "train").glob("*/best_policy")):
                tar.add(p, arcname=f"planners/{p.parent.name}/best_policy")
            for p in sorted((args.out / "train").glob("*/metrics.csv")):
                tar.add(p, arcname=f"planners/{p.parent.name}/metrics.csv")
        log(f"archive: {archive}")
    log(f"report: {paths['markdown']}")
    return report_dir


