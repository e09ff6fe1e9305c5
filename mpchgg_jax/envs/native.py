"""Batched C MuJoCo physics for CPUs, behind the same :class:`~mpchgg_jax.envs.physics.Physics`
protocol as MJX (``physics="native"``; ``"auto"`` picks it on CPU).

How a control step runs. ``step(data, ctrl, mocap_seq)`` is one ``jax.pure_callback`` with
``vmap_method="broadcast_all"``, so a vmapped (batched) env step makes **one** host call for the
whole batch, inside jit / ``lax.scan`` like any other op. The host side is ``mujoco.rollout``
with a persistent thread pool (one ``MjData`` per thread): each env is rolled out for the ``S``
substeps from its state, with the control vector ``mjSTATE_CTRL | mjSTATE_MOCAP_POS`` per substep,
so the obstacles (mocap bodies) are written before every substep exactly as MJX does.

The native model is the env's MJCF plus sensors (they change no dynamics), compiled with
``mujoco.MjSpec`` (:mod:`mpchgg_jax.envs.native_model` builds it), because rollout returns only
states and sensor data:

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
import threading
import warnings

import jax
import jax.numpy as jnp
import mujoco
import mujoco.rollout
import numpy as np
from flax import struct

from mpchgg_jax.envs.native_model import (  # noqa: F401  (re-exported: the model's names were this module's)
    _FULLPHYSICS,
    _adopt_parameters,
    _Layout,
    _mjcf_of,
    _rotate_inverse,
    _same_model,
    _slide_chain,
    _WarmStart,
    build_native_model,
)

_CONTROL_SPEC = int(mujoco.mjtState.mjSTATE_CTRL) | int(mujoco.mjtState.mjSTATE_MOCAP_POS)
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
