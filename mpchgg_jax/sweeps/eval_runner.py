"""An evaluation sweep as a function: MPC and actor settings over one fixed trained planner, the
array-valued settings vmapped in one compiled evaluation, every setting scored on the same
episodes. ``mpchgg eval-sweep`` is its command line (the keys are listed in its ``--help``);
:mod:`mpchgg_jax.sweeps.evaluation` holds the machinery (key parsing, grouping, the batched evaluation)."""

from __future__ import annotations

import dataclasses
import json
import math
import platform
import time
import traceback
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mpchgg_jax._checks import ensure_output_folder
from mpchgg_jax.envs.tasks import EvalTaskName
from mpchgg_jax.rl.checkpoint import write_atomic
from mpchgg_jax.sweeps import evaluation as es


def _silent(line: str) -> None:
    del line


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalSweepConfig:
    """A grid over MPC / actor settings, evaluated over one fixed planner."""

    grid: tuple[str, ...]
    """Grid entries KEY=V1,V2,... (the Cartesian product is swept)."""
    task: EvalTaskName = "DynamicSquareObstacles"
    """A registered task, or 'Point:<task>' (the pure-JAX point env: smoke runs, not results)."""
    checkpoint: str | None = None
    """The planner: a policy export or a run folder holding best_policy/ ('{task}' is filled in)."""
    random_planner: bool = False
    """Use a randomly initialised planner instead of a checkpoint (smoke tests)."""
    episodes: Annotated[int, tyro.conf.arg(aliases=("--eval-episodes",))] = 32
    """Episodes per setting and run (one vmapped batch; every setting sees the same ones);
    --eval-episodes is the same flag."""
    runs: int = 1
    """Runs per setting; run r resets from fold_in(key(seed), r); mean ± std over runs."""
    seed: int = 0
    """Seed of run 0."""
    clock_s: float = 2.4
    """Episode length, s (240 steps at 100 Hz)."""
    physics: Literal["auto", "mjx", "native"] = "auto"
    """Env physics ('auto': native C MuJoCo on CPU, MJX on GPU)."""
    tolerances: tuple[int, ...] = (0, 1, 2)
    """Collision-event tolerances N."""
    latency_steps: int = 100
    """Timed batch-1 actor steps per group (0: skip the latency)."""
    vmap: bool = True
    """Vmap the array-valued keys; --no-vmap compiles every setting apart (the reference)."""
    out: Path = Path("runs/eval_sweep")
    """Folder for results.json and table.md (and partial.json while the sweep runs)."""
    resume: bool = True
    """Pick up an interrupted sweep: the groups already in ``out``/partial.json (written after every
    group) are not run again, if that file holds this same sweep; --no-resume starts over."""

    def __post_init__(self):
        if self.episodes < 1 or self.runs < 1:
            raise ValueError(f"episodes and runs must be >= 1, got {self.episodes}, {self.runs}")
        if not self.grid:
            raise ValueError("give at least one --grid entry")
        if any(n < 0 for n in self.tolerances):
            raise ValueError(f"tolerances must be >= 0, got {self.tolerances}")
        if self.latency_steps < 0:
            raise ValueError(f"latency_steps must be >= 0, got {self.latency_steps}")
        if not (self.clock_s > 0 and math.isfinite(self.clock_s)):
            raise ValueError(f"clock_s must be a finite number of seconds > 0, got {self.clock_s}")


def _planner(args: EvalSweepConfig, env):
    import jax

    from mpchgg_jax.eval import policies as P
    if args.random_planner:
        return P.random_planner(jax.random.key(args.seed), env.observation_size), "random (64, 64)"
    if args.checkpoint is None:
        return None, None
    try:
        return P.load_planner(args.checkpoint, args.task, env.observation_size)[0], args.checkpoint
    except (FileNotFoundError, ValueError) as e:
        raise es.SweepSpecError(str(e)) from e


