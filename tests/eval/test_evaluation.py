"""Evaluation protocol on constructed episodes (docs/design.md §7)."""

import numpy as np
import pytest

from mpchgg_jax.eval import scoring as E


def _ep(T, collide=(), succeed_from=None):
    c = np.zeros(T, bool)
    c[list(collide)] = True
    s = np.zeros(T, bool)
    if succeed_from is not None:
        s[succeed_from:] = True
    return c, s


def _score(*eps, tol=(0, 1, 2)):
    c = np.stack([e[0] for e in eps])
    s = np.stack([e[1] for e in eps])
    return E.score(c, s, tol, control_dt=0.01)


def test_events_are_onsets_of_colliding_runs():
    sc = _score(_ep(10, collide=(1, 2, 3, 6, 8, 9)))
    assert int(sc["events"][0]) == 3 and int(sc["collision_steps"][0]) == 6


def test_tolerance_on_events_and_first_success_stopping():
    eps = [
        _ep(10, succeed_from=4),                       # clean success
        _ep(10, collide=(1, 2), succeed_from=5),        # one event (two steps) before success
        _ep(10, collide=(1, 3, 5), succeed_from=7),     # three events before success
        _ep(10, collide=(8,), succeed_from=4),          # collision after first success: still a success
        _ep(10, collide=(4,), succeed_from=4),          # collision at the success step counts
        _ep(10, collide=(1,)),                          # never succeeds
    ]
    sc = _score(*eps)
    np.testing.assert_array_equal(sc["success@0"], [1, 0, 0, 1, 0, 0])
    np.testing.assert_array_equal(sc["success@1"], [1, 1, 0, 1, 1, 0])
    np.testing.assert_array_equal(sc["success@2"], [1, 1, 0, 1, 1, 0])
    np.testing.assert_array_equal(sc["first_success"], [4, 5, 7, 4, 4, 10])
    np.testing.assert_allclose(sc["time_to_goal"][:5], [0.05, 0.06, 0.08, 0.05, 0.05])
    assert np.isnan(sc["time_to_goal"][5])
    summary = E.summarise(sc)
    assert summary["success@0"] == pytest.approx(2 / 6)
    assert summary["collision_free"] == pytest.approx(1 / 6)


def test_same_clock_episode_lengths():
    assert E.steps_for_clock(0.04) == 60
    assert E.steps_for_clock(0.01) == 240
    assert E.steps_for_clock(0.002 * 20) == 60 and E.steps_for_clock(0.002 * 5) == 240
    with pytest.raises(ValueError):
        E.steps_for_clock(0.0)


def test_bad_inputs():
    with pytest.raises(ValueError, match="tolerances"):
        _score(_ep(5), tol=(-1,))
    with pytest.raises(ValueError, match="shape|\\(E, T\\)"):
        E.score(np.zeros((2, 5), bool), np.zeros((2, 4), bool))


def test_collision_events_by_branch_and_report():
    """Events counted by the Algorithm-2 branch of their onset step; one diagnosis row per event."""
    from types import SimpleNamespace

    T = 8
    col = np.zeros((2, T), bool)
    col[0, [2, 3]] = True   # one event, onset in a fallback step
    col[1, [1, 6]] = True   # two events: a feasible step, then a no-plan step
    feasible = np.ones((2, T), bool)
    feasible[0, 1:4] = False
    feasible[1, 4:7] = False
    fallback = np.zeros((2, T), bool)
    fallback[0, 1:4] = True
    fallback[1, 4:6] = True
    decel = ~feasible & ~fallback
    grip = np.zeros((2, T + 1, 3))
    grip[:, :, 1] = 0.01 * np.arange(T + 1)  # 1 m/s in y at 100 Hz
    obst = np.zeros((2, T + 1, 1, 3))
    obst[:, :, 0, 0] = 0.05 + 0.008 * np.arange(T + 1)  # 0.8 m/s in x
    rec = SimpleNamespace(collision=col, success=np.zeros((2, T), bool), feasible=feasible, fallback=fallback,
                          decelerate=decel, nonfinite=np.zeros((2, T), bool), max_slack=np.full((2, T), 0.5),
                          grip=grip, obstacle_pos=obst)
    out = E.summarise_record(rec, (0,), 0.01)
    assert out["events_fallback"] == pytest.approx(0.5) and out["events_feasible"] == pytest.approx(0.5)
    assert out["events_no_plan"] == pytest.approx(0.5) and out["collision_events"] == pytest.approx(1.5)
    rows = E.collision_report(rec, 0.01)
    assert [(r["episode"], r["step"], r["branch"], r["steps"]) for r in rows] == [
        (0, 2, "fallback", 2), (1, 1, "feasible", 1), (1, 6, "no_plan", 1)]
    assert rows[0]["infeasible_for"] == 2 and rows[2]["infeasible_for"] == 3
    assert rows[0]["obstacle_speed"] == pytest.approx(0.8) and rows[0]["grip_speed"] == pytest.approx(1.0)
    assert E.collision_report(rec, 0.01, limit=1) == rows[:1]


def _stalled_reference(achieved, goal, success, dt, window_s=0.5, eps=0.01):
    """The stall rule written out step by step: step t stalls when the object came less than eps
    closer to the goal over the window that ends after it, and the goal was not reached by then."""
    e_n, t_n = success.shape
    w = int(np.ceil(window_s / dt - 1e-9))
    out = np.zeros((e_n, t_n), bool)
    for e in range(e_n):
        d = [float(np.linalg.norm(achieved[e, i] - goal[e])) for i in range(t_n + 1)]
        for t in range(t_n):
            if t + 1 - w < 0 or success[e, : t + 1].any():
                continue
            out[e, t] = d[t + 1 - w] - d[t + 1] < eps
    return out


def test_stalls_are_windows_without_progress_before_the_goal():
    dt, t_n = 0.1, 20  # a window of 5 steps
    goal = np.array([[1.0, 0.0, 0.0]] * 3)
    x = np.zeros((3, t_n + 1))
    x[0] = np.linspace(0.0, 0.9, t_n + 1)  # steady progress, never at the goal: no stall
    x[1, :9] = np.linspace(0.0, 0.4, 9)  # progress, then 12 steps held in place far from the goal
    x[1, 9:] = 0.4
    x[2, :6] = np.linspace(0.0, 1.0, 6)  # at the goal after step 4, then held there: not a stall
    x[2, 6:] = 1.0
    achieved = np.stack([x, np.zeros_like(x), np.zeros_like(x)], axis=-1)
    success = np.abs(achieved[:, 1:, 0] - 1.0) < 0.05
    got = np.asarray(E.stalled_steps(achieved, goal, success, dt))
    want = _stalled_reference(achieved, goal, success, dt)
    np.testing.assert_array_equal(got, want)
    assert not got[0].any() and not got[2].any()
    assert got[1].sum() == 8  # steps 12..19: the windows that lie wholly in the hold (from step 8)
    summary = E.stall_summary(achieved, goal, success, dt)
    assert summary["stalled"] == pytest.approx(1 / 3)
    assert summary["stalled_failures"] == pytest.approx(1 / 3)  # episode 1 never reached the goal
    assert summary["stall_s"] == pytest.approx(8 * dt / 3)
