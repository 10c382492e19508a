"""Scripted experts for CALVIN's tasks: feedback policies on the scene's true state.

An expert is built at the start of a subtask from the scene then (:class:`~.scene.SceneState`;
CALVIN's own task oracle judges every subtask against its start too) and is asked at every
environment step for a :class:`Command`: an absolute tool pose and a gripper command, what
calvin_env's absolute action carries. Each family below covers a group of task ids by
parameter (block colour, direction, door), not by copy:

* :class:`LiftExpert` (``lift_<colour>_block_{table,slider}``): above the block, down, close,
  up 10 cm.
* :class:`RotateExpert` (``rotate_<colour>_block_{left,right}``): grasp, raise 2 cm, turn
  85 deg about z, set down, open, back off.
* :class:`PushExpert` (``push_<colour>_block_{left,right}``): closed fingers behind the block,
  push it 13 cm along x, back off.
* :class:`DrawerExpert` (``open_drawer`` / ``close_drawer``): opening hooks the fingers,
  tilted 30 deg away from the table, into the gap behind the handle bar and pulls; closing
  pushes the bar's front face.
* :class:`SliderExpert` (``move_slider_{left,right}``): grasps the slider's handle bar and
  moves it 20 cm.
* :class:`StackExpert` (``stack_block``): with a block in the hand (after a lift), over the
  nearest other block on the table, down, open, back off.

Every expert is *stateless* given its start scene: the stage (approach, descend, grasp,
move, release, retreat) is read off the current scene each step (where the tool is relative
to its next waypoint, the gripper's command and opening, what the block touches, how far the
door or block has moved since the start). That is what lets the closed-loop ceiling
(:mod:`.oracle`) roll the expert forward from any state the policy's execution reaches, and
lets an expert recover when a grasp slips. Motion is a capped step toward the next waypoint:
the position command runs at most ``lead`` ahead of the measured tool, the orientation turns
at most ``turn`` per step (slerp), so the path between waypoints is a straight line in
Cartesian space at a speed the robot follows.

The geometry behind the numbers (handle positions, block sizes, where the tcp sits on the
fingers, why the drawer is hooked and not grasped) is in :mod:`.scene`.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Callable

import numpy as np

from patchalign.envs.calvin.scene import (
    BLOCK_SIZES,
    SceneState,
    approach_axis,
    down_orientation,
    tilted_down_orientation,
    yaw_of,
)

__all__ = [
    "EXPERT_TASKS",
    "Command",
    "DrawerExpert",
    "Expert",
    "LiftExpert",
    "MotionLimits",
    "PushExpert",
    "RotateExpert",
    "SliderExpert",
    "StackExpert",
    "expert_family",
    "make_expert",
]

OPEN, CLOSE = 1, -1
# CALVIN's home yaw: the tool starts (and is most at ease) near this rotation about z.
HOME_YAW = np.pi / 2
# Fingertips below the tcp (m); fully open opening (m).
TIP_BELOW_TCP = 0.023
OPEN_WIDTH = 0.08


@dataclass(frozen=True)
class Command:
    """One step's command: ``position`` (3,) world tcp, ``orientation`` (4,) xyzw, ``gripper`` +1/-1."""

    position: np.ndarray
    orientation: np.ndarray
    gripper: int

    def calvin_action(self) -> tuple[tuple[float, ...], tuple[float, ...], tuple[float]]:
        """calvin_env's absolute action ``((x, y, z), (ex, ey, ez), (g,))``, pybullet Euler."""
        from patchalign.envs.calvin.format import quaternion_to_euler_xyz

        euler = quaternion_to_euler_xyz(self.orientation)
        return (tuple(float(v) for v in self.position), tuple(float(v) for v in euler), (float(self.gripper),))


@dataclass(frozen=True)
class MotionLimits:
    """How fast an expert moves.

    Attributes:
        lead: free-space moves: the command runs at most this far (m) ahead of the measured tcp.
        fine_lead: the same near contact (descending onto a block, pushing, pulling).
        turn: orientation change per step (rad).
        reach: a waypoint counts as reached within this distance (m).
        settle_speed: the tool counts as at rest below this speed (m/s).
    """

    lead: float = 0.03
    fine_lead: float = 0.02
    turn: float = 0.12
    reach: float = 0.006
    settle_speed: float = 0.05

    def __post_init__(self) -> None:
        for name in ("lead", "fine_lead", "turn", "reach", "settle_speed"):
            if not getattr(self, name) > 0:
                raise ValueError(f"MotionLimits.{name} must be > 0, got {getattr(self, name)!r}")


