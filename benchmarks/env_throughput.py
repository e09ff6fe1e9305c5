"""Env control steps/s against the number of envs, next to the physics limits, in the same run.

    python benchmarks/env_throughput.py [--physics mjx|native] [--tasks Push,DynamicLiftedObstacles]
        [--batches 1,64,1024,4096,16384] [--mjx-batches ...] [--substeps 20] [--steps 20]
        [--repeats 5] [--threads 1,4,16] [--max-contacts default,-1] [--c-reference row|task]
        [--compile-threads N] [--sync DIR:N] [--json PATH]

Per task (training control rate: ``--substeps`` physics steps a control step) and batch size B:

- ``env mjx``: ``jit(lax.scan(vmap(env.step)))`` over ``--steps`` control steps of random delta
  actions, MJX backend (obstacle motion, observations, rewards, collision flags included);
- ``raw mjx``: the same model and substeps through bare ``mjx.step`` (vmapped, scanned), replaying
  the env's own recorded controls and obstacle poses (so the contacts and solver iterations are the
  same): the physics limit. ``env/raw`` = env mjx / raw mjx steps/s (the JSON's
  ``env_over_raw_mjx``; ``mjx_overhead`` = env time / raw − 1, target ≤ 15 %);
- ``C 1thr``: C MuJoCo stepping the same MJCF on one CPU thread (``mujoco.rollout`` on the
  calling thread, no Python per step), control steps/s — measured in every row (``--c-reference
  task``: once per task);
- with ``--physics native``: ``env nat``, the same jitted env rollout with the native backend
  (batched C MuJoCo, ``--threads`` rollout threads; several counts give one row each, the MJX
  columns in the first), ``raw nat`` its host rollouts alone (no JAX),
  ``nat/mjx`` = env nat / env mjx (target ≥ 10× on a CPU) and ``nat/ideal`` = env nat / (threads ×
  C 1thr) (target ≥ 0.8).

``--max-contacts`` repeats the MJX columns for each value of ``TaskSpec.mjx_max_contacts`` given
(``default``: the task's own cap; -1: every candidate contact, the uncapped MJX model).

Compile time is reported apart (``lower().compile()``; with ``--compile-threads N`` a task's MJX
programs of every batch compile N at a time, so each one's figure includes that sharing); run times are the median of repeats (the
spread min–max in the JSON), every output blocked on. Default batches: 1, 16, 64, 256 on a CPU;
1, 64, 1k, 4k, 16k on an accelerator. On a CPU that other jobs share, note the load average (it is
in the JSON). To use many host cores for the compiles, start one process per task with
``--sync DIR:N`` (N processes): they compile at once, and each times its rows only once all have
compiled, one process at a time, so no compile runs beside a timing.
"""

from __future__ import annotations

import argparse
import fcntl
import json
import math
import os
import platform
import statistics
import time
from concurrent.futures import ThreadPoolExecutor

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np
from mujoco import mjx

import mpchgg_jax as M
from mpchgg_jax.envs import native, scene


def _versions() -> dict:
    dev = jax.devices()[0]
    out = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "device_name": getattr(dev, "device_kind", ""), "jax_version": jax.__version__,
           "mujoco_version": mujoco.__version__, "python_version": platform.python_version(),
           "host": platform.processor() or platform.machine(), "host_cpus": os.cpu_count(),
           "usable_cores": native.available_cores()}
    try:
        from importlib.metadata import version
        out["mujoco_mjx_version"] = version("mujoco-mjx")
        out["jaxlib_version"] = version("jaxlib")
    except Exception:  # noqa: BLE001 - a version we cannot read is just not reported
        pass
    return out


def _block(tree):
    return jax.tree.map(lambda x: x.block_until_ready() if isinstance(x, jax.Array) else x, tree)


def _time(fn, repeats: int, budget_s: float) -> dict:
    """Median and spread of ``fn()`` (blocked) over repeats; fewer repeats when a call is slow."""
    t0 = time.perf_counter()
    _block(fn())
    first = time.perf_counter() - t0
    n = max(1, min(repeats, math.ceil(budget_s / max(first, 1e-9))))
    times = [first]
    for _ in range(n - 1):
        t0 = time.perf_counter()
        _block(fn())
        times.append(time.perf_counter() - t0)
    if len(times) > 2:
        times = times[1:]  # the first call may carry one-off costs (allocations, thread start-up)
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times), "repeats": len(times)}


