"""Figures (matplotlib). Functions return figures; callers save them."""

from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.patches import Circle, Rectangle  # noqa: E402

from mpchgg_jax.envs import tasks as T  # noqa: E402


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
    tx, ty = T.TABLE_CENTER
    hx, hy = T.TABLE_HALF
    ax.add_patch(Rectangle((tx - hx, ty - hy), 2 * hx, 2 * hy, fc="#f1e7d6", ec="#8a7a60"))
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
    ax.add_patch(Circle(goal[:2], spec.distance_threshold, fc="#27ae6033", ec="#27ae60"))
    ax.plot(*goal[:2], "*", color="#27ae60", ms=10, label="goal")
    ax.set_xlim(tx - hx - 0.02, tx + hx + 0.02)
    ax.set_ylim(ty - hy - 0.02, ty + hy + 0.02)
    ax.set_aspect("equal")
    ax.invert_yaxis()
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title(title or spec.name, fontsize=9)
    ax.legend(fontsize=7, loc="lower right")
    return fig if fig is not None else ax.figure
