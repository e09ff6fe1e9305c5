"""Render an episode of a task and policy: a video/GIF (mujoco.Renderer) and a top-down picture.

Offscreen rendering needs an OpenGL backend: on a CPU machine install OSMesa
(`apt-get install libosmesa6`) and run with `MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`; on a GPU
machine use `MUJOCO_GL=egl`. Without one, only the top-down picture is written (`--video none`).

The library side of ``mpchgg render``, e.g.
mpchgg render --task DynamicSquareObstacles --policy scripted --out runs/render
"""

from __future__ import annotations

import copy
import dataclasses
import pathlib
from typing import Literal

import jax
import numpy as np

import mpchgg_jax as M
from mpchgg_jax._checks import ensure_output_folder
from mpchgg_jax.envs.scripted import scripted_policy
from mpchgg_jax.envs.tasks import EvalTaskName, parse_task_name
from mpchgg_jax.eval.plotting import plot_episode
from mpchgg_jax.rl.rollout import episode_stats, rollout


class RenderError(ValueError):
    """An episode that cannot be rendered as set (a missing planner, an unknown camera, no OpenGL
    backend); the message says what to change."""


def _silent(line: str) -> None:
    del line


@dataclasses.dataclass(frozen=True, kw_only=True)
class RenderConfig:
    """One episode to render: the task, the acting policy, the outputs."""

    task: EvalTaskName = "DynamicSquareObstacles"
    """Task name (see mpchgg_jax.TASKS)."""
    policy: Literal["scripted", "random", "hgg", "mpc", "mpc_hgg"] = "scripted"
    """Which policy acts: the scripted controller, uniform random actions, or an evaluated method
    (mpchgg_jax.eval.policies on the evaluation clock; hgg and mpc_hgg need --checkpoint)."""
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

    def __post_init__(self):
        if self.width < 1 or self.height < 1:
            raise ValueError(f"width and height must be >= 1 px, got {self.width}x{self.height}")


def check_args(args: RenderConfig) -> None:
    """RenderError naming the setting when the episode could not be rendered: checked before the
    env is built or the episode compiled."""
    if args.policy in ("hgg", "mpc_hgg") and not args.checkpoint:
        raise RenderError(f"--policy {args.policy} needs --checkpoint (a policy export or a run folder "
                         "holding best_policy/)")
    try:
        point, _ = parse_task_name(args.task, bare_point=False)
    except ValueError:
        raise RenderError(f"unknown task {args.task!r}; valid: {', '.join(M.TASKS)}, or Point:<task> "
                          "(with --policy hgg, mpc or mpc_hgg)") from None
    if point and args.policy in ("scripted", "random"):
        raise RenderError(f"--policy {args.policy} needs a registered task ({', '.join(M.TASKS)}); "
                          "'Point:<task>' runs with --policy hgg, mpc or mpc_hgg")
    if point and args.video != "none":
        raise RenderError(f"the point env of {args.task} has no 3-D scene to film: pass --video none")


def check_camera(mj_model, camera: str) -> None:
    """RenderError listing the model's cameras when ``camera`` is not one of them."""
    import mujoco
    if mujoco.mj_name2id(mj_model, mujoco.mjtObj.mjOBJ_CAMERA, camera) < 0:
        names = [mj_model.camera(i).name for i in range(mj_model.ncam)]
        raise RenderError(f"--camera {camera!r} is not a camera of the scene; valid: {', '.join(names)}")


def make_policy(env, name: str, key):
    if name == "scripted":
        return scripted_policy(env.spec)
    return lambda obs, goal: jax.random.uniform(jax.random.fold_in(key, (obs[0] * 1e4).astype(int)), (4,),
                                                minval=-1.0, maxval=1.0)


def write_video(env, traj, path: pathlib.Path, camera: str, width: int, height: int, fps: float) -> None:
    import imageio.v2 as imageio
    import mujoco

    # A copy: the env keeps its model. MuJoCo's offscreen buffer is 640x480 unless the model asks for
    # more, and the renderer refuses a larger image, so the copy asks for the video's size.
    m = copy.copy(env.mj_model)
    m.vis.global_.offwidth = max(m.vis.global_.offwidth, width)
    m.vis.global_.offheight = max(m.vis.global_.offheight, height)
    d = mujoco.MjData(m)
    try:
        renderer = mujoco.Renderer(m, height, width)
    except Exception as e:
        raise RenderError(f"cannot open a {width}x{height} offscreen OpenGL context ({type(e).__name__}: "
                         f"{e}). Without an OpenGL backend, install one, e.g. `apt-get install libosmesa6` and set "
                         "MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa (MUJOCO_GL=egl on a GPU), or pass --video none"
                         ) from e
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
        import imageio_ffmpeg  # noqa: F401  (only whether it is installed)
    except ImportError as e:
        raise RenderError("MP4 output needs imageio-ffmpeg: pip install 'mpchgg_jax[render]' "
                         "(or imageio-ffmpeg), or pass --video gif") from e
    imageio.mimsave(path, frames, fps=fps)


