"""Task specifications as data (docs/design.md §2).

A task is a frozen :class:`TaskSpec`: the scene geometry, the obstacles and their motion ranges,
the object's start (held between the fingers or on the table), goal and start regions, the control
rate and the MPC defaults (docs/design.md §6). Everything else (the MJCF scene, observations, the MPC
problem) is derived from it. Coordinates in metres, world frame of the original code.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

from mpchgg_jax._checks import integers

Vec3 = tuple[float, float, float]

TABLE_TOP = 0.40
TABLE_CENTER = (1.30, 0.75)
TABLE_HALF = (0.25, 0.35)
OBJECT_HALF = 0.025
OBJECT_MASS = 2.0
# Height of the object's centre when it rests on the table (and of the grip point when it is held
# just above it: 5 mm of clearance so that a carried cube does not rub on the table).
OBJECT_Z = TABLE_TOP + OBJECT_HALF
HELD_Z = OBJECT_Z + 0.005


def _vec3(name: str, value) -> Vec3:
    v = tuple(float(x) for x in value)
    if len(v) != 3 or not all(math.isfinite(x) for x in v):
        raise ValueError(f"{name} must be 3 finite numbers, got {value!r}")
    return v  # type: ignore[return-value]


@dataclasses.dataclass(frozen=True, kw_only=True)
class ObstacleSpec:
    """One kinematic box obstacle moving along x as a triangle wave (docs/design.md §2)."""

    name: str
    """Geom/body name in the scene."""
    center: Vec3
    """Centre of its range of motion, m."""
    half_size: Vec3
    """Box half-sizes, m."""
    speed: tuple[float, float] = (0.0, 0.0)
    """Range of |v| (uniform), m/s. (0, 0) is a static obstacle (at a random x in its range)."""
    travel: float | None = None
    """Half-range of the motion along x, m. Default: table half-size in x minus half_size[0]."""
    shape: Literal["cube", "rect"] = "cube"
    """How the MPC keeps out of it: 'cube' by a circle/sphere, 'rect' by a smooth-max box ratio."""

    def __post_init__(self):
        object.__setattr__(self, "center", _vec3("center", self.center))
        object.__setattr__(self, "half_size", _vec3("half_size", self.half_size))
        if min(self.half_size) <= 0:
            raise ValueError(f"obstacle {self.name!r}: half_size must be > 0, got {self.half_size}")
        lo, hi = (float(s) for s in self.speed)
        if not (0.0 <= lo <= hi) or not math.isfinite(hi):
            raise ValueError(f"obstacle {self.name!r}: speed range must be 0 <= lo <= hi, got {self.speed}")
        object.__setattr__(self, "speed", (lo, hi))
        if self.travel is not None and not (self.travel >= 0):
            raise ValueError(f"obstacle {self.name!r}: travel must be >= 0, got {self.travel}")
        if self.amplitude < 0:
            raise ValueError(
                f"obstacle {self.name!r}: half_size[0]={self.half_size[0]} exceeds the table's "
                f"half-width {TABLE_HALF[0]}")
        if self.shape not in ("cube", "rect"):
            raise ValueError(f"obstacle {self.name!r}: shape must be 'cube' or 'rect', got {self.shape!r}")

    @property
    def amplitude(self) -> float:
        """Half-range a of the motion along x, m (the original's a = 0.25 − half_x)."""
        return TABLE_HALF[0] - self.half_size[0] if self.travel is None else float(self.travel)

    @property
    def dynamic(self) -> bool:
        return self.speed[1] > 0


@dataclasses.dataclass(frozen=True, kw_only=True)
class TaskSpec:
    """A task: scene, obstacles, object start, goals and rates (its MPC defaults are the
    controller's: mpchgg_jax.mpc.config.TASK_MPC)."""

    name: str
    obstacles: tuple[ObstacleSpec, ...] = ()
    """Kinematic obstacles (O of them)."""
    planar: bool = True
    """Gripper height frozen; the action's z is ignored."""
    blocked_gripper: bool = True
    """Fingers stay closed; the action's finger command is ignored."""
    object_start: Literal["held", "pushed"] = "held"
    """'held': the cube starts between the closed fingers; 'pushed': on the table in front."""
    weld: bool | None = None
    """Hold the cube with a weld. Default: held and blocked gripper (it cannot be dropped)."""
    gripper_start: Vec3 = (1.30, 1.00, HELD_Z)
    """Grip point (between the finger pads) at reset, m."""
    object_start_offset: Vec3 = (0.0, 0.0, 0.0)
    """Object centre minus gripper start at reset ('pushed': in front of the gripper), m."""
    object_start_range: Vec3 = (0.0, 0.0, 0.0)
    """Uniform noise ± on the object's start ('pushed' only), m."""
    goal_center: Vec3 = (1.30, 0.47, OBJECT_Z)
    """Centre of the goal region, m."""
    goal_range: Vec3 = (0.20, 0.02, 0.0)
    """Goal = goal_center ± U(goal_range), m."""
    workspace_low: Vec3 = (1.05, 0.40, HELD_Z)
    """Lower corner of the box the commanded target (and the MPC) may reach, m."""
    workspace_high: Vec3 = (1.55, 1.10, HELD_Z)
    """Upper corner of that box, m."""
    distance_threshold: float = 0.05
    """Success when ‖object − goal‖ < this, m."""
    object_lost_distance: float = 0.04
    """A held object farther than this from the grip point counts as lost, m."""
    timestep: float = 0.002
    """MuJoCo timestep, s."""
    substeps: int = 20
    """Physics steps per control step (20 → 25 Hz, 5 → 100 Hz)."""
    episode_steps: int = 50
    """Control steps per episode."""
    action_scale: float = 0.05
    """Delta mode: commanded target += action_scale · a[:3], m."""
    max_lead: float = 0.10
    """Delta mode: the commanded target stays within this of the hand (per axis), m."""
    mjx_max_contacts: int | None = None
    """MJX only: per contact dimension, keep this many of the most penetrating contacts in each
    physics step (MJX's ``max_contact_points``); -1 keeps every candidate. MJX computes each
    contact pair's full manifold (4 points for two boxes) and carries all of them through the
    constraint solver, touching or not, though few ever touch. Default (None): 16 with obstacles,
    all without. In random full-speed driving into the moving obstacles (C MuJoCo, 40 episodes
    per task) at most 17 / 16 / 17 / 19 of the condim-3 contacts (all but the finger pads')
    touched at once on Square / Mixed / Rect / Lifted, 16 at the 99.9th percentile: the cap drops
    a contact only in the heaviest collisions, and then the shallowest (``benchmarks/diagnose.py
    contacts``). C MuJoCo ignores it. The collision flag never depends on it: it reads every
    candidate contact wherever the cap could drop all of a collision's (``envs/physics.py``;
    measured: ``benchmarks/contact_cap.py``)."""

    def __post_init__(self):
        for f in ("gripper_start", "object_start_offset", "object_start_range", "goal_center",
                  "goal_range", "workspace_low", "workspace_high"):
            object.__setattr__(self, f, _vec3(f, getattr(self, f)))
        if self.object_start not in ("held", "pushed"):
            raise ValueError(f"object_start must be 'held' or 'pushed', got {self.object_start!r}")
        integers(self, "substeps", "episode_steps", "mjx_max_contacts")
        if self.substeps < 1:
            raise ValueError(f"substeps must be >= 1, got {self.substeps}")
        if self.episode_steps < 1:
            raise ValueError(f"episode_steps must be >= 1, got {self.episode_steps}")
        for f in ("timestep", "distance_threshold", "action_scale", "max_lead",
                  "object_lost_distance"):
            v = getattr(self, f)
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{f} must be a finite number > 0, got {v!r}")
        if min(self.goal_range) < 0 or min(self.object_start_range) < 0:
            raise ValueError(f"ranges must be >= 0, got goal_range={self.goal_range}, "
                             f"object_start_range={self.object_start_range}")
        if any(lo > hi for lo, hi in zip(self.workspace_low, self.workspace_high)):
            raise ValueError(f"workspace_low {self.workspace_low} exceeds workspace_high {self.workspace_high}")
        if self.mjx_max_contacts is not None and not (self.mjx_max_contacts == -1 or self.mjx_max_contacts >= 1):
            raise ValueError(f"mjx_max_contacts must be -1 (all) or >= 1, got {self.mjx_max_contacts!r}")
        if self.weld and self.object_start != "held":
            raise ValueError("weld=True needs object_start='held'")
        names = [o.name for o in self.obstacles]
        if len(set(names)) != len(names):
            raise ValueError(f"obstacle names must be distinct, got {names}")
        # The start must be clear of every obstacle's whole range of motion.
        for o in self.obstacles:
            for label, p, half in (("gripper start", self.gripper_start, OBJECT_HALF),
                                   ("object start", self.object_start_position, OBJECT_HALF)):
                dx = abs(p[0] - o.center[0]) - o.amplitude
                gaps = (dx - o.half_size[0] - half, abs(p[1] - o.center[1]) - o.half_size[1] - half,
                        abs(p[2] - o.center[2]) - o.half_size[2] - half)
                if max(gaps) < 0:
                    raise ValueError(f"task {self.name!r}: {label} {p} lies inside the sweep of obstacle "
                                     f"{o.name!r} (centre {o.center}, half {o.half_size}, travel {o.amplitude:.3f})")

    # Derived values ------------------------------------------------------------------------
    @property
    def held(self) -> bool:
        return self.object_start == "held"

    @property
    def use_weld(self) -> bool:
        return (self.held and self.blocked_gripper) if self.weld is None else bool(self.weld)

    @property
    def max_contacts(self) -> int:
        """The MJX contact cap in effect (see ``mjx_max_contacts``; -1: none)."""
        if self.mjx_max_contacts is not None:
            return self.mjx_max_contacts
        return 16 if self.obstacles else -1

    @property
    def num_obstacles(self) -> int:
        return len(self.obstacles)

    @property
    def control_dt(self) -> float:
        """Seconds per control step."""
        return self.timestep * self.substeps

    @property
    def object_start_position(self) -> Vec3:
        return tuple(g + o for g, o in zip(self.gripper_start, self.object_start_offset))  # type: ignore

    @property
    def observation_size(self) -> int:
        """25 Fetch entries + 9 per obstacle (centre, half-size, velocity): mpchgg_jax.envs.observation."""
        from mpchgg_jax.envs import observation
        return observation.size(self.num_obstacles)

    @property
    def goal_size(self) -> int:
        return 3

    @property
    def action_size(self) -> int:
        return 4

    @property
    def max_goal_distance(self) -> float:
        """Largest distance between an object start and a goal (HGG's max_dist), m."""
        s = self.object_start_position
        return math.sqrt(sum((abs(g - p) + r + q) ** 2 for g, p, r, q in
                             zip(self.goal_center, s, self.goal_range, self.object_start_range)))

    def replace(self, **overrides) -> TaskSpec:
        """A copy with fields replaced (validated again)."""
        valid = {f.name for f in dataclasses.fields(self)}
        bad = sorted(set(overrides) - valid)
        if bad:
            raise ValueError(f"unknown task field(s) {bad}; valid: {sorted(valid)}")
        return dataclasses.replace(self, **overrides)


# The five tasks (docs/design.md §2) ------------------------------------------------------------------
_CUBE_HALF = (0.03, 0.03, 0.03)
_RECT_HALF = (0.12, 0.03, 0.03)


def _square() -> TaskSpec:
    return TaskSpec(
        name="DynamicSquareObstacles",
        obstacles=(
            ObstacleSpec(name="obstacle0", center=(1.3, 0.60, 0.435), half_size=_CUBE_HALF, speed=(0.6, 0.9)),
            ObstacleSpec(name="obstacle1", center=(1.3, 0.80, 0.435), half_size=_CUBE_HALF, speed=(0.6, 0.9)),
        ),
    )


def _mixed() -> TaskSpec:
    return TaskSpec(
        name="DynamicMixedObstacles",
        obstacles=(
            ObstacleSpec(name="obstacle0", center=(1.3, 0.60, 0.435), half_size=_CUBE_HALF, speed=(0.6, 0.9)),
            ObstacleSpec(name="obstacle1", center=(1.3, 0.80, 0.435), half_size=_RECT_HALF,
                         shape="rect"),
        ),
    )


def _rect() -> TaskSpec:
    return TaskSpec(
        name="DynamicRectObstacles",
        obstacles=(
            ObstacleSpec(name="obstacle0", center=(1.3, 0.60, 0.435), half_size=_CUBE_HALF, speed=(0.6, 0.9)),
            ObstacleSpec(name="obstacle1", center=(1.3, 0.80, 0.435), half_size=_RECT_HALF, speed=(0.2, 0.6),
                         shape="rect"),
        ),
        blocked_gripper=False,
    )


# Departure from the original code (gripper z ≤ 0.49, bar z margin 0.02): the held cube's centre is at the
# grip point and its bottom 2.5 cm below, so at z = 0.49 it rests exactly on the bar's top (0.465):
# measured in C MuJoCo with the moving obstacles removed, a crossing at the original's limit has a
# penetrating contact with the bar for 6 control steps and one with the limit at 0.495–0.51 none
# (benchmarks/diagnose.py crossing; tested). The MPC plans the grip point, so its z
# margin of the bar must cover the cube's half-size and its slip in the friction grasp: at the
# collisions of MPC-HGG with a 3 cm margin the cube hung 6–9 mm below the grip (most of that slip
# came from the planner's finger command loosening the grasp, which the evaluation's actor now
# overrides: mpchgg_jax.eval.policies.ACTOR_DEFAULTS). Hence the limit is raised by 2 cm and the margin
# to 4 cm, which keeps the original's 5 mm band of grip heights that clear the bar in the MPC model
# ([0.505, 0.51]) and leaves the cube's bottom ≥ 1.5 cm above the bar.
LIFTED_Z_MAX = 0.51  # the MPC's z margin of the bar: mpchgg_jax.mpc.config.LIFTED_BAR_MARGIN_Z


def _lifted() -> TaskSpec:
    return TaskSpec(
        name="DynamicLiftedObstacles",
        obstacles=(
            ObstacleSpec(name="obstacle0", center=(1.3, 0.60, 0.50), half_size=_CUBE_HALF, speed=(0.6, 0.9)),
            ObstacleSpec(name="obstacle1", center=(1.3, 0.80, 0.465), half_size=(0.12, 0.03, 0.06),
                         speed=(0.2, 0.6), shape="rect"),
            ObstacleSpec(name="obstacle2", center=(1.3, 0.60, 0.435), half_size=(0.25, 0.03, 0.03),
                         shape="rect"),
        ),
        planar=False,
        blocked_gripper=False,
        workspace_high=(1.55, 1.10, LIFTED_Z_MAX),
    )


def _push() -> TaskSpec:
    return TaskSpec(
        name="Push",
        object_start="pushed",
        object_start_offset=(0.0, -0.15, OBJECT_Z - HELD_Z),
        object_start_range=(0.10, 0.05, 0.0),
        goal_center=(1.30, 0.65, OBJECT_Z),
        goal_range=(0.15, 0.10, 0.0),
    )


def _pushed(base: TaskSpec) -> TaskSpec:
    return base.replace(name=base.name + "-pushed", object_start="pushed",
                        object_start_offset=(0.0, -0.07, OBJECT_Z - HELD_Z), blocked_gripper=True, weld=False)


_BASE = {t.name: t for t in (_square(), _mixed(), _rect(), _lifted(), _push())}
_ALL = dict(_BASE)
for _n in ("DynamicSquareObstacles", "DynamicMixedObstacles", "DynamicRectObstacles"):
    _p = _pushed(_BASE[_n])
    _ALL[_p.name] = _p

TASKS: tuple[str, ...] = tuple(_ALL)
"""Every registered task name (the five of docs/design.md §2 and the '-pushed' variants)."""
PAPER_TASKS: tuple[str, ...] = ("DynamicSquareObstacles", "DynamicMixedObstacles",
                                "DynamicRectObstacles", "DynamicLiftedObstacles")
POINT_TASKS: tuple[str, ...] = ("Point", *(f"Point:{t}" for t in TASKS))
"""The pure-JAX point env: alone ('Point') or with a registered task's obstacles ('Point:<task>')."""
TaskName = Literal[(*TASKS, *POINT_TASKS)]
"""A task name the command lines take (their ``--help`` lists the choices)."""


def parse_task_name(name: str, *, bare_point: bool = True) -> tuple[bool, str]:
    """The one reading of a task name: ``(point, base)``. 'X' (registered) -> (False, 'X');
    'Point:X' -> (True, 'X'), the point env with task X's obstacles; 'Point' -> (True, 'Point'), the
    point env alone (refused when ``bare_point`` is False). Raises ValueError for any other name."""
    point = name == "Point" or name.startswith("Point:")
    base = name.split(":", 1)[1] if name.startswith("Point:") else name
    if base in TASKS or (point and base == "Point" and (bare_point or name != "Point")):
        return point, base
    valid = (["Point"] if bare_point else []) + list(TASKS)
    raise ValueError(f"unknown task {name!r}; valid: {', '.join(valid)}, or Point:<task>")


EvalTaskName = Literal[("all", *TASKS, *POINT_TASKS[1:])]
"""A task name of the evaluation tools: 'all' (the four paper tasks), a registered task, or
'Point:<task>'."""


def get_task(name: str, **overrides) -> TaskSpec:
    """The spec of a registered task, with fields replaced by ``overrides``."""
    if name not in _ALL:
        raise ValueError(f"unknown task {name!r}; valid names: {', '.join(TASKS)}")
    spec = _ALL[name]
    return spec.replace(**overrides) if overrides else spec
