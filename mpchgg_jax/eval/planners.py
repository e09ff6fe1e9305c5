"""Planners for the evaluation: :class:`ParametricPlanner` (weights as data, so one compiled
program serves every checkpoint of an architecture), loading a trained planner's policy export
with its checks (:func:`load_planner`), and a random one for tests and latency benchmarks. The
names are also reachable from :mod:`mpchgg_jax.eval.policies`.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
from flax import struct

from mpchgg_jax.envs.tasks import PAPER_TASKS

Planner = Callable[[jax.Array, jax.Array], jax.Array]
"""π(observation (obs,), goal (3,)) -> action (4,) in [−1, 1]."""


@struct.dataclass
class ParametricPlanner:
    """A planner whose weights are data: ``planner(obs, goal) = apply(params, obs, goal)``.

    :func:`load_planner` and :func:`random_planner` return one. The policies and
    :func:`make_episode_runner` then pass ``params`` into the compiled program as an argument
    instead of baking the weights in as constants. The program is then the same for every
    checkpoint of one architecture: one compiled runner serves them all (``params=``), and JAX's
    persistent cache serves another process's run of another checkpoint. A plain callable still
    works; its weights stay constants.
    """

    params: Any
    apply: Callable[[Any, jax.Array, jax.Array], jax.Array] = struct.field(pytree_node=False)

    def __call__(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
        return self.apply(self.params, obs, goal)



def _train_hint(task: str) -> str:
    t = task if task in PAPER_TASKS or task.startswith("Point:") else "DynamicSquareObstacles"
    preset = "cpu" if t.startswith("Point:") else "paper"
    return (f"train one with `mpchgg train {preset} --task {t} --out runs` "
            f"(its run folder runs/{t.replace(':', '-')}-s0 holds best_policy/), or the whole study with "
            f"`mpchgg reproduce`")


def resolve_policy_dir(path: str | Path, task: str) -> Path:
    """A policy export folder from a path that is one, or a run folder holding best_policy/."""
    # A plain replace, not str.format: other braces in a path are the path's own.
    path = Path(str(path).replace("{task}", task.replace(":", "-")))
    for cand in (path, path / "best_policy", path / "final_policy"):
        if (cand / "policy.json").is_file():
            return cand
    raise FileNotFoundError(f"no planner checkpoint for {task} at {path} (looked for policy.json there and in "
                            f"best_policy/, final_policy/); {_train_hint(task)}")


def checkpoint_task(info: dict) -> str | None:
    """The task a policy export was trained on (its meta 'task', else 'env')."""
    meta = info.get("meta") or {}
    return meta.get("task") or meta.get("env")


def load_planner(path: str | Path, task: str, observation_size: int):
    """Load a policy export for ``task``: ``(planner, loaded)`` with ``planner(obs, goal) -> (4,)``.

    Raises FileNotFoundError (with how to train one) when there is none, and ValueError naming both
    sides when it was trained for another task or observation size.
    """
    from mpchgg_jax.rl import checkpoint as ckpt
    directory = resolve_policy_dir(path, task)
    try:
        info = json.loads((directory / "policy.json").read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ckpt.CheckpointError(f"policy export {directory} is damaged: policy.json: {e}") from e
    if not isinstance(info, dict):
        raise ckpt.CheckpointError(f"policy export {directory} is damaged: policy.json holds no settings")
    trained = checkpoint_task(info)
    if trained is not None and trained != task:
        raise ValueError(f"checkpoint {directory} was trained for task {trained!r}, but this evaluates {task!r}; "
                         f"pass that task's checkpoint ({_train_hint(task)})")
    if int(info.get("observation_size", -1)) != int(observation_size):
        raise ValueError(f"checkpoint {directory} takes observations of size {info.get('observation_size')} "
                         f"(task {trained!r}), but {task!r} gives size {observation_size}")
    loaded = ckpt.load_policy(directory)
    return ParametricPlanner(params=loaded.policy, apply=loaded.ddpg.policy_action), loaded


def random_planner(key: jax.Array, observation_size: int, hidden: tuple[int, ...] = (64, 64),
                   config=None) -> ParametricPlanner:
    """A randomly initialised planner (zero-mean normalisers), for tests and latency benchmarks.
    ``config`` (a DDPGConfig) gives the architecture of a training run's exports instead of
    ``hidden``: the same program as its checkpoints (the weights are data)."""
    from mpchgg_jax.rl.config import DDPGConfig
    from mpchgg_jax.rl.ddpg import make_ddpg
    ddpg = make_ddpg(DDPGConfig(hidden=tuple(hidden)) if config is None else config, observation_size, 3, 4)
    return ParametricPlanner(params=ddpg.init(key).policy, apply=ddpg.policy_action)
