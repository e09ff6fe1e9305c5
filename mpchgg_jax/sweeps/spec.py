"""The sweep-spec parser, one for every sweep: keys (dotted config fields, ``env.<TaskSpec field>``)
and their values typed by the configs, grids, random-search spaces and their draws. The evaluation
sweeps (:mod:`mpchgg_jax.sweeps.evaluation`) parse with it too, with their own value types.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import types
import typing
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from mpchgg_jax.envs.tasks import TaskSpec
from mpchgg_jax.rl.config import DDPGConfig, ReplayConfig, TrainConfig

VMAPPED = frozenset({"ddpg.actor_lr", "ddpg.critic_lr", "ddpg.gamma", "ddpg.polyak", "ddpg.polyak_span",
                     "ddpg.eta", "ddpg.action_l2", "ddpg.noise_std", "ddpg.random_eps"})
"""Keys whose values are per-run data inside one compiled group."""

_SECTIONS = {"ddpg": DDPGConfig, "replay": ReplayConfig, "env": TaskSpec}
_SCHEDULE_ONLY = {"checkpoint_every"}  # host-loop settings that a sweep run does not use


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
