"""What a CALVIN subtask did, from the simulator's true state: where a failed trial stopped.

A success rate says how often a policy solved a task, not where the others went wrong. For
every subtask the evaluation runs, :class:`SubtaskTrace` reads the scene (:mod:`.scene`, the
experts' privileged view) after every step and keeps

* ``closest_cm``: how near the tool came to the task's object (the block's centre, or the
  drawer's or slider's handle point);
* ``held``: whether the fingers held it (blocks: both fingers touch it; the drawer's and the
  slider's handle: the gripper was closed within :data:`HANDLE_GRASP_CM` of the handle point;
  the drawer is pulled with the fingertips behind its bar, so it needs no grasp);
* ``progress``: how far the object went toward the goal, in the task's own unit (lift: the
  block's highest rise, cm; push: its travel along the push direction, cm; rotate: its yaw
  change in the asked direction, degrees; drawer and slider: the joint's travel toward the
  goal, cm; stack: 1 when the block ends resting on another block, else 0);
* ``phase``: the first stage a failed subtask did not complete: ``"approach"`` (the tool never
  came within :data:`REACH_CM`), ``"grasp"`` (reached, never held; tasks that need a grasp),
  ``"contact"`` (push, drawer: reached, the object did not move), ``"move"`` (held or pushed, the object
  moved less than the task's oracle asks), or ``"release"`` (stack: the block left the hand
  but does not rest on a block); ``"success"`` for solved subtasks.

The task's object and direction come from the task's scripted expert (:func:`.experts.make_expert`),
so the trace and the demonstrations agree on what "the block" and "left" mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from patchalign.envs.calvin.experts import EXPERT_TASKS, make_expert
from patchalign.envs.calvin.scene import SceneState

__all__ = ["HANDLE_GRASP_CM", "MOVED", "PHASES", "REACH_CM", "SubtaskTrace", "start_trace"]

# In order of progress; "setup": the trial was lost in a setup subtask (stack_block's lift).
PHASES = ("setup", "approach", "grasp", "contact", "move", "release", "success")

# The tool is "at" the object within 5 cm of a block's centre or a handle point: a grasp puts
# the tcp 1-3 cm from either.
REACH_CM = 5.0
# A door's handle counts as held when the gripper is closed this near its handle point.
HANDLE_GRASP_CM = 3.0
# Below these, the object did not move (progress units: cm, or degrees for rotations).
MOVED = {"cm": 1.0, "deg": 5.0}

# expert class -> (the object it works on, progress unit, whether the task needs a grasp)
_FAMILIES = {
    "LiftExpert": ("block", "cm", True),
    "RotateExpert": ("block", "deg", True),
    "PushExpert": ("block", "cm", False),
    "StackExpert": ("block", "stacked", True),
    "DrawerExpert": ("drawer", "cm", False),  # pulled by fingertips behind the handle bar, not grasped
    "SliderExpert": ("slider", "cm", True),
}


@dataclass
class SubtaskTrace:
    """The running record of one subtask (module docstring). Feed it every scene with
    :meth:`update`; :meth:`summary` gives the record."""

    task: str
    start: SceneState

    def __post_init__(self) -> None:
        self.expert = make_expert(self.task, self.start)
        self.family = type(self.expert).__name__
        self.kind, self.unit, self.needs_grasp = _FAMILIES[self.family]
        self.colour = getattr(self.expert, "colour", None)
        self.direction = int(getattr(self.expert, "direction", 1))
        self.closest_cm = float("inf")
        self.final_cm = float("nan")
        self.held = False
        self.held_now = False
        self.progress = 0.0
        self.final_progress = 0.0
        self.update(self.start)

    def _object_position(self, scene: SceneState) -> np.ndarray | None:
        if self.kind == "block":
            if self.colour is None or self.colour not in scene.blocks:
                return None
            return scene.blocks[self.colour].position
        return scene.handles.get(self.kind)

    def _progress(self, scene: SceneState) -> float:
        if self.kind in ("drawer", "slider"):
            return 100.0 * self.direction * (scene.doors[self.kind] - self.start.doors[self.kind])
        if self.colour is None or self.colour not in scene.blocks:
            return 0.0
        now, then = scene.blocks[self.colour], self.start.blocks[self.colour]
        if self.family == "LiftExpert":
            return 100.0 * float(now.position[2] - then.position[2])
        if self.family == "PushExpert":
            return 100.0 * self.direction * float(now.position[0] - then.position[0])
        if self.family == "RotateExpert":
            return float(np.degrees(self.expert.turned(scene)))
        # stack: resting on blocks only, out of the hand
        touches = scene.contacts.get(self.colour, frozenset())
        on_block = bool(touches) and all(t in scene.blocks for t in touches)
        return float(on_block and self.colour not in scene.held)

    def update(self, scene: SceneState) -> None:
        """Take the scene after a step."""
        position = self._object_position(scene)
        if position is not None:
            distance = 100.0 * float(np.linalg.norm(scene.tcp_position - position))
            self.closest_cm = min(self.closest_cm, distance)
            self.final_cm = distance
            if self.kind == "block":
                self.held_now = self.colour in scene.held
                self.held |= self.held_now
            else:
                self.held |= scene.gripper_command < 0 and distance <= HANDLE_GRASP_CM
        self.final_progress = self._progress(scene)
        self.progress = max(self.progress, self.final_progress)

    def phase(self, success: bool) -> str:
        if success:
            return "success"
        if self.closest_cm > REACH_CM:
            return "approach"
        if self.family == "StackExpert":
            return "move" if self.held_now else "release"
        if self.needs_grasp and not self.held:
            return "grasp"
        if not self.needs_grasp and self.progress < MOVED[self.unit]:
            return "contact"
        return "move"

    def summary(self, success: bool) -> dict[str, Any]:
        """``{"phase", "closest_cm", "final_cm", "held", "progress", "final_progress", "unit"}``
        (``progress`` the best over the subtask, ``final_progress`` at its end; the distances
        ``None`` when the object was never in the scene, e.g. stack_block with no block held)."""
        measured = np.isfinite(self.closest_cm)
        return {"phase": self.phase(success),
                "closest_cm": round(self.closest_cm, 2) if measured else None,
                "final_cm": round(self.final_cm, 2) if measured else None,
                "held": bool(self.held), "progress": round(self.progress, 2),
                "final_progress": round(self.final_progress, 2), "unit": self.unit}


def start_trace(task: str, sim: Any) -> SubtaskTrace | None:
    """A trace of ``task`` from the current scene of ``sim``, or ``None`` where the simulator
    cannot read its scene (fakes of calvin_env) or the task has no scripted expert."""
    if task not in EXPERT_TASKS:
        return None
    try:
        start = sim.scene()
    except NotImplementedError:
        return None
    return SubtaskTrace(task, start)
