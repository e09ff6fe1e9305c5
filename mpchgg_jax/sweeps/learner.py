"""Training sweeps in one compile: settings × seeds as one ``jit(vmap(run))`` per shape group.

A sweep is a list of *settings* (dicts ``{"ddpg.gamma": 0.95, ...}`` of dotted TrainConfig keys, or
``env.<TaskSpec field>``) times seeds. Keys split in two kinds:

* **vmapped** (:data:`VMAPPED`): values that never reach a shape or a Python branch: the learning
  rates (``optax.inject_hyperparams`` optimiser states), γ, polyak and its span, η, the action
  penalty, the exploration noise and ε. They travel as a :class:`~mpchgg_jax.rl.ddpg.DDPGHyper`
  per run, so every setting of a group shares one compiled function;
* **static**: everything else (hidden widths, num_envs, batch size, UTD, replay size, episode
  length, ...). Each distinct combination is a *group*, compiled once.

    settings = grid_settings(parse_grid(["ddpg.gamma=0.95,0.98", "ddpg.eta=-1,-4"], base))
    for group in plan(base, settings):
        run = make_group_run(make_env(group.env_overrides, group.cfg), group.cfg)
        result = run(keys (S·R, 2), stack_hyper(group, seeds=R))   # one compile, S·R runs

The library never reads argv or writes files; ``mpchgg sweep`` is the CLI (resume, table,
JSON, plots). :func:`run_group` runs one group (or a chunk of one, :func:`split_groups`) and is what
both backends execute: in this process (local) or as a Ray Tune trial (mpchgg_jax.sweeps.ray_backend).
A run's ``episode_return`` is in the env's η (the env is built once per group);
HGG's c and L are not vmapped here (they are HGGConfig constants inside the goal hook).
"""

from __future__ import annotations

import dataclasses
import hashlib
import itertools
import json
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.envs.tasks import TaskSpec, get_task, parse_task_name
from mpchgg_jax.rl.config import TrainConfig
from mpchgg_jax.rl.ddpg import DDPGHyper, hyper_from_config
from mpchgg_jax.rl.train import CycleMetrics, EvalMetrics, make_train
from mpchgg_jax.sweeps.spec import (  # noqa: F401  (the parser, reachable here too)
    _SCHEDULE_ONLY,
    _SECTIONS,
    VMAPPED,
    SweepSpecError,
    _field_type,
    _key,
    apply_overrides,
    convert_value,
    grid_settings,
    parse_grid,
    parse_random,
    parse_value,
    random_settings,
)

# Groups -----------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class Group:
    """Settings that share shapes: one compiled function for all of them × seeds."""

    static: dict  # the static overrides of the group (TrainConfig and env.* keys)
    cfg: TrainConfig  # base + static overrides (vmapped fields at the base's values)
    settings: tuple[int, ...]  # indices into the sweep's settings list
    configs: tuple[TrainConfig, ...]  # each setting's full config (validated)

    @property
    def env_overrides(self) -> dict:
        return {k.split(".", 1)[1]: v for k, v in self.static.items() if k.startswith("env.")}

    def fingerprint(self, seeds: list[int], settings: list[dict], env: dict | None = None) -> str:
        """A stable id of what the group computes (its resume key): every setting's full config, the
        seeds, the settings' places in the sweep and ``env``, the description of the env the group
        runs on (:meth:`EnvFactory.identity`: task, physics and the whole task spec)."""
        blob = json.dumps({"cfg": dataclasses.asdict(self.cfg), "static": self.static, "seeds": list(seeds),
                           "settings": [settings[i] for i in self.settings], "indices": list(self.settings),
                           "configs": [dataclasses.asdict(c) for c in self.configs], "env": env},
                          sort_keys=True, default=str)
        return hashlib.sha1(blob.encode()).hexdigest()[:12]


