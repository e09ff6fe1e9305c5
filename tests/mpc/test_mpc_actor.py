"""MPC actor (Algorithm 2), obstacle prediction, and the MPC-only controller in the env."""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import mpchgg_jax
from mpchgg_jax import get_task
from mpchgg_jax.envs.obstacles import obstacle_trajectory, sample_obstacle_params
from mpchgg_jax.mpc import ActorConfig, MPCConfig, init_state, mpc_only_step, prediction, step, step_to_subgoal

SPEC = get_task("DynamicSquareObstacles")
MPC = MPCConfig.from_task(SPEC)
ACTOR = ActorConfig(mpc=MPC)


def _obs(grip, vel, centers, halves, vels):
    obs = np.zeros(SPEC.observation_size, np.float32)
    obs[0:3], obs[20:23] = grip, vel
    for i, (c, h, v) in enumerate(zip(centers, halves, vels)):
        obs[25 + 9 * i: 34 + 9 * i] = np.concatenate([c, h, v])
    return jnp.asarray(obs)


@functools.cache
def _jitted_step():
    return jax.jit(lambda s, o, g, c, h: step_to_subgoal(s, o, g, jnp.float32(0.3), c, h, ACTOR))


def test_subgoal_rule():
    from mpchgg_jax.mpc.actor import subgoal_from_action

    grip = jnp.array([1.3, 1.0, 0.427])
    far = jnp.array([1.3, 0.5, 0.425])
    a = jnp.array([1.0, -0.5, 0.0, 0.0])
    np.testing.assert_allclose(subgoal_from_action(grip, far, a, ACTOR), grip + 0.05 * a[:3])
    near = grip + jnp.array([0.05, -0.05, 0.0])  # 0.071 < N·Ts·v_max = 0.08
    np.testing.assert_allclose(subgoal_from_action(grip, near, a, ACTOR), near)


def test_prediction_true_motion_and_constant_velocity():
    params = sample_obstacle_params(jax.random.key(0), SPEC)
    t = jnp.float32(1.234)
    got = prediction.true_motion(params, t, MPC)
    want, _ = obstacle_trajectory(params, t + MPC.dt * jnp.arange(1, 9, dtype=jnp.float32))
    np.testing.assert_allclose(got, want)
    obs = _obs([1.3, 1.0, 0.427], [0, 0, 0], [[1.2, 0.6, 0.435], [1.4, 0.8, 0.435]],
               [[0.03] * 3] * 2, [[0.5, 0, 0], [-0.7, 0, 0]])
    centers, half = prediction.constant_velocity(obs, MPC)
    assert centers.shape == (8, 2, 3)
    np.testing.assert_allclose(centers[-1, :, 0], [1.2 + 0.08 * 0.5, 1.4 - 0.08 * 0.7], atol=1e-6)
    np.testing.assert_allclose(half, 0.03)


