"""The actor's stall escape (mpchgg_jax.mpc.stall): the detector's timing, the detour's geometry
written out by hand, the hand-over back to the planner, and the closed loop on the point env."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mpchgg_jax import get_task
from mpchgg_jax.mpc import ActorConfig, MPCConfig, escape_subgoal, init_state
from mpchgg_jax.mpc.stall import escape, init_stall, keepout_extent, plan_detour

MIXED = get_task("DynamicMixedObstacles")
MPC = MPCConfig.from_task(MIXED)
DETOUR = ActorConfig(mpc=MPC, stall_escape="detour")
HALF = jnp.asarray([o.half_size for o in MIXED.obstacles], jnp.float32)  # cube (0.03,)*3, rect (0.12, 0.03, 0.03)
Z = 0.427


def _centers(rect_x, cube=(1.3, 0.55)):
    return jnp.asarray([[cube[0], cube[1], 0.435], [rect_x, 0.80, 0.435]], jnp.float32)


def test_keepout_extent_is_half_size_plus_margin_or_the_radius():
    ext = np.asarray(keepout_extent(HALF, MPC))
    # cube: the keep-out radius; rect: (0.12, 0.03, 0.03) + PLANAR_RECT_MARGIN (0.03, 0.048, 0)
    np.testing.assert_allclose(ext[0], [MPC.cube_radius] * 3)
    np.testing.assert_allclose(ext[1], [0.15, 0.078, 0.03], atol=1e-7)


@pytest.mark.parametrize("rect_x, grip_x, want_end", [(1.20, 1.06, 1.0), (1.40, 1.54, -1.0)])
def test_detour_takes_the_end_with_room(rect_x, grip_x, want_end):
    """The rectangle pushed to one side leaves no room between its keep-out and the workspace edge
    (1.05 / 1.55 m); the detour goes round the other end, on the grip's side first, then across."""
    grip = jnp.asarray([grip_x, 0.88, Z])
    goal = jnp.asarray([1.15 if want_end > 0 else 1.45, 0.47, 0.425])
    ok, j, along, end, side, cross = plan_detour(grip, goal, _centers(rect_x), HALF, DETOUR)
    assert bool(ok) and int(j) == 1 and int(along) == 0
    assert float(end) == want_end and float(side) == 1.0 and bool(cross)


@pytest.mark.parametrize("rect_x, grip_x, goal_x, want_end", [(1.397, 1.550, 1.446, -1.0), (1.204, 1.050, 1.126, 1.0)])
def test_detour_from_the_corner_at_the_blocked_end(rect_x, grip_x, goal_x, want_end):
    """The grip stopped in the corner between the blocked end and the workspace edge sits 3 mm past
    the keep-out's end (1.397 + 0.15 = 1.547 < 1.55) but inside its y band (0.876 < 0.878): the
    nearest face is the end face, whose passes along y both lie outside the workspace. The way
    out is still along x round the other end (1.397 - 0.17 = 1.227 m), then across to the goal."""
    grip = jnp.asarray([grip_x, 0.876, Z])
    goal = jnp.asarray([goal_x, 0.46, 0.425])
    ok, j, along, end, side, cross = plan_detour(grip, goal, _centers(rect_x), HALF, DETOUR)
    assert bool(ok) and int(j) == 1 and int(along) == 0
    assert float(end) == want_end and float(side) == 1.0 and bool(cross)


def test_no_detour_when_neither_end_has_room():
    wide = HALF.at[1, 0].set(0.30)  # keep-out from 0.97 to 1.63 m: beyond both workspace edges
    ok, *_ = plan_detour(jnp.asarray([1.2, 0.9, Z]), jnp.asarray([1.2, 0.47, 0.425]), _centers(1.3), wide, DETOUR)
    assert not bool(ok)


def _run_prediction(grips, goal, prediction, config=DETOUR, sub=None):
    state = init_stall()
    out = []
    for g in grips:
        g = jnp.asarray(g, jnp.float32)
        s, state, esc = escape(state, g, goal, g if sub is None else sub, prediction, HALF, config)
        out.append((np.asarray(s), bool(esc), int(state.phase)))
    return out, state


