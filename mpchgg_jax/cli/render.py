"""Render an episode of a task and policy: a video/GIF (mujoco.Renderer) and a top-down picture.

Offscreen rendering needs an OpenGL backend: on a CPU machine install OSMesa
(`apt-get install libosmesa6`) and run with `MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa`; on a GPU
machine use `MUJOCO_GL=egl`. Without one, only the top-down picture is written (`--video none`).

Example: mpchgg render --task DynamicSquareObstacles --policy scripted --out runs/render
"""

from __future__ import annotations

import tyro

from mpchgg_jax.eval.render import (  # noqa: F401  (the library's, for callers of this module)
    RenderConfig,
    RenderError,
    check_args,
    check_camera,
    method_episode,
    output_stem,
    render,
    write_video,
)

Args = RenderConfig  # the command line's settings are the episode's


def main(args: Args) -> dict:
    return render(args, log=print)


def parse_args(argv: list[str] | None = None) -> Args:
    return tyro.cli(Args, args=argv, description=__doc__)


def run(argv: list[str] | None = None) -> int:
    """The command line on ``argv`` (default: ``sys.argv[1:]``); returns its exit status."""
    main(parse_args(argv))
    return 0