def _env_rollout(env, batch: int, steps: int, seed: int = 0, compile: bool = True):
    """(compiled jit(scan(vmap(step))), its arguments, compile seconds); with ``compile=False`` the
    lowered program and None instead of the compiled one and its compile seconds."""
    key_reset, key_act = jax.random.split(jax.random.key(seed))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key_reset, batch))
    actions = jax.random.uniform(key_act, (steps, batch, env.action_size), minval=-1.0, maxval=1.0)

    def run(state, actions):
        def body(s, a):
            return jax.vmap(env.step)(s, a), None
        return jax.lax.scan(body, state, actions)[0]

    lowered = jax.jit(run).lower(state, actions)
    if not compile:
        return lowered, (state, actions), None
    t0 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, (state, actions), time.perf_counter() - t0


def _recorded_controls(env, state, actions, lower_only: bool = False):
    """The env's own controls and obstacle poses for ``actions``: ctrl (T, B, nu), mocap (T, S, B, nmocap, 3);
    with ``lower_only`` the lowered program that computes them from (state, actions)."""
    from mpchgg_jax.envs.obstacles import obstacle_state

    spec = env.spec

    def body(s, a):
        nxt = jax.vmap(env.step)(s, a)
        times = s.time[:, None] + spec.timestep * jnp.arange(spec.substeps, dtype=jnp.float32)[None]
        if spec.num_obstacles:
            obst = jax.vmap(lambda p, ts: jax.vmap(lambda t: obstacle_state(p, t)[0])(ts))(s.obstacles, times)
        else:
            obst = jnp.zeros((times.shape[0], spec.substeps, 0, 3))
        mocap = jax.vmap(lambda o, g: jax.vmap(lambda oo: env._mocap(oo, g))(o))(obst, s.obs.desired_goal)
        ctrl = jnp.concatenate([nxt.target - env._grip0, jax.vmap(env._finger_ctrl)(a[:, 3])], axis=-1)
        return nxt, (ctrl, jnp.swapaxes(mocap, 0, 1))

    fn = jax.jit(lambda s, a: jax.lax.scan(body, s, a)[1])
    return fn.lower(state, actions) if lower_only else fn(state, actions)


def _raw_mjx(env, batch: int, steps: int, substeps: int, actions=None, recorded=None, compile: bool = True):
    """Bare mjx.step on the env's model, replaying the env's own controls and obstacle poses (the
    same physics work: same contacts, same solver iterations), without anything else of the env:
    (compiled, args, compile s). ``recorded``: the (ctrl, mocap) of :func:`_recorded_controls`
    when already computed; ``compile=False``: the lowered program instead (compile s None)."""
    model = mjx.put_model(env.mj_model, impl="jax")
    key_reset, key_act = jax.random.split(jax.random.key(0))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key_reset, batch))
    if actions is None:
        actions = jax.random.uniform(key_act, (steps, batch, env.action_size), minval=-1.0, maxval=1.0)
    data = state.data
    if not isinstance(data, mjx.Data):  # the env runs natively: build MJX data from its qpos
        qpos, qvel = env.physics.qpos(data), env.physics.qvel(data)
        data = jax.vmap(lambda q, v: mjx.make_data(model, impl="jax").replace(qpos=q, qvel=v))(qpos, qvel)
    mjx_env = env if isinstance(state.data, mjx.Data) else M.make_env(env.spec.name, physics="mjx")
    if recorded is None:
        recorded = _recorded_controls(mjx_env, state if mjx_env is env else
                                      jax.jit(jax.vmap(mjx_env.reset))(jax.random.split(key_reset, batch)), actions)
    ctrls, mocaps = recorded

    def run(d, ctrls, mocaps):
        def control_step(d, cm):
            c, mocap = cm
            d = d.replace(ctrl=c)

            def sub(d, mp):
                return jax.vmap(lambda x, m: mjx.step(model, x.replace(mocap_pos=m)))(d, mp), None
            return jax.lax.scan(sub, d, mocap)[0], None
        return jax.lax.scan(control_step, d, (ctrls, mocaps))[0]

    lowered = jax.jit(run).lower(data, ctrls, mocaps)
    if not compile:
        return lowered, (data, ctrls, mocaps), None
    t0 = time.perf_counter()
    compiled = lowered.compile()
    return compiled, (data, ctrls, mocaps), time.perf_counter() - t0


