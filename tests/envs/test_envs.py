"""Environment tests: specs, obstacle motion, MJX reset/step, collisions, grasp, determinism."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
import pytest

import mpchgg_jax as M
from mpchgg_jax.envs import obstacles as O
from mpchgg_jax.envs import scene
from mpchgg_jax.envs.scripted import bar_crossing_contacts, scripted_policy
from mpchgg_jax.envs.tasks import ObstacleSpec, TaskSpec, get_task
from mpchgg_jax.envs.wrappers import AutoReset

HELD_TASKS = [n for n in M.TASKS if get_task(n).held]


# Specs ------------------------------------------------------------------------------------------
@pytest.mark.parametrize("name", M.TASKS)
def test_every_task_builds_and_has_spec_sizes(name):
    spec = get_task(name)
    model = scene.build_model(spec)
    assert model.nmocap == spec.num_obstacles + 1
    assert spec.observation_size == 25 + 9 * spec.num_obstacles
    assert model.nu == 5 and model.nq == 12
    assert (model.eq_type.size == 1) == spec.use_weld
    # A welded cube has no friction grasp: no pad–cube contact pair, the fingers rest on its faces.
    pad_pairs = {(model.pair_geom1[i], model.pair_geom2[i]) for i in range(model.npair)} & {
        (model.geom(p).id, model.geom("object").id) for p in ("pad_l", "pad_r")}
    assert (len(pad_pairs) == 0) == spec.use_weld
    assert scene.closed_finger_target(spec) == (scene.OBJECT_HALF if spec.use_weld else scene.FINGER_CLOSED)


@pytest.mark.parametrize("name", ["DynamicRectObstacles", "DynamicSquareObstacles", "Push"])
def test_mjx_contact_cap(name):
    """With obstacles MJX keeps 16 contacts per contact dimension (the finger pads' condim-4 ones
    apart); without, every candidate; mjx_max_contacts overrides, and a bad value is refused."""
    from mujoco import mjx

    def contacts(spec):
        m = mjx.put_model(scene.build_model(spec), impl="jax")
        return np.bincount(np.asarray(mjx.make_data(m, impl="jax")._impl.contact.dim), minlength=5)

    spec = get_task(name)
    capped, full = contacts(spec), contacts(spec.replace(mjx_max_contacts=-1))
    if spec.num_obstacles:
        assert spec.max_contacts == 16 and capped[3] == 16 < full[3]
        assert capped[4] == full[4] == (0 if spec.use_weld else 8)  # 4 per pad, below the cap
    else:
        assert spec.max_contacts == -1 and (capped == full).all()
    assert contacts(spec.replace(mjx_max_contacts=4))[3] == 4
    with pytest.raises(ValueError, match="mjx_max_contacts"):
        spec.replace(mjx_max_contacts=0)


@pytest.mark.slow  # test_contact_cap.py checks the same flags, state by state, in the heavy tier
def test_mjx_contact_cap_keeps_the_collisions(square_env):
    """Driven at full speed through both obstacle rows, the capped MJX env (16 contacts per
    dimension) flags the same collisions as one with every candidate contact: the same first
    colliding step in each env, and the same flags up to it (after a hit, contact dynamics may
    differ)."""
    ce = square_env
    assert ce.env.spec.max_contacts == 16
    env = M.make_env("DynamicSquareObstacles", physics="mjx", mjx_max_contacts=-1)
    assert env.spec.max_contacts == -1
    full = (jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step)))
    keys, steps = ce.keys(11), 12
    action = jnp.tile(jnp.asarray([0.0, -1.0, 0.0, 0.0]), (ce.batch, 1))
    flags = []
    for reset, step in ((ce.reset, ce.step), full):
        s, hits = reset(keys), []
        for _ in range(steps):
            s = step(s, action)
            hits.append(np.asarray(s.info.collision))
        flags.append(np.stack(hits, 1))
    capped, every = flags
    assert every.any(1).sum() >= 2, "the probe should collide in several envs"
    first = lambda c: np.where(c.any(1), c.argmax(1), steps)
    np.testing.assert_array_equal(first(capped), first(every))
    upto = np.arange(steps)[None] <= first(every)[:, None]
    np.testing.assert_array_equal(capped[upto], every[upto])


def test_unknown_task_lists_valid_names():
    with pytest.raises(ValueError, match="DynamicSquareObstacles"):
        M.make_env("NoSuchTask")


@pytest.mark.parametrize("kwargs, match", [
    (dict(half_size=(-0.03, 0.03, 0.03)), "half_size"),
    (dict(speed=(0.9, 0.6)), "speed range"),
])
def test_invalid_obstacle_specs_are_rejected(kwargs, match):
    base = dict(name="o", center=(1.3, 0.6, 0.435), half_size=(0.03, 0.03, 0.03))
    with pytest.raises(ValueError, match=match):
        ObstacleSpec(**{**base, **kwargs})


def test_start_inside_an_obstacle_is_rejected():
    blocker = ObstacleSpec(name="o", center=(1.3, 1.0, 0.435), half_size=(0.03, 0.03, 0.03))
    with pytest.raises(ValueError, match="inside the sweep"):
        TaskSpec(name="bad", obstacles=(blocker,))


@pytest.mark.parametrize("field, value", [("substeps", 0), ("episode_steps", -5), ("timestep", 0.0),
                                          ("distance_threshold", float("nan")), ("substeps", 2.5),
                                          ("episode_steps", True), ("mjx_max_contacts", 4.0)])
def test_invalid_task_fields_are_rejected_with_the_value(field, value):
    with pytest.raises(ValueError, match=field):
        get_task("Push", **{field: value})


def test_counts_of_numpy_integer_types_are_stored_as_int():
    spec = get_task("Push", episode_steps=np.int64(20), substeps=np.int32(4))
    assert (spec.episode_steps, spec.substeps) == (20, 4) and type(spec.episode_steps) is int


def test_bad_env_settings_are_rejected():
    with pytest.raises(ValueError, match="action_mode"):
        M.make_env("Push", action_mode="velocity")
    with pytest.raises(ValueError, match="eta"):
        M.make_env("Push", eta=-0.5)
    with pytest.raises(ValueError, match="eta"):
        M.make_env("Push", eta=float("-inf"))
    with pytest.raises(ValueError, match=r"goal must have shape \(3,\), got \(2,\)"):
        M.make_env("Push", physics="native").reset(jax.random.key(0), goal=jnp.zeros(2))
    with pytest.raises(ValueError, match="unknown task field"):
        M.make_env("Push", horizon=3)


# Obstacle motion ----------------------------------------------------------------------------------
def _random_params(key, n=64):
    k1, k2, k3, k4 = jax.random.split(key, 4)
    amp = jax.random.uniform(k1, (n,), minval=0.05, maxval=0.25)
    return O.ObstacleParams(center=jnp.tile(jnp.array([1.3, 0.6, 0.435]), (n, 1)), half_size=jnp.full((n, 3), 0.03),
                            amplitude=amp, speed=jax.random.uniform(k2, (n,), minval=0.2, maxval=0.9),
                            direction=jnp.where(jax.random.bernoulli(k3, 0.5, (n,)), 1.0, -1.0),
                            phase=jax.random.uniform(k4, (n,)))


def _asin_formula(p, t):
    a, v = np.asarray(p.amplitude, np.float64), np.asarray(p.speed, np.float64)
    period = 4 * a / v
    return (np.asarray(p.center[:, 0], np.float64) + np.asarray(p.direction) * (2 * a / np.pi)
            * np.arcsin(np.sin(2 * np.pi * np.asarray(p.phase, np.float64) + 2 * np.pi * t / period)))


def test_obstacles_follow_the_triangle_wave_and_stay_in_range():
    p = _random_params(jax.random.key(0))
    times = np.asarray(jax.random.uniform(jax.random.key(1), (50,), minval=0.0, maxval=20.0))
    pos, vel = O.obstacle_trajectory(p, jnp.asarray(times))
    for i, t in enumerate(times):
        np.testing.assert_allclose(pos[i, :, 0], _asin_formula(p, t), atol=2e-5)
    lo = p.center[:, 0] - p.amplitude - 1e-5
    hi = p.center[:, 0] + p.amplitude + 1e-5
    assert bool(jnp.all((pos[..., 0] >= lo) & (pos[..., 0] <= hi)))
    np.testing.assert_allclose(pos[..., 1:], jnp.broadcast_to(p.center[None, :, 1:], pos[..., 1:].shape))
    np.testing.assert_allclose(jnp.abs(vel[..., 0]), jnp.broadcast_to(p.speed, vel[..., 0].shape), rtol=1e-6)


def test_measured_speed_equals_sampled_speed_and_reflections_happen():
    p = _random_params(jax.random.key(2))
    dt = 1e-3
    times = jnp.arange(0.0, 3.0, dt)
    x = O.obstacle_trajectory(p, times)[0][..., 0]  # (T, n)
    speed = jnp.abs(jnp.diff(x, axis=0)) / dt
    # Away from the reflections, the finite-difference speed is the sampled |v|.
    away = jnp.abs(jnp.abs(x[1:] - p.center[:, 0]) - p.amplitude) > 2e-3
    ratio = jnp.where(away, speed / p.speed, 1.0)
    np.testing.assert_allclose(ratio, 1.0, atol=2e-2)
    flips = jnp.sum(jnp.diff(jnp.sign(jnp.diff(x, axis=0)), axis=0) != 0, axis=0)
    assert bool(jnp.all(flips >= 1))  # 3 s at >= 0.2 m/s over <= 0.5 m of travel reflects


def test_gradients_are_finite_at_reflections():
    p = _random_params(jax.random.key(3), n=8)
    # Times exactly at a reflection of obstacle 0: s = 4aφ + v t = a (mod 4a).
    a, v, phi = p.amplitude[0], p.speed[0], p.phase[0]
    t_ref = ((a - 4 * a * phi) % (4 * a)) / v
    f = lambda t, speed, phase: O.obstacle_state(p.replace(speed=speed, phase=phase), t)[0][0, 0]
    grads = jax.grad(f, argnums=(0, 1, 2))(t_ref, p.speed, p.phase)
    assert all(bool(jnp.all(jnp.isfinite(g))) for g in grads)


def test_static_and_fixed_obstacles_are_finite():
    spec = get_task("DynamicLiftedObstacles")
    p = O.sample_obstacle_params(jax.random.key(0), spec)
    pos, vel = O.obstacle_trajectory(p, jnp.linspace(0, 5, 11))
    assert bool(jnp.all(jnp.isfinite(pos)))
    np.testing.assert_allclose(pos[:, 2], jnp.broadcast_to(p.center[2], pos[:, 2].shape))  # the bar: a = 0
    np.testing.assert_array_equal(vel[:, 2], 0.0)
    mixed = O.sample_obstacle_params(jax.random.key(1), get_task("DynamicMixedObstacles"))
    xs = O.obstacle_trajectory(mixed, jnp.linspace(0, 5, 11))[0][:, 1, 0]
    np.testing.assert_allclose(xs, xs[0])  # the static rectangle stays where it was drawn


# Grasp (C MuJoCo on the same MJCF and control mapping; every held task) ---------------------------
@pytest.mark.parametrize("name", HELD_TASKS)
def test_held_cube_stays_within_1cm_over_50_full_speed_steps(name):
    spec = get_task(name)
    m = scene.build_model(spec)
    d = mujoco.MjData(m)
    d.qpos[3:5] = scene.OBJECT_HALF
    jo = m.joint("object").qposadr[0]
    mujoco.mj_forward(m, d)
    g0 = np.asarray(spec.gripper_start)
    rng = np.random.default_rng(0)
    target, worst = g0.copy(), 0.0
    for _k in range(50):
        a = np.sign(rng.uniform(-1, 1, 3))  # full speed, random direction changes
        grip = d.site("grip").xpos.copy()
        target = np.clip(np.clip(target + spec.action_scale * a, spec.workspace_low, spec.workspace_high),
                         grip - spec.max_lead, grip + spec.max_lead)
        if spec.planar:
            target[2] = g0[2]
        d.ctrl[:3] = target - g0
        d.ctrl[3:] = scene.closed_finger_target(spec)
        for _ in range(spec.substeps):
            mujoco.mj_step(m, d)
            worst = max(worst, float(np.linalg.norm(d.qpos[jo:jo + 3] - d.site("grip").xpos)))
    assert worst < 0.01, f"{name}: cube moved {worst * 100:.2f} cm from the grip"


def test_lifted_bar_can_be_crossed_without_touching_it():
    """The held cube clears the bar at the Lifted workspace's top (the reason for the departure from
    the original's z ≤ 0.49: there the cube's bottom rests on the bar's top and every crossing touches)."""
    spec = get_task("DynamicLiftedObstacles")
    hits, y = bar_crossing_contacts(spec)
    assert y < 0.55 and hits == 0, (hits, y)
    hits_spec, y_spec = bar_crossing_contacts(spec.replace(workspace_high=(1.55, 1.10, 0.49)))
    assert y_spec < 0.55 and hits_spec > 0, (hits_spec, y_spec)


