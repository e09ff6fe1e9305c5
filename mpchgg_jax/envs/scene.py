"""MJCF scene generated from a :class:`TaskSpec`.

Physics choices (why):
- The gripper is a dynamic body on three slide joints driven by position servos toward the
  commanded target, so its contacts are real and an obstacle can block it. Gravity is compensated
  (``gravcomp``) so the servo holds height without steady-state sag; damping is part of the servo
  (``kv``) and integrated implicitly (``implicitfast``), so stiff gains stay stable at 2 ms.
- Two box finger pads on slide joints along y squeeze the cube with a capped servo force
  (``FINGER_FORCE``). Where the object cannot be dropped (blocked-gripper held tasks) a weld holds
  it; otherwise friction does: stiff position-controlled fingers closing to 6 mm inside the cube
  (about 180 N per pad), pad friction 2, torsional friction (condim 4) and elliptic cones keep the
  creep of the friction grasp to about 5 mm over 50 full-speed steps (tested). A welded cube has
  no pad–cube contacts at all (the fingers rest on its faces): the weld alone holds it, and the
  solver no longer iterates on two stiff sticking contacts (with the cap below, Square's MJX env
  ran 4× faster on the CPU: docs/benchmarks.md §4). impratio > 1 made
  the pad contacts unstable at 2 ms; a light finger (no armature) let the pads tunnel.
- Obstacles are mocap bodies, their poses written every substep. Contacts see them as moving
  walls without a velocity, which is what a kinematic obstacle is to the cube.
- Only the contact pairs that matter are generated (explicit ``<pair>``; every geom has
  contype = conaffinity = 0): object–table, object–floor, object–pads, object–palm and every obstacle against
  object, pads and palm. MJX's contact arrays then have a small fixed size.
- Boxes only: MJX has no cylinder–box collision.
- MJX carries every candidate contact through the constraint solver, touching or not; with the
  obstacles' 4-point box manifolds that is 44–68 contacts, of which a few touch. The MJX model
  keeps the ``TaskSpec.max_contacts`` most penetrating per contact dimension (MJX's
  ``max_contact_points``; C MuJoCo ignores it). How often it binds, and a capped rollout against an
  uncapped one: ``python benchmarks/diagnose.py contacts --mjx-check``.
"""

from __future__ import annotations

import mujoco
import numpy as np

from mpchgg_jax.envs import tasks as T

# Gripper geometry and servo settings.
OBJECT_HALF = T.OBJECT_HALF
PAD_HALF = (0.02, 0.005, 0.02)  # x, y (thickness), z
PALM_HALF = (0.02, 0.045, 0.008)
PALM_Z = T.OBJECT_HALF + 0.012  # palm centre above the grip point
HAND_MASS = 1.0
PAD_MASS = 0.1
FINGER_RANGE = (0.005, 0.05)  # inner-face distance from the grip point, m
FINGER_OPEN = FINGER_RANGE[1]
FINGER_KP = 30000.0  # N/m: a stiff position-controlled gripper
FINGER_CLOSED = 0.025 - 0.006  # "closed" target: 6 mm inside the cube's face → ~180 N squeeze per pad
FINGER_HOLD = OBJECT_HALF  # "closed" target with a welded cube: the pads rest on its faces
FINGER_FORCE = 500.0  # N, force cap per pad
FINGER_ARMATURE = 0.5  # kg, reflected inertia of the finger drive (keeps the pad contact stable at 2 ms)
HAND_KP = 6000.0  # N/m
HAND_KV = 280.0  # N·s/m (about critical for hand + cube)
HAND_FORCE = 100.0  # N per axis: about 30 m/s² with the cube, the MPC model's a_max


def gripper_servo(held: bool = True) -> tuple[float, float, float]:
    """(kp N/m, kv N·s/m, moved mass kg) of the hand's position servo per axis: the hand, its pads
    and, if ``held``, the cube. The part of the scene a controller may model."""
    return HAND_KP, HAND_KV, HAND_MASS + 2 * PAD_MASS + (T.OBJECT_MASS if held else 0.0)

