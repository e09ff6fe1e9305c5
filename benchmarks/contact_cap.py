"""Does the MJX contact cap hide obstacle collisions? Capped against uncapped collision flags.

    python benchmarks/contact_cap.py [--tasks DynamicSquareObstacles,...] [--caps default,4]
        [--drivers random,ram] [--envs 100] [--steps 100] [--rollout] [--json PATH]

MJX keeps the ``TaskSpec.max_contacts`` most penetrating contacts per contact dimension in every
physics step (``mjx_max_contacts``; C MuJoCo keeps all). A collision flag read from the kept
contacts misses an obstacle collision when all of its penetrating contacts are among the dropped.

Per task, cap and driver, ``--envs`` envs are driven for ``--steps`` control steps (a new episode
every ``episode_steps``) with the capped MJX model, and at every physics substep the contacts of
the same state are computed again with the uncapped model (``mjx.collision``, every candidate
contact). Columns, counted over control steps (a step collides if one of its substeps does):

- ``uncapped``: steps where an uncapped obstacle contact penetrates (the true collisions);
- ``kept only``: steps where a penetrating obstacle contact survives the cap (a check that reads
  only the kept contacts);
- ``missed``: true collisions that ``kept only`` misses; ``extra``: its flags without a true one;
- ``>cap``: substeps with more penetrating contacts in one contact dimension than the cap.

``--rollout`` adds, from the same resets and actions: ``env flag`` (steps the capped env flags,
``StepInfo.collision``, on the same states as above) and ``env missed`` (true collisions it does
not flag); and the uncapped env's own rollout, whose states drift from the capped one's (the cap
changes the dynamics), so ``differ`` (steps whose capped and uncapped flags differ) mixes the
cap's effect on the dynamics with its effect on the flag.

Drivers: ``random`` (uniform delta actions, fingers closed: new random direction every step) and
``ram`` (full speed at the nearest obstacle's centre, predicted 0.1 s ahead, which drives the cube
and the gripper into the obstacles at every angle, grazing and deep).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx

import mpchgg_jax as M
from mpchgg_jax.envs.obstacles import obstacle_state
from mpchgg_jax.envs.physics import obstacle_geom_ids

DRIVERS = ("random", "ram")


def _policy(env, driver):
    """``act(obs, key) -> action``; ``driver``: an index into DRIVERS (may be traced)."""
    spec = env.spec

    def act(obs, key):
        rand = jax.random.uniform(key, (3,), minval=-1.0, maxval=1.0)
        grip = obs[0:3]
        o = obs[25:].reshape(spec.num_obstacles, 9)
        future = o[:, 0:3] + 0.1 * o[:, 6:9]
        near = jnp.argmin(jnp.linalg.norm(future - grip, axis=1))
        ram = jnp.clip((future[near] - grip) / spec.action_scale, -1.0, 1.0)
        a = jnp.where(driver == DRIVERS.index("random"), rand, ram)
        return jnp.concatenate([a, -jnp.ones((1,), jnp.float32)])
    return act


def _flags(contact, ids, dim):
    """(obstacle penetrating?, most penetrating contacts of one dimension) of a contact set; ``dim``
    (ncon,): each contact's dimension (``mjx.collision`` with another model keeps the data's)."""
    involved = jnp.isin(contact.geom1, ids) | jnp.isin(contact.geom2, ids)
    pen = contact.dist < 0
    dims = sorted({int(x) for x in dim})
    per_dim = jnp.stack([jnp.sum(pen & (dim == d)) for d in dims]) if dims else jnp.zeros((1,), jnp.int32)
    return jnp.any(involved & pen), jnp.max(per_dim)


def _compile(task: str, cap):
    """jit(vmap(episode)) of the capped env with the uncapped check: (env, run(keys, driver))."""
    env = M.make_env(task, physics="mjx", mjx_max_contacts=cap)
    spec = env.spec
    model_c = env.physics.model
    model_u = mjx.put_model(mujoco.MjModel.from_xml_string(M.make_env(task, physics="mjx", mjx_max_contacts=-1).mjcf),
                            impl="jax")
    ids = jnp.asarray(obstacle_geom_ids(env.mj_model, [o.name for o in spec.obstacles]))
    dim_c = np.asarray(mjx.make_data(model_c, impl="jax")._impl.contact.dim)
    dim_u = np.asarray(mjx.make_data(model_u, impl="jax")._impl.contact.dim)

    def control_step(state, key, act):
        action = act(state.obs.observation, key)
        target = env._target(state, action)
        ctrl = jnp.concatenate([target - env._grip0, env._finger_ctrl(action[3])])
        times = state.time + spec.timestep * jnp.arange(spec.substeps, dtype=jnp.float32)
        obst = jax.vmap(lambda t: obstacle_state(state.obstacles, t)[0])(times)
        mocap = jax.vmap(lambda p: env._mocap(p, state.obs.desired_goal))(obst)

        def sub(d, mp):
            d = mjx.step(model_c, d.replace(mocap_pos=mp))
            kept, _ = _flags(d._impl.contact, ids, dim_c)
            full, n_full = _flags(mjx.collision(model_u, d)._impl.contact, ids, dim_u)
            return d, (kept, full, n_full)

        data, (kept, full, n_full) = jax.lax.scan(sub, state.data.replace(ctrl=ctrl), mocap)
        over = jnp.sum(n_full > (spec.max_contacts if spec.max_contacts > 0 else 10 ** 9))
        t = state.time + spec.control_dt  # the env's step, as Env.step computes it
        nxt = state.replace(data=data, obs=env._observe(data, state.obstacles, t, state.obs.desired_goal),
                            time=t, target=target, step=state.step + 1)
        return nxt, (jnp.any(kept), jnp.any(full), over, nxt.obs.observation[0:3])

    def episode(key, driver):
        k0, k1 = jax.random.split(key)
        act = _policy(env, driver)
        return jax.lax.scan(lambda s, k: control_step(s, k, act), env.reset(k0),
                            jax.random.split(k1, spec.episode_steps))[1]

    return env, jax.jit(jax.vmap(episode, in_axes=(0, None)))


def _run(env, run, driver: str, envs: int, steps: int, seed: int):
    spec = env.spec
    task = spec.name
    n_ep = -(-steps // spec.episode_steps)
    keys = jax.random.split(jax.random.key(seed + DRIVERS.index(driver)), (n_ep, envs))
    t0 = time.perf_counter()
    out = [jax.tree.map(np.asarray, run(k, DRIVERS.index(driver))) for k in keys]
    wall = time.perf_counter() - t0
    kept, full, over, grip = (np.concatenate([o[i] for o in out], axis=1)[:, :steps] for i in range(4))
    row = {"task": task, "cap": spec.max_contacts, "driver": driver, "envs": envs, "steps": steps,
           "control_steps": int(full.size), "substeps": int(full.size) * spec.substeps,
           "uncapped": int(full.sum()), "kept_only": int(kept.sum()),
           "missed": int((full & ~kept).sum()), "extra": int((kept & ~full).sum()),
           "substeps_over_cap": int(over.sum()), "wall_s": wall}
    return row, keys, full, grip


def _rollout_disagreement(task: str, cap, driver: str, keys, full, grip) -> dict:
    """Per-step flags of the capped and the uncapped env on the same actions from the same resets;
    the capped env's flags against the uncapped contacts of the same states (``full``)."""
    flags, grips = {}, {}
    for c in (cap, -1):
        env = M.make_env(task, physics="mjx", mjx_max_contacts=c)
        act = _policy(env, DRIVERS.index(driver))

        def episode(key, env=env, act=act):
            k0, k1 = jax.random.split(key)

            def body(s, k):
                s = env.step(s, act(s.obs.observation, k))
                return s, (s.info.collision, s.obs.observation[0:3])
            return jax.lax.scan(body, env.reset(k0), jax.random.split(k1, env.spec.episode_steps))[1]
        run = jax.jit(jax.vmap(episode))
        out = [jax.tree.map(np.asarray, run(k)) for k in keys]
        steps = full.shape[1]
        flags[c] = np.concatenate([o[0] for o in out], axis=1)[:, :steps]
        grips[c] = np.concatenate([o[1] for o in out], axis=1)[:, :steps]
    a, b = flags[cap], flags[-1]
    return {"env_flag": int(a.sum()), "env_missed": int((full & ~a).sum()), "env_extra": int((a & ~full).sum()),
            "env_same_states_max_diff_m": float(np.abs(grips[cap] - grip).max()),
            "rollout_uncapped": int(b.sum()), "rollout_differ": int((a != b).sum()),
            "rollout_grip_max_diff_m": float(np.abs(grips[cap] - grips[-1]).max())}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--tasks", default=",".join(M.PAPER_TASKS))
    p.add_argument("--caps", default="default",
                   help="comma-separated mjx_max_contacts values: 'default' (the task's cap) and/or integers >= 1")
    p.add_argument("--drivers", default=",".join(DRIVERS))
    p.add_argument("--envs", type=int, default=100)
    p.add_argument("--steps", type=int, default=100, help="control steps per env (episodes restart every 50)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--rollout", action="store_true", help="also compare capped and uncapped env rollouts")
    p.add_argument("--json", default=None, help="write the rows here")
    args = p.parse_args(argv)
    try:
        caps = [None if c == "default" else int(c) for c in args.caps.split(",")]
    except ValueError:
        p.error(f"--caps takes 'default' or integers, got {args.caps!r}")
    drivers = args.drivers.split(",")
    bad = sorted(set(drivers) - set(DRIVERS))
    if bad:
        p.error(f"unknown driver(s) {bad}; valid: {', '.join(DRIVERS)}")
    dev = jax.devices()[0]
    info = {"device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}", "jax_version": jax.__version__,
            "mujoco_version": mujoco.__version__, "python_version": platform.python_version(),
            "host_cpus": os.cpu_count()}
    print(f"# {info['device']}  jax {info['jax_version']}  mujoco {info['mujoco_version']}  "
          f"load avg {os.getloadavg()[0]:.2f}", flush=True)
    print(f"{'task':24s} {'cap':>4s} {'driver':>6s} {'steps':>6s} {'uncapped':>8s} {'kept only':>9s} "
          f"{'missed':>6s} {'extra':>5s} {'>cap':>6s}"
          + (f" {'env flag':>8s} {'env missed':>10s}  rollout: uncapped flag, differ" if args.rollout else ""),
          flush=True)
    rows = []
    for task in args.tasks.split(","):
        for cap in caps:
            env, run = _compile(task, cap)
            for driver in drivers:
                row, keys, full, grip = _run(env, run, driver, args.envs, args.steps, args.seed)
                if args.rollout:
                    row.update(_rollout_disagreement(task, cap, driver, keys, full, grip))
                row.update(info, load_avg_1min_end=os.getloadavg()[0])
                rows.append(row)
                extra = (f" {row['env_flag']:8d} {row['env_missed']:10d}  {row['rollout_uncapped']:8d} "
                         f"{row['rollout_differ']:6d}" if args.rollout else "")
                print(f"{task:24s} {row['cap']:4d} {driver:>6s} {row['control_steps']:6d} {row['uncapped']:8d} "
                      f"{row['kept_only']:9d} {row['missed']:6d} {row['extra']:5d} "
                      f"{row['substeps_over_cap']:6d}{extra}", flush=True)
                if args.json:  # after every row: a stopped run keeps what it measured
                    tmp = args.json + ".tmp"
                    with open(tmp, "w") as f:
                        json.dump(rows, f, indent=1)
                        f.flush()
                        os.fsync(f.fileno())
                    os.replace(tmp, args.json)
    if args.json:
        print(f"# wrote {args.json}")


if __name__ == "__main__":
    main()
