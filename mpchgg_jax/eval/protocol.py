"""The evaluation protocol: HGG, MPC and MPC-HGG on the same episodes, with every tolerance N.

:func:`evaluate` runs an :class:`EvalConfig` and returns its results (``mpchgg_jax.eval.report``'s
format) and the episodes for the figures; it writes nothing unless ``EvalConfig.out`` is set.
:func:`precompile` compiles an evaluation's programs ahead (say, while its planner trains) into a
:class:`CompiledEvaluation` for a later :func:`evaluate`. ``mpchgg evaluate`` is its command line.
Settings that cannot run raise :class:`EvaluationError` (a ValueError) with the message. The
settings (:class:`EvalConfig`) live in :mod:`mpchgg_jax.eval.settings`.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import platform
import time
from pathlib import Path

from mpchgg_jax.eval.settings import (
    EvalConfig,
    EvaluationError,
    actor_overrides,
    expand_tasks,
    nonfinite_warning,
)


def _planners(args: EvalConfig, tasks: list[str]) -> tuple[dict, dict]:
    """(task -> planner, task -> its DDPGConfig); fails before any rollout when a checkpoint is
    missing or does not fit."""
    from mpchgg_jax.eval import policies as P
    need = [m for m in args.methods if m in ("hgg", "mpc_hgg")]
    if not need:
        return {}, {}
    planners, configs = {}, {}
    for task in tasks:
        if args.checkpoint is None:
            raise EvaluationError(f"methods {need} need a trained planner: pass --checkpoint (a policy export or a run "
                             f"folder, '{{task}}' is filled in); {P._train_hint(task)}")
        env = P.make_eval_env(task, need[0], clock_s=args.clock_s, physics=args.physics)
        try:
            planners[task], loaded = P.load_planner(args.checkpoint, task, env.observation_size)
        except (FileNotFoundError, ValueError) as e:
            raise EvaluationError(f"{e}") from e
        configs[task] = loaded.config
    return planners, configs


def _actor_config(env, actor_kw: dict, mpc_kw: dict):
    """The MPC actor of an env at its control rate, with the command line's overrides."""
    from mpchgg_jax.eval import policies as P
    try:
        return P.default_actor_config(env.spec, env.spec.control_dt, actor_overrides=actor_kw, **mpc_kw)
    except ValueError as e:
        raise EvaluationError(f"{e}") from e


# Settings that do not change a result: where it goes, the pictures, how episodes are batched, and
# where the planner is read from (its weights are hashed instead).
_NOT_IN_FINGERPRINT = ("out", "figures", "max_batch", "overwrite", "checkpoint")


def _sha256(*blobs: bytes) -> str:
    h = hashlib.sha256()
    for b in blobs:
        h.update(hashlib.sha256(b).digest())
    return h.hexdigest()


def fingerprint(args: EvalConfig) -> dict:
    """What an evaluation of ``args`` computes, as JSON values: ``{"settings": ..., "tasks": {task:
    {"planner_sha256", "settings_sha256", "physics"}}}``. ``planner_sha256`` hashes the bytes of
    the planner export that will be evaluated (weights and their policy.json; None without a planner
    method); ``settings_sha256`` hashes the protocol settings with the task's resolved MPC actor
    (library defaults included) and physics. Builds each task's env (no compile) and reads the
    checkpoints; raises EvaluationError for a missing or bad one, as the evaluation would."""
    from mpchgg_jax.eval import policies as P
    settings = {k: v for k, v in dataclasses.asdict(args).items() if k not in _NOT_IN_FINGERPRINT}
    settings = json.loads(json.dumps(settings, default=str))
    actor_kw, mpc_kw = actor_overrides(args)
    mpc_family = [m for m in args.methods if m != "hgg"]
    tasks = {}
    for task in expand_tasks(args.tasks):
        env = P.make_eval_env(task, (mpc_family or ["hgg"])[0], clock_s=args.clock_s, physics=args.physics)
        actor = dataclasses.asdict(_actor_config(env, actor_kw, mpc_kw)) if mpc_family else None
        planner = None
        if any(m in ("hgg", "mpc_hgg") for m in args.methods):
            if args.checkpoint is None:
                raise EvaluationError(f"methods {args.methods} need a trained planner: pass --checkpoint")
            try:
                directory = P.resolve_policy_dir(args.checkpoint, task)
                planner = _sha256(*(p.read_bytes() for p in sorted(directory.iterdir())
                                    if p.is_file() and not p.name.endswith(".tmp")))
            except (FileNotFoundError, OSError) as e:
                raise EvaluationError(f"{e}") from e
        physics = getattr(env, "physics_name", None)
        blob = json.dumps({"settings": settings, "actor": actor, "physics": physics}, sort_keys=True, default=str)
        tasks[task] = {"planner_sha256": planner, "settings_sha256": _sha256(blob.encode()), "physics": physics}
    return {"settings": settings, "tasks": tasks}