def plan(base: TrainConfig, settings: list[dict],
         env_spec: Callable[[dict], Any] | None = None) -> list[Group]:
    """Validate every setting (before any compile) and group them by their static keys.

    ``env_spec(env_overrides)`` (e.g. :meth:`EnvFactory.spec`) builds each group's task spec, so
    that the task name and the ``env.*`` values (checked only by the TaskSpec) fail here too.
    """
    if not settings:
        raise SweepSpecError("the sweep has no settings")
    groups: dict[str, list[int]] = {}
    statics: dict[str, dict] = {}
    configs = []
    for i, s in enumerate(settings):
        bad = sorted(set(s) & _SCHEDULE_ONLY)
        if bad:
            raise SweepSpecError(f"sweep keys {bad} have no effect on a sweep run")
        configs.append(apply_overrides(base, s))
        static = {k: v for k, v in s.items() if k not in VMAPPED}
        tag = json.dumps(static, sort_keys=True, default=str)
        groups.setdefault(tag, []).append(i)
        statics[tag] = static
    for c in configs:
        if c.num_cycles % c.eval_every:
            raise SweepSpecError(f"num_cycles {c.num_cycles} must be a multiple of eval_every {c.eval_every} "
                                 "in a sweep (runs evaluate every eval_every cycles)")
    out = [Group(static=statics[t], cfg=apply_overrides(base, statics[t]), settings=tuple(idx),
                 configs=tuple(configs[i] for i in idx)) for t, idx in groups.items()]
    for g in out if env_spec is not None else ():
        try:
            env_spec(g.env_overrides)
        except ValueError as e:
            where = f"setting {g.static}: " if g.env_overrides else ""
            raise SweepSpecError(f"{where}{e}") from None
    return out


def stack_hyper(configs: list[TrainConfig], repeats: int) -> DDPGHyper:
    """Per-run hyperparameters (S·R,): each config's DDPGHyper repeated for R seeds (setting-major)."""
    hypers = [hyper_from_config(c.ddpg) for c in configs for _ in range(repeats)]
    return jax.tree.map(lambda *x: jnp.stack(x), *hypers)


def seed_keys(seeds: list[int], num_settings: int) -> jax.Array:
    """(S·R, 2) run keys, setting-major: run (s, r) uses PRNGKey(seeds[r]) for every setting s,
    so settings are compared on the same seeds."""
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    return jnp.tile(keys, (num_settings, 1))


class SweepResult(NamedTuple):
    """Per run (leading axis S·R), the curves of a sweep group."""

    train: CycleMetrics  # (S·R, C) per cycle
    eval: EvalMetrics  # (S·R, E) per evaluation (every eval_every cycles)
    finite: jax.Array  # (S·R,) bool: every loss of the run was finite


def make_run(env, cfg: TrainConfig, goal_hook=None) -> Callable[[jax.Array, DDPGHyper], SweepResult]:
    """One whole training run as a pure function ``run(key, hyper) -> SweepResult`` (unbatched).

    ``cfg.num_cycles`` cycles as a ``lax.scan`` of blocks of ``eval_every`` cycles, each block ending
    with an evaluation. vmap it over (key, hyper) for a sweep; ``vmap(run)`` of one setting × R
    keys is the purejaxrl ``jit(vmap(train))`` over seeds.
    """
    trainer = make_train(env, cfg, goal_hook)
    blocks = cfg.num_cycles // cfg.eval_every

    def run(key: jax.Array, hyper: DDPGHyper) -> SweepResult:
        state = trainer.init(key, hyper)

        def one(state, _):
            state, m, _ = trainer.cycle(state, trainer.default_starts(state))
            return state, m

        def block(state, _):
            state, ms = jax.lax.scan(one, state, None, length=cfg.eval_every)
            return state, (ms, trainer.evaluate(state))

        _, (ms, es) = jax.lax.scan(block, state, None, length=blocks)
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), ms)
        return SweepResult(train=flat, eval=es, finite=jnp.all(flat.finite))

    run.trainer = trainer
    return run


