"""Evaluation sweeps: MPC and actor settings over one fixed trained planner.

MPC weights, keep-out radius and margins, iteration counts and the horizon act only at
evaluation, so they are swept over a fixed planner instead of retraining. A sweep is a list of
settings (dicts of the keys below) evaluated with the protocol of :mod:`mpchgg_jax.eval.scoring`
(success at each tolerance N, collision events per episode, MPC infeasible-step rate) plus the
latency of one batch-1 actor step.

Keys:

* ``mpc.<MPCConfig field>`` (``mpc.w_slack``, ``mpc.cube_radius``, ``mpc.horizon``,
  ``mpc.inner_iterations``, ...), and ``mpc.margin_scale``: a factor on every obstacle's
  (mx, my, mz) margins;
* ``actor.<ActorConfig field>`` (``actor.lead``, ``actor.subgoal_scale``, ``actor.plan_index``);
* ``method`` ('mpc' | 'mpc_hgg'), ``predictor`` ('true' | 'constant_velocity'), ``no_plan``.

Which settings share a compile: a float field of the configs is **vmapped** (one compiled
evaluation for all its values) when the actor computes with it only as array data — the cost
weights (carried as arrays for this), the radius, the margins, α, the lead. That is probed, not
listed: the field is replaced by a tracer and one actor step traced (:func:`vmappable`); a field the
code turns into a Python number or shape (``mpc.dt`` into how many control steps a plan lasts) stays
**static**, like the integers (horizon, iteration counts), the shapes and ``no_plan``. Every distinct
static combination is a group, compiled once. ``method`` and ``predictor`` are
:class:`~mpchgg_jax.eval.policies.MPCMode` data, vmapped too.

    settings = grid_settings(parse_grid(["mpc.w_slack=100,1000", "mpc.horizon=8,12"]))
    groups = plan(base_actor, settings, env, planner)   # validated, before any compile
    for g in groups:
        ev = make_group_eval(env, planner, g, num_episodes=32)
        arrays = ev(jax.random.key(0))                  # (S_g, E, T) flags, one call
        rows = summarise_group(arrays, (0, 1, 2), env.spec.control_dt)

The library never reads argv or writes files; ``mpchgg eval-sweep`` is the CLI.

The vmapped fields reach the actor by a copy of its frozen config whose field holds the traced
value (:func:`with_values`): the actor's public API takes configs, not weight arrays, and is not
ours to change here. The copy is never hashed or compared (nothing here jits on a static config).
"""

from __future__ import annotations

import copy
import dataclasses
import json
import math
import time
import typing
from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax import mpc
from mpchgg_jax.eval import policies as P
from mpchgg_jax.eval import scoring as E
from mpchgg_jax.sweeps.spec import SweepSpecError, convert_value, grid_settings
from mpchgg_jax.sweeps.spec import parse_grid as _parse_grid

__all__ = ["MODE_KEYS", "EvalGroup", "GroupArrays", "SweepSpecError", "parse_value", "parse_grid", "grid_settings",
           "vmappable", "plan", "with_values", "make_group_eval", "summarise_group", "step_latency",
           "format_table"]

MODE_KEYS = {"method": ("mpc", "mpc_hgg"), "predictor": P.PREDICTORS}
"""Keys that select the MPC method and predictor (MPCMode data: vmapped)."""
STATIC_KEYS = {"no_plan": P.NO_PLAN_RULES}
"""Keys that are Python choices of the policy (static)."""
DERIVED = {"mpc.margin_scale": float}
"""Sweep-only knobs: ``mpc.margin_scale`` multiplies every obstacle's (mx, my, mz) margins."""
_UNSWEPT = {"mpc": {"shapes", "planar", "workspace_low", "workspace_high", "margins"}, "actor": {"mpc", "control_dt"}}
"""Fields not swept: the task fixes them (shapes, planar, workspace, the clock), or a derived key
stands in (margins)."""


# Keys and values ------------------------------------------------------------------------------

