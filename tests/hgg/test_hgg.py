"""HGG pool, eq.-8 cost and goal selection (docs/design.md §5) against slow NumPy references."""

from functools import partial

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mpchgg_jax import hgg as goals
from mpchgg_jax.envs.tasks import get_task

OBS, T, P, K, B = 12, 9, 48, 8, 32


def value_fn(w, obs, goal, nan_above=np.inf):
    """A stand-in critic: closes over a (traced) weight, leaves [−50, 0] on both sides; NaN where
    goal x > nan_above and +inf where goal y > nan_above + 0.2 (non-finite critic outputs)."""
    v = 5.0 - w * 60.0 * jnp.linalg.norm(obs[..., :3] - goal, axis=-1)
    return jnp.where(goal[..., 0] > nan_above, jnp.nan, jnp.where(goal[..., 1] > nan_above + 0.2, jnp.inf, v))


def value_np(w, obs, goal):
    return 5.0 - w * 60.0 * np.linalg.norm(obs[..., :3] - goal, axis=-1)


CFG = goals.HGGConfig(max_dist=0.5, pool_size=P, num_targets=K, lipschitz=0.05, target_chunk=3,
                      value_chunk=5)


@partial(jax.jit, static_argnums=(1, 2))
def _batch(key, n, scale=0.05):
    k_walk, k_obs, k_start = jax.random.split(key, 3)
    start = jax.random.uniform(k_start, (n, 1, 3))
    walk = jnp.cumsum(scale * jax.random.normal(k_walk, (n, T + 1, 3)), axis=1)
    achieved = start + walk - walk[:, :1]
    obs = jax.random.uniform(k_obs, (n, OBS))
    return obs, achieved[:, 0], achieved


@jax.jit
def _pool(key, n):
    """A pool with the first n of P slots filled (n traced: one compile for all n)."""
    pool = goals.init_pool(P, OBS, T)
    obs, init_goal, achieved = _batch(key, P)
    achieved = achieved.at[:, -1].add(0.05)  # every trajectory moved
    pool, _ = goals.insert(pool, obs, init_goal, achieved, mask=jnp.arange(P) < n)
    return pool


@partial(jax.jit, static_argnums=1)
def _targets(key, k=K):
    k1, k2, k3 = jax.random.split(key, 3)
    return goals.Targets(init_obs=jax.random.uniform(k1, (k, OBS)),
                         init_goal=jax.random.uniform(k2, (k, 3)),
                         goal=jax.random.uniform(k3, (k, 3)))


def _select(cfg, num_envs):
    traces = []

    def run(key, pool, targets, w, nan_above):
        traces.append(1)
        return goals.select_goals(key, pool, targets, lambda o, g: value_fn(w, o, g, nan_above), cfg,
                                  num_envs)

    jitted = jax.jit(run)

    def call(key, pool, targets, w, nan_above=np.inf):
        # every argument passed explicitly: jit keys its cache on the arguments given
        return jitted(key, pool, targets, jnp.float32(w), jnp.float32(nan_above))

    return call, traces


SELECT, TRACES = _select(CFG, B)


def reference_cost(pool, targets, w, cfg):
    """eq. 8 with plain loops."""
    lo, hi = -1.0 / (1.0 - cfg.discount), 0.0
    lip = cfg.lipschitz / cfg.max_dist / (1.0 - cfg.discount)
    pv = np.asarray(pool.valid)
    obs, g0, ag = (np.asarray(x, np.float64) for x in (pool.init_obs, pool.init_goal, pool.achieved))
    tg0, tg = np.asarray(targets.init_goal, np.float64), np.asarray(targets.goal, np.float64)
    out = np.empty((tg.shape[0], pv.shape[0]))
    for i in range(tg.shape[0]):
        for j in range(pv.shape[0]):
            if not pv[j]:
                out[i, j] = goals.INVALID_COST
                continue
            best = np.inf
            for t in range(ag.shape[1]):
                v = value_np(w, obs[j], ag[j, t])
                v = lo if not np.isfinite(v) else min(max(v, lo), hi)
                best = min(best, np.linalg.norm(tg[i] - ag[j, t]) - v / lip)
            out[i, j] = cfg.c * np.linalg.norm(tg0[i] - g0[j]) + best
    return out