def make_group_run(env, cfg: TrainConfig, goal_hook=None):
    """``jit(vmap(run))``: keys (N, 2), hyper (N,) -> SweepResult with N leading: one compile per group."""
    return jax.jit(jax.vmap(make_run(env, cfg, goal_hook)))


# Executing groups (both backends) ----------------------------------------------------------------

def split_groups(groups: list[Group], max_settings: int) -> list[Group]:
    """Each group cut into chunks of at most ``max_settings`` settings (0: groups as they are).

    A chunk is a trial of its own (one compile, fewer runs in memory): the unit a distributed
    backend spreads over workers. Chunks of a group share its static keys, so equal-sized chunks
    compile the same program.
    """
    if max_settings < 0:
        raise SweepSpecError(f"max settings per trial must be >= 0, got {max_settings}")
    if max_settings == 0:
        return list(groups)
    out = []
    for g in groups:
        for i in range(0, len(g.settings), max_settings):
            out.append(dataclasses.replace(g, settings=g.settings[i:i + max_settings],
                                           configs=g.configs[i:i + max_settings]))
    return out


@dataclasses.dataclass(frozen=True)
class EnvFactory:
    """Builds a group's env from its task name (picklable, so a Ray worker can build it too; also
    the env of ``mpchgg train``).

    ``task``: 'Point' (pure JAX), 'Point:<task>' (the point env with a task's obstacles) or a
    registered MJX task; ``physics``: its backend ('mjx' for sweeps: the native C backend does not
    vmap; a single run may use 'auto' or 'native').
    """

    task: str = "Point"
    physics: str = "mjx"

    def spec(self, env_overrides: dict | None = None) -> TaskSpec:
        """The task spec the env of ``env_overrides`` will have, without building the env (no MuJoCo
        model, nothing on a device): checks the task name, the physics and the overrides up front.

        Raises ValueError naming the bad value.
        """
        overrides = dict(env_overrides or {})
        point, name = parse_task_name(self.task)
        if point:
            from mpchgg_jax.envs.point import POINT_SPEC
            return POINT_SPEC.replace(**overrides) if name == "Point" else get_task(name, **overrides)
        from mpchgg_jax.envs.env import PHYSICS
        if self.physics not in PHYSICS:
            raise ValueError(f"physics must be one of {PHYSICS}, got {self.physics!r}")
        return get_task(self.task, **overrides)

    def identity(self, env_overrides: dict | None = None) -> dict:
        """What the env of ``env_overrides`` is, as JSON values: the task, the physics it runs on
        ('auto' resolved as the env resolves it on this machine; None for the point env, which has
        one) and every field of its task spec. Part of a sweep group's resume key."""
        point, _ = parse_task_name(self.task)
        physics = None
        if not point:
            physics = self.physics
            if physics == "auto":
                from mpchgg_jax.envs.env import _native_available
                physics = "native" if jax.default_backend() == "cpu" and _native_available() else "mjx"
        spec = json.loads(json.dumps(dataclasses.asdict(self.spec(env_overrides)), default=str))
        return {"task": self.task, "physics": physics, "spec": spec}

    def __call__(self, env_overrides: dict, cfg: TrainConfig):
        eta = cfg.ddpg.eta
        point, name = parse_task_name(self.task)
        if point:
            from mpchgg_jax.envs.point import make_point_env
            return make_point_env(name, eta=eta, **env_overrides)
        import mpchgg_jax
        return mpchgg_jax.make_env(self.task, eta=eta, physics=self.physics, **env_overrides)


