"""The one MuJoCo scene every sim task shares: a table, a position-controlled parallel gripper with two gel
pads, one free box object and five static fixture boxes.

Every task uses the *same* model structure (same geoms, joints, contact pairs); a task only changes
numeric fields (geom sizes and positions, masses, friction) per episode. MJX therefore compiles one step
function for all six tasks and all randomisations, which keeps CPU compile time (13-40 s per function)
paid once. All collision geometry is boxes and one plane, because MJX has no box-cylinder collision.

World frame: x to the right of the main camera, y away from it, z up; the table top is z = 0 (metres).
The gripper hangs fingers-down with a fixed orientation (identity rotation in the world); it moves on three
slide joints (wrist x, y, z) and two finger slides along y. Gravity is compensated on the gripper.
"""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np

# Physics and control rates.
TIMESTEP = 0.004  # s per physics step
SUBSTEPS = 10  # physics steps per control step -> 25 Hz control
CONTROL_DT = TIMESTEP * SUBSTEPS

# Gripper geometry (half sizes, metres).
PAD_HALF = (0.010, 0.003, 0.0125)  # gel pad: 20 mm (x) by 25 mm (z), 6 mm thick along the closing axis y
FINGER_HALF = (0.011, 0.004, 0.03)
PALM_HALF = (0.02, 0.06, 0.012)
MAX_OPENING = 0.09  # m, distance between the pad faces when fully open
MIN_OPENING = 0.0
# The pads' gel faces are this far below the wrist frame origin (the F/T site).
PAD_CENTER_Z = -0.055
N_FIXTURES = 5
BOARD_HALF = (0.09, 0.06)  # wipe_board board half size; also the (static) touch-site size
FAR = 5.0  # parking distance for fixtures a task does not use (never reached by anything)

# Actuator gains.
WRIST_KP = 4000.0
FINGER_KP = 3000.0
FINGER_FORCE_LIMIT = 25.0  # N per finger


@dataclasses.dataclass(frozen=True)
class SceneIds:
    """Integer ids of the named MuJoCo elements the tasks and sensors use."""

    obj_body: int
    obj_geom: int
    pad_bodies: tuple[int, int]
    pad_geoms: tuple[int, int]
    fixture_geoms: tuple[int, ...]
    table_geom: int
    wrist_qpos: tuple[int, int, int]
    finger_qpos: tuple[int, int]
    obj_qpos: int  # first of 7 (pos 3 + quat 4)
    obj_qvel: int  # first of 6
    pad_force_sensor: tuple[int, int]  # sensordata address of each pad's 3-D force
    wrist_force_sensor: int  # sensordata address of the wrist force (3)
    wrist_torque_sensor: int  # sensordata address of the wrist torque (3)
    board_touch_sensor: int  # sensordata address of the fixture-0 touch (1)
    obj_pairs: tuple[int, ...]  # contact pair ids that involve the object and a fixture or the table
    pad_pairs: tuple[int, int]  # contact pair ids pad_l-object, pad_r-object
    main_camera: int
    wrist_camera: int


def _box(name: str, pos, size, rgba, extra: str = "") -> str:
    p = " ".join(f"{v:.5f}" for v in pos)
    s = " ".join(f"{v:.5f}" for v in size)
    c = " ".join(f"{v:.3f}" for v in rgba)
    return f'<geom name="{name}" type="box" pos="{p}" size="{s}" rgba="{c}" {extra}/>'


