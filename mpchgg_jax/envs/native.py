"""Batched C MuJoCo physics for CPUs, behind the same :class:`~mpchgg_jax.envs.physics.Physics`
protocol as MJX (``physics="native"``; ``"auto"`` picks it on CPU).

How a control step runs. ``step(data, ctrl, mocap_seq)`` is one ``jax.pure_callback`` with
``vmap_method="broadcast_all"``, so a vmapped (batched) env step makes **one** host call for the
whole batch, inside jit / ``lax.scan`` like any other op. The host side is ``mujoco.rollout``
with a persistent thread pool (one ``MjData`` per thread): each env is rolled out for the ``S``
substeps from its state, with the control vector ``mjSTATE_CTRL | mjSTATE_MOCAP_POS`` per substep,
so the obstacles (mocap bodies) are written before every substep exactly as MJX does.

The native model is the env's MJCF plus sensors (they change no dynamics), compiled with
``mujoco.MjSpec``, because rollout returns only states and sensor data:

- **Collision**: one ``contact`` sensor per obstacle geom (found count and minimum distance over
  all its contacts). Only explicit pairs generate contacts (scene.py), so these are the obstacle's
  contacts with object, pads and palm; a substep collides if some obstacle has a contact with
  ``dist < 0``, computed from the pre-integration pose with that substep's obstacle poses, as in
  MJX's ``mjx.step`` (its contacts come from the forward pass before integration).
- **Breakdown**: on a non-finite or huge position, velocity or acceleration C MuJoCo resets the
  data to the model's initial pose (its automatic reset) and rollout stops there; the step reports
  it (``bad``, the env's ``StepInfo.nonfinite_physics``), found from the state's time, which the
  reset sets back.
- **Warm start**: rollout takes an initial ``qacc_warmstart`` but does not return the final one
  (``qacc`` of the last substep). It is rebuilt from ``framelinacc`` / ``frameangacc`` (and, for
  free joints, ``framequat``) sensors of the jointed bodies: slide joints in non-rotating chains
  and free joints attached to the world, which is every joint of our scenes. The rebuilt value
  equals ``qacc`` to round-off (checked when the backend is built; a model it cannot rebuild falls
  back to a zero warm start every control step, with a warning).

State. :class:`NativeData` carries the float64 integration state bit-exactly (as uint32 pairs:
JAX without x64 has no float64), i.e. ``mjSTATE_FULLPHYSICS`` and the warm start, plus float
copies of qpos/qvel/time for observations. The step is a pure function of that state, so the same
state and actions give bit-identical results, and a checkpointed state resumes exactly.

Gradients. C MuJoCo is not differentiable: any JVP/VJP through ``step`` raises
:class:`NativeGradientError`, which says to use the MJX backend.
"""

from __future__ import annotations

import os
import tempfile
import threading
import warnings

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np
from flax import struct

_CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_MOCAP_POS)
_FULLPHYSICS = int(mujoco.mjtState.mjSTATE_FULLPHYSICS)
# A thread count above this many times the usable cores is treated as a mistake and clamped.
_MAX_OVERSUBSCRIPTION = 2


class NativeGradientError(RuntimeError):
    """Raised when something differentiates through the native (C MuJoCo) backend."""


_GRADIENT_MESSAGE = (
    "the native physics backend (batched C MuJoCo) is not differentiable; build the env with "
    "physics='mjx' (the MJX backend, JAX implementation) to take gradients through the physics")


@struct.dataclass
class NativeData:
    """Physics state of one env (batch axes in front when vmapped)."""

    state: jax.Array  # (2·nstate,) uint32: float64 bits of mjSTATE_FULLPHYSICS (time, qpos, qvel, act, …)
    warmstart: jax.Array  # (2·nv,) uint32: float64 bits of qacc_warmstart
    qpos: jax.Array  # (nq,) float: copy of the state's qpos for observations
    qvel: jax.Array  # (nv,) float
    time: jax.Array  # () float, s