def _field_type(key: str):
    if key in MODE_KEYS or key in STATIC_KEYS:
        return typing.Literal[(MODE_KEYS | STATIC_KEYS)[key]]
    if key in DERIVED:
        return DERIVED[key]
    head, _, name = key.partition(".")
    owner = {"mpc": mpc.MPCConfig, "actor": mpc.ActorConfig}.get(head)
    if owner is None or not name or "." in name:
        raise SweepSpecError(f"unknown evaluation sweep key {key!r}: use mpc.<MPCConfig field>, "
                             f"actor.<ActorConfig field>, mpc.margin_scale, method, predictor or no_plan")
    hints = typing.get_type_hints(owner)
    if name not in hints or name in _UNSWEPT[head]:
        fields = sorted(f.name for f in dataclasses.fields(owner) if f.name not in _UNSWEPT[head])
        raise SweepSpecError(f"unknown evaluation sweep key {key!r}: {owner.__name__} has no sweepable field "
                             f"{name!r} (fields: {fields})")
    return hints[name]


def parse_value(key: str, value: Any):
    """One value of ``key`` with its config type (CLI strings converted); SweepSpecError names the key."""
    return convert_value(key, _field_type(key), value)


def parse_grid(specs: list[str]) -> dict[str, list]:
    """``["mpc.w_slack=100,1000", "mpc.horizon=8,12"]`` -> ``{key: [typed values]}``."""
    return _parse_grid(specs, parse_value)


# Configs with traced fields -------------------------------------------------------------------

def with_values(actor: mpc.ActorConfig, values: dict[str, Any]) -> mpc.ActorConfig:
    """A copy of ``actor`` with ``mpc.*`` / ``actor.*`` fields set to ``values`` (arrays or tracers).

    No validation (the concrete values were validated by :func:`plan`); ``mpc.margin_scale``
    scales the margins of ``actor.mpc``.
    """
    m = copy.copy(actor.mpc)
    a = copy.copy(actor)
    for key, v in values.items():
        head, _, name = key.partition(".")
        if key == "mpc.margin_scale":
            object.__setattr__(m, "margins", jnp.asarray(actor.mpc.margins, jnp.float32) * v)
        elif head == "mpc":
            object.__setattr__(m, name, v)
        elif head == "actor":
            object.__setattr__(a, name, v)
        else:
            raise SweepSpecError(f"{key!r} is not a config field")
    object.__setattr__(a, "mpc", m)
    return a


def vmappable(key: str, env, actor: mpc.ActorConfig, planner=None) -> tuple[bool, str]:
    """Whether the actor computes with ``key`` only as data, and why not: one MPC-family step of a
    reset ``env`` traced (abstractly) with the field as a tracer.

    Integer, tuple and choice keys are static without probing; a float is vmappable unless tracing
    raises (a Python ``float()``/``round()``/``if`` of it, or a shape built from it).
    """
    if key in MODE_KEYS:
        return True, ""
    if key in STATIC_KEYS or _field_type(key) is not float:
        return False, "not a float"

    def step(v):
        pol = P.make_mpc_family(env.spec, planner=planner, control_dt=actor.control_dt,
                                actor_config=with_values(actor, {key: v}))
        return pol.step(pol.init(), env.reset(jax.random.key(0)))[0]

    try:
        jax.eval_shape(step, jax.ShapeDtypeStruct((), jnp.float32))
    except Exception as e:  # noqa: BLE001  (any failure to trace it as data makes it static)
        return False, f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    return True, ""


# Groups -----------------------------------------------------------------------------------------

@dataclasses.dataclass(frozen=True)
class EvalGroup:
    """Settings that share one compiled evaluation: static keys equal, vmapped keys as data."""

    static: dict  # the static keys of the group
    actor: mpc.ActorConfig  # base + static keys (validated; no_plan included)
    vmapped: tuple[str, ...]  # the keys carried as data (mode keys included)
    settings: tuple[int, ...]  # indices into the sweep's settings
    values: dict  # vmapped key -> (S_g,) values (floats; mode keys as strings)

    def arrays(self) -> tuple[dict, P.MPCMode]:
        """The per-setting data: ({field key: (S_g,) f32}, MPCMode of (S_g,) bools)."""
        vals = {k: jnp.asarray(v, jnp.float32) for k, v in self.values.items() if k not in MODE_KEYS}
        n = len(self.settings)
        methods = self.values.get("method", [self.static.get("method", "mpc_hgg")] * n)
        preds = self.values.get("predictor", [self.static.get("predictor", "true")] * n)
        mode = P.MPCMode(use_planner=jnp.asarray([m == "mpc_hgg" for m in methods]),
                         constant_velocity=jnp.asarray([p == "constant_velocity" for p in preds]))
        return vals, mode


