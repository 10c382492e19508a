"""The Meta-World v3 tasks: names, language instructions, experts, task sets, workspace.

PatchAlign is language-conditioned, while Meta-World tasks are identified
by a name only. This module gives every one of the 50 v3 tasks a sentence
a person would say to ask for it, the scripted expert that demonstrates it
(``metaworld.policies``), the 11 "medium" tasks of 3D Diffusion Policy's
Meta-World protocol (the public anchor for this benchmark, formats.md), the
workspaces that point clouds are cropped to (with and without the table
plane) and named camera placements (e.g. 3D Diffusion Policy's camera).

Nothing here imports metaworld at import time; :func:`available_tasks` and
:func:`expert_policy` import it when called.
"""

from __future__ import annotations

from typing import Any

from patchalign.envs.rendering import CameraPlacement
from patchalign.errors import InvalidInputError
from patchalign.geometry import WorkspaceBounds

# The 50 v3 tasks of metaworld 3.1.1, in alphabetical order. Used for
# validation messages without importing metaworld; `available_tasks()` gives
# the list of the installed version.
TASK_NAMES: tuple[str, ...] = (
    "assembly-v3",
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "button-press-topdown-v3",
    "button-press-topdown-wall-v3",
    "button-press-v3",
    "button-press-wall-v3",
    "coffee-button-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "dial-turn-v3",
    "disassemble-v3",
    "door-close-v3",
    "door-lock-v3",
    "door-open-v3",
    "door-unlock-v3",
    "drawer-close-v3",
    "drawer-open-v3",
    "faucet-close-v3",
    "faucet-open-v3",
    "hammer-v3",
    "hand-insert-v3",
    "handle-press-side-v3",
    "handle-press-v3",
    "handle-pull-side-v3",
    "handle-pull-v3",
    "lever-pull-v3",
    "peg-insert-side-v3",
    "peg-unplug-side-v3",
    "pick-out-of-hole-v3",
    "pick-place-v3",
    "pick-place-wall-v3",
    "plate-slide-back-side-v3",
    "plate-slide-back-v3",
    "plate-slide-side-v3",
    "plate-slide-v3",
    "push-back-v3",
    "push-v3",
    "push-wall-v3",
    "reach-v3",
    "reach-wall-v3",
    "shelf-place-v3",
    "soccer-v3",
    "stick-pull-v3",
    "stick-push-v3",
    "sweep-into-v3",
    "sweep-v3",
    "window-close-v3",
    "window-open-v3",
)

# 3D Diffusion Policy's "medium" difficulty group on Meta-World.
MEDIUM_TASKS: tuple[str, ...] = (
    "basketball-v3",
    "bin-picking-v3",
    "box-close-v3",
    "coffee-pull-v3",
    "coffee-push-v3",
    "hammer-v3",
    "peg-insert-side-v3",
    "push-wall-v3",
    "soccer-v3",
    "sweep-v3",
    "sweep-into-v3",
)

# Named groups accepted wherever a task list is parsed (the CLI).
TASK_SETS: dict[str, tuple[str, ...]] = {"all": TASK_NAMES, "medium": MEDIUM_TASKS}

# One sentence per task, as a person would ask for it.
INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "pick up the nut and put it on the peg",
    "basketball-v3": "pick up the ball and drop it into the basketball hoop",
    "bin-picking-v3": "pick up the cube from the left bin and place it into the right bin",
    "box-close-v3": "pick up the lid and put it on the box to close it",
    "button-press-topdown-v3": "press the button down from the top",
    "button-press-topdown-wall-v3": "reach over the wall and press the button down from the top",
    "button-press-v3": "press the button on the front of the box",
    "button-press-wall-v3": "reach around the wall and press the button",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "pick the nut up off the peg",
    "door-close-v3": "push the door closed",
    "door-lock-v3": "turn the lock on the door to lock it",
    "door-open-v3": "pull the door open by its handle",
    "door-unlock-v3": "turn the lock on the door to unlock it",
    "drawer-close-v3": "push the drawer closed",
    "drawer-open-v3": "pull the drawer open",
    "faucet-close-v3": "turn the faucet handle to close the tap",
    "faucet-open-v3": "turn the faucet handle to open the tap",
    "hammer-v3": "pick up the hammer and hammer the nail into the wall",
    "hand-insert-v3": "push the block into the hole in the table",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "peg-insert-side-v3": "pick up the peg and insert it sideways into the hole",
    "peg-unplug-side-v3": "pull the peg out of the hole sideways",
    "pick-out-of-hole-v3": "pick the puck up out of the hole and lift it to the goal",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "pick-place-wall-v3": "pick up the puck, lift it over the wall and place it at the goal",
    "plate-slide-back-side-v3": "slide the plate sideways back into the cabinet",
    "plate-slide-back-v3": "slide the plate back into the cabinet",
    "plate-slide-side-v3": "slide the plate sideways into the cabinet",
    "plate-slide-v3": "slide the plate into the cabinet",
    "push-back-v3": "push the puck backwards to the goal",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck around the wall to the goal",
    "reach-v3": "move the gripper to the goal",
    "reach-wall-v3": "reach over the wall to the goal",
    "shelf-place-v3": "pick up the block and place it on the shelf",
    "soccer-v3": "kick the ball into the goal",
    "stick-pull-v3": "grab the stick and use it to pull the thermos to the goal",
    "stick-push-v3": "grab the stick and use it to push the thermos to the goal",
    "sweep-into-v3": "sweep the cube into the hole",
    "sweep-v3": "sweep the cube off the edge of the table",
    "window-close-v3": "slide the window closed",
    "window-open-v3": "slide the window open",
}