PAD_FRICTION = 2.0
# Contact softness. The pad–cube pairs of a held cube are stiff (a short time constant limits the
# creep of the friction grasp); everything else keeps MuJoCo's default time constant, since stiff
# pad contacts launched a pushed cube out of the scene in about 1 in 5 random-action episodes.
SOLREF_GRIP = "0.004 1"
SOLIMP_GRIP = "0.95 0.99 0.001"
SOLREF = "0.02 1"
SOLIMP = "0.9 0.95 0.001"
TABLE_FRICTION = 0.5
OBJECT_FRICTION = 1.0


def closed_finger_target(spec: T.TaskSpec) -> float:
    """The fingers' "closed" position target: on a welded cube's faces, else squeezing it."""
    return FINGER_HOLD if spec.use_weld else FINGER_CLOSED


def _fmt(v) -> str:
    return " ".join(f"{float(x):.6g}" for x in np.atleast_1d(v))


def _obstacle_bodies(spec: T.TaskSpec) -> str:
    """The ``<body>`` elements of the task's obstacles (mocap bodies of one box geom each)."""
    return "\n".join(
        f'    <body name="{ob.name}" mocap="true" pos="{_fmt(ob.center)}">\n'
        f'      <geom name="{ob.name}" type="box" size="{_fmt(ob.half_size)}" rgba="0.8 0.2 0.2 0.8"/>\n'
        f'    </body>' for ob in spec.obstacles)


def _contact_pairs(spec: T.TaskSpec) -> list[str]:
    """The scene's ``<pair>`` elements: the only contacts it generates (see the module docstring)."""
    pad_pairs = []
    # A welded cube needs no friction grasp: without the pad–cube pairs the constraint solver sees
    # the weld alone (plus obstacle contacts) instead of two stiff sticking contacts. The fingers
    # then rest on the cube's faces (FINGER_HOLD) instead of squeezing it.
    for other in () if spec.use_weld else ("object",):
        for pad in ("pad_l", "pad_r"):
            stiff = f' solref="{SOLREF_GRIP}" solimp="{SOLIMP_GRIP}"' if spec.held else ""
            pad_pairs.append(f'    <pair geom1="{pad}" geom2="{other}" condim="4"{stiff} '
                             f'friction="{PAD_FRICTION} {PAD_FRICTION} 0.01 0.0001 0.0001"/>')
    pairs = [f'    <pair geom1="object" geom2="table" condim="3" friction="{TABLE_FRICTION} {TABLE_FRICTION} 0.005 0.0001 0.0001"/>',
             '    <pair geom1="object" geom2="floor" condim="3"/>',  # a cube pushed off the table lands
             '    <pair geom1="object" geom2="palm" condim="3"/>', *pad_pairs]
    for ob in spec.obstacles:
        for other in ("object", "pad_l", "pad_r", "palm"):
            pairs.append(f'    <pair geom1="{ob.name}" geom2="{other}" condim="3"/>')
    return pairs


