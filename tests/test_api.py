"""The public API: every name in ``mpchgg_jax.__all__`` resolves, the names code outside the
repository uses stay where they were, and the observation order is the documented one."""

import inspect

import mpchgg_jax as M


def test_every_public_name_resolves():
    for name in M.__all__:
        assert getattr(M, name) is not None, name
    assert set(M.__all__) <= set(dir(M))


def test_stable_names():
    from mpchgg_jax import mpc
    from mpchgg_jax.rl.checkpoint import load_policy

    assert M.load_policy is load_policy
    assert callable(M.make_env) and "DynamicSquareObstacles" in M.TASKS
    assert M.get_task("DynamicSquareObstacles").name == "DynamicSquareObstacles"
    assert callable(mpc.MPCConfig.from_task) and callable(mpc.solve)
    assert list(inspect.signature(mpc.solve).parameters)[:5] == ["x0", "subgoal", "obstacle_centers", "half_sizes",
                                                                "config"]


def test_observation_order():
    from mpchgg_jax.envs import observation as O

    order = [O.GRIP_POS, O.OBJECT_POS, O.OBJECT_REL, O.FINGERS, O.OBJECT_ROT, O.OBJECT_VEL, O.OBJECT_ANG,
             O.GRIP_VEL, O.FINGER_VEL]
    assert [(s.start, s.stop) for s in order] == [(0, 3), (3, 6), (6, 9), (9, 11), (11, 14), (14, 17), (17, 20),
                                                  (20, 23), (23, 25)]
    assert O.OBSTACLES_START == 25 and O.size(3) == 25 + 27
    assert M.get_task("DynamicLiftedObstacles").observation_size == O.size(3)
