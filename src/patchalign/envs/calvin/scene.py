"""What CALVIN's scripted experts see: the scene's true state, read from the simulator.

The experts (:mod:`.experts`) are written against :class:`SceneState`, never against
PyBullet, so the same expert logic runs in calvin_env (:func:`read_scene`) and in the
kinematic fake of the tests. The state is privileged: block poses and contacts, the drawer's
and slider's joint positions, and their handles' positions.

Facts of CALVIN's scene D that this module relies on (measured in calvin_env 797142c with
PyBullet ray tests against the table's collision meshes; our numbers, not calvin_env's code):

* The drawer (joint ``base__drawer``, 0 = closed .. 0.22) moves along world -y as its joint
  grows; its handle is a bar along x (x 0.06 .. 0.30, 2.5 cm thick in y, 4 cm tall), whose
  centre is at (0.18, -0.25, 0.36) when the drawer is closed. The drawer's front face is at
  y = -0.181, so between bar and face there is a 5.7 cm gap; the table top (z 0.46) and the
  apron above the drawer reach y = -0.181 too.
* The slider (joint ``base__slide``, 0 = "right" .. 0.28 = "left") moves along world -x; its
  handle is a bar 4.4 cm wide in x on the inclined panel, centred near (0.04, -0.02, 0.515)
  at joint 0.
* Blocks (scaled by the scene's 0.8): red 5.6 x 4 x 4 cm, blue 4 x 4 x 4 cm, pink
  8 x 4 x 4 cm, the long side along the block's own x axis; at rest on the table or on the
  slider's shelf their centres are at z = 0.46.
* The gripper: ``robot_obs``'s tcp lies 2.3 cm above the fingertips; with the tool pointing
  down and yaw psi (pybullet Euler (pi, 0, psi)) the fingers open along (-sin psi, cos psi, 0);
  fully open they are 8 cm apart. The hand above the fingers starts 6.4 cm above the tcp and is
  22 cm long along the finger axis, 9 cm across it.

The handle points are stored in their links' frames (:data:`HANDLE_IN_LINK`), so they follow
the links as the joints move, and their world positions come from the links' poses.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

__all__ = [
    "BLOCK_SIZES",
    "BLOCKS",
    "DOORS",
    "HANDLE_IN_LINK",
    "BlockPose",
    "SceneState",
    "down_orientation",
    "finger_axis",
    "quat_multiply",
    "quat_rotate",
    "read_scene",
    "tilted_down_orientation",
    "yaw_of",
]

# Block colours as the task ids name them -> calvin_env's object names.
BLOCKS: dict[str, str] = {"red": "block_red", "blue": "block_blue", "pink": "block_pink"}
# Full extents (m) along the block's own x, y, z.
BLOCK_SIZES: dict[str, tuple[float, float, float]] = {
    "red": (0.056, 0.04, 0.04),
    "blue": (0.04, 0.04, 0.04),
    "pink": (0.08, 0.04, 0.04),
}
# Door names -> (calvin_env joint name, the table link it moves).
DOORS: dict[str, tuple[str, str]] = {"drawer": ("base__drawer", "drawer_link"), "slider": ("base__slide", "slide_link")}
# Handle reference points in the door links' frames (module docstring): the drawer's bar
# centre, the slider's bar centre. The links' frames are rotated about x (drawer 90 deg,
# slider 60 deg), so these are the world offsets above rotated back into them.
HANDLE_IN_LINK: dict[str, tuple[float, float, float]] = {
    "drawer": (0.0, 0.04, 0.25),
    "slider": (0.14, -0.0651, 0.0721),
}
# Robot links of the fingers (finger and fingertip links of panda_longer_finger), per side.
_FINGER_LINKS = ({9, 10}, {11, 12})


# ================================================================= rotations
def quat_multiply(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product ``a * b`` of xyzw quaternions (rotation b first, then a)."""
    ax, ay, az, aw = a
    bx, by, bz, bw = b
    return np.array([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ])  # fmt: skip


