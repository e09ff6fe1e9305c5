"""Diagnostics behind figures quoted in docs/benchmarks.md (not timings).

    python benchmarks/diagnose.py crossing                      # Lifted bar contacts at several z limits
    python benchmarks/diagnose.py episodes --task DynamicLiftedObstacles \\
        --checkpoint runs/hgg-cpu/lifted-hgg-eta-1 --episodes 48 --seed 5     # MPC-HGG failures, collisions
    python benchmarks/diagnose.py flag-misses --task DynamicMixedObstacles --n 300
    python benchmarks/diagnose.py contacts [--mjx-check]   # touching contacts against the MJX cap
    python benchmarks/diagnose.py restarts --task DynamicRectObstacles --checkpoint runs/rect-fast/best-s1-c26 \
        --episodes 200 --seed 3000 [--episode 112 --steps 20 42]   # infeasible steps re-solved from other starts
    python benchmarks/diagnose.py mpc-paths --task DynamicLiftedObstacles --episodes 100 --seed 3000

``crossing``: carry Lifted's held cube over the bar at the top of the workspace for each z limit
(moving obstacles parked away, C MuJoCo): control steps with a bar contact.
``episodes``: MPC-HGG episodes with a planner: success, collision-free rate, each collision event's
nearest obstacle (box distance of the held object), the Algorithm-2 branch that played its onset
(mpchgg_jax.eval.scoring.collision_report), the grip and object heights, and each failed episode's
final grip and obstacle positions, the steps the stall escape chose the sub-goal and the grip's
distance to each keep-out box over the last 1.5 s; how often the planner's finger command opens the grasp and how far
the cube got from the grip (``--finger planner`` passes that command on, the paper's rule; the
evaluation's default 'closed' holds the grasp).
``flag-misses``: random MPC problems where IPOPT is feasible and the JAX solve's flag is not: max
slack, exact violation, side and cost gap, per iteration count.
``contacts``: random full-speed driving into the moving obstacles (C MuJoCo, a new random target
every 10 control steps; Rect and Lifted open the fingers in 10 % of the steps): per substep, how many
condim-3 contacts (all but the finger pads') touch at once, against ``TaskSpec.max_contacts``.
``--mjx-check``: the same random-action MJX rollout of ``--check-task`` with the cap and without,
and the largest difference of their observations.
``restarts``: MPC-HGG episodes of the actor without restarts; each infeasible step's problem (start
velocity by finite difference of the grip path) solved again from the restart guesses and from full
input along ±x and ±y: how many of those steps each start makes feasible. ``--episode E --steps A B``
lists steps A..B of episode E: the grip speed, the recorded slack, each start's, and IPOPT's best
over five starts.
``mpc-paths``: the MPC baseline without and with the default restarts: success, infeasible steps,
and per successful / failed episode the highest grip z, the final grip and its distance to the goal.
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
    from mpchgg_jax.eval import policies as P
    from mpchgg_jax.eval import scoring as E
    env = P.make_eval_env(args.task, "mpc_hgg")
    planner, _ = P.load_planner(args.checkpoint, args.task, env.spec.observation_size)
    over = {"finger": args.finger} | ({"restarts": ()} if args.no_restarts else {})
    actor = P.default_actor_config(env.spec, env.spec.control_dt, actor_overrides=over)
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
            print(f"  ep {e} step {t}: {env.spec.obstacles[k].name}, {r['branch']}, after {r['infeasible_for']} "
                  f"infeasible solves, grip {r['grip_speed']:.2f} m/s, obstacle {r['obstacle_speed']:.2f} m/s, "
                  f"grip z {grip[e, t, 2]:.3f}, object z {obj[e, t, 2]:.3f}")
    print(f"collision events by (nearest obstacle, branch): {dict(counts)} ({len(rows)} events)")
    from mpchgg_jax.mpc.stall import keepout_extent
    ext = np.asarray(keepout_extent(jax.numpy.asarray(half, jax.numpy.float32), actor.mpc))[:, :2]
    escaping = np.zeros(succ.shape + (1,), bool) if rec.escaping is None else np.asarray(rec.escaping)
    last = int(round(1.5 / env.spec.control_dt))  # the episode's last 1.5 s
    for e in np.nonzero(~succ)[0][:args.show_failures]:
        # the grip's distance to each keep-out box in the plane, as the stall escape measures it
        gap = np.max(np.abs(grip[e, -last:, None, :2] - obst[e, -last:, :, :2]) - ext, axis=-1)  # (T, O), m
        print(f"  failed ep {e}: goal {np.round(np.asarray(rec.goal)[e], 3)}, final grip {np.round(grip[e, -1], 3)}, "
              f"obstacles at the end {np.round(obst[e, -1, :, :2], 3).tolist()}; stall escape chose "
              f"{int(escaping[e].sum())} steps' sub-goal; grip to each keep-out in the last 1.5 s: "
              + ", ".join(f"{100 * g.min():.1f}..{100 * g.max():.1f} cm" for g in gap.T))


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


def contacts(args):
    import jax.numpy as jnp
    import mujoco

    from mpchgg_jax.envs import scene
    from mpchgg_jax.envs.obstacles import obstacle_state, sample_obstacle_params
    from mpchgg_jax.envs.tasks import get_task
    where = jax.jit(lambda p, t: obstacle_state(p, t)[0])
    for name in args.tasks if args.episodes > 0 else ():
        spec = get_task(name)
        m = scene.build_model(spec)
        d = mujoco.MjData(m)
        rng = np.random.default_rng(args.seed)
        mocap = [m.body(o.name).mocapid[0] for o in spec.obstacles]
        jo = m.joint("object").qposadr[0]
        closed = scene.closed_finger_target(spec)
        counts = []
        for ep in range(args.episodes):
            mujoco.mj_resetData(m, d)
            d.qpos[3:5] = scene.OBJECT_HALF
            d.qpos[jo:jo + 3], d.qpos[jo + 3] = spec.object_start_position, 1.0
            params = sample_obstacle_params(jax.random.PRNGKey(ep), spec)
            mujoco.mj_forward(m, d)
            g0 = np.asarray(spec.gripper_start)
            for t in range(spec.episode_steps):
                grip = d.site("grip").xpos.copy()
                if t % 10 == 0:
                    want = rng.uniform(spec.workspace_low, spec.workspace_high)
                d.ctrl[:3] = np.clip(want, grip - spec.max_lead, grip + spec.max_lead) - g0
                d.ctrl[3:] = closed if (spec.blocked_gripper or rng.random() < 0.9) else scene.FINGER_OPEN
                for _ in range(spec.substeps):
                    pos = np.asarray(where(params, jnp.float32(d.time)))
                    for i, mid in enumerate(mocap):
                        d.mocap_pos[mid] = pos[i]
                    mujoco.mj_step(m, d)
                    counts.append(sum(1 for c in d.contact[:d.ncon] if c.dim == 3))
        c = np.asarray(counts)
        print(f"{name}: touching condim-3 contacts per substep: max {c.max()}, 99.9th percentile "
              f"{np.percentile(c, 99.9):.0f}, mean {c.mean():.2f}; above the MJX cap "
              f"({spec.max_contacts}) in {np.mean(c > spec.max_contacts):.4%} of {c.size} substeps", flush=True)
    if args.mjx_check:
        import mpchgg_jax as M
        obs = {}
        for cap in (None, -1):
            env = M.make_env(args.check_task, physics="mjx", mjx_max_contacts=cap)

            def roll(key, env=env):
                def body(s, k):
                    a = jax.random.uniform(k, (env.action_size,), minval=-1.0, maxval=1.0).at[3].set(-1.0)
                    s = env.step(s, a)
                    return s, (s.obs.observation, s.info.collision)
                return jax.lax.scan(body, env.reset(key), jax.random.split(key, args.check_steps))[1]
            obs[cap] = jax.tree.map(np.asarray, jax.jit(jax.vmap(roll))(
                jax.random.split(jax.random.PRNGKey(0), args.check_envs)))
        diff = np.abs(obs[None][0] - obs[-1][0])
        print(f"{args.check_task}, MJX, {args.check_envs} envs x {args.check_steps} control steps of random actions "
              f"(fingers closed): collision steps {obs[None][1].mean():.3f} capped / {obs[-1][1].mean():.3f} "
              f"uncapped, largest difference of grip and object positions {diff[..., :6].max():.2e} m, of any "
              f"observation entry {diff.max():.2e}")


def _guesses(x0, centers, half, actor):
    """{name: (H, 3) first guess}: the restart guesses and full input along ±x, ±y."""
    import jax.numpy as jnp

    from mpchgg_jax.mpc.actor import RESTART_STARTS, restart_guesses
    H, a = actor.mpc.horizon, actor.mpc.a_max
    g = restart_guesses(x0, centers, half, actor.replace(restarts=RESTART_STARTS))
    out = dict(zip(RESTART_STARTS, g))
    for name, d in (("+x", (1, 0, 0)), ("-x", (-1, 0, 0)), ("+y", (0, 1, 0)), ("-y", (0, -1, 0))):
        out[name] = jnp.broadcast_to(a * jnp.asarray(d, jnp.float32), (H, 3))
    return out


def restarts(args):
    import jax.numpy as jnp

    from mpchgg_jax.eval import policies as P
    from mpchgg_jax.mpc import solve
    env = P.make_eval_env(args.task, "mpc_hgg")
    planner, _ = P.load_planner(args.checkpoint, args.task, env.spec.observation_size)
    actor = P.default_actor_config(env.spec, env.spec.control_dt, actor_overrides={"restarts": ()})
    rec = P.make_episode_runner(env, P.make_policy("mpc_hgg", env.spec, planner=planner, actor_config=actor),
                                args.episodes)(jax.random.key(args.seed))
    cfg, dt = actor.mpc, env.spec.control_dt
    half = jnp.asarray([o.half_size for o in env.spec.obstacles], jnp.float32)
    grip, sub, pred = np.asarray(rec.grip), np.asarray(rec.subgoal), np.asarray(rec.predicted)
    slack = jax.jit(lambda x, g, c, w: solve(x, g, c, half, cfg, warm_start=w).max_slack)

    def problem(e, t):
        x0 = jnp.asarray(np.concatenate([grip[e, t], (grip[e, t] - grip[e, t - 1]) / dt]), jnp.float32)
        return x0, jnp.asarray(sub[e, t]), jnp.asarray(pred[e, t])

    steps = [(e, t) for e, t in np.argwhere(~np.asarray(rec.feasible)) if t > 0]
    made = Counter()
    for e, t in steps:
        x0, g, c = problem(e, t)
        ok = {k: float(slack(x0, g, c, w)) <= cfg.slack_tol for k, w in _guesses(x0, c, half, actor).items()}
        made.update(k for k, v in ok.items() if v)
        made["escape or brake"] += ok["escape"] or ok["brake"]
    print(f"{args.task}, {args.episodes} episodes (seed {args.seed}): {len(steps)} infeasible steps; made feasible "
          f"by a solve from: " + ", ".join(f"{k} {made[k] / max(len(steps), 1):.0%}"
                                           for k in ("zero", "escape", "brake", "+x", "-x", "+y", "-y", "escape or brake")))
    if args.episode is None:
        return
    from mpchgg_jax.mpc.ipopt_reference import IpoptReference
    ref = IpoptReference(cfg)
    for t in range(max(args.steps[0], 1), args.steps[1] + 1):
        x0, g, c = problem(args.episode, t)
        guesses = _guesses(x0, c, half, actor)
        ours = {k: float(slack(x0, g, c, w)) for k, w in guesses.items()}
        ip = min(float(ref.solve(np.asarray(x0), np.asarray(g), np.asarray(c), np.asarray(half),
                                 warm_start=np.asarray(guesses[k]) * 0.5).slack.max())
                 for k in ("zero", "+x", "-x", "+y", "-y"))
        state = "feasible  " if rec.feasible[args.episode, t] else "infeasible"
        print(f"  step {t:3d} {state} grip speed {float(jnp.linalg.norm(x0[3:])):.2f} m/s, recorded slack "
              f"{float(rec.max_slack[args.episode, t]):.4f}; from "
              + " ".join(f"{k} {v:.4f}" for k, v in ours.items()) + f"; IPOPT best of 5 starts {ip:.4f}")


def mpc_paths(args):
    from mpchgg_jax.eval import policies as P
    env = P.make_eval_env(args.task, "mpc")
    for r in (("restarts", None), ("no restarts", ())):
        over = {} if r[1] is None else {"restarts": r[1]}
        actor = P.default_actor_config(env.spec, env.spec.control_dt, actor_overrides=over)
        rec = P.make_episode_runner(env, P.make_policy("mpc", env.spec, actor_config=actor),
                                    args.episodes)(jax.random.key(args.seed))
        won, grip, goal = np.asarray(rec.success).any(1), np.asarray(rec.grip), np.asarray(rec.goal)
        print(f"{args.task} MPC, {r[0]} {actor.restarts}: success {won.mean():.2f}, infeasible steps "
              f"{1 - np.asarray(rec.feasible).mean():.0%}")
        for name, m in (("successful", won), ("failed", ~won)):
            if m.any():
                print(f"  {name} episodes: highest grip z median {np.median(grip[m, :, 2].max(1)):.3f} m, final grip "
                      f"median {np.round(np.median(grip[m, -1], 0), 3)}, final distance to the goal median "
                      f"{np.median(np.linalg.norm(grip[m, -1] - goal[m], axis=-1)):.3f} m")


def main():
    from mpchgg_jax import runtime
    runtime.configure()  # before JAX's first computation: the XLA:CPU workaround the mpchgg commands set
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
    e.add_argument("--no-restarts", action="store_true", help="the actor without restarts (Algorithm 2's single solve)")
    f = sub.add_parser("flag-misses")
    f.add_argument("--task", default="DynamicMixedObstacles")
    f.add_argument("--n", type=int, default=300)
    f.add_argument("--seed", type=int, default=7)
    f.add_argument("--iterations", nargs="+", default=["4x4", "6x4"])
    k = sub.add_parser("contacts")
    k.add_argument("--tasks", nargs="+", default=["DynamicSquareObstacles", "DynamicMixedObstacles",
                                                   "DynamicRectObstacles", "DynamicLiftedObstacles"])
    k.add_argument("--episodes", type=int, default=40)
    k.add_argument("--seed", type=int, default=1)
    k.add_argument("--mjx-check", action="store_true")
    k.add_argument("--check-task", default="DynamicRectObstacles")
    k.add_argument("--check-envs", type=int, default=16)
    k.add_argument("--check-steps", type=int, default=25)
    r = sub.add_parser("restarts")
    r.add_argument("--task", default="DynamicRectObstacles")
    r.add_argument("--checkpoint", required=True)
    r.add_argument("--episodes", type=int, default=200)
    r.add_argument("--seed", type=int, default=3000)
    r.add_argument("--episode", type=int, default=None, help="list the steps of this episode")
    r.add_argument("--steps", type=int, nargs=2, default=[20, 42], metavar=("FIRST", "LAST"))
    m = sub.add_parser("mpc-paths")
    m.add_argument("--task", default="DynamicLiftedObstacles")
    m.add_argument("--episodes", type=int, default=100)
    m.add_argument("--seed", type=int, default=3000)
    args = ap.parse_args()
    {"crossing": crossing, "episodes": episodes, "flag-misses": flag_misses, "contacts": contacts,
     "restarts": restarts, "mpc-paths": mpc_paths}[args.what](args)


if __name__ == "__main__":
    main()
