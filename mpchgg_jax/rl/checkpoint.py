"""Full checkpoints (orbax) and the small policy-only export.

A checkpoint is the whole :class:`~mpchgg_jax.rl.train.TrainState` — actor, critic, targets, Adam
states, normalisers, the replay buffer, the RNG keys and the counters — plus a JSON fingerprint of
everything the run depends on: every field of the learner config but the schedule ones that may
change on resume (:data:`RESUMABLE`), the goal hook's settings (HGG's), the env, its physics
engine as resolved, the sizes, and the caller's own settings (``mpchgg train``'s task, seed, ...).
Restoring into a different setting, or from a damaged or non-finite checkpoint, raises
:class:`CheckpointError` with the reason (each changed setting named, old → new). Saves are
synchronous: the training cycle donates its state, so an asynchronous save could read buffers the
next cycle has already overwritten. A save that fails (a full disk) leaves the earlier
checkpoints as they were.

The policy export is a folder with ``policy.msgpack`` (actor + normalisers, flax serialisation)
and ``policy.json`` (format, sizes, the learner config, free metadata such as the task, the
storage ``dtype`` of the actor's weights and the SHA-256 of ``policy.msgpack``). An export may
store the actor's weights in float16 (half the size; :func:`convert_policy`); the loader casts
them to float32, so a policy always acts in float32. The normalisers stay float32 in every export:
their counts pass float16's largest value (65504) within a few cycles. Both files are replaced
atomically, the weights first; the
loader checks the hash, so a reader never pairs weights with another export's metadata (after a
crash between the two replacements it takes the new metadata from ``policy.json.tmp``).
"""

from __future__ import annotations

import hashlib
import json
import os
from pathlib import Path
from typing import Any, NamedTuple

import chex
import flax.serialization
import jax
import jax.numpy as jnp
import numpy as np
import orbax.checkpoint as ocp

from mpchgg_jax.rl.config import config_to_dict
from mpchgg_jax.rl.ddpg import DDPGConfig, Policy, make_ddpg
from mpchgg_jax.rl.logs import read_json_object

POLICY_FORMAT = "mpchgg_jax.policy/1"
POLICY_DTYPES = ("float32", "float16")
"""Storage dtypes of a policy export's actor weights (policy.json's ``dtype``; absent: float32)."""
CHECKPOINT_FORMAT = "mpchgg_jax.train_state/2"
RESUMABLE = ("num_cycles", "eval_every", "eval_episodes", "checkpoint_every")
"""TrainConfig fields that may change between a run and its resumption (the schedule: they never
enter the state or the compiled cycle); :func:`mpchgg_jax.rl.train.train` records each change."""

NOT_FINGERPRINTED = ("log",)
"""TrainConfig fields outside the fingerprint besides :data:`RESUMABLE`: how a run is logged
(e.g. Weights & Biases on or off), which a resumption may change freely."""


class CheckpointError(ValueError):
    """A checkpoint that is missing, damaged, non-finite or made for another setting."""


class CheckpointDamaged(CheckpointError):
    """A training checkpoint that is there but unusable (unreadable, non-finite, impossible values),
    unlike one made for another setting: an older checkpoint of the same run may still be good."""


@jax.jit
def _finite_leaves(tree):
    return jax.tree.map(lambda x: jnp.all(jnp.isfinite(x)) if jnp.issubdtype(x.dtype, jnp.floating)
                        else jnp.ones((), bool), tree)


def _finite(tree) -> list[str]:
    """Paths of floating leaves holding NaN/inf (one compiled check per tree structure, on device)."""
    flags = jax.device_get(_finite_leaves(tree))
    return [jax.tree_util.keystr(path) for path, ok in jax.tree_util.tree_flatten_with_path(flags)[0] if not ok]


