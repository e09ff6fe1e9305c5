"""Min-cost bipartite matching of HGG targets to pool trajectories (paper Algorithm 1).

Each of the K targets (rows) gets a distinct pool trajectory (column) so that the summed cost of
eq. 8 is smallest. The original solved this with a hand-written C min-cost flow on the host; here
it is `optax.assignment.hungarian_algorithm` (a shortest-augmenting-path Hungarian method written
with `lax.scan` / `lax.while_loop`, O(K^2 P) for K <= P), so it runs on device inside a jitted
training cycle.

Two things the raw solver does not do and :func:`assign` adds:

* Column masks. Invalid pool slots (and non-finite entries) are replaced by a finite cost M
  larger than every usable entry. Any assignment that leaves a usable column free while a row sits
  on an M entry can swap onto it and get cheaper, so the optimum matches min(K, #usable) rows to
  usable columns, and among those it is the min-cost one. M is data dependent (not 1e30) because
  the solver's dual potentials absorb it: a huge M would eat float32 precision for the real costs.
* Row order. The solver returns pairs sorted by column for K < P; :func:`assign` returns the
  column of each row, in row order, with -1 for rows left unmatched (K > P).
"""

from __future__ import annotations

from typing import Literal

import jax
import jax.numpy as jnp
import numpy as np
import optax
from flax import struct
from jaxtyping import Array, Bool, Float, Int


@struct.dataclass
class Assignment:
    """Result of :func:`assign`."""

    col: Array  # (K,) i32 column matched to each row; -1 when the row got none (K > P)
    matched: Array  # (K,) bool row matched to a usable column (valid and finite cost)
    total_cost: Array  # () f32 summed cost over matched rows
    num_matched: Array  # () i32


Method = Literal["hungarian", "scipy"]


def _scipy_columns(clean: np.ndarray) -> np.ndarray:
    from scipy.optimize import linear_sum_assignment  # optional dependency, host side only

    rows, cols = linear_sum_assignment(np.asarray(clean, np.float64))
    col = np.full((clean.shape[0],), -1, np.int32)
    col[rows] = cols
    return col


def assign(cost: Float[Array, "K P"], col_valid: Bool[Array, " P"] | None = None,
           method: Method = "hungarian") -> Assignment:
    """Min-cost assignment giving each row a distinct column.

    Args:
        cost: (K, P) costs. Non-finite entries count as unusable.
        col_valid: (P,) bool, columns that may be used (valid pool slots). Default: all.
        method: "hungarian" (optax, on device; the default) or "scipy"
            (`linear_sum_assignment` through `jax.pure_callback`: exact, needs scipy, a host round
            trip that stalls the device; measured on a 2-core CPU host it was no faster than the
            on-device solver inside jit, so it serves as a cross-check, not a speed-up).

    Returns:
        An :class:`Assignment`. When fewer than K columns are usable, the min(K, #usable) matched
        rows are those of the cheapest such partial assignment; the others have matched=False
        (their `col` points at some unusable column, or is -1 when K > P).
    """
    num_rows, num_cols = cost.shape
    usable = jnp.isfinite(cost)
    if col_valid is not None:
        usable = usable & col_valid[None, :]
    if num_rows == 0 or num_cols == 0:
        return Assignment(col=jnp.full((num_rows,), -1, jnp.int32),
                          matched=jnp.zeros((num_rows,), bool),
                          total_cost=jnp.zeros((), cost.dtype), num_matched=jnp.zeros((), jnp.int32))
    hi = jnp.max(jnp.where(usable, cost, -jnp.inf))
    lo = jnp.min(jnp.where(usable, cost, jnp.inf))
    # Any M > max usable entry keeps the cardinality argument of the module docstring; + range + 1
    # leaves a margin that survives float32 rounding. All-unusable: everything is 0, any matching.
    any_usable = jnp.any(usable)
    big = jnp.where(any_usable, hi + (hi - lo) + 1.0, 0.0)
    clean = jnp.where(usable, cost, big)
    if method == "hungarian":
        rows, cols = optax.assignment.hungarian_algorithm(clean)
        col = jnp.full((num_rows,), -1, jnp.int32).at[rows].set(cols.astype(jnp.int32))
    elif method == "scipy":
        col = jax.pure_callback(_scipy_columns, jax.ShapeDtypeStruct((num_rows,), jnp.int32), clean,
                                vmap_method="sequential")
    else:
        raise ValueError(f"unknown matching method {method!r} (hungarian, scipy)")
    safe = jnp.maximum(col, 0)
    row_ids = jnp.arange(num_rows)
    matched = (col >= 0) & usable[row_ids, safe]
    total = jnp.sum(jnp.where(matched, cost[row_ids, safe], 0.0))
    return Assignment(col=col, matched=matched, total_cost=total,
                      num_matched=jnp.sum(matched).astype(jnp.int32))


def assignment_cost(cost: Float[Array, "K P"], col: Int[Array, " K"]) -> Array:
    """Summed cost of rows matched by `col` (entries -1 ignored)."""
    safe = jnp.maximum(col, 0)
    picked = cost[jnp.arange(cost.shape[0]), safe]
    return jnp.sum(jnp.where(col >= 0, picked, 0.0))


jit_assign = jax.jit(assign, static_argnames="method")