# Threads --------------------------------------------------------------------------------------
def available_cores() -> int:
    """Cores this process may run on (affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_num_threads(num_threads: int | None) -> int:
    """The thread count to use: the usable cores by default; ≤ 0 is an error; more than
    ``2 ×`` the cores is clamped to the core count with a warning."""
    cores = available_cores()
    if num_threads is None:
        return cores
    if isinstance(num_threads, bool) or int(num_threads) != num_threads:
        raise ValueError(f"num_threads must be a positive integer, got {num_threads!r}")
    n = int(num_threads)
    if n <= 0:
        raise ValueError(f"num_threads must be >= 1, got {num_threads!r}")
    if n > _MAX_OVERSUBSCRIPTION * cores:
        warnings.warn(f"num_threads={n} is far above the {cores} usable cores; using {cores}",
                      RuntimeWarning, stacklevel=3)
        return cores
    return n


# Model ----------------------------------------------------------------------------------------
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


# Backend --------------------------------------------------------------------------------------
class NativePhysics:
    """C MuJoCo stepped in batches by ``mujoco.rollout`` on a persistent thread pool.

    Args:
      mj_model: the env's compiled model (``scene.build_model``).
      obstacle_geoms: names of the obstacle geoms (collision flags).
      num_threads: rollout threads; default: the usable cores. ≤ 0 → ValueError; far above the
        core count → clamped with a warning.
      mjcf: the MJCF text of ``mj_model``. Default: recovered with ``mj_saveLastXML`` and checked
        to compile to ``mj_model`` (pass it when other models are loaded in between).
    """

    differentiable = False

    def __init__(self, mj_model: mujoco.MjModel, obstacle_geoms, *, num_threads: int | None = None,
                 mjcf: str | None = None):
        self.num_threads = resolve_num_threads(num_threads)
        self.mj_model = mj_model
        self.obstacle_geoms = tuple(obstacle_geoms)
        xml = _mjcf_of(mj_model) if mjcf is None else mjcf
        self.model, self.layout, plan = build_native_model(xml, self.obstacle_geoms)
        _adopt_parameters(self.model, mj_model)
        if not _same_model(self.model, mj_model):
            raise ValueError("the MJCF does not describe this model; pass mjcf= to NativePhysics")
        self._warmstart = _WarmStart(self.model, self.layout, plan) if plan is not None else None
        if self._warmstart is not None and not self._check_warmstart():
            self._warmstart = None
        if self._warmstart is None:
            warnings.warn("native physics: cannot rebuild qacc_warmstart for this model's joints; "
                          "every control step starts from a zero warm start", RuntimeWarning, stacklevel=2)
        # A pool of one thread would only hand work over; run on the calling thread instead.
        self._pool = mujoco.rollout.Rollout(nthread=self.num_threads if self.num_threads > 1 else 0)
        self._datas = [mujoco.MjData(self.model) for _ in range(self.num_threads)]
        self._models: dict[int, list] = {}
        self._lock = threading.Lock()  # the pool and its MjData are not re-entrant
        self._template = np.empty(self.layout.nstate)
        mujoco.mj_getState(self.model, mujoco.MjData(self.model), self._template, _FULLPHYSICS)
        self._float = jnp.zeros(()).dtype  # float32, or float64 under jax_enable_x64
        self._step = self._make_step()

    def __del__(self):
        pool = getattr(self, "_pool", None)
        if pool is not None and pool.rollout_ is not None:
            pool.close()

    def _check_warmstart(self) -> bool:
        """Does the rebuilt warm start equal qacc on a state with rotation and velocity?"""
        m, d = self.model, mujoco.MjData(self.model)
        rng = np.random.default_rng(0)
        mujoco.mj_resetData(m, d)
        for j in range(m.njnt):  # rotated free bodies exercise the body-frame conversion
            if m.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                q = rng.normal(size=4)
                d.qpos[m.jnt_qposadr[j] + 3:m.jnt_qposadr[j] + 7] = q / np.linalg.norm(q)
        d.qvel[:] = rng.normal(0, 0.3, m.nv)
        d.ctrl[:] = rng.uniform(m.actuator_ctrlrange[:, 0], m.actuator_ctrlrange[:, 1]) \
            if np.all(m.actuator_ctrllimited) else rng.normal(0, 0.05, m.nu)
        mujoco.mj_forward(m, d)
        rebuilt = self._warmstart(d.sensordata[None])[0]
        return bool(np.allclose(rebuilt, d.qacc, rtol=1e-9, atol=1e-9 * (1 + np.abs(d.qacc).max())))

    # Host side ----------------------------------------------------------------------------
    def _host_init(self, qpos, qvel):
        lead = qpos.shape[:-1]
        b = int(np.prod(lead))
        state = np.tile(self._template, (b, 1))
        state[:, 0] = 0.0
        state[:, self.layout.qpos] = np.asarray(qpos, np.float64).reshape(b, -1)
        state[:, self.layout.qvel] = np.asarray(qvel, np.float64).reshape(b, -1)
        warm = np.zeros((b, self.model.nv))
        return (state.view(np.uint32).reshape(*lead, -1), warm.view(np.uint32).reshape(*lead, -1))

    def rollout(self, state: np.ndarray, warmstart: np.ndarray, control: np.ndarray):
        """Host rollout. state (B, nstate) f64, warmstart (B, nv) f64, control (B, S, ncontrol)
        f64 (``mjSTATE_CTRL | mjSTATE_MOCAP_POS``) → states (B, S, nstate), sensordata (B, S, ns)."""
        b, s = control.shape[:2]
        out_state = np.empty((b, s, self.layout.nstate))
        out_sens = np.empty((b, s, self.model.nsensordata))
        models = self._models.get(b)
        if models is None:
            models = self._models[b] = [self.model] * b
        with self._lock:
            self._pool.rollout(models, self._datas, np.ascontiguousarray(state),
                               control=np.ascontiguousarray(control), control_spec=_CONTROL_SPEC,
                               skip_checks=True, nstep=s, initial_warmstart=np.ascontiguousarray(warmstart),
                               state=out_state, sensordata=out_sens)
        return out_state, out_sens

    def _host_step(self, state_bits, warm_bits, ctrl, mocap_seq):
        lead = ctrl.shape[:-1]
        b = int(np.prod(lead))
        nu, (s, nm, _) = self.model.nu, mocap_seq.shape[-3:]
        state = np.ascontiguousarray(state_bits).view(np.float64).reshape(b, -1)
        warm = np.ascontiguousarray(warm_bits).view(np.float64).reshape(b, -1)
        control = np.empty((b, s, nu + 3 * nm))
        control[:, :, :nu] = np.asarray(ctrl, np.float64).reshape(b, 1, nu)
        control[:, :, nu:] = np.asarray(mocap_seq, np.float64).reshape(b, s, 3 * nm)
        states, sens = self.rollout(state, warm, control)
        final = np.ascontiguousarray(states[:, -1])
        if self._warmstart is not None:
            next_warm = self._warmstart(sens[:, -1])
        else:
            next_warm = np.zeros_like(warm)
        L = self.layout
        # C MuJoCo resets the data (time 0, qpos0) on a non-finite or huge position, velocity or
        # acceleration, and rollout then stops, filling the rest with the reset state: its time is
        # off the step's end time. A bad start (which the reset would hide at time 0) counts too.
        dt = self.model.opt.timestep
        reset = ~(np.abs(final[:, 0] - (state[:, 0] + s * dt)) <= 0.5 * dt)
        start = state[:, 1:L.qvel.stop]
        bad = reset | ~np.all(np.abs(start) <= mujoco.mjMAXVAL, axis=-1) \
            | ~np.all(np.isfinite(final[:, 1:L.qvel.stop]), axis=-1)
        if len(L.contact_found):
            collided = np.any((sens[:, :, L.contact_found] > 0) & (sens[:, :, L.contact_dist] < 0), axis=-1)
        else:
            collided = np.zeros((b, s), bool)
        f = self._float
        return (final.view(np.uint32).reshape(*lead, -1),
                np.ascontiguousarray(next_warm).view(np.uint32).reshape(*lead, -1),
                final[:, L.qpos].astype(f).reshape(*lead, -1),
                final[:, L.qvel].astype(f).reshape(*lead, -1),
                final[:, 0].astype(f).reshape(lead),
                collided.reshape(*lead, s), bad.reshape(lead))

    # JAX side -----------------------------------------------------------------------------
    def _make_step(self):
        nstate, nv, nq = self.layout.nstate, self.model.nv, self.model.nq
        f = self._float

        def shapes(s):
            return (jax.ShapeDtypeStruct((2 * nstate,), jnp.uint32), jax.ShapeDtypeStruct((2 * nv,), jnp.uint32),
                    jax.ShapeDtypeStruct((nq,), f), jax.ShapeDtypeStruct((nv,), f),
                    jax.ShapeDtypeStruct((), f), jax.ShapeDtypeStruct((s,), jnp.bool_),
                    jax.ShapeDtypeStruct((), jnp.bool_))

        @jax.custom_jvp
        def step(state, warm, ctrl, mocap_seq):
            return jax.pure_callback(self._host_step, shapes(mocap_seq.shape[0]), state, warm, ctrl,
                                     mocap_seq, vmap_method="broadcast_all")

        @step.defjvp
        def _no_gradient(primals, tangents):
            raise NativeGradientError(_GRADIENT_MESSAGE)

        return step

    def init(self, qpos, qvel, mocap_pos) -> NativeData:
        del mocap_pos  # obstacle poses enter with every substep's control
        qpos = jnp.asarray(qpos)
        qvel = jnp.asarray(qvel)
        state, warm = jax.pure_callback(
            self._host_init,
            (jax.ShapeDtypeStruct((2 * self.layout.nstate,), jnp.uint32),
             jax.ShapeDtypeStruct((2 * self.model.nv,), jnp.uint32)),
            qpos, qvel, vmap_method="broadcast_all")
        f = self._float
        # A float32 qpos/qvel is exactly representable in the float64 state, so these copies agree.
        return NativeData(state=state, warmstart=warm, qpos=qpos.astype(f), qvel=qvel.astype(f),
                          time=jnp.zeros((), f))

    def step(self, data: NativeData, ctrl, mocap_seq):
        ctrl = jnp.asarray(ctrl)
        mocap_seq = jnp.asarray(mocap_seq)
        if mocap_seq.shape[1:] != (self.model.nmocap, 3):
            raise ValueError(f"mocap_seq must have shape (S, {self.model.nmocap}, 3), got {mocap_seq.shape}")
        if ctrl.shape != (self.model.nu,):
            raise ValueError(f"ctrl must have shape ({self.model.nu},), got {ctrl.shape}")
        state, warm, qpos, qvel, time, collided, bad = self._step(data.state, data.warmstart, ctrl, mocap_seq)
        return NativeData(state=state, warmstart=warm, qpos=qpos, qvel=qvel, time=time), collided, bad

    def qpos(self, data: NativeData):
        return data.qpos

    def qvel(self, data: NativeData):
        return data.qvel

    def time(self, data: NativeData):
        return data.time


__all__ = ["NativePhysics", "NativeData", "NativeGradientError", "available_cores",
           "resolve_num_threads", "build_native_model"]
