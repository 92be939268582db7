"""The robot: a 7-DoF arm with a two-finger parallel gripper, built from MuJoCo primitives.

Kinematics (an S-R-S arm like the usual 7-DoF research arms): shoulder yaw (z), shoulder pitch (y),
upper-arm roll (z), elbow pitch (y), forearm roll (z), wrist pitch (y), wrist roll (z), then the
hand with two fingers on slide joints. The base stands on the table top at the world origin's
(x, y) = (0, 0); +x points away from the robot over the table, +z up.

Every arm body has gravity compensation; every joint is driven by a position actuator. The model
is always compiled with the arm first, so `qpos[:7]` are the arm joints and `qpos[7:9]` the two
fingers (each finger's opening in metres, 0 = closed, `FINGER_MAX` = open).

The tool centre point (site `tcp`) sits between the fingertips; its z axis is the approach
direction (out of the hand) and its y axis the direction in which the fingers close.
"""

from __future__ import annotations

import numpy as np

from rsclviz.sim.geometry import fmt, look_at_axes, look_at_xyaxes

TABLE_Z = 0.75  # height of the table top (world z of the surface the robot stands on)
N_ARM = 7
N_FINGER = 2
N_JOINTS = N_ARM + N_FINGER  # entries of observation.joints / action.joints
FINGER_MAX = 0.04  # travel of one finger: fully open gap = 2 * FINGER_MAX = 8 cm
ARM_JOINTS = tuple(f"joint{i}" for i in range(1, N_ARM + 1))
FINGER_JOINTS = ("finger_left", "finger_right")

# Joint limits (rad); the elbow only bends one way so the IK never flips it.
JOINT_RANGES = np.array([
    [-2.9, 2.9], [-1.9, 1.9], [-2.9, 2.9], [0.05, 2.8], [-2.9, 2.9], [-2.2, 2.2], [-2.9, 2.9],
])
# Home posture: gripper pointing down, TCP 28 cm above the table and 40 cm in front of the base.
HOME_Q = np.array([0.0, 0.445, 0.0, 1.84, 0.0, 0.857, 0.0])

_KP = (900, 900, 500, 600, 200, 200, 120)
_KV = (60, 60, 30, 35, 10, 10, 6)
_FORCE = (200, 200, 120, 150, 50, 50, 30)

# Wrist camera in the hand frame: behind and above the palm, looking past the fingertips.
WRIST_CAM_POS = np.array([-0.085, 0.0, 0.02])
WRIST_CAM_TARGET = np.array([0.0, 0.0, 0.25])
WRIST_CAM_UP = (-1.0, 0.0, 0.0)
WRIST_CAM_FOVY = 75.0   # degrees, vertical
TCP_IN_HAND = np.array([0.0, 0.0, 0.08])   # the tcp site in the hand body (same orientation)

ARM_RGBA = "0.86 0.87 0.89 1"
JOINT_RGBA = "0.18 0.19 0.22 1"
FINGER_RGBA = "0.25 0.26 0.28 1"


def arm_body_xml() -> str:
    """The robot's `<body>` tree (to be placed in `<worldbody>`), including the wrist camera."""
    arm = f'class="arm" rgba="{ARM_RGBA}"'
    jnt = f'class="arm" rgba="{JOINT_RGBA}"'
    r = JOINT_RANGES
    return f"""
    <body name="base" pos="0 0 {TABLE_Z}">
      <geom name="base_geom" type="cylinder" size="0.08 0.025" pos="0 0 0.025" {jnt}/>
      <body name="link1" pos="0 0 0.05" gravcomp="1">
        <joint name="joint1" axis="0 0 1" range="{fmt(r[0])}" class="arm"/>
        <geom type="capsule" fromto="0 0 0.02 0 0 0.22" size="0.055" {arm}/>
        <body name="link2" pos="0 0 0.28" gravcomp="1">
          <joint name="joint2" axis="0 1 0" range="{fmt(r[1])}" class="arm"/>
          <geom type="sphere" size="0.062" {jnt}/>
          <body name="link3" gravcomp="1">
            <joint name="joint3" axis="0 0 1" range="{fmt(r[2])}" class="arm"/>
            <geom type="capsule" fromto="0 0 0.06 0 0 0.30" size="0.045" {arm}/>
            <body name="link4" pos="0 0 0.35" gravcomp="1">
              <joint name="joint4" axis="0 1 0" range="{fmt(r[3])}" class="arm"/>
              <geom type="sphere" size="0.052" {jnt}/>
              <body name="link5" gravcomp="1">
                <joint name="joint5" axis="0 0 1" range="{fmt(r[4])}" class="arm"/>
                <geom type="capsule" fromto="0 0 0.06 0 0 0.28" size="0.04" {arm}/>
                <body name="link6" pos="0 0 0.33" gravcomp="1">
                  <joint name="joint6" axis="0 1 0" range="{fmt(r[5])}" class="arm"/>
                  <geom type="sphere" size="0.042" {jnt}/>
                  <body name="link7" gravcomp="1">
                    <joint name="joint7" axis="0 0 1" range="{fmt(r[6])}" class="arm"/>
                    <geom type="cylinder" fromto="0 0 0.03 0 0 0.07" size="0.035" {arm}/>
                    {_hand_xml()}
                  </body>
                </body>
              </body>
            </body>
          </body>
        </body>
      </body>
    </body>"""