def _check_values(tree, what: str, error: type[Exception]) -> None:
    """Raise ``error`` naming ``what`` when ``tree`` (a training state or a policy) holds NaN/inf
    or negative normaliser statistics: values no training writes."""
    bad = _finite(tree)
    if bad:
        raise error(f"{what} holds non-finite values in {bad[:5]}")
    bad = _bad_statistics(tree)
    if bad:
        raise error(f"{what} holds negative normaliser statistics in {bad[:5]}")


def _bad_statistics(tree) -> list[str]:
    """Paths of running normalisers whose count or M2 is negative: NaN after the square root, so the
    whole policy acts with NaN, yet finite (a damaged or hand-edited file; updates never make them)."""
    from mpchgg_jax.rl.normaliser import NormaliserState
    is_norm = lambda x: isinstance(x, NormaliserState)
    leaves = jax.tree_util.tree_flatten_with_path(tree, is_leaf=is_norm)[0]
    norms = [(path, x) for path, x in leaves if is_norm(x)]
    flags = jax.device_get([jnp.all(x.count >= 0) & jnp.all(x.m2 >= 0) for _, x in norms])
    return [jax.tree_util.keystr(path) for (path, _), ok in zip(norms, flags) if not ok]


def _fsync_dir(directory: Path) -> None:
    try:
        fd = os.open(directory, os.O_RDONLY)
    except OSError:  # a platform without directory handles
        return
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def _write_synced(path: Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())