def _c_one_thread(env, steps: int, substeps: int, batch: int = 16) -> dict:
    """C MuJoCo on the calling thread: control steps/s of the env's MJCF (held cube, random ctrl)."""
    m = env.mj_model
    d = mujoco.MjData(m)
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    qpos = np.asarray(env.physics.qpos(st.data), np.float64)
    nstate = mujoco.mj_stateSize(m, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    state0 = np.zeros((batch, nstate))
    for i in range(batch):
        mujoco.mj_resetData(m, d)
        d.qpos[:] = qpos[i]
        mujoco.mj_getState(m, d, state0[i], mujoco.mjtState.mjSTATE_FULLPHYSICS)
    rng = np.random.default_rng(0)
    ctrl = np.zeros((batch, steps, m.nu))
    ctrl[..., :3] = rng.uniform(-0.02, 0.02, (batch, steps, 3))
    ctrl[..., 3:] = scene.FINGER_CLOSED
    control = np.repeat(ctrl, substeps, axis=1)
    pool = mujoco.rollout.Rollout(nthread=0)

    def run():
        return pool.rollout(m, d, state0, control)

    t = _time(run, 5, 3.0)
    pool.close()
    return {**t, "steps_per_s": batch * steps / t["median_s"]}


def _raw_native(env, batch: int, steps: int) -> dict:
    """The native backend's host rollouts alone (no JAX): control steps/s."""
    ph = env.physics
    st = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(0), batch))
    state = np.asarray(st.data.state).view(np.float64).reshape(batch, -1).copy()
    warm = np.zeros((batch, ph.model.nv))
    nu, nm, s = ph.model.nu, ph.model.nmocap, env.spec.substeps
    mocap = np.tile(mujoco.MjData(ph.model).mocap_pos, (batch, s, 1, 1))  # obstacles at their centres
    control = np.zeros((batch, s, nu + 3 * nm))
    control[..., 3:nu] = scene.FINGER_CLOSED
    control[..., nu:] = mocap.reshape(batch, s, -1)

    def run():
        for _ in range(steps):
            out, _ = ph.rollout(state, warm, control)
        return out

    t = _time(run, 5, 3.0)
    return {**t, "steps_per_s": batch * steps / t["median_s"]}


def _raw_inputs(env, batch: int, steps: int):
    """The reset states and random actions :func:`_raw_mjx` draws for ``batch`` envs (same keys)."""
    key_reset, key_act = jax.random.split(jax.random.key(0))
    state = jax.jit(jax.vmap(env.reset))(jax.random.split(key_reset, batch))
    actions = jax.random.uniform(key_act, (steps, batch, env.action_size), minval=-1.0, maxval=1.0)
    return state, actions


def _compile_all(lowered: dict, threads: int) -> dict:
    """{name: (compiled, compile s)} of {name: lowered}, ``threads`` compiles at a time (XLA
    releases the interpreter lock while it compiles; tracing stays on the calling thread)."""
    def one(item):
        name, low = item
        t0 = time.perf_counter()
        compiled = low.compile()
        return name, (compiled, time.perf_counter() - t0)

    if threads <= 1 or len(lowered) <= 1:
        return dict(map(one, lowered.items()))
    with ThreadPoolExecutor(min(threads, len(lowered))) as pool:
        return dict(pool.map(one, lowered.items()))


def _prepare_mjx(env_m, batches: list[int], steps: int, substeps: int, threads: int) -> dict:
    """Every MJX program of one task compiled: {("env"|"raw", B): (compiled, args, compile s)}.
    The replayed controls of the raw programs come from a first round of compiles."""
    low, inputs = {}, {}
    for b in batches:
        low["env", b], inputs["env", b], _ = _env_rollout(env_m, b, steps, compile=False)
        inputs["rec", b] = _raw_inputs(env_m, b, steps)
        low["rec", b] = _recorded_controls(env_m, *inputs["rec", b], lower_only=True)
    comp = _compile_all(low, threads)
    low = {}
    for b in batches:
        recorded = comp["rec", b][0](*inputs["rec", b])
        low["raw", b], inputs["raw", b], _ = _raw_mjx(env_m, b, steps, substeps, actions=inputs["rec", b][1],
                                                       recorded=recorded, compile=False)
    comp.update(_compile_all(low, threads))
    return {k: (comp[k][0], inputs[k], comp[k][1]) for k in comp if k[0] != "rec"}