def test_feasible_then_fallback_then_decelerate():
    f = _jitted_step()
    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    grip, vel = np.array([1.3, 0.9, 0.427]), np.array([0.0, -0.3, 0.0])
    obs = _obs(grip, vel, far[0], half, np.zeros((2, 3)))
    goal = jnp.array([1.3, 0.85, 0.427])
    state = init_state(ACTOR)
    action, state, info = f(state, obs, goal, far, half)
    assert bool(info.feasible) and not bool(info.fallback)
    plan_p, plan_v = state.positions, state.velocities
    np.testing.assert_allclose(action[:3], np.clip(plan_p[0] + ACTOR.lead * plan_v[0], MPC.workspace_low, MPC.workspace_high), atol=1e-6)
    assert float(action[3]) == pytest.approx(0.3)  # finger command passed through
    # An obstacle right on the gripper: every solve is infeasible; play the stored plan, then stop.
    on_top = jnp.broadcast_to(jnp.array([[1.3, 0.9, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    for k in range(1, MPC.horizon + 2):
        action, state, info = f(state, obs, goal, on_top, half)
        assert not bool(info.feasible)
        if k < MPC.horizon:
            assert bool(info.fallback)
            want = plan_p[k] + ACTOR.lead * plan_v[k]
            np.testing.assert_allclose(action[:3], np.clip(want, MPC.workspace_low, MPC.workspace_high), atol=1e-6)
        else:
            assert bool(info.decelerate)
            np.testing.assert_allclose(action[:2], grip[:2], atol=1e-6)
    # Feasible again: the counter resets.
    action, state, info = f(state, obs, goal, far, half)
    assert bool(info.feasible) and int(state.since_feasible) == 0


@pytest.mark.heavy
def test_first_step_infeasible_decelerates_and_vmaps():
    half = jnp.full((2, 3), 0.03)
    on_top = jnp.broadcast_to(jnp.array([[1.3, 0.9, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    obs = _obs([1.3, 0.9, 0.427], [0, 0, 0], on_top[0], half, np.zeros((2, 3)))
    rl = jnp.array([0.5, 0.5, 0.0, 1.0])
    goal = jnp.array([1.3, 0.5, 0.425])
    B = 3
    batched = jax.jit(jax.vmap(lambda s, o: step(s, o, goal, rl, on_top, half, ACTOR)))
    states = jax.vmap(lambda _: init_state(ACTOR))(jnp.arange(B))
    action, states, info = batched(states, jnp.stack([obs] * B))
    assert action.shape == (B, 4)
    assert bool(jnp.all(info.decelerate))
    np.testing.assert_allclose(action[:, :2], np.tile([1.3, 0.9], (B, 1)), atol=1e-6)
    np.testing.assert_allclose(action[:, 3], 1.0)


def test_plan_state_is_the_double_integrator_at_any_time():
    from mpchgg_jax.mpc import model
    from mpchgg_jax.mpc.actor import plan_state

    rng = np.random.default_rng(0)
    a = jnp.asarray(rng.uniform(-30, 30, (8, 3)), jnp.float32)
    p0, v0 = jnp.array([1.3, 0.9, 0.43]), jnp.array([0.2, -0.5, 0.0])
    pos, vel = model.rollout(p0, v0, a, 0.01)
    start = jnp.concatenate([p0, v0])
    at_stages = plan_state(start, a, pos, vel, 0.01 * jnp.arange(0, 9, dtype=jnp.float32), 0.01)
    np.testing.assert_allclose(at_stages[0], np.concatenate([p0[None], pos]), atol=1e-6)
    np.testing.assert_allclose(at_stages[1], np.concatenate([v0[None], vel]), atol=1e-5)
    # Half-way through stage 3: one exact step of half a stage from p_3, v_3.
    p, v, acc = plan_state(start, a, pos, vel, jnp.float32(0.035), 0.01)
    want_p, want_v = model.step(pos[2], vel[2], a[3], 0.005)
    np.testing.assert_allclose(p, want_p, atol=1e-6)
    np.testing.assert_allclose(v, want_v, atol=1e-5)
    np.testing.assert_allclose(acc, a[3])


@pytest.mark.heavy
def test_servo_command_is_the_servo_inverse():
    """'servo': target = p(Δt/2) + (kv/kp)·v(Δt/2) + (m/kp)·a_0, so kp(target − p) − kv·v = m·a."""
    from mpchgg_jax.envs import scene
    from mpchgg_jax.mpc.actor import plan_state, servo_inertia

    cfg = ActorConfig(mpc=MPC, command="servo")
    assert cfg.servo_lead == pytest.approx(scene.HAND_KV / scene.HAND_KP)
    assert cfg.servo_inertia == pytest.approx(servo_inertia(True)) and servo_inertia(False) < servo_inertia(True)
    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    obs = _obs([1.3, 0.9, 0.427], [0.0, -0.3, 0.0], far[0], half, np.zeros((2, 3)))
    action, state, info = step_to_subgoal(init_state(cfg), obs, jnp.array([1.35, 0.85, 0.427]), jnp.float32(0),
                                          far, half, cfg)
    assert bool(info.feasible)
    p, v, a = plan_state(state.start, state.plan_inputs, state.positions, state.velocities, jnp.float32(0.005), MPC.dt)
    m = cfg.servo_inertia * scene.HAND_KP
    force = scene.HAND_KP * (action[:2] - p[:2]) - scene.HAND_KV * v[:2]
    np.testing.assert_allclose(force, m * a[:2], rtol=1e-4, atol=1e-3)
    np.testing.assert_allclose(state.start[:3], obs[0:3])
    with pytest.raises(ValueError, match="command"):
        ActorConfig(mpc=MPC, command="mocap")


@pytest.mark.heavy
def test_closed_finger_rule_holds_the_grasp_whatever_the_planner_commands():
    """finger='closed': the env action's finger command is the closed one for any a_RL[3], the
    position target is the planner rule's; 'planner' passes a_RL[3] through; bad values are refused."""
    from mpchgg_jax.envs import scene
    from mpchgg_jax.mpc.actor import FINGER_CLOSED_COMMAND

    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    obs = _obs([1.3, 0.9, 0.427], [0.0, -0.3, 0.0], far[0], half, np.zeros((2, 3)))
    goal = jnp.array([1.3, 0.5, 0.425])
    closed = ActorConfig(mpc=MPC, finger="closed")
    for opening in (1.0, 0.3, -0.7):
        rl = jnp.array([0.4, -1.0, 0.0, opening])
        a_planner, _, _ = step(init_state(ACTOR), obs, goal, rl, far, half, ACTOR)
        a_closed, _, _ = step(init_state(closed), obs, goal, rl, far, half, closed)
        assert float(a_planner[3]) == pytest.approx(opening)
        assert float(a_closed[3]) == FINGER_CLOSED_COMMAND
        np.testing.assert_array_equal(a_closed[:3], a_planner[:3])
    env = mpchgg_jax.make_env("DynamicLiftedObstacles", physics="native")
    np.testing.assert_allclose(env._finger_ctrl(jnp.float32(FINGER_CLOSED_COMMAND)), scene.closed_finger_target(env.spec))
    assert float(env._finger_ctrl(jnp.float32(0.3))[0]) > scene.OBJECT_HALF  # an opening past the cube's face
    with pytest.raises(ValueError, match="finger"):
        ActorConfig(mpc=MPC, finger="open")


def test_longer_stage_plan_is_played_by_time():
    """Ts = 2Δt: a stored plan lasts 2N − 1 control steps, played at its state Δt later each step."""
    from mpchgg_jax.mpc.actor import plan_state

    mpc2 = MPC.replace(dt=0.02)
    cfg = ActorConfig(mpc=mpc2, control_dt=0.01)
    assert cfg.plan_steps == 2 * mpc2.horizon - 1 and cfg.since_cap == cfg.plan_steps
    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    on_top = jnp.broadcast_to(jnp.array([[1.3, 0.9, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    obs = _obs([1.3, 0.9, 0.427], [0.0, -0.3, 0.0], far[0], half, np.zeros((2, 3)))
    goal = jnp.array([1.3, 0.8, 0.427])
    f = jax.jit(lambda s, c: step_to_subgoal(s, obs, goal, jnp.float32(0), c, half, cfg))
    state = init_state(cfg)
    _, state, info = f(state, far)
    assert bool(info.feasible)
    plan = state
    for k in range(1, cfg.plan_steps + 1):
        action, state, info = f(state, on_top)
        if k < cfg.plan_steps:
            assert bool(info.fallback)
            p, v, _ = plan_state(plan.start, plan.plan_inputs, plan.positions, plan.velocities,
                                 jnp.float32(0.01 * k + 0.02), 0.02)
            np.testing.assert_allclose(action[:2], (p + cfg.lead * v)[:2], atol=1e-6)
        else:
            assert bool(info.decelerate)


@pytest.mark.heavy
@pytest.mark.parametrize("no_plan, restarts", [("soft", ()), ("decelerate", ()), ("soft", ("zero", "escape", "brake"))])
def test_nonfinite_grip_plays_the_plan_then_holds_the_last_command(no_plan, restarts):
    """A NaN grip reading: never a jump (the soft rule once planned from the solver's stand-in
    origin and hit the workspace bound) and never a NaN once a command was given, restarts or not."""
    cfg = ActorConfig(mpc=MPC, no_plan=no_plan, restarts=restarts)
    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    goal = jnp.array([1.3, 0.85, 0.427])
    f = jax.jit(lambda s, o: step_to_subgoal(s, o, goal, jnp.float32(0), far, half, cfg))
    obs = _obs([1.3, 0.9, 0.427], [0.0, -0.3, 0.0], far[0], half, np.zeros((2, 3)))
    bad = obs.at[0].set(jnp.nan)
    # With no command yet the target is NaN, which the env's position mode holds.
    action, _, info = f(init_state(cfg), bad)
    assert not bool(info.feasible) and bool(jnp.all(jnp.isnan(action[:3])))
    # After a feasible solve: the stored plan, then (once it is used up) its last command, held.
    action, state, info = f(init_state(cfg), obs)
    assert bool(info.feasible)
    plan_p, plan_v = state.positions, state.velocities
    for k in range(1, MPC.horizon + 3):
        action, state, info = f(state, bad)
        assert not bool(info.feasible) and bool(jnp.all(jnp.isfinite(action)))
        if k < MPC.horizon:
            want = np.clip(plan_p[k] + cfg.lead * plan_v[k], MPC.workspace_low, MPC.workspace_high)
            np.testing.assert_allclose(action[:3], want, atol=1e-6)
            last = np.asarray(action[:3])
        else:
            assert bool(info.decelerate)
            np.testing.assert_allclose(action[:3], last, atol=1e-6)
    # A finite reading again: a fresh plan from there.
    action, state, info = f(state, obs)
    assert bool(info.feasible) and int(state.since_feasible) == 0


def test_no_fallback_goes_to_the_no_plan_rule_at_once():
    cfg = ActorConfig(mpc=MPC, fallback=False, no_plan="soft")
    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    on_top = jnp.broadcast_to(jnp.array([[1.3, 0.9, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    obs = _obs([1.3, 0.9, 0.427], [0.0, -0.3, 0.0], far[0], half, np.zeros((2, 3)))
    goal = jnp.array([1.3, 0.85, 0.427])
    _, state, info = step_to_subgoal(init_state(cfg), obs, goal, jnp.float32(0), far, half, cfg)
    assert bool(info.feasible)
    action, _, info = step_to_subgoal(state, obs, goal, jnp.float32(0), on_top, half, cfg)
    assert not bool(info.feasible) and bool(info.decelerate) and not bool(info.fallback)
    sol = info.solution
    np.testing.assert_allclose(action[:2], (sol.positions[0] + cfg.lead * sol.velocities[0])[:2], atol=1e-6)


def test_warm_start_shifts_by_one_control_step():
    from mpchgg_jax.mpc.actor import _warm_start
    from mpchgg_jax.mpc.solver import shift_inputs

    u = jnp.arange(24, dtype=jnp.float32).reshape(8, 3)
    np.testing.assert_array_equal(_warm_start(u, ACTOR), shift_inputs(u))
    np.testing.assert_array_equal(_warm_start(u, ActorConfig(mpc=MPC.replace(dt=0.02))), u)
    np.testing.assert_array_equal(_warm_start(u, ActorConfig(mpc=MPC, control_dt=0.02)),
                                  jnp.concatenate([u[2:], u[-1:], u[-1:]]))


# Closed loop in the env (MPC-only controller, sub-goal = final goal) -----------------------
def _closed_loop(batch: int, steps: int, seed: int, predictor: str = "true", physics: str = "mjx"):
    env = mpchgg_jax.make_env("DynamicSquareObstacles", substeps=5, episode_steps=240, action_mode="position",
                              physics=physics)
    mpc = MPCConfig.from_task(env.spec)
    cfg = ActorConfig(mpc=mpc, control_dt=env.spec.control_dt)

    def policy(ast, st):
        if predictor == "true":
            centers, half = prediction.true_motion(st.obstacles, st.time, mpc), st.obstacles.half_size
        else:
            centers, half = prediction.constant_velocity(st.obs.observation, mpc)
        return mpc_only_step(ast, st.obs.observation, st.obs.desired_goal, centers, half, cfg)

    @jax.jit
    def rollout(keys):
        st = jax.vmap(env.reset)(keys)
        ast = jax.vmap(lambda _: init_state(cfg))(keys)

        def body(carry, _):
            st, ast, hit, won = carry
            action, ast, info = jax.vmap(policy)(ast, st)
            st = jax.vmap(env.step)(st, action)
            return (st, ast, hit | st.info.collision, won | st.info.is_success), (action, info.feasible)

        init = (st, ast, jnp.zeros(batch, bool), jnp.zeros(batch, bool))
        (st, ast, hit, won), (actions, feas) = jax.lax.scan(body, init, None, length=steps)
        return hit, won, st.info.is_success, actions, feas

    return rollout(jax.random.split(jax.random.key(seed), batch))


@pytest.mark.heavy
def test_mpc_only_closed_loop_short():
    """MPC alone, 1.2 s of 8 Square episodes at 100 Hz (native physics): every episode reaches and
    holds its goal, at most half collide (measured: all 8 at the goal within 0.3 cm, 3 collided,
    73 % of the solves feasible)."""
    hit, won, final, actions, feas = _closed_loop(batch=8, steps=120, seed=0, physics="native")
    assert actions.shape == (120, 8, 4)
    assert bool(jnp.all(jnp.isfinite(actions)))
    assert float(jnp.mean(feas)) > 0.5
    assert bool(jnp.all(won)) and bool(jnp.all(final))
    assert float(jnp.mean(hit)) <= 0.5


@pytest.mark.slow
@pytest.mark.parametrize("predictor", ["true", "constant_velocity"])
def test_mpc_only_closed_loop_square(predictor):
    hit, won, final, actions, feas = _closed_loop(batch=16, steps=240, seed=1, predictor=predictor)
    free = 1.0 - float(jnp.mean(hit))
    print(f"MPC-only DynamicSquareObstacles ({predictor}): collision-free {free:.3f}, "
          f"success at end {float(jnp.mean(final)):.3f}, ever {float(jnp.mean(won)):.3f}, "
          f"feasible solves {float(jnp.mean(feas)):.3f}")
    assert free >= 0.5


@pytest.mark.heavy
def test_checked_fallback_replays_only_a_stored_plan_that_is_still_clear():
    """fallback_check: an infeasible solve replays the stored plan while this step's prediction
    leaves it clear, and goes to the no-plan rule once the prediction puts an obstacle on it."""
    cfg = ActorConfig(mpc=MPC, fallback_check=True)
    f = jax.jit(lambda s, o, g, c, h: step_to_subgoal(s, o, g, jnp.float32(0.0), c, h, cfg))
    plain = jax.jit(lambda s, o, g, c, h: step_to_subgoal(s, o, g, jnp.float32(0.0), c, h, ACTOR))
    half = jnp.full((2, 3), 0.03)
    far = jnp.broadcast_to(jnp.array([[1.1, 0.6, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    on_top = jnp.broadcast_to(jnp.array([[1.3, 0.9, 0.435], [1.5, 0.6, 0.435]]), (8, 2, 3))
    grip, goal = np.array([1.3, 0.9, 0.427]), jnp.array([1.3, 0.85, 0.427])
    obs = _obs(grip, [0.0, -0.3, 0.0], far[0], half, np.zeros((2, 3)))
    _, state, info = f(init_state(cfg), obs, goal, far, half)
    assert bool(info.feasible)
    # Infeasible for another reason (a start far above the speed limit), obstacles still far: the
    # stored plan is clear, so it is replayed exactly as by the unchecked actor.
    fast = _obs(grip, [0.0, -5.0 * MPC.v_max, 0.0], far[0], half, np.zeros((2, 3)))
    a_chk, _, i_chk = f(state, fast, goal, far, half)
    a_pln, _, i_pln = plain(state, fast, goal, far, half)
    assert not bool(i_chk.feasible) and bool(i_chk.fallback) and bool(i_pln.fallback)
    np.testing.assert_allclose(a_chk, a_pln, atol=1e-6)
    # The prediction now has an obstacle on the stored plan: the unchecked actor replays it anyway,
    # the checked one uses the no-plan rule.
    _, _, i_pln = plain(state, obs, goal, on_top, half)
    a_chk, _, i_chk = f(state, obs, goal, on_top, half)
    assert bool(i_pln.fallback) and not bool(i_chk.feasible)
    assert bool(i_chk.decelerate) and not bool(i_chk.fallback)
    np.testing.assert_allclose(a_chk[:2], grip[:2], atol=1e-6)  # 'decelerate': hold the grip


def test_restart_settings_are_checked():
    assert ActorConfig(mpc=MPC, restarts=["zero", "brake"]).restarts == ("zero", "brake")
    assert ActorConfig(mpc=MPC, restart_lanes=np.int64(3)).restart_lanes == 3
    for bad in (0, -2, 2.5, True):
        with pytest.raises(ValueError, match="restart_lanes"):
            ActorConfig(mpc=MPC, restart_lanes=bad)
    with pytest.raises(ValueError, match="restarts"):
        ActorConfig(mpc=MPC, restarts=("zero", "sideways"))
    with pytest.raises(ValueError, match="restarts"):
        ActorConfig(mpc=MPC, restarts=("zero", "zero"))


def test_restart_guesses_escape_the_obstacle_ahead_and_brake():
    from mpchgg_jax.mpc.actor import restart_guesses

    cfg = ActorConfig(mpc=MPC, restarts=("zero", "escape", "brake"))
    x0 = jnp.array([1.3, 0.9, 0.427, 0.0, -0.6, 0.0])  # heading at a cube 0.1 m ahead (-y)
    centers = jnp.broadcast_to(jnp.array([[1.31, 0.8, 0.435], [1.6, 0.6, 0.435]]), (MPC.horizon, 2, 3))
    g = np.asarray(restart_guesses(x0, centers, jnp.full((2, 3), 0.03), cfg))
    assert g.shape == (3, MPC.horizon, 3)
    np.testing.assert_array_equal(g[0], 0.0)
    escape, brake = g[1, 0], g[2, 0]
    assert np.all(g[1] == escape) and np.all(g[2] == brake)  # held over the horizon
    np.testing.assert_allclose(np.linalg.norm(escape), MPC.a_max, rtol=1e-5)
    assert escape[1] > 0.9 * MPC.a_max and escape[0] < 0 and escape[2] == 0  # away from the cube (+y, -x)
    np.testing.assert_allclose(brake, [0.0, MPC.a_max, 0.0], atol=1e-4)
    # Nothing ahead and at rest: no direction, so both fall back to zero input.
    still = restart_guesses(x0.at[3:].set(0.0), centers + 1.0, jnp.full((2, 3), 0.03), cfg)
    np.testing.assert_array_equal(np.asarray(still), 0.0)


@pytest.mark.slow  # the batched-restarts test covers the restarts in the heavy tier
def test_restarts_keep_the_best_of_the_solves():
    """With restarts an infeasible warm-started step plays the best of the warm solve and the
    restart solves: a feasible one if any (the cheapest), else the cheapest; feasible steps are
    unchanged. On random Rect problems with a random warm start some steps are rescued."""
    from mpchgg_jax.mpc import solve
    from mpchgg_jax.mpc.actor import _warm_start, restart_guesses
    from mpchgg_jax.mpc.scenarios import random_scenarios

    spec = get_task("DynamicRectObstacles")
    mpc = MPCConfig.from_task(spec, dt=0.02)
    plain = ActorConfig(mpc=mpc)
    cfg = plain.replace(restarts=("zero", "escape", "brake"))
    n = 96
    sc = random_scenarios(jax.random.key(3), spec, mpc, n)
    warm = jax.random.uniform(jax.random.key(4), (n, mpc.horizon, 3), minval=-mpc.a_max, maxval=mpc.a_max)
    obs = jnp.zeros((n, spec.observation_size)).at[:, 0:3].set(sc.x0[:, :3]).at[:, 20:23].set(sc.x0[:, 3:])

    def run(config):
        def one(o, g, c, h, w):
            state = init_state(config).replace(inputs=w)
            return step_to_subgoal(state, o, g, jnp.float32(0.0), c, h, config)[2].solution
        return jax.jit(jax.vmap(one))(obs, sc.subgoal, sc.centers, sc.half_sizes, warm)

    base, best = run(plain), run(cfg)

    def candidates(x0, g, c, h, w):  # solved as the actor does (the line search is rounding-sensitive)
        first = solve(x0, g, c, h, mpc, warm_start=_warm_start(w, cfg))
        more = jax.vmap(lambda s: solve(x0, g, c, h, mpc, warm_start=s))(restart_guesses(x0, c, h, cfg))
        return jax.tree.map(lambda a, b: jnp.concatenate([a[None], b]), first, more)

    cand = jax.jit(jax.vmap(candidates))(sc.x0, sc.subgoal, sc.centers, sc.half_sizes, warm)
    feas, cost = np.asarray(cand.feasible), np.asarray(cand.cost)
    b_feas, b_cost = np.asarray(base.feasible), np.asarray(base.cost)
    kept = b_feas
    np.testing.assert_array_equal(np.asarray(best.feasible)[kept], True)  # a feasible warm solve is kept
    np.testing.assert_allclose(np.asarray(best.inputs)[kept], np.asarray(base.inputs)[kept])
    # Otherwise the pick is never worse than the warm solve: feasible if it was not, or cheaper.
    got_feas, got_cost = np.asarray(best.feasible)[~kept], np.asarray(best.cost)[~kept]
    assert np.all(got_feas | (got_cost <= b_cost[~kept] * (1 + 1e-5)))
    # And it is the rule's pick among the candidates solved apart. The line search is
    # rounding-sensitive (another batch shape can tip it to another step), so allow a few misses.
    want = np.where(feas.any(1, keepdims=True), np.where(feas, cost, np.inf), cost).min(1)
    want = np.where(feas[:, 0], cost[:, 0], want)
    agree = np.isclose(np.asarray(best.cost), want, rtol=1e-4) & (np.asarray(best.feasible) == feas.any(1))
    rescued = int((~b_feas & np.asarray(best.feasible)).sum())
    print(f"{int((~b_feas).sum())} of {n} warm solves infeasible, {rescued} rescued by a restart; "
          f"pick agrees with the candidates solved apart in {int(agree.sum())}")
    assert agree.mean() >= 0.95
    assert rescued >= max(1, 0.15 * (~b_feas).sum())


@pytest.mark.heavy
def test_batched_restarts_solve_the_infeasible_lanes_apart():
    """Under vmap the restarts run on the infeasible lanes only, a chunk at a time: the plans are
    those of restarting every lane and keeping the warm solve where it was feasible (the select a
    cond becomes under vmap), whatever the chunk width and under nested vmap; the chunk width
    defaults to the batch on an accelerator and to an eighth of it on the CPU."""
    from mpchgg_jax.mpc import solve
    from mpchgg_jax.mpc.actor import _restarted, _warm_start, restart_chunk
    from mpchgg_jax.mpc.scenarios import random_scenarios

    spec = get_task("DynamicRectObstacles")
    mpc = MPCConfig.from_task(spec, dt=0.02, outer_iterations=2, inner_iterations=3)
    cfg = ActorConfig(mpc=mpc, restarts=("escape", "brake"))
    n = 48
    sc = random_scenarios(jax.random.key(3), spec, mpc, n)
    warm = jax.random.uniform(jax.random.key(4), (n, mpc.horizon, 3), minval=-mpc.a_max, maxval=mpc.a_max)
    obs = jnp.zeros((n, spec.observation_size)).at[:, 0:3].set(sc.x0[:, :3]).at[:, 20:23].set(sc.x0[:, 3:])
    args = (obs, sc.subgoal, sc.centers, sc.half_sizes, warm)

    def one(config):
        def f(o, g, c, h, w):
            return step_to_subgoal(init_state(config).replace(inputs=w), o, g, jnp.float32(0.0), c, h,
                                   config)[2].solution
        return f

    def every_lane(o, g, c, h, w):  # restarts solved on every lane, the warm solve kept where feasible
        x0 = jnp.concatenate([o[0:3], o[20:23]])
        sol = solve(x0, g, c, h, mpc, warm_start=_warm_start(w, cfg))
        again = _restarted(sol, x0, g, c, h, cfg)
        return jax.tree.map(lambda a, b: jnp.where(sol.feasible, a, b), sol, again), sol.feasible

    want, warm_feasible = jax.jit(jax.vmap(every_lane))(*args)
    assert 3 <= (~np.asarray(warm_feasible)).sum() < n  # some lanes restart, not all
    nested = jax.jit(lambda *a: jax.vmap(jax.vmap(one(cfg.replace(restart_lanes=5))))(
        *[x.reshape(4, n // 4, *x.shape[1:]) for x in a]))
    for name, got in [("default", jax.jit(jax.vmap(one(cfg)))(*args)),
                      ("one lane a pass", jax.jit(jax.vmap(one(cfg.replace(restart_lanes=1))))(*args)),
                      ("nested", jax.tree.map(lambda x: x.reshape(n, *x.shape[2:]), nested(*args)))]:
        np.testing.assert_array_equal(np.asarray(got.feasible), np.asarray(want.feasible), err_msg=name)
        np.testing.assert_allclose(np.asarray(got.cost), np.asarray(want.cost), rtol=1e-2, err_msg=name)
        # Another program's rounding (fusion; a one-lane pass compiles like unbatched code) moves the
        # inputs by ~2e-3 m/s² of a_max = 30, and can tip a rounding-sensitive line search on a lane.
        off = np.abs(np.asarray(got.inputs) - np.asarray(want.inputs)).max(axis=(1, 2)) > 0.05
        assert off.sum() <= 2, (name, np.flatnonzero(off))
    assert restart_chunk(4096, cfg, "gpu") == 4096 and restart_chunk(4096, cfg, "cpu") == 512
    assert restart_chunk(5, cfg, "cpu") == 1 and restart_chunk(9, cfg.replace(restart_lanes=50), "cpu") == 9