# MJX env ------------------------------------------------------------------------------------------
def _run(ce, state, actions_fn, steps):
    states = []
    for k in range(steps):
        state = ce.step(state, actions_fn(k, state))
        states.append(state)
    return states


def test_reset_step_shapes_no_nan_and_reward_definition(square_env):
    ce = square_env
    state = ce.reset(ce.keys(0))
    spec = ce.env.spec
    assert state.obs.observation.shape == (ce.batch, spec.observation_size)
    assert state.obs.achieved_goal.shape == (ce.batch, 3) and state.obs.desired_goal.shape == (ce.batch, 3)
    rng = np.random.default_rng(0)
    states = _run(ce, state, lambda k, s: jnp.asarray(rng.uniform(-1, 1, (ce.batch, 4)), jnp.float32),
                  spec.episode_steps)
    for s in states:
        assert bool(jnp.all(jnp.isfinite(s.obs.observation)))
        # the reward written out: η on a collided step (at the goal or not), else 0 within the
        # threshold of the goal, else −1
        dist = np.linalg.norm(np.asarray(s.obs.achieved_goal) - np.asarray(s.obs.desired_goal), axis=-1)
        expect = np.where(np.asarray(s.info.collision), ce.env.eta,
                          np.where(dist < spec.distance_threshold, 0.0, -1.0)).astype(np.float32)
        np.testing.assert_array_equal(s.reward, expect)
    last = states[-1]
    assert bool(jnp.all(last.done)) and not bool(jnp.any(states[-2].done))
    np.testing.assert_array_equal(last.step, spec.episode_steps)
    np.testing.assert_allclose(last.time, spec.episode_steps * spec.control_dt, rtol=1e-5)
    # Obstacle entries of the observation follow the motion function at the state's time.
    pos = jax.jit(jax.vmap(O.obstacle_state))(last.obstacles, last.time)[0]  # one compile, not op by op
    np.testing.assert_allclose(last.obs.observation[:, 25:].reshape(ce.batch, -1, 9)[..., :3], pos, atol=1e-6)
    # The welded cube stays with the gripper through random full-speed motion.
    assert float(jnp.max(jnp.linalg.norm(last.obs.observation[:, 6:9], axis=1))) < 0.01