class _Turns:
    """``--sync DIR:N``: N processes started together (e.g. one per task) compile at once, wait until
    all N have compiled, then time one at a time under an exclusive lock on DIR/lock, so that no
    compile or other timing runs beside a timing."""

    MAX_WAIT_S = 300.0

    def __init__(self, spec: str | None):
        self.dir = self.n = None
        self._fd = None
        if spec:
            d, _, n = spec.rpartition(":")
            if not d or not n.isdigit() or int(n) < 1:
                raise SystemExit(f"error: --sync takes DIR:N (N >= 1), got {spec!r}")
            self.dir, self.n = d, int(n)
            os.makedirs(d, exist_ok=True)
        self._arrived = False

    def __enter__(self):
        if self.dir is None:
            return self
        if not self._arrived:
            open(os.path.join(self.dir, f"compiled-{os.getpid()}"), "w").close()
            self._arrived = True
            deadline = time.monotonic() + self.MAX_WAIT_S  # a process that died must not stall the rest
            while (sum(f.startswith("compiled-") for f in os.listdir(self.dir)) < self.n
                   and time.monotonic() < deadline):
                time.sleep(0.5)
        self._fd = open(os.path.join(self.dir, "lock"), "w")
        fcntl.flock(self._fd, fcntl.LOCK_EX)
        return self

    def __exit__(self, *exc):
        if self._fd is not None:
            fcntl.flock(self._fd, fcntl.LOCK_UN)
            self._fd.close()
            self._fd = None


