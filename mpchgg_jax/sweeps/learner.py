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
import math
import time
import types
import typing
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.envs.tasks import TaskSpec, get_task, parse_task_name
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig
from mpchgg_jax.rl.ddpg import DDPGHyper, hyper_from_config
from mpchgg_jax.rl.train import CycleMetrics, EvalMetrics, make_train

VMAPPED = frozenset({"ddpg.actor_lr", "ddpg.critic_lr", "ddpg.gamma", "ddpg.polyak", "ddpg.polyak_span",
                     "ddpg.eta", "ddpg.action_l2", "ddpg.noise_std", "ddpg.random_eps"})
"""Keys whose values are per-run data inside one compiled group."""

_SECTIONS = {"ddpg": DDPGConfig, "replay": ReplayConfig, "env": TaskSpec}
_SCHEDULE_ONLY = {"checkpoint_every"}  # host-loop settings that a sweep run does not use


class SweepSpecError(ValueError):
    """A bad sweep spec (unknown key, value of the wrong type, invalid setting): raised before compiling."""


# Keys and values ------------------------------------------------------------------------------

def _field_type(key: str):
    """The annotated type of a dotted key, or SweepSpecError naming the key."""
    parts = key.split(".")
    if len(parts) == 1:
        owner, name = TrainConfig, parts[0]
        if name in _SECTIONS:
            raise SweepSpecError(f"sweep key {key!r} names a section; give one of its fields, e.g. {key}.<field>")
    elif len(parts) == 2 and parts[0] in _SECTIONS:
        owner, name = _SECTIONS[parts[0]], parts[1]
    else:
        raise SweepSpecError(f"unknown sweep key {key!r}: use a TrainConfig field, or ddpg.<f>, replay.<f>, env.<f>")
    hints = typing.get_type_hints(owner)
    if name not in hints:
        fields = sorted(f.name for f in dataclasses.fields(owner))
        raise SweepSpecError(f"unknown sweep key {key!r}: {owner.__name__} has no field {name!r} (fields: {fields})")
    return hints[name]


