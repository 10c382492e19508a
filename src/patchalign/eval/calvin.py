"""CALVIN evaluation in trajectory mode (method spec §7, paper Table II).

Protocol: the paper's 6 tasks, 25 trials per task, each trial starting from
an initial scene in which the task is feasible, at most 360 environment steps
(CALVIN's budget per subtask). There is no motion planner: every prediction
is a trajectory of L absolute poses, executed one environment step per pose
(``env.step(((x, y, z), (ex, ey, ez), (g,)))``, pybullet Euler angles,
gripper -1 close / +1 open). After every step CALVIN's task oracle compares
the scene's info with the one at the start of the trial; the trial succeeds
as soon as the oracle reports the task.

The simulator is injected (formats.md, "CALVIN's simulator"): an
``env_factory(config)`` returning an object with ``reset(robot_obs=,
scene_obs=) -> obs``, ``step(action) -> (obs, reward, done, info)``,
``get_info()`` and ``cameras[0]`` (the static camera: ``viewMatrix``,
``fov``, ``width``, ``height``); an ``oracle_factory(config)`` returning an
object with ``get_task_info_for_set(start_info, now_info, {task}) -> set``.
Observations carry ``obs["rgb_obs"]["rgb_static"]`` (H, W, 3) uint8,
``obs["depth_obs"]["depth_static"]`` (H, W) metres and ``obs["robot_obs"]``
(15,). :func:`make_calvin_env` / :func:`make_calvin_oracle` build the real
ones (calvin_env, hydra); the adapter was tested with fakes and has not been
run against the real simulator here.

Initial states: :func:`initial_states_from_calvin` draws them from CALVIN's
evaluation sequences (``calvin_agent``) whose first subtask is the task;
:func:`initial_states_from_store` takes the starting states of the converted
training demos of each task (feasible by construction, but training-set
states).
"""

from __future__ import annotations

import logging
import os
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.data.readers.calvin import (
    CalvinStaticCamera,
    quaternion_to_euler_xyz,
    resolve_tasks,
    robot_obs_to_pose,
)
from patchalign.eval import PoseHistory, Predictor, checked_prediction, reset_predictor

if TYPE_CHECKING:
    from patchalign.data import EpisodeStore

logger = logging.getLogger(__name__)

__all__ = [
    "CALVIN_INSTALL",
    "CalvinEvalConfig",
    "CalvinNotInstalledError",
    "InitialState",
    "evaluate_calvin",
    "initial_states_from_calvin",
    "initial_states_from_store",
    "make_calvin_env",
    "make_calvin_oracle",
    "observation_to_batch",
    "pose_to_calvin_action",
]

CALVIN_INSTALL = """\
CALVIN evaluation needs calvin_env (PyBullet) and, for the official initial states, calvin_models:
  git clone --recurse-submodules https://github.com/mees/calvin.git
  cd calvin && (cd calvin_env && git checkout main) && ./install.sh
and the data set split whose .hydra/merged_config.yaml builds the environment
(CalvinEvalConfig.dataset_dir, e.g. task_D_D/validation). Rendering runs headless through PyBullet's EGL."""


class CalvinNotInstalledError(ImportError):
    """calvin_env / calvin_agent / hydra are not importable."""


@dataclass(frozen=True)
class InitialState:
    """A starting scene: ``robot_obs`` (15,) and ``scene_obs`` (24,)."""

    robot_obs: np.ndarray
    scene_obs: np.ndarray