def _run(grips, goal, centers, config=DETOUR, sub=None):
    """The escape over a path of grips, the obstacles standing at ``centers`` (O, 3)."""
    return _run_prediction(grips, goal, jnp.broadcast_to(centers, (8, *centers.shape)), config, sub)


def test_a_stalled_grip_escapes_after_the_window_and_not_before():
    """50 control steps (0.5 s at 0.01 s) without 1 cm of progress: the escape starts at the step
    that completes the window (the first step only sets the reference distance)."""
    grip = [1.06, 0.88, Z]
    goal = jnp.asarray([1.15, 0.47, 0.425])
    out, _ = _run([grip] * 60, goal, _centers(1.20))
    flags = [e for _, e, _ in out]
    assert flags.index(True) == 50 and not any(flags[:50]) and all(flags[50:])
    # toward the near corner of the free end: (1.20 + 0.15 + 0.02, 0.80 + 0.078 + 0.02), at most 5 cm a step
    sub = out[50][0]
    corner = np.array([1.37, 0.898])
    d = corner - np.array(grip[:2])
    np.testing.assert_allclose(sub[:2], np.array(grip[:2]) + 0.05 * d / np.linalg.norm(d), atol=1e-6)
    assert sub[2] == pytest.approx(Z)


def test_progress_or_the_goal_in_reach_is_no_stall():
    goal = jnp.asarray([1.15, 0.47, 0.425])
    closing = [[1.3, 1.0 - 0.012 * k, Z] for k in range(45)]  # 1.2 cm closer every step
    slow = [[1.3, 1.0 - 0.0004 * k, Z] for k in range(80)]  # 1 cm per 25 steps: resets within the window
    near = [[1.2, 0.5, Z]] * 80  # within goal_reach (0.16 m) of the goal, standing still
    for path in (closing, slow, near):
        out, _ = _run(path, goal, _centers(1.20))
        assert not any(e for _, e, _ in out)


def test_detour_hands_back_to_the_planner_past_the_far_corner():
    goal = jnp.asarray([1.15, 0.47, 0.425])
    stuck = [[1.06, 0.88, Z]] * 51
    corner_side = [[1.38, 0.89, Z]]  # past the free end (x >= 1.35): on to the far corner
    below = [[1.38, 0.70, Z]]  # across the rectangle (y <= 0.722): the planner leads again
    out, state = _run(stuck + corner_side + below, goal, _centers(1.20), sub=jnp.asarray([9.0, 9.0, 9.0]))
    phases = [p for _, _, p in out]
    assert phases[50] == 1 and phases[51] == 2 and phases[52] == 0
    far = np.array([1.37, 0.80 - 0.078 - 0.02])
    sub = out[51][0]
    np.testing.assert_allclose(np.linalg.norm(sub[:2] - np.array([1.38, 0.89])), 0.05, atol=1e-6)
    assert np.dot(sub[:2] - np.array([1.38, 0.89]), far - np.array([1.38, 0.89])) > 0
    np.testing.assert_allclose(out[52][0], 9.0)  # the planner's sub-goal again
    assert int(state.count) == 0


def test_goal_rule_tracks_the_goal_until_the_timeout():
    cfg = DETOUR.replace(stall_escape="goal", detour_timeout_s=0.2)
    goal = jnp.asarray([1.15, 0.47, 0.425])
    out, _ = _run([[1.06, 0.88, Z]] * 75, goal, _centers(1.20), config=cfg, sub=jnp.zeros(3))
    flags = [e for _, e, _ in out]
    assert flags[50:70] == [True] * 20 and not flags[70]
    np.testing.assert_allclose(out[55][0], goal)


def test_off_passes_the_subgoal_through_and_keeps_the_state():
    cfg = ActorConfig(mpc=MPC)
    state = init_state(cfg)
    sub = jnp.asarray([1.1, 0.9, Z])
    got, new, esc = escape_subgoal(state, jnp.asarray([1.06, 0.88, Z]), jnp.asarray([1.15, 0.47, 0.425]), sub,
                                   jnp.zeros((8, 2, 3)), HALF, cfg)
    assert got is sub and new is state and not bool(esc)


