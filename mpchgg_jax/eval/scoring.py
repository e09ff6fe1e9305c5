"""The evaluation protocol of paper §V, on recorded episodes.

Success with collision tolerance N: an episode fails once its number of collision **events**
(onsets of runs of colliding steps) exceeds N; it succeeds at the first step that reaches the
goal, provided it has not failed before (at that step included). Every N is scored from the same
rollouts. All methods run on the same physical clock (2.4 s by default): HGG at its training
rate (25 Hz, 60 steps), MPC and MPC-HGG at 100 Hz (240 steps).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

PAPER_CLOCK_S = 2.4
"""The evaluation episode length in seconds (paper §V)."""

PAPER_RESULTS = {
    # task: method: (N = 0, 1, 2) success rates of the paper's table (§V).
    "DynamicSquareObstacles": {"hgg": (0.75, 0.82, 0.85), "mpc": (0.70, 0.82, 0.83), "mpc_hgg": (1.0, 1.0, 1.0)},
    "DynamicMixedObstacles": {"hgg": (0.35, 0.82, 0.90), "mpc": (0.30, 0.30, 0.30), "mpc_hgg": (1.0, 1.0, 1.0)},
    "DynamicRectObstacles": {"hgg": (0.30, 0.60, 0.80), "mpc": (0.82, 0.90, 0.92), "mpc_hgg": (1.0, 1.0, 1.0)},
    "DynamicLiftedObstacles": {"hgg": (0.30, 0.60, 0.80), "mpc": (0.0, 0.0, 0.0), "mpc_hgg": (1.0, 1.0, 1.0)},
}


def steps_for_clock(control_dt: float, clock_s: float = PAPER_CLOCK_S) -> int:
    """Control steps that cover ``clock_s`` seconds at ``control_dt`` s per step (25 Hz → 60, 100 Hz → 240)."""
    if not (control_dt > 0 and clock_s > 0):
        raise ValueError(f"control_dt and clock_s must be > 0, got {control_dt}, {clock_s}")
    return int(math.ceil(clock_s / control_dt - 1e-9))


def collision_onsets(collision: jax.Array) -> jax.Array:
    """(..., T) bool → (..., T) bool: True where a run of colliding steps starts (an event)."""
    prev = jnp.concatenate([jnp.zeros_like(collision[..., :1]), collision[..., :-1]], axis=-1)
    return collision & ~prev


def score(collision: jax.Array, success: jax.Array, tolerances=(0, 1, 2), control_dt: float = 1.0,
          broken: jax.Array | None = None) -> dict:
    """Score episodes under each collision tolerance.

    Args:
      collision: (E, T) bool, step t collided (in any of its substeps).
      success: (E, T) bool, the goal is reached after step t.
      tolerances: collision-event tolerances N.
      control_dt: seconds per step (for time to goal).
      broken: (E, T) bool or None, the physics broke down in step t (``StepInfo.nonfinite_physics``).
        An episode with such a step failed: it is neither a success (at any N) nor collision-free,
        since what it recorded after the breakdown is not the task's physics.
    Returns:
      dict with, per N, ``success@N`` (E,) bool; and per episode ``events`` (E,) i32, ``collision_steps``
      (E,) i32, ``first_success`` (E,) i32 step index (T if never), ``time_to_goal`` (E,) f32 s (nan if never),
      ``broken`` (E,) bool.
    """
    collision = jnp.asarray(collision, bool)
    success = jnp.asarray(success, bool)
    if collision.shape != success.shape or collision.ndim != 2:
        raise ValueError(f"collision and success must both be (E, T), got {collision.shape} and {success.shape}")
    broken = jnp.zeros_like(collision) if broken is None else jnp.asarray(broken, bool)
    if broken.shape != collision.shape:
        raise ValueError(f"broken must be (E, T) like collision, got {broken.shape} and {collision.shape}")
    episode_broken = jnp.any(broken, axis=1)
    steps = collision.shape[1]
    events_so_far = jnp.cumsum(collision_onsets(collision), axis=1)
    first = jnp.where(jnp.any(success, axis=1), jnp.argmax(success, axis=1), steps)
    first = jnp.where(episode_broken, steps, first)
    at_first = jnp.take_along_axis(events_so_far, jnp.minimum(first, steps - 1)[:, None], axis=1)[:, 0]
    out = {}
    for n in tolerances:
        if int(n) < 0:
            raise ValueError(f"collision tolerances must be >= 0, got {n}")
        out[f"success@{int(n)}"] = (first < steps) & (at_first <= int(n))
    out["broken"] = episode_broken
    out["events"] = events_so_far[:, -1]
    out["collision_steps"] = jnp.sum(collision, axis=1)
    out["first_success"] = first
    out["time_to_goal"] = jnp.where(first < steps, (first + 1) * control_dt, jnp.nan)
    return out


STALL_WINDOW_S = 0.5
"""A stall: the object's distance to the goal shrinks by less than :data:`STALL_PROGRESS_M` over
this many seconds, before the goal is reached."""
STALL_PROGRESS_M = 0.01
"""The progress toward the goal, m, that a :data:`STALL_WINDOW_S` window must exceed not to stall."""


def stalled_steps(achieved: jax.Array, goal: jax.Array, success: jax.Array, control_dt: float,
                  window_s: float = STALL_WINDOW_S, progress_m: float = STALL_PROGRESS_M) -> jax.Array:
    """(E, T) bool: step t ends a window of ``window_s`` in which the object (``achieved``, (E, T+1, 3),
    index 0 the reset state) came less than ``progress_m`` closer to ``goal`` (E, 3), and the goal
    had not been reached by step t (``success`` (E, T)). All False when the episode is shorter
    than the window."""
    achieved, goal, success = jnp.asarray(achieved), jnp.asarray(goal), jnp.asarray(success, bool)
    steps = success.shape[1]
    w = max(1, math.ceil(window_s / control_dt - 1e-9))
    dist = jnp.linalg.norm(achieved - goal[:, None, :], axis=-1)  # (E, T+1)
    if w > steps:
        return jnp.zeros_like(success)
    # dist[:, 1 + t] is after step t; the window of step t starts w steps earlier
    before = jnp.concatenate([jnp.full((dist.shape[0], w - 1), jnp.inf), dist[:, : steps + 1 - w]], axis=1)
    progress = before - dist[:, 1:]
    reached = jnp.cumsum(success, axis=1) > 0
    return (progress < progress_m) & ~reached


def stall_summary(achieved, goal, success, control_dt: float) -> dict[str, float]:
    """``stalled``: the fraction of episodes with a stall (:func:`stalled_steps`); ``stall_s``: the
    mean seconds per episode spent in stalled steps; ``stalled_failures``: the fraction of episodes
    that stalled and never reached the goal."""
    st = stalled_steps(achieved, goal, success, control_dt)
    any_stall = jnp.any(st, axis=1)
    never = ~jnp.any(jnp.asarray(success, bool), axis=1)
    return {"stalled": float(jnp.mean(any_stall)), "stall_s": float(jnp.mean(jnp.sum(st, axis=1)) * control_dt),
            "stalled_failures": float(jnp.mean(any_stall & never))}


def summarise(scores: dict, tolerances=(0, 1, 2)) -> dict[str, float]:
    """Means over episodes of :func:`score`'s output (time to goal over successful episodes)."""
    out = {f"success@{n}": float(jnp.mean(scores[f"success@{n}"])) for n in tolerances}
    out["collision_events"] = float(jnp.mean(scores["events"]))
    out["collision_steps"] = float(jnp.mean(scores["collision_steps"]))
    broken = scores.get("broken", jnp.zeros_like(scores["events"], bool))
    out["collision_free"] = float(jnp.mean((scores["events"] == 0) & ~broken))
    out["nonfinite_physics_episodes"] = float(jnp.sum(broken))
    ttg = scores["time_to_goal"]
    out["time_to_goal"] = float(jnp.nanmean(ttg)) if bool(jnp.any(jnp.isfinite(ttg))) else float("nan")
    return out