@dataclass
class CalvinEvalConfig:
    """How the CALVIN evaluation runs.

    Attributes:
        tasks: the paper's labels or CALVIN task ids.
        trials_per_task: trials per task and seed (paper: 25).
        max_steps: environment steps per trial (CALVIN: 360 per subtask).
        execute_steps: poses of each predicted trajectory executed before
            predicting again (``None``: all L).
        nhist: gripper states in the history (3DDA: 3).
        image_size: (H, W) the policy expects; the static camera's 200 x 200
            images are resized when they differ (RGB bilinear, xyz nearest).
        instructions: the instruction given for each CALVIN task id.
        dataset_dir: the data set split whose ``.hydra/merged_config.yaml``
            builds the real environment.
        tasks_config: CALVIN's task oracle definition (default: calvin_env's
            ``conf/tasks/new_playtable_tasks.yaml``).
        gripper_threshold: openness above this opens the gripper.
    """

    tasks: tuple[str, ...] = ("lift slider", "open drawer", "move slider right", "stack block", "rotate block", "push block")
    trials_per_task: int = 25
    max_steps: int = 360
    execute_steps: int | None = None
    nhist: int = 3
    image_size: tuple[int, int] | None = None
    instructions: Mapping[str, str] = field(default_factory=dict)
    dataset_dir: str | None = None
    tasks_config: str | None = None
    gripper_threshold: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            raise ValueError(f"CalvinEvalConfig.tasks must be a list, got the string {self.tasks!r}")
        self.tasks = tuple(self.tasks)
        if not self.tasks:
            raise ValueError("CalvinEvalConfig.tasks is empty")
        resolve_tasks(self.tasks)  # unknown names fail here, listing the known ones
        for name in ("trials_per_task", "max_steps", "nhist"):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise ValueError(f"CalvinEvalConfig.{name} must be an int >= 1, got {value!r}")
        if self.execute_steps is not None and (not isinstance(self.execute_steps, int) or self.execute_steps < 1):
            raise ValueError(f"CalvinEvalConfig.execute_steps must be None or an int >= 1, got {self.execute_steps!r}")
        if not 0.0 < self.gripper_threshold < 1.0:
            raise ValueError(f"CalvinEvalConfig.gripper_threshold must be in (0, 1), got {self.gripper_threshold}")

    @property
    def task_ids(self) -> dict[str, str]:
        """``{calvin_id: label}`` of :attr:`tasks`."""
        return resolve_tasks(self.tasks)


# ------------------------------------------------------------------- batches
def static_camera_of(env: Any) -> CalvinStaticCamera:
    """The env's static camera (``env.cameras[0]``) as a :class:`CalvinStaticCamera`."""
    cams = getattr(env, "cameras", None)
    if not cams:
        raise ValueError("CALVIN env has no cameras; expected env.cameras[0] to be the static camera")
    cam = cams[0]
    return CalvinStaticCamera.from_pybullet(cam.viewMatrix, cam.fov, cam.width, cam.height)


def observation_to_batch(
    obs: Mapping[str, Any],
    camera: CalvinStaticCamera,
    instruction: str,
    history: PoseHistory,
    task: str,
    image_size: tuple[int, int] | None = None,
) -> dict[str, Any]:
    """A CALVIN observation -> the canonical one-sample batch.

    Returns:
        ``rgb`` (1, 1, 3, H, W) float in [0, 1], ``pcd`` (1, 1, 3, H, W)
        world xyz from the static depth, ``gripper_history`` (1, nhist, 8)
        xyzw, ``instruction`` and ``task`` as one-element lists.
    """
    import torch

    from patchalign.data.sampler import resize_images

    try:
        rgb = np.asarray(obs["rgb_obs"]["rgb_static"])
        depth = np.asarray(obs["depth_obs"]["depth_static"])
    except (KeyError, TypeError) as err:
        raise ValueError(f"CALVIN observation lacks rgb_obs.rgb_static / depth_obs.depth_static ({err!r})") from err
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
        raise ValueError(f"CALVIN static camera: expected rgb (H, W, 3) and depth (H, W), got {rgb.shape} and {depth.shape}")
    rgb_t = torch.from_numpy(rgb.astype(np.float32) / 255.0).permute(2, 0, 1)[None, None]
    pcd_t = torch.from_numpy(camera.point_cloud(depth))[None, None]
    if image_size is not None:
        rgb_t, pcd_t = resize_images(rgb_t, pcd_t, tuple(image_size))
    return {
        "rgb": rgb_t,
        "pcd": pcd_t,
        "instruction": [instruction],
        "gripper_history": torch.from_numpy(history.array())[None],
        "task": [task],
    }


def pose_to_calvin_action(pose: np.ndarray, *, gripper_threshold: float = 0.5) -> tuple[tuple[float, ...], ...]:
    """Our (8,) pose -> CALVIN's absolute action ``((x, y, z), (ex, ey, ez), (g,))``."""
    pose = np.asarray(pose, dtype=np.float64).reshape(8)
    euler = quaternion_to_euler_xyz(pose[3:7])
    gripper = 1.0 if pose[7] > gripper_threshold else -1.0
    return (tuple(float(v) for v in pose[:3]), tuple(float(v) for v in euler), (gripper,))


