"""CALVIN evaluation in trajectory mode (method spec §7, paper Table II), and CALVIN's chains.

Two protocols, one loop (:func:`run_chain`):

* **Tasks** (:func:`evaluate_calvin`, the paper's): 6 tasks, 25 trials per task, at most 360
  environment steps per subtask (CALVIN's budget). A trial starts from the initial state of one
  of CALVIN's evaluation sequences. Where no sequence *starts* with the task, because its
  precondition is a state that no initial condition has (``stack_block`` needs a block in the
  hand; every initial condition has nothing grasped), the trial starts from a sequence in which
  the task comes as early as possible, and the policy first performs the subtasks before it in
  the same trial (for ``stack_block``: a block lift). Each subtask gets its own instruction and
  360 steps; the trial succeeds when the task itself succeeds, and a failed setup subtask is
  counted as a failure *and* reported (``setup_failures``), so that a low stacking rate can be
  told apart from a failed lift. Setups made of the evaluated tasks are preferred.
* **Chains** (:func:`evaluate_calvin_chains`, CALVIN's long-horizon protocol for policies
  trained on the whole data set): each of N sequences (CALVIN: 1000) of 5 subtasks is run from
  its initial state until a subtask fails; reported are the rates of completing at least
  1..5 subtasks in a row and the average length (their sum).

Every prediction is a trajectory of L absolute poses, executed one environment step per pose
(``env.step(((x, y, z), (ex, ey, ez), (g,)))``, pybullet Euler angles, gripper -1 close / +1
open). After every step CALVIN's task oracle compares the scene's info with the one at the
start of the subtask; the subtask succeeds as soon as the oracle reports it. Between subtasks of
a trial the scene is not reset; the predictor is reset and its gripper history restarts. Only
the static camera is built (:func:`make_calvin_env`), and it renders only the observations the
policy plans from (:class:`~.sim.CalvinSim`): with L = 12 that is one step in 12.

The simulator is injected (formats.md, "CALVIN's simulator"): an ``env_factory(config)``
returning an object with ``reset(robot_obs=, scene_obs=) -> obs``, ``step(action) -> (obs,
reward, done, info)``, ``get_info()``, ``cameras`` (each with ``name``, ``viewMatrix``, ``fov``,
``width``, ``height``; the one named :attr:`CalvinEvalConfig.static_camera` is used) and, when
present, ``robot.gripper_action`` with ``get_obs()``; an ``oracle_factory(config)`` returning
an object with ``get_task_info_for_set(start_info, now_info, {task}) -> set``. Observations
carry ``obs["rgb_obs"]["rgb_static"]`` (H, W, 3) uint8, ``obs["depth_obs"]["depth_static"]``
(H, W) metres and ``obs["robot_obs"]`` (15,). :func:`make_calvin_env` / :func:`make_calvin_oracle`
build the real ones (calvin_env, hydra); ``tests/test_calvin_real.py`` runs them when
calvin_env is installed.

Initial states: :func:`initial_states_from_calvin` draws them from CALVIN's evaluation
sequences (:func:`calvin_sequences`, cached on disk: CALVIN's ``get_sequences`` takes minutes);
:func:`initial_states_from_store` takes the starting states of converted training demos.
"""

from __future__ import annotations

import json
import logging
import os
import random
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from patchalign.envs.calvin.format import (
    CALVIN_TASKS,
    CalvinStaticCamera,
    quaternion_to_euler_xyz,
    resolve_tasks,
    robot_obs_to_pose,
)
from patchalign.envs.calvin.sim import static_camera_of  # noqa: F401 (re-exported)
from patchalign.envs.runner import StepOutcome, run_closed_loop
from patchalign.errors import InputNotFoundError, InvalidInputError, MissingExtraError
from patchalign.policy.closed_loop import ClosedLoop, Observation, Predictor

if TYPE_CHECKING:
    from patchalign.data import EpisodeStore

logger = logging.getLogger(__name__)

__all__ = [
    "CALVIN_INSTALL",
    "CalvinEvalConfig",
    "CalvinNotInstalledError",
    "InitialState",
    "SubtaskOutcome",
    "calvin_observation",
    "calvin_sequences",
    "calvin_trial_conditions",
    "calvin_validation_instructions",
    "evaluate_calvin",
    "evaluate_calvin_chains",
    "initial_states_from_calvin",
    "initial_states_from_store",
    "load_instructions",
    "make_calvin_env",
    "make_calvin_oracle",
    "pose_to_calvin_action",
    "run_chain",
    "validate_dataset_dir",
    "write_split_config",
]

# One line: the command line prints a missing simulator as one error line.
CALVIN_INSTALL = ("CALVIN evaluation needs calvin_env (PyBullet) and, for CALVIN's own initial states and "
                  "instructions, calvin_models (calvin_agent), neither of them on PyPI: docs/calvin.md gives "
                  "the install that works on a CPU-only machine and the split folder --dataset-dir needs")