def write_atomic(path: str | Path, data: bytes | str) -> Path:
    """Write ``data`` to ``path`` so that a reader (or a crash) sees the old file or the whole new
    one, never a part: a temporary file in the same folder, fsync, ``os.replace``, fsync of the
    folder. A failed write (a full disk) leaves the old file and removes the temporary one."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        _write_synced(tmp, data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    _fsync_dir(path.parent)
    return path


def env_name(env) -> str:
    """The task name of an env with the env API of mpchgg_jax.envs.env."""
    spec = getattr(env, "spec", None)
    return getattr(spec, "name", None) or getattr(env, "name", type(env).__name__)


def physics_name(env) -> str:
    """The physics engine an env steps with, as resolved ('native' or 'mjx' for the MuJoCo env,
    whose 'auto' depends on the machine; 'jax' for an env without one, such as the point env)."""
    return str(getattr(env, "physics_name", None) or "jax")


def fingerprint(trainer, settings: dict | None = None) -> dict:
    """What a checkpoint of ``trainer`` must match to be resumed: every TrainConfig field but the
    :data:`RESUMABLE` and :data:`NOT_FINGERPRINTED` ones, the goal hook's settings, the env, its
    resolved physics engine, the sizes, and ``settings`` (the caller's own: e.g. `mpchgg train`'s
    task and seed)."""
    cfg = config_to_dict(trainer.cfg)
    for k in RESUMABLE + NOT_FINGERPRINTED:
        cfg.pop(k, None)
    env = trainer.env
    # Through JSON, so that tuples compare equal to the lists a restored fingerprint holds.
    return json.loads(json.dumps({"format": CHECKPOINT_FORMAT, "env": env_name(env), "physics": physics_name(env),
            "observation_size": int(env.observation_size), "goal_size": int(env.goal_size),
            "action_size": int(env.action_size), "episode_steps": trainer.episode_steps,
            "capacity_episodes": trainer.capacity_episodes, "train": cfg,
            "goals": getattr(trainer, "goal_settings", None), "settings": dict(settings or {})}, default=str))


def _diff(a, b, prefix="") -> list[str]:
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            out += _diff(a.get(k), b.get(k), f"{prefix}{k}.")
        return out
    return [] if a == b else [f"{prefix[:-1]}: {a!r} → {b!r}"]


class CheckpointStore:
    """The checkpoints of one run folder (the two latest are kept); ``settings``: the caller's own
    settings, part of the fingerprint (see :func:`fingerprint`)."""

    def __init__(self, directory: str | Path, trainer, max_to_keep: int = 2, settings: dict | None = None):
        self.directory = Path(directory).absolute()
        self.trainer = trainer
        self.settings = dict(settings or {})
        options = ocp.CheckpointManagerOptions(max_to_keep=max_to_keep, create=True,
                                               enable_async_checkpointing=False)
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def save(self, state) -> int:
        """Save ``state`` under its cycle number; refuses non-finite states."""
        bad = _finite(state)
        if bad:
            raise CheckpointError(f"refusing to save a state with non-finite values in {bad[:5]}")
        step = int(state.cycle)
        try:
            self.manager.save(step, args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(fingerprint(self.trainer, self.settings))),
                force=True)
            self.manager.wait_until_finished()
        except Exception as e:  # a full disk, a quota, an I/O error: orbax raises many kinds
            # Orbax writes into a temporary folder and renames it when complete: the earlier
            # checkpoints are untouched. Forget the failed step so that nothing reads it.
            try:
                self.manager.reload()
            except Exception:  # noqa: BLE001  (the save's error is the one to report)
                pass
            kept = [s for s in self.steps() if s != step]
            raise CheckpointError(f"saving the checkpoint of cycle {step} in {self.directory} failed "
                                  f"({type(e).__name__}: {e}); the earlier checkpoints (cycles {kept}) are kept: "
                                  "free space and resume") from e
        return step

    def restore(self, step: int | None = None):
        """The state saved at ``step`` (default: the latest), checked against the trainer."""
        steps = self.steps()
        if not steps:
            raise CheckpointError(f"no checkpoint in {self.directory}")
        step = steps[-1] if step is None else step
        if step not in steps:
            raise CheckpointError(f"no checkpoint for cycle {step} in {self.directory}; have {steps}")
        where = self.directory / str(step)
        try:
            meta = self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))["meta"]
        except Exception as e:  # orbax raises many kinds; the caller needs one
            raise CheckpointDamaged(f"checkpoint {where} is damaged (metadata unreadable): {e}") from e
        fmt = meta.get("format") if isinstance(meta, dict) else None
        if isinstance(fmt, str) and fmt.startswith("mpchgg_jax.train_state/") and fmt != CHECKPOINT_FORMAT:
            raise CheckpointError(f"checkpoint {where} has format {fmt!r}, written by another version of "
                                  f"mpchgg_jax; this one reads {CHECKPOINT_FORMAT!r}: resume it with that version, "
                                  "or start a new run")
        if fmt != CHECKPOINT_FORMAT:
            raise CheckpointDamaged(f"checkpoint {where} is not a {CHECKPOINT_FORMAT} checkpoint")
        diff = _diff(meta, fingerprint(self.trainer, self.settings))
        if diff:
            raise CheckpointError(f"checkpoint {where} was made for another setting; changed (checkpoint → now): "
                                  + "; ".join(diff))
        target = jax.eval_shape(self.trainer.init, jax.random.PRNGKey(0))
        mesh = getattr(self.trainer, "mesh", None)
        if mesh is not None:  # read back split as the trainer splits it (each process its own part)
            from mpchgg_jax.runtime.sharding import state_shardings
            target = jax.tree.map(lambda x, sh: jax.ShapeDtypeStruct(x.shape, x.dtype, sharding=sh),
                                  target, state_shardings(target, mesh))
        try:
            state = self.manager.restore(step, args=ocp.args.Composite(state=ocp.args.StandardRestore(target)))["state"]
        except Exception as e:
            raise CheckpointDamaged(f"checkpoint {where} is damaged (state unreadable): {e}") from e
        shapes = jax.tree.map(lambda x: (x.shape, x.dtype), state)
        if shapes != jax.tree.map(lambda x: (x.shape, x.dtype), target):
            raise CheckpointDamaged(f"checkpoint {where} holds arrays of other shapes than this setting")
        _check_values(state, f"checkpoint {where}", CheckpointDamaged)
        if mesh is not None:  # placed as a fresh state from the trainer's jitted init is
            return state
        # Orbax hands back arrays committed to a device, fresh states are uncommitted: jit keys its
        # cache on that, so without this the first cycle after a resume would compile again.
        return jax.tree.map(lambda x: jnp.asarray(np.asarray(x)), state)

    def restore_latest(self):
        """The latest state; when that one is refused, the error names the older cycles and how
        to resume from one of them (move the refused one out of the way)."""
        try:
            return self.restore(None)
        except CheckpointDamaged as e:
            steps = self.steps()
            if len(steps) < 2:
                raise
            raise CheckpointDamaged(f"{e}. Older checkpoints: cycles {steps[:-1]}; to resume from cycle "
                                    f"{steps[-2]}, move {self.directory / str(steps[-1])} out of the way") from e

    def close(self) -> None:
        self.manager.close()


# Policy export ---------------------------------------------------------------------------------

class LoadedPolicy(NamedTuple):
    policy: Policy
    config: DDPGConfig
    info: dict  # policy.json
    ddpg: Any  # the DDPG functions (policy_action, act)
    jit_action: Any  # jit(ddpg.policy_action)

    def action(self, obs: jax.Array, goal: jax.Array) -> jax.Array:
        """Deterministic π(o, g), (..., obs), (..., 3) -> (..., A) in [-1, 1]. AssertionError (chex's,
        naming the shapes) for an observation or goal of another size than the export's."""
        chex.assert_shape(obs, (..., int(self.info["observation_size"])))
        chex.assert_shape(goal, obs.shape[:-1] + (int(self.info["goal_size"]),))
        return self.jit_action(self.policy, obs, goal)