def method_episode(args: RenderConfig, env):
    """One episode of an evaluated method (the evaluation protocol's clock) in ``env`` (``make_eval_env``'s):
    trajectory-like record, picture."""
    import types

    from mpchgg_jax.eval import policies as P
    from mpchgg_jax.eval.report import episode_figure
    planner = None
    if args.policy != "mpc":
        if not args.checkpoint:  # an empty path would be the current folder
            raise RenderError(f"--policy {args.policy} needs --checkpoint")
        try:
            planner = P.load_planner(args.checkpoint, args.task, env.observation_size)[0]
        except (FileNotFoundError, ValueError) as e:
            raise RenderError(f"{e}") from None
    runner = P.make_episode_runner(env, P.make_policy(args.policy, env.spec, planner=planner), 1)
    rec = runner(jax.random.key(args.seed))
    traj = types.SimpleNamespace(qpos=rec.qpos, desired_goal=rec.goal, obstacle_pos=rec.obstacle_pos, grip=rec.grip,
                                 achieved_goal=rec.achieved, collision=rec.collision, is_success=rec.success)
    title = f"{args.task} ({args.policy}, seed {args.seed})"
    fig = (plot_episode(env.spec, rec.grip[0], rec.achieved[0], rec.goal[0], rec.obstacle_pos[0], rec.collision[0],
                        title=title) if args.policy == "hgg" else episode_figure(env.spec, rec, 0, title=title))
    return traj, fig


def render(args: RenderConfig, *, log=_silent) -> dict:
    """Roll out the episode ``args`` sets and write its picture (and video) into ``args.out``;
    returns the episode's statistics and the paths written (``picture``, ``video``). ``log``: called
    with each line to show. Raises RenderError (a ValueError) for a setting that cannot render,
    before the env is built or the episode compiled."""
    check_args(args)
    ensure_output_folder(args.out, "out")
    if args.policy in ("hgg", "mpc", "mpc_hgg"):
        from mpchgg_jax.eval import policies as P
        env = P.make_eval_env(args.task, args.policy, physics=args.physics)
        if args.video != "none":
            check_camera(env.mj_model, args.camera)
        traj, fig = method_episode(args, env)
        stats = {"success": bool(traj.is_success[0].any()), "collision_steps": int(traj.collision[0].sum())}
        return _write(args, env, traj, fig, stats, log)
    env = M.make_env(args.task, physics=args.physics)
    if args.video != "none":
        check_camera(env.mj_model, args.camera)
    key = jax.random.key(args.seed)
    policy = make_policy(env, args.policy, key)
    _, traj = jax.jit(lambda k: rollout(env, policy, k, 1))(key)
    stats = episode_stats(traj)
    fig = plot_episode(env.spec, traj.grip[0], traj.achieved_goal[0], traj.desired_goal[0], traj.obstacle_pos[0],
                       traj.collision[0], title=f"{args.task} ({args.policy}, seed {args.seed})")
    return _write(args, env, traj, fig, stats, log)


def output_stem(args: RenderConfig) -> str:
    """The output files' name without suffix (':' of 'Point:' tasks is not allowed in Windows names)."""
    return f"{args.task.replace(':', '-')}_{args.policy}_{args.seed}"


def _write(args: RenderConfig, env, traj, fig, stats, log) -> dict:
    pic = args.out / f"{output_stem(args)}.png"
    fig.savefig(pic, dpi=130, bbox_inches="tight")
    log(f"{args.task}: {stats}\npicture: {pic}")
    written = {"stats": stats, "picture": pic, "video": None}
    if args.video != "none":
        vid = args.out / f"{output_stem(args)}.{args.video}"
        write_video(env, traj, vid, args.camera, args.width, args.height, fps=1.0 / env.dt)
        log(f"video: {vid}")
        written["video"] = vid
    return written
