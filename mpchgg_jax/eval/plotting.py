"""Figures (matplotlib). Functions return figures; callers save them."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.patches import Circle, Rectangle

from mpchgg_jax.envs import tasks as T


def _draw_table(ax) -> None:
    tx, ty = T.TABLE_CENTER
    hx, hy = T.TABLE_HALF
    ax.add_patch(Rectangle((tx - hx, ty - hy), 2 * hx, 2 * hy, fc="#f1e7d6", ec="#8a7a60"))


def _draw_goal_and_frame(ax, spec: T.TaskSpec, goal) -> None:
    """The goal (its success disc) and the table-sized, y-down top view with equal axes."""
    tx, ty = T.TABLE_CENTER
    hx, hy = T.TABLE_HALF
    ax.add_patch(Circle(goal[:2], spec.distance_threshold, fc="#27ae6033", ec="#27ae60"))
    ax.plot(*goal[:2], "*", color="#27ae60", ms=10, label="goal")
    ax.set_xlim(tx - hx - 0.02, tx + hx + 0.02)
    ax.set_ylim(ty - hy - 0.02, ty + hy + 0.02)
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel("x (m)")

def plot_episode(spec: T.TaskSpec, grip, obj, goal, obstacle_pos, collision=None, ax=None, title=None):
    """Top-down view of one episode: table, obstacle sweeps and positions over time, paths, goal.

    Args:
      grip, obj: (T+1, 3) gripper and object paths, m; goal: (3,) m;
      obstacle_pos: (T+1, O, 3) m; collision: (T,) bool, marks colliding steps.
    """
    grip, obj, goal, obstacle_pos = map(np.asarray, (grip, obj, goal, obstacle_pos))
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(4.2, 5.6))
    _draw_table(ax)
    steps = obstacle_pos.shape[0]
    for i, o in enumerate(spec.obstacles):
        a = o.amplitude
        ax.add_patch(Rectangle((o.center[0] - a - o.half_size[0], o.center[1] - o.half_size[1]),
                               2 * (a + o.half_size[0]), 2 * o.half_size[1], fc="#f4c7c3", ec="none", alpha=0.5))
        for t in range(0, steps, max(1, steps // 12)):
            p = obstacle_pos[t, i]
            ax.add_patch(Rectangle((p[0] - o.half_size[0], p[1] - o.half_size[1]), 2 * o.half_size[0],
                                   2 * o.half_size[1], fc="none", ec="#c0392b", alpha=0.15 + 0.85 * t / steps, lw=0.8))
    ax.plot(grip[:, 0], grip[:, 1], "-", color="#2c3e50", lw=1, label="gripper")
    ax.plot(obj[:, 0], obj[:, 1], "-", color="#e1a100", lw=2, label="object")
    if collision is not None and np.any(collision):
        c = np.asarray(collision)
        ax.plot(obj[1:][c, 0], obj[1:][c, 1], "x", color="#c0392b", label="collision")
    _draw_goal_and_frame(ax, spec, goal)
    ax.set_ylabel("y (m)")
    ax.set_title(title or spec.name, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return fig if fig is not None else ax.figure


METHOD_LABELS = {"hgg": "HGG", "mpc": "MPC", "mpc_hgg": "MPC-HGG"}
METHOD_COLORS = {"hgg": "#6fa8dc", "mpc": "#e06666", "mpc_hgg": "#93c47d"}


def plot_success_bars(task: str, ours: dict, paper: dict | None = None, tolerances=(0, 1, 2), ax=None,
                      title=None):
    """Success rate against the collision tolerance N per method, like the paper's success figure.

    Args:
      ours: method -> (mean (len N,), std (len N,)) success rates over runs.
      paper: method -> the paper's rates at N = 0, 1, 2 (drawn as black ticks where N ≤ 2).
    """
    fig = None
    if ax is None:
        fig, ax = plt.subplots(figsize=(4.6, 3.2))
    methods = [m for m in METHOD_LABELS if m in ours] + [m for m in ours if m not in METHOD_LABELS]
    x = np.arange(len(tolerances), dtype=float)
    width = 0.8 / max(1, len(methods))
    for i, m in enumerate(methods):
        mean, std = (np.asarray(v, float) for v in ours[m])
        xs = x + (i - (len(methods) - 1) / 2) * width
        ax.bar(xs, mean, width * 0.95, yerr=std, capsize=2, color=METHOD_COLORS.get(m, f"C{i}"),
               label=METHOD_LABELS.get(m, m))
        ref = (paper or {}).get(m)
        if ref is not None:
            for j, n in enumerate(tolerances):
                if int(n) < len(ref):
                    ax.plot([xs[j] - width * 0.45, xs[j] + width * 0.45], [ref[int(n)]] * 2, "-", color="k", lw=1.5,
                            label="paper" if (i, j) == (0, 0) else None)
    ax.set_xticks(x, [str(n) for n in tolerances])
    ax.set_ylim(0, 1.25)
    ax.set_yticks(np.linspace(0, 1, 6))
    ax.set_xlabel("tolerance of N collisions")
    ax.set_ylabel("success rate")
    ax.set_title(title or task, fontsize=9)
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, 1.0), frameon=False)
    ax.grid(axis="y", alpha=0.3)
    return fig if fig is not None else ax.figure


def plot_mpc_episode(spec: T.TaskSpec, grip, goal, obstacle_pos, subgoal, plan, predicted, steps,
                     collision=None, title=None):
    """A top-down MPC(-HGG) episode at a few steps, like the paper's Fig. 7.

    Each panel (one per entry of ``steps``) shows the obstacles now (solid) and predicted over the
    horizon (fading outlines), the planner's sub-goals so far (crosses), the MPC plan of that step
    (dots), the path so far and the goal.

    Args:
      grip: (T+1, 3) gripper path, m; goal: (3,); obstacle_pos: (T+1, O, 3);
      subgoal: (T, 3) sub-goals; plan: (T, H, 3) plans; predicted: (T, H, O, 3) predictions;
      steps: step indices t (0-based) of the panels; collision: (T,) bool.
    """
    grip, goal, obstacle_pos, subgoal, plan, predicted = map(np.asarray, (grip, goal, obstacle_pos, subgoal,
                                                                          plan, predicted))
    steps = [int(t) for t in steps]
    fig, axes = plt.subplots(1, len(steps), figsize=(3.0 * len(steps), 3.9), squeeze=False)
    halves = [o.half_size for o in spec.obstacles]
    for ax, t in zip(axes[0], steps):
        _draw_table(ax)
        H = predicted.shape[1]
        for i, h in enumerate(halves):
            for k in range(H):
                p = predicted[t, k, i]
                ax.add_patch(Rectangle((p[0] - h[0], p[1] - h[1]), 2 * h[0], 2 * h[1], fc="none", ec="#c0392b",
                                       alpha=0.12 + 0.4 * k / max(1, H - 1), lw=0.7, ls="--"))
            p = obstacle_pos[t, i]
            ax.add_patch(Rectangle((p[0] - h[0], p[1] - h[1]), 2 * h[0], 2 * h[1], fc="#e74c3c", ec="#922b21",
                                   alpha=0.85))
        ax.plot(grip[: t + 1, 0], grip[: t + 1, 1], "-", color="#2c3e50", lw=1.2, label="path")
        h = T.OBJECT_HALF
        ax.add_patch(Rectangle((grip[t, 0] - h, grip[t, 1] - h), 2 * h, 2 * h, fc="#f5b041", ec="#7e5109", lw=0.8))
        ax.plot(subgoal[: t + 1, 0], subgoal[: t + 1, 1], "x", color="#8e44ad", ms=4, mew=0.8, alpha=0.6,
                label="sub-goals")
        ax.plot(subgoal[t, 0], subgoal[t, 1], "x", color="#8e44ad", ms=8, mew=2)
        ax.plot(plan[t, :, 0], plan[t, :, 1], ".-", color="#2471a3", ms=3, lw=0.8, label="MPC plan")
        if collision is not None:
            c = np.asarray(collision)[: t + 1]
            if np.any(c):
                ax.plot(grip[1: t + 2][c, 0], grip[1: t + 2][c, 1], "o", mfc="none", color="#c0392b", ms=5,
                        label="collision")
        _draw_goal_and_frame(ax, spec, goal)
        ax.set_title(f"step {t + 1}", fontsize=9)
    axes[0][0].set_ylabel("y (m)")
    axes[0][0].legend(fontsize=6, loc="lower right")
    fig.suptitle(title or spec.name, fontsize=10)
    fig.tight_layout()
    return fig
