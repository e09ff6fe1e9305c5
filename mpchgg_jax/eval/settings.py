"""The evaluation protocol's settings: :class:`EvalConfig` (``mpchgg evaluate``'s flags), the
error it raises, and how the settings become tasks and MPC actor overrides. The names are also
reachable from :mod:`mpchgg_jax.eval.protocol`.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Annotated, Literal

import tyro

from mpchgg_jax.envs.tasks import EvalTaskName


class EvaluationError(ValueError):
    """An evaluation that cannot run as set (a missing planner, an unknown task, an output folder
    holding another evaluation); the message says what to change."""


@dataclasses.dataclass(frozen=True, kw_only=True)
class EvalConfig:
    """The evaluation protocol's settings (the paper's protocol by default)."""

    methods: tuple[Literal["hgg", "mpc", "mpc_hgg"], ...] = ("hgg", "mpc", "mpc_hgg")
    """Methods: hgg (the planner acts directly), mpc (MPC toward the final goal), mpc_hgg."""
    tasks: tuple[EvalTaskName, ...] = ("all",)
    """Tasks: registered names, 'all' (the four paper tasks), or 'Point:<task>' (the point env, for smoke runs)."""
    tolerances: tuple[int, ...] = (0, 1, 2)
    """Collision-event tolerances N (the original code used 0 2 4)."""
    predictor: tuple[Literal["true", "constant_velocity"], ...] = ("true", "constant_velocity")
    """Obstacle predictors of the MPC methods (true motion is the paper's table)."""
    episodes: Annotated[int, tyro.conf.arg(aliases=("--eval-episodes",))] = 200
    """Episodes per run (one vmapped batch); --eval-episodes is the same flag."""
    runs: int = 3
    """Runs (seeds) per method and task; mean ± std over runs."""
    seed: int = 0
    """Seed of run 0; run r uses fold_in(key(seed), r)."""
    checkpoint: str | None = None
    """Planner: a policy export folder, or a run folder with best_policy/; '{task}' is filled in."""
    variant: str = ""
    """Label of the planner in the table (e.g. 'eta=-4')."""
    actor: Literal["default", "paper"] = "default"
    """The MPC actor's rules: 'default' (this library's, mpchgg_jax.eval.policies.ACTOR_DEFAULTS: the soft
    no-plan rule, closed fingers, a checked fallback, restarts, Ts = 0.02 s) or 'paper' (Algorithm
    2 as written, mpchgg_jax.eval.policies.PAPER_ACTOR: decelerate, the planner's finger, an unchecked
    fallback, no restarts, Ts = 0.01 s). The flags below override either; under 'paper' the
    fallback is never checked."""
    no_plan: Literal["decelerate", "soft"] | None = None
    """Infeasible solve and no feasible plan step left: 'decelerate' (Algorithm 2) or 'soft' (play
    this step's slack-minimising plan). Default: mpchgg_jax.eval.policies.ACTOR_DEFAULTS."""
    finger: Literal["planner", "closed"] | None = None
    """MPC-HGG's finger command: 'planner' (the planner's a_RL[3], the paper) or 'closed' (hold the
    grasp, as the MPC baseline does). Default: mpchgg_jax.eval.policies.ACTOR_DEFAULTS."""
    command: Literal["paper", "servo"] | None = None
    """Plan → position target: 'paper' (p_1 + 0.035·v_1, the original's mocap rule) or 'servo' (the
    inverse of the gripper's position servo). Default: mpchgg_jax.eval.policies.ACTOR_DEFAULTS."""
    fallback: bool = True
    """Infeasible solve: replay the last feasible plan while it lasts (Algorithm 2; the default);
    --no-fallback goes to the no-plan rule at once."""
    fallback_check: bool = True
    """Infeasible solve: check the stored plan against this step's prediction before replaying it,
    and use the no-plan rule if it enters a keep-out (a departure from Algorithm 2, on by default);
    --no-fallback-check replays it unchecked, as Algorithm 2 does."""
    restarts: tuple[Literal["zero", "escape", "brake", "none"], ...] | None = None
    """Infeasible warm-started solve: solve again from these first guesses and keep the best plan
    (mpchgg_jax.mpc.actor); 'none' turns restarts off (Algorithm 2). Default:
    mpchgg_jax.eval.policies.ACTOR_DEFAULTS."""
    stall_escape: Literal["off", "detour", "goal"] | None = None
    """MPC-HGG when the grip stalls (no 1 cm of progress toward the goal in 0.5 s; mpchgg_jax.mpc.stall):
    'off' (Algorithm 2), 'detour' (pass the blocking obstacle at its end with room) or 'goal' (track
    the final goal for a while). Default: 'detour' (mpchgg_jax.eval.policies.ACTOR_DEFAULTS)."""
    stall_window_s: float | None = None
    """Seconds without 1 cm of progress toward the goal that count as a stall (default 0.5)."""
    lead: float | None = None
    """'paper' command rule: target = p + lead·v, s (original 0.035)."""
    reach: float | None = None
    """Track the final goal itself within this distance, m (default N·Ts·v_max)."""
    horizon: int | None = None
    """MPC horizon N (default: mpchgg_jax.eval.policies.MPC_DEFAULTS, else the paper's 8)."""
    stage_dt: float | None = None
    """MPC stage length Ts, s (default: mpchgg_jax.eval.policies.MPC_DEFAULTS, else the paper's 0.01)."""
    outer_iterations: int | None = None
    """MPC augmented-Lagrangian outer iterations per control step (default: 4; 2 is faster, see MPC_DEFAULTS)."""
    inner_iterations: int | None = None
    """MPC Gauss–Newton steps per outer iteration (default: MPCConfig's 4)."""
    cube_radius: float | None = None
    """Keep-out radius around cube obstacles, m (default: the task's, 0.10–0.11)."""
    w_slack: float | None = None
    """MPC slack weight (default: the task's, 100–1000)."""
    clock_s: float = 2.4
    """Episode length in seconds for every method."""
    physics: Literal["auto", "mjx", "native"] = "auto"
    """Env physics backend ('auto': native C MuJoCo on CPU, MJX on GPU)."""
    out: Path | None = None
    """Folder of the per-task results, written as each task finishes (a rerun into it resumes);
    None: nothing is written."""
    figures: bool = True
    """Write the bar charts and the Fig.-7-like episode picture."""
    max_batch: int = 2400
    """Episodes per batched call: every run of every method of a group (HGG; the MPC family) is one
    batch up to this size (a GPU runs 2400 about as fast as 200); lower it if memory runs short."""
    overwrite: bool = False
    """Replace an evaluation of other settings already in --out (without it, such a folder is refused)."""

    def __post_init__(self):
        if self.episodes < 1 or self.runs < 1:
            raise ValueError(f"episodes and runs must be >= 1, got {self.episodes}, {self.runs}")
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {self.max_batch}")
        if any(n < 0 for n in self.tolerances):
            raise ValueError(f"tolerances must be >= 0, got {self.tolerances}")
        if not self.methods or not self.predictor:
            raise ValueError("give at least one method and one predictor")
        if not (self.clock_s > 0 and math.isfinite(self.clock_s)):
            raise ValueError(f"clock_s must be a finite number of seconds > 0, got {self.clock_s}")
        r = self.restarts
        if r is not None and ((not r) or ("none" in r and len(r) > 1) or len(set(r)) != len(r)):
            raise ValueError(f"restarts must be 'none' or distinct starts of zero/escape/brake, got {r}")


def expand_tasks(tasks) -> list[str]:
    from mpchgg_jax.envs.tasks import PAPER_TASKS, TASKS, parse_task_name
    out: list[str] = []
    for t in tasks:
        names = list(PAPER_TASKS) if t == "all" else [t]
        for n in names:
            try:
                parse_task_name(n, bare_point=False)
            except ValueError:
                raise EvaluationError(f"unknown task {n!r}; valid: all, {', '.join(TASKS)}, or Point:<task>") from None
            if n not in out:
                out.append(n)
    return out


def nonfinite_warning(mean: dict) -> str:
    """The result line's warning when the policy gave NaN/inf actions (the env held them in place, so
    the success rate alone looks like a poor policy, not a broken one); '' otherwise."""
    n = mean.get("nonfinite_actions", 0.0)
    if not n > 0:
        return ""
    return f"  WARNING: {n:.0f} non-finite actions per run (a damaged checkpoint?)"


def actor_overrides(args: EvalConfig) -> tuple[dict, dict]:
    """(ActorConfig overrides, MPCConfig overrides) of ``args``: ``args.actor``'s rules, then every
    setting given."""
    paper = args.actor == "paper"
    if paper:
        from mpchgg_jax.eval.policies import PAPER_ACTOR, PAPER_MPC
    actor = dict(PAPER_ACTOR) if paper else {}
    given = ("no_plan", "finger", "command", "restarts", "stall_escape", "stall_window_s", "lead", "reach")
    actor |= {k: getattr(args, k) for k in given if getattr(args, k) is not None}
    if not args.fallback:
        actor["fallback"] = False
    if not args.fallback_check:
        actor["fallback_check"] = False
    if "restarts" in actor:
        actor["restarts"] = tuple(r for r in actor["restarts"] if r != "none")
    names = {"horizon": "horizon", "stage_dt": "dt", "cube_radius": "cube_radius", "w_slack": "w_slack",
             "outer_iterations": "outer_iterations", "inner_iterations": "inner_iterations"}
    mpc = dict(PAPER_MPC) if paper else {}
    mpc |= {v: getattr(args, k) for k, v in names.items() if getattr(args, k) is not None}
    return actor, mpc
