"""Physics backends behind one function: advance a control step's substeps.

The environment never touches engine internals except through :class:`Physics`:

    data = physics.init(qpos, qvel, mocap_pos)
    data, collided = physics.step(data, ctrl, mocap_seq)   # mocap_seq: (S, nmocap, 3)
    physics.qpos(data), physics.qvel(data), physics.time(data)

so a second backend (batched C MuJoCo for CPUs) slots in without touching observations, rewards
or obstacles. ``collided`` (S,) bool says, for each substep, whether an obstacle geom had a
penetrating contact (dist < 0) with anything; obstacles are written as mocap poses before each
substep, so contacts are evaluated against the obstacle's pose at that substep's time.
"""

from __future__ import annotations

from typing import Any, Protocol

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx


class Physics(Protocol):
    def init(self, qpos: jax.Array, qvel: jax.Array, mocap_pos: jax.Array) -> Any: ...
    def step(self, data: Any, ctrl: jax.Array, mocap_seq: jax.Array) -> tuple[Any, jax.Array]: ...
    def qpos(self, data: Any) -> jax.Array: ...
    def qvel(self, data: Any) -> jax.Array: ...
    def time(self, data: Any) -> jax.Array: ...


def obstacle_geom_ids(model: mujoco.MjModel, names) -> np.ndarray:
    return np.asarray([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names], np.int32)


class MjxPhysics:
    """MuJoCo MJX, JAX implementation (differentiable; Warp is not used)."""

    def __init__(self, model: mujoco.MjModel, obstacle_geoms):
        self.mj_model = model
        self.model = mjx.put_model(model, impl="jax")
        self._obstacle_ids = jnp.asarray(obstacle_geom_ids(model, obstacle_geoms))

    def init(self, qpos, qvel, mocap_pos):
        d = mjx.make_data(self.model, impl="jax")
        d = d.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos)
        return mjx.forward(self.model, d)

    def _collided(self, d) -> jax.Array:
        if self._obstacle_ids.size == 0:
            return jnp.zeros((), bool)
        c = d._impl.contact
        involved = jnp.isin(c.geom1, self._obstacle_ids) | jnp.isin(c.geom2, self._obstacle_ids)
        return jnp.any(involved & (c.dist < 0))

    def step(self, data, ctrl, mocap_seq):
        data = data.replace(ctrl=ctrl)

        def substep(d, mocap):
            d = mjx.step(self.model, d.replace(mocap_pos=mocap))
            return d, self._collided(d)

        return jax.lax.scan(substep, data, mocap_seq)

    def qpos(self, data):
        return data.qpos

    def qvel(self, data):
        return data.qvel

    def time(self, data):
        return data.time