# Expert classes whose names break the pattern "Sawyer<CamelCaseTask>V3Policy".
_EXPERT_NAME_EXCEPTIONS: dict[str, str] = {
    "peg-insert-side-v3": "SawyerPegInsertionSideV3Policy",
}

# The table workspace point clouds are cropped to, in world metres. It holds
# the objects, goals and tool-centre point of every task's expert episodes
# (measured over 3 seeded expert episodes of each of the 50 tasks: x in
# [-0.50, 0.51], y in [0.37, 0.92], z in [-0.02, 0.45]) with a margin for the
# objects' extent and the gripper's fingers and wrist above the tool centre.
# The lower z keeps the table top (z = 0) and the holes cut into it. Every
# store collected so far records this box in its collect settings.
TABLE_WORKSPACE = WorkspaceBounds(lower=(-0.6, 0.25, -0.05), upper=(0.6, 1.05, 0.6))

# Height of the table top in world metres: the top face of the table's box
# geom, where back-projected table pixels land within 1e-4 m at 128x128.
TABLE_TOP_Z = 0.0
# The tasks with a hole in the table use a raised table with its own top
# (measured from the cloud: the mode of its z, for all 50 tasks).
RAISED_TABLE_TOP_Z: dict[str, float] = {"hand-insert-v3": 0.05, "sweep-into-v3": 0.05, "pick-out-of-hole-v3": 0.054}
# How far above the table top the above-table crop starts: far above the
# depth error of table pixels, below the top of any object lying on it.
TABLE_CLEARANCE = 0.005

# TABLE_WORKSPACE without the table plane of the 47 tasks whose table top is
# at TABLE_TOP_Z (use above_table_workspace(task) for any task), so the 3D
# tokens are spent on objects, goals, fixtures and the arm rather than on
# the flat table, which was most of the points.
ABOVE_TABLE_WORKSPACE = WorkspaceBounds(lower=(-0.6, 0.25, TABLE_TOP_Z + TABLE_CLEARANCE), upper=(0.6, 1.05, 0.6))

# The crop MetaWorldEnv applies unless told otherwise. It stays the table
# box: collection and evaluation build their envs with it, so changing it
# would change the clouds a stored checkpoint is evaluated on without a trace.
DEFAULT_WORKSPACE = TABLE_WORKSPACE

# Named workspaces, for command lines and stored settings (workspace_named
# gives a task's own above-table box).
WORKSPACES: dict[str, WorkspaceBounds] = {"table": TABLE_WORKSPACE, "above_table": ABOVE_TABLE_WORKSPACE}

# Camera placements accepted wherever a camera name is: a model camera moved
# to another pose when the env is built (see rendering.CameraPlacement).
# corner2_dp3: 3D Diffusion Policy's Meta-World camera, corner2 moved to
# (0.75, 0.075, 0.7) with its orientation kept (metaworld 3.x ships the same
# pose as the camera corner4). Closer to the table than corner2, the table,
# objects and gripper fill far more of the image.
CAMERA_PLACEMENTS: dict[str, CameraPlacement] = {
    "corner2_dp3": CameraPlacement(base="corner2", position=(0.75, 0.075, 0.7)),
}