def _slerp(q0: np.ndarray, q1: np.ndarray, max_angle: float) -> np.ndarray:
    """Turn from q0 toward q1 by at most ``max_angle`` (short arc)."""
    dot = float(np.dot(q0, q1))
    if dot < 0:
        q1, dot = -q1, -dot
    angle = 2.0 * np.arccos(min(1.0, dot))
    if angle <= max_angle or angle < 1e-9:
        return q1 / np.linalg.norm(q1)
    frac = max_angle / angle
    half = angle / 2.0
    out = (np.sin((1 - frac) * half) * q0 + np.sin(frac * half) * q1) / np.sin(half)
    return out / np.linalg.norm(out)


def _angle_between(q0: np.ndarray, q1: np.ndarray) -> float:
    return 2.0 * float(np.arccos(min(1.0, abs(float(np.dot(q0, q1))))))


def _wrap(angle: float) -> float:
    return float((angle + np.pi) % (2 * np.pi) - np.pi)


class Expert:
    """Base of the experts: the start scene, the motion limits and the capped step.

    Subclasses implement :meth:`act`. ``failure`` is set (to a reason) when the expert sees
    it cannot complete the task from here (e.g. the block it should stack left the hand); it
    then holds still.
    """

    def __init__(self, task: str, start: SceneState, limits: MotionLimits | None = None) -> None:
        self.task = task
        self.start = start
        self.limits = limits or MotionLimits()
        self.failure: str | None = None

    def act(self, scene: SceneState) -> Command:
        raise NotImplementedError

    # ---------------------------------------------------------------- helpers
    def toward(self, scene: SceneState, position: np.ndarray, orientation: np.ndarray, gripper: int,
               *, fine: bool = False) -> Command:
        """A capped step from the measured tool toward ``position`` / ``orientation``."""
        lead = self.limits.fine_lead if fine else self.limits.lead
        offset = np.asarray(position, dtype=np.float64) - scene.tcp_position
        distance = float(np.linalg.norm(offset))
        step = offset if distance <= lead else offset * (lead / distance)
        turned = _slerp(scene.tcp_orientation, np.asarray(orientation, dtype=np.float64), self.limits.turn)
        return Command(scene.tcp_position + step, turned, gripper)

    def hold(self, scene: SceneState, gripper: int | None = None) -> Command:
        return Command(scene.tcp_position.copy(), scene.tcp_orientation.copy(),
                       scene.gripper_command if gripper is None else gripper)

    def fail(self, scene: SceneState, reason: str) -> Command:
        self.failure = self.failure or reason
        return self.hold(scene)

    def at(self, scene: SceneState, position: np.ndarray, orientation: np.ndarray | None = None,
           *, tolerance: float | None = None, settled: bool = False) -> bool:
        """Whether the tool is within ``tolerance`` of ``position`` (and ~0.1 rad of
        ``orientation``, and at rest when ``settled``)."""
        close = np.linalg.norm(scene.tcp_position - position) <= (tolerance or self.limits.reach)
        if orientation is not None:
            close &= _angle_between(scene.tcp_orientation, orientation) < 0.1
        if settled:
            close &= scene.tcp_speed < self.limits.settle_speed
        return bool(close)

    def in_corridor(self, scene: SceneState, top: np.ndarray, bottom: np.ndarray, orientation: np.ndarray,
                    *, radius: float = 0.02) -> bool:
        """Whether the tool is on the segment ``top`` -> ``bottom`` (within ``radius``), oriented."""
        axis = bottom - top
        length = float(np.linalg.norm(axis))
        rel = scene.tcp_position - top
        along = float(np.dot(rel, axis) / length) if length > 0 else 0.0
        off = float(np.linalg.norm(rel - along / max(length, 1e-9) * axis)) if length > 0 else float(np.linalg.norm(rel))
        oriented = _angle_between(scene.tcp_orientation, orientation) < 0.15
        return bool(-0.01 <= along <= length + 0.01 and off <= radius and oriented)

    def approach_then(self, scene: SceneState, top: np.ndarray, bottom: np.ndarray, orientation: np.ndarray,
                      gripper: int) -> Command:
        """Go to ``top``, then down the corridor to ``bottom``."""
        if self.in_corridor(scene, top, bottom, orientation):
            return self.toward(scene, bottom, orientation, gripper, fine=True)
        if np.linalg.norm(scene.tcp_position - top) > 0.05 and scene.tcp_position[2] < top[2] - 0.02:
            # Low and far from the approach point (after a slipped grasp): rise first, so the
            # straight line to it does not sweep the table.
            rise = scene.tcp_position.copy()
            rise[2] = top[2]
            return self.toward(scene, rise, orientation, gripper)
        return self.toward(scene, top, orientation, gripper)


