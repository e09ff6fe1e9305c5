"""Training throughput: env steps/s and gradient updates/s of the fused, jitted cycle.

For each (task, B, batch size, UTD) the script times

* ``cycle``: the whole compiled cycle (B-env episode + store + normaliser + updates), and its
  two parts compiled alone: ``collect`` (the episode with exploration) and ``updates`` (the
  ``lax.scan`` of HER sampling + DDPG updates);
* ``reference``: the same work driven from Python, one jitted env step / act per control step and
  one jitted HER sample + update per gradient step (the host-loop way the original ran),

with compile time reported apart, median and spread (min–max) over ``--repeats``, and the ratio
reference / fused. Prints a table; ``--json PATH`` writes one row per setting.

    python benchmarks/train_throughput.py                        # point env, CPU sizes
    python benchmarks/train_throughput.py --task Push --num-envs 8 64 --json bench.json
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
import tyro

from mpchgg_jax.rl import her
from mpchgg_jax.rl.config import ReplayConfig, TrainConfig
from mpchgg_jax.rl.train import make_train, rollout


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    """Throughput of the training cycle."""

    task: str = "Point"
    """'Point' (pure-JAX point env) or a registered MJX task."""
    physics: str = "auto"
    """MJX env physics backend (registered tasks only)."""
    num_envs: tuple[int, ...] = (16, 256)
    """B values to time."""
    batch_size: int = 256
    """Transitions per gradient update."""
    utd: float = 8.0
    """Replayed samples per collected env step."""
    update_unroll: int = 1
    """Updates unrolled per iteration of the update scan."""
    episode_steps: int | None = None
    """Override the task's T, control steps."""
    repeats: int = 5
    """Timed repeats per measurement (after one warm-up call)."""
    reference: bool = True
    """Also time the Python-driven reference loop."""
    json: Path | None = None
    """Write the rows here."""


def _env(args: Args):
    kw = {} if args.episode_steps is None else {"episode_steps": args.episode_steps}
    if args.task == "Point":
        from mpchgg_jax.envs.point import make_point_env
        return make_point_env("Point", **kw)
    from mpchgg_jax import make_env
    return make_env(args.task, physics=args.physics, **kw)