def table_top_z(task: str) -> float:
    """World height (m) of the table top of ``task``."""
    return RAISED_TABLE_TOP_Z.get(validate_task(task), TABLE_TOP_Z)


def region_floor(task: str) -> float:
    """World height (m) at or below which ``task``'s points are support surface, not scene: its
    own table top plus :data:`TABLE_CLEARANCE`. Collection records it with every episode and the
    rollout hands it to the policy with every observation (``Observation.region_floor``), so a
    policy's point branch leaves the table out on the raised tables too."""
    return table_top_z(task) + TABLE_CLEARANCE


def above_table_workspace(task: str) -> WorkspaceBounds:
    """:data:`ABOVE_TABLE_WORKSPACE` with its lower z above ``task``'s own table top.

    For the tasks with a hole in the table this also drops the inside of the
    hole (the RGB still shows it).
    """
    lower = (*ABOVE_TABLE_WORKSPACE.lower[:2], table_top_z(task) + TABLE_CLEARANCE)
    return WorkspaceBounds(lower=lower, upper=ABOVE_TABLE_WORKSPACE.upper)


def workspace_named(name: str, task: str) -> WorkspaceBounds:
    """The workspace called ``name`` (``"table"`` or ``"above_table"``) for ``task``.

    Raises:
        ValueError: for an unknown name (listing the names) or task.
    """
    validate_task(task)
    if name not in WORKSPACES:
        raise InvalidInputError(f"unknown Meta-World workspace {name!r}; known: {sorted(WORKSPACES)}")
    return above_table_workspace(task) if name == "above_table" else WORKSPACES[name]


def validate_task(task: str) -> str:
    """Return ``task`` if it is a Meta-World v3 task name.

    Raises:
        ValueError: listing the valid names.
    """
    if task not in INSTRUCTIONS:
        raise InvalidInputError(
            f"unknown Meta-World task {task!r}; valid v3 tasks are: {', '.join(TASK_NAMES)} "
            f"(or the sets {sorted(TASK_SETS)})"
        )
    return task


def parse_task_list(spec: str) -> list[str]:
    """Parse a comma-separated task list; ``all`` and ``medium`` name task sets.

    Args:
        spec: e.g. ``"pick-place-v3,reach-v3"`` or ``"medium"``.

    Returns:
        The task names in the given order, duplicates removed.

    Raises:
        ValueError: for an empty list or an unknown name.
    """
    names: list[str] = []
    for item in (part.strip() for part in spec.split(",")):
        if not item:
            continue
        for task in TASK_SETS.get(item, (item,)):
            if validate_task(task) not in names:
                names.append(task)
    if not names:
        raise InvalidInputError(f"no task given in {spec!r}; valid v3 tasks are: {', '.join(TASK_NAMES)}")
    return names


def instruction_for(task: str) -> str:
    """The natural-language instruction of a task."""
    return INSTRUCTIONS[validate_task(task)]


def expert_class_name(task: str) -> str:
    """Name of the scripted expert class in ``metaworld.policies``.

    ``"pick-place-v3"`` -> ``"SawyerPickPlaceV3Policy"``, except for the
    classes named in ``_EXPERT_NAME_EXCEPTIONS``.
    """
    validate_task(task)
    if task in _EXPERT_NAME_EXCEPTIONS:
        return _EXPERT_NAME_EXCEPTIONS[task]
    stem = task.removesuffix("-v3")
    return "Sawyer" + "".join(part.capitalize() for part in stem.split("-")) + "V3Policy"


def expert_policy(task: str) -> Any:
    """A new instance of the task's scripted expert.

    Its ``get_action(obs)`` maps the 39-d Meta-World state observation to a
    4-d action (see :class:`patchalign.envs.metaworld.env.MetaWorldEnv`).
    """
    from patchalign.envs.metaworld._deps import import_metaworld

    import_metaworld()
    import metaworld.policies as policies

    name = expert_class_name(task)
    cls = getattr(policies, name, None)
    if cls is None:
        raise RuntimeError(f"metaworld.policies has no class {name} for task {task!r}; is metaworld >= 3.1.1 installed?")
    return cls()


def available_tasks() -> list[str]:
    """The v3 task names of the installed metaworld, sorted."""
    from patchalign.envs.metaworld._deps import import_metaworld

    metaworld = import_metaworld()
    return sorted(metaworld.env_dict.ALL_V3_ENVIRONMENTS)