# ===================================================================== blocks
def grasp_yaw(scene: SceneState, colour: str, reference: float = HOME_YAW) -> float:
    """The tool yaw whose fingers close across the block's short side, nearest ``reference``.

    The fingers open along (-sin psi, cos psi, 0) and the block's short side is its y axis,
    (-sin theta, cos theta, 0): psi = theta mod pi (mod pi / 2 for a cube).
    """
    theta = scene.blocks[colour].yaw
    size = BLOCK_SIZES[colour]
    period = np.pi / 2 if abs(size[0] - size[1]) < 1e-6 else np.pi
    k = np.round((reference - theta) / period)
    return float(theta + k * period)


def grasp_position(scene: SceneState, colour: str) -> np.ndarray:
    # The tcp 1.2 cm above the block's centre puts the fingertips 1.1 cm above its base: the
    # pads hold the upper part of the block and miss the surface it stands on.
    return scene.blocks[colour].position + np.array([0.0, 0.0, 0.012])


class _GraspingExpert(Expert):
    """Shared by the experts that first grasp a block from above."""

    colour: str
    pregrasp_height = 0.07
    # Tool tilt about x (rad; > 0 leans the hand toward the robot) and a shift of the grasp
    # point toward the robot (m), for blocks under the cabinet's top board (see LiftExpert).
    tilt = 0.0
    shift_toward_robot = 0.0

    def grasp(self, scene: SceneState) -> Command:
        """Stages up to a closed grasp: approach, descend, close, wait; reopen on a miss."""
        yaw = grasp_yaw(scene, self.colour)
        orientation = tilted_down_orientation(yaw, self.tilt) if self.tilt else down_orientation(yaw)
        target = grasp_position(scene, self.colour)
        if self.shift_toward_robot:
            a, b, _ = BLOCK_SIZES[self.colour]
            theta = scene.blocks[self.colour].yaw
            half_y = 0.5 * (abs(np.sin(theta)) * a + abs(np.cos(theta)) * b)
            # Keep at least 1.2 cm of the block beyond the finger pads' centre.
            target = target - np.array([0.0, min(self.shift_toward_robot, max(0.0, half_y - 0.012)), 0.0])
        top = target + np.array([0.0, 0.0, self.pregrasp_height])
        if scene.gripper_command == CLOSE:
            if scene.gripper_width < 0.005:  # closed on nothing: open and try again
                return self.toward(scene, top, orientation, OPEN)
            return self.hold(scene, CLOSE)  # closing; the caller moves on once the block is held
        if scene.gripper_width < OPEN_WIDTH - 0.005:  # still opening
            return self.toward(scene, top, orientation, OPEN)
        # Close once at rest within 1.2 cm: over the shelf the arm's IK settles up to 7 mm
        # above a tilted target and creeps the rest at ~0.1 mm a step.
        if self.at(scene, target, orientation, tolerance=0.012, settled=True):
            return self.hold(scene, CLOSE)
        return self.approach_then(scene, top, target, orientation, OPEN)


