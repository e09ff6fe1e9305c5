"""Latency of the whole MPC-HGG step next to the paper's "< 3 ms per timestep".

One step = planner forward + obstacle prediction + MPC solve + Algorithm-2 fallback + conversion to
the env's position action (``mpchgg_jax.eval.policies.make_policy('mpc_hgg', ...).step``, the evaluation's
default actor, recorded in each row), jitted.
At batch 1 each call is host-synchronised (``block_until_ready``) and timed alone; the env is
stepped between calls (untimed) so the states, warm starts and fallbacks are those of real
episodes. At ``--batch`` the vmapped step's time per call is divided by the batch (per-env cost).
References measured in the same run: the MPC-only step (no planner) and the planner forward alone.

    python benchmarks/mpc_hgg_latency.py [--tasks DynamicSquareObstacles ...] [--steps 300]
        [--batch 200] [--checkpoint 'runs/{task}-s0'] [--json PATH]
"""

from __future__ import annotations

import argparse
import json
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np

from mpchgg_jax.envs.tasks import PAPER_TASKS
from mpchgg_jax.eval import policies as P
from mpchgg_jax.eval.report import PAPER_CLAIM_LATENCY_MS
from mpchgg_jax.runtime import pin_to_cpu_core


def _planner(args, task, obs_size):
    if args.checkpoint:
        return P.load_planner(args.checkpoint, task, obs_size)[0], "checkpoint"
    hidden = tuple(int(h) for h in args.hidden.split(","))
    return P.random_planner(jax.random.key(0), obs_size, hidden), f"random {hidden}"


def _latency_batch1(env, policy, steps: int, seed: int, env_step, reset):
    """Host-synchronised per-call times (s) of the jitted step at batch 1, along real episodes
    (``env_step`` and ``reset`` jitted once per task and shared by the variants)."""
    step = jax.jit(policy.step)
    key = jax.random.key(seed)
    state, carry = reset(key), policy.init()
    t = time.perf_counter()
    action, c2, _ = jax.block_until_ready(step(carry, state))
    compile_s = time.perf_counter() - t
    times = []
    for i in range(steps):
        if int(state.step) >= env.spec.episode_steps:
            state, carry = reset(jax.random.fold_in(key, i)), policy.init()
        t = time.perf_counter()
        action, carry, _ = step(carry, state)
        jax.block_until_ready((action, carry))
        times.append(time.perf_counter() - t)
        state = env_step(state, action)
    return np.asarray(times), compile_s


def _per_env_batch(env, policy, batch: int, repeats: int, seed: int, env_step, states):
    """Median s per env of the vmapped step at ``batch`` (states from a few real steps; the vmapped
    ``env_step`` and the reset ``states`` shared by the variants)."""
    step = jax.jit(jax.vmap(policy.step))
    carry = jax.vmap(lambda _: policy.init())(jnp.arange(batch))
    t = time.perf_counter()
    jax.block_until_ready(step(carry, states))
    compile_s = time.perf_counter() - t
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        action, carry, _ = step(carry, states)
        jax.block_until_ready((action, carry))
        times.append(time.perf_counter() - t)
        states = env_step(states, action)
    times = np.asarray(times)
    return float(np.median(times)) / batch, float(np.min(times)) / batch, float(np.max(times)) / batch, compile_s