def _check_dtype(dtype: str) -> str:
    if dtype not in POLICY_DTYPES:
        raise CheckpointError(f"policy export dtype must be one of {POLICY_DTYPES}, got {dtype!r}")
    return dtype


def _actor_as(policy: Policy, dtype) -> Policy:
    """``policy`` with the actor's floating weights in ``dtype`` (the normalisers as they are)."""
    cast = lambda x: x.astype(dtype) if jnp.issubdtype(x.dtype, jnp.floating) else x
    return policy.replace(actor=jax.tree.map(cast, policy.actor))


def _write_export(directory: Path, policy: Policy, info: dict, dtype: str) -> Path:
    directory.mkdir(parents=True, exist_ok=True)
    info = {**info, "dtype": _check_dtype(dtype)}
    host = jax.device_get(policy)
    blob = flax.serialization.to_bytes(_actor_as(host, np.dtype(dtype)) if dtype != "float32" else host)
    info["weights_sha256"] = hashlib.sha256(blob).hexdigest()
    # The new metadata lands in policy.json.tmp first (synced), then the weights replace the old
    # ones, then the metadata does: a crash at any point leaves either the old pair, or the new
    # weights with their metadata in policy.json.tmp, which load_policy recognises by the hash.
    meta_tmp = directory / "policy.json.tmp"
    try:
        _write_synced(meta_tmp, json.dumps(info, indent=2).encode())
        write_atomic(directory / "policy.msgpack", blob)
    except BaseException:  # the old pair is intact
        meta_tmp.unlink(missing_ok=True)
        raise
    # From here on policy.json.tmp is the metadata of the weights in place: kept if this fails.
    os.replace(meta_tmp, directory / "policy.json")
    _fsync_dir(directory)
    return directory


def export_policy(directory: str | Path, policy: Policy, trainer, meta: dict | None = None, *,
                  dtype: str = "float32") -> Path:
    """Write the actor + normalisers and their config to ``directory`` (replacing an earlier export);
    ``dtype``: the storage dtype of the actor's weights (:data:`POLICY_DTYPES`)."""
    env = trainer.env
    info = {"format": POLICY_FORMAT, "observation_size": int(env.observation_size),
            "goal_size": int(env.goal_size), "action_size": int(env.action_size),
            "ddpg": config_to_dict(trainer.cfg.ddpg), "meta": meta or {}}
    return _write_export(Path(directory), policy, info, dtype)


