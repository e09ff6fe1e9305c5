"""Diagnostics behind figures quoted in benchmarks/RESULTS.md (not timings).

    python benchmarks/diagnose.py crossing                      # Lifted bar contacts at several z limits
    python benchmarks/diagnose.py episodes --task DynamicLiftedObstacles \\
        --checkpoint runs/hgg-cpu/lifted-hgg-eta-1 --episodes 48 --seed 5     # MPC-HGG failures, collisions
    python benchmarks/diagnose.py flag-misses --task DynamicMixedObstacles --n 300

``crossing``: carry Lifted's held cube over the bar at the top of the workspace for each z limit
(moving obstacles parked away, C MuJoCo): control steps with a bar contact.
``episodes``: MPC-HGG episodes with a planner: success, collision-free rate, each collision event's
nearest obstacle (box distance of the held object), the Algorithm-2 branch that played its onset
(mpchgg_jax.evaluation.collision_report), the grip and object heights, and each failed episode's
final grip and obstacle positions; how often the planner's finger command opens the grasp and how far
the cube got from the grip (``--finger planner`` passes that command on, the paper's rule; the
evaluation's default 'closed' holds the grasp).
``flag-misses``: random MPC problems where IPOPT is feasible and the JAX solve's flag is not: max
slack, exact violation, side and cost gap, per iteration count.
"""

from __future__ import annotations

import argparse
from collections import Counter

import jax
import numpy as np


def crossing(args):
    from mpchgg_jax.envs.scripted import bar_crossing_contacts
    from mpchgg_jax.envs.tasks import get_task
    spec = get_task("DynamicLiftedObstacles")
    for z in args.z:
        hits, y = bar_crossing_contacts(spec.replace(workspace_high=spec.workspace_high[:2] + (z,)))
        print(f"z limit {z:.3f} m: {hits} control steps with a bar contact, cube ends at y = {y:.3f} m")


def episodes(args):
    from mpchgg_jax import evaluation as E
    from mpchgg_jax import policies as P
    env = P.make_eval_env(args.task, "mpc_hgg")
    planner, _ = P.load_planner(args.checkpoint, args.task, env.spec.observation_size)
    actor = P.default_actor_config(env.spec, env.spec.control_dt, actor_overrides={"finger": args.finger})
    policy = P.make_policy("mpc_hgg", env.spec, planner=planner, actor_config=actor)
    rec = P.make_episode_runner(env, policy, args.episodes)(jax.random.key(args.seed))
    coll, succ = np.asarray(rec.collision), np.asarray(rec.success).any(1)
    grip, obj, obst = np.asarray(rec.grip)[:, 1:], np.asarray(rec.achieved)[:, 1:], np.asarray(rec.obstacle_pos)[:, 1:]
    half = np.array([o.half_size for o in env.spec.obstacles])
    opening = np.asarray(rec.rl_action)[..., 3]
    slip = np.linalg.norm(obj - grip, axis=-1).max(axis=1)  # per episode, m
    print(f"{args.task} (fingers: {args.finger}): success {succ.mean():.3f}, collision-free "
          f"{(coll.sum(1) == 0).mean():.3f} over {args.episodes} episodes (seed {args.seed})")
    print(f"planner finger command > 0 in {(opening > 0).mean():.1%} of steps, > 0.19 (open past the cube) in "
          f"{(opening > 0.19).mean():.1%}; largest object-grip distance per episode: median "
          f"{100 * np.median(slip):.1f} cm, in failed episodes {[round(100 * float(x), 1) for x in slip[~succ]]} cm")
    counts, rows = Counter(), E.collision_report(rec, env.spec.control_dt)
    for r in rows:
        e, t = r["episode"], r["step"]
        clearance = np.max(np.abs(obj[e, t] - obst[e, t]) - half - 0.025, axis=-1)  # held cube half-size
        k = int(np.argmin(clearance))
        counts[(env.spec.obstacles[k].name, r["branch"])] += 1
        if args.verbose:
            print(f"  ep {e} step {t}: {env.spec.obstacles[k].name}, {r['branch']}, grip z {grip[e, t, 2]:.3f}, "
                  f"object z {obj[e, t, 2]:.3f}")
    print(f"collision events by (nearest obstacle, branch): {dict(counts)} ({len(rows)} events)")
    for e in np.nonzero(~succ)[0][:args.show_failures]:
        print(f"  failed ep {e}: goal {np.round(np.asarray(rec.goal)[e], 3)}, final grip {np.round(grip[e, -1], 3)}, "
              f"obstacles at the end {np.round(obst[e, -1, :, :2], 3).tolist()}")


def flag_misses(args):
    from mpchgg_jax.envs.tasks import get_task
    from mpchgg_jax.mpc.config import MPCConfig
    from mpchgg_jax.mpc.ipopt_reference import compare
    from mpchgg_jax.mpc.scenarios import random_scenarios
    from mpchgg_jax.mpc.solver import solve
    spec = get_task(args.task)
    for its in args.iterations:
        outer, inner = (int(x) for x in its.split("x"))
        cfg = MPCConfig.from_task(spec, outer_iterations=outer, inner_iterations=inner)
        sc = random_scenarios(jax.random.key(args.seed), spec, cfg, args.n)
        sol = jax.jit(jax.vmap(lambda a, b, c, d: solve(a, b, c, d, cfg)))(sc.x0, sc.subgoal, sc.centers, sc.half_sizes)
        st = compare(sc, sol, cfg)
        ipf = st["ipopt_feasible"]
        miss = np.nonzero(ipf & ~st["jax_feasible"])[0]
        slack, viol = np.asarray(sol.max_slack), np.asarray(sol.max_violation)
        print(f"{args.task} {its}: flag-feasible | IPOPT feasible {st['jax_feasible'][ipf].mean():.3f}, "
              f"{miss.size} misses")
        for k in miss:
            print(f"  max slack {slack[k]:.4f}, exact violation {viol[k]:.4f}, gap {100 * st['gap'][k]:.1f} %, "
                  f"same side {bool(st['same_side'][k])}")


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="what", required=True)
    c = sub.add_parser("crossing")
    c.add_argument("--z", type=float, nargs="+", default=[0.49, 0.495, 0.50, 0.51])
    e = sub.add_parser("episodes")
    e.add_argument("--task", default="DynamicLiftedObstacles")
    e.add_argument("--checkpoint", required=True)
    e.add_argument("--episodes", type=int, default=48)
    e.add_argument("--seed", type=int, default=5)
    e.add_argument("--show-failures", type=int, default=10)
    e.add_argument("--verbose", action="store_true", help="one line per collision event")
    e.add_argument("--finger", choices=["planner", "closed"], default="closed",
                   help="MPC-HGG finger rule (planner: the paper's; closed: the evaluation default)")
    f = sub.add_parser("flag-misses")
    f.add_argument("--task", default="DynamicMixedObstacles")
    f.add_argument("--n", type=int, default=300)
    f.add_argument("--seed", type=int, default=7)
    f.add_argument("--iterations", nargs="+", default=["4x4", "6x4"])
    args = ap.parse_args()
    {"crossing": crossing, "episodes": episodes, "flag-misses": flag_misses}[args.what](args)


if __name__ == "__main__":
    main()
