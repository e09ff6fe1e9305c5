"""HGG (docs/design.md §5): achieved-trajectory pool, eq.-8 cost, min-cost matching, goal selection."""

from mpchgg_jax.hgg.matching import Assignment, assign, assignment_cost
from mpchgg_jax.hgg.pool import MIN_DISPLACEMENT, TrajectoryPool, admissible, init_pool, insert
from mpchgg_jax.hgg.selection import (
                                  INVALID_COST,
                                  HGGConfig,
                                  Selection,
                                  Targets,
                                  ValueFn,
                                  cost_matrix,
                                  pool_values,
                                  select_goals,
                                  selection_metrics,
)

__all__ = [
    "INVALID_COST", "MIN_DISPLACEMENT", "Assignment", "HGGConfig", "Selection", "Targets",
    "TrajectoryPool", "ValueFn", "admissible", "assign", "assignment_cost", "cost_matrix",
    "init_pool", "insert", "pool_values", "select_goals", "selection_metrics",
]