def test_stall_settings_are_checked():
    with pytest.raises(ValueError, match="stall_escape"):
        ActorConfig(mpc=MPC, stall_escape="maybe")
    for field in ("stall_window_s", "stall_progress", "detour_clearance", "detour_step", "detour_timeout_s"):
        with pytest.raises(ValueError, match=field):
            ActorConfig(mpc=MPC, **{field: 0.0})


@pytest.mark.heavy
def test_detour_removes_the_stalls_of_a_greedy_planner_on_the_point_env():
    """A planner that heads straight for the goal stalls behind Mixed's shifted rectangle; with the
    detour every such episode still reaches the goal (64 episodes, the point env)."""
    from mpchgg_jax.eval import policies as P
    from mpchgg_jax.eval.scoring import summarise_record

    env = P.make_eval_env("Point:DynamicMixedObstacles", "mpc_hgg")

    def greedy(obs, goal):
        return jnp.concatenate([jnp.clip((goal - obs[0:3]) / 0.05, -1.0, 1.0), jnp.zeros(1)])

    res = {}
    for rule in ("off", "detour"):
        actor = P.default_actor_config(env.spec, env.spec.control_dt, actor_overrides={"stall_escape": rule})
        policy = P.make_policy("mpc_hgg", env.spec, planner=greedy, actor_config=actor)
        rec = jax.jit(P.make_episode_runner(env, policy, 64))(jax.random.key(0))
        res[rule] = summarise_record(rec, control_dt=env.spec.control_dt)
    assert res["off"]["stalled_failures"] >= 0.05 and res["off"]["escaped"] == 0.0
    assert res["detour"]["stalled_failures"] == 0.0 and res["detour"]["escaped"] > 0.0
    assert res["detour"]["success@0"] > res["off"]["success@0"]


def test_no_detour_round_a_bar_the_grip_is_above():
    """On a 3-D task a grip stalled above a static bar goes over it, not round its end (a bar
    shortened here so that both ends would have room)."""
    lifted = get_task("DynamicLiftedObstacles")
    cfg = ActorConfig(mpc=MPCConfig.from_task(lifted), stall_escape="detour")
    half = jnp.asarray([o.half_size for o in lifted.obstacles], jnp.float32).at[2, 0].set(0.1)
    centers = jnp.asarray([[1.1, 0.9, 0.5], [1.45, 0.9, 0.465], [1.3, 0.6, 0.435]], jnp.float32)
    static = jnp.asarray([False, False, True])
    goal = jnp.asarray([1.3, 0.45, 0.45])
    above = jnp.asarray([1.3, 0.6, 0.435 + 0.07 + 0.01])  # over the bar's middle, 1 cm above its keep-out
    ok, j, *_ = plan_detour(above, goal, centers, half, cfg, static)
    assert int(j) == 2 and not bool(ok)
    beside = jnp.asarray([1.3, 0.6 + 0.08 + 0.01, 0.435])  # against its side at the same height
    ok, j, *_ = plan_detour(beside, goal, centers, half, cfg, static)
    assert int(j) == 2 and bool(ok)


def test_only_a_static_obstacle_the_grip_is_against_is_passed():
    grip = jnp.asarray([1.06, 0.88, Z])
    goal = jnp.asarray([1.15, 0.47, 0.425])
    moving = jnp.asarray([True, True])  # both predicted to move: waiting for them is the MPC's business
    ok, *_ = plan_detour(grip, goal, _centers(1.20), HALF, DETOUR, ~moving)
    assert not bool(ok)
    far = jnp.asarray([1.06, 0.98, Z])  # 10 cm from the rectangle's keep-out (0.878): not against it
    ok, *_ = plan_detour(far, goal, _centers(1.20), HALF, DETOUR, jnp.asarray([False, True]))
    assert not bool(ok)
    ok, *_ = plan_detour(grip, goal, _centers(1.20), HALF, DETOUR, jnp.asarray([False, True]))
    assert bool(ok)
    # in the closed loop the prediction tells static from moving: a rectangle sliding at 0.3 m/s
    sliding = jnp.stack([_centers(1.20) + jnp.asarray([[0.0, 0, 0], [0.3 * 0.02 * k, 0, 0]]) for k in range(8)])
    out, _ = _run_prediction([[1.06, 0.88, Z]] * 60, goal, sliding)
    assert not any(e for _, e, _ in out)