# -------------------------------------------------------------- trial loop
@dataclass
class TrialOutcome:
    """How one trial ended."""

    success: bool
    steps: int


def run_trial(
    env: Any,
    oracle: Any,
    predictor: Predictor,
    config: CalvinEvalConfig,
    task: str,
    instruction: str,
    state: InitialState,
) -> TrialOutcome:
    """One trial: reset to ``state``, then execute predicted trajectories until the oracle reports ``task``."""
    obs = env.reset(robot_obs=np.asarray(state.robot_obs), scene_obs=np.asarray(state.scene_obs))
    start_info = env.get_info()
    camera = static_camera_of(env)
    reset_predictor(predictor)
    history = PoseHistory(config.nhist, robot_obs_to_pose(obs["robot_obs"]))
    steps = 0
    while steps < config.max_steps:
        batch = observation_to_batch(obs, camera, instruction, history, task, config.image_size)
        trajectory = checked_prediction(predictor, batch)
        if config.execute_steps is not None:
            trajectory = trajectory[: config.execute_steps]
        for pose in trajectory:
            obs, _, _, info = env.step(pose_to_calvin_action(pose, gripper_threshold=config.gripper_threshold))
            steps += 1
            history.push(robot_obs_to_pose(obs["robot_obs"]))
            if task in oracle.get_task_info_for_set(start_info, info, {task}):
                return TrialOutcome(True, steps)
            if steps >= config.max_steps:
                break
    return TrialOutcome(False, steps)


def evaluate_calvin(
    predictor: Predictor,
    config: CalvinEvalConfig | None = None,
    *,
    initial_states: Mapping[str, Sequence[InitialState]] | None = None,
    seeds: Sequence[int] = (0,),
    env_factory: Callable[[CalvinEvalConfig], Any] | None = None,
    oracle_factory: Callable[[CalvinEvalConfig], Any] | None = None,
    checkpoint: str | None = None,
) -> dict[str, Any]:
    """Evaluate a trajectory predictor on CALVIN tasks.

    Args:
        predictor: ``batch -> (1, L, 8)`` absolute poses (xyzw quaternions).
        config: the protocol (default: the paper's); ``config.instructions``
            must give an instruction for every task id.
        initial_states: ``{calvin_task_id: [InitialState, ...]}``; trial i of
            a task starts from state ``i mod len``. Default:
            :func:`initial_states_from_calvin`.
        seeds: one full evaluation per seed (seeds torch's sampling noise).
        env_factory, oracle_factory: default :func:`make_calvin_env`,
            :func:`make_calvin_oracle`.
        checkpoint: recorded in the results.

    Returns:
        results in the format of :func:`patchalign.eval.report.write_report`.
    """
    import torch

    config = config or CalvinEvalConfig()
    task_ids = config.task_ids
    missing = [t for t in task_ids if t not in config.instructions]
    if missing:
        raise ValueError(f"CalvinEvalConfig.instructions has no instruction for {missing} (e.g. from the training store)")
    if initial_states is None:
        initial_states = initial_states_from_calvin(list(task_ids), config.trials_per_task)
    empty = [t for t in task_ids if not initial_states.get(t)]
    if empty:
        raise ValueError(f"no initial states for CALVIN tasks {empty}")
    env = (env_factory or make_calvin_env)(config)
    oracle = (oracle_factory or make_calvin_oracle)(config)
    tasks: dict[str, dict[str, Any]] = {t: {"successes": [], "episodes": config.trials_per_task, "label": task_ids[t], "steps": []} for t in task_ids}
    try:
        for seed in seeds:
            for task in task_ids:
                torch.manual_seed(int(seed))
                random.seed(int(seed))
                np.random.seed(int(seed))
                states = initial_states[task]
                wins, steps = 0, []
                for trial in range(config.trials_per_task):
                    outcome = run_trial(env, oracle, predictor, config, task, config.instructions[task], states[trial % len(states)])
                    wins += int(outcome.success)
                    steps.append(outcome.steps)
                    logger.info("%s seed %s trial %d: %s after %d steps", task, seed, trial, "success" if outcome.success else "failure", outcome.steps)
                tasks[task]["successes"].append(wins / config.trials_per_task)
                tasks[task]["steps"].append(steps)
                logger.info("%s seed %s: %d/%d successes", task, seed, wins, config.trials_per_task)
    finally:
        close = getattr(env, "close", None)
        if callable(close):
            close()
    return {
        "benchmark": "calvin",
        "checkpoint": checkpoint,
        "seeds": [int(s) for s in seeds],
        "tasks": tasks,
        "meta": {
            "protocol": "trajectory mode, one env step per predicted pose",
            "max_steps": config.max_steps,
            "execute_steps": config.execute_steps,
            "nhist": config.nhist,
        },
    }