def main(argv=None) -> list[dict]:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tasks", nargs="+", default=list(PAPER_TASKS))
    ap.add_argument("--steps", type=int, default=300, help="timed batch-1 calls per task")
    ap.add_argument("--batch", type=int, default=200, help="batch of the per-env cost")
    ap.add_argument("--repeats", type=int, default=20, help="timed calls at --batch")
    ap.add_argument("--predictor", default="true", choices=P.PREDICTORS)
    ap.add_argument("--checkpoint", default=None, help="planner export ('{task}' filled in); default random")
    ap.add_argument("--hidden", default="256,256,256", help="random planner widths (the paper's size)")
    ap.add_argument("--physics", default="auto", choices=("auto", "mjx", "native"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--cpu-core", type=int, default=None,
                    help="pin the process to this CPU core before JAX starts (batch-1 latency without cross-core wake-ups; see mpchgg_jax.runtime)")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    if args.cpu_core is not None:
        try:
            pin_to_cpu_core(args.cpu_core)
        except (ValueError, NotImplementedError) as e:
            ap.error(str(e))
    meta = {"device": str(jax.devices()[0].device_kind), "backend": jax.default_backend(), "jax": jax.__version__,
            "mujoco": mujoco.__version__, "python": platform.python_version(), "machine": platform.machine(),
            "cpu_core": args.cpu_core}
    rows = []
    print(f"device {meta['device']} ({meta['backend']}), jax {meta['jax']}, mujoco {meta['mujoco']}; "
          f"paper: < {PAPER_CLAIM_LATENCY_MS} ms per timestep; "
          f"{f'pinned to core {args.cpu_core}' if args.cpu_core is not None else 'not pinned'}")
    print(f"{'task':24s} {'what':22s} {'p50 ms':>8s} {'p99 ms':>8s} {'p99/3ms':>8s} {'batch':>6s} {'µs/env':>9s}",
          flush=True)

    def emit(r):  # print and save each row as it comes (a cut-off run keeps what it measured)
        rows.append(r)
        b = f"{r['batch']:6d} {r['per_env_us']:9.1f}" if "per_env_us" in r else f"{'':6s} {'':9s}"
        print(f"{r['task']:24s} {r['what']:22s} {r['p50_ms']:8.3f} {r['p99_ms']:8.3f} "
              f"{r['p99_ms'] / PAPER_CLAIM_LATENCY_MS:8.2f} {b}", flush=True)
        if args.json:
            with open(args.json, "w") as f:
                json.dump(rows, f, indent=1)

    for task in args.tasks:
        env = P.make_eval_env(task, "mpc_hgg", physics=args.physics)
        planner, planner_kind = _planner(args, task, env.observation_size)
        env_step, reset = jax.jit(env.step), jax.jit(env.reset)
        batch_step = jax.jit(jax.vmap(env.step))
        states = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(args.seed), args.batch))
        fwd = jax.jit(planner)
        s = env.reset(jax.random.key(0))
        jax.block_until_ready(fwd(s.obs.observation, s.obs.desired_goal))
        t = []
        for _ in range(args.steps):
            t0 = time.perf_counter()
            jax.block_until_ready(fwd(s.obs.observation, s.obs.desired_goal))
            t.append(time.perf_counter() - t0)
        emit({"task": task, "what": "planner forward (ref.)", "planner": planner_kind,
              "p50_ms": float(np.percentile(t, 50) * 1e3), "p99_ms": float(np.percentile(t, 99) * 1e3),
              "calls": len(t), "paper_claim_ms": PAPER_CLAIM_LATENCY_MS, **meta})
        variants = {
            "mpc_hgg step": P.make_policy("mpc_hgg", env.spec, planner=planner, predictor=args.predictor),
            "mpc-only step (ref.)": P.make_policy("mpc", env.spec, predictor=args.predictor),
        }
        for name, policy in variants.items():
            lat, c1 = _latency_batch1(env, policy, args.steps, args.seed, env_step, reset)
            per_env, lo, hi, cb = _per_env_batch(env, policy, args.batch, args.repeats, args.seed, batch_step, states)
            emit({"task": task, "what": name, "planner": planner_kind if "hgg" in name else None,
                  "predictor": args.predictor, "p50_ms": float(np.percentile(lat, 50) * 1e3),
                  "p99_ms": float(np.percentile(lat, 99) * 1e3), "max_ms": float(lat.max() * 1e3),
                  "calls": int(lat.size), "compile_s": c1, "batch": args.batch,
                  "per_env_us": per_env * 1e6, "per_env_us_range": [lo * 1e6, hi * 1e6],
                  "batch_compile_s": cb, "paper_claim_ms": PAPER_CLAIM_LATENCY_MS,
                  "actor": P.actor_summary(policy.actor_config),
                  "p99_over_claim": float(np.percentile(lat, 99) * 1e3) / PAPER_CLAIM_LATENCY_MS, **meta})
    return rows


if __name__ == "__main__":
    main()