def convert_policy(source: str | Path, directory: str | Path, dtype: str = "float16") -> Path:
    """Write the policy export ``source`` again into ``directory`` with the actor's weights stored in
    ``dtype`` (sizes, learner config and metadata kept; the hash is that of the new weights file).
    float16 halves the export; it rounds each weight to 11 significant bits, so evaluate the
    converted planner before relying on it."""
    loaded = load_policy(source)
    info = {k: v for k, v in loaded.info.items() if k not in ("weights_sha256", "dtype")}
    return _write_export(Path(directory), loaded.policy, info, dtype)


def load_policy(directory: str | Path) -> LoadedPolicy:
    """Read a policy export; a damaged, mismatched or non-finite one raises CheckpointError."""
    directory = Path(directory)
    try:
        info = json.loads((directory / "policy.json").read_text())
        blob = (directory / "policy.msgpack").read_bytes()
    except (OSError, json.JSONDecodeError) as e:
        raise CheckpointError(f"policy export {directory} is missing or damaged: {e}") from e
    digest = hashlib.sha256(blob).hexdigest()
    if not (isinstance(info, dict) and info.get("weights_sha256") == digest):
        # An export interrupted between its two replacements: the new weights are in place, their
        # metadata still in policy.json.tmp.
        pending = read_json_object(directory / "policy.json.tmp")
        if pending is not None and pending.get("weights_sha256") == digest:
            info = pending
        elif isinstance(info, dict) and "weights_sha256" in info:
            raise CheckpointError(f"policy export {directory}: policy.msgpack (SHA-256 {digest[:12]}…) is not the "
                                  f"one policy.json describes ({str(info['weights_sha256'])[:12]}…): the export "
                                  "was replaced while being read, or is damaged")
        # else: an export written before exports recorded the hash, taken as it is
    if not isinstance(info, dict) or info.get("format") != POLICY_FORMAT:
        got = info.get("format") if isinstance(info, dict) else type(info).__name__
        raise CheckpointError(f"{directory} is not a {POLICY_FORMAT} export (format {got!r})")
    try:
        ddpg_cfg = dict(info["ddpg"])
        ddpg_cfg["hidden"] = tuple(ddpg_cfg["hidden"])
        cfg = DDPGConfig(**ddpg_cfg)
        sizes = [int(info[k]) for k in ("observation_size", "goal_size", "action_size")]
    except (KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"policy export {directory}: policy.json lacks or mangles its settings "
                              f"({type(e).__name__}: {e})") from e
    stored = info.get("dtype", "float32")
    if stored not in POLICY_DTYPES:
        raise CheckpointError(f"policy export {directory}: policy.json's dtype {stored!r} is not one of "
                              f"{POLICY_DTYPES}")
    ddpg = make_ddpg(cfg, *sizes)
    template = jax.eval_shape(lambda: ddpg.init(jax.random.PRNGKey(0)).policy)
    template = _actor_as(jax.tree.map(lambda x: np.zeros(x.shape, x.dtype), template), np.dtype(stored))
    try:
        policy = flax.serialization.from_bytes(template, blob)
    except Exception as e:
        raise CheckpointError(f"policy export {directory} is damaged or does not match its config: {e}") from e
    layout = lambda tree: jax.tree.map(lambda x: (np.shape(x), np.dtype(x.dtype)), tree)
    if layout(policy) != layout(template):
        raise CheckpointError(f"policy export {directory} holds arrays of other shapes or dtypes than its "
                              f"config and dtype ({stored}) say")
    # Acting is float32 whatever the storage: the same program as a float32 export's.
    policy = _actor_as(policy, np.float32)
    _check_values(policy, f"policy export {directory}", CheckpointError)
    return LoadedPolicy(policy=policy, config=cfg, info=info, ddpg=ddpg, jit_action=jax.jit(ddpg.policy_action))