class LiftExpert(_GraspingExpert):
    """``lift_<colour>_block_<surface>``: grasp and raise the block 10 cm (the oracle wants
    5 cm from the table, 3 cm from the slider's shelf)."""

    lift_height = 0.10

    def __init__(self, task: str, start: SceneState, colour: str, surface: str = "table",
                 limits: MotionLimits | None = None) -> None:
        super().__init__(task, start, limits)
        self.colour = colour
        if surface == "slider":
            # The shelf under the slider is open from above only up to y = 0.13, where the
            # cabinet's top board begins (underside z 0.63), and the right compartment's wall
            # at x = 0.16 rises with y along the panel's incline. The hand (9 cm thick,
            # 22 cm long along the fingers, from 6.4 to 17.6 cm above the tcp) strikes both
            # over a block at y = 0.09 when the tool points straight down: lean it 40 deg
            # toward the robot and grasp the block 1 cm nearer its front.
            self.tilt, self.shift_toward_robot = np.radians(40.0), 0.01
        self.lift_z = float(start.blocks[colour].position[2]) + 0.012 + self.lift_height

    def act(self, scene: SceneState) -> Command:
        if self.colour in scene.held and scene.gripper_command == CLOSE:
            up = scene.tcp_position.copy()
            up[2] = self.lift_z
            return self.toward(scene, up, scene.tcp_orientation, CLOSE)
        return self.grasp(scene)


class RotateExpert(_GraspingExpert):
    """``rotate_<colour>_block_{left,right}``: turn the block 85 deg about z (the oracle: more
    than 60 deg, tilt under 30 deg, moved under 10 cm, resting on something at the end)."""

    turn_angle = np.radians(85.0)
    raise_height = 0.02

    def __init__(self, task: str, start: SceneState, colour: str, direction: int,
                 limits: MotionLimits | None = None) -> None:
        super().__init__(task, start, limits)
        if direction not in (-1, 1):
            raise ValueError(f"RotateExpert direction must be +1 (left, counter-clockwise) or -1 (right), got {direction}")
        self.colour, self.direction = colour, direction
        self.rest_z = float(start.blocks[colour].position[2]) + 0.012

    def turned(self, scene: SceneState) -> float:
        """The block's rotation about z since the start, in the task's direction (rad)."""
        return self.direction * _wrap(scene.blocks[self.colour].yaw - self.start.blocks[self.colour].yaw)

    def act(self, scene: SceneState) -> Command:
        turned = self.turned(scene)
        held = self.colour in scene.held
        if scene.gripper_command == CLOSE and held:
            if turned < self.turn_angle - np.radians(5):
                yaw = yaw_of(scene.tcp_orientation) + self.direction * (self.turn_angle - turned)
                lifted = scene.tcp_position.copy()
                lifted[2] = self.rest_z + self.raise_height
                return self.toward(scene, lifted, down_orientation(yaw), CLOSE)
            if "table" in scene.contacts[self.colour] or scene.tcp_position[2] <= self.rest_z + 0.002:
                return self.hold(scene, OPEN)
            down = scene.tcp_position.copy()
            down[2] = self.rest_z
            return self.toward(scene, down, scene.tcp_orientation, CLOSE, fine=True)
        if turned >= self.turn_angle - np.radians(10):
            # Turned and let go: back off upward.
            up = scene.tcp_position.copy()
            up[2] = self.rest_z + 0.08
            return self.toward(scene, up, scene.tcp_orientation, OPEN)
        return self.grasp(scene)