def _configs(base: mpc.ActorConfig, setting: dict) -> mpc.ActorConfig:
    """The validated actor config of one setting (SweepSpecError naming it)."""
    mpc_kw, actor_kw = {}, {}
    for k, v in setting.items():
        parse_value(k, v)  # unknown key / wrong type
        head, _, name = k.partition(".")
        if k == "mpc.margin_scale":
            if not (v >= 0 and math.isfinite(v)):
                raise SweepSpecError(f"setting {setting}: mpc.margin_scale must be finite and >= 0, got {v!r}")
            mpc_kw["margins"] = tuple(tuple(x * v for x in m) for m in base.mpc.margins)
        elif head == "mpc":
            mpc_kw[name] = v
        elif head == "actor":
            actor_kw[name] = v
        elif k == "no_plan":
            actor_kw["no_plan"] = v
    try:
        m = base.mpc.replace(**mpc_kw)
        return dataclasses.replace(base, mpc=m, **actor_kw)
    except ValueError as e:
        raise SweepSpecError(f"setting {setting}: {e}") from None


def plan(base: mpc.ActorConfig, settings: list[dict], env, planner=None, *,
         vmap: bool = True, log: Callable[[str], None] = lambda s: None) -> list[EvalGroup]:
    """Validate every setting (before any compile) and group them by their static keys.

    ``vmap=False`` makes every key static (one compile per setting: the reference the vmapped
    groups are tested against). A probed key that cannot be vmapped is logged and made static.
    """
    if not settings:
        raise SweepSpecError("the sweep has no settings")
    for s in settings:
        _configs(base, s)  # unknown key, wrong type, invalid value: SweepSpecError naming it
    keys = sorted({k for s in settings for k in s})
    if any(set(s) != set(settings[0]) for s in settings):
        raise SweepSpecError(f"every setting must give the same keys, got {sorted(map(sorted, settings))}")
    data = []
    for k in keys:
        ok, why = vmappable(k, env, base, planner) if vmap else (False, "")
        if vmap and not ok and k not in STATIC_KEYS and _field_type(k) is float:
            log(f"{k}: static (one compile per value): tracing it as data fails with {why}")
        if ok:
            data.append(k)
    groups: dict[str, list[int]] = {}
    for i, s in enumerate(settings):
        static = {k: v for k, v in s.items() if k not in data}
        groups.setdefault(json.dumps(static, sort_keys=True), []).append(i)
    out = []
    for tag, idx in groups.items():
        static = json.loads(tag)
        out.append(EvalGroup(static=static, actor=_configs(base, static), vmapped=tuple(data), settings=tuple(idx),
                             values={k: [settings[i][k] for i in idx] for k in data}))
    for g in out:  # each vmapped value is validated on its group's config too (e.g. plan_index < horizon)
        for i in g.settings:
            _configs(g.actor, {k: settings[i][k] for k in data if k not in MODE_KEYS})
    return out


# Evaluation --------------------------------------------------------------------------------------

class GroupArrays(NamedTuple):
    """Per setting of a group, the per-step flags of its episodes (leading axis S_g)."""

    collision: jax.Array  # (S, E, T) bool
    success: jax.Array  # (S, E, T) bool
    feasible: jax.Array  # (S, E, T) bool
    fallback: jax.Array  # (S, E, T) bool
    decelerate: jax.Array  # (S, E, T) bool
    nonfinite: jax.Array  # (S, E, T) bool
    final_distance: jax.Array  # (S, E) f32: ‖achieved − goal‖ after the last step, m
    nonfinite_physics: jax.Array  # (S, E, T) bool: the physics broke down in the step


