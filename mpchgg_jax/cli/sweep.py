"""Hyperparameter sweeps: every setting × seed of a shape group trained as one jit(vmap(run)).

    mpchgg sweep --grid ddpg.gamma=0.95,0.98 ddpg.eta=-1,-4 --seeds 3
    mpchgg sweep --random ddpg.actor_lr=log:1e-4:1e-2 ddpg.gamma=uniform:0.9:0.99 \\
        --num-samples 8 --seeds 2 --out sweeps/lr
    mpchgg sweep --grid ddpg.hidden=32x32,64x64 ddpg.critic_lr=1e-3,3e-4   # 2 groups

Keys are dotted TrainConfig fields (``ddpg.gamma``, ``replay.her_ratio``, ``num_envs``) or
``env.<TaskSpec field>`` (e.g. ``env.episode_steps``). The vmapped ones (mpchgg_jax.sweep.VMAPPED)
share a compile; every other combination is its own compiled group. Unknown keys and values of
the wrong type stop the sweep before anything compiles.

The output folder holds groups/<id>.json (written as each group finishes: a restarted sweep skips
them; the id keys on every setting, the seeds, the task, its physics and its task spec, so a rerun
with other ones computes its own groups), results.json (every trial and the per-setting summary), table.md and the plots
final_success.png (mean ± std per setting) and curves.png (test success per setting over cycles).
A group that raises is recorded as failed and the sweep goes on; a diverged run is marked as such.

Backends: ``--backend local`` (default, needs nothing) runs the groups one after another in this
process; ``--backend ray`` runs each group (or each chunk of ``--settings-per-trial`` settings) as
a Ray Tune trial, spread over a local Ray instance or an existing cluster (``--ray-address``);
install it with ``pip install -e ".[sweep]"``. Both keep the same groups/ files, so a sweep
started on one backend can be finished on the other::

    mpchgg sweep --backend ray --grid ddpg.hidden=32x32,64x64 ddpg.gamma=0.95,0.98
    mpchgg sweep --backend ray --ray-address auto --ray-gpus-per-trial 1 \\
        --task Push --grid ddpg.critic_lr=1e-3,3e-4 --seeds 4 --settings-per-trial 1
"""

from __future__ import annotations

import dataclasses
import json
import sys
import traceback
from pathlib import Path
from typing import Literal

import tyro

from mpchgg_jax.cli._checks import failed_groups_status, output_folder
from mpchgg_jax import sweep as sw
from mpchgg_jax.checkpoint import write_atomic
from mpchgg_jax.configs import DDPGConfig, ReplayConfig, TrainConfig


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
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
    task: str = "Point"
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
    train: TrainConfig = TrainConfig(num_envs=16, batch_size=128, utd=4.0, num_cycles=20, warmup_steps=800,
                                     eval_every=5, eval_episodes=32, replay=ReplayConfig(size=20_000),
                                     ddpg=DDPGConfig(hidden=(64, 64)))
    """The base config every setting overrides."""


def make_env(args: Args, env_overrides: dict, cfg: TrainConfig):
    return sw.EnvFactory(args.task, args.physics)(env_overrides, cfg)


def settings_of(args: Args) -> list[dict]:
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



def run_sweep(args: Args, log=print) -> dict:
    """The sweep of ``args``; returns the results.json content."""
    if args.seeds < 1:
        raise sw.SweepSpecError(f"--seeds must be >= 1, got {args.seeds}")
    settings = settings_of(args)
    factory = sw.EnvFactory(args.task, args.physics)
    # Every setting, the task and each group's env.* overrides are checked here, before any compile.
    groups = sw.plan(args.train, settings, env_spec=factory.spec)
    groups = sw.split_groups(groups, args.settings_per_trial)
    seeds = list(range(args.seeds))
    if args.backend == "ray":
        from mpchgg_jax import tune_backend  # noqa: PLC0415
        if not tune_backend.available():
            raise SystemExit(f"error: {tune_backend._INSTALL_HINT}")
    out = args.out
    output_folder(out / "groups")
    log(f"{len(settings)} settings × {len(seeds)} seeds in {len(groups)} compiled trial(s), backend {args.backend}")
    done: dict[int, dict] = {}  # trial index -> its record (finished now or earlier)
    failed: dict[int, dict] = {}
    pending = []
    # A group's id keys on everything that alters its result, the task and physics included, so a
    # rerun into the same --out with other settings computes its own groups.
    gids = [g.fingerprint(seeds, settings, env=factory.identity(g.env_overrides)) for g in groups]
    for gi, group in enumerate(groups):
        gid = gids[gi]
        path = out / "groups" / f"{gid}.json"
        if path.exists():
            done[gi] = json.loads(path.read_text())
            log(f"group {gi} ({gid}): finished earlier, skipped")
        else:
            pending.append(gi)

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
            except Exception as e:  # noqa: BLE001
                traceback.print_exc(file=sys.stderr)
                finish(gi, None, f"{type(e).__name__}: {e}")
            else:
                finish(gi, result, None)
    elif pending:
        import functools  # noqa: PLC0415
        tune_backend.run_trials(
            [(groups[gi], seeds) for gi in pending], functools.partial(sw.execute_trial, make_env=factory),
            on_done=lambda i, result, error: finish(pending[i], result, error),
            address=args.ray_address, num_cpus=args.ray_num_cpus, cpus_per_trial=args.ray_cpus_per_trial,
            gpus_per_trial=args.ray_gpus_per_trial, storage_path=out / "ray", max_failures=args.ray_max_failures,
            log=log)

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
    (out / "results.json").write_text(json.dumps(results, indent=1))
    (out / "table.md").write_text(table + "\n")
    if args.plots:
        _plots(out, summary, trials, args.train)
    log(table)
    return results


def main(argv=None) -> dict:
    """The sweep; returns the results (failed groups included: see :func:`exit_status`)."""
    args = tyro.cli(Args, args=argv, description=__doc__)
    from mpchgg_jax.compile_cache import enable as enable_compile_cache  # noqa: PLC0415
    enable_compile_cache()
    try:
        return run_sweep(args)
    except sw.SweepSpecError as e:
        raise SystemExit(f"error: {e}") from None


def exit_status(results: dict) -> int:
    """1 when a group failed (see :func:`mpchgg_jax.cli._checks.failed_groups_status`), else 0."""
    failed = results.get("failed_groups") or []
    return failed_groups_status(failed, len(results["groups"]) + len(failed),
                                "; errors in results.json, and a rerun with the same --out retries only them")


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    return exit_status(main(argv))