def test_same_key_same_rollout(square_env):
    ce = square_env
    acts = jnp.asarray(np.random.default_rng(1).uniform(-1, 1, (5, ce.batch, 4)), jnp.float32)
    a = _run(ce, ce.reset(ce.keys(3)), lambda k, s: acts[k], 5)[-1]
    b = _run(ce, ce.reset(ce.keys(3)), lambda k, s: acts[k], 5)[-1]
    np.testing.assert_array_equal(a.obs.observation, b.obs.observation)
    c = ce.reset(ce.keys(4))
    assert not np.allclose(c.obs.desired_goal, ce.reset(ce.keys(3)).obs.desired_goal)


def test_initial_state_independent_of_goal(square_native):
    # A target task's initial state with another goal: same state, new goal (HGG starts episodes so).
    ce = square_native
    goal = jnp.tile(jnp.array([1.2, 0.5, 0.425]), (ce.batch, 1))
    g = jax.jit(jax.vmap(ce.env.reset))(ce.keys(3), goal)
    np.testing.assert_array_equal(g.obs.observation, ce.reset(ce.keys(3)).obs.observation)
    np.testing.assert_allclose(g.obs.desired_goal, goal)


def test_nonfinite_actions_hold_and_are_flagged(square_env):
    ce = square_env
    s = ce.reset(ce.keys(5))
    bad = jnp.zeros((ce.batch, 4)).at[0, 1].set(jnp.nan).at[1, 0].set(jnp.inf)
    s2 = ce.step(s, bad)
    np.testing.assert_array_equal(s2.info.nonfinite_action, [True, True] + [False] * (ce.batch - 2))
    assert bool(jnp.all(jnp.isfinite(s2.obs.observation)))
    np.testing.assert_allclose(s2.target[0], s.target[0])