def _hand_xml() -> str:
    fm = FINGER_MAX
    return f"""
                    <body name="hand" pos="0 0 0.07" gravcomp="1">
                      <geom name="palm" type="box" size="0.022 0.058 0.02" pos="0 0 0.02" class="arm" rgba="{JOINT_RGBA}"/>
                      <site name="tcp" pos="{fmt(TCP_IN_HAND)}" size="0.005" rgba="1 0 0 0" group="4"/>
                      <camera name="wrist" pos="{fmt(WRIST_CAM_POS)}" xyaxes="{look_at_xyaxes(WRIST_CAM_POS, WRIST_CAM_TARGET, up=WRIST_CAM_UP)}" fovy="{WRIST_CAM_FOVY:g}"/>
                      <geom type="cylinder" fromto="-0.022 0 0.0 -0.065 0 0.0" size="0.012" class="arm" rgba="{JOINT_RGBA}"/>
                      <body name="finger_left" gravcomp="1">
                        <joint name="finger_left" type="slide" axis="0 1 0" range="0 {fm}" class="finger"/>
                        <geom name="finger_left_geom" type="box" size="0.009 0.006 0.026" pos="0 0.006 0.068" class="finger"/>
                      </body>
                      <body name="finger_right" gravcomp="1">
                        <joint name="finger_right" type="slide" axis="0 -1 0" range="0 {fm}" class="finger"/>
                        <geom name="finger_right_geom" type="box" size="0.009 0.006 0.026" pos="0 -0.006 0.068" class="finger"/>
                      </body>
                    </body>"""


def arm_defaults_xml() -> str:
    """`<default>` classes used by the arm (place inside the top-level `<default>`)."""
    # Collision bits: arm geoms (contype 2) touch the world and objects (conaffinity 1) but not
    # each other; world/objects use contype 1, conaffinity 3.
    return f"""
    <default class="arm">
      <joint damping="1.0" armature="0.08"/>
      <geom contype="2" conaffinity="1" density="600" condim="3" friction="0.8 0.02 0.001"/>
    </default>
    <default class="finger">
      <joint damping="2.0" armature="0.01"/>
      <geom contype="2" conaffinity="1" density="600" condim="4" friction="1.6 0.05 0.002"
            solref="0.01 1" solimp="0.95 0.99 0.001" rgba="{FINGER_RGBA}"/>
    </default>"""


def arm_actuators_xml() -> str:
    """`<actuator>` entries: 7 arm position servos and one per finger (same command)."""
    lines = []
    for i, name in enumerate(ARM_JOINTS):
        lo, hi = JOINT_RANGES[i]
        lines.append(f'<position name="act_{name}" joint="{name}" kp="{_KP[i]}" kv="{_KV[i]}" '
                     f'ctrlrange="{lo} {hi}" forcerange="-{_FORCE[i]} {_FORCE[i]}"/>')
    for name in FINGER_JOINTS:
        lines.append(f'<position name="act_{name}" joint="{name}" kp="1500" kv="20" '
                     f'ctrlrange="0 {FINGER_MAX}" forcerange="-25 25"/>')
    return "\n    ".join(lines)


def wrist_camera_mount() -> tuple[np.ndarray, np.ndarray, float]:
    """The wrist camera's fixed mount: (its axes in the TCP frame [3, 3] (columns x, y, z; it looks
    along -z), its position minus the TCP in the TCP frame [3] (m), tan of half its field of view)."""
    x, y = look_at_axes(WRIST_CAM_POS, WRIST_CAM_TARGET, WRIST_CAM_UP)
    return np.stack([x, y, np.cross(x, y)], 1), WRIST_CAM_POS - TCP_IN_HAND, float(np.tan(np.deg2rad(WRIST_CAM_FOVY) / 2))


def finger_target(gripper_command: float) -> float:
    """Finger position target (m, each finger) for a gripper command in [0, 1] (1 = closed)."""
    g = min(max(float(gripper_command), 0.0), 1.0)
    return FINGER_MAX * (1.0 - g)
