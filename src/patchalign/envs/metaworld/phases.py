"""What a Meta-World episode did, read from the simulator's state: the phases it reached, where it ended.

A success rate says how often a policy solves a task, not what the other episodes did. Every
evaluation episode therefore also records, cheaply (no rendering, a few vector norms a step),
when it first reached each phase of the task and where it stopped. The phases are those of
Meta-World's own reward terms (``compute_reward`` / ``evaluate_state`` of each v3 env):

============  ===========================================================================
phase         the episode ended here when it ...
============  ===========================================================================
approach      never brought the tool-centre point near the object
grasp         got near but never held (grasp family) or moved (push family) the object
transport     held or moved the object, but it never came within ``tolerance +``
              :data:`PLACE_MARGIN` of the goal
place         brought the object to within ``tolerance + PLACE_MARGIN`` of the goal and did
              not finish: the last centimetres, a lid or peg that does not go in, a nail not
              fully driven. (An episode ends at its first success, so "success lost
              afterwards" cannot happen here.)
success       Meta-World reported ``info["success"]``
============  ===========================================================================

An episode's ending phase is the furthest of these it reached, in this order; the step at
which each was first reached is recorded too.

Definitions, per task (:class:`PhaseRule`, the table :data:`PHASE_RULES`):

- *hand*: the tool-centre point (``MetaWorldEnv.tcp_position``, what Meta-World's
  ``tcp_to_obj`` measures from); *object*: the state observation's first object
  (``state[4:7]``, the body each env's reward treats as "obj"); *goal*: ``state[36:39]``.
- *near*: hand-to-object distance <= ``near``. Meta-World's ``near_object`` threshold (3 cm;
  5 cm for basketball), except where the object's reference point is not where it is held or
  pushed, so that the expert itself does not always come that close: the soccer ball (its centre is
  2.6 cm behind the surface the fingers push; the expert comes no closer than 3.1 cm), the
  hammer (its body centre lies off the handle; the expert holds it 2.6-3 cm away) and the
  box lid (its body centre lies below the handle; held 2-3.5 cm away).
- *grasped* (grasp family: basketball, bin-picking, box-close, hammer, peg-insert-side and
  the other pick tasks): near, the gripper closed (openness < :data:`CLOSED_OPENNESS`) and the
  object lifted by ``lift`` above its height at the step it was first near. Meta-World's own
  ``grasp_success`` is not used: in box-close and hammer it is "the gripper command is
  >= 0" (``reward_grab >= 0.5``), whatever the gripper holds; elsewhere it is a lift above
  the height after the reset, which untouched objects pass or move by on their own (measured
  over 300 steps of holding still: the hammer settles 3.5 cm upwards, the lid of box-close
  falls 8.6 cm onto the table, the cube of bin-picking slides up to 1.9 cm in its bin).
  ``lift`` is the lift of those tasks' ``grasp_success`` (3 cm basketball, 1 cm peg, 2 cm
  otherwise).
- *in contact* (push family: soccer, push-wall, coffee-push, coffee-pull, sweep, sweep-into
  and the other tasks that slide or push an object): the object moved :data:`MOVE_THRESHOLD`
  in the table plane from where the reset left it (untouched, they stay within 3 mm).
  Meta-World's ``grasp_success`` means something else there: for soccer and push-wall both
  finger pads on the object and a lift of 2 cm, which a push need not do; for coffee-push,
  coffee-pull, sweep and sweep-into both pads pressing on it (a pinch, where a push with
  one finger also moves it).
- *object-to-goal*: the distance whose threshold is the task's success, so that "within
  tolerance" means what success means: Meta-World's ``info["obj_to_target"]`` where it is
  that distance (most tasks; e.g. peg-insert-side measures the peg's head, sweep-into the
  table-plane distance), the state's object-to-goal distance for box-close (success: < 8 cm),
  and for hammer, whose success is the nail driven 9 of its 10 cm (``NailSlideJoint > 0.09``),
  the distance of the nail (the second object, ``state[11:14]``) from the goal.
  ``tolerance`` is the success threshold of that distance.

Tasks outside the table (the 39 tasks not in the eleven "medium" ones) get a generic rule,
marked ``"rule": "generic"`` in the record: the push family (the grasp family for the pick
tasks of :data:`GENERIC_GRASP_TASKS`), 3 cm near, 5 cm tolerance, ``obj_to_target`` where
the env's info carries a distance. Meta-World info keys a task lacks are not needed; every
numeric key it has is kept as it was at the last step (``info_final``).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from patchalign.envs.metaworld.tasks import validate_task

__all__ = [
    "CLOSED_OPENNESS", "FAMILIES", "MOVE_THRESHOLD", "PHASES", "PHASE_RULES", "PLACE_MARGIN", "PhaseRule",
    "PhaseTracker", "StepState", "count_endings", "ending_phase", "phase_rule", "tracker_for",
]

# In order of progress; an episode ends in the furthest it reached.
PHASES = ("approach", "grasp", "transport", "place", "success")
FAMILIES = ("grasp", "push")
GOAL_DISTANCES = ("info", "object", "second_object")

# Beyond the success tolerance, how close (m) to the goal counts as "the last centimetres".
PLACE_MARGIN = 0.03
# Table-plane displacement (m) of the object that counts as the robot having moved it; the
# objects of the push tasks stay within 3 mm of their reset position untouched.
MOVE_THRESHOLD = 0.01
# Openness (1 = open) below which the gripper counts as closed: fingers closed on the objects
# of the eleven medium tasks read 0.2-0.5, on nothing 0.
CLOSED_OPENNESS = 0.8


@dataclass(frozen=True)
class PhaseRule:
    """How the phases of one task are read from its state (module docstring).

    Attributes:
        family: ``"grasp"`` (the object must be held) or ``"push"`` (slid or pushed).
        near: hand-to-object distance (m) that counts as near the object.
        tolerance: object-to-goal distance (m) of success.
        goal_distance: ``"info"`` (Meta-World's ``obj_to_target``), ``"object"``
            (``|state[4:7] - goal|``) or ``"second_object"`` (``|state[11:14] - goal|``).
        lift: grasp family: height (m) above the object's height when first near that,
            with a closed gripper near it, counts as held.
        generic: the rule is the default for a task without its own entry.
    """

    family: str
    near: float
    tolerance: float
    goal_distance: str = "info"
    lift: float = 0.02
    generic: bool = False

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"PhaseRule.family must be one of {FAMILIES}, got {self.family!r}")
        if self.goal_distance not in GOAL_DISTANCES:
            raise ValueError(f"PhaseRule.goal_distance must be one of {GOAL_DISTANCES}, got {self.goal_distance!r}")
        for name in ("near", "tolerance", "lift"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value < 1.0:
                raise ValueError(f"PhaseRule.{name} must be a distance in (0, 1) m, got {value!r}")


# The eleven medium tasks, from each env's evaluate_state / compute_reward (metaworld 3.1.1).
PHASE_RULES: dict[str, PhaseRule] = {
    "basketball-v3": PhaseRule("grasp", near=0.05, tolerance=0.08, lift=0.03),
    "bin-picking-v3": PhaseRule("grasp", near=0.03, tolerance=0.05),
    # The lid's body centre sits below its handle; the expert holds it 2-3.5 cm away.
    "box-close-v3": PhaseRule("grasp", near=0.04, tolerance=0.08, goal_distance="object"),
    "coffee-pull-v3": PhaseRule("push", near=0.03, tolerance=0.07),
    "coffee-push-v3": PhaseRule("push", near=0.03, tolerance=0.07),
    # Success is the nail driven (NailSlideJoint > 0.09 of its 0.1 m): the nail's distance.
    "hammer-v3": PhaseRule("grasp", near=0.04, tolerance=0.01, goal_distance="second_object"),
    "peg-insert-side-v3": PhaseRule("grasp", near=0.03, tolerance=0.07, lift=0.01),
    "push-wall-v3": PhaseRule("push", near=0.03, tolerance=0.07),
    # The ball's centre is 2.6 cm inside it: the expert pushes from 3.1-3.8 cm.
    "soccer-v3": PhaseRule("push", near=0.05, tolerance=0.07),
    "sweep-v3": PhaseRule("push", near=0.03, tolerance=0.05),
    "sweep-into-v3": PhaseRule("push", near=0.03, tolerance=0.05),
}

# Tasks outside PHASE_RULES whose object is picked up (the rest default to the push family).
GENERIC_GRASP_TASKS = frozenset({
    "assembly-v3", "disassemble-v3", "pick-out-of-hole-v3", "pick-place-v3", "pick-place-wall-v3",
    "shelf-place-v3", "stick-pull-v3", "stick-push-v3",
})
# Tasks whose info["obj_to_target"] is a constant 0 (not a distance): the state's is used.
_NO_INFO_DISTANCE = frozenset({"assembly-v3", "box-close-v3", "disassemble-v3", "door-open-v3", "hammer-v3"})


def phase_rule(task: str) -> PhaseRule:
    """The rule of ``task``: its own entry of :data:`PHASE_RULES`, or the generic one."""
    validate_task(task)
    if task in PHASE_RULES:
        return PHASE_RULES[task]
    return PhaseRule("grasp" if task in GENERIC_GRASP_TASKS else "push", near=0.03, tolerance=0.05,
                     goal_distance="object" if task in _NO_INFO_DISTANCE else "info", generic=True)


@dataclass(frozen=True)
class StepState:
    """What the phases read of one state.

    Attributes:
        hand: ``(3,)`` tool-centre point (m, world).
        obj: ``(3,)`` the first object's position (``state[4:7]``).
        second: ``(3,)`` the second object's position (``state[11:14]``; zeros where none).
        goal: ``(3,)`` the goal (``state[36:39]``).
        openness: gripper openness in [0, 1] (1 = open).
        info: Meta-World's info dict of the step that led here (empty after a reset).
    """

    hand: np.ndarray
    obj: np.ndarray
    second: np.ndarray
    goal: np.ndarray
    openness: float
    info: Mapping[str, Any]

    @classmethod
    def from_env(cls, env: Any, proprio: np.ndarray | None = None) -> "StepState":
        """The current state of a :class:`~.env.MetaWorldEnv` (``proprio``: its ``(8,)`` proprio
        state when the caller has it already)."""
        state = env.state_observation
        proprio = env.proprio() if proprio is None else proprio
        return cls(hand=np.asarray(proprio[:3], dtype=np.float64), obj=state[4:7], second=state[11:14],
                   goal=state[36:39], openness=float(proprio[7]), info=env.last_info)


def ending_phase(*, success: bool, near_step: int | None, grasp_step: int | None, close_step: int | None) -> str:
    """The furthest phase an episode reached (module docstring)."""
    if success:
        return "success"
    if close_step is not None:
        return "place"
    if grasp_step is not None:
        return "transport"
    if near_step is not None:
        return "grasp"
    return "approach"


def _number(value: Any) -> float | None:
    try:
        number = float(value)
    except (TypeError, ValueError):
        return None
    return number if math.isfinite(number) else None


def _vector(values: Iterable[float]) -> list[float]:
    return [round(float(v), 4) for v in values]


def _distance(value: float | None) -> float | None:
    return None if value is None else round(float(value), 4)


class PhaseTracker:
    """Follows one episode step by step and summarises it (module docstring).

    ``start(state)`` after the reset, ``update(step, state)`` after every env step (``step``:
    the 0-based index of the step, as ``success_step`` counts), then ``summary(success=...)``.
    Keeps only first steps, minima and the last state: O(1) memory per episode.
    """

    def __init__(self, rule: PhaseRule, *, name: str = "generic") -> None:
        self.rule = rule
        self.name = name
        self._started = False

    def start(self, state: StepState) -> None:
        self._start_obj = np.array(state.obj, dtype=np.float64)
        self._rest_z: float | None = None
        self.near_step: int | None = None
        self.grasp_step: int | None = None
        self.close_step: int | None = None
        self.within_tolerance_step: int | None = None
        self.gripper_closed_step: int | None = None
        self.min_goal: float | None = None
        self.min_goal_step: int | None = None
        self.min_hand_obj: float | None = None
        self._goal_source = self.rule.goal_distance
        self._held = False
        self._last: StepState = state
        self._last_goal: float | None = self._goal_distance(state, after_reset=True)
        self._steps = 0
        self._started = True

    def _goal_distance(self, state: StepState, *, after_reset: bool = False) -> float | None:
        source = self.rule.goal_distance
        if source == "info":
            value = _number(state.info.get("obj_to_target"))
            if value is not None:
                return value
            if not after_reset:  # the info of this task has no distance: measure it
                self._goal_source = "object"
            source = "object"
        point = state.second if source == "second_object" else state.obj
        return float(np.linalg.norm(np.asarray(point, dtype=np.float64) - np.asarray(state.goal, dtype=np.float64)))

    def update(self, step: int, state: StepState) -> None:
        if not self._started:
            raise RuntimeError("PhaseTracker.update before start")
        rule = self.rule
        obj = np.asarray(state.obj, dtype=np.float64)
        hand_obj = float(np.linalg.norm(np.asarray(state.hand, dtype=np.float64) - obj))
        near = hand_obj <= rule.near
        closed = state.openness < CLOSED_OPENNESS
        if near and self.near_step is None:
            self.near_step, self._rest_z = step, float(obj[2])
        if closed and self.gripper_closed_step is None:
            self.gripper_closed_step = step
        if rule.family == "grasp":
            self._held = bool(near and closed and self._rest_z is not None and obj[2] - self._rest_z >= rule.lift)
            engaged = self._held
        else:
            engaged = float(np.linalg.norm(obj[:2] - self._start_obj[:2])) >= MOVE_THRESHOLD
        if engaged and self.grasp_step is None:
            self.grasp_step = step
        goal = self._goal_distance(state)
        if goal is not None:
            if self.min_goal is None or goal < self.min_goal:
                self.min_goal, self.min_goal_step = goal, step
            if goal <= rule.tolerance + PLACE_MARGIN and self.close_step is None:
                self.close_step = step
            if goal <= rule.tolerance and self.within_tolerance_step is None:
                self.within_tolerance_step = step
        if self.min_hand_obj is None or hand_obj < self.min_hand_obj:
            self.min_hand_obj = hand_obj
        self._last, self._last_goal, self._steps = state, goal, step + 1

    def summary(self, *, success: bool) -> dict[str, Any]:
        """The episode's record (JSON-ready; distances in m and info values rounded to 1e-4)."""
        if not self._started:
            raise RuntimeError("PhaseTracker.summary before start")
        last = self._last
        hand, obj = np.asarray(last.hand, dtype=np.float64), np.asarray(last.obj, dtype=np.float64)
        info = {str(k): round(v, 4) for k, v in ((k, _number(v)) for k, v in last.info.items()) if v is not None}
        return {
            "phase": ending_phase(success=success, near_step=self.near_step, grasp_step=self.grasp_step,
                                  close_step=self.close_step),
            "rule": self.name,
            "family": self.rule.family,
            "goal_distance": self._goal_source,
            "near_step": self.near_step,
            "grasp_step": self.grasp_step,
            "close_step": self.close_step,
            "within_tolerance_step": self.within_tolerance_step,
            "gripper_closed_step": self.gripper_closed_step,
            "min_object_to_goal": _distance(self.min_goal),
            "min_object_to_goal_step": self.min_goal_step,
            "final_object_to_goal": _distance(self._last_goal),
            "min_hand_to_object": _distance(self.min_hand_obj),
            "final_hand_to_object": _distance(float(np.linalg.norm(hand - obj))),
            "final_hand": _vector(hand),
            "final_object": _vector(obj),
            "final_goal": _vector(last.goal),
            "final_openness": round(float(last.openness), 3),
            "held_at_end": self._held if self.rule.family == "grasp" else None,
            "info_final": info,
        }


def count_endings(records: Iterable[Mapping[str, Any]]) -> dict[str, int]:
    """How many of the episode ``records`` (:meth:`PhaseTracker.summary`) ended in each phase."""
    counts = {phase: 0 for phase in PHASES}
    for record in records:
        phase = record.get("phase")
        if phase in counts:
            counts[phase] += 1
    return counts


def tracker_for(task: str) -> PhaseTracker:
    """A :class:`PhaseTracker` with ``task``'s rule (named ``task``, or ``"generic"``)."""
    rule = phase_rule(task)
    return PhaseTracker(rule, name="generic" if rule.generic else task)