def _task_file(out: Path, task: str) -> Path:
    return out / "tasks" / (task.replace(":", "-") + ".json")



def _differences(saved: dict, now: dict, prefix: str = "") -> list[str]:
    out = []
    for k in sorted(set(saved) | set(now)):
        a, b = saved.get(k, "(unset)"), now.get(k, "(unset)")
        if isinstance(a, dict) and isinstance(b, dict):
            out += _differences(a, b, f"{prefix}{k}.")
        elif a != b:
            out.append(f"{prefix}{k}: {a!r} there, {b!r} here")
    return out


def check_out(args: EvalConfig, fp: dict) -> dict[str, dict]:
    """The tasks of ``args.out`` that an earlier run of this same evaluation finished (task -> its
    saved results), to be read back instead of run. Raises EvaluationError when
    ``args.out`` holds an evaluation of other settings (or one without its per-task results), unless
    ``args.overwrite``, which drops them. Without ``args.out``: none."""
    if args.out is None:
        return {}
    out = Path(args.out)
    saved = sorted((out / "tasks").glob("*.json")) if (out / "tasks").is_dir() else []
    if args.overwrite:  # the old results go now, so that an interrupted new run resumes cleanly
        for p in saved:
            p.unlink()
            p.with_suffix(".npz").unlink(missing_ok=True)
        for name in ("results.json", "results.md"):
            (out / name).unlink(missing_ok=True)
        return {}
    done, diffs = {}, []
    for p in saved:
        try:
            rec = json.loads(p.read_text())
            task = rec["task"]
            there = {"settings": rec["settings"], "task": rec["fingerprint"]}
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise EvaluationError(f"--out {out} holds an unreadable task result {p} ({type(e).__name__}: {e}); "
                             "pass --overwrite to replace it, or another --out") from None
        here = {"settings": fp["settings"], "task": fp["tasks"].get(task, "(not evaluated here)")}
        diff = _differences(there, here)
        if diff:
            diffs.append(f"{task}: {'; '.join(diff)}")
        else:
            done[task] = rec
    if diffs:
        raise EvaluationError(f"--out {out} holds an evaluation with other settings ({' | '.join(diffs)}); "
                         "pass --overwrite to replace it, or another --out")
    if (out / "results.json").exists() and set(done) != set(fp["tasks"]):
        raise EvaluationError(f"--out {out} holds the results of another evaluation (results.json without "
                         "this evaluation's per-task results); pass --overwrite to replace it, or another --out")
    return done


def _save_task(out: Path, task: str, fp: dict, entries: list, actor, wall_s: float, figure) -> None:
    """One finished task's results (and its figure's episodes), each file written atomically; the
    JSON last, so that its presence means the task is complete."""
    import numpy as np

    from mpchgg_jax.rl.checkpoint import write_atomic
    path = _task_file(out, task)
    path.parent.mkdir(parents=True, exist_ok=True)
    title = None
    if figure is not None:
        import io
        _, record, title = figure
        buf = io.BytesIO()
        np.savez(buf, **{f.name: np.asarray(getattr(record, f.name)) for f in dataclasses.fields(record)
                         if getattr(record, f.name) is not None})
        write_atomic(path.with_suffix(".npz"), buf.getvalue())
    rec = {"task": task, "settings": fp["settings"], "fingerprint": fp["tasks"][task], "entries": entries,
           "actor": actor, "wall_s": wall_s, "figure_title": title}
    write_atomic(path, json.dumps(rec).encode())


def _load_figure(out: Path, task: str, rec: dict, spec):
    import numpy as np

    from mpchgg_jax.eval.policies import EpisodeRecord
    path = _task_file(out, task).with_suffix(".npz")
    if rec.get("figure_title") is None or not path.is_file():
        return None
    with np.load(path) as z:
        return spec, EpisodeRecord(**{k: z[k] for k in z.files}), rec["figure_title"]


class CompiledEvaluation:
    """Programs compiled ahead by :func:`precompile`, for one later :func:`evaluate` in this process
    (``evaluate(config, compiled=...)``). Keyed by everything that shapes a group's program: the
    task, the group, the settings and the planner's architecture (its DDPGConfig; the weights are an
    argument). JAX's persistent cache cannot stand in for this within one process: tracing the same
    rollout again after other programs (the training's) can outline its jnp.where calls differently,
    so the second lowering's text, and cache key, differ."""

    def __init__(self):
        self.programs: dict = {}
        self.seconds: dict[str, float] = {}
        """Compile seconds per 'task/group'."""

    def take(self, key):
        """The program of ``key`` (once: it is removed), or None."""
        return self.programs.pop(key, None)


