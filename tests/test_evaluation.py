"""Evaluation protocol on constructed episodes (SPEC §7)."""

import numpy as np
import pytest

from mpchgg_jax import evaluation as E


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
