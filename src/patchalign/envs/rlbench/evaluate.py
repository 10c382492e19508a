"""RLBench evaluation in keypose mode (method spec §7, paper Table I).

Protocol (the paper follows 3D Diffuser Actor's single-view GNFactor setting):
the front RGB-D camera only, the 10 GNFactor tasks, 25 test episodes per
task, at most 20 keyposes per episode; each predicted keypose is reached by
RLBench's motion planner (``MoveArmThenGripper(EndEffectorPoseViaPlanning(),
Discrete())``), and an episode succeeds when the task's reward reaches 1.
A planning failure (no path, no IK solution) ends that episode as a failure
and is counted separately.

The simulator is injected: :func:`evaluate_rlbench` takes an ``env_factory``
returning an object with

* ``get_task(name) -> task_env`` and ``shutdown()``;
* ``recoverable_errors``: exception types that mean "this action could not
  be executed" (RLBench: ``InvalidActionError``, PyRep's ``IKError`` and
  ``ConfigurationPathError``);

and ``task_env`` with RLBench's ``TaskEnvironment`` interface:
``sample_variation() -> int``, ``reset() -> (descriptions, obs)``,
``step(action (8,)) -> (obs, reward, terminate)``. Observations carry
``{cam}_rgb`` (H, W, 3) uint8, ``{cam}_point_cloud`` (H, W, 3) world xyz,
``gripper_pose`` (7: xyz + quaternion **xyzw**) and ``gripper_open``.
:func:`make_rlbench_env` builds the real one (needs CoppeliaSim, PyRep and
RLBench; :data:`RLBENCH_INSTALL` says how). The adapter was written against
RLBench's documented interface and tested with a fake; it has not been run
against the real simulator here.
"""

from __future__ import annotations

import logging
import random
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from patchalign.envs.runner import StepOutcome, run_closed_loop
from patchalign.errors import InvalidInputError, MissingExtraError
from patchalign.policy.closed_loop import ClosedLoop, Observation, Predictor

logger = logging.getLogger(__name__)

__all__ = [
    "GNFACTOR_TASKS",
    "RLBENCH_INSTALL",
    "RLBenchEvalConfig",
    "RLBenchNotInstalledError",
    "evaluate_rlbench",
    "keypose_to_rlbench_action",
    "make_rlbench_env",
    "rlbench_observation",
]

# The single-view benchmark's tasks (GNFactor's 10, as in 3DDA and the paper).
GNFACTOR_TASKS: tuple[str, ...] = (
    "close_jar",
    "open_drawer",
    "sweep_to_dustpan_of_size",
    "meat_off_grill",
    "turn_tap",
    "slide_block_to_color_target",
    "put_item_in_drawer",
    "reach_and_drag",
    "push_buttons",
    "stack_blocks",
)

RLBENCH_INSTALL = """\
RLBench evaluation needs CoppeliaSim 4.1, PyRep and RLBench (3D Diffuser Actor uses PerAct's fork,
which defines the task variations of these tasks):
  1. download CoppeliaSim_Edu_V4_1_0 (Ubuntu build) from coppeliarobotics.com, unpack it, and
     export COPPELIASIM_ROOT=/path/to/CoppeliaSim_Edu_V4_1_0_Ubuntu20_04
     export LD_LIBRARY_PATH=$LD_LIBRARY_PATH:$COPPELIASIM_ROOT
     export QT_QPA_PLATFORM_PLUGIN_PATH=$COPPELIASIM_ROOT
  2. git clone https://github.com/stepjam/PyRep.git && pip install -r PyRep/requirements.txt && pip install -e PyRep
  3. git clone https://github.com/MohitShridhar/RLBench.git && cd RLBench && git checkout -b peract --track origin/peract
     && pip install -r requirements.txt && pip install -e .
  4. on a machine without a display, run under a virtual X server: xvfb-run -a patchalign eval ...
(3DDA also notes that close_jar's success condition in that fork needs the fix of MohitShridhar/RLBench pull request 1.)"""


class RLBenchNotInstalledError(MissingExtraError):
    """rlbench / PyRep / CoppeliaSim are not importable."""


