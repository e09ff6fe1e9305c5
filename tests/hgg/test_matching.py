"""The on-device matching against scipy.optimize.linear_sum_assignment (docs/design.md §5)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from mpchgg_jax.hgg import matching

assign = jax.jit(matching.assign)


def _scipy_total(cost):
    rows, cols = linear_sum_assignment(np.asarray(cost, np.float64))
    return float(np.asarray(cost, np.float64)[rows, cols].sum())


def _check(cost, rtol=1e-4, col_valid=None):
    """Our total equals scipy's, columns distinct, every row matched (K <= usable columns)."""
    cost = np.asarray(cost, np.float32)
    out = assign(jnp.asarray(cost), None if col_valid is None else jnp.asarray(col_valid))
    col = np.asarray(out.col)
    used = col[np.asarray(out.matched)]
    assert len(set(used.tolist())) == len(used), "assignment reuses a column"
    sub = cost if col_valid is None else cost[:, np.asarray(col_valid)]
    ref = _scipy_total(sub)
    ours = float(np.asarray(cost, np.float64)[np.arange(len(col))[out.matched], used].sum())
    tol = float(1e-6 * (1 + np.abs(sub).max()))  # pytest.approx takes Python numbers only
    assert ours == pytest.approx(ref, rel=rtol, abs=tol)
    assert float(out.total_cost) == pytest.approx(ref, rel=rtol, abs=tol)
    assert int(out.num_matched) == min(sub.shape)
    return out


@pytest.mark.parametrize("shape", [(7, 40), (20, 64), (32, 32)])
def test_random_rectangular_equals_scipy(shape):
    rng = np.random.default_rng(sum(shape))
    for _ in range(3):
        out = _check(rng.random(shape))
        assert np.all(np.asarray(out.col) >= 0)


def test_geometric_costs_like_hgg_equal_scipy():
    """Distances between 3-d points: many near ties, the structure HGG's costs have."""
    rng = np.random.default_rng(1)
    a, b = rng.random((20, 3)), rng.random((64, 3))
    _check(np.linalg.norm(a[:, None] - b[None], axis=-1) + 3 * rng.random((20, 1)))


def test_ties_and_identical_rows():
    rng = np.random.default_rng(2)
    _check(rng.integers(0, 3, (20, 64)))  # many exact ties
    _check(np.ones((20, 64)))  # everything ties
    row = rng.random(64)
    _check(np.tile(row, (20, 1)))  # identical rows: the 20 cheapest columns
    cost = rng.random((20, 64))
    cost[:, 10] = -5.0  # one column everyone wants
    _check(cost)


def test_square_k_equals_p():
    rng = np.random.default_rng(3)
    _check(rng.random((32, 32)))
    _check(rng.integers(0, 2, (32, 32)))


def test_large_cost_range():
    rng = np.random.default_rng(4)
    _check(10.0 ** rng.uniform(-3, 4, (20, 64)))
    _check(rng.normal(0, 1e3, (20, 64)))


def test_more_rows_than_columns_matches_p_rows():
    rng = np.random.default_rng(5)
    cost = rng.random((32, 20))
    out = _check(cost)
    col = np.asarray(out.col)
    assert (col >= 0).sum() == 20 and np.all(np.asarray(out.matched) == (col >= 0))


def test_column_mask_and_fewer_usable_columns_than_rows():
    rng = np.random.default_rng(6)
    cost = rng.random((20, 64)).astype(np.float32)
    valid = rng.random(64) < 0.5
    out = _check(cost, col_valid=valid)
    assert np.all(valid[np.asarray(out.col)])
    few = np.zeros(64, bool)
    few[[3, 17, 40, 41, 63]] = True
    out = _check(cost, col_valid=few)  # 5 usable columns for 20 rows: the cheapest 5-row matching
    assert int(out.num_matched) == 5
    assert np.all(few[np.asarray(out.col)[np.asarray(out.matched)]])


def test_nonfinite_entries_are_unusable():
    rng = np.random.default_rng(7)
    cost = rng.random((20, 64)).astype(np.float32)
    cost[rng.random(cost.shape) < 0.2] = np.nan
    cost[0, :5] = np.inf
    out = assign(jnp.asarray(cost))
    col = np.asarray(out.col)
    assert bool(np.all(out.matched)) and np.all(np.isfinite(cost[np.arange(20), col]))
    assert float(out.total_cost) == pytest.approx(_scipy_total(np.where(np.isfinite(cost), cost, 1e6)),
                                                  rel=1e-4)


def test_no_usable_column_degrades_gracefully():
    out = assign(jnp.ones((20, 64)), jnp.zeros(64, bool))
    assert int(out.num_matched) == 0 and not bool(np.any(out.matched))
    assert float(out.total_cost) == 0.0


def test_scipy_callback_method_agrees_inside_jit_and_vmap():
    rng = np.random.default_rng(9)
    cost = jnp.asarray(rng.random((3, 20, 64)), jnp.float32)
    valid = jnp.asarray(rng.random(64) < 0.8)
    fn = jax.jit(jax.vmap(lambda c: matching.assign(c, valid, method="scipy")))
    ours = jax.vmap(lambda c: matching.assign(c, valid))(cost)
    theirs = fn(cost)
    np.testing.assert_allclose(np.asarray(theirs.total_cost), np.asarray(ours.total_cost), rtol=1e-5)
    with pytest.raises(ValueError, match="'nope'"):
        matching.assign(cost[0], method="nope")


def test_x64_matches_scipy_tightly():
    rng = np.random.default_rng(8)
    with jax.enable_x64(True):
        for cost in (rng.random((20, 64)), 10.0 ** rng.uniform(-3, 4, (20, 64)), rng.integers(0, 3, (20, 64))):
            out = jax.jit(matching.assign)(jnp.asarray(cost, jnp.float64))
            assert out.total_cost.dtype == jnp.float64
            assert float(out.total_cost) == pytest.approx(_scipy_total(cost), rel=1e-10)


@pytest.mark.slow
@pytest.mark.parametrize("shape", [(256, 4096), (1024, 4096)])
def test_full_size_equals_scipy(shape):
    rng = np.random.default_rng(10)
    _check(rng.random(shape))
    a, b = rng.random((shape[0], 3)), rng.random((shape[1], 3))
    _check(np.linalg.norm(a[:, None] - b[None], axis=-1))