def run_eval_sweep(args: EvalSweepConfig, *, log=_silent, argv: list[str] | None = None) -> dict:
    """Run the evaluation sweep ``args`` sets into ``args.out`` (results.json, table.md; partial.json
    while it runs) and return the results.json content. ``log``: called with each progress line
    (default: silent); ``argv``: the command line to record in the results. Raises SweepSpecError (a
    ValueError) for a sweep that cannot run, before anything compiles; a group that raises is
    recorded (its ``error``) and the others go on."""

    from mpchgg_jax.eval import policies as P

    grid = es.parse_grid(list(args.grid))  # unknown keys / wrong types: before anything is built
    grid.setdefault("method", ["mpc_hgg"] if args.checkpoint or args.random_planner else ["mpc"])
    grid.setdefault("predictor", ["true"])
    settings = es.grid_settings(grid)
    try:
        env = P.make_eval_env(args.task, "mpc_hgg", clock_s=args.clock_s, physics=args.physics)
    except ValueError as e:  # an unknown task: building the env compiles nothing
        raise es.SweepSpecError(str(e)) from None
    planner, planner_name = _planner(args, env)
    if planner is None and "mpc_hgg" in grid["method"]:
        raise es.SweepSpecError("method mpc_hgg needs a planner: pass --checkpoint (or --random-planner)")
    base = P.default_actor_config(env.spec, env.spec.control_dt)
    groups = es.plan(base, settings, env, planner, vmap=args.vmap, log=log)  # validated before compiling
    log(f"{len(settings)} settings in {len(groups)} compiled group(s); vmapped: {list(groups[0].vmapped) or 'none'}")

    partial = args.out / "partial.json"
    fingerprint = _fingerprint(args, planner_name, settings, groups)
    rows, timing, done = _resumed(args, partial, fingerprint, log)
    ensure_output_folder(args.out, "out")

    def checkpoint():  # atomic: an interruption leaves the old file or the new one
        write_atomic(partial, json.dumps({"sweep": fingerprint, "rows": rows, "timing": timing}))

    for gi, group in enumerate(groups):
        if gi in done:
            continue
        _run_group(args, env, planner, gi, group, settings, rows, timing, log)
        checkpoint()
    return _write_results(args, env, planner_name, settings, rows, timing, partial, log, argv)


def _fingerprint(args: EvalSweepConfig, planner_name: str | None, settings: list[dict], groups) -> dict:
    """What makes a sweep this one (partial.json holds it): an interrupted sweep resumes only into
    the same; as it reads back from the file."""
    fingerprint = {"task": args.task, "planner": planner_name, "settings": settings, "episodes": args.episodes,
                   "runs": args.runs, "seed": args.seed, "clock_s": args.clock_s, "physics": args.physics,
                   "tolerances": list(args.tolerances), "vmap": args.vmap,
                   "groups": [list(g.settings) for g in groups]}
    return json.loads(json.dumps(fingerprint))


def _resumed(args: EvalSweepConfig, partial: Path, fingerprint: dict, log) -> tuple[dict[int, dict], list, set[int]]:
    """The rows, group timings and finished groups of an interrupted run of this sweep (``partial``,
    with ``args.resume``), else none; raises SweepSpecError where partial.json holds another sweep."""
    rows: dict[int, dict] = {}
    timing = []
    done: set[int] = set()
    if args.resume and partial.is_file():
        saved = json.loads(partial.read_text())
        if saved.get("sweep") != fingerprint:
            diff = sorted(k for k in fingerprint if saved.get("sweep", {}).get(k) != fingerprint[k])
            raise es.SweepSpecError(f"{partial} holds another sweep (differs in {diff}): pass --no-resume to "
                             "start over, or another --out")
        rows = {int(k): v for k, v in saved["rows"].items()}
        timing = saved["timing"]
        done = {t["group"] for t in timing}
        log(f"resuming from {partial}: group(s) {sorted(done)} done already")
    return rows, timing, done