def scene_xml() -> str:
    """The MJCF text of the shared scene (default sizes; tasks overwrite them per episode)."""
    pad_y = PAD_HALF[1]  # at joint position 0 the two gel faces touch; opening = q_l + q_r
    fixtures = "\n".join(
        _box(
            f"fix{i}",
            (FAR + i, FAR, 0.02),
            (0.01, 0.01, 0.01),
            (0.55, 0.45, 0.35, 1),
            'contype="0" conaffinity="0"',
        )
        for i in range(N_FIXTURES)
    )
    obj_pairs = "\n".join(
        f'<pair name="obj_fix{i}" geom1="obj" geom2="fix{i}" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>'
        for i in range(N_FIXTURES)
    )

    def finger(side, sign):
        return f"""
            <body name="finger_{side}" pos="0 0 0">
              <joint name="finger_{side}" type="slide" axis="0 {sign} 0" range="{MIN_OPENING / 2:.4f} {MAX_OPENING / 2:.4f}"
                     damping="30" armature="0.05"/>
              <geom name="finger_{side}_g" type="box" pos="0 {sign * (pad_y + PAD_HALF[1] + FINGER_HALF[1]):.5f} {PAD_CENTER_Z + 0.015:.5f}"
                    size="{FINGER_HALF[0]} {FINGER_HALF[1]} {FINGER_HALF[2]}" rgba="0.3 0.3 0.35 1" contype="0" conaffinity="0" mass="0.05"/>
              <body name="pad_{side}" pos="0 {sign * pad_y:.5f} {PAD_CENTER_Z:.5f}">
                <site name="pad_{side}_s" size="0.004" rgba="0 0 0 0"/>
                <geom name="pad_{side}" type="box" size="{PAD_HALF[0]} {PAD_HALF[1]} {PAD_HALF[2]}" rgba="0.85 0.85 0.9 1"
                      contype="0" conaffinity="0" mass="0.01"/>
              </body>
            </body>"""

    return f"""
<mujoco model="ftp1_sim_gripper">
  <option timestep="{TIMESTEP}" integrator="implicitfast" cone="pyramidal" iterations="8" ls_iterations="8"/>
  <compiler angle="radian" autolimits="true"/>
  <size memory="4M"/>
  <asset><material name="dummy"/></asset>
  <visual><global offwidth="640" offheight="640"/></visual>
  <worldbody>
    <light pos="0.3 -0.4 1.2" dir="-0.3 0.4 -1"/>
    <geom name="table" type="plane" size="0.6 0.6 0.01" rgba="0.92 0.92 0.88 1" contype="0" conaffinity="0"/>
    <camera name="main" pos="0 -0.3 0.28" xyaxes="1 0 0 0 0.6 0.8" fovy="50"/>
    <site name="board_s" pos="{FAR} {FAR} 0" size="{BOARD_HALF[0]} {BOARD_HALF[1]} 0.01" type="box" rgba="0 0 0 0"/>
{fixtures}
    <body name="carriage" pos="0 0 0" gravcomp="1">
      <joint name="wrist_x" type="slide" axis="1 0 0" range="-0.4 0.4" damping="150" armature="0.5"/>
      <joint name="wrist_y" type="slide" axis="0 1 0" range="-0.4 0.4" damping="150" armature="0.5"/>
      <joint name="wrist_z" type="slide" axis="0 0 1" range="0.0 0.5" damping="150" armature="0.5"/>
      <geom name="carriage_g" type="sphere" size="0.005" mass="0.2" contype="0" conaffinity="0" rgba="0 0 0 0"/>
      <body name="wrist" pos="0 0 0" gravcomp="1">
        <site name="ft" size="0.005" rgba="0 0 0 0"/>
        <camera name="wrist_cam" pos="-0.07 0 -0.01" xyaxes="0 -1 0 0.6 0 0.8" fovy="70"/>
        <geom name="palm" type="box" size="{PALM_HALF[0]} {PALM_HALF[1]} {PALM_HALF[2]}" rgba="0.25 0.25 0.3 1"
              contype="0" conaffinity="0" mass="0.3"/>
        {finger("l", -1)}
        {finger("r", 1)}
      </body>
    </body>
    <body name="obj" pos="0 0 0.03">
      <freejoint name="obj"/>
      <geom name="obj" type="box" size="0.01 0.01 0.03" mass="0.1" rgba="0.2 0.45 0.8 1" contype="0" conaffinity="0"/>
    </body>
  </worldbody>
  <contact>
    <pair name="obj_table" geom1="obj" geom2="table" condim="3" friction="0.8 0.8 0.005 0.0001 0.0001"/>
{obj_pairs}
    <pair name="pad_l_obj" geom1="pad_l" geom2="obj" condim="3" friction="1.0 1.0 0.005 0.0001 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <pair name="pad_r_obj" geom1="pad_r" geom2="obj" condim="3" friction="1.0 1.0 0.005 0.0001 0.0001" solref="0.01 1" solimp="0.95 0.99 0.001"/>
    <pair name="pad_l_table" geom1="pad_l" geom2="table" condim="1"/>
    <pair name="pad_r_table" geom1="pad_r" geom2="table" condim="1"/>
  </contact>
  <actuator>
    <position name="wrist_x" joint="wrist_x" kp="{WRIST_KP}" ctrlrange="-0.4 0.4"/>
    <position name="wrist_y" joint="wrist_y" kp="{WRIST_KP}" ctrlrange="-0.4 0.4"/>
    <position name="wrist_z" joint="wrist_z" kp="{WRIST_KP}" ctrlrange="0.0 0.5"/>
    <position name="finger_l" joint="finger_l" kp="{FINGER_KP}" ctrlrange="{MIN_OPENING / 2:.4f} {MAX_OPENING / 2:.4f}"
              forcerange="-{FINGER_FORCE_LIMIT} {FINGER_FORCE_LIMIT}"/>
    <position name="finger_r" joint="finger_r" kp="{FINGER_KP}" ctrlrange="{MIN_OPENING / 2:.4f} {MAX_OPENING / 2:.4f}"
              forcerange="-{FINGER_FORCE_LIMIT} {FINGER_FORCE_LIMIT}"/>
  </actuator>
  <sensor>
    <force name="pad_l_force" site="pad_l_s"/>
    <force name="pad_r_force" site="pad_r_s"/>
    <force name="wrist_force" site="ft"/>
    <torque name="wrist_torque" site="ft"/>
    <touch name="board_touch" site="board_s"/>
  </sensor>
</mujoco>
"""


