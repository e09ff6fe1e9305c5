"""Several seeds in one program (``mpchgg train --seeds``) against one seed: the training cycle's
seconds and the env steps/s of all seeds together, per seed count S.

Each S trains S seeds of the same HGG planner settings as one program
(:func:`mpchgg_jax.rl.multi.train_many`, nothing written) for ``--cycles`` cycles and one test
evaluation at the end. Per row: the first cycle (compile included, cold in this process), the
median of the later cycles, env steps/s and updates/s summed over the seeds, and ``vs_in_turn``:
the S seeds' summed env steps/s against the S = 1 row's of the same run, which is S one-seed runs
one after another (S x the one-seed cycle against the S-seed cycle; above 1, the one program
beats running the seeds in turn; several processes at once on one GPU were slower than in turn).

    python benchmarks/seeds_throughput.py --task Point:DynamicSquareObstacles --counts 1 2 --json s.json
    python benchmarks/seeds_throughput.py --task DynamicMixedObstacles --counts 1 3 6 \\
        --num-envs 256 --batch-size 4096 --utd 256 --cycles 6 --json seeds_gpu.json   # gpu-fast sizes
"""

from __future__ import annotations

import dataclasses
import json
import platform
import statistics
import time
from pathlib import Path

import tyro


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    """Seeds in one program against one seed."""

    task: str = "Point:DynamicSquareObstacles"
    """Task (MJX or the point env)."""
    counts: tuple[int, ...] = (1, 2)
    """Seed counts S to time; the first row's S should be 1 (the reference)."""
    num_envs: int = 16
    batch_size: int = 256
    utd: float = 8.0
    warmup_steps: int = 0
    """Random-action steps first (0: the policy acts from the first cycle, as in the steady state)."""
    cycles: int = 4
    """Cycles per S (the first holds the compile; the median of the others is the steady cycle)."""
    algo: str = "hgg"
    json: Path | None = None


def main(args: Args) -> list[dict]:
    import jax

    from mpchgg_jax import runtime
    runtime.configure()
    from mpchgg_jax.rl.config import ReplayConfig, TrainConfig
    from mpchgg_jax.rl.multi import train_many
    from mpchgg_jax.runs import RunConfig, build_trainer

    if args.cycles < 2:
        raise SystemExit("error: --cycles must be at least 2 (the first holds the compile)")
    if not args.counts or min(args.counts) < 1:
        raise SystemExit("error: --counts takes seed counts of at least 1")
    train = TrainConfig(num_envs=args.num_envs, batch_size=args.batch_size, utd=args.utd, num_cycles=args.cycles,
                        warmup_steps=args.warmup_steps, eval_every=args.cycles, eval_episodes=args.num_envs,
                        checkpoint_every=0, replay=ReplayConfig(size=max(200_000, 4 * args.num_envs * 100),
                                                                min_cycles=1))
    run = RunConfig(task=args.task, algo=args.algo, physics="mjx", train=train)
    trainer = build_trainer(run)
    rows = []
    for s in args.counts:
        t0 = time.perf_counter()
        _, runs = train_many(trainer, [jax.random.PRNGKey(i) for i in range(s)], run_dirs=[None] * s, progress=False)
        total = time.perf_counter() - t0
        dts = [trainer.steps_per_cycle / r["env_steps_per_s"] for r in runs[0]]
        steady = statistics.median(dts[1:])
        rows.append({"seeds": s, "first_cycle_s": dts[0], "cycle_s": steady, "cycle_s_min": min(dts[1:]),
                     "cycle_s_max": max(dts[1:]), "env_steps_per_s": s * trainer.steps_per_cycle / steady,
                     "updates_per_s": s * trainer.updates_per_cycle / steady, "total_s": total,
                     "test_success": [r[-1].get("eval_success") for r in runs]})
    one = next((r for r in rows if r["seeds"] == 1), None)
    for r in rows:
        r["vs_in_turn"] = r["env_steps_per_s"] / one["env_steps_per_s"] if one else None
    dev = jax.devices()[0]
    env = {"task": args.task, "algo": args.algo, "num_envs": args.num_envs, "batch_size": args.batch_size,
           "utd": trainer.utd, "updates_per_cycle": trainer.updates_per_cycle,
           "steps_per_cycle": trainer.steps_per_cycle, "cycles": args.cycles, "device": dev.device_kind,
           "backend": jax.default_backend(), "jax": jax.__version__, "host": platform.machine(),
           "date": time.strftime("%Y-%m-%d")}
    print(f"{args.task}, {args.algo.upper()}: B={args.num_envs}, batch {args.batch_size}, "
          f"{trainer.updates_per_cycle} updates a cycle; {dev.device_kind}")
    print(f"{'seeds':>5} {'first cycle s':>13} {'cycle s':>8} {'env steps/s':>12} {'updates/s':>10} "
          f"{'vs in turn':>10}")
    for r in rows:
        print(f"{r['seeds']:5d} {r['first_cycle_s']:13.2f} {r['cycle_s']:8.3f} {r['env_steps_per_s']:12.0f} "
              f"{r['updates_per_s']:10.0f} {r['vs_in_turn'] or float('nan'):10.2f}")
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"env": env, "rows": rows}, indent=1))
    return rows


if __name__ == "__main__":
    main(tyro.cli(Args, description=__doc__))
