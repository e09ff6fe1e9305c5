"""mpchgg_jax: MPC-HGG (DDPG + HER + HGG planner, projected-gradient MPC actor) in JAX.

The public API, by what a user does:

- environments: :func:`make_env`, :data:`TASKS`, :data:`PAPER_TASKS`, :func:`get_task`,
  :class:`TaskSpec`, :class:`Env`, :class:`State` (the observation layout: ``envs.observation``);
- the MPC: ``mpchgg_jax.mpc`` (``MPCConfig.from_task``, ``mpc.solve``, ``ActorConfig``);
- a trained planner: :func:`load_policy`;
- training: :class:`RunConfig`, :func:`train_run` (one run as ``mpchgg train`` runs it);
- evaluation: :class:`EvalConfig`, :func:`evaluate` (the paper's protocol);
- the study: :class:`StudyConfig`, :func:`run_study`; sweeps: :class:`SweepConfig`, :func:`run_sweep`;
- process setup: ``runtime.configure()`` (call it first; every ``mpchgg`` command does).

The names beyond the environments' are imported on first use, so that ``import mpchgg_jax`` stays
light.
"""
import importlib as _importlib

from mpchgg_jax import runtime as _runtime

# Importing changes no process setting: call mpchgg_jax.runtime.configure() first (see runtime.py).
_runtime.quiet_mjx_import()  # MJX prints a line per missing optional GPU package
from mpchgg_jax.envs.env import Env, State, make_env  # noqa: E402  (after MJX's import is quietened)
from mpchgg_jax.envs.tasks import PAPER_TASKS, TASKS, TaskSpec, get_task  # noqa: E402  (likewise)

_LAZY = {
    "load_policy": "mpchgg_jax.rl.checkpoint",
    "RunConfig": "mpchgg_jax.runs", "train_run": "mpchgg_jax.runs",
    "EvalConfig": "mpchgg_jax.eval.protocol", "evaluate": "mpchgg_jax.eval.protocol",
    "StudyConfig": "mpchgg_jax.eval.study", "run_study": "mpchgg_jax.eval.study",
    "SweepConfig": "mpchgg_jax.sweeps.runner", "run_sweep": "mpchgg_jax.sweeps.runner",
}

__all__ = ["TASKS", "PAPER_TASKS", "TaskSpec", "get_task", "make_env", "Env", "State", "mpc", *_LAZY]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in _LAZY:
        return getattr(_importlib.import_module(_LAZY[name]), name)
    if name == "mpc":
        return _importlib.import_module("mpchgg_jax.mpc")
    raise AttributeError(f"module 'mpchgg_jax' has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(__all__))
