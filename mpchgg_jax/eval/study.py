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

This module runs the study; its settings, what each planner's training and evaluation are made of,
and the checks of a study folder against them are in :mod:`mpchgg_jax.eval.study_settings`.
"""

from __future__ import annotations

import dataclasses
import json
import tarfile
import threading
import time
from pathlib import Path

from mpchgg_jax._checks import ensure_output_folder
from mpchgg_jax.eval.protocol import (
    CompiledEvaluation,
    EvaluationError,
    check_out,
    evaluate,
    expand_tasks,
    fingerprint,
    precompile,
)
from mpchgg_jax.eval.study_settings import (  # noqa: F401  (re-exported: the settings' names were this module's)
    _IGNORED_KEYS,
    GPU_FAST_CYCLES,
    StudyConfig,
    StudyError,
    _actors,
    _eta_tag,
    _eval_dir,
    _flat,
    check_existing_evaluation,
    check_existing_planner,
    check_settings,
    eval_config,
    train_config,
)
from mpchgg_jax.rl.checkpoint import write_atomic
from mpchgg_jax.runs import train_run


def _silent(line: str) -> None:
    del line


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
    merged, figures = _merge_evaluations(args, tasks, walls)
    notes = _notes(merged, walls)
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
        log(f"archive: {_pack(args, report_dir)}")
    log(f"report: {paths['markdown']}")
    return report_dir


def _merge_evaluations(args: StudyConfig, tasks: list[str], walls: dict) -> tuple[dict, list[tuple[Path, str]]]:
    """The finished evaluations of the study merged into one results dict (the study's settings and
    ``walls`` in its meta), and the default actor's episode pictures with their names in the report.
    Raises StudyError where the evaluations cannot be merged."""
    from mpchgg_jax.eval import report as R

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
    return merged, figures


def _notes(merged: dict, walls: dict) -> str:
    """The report's notes: the wall-clock per task and the success rates far from the paper's."""
    from mpchgg_jax.eval import report as R

    diffs = R.paper_differences(merged)
    rows = ["| task / planner | train (s) | evaluate (s) |", "|---|---|---|"]
    rows += [f"| {k} | {v['train_s'] if v['train_s'] is None else round(v['train_s'], 1)} | "
             f"{v['eval_s'] if v['eval_s'] is None else round(v['eval_s'], 1)} |" for k, v in walls.items()]
    return "\n".join(["## Wall-clock per task", "", *rows, "",
                      "## Success rates differing from the paper's by more than 0.1 (true-motion predictor)", "",
                      *([f"- {d}" for d in diffs] or ["- none"])])


def _pack(args: StudyConfig, report_dir: Path) -> Path:
    """Pack the report, the evaluations and each planner's policy export and metrics into
    ``reproduce.tar.gz`` in the study folder; returns its path."""
    archive = args.out / "reproduce.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(report_dir, arcname="report")
        tar.add(args.out / "eval", arcname="eval")
        for p in sorted((args.out / "train").glob("*/best_policy")):
            tar.add(p, arcname=f"planners/{p.parent.name}/best_policy")
        for p in sorted((args.out / "train").glob("*/metrics.csv")):
            tar.add(p, arcname=f"planners/{p.parent.name}/metrics.csv")
    return archive