def build_model() -> mujoco.MjModel:
    """Compile the shared scene into a C MuJoCo model."""
    return mujoco.MjModel.from_xml_string(scene_xml())


def scene_ids(m: mujoco.MjModel) -> SceneIds:
    """Look up the ids the sim uses; raises KeyError naming a missing element."""

    def gid(name: str) -> int:
        i = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_GEOM, name)
        if i < 0:
            raise KeyError(f"scene: geom {name!r} not found in the model")
        return i

    def bid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, name)

    def jq(name: str) -> int:
        return int(m.jnt_qposadr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, name)])

    def sadr(name: str) -> int:
        return int(m.sensor_adr[mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_SENSOR, name)])

    def pid(name: str) -> int:
        return mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_PAIR, name)

    obj_j = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_JOINT, "obj")
    return SceneIds(
        obj_body=bid("obj"),
        obj_geom=gid("obj"),
        pad_bodies=(bid("pad_l"), bid("pad_r")),
        pad_geoms=(gid("pad_l"), gid("pad_r")),
        fixture_geoms=tuple(gid(f"fix{i}") for i in range(N_FIXTURES)),
        table_geom=gid("table"),
        wrist_qpos=(jq("wrist_x"), jq("wrist_y"), jq("wrist_z")),
        finger_qpos=(jq("finger_l"), jq("finger_r")),
        obj_qpos=int(m.jnt_qposadr[obj_j]),
        obj_qvel=int(m.jnt_dofadr[obj_j]),
        pad_force_sensor=(sadr("pad_l_force"), sadr("pad_r_force")),
        wrist_force_sensor=sadr("wrist_force"),
        wrist_torque_sensor=sadr("wrist_torque"),
        board_touch_sensor=sadr("board_touch"),
        obj_pairs=tuple([pid("obj_table")] + [pid(f"obj_fix{i}") for i in range(N_FIXTURES)]),
        pad_pairs=(pid("pad_l_obj"), pid("pad_r_obj")),
        main_camera=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "main"),
        wrist_camera=mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_CAMERA, "wrist_cam"),
    )


def box_inertia(mass: np.ndarray, half: np.ndarray) -> np.ndarray:
    """Diagonal inertia (..., 3) of solid boxes with ``mass`` (...,) and half sizes ``half`` (..., 3)."""
    s = (2.0 * np.asarray(half)) ** 2
    m = np.asarray(mass)[..., None] / 12.0
    return m * np.stack([s[..., 1] + s[..., 2], s[..., 0] + s[..., 2], s[..., 0] + s[..., 1]], axis=-1)
