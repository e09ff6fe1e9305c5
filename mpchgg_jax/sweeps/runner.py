"""A learner sweep as a function: every setting × seed of a shape group trained as one
jit(vmap(run)), the groups run one after another here or as Ray Tune trials, each finished group
saved so that a rerun skips it. ``mpchgg sweep`` is its command line (the settings' grammar is in
its ``--help``); :mod:`mpchgg_jax.sweeps.learner` holds the machinery (spec parsing, grouping, the vmapped
run)."""

from __future__ import annotations

import dataclasses
import json
import traceback
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mpchgg_jax._checks import ensure_output_folder
from mpchgg_jax.envs.tasks import TaskName
from mpchgg_jax.rl.checkpoint import write_atomic
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.sweeps import learner as sw


def _silent(line: str) -> None:
    del line


@dataclasses.dataclass(frozen=True, kw_only=True)
class SweepConfig:
    """A grid or random sweep over learner settings × seeds."""

    grid: tuple[str, ...] = ()
    """Grid entries KEY=V1,V2,... (tuples as 64x64); the Cartesian product is swept."""
    random: tuple[str, ...] = ()
    """Random-search entries KEY=log:LO:HI | uniform:LO:HI | int:LO:HI | choice:A,B (with --num-samples)."""
    num_samples: int = 8
    """Random search: number of settings drawn."""
    search_seed: int = 0
    """Random search: seed of the draw of settings."""
    seeds: int = 2
    """Runs per setting (seeds 0..seeds-1; every setting uses the same seeds)."""
    task: TaskName = "Point"
    """'Point' (pure JAX, seconds on a CPU), 'Point:<task>' (point env with a task's obstacles) or an MJX task."""
    physics: Literal["auto", "mjx", "native"] = "mjx"
    """MJX tasks: physics backend ('mjx'; the native C backend does not vmap)."""
    out: Path = Path("sweeps/sweep")
    """Output folder (reused by a restart: finished groups are skipped)."""
    plots: bool = True
    """Write final_success.png and curves.png."""
    backend: Literal["local", "ray"] = "local"
    """'local': groups one after another in this process; 'ray': each group a Ray Tune trial (needs .[sweep])."""
    settings_per_trial: int = 0
    """Cut groups into trials of at most this many settings (× all seeds); 0: one trial per group."""
    ray_address: str | None = None
    """Ray backend: an existing cluster ('auto': the one `ray start` started on this machine,
    'HOST:PORT': its head's address, 'ray://HOST:10001': Ray Client); unset starts a local instance."""
    ray_num_cpus: int | None = None
    """Ray backend, local instance: CPUs it may use (default: all)."""
    ray_cpus_per_trial: float = 1.0
    """Ray backend: CPUs reserved per trial."""
    ray_gpus_per_trial: float = 0.0
    """Ray backend: GPUs per trial (fractions share a card)."""
    ray_max_failures: int = 1
    """Ray backend: times a failed trial (a worker or node lost, a crash) is run again before it
    is reported failed."""
    train: Annotated[TrainConfig, tyro.conf.arg(name="")] = TrainConfig(
        num_envs=16, batch_size=128, utd=4.0, num_cycles=20, warmup_steps=800, eval_every=5, eval_episodes=32,
        replay=ReplayConfig(size=20_000), ddpg=DDPGConfig(hidden=(64, 64)))
    """The base config every setting overrides (its flags are train's: --num-envs, --ddpg.actor-lr, ...)."""


def make_env(args: SweepConfig, env_overrides: dict, cfg: TrainConfig):
    return sw.EnvFactory(args.task, args.physics)(env_overrides, cfg)


def settings_of(args: SweepConfig) -> list[dict]:
    if bool(args.grid) == bool(args.random):
        raise sw.SweepSpecError("give exactly one of --grid or --random")
    if args.grid:
        return sw.grid_settings(sw.parse_grid(list(args.grid)))
    import jax
    space = sw.parse_random(list(args.random))
    return sw.random_settings(jax.random.PRNGKey(args.search_seed), space, args.num_samples)


def _plots(out: Path, summary: list[dict], trials: list[dict], cfg: TrainConfig) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    labels = [", ".join(f"{k.split('.')[-1]}={v}" for k, v in r["overrides"].items()) for r in summary]
    fig, ax = plt.subplots(figsize=(max(4, 0.6 * len(summary) + 2), 3.5))
    means = [r["mean"] if r["mean"] is not None else 0.0 for r in summary]
    stds = [r["std"] if r["std"] is not None else 0.0 for r in summary]
    ax.bar(range(len(summary)), means, yerr=stds, capsize=3,
           color=["C0" if r["mean"] is not None else "C3" for r in summary])
    ax.set_xticks(range(len(summary)), labels, rotation=60, ha="right", fontsize=7)
    ax.set_ylabel("final test success")
    ax.set_ylim(0, 1.05)
    fig.tight_layout()
    fig.savefig(out / "final_success.png", dpi=120)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(6, 3.5))
    for r, label in zip(summary, labels):
        curves = [t["eval_success"] for t in trials if t["setting"] == r["setting"] and t["status"] == "ok"]
        if not curves:
            continue
        c = np.asarray(curves)
        x = (np.arange(c.shape[1]) + 1) * cfg.eval_every
        ax.plot(x, c.mean(0), label=label)
        ax.fill_between(x, c.mean(0) - c.std(0), c.mean(0) + c.std(0), alpha=0.2)
    ax.set_xlabel("cycle")
    ax.set_ylabel("test success")
    ax.legend(fontsize=6)
    fig.tight_layout()
    fig.savefig(out / "curves.png", dpi=120)
    plt.close(fig)