def test_wrong_action_shape_is_a_trace_time_error(square_env):
    env = square_env.env
    state = jax.tree.map(lambda x: x[0], square_env.reset(square_env.keys(0)))
    with pytest.raises(ValueError, match="action must have shape"):
        jax.eval_shape(env.step, state, jnp.zeros((3,)))


def test_observation_is_the_same_at_25_and_100_hz():
    """One 40 ms control step at 25 Hz (20 substeps) and four 10 ms steps at 100 Hz (5 substeps)
    with the same command (the first step moves the target, the others hold it) from the same reset
    end in the same observation: positions, velocities in m/s, obstacles, time."""
    slow = M.make_env("DynamicSquareObstacles", physics="native")
    fast = M.make_env("DynamicSquareObstacles", physics="native", substeps=5, episode_steps=240)
    assert slow.spec.control_dt == pytest.approx(0.04) and fast.spec.control_dt == pytest.approx(0.01)
    keys = jax.random.split(jax.random.key(6), 8)
    move = jnp.tile(jnp.array([1.0, -1.0, 0.0, 0.0]), (8, 1))
    s = jax.jit(jax.vmap(slow.step))(jax.jit(jax.vmap(slow.reset))(keys), move)
    step_fast = jax.jit(jax.vmap(fast.step))
    f = jax.jit(jax.vmap(fast.reset))(keys)
    for a in (move, 0 * move, 0 * move, 0 * move):
        f = step_fast(f, a)
    np.testing.assert_allclose(np.asarray(f.time), np.asarray(s.time), atol=1e-6)
    np.testing.assert_allclose(np.asarray(f.target), np.asarray(s.target), atol=1e-7)
    np.testing.assert_allclose(np.asarray(f.obs.observation), np.asarray(s.obs.observation), atol=1e-5)
    assert float(jnp.max(jnp.abs(s.obs.observation[:, 20:22]))) > 0.1  # it does move (m/s)


