"""Sweep scaling: S training runs as one jit(vmap(run)) against the same S runs one after another.

Each run is a short training run (``--num-cycles`` cycles of ``--num-envs`` envs, updates,
evaluations: mpchgg_jax.sweeps.learner.make_run) with its own seed and its own γ / learning rate (so the
vmapped runs really are S settings). For each S the script times

* ``vmapped``: ``jit(vmap(run))`` over the S (key, hyper) pairs, one call;
* ``sequential`` (the reference): the lone ``jit(run)``, called S times in a row,

compile time apart (each S compiles the vmapped function anew; the lone run compiles once),
median and min–max over ``--repeats``, ``block_until_ready`` on every output. The ratio is
sequential / vmapped (> 1: vmapping wins); ``vs_one`` is vmapped(S) / one run (the issue's GPU
target: 16 vmapped runs in <= 3x the time of one).

    python benchmarks/sweep_scaling.py                              # point env, S = 1 4 16 64
    python benchmarks/sweep_scaling.py --sizes 1 4 --json bench.json
    python benchmarks/sweep_scaling.py --task Push --hidden 256 256 256 --json push.json   # MJX (GPU)

The issue's GPU measurement (S = 1 4 16 64 vmapped runs of 128 Push envs each, MJX), sized to
finish in about 5 minutes on one H100: the sequential reference only up to S = 4 (the lone run is
measured anyway, and ``vs_one`` is the target's ratio), one cycle per run, two repeats::

    python benchmarks/sweep_scaling.py --task Push --num-cycles 1 --episode-steps 25 --repeats 2 \\
        --sequential-max 4 --parallel-compile --json benchmarks/results/sweep_scaling_gpu_push.json
"""

from __future__ import annotations

import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import tyro

from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.sweeps import learner as sw


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    """Wall-clock of S vmapped training runs against S sequential ones."""

    task: str = "Point"
    """'Point' (pure-JAX point env) or a registered MJX task (physics 'mjx')."""
    sizes: tuple[int, ...] = (1, 4, 16, 64)
    """S values: runs per sweep."""
    num_envs: int = 128
    """B: envs per run."""
    num_cycles: int = 2
    """Cycles per run (evaluated once, after the last)."""
    episode_steps: int | None = None
    """Override the task's T, control steps."""
    batch_size: int = 256
    """Transitions per update."""
    utd: float = 1.0
    """Replayed samples per collected env step."""
    hidden: tuple[int, ...] = (64, 64)
    """Network widths."""
    replay_size: int = 20_000
    """Replay capacity per run, transitions."""
    eval_episodes: int = 128
    """Test episodes per run."""
    repeats: int = 3
    """Timed repeats (after the compile call)."""
    sequential_max: int = 64
    """Time the sequential reference only up to this S (it costs S lone runs per repeat)."""
    json: Path | None = None
    """Write the rows here (rewritten after every S)."""
    parallel_compile: bool = False
    """Compile the lone run and every S at once in threads before timing anything (XLA compiles
    release the GIL): wall time of the compiles ~ the slowest one, not their sum. The compile_s
    reported are then each compile's own wall time under that shared load."""


def make_env(args: Args):
    over = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    if args.task == "Point":
        from mpchgg_jax.envs.point import make_point_env
        return make_point_env("Point", **over)
    import mpchgg_jax
    return mpchgg_jax.make_env(args.task, physics="mjx", **over)


def _timed(fn, *xs, repeats: int):
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*xs))
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), max(times)