class PushExpert(Expert):
    """``push_<colour>_block_{left,right}``: slide the block 13 cm along x (the oracle: more
    than 10 cm, touching the same surface at start and end)."""

    push_distance = 0.13

    def __init__(self, task: str, start: SceneState, colour: str, direction: int,
                 limits: MotionLimits | None = None) -> None:
        super().__init__(task, start, limits)
        if direction not in (-1, 1):
            raise ValueError(f"PushExpert direction must be +1 (right, +x) or -1 (left, -x), got {direction}")
        self.colour, self.direction = colour, direction
        # The fingers open along x (yaw pi/2), so the closed fingertips meet the block with
        # their 3.4 cm wide face.
        self.orientation = down_orientation(HOME_YAW)

    def half_extent_x(self, scene: SceneState) -> float:
        a, b, _ = BLOCK_SIZES[self.colour]
        yaw = scene.blocks[self.colour].yaw
        return 0.5 * (abs(np.cos(yaw)) * a + abs(np.sin(yaw)) * b)

    def act(self, scene: SceneState) -> Command:
        block = scene.blocks[self.colour].position
        moved = self.direction * (block[0] - self.start.blocks[self.colour].position[0])
        if moved >= self.push_distance - 0.005:
            up = scene.tcp_position.copy()
            up[2] = block[2] + 0.10
            return self.toward(scene, up, self.orientation, CLOSE)
        # tcp just behind the block (fingertips 1.1 cm thick each side of the tcp, 5 mm gap),
        # the fingertips 1 cm above the surface.
        behind = self.half_extent_x(scene) + 0.011 + 0.005
        contact = np.array([block[0] - self.direction * behind, block[1], block[2] - 0.02 + 0.01 + TIP_BELOW_TCP])
        gap = self.direction * (block[0] - scene.tcp_position[0]) - behind
        engaged = (abs(scene.tcp_position[1] - block[1]) < 0.015 and abs(scene.tcp_position[2] - contact[2]) < 0.01
                   and -0.01 < gap < 0.04)
        if engaged and scene.gripper_command == CLOSE:
            goal_x = self.start.blocks[self.colour].position[0] + self.direction * (self.push_distance + 0.005) \
                - self.direction * behind
            return self.toward(scene, np.array([goal_x, block[1], contact[2]]), self.orientation, CLOSE, fine=True)
        start = contact - np.array([self.direction * 0.02, 0.0, 0.0])
        return self.approach_then(scene, start + np.array([0.0, 0.0, 0.06]), start, self.orientation, CLOSE)


class StackExpert(Expert):
    """``stack_block``: with a block in the hand, set it on the nearest other block on the table
    and back off (the oracle: the block touches only blocks, and is at rest)."""

    # The front edge of the shelf under the slider (y of the plank's front, m).
    shelf_front_y = 0.016

    def __init__(self, task: str, start: SceneState, limits: MotionLimits | None = None) -> None:
        super().__init__(task, start, limits)
        held = sorted(start.held)
        self.colour = held[0] if held else None
        self.base = None
        if self.colour is not None:
            here = start.blocks[self.colour].position[:2]
            candidates = [c for c in start.blocks if c != self.colour and "table" in start.contacts.get(c, ())]
            if candidates:
                self.base = min(candidates, key=lambda c: float(np.linalg.norm(start.blocks[c].position[:2] - here)))

    def act(self, scene: SceneState) -> Command:
        if self.colour is None:
            return self.fail(scene, "stack_block needs a block in the hand; none is held")
        if self.base is None:
            return self.fail(scene, "no other block stands on the table to stack on")
        base = scene.blocks[self.base].position
        held = scene.blocks[self.colour].position
        offset = scene.tcp_position - held  # where the block sits in the hand
        # The held block's bottom 8 mm above the base block's top (both 4 cm tall).
        place = np.array([base[0], base[1], base[2] + 0.04 + 0.008]) + offset
        if scene.gripper_command == CLOSE:
            if self.colour not in scene.held:
                return self.fail(scene, f"the {self.colour} block left the hand before it was placed")
            if held[1] > self.shelf_front_y:
                # Lifted from the shelf under the slider: out to the front first, rising, as the
                # slider's inclined panel beside the block rises toward the back.
                out = np.array([scene.tcp_position[0], scene.tcp_position[1] - (held[1] - self.shelf_front_y + 0.03),
                                max(scene.tcp_position[2], place[2] + 0.05)])
                return self.toward(scene, out, scene.tcp_orientation, CLOSE)
            if self.at(scene, place, settled=True):
                return self.hold(scene, OPEN)
            return self.approach_then(scene, place + np.array([0.0, 0.0, 0.05]), place, scene.tcp_orientation, CLOSE)
        touched = scene.contacts[self.colour]
        if touched & {"table", "slider", "drawer", "other"}:
            return self.fail(scene, f"the {self.colour} block fell off the {self.base} block")
        if "robot" in touched and scene.gripper_width < OPEN_WIDTH - 0.005:
            return self.hold(scene, OPEN)  # opening
        up = scene.tcp_position.copy()
        up[2] = base[2] + 0.04 + 0.12
        return self.toward(scene, up, scene.tcp_orientation, OPEN)