def _park(params, which_phase):
    """Obstacles static at chosen phases (0: centre, 0.25: +a, 0.75: −a of the range)."""
    return params.replace(speed=jnp.zeros_like(params.speed), phase=jnp.full_like(params.phase, which_phase))


def _drive(ce, state, action, steps):
    out = []
    for _ in range(steps):
        state = ce.step(state, jnp.tile(jnp.asarray(action, jnp.float32), (ce.batch, 1)))
        out.append(state)
    return out


def _box_gap(centre_a, half_a, centre_b, half_b):
    """Largest per-axis separation between two axis-aligned boxes (< 0: overlap)."""
    return jnp.max(jnp.abs(centre_a - centre_b) - half_a - half_b, axis=-1)


def test_collision_when_driven_into_an_obstacle_and_none_when_clear(square_env):
    ce = square_env
    s = ce.reset(ce.keys(7))
    # Row y = 0.8 blocked at the gripper's x; row y = 0.6 parked far to the side.
    s = s.replace(obstacles=s.obstacles.replace(
        speed=jnp.zeros_like(s.obstacles.speed),
        phase=s.obstacles.phase.at[:, 1].set(0.0).at[:, 0].set(0.25)))
    states = _drive(ce, s, [0.0, -1.0, 0.0, 0.0], 12)
    coll = np.asarray([st.info.collision[0] for st in states])
    assert coll.any()
    # Analytic check on the gripper's boxes (object, pads, palm) against the obstacle's box: no
    # collision is reported while they are clearly apart; the first flagged step is where they meet.
    obst_c, obst_h = jnp.array([1.3, 0.8, 0.435]), jnp.full((3,), 0.03)
    def gap(st):
        grip, obj = st.obs.observation[0, 0:3], st.obs.achieved_goal[0]
        pad_y = st.obs.observation[0, 9:11] + scene.PAD_HALF[1]
        boxes = [(obj, jnp.full((3,), scene.OBJECT_HALF)),
                 (grip + jnp.array([0.0, 0.0, scene.PALM_Z]), jnp.asarray(scene.PALM_HALF)),
                 (grip + jnp.array([0.0, pad_y[0], 0.0]), jnp.asarray(scene.PAD_HALF)),
                 (grip - jnp.array([0.0, pad_y[1], 0.0]), jnp.asarray(scene.PAD_HALF))]
        return min(float(_box_gap(c, h, obst_c, obst_h)) for c, h in boxes)
    gaps = [gap(st) for st in states]
    first = int(np.argmax(coll))
    assert first >= 2 and all(g > 0.01 for g in gaps[:first - 1])
    assert min(gaps[first - 1:first + 1]) < 0.005
    # Clear: both rows parked at the ends of their ranges, gripper goes straight down the middle.
    clear = s.replace(obstacles=_park(s.obstacles, 0.25))
    states = _drive(ce, clear, [0.0, -1.0, 0.0, 0.0], 14)
    assert not any(bool(st.info.collision[0]) for st in states)
    assert float(states[-1].obs.achieved_goal[0, 1]) < 0.6  # it did pass both rows