# The length of CALVIN's evaluation sequences (get_sequences).
CHAIN_LENGTH = 5


class CalvinNotInstalledError(MissingExtraError):
    """calvin_env / calvin_agent / hydra are not importable."""


@dataclass(frozen=True)
class InitialState:
    """A starting scene: ``robot_obs`` (15,) and ``scene_obs`` (24,).

    ``setup``: CALVIN task ids the policy performs first, in the same trial, to reach the
    evaluated task's precondition (empty when the task is feasible from the scene itself).
    """

    robot_obs: np.ndarray
    scene_obs: np.ndarray
    setup: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        if np.asarray(self.robot_obs).shape != (15,) or np.asarray(self.scene_obs).shape != (24,):
            raise ValueError(f"InitialState: expected robot_obs (15,) and scene_obs (24,), got "
                             f"{np.asarray(self.robot_obs).shape} and {np.asarray(self.scene_obs).shape}")
        unknown = [t for t in self.setup if t not in CALVIN_TASKS]
        if unknown:
            raise ValueError(f"InitialState.setup: unknown CALVIN task ids {unknown}")
        object.__setattr__(self, "setup", tuple(self.setup))


def _checked_instructions(instructions: Any) -> dict[str, str]:
    if not isinstance(instructions, Mapping):
        raise TypeError(f"CalvinEvalConfig.instructions must map CALVIN task ids to one instruction string, "
                        f"got {type(instructions).__name__}")
    out: dict[str, str] = {}
    for task, text in instructions.items():
        if task not in CALVIN_TASKS:
            raise InvalidInputError(f"CalvinEvalConfig.instructions: {task!r} is not a CALVIN task id (known: "
                                    f"{list(CALVIN_TASKS)})")
        if not isinstance(text, str):
            raise TypeError(
                f"CalvinEvalConfig.instructions[{task!r}] must be one instruction string, got "
                f"{type(text).__name__} {text!r}; a store's several instructions per task "
                "(instructions_of_store_tasks) or an annotation file's lists: pick one, e.g. "
                "with load_instructions / first_instructions")
        if not text.strip():
            raise InvalidInputError(f"CalvinEvalConfig.instructions[{task!r}] is empty")
        out[task] = text
    return out


