"""HGG matching time against K × P, on the current JAX device, next to scipy in the same run.

    python benchmarks/matching.py [--sizes 50x1000,256x4096,1024x4096] [--kinds uniform,hgg]
                                  [--repeats 7] [--selection] [--json PATH]

For each size and cost structure it times `mpchgg_jax.hgg.assign` (optax's jittable Hungarian
with the column mask; compile time measured apart) and `scipy.optimize.linear_sum_assignment` on
the host CPU, on the same matrix, and checks that the totals agree. `cb-in-jit` is
`assign(..., method="scipy")`, scipy called from inside a jitted function through
`jax.pure_callback` (transfers included). `uniform` costs are U(0, 1);
`hgg` costs have the structure of eq. 8 (distances between 3-d points, many near ties), which is
harder for the Hungarian method. `--selection` also times the whole `select_goals` step (critic
over the pool, chunked cost, matching, goals) with a DDPG-sized critic, T = 50.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy
from scipy.optimize import linear_sum_assignment

from mpchgg_jax import hgg as goals


def _versions() -> dict:
    out = {"jax_version": jax.__version__, "scipy_version": scipy.__version__,
           "numpy_version": np.__version__, "python_version": platform.python_version()}
    for mod in ("jaxlib", "optax", "mujoco"):
        try:
            out[f"{mod}_version"] = __import__(mod).__version__
        except Exception:  # noqa: BLE001 - a missing optional package is just not reported
            out[f"{mod}_version"] = None
    dev = jax.devices()[0]
    out["device"] = f"{dev.platform}:{getattr(dev, 'device_kind', '')}"
    out["host"] = platform.processor() or platform.machine()
    out["host_cpus"] = os.cpu_count()
    out["load_avg_1min"] = os.getloadavg()[0]  # other work on the host inflates the CPU timings
    return out


def _stats(times: list[float]) -> dict:
    q = np.percentile(times, [25, 75])
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times),
            "iqr_s": float(q[1] - q[0]), "repeats": len(times)}


def _spread(st: dict) -> str:
    return f"({1e3 * st['min_s']:.1f}-{1e3 * st['max_s']:.1f})"


def _costs(kind: str, k: int, p: int, rng: np.random.Generator) -> np.ndarray:
    if kind == "uniform":
        return rng.random((k, p), dtype=np.float32)
    if kind == "hgg":
        # c·‖m(ŝ0) − m(s0)‖ + ‖ĝ − m(s_t*)‖ with targets and pool states in a table-sized box
        box = np.array([0.5, 0.7, 0.05])
        s0_t, g_t = rng.random((k, 3)) * box, rng.random((k, 3)) * box
        s0_p, g_p = rng.random((p, 3)) * box, rng.random((p, 3)) * box
        c = 3.0 * np.linalg.norm(s0_t[:, None] - s0_p[None], axis=-1)
        c += np.linalg.norm(g_t[:, None] - g_p[None], axis=-1)
        return c.astype(np.float32)
    raise ValueError(f"unknown cost kind {kind!r} (uniform, hgg)")


def _time(fn, repeats: int) -> list[float]:
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        out.append(time.perf_counter() - t0)
    return out


def bench_matching(kind: str, k: int, p: int, repeats: int, seed: int) -> dict:
    rng = np.random.default_rng(seed)
    cost = _costs(kind, k, p, rng)
    cost_d = jax.device_put(jnp.asarray(cost))
    valid_d = jax.device_put(jnp.ones((p,), bool))
    jax.clear_caches()  # so that each row's compile time is a real compile, not a cache hit
    t0 = time.perf_counter()
    compiled = jax.jit(goals.assign).lower(cost_d, valid_d).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(cost_d, valid_d))  # warm-up
    jax_times = _time(lambda: compiled(cost_d, valid_d), repeats)
    out = compiled(cost_d, valid_d)

    cb = jax.jit(lambda c, v: goals.assign(c, v, method="scipy")).lower(cost_d, valid_d).compile()
    jax.block_until_ready(cb(cost_d, valid_d))
    cb_times = _time(lambda: cb(cost_d, valid_d), repeats)

    cost64 = cost.astype(np.float64)
    ref = {}

    def run_scipy():
        ref["rc"] = linear_sum_assignment(cost64)
        return 0

    run_scipy()
    scipy_times = _time(run_scipy, repeats)
    rows, cols = ref["rc"]
    ref_total = float(cost64[rows, cols].sum())
    col = np.asarray(out.col)
    ours = float(cost64[np.arange(k), col].sum())
    j, s = _stats(jax_times), _stats(scipy_times)
    return {"bench": "matching", "kind": kind, "K": k, "P": p, "compile_s": compile_s, "jax": j,
            "scipy": s, "ratio_jax_over_scipy": j["median_s"] / s["median_s"],
            "scipy_callback_in_jit": _stats(cb_times),
            "total_jax": ours, "total_scipy": ref_total,
            "rel_diff": abs(ours - ref_total) / max(abs(ref_total), 1e-12),
            "distinct": len(set(col.tolist())) == k}


def bench_selection(k: int, p: int, repeats: int, seed: int, horizon: int = 50, obs_dim: int = 34,
                    hidden: int = 256) -> dict:
    """The whole HGG step: critic over P·(T+1) pool states, chunked eq.-8 cost, matching, goals."""
    key = jax.random.key(seed)
    k_pool, k_tgt, k_w, k_sel = jax.random.split(key, 4)
    ks = jax.random.split(k_w, 3)
    sizes = [obs_dim + 3 + 4, hidden, hidden, 1]
    params = [(jax.random.normal(kk, (a, b)) / np.sqrt(a), jnp.zeros(b)) for kk, a, b in
              zip(ks, sizes[:-1], sizes[1:])]

    def critic(params, obs, goal):
        # Q(s‖g, π(s‖g)) stand-in: the action is a fixed function of the input, as with a real actor
        x = jnp.concatenate([obs, goal], axis=-1)
        x = jnp.concatenate([x, jnp.tanh(x[..., :4])], axis=-1)
        for w, b in params[:-1]:
            x = jax.nn.relu(x @ w + b)
        w, b = params[-1]
        return (x @ w + b)[..., 0]

    cfg = goals.HGGConfig(max_dist=0.6, pool_size=p, num_targets=k)
    pool = goals.init_pool(p, obs_dim, horizon)
    kp1, kp2 = jax.random.split(k_pool)
    walk = jnp.cumsum(0.02 * jax.random.normal(kp1, (p, horizon + 1, 3)), axis=1)
    pool, _ = goals.insert(pool, jax.random.uniform(kp2, (p, obs_dim)), walk[:, 0], walk)
    kt = jax.random.split(k_tgt, 3)
    targets = goals.Targets(init_obs=jax.random.uniform(kt[0], (k, obs_dim)),
                            init_goal=0.1 * jax.random.normal(kt[1], (k, 3)),
                            goal=0.3 * jax.random.normal(kt[2], (k, 3)))
    num_envs = max(k, 1024)

    def step(key, pool, targets, params):
        return goals.select_goals(key, pool, targets, lambda o, g: critic(params, o, g), cfg, num_envs)

    t0 = time.perf_counter()
    compiled = jax.jit(step).lower(k_sel, pool, targets, params).compile()
    compile_s = time.perf_counter() - t0
    jax.block_until_ready(compiled(k_sel, pool, targets, params))
    times = _time(lambda: compiled(k_sel, pool, targets, params), repeats)
    cost_only = jax.jit(lambda pool, targets, params: goals.cost_matrix(
        pool, targets, goals.pool_values(pool, lambda o, g: critic(params, o, g), cfg)[0], cfg)
    ).lower(pool, targets, params).compile()
    jax.block_until_ready(cost_only(pool, targets, params))
    cost_times = _time(lambda: cost_only(pool, targets, params), repeats)
    return {"bench": "selection", "K": k, "P": p, "T": horizon, "B": num_envs, "compile_s": compile_s,
            "jax": _stats(times), "cost_part": _stats(cost_times)}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", default="50x1000,256x4096,1024x4096",
                    help="comma-separated KxP sizes")
    ap.add_argument("--kinds", default="uniform,hgg", help="cost structures: uniform, hgg")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--selection", action="store_true", help="also time the whole select_goals step")
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args(argv)
    sizes = [tuple(int(x) for x in s.lower().split("x")) for s in args.sizes.split(",") if s]
    env = _versions()
    print(f"device {env['device']}  jax {env['jax_version']}  optax {env['optax_version']}  "
          f"scipy {env['scipy_version']}  host {env['host']} x{env['host_cpus']} "
          f"(load {env['load_avg_1min']:.1f})")
    rows = []
    hdr = (f"{'kind':8} {'K':>5} {'P':>6} {'compile s':>9} {'jax ms':>9} {'(min-max)':>17} "
           f"{'scipy ms':>9} {'(min-max)':>17} {'jax/scipy':>9} {'rel diff':>9} {'cb-in-jit ms':>12}")
    print(hdr)
    print("-" * len(hdr))
    for kind in args.kinds.split(","):
        for k, p in sizes:
            r = bench_matching(kind, k, p, args.repeats, args.seed) | env
            rows.append(r)
            j, s = r["jax"], r["scipy"]
            print(f"{kind:8} {k:5d} {p:6d} {r['compile_s']:9.2f} {1e3 * j['median_s']:9.2f} "
                  f"{_spread(j):>17} {1e3 * s['median_s']:9.2f} {_spread(s):>17} "
                  f"{r['ratio_jax_over_scipy']:9.2f} {r['rel_diff']:9.1e} "
                  f"{1e3 * r['scipy_callback_in_jit']['median_s']:12.2f}", flush=True)
            if not r["distinct"] or r["rel_diff"] > 1e-4:
                print(f"  WARNING: assignment distinct={r['distinct']}, rel diff {r['rel_diff']:.2e}")
    if args.selection:
        print(f"\n{'select_goals':12} {'K':>5} {'P':>6} {'T':>4} {'compile s':>9} {'total ms':>9} "
              f"{'cost part ms':>12}")
        for k, p in sizes:
            r = bench_selection(k, p, args.repeats, args.seed) | env
            rows.append(r)
            print(f"{'':12} {k:5d} {p:6d} {r['T']:4d} {r['compile_s']:9.2f} "
                  f"{1e3 * r['jax']['median_s']:9.2f} {1e3 * r['cost_part']['median_s']:12.2f}", flush=True)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=1)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    main()
