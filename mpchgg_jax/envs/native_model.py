"""The model of the native physics backend (:mod:`mpchgg_jax.envs.native`).

The env's MJCF compiled again with the sensors ``mujoco.rollout`` has to report, since it returns
only states and sensor data: one contact sensor per obstacle geom (the collision flag) and frame
accelerations of the jointed bodies (the next warm start). This module holds that build
(:func:`build_native_model`), the layout of its state and sensor vectors (:class:`_Layout`), the
checks that it is the env's model (the MJCF is recovered from the last model loaded), and the
rebuild of ``qacc_warmstart`` from the frame accelerations (:class:`_WarmStart`).
"""

from __future__ import annotations

import os
import tempfile

import mujoco
import numpy as np

_FULLPHYSICS = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)


def _same_model(a: mujoco.MjModel, b: mujoco.MjModel) -> bool:
    sizes = ("nq", "nv", "nu", "na", "nbody", "njnt", "ngeom", "nmocap", "npair", "neq", "nsite")
    if any(getattr(a, s) != getattr(b, s) for s in sizes):
        return False
    fields = ("body_pos", "body_quat", "body_mass", "body_inertia", "body_gravcomp", "jnt_type",
              "jnt_axis", "jnt_range", "dof_damping", "dof_armature", "geom_size", "geom_pos",
              "geom_type", "geom_friction", "geom_contype", "geom_conaffinity", "pair_geom1",
              "pair_geom2", "pair_friction", "pair_solref", "pair_solimp", "actuator_gainprm",
              "actuator_biasprm", "actuator_forcerange", "actuator_ctrlrange", "eq_data", "qpos0")
    if not all(np.array_equal(getattr(a, f), getattr(b, f)) for f in fields):
        return False
    oa, ob = a.opt, b.opt
    return all(np.array_equal(getattr(oa, f), getattr(ob, f)) for f in
               ("timestep", "integrator", "cone", "impratio", "iterations", "ls_iterations",
                "tolerance", "gravity", "disableflags", "enableflags", "solver"))


def _mjcf_of(model: mujoco.MjModel) -> str:
    """The MJCF of the most recently loaded model (``mj_saveLastXML``; it writes numbers to about
    16 digits, so the recompiled values can differ from ``model``'s by round-off)."""
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "model.xml")
        mujoco.mj_saveLastXML(path, model)
        with open(path) as f:
            return f.read()


def _adopt_parameters(native: mujoco.MjModel, model: mujoco.MjModel) -> None:
    """Copy every shared model array of ``model`` into ``native`` (which has extra sensors), so
    the two are bit-identical; a difference beyond round-off means a different model."""
    for name in dir(model):
        src = getattr(model, name)
        if name.startswith(("_", "sensor", "name")) or not isinstance(src, np.ndarray):
            continue
        dst = getattr(native, name)
        if dst.shape != src.shape or (src.dtype.kind in "fc" and not np.allclose(dst, src, rtol=1e-6, atol=1e-6)) \
                or (src.dtype.kind not in "fc" and not np.array_equal(dst, src)):
            raise ValueError(f"the MJCF does not describe this model ({name} differs); pass mjcf= "
                             "to NativePhysics (the MJCF is recovered from the last model loaded)")
        dst[...] = src
    for f in ("meaninertia", "meanmass", "meansize", "extent", "center"):
        setattr(native.stat, f, getattr(model.stat, f))


class _Layout:
    """Where things sit in the native model's state and sensor vectors."""

    def __init__(self, m: mujoco.MjModel, obstacle_sensors, lin_sensors, ang_sensors, quat_sensors):
        self.nstate = mujoco.mj_stateSize(m, _FULLPHYSICS)
        self.nq, self.nv = m.nq, m.nv
        # mjSTATE_FULLPHYSICS is ordered time, qpos, qvel, ...
        self.qpos = slice(1, 1 + m.nq)
        self.qvel = slice(1 + m.nq, 1 + m.nq + m.nv)
        adr = lambda name: int(m.sensor(name).adr[0])
        self.contact_found = np.asarray([adr(n) for n in obstacle_sensors], np.int64)
        self.contact_dist = self.contact_found + 1
        self.lin = {b: adr(n) for b, n in lin_sensors.items()}
        self.ang = {b: adr(n) for b, n in ang_sensors.items()}
        self.quat = {b: adr(n) for b, n in quat_sensors.items()}


def _slide_chain(m: mujoco.MjModel, body: int) -> bool:
    """True if every joint from ``body`` up to the world is a slide joint (no rotation)."""
    while body > 0:
        for j in range(m.body_jntadr[body], m.body_jntadr[body] + m.body_jntnum[body]):
            if m.jnt_type[j] != mujoco.mjtJoint.mjJNT_SLIDE:
                return False
        body = m.body_parentid[body]
    return True


