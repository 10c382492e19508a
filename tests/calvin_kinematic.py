"""A kinematic stand-in for calvin_env that makes the scripted experts earn their success.

It implements the simulator interface the collector, the ceiling and the evaluation use
(``patchalign.envs.calvin.sim.Sim``) with CALVIN's scene-D geometry (``scene.py``'s numbers)
and contact rules that fail a wrong expert:

* a block is held only when the gripper closes with the tcp at the block's grasp height
  (within 1.5 cm) and the finger axis across the block's short side (within 15 deg); a held
  block moves and turns with the tool; released, it falls onto what is below it (another block
  within 3 cm: stacked);
* the drawer opens only while the fingertips are *behind* its handle bar (in the gap between
  bar and front face, below the bar's top) and move away from the table; it closes only while
  they press the bar's front face; fingertips that come down on the bar stop on top of it;
* the slider moves only while the closed fingers hold its handle bar (straddling it along x);
* a block slides along x only when closed fingertips at its height press its side.

The task oracle (:class:`KinematicOracle`) follows CALVIN's rules for these tasks (lift by
5 / 3 cm, held, from its surface; drawer 12 cm, slider 15 cm, push 10 cm, rotation 60 deg
resting on a surface, stack: resting on a block only).
"""

from __future__ import annotations

import copy
from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

from patchalign.envs.calvin.format import STANDARD_STATIC_CAMERA, CalvinStaticCamera
from patchalign.envs.calvin.scene import (
    BLOCK_SIZES,
    BlockPose,
    SceneState,
    approach_axis,
    finger_axis,
    quat_multiply,
    quat_rotate,
)

REST_Z = 0.46
SHELF_FRONT_Y = 0.016
CAMERA_H, CAMERA_W = 20, 24


def _yaw_quat(yaw: float) -> np.ndarray:
    return np.array([0.0, 0.0, np.sin(yaw / 2), np.cos(yaw / 2)])


def _euler_to_quat(euler) -> np.ndarray:
    from patchalign.envs.calvin.format import euler_xyz_to_quaternion

    return euler_xyz_to_quaternion(np.asarray(euler, dtype=np.float64))


def _yaw(q: np.ndarray) -> float:
    x = quat_rotate(q, (1.0, 0.0, 0.0))
    return float(np.arctan2(x[1], x[0]))


@dataclass
class _State:
    tcp: np.ndarray
    orientation: np.ndarray
    command: int = 1
    width: float = 0.08
    speed: float = 0.0
    width_speed: float = 0.0
    blocks: dict = field(default_factory=dict)  # colour -> [position (3,), quaternion (4,)]
    held: str | None = None
    held_offset: np.ndarray | None = None  # block position - tcp, in the tool's yaw frame
    held_yaw: float = 0.0  # block yaw - tool yaw
    on: dict = field(default_factory=dict)  # colour -> "table" | "slider" | other colour
    drawer: float = 0.0
    slider: float = 0.0
    slider_held: bool = False