def main(argv=None) -> list[dict]:
    args = tyro.cli(Args, args=argv)
    env = make_env(args)
    cfg = TrainConfig(num_envs=args.num_envs, batch_size=args.batch_size, utd=args.utd,
                      num_cycles=args.num_cycles, warmup_steps=0, eval_every=args.num_cycles,
                      eval_episodes=args.eval_episodes, replay=ReplayConfig(size=args.replay_size, min_cycles=1),
                      ddpg=DDPGConfig(hidden=args.hidden))
    device = jax.devices()[0]
    info = {"device": f"{device.platform}:{device.device_kind}", "devices": jax.device_count(),
            "jax": jax.__version__, "python": platform.python_version(), "task": args.task,
            "num_envs": args.num_envs, "num_cycles": args.num_cycles, "batch_size": args.batch_size,
            "utd": args.utd, "hidden": list(args.hidden)}
    try:
        import mujoco
        info["mujoco"] = mujoco.__version__
    except ImportError:
        pass

    run = sw.make_run(env, cfg)
    info["episode_steps"] = run.trainer.episode_steps
    info["updates_per_cycle"] = run.trainer.updates_per_cycle
    lone = jax.jit(run)

    def inputs(s):
        # S different settings (γ, critic lr), each with its own seed.
        configs = [cfg.replace(ddpg=dataclasses.replace(cfg.ddpg, gamma=0.95 + 0.04 * i / max(s - 1, 1),
                                                        critic_lr=1e-3 * (0.5 + i / max(s, 1))))
                   for i in range(s)]
        keys = jnp.stack([jax.random.PRNGKey(i) for i in range(s)])
        return keys, sw.stack_hyper(configs, 1)

    keys1, hyper1 = inputs(1)
    k1, h1 = keys1[0], jax.tree.map(lambda x: x[0], hyper1)

    def compile_timed(fn, *xs):
        t0 = time.perf_counter()
        out = fn.lower(*xs).compile()
        return out, time.perf_counter() - t0

    jobs = {"lone": (lone, (k1, h1))} | {s: (sw.make_group_run(env, cfg), inputs(s)) for s in args.sizes}
    compiled: dict = {}
    t_all = time.perf_counter()
    if args.parallel_compile:
        from concurrent.futures import ThreadPoolExecutor
        with ThreadPoolExecutor(len(jobs)) as pool:
            futures = {name: pool.submit(compile_timed, fn, *xs) for name, (fn, xs) in jobs.items()}
            compiled = {name: f.result() for name, f in futures.items()}
        print(f"compiled {len(jobs)} programs in parallel: {time.perf_counter() - t_all:.1f}s wall", flush=True)
    else:
        compiled["lone"] = compile_timed(lone, k1, h1)
    lone_c, lone_compile = compiled["lone"]
    info["parallel_compile"] = args.parallel_compile
    one = lambda: lone_c(k1, h1)
    jax.block_until_ready(one())  # first call apart (allocation)
    one_med, one_lo, one_hi = _timed(one, repeats=args.repeats)

    rows = []
    print(f"{info['device']}  jax {jax.__version__}  task {args.task}  B={args.num_envs}  "
          f"{args.num_cycles} cycles × {run.trainer.updates_per_cycle} updates  hidden {args.hidden}")
    print(f"one run: compile {lone_compile:.1f}s, run {one_med:.3f}s [{one_lo:.3f}–{one_hi:.3f}]")
    print(f"{'S':>4} {'compile_s':>10} {'vmapped_s':>18} {'sequential_s':>18} {'seq/vmap':>9} {'vmap/one':>9}")
    for s in args.sizes:
        batched, (keys, hyper) = jobs[s]
        program, compile_s = compiled[s] if s in compiled else compile_timed(batched, keys, hyper)
        jax.block_until_ready(program(keys, hyper))  # first call apart (allocation)
        v_med, v_lo, v_hi = _timed(program, keys, hyper, repeats=args.repeats)
        row = {**info, "S": s, "compile_s": compile_s, "vmapped_s": v_med, "vmapped_min_s": v_lo,
               "vmapped_max_s": v_hi, "one_run_s": one_med, "one_run_compile_s": lone_compile,
               "vs_one": v_med / one_med}
        if s <= args.sequential_max:
            per = [jax.tree.map(lambda x, i=i: x[i], hyper) for i in range(s)]

            def sequential():
                return [lone_c(keys[i], per[i]) for i in range(s)]

            q_med, q_lo, q_hi = _timed(sequential, repeats=args.repeats)
            row.update(sequential_s=q_med, sequential_min_s=q_lo, sequential_max_s=q_hi, ratio=q_med / v_med)
        rows.append(row)
        seq = f"{row['sequential_s']:8.3f} [{row['sequential_min_s']:.2f}–{row['sequential_max_s']:.2f}]" \
            if "sequential_s" in row else f"{'—':>18}"
        ratio = f"{row['ratio']:9.2f}" if "ratio" in row else f"{'—':>9}"
        print(f"{s:4d} {compile_s:10.1f} {v_med:8.3f} [{v_lo:.2f}–{v_hi:.2f}] {seq} {ratio} {row['vs_one']:9.2f}",
              flush=True)
        if args.json is not None:  # after every S, so a run cut short by a time limit keeps its rows
            args.json.parent.mkdir(parents=True, exist_ok=True)
            args.json.write_text(json.dumps(rows, indent=1))
    return rows


if __name__ == "__main__":
    sys.exit(main() and 0)