def test_obstacle_sweeping_through_the_cube_within_one_control_step_collides(square_env):
    ce = square_env
    s = ce.reset(ce.keys(8))
    s = s.replace(obstacles=_park(s.obstacles, 0.25))  # both at x = 1.52, out of the way
    for _ in range(12):  # command the target to the row's y and let the hand settle there
        a_y = jnp.clip((0.8 - s.target[:, 1]) / ce.env.spec.action_scale, -1.0, 1.0)
        s = ce.step(s, jnp.zeros((ce.batch, 4)).at[:, 1].set(a_y))
    cube = s.obs.achieved_goal[0]
    assert abs(float(cube[1]) - 0.8) < 0.04 and not bool(s.info.collision[0])
    # Row-0.8 obstacle at 5 m/s: 20 cm per control step, from 12 cm on one side to 8 cm on the other.
    p = s.obstacles
    a = p.amplitude[0, 1]
    speed = 5.0
    s_now = (4 * a - (0.12 + (float(cube[0]) - 1.3)))  # travelled distance giving x = cube_x − 0.12 (rising)
    phase = ((s_now - speed * s.time[0]) % (4 * a)) / (4 * a)
    p = p.replace(speed=p.speed.at[:, 1].set(speed), direction=p.direction.at[:, 1].set(1.0),
                  phase=p.phase.at[:, 1].set(phase))
    s = s.replace(obstacles=p)
    x_before = float(O.obstacle_state(jax.tree.map(lambda v: v[0], p), s.time[0])[0][1, 0])
    s2 = ce.step(s, jnp.zeros((ce.batch, 4)))
    x_after = float(s2.obs.observation[0, 25 + 9])
    assert x_before < float(cube[0]) - 0.055 and x_after > float(cube[0]) + 0.055  # clear at both ends
    assert bool(s2.info.collision[0])