def run_sweep(args: SweepConfig, *, log=_silent) -> dict:
    """Run the sweep ``args`` sets into ``args.out`` (groups/, results.json, table.md, plots) and
    return the results.json content. ``log``: called with each progress line (default: silent).
    Raises SweepSpecError (a ValueError) for a sweep that cannot run, before anything compiles; a
    group that raises is recorded as failed (``results["failed_groups"]``) and the others go on."""
    if args.seeds < 1:
        raise sw.SweepSpecError(f"--seeds must be >= 1, got {args.seeds}")
    settings = settings_of(args)
    factory = sw.EnvFactory(args.task, args.physics)
    # Every setting, the task and each group's env.* overrides are checked here, before any compile.
    groups = sw.plan(args.train, settings, env_spec=factory.spec)
    groups = sw.split_groups(groups, args.settings_per_trial)
    seeds = list(range(args.seeds))
    if args.backend == "ray":
        from mpchgg_jax.sweeps import ray_backend as tune_backend
        if not tune_backend.available():
            raise sw.SweepSpecError(tune_backend._INSTALL_HINT)
    out = args.out
    ensure_output_folder(out / "groups", "out")
    log(f"{len(settings)} settings × {len(seeds)} seeds in {len(groups)} compiled trial(s), backend {args.backend}")
    done: dict[int, dict] = {}  # trial index -> its record (finished now or earlier)
    failed: dict[int, dict] = {}
    # A group's id keys on everything that alters its result, the task and physics included, so a
    # rerun into the same --out with other settings computes its own groups.
    gids = [g.fingerprint(seeds, settings, env=factory.identity(g.env_overrides)) for g in groups]
    pending = _finished_earlier(out, gids, done, log)

    def finish(gi: int, result: dict | None, error: str | None) -> None:
        group = groups[gi]
        gid = gids[gi]
        if error is not None:  # a failing group is reported; the others go on
            log(f"group {gi} ({gid}) FAILED: {error}")
            failed[gi] = {"group": gid, "static": group.static, "error": error,
                          "trials": sw.failed_records(group, seeds, error)}
            return  # not written: a restart tries the failed group again
        record = {"group": gid, "static": group.static, "task": args.task,
                  "physics": factory.identity(group.env_overrides)["physics"], **result}
        write_atomic(out / "groups" / f"{gid}.json", json.dumps(record, indent=1))
        done[gi] = record
        log(f"group {gi} ({gid}): {len(group.settings)}×{len(seeds)} runs, compile {record['compile_s']:.1f}s, "
            f"run {record['run_s']:.1f}s")

    if args.backend == "local":
        for gi in pending:
            try:
                result = sw.run_group(groups[gi], seeds, factory)
            except Exception as e:  # noqa: BLE001  (a failing group is recorded; the others go on)
                log(traceback.format_exc().rstrip())
                finish(gi, None, f"{type(e).__name__}: {e}")
            else:
                finish(gi, result, None)
    elif pending:
        import functools
        tune_backend.run_trials(
            [(groups[gi], seeds) for gi in pending], functools.partial(sw.execute_trial, make_env=factory),
            on_done=lambda i, result, error: finish(pending[i], result, error),
            address=args.ray_address, num_cpus=args.ray_num_cpus, cpus_per_trial=args.ray_cpus_per_trial,
            gpus_per_trial=args.ray_gpus_per_trial, storage_path=out / "ray", max_failures=args.ray_max_failures,
            log=log)

    return _write_results(args, settings, seeds, groups, done, failed, log)


def _finished_earlier(out: Path, gids: list[str], done: dict[int, dict], log) -> list[int]:
    """Read the records of the groups an earlier run into ``out`` finished into ``done`` (by group
    index); returns the indices of the others, in order."""
    pending = []
    for gi, gid in enumerate(gids):
        path = out / "groups" / f"{gid}.json"
        if path.exists():
            done[gi] = json.loads(path.read_text())
            log(f"group {gi} ({gid}): finished earlier, skipped")
        else:
            pending.append(gi)
    return pending


def _write_results(args: SweepConfig, settings: list[dict], seeds: list[int], groups, done: dict[int, dict],
                   failed: dict[int, dict], log) -> dict:
    """Every group's trials (finished or failed) in group order, aggregated per setting into
    results.json, table.md and (with ``args.plots``) the plots; returns the results."""
    out = args.out
    trials, timing = [], []
    for gi in range(len(groups)):
        record = done.get(gi) or failed.get(gi)
        trials.extend(record["trials"])
        if gi in done:
            timing.append({"group": record["group"], "static": record["static"],
                           "compile_s": record.get("compile_s"), "run_s": record.get("run_s")})

    summary = sw.aggregate(settings, trials)
    table = sw.format_table(summary)
    results = {"settings": settings, "seeds": seeds, "base": dataclasses.asdict(args.train), "task": args.task,
               "backend": args.backend, "summary": summary, "trials": trials, "groups": timing,
               "failed_groups": [failed[gi]["group"] for gi in sorted(failed)]}
    write_atomic(out / "results.json", json.dumps(results, indent=1))
    write_atomic(out / "table.md", table + "\n")
    if args.plots:
        _plots(out, summary, trials, args.train)
    log(table)
    return results