# --- pool ------------------------------------------------------------------------------------


def test_pool_admits_only_trajectories_that_moved():
    pool = goals.init_pool(10, OBS, T)
    obs, g0, ag = _batch(jax.random.key(0), 6)
    ag = np.array(ag)
    ag[1] = ag[1, :1]  # did not move
    ag[2, -1] = ag[2, 0] + np.array([0.005, 0.0, 0.0])  # moved 5 mm net
    ag[4, 3, 0] = np.nan
    pool, n = jax.jit(goals.insert)(pool, obs, g0, ag)
    assert int(n) == 3 and int(pool.count) == 3 and int(pool.cursor) == 3
    np.testing.assert_array_equal(np.asarray(pool.achieved[:3]), ag[[0, 3, 5]])
    np.testing.assert_array_equal(np.asarray(pool.init_obs[:3]), np.asarray(obs[jnp.array([0, 3, 5])]))
    assert np.asarray(pool.valid).tolist() == [True] * 3 + [False] * 7


def test_pool_ring_overwrites_oldest_and_keeps_last_p_of_a_big_batch():
    cap = 5
    pool = goals.init_pool(cap, OBS, T)
    obs, g0, ag = _batch(jax.random.key(1), 12)
    ins = jax.jit(goals.insert)
    idx = np.arange(12)
    pool, _ = ins(pool, obs, g0, ag, jnp.asarray(idx < 4))
    pool, _ = ins(pool, obs, g0, ag, jnp.asarray((idx >= 4) & (idx < 7)))  # slots 4, 0, 1
    assert int(pool.count) == cap and int(pool.cursor) == 2
    np.testing.assert_array_equal(np.asarray(pool.init_goal), np.asarray(g0)[[5, 6, 2, 3, 4]])
    pool, n = ins(goals.init_pool(cap, OBS, T), obs, g0, ag, jnp.ones(12, bool))  # 12 at once into 5 slots
    assert int(n) == 12 and int(pool.count) == cap and int(pool.inserted) == 12
    # the last five (7..11) land in slots (7..11) % 5
    np.testing.assert_array_equal(np.asarray(pool.init_goal), np.asarray(g0)[[10, 11, 7, 8, 9]])
    with pytest.raises(ValueError, match="shape"):
        goals.insert(pool, obs, g0, ag[:, :4])


# --- config ----------------------------------------------------------------------------------


@pytest.mark.parametrize("kw, msg", [({"c": 0.0}, "c=0.0"), ({"c": -1.0}, "c=-1.0"),
                                     ({"lipschitz": 0.0}, "lipschitz=0.0"),
                                     ({"num_targets": 300, "pool_size": 200, "fallback": False}, "300"),
                                     ({"gamma": 1.0}, "gamma=1.0"), ({"max_dist": -1.0}, "max_dist=-1.0")])
def test_config_rejects_bad_values(kw, msg):
    base = {"max_dist": 0.5} | kw
    with pytest.raises(ValueError, match=msg):
        goals.HGGConfig(**base)


def test_config_for_task_and_k():
    spec = get_task("DynamicSquareObstacles")
    cfg = goals.HGGConfig.for_task(spec, pool_size=4096)
    assert goals.HGGConfig(pool_size=4096).resolve(spec) == cfg
    with pytest.raises(ValueError, match="resolve"):
        _ = goals.HGGConfig().lipschitz_scaled
    assert cfg.max_dist == pytest.approx(spec.max_goal_distance)
    assert cfg.lipschitz_scaled == pytest.approx(5.0 / spec.max_goal_distance / 0.02)
    assert cfg.num_targets_for(64) == 64 and cfg.num_targets_for(4096) == 256
    # γ follows the learner's discount unless it was given (train.py passes --ddpg.gamma).
    follows = goals.HGGConfig().resolve(spec, gamma=0.95)
    assert follows.gamma == 0.95 and follows.value_bounds[0] == pytest.approx(-20.0)
    assert follows.lipschitz_scaled == pytest.approx(5.0 / spec.max_goal_distance / 0.05)
    assert goals.HGGConfig(gamma=0.9).resolve(spec, gamma=0.95).gamma == 0.9
    strict = goals.HGGConfig(max_dist=0.5, pool_size=100, num_targets=100, fallback=False)
    with pytest.raises(ValueError, match="K=100"):
        goals.select_goals(jax.random.key(0), goals.init_pool(50, OBS, T),
                           goals.Targets(init_obs=np.zeros((100, OBS)), init_goal=np.zeros((100, 3)),
                                         goal=np.zeros((100, 3))),
                           lambda o, g: value_fn(1.0, o, g), strict, 128)