def run_group(group: Group, seeds: list[int], make_env: Callable[[dict, TrainConfig], Any]) -> dict:
    """Compile and run one group (settings × seeds as one call): ``{"trials", "compile_s", "run_s"}``.

    Raises whatever building, compiling or running raises; the caller records the group as failed.
    """
    t0 = time.perf_counter()
    env = make_env(group.env_overrides, group.cfg)
    run = make_group_run(env, group.cfg)
    keys = seed_keys(seeds, len(group.settings))
    hyper = stack_hyper(list(group.configs), len(seeds))
    compiled = run.lower(keys, hyper).compile()
    t1 = time.perf_counter()
    result = jax.block_until_ready(compiled(keys, hyper))
    t2 = time.perf_counter()
    return {"trials": trial_records(result, group.settings, seeds), "compile_s": t1 - t0, "run_s": t2 - t1}


def execute_trial(payload: tuple[Group, list[int]], make_env: Callable[[dict, TrainConfig], Any]) -> dict:
    """:func:`run_group` of a ``(group, seeds)`` payload: the function a Ray Tune trial runs."""
    group, seeds = payload
    return run_group(group, list(seeds), make_env)


def failed_records(group: Group, seeds: list[int], error: str) -> list[dict]:
    """The rows of a group that raised: every (setting, seed) 'failed' with the error."""
    return [{"setting": s, "seed": r, "status": "failed", "error": error, "final_success": None,
             "eval_success": [], "eval_collision_rate": [], "train_success": []}
            for s in group.settings for r in seeds]


# Summaries --------------------------------------------------------------------------------------

def trial_records(result: SweepResult, settings_idx: tuple[int, ...], seeds: list[int]) -> list[dict]:
    """JSON-ready rows, one per (setting, seed), of a group's result."""
    res = jax.device_get(result)
    rows = []
    for n, (s, seed) in enumerate(itertools.product(settings_idx, seeds)):
        finite = bool(res.finite[n])
        curve = [float(x) for x in res.eval.success[n]]
        rows.append({"setting": int(s), "seed": int(seed), "status": "ok" if finite else "diverged",
                     "final_success": curve[-1] if finite else None, "eval_success": curve,
                     "eval_collision_rate": [float(x) for x in res.eval.collision_rate[n]],
                     "train_success": [float(x) for x in res.train.success[n]]})
    return rows


def aggregate(settings: list[dict], trials: list[dict]) -> list[dict]:
    """Mean ± std over seeds of each setting's final test success (failed/diverged runs counted apart)."""
    out = []
    for i, s in enumerate(settings):
        mine = [t for t in trials if t["setting"] == i]
        ok = [t["final_success"] for t in mine if t["status"] == "ok"]
        out.append({"setting": i, "overrides": s, "runs": len(mine), "ok": len(ok),
                    "failed": [f"seed {t['seed']}: {t['status']}{': ' + t['error'] if t.get('error') else ''}"
                               for t in mine if t["status"] != "ok"],
                    "mean": float(np.mean(ok)) if ok else None, "std": float(np.std(ok)) if ok else None})
    return out


def format_table(rows: list[dict]) -> str:
    """A markdown table: one line per setting, mean ± std of final test success over seeds."""
    keys = sorted({k for r in rows for k in r["overrides"]})
    head = "| # | " + " | ".join(keys) + " | success (mean ± std) | runs ok |"
    lines = [head, "|" + "---|" * (len(keys) + 3)]
    for r in rows:
        vals = " | ".join(str(r["overrides"].get(k, "")) for k in keys)
        score = f"{r['mean']:.3f} ± {r['std']:.3f}" if r["mean"] is not None else "failed"
        lines.append(f"| {r['setting']} | {vals} | {score} | {r['ok']}/{r['runs']} |")
    return "\n".join(lines)


# The MPC weight tuning lives in mpc/tuning.py; its names stay reachable here.
from mpchgg_jax.mpc.tuning import (  # noqa: E402, F401  (re-exported)
    ClosedLoopScenarios,
    closed_loop_cost,
    closed_loop_scenarios,
    sweep_mpc_weights,
    tune_mpc_weights,
    weights_from_log,
)