def convert_value(key: str, tp, value: Any):
    """``value`` (a string from the CLI, or a Python value) as type ``tp``; SweepSpecError naming the key."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        options = [a for a in typing.get_args(tp) if a is not type(None)]
        if value is None or value == "none":
            if type(None) in typing.get_args(tp):
                return None
        for option in options:
            try:
                return convert_value(key, option, value)
            except SweepSpecError:
                pass
        raise SweepSpecError(f"sweep key {key!r}: {value!r} is not a {tp}")
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        if isinstance(value, str):
            items = [v for v in value.replace("x", " ").split()]  # "64x64" -> (64, 64)
        elif isinstance(value, (list, tuple)):
            items = list(value)
        else:
            raise SweepSpecError(f"sweep key {key!r}: {value!r} is not a tuple (write it as 64x64)")
        if not items:
            raise SweepSpecError(f"sweep key {key!r}: empty tuple")
        return tuple(convert_value(key, inner, v) for v in items)
    if origin is typing.Literal:
        if value not in typing.get_args(tp):
            raise SweepSpecError(f"sweep key {key!r}: {value!r} is not one of {typing.get_args(tp)}")
        return value
    if tp is bool:
        if isinstance(value, bool):
            return value
        if value in ("true", "True", "1"):
            return True
        if value in ("false", "False", "0"):
            return False
        raise SweepSpecError(f"sweep key {key!r}: {value!r} is not a bool")
    if tp is int:
        if isinstance(value, bool) or isinstance(value, float) and not value.is_integer():
            raise SweepSpecError(f"sweep key {key!r}: {value!r} is not an int")
        try:
            return int(value) if not isinstance(value, str) else int(value, 10)
        except ValueError:
            raise SweepSpecError(f"sweep key {key!r}: {value!r} is not an int") from None
    if tp is float:
        if isinstance(value, bool):
            raise SweepSpecError(f"sweep key {key!r}: {value!r} is not a float")
        try:
            out = float(value)
        except (TypeError, ValueError):
            raise SweepSpecError(f"sweep key {key!r}: {value!r} is not a float") from None
        if not math.isfinite(out):
            raise SweepSpecError(f"sweep key {key!r}: {value!r} is not finite")
        return out
    if tp is str:
        return str(value)
    raise SweepSpecError(f"sweep key {key!r}: its type {tp} cannot be swept")


def parse_value(key: str, value: Any):
    """One value of ``key`` with its config type (CLI strings are converted)."""
    return convert_value(key, _field_type(key), value)


def _key(text: str) -> str:
    """A sweep key as the configs name it: ``ddpg.actor-lr`` (the flag's spelling) is ``ddpg.actor_lr``."""
    return text.strip().replace("-", "_")


def parse_grid(specs: list[str], parse: Callable[[str, Any], Any] | None = None) -> dict[str, list]:
    """``["ddpg.gamma=0.95,0.98", "ddpg.hidden=64x64,128x128"]`` -> ``{key: [values]}`` (typed).

    ``parse(key, text)`` types one value (default :func:`parse_value`; the evaluation sweeps pass theirs)."""
    parse = parse_value if parse is None else parse
    grid: dict[str, list] = {}
    for spec in specs:
        if "=" not in spec:
            raise SweepSpecError(f"grid entry {spec!r} is not KEY=V1,V2,...")
        key, _, values = spec.partition("=")
        key = _key(key)
        if key in grid:
            raise SweepSpecError(f"sweep key {key!r} given twice")
        items = [v.strip() for v in values.split(",") if v.strip()]
        if not items:
            raise SweepSpecError(f"sweep key {key!r} has no values")
        grid[key] = [parse(key, v) for v in items]
    return grid


def grid_settings(grid: dict[str, list]) -> list[dict]:
    """The Cartesian product of a grid, in the order given (the last key varies fastest)."""
    keys = list(grid)
    return [dict(zip(keys, combo)) for combo in itertools.product(*(grid[k] for k in keys))]


def parse_random(specs: list[str]) -> dict[str, tuple]:
    """``["ddpg.actor_lr=log:1e-4:1e-2", "ddpg.gamma=uniform:0.9:0.99", "num_envs=choice:16,32"]``."""
    out: dict[str, tuple] = {}
    for spec in specs:
        key, _, dist = spec.partition("=")
        key = _key(key)
        kind, _, rest = dist.partition(":")
        tp = _field_type(key)
        if kind in ("log", "uniform", "int"):
            lo, _, hi = rest.partition(":")
            lo_v, hi_v = convert_value(key, float, lo), convert_value(key, float, hi)
            if not lo_v <= hi_v or kind == "log" and lo_v <= 0:
                raise SweepSpecError(f"sweep key {key!r}: bad range {rest!r} for {kind}")
            if kind == "int" and tp is not int or kind != "int" and tp is not float:
                raise SweepSpecError(f"sweep key {key!r}: a {kind} distribution does not fit its type {tp}")
            out[key] = (kind, lo_v, hi_v)
        elif kind == "choice":
            out[key] = ("choice", tuple(parse_value(key, v) for v in rest.split(",") if v))
            if not out[key][1]:
                raise SweepSpecError(f"sweep key {key!r}: empty choice")
        else:
            raise SweepSpecError(f"sweep key {key!r}: unknown distribution {kind!r} (log, uniform, int, choice)")
    return out


def random_settings(key: jax.Array, space: dict[str, tuple], num: int) -> list[dict]:
    """``num`` settings drawn from :func:`parse_random`'s space (host-side, from one key)."""
    settings = [dict() for _ in range(num)]
    for name, k in zip(space, jax.random.split(key, max(len(space), 1))):
        dist = space[name]
        u = np.asarray(jax.random.uniform(k, (num,), jnp.float64 if jax.config.x64_enabled else jnp.float32))
        for s, ui in zip(settings, u.tolist()):
            if dist[0] == "log":
                s[name] = float(math.exp(math.log(dist[1]) + ui * (math.log(dist[2]) - math.log(dist[1]))))
            elif dist[0] == "uniform":
                s[name] = float(dist[1] + ui * (dist[2] - dist[1]))
            elif dist[0] == "int":
                s[name] = int(min(dist[2], math.floor(dist[1] + ui * (dist[2] - dist[1] + 1))))
            else:
                s[name] = dist[1][min(int(ui * len(dist[1])), len(dist[1]) - 1)]
    return settings


def apply_overrides(base: TrainConfig, overrides: dict) -> TrainConfig:
    """``base`` with the TrainConfig keys of ``overrides`` (``env.*`` ignored), validated.

    Raises SweepSpecError naming the setting when a value is invalid (e.g. gamma=1).
    """
    top, sections = {}, {"ddpg": {}, "replay": {}}
    for k, v in overrides.items():
        parse_value(k, v)  # unknown key / wrong type
        head, _, tail = k.partition(".")
        if head == "env":
            continue
        if tail:
            sections[head][tail] = v
        else:
            top[k] = v
    try:
        return dataclasses.replace(base, ddpg=dataclasses.replace(base.ddpg, **sections["ddpg"]),
                                   replay=dataclasses.replace(base.replay, **sections["replay"]), **top)
    except ValueError as e:
        raise SweepSpecError(f"setting {overrides}: {e}") from None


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


# MPC weights: evaluation sweep and gradient tuning on a closed-loop point-mass objective -------

class ClosedLoopScenarios(NamedTuple):
    """Point-mass closed-loop problems: start, goal and the obstacles' true motion over the loop."""

    x0: jax.Array  # (S, 6) start [p (m), v (m/s)]
    goal: jax.Array  # (S, 3) position to reach, m
    centers: jax.Array  # (S, K + H, O, 3) obstacle centres at t0 + dt·(1 … K+H), m
    half_sizes: jax.Array  # (S, O, 3) m


def closed_loop_scenarios(key: jax.Array, spec: TaskSpec, config, num: int, steps: int) -> ClosedLoopScenarios:
    """``num`` problems of a task's obstacle layout: the goal across an obstacle from the start,
    so that tracking it straight collides; obstacles on their true (triangle-wave) motion."""
    from mpchgg_jax.envs.obstacles import obstacle_trajectory, sample_obstacle_params
    from mpchgg_jax.mpc.problem import axis_mask

    mask = jnp.asarray(axis_mask(config), jnp.float32)

    def one(k):
        k_obs, k_t, k_pick, k_dir, k_d0, k_d1 = jax.random.split(k, 6)
        params = sample_obstacle_params(k_obs, spec)
        t0 = jax.random.uniform(k_t, (), minval=0.0, maxval=10.0)
        times = t0 + config.dt * jnp.arange(0, steps + config.horizon + 1, dtype=jnp.float32)
        traj, _ = obstacle_trajectory(params, times)  # (K+H+1, O, 3)
        c = traj[0, jax.random.randint(k_pick, (), 0, spec.num_obstacles)]
        d = jax.random.normal(k_dir, (3,)) * mask
        d = d / jnp.linalg.norm(d)
        p0 = c + d * jax.random.uniform(k_d0, (), minval=0.15, maxval=0.25)
        goal = c - d * jax.random.uniform(k_d1, (), minval=0.10, maxval=0.20)
        return jnp.concatenate([p0, jnp.zeros(3)]), jnp.where(mask > 0, goal, p0), traj[1:], params.half_size

    x0, goal, centers, half = jax.vmap(one)(jax.random.split(key, num))
    return ClosedLoopScenarios(x0=x0, goal=goal, centers=centers, half_sizes=half)


def closed_loop_cost(weights, scen: ClosedLoopScenarios, config, steps: int, clearance: float,
                     clearance_weight: float = 100.0):
    """Mean over scenarios of Σ_k ‖p_k − g‖² + β·Σ_k relu(clearance − d_k)², and the metrics.

    Each of K steps solves the MPC (mpchgg_jax.mpc.solver.solve, weights as data so gradients reach
    them) and applies its first input to the exact double integrator for Ts; d_k is the planar
    distance from the point to the nearest obstacle centre (clearance ~ the keep-out radius).
    """
    from mpchgg_jax.mpc import model, solver
    from mpchgg_jax.mpc.problem import axis_mask

    mask = jnp.asarray(axis_mask(config), jnp.float32)
    H = config.horizon

    def episode(x0, goal, centers, half):
        @jax.checkpoint
        def body(x, k):
            window = jax.lax.dynamic_slice_in_dim(centers, k, H, axis=0)
            sol = solver.solve(x, goal, window, half, config, weights=weights)
            p, v = model.step(x[:3], x[3:], sol.inputs[0], config.dt)
            gap = jnp.min(jnp.linalg.norm((centers[k][:, :] - p) * mask, axis=-1))
            track = jnp.sum(jnp.square((p - goal) * mask))
            pen = jnp.square(jax.nn.relu(clearance - gap))
            return jnp.concatenate([p, v]), (track, pen, gap, sol.feasible)

        _, (track, pen, gap, feas) = jax.lax.scan(body, x0, jnp.arange(steps))
        return (jnp.sum(track) + clearance_weight * jnp.sum(pen),
                {"tracking": jnp.sum(track), "penalty": jnp.sum(pen), "min_gap": jnp.min(gap),
                 "final_distance": jnp.sqrt(track[-1]), "feasible": jnp.mean(feas.astype(jnp.float32))})

    costs, info = jax.vmap(episode)(scen.x0, scen.goal, scen.centers, scen.half_sizes)
    return jnp.mean(costs), jax.tree.map(jnp.mean, info) | {"collided": jnp.mean(info["min_gap"] < clearance)}


def weights_from_log(logw: jax.Array):
    from mpchgg_jax.mpc.config import CostWeights
    w = jnp.exp(logw)
    return CostWeights(pos=w[0], input=w[1], slack=w[2], terminal_vel=w[3])


def tune_mpc_weights(config, scen: ClosedLoopScenarios, steps: int, clearance: float, *,
                     iterations: int = 50, lr: float = 0.05):
    """Adam on log(w_pos, w_input, w_slack, w_terminal_vel) through the differentiable solver.

    Works in float32 and float64: the solver's weight gradients are finite in both and agree
    (tests/mpc/test_mpc_solver.py); a non-finite gradient, should one occur, is zeroed here so the step
    leaves the weights where they were. Inputs held at the a_max bound pass no gradient, so
    scenarios that saturate the input on every step give zero gradients too.

    Returns (history of the objective (iterations,), the tuned CostWeights, its objective, info).
    """
    import optax

    w0 = config.weights
    logw = jnp.log(jnp.stack([w0.pos, w0.input, w0.slack, w0.terminal_vel]))
    loss = lambda lw: closed_loop_cost(weights_from_log(lw), scen, config, steps, clearance)
    tx = optax.adam(lr)

    @jax.jit
    def step(lw, opt):
        (value, _), g = jax.value_and_grad(loss, has_aux=True)(lw)
        g = jnp.where(jnp.isfinite(g), g, 0.0)
        upd, opt = tx.update(g, opt, lw)
        return optax.apply_updates(lw, upd), opt, value

    opt = tx.init(logw)
    history = []
    best = (jnp.inf, logw)
    for _ in range(iterations):
        new, opt, value = step(logw, opt)
        if float(value) < float(best[0]):
            best = (value, logw)
        history.append(float(value))
        logw = new
    final, info = jax.jit(loss)(best[1])
    return history, weights_from_log(best[1]), float(final), jax.device_get(info)


def sweep_mpc_weights(config, scen: ClosedLoopScenarios, steps: int, clearance: float, grid: jax.Array):
    """The closed-loop objective of many weight vectors in one vmapped call: grid (W, 4) of
    (w_pos, w_input, w_slack, w_terminal_vel) -> (objective (W,), info of (W,))."""
    fn = lambda w: closed_loop_cost(weights_from_log(jnp.log(w)), scen, config, steps, clearance)
    return jax.jit(jax.vmap(fn))(grid)