@dataclass
class RLBenchEvalConfig:
    """How the RLBench evaluation runs.

    Attributes:
        tasks: RLBench task names.
        episodes_per_task: test episodes per task and seed (paper: 25).
        max_keyposes: predictions per episode before it counts as a failure (3DDA: 20).
        cameras: observed cameras, in the policy's camera order (paper: front).
        image_size: (H, W) rendered by RLBench (3DDA: 256 x 256).
        nhist: gripper states in the history (3DDA: 3).
        headless: run CoppeliaSim without a window.
        gripper_threshold: openness above this opens the gripper.
    """

    tasks: tuple[str, ...] = GNFACTOR_TASKS
    episodes_per_task: int = 25
    max_keyposes: int = 20
    cameras: tuple[str, ...] = ("front",)
    image_size: tuple[int, int] = (256, 256)
    nhist: int = 3
    headless: bool = True
    gripper_threshold: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            raise InvalidInputError(f"RLBenchEvalConfig.tasks must be a list of names, got the string {self.tasks!r}")
        self.tasks = tuple(self.tasks)
        self.cameras = tuple(self.cameras)
        if not self.tasks or not self.cameras:
            raise InvalidInputError("RLBenchEvalConfig: tasks and cameras must be non-empty")
        for name in ("episodes_per_task", "max_keyposes", "nhist"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise InvalidInputError(f"RLBenchEvalConfig.{name} must be an int >= 1, got {value!r}")
        if not 0.0 < self.gripper_threshold < 1.0:
            raise InvalidInputError("RLBenchEvalConfig.gripper_threshold must be in (0, 1), got "
                                    f"{self.gripper_threshold}")


# ------------------------------------------------------------------- batches
def _rlbench_pose(obs: Any) -> np.ndarray:
    """RLBench's gripper state -> our (8,) pose (RLBench's quaternion is already xyzw)."""
    from patchalign.envs.rlbench.format import poses_to_xyzw

    pose = np.concatenate([np.asarray(obs.gripper_pose, dtype=np.float64).reshape(7), [float(obs.gripper_open)]])
    return poses_to_xyzw(pose[None], order="xyzw", name="RLBench observation gripper_pose")[0]


def rlbench_observation(obs: Any, instruction: str, cameras: Sequence[str], task: str) -> Observation:
    """An RLBench observation -> the benchmark-neutral :class:`Observation`.

    ``rgb`` (ncam, 3, H, W) as RLBench gives it (uint8 or float in [0, 1]), ``pcd``
    (ncam, 3, H, W) world xyz, ``pose`` (8,) xyzw.
    """
    rgbs, pcds = [], []
    for camera in cameras:
        rgb = getattr(obs, f"{camera}_rgb", None)
        pcd = getattr(obs, f"{camera}_point_cloud", None)
        if rgb is None or pcd is None:
            raise ValueError(f"RLBench observation has no {camera}_rgb / {camera}_point_cloud (enable them in the ObservationConfig)")
        rgb, pcd = np.asarray(rgb), np.asarray(pcd, dtype=np.float32)
        if rgb.ndim != 3 or rgb.shape[2] != 3 or pcd.shape != rgb.shape:
            raise ValueError(f"{camera}: expected rgb and point cloud of shape (H, W, 3), got {rgb.shape} and {pcd.shape}")
        rgbs.append(rgb.transpose(2, 0, 1))
        pcds.append(pcd.transpose(2, 0, 1))
    return Observation(pose=_rlbench_pose(obs), instruction=instruction, task=task, rgb=np.stack(rgbs),
                       pcd=np.stack(pcds))


def keypose_to_rlbench_action(pose: np.ndarray, *, gripper_threshold: float = 0.5) -> np.ndarray:
    """Our (8,) keypose -> RLBench's action: xyz, quaternion xyzw, gripper 1 open / 0 closed."""
    action = np.asarray(pose, dtype=np.float64).reshape(8).copy()
    action[7] = 1.0 if action[7] > gripper_threshold else 0.0
    return action


# -------------------------------------------------------------- episode loop
@dataclass
class EpisodeOutcome:
    """How one episode ended."""

    success: bool
    keyposes: int
    reason: str  # "success", "planning_failure", "terminated", "max_keyposes"


def run_episode(task_env: Any, predictor: Predictor, config: RLBenchEvalConfig, task: str, rng: random.Random, recoverable: tuple[type[BaseException], ...]) -> EpisodeOutcome:
    """One test episode: reset, then predict and execute keyposes until success or a limit
    (the shared loop of :mod:`patchalign.envs.runner`, one keypose per step)."""
    descriptions, obs = task_env.reset()
    descriptions = [d for d in descriptions if isinstance(d, str) and d.strip()]
    if not descriptions:
        raise ValueError(f"RLBench task {task} returned no instruction text on reset")
    instruction = rng.choice(descriptions)
    policy = ClosedLoop(predictor, nhist=config.nhist, horizon=1, replan_every=1)
    policy.reset()

    def step(keypose: np.ndarray, images: bool) -> StepOutcome:
        action = keypose_to_rlbench_action(keypose, gripper_threshold=config.gripper_threshold)
        try:
            raw, reward, terminate = task_env.step(action)
        except recoverable as err:
            logger.info("%s: keypose %d could not be executed (%s: %s); episode failed", task, policy.predictions - 1,
                        type(err).__name__, err)
            return StepOutcome(None, done=True, reason="planning_failure")
        if reward >= 1.0:
            return StepOutcome(None, success=True)
        if terminate:
            return StepOutcome(None, done=True, reason="terminated")
        return StepOutcome(rlbench_observation(raw, instruction, config.cameras, task))

    first = rlbench_observation(obs, instruction, config.cameras, task)
    result = run_closed_loop(policy, step, first, max_steps=config.max_keyposes)
    reason = "max_keyposes" if result.reason == "max_steps" else result.reason
    return EpisodeOutcome(result.success, result.steps, reason)


def _seed_everything(seed: int) -> None:
    # RLBench samples variations and scene layouts with numpy's and Python's global RNGs.
    import torch

    np.random.seed(seed)
    random.seed(seed)
    torch.manual_seed(seed)


def evaluate_rlbench(
    predictor: Predictor,
    config: RLBenchEvalConfig | None = None,
    *,
    seeds: Sequence[int] = (0,),
    env_factory: Callable[[RLBenchEvalConfig], Any] | None = None,
    checkpoint: str | None = None,
) -> dict[str, Any]:
    """Evaluate a keypose predictor on RLBench tasks.

    Args:
        predictor: ``batch -> (1, 1, 8)`` next keypose (xyzw quaternion).
        config: the protocol (default: the paper's).
        seeds: one full evaluation per seed.
        env_factory: ``config -> environment`` (default :func:`make_rlbench_env`).
        checkpoint: recorded in the results.

    Returns:
        results in the format of :func:`patchalign.envs.report.write_report`,
        with per-task ``episodes`` and failure counts per reason.
    """
    config = config or RLBenchEvalConfig()
    env = (env_factory or make_rlbench_env)(config)
    recoverable = tuple(getattr(env, "recoverable_errors", ()))
    tasks: dict[str, dict[str, Any]] = {
        t: {"successes": [], "episodes": config.episodes_per_task, "outcomes": []} for t in config.tasks
    }
    try:
        for seed in seeds:
            for task in config.tasks:
                _seed_everything(int(seed))
                rng = random.Random(int(seed))
                task_env = env.get_task(task)
                counts = {"success": 0, "planning_failure": 0, "terminated": 0, "max_keyposes": 0}
                for episode in range(config.episodes_per_task):
                    task_env.sample_variation()
                    outcome = run_episode(task_env, predictor, config, task, rng, recoverable)
                    counts[outcome.reason] += 1
                    logger.info("%s seed %s episode %d: %s after %d keyposes", task, seed, episode, outcome.reason, outcome.keyposes)
                tasks[task]["successes"].append(counts["success"] / config.episodes_per_task)
                tasks[task]["outcomes"].append(counts)
                logger.info("%s seed %s: %d/%d successes", task, seed, counts["success"], config.episodes_per_task)
    finally:
        env.shutdown()
    return {
        "benchmark": "rlbench",
        "checkpoint": checkpoint,
        "seeds": [int(s) for s in seeds],
        "tasks": tasks,
        "meta": {
            "protocol": "keypose, motion planning between keyposes",
            "cameras": list(config.cameras),
            "image_size": list(config.image_size),
            "max_keyposes": config.max_keyposes,
            "nhist": config.nhist,
        },
    }


# ------------------------------------------------------------ the real thing
class _RLBenchEnvironment:
    """RLBench's ``Environment`` behind the interface :func:`evaluate_rlbench` expects."""

    def __init__(self, config: RLBenchEvalConfig) -> None:
        try:
            from rlbench.action_modes.action_mode import MoveArmThenGripper
            from rlbench.action_modes.arm_action_modes import EndEffectorPoseViaPlanning
            from rlbench.action_modes.gripper_action_modes import Discrete
            from rlbench.backend.exceptions import InvalidActionError
            from rlbench.backend.utils import task_file_to_task_class
            from rlbench.environment import Environment
            from rlbench.observation_config import ObservationConfig
        except ImportError as err:
            raise RLBenchNotInstalledError(
                f"cannot import rlbench ({err}): RLBench evaluation needs CoppeliaSim 4.1, PyRep and PerAct's RLBench "
                "fork, none of them on PyPI; docs/benchmarks.md (and patchalign.envs.rlbench.evaluate.RLBENCH_INSTALL) "
                "gives the install steps") from err
        errors: list[type[BaseException]] = [InvalidActionError]
        try:
            from pyrep.errors import ConfigurationPathError, IKError

            errors += [ConfigurationPathError, IKError]
        except ImportError:
            pass
        self.recoverable_errors = tuple(errors)
        self._task_class = task_file_to_task_class
        obs_config = ObservationConfig()
        obs_config.set_all(False)
        obs_config.gripper_pose = True
        obs_config.gripper_open = True
        for camera in config.cameras:
            cam_config = getattr(obs_config, f"{camera}_camera")
            cam_config.rgb = True
            cam_config.point_cloud = True
            cam_config.image_size = tuple(config.image_size)
        self._env = Environment(
            action_mode=MoveArmThenGripper(arm_action_mode=EndEffectorPoseViaPlanning(), gripper_action_mode=Discrete()),
            obs_config=obs_config,
            headless=config.headless,
        )
        self._env.launch()

    def get_task(self, name: str) -> Any:
        return self._env.get_task(self._task_class(name))

    def shutdown(self) -> None:
        self._env.shutdown()


def make_rlbench_env(config: RLBenchEvalConfig) -> Any:
    """Launch RLBench for ``config`` (raises :class:`RLBenchNotInstalledError` with install steps)."""
    from patchalign.envs.gl_order import import_policy_stack

    import_policy_stack()  # before CoppeliaSim's GL context (see patchalign.envs.gl_order)
    return _RLBenchEnvironment(config)
