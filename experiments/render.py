"""Render an episode of a task and policy: a video/GIF (mujoco.Renderer) and a top-down picture.

Offscreen rendering needs an OpenGL backend: on a CPU machine install OSMesa
(`apt-get install libosmesa6`) and run with `MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`; on a GPU
machine use `MUJOCO_GL=egl`. Without one, only the top-down picture is written (`--video none`).

Example: python experiments/render.py --task DynamicSquareObstacles --policy scripted --out runs/render
"""

from __future__ import annotations

import dataclasses
import pathlib
from typing import Literal

import jax
import numpy as np
import tyro

import mpchgg_jax as M
from mpchgg_jax.envs.scripted import scripted_policy
from mpchgg_jax.plotting import plot_episode
from mpchgg_jax.rollout import episode_stats, rollout


@dataclasses.dataclass(frozen=True, kw_only=True)
class Args:
    task: str = "DynamicSquareObstacles"
    """Task name (see mpchgg_jax.TASKS)."""
    policy: Literal["scripted", "random", "hgg", "mpc", "mpc_hgg"] = "scripted"
    """Which policy acts: the scripted controller, uniform random actions, or an evaluated method
    (mpchgg_jax.policies on the evaluation clock; hgg and mpc_hgg need --checkpoint)."""
    checkpoint: str | None = None
    """Planner for hgg / mpc_hgg: a policy export or a run folder with best_policy/."""
    seed: int = 0
    """Seed of the episode."""
    out: pathlib.Path = pathlib.Path("runs/render")
    """Output folder."""
    video: Literal["mp4", "gif", "none"] = "gif"
    """Video format ('none': picture only)."""
    camera: str = "top"
    """Scene camera: 'top' or 'side'."""
    width: int = 320
    """Video width, px."""
    height: int = 240
    """Video height, px."""
    physics: Literal["auto", "mjx", "native"] = "auto"
    """Physics backend."""


def make_policy(env, name: str, key):
    if name == "scripted":
        return scripted_policy(env.spec)
    return lambda obs, goal: jax.random.uniform(jax.random.fold_in(key, (obs[0] * 1e4).astype(int)), (4,),
                                                minval=-1.0, maxval=1.0)


def write_video(env, traj, path: pathlib.Path, camera: str, width: int, height: int, fps: float) -> None:
    import imageio.v2 as imageio  # noqa: PLC0415
    import mujoco  # noqa: PLC0415

    m = env.mj_model
    d = mujoco.MjData(m)
    renderer = mujoco.Renderer(m, height, width)
    mocap_obst = [m.body(o.name).mocapid[0] for o in env.spec.obstacles]
    frames = []
    try:
        for t in range(traj.qpos.shape[1]):
            d.qpos[:] = np.asarray(traj.qpos[0, t])
            d.mocap_pos[m.body("goal").mocapid[0]] = np.asarray(traj.desired_goal[0])
            for i, j in enumerate(mocap_obst):
                d.mocap_pos[j] = np.asarray(traj.obstacle_pos[0, t, i])
            mujoco.mj_forward(m, d)
            renderer.update_scene(d, camera)
            frames.append(renderer.render().copy())
    finally:
        renderer.close()
    if path.suffix == ".gif":
        imageio.mimsave(path, frames, duration=1.0 / fps, loop=0)
        return
    try:
        import imageio_ffmpeg  # noqa: F401, PLC0415
    except ImportError as e:
        raise SystemExit("MP4 output needs imageio-ffmpeg: pip install 'mpchgg_jax[render]' "
                         "(or imageio-ffmpeg), or pass --video gif") from e
    imageio.mimsave(path, frames, fps=fps)


def method_episode(args: Args):
    """One episode of an evaluated method (SPEC §7 clock): env, trajectory-like record, picture."""
    import types  # noqa: PLC0415

    from mpchgg_jax import policies as P  # noqa: PLC0415
    from mpchgg_jax.report import episode_figure  # noqa: PLC0415
    env = P.make_eval_env(args.task, args.policy, physics=args.physics)
    planner = None if args.policy == "mpc" else P.load_planner(args.checkpoint or "", args.task, env.observation_size)[0]
    rec = P.make_episode_runner(env, P.make_policy(args.policy, env.spec, planner=planner), 1)(jax.random.key(args.seed))
    traj = types.SimpleNamespace(qpos=rec.qpos, desired_goal=rec.goal, obstacle_pos=rec.obstacle_pos, grip=rec.grip,
                                 achieved_goal=rec.achieved, collision=rec.collision, is_success=rec.success)
    title = f"{args.task} ({args.policy}, seed {args.seed})"
    fig = (plot_episode(env.spec, rec.grip[0], rec.achieved[0], rec.goal[0], rec.obstacle_pos[0], rec.collision[0],
                        title=title) if args.policy == "hgg" else episode_figure(env.spec, rec, 0, title=title))
    return env, traj, fig


def main(args: Args) -> None:
    if args.policy in ("hgg", "mpc", "mpc_hgg"):
        env, traj, fig = method_episode(args)
        stats = {"success": bool(traj.is_success[0].any()), "collision_steps": int(traj.collision[0].sum())}
        return _write(args, env, traj, fig, stats)
    env = M.make_env(args.task, physics=args.physics)
    key = jax.random.key(args.seed)
    policy = make_policy(env, args.policy, key)
    _, traj = jax.jit(lambda k: rollout(env, policy, k, 1))(key)
    stats = episode_stats(traj)
    fig = plot_episode(env.spec, traj.grip[0], traj.achieved_goal[0], traj.desired_goal[0], traj.obstacle_pos[0],
                       traj.collision[0], title=f"{args.task} ({args.policy}, seed {args.seed})")
    _write(args, env, traj, fig, stats)


def _write(args: Args, env, traj, fig, stats) -> None:
    args.out.mkdir(parents=True, exist_ok=True)
    pic = args.out / f"{args.task}_{args.policy}_{args.seed}.png"
    fig.savefig(pic, dpi=130, bbox_inches="tight")
    print(f"{args.task}: {stats}\npicture: {pic}")
    if args.video != "none":
        vid = args.out / f"{args.task}_{args.policy}_{args.seed}.{args.video}"
        try:
            write_video(env, traj, vid, args.camera, args.width, args.height, fps=1.0 / env.dt)
            print(f"video: {vid}")
        except SystemExit:
            raise
        except Exception as e:  # noqa: BLE001  (no OpenGL backend: say how to get one)
            raise SystemExit(f"video rendering failed ({e!r}); install an OpenGL backend, e.g. "
                             "`apt-get install libosmesa6` and set MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa, "
                             "or pass --video none") from e


if __name__ == "__main__":
    main(tyro.cli(Args))
