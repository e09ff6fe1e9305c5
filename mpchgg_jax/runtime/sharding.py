"""Many devices in one process: data parallelism over a 1-D device mesh (axis ``"data"``).

One run uses every local device: the B envs of a cycle, the episode buffer (its episode axis)
and each learner batch (its N transitions) are split across the mesh; the networks, optimiser
states and normalisers are replicated. The losses are means over the global batch, so XLA's
partitioner computes per-device partial gradients and all-reduces them (mean-reduced
data-parallel gradients) — the same numbers as one device up to summation order.

    mesh = data_mesh()                                   # all local devices
    trainer = make_train(env, cfg, mesh=mesh)            # B, N, N_eval divisible by the device count
    state = trainer.init(key)                            # buffer sharded, agent replicated

    update = sharded_update(ddpg, mesh)                  # one DDPG step on a sharded global batch

On a CPU host, ``XLA_FLAGS=--xla_force_host_platform_device_count=2`` (set before jax is
imported) splits the host into two devices, one per core.
"""

from __future__ import annotations

from typing import Any

import jax
import numpy as np
from jax.sharding import Mesh, NamedSharding
from jax.sharding import PartitionSpec as P

AXIS = "data"


def data_mesh(devices=None) -> Mesh:
    """A 1-D mesh over ``devices`` (default: every local device)."""
    devices = jax.local_devices() if devices is None else list(devices)
    return Mesh(np.asarray(devices), (AXIS,))


def replicated(mesh: Mesh) -> NamedSharding:
    return NamedSharding(mesh, P())


def leading(mesh: Mesh) -> NamedSharding:
    """Split the leading axis across the mesh."""
    return NamedSharding(mesh, P(AXIS))


def _divisible(x, mesh: Mesh) -> bool:
    return getattr(x, "ndim", 0) >= 1 and x.shape[0] % mesh.size == 0


def leading_shardings(tree: Any, mesh: Mesh) -> Any:
    """Per leaf: split the leading axis when it divides by the device count, else replicate."""
    return jax.tree.map(lambda x: leading(mesh) if _divisible(x, mesh) else replicated(mesh), tree)


def constrain_leading(tree: Any, mesh: Mesh) -> Any:
    """Inside jit: ask for ``tree``'s leading axes split across the mesh (where they divide)."""
    return jax.lax.with_sharding_constraint(tree, leading_shardings(tree, mesh))


def constrain_replicated(tree: Any, mesh: Mesh) -> Any:
    return jax.lax.with_sharding_constraint(tree, jax.tree.map(lambda _: replicated(mesh), tree))


def state_shardings(state: Any, mesh: Mesh) -> Any:
    """TrainState shardings: the buffer split along its episode axis, everything else replicated.

    ``state`` may be abstract (``jax.eval_shape``).
    """
    rep = jax.tree.map(lambda _: replicated(mesh), state)
    return rep.replace(buffer=leading_shardings(state.buffer, mesh))


def constrain_state(state: Any, mesh: Mesh) -> Any:
    """Inside jit: pin a TrainState to :func:`state_shardings` (so the donated layout stays put)."""
    return jax.lax.with_sharding_constraint(state, state_shardings(state, mesh))


def shard_batch(tree: Any, mesh: Mesh) -> Any:
    """Place a batch's leading axis across the mesh (host or device arrays)."""
    return jax.device_put(tree, leading_shardings(tree, mesh))


def sharded_update(ddpg, mesh: Mesh):
    """``update(state, batch)`` jitted with the batch split across ``mesh`` and the state replicated."""
    def update(state, batch):
        state = constrain_replicated(state, mesh)
        batch = constrain_leading(batch, mesh)
        new, metrics = ddpg.update(state, batch)
        return constrain_replicated(new, mesh), metrics

    return jax.jit(update)


def check_divisible(mesh: Mesh, **sizes: int) -> None:
    """ValueError naming the first size that does not divide by the device count."""
    for name, n in sizes.items():
        if n % mesh.size:
            raise ValueError(f"{name}={n} must be divisible by the number of devices ({mesh.size}) to shard it")
