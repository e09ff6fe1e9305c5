"""Where the seconds of a training run go: its cold compiles and one cycle's parts, in one process.

    python benchmarks/cycle_profile.py [--cycles 6] [--repeats 3] [--json PATH] [--trace-summary PATH]
        [-- train.py arguments]      # default: gpu-fast --task DynamicSquareObstacles --algo hgg --physics mjx

Run it with the persistent compile cache off (``MPCHGG_JAX_CACHE=off``; the script never turns it
on), so that every compile is cold. In order, each program traced (``lower``) and compiled apart:

- ``mjx_step_scan``: the reference, a bare ``jit(scan(scan(vmap(mjx.step))))`` of the env's own MJX
  model over one episode (T control steps × substeps) at the run's B, fixed controls;
- ``env_rollout``: the env alone over one episode (random actions: obstacle motion, observations,
  rewards, collision flags);
- ``collect``: the cycle's episode with the exploring policy (env + actor);
- ``hgg_select`` and ``hgg_observe``: HGG's goal selection (target resets, values, matching) and
  its pool insertion;
- ``updates``: the cycle's scan of HER sampling + DDPG updates; ``sample_only`` and
  ``update_only`` split it (sampling alone; updates on one fixed batch);
- ``cycle``: the whole compiled cycle (HGG + collect + store + normaliser + updates), what
  training runs; ``evaluate``: the learner's test evaluation.

Then each program's run time (median of ``--repeats``, every output blocked on), a real
``training.train`` loop of ``--cycles`` cycles (evaluations, logs, checkpoints and policy exports
as the command line writes them) with every part of the host loop timed, and, with
``--trace-summary``, a ``jax.profiler`` trace of one cycle summarised into a small JSON (device
busy time and the kernels that take it; the trace itself is not kept).
"""

from __future__ import annotations

import argparse
import functools
import glob
import gzip
import json
import os
import platform
import statistics
import tempfile
import time
from pathlib import Path

T_START = time.perf_counter()
import jax  # noqa: E402  (after T_START: the import is timed)
import jax.numpy as jnp  # noqa: E402  (likewise)

T_IMPORT_JAX = time.perf_counter() - T_START


def _block(tree):
    return jax.block_until_ready(tree)


def _stats(times):
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": len(times)}


def _versions() -> dict:
    import mujoco
    dev = jax.devices()[0]
    out = {"device": dev.device_kind, "backend": jax.default_backend(), "jax_version": jax.__version__,
           "mujoco_version": mujoco.__version__, "python_version": platform.python_version(),
           "host_cpus": os.cpu_count(), "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()),
           "compile_cache": os.environ.get("MPCHGG_JAX_CACHE", "(default)"),
           "matmul_precision": os.environ.get("JAX_DEFAULT_MATMUL_PRECISION", "(default)")}
    try:
        from importlib.metadata import version
        out["mujoco_mjx_version"] = version("mujoco-mjx")
        out["jaxlib_version"] = version("jaxlib")
    except Exception:  # noqa: BLE001 - a version we cannot read is just not reported
        pass
    return out


class Programs:
    """Lower and compile named programs one after the other, keeping the figures."""

    def __init__(self):
        self.compiled, self.rows = {}, {}

    def add(self, name: str, fn, *args, donate: tuple[int, ...] = ()):
        t0 = time.perf_counter()
        lowered = jax.jit(fn, donate_argnums=donate).lower(*args) if not hasattr(fn, "lower") else fn.lower(*args)
        t1 = time.perf_counter()
        compiled = lowered.compile()
        t2 = time.perf_counter()
        try:
            hlo_lines = lowered.as_text().count("\n")
        except Exception:  # noqa: BLE001  (a version lookup: any failure leaves the field empty)
            hlo_lines = None
        self.compiled[name] = compiled
        self.rows[name] = {"lower_s": t1 - t0, "compile_s": t2 - t1, "total_s": t2 - t0,
                           "stablehlo_lines": hlo_lines}
        print(f"compile {name:14s} trace+lower {t1 - t0:6.1f} s  XLA compile {t2 - t1:6.1f} s  "
              f"({hlo_lines} StableHLO lines)", flush=True)
        return compiled