@dataclass
class CalvinEvalConfig:
    """How the CALVIN evaluation runs.

    Attributes:
        tasks: the paper's labels or CALVIN task ids (tasks protocol).
        trials_per_task: trials per task and seed (paper: 25).
        max_steps: environment steps per subtask (CALVIN: 360).
        execute_steps: poses of each predicted trajectory executed before
            predicting again (``None``: all L).
        nhist: gripper states in the history (3DDA: 3).
        image_size: (H, W) the policy expects; the static camera's 200 x 200
            images are resized when they differ (RGB bilinear, xyz nearest).
        instructions: one instruction per CALVIN task id, for every task the
            policy is asked to do (setup subtasks and chains included).
        dataset_dir: the data set split whose ``.hydra/merged_config.yaml``
            builds the real environment.
        tasks_config: CALVIN's task oracle definition (default: calvin_env's
            ``conf/tasks/new_playtable_tasks.yaml``).
        static_camera: the name of the env camera the policy sees.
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
    static_camera: str = "static"
    gripper_threshold: float = 0.5

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            raise InvalidInputError(f"CalvinEvalConfig.tasks must be a list, got the string {self.tasks!r}")
        self.tasks = tuple(self.tasks)
        if not self.tasks:
            raise InvalidInputError("CalvinEvalConfig.tasks is empty")
        resolve_tasks(self.tasks)  # unknown names fail here, listing the known ones
        for name in ("trials_per_task", "max_steps", "nhist"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidInputError(f"CalvinEvalConfig.{name} must be an int >= 1, got {value!r}")
        if self.execute_steps is not None and (not isinstance(self.execute_steps, int) or self.execute_steps < 1):
            raise InvalidInputError("CalvinEvalConfig.execute_steps must be None or an int >= 1, got "
                                    f"{self.execute_steps!r}")
        if not 0.0 < self.gripper_threshold < 1.0:
            raise InvalidInputError("CalvinEvalConfig.gripper_threshold must be in (0, 1), got "
                                    f"{self.gripper_threshold}")
        if not isinstance(self.static_camera, str) or not self.static_camera:
            raise InvalidInputError(f"CalvinEvalConfig.static_camera must be a camera name, got {self.static_camera!r}")
        self.instructions = _checked_instructions(self.instructions)

    @property
    def task_ids(self) -> dict[str, str]:
        """``{calvin_id: label}`` of :attr:`tasks`."""
        return resolve_tasks(self.tasks)

    def require_instructions(self, tasks: Sequence[str]) -> None:
        """Raise naming every task of ``tasks`` without an instruction."""
        missing = sorted({t for t in tasks if t not in self.instructions})
        if missing:
            raise InvalidInputError(
                f"CalvinEvalConfig.instructions has no instruction for {missing}: give them with "
                "`patchalign eval --instructions FILE` (JSON {task: text}, or CALVIN's "
                "new_playtable_validation.yaml), from the training store, or install calvin_models, "
                "whose validation annotations are the default")


# ------------------------------------------------------------ instructions
def first_instructions(per_task: Mapping[str, Any]) -> dict[str, str]:
    """``{task: text or [texts]}`` -> ``{task: the first text}`` (CALVIN's evaluation uses one)."""
    out: dict[str, str] = {}
    for task, value in per_task.items():
        if isinstance(value, str):
            out[str(task)] = value
        elif isinstance(value, Sequence) and value and all(isinstance(v, str) for v in value):
            out[str(task)] = value[0]
        else:
            raise InvalidInputError(f"instructions for {task!r}: expected a string or a non-empty list of strings, got "
                                    f"{value!r}")
    return out


def load_instructions(path: str | os.PathLike) -> dict[str, str]:
    """Instructions from a JSON ``{task: text}`` file or a CALVIN annotation YAML ``{task: [texts]}``.

    Lists keep their first text. Task ids are checked against CALVIN's.
    """
    path = Path(path)
    if not path.is_file():
        raise InputNotFoundError(f"instructions file {path} does not exist")
    text = path.read_text()
    if path.suffix.lower() in (".yaml", ".yml"):
        try:
            import yaml
        except ImportError as err:
            raise InvalidInputError(f"{path}: reading YAML needs PyYAML (pip install pyyaml)") from err
        data = yaml.safe_load(text)
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as err:
            raise InvalidInputError(f"{path}: not JSON ({err}); YAML files need a .yaml suffix") from err
    if not isinstance(data, Mapping):
        raise InvalidInputError(f"{path}: expected a mapping of CALVIN task ids to instructions")
    return _checked_instructions(first_instructions(data))


def calvin_validation_instructions() -> dict[str, str] | None:
    """CALVIN's own evaluation instructions (calvin_models' ``new_playtable_validation.yaml``), if installed."""
    try:
        import calvin_agent
    except ImportError:
        return None
    roots = [Path(p).resolve().parent for p in getattr(calvin_agent, "__path__", [])]
    for root in roots:
        path = root / "conf" / "annotations" / "new_playtable_validation.yaml"
        if path.is_file():
            return load_instructions(path)
    return None


# ------------------------------------------------------------------- batches
def calvin_observation(obs: Mapping[str, Any], camera: CalvinStaticCamera, instruction: str, task: str, *,
                       images: bool = True) -> Observation:
    """A CALVIN observation -> the benchmark-neutral :class:`Observation`: ``pose`` (8,) xyzw and,
    with ``images``, the static camera's ``rgb`` (1, 3, H, W) uint8 and ``pcd`` (1, 3, H, W) world
    xyz from its depth (unprojected only for the observations that a plan reads)."""
    pose = robot_obs_to_pose(obs["robot_obs"])
    if not images:
        return Observation(pose=pose, instruction=instruction, task=task)
    try:
        rgb = np.asarray(obs["rgb_obs"]["rgb_static"])
        depth = np.asarray(obs["depth_obs"]["depth_static"])
    except (KeyError, TypeError) as err:
        raise ValueError(f"CALVIN observation lacks rgb_obs.rgb_static / depth_obs.depth_static ({err!r})") from err
    if rgb.ndim != 3 or rgb.shape[2] != 3 or depth.shape != rgb.shape[:2]:
        raise ValueError(f"CALVIN static camera: expected rgb (H, W, 3) and depth (H, W), got {rgb.shape} and {depth.shape}")
    return Observation(pose=pose, instruction=instruction, task=task, rgb=rgb.transpose(2, 0, 1)[None],
                       pcd=camera.point_cloud(depth)[None])


def pose_to_calvin_action(pose: np.ndarray, *, gripper_threshold: float = 0.5) -> tuple[tuple[float, ...], ...]:
    """Our (8,) pose -> CALVIN's absolute action ``((x, y, z), (ex, ey, ez), (g,))``."""
    pose = np.asarray(pose, dtype=np.float64).reshape(8)
    euler = quaternion_to_euler_xyz(pose[3:7])
    gripper = 1.0 if pose[7] > gripper_threshold else -1.0
    return (tuple(float(v) for v in pose[:3]), tuple(float(v) for v in euler), (gripper,))


# -------------------------------------------------------------- the loop
@dataclass(frozen=True)
class SubtaskOutcome:
    """How one subtask ended."""

    task: str
    success: bool
    steps: int
    trace: dict[str, Any] | None = None  # :meth:`.trace.SubtaskTrace.summary`, where the scene is readable


def _reset(env: Any, state: InitialState) -> Any:
    """Reset ``env`` to ``state`` with the gripper command of ``state`` (:meth:`.sim.CalvinSim.reset`)."""
    from patchalign.envs.calvin.sim import CalvinSim

    return CalvinSim(env, static_camera=_first_camera_name(env)).reset(state)


def _first_camera_name(env: Any) -> str:
    names = [getattr(cam, "name", None) for cam in getattr(env, "cameras", None) or []]
    return "static" if "static" in names else (names[0] if names else "static")


def run_chain(
    env: Any,
    oracle: Any,
    predictor: Predictor,
    config: CalvinEvalConfig,
    state: InitialState,
    subtasks: Sequence[str],
) -> list[SubtaskOutcome]:
    """Reset to ``state``, then perform ``subtasks`` in order until one fails.

    Each subtask has ``config.max_steps`` steps and its own instruction; success is decided by
    the oracle against the scene at the start of that subtask. Images are rendered only for
    the observations the policy plans from. A predictor with ``bind_subtask(sim, oracle, task,
    start_info)`` (the closed-loop ceiling, :mod:`.oracle`) is told when each subtask begins.

    Args:
        env: calvin_env's env, a :class:`~.sim.CalvinSim`, or a fake of either.

    Returns:
        one outcome per subtask attempted (the last one failed unless all succeeded).
    """
    from patchalign.envs.calvin.sim import as_sim
    from patchalign.envs.calvin.trace import start_trace

    sim = as_sim(env, config.static_camera)
    obs = sim.reset(state)
    camera = sim.camera
    image_size = None if config.image_size is None else tuple(config.image_size)
    policy = ClosedLoop(predictor, nhist=config.nhist, replan_every=config.execute_steps, image_size=image_size)
    bind = getattr(predictor, "bind_subtask", None)
    outcomes: list[SubtaskOutcome] = []
    for task in subtasks:
        start_info = sim.get_info()
        policy.reset()
        if callable(bind):
            bind(sim, oracle, task, start_info)
        instruction = config.instructions[task]
        trace = start_trace(task, sim)

        def step(pose: np.ndarray, images: bool) -> StepOutcome:
            nonlocal obs
            obs, info = sim.step(pose_to_calvin_action(pose, gripper_threshold=config.gripper_threshold), render=images)
            if trace is not None:
                trace.update(sim.scene())
            solved = task in oracle.get_task_info_for_set(start_info, info, {task})
            return StepOutcome(calvin_observation(obs, camera, instruction, task, images=images), success=solved)

        if "rgb_obs" not in obs:  # the previous subtask ended on a step without images
            obs = sim.render()
        result = run_closed_loop(policy, step, calvin_observation(obs, camera, instruction, task),
                                 max_steps=config.max_steps)
        outcomes.append(SubtaskOutcome(task, result.success, result.steps,
                                       None if trace is None else trace.summary(result.success)))
        if not result.success:
            break
    return outcomes


def _seed_everything(seed: int) -> None:
    import torch

    torch.manual_seed(int(seed))
    random.seed(int(seed))
    np.random.seed(int(seed))


def _build(config: CalvinEvalConfig, env_factory: Callable | None, oracle_factory: Callable | None) -> tuple[Any, Any]:
    env = (env_factory or make_calvin_env)(config)
    try:
        oracle = (oracle_factory or make_calvin_oracle)(config)
    except BaseException:
        _close(env)
        raise
    return env, oracle


def _close(env: Any) -> None:
    close = getattr(env, "close", None)
    if callable(close):
        close()


def _results(config: CalvinEvalConfig, checkpoint: str | None, seeds: Sequence[int], tasks: dict[str, Any],
             **meta: Any) -> dict[str, Any]:
    """Both protocols' results in the report format (:func:`patchalign.envs.report.write_report`)."""
    return {
        "benchmark": "calvin",
        "checkpoint": checkpoint,
        "seeds": [int(s) for s in seeds],
        "tasks": tasks,
        "meta": {**meta, "max_steps": config.max_steps, "execute_steps": config.execute_steps, "nhist": config.nhist},
    }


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
    """The tasks protocol: ``config.trials_per_task`` trials of each task (module docstring).

    Args:
        predictor: ``batch -> (1, L, 8)`` absolute poses (xyzw quaternions).
        config: the protocol (default: the paper's); ``config.instructions``
            must give an instruction for every task id and setup subtask.
        initial_states: ``{calvin_task_id: [InitialState, ...]}``; trial i of
            a task starts from state ``i mod len``. Default:
            :func:`initial_states_from_calvin`.
        seeds: one full evaluation per seed (seeds torch's sampling noise).
        env_factory, oracle_factory: default :func:`make_calvin_env`,
            :func:`make_calvin_oracle` (then ``config.dataset_dir`` is checked
            before anything slow runs).
        checkpoint: recorded in the results.

    Returns:
        results in the format of :func:`patchalign.envs.report.write_report`;
        per task also ``setup_failures`` (per seed: trials lost before the
        task itself began) and ``steps``.
    """
    config = config or CalvinEvalConfig()
    task_ids = config.task_ids
    config.require_instructions(task_ids)
    if env_factory is None:
        validate_dataset_dir(config.dataset_dir)
    if initial_states is None:
        initial_states = initial_states_from_calvin(list(task_ids), config.trials_per_task)
    empty = [t for t in task_ids if not initial_states.get(t)]
    if empty:
        raise InvalidInputError(f"no initial states for CALVIN tasks {empty}")
    config.require_instructions([s for t in task_ids for state in initial_states[t] for s in state.setup])
    env, oracle = _build(config, env_factory, oracle_factory)
    tasks: dict[str, dict[str, Any]] = {
        t: {"successes": [], "episodes": config.trials_per_task, "label": task_ids[t], "steps": [], "setup_failures": [],
            "setup": sorted({" -> ".join(s.setup) for s in initial_states[t] if s.setup}), "runs": []}
        for t in task_ids
    }
    try:
        for seed in seeds:
            for task in task_ids:
                _seed_everything(seed)
                states = initial_states[task]
                wins, setup_failures, steps, diagnostics = 0, 0, [], []
                for trial in range(config.trials_per_task):
                    state = states[trial % len(states)]
                    outcomes = run_chain(env, oracle, predictor, config, state, (*state.setup, task))
                    success = len(outcomes) == len(state.setup) + 1 and outcomes[-1].success
                    lost_in_setup = len(outcomes) <= len(state.setup) and not outcomes[-1].success
                    wins += int(success)
                    setup_failures += int(lost_in_setup)
                    steps.append(outcomes[-1].steps if outcomes[-1].task == task else 0)
                    diagnostics.append(_trial_record(trial, outcomes[-1], lost_in_setup))
                    logger.info("%s seed %s trial %d: %s", task, seed, trial,
                                "success" if success else f"failure in {outcomes[-1].task} after {outcomes[-1].steps} steps")
                tasks[task]["successes"].append(wins / config.trials_per_task)
                tasks[task]["setup_failures"].append(setup_failures)
                tasks[task]["steps"].append(steps)
                tasks[task]["runs"].append({"seed": int(seed), "diagnostics": diagnostics})
                logger.info("%s seed %s: %d/%d successes (%d lost in setup)", task, seed, wins, config.trials_per_task, setup_failures)
    finally:
        _close(env)
    from patchalign.envs.calvin.trace import PHASES

    return _results(config, checkpoint, seeds, tasks, phases=list(PHASES),
                    protocol="tasks: trajectory mode, one env step per predicted pose; setup subtasks first where "
                             "a task's precondition is not an initial condition")


def _trial_record(trial: int, last: SubtaskOutcome, lost_in_setup: bool) -> dict[str, Any]:
    """One trial's line of the report: the subtask it ended in, its steps and that subtask's
    trace (:mod:`.trace`); phase ``"setup"`` when it was lost before the task began, ``None``
    where the scene could not be read."""
    record: dict[str, Any] = {"trial": trial, "subtask": last.task, "steps": last.steps}
    if last.trace is None:
        return {**record, "phase": "setup"} if lost_in_setup else record
    return {**record, **last.trace, **({"phase": "setup", "setup_phase": last.trace["phase"]} if lost_in_setup else {})}


def evaluate_calvin_chains(
    predictor: Predictor,
    config: CalvinEvalConfig | None = None,
    *,
    num_sequences: int = 1000,
    sequences: Sequence[tuple[InitialState, Sequence[str]]] | None = None,
    seeds: Sequence[int] = (0,),
    env_factory: Callable[[CalvinEvalConfig], Any] | None = None,
    oracle_factory: Callable[[CalvinEvalConfig], Any] | None = None,
    checkpoint: str | None = None,
) -> dict[str, Any]:
    """CALVIN's long-horizon protocol: chains of 5 subtasks, each run until a subtask fails.

    Args:
        num_sequences: how many of CALVIN's evaluation sequences (1000 in CALVIN's papers).
        sequences: ``[(InitialState, [task ids])]`` instead of CALVIN's (tests, custom chains).

    Returns:
        results in the report format: ``tasks`` holds ``"k in a row"`` for k = 1..5 (the rate
        of sequences completing at least k subtasks); ``meta.average_length`` per seed (CALVIN's
        headline: the sum of those rates); per subtask id the rate among the chains that reached it.
    """
    config = config or CalvinEvalConfig()
    if env_factory is None:
        validate_dataset_dir(config.dataset_dir)
    if sequences is None:
        if not isinstance(num_sequences, int) or num_sequences < 1:
            raise InvalidInputError(f"num_sequences must be an int >= 1, got {num_sequences!r}")
        sequences = [(_state_of(cond), seq) for cond, seq in calvin_sequences(num_sequences)]
    if not sequences:
        raise ValueError("evaluate_calvin_chains: no sequences")
    length = max(len(seq) for _, seq in sequences)
    config.require_instructions([t for _, seq in sequences for t in seq])
    env, oracle = _build(config, env_factory, oracle_factory)
    rows = [f"{k} in a row" for k in range(1, length + 1)]
    tasks: dict[str, dict[str, Any]] = {row: {"successes": [], "episodes": len(sequences)} for row in rows}
    average, per_subtask = [], []
    try:
        for seed in seeds:
            _seed_everything(seed)
            done = np.zeros(len(sequences), dtype=int)
            attempts: dict[str, list[int]] = {}
            for i, (state, seq) in enumerate(sequences):
                outcomes = run_chain(env, oracle, predictor, config, state, seq)
                done[i] = sum(o.success for o in outcomes)
                for o in outcomes:
                    attempts.setdefault(o.task, []).append(int(o.success))
                logger.info("chain %d seed %s: %d/%d subtasks (%s)", i, seed, done[i], len(seq), " -> ".join(seq))
            for k, row in enumerate(rows, start=1):
                tasks[row]["successes"].append(float((done >= k).mean()))
            average.append(float(done.mean()))
            per_subtask.append({t: {"attempts": len(v), "success_rate": float(np.mean(v))} for t, v in sorted(attempts.items())})
            logger.info("chains seed %s: average length %.2f", seed, average[-1])
    finally:
        _close(env)
    return _results(config, checkpoint, seeds, tasks,
                    protocol=f"chains: {len(sequences)} sequences of up to {length} subtasks, each until a subtask fails",
                    average_length=average, per_subtask=per_subtask)


# ------------------------------------------------------------ initial states
def initial_states_from_store(store: "EpisodeStore", tasks: Sequence[str], per_task: int) -> dict[str, list[InitialState]]:
    """Starting states of converted CALVIN demos (``meta["initial_robot_obs"]``), per task id.

    A demo's start state has the task's precondition (for ``stack_block`` a block in the hand),
    so no setup subtask runs; but these are training-set states.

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
            raise InvalidInputError(f"episode {i} of {store.path} has no initial_robot_obs/initial_scene_obs (not a "
                                    "CALVIN conversion?)")
        bucket.append(InitialState(np.asarray(extra["initial_robot_obs"]), np.asarray(extra["initial_scene_obs"])))
    empty = [t for t, states in out.items() if not states]
    if empty:
        raise InvalidInputError(f"{store.path} has no CALVIN demos of {empty}")
    return out


def _calvin_evaluation_module() -> tuple[Callable, Callable]:
    """``get_sequences`` and ``get_env_state_for_initial_condition`` from calvin_models.

    ``calvin_agent.evaluation.utils`` (which ``multistep_sequences`` imports too) imports model
    code that needs pytorch_lightning; the two functions do not, so when that import fails the
    two model modules are stubbed for it.
    """
    import importlib
    import sys
    import types

    def load() -> tuple[Callable, Callable]:
        utils = importlib.import_module("calvin_agent.evaluation.utils")
        sequences = importlib.import_module("calvin_agent.evaluation.multistep_sequences")
        return sequences.get_sequences, utils.get_env_state_for_initial_condition

    try:
        importlib.import_module("calvin_agent")
    except ImportError as err:
        raise CalvinNotInstalledError(
            f"cannot import calvin_agent ({err}); pass initial_states= (e.g. initial_states_from_store, "
            f"`--initial-states store`) or install calvin_models; {CALVIN_INSTALL}") from err
    try:
        return load()
    except ImportError as first:
        stubs = {"calvin_agent.models.mcil": {"MCIL": object},
                 "calvin_agent.utils.utils": {"add_text": lambda *a, **k: None, "format_sftp_path": lambda p: p}}
        added = []
        for name, attrs in stubs.items():
            if name not in sys.modules:
                importlib.import_module(name.rsplit(".", 1)[0])  # the real (empty) parent package
                module = types.ModuleType(name)
                module.__dict__.update(attrs)
                sys.modules[name] = module
                added.append(name)
        try:
            return load()
        except ImportError as err:
            raise CalvinNotInstalledError(f"cannot import calvin_agent.evaluation ({first}; with the model modules "
                                          f"stubbed: {err}); {CALVIN_INSTALL}") from err
        finally:
            for name in added:
                sys.modules.pop(name, None)


def _cache_dir() -> Path:
    return Path(os.environ.get("PATCHALIGN_CACHE", Path.home() / ".cache" / "patchalign"))


def calvin_sequences(num_sequences: int = 1000, *, cache: bool = True) -> list[tuple[dict[str, Any], tuple[str, ...]]]:
    """CALVIN's evaluation sequences: ``[(initial_condition, (5 task ids))]``.

    ``get_sequences`` searches feasible chains (30 s to minutes on 2 cores) and is deterministic,
    so its answer is cached under ``$PATCHALIGN_CACHE`` (default ``~/.cache/patchalign``).
    """
    from patchalign.atomic import write_json_atomic

    path = _cache_dir() / f"calvin_sequences_{int(num_sequences)}.json"
    if cache and path.is_file():
        data = json.loads(path.read_text())
        return [(dict(item["initial_condition"]), tuple(item["sequence"])) for item in data]
    get_sequences, _ = _calvin_evaluation_module()
    logger.info("running CALVIN's get_sequences(%d) (cached afterwards in %s)", num_sequences, path)
    out = [(dict(cond), tuple(seq)) for cond, seq in get_sequences(num_sequences)]
    if cache:
        write_json_atomic(path, [{"initial_condition": c, "sequence": list(s)} for c, s in out],
                          default=lambda v: v.item() if hasattr(v, "item") else str(v))
    return out


def _state_of(initial_condition: Mapping[str, Any], setup: Sequence[str] = ()) -> InitialState:
    _, state_for = _calvin_evaluation_module()
    robot_obs, scene_obs = state_for(dict(initial_condition))
    return InitialState(np.asarray(robot_obs, dtype=np.float64), np.asarray(scene_obs, dtype=np.float64), tuple(setup))


def calvin_trial_conditions(
    tasks: Sequence[str],
    per_task: int,
    *,
    num_sequences: int = 1000,
    sequences: Sequence[tuple[Mapping[str, Any], Sequence[str]]] | None = None,
) -> dict[str, list[tuple[dict[str, Any], tuple[str, ...]]]]:
    """The CALVIN initial conditions the tasks protocol's trials start from, with their setups.

    A task that begins some sequence starts from those sequences' initial conditions, in
    CALVIN's order. A task that begins none (its precondition is no initial condition:
    ``stack_block``) starts where it comes earliest in a sequence, with the subtasks before it
    as the setup; among those, setups made only of ``tasks`` come first (a policy trained on
    the six tasks can lift the red block from the slider, not the blue one from the table),
    then distinct setups.

    Returns:
        ``{calvin_id: [(initial_condition, setup), ...]}``, at most ``per_task`` each.

    Raises:
        ValueError: a task that no sequence contains, saying what to do.
    """
    ids = resolve_tasks(tasks)
    if sequences is None:
        sequences = calvin_sequences(num_sequences)
    out: dict[str, list[tuple[dict[str, Any], tuple[str, ...]]]] = {}
    for task in ids:
        candidates = [(list(seq).index(task), cond, tuple(seq)) for cond, seq in sequences if task in seq]
        if not candidates:
            raise InvalidInputError(
                f"none of CALVIN's {len(sequences)} evaluation sequences contains {task!r}; evaluate it from "
                "the starting states of its training demos instead (initial_states_from_store, "
                "`patchalign eval --initial-states store`)")
        first = min(k for k, _, _ in candidates)
        chosen = [c for c in candidates if c[0] == first]
        if first > 0:
            chosen.sort(key=lambda c: (not set(c[2][:first]) <= set(ids), c[2][:first]))
            logger.info("%s starts no CALVIN sequence: its trials first perform %s", task,
                        sorted({" -> ".join(c[2][:first]) for c in chosen[:per_task]}))
        out[task] = [(dict(cond), seq[:first]) for _, cond, seq in chosen[:per_task]]
    return out


def initial_states_from_calvin(
    tasks: Sequence[str],
    per_task: int,
    *,
    num_sequences: int = 1000,
    sequences: Sequence[tuple[Mapping[str, Any], Sequence[str]]] | None = None,
    state_of: Callable[[Mapping[str, Any], Sequence[str]], InitialState] | None = None,
) -> dict[str, list[InitialState]]:
    """Trial starts for each task from CALVIN's evaluation sequences (:func:`calvin_trial_conditions`).

    Args:
        sequences: ``[(initial_condition, task ids)]`` instead of :func:`calvin_sequences`.
        state_of: ``(initial_condition, setup) -> InitialState`` (default: CALVIN's
            ``get_env_state_for_initial_condition``).
    """
    state_of = state_of or _state_of
    chosen = calvin_trial_conditions(tasks, per_task, num_sequences=num_sequences, sequences=sequences)
    return {task: [state_of(cond, setup) for cond, setup in pairs] for task, pairs in chosen.items()}


# ------------------------------------------------------------ the real thing
def validate_dataset_dir(dataset_dir: str | os.PathLike | None) -> Path:
    """The split folder whose ``.hydra/merged_config.yaml`` builds the env, checked to exist."""
    if dataset_dir is None:
        raise InvalidInputError("the real CALVIN env needs the data set split (--dataset-dir / "
                                "CalvinEvalConfig.dataset_dir) whose .hydra/merged_config.yaml builds it, e.g. "
                                "task_D_D/validation; docs/calvin.md shows how to make one without the data set")
    path = Path(dataset_dir)
    config = path / ".hydra" / "merged_config.yaml"
    if not config.is_file():
        raise InputNotFoundError(f"CALVIN dataset dir {path}: no {config.relative_to(path)} "
                                 f"({'the folder does not exist' if not path.is_dir() else 'not a CALVIN split'})")
    return path


def write_split_config(out_dir: str | os.PathLike, *, scene: str = "calvin_scene_D") -> Path:
    """A split folder that ``--dataset-dir`` accepts, without the data set.

    Composes calvin_env's own ``config_data_collection`` (static and gripper cameras, the
    ``panda_longer_finger`` robot, ``scene``) and saves it resolved as
    ``out_dir/.hydra/merged_config.yaml``, the file a downloaded split carries.
    """
    try:
        import calvin_env
        from hydra import compose, initialize_config_dir
        from omegaconf import OmegaConf
    except ImportError as err:
        raise CalvinNotInstalledError(f"cannot import calvin_env / hydra ({err}); {CALVIN_INSTALL}") from err
    root = Path(calvin_env.__file__).resolve().parents[1]
    overrides = ["cameras=static_and_gripper", "use_vr=false", f"scene={scene}", "robot=panda_longer_finger",
                 f"data_path={root / 'data'}"]
    with initialize_config_dir(config_dir=str(root / "conf"), version_base=None):
        cfg = compose(config_name="config_data_collection", overrides=overrides)
    from patchalign.atomic import write_text_atomic

    path = Path(out_dir) / ".hydra" / "merged_config.yaml"
    path.parent.mkdir(parents=True, exist_ok=True)
    write_text_atomic(path, OmegaConf.to_yaml(cfg, resolve=True))
    return Path(out_dir)


def make_calvin_env(config: CalvinEvalConfig, *, cameras: Sequence[str] | None = None) -> Any:
    """The PyBullet environment of ``config.dataset_dir``, rendering headless with EGL.

    Args:
        cameras: the cameras of the split's config to build (default: only
            ``config.static_camera``, the one the policy sees). Each camera costs its render
            on every rendered step (the gripper camera ~0.1 s on a CPU), so the others are left out.

    Raises:
        ValueError: a camera the split's config does not have.
    """
    from patchalign.envs.gl_order import import_policy_stack

    path = validate_dataset_dir(config.dataset_dir)
    import_policy_stack()  # before PyBullet's EGL plugin (see patchalign.envs.gl_order)
    try:
        import hydra
        from omegaconf import OmegaConf

        import calvin_env  # noqa: F401
    except ImportError as err:
        raise CalvinNotInstalledError(f"cannot import calvin_env / hydra ({err}); {CALVIN_INSTALL}") from err
    render_config = OmegaConf.load(path / ".hydra" / "merged_config.yaml")
    wanted = list(cameras) if cameras is not None else [config.static_camera]
    available = list(render_config.env.cameras.keys())
    unknown = [c for c in wanted if c not in available]
    if unknown:
        raise ValueError(f"{path}: the split's config has no camera {unknown} (it has {available})")
    for name in available:
        if name not in wanted:
            del render_config.env.cameras[name]
    return hydra.utils.instantiate(render_config.env, show_gui=False, use_vr=False, use_scene_info=True, use_egl=True)


def make_calvin_oracle(config: CalvinEvalConfig) -> Any:
    """CALVIN's task oracle, instantiated from its task definition YAML with hydra."""
    try:
        import calvin_env
        import hydra
        from omegaconf import OmegaConf
    except ImportError as err:
        raise CalvinNotInstalledError(
            f"cannot import calvin_env / hydra / omegaconf ({err}); {CALVIN_INSTALL}") from err
    path = Path(config.tasks_config) if config.tasks_config else Path(calvin_env.__file__).resolve().parents[1] / "conf" / "tasks" / "new_playtable_tasks.yaml"
    if not os.path.isfile(path):
        raise InputNotFoundError(f"CALVIN task definitions not found at {path}; set CalvinEvalConfig.tasks_config")
    return hydra.utils.instantiate(OmegaConf.load(path))