class KinematicCalvin:
    """The stand-in simulator (module docstring). ``steps`` counts executed steps."""

    def __init__(self, *, fail_after_steps: int | None = None) -> None:
        cfg = STANDARD_STATIC_CAMERA
        self.camera = CalvinStaticCamera.look_at(cfg["look_from"], cfg["look_at"], cfg["up_vector"], 10.0,
                                                 CAMERA_W, CAMERA_H)
        self.state: _State | None = None
        self.steps = 0
        self.renders = 0
        self.fail_after_steps = fail_after_steps
        self.closed = False

    # --------------------------------------------------------------- interface
    def reset(self, state) -> dict:
        robot, scene = np.asarray(state.robot_obs, float), np.asarray(state.scene_obs, float)
        blocks, on = {}, {}
        for colour, start in (("red", 6), ("blue", 12), ("pink", 18)):
            pos = scene[start:start + 3].copy()
            blocks[colour] = [pos, _euler_to_quat(scene[start + 3:start + 6])]
            on[colour] = "slider" if pos[1] > SHELF_FRONT_Y else "table"
        self.state = _State(tcp=robot[:3].copy(), orientation=_euler_to_quat(robot[3:6]),
                            command=1 if robot[14] > 0 else -1, width=float(robot[6]), blocks=blocks, on=on,
                            drawer=float(scene[1]), slider=float(scene[0]))
        return self._obs(render=True)

    def step(self, action, *, render: bool):
        self.steps += 1
        if self.fail_after_steps is not None and self.steps > self.fail_after_steps:
            raise KeyboardInterrupt("simulated interruption")
        (x, y, z), euler, (g,) = action
        s = self.state
        before_tcp, before_width = s.tcp.copy(), s.width
        before_tips = self.tips()
        target = np.array([x, y, z], float)
        move = target - s.tcp
        norm = np.linalg.norm(move)
        new_tcp = s.tcp + (move if norm <= 0.03 else move * 0.03 / norm)
        new_orientation = _euler_to_quat(euler)
        yaw_change = _yaw(new_orientation) - _yaw(s.orientation)
        s.tcp, s.orientation = new_tcp, new_orientation
        self._stop_on_bar(before_tips)
        s.command = 1 if g > 0 else -1
        self._gripper()
        self._carry(yaw_change)
        self._drawer(before_tips)
        self._slider(before_tcp)
        self._push(before_tips)
        s.speed = float(np.linalg.norm(s.tcp - before_tcp)) * 30
        s.width_speed = (s.width - before_width) * 30
        return self._obs(render=render), self.get_info()

    def render(self) -> dict:
        return self._obs(render=True)

    def get_info(self) -> dict:
        return {"scene": copy.deepcopy(self.scene())}

    def scene(self) -> SceneState:
        s = self.state
        contacts = {}
        for colour in s.blocks:
            touched = {s.on[colour]} if s.on.get(colour) else set()
            if s.held == colour:
                touched.add("robot")
            for other, below in s.on.items():
                if below == colour:
                    touched.add(other)
            contacts[colour] = frozenset(touched)
        return SceneState(
            tcp_position=s.tcp.copy(), tcp_orientation=s.orientation.copy(), tcp_speed=s.speed,
            gripper_width=s.width, gripper_speed=s.width_speed, gripper_command=s.command,
            blocks={c: BlockPose(p.copy(), q.copy()) for c, (p, q) in s.blocks.items()},
            contacts=contacts, held=frozenset({s.held} if s.held else ()),
            doors={"drawer": s.drawer, "slider": s.slider},
            handles={"drawer": np.array([0.18, -0.25 - s.drawer, 0.36]), "slider": np.array([0.04 - s.slider, -0.02, 0.515])},
            door_axes={"drawer": np.array([0.0, -1.0, 0.0]), "slider": np.array([-1.0, 0.0, 0.0])},
        )

    @contextmanager
    def branch(self):
        saved = copy.deepcopy(self.state), self.steps
        try:
            yield
        finally:
            self.state, self.steps = saved

    def close(self) -> None:
        self.closed = True

    # ------------------------------------------------------------------ rules
    def tips(self) -> np.ndarray:
        return self.state.tcp + 0.023 * approach_axis(self.state.orientation)

    def _stop_on_bar(self, before_tips: np.ndarray) -> None:
        """Fingertips coming down onto the drawer's handle bar stop on its top."""
        s, tips = self.state, self.tips()
        bar_y = -0.25 - s.drawer
        over_bar = abs(tips[1] - bar_y) < 0.0125 + 0.0115 and 0.06 < tips[0] < 0.30
        if over_bar and before_tips[2] >= 0.381 and tips[2] < 0.381:
            s.tcp = s.tcp + np.array([0.0, 0.0, 0.381 - tips[2]])

    def _gripper(self) -> None:
        s = self.state
        if s.command > 0:
            s.width = min(0.08, s.width + 0.03)
            if s.held and s.width > 0.045:
                self._release()
            s.slider_held = False
            return
        if s.held or s.slider_held:
            return
        was_open = s.width > 0.045  # only fingers open wider than a block can close around one
        s.width = max(0.0, s.width - 0.03)
        if not was_open:
            return
        for colour, (pos, quat) in s.blocks.items():
            near = np.linalg.norm(s.tcp[:2] - pos[:2]) < 0.015 and abs(s.tcp[2] - (pos[2] + 0.012)) < 0.015
            fingers, short = finger_axis(s.orientation), quat_rotate(quat, (0.0, 1.0, 0.0))
            cos = abs(float(np.dot(fingers, short)))
            if BLOCK_SIZES[colour][0] == BLOCK_SIZES[colour][1]:
                cos = max(cos, abs(float(np.dot(fingers, quat_rotate(quat, (1.0, 0.0, 0.0))))))
            if near and cos > np.cos(np.radians(15)):
                s.held, s.width = colour, 0.04
                s.held_offset = quat_rotate(_yaw_quat(-_yaw(s.orientation)), pos - s.tcp)
                s.held_yaw = _yaw(quat) - _yaw(s.orientation)
                s.on[colour] = s.on.get(colour)  # still touching its surface until lifted
                return
        handle = np.array([0.04 - s.slider, -0.02, 0.515])
        if np.linalg.norm(s.tcp - handle) < 0.015 and abs(finger_axis(s.orientation)[0]) > 0.95:
            s.slider_held, s.width = True, 0.044

    def _carry(self, yaw_change: float) -> None:
        s = self.state
        if not s.held:
            return
        pos, _ = s.blocks[s.held]
        new = s.tcp + quat_rotate(_yaw_quat(_yaw(s.orientation)), s.held_offset)
        surface = self._support_z(s.held, new)
        new[2] = max(new[2], surface)
        s.blocks[s.held] = [new, _yaw_quat(_yaw(s.orientation) + s.held_yaw)]
        s.on[s.held] = self._support(s.held, new) if new[2] <= surface + 0.002 else None

    def _support(self, colour: str, pos: np.ndarray) -> str:
        s = self.state
        for other, (opos, _) in s.blocks.items():
            if other != colour and np.linalg.norm(opos[:2] - pos[:2]) < 0.03 and opos[2] < pos[2] - 0.01:
                return other
        return "slider" if pos[1] > SHELF_FRONT_Y else "table"

    def _support_z(self, colour: str, pos: np.ndarray) -> float:
        below = self._support(colour, pos)
        if below in self.state.blocks:
            return float(self.state.blocks[below][0][2]) + 0.04
        return REST_Z

    def _release(self) -> None:
        s = self.state
        colour = s.held
        pos, quat = s.blocks[colour]
        below = self._support(colour, pos)
        pos = pos.copy()
        pos[2] = self._support_z(colour, pos)
        s.blocks[colour] = [pos, quat]
        s.on[colour] = below
        s.held = None

    def _drawer(self, before_tips: np.ndarray) -> None:
        s, tips = self.state, self.tips()
        bar_y = -0.25 - s.drawer
        in_band = 0.06 < tips[0] < 0.30 and 0.33 < tips[2] < 0.381
        if not in_band:
            return
        back_face, front_face = bar_y + 0.0125, bar_y - 0.0125
        if before_tips[1] - 0.0115 >= back_face - 1e-6 and tips[1] - 0.0115 < back_face:  # pulled from behind
            s.drawer = float(np.clip(-0.25 - (tips[1] - 0.0115 - 0.0125), 0.0, 0.22))
        elif before_tips[1] + 0.0115 <= front_face + 1e-6 and tips[1] + 0.0115 > front_face:  # pushed from the front
            s.drawer = float(np.clip(-0.25 - (tips[1] + 0.0115 + 0.0125), 0.0, 0.22))

    def _slider(self, before_tcp: np.ndarray) -> None:
        s = self.state
        if s.slider_held:
            s.slider = float(np.clip(s.slider - (s.tcp[0] - before_tcp[0]), 0.0, 0.28))

    def _push(self, before_tips: np.ndarray) -> None:
        s, tips = self.state, self.tips()
        if s.command > 0 or s.held:
            return
        for colour, (pos, quat) in s.blocks.items():
            a, b, _ = BLOCK_SIZES[colour]
            yaw = _yaw(quat)
            half_x = 0.5 * (abs(np.cos(yaw)) * a + abs(np.sin(yaw)) * b)
            half_y = 0.5 * (abs(np.sin(yaw)) * a + abs(np.cos(yaw)) * b)
            if not (pos[2] - 0.02 <= tips[2] <= pos[2] + 0.02 and abs(tips[1] - pos[1]) < half_y + 0.011):
                continue
            for side in (-1, 1):  # side: where the tips are relative to the block
                face = pos[0] + side * (half_x + 0.011)
                if side * (before_tips[0] - face) >= -1e-6 and side * (tips[0] - face) < 0:
                    pos[0] = tips[0] - side * (half_x + 0.011)

    def _obs(self, *, render: bool) -> dict:
        s = self.state
        from patchalign.envs.calvin.format import quaternion_to_euler_xyz

        robot = np.zeros(15)
        robot[:3], robot[3:6], robot[6], robot[14] = s.tcp, quaternion_to_euler_xyz(s.orientation), s.width, s.command
        scene = np.zeros(24)
        scene[0], scene[1] = s.slider, s.drawer
        for colour, start in (("red", 6), ("blue", 12), ("pink", 18)):
            pos, quat = s.blocks[colour]
            scene[start:start + 3], scene[start + 3:start + 6] = pos, quaternion_to_euler_xyz(quat)
        obs = {"robot_obs": robot, "scene_obs": scene}
        if render:
            self.renders += 1
            rng = np.random.default_rng(self.steps)
            obs["rgb_obs"] = {"rgb_static": rng.integers(0, 256, (CAMERA_H, CAMERA_W, 3), dtype=np.uint8)}
            obs["depth_obs"] = {"depth_static": rng.uniform(3.5, 5.0, (CAMERA_H, CAMERA_W)).astype(np.float32)}
        return obs