def _time(fn, repeats):
    """(compile+first call s, [repeat s]) of fn() -> pytree; blocks on every output."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return first, times


def _stats(times):
    return {"median_s": statistics.median(times), "min_s": min(times), "max_s": max(times)}


def measure(env, args: Args, b: int) -> dict:
    cfg = TrainConfig(num_envs=b, batch_size=args.batch_size, utd=args.utd, warmup_steps=0,
                      update_unroll=args.update_unroll,
                      replay=ReplayConfig(size=max(100_000, 4 * args.batch_size), min_cycles=4))
    tr = make_train(env, cfg)
    steps, ddpg = tr.episode_steps, tr.ddpg
    eta, thr, ratio = cfg.ddpg.eta, float(env.spec.distance_threshold), cfg.replay.her_ratio
    state = tr.init(jax.random.PRNGKey(0))
    holder = {"state": state}

    def one_cycle():
        s = holder["state"]
        s, m, _ = tr.cycle(s, tr.default_starts(s))
        holder["state"] = s
        return m

    compile_cycle, cycle_times = _time(one_cycle, args.repeats)
    state = holder["state"]  # buffer now holds data for the update timings

    @jax.jit
    def collect(state):
        states0 = jax.vmap(env.reset)(jax.random.split(state.key, b))
        act = jax.vmap(lambda o, g, k: ddpg.act(state.agent.policy, o, g, k))

        def action_fn(k, obs):
            return act(obs.observation, obs.desired_goal, jax.random.split(k, b)), obs.observation
        return rollout(env, states0, action_fn, state.key, steps)[1]

    @jax.jit
    def updates(agent, buffer, key):
        def body(agent, k):
            return ddpg.update(agent, her.sample(k, buffer, cfg.batch_size, ratio, eta, thr))
        return jax.lax.scan(body, agent, jax.random.split(key, tr.updates_per_cycle),
                            unroll=min(cfg.update_unroll, tr.updates_per_cycle))

    compile_collect, collect_times = _time(lambda: collect(state), args.repeats)
    compile_updates, update_times = _time(lambda: updates(state.agent, state.buffer, state.key), args.repeats)
    row = {"task": args.task, "B": b, "T": steps, "batch_size": cfg.batch_size, "utd": tr.utd,
           "update_unroll": cfg.update_unroll,
           "updates_per_cycle": tr.updates_per_cycle, "compile_cycle_s": compile_cycle - min(cycle_times),
           "cycle": _stats(cycle_times), "collect": _stats(collect_times), "updates": _stats(update_times),
           "compile_collect_s": compile_collect - min(collect_times),
           "compile_updates_s": compile_updates - min(update_times)}
    med = row["cycle"]["median_s"]
    row["env_steps_per_s"] = b * steps / med
    row["updates_per_s"] = tr.updates_per_cycle / med
    row["collect_env_steps_per_s"] = b * steps / row["collect"]["median_s"]
    row["updates_alone_per_s"] = tr.updates_per_cycle / row["updates"]["median_s"]

    if args.reference:
        step = jax.jit(jax.vmap(env.step))
        reset = jax.jit(jax.vmap(env.reset))
        act = jax.jit(jax.vmap(lambda p, o, g, k: ddpg.act(p, o, g, k), in_axes=(None, 0, 0, 0)))
        update = jax.jit(lambda agent, buffer, k: ddpg.update(agent, her.sample(k, buffer, cfg.batch_size,
                                                                                ratio, eta, thr)))

        def host_cycle():
            agent, buffer = state.agent, state.buffer
            s = reset(jax.random.split(state.key, b))
            for t in range(steps):
                k = jax.random.fold_in(state.key, t)
                s = step(s, act(agent.policy, s.obs.observation, s.obs.desired_goal, jax.random.split(k, b)))
            for u in range(tr.updates_per_cycle):
                agent, _ = update(agent, buffer, jax.random.fold_in(state.key, 10_000 + u))
            return agent, s

        _, ref_times = _time(host_cycle, max(1, args.repeats // 2))
        row["reference"] = _stats(ref_times)
        row["reference_over_fused"] = row["reference"]["median_s"] / med
    return row


def main(argv=None):
    args = tyro.cli(Args, args=argv, description=__doc__)
    import mujoco
    env = _env(args)
    info = {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(), "jax": jax.__version__,
            "mujoco": mujoco.__version__, "python": platform.python_version(),
            "physics": getattr(env, "physics_name", "point")}
    rows = []
    print(f"{info['device']} ({info['backend']}), jax {info['jax']}, mujoco {info['mujoco']}, task {args.task} "
          f"({info['physics']}), T={env.spec.episode_steps if args.episode_steps is None else args.episode_steps}")
    head = (f"{'B':>6} {'batch':>6} {'UTD':>6} {'upd/cyc':>7} {'compile s':>9} {'cycle s':>16} "
            f"{'env steps/s':>12} {'updates/s':>10} {'collect st/s':>12} {'upd alone/s':>11} {'ref s':>8} {'ref/fused':>9}")
    print(head)
    for b in args.num_envs:
        row = {**info, **measure(env, args, b)}
        rows.append(row)
        c = row["cycle"]
        ref = row.get("reference", {}).get("median_s", float("nan"))
        print(f"{b:>6} {row['batch_size']:>6} {row['utd']:>6.2f} {row['updates_per_cycle']:>7} "
              f"{row['compile_cycle_s']:>9.1f} {c['median_s']:>7.3f} [{c['min_s']:.3f},{c['max_s']:.3f}] "
              f"{row['env_steps_per_s']:>12.0f} {row['updates_per_s']:>10.1f} {row['collect_env_steps_per_s']:>12.0f} "
              f"{row['updates_alone_per_s']:>11.1f} {ref:>8.3f} {row.get('reference_over_fused', float('nan')):>9.2f}",
              flush=True)
    if args.json is not None:
        args.json.write_text(json.dumps(rows, indent=2))
    return rows


if __name__ == "__main__":
    main(sys.argv[1:])