# ------------------------------------------------------------ initial states
def initial_states_from_store(store: "EpisodeStore", tasks: Sequence[str], per_task: int) -> dict[str, list[InitialState]]:
    """Starting states of converted CALVIN demos (``meta["initial_robot_obs"]``), per task id.

    Raises:
        ValueError: a task without converted demos.
    """
    ids = resolve_tasks(tasks)
    out: dict[str, list[InitialState]] = {t: [] for t in ids}
    for i in range(len(store)):
        meta = store.episode_meta(i)
        bucket = out.get(meta.task)
        if bucket is None or len(bucket) >= per_task:
            continue
        extra = meta.meta
        if "initial_robot_obs" not in extra or "initial_scene_obs" not in extra:
            raise ValueError(f"episode {i} of {store.path} has no initial_robot_obs/initial_scene_obs (not a CALVIN conversion?)")
        bucket.append(InitialState(np.asarray(extra["initial_robot_obs"]), np.asarray(extra["initial_scene_obs"])))
    empty = [t for t, states in out.items() if not states]
    if empty:
        raise ValueError(f"{store.path} has no CALVIN demos of {empty}")
    return out


def initial_states_from_calvin(tasks: Sequence[str], per_task: int, *, num_sequences: int = 1000) -> dict[str, list[InitialState]]:
    """Initial states of CALVIN's evaluation sequences whose first subtask is the task.

    Uses ``calvin_agent.evaluation`` (``get_sequences`` and
    ``get_env_state_for_initial_condition``) from calvin_models.
    """
    try:
        from calvin_agent.evaluation.multistep_sequences import get_sequences
        from calvin_agent.evaluation.utils import get_env_state_for_initial_condition
    except ImportError as err:
        raise CalvinNotInstalledError(
            f"cannot import calvin_agent ({err}); pass initial_states= (e.g. initial_states_from_store) or install it.\n{CALVIN_INSTALL}"
        ) from err
    ids = resolve_tasks(tasks)
    out: dict[str, list[InitialState]] = {t: [] for t in ids}
    for initial_condition, sequence in get_sequences(num_sequences):
        bucket = out.get(sequence[0])
        if bucket is not None and len(bucket) < per_task:
            robot_obs, scene_obs = get_env_state_for_initial_condition(initial_condition)
            bucket.append(InitialState(np.asarray(robot_obs), np.asarray(scene_obs)))
    empty = [t for t, states in out.items() if not states]
    if empty:
        raise ValueError(f"none of CALVIN's {num_sequences} evaluation sequences starts with {empty}")
    return out


# ------------------------------------------------------------ the real thing
def make_calvin_env(config: CalvinEvalConfig) -> Any:
    """The PyBullet environment of ``config.dataset_dir`` (calvin_env's ``get_env``)."""
    try:
        from calvin_env.envs.play_table_env import get_env
    except ImportError as err:
        raise CalvinNotInstalledError(f"cannot import calvin_env ({err}).\n{CALVIN_INSTALL}") from err
    if config.dataset_dir is None:
        raise ValueError("CalvinEvalConfig.dataset_dir must name the data set split (its .hydra/merged_config.yaml builds the env)")
    return get_env(Path(config.dataset_dir), show_gui=False)


def make_calvin_oracle(config: CalvinEvalConfig) -> Any:
    """CALVIN's task oracle, instantiated from its task definition YAML with hydra."""
    try:
        import calvin_env
        import hydra
        from omegaconf import OmegaConf
    except ImportError as err:
        raise CalvinNotInstalledError(f"cannot import calvin_env / hydra / omegaconf ({err}).\n{CALVIN_INSTALL}") from err
    path = Path(config.tasks_config) if config.tasks_config else Path(calvin_env.__file__).resolve().parents[1] / "conf" / "tasks" / "new_playtable_tasks.yaml"
    if not os.path.isfile(path):
        raise FileNotFoundError(f"CALVIN task definitions not found at {path}; set CalvinEvalConfig.tasks_config")
    return hydra.utils.instantiate(OmegaConf.load(path))