# --- cost ------------------------------------------------------------------------------------


@jax.jit
def _values_and_cost(pool, targets, w, nan_above):
    values, bad = goals.pool_values(pool, lambda o, g: value_fn(w, o, g, nan_above), CFG)
    return values, bad, goals.cost_matrix(pool, targets, values, CFG)


def test_cost_matrix_equals_numpy_reference():
    pool = _pool(jax.random.key(2), 30)  # 30 of 48 slots valid
    targets = _targets(jax.random.key(3))
    w = 1.5  # both clipping bounds are hit
    values, bad, cost = _values_and_cost(pool, targets, jnp.float32(w), jnp.float32(np.inf))
    assert int(bad) == 0
    vals = np.asarray(values)
    assert vals.min() == -50.0 and vals.max() == 0.0
    np.testing.assert_allclose(np.asarray(cost), reference_cost(pool, targets, w, CFG), rtol=1e-5, atol=1e-5)
    # other chunk sizes (one chunk; single rows and odd remainders) give the same numbers
    cfg = goals.HGGConfig(max_dist=0.5, pool_size=P, num_targets=K, lipschitz=0.05, target_chunk=K,
                          value_chunk=7)
    v2, _ = goals.pool_values(pool, lambda o, g: value_fn(w, o, g), cfg)
    np.testing.assert_allclose(np.asarray(v2), vals, rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(np.asarray(goals.cost_matrix(pool, targets, v2, cfg)), np.asarray(cost),
                               rtol=1e-6, atol=1e-6)


def test_nonfinite_values_are_clipped_and_counted():
    pool = _pool(jax.random.key(4), 30)
    cut = 0.6
    values, bad, _ = _values_and_cost(pool, _targets(jax.random.key(5)), jnp.float32(1.0), jnp.float32(cut))
    ag, valid = np.asarray(pool.achieved), np.asarray(pool.valid)
    expect = ((ag[..., 0] > cut) | (ag[..., 1] > cut + 0.2)) & valid[:, None]
    assert int(bad) == expect.sum() > 0
    assert np.all(np.isfinite(np.asarray(values)))
    np.testing.assert_array_equal(np.asarray(values)[ag[..., 0] > cut], -50.0)  # NaN -> pessimistic
    sel = SELECT(jax.random.key(0), pool, _targets(jax.random.key(5)), jnp.float32(1.0), jnp.float32(cut))
    assert int(sel.num_nonfinite) == expect.sum() and np.all(np.isfinite(np.asarray(sel.goals)))


# --- selection -------------------------------------------------------------------------------


def test_selection_matches_scipy_and_goals_come_from_pool():
    pool = _pool(jax.random.key(6), 30)
    targets = _targets(jax.random.key(7))
    w = 0.7
    sel = SELECT(jax.random.key(8), pool, targets, jnp.float32(w))
    ref = reference_cost(pool, targets, w, CFG)
    rows, cols = linear_sum_assignment(ref[:, :30])
    pidx = np.asarray(sel.pool_index)
    assert np.all(np.asarray(sel.matched)) and int(sel.num_fallback) == 0
    assert len(set(pidx.tolist())) == K and np.all(np.asarray(pool.valid)[pidx])
    assert ref[np.arange(K), pidx].sum() == pytest.approx(ref[rows, cols].sum(), rel=1e-4)
    assert float(sel.match_cost) == pytest.approx(ref[rows, cols].sum(), rel=1e-4)
    # the goal (before noise) is the argmin state of the matched trajectory (eq. 9)
    ag = np.asarray(pool.achieved)
    tidx = np.asarray(sel.time_index)
    np.testing.assert_array_equal(np.asarray(sel.target_goals), ag[pidx, tidx])
    lip = CFG.lipschitz_scaled
    for i in range(K):
        v = np.clip(value_np(w, np.asarray(pool.init_obs)[pidx[i]], ag[pidx[i]]), -50, 0)
        res = np.linalg.norm(np.asarray(targets.goal)[i] - ag[pidx[i]], axis=-1) - v / lip
        assert res[tidx[i]] == pytest.approx(res.min(), abs=1e-5)
    # replication over B/K envs, each with its own noise on x, y only
    t_of_env = np.asarray(sel.target_index)
    assert np.bincount(t_of_env).tolist() == [B // K] * K
    g, base = np.asarray(sel.goals), np.asarray(sel.target_goals)[t_of_env]
    np.testing.assert_array_equal(g[:, 2], base[:, 2])
    noise = g[:, :2] - base[:, :2]
    assert np.all(noise != 0) and len(np.unique(noise[:, 0])) == B
    assert 0.02 < noise.std() < 0.1
    dist = np.linalg.norm(g - np.asarray(targets.goal)[t_of_env], axis=-1).mean()
    assert float(sel.goal_distance) == pytest.approx(dist, rel=1e-5)


def test_empty_and_small_pool_fall_back_to_targets():
    targets = _targets(jax.random.key(9))
    sel = SELECT(jax.random.key(10), goals.init_pool(P, OBS, T), targets, jnp.float32(1.0))
    assert int(sel.num_fallback) == K and not np.any(np.asarray(sel.matched))
    np.testing.assert_array_equal(np.asarray(sel.pool_index), -1)
    np.testing.assert_array_equal(np.asarray(sel.target_goals), np.asarray(targets.goal))
    g = np.asarray(sel.goals)
    np.testing.assert_array_equal(g[:, 2], np.asarray(targets.goal)[np.asarray(sel.target_index), 2])
    assert np.all(np.isfinite(g)) and float(sel.match_cost) == 0.0

    pool = _pool(jax.random.key(11), 3)  # 3 trajectories for 8 targets
    sel = SELECT(jax.random.key(12), pool, targets, jnp.float32(1.0))
    m = np.asarray(sel.matched)
    assert int(sel.num_fallback) == K - 3 and m.sum() == 3
    assert sorted(np.asarray(sel.pool_index)[m].tolist()) == [0, 1, 2]
    np.testing.assert_array_equal(np.asarray(sel.target_goals)[~m], np.asarray(targets.goal)[~m])
    # the matched three are the cheapest 3-of-8 partial assignment
    ref = reference_cost(pool, targets, 1.0, CFG)[:, :3]
    rows, cols = linear_sum_assignment(ref)
    assert float(sel.match_cost) == pytest.approx(ref[rows, cols].sum(), rel=1e-4)
    assert len(TRACES) == 1, "jitted selection retraced"
    m = goals.selection_metrics(sel, pool)
    assert int(m["hgg/num_fallback"]) == K - 3 and int(m["hgg/pool_count"]) == 3


def test_more_targets_than_pool_slots_with_fallback():
    cfg = goals.HGGConfig(max_dist=0.5, pool_size=6, num_targets=K, target_chunk=4)
    pool = goals.init_pool(6, OBS, T)
    obs, g0, ag = _batch(jax.random.key(13), 10)
    pool, _ = goals.insert(pool, obs, g0, ag)
    select, _ = _select(cfg, 13)  # B not a multiple of K: blocks of 1 or 2 envs per target
    sel = select(jax.random.key(14), pool, _targets(jax.random.key(15)), jnp.float32(1.0))
    assert int(sel.num_fallback) == K - 6 and np.asarray(sel.matched).sum() == 6
    t_of_env = np.asarray(sel.target_index)
    assert np.all(np.diff(t_of_env) >= 0) and set(np.bincount(t_of_env, minlength=K).tolist()) == {1, 2}


def test_jitted_selection_compiles_once():
    for s in range(3):
        pool = _pool(jax.random.key(20 + s), 10 + 10 * s)
        SELECT(jax.random.key(s), pool, _targets(jax.random.key(30 + s)), jnp.float32(0.5 + s))
    assert len(TRACES) == 1


def test_selection_is_deterministic_and_key_dependent():
    pool, targets = _pool(jax.random.key(40), 30), _targets(jax.random.key(41))
    a = SELECT(jax.random.key(1), pool, targets, jnp.float32(1.0))
    b = SELECT(jax.random.key(1), pool, targets, jnp.float32(1.0))
    c = SELECT(jax.random.key(2), pool, targets, jnp.float32(1.0))
    np.testing.assert_array_equal(np.asarray(a.goals), np.asarray(b.goals))
    np.testing.assert_array_equal(np.asarray(a.pool_index), np.asarray(c.pool_index))
    assert not np.array_equal(np.asarray(a.goals), np.asarray(c.goals))


def test_selection_vmaps_over_seeds():
    """jit(vmap(train)) over seeds: each seed's pool and critic give that seed's selection."""
    pools = jax.tree.map(lambda *x: jnp.stack(x), _pool(jax.random.key(60), 30), _pool(jax.random.key(61), 5))
    targets = _targets(jax.random.key(62))
    ws = jnp.array([0.5, 1.0], jnp.float32)
    keys = jax.random.split(jax.random.key(63))
    run = jax.jit(jax.vmap(lambda key, pool, w: goals.select_goals(
        key, pool, targets, lambda o, g: value_fn(w, o, g), CFG, B)))
    both = run(keys, pools, ws)
    for s in range(2):
        one = SELECT(keys[s], jax.tree.map(lambda x: x[s], pools), targets, ws[s])
        np.testing.assert_array_equal(np.asarray(both.pool_index[s]), np.asarray(one.pool_index))
        np.testing.assert_allclose(np.asarray(both.goals[s]), np.asarray(one.goals), rtol=1e-6, atol=1e-6)
    assert np.asarray(both.num_fallback).tolist() == [0, K - 5]


@pytest.mark.slow
def test_full_size_selection_matches_scipy():
    """K = 256 targets, P = 1024 trajectories of T = 50: the sizes of a real cycle."""
    k, p, t, obs_dim = 256, 1024, 50, 25
    cfg = goals.HGGConfig(max_dist=0.6, pool_size=p, num_targets=k)
    keys = jax.random.split(jax.random.key(50), 5)
    walk = jnp.cumsum(0.02 * jax.random.normal(keys[0], (p, t + 1, 3)), axis=1)
    obs = jax.random.uniform(keys[1], (p, obs_dim))
    pool, _ = goals.insert(goals.init_pool(p, obs_dim, t), obs, walk[:, 0], walk)
    targets = goals.Targets(init_obs=jax.random.uniform(keys[2], (k, obs_dim)),
                            init_goal=0.05 * jax.random.normal(keys[3], (k, 3)),
                            goal=0.3 * jax.random.normal(keys[4], (k, 3)))
    sel = jax.jit(lambda key, pool, targets: goals.select_goals(
        key, pool, targets, lambda o, g: value_fn(0.5, o, g), cfg, 1024))(keys[0], pool, targets)
    ag, g0, o = (np.asarray(x, np.float64) for x in (pool.achieved, pool.init_goal, pool.init_obs))
    v = np.clip(value_np(0.5, o[:, None, :], ag), -50, 0)
    tg0, tg = np.asarray(targets.init_goal, np.float64), np.asarray(targets.goal, np.float64)
    ref = np.stack([cfg.c * np.linalg.norm(tg0[i] - g0, axis=-1)
                    + np.min(np.linalg.norm(tg[i] - ag, axis=-1) - v / cfg.lipschitz_scaled, axis=-1)
                    for i in range(k)])
    rows, cols = linear_sum_assignment(ref)
    pidx = np.asarray(sel.pool_index)
    assert len(set(pidx.tolist())) == k and int(sel.num_fallback) == 0
    assert ref[np.arange(k), pidx].sum() == pytest.approx(ref[rows, cols].sum(), rel=1e-4)