def _precompiled_key(args: EvalConfig, task: str, group: str, planner_config) -> tuple:
    return (task, group, tuple(args.methods), tuple(args.predictor), args.episodes, args.runs, args.max_batch,
            args.clock_s, args.physics, repr(actor_overrides(args)), planner_config)


def _groups(args: EvalConfig, task: str, planners: dict, actor_kw: dict, mpc_kw: dict):
    """Yield one task's compile groups: (group, jobs, env, runner, per_call, cells, inputs, actor summary).

    HGG runs alone at 25 Hz; the MPC methods share one compiled runner at 100 Hz (MPCMode as data).
    Every (method, predictor, run) of a group is one group of episodes of a batched call.
    """
    import jax

    from mpchgg_jax.eval import policies as P

    groups = {"hgg": [("hgg", "true")] if "hgg" in args.methods else [],
              "mpc": [(m, p) for m in ("mpc", "mpc_hgg") if m in args.methods for p in args.predictor]}
    for group, jobs in groups.items():
        if not jobs:
            continue
        env = P.make_eval_env(task, jobs[0][0], clock_s=args.clock_s, physics=args.physics)
        summary = None
        if group == "hgg":
            policy = P.make_policy("hgg", env.spec, planner=planners[task], control_dt=env.spec.control_dt)
        else:
            actor_config = _actor_config(env, actor_kw, mpc_kw)
            summary = P.actor_summary(actor_config)
            policy = P.make_mpc_family(env.spec, planner=planners.get(task), control_dt=env.spec.control_dt,
                                       actor_config=actor_config)
        cells = [(j, r) for j in range(len(jobs)) for r in range(args.runs)]
        per_call = min(len(cells), max(1, args.max_batch // args.episodes))
        run = P.make_episode_runner(env, policy, args.episodes, num_groups=per_call)

        def inputs(chunk, group=group, jobs=jobs, per_call=per_call):
            chunk = chunk + [chunk[-1]] * (per_call - len(chunk))  # pad the last call (results dropped)
            keys = jax.numpy.stack([jax.random.fold_in(jax.random.key(args.seed), r) for _, r in chunk])
            if group == "hgg":
                return keys, None
            modes = [P.mpc_mode(*jobs[j]) for j, _ in chunk]
            return keys, jax.tree.map(lambda *xs: jax.numpy.stack(xs), *modes)

        yield group, jobs, env, run, per_call, cells, inputs, summary


def precompile(args: EvalConfig, planners: dict, configs: dict) -> CompiledEvaluation:
    """Compile every group :func:`evaluate` will run, with these planners (untrained ones of the
    checkpoints' architecture, ``configs`` their DDPGConfigs), and keep the programs for a later
    :func:`evaluate` in this process: the planner's weights are an argument, not part of the
    program, so a checkpoint of the same config runs on them (``mpchgg reproduce`` runs this while
    the planner trains). Returns the programs, to pass to :func:`evaluate` as ``compiled``."""
    actor_kw, mpc_kw = actor_overrides(args)
    out = CompiledEvaluation()
    for task in expand_tasks(args.tasks):
        for group, _, _, run, per_call, cells, inputs, _ in _groups(args, task, planners, actor_kw, mpc_kw):
            t0 = time.perf_counter()
            compiled = run.lower(*inputs(cells[:per_call])).compile()
            out.programs[_precompiled_key(args, task, group, configs.get(task))] = compiled
            out.seconds[f"{task}/{group}"] = time.perf_counter() - t0
    return out


def _read_back(args: EvalConfig, task: str, rec: dict, log):
    """A task an earlier run finished: (its entries, wall seconds, actor settings, figure or None)."""
    figure = None
    if args.figures:
        from mpchgg_jax.eval import policies as P
        spec = P.make_eval_env(task, "mpc", clock_s=args.clock_s, physics=args.physics).spec
        figure = _load_figure(args.out, task, rec, spec)
    log(f"{task:28s} finished earlier: read back from {_task_file(args.out, task)}")
    return rec["entries"], rec["wall_s"], rec.get("actor"), figure


def _run_group(args: EvalConfig, task: str, jobs, env, run, per_call: int, cells, inputs, program, figure_rec):
    """Every cell (job, run) of one group on its compiled program, ``per_call`` cells a call:
    (summaries per job, run seconds, the figure's episodes: MPC-HGG's first run where there is one)."""
    import jax

    from mpchgg_jax.eval import report as R
    from mpchgg_jax.eval import scoring as E
    summaries = {j: [] for j in range(len(jobs))}
    t0 = time.perf_counter()
    for c in range(0, len(cells), per_call):
        chunk = cells[c:c + per_call]
        # The weights are passed explicitly: a precompiled program was lowered with other ones.
        rec = jax.device_get(program(*inputs(chunk), params=run.params))
        for g, (j, r) in enumerate(chunk):
            one = jax.tree.map(lambda x, g=g: x[g], rec)
            method, pred = jobs[j]
            summaries[j].append(E.summarise_record(one, args.tolerances, env.spec.control_dt,
                                                   uses_mpc=method != "hgg"))
            if r == 0 and pred == "true" and method in ("mpc", "mpc_hgg") and \
                    (figure_rec is None or method == "mpc_hgg"):
                # Keep only a few episodes for the picture.
                figure_rec = (env.spec, jax.tree.map(lambda x: x[: min(16, args.episodes)], one),
                              f"{R.METHOD_NAMES[method]} on {task}")
    return summaries, time.perf_counter() - t0, figure_rec


def evaluate(args: EvalConfig, *, compiled: CompiledEvaluation | None = None, log=None,
             argv: list[str] | None = None) -> tuple[dict, dict]:
    """Run the protocol; returns (results, episodes for the figures). With ``args.out`` each task's
    results are saved there as it finishes, and the tasks an earlier run of the same settings
    finished are read back. ``compiled``: programs from :func:`precompile`; ``log``: called with one
    line per result (default: silent); ``argv``: recorded in the results' meta."""
    log = log or (lambda line: None)
    import jax
    import mujoco

    from mpchgg_jax.eval import report as R

    tasks = expand_tasks(args.tasks)
    planners, configs = _planners(args, tasks)
    actor_kw, mpc_kw = actor_overrides(args)
    fp = fingerprint(args)
    done = check_out(args, fp)  # before any rollout
    actor_settings = {}
    entries, episodes, timing = [], {}, {}
    for task in tasks:
        if task in done:
            done_entries, timing[task], actor, figure = _read_back(args, task, done[task], log)
            entries += done_entries
            if actor is not None:
                actor_settings[task] = actor
            if figure is not None:
                episodes[task] = figure
            continue
        t_task = time.perf_counter()
        figure_rec = None
        first_entry = len(entries)
        for group, jobs, env, run, per_call, cells, inputs, summary in _groups(args, task, planners, actor_kw,
                                                                                mpc_kw):
            if summary is not None:
                actor_settings[task] = summary
            t0 = time.perf_counter()
            program = compiled.take(_precompiled_key(args, task, group, configs.get(task))) if compiled else None
            if program is None:
                program = run.lower(*inputs(cells[:per_call])).compile()
            t_compile = time.perf_counter() - t0
            summaries, t_run, figure_rec = _run_group(args, task, jobs, env, run, per_call, cells, inputs, program,
                                                      figure_rec)
            calls = -(-len(cells) // per_call)
            for j, (method, pred) in enumerate(jobs):
                extra = {"compile_s": t_compile, "run_s": t_run * args.runs / len(cells), "group_run_s": t_run,
                         "group_calls": calls, "episodes_per_call": per_call * args.episodes,
                         "steps": env.spec.episode_steps, "control_dt": env.spec.control_dt,
                         "actor": actor_settings.get(task) if method != "hgg" else None}
                entries.append(R.make_entry(task, method, pred, summaries[j], variant=args.variant, extra=extra))
                m = entries[-1]["mean"]
                # "—" where a figure does not apply (HGG's MPC infeasibility, a time to goal never reached)
                log(R.summary_line(task, method, pred, m, args.tolerances) + nonfinite_warning(m))
            log(f"{task:28s} [{group}: compile {t_compile:.1f}s, {len(cells)} groups of {args.episodes} episodes "
                  f"in {calls} call(s) of {per_call * args.episodes}: {t_run:.1f}s]")
        if figure_rec is not None:
            episodes[task] = figure_rec
        timing[task] = time.perf_counter() - t_task
        if args.out is not None:
            _save_task(args.out, task, fp, entries[first_entry:], actor_settings.get(task), timing[task], figure_rec)
    meta = {"clock_s": args.clock_s, "episodes": args.episodes, "runs": args.runs, "seed": args.seed,
            "checkpoint": args.checkpoint, "variant": args.variant, "methods": list(args.methods),
            "predictors": list(args.predictor), "actor_overrides": actor_kw, "mpc_overrides": mpc_kw,
            "actor": actor_settings, "physics": args.physics, "task_wall_s": timing,
            "device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(),
            "jax": jax.__version__, "mujoco": mujoco.__version__, "python": platform.python_version(),
            "argv": list(argv or []), "fingerprint": fp}
    return R.make_results(entries, args.tolerances, meta), episodes
