"""Physics backends behind one function: advance a control step's substeps.

The environment never touches engine internals except through :class:`Physics`:

    data = physics.init(qpos, qvel, mocap_pos)
    data, collided, bad = physics.step(data, ctrl, mocap_seq)   # mocap_seq: (S, nmocap, 3)
    physics.qpos(data), physics.qvel(data), physics.time(data)

so a second backend (batched C MuJoCo for CPUs) slots in without touching observations, rewards
or obstacles. ``collided`` (S,) bool says, for each substep, whether an obstacle geom had a
penetrating contact (dist < 0) with anything; obstacles are written as mocap poses before each
substep, so contacts are evaluated against the obstacle's pose at that substep's time. ``bad`` ()
bool says that the physics broke down in the step: a non-finite state (MJX), or C MuJoCo's
automatic reset on a non-finite or huge position, velocity or acceleration (native).

MJX's contact cap (``TaskSpec.max_contacts``) keeps the most penetrating contacts of each contact
dimension. The collision flag reads the kept contacts where that cannot lose a collision: when the
cap exceeds the number of candidate contacts of non-obstacle pairs in that dimension, a dropped
penetrating obstacle contact implies a kept one (every kept contact is at least as deep, and not
all of them can come from the other pairs). With a smaller cap, the flag is computed from every
candidate contact of the same state (``mjx.collision`` with the uncapped model), so the cap changes
the dynamics but never hides a collision.
"""

from __future__ import annotations

import copy
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import mujoco
import numpy as np
from mujoco import mjx


class Physics(Protocol):
    def init(self, qpos: jax.Array, qvel: jax.Array, mocap_pos: jax.Array) -> Any: ...
    def step(self, data: Any, ctrl: jax.Array, mocap_seq: jax.Array) -> tuple[Any, jax.Array, jax.Array]: ...
    def qpos(self, data: Any) -> jax.Array: ...
    def qvel(self, data: Any) -> jax.Array: ...
    def time(self, data: Any) -> jax.Array: ...


def obstacle_geom_ids(model: mujoco.MjModel, names) -> np.ndarray:
    return np.asarray([mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names], np.int32)


def _uncapped_check_model(model: mujoco.MjModel, obstacle_ids: np.ndarray):
    """The uncapped MJX model for the collision flag, or None where the capped contacts cannot
    lose a collision (no cap, no obstacles, or a cap above the other pairs' candidate contacts in
    every contact dimension that has obstacle contacts)."""
    cap_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_NUMERIC, "max_contact_points")
    if cap_id < 0 or obstacle_ids.size == 0:
        return None
    adr = int(model.numeric_adr[cap_id])
    cap = int(model.numeric_data[adr])
    if cap < 0:
        return None
    try:  # candidate contacts per (contact dimension, obstacle pair?) from MJX's static grouping
        from mujoco.mjx._src import collision_driver as cd

        counts: dict[tuple[int, bool], int] = {}
        for key, pairs in cd._geom_groups(model).items():
            ncon = cd._COLLISION_FUNC[key.types].ncon
            for g1, g2, _ in pairs:
                k = (int(key.condim), bool(g1 in obstacle_ids or g2 in obstacle_ids))
                counts[k] = counts.get(k, 0) + ncon
        binding = any(cap <= counts.get((d, False), 0) for d, obst in counts if obst)
    except (ImportError, AttributeError, KeyError, TypeError):  # another MJX: always check every candidate
        binding = True
    if not binding:
        return None
    full = copy.deepcopy(model)
    full.numeric_data[adr] = -1
    return mjx.put_model(full, impl="jax")


class MjxPhysics:
    """MuJoCo MJX, JAX implementation (differentiable; Warp is not used)."""

    def __init__(self, model: mujoco.MjModel, obstacle_geoms):
        self.mj_model = model
        self.model = mjx.put_model(model, impl="jax")
        ids = obstacle_geom_ids(model, obstacle_geoms)
        self._obstacle_ids = jnp.asarray(ids)
        self._check_model = _uncapped_check_model(model, ids)

    def init(self, qpos, qvel, mocap_pos):
        d = mjx.make_data(self.model, impl="jax")
        d = d.replace(qpos=qpos, qvel=qvel, mocap_pos=mocap_pos)
        return mjx.forward(self.model, d)

    def _collided(self, d) -> jax.Array:
        if self._obstacle_ids.size == 0:
            return jnp.zeros((), bool)
        # Contacts of d's (pre-integration) pose; with a binding cap, every candidate's.
        c = (d if self._check_model is None else mjx.collision(self._check_model, d))._impl.contact
        involved = jnp.isin(c.geom1, self._obstacle_ids) | jnp.isin(c.geom2, self._obstacle_ids)
        return jnp.any(involved & (c.dist < 0))

    @staticmethod
    def _nonfinite(d) -> jax.Array:
        return ~(jnp.all(jnp.isfinite(d.qpos)) & jnp.all(jnp.isfinite(d.qvel)) & jnp.all(jnp.isfinite(d.qacc)))

    def step(self, data, ctrl, mocap_seq):
        data = data.replace(ctrl=ctrl)

        def substep(d, mocap):
            d = mjx.step(self.model, d.replace(mocap_pos=mocap))
            return d, (self._collided(d), self._nonfinite(d))

        data, (collided, bad) = jax.lax.scan(substep, data, mocap_seq)
        return data, collided, jnp.any(bad)

    def qpos(self, data):
        return data.qpos

    def qvel(self, data):
        return data.qvel

    def time(self, data):
        return data.time