def _time(fn, repeats: int) -> dict:
    _block(fn())  # warm-up: first-call allocations
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        _block(fn())
        times.append(time.perf_counter() - t0)
    return _stats(times)


def _summarise_trace(trace_dir: str, top: int = 30) -> dict:
    """Device kernels of a perfetto trace: busy time (union of kernel intervals), top kernels."""
    files = sorted(glob.glob(os.path.join(trace_dir, "**", "*trace.json.gz"), recursive=True),
                   key=lambda f: "perfetto" not in os.path.basename(f))
    if not files:
        return {"error": f"no perfetto trace under {trace_dir}: "
                         f"{sorted(glob.glob(os.path.join(trace_dir, '**', '*'), recursive=True))[:20]}"}
    with gzip.open(files[0], "rt") as f:
        trace = json.load(f)
    events = trace["traceEvents"] if isinstance(trace, dict) else trace
    pnames, tnames = {}, {}
    for e in events:
        if e.get("ph") == "M" and e.get("name") == "process_name":
            pnames[e["pid"]] = e.get("args", {}).get("name", "")
        if e.get("ph") == "M" and e.get("name") == "thread_name":
            tnames[(e["pid"], e.get("tid"))] = e.get("args", {}).get("name", "")
    dev_pids = {p for p, n in pnames.items() if "gpu" in n.lower() or "/device:" in n.lower()}
    kernels, host = [], []
    arg_keys = set()
    for e in events:
        if e.get("ph") != "X":
            continue
        if e["pid"] in dev_pids:
            tname = tnames.get((e["pid"], e.get("tid")), "")
            if "stream" in tname.lower() or not tname:
                kernels.append(e)
                arg_keys.update(e.get("args", {}).keys())
        else:
            host.append(e)
    out = {"trace_file_mb": os.path.getsize(files[0]) / 1e6, "processes": sorted(set(pnames.values())),
           "device_threads": sorted({n for (p, _), n in tnames.items() if p in dev_pids})[:20],
           "kernel_events": len(kernels), "kernel_arg_keys": sorted(arg_keys)[:30]}
    if not kernels:
        return out
    iv = sorted((float(e["ts"]), float(e["ts"]) + float(e.get("dur", 0))) for e in kernels)
    busy, cur_s, cur_e = 0.0, iv[0][0], iv[0][1]
    for s, t in iv[1:]:
        if s > cur_e:
            busy += cur_e - cur_s
            cur_s, cur_e = s, t
        else:
            cur_e = max(cur_e, t)
    busy += cur_e - cur_s
    span = iv[-1][1] - iv[0][0]
    by_name, by_module = {}, {}
    for e in kernels:
        d = float(e.get("dur", 0))
        a = e.get("args", {})
        k = e["name"]
        by_name.setdefault(k, [0, 0.0])
        by_name[k][0] += 1
        by_name[k][1] += d
        mod = a.get("hlo_module") or a.get("hlo_module_name") or "?"
        by_module.setdefault(mod, [0, 0.0])
        by_module[mod][0] += 1
        by_module[mod][1] += d
    durs = sorted(float(e.get("dur", 0)) for e in kernels)
    out.update(device_span_ms=span / 1e3, device_busy_ms=busy / 1e3, device_busy_fraction=busy / span,
               kernel_time_sum_ms=sum(durs) / 1e3, kernel_median_us=durs[len(durs) // 2],
               kernels_under_10us_fraction=sum(d < 10 for d in durs) / len(durs),
               top_kernels=[{"name": k[:160], "count": c, "total_ms": t / 1e3, "share": t / sum(durs)}
                            for k, (c, t) in sorted(by_name.items(), key=lambda kv: -kv[1][1])[:top]],
               by_module=[{"module": k[:120], "count": c, "total_ms": t / 1e3}
                          for k, (c, t) in sorted(by_module.items(), key=lambda kv: -kv[1][1])[:10]])
    # A sample of one kernel's args, to see what the trace names (op, module, scope).
    out["kernel_args_sample"] = {k: str(v)[:200] for k, v in kernels[len(kernels) // 2].get("args", {}).items()}
    return out


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--cycles", type=int, default=6, help="cycles of the real training loop (>= 2)")
    ap.add_argument("--repeats", type=int, default=3, help="timed calls per program (after one warm-up)")
    ap.add_argument("--json", default=None)
    ap.add_argument("--trace-summary", default=None, help="trace one cycle and write its summary here")
    ap.add_argument("train_argv", nargs=argparse.REMAINDER, help="-- then `mpchgg train`'s arguments")
    args = ap.parse_args(argv)
    if args.cycles < 2 or args.repeats < 1:
        ap.error(f"--cycles must be >= 2 and --repeats >= 1, got {args.cycles} and {args.repeats}")
    train_argv = args.train_argv[1:] if args.train_argv[:1] == ["--"] else args.train_argv
    if not train_argv:
        train_argv = ["gpu-fast", "--task", "DynamicSquareObstacles", "--algo", "hgg", "--physics", "mjx"]

    from mujoco import mjx

    from mpchgg_jax.cli import train as T
    from mpchgg_jax.hgg.hook import hgg_goal_hook
    from mpchgg_jax.rl import checkpoint as ckpt
    from mpchgg_jax.rl import her
    from mpchgg_jax.rl import train as training

    info = _versions()
    result = {**info, "train_argv": train_argv, "import_jax_s": T_IMPORT_JAX}
    out_path = args.json

    def save():
        if out_path:
            tmp = f"{out_path}.tmp"
            with open(tmp, "w") as f:
                json.dump(result, f, indent=1)
            os.replace(tmp, out_path)

    print(f"# {info['device']}  jax {info['jax_version']}  mujoco {info['mujoco_version']}  "
          f"mjx {info.get('mujoco_mjx_version')}  cache {info['compile_cache']}  train.py {' '.join(train_argv)}",
          flush=True)
    t0 = time.perf_counter()
    targs = T.parse_args(train_argv)
    env = T.make_task_env(targs)
    cfg = targs.train
    hook = hgg_goal_hook(env, targs.hgg, cfg.num_envs, gamma=cfg.ddpg.gamma) if targs.algo == "hgg" else None
    tr = training.make_train(env, cfg, goal_hook=hook)
    result["build_s"] = time.perf_counter() - t0
    b, steps, sub = cfg.num_envs, tr.episode_steps, getattr(env.spec, 'substeps', 1)
    n_upd, ddpg = tr.updates_per_cycle, tr.ddpg
    thr, ratio, eta = float(env.spec.distance_threshold), cfg.replay.her_ratio, cfg.ddpg.eta
    result.update(B=b, T=steps, substeps=sub, updates_per_cycle=n_upd, batch_size=cfg.batch_size,
                  eval_episodes=cfg.eval_episodes, algo=targs.algo, task=targs.task)
    t0 = time.perf_counter()
    state = _block(tr.init(jax.random.PRNGKey(0)))
    starts = _block(tr.default_starts(state))
    result["init_s"] = time.perf_counter() - t0  # small programs compiled and run
    print(f"# B={b} T={steps} substeps={sub} updates/cycle={n_upd} batch={cfg.batch_size}; build "
          f"{result['build_s']:.1f} s, init {result['init_s']:.1f} s", flush=True)

    P = Programs()
    # -- the reference: bare mjx.step over one episode at B, the env's own model and reset data
    model = getattr(getattr(env, "physics", None), "model", None)
    has_mjx = isinstance(model, mjx.Model)  # the point env has no physics model
    if has_mjx:
        data0 = _block(jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), b))).data

        def mjx_scan(d):
            def control(d, _):
                def one(d, _):
                    return jax.vmap(lambda x: mjx.step(model, x))(d), None
                return jax.lax.scan(one, d, None, length=sub)[0], None
            return jax.lax.scan(control, d, None, length=steps)[0]

        P.add("mjx_step_scan", mjx_scan, data0)

    key = jax.random.key(2)

    def env_rollout(states0, actions):
        def body(s, a):
            return jax.vmap(env.step)(s, a), None
        return jax.lax.scan(body, states0, actions)[0]

    states0 = jax.jit(jax.vmap(env.reset))(jax.random.split(key, b))
    actions = jax.random.uniform(key, (steps, b, env.action_size), minval=-1.0, maxval=1.0)
    P.add("env_rollout", env_rollout, states0, actions)

    def collect(state):
        states0 = jax.vmap(env.reset)(jax.random.split(state.key, b))
        act = jax.vmap(lambda o, g, k: ddpg.act(state.agent.policy, o, g, k, True, 0.3, 0.2))

        def action_fn(k, obs):
            return act(obs.observation, obs.desired_goal, jax.random.split(k, b)), obs.observation
        return training.rollout(env, states0, action_fn, state.key, steps)[1]

    P.add("collect", collect, state)
    if hook is not None:
        def hgg_select(state, starts):
            value_fn = functools.partial(ddpg.value, state.agent)
            return hook.select(jax.random.fold_in(state.key, 7), state.goals, value_fn, starts)
        P.add("hgg_select", hgg_select, state, starts)

    def updates(agent, buffer, key):
        def body(agent, k):
            return ddpg.update(agent, her.sample(k, buffer, cfg.batch_size, ratio, eta, thr))
        return jax.lax.scan(body, agent, jax.random.split(key, n_upd), unroll=min(cfg.update_unroll, n_upd))

    P.add("updates", updates, state.agent, state.buffer, state.key)

    def sample_only(buffer, key):
        def body(acc, k):
            batch = her.sample(k, buffer, cfg.batch_size, ratio, eta, thr)
            return acc + jnp.sum(batch.reward) + jnp.sum(batch.obs[:, 0]), None
        return jax.lax.scan(body, jnp.zeros(()), jax.random.split(key, n_upd))[0]

    P.add("sample_only", sample_only, state.buffer, state.key)
    batch0 = jax.eval_shape(lambda buf, k: her.sample(k, buf, cfg.batch_size, ratio, eta, thr), state.buffer, state.key)

    def update_only(agent, batch):
        return jax.lax.scan(lambda a, _: ddpg.update(a, batch), agent, None, length=n_upd)

    P.add("update_only", update_only, state.agent, batch0)
    P.add("cycle", tr.cycle, state, starts)
    P.add("evaluate", tr.evaluate, state)
    result["compile"] = P.rows
    save()

    # -- run times of the parts; the first cycles fill the buffer the updates sample from
    runs = {}
    c = P.compiled
    cycle_times = []
    episodes = None
    for _ in range(args.repeats + 1):
        starts = tr.default_starts(state)
        t0 = time.perf_counter()
        state, m, episodes = c["cycle"](state, starts)
        _block(m)
        cycle_times.append(time.perf_counter() - t0)
    runs["cycle"] = _stats(cycle_times[1:])
    runs["cycle"]["first_s"] = cycle_times[0]
    if hook is not None:
        P.add("hgg_observe", lambda pool, eps: hook.observe(pool, eps), state.goals, episodes)
    if has_mjx:
        runs["mjx_step_scan"] = _time(lambda: c["mjx_step_scan"](data0), args.repeats)
    runs["env_rollout"] = _time(lambda: c["env_rollout"](states0, actions), args.repeats)
    runs["collect"] = _time(lambda: c["collect"](state), args.repeats)
    if hook is not None:
        starts = tr.default_starts(state)
        runs["hgg_select"] = _time(lambda: c["hgg_select"](state, starts), args.repeats)
        runs["hgg_observe"] = _time(lambda: c["hgg_observe"](state.goals, episodes), args.repeats)
    runs["updates"] = _time(lambda: c["updates"](state.agent, state.buffer, state.key), args.repeats)
    runs["sample_only"] = _time(lambda: c["sample_only"](state.buffer, state.key), args.repeats)
    batch0 = _block(jax.jit(lambda buf, k: her.sample(k, buf, cfg.batch_size, ratio, eta, thr))(state.buffer, state.key))
    runs["update_only"] = _time(lambda: c["update_only"](state.agent, batch0), args.repeats)
    runs["evaluate"] = _time(lambda: c["evaluate"](state), args.repeats)
    result["compile"] = P.rows
    result["run"] = runs
    phys_steps = b * steps * sub
    result["rates"] = {
        "env_rollout_control_steps_per_s": b * steps / runs["env_rollout"]["median_s"],
        "collect_control_steps_per_s": b * steps / runs["collect"]["median_s"],
        "cycle_env_steps_per_s": b * steps / runs["cycle"]["median_s"],
        "cycle_updates_per_s": n_upd / runs["cycle"]["median_s"],
        "updates_alone_per_s": n_upd / runs["updates"]["median_s"],
    }
    if has_mjx:
        result["rates"].update({
            "mjx_step_scan_physics_steps_per_s": phys_steps / runs["mjx_step_scan"]["median_s"],
            "mjx_step_scan_control_steps_per_s": b * steps / runs["mjx_step_scan"]["median_s"],
            "env_rollout_over_mjx_step_scan": runs["mjx_step_scan"]["median_s"] / runs["env_rollout"]["median_s"]})
    print("run times (median s):", ", ".join(f"{k} {v['median_s']:.3f}" for k, v in runs.items()), flush=True)
    print("rates:", ", ".join(f"{k} {v:.3g}" for k, v in result["rates"].items()), flush=True)
    save()

    # -- the real host loop: train() with logs, checkpoints, policy exports; every part timed
    timers: dict[str, list[float]] = {}

    def timed(name, fn, block=False):
        def wrapper(*a, **k):
            t0 = time.perf_counter()
            out = fn(*a, **k)
            if block:
                out = _block(out)
            timers.setdefault(name, []).append(time.perf_counter() - t0)
            return out
        return wrapper

    loop_tr = tr.with_schedule(num_cycles=args.cycles, eval_every=cfg.eval_every,
                               checkpoint_every=cfg.checkpoint_every)
    loop_tr = loop_tr._replace(cycle=timed("cycle (device, blocked)", loop_tr.cycle, block=True),
                               evaluate=timed("evaluate (device, blocked)", loop_tr.evaluate, block=True),
                               default_starts=timed("default_starts", loop_tr.default_starts))
    patches = [(ckpt.CheckpointStore, "save", "checkpoint save"), (ckpt, "export_policy", "policy export"),
               (training.RunLog, "write", "metrics log write")]
    saved = [(o, n, getattr(o, n)) for o, n, _ in patches]
    for o, n, label in patches:
        setattr(o, n, timed(label, getattr(o, n)))
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        _, rows = training.train(loop_tr, jax.random.PRNGKey(0), run_dir=Path(tmp) / "run", progress=False,
                                 compile_ahead=False, meta={"task": targs.task, "seed": 0, "algo": targs.algo})
        loop_s = time.perf_counter() - t0
    for o, n, f in saved:
        setattr(o, n, f)
    parts = {k: {"total_s": sum(v), "calls": len(v), "mean_s": sum(v) / len(v)} for k, v in timers.items()}
    accounted = sum(v["total_s"] for v in parts.values())
    result["train_loop"] = {"cycles": args.cycles, "wall_s": loop_s, "parts": parts,
                            "other_s": loop_s - accounted, "per_cycle_wall_s": loop_s / args.cycles,
                            "rows": [{k: r[k] for k in ("cycle", "wall_s", "env_steps_per_s", "updates_per_s")}
                                     for r in rows]}
    print(f"train loop: {args.cycles} cycles in {loop_s:.1f} s; "
          + ", ".join(f"{k} {v['total_s']:.2f} s/{v['calls']}" for k, v in parts.items())
          + f", other {loop_s - accounted:.2f} s", flush=True)
    save()

    # -- one cycle traced
    if args.trace_summary:
        try:
            with tempfile.TemporaryDirectory() as tdir:
                starts = tr.default_starts(state)
                _block(starts)
                t0 = time.perf_counter()
                with jax.profiler.trace(tdir, create_perfetto_trace=True):
                    state, m, _ = c["cycle"](state, starts)
                    _block(m)
                traced_s = time.perf_counter() - t0
                t0 = time.perf_counter()
                summary = _summarise_trace(tdir)
                summary.update(traced_wall_s=traced_s, summarise_s=time.perf_counter() - t0,
                               program="cycle", device=info["device"])
        except Exception as e:  # noqa: BLE001 - the trace is extra; the figures above stand
            summary = {"error": f"{type(e).__name__}: {e}"}
        Path(args.trace_summary).write_text(json.dumps(summary, indent=1))
        result["trace"] = {k: summary.get(k) for k in ("device_span_ms", "device_busy_ms", "device_busy_fraction",
                                                       "kernel_events", "kernel_median_us", "error")}
        print("trace:", json.dumps(result["trace"]), flush=True)
        save()
    print(f"# done in {time.perf_counter() - T_START:.1f} s", flush=True)
    return result


if __name__ == "__main__":
    main()
