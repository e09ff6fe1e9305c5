"""Configuration of the MPC actor (paper §IV-C): the NLP, the solver's iteration counts, the actor rules.

Everything here is static (hashable, a jit-time constant). The cost weights are also carried as
arrays in :class:`CostWeights` so that gradients can reach them (the sweeps' weight tuning).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import jax
import jax.numpy as jnp
from flax import struct

from mpchgg_jax._checks import integers
from mpchgg_jax.envs.tasks import TaskSpec
from mpchgg_jax.mpc.linsolve import METHODS as LINEAR_SOLVERS

Vec3 = tuple[float, float, float]
_FAR = 1.0e3  # a workspace bound that never binds, m


@struct.dataclass
class CostWeights:
    """Cost weights as arrays (differentiable); defaults come from :class:`MPCConfig`."""

    pos: jax.Array  # () f32: weight on ‖p_k − g‖², 1/m²
    input: jax.Array  # () f32: weight on ‖a_k / a_max‖²
    slack: jax.Array  # () f32: weight on ξ_k²
    terminal_vel: jax.Array  # () f32: weight on ‖v_N‖², s²/m²


@dataclasses.dataclass(frozen=True, kw_only=True)
class MPCConfig:
    """The MPC problem (paper §IV-C, eq. 5–8) and how it is solved.

    Problem, with k = 1..N stages, inputs a_0..a_{N−1} and one slack ξ_k per stage::

        min  Σ_k w_pos‖p_k − g‖² + Σ_j w_input‖a_j/a_max‖² + Σ_k w_slack ξ_k² + w_vel‖v_N‖²
        s.t. p_{k+1} = p_k + Ts v_k + Ts²/2 a_k,  v_{k+1} = v_k + Ts a_k   (exact double integrator)
             |a_j| ≤ a_max, |v_k| ≤ v_max (per axis), workspace_low ≤ p_k ≤ workspace_high,
             h_i(p_k, o_ik) ≥ 1 − ξ_k for every obstacle i,  ξ_k ≥ 0

    with h_i = ‖Δ‖²/r² for a 'cube' (circle in the plane, sphere in 3-D) and
    h_i = S_α(|Δx|/(hx+mx), |Δy|/(hy+my)[, |Δz|/(hz+mz)]) for a 'rect' (smooth max, S_α ≤ max).
    Planar problems freeze z (no z input, v_z = 0, the goal's z is ignored).
    """

    horizon: int = 8
    """N, number of stages."""
    dt: float = 0.01
    """Ts, stage length, s."""
    a_max: float = 30.0
    """Input bound per axis, m/s²."""
    v_max: float = 1.0
    """Velocity bound per axis, m/s."""
    w_pos: float = 10.0
    """Weight on ‖p_k − sub-goal‖², 1/m²."""
    w_input: float = 0.01
    """Weight on ‖a_j / a_max‖² (dimensionless)."""
    w_slack: float = 100.0
    """Weight on ξ_k²."""
    w_terminal_vel: float = 0.1
    """Weight on ‖v_N‖², s²/m²."""
    alpha: float = 6.0
    """Sharpness α of the smooth max S_α used for 'rect' obstacles."""
    shapes: tuple[Literal["cube", "rect"], ...] = ("cube", "cube")
    """How each obstacle is kept out (one entry per obstacle, O of them)."""
    cube_radius: float = 0.11
    """Keep-out radius r around 'cube' obstacle centres, m."""
    margins: tuple[Vec3, ...] | None = None
    """Per obstacle (mx, my, mz) added to the half-sizes for 'rect' obstacles, m. Default zeros."""
    planar: bool = True
    """Freeze z: no z input and no z velocity; obstacle constraints in the xy plane."""
    workspace_low: Vec3 = (-_FAR, -_FAR, -_FAR)
    """Lower corner of the box the planned positions must stay in, m."""
    workspace_high: Vec3 = (_FAR, _FAR, _FAR)
    """Upper corner of that box, m."""
    outer_iterations: int = 4
    """Augmented-Lagrangian outer updates (multipliers of the velocity/workspace bounds)."""
    inner_iterations: int = 4
    """Projected Gauss–Newton steps per outer update."""
    line_search_steps: int = 8
    """Step lengths tried per Newton step: 1, 1/2, …, 2^{1−steps} (and 0: never ascend)."""
    penalty_init: float = 100.0
    """Initial augmented-Lagrangian penalty ρ on the scaled bound constraints."""
    penalty_growth: float = 10.0
    """ρ is multiplied by this after each outer update."""
    penalty_max: float = 1.0e6
    """Cap on ρ."""
    damping: float = 1.0e-6
    """Levenberg damping added to the Gauss–Newton Hessian, relative to its diagonal."""
    slack_tol: float = 1.0e-3
    """A plan is feasible when max ξ ≤ this (paper §IV-C) …"""
    violation_tol: float = 1.0e-3
    """… and the exact violation (see :func:`mpchgg_jax.mpc.problem.exact_violation`) ≤ this."""
    clamp_bounds: bool = True
    """After solving, clamp each input so the velocity and workspace bounds hold where they can."""
    unroll: bool = False
    """Unroll the fixed-count iteration loops into straight-line code (compiles more slowly; on the
    CPU measured no faster at batch 1 beyond ~2 iterations, since every unrolled step gets its own
    kernels)."""
    linear_solver: Literal["auto", "library", "pallas", "unrolled"] = "auto"
    """How each Newton system is solved (:mod:`mpchgg_jax.mpc.linsolve`): 'library' (the solver
    library's Cholesky and triangular solves: LAPACK on the CPU, cuSOLVER on a GPU), 'pallas' (one
    Cholesky kernel in column loops for the whole batch, meant for the GPU; interpreted and slow
    elsewhere; its first, written-out form took over a minute to compile on a GPU, so it is
    opt-in), 'unrolled' (the Cholesky written out as elementwise array code for XLA to fuse;
    slower on the CPU), 'auto' (the library for now; ``MPCHGG_JAX_LINEAR_SOLVER`` overrides)."""
    gradient: Literal["implicit", "unrolled"] = "implicit"
    """How reverse mode differentiates the solve: 'implicit' (implicit function theorem at the
    returned plan: one linear solve, the sensitivity of the optimum) or 'unrolled' (through every
    iteration: the sensitivity of the finite-iteration solver)."""

    def __post_init__(self):
        integers(self, "horizon", "outer_iterations", "inner_iterations", "line_search_steps")
        if not self.horizon >= 1:
            raise ValueError(f"horizon must be an integer >= 1, got {self.horizon!r}")
        for f in ("dt", "a_max", "v_max", "alpha", "cube_radius", "penalty_init", "slack_tol", "violation_tol"):
            v = getattr(self, f)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{f} must be a finite number > 0, got {v!r}")
        for f in ("w_pos", "w_input", "w_terminal_vel", "damping"):
            v = getattr(self, f)
            if not (v >= 0 and math.isfinite(v)):
                raise ValueError(f"{f} must be a finite number >= 0, got {v!r}")
        if not (self.w_slack > 0 and math.isfinite(self.w_slack)):
            raise ValueError(f"w_slack must be a finite number > 0, got {self.w_slack!r}")
        if not (self.penalty_growth >= 1 and self.penalty_max >= self.penalty_init):
            raise ValueError(f"need penalty_growth >= 1 and penalty_max >= penalty_init, got "
                             f"{self.penalty_growth!r}, {self.penalty_max!r}")
        for f in ("outer_iterations", "inner_iterations", "line_search_steps"):
            v = getattr(self, f)
            if not v >= 1:
                raise ValueError(f"{f} must be an integer >= 1, got {v!r}")
        if self.linear_solver not in LINEAR_SOLVERS:
            raise ValueError(f"linear_solver must be one of {LINEAR_SOLVERS}, got {self.linear_solver!r}")
        if self.gradient not in ("implicit", "unrolled"):
            raise ValueError(f"gradient must be 'implicit' or 'unrolled', got {self.gradient!r}")
        shapes = tuple(self.shapes)
        if any(s not in ("cube", "rect") for s in shapes):
            raise ValueError(f"shapes must be 'cube' or 'rect', got {shapes!r}")
        object.__setattr__(self, "shapes", shapes)
        margins = ((0.0, 0.0, 0.0),) * len(shapes) if self.margins is None else self.margins
        margins = tuple(tuple(float(x) for x in m) for m in margins)
        if len(margins) != len(shapes) or any(len(m) != 3 for m in margins):
            raise ValueError(f"margins must hold one (mx, my, mz) per obstacle ({len(shapes)}), got {self.margins!r}")
        if any(x < 0 or not math.isfinite(x) for m in margins for x in m):
            raise ValueError(f"margins must be finite and >= 0, got {margins!r}")
        object.__setattr__(self, "margins", margins)
        lo = tuple(float(x) for x in self.workspace_low)
        hi = tuple(float(x) for x in self.workspace_high)
        if len(lo) != 3 or len(hi) != 3 or any(a > b for a, b in zip(lo, hi)):
            raise ValueError(f"workspace bounds inverted or malformed: low={self.workspace_low!r}, "
                             f"high={self.workspace_high!r}")
        object.__setattr__(self, "workspace_low", lo)
        object.__setattr__(self, "workspace_high", hi)

    # Derived values ------------------------------------------------------------------------
    @property
    def num_obstacles(self) -> int:
        return len(self.shapes)

    @property
    def iterations(self) -> int:
        """Total Gauss–Newton steps."""
        return self.outer_iterations * self.inner_iterations

    @property
    def reach(self) -> float:
        """N·Ts·v_max: distance within which the actor tracks the final goal itself, m."""
        return self.horizon * self.dt * self.v_max

    @property
    def weights(self) -> CostWeights:
        """The cost weights as f32 arrays."""
        f = lambda x: jnp.asarray(x, jnp.float32)
        return CostWeights(pos=f(self.w_pos), input=f(self.w_input), slack=f(self.w_slack),
                           terminal_vel=f(self.w_terminal_vel))

    def replace(self, **overrides) -> MPCConfig:
        """A copy with fields replaced (validated again)."""
        return dataclasses.replace(self, **overrides)

    @classmethod
    def from_task(cls, spec: TaskSpec, **overrides) -> MPCConfig:
        """A task's defaults (paper §IV-C, original code): the task's MPC weights, radius and margins
        (:func:`task_mpc`), and from its spec the keep-out shapes, planar and workspace."""
        own = task_mpc(spec)
        kw = dict(
            w_pos=own.w_pos, w_slack=own.w_slack, cube_radius=own.cube_radius,
            shapes=tuple(o.shape for o in spec.obstacles),
            margins=tuple(own.margin_of.get(o.name, (0.0, 0.0, 0.0)) for o in spec.obstacles),
            planar=spec.planar, workspace_low=spec.workspace_low, workspace_high=spec.workspace_high,
        )
        kw.update(overrides)
        return cls(**kw)


@dataclasses.dataclass(frozen=True, kw_only=True)
class TaskMPC:
    """The MPC's own settings for one task (docs/design.md §6): what the controller adds to the
    task's geometry, which :class:`~mpchgg_jax.envs.tasks.TaskSpec` holds."""

    w_pos: float = 10.0
    """Weight on ‖p − sub-goal‖²."""
    w_slack: float = 100.0
    """Weight on ξ²."""
    cube_radius: float = 0.11
    """Keep-out radius around cube obstacles (circle planar, sphere 3-D), m."""
    margins: tuple[tuple[str, tuple[float, float, float]], ...] = ()
    """(obstacle name, (mx, my, mz)): margins added to that obstacle's half-sizes in the box
    constraint of a 'rect' obstacle, m (0 for an obstacle not named)."""

    def __post_init__(self):
        if self.w_pos < 0 or self.w_slack <= 0:
            raise ValueError(f"MPC weights must be w_pos >= 0, w_slack > 0, got {self.w_pos}, {self.w_slack}")
        if not (self.cube_radius > 0 and math.isfinite(self.cube_radius)):
            raise ValueError(f"cube_radius must be a finite number > 0, got {self.cube_radius!r}")
        for name, m in self.margins:
            if len(m) != 3 or min(m) < 0:
                raise ValueError(f"obstacle {name!r}: margins must be three values >= 0, got {m}")

    @property
    def margin_of(self) -> dict[str, tuple[float, float, float]]:
        return {name: tuple(float(x) for x in m) for name, m in self.margins}


PLANAR_RECT_MARGIN = (0.03, 0.048, 0.0)
"""The margins of the planar tasks' moving rectangle, m."""
LIFTED_BAR_MARGIN_Z = 0.04
"""The z margin of DynamicLiftedObstacles' fixed bar, m: it covers the held cube's half-size and its
slip in the grasp (the comment above mpchgg_jax.envs.tasks.LIFTED_Z_MAX says why)."""

TASK_MPC: dict[str, TaskMPC] = {
    "DynamicSquareObstacles": TaskMPC(w_slack=100.0),
    "DynamicMixedObstacles": TaskMPC(w_slack=700.0, margins=(("obstacle1", PLANAR_RECT_MARGIN),)),
    "DynamicRectObstacles": TaskMPC(w_slack=700.0, margins=(("obstacle1", PLANAR_RECT_MARGIN),)),
    "DynamicLiftedObstacles": TaskMPC(w_pos=390.0, w_slack=1000.0,
                                      margins=(("obstacle1", (0.075, 0.07, 0.02)),
                                               ("obstacle2", (0.055, 0.05, LIFTED_BAR_MARGIN_Z)))),
}
"""The MPC's settings per task name; a '-pushed' variant and the point env with a task's obstacles
use the task's, any other task (Push, a task of one's own) :class:`TaskMPC`'s defaults."""


def task_mpc(spec: TaskSpec) -> TaskMPC:
    """The MPC settings of ``spec``'s task (:data:`TASK_MPC`, by name)."""
    return TASK_MPC.get(spec.name.removesuffix("-pushed"), TaskMPC())
