"""MPC actor latency (issue 4): the whole Algorithm 2 step at batch 1, solve throughput against batch
size, and forward vs forward + backward, on whatever device JAX runs on. Compile time is reported
apart; every call is host-synchronised (``block_until_ready``). The reference in the same run is
CasADi + IPOPT on the same batch-1 problems (median per solve), and the paper's "< 3 ms per step".

    python benchmarks/mpc_latency.py [--task DynamicSquareObstacles] [--batches 1,16,256,4096]
                                     [--outer 4 --inner 4] [--horizon 8] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpchgg_jax import get_task
from mpchgg_jax.envs.obstacles import sample_obstacle_params
from mpchgg_jax.mpc import ActorConfig, MPCConfig, init_state, prediction, solve, step
from mpchgg_jax.mpc.ipopt_reference import IpoptReference
from mpchgg_jax.mpc.scenarios import random_scenarios

PAPER_STEP_MS = 3.0


def _time(fn, args, repeats):
    jax.block_until_ready(fn(*args))
    out = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*args))
        out.append(time.perf_counter() - t)
    return np.asarray(out)


def _compile_time(fn, args):
    t = time.perf_counter()
    jax.block_until_ready(fn(*args))
    return time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--task", default="DynamicSquareObstacles")
    ap.add_argument("--batches", default="1,16,256,4096", help="comma-separated batch sizes")
    ap.add_argument("--outer", type=int, default=None, help="outer iterations (default: config default)")
    ap.add_argument("--inner", type=int, default=None, help="inner iterations")
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=200)
    ap.add_argument("--ipopt", type=int, default=50, help="IPOPT problems timed (0: skip)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()

    spec = get_task(args.task)
    kw = {"horizon": args.horizon}
    if args.outer:
        kw["outer_iterations"] = args.outer
    if args.inner:
        kw["inner_iterations"] = args.inner
    mpc = MPCConfig.from_task(spec, **kw)
    actor = ActorConfig(mpc=mpc, control_dt=0.01)
    env = {"jax": jax.__version__, "mujoco": mujoco.__version__, "device": str(jax.devices()[0]),
           "backend": jax.default_backend(), "task": args.task, "horizon": mpc.horizon,
           "outer": mpc.outer_iterations, "inner": mpc.inner_iterations}
    rows = []

    # (b) the whole actor step at batch 1: prediction (true motion) + solve + fallback + conversion.
    key_obs, key_sc = jax.random.split(jax.random.key(0))
    params = sample_obstacle_params(key_obs, spec)
    obs = jnp.zeros(spec.observation_size).at[0:3].set(jnp.asarray(spec.gripper_start)).at[20:23].set(jnp.array([0.0, -0.4, 0.0]))
    goal = jnp.asarray(spec.goal_center)
    rl = jnp.array([0.0, -1.0, 0.0, 0.0])

    @jax.jit
    def actor_step(state, obs, t):
        centers = prediction.true_motion(params, t, mpc)
        return step(state, obs, goal, rl, centers, params.half_size, actor)

    st = init_state(actor)
    t0 = jnp.float32(0.5)
    comp = _compile_time(actor_step, (st, obs, t0))
    lat = _time(actor_step, (st, obs, t0), args.repeats)
    rows.append({"what": "actor_step", "batch": 1, "compile_s": comp, "ms_median": float(np.median(lat) * 1e3),
                 "ms_p99": float(np.percentile(lat, 99) * 1e3), "paper_ms": PAPER_STEP_MS,
                 "ratio_vs_paper": PAPER_STEP_MS / float(np.median(lat) * 1e3)})

    # (a) one solve at batch 1 vs IPOPT on the same problems.
    sc = random_scenarios(key_sc, spec, mpc, max(args.ipopt, 1))
    one = jax.jit(lambda x0, g, c, h: solve(x0, g, c, h, mpc))
    a0 = (sc.x0[0], sc.subgoal[0], sc.centers[0], sc.half_sizes[0])
    comp = _compile_time(one, a0)
    lat = _time(one, a0, args.repeats)
    row = {"what": "solve", "batch": 1, "compile_s": comp, "ms_median": float(np.median(lat) * 1e3),
           "ms_p99": float(np.percentile(lat, 99) * 1e3)}
    if args.ipopt:
        ref = IpoptReference(mpc)
        scn = jax.tree.map(np.asarray, sc)
        ips = [ref.solve(scn.x0[k], scn.subgoal[k], scn.centers[k], scn.half_sizes[k]).seconds for k in range(args.ipopt)]
        row["ipopt_ms_median"] = float(np.median(ips) * 1e3)
        row["speedup_vs_ipopt"] = row["ipopt_ms_median"] / row["ms_median"]
    rows.append(row)

    # (c, d) throughput vs batch size, forward and forward + backward (d cost / d sub-goal, centres).
    def fwd(s):
        return jax.vmap(lambda x0, g, c, h: solve(x0, g, c, h, mpc).cost)(s.x0, s.subgoal, s.centers, s.half_sizes)

    def fwd_bwd(s):
        f = lambda g, c: jnp.sum(fwd(s.replace(subgoal=g, centers=c)))
        return jax.grad(f, argnums=(0, 1))(s.subgoal, s.centers)

    for b in [int(x) for x in args.batches.split(",")]:
        sb = random_scenarios(jax.random.key(b), spec, mpc, b)
        for name, fn in (("forward", jax.jit(fwd)), ("forward+backward", jax.jit(fwd_bwd))):
            comp = _compile_time(fn, (sb,))
            lat = _time(fn, (sb,), max(3, min(args.repeats, 20)))
            med = float(np.median(lat))
            rows.append({"what": name, "batch": b, "compile_s": comp, "ms_median": med * 1e3,
                         "ms_p99": float(np.percentile(lat, 99) * 1e3), "solves_per_s": b / med})

    for r in rows:
        r.update(env)
    print(f"device {env['device']}, jax {env['jax']}, mujoco {env['mujoco']}, {args.task}, "
          f"H={mpc.horizon}, {mpc.outer_iterations}x{mpc.inner_iterations} iterations")
    print(f"{'what':18s} {'batch':>6s} {'ms med':>9s} {'ms p99':>9s} {'solves/s':>11s} {'compile s':>9s}  reference")
    for r in rows:
        ref = ""
        if "speedup_vs_ipopt" in r:
            ref = f"IPOPT {r['ipopt_ms_median']:.2f} ms ({r['speedup_vs_ipopt']:.1f}x)"
        elif "paper_ms" in r:
            ref = f"paper < {r['paper_ms']} ms ({r['ratio_vs_paper']:.1f}x under)"
        sps = f"{r['solves_per_s']:11.0f}" if "solves_per_s" in r else f"{'':11s}"
        print(f"{r['what']:18s} {r['batch']:6d} {r['ms_median']:9.3f} {r['ms_p99']:9.3f} {sps} {r['compile_s']:9.1f}  {ref}")
    fb = {(r["what"], r["batch"]): r["ms_median"] for r in rows}
    for b in [int(x) for x in args.batches.split(",")]:
        print(f"backward/forward at batch {b}: {fb[('forward+backward', b)] / fb[('forward', b)]:.2f}x")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"env": env, "rows": rows}, f, indent=1)


if __name__ == "__main__":
    main()