# ====================================================================== doors
class DrawerExpert(Expert):
    """``open_drawer`` / ``close_drawer``: move the drawer 16 cm (the oracle: 12 cm).

    Opening: the hand is 9 cm thick across its fingers and cannot reach down into the 5.7 cm
    gap behind the handle bar from straight above without striking the table's apron, so the
    tool is tilted 30 deg about x (the hand leans out, away from the table), the open fingertips
    go into the gap 1 cm below the bar's top, close, and pull along the drawer's axis; then
    open and back out. Closing: closed fingertips against the bar's front face, push.
    """

    distance = 0.16

    def __init__(self, task: str, start: SceneState, direction: int, limits: MotionLimits | None = None) -> None:
        super().__init__(task, start, limits)
        if direction not in (-1, 1):
            raise ValueError(f"DrawerExpert direction must be +1 (open) or -1 (close), got {direction}")
        self.direction = direction
        if direction > 0:
            self.orientation = tilted_down_orientation(HOME_YAW, np.radians(30.0))
        else:
            self.orientation = down_orientation(HOME_YAW)
        self.approach = approach_axis(self.orientation)

    def contact_tcp(self, scene: SceneState) -> np.ndarray:
        """Where the tcp goes on the handle as it is now."""
        handle = scene.handles["drawer"]
        axis = scene.door_axes["drawer"]  # world direction of opening (-y)
        if self.direction > 0:
            # Fingertips in the gap: 4.5 cm behind the bar's centre, 1 cm below its centre.
            tips = handle - 0.045 * axis + np.array([0.0, 0.0, -0.01])
        else:
            # Fingertips (2.3 cm deep) 5 mm in front of the bar's front face (1.25 cm from its centre).
            tips = handle + (0.0125 + 0.0115 + 0.005) * axis
        return tips - TIP_BELOW_TCP * self.approach

    def act(self, scene: SceneState) -> Command:
        moved = self.direction * (scene.doors["drawer"] - self.start.doors["drawer"])
        axis = scene.door_axes["drawer"]
        contact = self.contact_tcp(scene)
        if moved >= self.distance - 0.005:
            if self.direction > 0 and scene.gripper_command == CLOSE:
                return self.hold(scene, OPEN)
            back = contact - 0.08 * self.approach + np.array([0.0, 0.0, 0.06])
            return self.toward(scene, back, self.orientation, scene.gripper_command)
        # On the handle's line of motion: near it sideways (pushing: at the bar's height within
        # 6 mm, so that the fingertips do not ride over its top), and from 1.5 cm short of the
        # contact point to 4 cm past it along the motion (the fingertips cross the gap to the
        # bar before it moves with them).
        motion = axis * self.direction
        offset = scene.tcp_position - contact
        along = float(np.dot(offset, motion))
        lateral = offset - float(np.dot(offset, axis)) * axis
        sideways = 0.012 if self.direction > 0 else self.limits.reach
        engaged = np.linalg.norm(lateral) < sideways and -0.015 < along < 0.04
        if self.direction > 0:
            if engaged and scene.gripper_command == OPEN:
                if self.at(scene, contact, tolerance=0.012, settled=True):
                    return self.hold(scene, CLOSE)
                return self.toward(scene, contact, self.orientation, OPEN, fine=True)
            gripper = OPEN
        else:
            gripper = CLOSE
        if engaged and scene.gripper_command == CLOSE:
            goal = contact + motion * (self.distance + 0.01 - moved)
            return self.toward(scene, goal, self.orientation, CLOSE, fine=True)
        top = contact - 0.09 * self.approach + (0.03 * axis if self.direction < 0 else 0.0)
        bottom = contact + (0.01 * axis if self.direction < 0 else 0.0)
        return self.approach_then(scene, top, bottom, self.orientation, gripper)