def test_autoreset_fresh_goal_and_terminal_observation_kept(square_native):
    square_env = square_native  # the wrapper's logic is engine-independent; native compiles in a second
    env = AutoReset(square_env.env)
    reset = jax.jit(jax.vmap(env.reset))
    step = jax.jit(jax.vmap(env.step))
    s = reset(square_env.keys(9))
    goals = [np.asarray(s.obs.desired_goal)]
    zero = jnp.zeros((square_env.batch, 4))
    # Cheap: shorten the episode by starting near its end.
    s = s.replace(step=jnp.full_like(s.step, env.spec.episode_steps - 1))
    prev = s
    s = step(s, zero)
    assert bool(jnp.all(s.extras["episode_done"]))
    goals.append(np.asarray(s.obs.desired_goal))
    assert not np.allclose(goals[0], goals[1])  # a fresh goal every episode
    np.testing.assert_array_equal(s.step, 0)
    np.testing.assert_allclose(s.extras["terminal_desired_goal"], prev.obs.desired_goal)
    assert not np.allclose(s.extras["terminal_observation"], s.obs.observation)
    s2 = step(s, zero)
    assert not bool(jnp.any(s2.extras["episode_done"]))


@pytest.mark.heavy
@pytest.mark.parametrize("name, seed, bound", [("DynamicSquareObstacles", 10, 0.9), ("Push", 11, 0.65)])
def test_scripted_controller_reaches_the_goal_mostly(name, seed, bound):
    """The tasks are solvable: carry past the moving cubes (Square) and push (Push), on native
    physics (the engines agree; see test_native). Measured over these 64 episodes: Square 1.00
    (0.97 over another 64), Push 0.80."""
    env = M.make_env(name, physics="native")
    n = 64
    reset, step = jax.jit(jax.vmap(env.reset)), jax.jit(jax.vmap(env.step))
    pol = jax.jit(jax.vmap(scripted_policy(env.spec)))
    s = reset(jax.random.split(jax.random.key(seed), n))
    success = np.zeros(n, bool)
    for _ in range(env.spec.episode_steps):
        s = step(s, pol(s.obs.observation, s.obs.desired_goal))
        success |= np.asarray(s.info.is_success)
    print(f"{name}: scripted success {success.mean():.3f} over {n} episodes")
    assert success.mean() >= bound, \
        f"the scripted controller reached the goal in {success.mean():.2f} of {name}'s episodes"


@pytest.mark.parametrize("name", ["Push", "DynamicSquareObstacles-pushed"])
def test_pushed_cube_stays_on_the_table_under_random_actions(name):
    """Regression: stiff pad contacts once launched a pushed cube out of the scene (C MuJoCo)."""
    spec = get_task(name)
    m = scene.build_model(spec)
    jo = m.joint("object").qposadr[0]
    g0 = np.asarray(spec.gripper_start)
    worst = 0.0
    for seed in range(24):
        d = mujoco.MjData(m)
        d.qpos[3:5] = scene.FINGER_CLOSED
        d.qpos[jo:jo + 3] = spec.object_start_position
        d.qpos[jo + 3] = 1.0
        mujoco.mj_forward(m, d)
        rng = np.random.default_rng(seed)
        target = g0.copy()
        for _ in range(spec.episode_steps):
            grip = d.site("grip").xpos.copy()
            target = np.clip(np.clip(target + spec.action_scale * rng.uniform(-1, 1, 3), spec.workspace_low,
                                     spec.workspace_high), grip - spec.max_lead, grip + spec.max_lead)
            target[2] = g0[2]
            d.ctrl[:3] = target - g0
            d.ctrl[3:] = scene.FINGER_CLOSED
            mujoco.mj_step(m, d, spec.substeps)
            worst = max(worst, float(d.qpos[jo + 2]) - spec.object_start_position[2])
            assert d.qpos[jo + 2] > -0.01  # pushed off the table, it lands on the floor
    assert worst < 0.03, f"{name}: the cube was thrown {worst:.3f} m up"