class KinematicOracle:
    """CALVIN's task rules for the tasks with experts, on the stand-in's infos."""

    def get_task_info_for_set(self, start_info: dict, end_info: dict, tasks: set) -> set:
        return {t for t in tasks if self.done(t, start_info["scene"], end_info["scene"])}

    @staticmethod
    def done(task: str, a: SceneState, b: SceneState) -> bool:
        parts = task.split("_")
        if task in ("open_drawer", "close_drawer"):
            return (b.doors["drawer"] - a.doors["drawer"]) * (1 if task == "open_drawer" else -1) > 0.12
        if task.startswith("move_slider"):
            return (b.doors["slider"] - a.doors["slider"]) * (1 if parts[2] == "left" else -1) > 0.15
        if task == "stack_block":
            return any(set(b.contacts[c]) and set(b.contacts[c]) <= set(b.blocks) and not (set(a.contacts[c]) & set(a.blocks))
                       for c in b.blocks)
        colour = parts[1]
        pa, pb = a.blocks[colour].position, b.blocks[colour].position
        if parts[0] == "lift":
            rise = 0.03 if parts[3] == "slider" else 0.05
            return pb[2] - pa[2] > rise and colour in b.held and parts[3] in a.contacts[colour]
        if parts[0] == "push":
            sign = -1 if parts[3] == "left" else 1
            return (pb[0] - pa[0]) * sign > 0.1 and "table" in b.contacts[colour] and colour not in b.held
        if parts[0] == "rotate":
            sign = 1 if parts[3] == "left" else -1
            turn = sign * ((_yaw(b.blocks[colour].orientation) - _yaw(a.blocks[colour].orientation) + np.pi) % (2 * np.pi) - np.pi)
            return turn > np.radians(60) and np.linalg.norm(pb - pa) < 0.1 and bool(set(b.contacts[colour]) - {"robot"})
        raise ValueError(task)


def start_state(*, drawer: float = 0.0, slider: float = 0.0, blocks: dict | None = None, gripper: float = 1.0):
    """An InitialState with CALVIN's home pose and the given scene."""
    from patchalign.envs.calvin.evaluate import InitialState

    robot = np.array([0.02586889, -0.2313129, 0.5712808, 3.09045411, -0.02908596, 1.50013585, 0.07999963,
                      -1.21779124, 1.03987629, 2.11978254, -2.34205014, -0.87015899, 1.64119093, 0.55344928, gripper])
    scene = np.zeros(24)
    scene[0], scene[1] = slider, drawer
    layout = blocks or {"red": (0.05, -0.12, REST_Z, 1.7), "blue": (0.23, -0.12, REST_Z, 1.4), "pink": (0.07, 0.092, 0.461, 1.5)}
    for colour, start in (("red", 6), ("blue", 12), ("pink", 18)):
        x, y, z, yaw = layout[colour]
        scene[start:start + 3], scene[start + 5] = (x, y, z), yaw
    return InitialState(robot, scene)