def summarise_record(record, tolerances=(0, 1, 2), control_dt: float = 1.0,
                     uses_mpc: bool = True) -> dict[str, float]:
    """:func:`summarise` of an episode record (``mpchgg_jax.eval.policies.EpisodeRecord``), plus the MPC rates.

    Adds ``mpc_infeasible`` (fraction of steps whose solve was infeasible), ``mpc_fallback`` (played
    an older plan), ``mpc_decelerate`` (no plan left), ``events_feasible`` / ``events_fallback`` /
    ``events_no_plan`` (collision events per episode by the branch of Algorithm 2 that played the
    onset step), ``mpc_escaping`` (fraction of steps whose sub-goal the actor's stall escape chose)
    and ``escaped`` (fraction of episodes with such a step), the stall figures of
    :func:`stall_summary`, ``nonfinite_actions`` (steps),
    ``nonfinite_physics`` (steps whose physics broke down) and ``nonfinite_physics_episodes``
    (episodes with such a step: scored as failed, neither a success nor collision-free),
    ``episodes`` and ``steps``. The MPC numbers are NaN for a method without MPC.
    """
    broken = getattr(record, "nonfinite_physics", None)
    out = summarise(score(record.collision, record.success, tolerances, control_dt, broken), tolerances)
    nan = float("nan")
    out["mpc_infeasible"] = float(jnp.mean(~record.feasible)) if uses_mpc else nan
    out["mpc_fallback"] = float(jnp.mean(record.fallback)) if uses_mpc else nan
    out["mpc_decelerate"] = float(jnp.mean(record.decelerate)) if uses_mpc else nan
    if uses_mpc:
        # Which branch of Algorithm 2 played the step that started each collision event.
        onset = collision_onsets(jnp.asarray(record.collision, bool))
        for name, flag in (("feasible", record.feasible), ("fallback", record.fallback),
                           ("no_plan", record.decelerate)):
            out[f"events_{name}"] = float(jnp.sum(onset & jnp.asarray(flag, bool)) / onset.shape[0])
    else:
        out["events_feasible"] = out["events_fallback"] = out["events_no_plan"] = nan
    escaping = getattr(record, "escaping", None)
    out["mpc_escaping"] = float(jnp.mean(escaping)) if uses_mpc and escaping is not None else nan
    out["escaped"] = float(jnp.mean(jnp.any(escaping, axis=1))) if uses_mpc and escaping is not None else nan
    out["nonfinite_actions"] = float(jnp.sum(record.nonfinite))
    out["nonfinite_physics"] = float(jnp.sum(broken)) if broken is not None else 0.0
    if getattr(record, "achieved", None) is not None and getattr(record, "goal", None) is not None:
        out |= stall_summary(record.achieved, record.goal, record.success, control_dt)
    else:  # a record without the object's path (the evaluation sweeps' summaries)
        out["stalled"] = out["stall_s"] = out["stalled_failures"] = nan
    out["episodes"] = float(record.collision.shape[0])
    out["steps"] = float(record.collision.shape[1])
    return out