def _run_group(args: EvalSweepConfig, env, planner, gi: int, group, settings: list[dict], rows: dict[int, dict],
               timing: list, log) -> None:
    """Compile and run group ``gi`` (``args.runs`` runs, then its step latency) and put its settings'
    rows and its timing into ``rows`` and ``timing``; a group that raises gets rows holding the error."""
    import jax

    from mpchgg_jax.eval import scoring as E

    t0 = time.perf_counter()
    try:
        ev = es.make_group_eval(env, planner, group, args.episodes)
        compiled = ev.lower(jax.random.key(args.seed)).compile()
        t1 = time.perf_counter()
        per_run = []
        for r in range(args.runs):
            arrays = jax.block_until_ready(compiled(*ev.inputs, jax.random.fold_in(jax.random.key(args.seed), r)))
            per_run.append(es.summarise_group(arrays, args.tolerances, env.spec.control_dt))
        t2 = time.perf_counter()
        latency = es.step_latency(env, planner, group, steps=args.latency_steps) if args.latency_steps else {}
    except Exception as e:  # noqa: BLE001  (a failing group is reported; the others go on)
        msg = f"{type(e).__name__}: {e}"
        log(f"group {gi} {group.static} FAILED: {msg}")
        log(traceback.format_exc().rstrip())
        for i in group.settings:
            rows[i] = {"setting": i, "overrides": settings[i], "group": gi, "runs": 0, "error": msg,
                       "mean": {}, "std": {}}
        timing.append({"group": gi, "static": group.static, "settings": list(group.settings), "error": msg})
        return
    steps = env.spec.episode_steps
    timing.append({"group": gi, "static": group.static, "settings": list(group.settings),
                   "vmapped": list(group.vmapped), "compile_s": t1 - t0, "run_s": (t2 - t1) / args.runs,
                   "us_per_env_step": (t2 - t1) / args.runs / (len(group.settings) * args.episodes * steps) * 1e6,
                   **latency})
    for n, i in enumerate(group.settings):
        runs = [run[n] for run in per_run]
        agg = E.aggregate_runs(runs)
        rows[i] = {"setting": i, "overrides": settings[i], "group": gi, "runs": len(runs),
                   "mean": agg["mean"], "std": agg["std"], "per_run": runs, "latency": latency}
    log(f"group {gi} {group.static or ''}: {len(group.settings)} settings × {args.episodes} episodes × "
        f"{steps} steps, compile {t1 - t0:.1f}s, run {(t2 - t1) / args.runs:.2f}s per run"
        + (f", step {latency['step_ms']:.2f} ms" if latency else ""))


def _write_results(args: EvalSweepConfig, env, planner_name: str | None, settings: list[dict], rows: dict[int, dict],
                   timing: list, partial: Path, log, argv: list[str] | None) -> dict:
    """The sweep's rows in setting order, with its settings, machine and versions, into results.json
    and table.md (partial.json, no longer needed, removed); returns the results."""
    import jax

    timing.sort(key=lambda t: t["group"])
    ordered = [rows[i] for i in range(len(settings))]
    table = es.format_table(ordered, args.tolerances)
    device = jax.devices()[0]
    results = {"task": args.task, "planner": planner_name, "settings": settings, "rows": ordered, "groups": timing,
               "episodes": args.episodes, "runs": args.runs, "seed": args.seed, "clock_s": args.clock_s,
               "steps": env.spec.episode_steps, "control_dt": env.spec.control_dt,
               "tolerances": list(args.tolerances), "physics": getattr(env, "physics_name", "point"),
               "device": f"{device.platform}:{device.device_kind}", "jax": jax.__version__,
               "python": platform.python_version(), "argv": list(argv or [])}
    try:
        import mujoco
        results["mujoco"] = mujoco.__version__
    except ImportError:
        pass
    write_atomic(args.out / "results.json", json.dumps(results, indent=1))
    write_atomic(args.out / "table.md", table + "\n")
    partial.unlink(missing_ok=True)
    log(table)
    return results


