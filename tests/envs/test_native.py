"""The native (batched C MuJoCo) physics backend against MJX and against plain C MuJoCo.

MJX is compiled once, through the session fixture ``square_env`` of conftest.py (shared with the
env tests); everything native compiles in about a second.

Tolerances found (DynamicSquareObstacles, 25 Hz, MJX float32 vs C float64, batch 8, random
actions of half scale; `pytest -s` prints the measured values):
- one control step (20 substeps) from the same state: positions within 5e-4 m, velocities within
  1e-2 m/s (measured 3.1e-4 m, 5.3e-3 m/s). The gap is MJX against C MuJoCo, not the bridge: the
  native rollout equals a plain ``mj_step`` loop bit for bit (tested); the largest MJX gap seen
  was 1.1e-3 m in one step at a = −0.8, where the hand servo saturates its force limit;
- a 50-step episode clear of the obstacles: positions within 2e-3 m, velocities within 3e-2 m/s
  (measured 8.3e-4 m, 1.1e-2 m/s);
- obstacle observations, goals, rewards, step counters and times identical;
- collisions: the first colliding step of each env identical when driven into the rows;
- scripted carry controller (slow test): success 0.969 on both over 64 episodes.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mpchgg_jax as M
from mpchgg_jax.envs import native
from mpchgg_jax.envs.native import NativeGradientError, NativePhysics

TASK = "DynamicSquareObstacles"  # the task of conftest's square_env (MJX)
BATCH = 8  # conftest's batch: the native env's jitted reset/step compile once for every test
POS = np.r_[0:9, 9:11]  # grip, object, object − grip, fingers
VEL = np.r_[14:25]  # object, grip, finger velocities (m/s)


class _Native:
    def __init__(self, name: str, **kw):
        self.env = M.make_env(name, physics="native", **kw)
        self.reset = jax.jit(jax.vmap(self.env.reset))
        self.step = jax.jit(jax.vmap(self.env.step))


@pytest.fixture(scope="module")
def nat() -> _Native:
    return _Native(TASK)


def _actions(seed: int, steps: int, batch: int, scale: float = 0.5, away: bool = False):
    a = scale * jax.random.uniform(jax.random.key(seed), (steps, batch, 4), minval=-1.0, maxval=1.0)
    # away: y ≥ 0 moves the held cube away from the obstacle rows (no contact with them)
    return a.at[..., 1].set(jnp.abs(a[..., 1])) if away else a


def _episode(step, state, actions):
    obs, coll, rew = [], [], []
    for a in actions:
        state = step(state, a)
        obs.append(np.asarray(state.obs.observation))
        coll.append(np.asarray(state.info.collision))
        rew.append(np.asarray(state.reward))
    return state, np.stack(obs), np.stack(coll), np.stack(rew)


@pytest.fixture(scope="module")
def episodes(square_env, nat):
    """The same keys and actions through both backends: 50 steps of moderate random actions that
    stay clear of the obstacle rows."""
    keys = square_env.keys(7)
    actions = _actions(8, square_env.env.spec.episode_steps, square_env.batch, away=True)
    sm, sn = square_env.reset(keys), nat.reset(keys)
    out_m = _episode(square_env.step, sm, actions)
    out_n = _episode(nat.step, sn, actions)
    return dict(reset=(sm, sn), mjx=out_m, native=out_n, actions=actions)


def test_backend_selection_and_thread_default(nat):
    assert nat.env.physics_name == "native"
    assert isinstance(nat.env.physics, NativePhysics)
    assert nat.env.physics.num_threads == native.available_cores()
    if jax.default_backend() == "cpu":
        assert M.make_env("Push").physics_name == "native"  # "auto" on CPU


def test_reset_observation_identical(episodes):
    sm, sn = episodes["reset"]
    np.testing.assert_array_equal(np.asarray(sm.obs.observation), np.asarray(sn.obs.observation))
    np.testing.assert_array_equal(np.asarray(sm.obs.desired_goal), np.asarray(sn.obs.desired_goal))


def test_one_control_step_agrees_with_mjx(episodes):
    om, on = episodes["mjx"][1][0], episodes["native"][1][0]
    assert on.shape == om.shape
    print(f"one control step: |Δpos| ≤ {np.abs(on[:, POS] - om[:, POS]).max():.2e} m, "
          f"|Δvel| ≤ {np.abs(on[:, VEL] - om[:, VEL]).max():.2e} m/s")
    np.testing.assert_allclose(on[:, POS], om[:, POS], atol=5e-4)
    np.testing.assert_allclose(on[:, VEL], om[:, VEL], atol=1e-2)


def test_episode_stays_close_to_mjx_obstacles_and_reward_identical(episodes, nat):
    sm, om, cm, rm = episodes["mjx"]
    sn, on, cn, rn = episodes["native"]
    assert not cm.any() and not cn.any(), "the probe episode must stay clear of the obstacles"
    print(f"episode: |Δpos| ≤ {np.abs(on[..., POS] - om[..., POS]).max():.2e} m, "
          f"|Δvel| ≤ {np.abs(on[..., VEL] - om[..., VEL]).max():.2e} m/s")
    np.testing.assert_allclose(on[..., POS], om[..., POS], atol=2e-3)
    np.testing.assert_allclose(on[..., VEL], om[..., VEL], atol=3e-2)
    np.testing.assert_array_equal(on[..., 25:], om[..., 25:])  # obstacle centre, half-size, velocity
    np.testing.assert_array_equal(rn, rm)
    np.testing.assert_array_equal(np.asarray(sn.step), np.asarray(sm.step))
    np.testing.assert_array_equal(np.asarray(sn.time), np.asarray(sm.time))
    # The reward of the native state, written out: η on a collided step, else 0 within the
    # threshold of the goal, else −1.
    dist = np.linalg.norm(np.asarray(sn.obs.achieved_goal) - np.asarray(sn.obs.desired_goal), axis=-1)
    want = np.where(np.asarray(sn.info.collision), nat.env.eta,
                    np.where(dist < nat.env.spec.distance_threshold, 0.0, -1.0)).astype(np.float32)
    np.testing.assert_array_equal(want, rn[-1])


def test_collisions_agree_with_mjx_when_driving_into_the_rows(square_env, nat):
    """Straight to the goal at full speed through both obstacle rows: the first colliding step of
    each env agrees between the backends (afterwards contact dynamics may diverge)."""
    keys = square_env.keys(11)
    actions = jnp.broadcast_to(jnp.asarray([0.0, -1.0, 0.0, 0.0]), (30, square_env.batch, 4))
    _, _, cm, _ = _episode(square_env.step, square_env.reset(keys), actions)
    _, _, cn, _ = _episode(nat.step, nat.reset(keys), actions)
    assert cn.any(), "the probe should collide somewhere"
    first = lambda c: np.where(c.any(0), c.argmax(0), -1)
    np.testing.assert_array_equal(first(cn), first(cm))


def test_collision_sensor_agrees_with_contacts():
    """The rollout's per-substep flag (contact sensors) equals a plain mj_step loop's contacts."""
    env = M.make_env(TASK, physics="native", num_threads=1)
    ph = env.physics
    m, d = ph.model, mujoco.MjData(ph.model)
    ids = {mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, g) for g in ph.obstacle_geoms}
    state = np.empty(ph.layout.nstate)
    mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    obst = [m.body(g).mocapid[0] for g in ph.obstacle_geoms]
    s = 40
    mocap = np.tile(d.mocap_pos, (s, 1, 1))
    # Obstacle 0 sweeps through the gripper in y; obstacle 1 stays away.
    grip = np.asarray(env.spec.gripper_start)
    mocap[:, obst[0]] = grip + np.stack([np.zeros(s), np.linspace(0.12, -0.12, s), np.zeros(s)], 1)
    ctrl = np.zeros(m.nu)
    ctrl[3:] = 0.019
    control = np.concatenate([np.tile(ctrl, (s, 1)), mocap.reshape(s, -1)], 1)[None]
    _, sens = ph.rollout(state[None], np.zeros((1, m.nv)), control)
    L = ph.layout
    flags = np.any((sens[0][:, L.contact_found] > 0) & (sens[0][:, L.contact_dist] < 0), axis=-1)
    ref = []
    mujoco.mj_setState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    for t in range(s):
        d.ctrl[:] = ctrl
        d.mocap_pos[:] = mocap[t]
        mujoco.mj_step(m, d)
        ref.append(any((c.geom1 in ids or c.geom2 in ids) and c.dist < 0 for c in d.contact[:d.ncon]))
    assert flags.any() and not flags.all()
    np.testing.assert_array_equal(flags, np.asarray(ref))


def test_rebuilt_warm_start_matches_c_mujoco(nat):
    """The rollout equals a plain C loop bit for bit; the rebuilt warm start equals its
    qacc_warmstart to round-off."""
    ph = nat.env.physics
    m, d = ph.model, mujoco.MjData(ph.model)
    rng = np.random.default_rng(0)
    state = np.empty(ph.layout.nstate)
    mujoco.mj_getState(m, d, state, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    mocap = np.tile(d.mocap_pos, (20, 1, 1))
    ctrl = np.r_[rng.uniform(-0.05, 0.05, 3), 0.019, 0.019]
    control = np.concatenate([np.tile(ctrl, (20, 1)), mocap.reshape(20, -1)], 1)[None]
    states, sens = ph.rollout(state[None], np.zeros((1, m.nv)), control)
    for _t in range(20):
        d.ctrl[:] = ctrl
        mujoco.mj_step(m, d)
    loop = np.empty(ph.layout.nstate)
    mujoco.mj_getState(m, d, loop, mujoco.mjtState.mjSTATE_FULLPHYSICS)
    np.testing.assert_array_equal(states[0, -1], loop)
    rebuilt = ph._warmstart(sens[:, -1])[0]
    np.testing.assert_allclose(rebuilt, d.qacc_warmstart, rtol=1e-9, atol=1e-9)
    # A tumbling, rotated cube: the body-frame angular part of the free joint.
    adr = m.joint("object").qposadr[0]
    q = rng.normal(size=4)
    d.qpos[adr + 3:adr + 7] = q / np.linalg.norm(q)
    d.qvel[:] = rng.normal(0, 1.0, m.nv)
    mujoco.mj_forward(m, d)
    np.testing.assert_allclose(ph._warmstart(d.sensordata[None])[0], d.qacc, rtol=1e-9, atol=1e-9)


def test_one_host_call_per_batched_step_and_thread_count_invariance(nat):
    """vmap makes one callback for the whole batch; 1 and 2 threads give bit-identical states."""
    one = M.make_env(TASK, physics="native", num_threads=1)
    calls = []
    host = one.physics._host_step
    one.physics._host_step = lambda *a: (calls.append(a[2].shape), host(*a))[1]  # before tracing
    step1 = jax.jit(jax.vmap(one.step))
    keys = jax.random.split(jax.random.key(5), BATCH)
    s1, s2 = nat.reset(keys), nat.reset(keys)
    for a in _actions(6, 3, BATCH):
        s1, s2 = step1(s1, a), nat.step(s2, a)
    assert calls == [(BATCH, one.physics.model.nu)] * 3, calls
    assert nat.env.physics.num_threads != 1 or native.available_cores() == 1
    for a, b in zip(jax.tree.leaves(s1.data), jax.tree.leaves(s2.data)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_jitted_scan_rollout_compiles_once_and_resumes_exactly(nat):
    env = nat.env
    traces = []

    def rollout(state, actions):
        traces.append(1)

        def body(s, a):
            s = jax.vmap(env.step)(s, a)
            return s, s.obs.observation
        return jax.lax.scan(body, state, actions)

    run = jax.jit(rollout)
    s0 = nat.reset(jax.random.split(jax.random.key(1), BATCH))
    acts = _actions(2, 10, BATCH)
    s_full, obs_full = run(s0, acts)
    s_half, _ = run(s0, acts[:5])
    # Resume from a host copy of the state (as a checkpoint would): bit-identical continuation.
    s_half = s_half.replace(data=jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), s_half.data))
    s_resumed, obs_resumed = run(s_half, acts[5:])
    assert len(traces) == 2  # one trace per distinct scan length, none per call
    run(s0, acts)
    assert len(traces) == 2
    assert np.all(np.isfinite(np.asarray(obs_full)))
    np.testing.assert_array_equal(np.asarray(obs_resumed), np.asarray(obs_full[5:]))
    for a, b in zip(jax.tree.leaves(s_resumed.data), jax.tree.leaves(s_full.data)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_same_key_bit_identical(nat):
    keys = jax.random.split(jax.random.key(9), BATCH)
    acts = _actions(3, 4, BATCH)
    runs = [_episode(nat.step, nat.reset(keys), acts)[1] for _ in range(2)]
    np.testing.assert_array_equal(runs[0], runs[1])


def test_gradient_through_native_physics_names_mjx(nat):
    env = nat.env
    s = jax.jit(env.reset)(jax.random.key(0))

    @jax.jit
    def loss(a):
        return jnp.sum(env.step(s, a).obs.observation[0:3])

    with pytest.raises(NativeGradientError, match="mjx"):
        jax.grad(loss)(jnp.zeros(4))
    with pytest.raises(NativeGradientError, match="MJX"):
        jax.jvp(loss, (jnp.zeros(4),), (jnp.ones(4),))
    assert np.isfinite(float(loss(jnp.zeros(4))))  # the primal is fine


@pytest.mark.parametrize("bad", [0, -2, 1.5, True])
def test_bad_thread_count_is_an_error(bad):
    with pytest.raises(ValueError, match="num_threads"):
        native.resolve_num_threads(bad)


def test_thread_count_far_above_cores_is_clamped_with_a_warning():
    cores = native.available_cores()
    assert native.resolve_num_threads(None) == cores
    assert native.resolve_num_threads(1) == 1
    with pytest.warns(RuntimeWarning, match="far above"):
        assert native.resolve_num_threads(1000 * cores) == cores
    with pytest.raises(ValueError, match="num_threads"):
        M.make_env("Push", physics="native", num_threads=0)


def test_push_native_step_and_mjcf_argument():
    """Push (no obstacles): no collision sensors, an explicit mjcf gives the same backend."""
    from mpchgg_jax.envs import scene

    env = M.make_env("Push", physics="native", num_threads=1)
    s = jax.jit(env.step)(env.reset(jax.random.key(0)), jnp.asarray([0.0, 1.0, 0.0, 0.0]))
    assert not bool(s.info.collision) and np.all(np.isfinite(np.asarray(s.obs.observation)))
    ph = NativePhysics(env.mj_model, [], num_threads=1, mjcf=scene.build_mjcf(env.spec))
    assert ph.model.nsensordata == env.physics.model.nsensordata


@pytest.mark.slow
def test_scripted_controller_success_rate_matches_mjx(square_env, nat):
    """The scripted carry controller succeeds as often on both backends (within sampling error)."""
    from mpchgg_jax.envs.scripted import scripted_policy

    pol = jax.jit(jax.vmap(scripted_policy(square_env.env.spec)))
    rates = []
    for reset, step in ((square_env.reset, square_env.step), (nat.reset, nat.step)):
        succ = []
        for seed in range(8):  # 64 episodes
            s = reset(square_env.keys(100 + seed))
            done = np.zeros(BATCH, bool)
            for _ in range(square_env.env.spec.episode_steps):
                s = step(s, pol(s.obs.observation, s.obs.desired_goal))
                done |= np.asarray(s.info.is_success)
            succ.append(done)
        rates.append(np.concatenate(succ).mean())
    print(f"scripted success rate over 64 episodes: mjx {rates[0]:.3f}, native {rates[1]:.3f}")
    p = (rates[0] + rates[1]) / 2
    sigma = np.sqrt(max(p * (1 - p), 0.05) * 2 / 64)
    assert abs(rates[0] - rates[1]) < 3 * sigma, rates