def make_group_eval(env, planner, group: EvalGroup, num_episodes: int,
                    num_steps: int | None = None) -> Callable[[jax.Array], GroupArrays]:
    """``ev(key) -> GroupArrays``: every setting of ``group`` over the same E episodes, one jitted vmap.

    ``env`` must be the MPC methods' env (position mode, on the MPC clock: ``make_eval_env``).
    Without a planner every setting must be method 'mpc'.
    """
    vals, mode = group.arrays()
    if planner is None and bool(jnp.any(mode.use_planner)):
        raise SweepSpecError("method 'mpc_hgg' needs a planner")

    def one(values, mode, key):
        actor = with_values(group.actor, values)
        policy = P.make_mpc_family(env.spec, planner=planner, control_dt=env.spec.control_dt,
                                   actor_config=actor)
        rec = P.make_episode_runner(env, policy, num_episodes, num_steps)(key, mode)
        return GroupArrays(collision=rec.collision, success=rec.success, feasible=rec.feasible,
                           fallback=rec.fallback, decelerate=rec.decelerate, nonfinite=rec.nonfinite,
                           final_distance=jnp.linalg.norm(rec.achieved[:, -1] - rec.goal, axis=-1),
                           nonfinite_physics=rec.nonfinite_physics)

    batched = jax.jit(jax.vmap(one, in_axes=(0, 0, None)))

    def ev(key: jax.Array) -> GroupArrays:
        return batched(vals, mode, key)

    ev.lower = lambda key: batched.lower(vals, mode, key)
    ev.inputs = (vals, mode)
    return ev


def summarise_group(arrays: GroupArrays, tolerances=(0, 1, 2), control_dt: float = 1.0) -> list[dict[str, float]]:
    """Per setting, :func:`mpchgg_jax.eval.scoring.summarise_record` of its episodes."""
    host = jax.device_get(arrays)
    out = []
    for s in range(host.collision.shape[0]):
        rec = GroupArrays(*(np.asarray(x[s]) for x in host))
        out.append(E.summarise_record(rec, tolerances, control_dt, uses_mpc=True)
                   | {"final_distance": float(np.mean(rec.final_distance))})
    return out


def step_latency(env, planner, group: EvalGroup, *, steps: int = 100, seed: int = 0) -> dict[str, float]:
    """Median and p90 wall time (ms) of one jitted batch-1 MPC-family step at the group's base config.

    The vmapped keys do not change the work (fixed iteration counts), so one number per group; the
    env is stepped between timed calls so warm starts and fallbacks are those of a real episode.
    """
    vals, mode = group.arrays()
    actor = with_values(group.actor, {k: v[0] for k, v in vals.items()})
    policy = P.make_mpc_family(env.spec, planner=planner, control_dt=env.spec.control_dt, actor_config=actor)
    mode0 = jax.tree.map(lambda x: x[0], mode)
    step, env_step, reset = jax.jit(policy.step), jax.jit(env.step), jax.jit(env.reset)
    key = jax.random.key(seed)
    state, carry = reset(key), policy.init(mode0)
    jax.block_until_ready(step(carry, state))
    times = []
    for i in range(steps):
        if int(state.step) >= env.spec.episode_steps:
            state, carry = reset(jax.random.fold_in(key, i)), policy.init(mode0)
        t = time.perf_counter()
        action, carry, _ = step(carry, state)
        jax.block_until_ready((action, carry))
        times.append(time.perf_counter() - t)
        state = env_step(state, action)
    ms = np.asarray(times) * 1e3
    return {"step_ms": float(np.median(ms)), "step_ms_p90": float(np.percentile(ms, 90))}


def format_table(rows: list[dict], tolerances=(0, 1, 2)) -> str:
    """A markdown table, one line per setting: success@N, collision events / episode, infeasible rate,
    step latency (mean ± std over runs where there are several)."""
    keys = sorted({k for r in rows for k in r["overrides"]})

    def pm(r, k, fmt="{:.3f}"):
        m, s = r["mean"].get(k), r["std"].get(k)
        if m is None or not math.isfinite(m):
            return "—"
        return fmt.format(m) + (f" ± {fmt.format(s)}" if r["runs"] > 1 else "")

    head = (["#"] + keys + [f"success N={n}" for n in tolerances]
            + ["collision events / ep", "MPC infeasible steps", "step ms (batch 1)", "group"])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        if r.get("error"):
            cells = [str(r["setting"])] + [str(r["overrides"].get(k, "")) for k in keys] + \
                    ["failed"] * (len(tolerances) + 2) + ["—", str(r["group"])]
        else:
            lat = r.get("latency", {}).get("step_ms")
            cells = ([str(r["setting"])] + [str(r["overrides"].get(k, "")) for k in keys]
                     + [pm(r, f"success@{n}") for n in tolerances]
                     + [pm(r, "collision_events", "{:.2f}"), pm(r, "mpc_infeasible")]
                     + ["—" if lat is None else f"{lat:.2f}", str(r["group"])])
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)
