"""Roll out the scripted (or random) controller on every task; print per-task statistics and
write a top-down picture per task.

Example: mpchgg rollout --num-envs 16 --out runs/rollout
"""

from __future__ import annotations

import dataclasses
import json
import pathlib
import time
from typing import Literal

import jax
import tyro

import mpchgg_jax as M
from mpchgg_jax.cli import render  # the same policy choice
from mpchgg_jax.cli._checks import output_folder
from mpchgg_jax.eval.plotting import plot_episode
from mpchgg_jax.rl.rollout import episode_stats, rollout


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    tasks: tuple[str, ...] = M.TASKS
    """Tasks to roll out (default: all registered)."""
    policy: Literal["scripted", "random"] = "scripted"
    """Which policy acts."""
    num_envs: int = 16
    """Parallel environments per task."""
    seed: int = 0
    """Seed."""
    physics: Literal["auto", "mjx", "native"] = "auto"
    """Physics backend ('auto': native C MuJoCo on CPU, MJX on an accelerator)."""
    out: pathlib.Path = pathlib.Path("runs/rollout")
    """Output folder (stats.json and one picture per task)."""


def main(args: Args) -> None:
    if args.num_envs < 1:
        raise SystemExit(f"error: --num-envs must be >= 1, got {args.num_envs}")
    # The whole list is checked first: a typo in the last name must not cost the earlier tasks' runs.
    unknown = [name for name in args.tasks if name not in M.TASKS]
    if unknown:
        raise SystemExit(f"error: unknown task(s) {', '.join(map(repr, unknown))}; valid: {', '.join(M.TASKS)}")
    output_folder(args.out)
    results = {}
    print(f"{'task':34s} {'final':>6s} {'ever':>6s} {'no-coll':>7s} {'events':>6s} {'lost':>5s} {'steps/s':>8s}")
    for name in args.tasks:
        env = M.make_env(name, physics=args.physics)
        key = jax.random.key(args.seed)
        policy = render.make_policy(env, args.policy, key)
        fn = jax.jit(lambda k, env=env, policy=policy: rollout(env, policy, k, args.num_envs))
        jax.block_until_ready(fn(key))  # compile
        t0 = time.perf_counter()
        _, traj = fn(jax.random.fold_in(key, 1))
        jax.block_until_ready(traj)
        rate = args.num_envs * env.spec.episode_steps / (time.perf_counter() - t0)
        s = episode_stats(traj)
        results[name] = {**s, "control_steps_per_s": rate, "physics": env.physics_name}
        print(f"{name:34s} {s['final_success']:6.2f} {s['any_success']:6.2f} {s['collision_free']:7.2f} "
              f"{s['collision_events']:6.2f} {s['object_lost']:5.2f} {rate:8.0f}", flush=True)
        fig = plot_episode(env.spec, traj.grip[0], traj.achieved_goal[0], traj.desired_goal[0],
                           traj.obstacle_pos[0], traj.collision[0])
        fig.savefig(args.out / f"{name}.png", dpi=120, bbox_inches="tight")
    (args.out / "stats.json").write_text(json.dumps(results, indent=2))
    print(f"wrote {args.out}/stats.json and one picture per task")


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(parse_args(argv))
    return 0