class SliderExpert(Expert):
    """``move_slider_{left,right}``: grasp the handle bar and move the slider 20 cm along its
    axis (the oracle: 15 cm), open, back off."""

    distance = 0.20

    def __init__(self, task: str, start: SceneState, direction: int, limits: MotionLimits | None = None) -> None:
        super().__init__(task, start, limits)
        if direction not in (-1, 1):
            raise ValueError(f"SliderExpert direction must be +1 (left: joint grows) or -1 (right), got {direction}")
        self.direction = direction
        # Fingers open along x: they straddle the 4.4 cm wide bar.
        self.orientation = down_orientation(HOME_YAW)

    def act(self, scene: SceneState) -> Command:
        moved = self.direction * (scene.doors["slider"] - self.start.doors["slider"])
        grasp = scene.handles["slider"].copy()
        top = grasp + np.array([0.0, 0.0, 0.07])
        if moved >= self.distance - 0.01:
            if scene.gripper_command == CLOSE:
                return self.hold(scene, OPEN)
            return self.toward(scene, top, self.orientation, OPEN)
        if scene.gripper_command == CLOSE:
            if scene.gripper_width < 0.02:  # missed the bar
                return self.toward(scene, top, self.orientation, OPEN)
            if scene.gripper_speed < -0.01:  # closing
                return self.hold(scene, CLOSE)
            goal = grasp + scene.door_axes["slider"] * self.direction * (self.distance + 0.01 - moved)
            return self.toward(scene, goal, self.orientation, CLOSE, fine=True)
        if scene.gripper_width < OPEN_WIDTH - 0.005:
            return self.toward(scene, top, self.orientation, OPEN)
        if self.at(scene, grasp, self.orientation, settled=True):
            return self.hold(scene, CLOSE)
        return self.approach_then(scene, top, grasp, self.orientation, OPEN)


# =================================================================== registry
_PATTERNS: list[tuple[re.Pattern[str], type[Expert], Callable[..., Expert]]] = [
    (re.compile(r"lift_(red|blue|pink)_block_(table|slider)"), LiftExpert,
     lambda task, start, m, limits: LiftExpert(task, start, m.group(1), m.group(2), limits)),
    (re.compile(r"rotate_(red|blue|pink)_block_(left|right)"), RotateExpert,
     lambda task, start, m, limits: RotateExpert(task, start, m.group(1), 1 if m.group(2) == "left" else -1, limits)),
    (re.compile(r"push_(red|blue|pink)_block_(left|right)"), PushExpert,
     lambda task, start, m, limits: PushExpert(task, start, m.group(1), -1 if m.group(2) == "left" else 1, limits)),
    (re.compile(r"(open|close)_drawer"), DrawerExpert,
     lambda task, start, m, limits: DrawerExpert(task, start, 1 if m.group(1) == "open" else -1, limits)),
    (re.compile(r"move_slider_(left|right)"), SliderExpert,
     lambda task, start, m, limits: SliderExpert(task, start, 1 if m.group(1) == "left" else -1, limits)),
    (re.compile(r"stack_block"), StackExpert, lambda task, start, m, limits: StackExpert(task, start, limits)),
]

# The CALVIN task ids with an expert.
EXPERT_TASKS: tuple[str, ...] = (
    *(f"lift_{c}_block_{s}" for c in ("red", "blue", "pink") for s in ("table", "slider")),
    *(f"rotate_{c}_block_{d}" for c in ("red", "blue", "pink") for d in ("left", "right")),
    *(f"push_{c}_block_{d}" for c in ("red", "blue", "pink") for d in ("left", "right")),
    "open_drawer", "close_drawer", "move_slider_left", "move_slider_right", "stack_block",
)  # fmt: skip


def _match(task: str) -> tuple[re.Match[str], type[Expert], Callable[..., Expert]]:
    for pattern, family, build in _PATTERNS:
        match = pattern.fullmatch(task)
        if match:
            return match, family, build
    raise ValueError(f"no scripted expert for CALVIN task {task!r}; experts exist for {list(EXPERT_TASKS)}")


def expert_family(task: str) -> str:
    """The name of the expert class that performs ``task`` (e.g. ``"LiftExpert"``)."""
    return _match(task)[1].__name__


def make_expert(task: str, start: SceneState, limits: MotionLimits | None = None) -> Expert:
    """The expert of CALVIN task ``task`` for a subtask starting in ``start``.

    Raises:
        ValueError: no expert for this task (listing the tasks that have one).
    """
    match, _, build = _match(task)
    return build(task, start, match, limits)