def _write_json(path: str, rows: list[dict]) -> None:
    """Atomic: a partial run keeps every row finished so far."""
    tmp = f"{path}.tmp{os.getpid()}"
    with open(tmp, "w") as f:
        json.dump(rows, f, indent=1)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def _int_list(text: str, flag: str) -> list[int]:
    try:
        out = [int(x) for x in text.split(",") if x.strip()]
    except ValueError:
        raise SystemExit(f"error: {flag} takes comma-separated integers, got {text!r}") from None
    if any(x < 1 for x in out):
        raise SystemExit(f"error: {flag} takes positive integers, got {text!r}")
    return out


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--physics", choices=("mjx", "native"), default="mjx",
                   help="native: also time the native (batched C MuJoCo) backend beside MJX")
    p.add_argument("--tasks", default="Push,DynamicLiftedObstacles")
    p.add_argument("--batches", default=None, help="comma-separated env counts")
    p.add_argument("--mjx-batches", default=None,
                   help="batches for the MJX columns (default: --batches; 'none': no MJX columns)")
    p.add_argument("--substeps", type=int, default=20, help="physics steps per control step (20 = 25 Hz)")
    p.add_argument("--steps", type=int, default=20, help="control steps per timed call")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--budget", type=float, default=20.0, help="seconds of repeats per measurement, at most")
    p.add_argument("--threads", default=None,
                   help="native rollout threads, comma-separated for one row each (default: usable cores)")
    p.add_argument("--max-contacts", default="default",
                   help="comma-separated TaskSpec.mjx_max_contacts values for the MJX columns: 'default' "
                        "(the task's cap) and/or integers (-1: no cap), e.g. default,-1")
    p.add_argument("--c-reference", choices=("row", "task"), default="row",
                   help="time the one-thread C MuJoCo reference in every row (a shared host's load "
                        "drifts) or once per task")
    p.add_argument("--compile-threads", type=int, default=1,
                   help="MJX programs of a task compiled at once (all batches; 1: one after the other)")
    p.add_argument("--sync", default=None, metavar="DIR:N",
                   help="N processes started together compile at once, then time one at a time")
    p.add_argument("--json", default=None, help="write the rows here (after every row)")
    args = p.parse_args(argv)
    try:
        caps = [None if c == "default" else int(c) for c in args.max_contacts.split(",")]
    except ValueError:
        p.error(f"--max-contacts takes 'default' or integers, got {args.max_contacts!r}")

    cpu = jax.default_backend() == "cpu"
    batches = _int_list(args.batches or ("1,16,64,256" if cpu else "1,64,1024,4096,16384"), "--batches")
    if args.mjx_batches == "none":
        mjx_batches = set()
    else:
        mjx_batches = set(_int_list(args.mjx_batches, "--mjx-batches")) if args.mjx_batches else set(batches)
    info = _versions()
    thread_counts = ([native.resolve_num_threads(t) for t in _int_list(args.threads, "--threads")]
                     if args.threads else [native.resolve_num_threads(None)])
    turns = _Turns(args.sync)
    print(f"# {info['device']}  jax {info['jax_version']}  mujoco {info['mujoco_version']}  "
          f"mjx {info.get('mujoco_mjx_version')}  cores {info['usable_cores']}  native threads "
          f"{','.join(map(str, thread_counts))}  load avg {os.getloadavg()[0]:.2f}")
    rows = []
    header = (f"{'task':24s} {'cap':>4s} {'B':>6s} {'env mjx':>9s} {'raw mjx':>9s} {'env/raw':>7s} {'C 1thr':>8s} "
              f"{'thr':>3s} {'env nat':>9s} {'raw nat':>9s} {'nat/mjx':>8s} {'nat/ideal':>9s}  "
              f"compile s (env mjx/raw/nat)")
    print(header, flush=True)
    for task, cap in [(t, c) for t in args.tasks.split(",") for c in caps]:
        env_m = M.make_env(task, physics="mjx", substeps=args.substeps, mjx_max_contacts=cap)
        mjx_bs = [b for b in batches if b in mjx_batches]
        t0 = time.perf_counter()
        programs = _prepare_mjx(env_m, mjx_bs, args.steps, args.substeps, args.compile_threads) if mjx_bs else {}
        prepare_s = time.perf_counter() - t0
        if mjx_bs:
            print(f"# {task}: {2 * len(mjx_bs)} MJX programs traced and compiled in {prepare_s:.1f} s "
                  f"({args.compile_threads} at a time)", flush=True)
        c1 = None
        for b in batches:
            with turns:
                for threads in thread_counts if args.physics == "native" else [None]:
                    if c1 is None or args.c_reference == "row":
                        # Measured per row by default, next to the native timings: on a shared host the load drifts.
                        c1 = _c_one_thread(env_m, args.steps, args.substeps)
                    row = {"task": task, "batch": b, "substeps": args.substeps, "steps": args.steps,
                           "mjx_max_contacts": env_m.spec.max_contacts,
                           "c_one_thread_steps_per_s": c1["steps_per_s"], "c_one_thread": c1,
                           "date": time.strftime("%Y-%m-%d", time.gmtime()),
                           "load_avg_1min_start": os.getloadavg()[0], **info}
                    if b in mjx_batches and threads in (None, thread_counts[0]):
                        fn, a, ct = programs["env", b]
                        t = _time(lambda: fn(*a), args.repeats, args.budget)
                        row.update(env_mjx=t, env_mjx_steps_per_s=b * args.steps / t["median_s"], env_mjx_compile_s=ct)
                        fn, a, ct = programs["raw", b]
                        t = _time(lambda: fn(*a), args.repeats, args.budget)
                        row.update(raw_mjx=t, raw_mjx_steps_per_s=b * args.steps / t["median_s"], raw_mjx_compile_s=ct)
                        row["mjx_overhead"] = row["env_mjx"]["median_s"] / row["raw_mjx"]["median_s"] - 1
                        row["env_over_raw_mjx"] = row["env_mjx_steps_per_s"] / row["raw_mjx_steps_per_s"]
                        row["mjx_compile_threads"] = args.compile_threads
                    if args.physics == "native" and cap == caps[0]:
                        env_n = M.make_env(task, physics="native", substeps=args.substeps, num_threads=threads)
                        fn, a, ct = _env_rollout(env_n, b, args.steps)
                        t = _time(lambda: fn(*a), args.repeats, args.budget)
                        row.update(env_native=t, env_native_steps_per_s=b * args.steps / t["median_s"],
                                   env_native_compile_s=ct, native_threads=threads)
                        r = _raw_native(env_n, b, args.steps)
                        row.update(raw_native=r, raw_native_steps_per_s=r["steps_per_s"])
                        row["native_over_ideal"] = row["env_native_steps_per_s"] / (threads * c1["steps_per_s"])
                        if "env_mjx_steps_per_s" in row:
                            row["native_over_mjx"] = row["env_native_steps_per_s"] / row["env_mjx_steps_per_s"]
                    row["load_avg_1min_end"] = os.getloadavg()[0]
                    rows.append(row)
                    if args.json:
                        _write_json(args.json, rows)
                    g = lambda k, fmt="9.0f": format(row[k], fmt) if k in row else format("-", ">" + fmt[0])
                    comp = "/".join(f"{row[k]:.1f}" if k in row else "-" for k in
                                    ("env_mjx_compile_s", "raw_mjx_compile_s", "env_native_compile_s"))
                    ratio = f"{row['native_over_mjx']:7.2f}x" if "native_over_mjx" in row else f"{'-':>8s}"
                    ideal = f"{row['native_over_ideal']:9.2f}" if "native_over_ideal" in row else f"{'-':>9s}"
                    print(f"{task:24s} {env_m.spec.max_contacts:4d} {b:6d} {g('env_mjx_steps_per_s')} "
                          f"{g('raw_mjx_steps_per_s')} {g('env_over_raw_mjx', '7.2f')} {c1['steps_per_s']:8.0f} "
                          f"{threads if threads else '-':>3} {g('env_native_steps_per_s')} "
                          f"{g('raw_native_steps_per_s')} {ratio} {ideal}  {comp}", flush=True)
        del programs
    if args.json:
        print(f"# wrote {args.json}")


if __name__ == "__main__":
    main()