def quat_rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate the 3-vector ``v`` by the unit xyzw quaternion ``q``."""
    u, w = np.asarray(q[:3], dtype=np.float64), float(q[3])
    v = np.asarray(v, dtype=np.float64)
    return v + 2.0 * np.cross(u, np.cross(u, v) + w * v)


def _axis_angle(axis: tuple[float, float, float], angle: float) -> np.ndarray:
    s = np.sin(angle / 2.0)
    return np.array([axis[0] * s, axis[1] * s, axis[2] * s, np.cos(angle / 2.0)])


def down_orientation(yaw: float) -> np.ndarray:
    """The tool pointing straight down with yaw ``yaw``: Rz(yaw) Rx(pi), xyzw."""
    return quat_multiply(_axis_angle((0, 0, 1), yaw), _axis_angle((1, 0, 0), np.pi))


def tilted_down_orientation(yaw: float, tilt: float) -> np.ndarray:
    """:func:`down_orientation` tilted about world x by ``tilt``: the tool then points along
    (0, sin tilt, -cos tilt), i.e. down and away from the robot for tilt > 0."""
    return quat_multiply(_axis_angle((1, 0, 0), tilt), down_orientation(yaw))


def finger_axis(orientation: np.ndarray) -> np.ndarray:
    """The direction along which the fingers open (the tool frame's y axis), world."""
    return quat_rotate(orientation, (0.0, 1.0, 0.0))


def approach_axis(orientation: np.ndarray) -> np.ndarray:
    """The direction the tool points (the tool frame's z axis), world."""
    return quat_rotate(orientation, (0.0, 0.0, 1.0))


def yaw_of(orientation: np.ndarray) -> float:
    """Rotation about world z of an orientation, from the direction of its x axis."""
    x = quat_rotate(orientation, (1.0, 0.0, 0.0))
    return float(np.arctan2(x[1], x[0]))


# ===================================================================== state
@dataclass(frozen=True)
class BlockPose:
    """A block's pose: ``position`` (3,) world centre (m), ``orientation`` (4,) xyzw."""

    position: np.ndarray
    orientation: np.ndarray

    @property
    def yaw(self) -> float:
        return yaw_of(self.orientation)


@dataclass(frozen=True)
class SceneState:
    """The true state of a CALVIN scene that the experts read.

    Attributes:
        tcp_position: ``(3,)`` world tool-centre point (m).
        tcp_orientation: ``(4,)`` xyzw tool orientation.
        tcp_speed: linear speed of the tcp (m/s).
        gripper_width: finger opening (m, 0 .. 0.08).
        gripper_speed: rate of change of the opening (m/s; < 0 while closing).
        gripper_command: the last gripper command, +1 open / -1 close.
        blocks: colour -> :class:`BlockPose`.
        contacts: colour -> what the block touches: ``"robot"``, ``"table"`` (the table
            top), ``"slider"`` (the shelf under the slider), ``"drawer"``, another colour,
            or ``"other"``.
        held: colours of the blocks touched by the fingers of both sides.
        doors: ``"drawer"`` / ``"slider"`` -> joint position (m).
        handles: door -> world position of its handle point (m).
        door_axes: door -> world unit direction in which the handle moves as the joint grows.
    """

    tcp_position: np.ndarray
    tcp_orientation: np.ndarray
    tcp_speed: float
    gripper_width: float
    gripper_speed: float
    gripper_command: int
    blocks: Mapping[str, BlockPose]
    contacts: Mapping[str, frozenset[str]] = field(default_factory=dict)
    held: frozenset[str] = frozenset()
    doors: Mapping[str, float] = field(default_factory=dict)
    handles: Mapping[str, np.ndarray] = field(default_factory=dict)
    door_axes: Mapping[str, np.ndarray] = field(default_factory=dict)


def read_scene(env: Any) -> SceneState:
    """The :class:`SceneState` of a calvin_env ``PlayTableSimEnv`` (PyBullet queries only;
    nothing is stepped or rendered)."""
    import pybullet as p

    cid = env.cid
    robot = env.robot
    uid = robot.robot_uid
    link = p.getLinkState(uid, robot.tcp_link_id, computeLinkVelocity=1, physicsClientId=cid)
    fingers = [p.getJointState(uid, j, physicsClientId=cid) for j in robot.gripper_joint_ids]
    table = next(obj for obj in env.scene.fixed_objects if obj.name == "table")
    links = table.info_dict["links"]
    surfaces = {(table.uid, -1): "table", (table.uid, links["plank_link"]): "slider",
                (table.uid, links["drawer_link"]): "drawer"}
    movable = {obj.name: obj.uid for obj in env.scene.movable_objects}
    names = {movable[full]: colour for colour, full in BLOCKS.items() if full in movable}
    blocks, contacts, held = {}, {}, set()
    for colour, full in BLOCKS.items():
        if full not in movable:
            continue
        pos, orn = p.getBasePositionAndOrientation(movable[full], physicsClientId=cid)
        blocks[colour] = BlockPose(np.asarray(pos, dtype=np.float64), np.asarray(orn, dtype=np.float64))
        touched, sides = set(), [False, False]
        for c in p.getContactPoints(bodyA=movable[full], physicsClientId=cid):
            body, body_link = c[2], c[4]
            if body == uid:
                touched.add("robot")
                for side, finger_links in enumerate(_FINGER_LINKS):
                    sides[side] |= body_link in finger_links
            elif body in names:
                touched.add(names[body])
            else:
                touched.add(surfaces.get((body, body_link), "other"))
        contacts[colour] = frozenset(touched)
        if all(sides):
            held.add(colour)
    doors, handles, axes = {}, {}, {}
    for door, (joint, link_name) in DOORS.items():
        index = links[link_name]
        doors[door] = float(p.getJointState(table.uid, index, physicsClientId=cid)[0])
        state = p.getLinkState(table.uid, index, physicsClientId=cid)
        frame_pos, frame_orn = np.asarray(state[4]), np.asarray(state[5])
        handles[door] = frame_pos + quat_rotate(frame_orn, HANDLE_IN_LINK[door])
        joint_axis = p.getJointInfo(table.uid, index, physicsClientId=cid)[13]
        axes[door] = quat_rotate(frame_orn, joint_axis)
    return SceneState(
        tcp_position=np.asarray(link[0], dtype=np.float64),
        tcp_orientation=np.asarray(link[1], dtype=np.float64),
        tcp_speed=float(np.linalg.norm(link[6])),
        gripper_width=float(fingers[0][0] + fingers[1][0]),
        gripper_speed=float(fingers[0][1] + fingers[1][1]),
        gripper_command=1 if float(robot.gripper_action) > 0 else -1,
        blocks=blocks,
        contacts=contacts,
        held=frozenset(held),
        doors=doors,
        handles=handles,
        door_axes=axes,
    )