def build_native_model(mjcf: str, obstacle_geoms) -> tuple[mujoco.MjModel, _Layout, list | None]:
    """Compile ``mjcf`` with the sensors the native backend reads.

    Returns the model, the layout, and the warm-start plan (None if some joint cannot be rebuilt
    from frame accelerations): a list of ``(kind, body, parent, dofs)`` per jointed body.
    """
    spec = mujoco.MjSpec.from_string(mjcf)
    base = spec.compile()
    fields = mujoco.mjtConDataField
    obstacle_sensors = []
    for g in obstacle_geoms:
        s = spec.add_sensor(name=f"_native_contact_{g}", type=mujoco.mjtSensor.mjSENS_CONTACT,
                            objtype=mujoco.mjtObj.mjOBJ_GEOM, objname=g)
        s.intprm[0] = (1 << int(fields.mjCONDATA_FOUND)) | (1 << int(fields.mjCONDATA_DIST))
        s.intprm[1] = 1  # reduce: minimum distance
        s.intprm[2] = 1  # one slot
        obstacle_sensors.append(s.name)

    plan: list | None = []
    bodies = sorted({int(base.jnt_bodyid[j]) for j in range(base.njnt)})
    for b in bodies:
        joints = list(range(base.body_jntadr[b], base.body_jntadr[b] + base.body_jntnum[b]))
        types = [int(base.jnt_type[j]) for j in joints]
        dofs = [int(base.jnt_dofadr[j]) + k for j in joints
                for k in range(6 if base.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE else 1)]
        parent = int(base.body_parentid[b])
        if types == [int(mujoco.mjtJoint.mjJNT_FREE)] and parent == 0:
            plan.append(("free", b, parent, dofs))
        elif all(t == mujoco.mjtJoint.mjJNT_SLIDE for t in types) and _slide_chain(base, b):
            plan.append(("slide", b, parent, dofs))
        else:
            plan = None
            break
    lin, ang, quat = {}, {}, {}
    if plan is not None:
        need_lin = {b for _, b, _, _ in plan} | {p for k, _, p, _ in plan if k == "slide" and p > 0}
        for b in sorted(need_lin):
            name = base.body(b).name
            lin[b] = f"_native_linacc_{b}"
            spec.add_sensor(name=lin[b], type=mujoco.mjtSensor.mjSENS_FRAMELINACC,
                            objtype=mujoco.mjtObj.mjOBJ_BODY, objname=name)
        for kind, b, _, _ in plan:
            if kind == "free":
                name = base.body(b).name
                ang[b], quat[b] = f"_native_angacc_{b}", f"_native_quat_{b}"
                spec.add_sensor(name=ang[b], type=mujoco.mjtSensor.mjSENS_FRAMEANGACC,
                                objtype=mujoco.mjtObj.mjOBJ_BODY, objname=name)
                spec.add_sensor(name=quat[b], type=mujoco.mjtSensor.mjSENS_FRAMEQUAT,
                                objtype=mujoco.mjtObj.mjOBJ_BODY, objname=name)
    model = spec.compile()
    return model, _Layout(model, obstacle_sensors, lin, ang, quat), plan


def _rotate_inverse(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rᵀ v for (B, 4) unit quaternions q (w, x, y, z) and (B, 3) vectors v (world → body)."""
    w, u = q[:, :1], -q[:, 1:]  # the conjugate rotates by Rᵀ
    t = 2.0 * np.cross(u, v)
    return v + w * t + np.cross(u, t)


class _WarmStart:
    """Rebuilds qacc (the next warm start) from the frame-acceleration sensors of a step."""

    def __init__(self, m: mujoco.MjModel, layout: _Layout, plan):
        self.nv = m.nv
        self.layout = layout
        # Frame accelerations include the world's −gravity (MuJoCo's cacc convention).
        self.g_offset = -np.asarray(m.opt.gravity, np.float64)
        d = mujoco.MjData(m)
        mujoco.mj_kinematics(m, d)
        self.terms = []
        for kind, b, parent, dofs in plan:
            if kind == "free":
                self.terms.append(("free", b, parent, np.asarray(dofs), None))
            else:
                joints = range(m.body_jntadr[b], m.body_jntadr[b] + m.body_jntnum[b])
                axes = np.stack([d.xaxis[j] for j in joints], 1)  # (3, k), constant: no rotation
                self.terms.append(("slide", b, parent, np.asarray(dofs), np.linalg.pinv(axes)))

    def __call__(self, sens: np.ndarray) -> np.ndarray:
        """sensordata (B, nsensordata) of a step → qacc (B, nv)."""
        L = self.layout
        lin = lambda b: sens[:, L.lin[b]:L.lin[b] + 3]
        qacc = np.zeros((sens.shape[0], self.nv))
        for kind, b, parent, dofs, pinv in self.terms:
            if kind == "free":
                # Free joint: world linear acceleration, body-frame angular acceleration.
                qacc[:, dofs[:3]] = lin(b) - self.g_offset
                qacc[:, dofs[3:]] = _rotate_inverse(sens[:, L.quat[b]:L.quat[b] + 4], sens[:, L.ang[b]:L.ang[b] + 3])
            else:
                rel = lin(b) - (lin(parent) if parent > 0 else self.g_offset)
                qacc[:, dofs] = rel @ pinv.T
        return qacc