def aggregate_runs(runs: list[dict[str, float]]) -> dict[str, dict[str, float]]:
    """Mean and (population) std over runs of each metric: ``{"mean": {...}, "std": {...}}``.

    NaN entries (e.g. time to goal of a run without a success) are left out of that metric.
    """
    if not runs:
        raise ValueError("aggregate_runs needs at least one run")
    mean, std = {}, {}
    for k in runs[0]:
        vals = [float(r[k]) for r in runs if math.isfinite(float(r[k]))]
        if vals:
            m = sum(vals) / len(vals)
            mean[k] = m
            std[k] = math.sqrt(sum((v - m) ** 2 for v in vals) / len(vals))
        else:
            mean[k] = std[k] = float("nan")
    return {"mean": mean, "std": std}


def collision_report(record, control_dt: float, limit: int | None = None) -> list[dict]:
    """One row per collision event of an episode record, for diagnosis (host-side numpy).

    Each row: ``episode``, ``step`` (onset), ``branch`` at the onset ('feasible' | 'fallback' |
    'no_plan'), ``infeasible_for`` (consecutive infeasible solves up to the onset), ``distance`` (m,
    grip to the nearest obstacle centre in the plane), ``obstacle_speed`` (m/s, that obstacle's,
    from its path), ``grip_speed`` (m/s), ``max_slack`` of the onset solve, ``steps`` (length of
    the event) and ``success_before`` (the goal was reached before it).
    """
    import numpy as np

    col = np.asarray(record.collision, bool)
    onset = np.asarray(collision_onsets(jnp.asarray(col)))
    feas, fb = np.asarray(record.feasible, bool), np.asarray(record.fallback, bool)
    grip, obst = np.asarray(record.grip), np.asarray(record.obstacle_pos)
    slack, succ = np.asarray(record.max_slack), np.asarray(record.success, bool)
    rows = []
    for e, t in zip(*np.nonzero(onset)):
        if limit is not None and len(rows) >= limit:
            break
        k = t
        while k >= 0 and not feas[e, k]:
            k -= 1
        d = np.linalg.norm(obst[e, t, :, :2] - grip[e, t, None, :2], axis=-1) if obst.shape[2] else np.zeros(1)
        i = int(np.argmin(d))
        end = t
        while end + 1 < col.shape[1] and col[e, end + 1]:
            end += 1
        t1 = min(t + 1, col.shape[1] - 1)  # speeds over the onset step (the step before it at the end)
        t0 = max(t1 - 1, 0)
        ov = (obst[e, t1, i] - obst[e, t0, i]) / control_dt if obst.shape[2] else np.zeros(3)
        rows.append({"episode": int(e), "step": int(t),
                     "branch": "feasible" if feas[e, t] else ("fallback" if fb[e, t] else "no_plan"),
                     "infeasible_for": int(t - k), "distance": float(d[i]),
                     "obstacle_speed": float(np.linalg.norm(ov)),
                     "grip_speed": float(np.linalg.norm((grip[e, t1] - grip[e, t0]) / control_dt)),
                     "max_slack": float(slack[e, t]), "steps": int(end - t + 1),
                     "success_before": bool(succ[e, :t].any())})
    return rows