def build_mjcf(spec: T.TaskSpec) -> str:
    """The MJCF text of a task's scene."""
    tx, ty = T.TABLE_CENTER
    hx, hy = T.TABLE_HALF
    g = np.asarray(spec.gripper_start)
    o = np.asarray(spec.object_start_position)
    obstacles = _obstacle_bodies(spec)
    pairs = _contact_pairs(spec)
    cap = spec.max_contacts
    custom = (f'  <custom>\n    <numeric name="max_contact_points" data="{cap}"/>\n  </custom>'
              if cap > 0 else "")
    weld = (f'  <equality>\n    <weld name="grasp" body1="hand" body2="object" '
            f'relpose="{_fmt(o - g)} 1 0 0 0" solref="0.01 1"/>\n  </equality>') if spec.use_weld else ""
    return f"""<mujoco model="{spec.name}">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="{spec.timestep}" integrator="implicitfast" cone="elliptic" impratio="1"
          iterations="10" ls_iterations="8" tolerance="1e-8"/>
  <visual><global offwidth="640" offheight="480"/></visual>
  <default>
    <geom contype="0" conaffinity="0"/>
    <pair solref="{SOLREF}" solimp="{SOLIMP}"/>
  </default>
  <asset>
    <texture name="grid" type="2d" builtin="checker" rgb1=".2 .3 .4" rgb2=".3 .4 .5" width="64" height="64"/>
    <material name="grid" texture="grid" texrepeat="8 8"/>
  </asset>
  <worldbody>
    <light pos="1.3 0.75 2.0" dir="0 0 -1" diffuse="0.8 0.8 0.8"/>
    <camera name="top" pos="1.3 0.75 1.6" xyaxes="0 -1 0 1 0 0"/>
    <camera name="side" pos="2.2 0.75 1.0" xyaxes="0 1 0 -0.45 0 0.9"/>
    <geom name="floor" type="plane" size="3 3 0.1" material="grid"/>
    <geom name="table" type="box" pos="{tx} {ty} {T.TABLE_TOP / 2}" size="{hx} {hy} {T.TABLE_TOP / 2}" rgba="0.6 0.5 0.4 1"/>
    <body name="hand" pos="{_fmt(g)}" gravcomp="1">
      <joint name="hand_x" type="slide" axis="1 0 0"/>
      <joint name="hand_y" type="slide" axis="0 1 0"/>
      <joint name="hand_z" type="slide" axis="0 0 1"/>
      <geom name="palm" type="box" pos="0 0 {PALM_Z}" size="{_fmt(PALM_HALF)}" mass="{HAND_MASS}" rgba="0.3 0.3 0.3 1"/>
      <site name="grip" pos="0 0 0" size="0.005" rgba="0 0 1 1"/>
      <body name="finger_l" gravcomp="1">
        <joint name="finger_l" type="slide" axis="0 1 0" range="{_fmt(FINGER_RANGE)}" damping="50" armature="{FINGER_ARMATURE}"/>
        <geom name="pad_l" type="box" pos="0 {PAD_HALF[1]} 0" size="{_fmt(PAD_HALF)}" mass="{PAD_MASS}" rgba="0.2 0.2 0.2 1"/>
      </body>
      <body name="finger_r" gravcomp="1">
        <joint name="finger_r" type="slide" axis="0 -1 0" range="{_fmt(FINGER_RANGE)}" damping="50" armature="{FINGER_ARMATURE}"/>
        <geom name="pad_r" type="box" pos="0 {-PAD_HALF[1]} 0" size="{_fmt(PAD_HALF)}" mass="{PAD_MASS}" rgba="0.2 0.2 0.2 1"/>
      </body>
    </body>
    <body name="object" pos="{_fmt(o)}">
      <freejoint name="object"/>
      <geom name="object" type="box" size="{T.OBJECT_HALF} {T.OBJECT_HALF} {T.OBJECT_HALF}" mass="{T.OBJECT_MASS}" rgba="0.9 0.8 0.1 1"/>
    </body>
    <body name="goal" mocap="true" pos="{_fmt(spec.goal_center)}">
      <site name="goal" type="sphere" size="0.02" rgba="0 0.9 0 0.5"/>
    </body>
{obstacles}
  </worldbody>
  <actuator>
    <position name="hand_x" joint="hand_x" kp="{HAND_KP}" kv="{HAND_KV}" forcerange="{-HAND_FORCE} {HAND_FORCE}"/>
    <position name="hand_y" joint="hand_y" kp="{HAND_KP}" kv="{HAND_KV}" forcerange="{-HAND_FORCE} {HAND_FORCE}"/>
    <position name="hand_z" joint="hand_z" kp="{HAND_KP}" kv="{HAND_KV}" forcerange="{-HAND_FORCE} {HAND_FORCE}"/>
    <position name="finger_l" joint="finger_l" kp="{FINGER_KP}" forcerange="{-FINGER_FORCE} {FINGER_FORCE}" ctrlrange="0 {FINGER_OPEN}"/>
    <position name="finger_r" joint="finger_r" kp="{FINGER_KP}" forcerange="{-FINGER_FORCE} {FINGER_FORCE}" ctrlrange="0 {FINGER_OPEN}"/>
  </actuator>
  <contact>
{chr(10).join(pairs)}
  </contact>
{weld}
{custom}
</mujoco>
"""


def build_model(spec: T.TaskSpec) -> mujoco.MjModel:
    """Compile the task's scene with C MuJoCo."""
    return mujoco.MjModel.from_xml_string(build_mjcf(spec))
