"""Scripted CALVIN demonstrations, in the store layout of the CALVIN converter.

For each task, candidate starts come from :func:`~.starts.collection_starts` (CALVIN's own
initial conditions, never the evaluation's, seeded variants). A candidate is run in the real
simulator: its setup subtasks first (``stack_block``: a scripted lift, not recorded, ended as
soon as CALVIN's oracle reports the lift, as the evaluation hands over to the next subtask),
then the task's expert (:mod:`.experts`), every frame rendered by the static camera only. The
episode is kept only when CALVIN's task oracle (calvin_env's ``Tasks`` from
``new_playtable_tasks.yaml``, the one the evaluation uses) reports the task done within
``max_steps`` (CALVIN's 360), and it ends ``steps_after_success`` frames after that.

The episode is what :func:`~.format.calvin_episode` makes of the recording, the function the
converter makes its episodes with: static RGB-D and point cloud, ``proprio`` the tool pose,
``action[t]`` the pose at frame t + 1, the executed absolute actions as ``env_action``,
keyframes at the gripper changes, one of CALVIN's training instructions for the task
(calvin_models' ``new_playtable.yaml``, chosen by the start's key), the start state as
``initial_robot_obs`` / ``initial_scene_obs`` (for ``stack_block``: after the lift, the
stacking segment's first frame, as a converted segment has it).

Resuming: an episode's ``seed`` is its start's key; a re-run skips the starts already in the
store and the ones whose expert failed before (kept in the store's metadata with the reason),
so an interrupted collection continues where it stopped and never duplicates an episode; the
store writes each episode atomically, so an interrupted one leaves nothing.
"""

from __future__ import annotations

import logging
import time
from collections import Counter
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from patchalign.envs.calvin.experts import EXPERT_TASKS, expert_family, make_expert
from patchalign.envs.calvin.format import ENV_ACTION_LAYOUT, calvin_episode, resolve_tasks
from patchalign.envs.calvin.sim import Sim
from patchalign.envs.calvin.starts import CollectionStart

logger = logging.getLogger(__name__)

__all__ = [
    "CalvinCollectConfig",
    "TaskReport",
    "calvin_training_instructions",
    "collect_calvin",
    "collect_task",
    "record_demo",
    "run_subtask",
]

# Store-metadata key: per task (and step limit), the start keys whose expert failed, with why.
FAILED_STARTS_KEY = "calvin_failed_collect_starts"
_STORE_SETTINGS = ("static_camera", "camera", "max_steps", "steps_after_success")


@dataclass(frozen=True)
class CalvinCollectConfig:
    """Settings of a scripted CALVIN collection.

    Attributes:
        tasks: the paper's labels or CALVIN task ids (each with an expert).
        demos: successful demonstrations to keep per task.
        seed: the collection seed (order of the start conditions, the variants' draws).
        max_attempts_per_demo: give up on a task after ``demos * max_attempts_per_demo``
            candidate starts.
        max_steps: environment steps the expert gets (CALVIN's subtask budget: 360); setup
            subtasks get as many.
        steps_after_success: frames kept after the oracle's first success.
        static_camera: the env camera recorded (and the only one rendered).
    """

    tasks: tuple[str, ...]
    demos: int = 50
    seed: int = 0
    max_attempts_per_demo: int = 3
    max_steps: int = 360
    steps_after_success: int = 5
    static_camera: str = "static"

    def __post_init__(self) -> None:
        if isinstance(self.tasks, str):
            raise ValueError(f"CalvinCollectConfig.tasks must be a list, got the string {self.tasks!r}")
        ids = tuple(resolve_tasks(list(self.tasks)))
        missing = [t for t in ids if t not in EXPERT_TASKS]
        if missing:
            raise ValueError(f"no scripted expert for {missing}; experts exist for {list(EXPERT_TASKS)}")
        if not ids:
            raise ValueError("CalvinCollectConfig.tasks is empty")
        object.__setattr__(self, "tasks", ids)
        for name in ("demos", "max_attempts_per_demo", "max_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"CalvinCollectConfig.{name} must be a positive int, got {value!r}")
        for name in ("seed", "steps_after_success"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 0:
                raise ValueError(f"CalvinCollectConfig.{name} must be an int >= 0, got {value!r}")

    def store_settings(self, camera: Any) -> dict[str, Any]:
        """What every episode of one store must share (JSON)."""
        return {"static_camera": self.static_camera, "max_steps": self.max_steps,
                "steps_after_success": self.steps_after_success,
                "camera": {"view_matrix": np.round(camera.view_matrix, 6).tolist(), "fov": camera.fov_deg,
                           "width": camera.width, "height": camera.height}}


@dataclass
class TaskReport:
    """What the collection of one task did."""

    task: str
    demos: int = 0  # demos of this seed's candidates now in the store
    new: int = 0  # recorded by this call
    failures: int = 0  # expert failures met by this call
    failure_reasons: dict[str, int] = field(default_factory=dict)
    known_failures: int = 0  # failed starts skipped because an earlier run tried them
    candidates: int = 0  # candidate starts looked at
    lengths: list[int] = field(default_factory=list)  # frames of each new demo
    frames_rendered: int = 0  # failed attempts included
    seconds: float = 0.0
    complete: bool = False

    @property
    def seconds_per_demo(self) -> float:
        return self.seconds / self.new if self.new else float("nan")

    def summary(self) -> str:
        text = f"{self.task}: {self.demos} demos ({self.new} new), {self.failures} expert failures"
        if self.failure_reasons:
            text += " (" + ", ".join(f"{n}x {r}" for r, n in sorted(self.failure_reasons.items())) + ")"
        if self.known_failures:
            text += f", {self.known_failures} known from before"
        if self.lengths:
            text += f", lengths {min(self.lengths)}-{max(self.lengths)} (mean {np.mean(self.lengths):.0f})"
        if self.new:
            text += f", {self.seconds_per_demo:.1f} s/demo"
        return text if self.complete else text + " - INCOMPLETE (raise --max-attempts-per-demo)"

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "seconds_per_demo": self.seconds_per_demo}


# ------------------------------------------------------------------ running
@dataclass
class SubtaskRun:
    """How one scripted subtask went: ``success_step`` (index of the step after which the
    oracle first reported the task, or None) and the expert's ``failure`` reason, if any."""

    success_step: int | None
    steps: int
    failure: str | None = None


def run_subtask(sim: Sim, oracle: Any, task: str, max_steps: int, *,
                on_step: Callable[[Any, dict[str, Any], dict[str, Any]], None] | None = None,
                render: Callable[[int], bool] | None = None, steps_after_success: int = 0) -> SubtaskRun:
    """Run ``task``'s expert from the current state until the oracle reports it (plus
    ``steps_after_success`` steps), the expert gives up, or ``max_steps`` steps.

    Args:
        on_step: called as ``on_step(action, obs, info)`` after every step.
        render: ``render(t) -> bool``: whether step t's observation needs images (default never).
    """
    start_info = sim.get_info()
    expert = make_expert(task, sim.scene())
    success_step = None
    for t in range(max_steps):
        action = expert.act(sim.scene()).calvin_action()
        if expert.failure:
            return SubtaskRun(success_step, t, expert.failure)
        last = success_step is not None and t >= success_step + steps_after_success
        obs, info = sim.step(action, render=bool(render and render(t)) and not last)
        if on_step is not None:
            on_step(action, obs, info)
        if success_step is None and task in oracle.get_task_info_for_set(start_info, info, {task}):
            success_step = t
        if success_step is not None and t >= success_step + steps_after_success:
            return SubtaskRun(success_step, t + 1)
    return SubtaskRun(success_step, max_steps, None if success_step is not None else "timeout")


def record_demo(sim: Sim, oracle: Any, start: CollectionStart, config: CalvinCollectConfig, instruction: str,
                *, label: str | None = None) -> tuple[Any | None, int, str | None]:
    """Run one candidate start; the recorded episode when the oracle reports the task.

    Returns:
        ``(episode or None, frames rendered, failure reason or None)``.
    """
    sim.reset(start.state)
    for setup in start.setup:
        run = run_subtask(sim, oracle, setup, config.max_steps)
        if run.success_step is None:
            return None, 0, f"setup {setup}: {run.failure}"
    first = sim.render()
    initial = first["robot_obs"].copy(), first["scene_obs"].copy()
    rgb, depth, robot, actions = [], [], [], []
    frame = {"obs": first}

    def record(action: Any, obs: dict[str, Any], info: dict[str, Any]) -> None:
        current = frame["obs"]
        rgb.append(np.asarray(current["rgb_obs"][f"rgb_{config.static_camera}"]))
        depth.append(np.asarray(current["depth_obs"][f"depth_{config.static_camera}"]))
        robot.append(np.asarray(current["robot_obs"], dtype=np.float64))
        (x, y, z), euler, (g,) = action
        actions.append(np.array([x, y, z, *euler, g], dtype=np.float64))
        frame["obs"] = obs

    run = run_subtask(sim, oracle, start.task, config.max_steps, on_step=record, render=lambda t: True,
                      steps_after_success=config.steps_after_success)
    if run.success_step is None:
        return None, len(rgb), run.failure or "timeout"
    episode = calvin_episode(
        np.stack(rgb), np.stack(depth), np.stack(robot), frame["obs"]["robot_obs"], np.stack(actions), sim.camera,
        instruction=instruction, task=start.task, seed=start.key,
        meta={
            "source": "calvin_scripted",
            "split": "scripted",
            "paper_label": label or start.task,
            "camera_source": sim.camera.source,
            "env_action_layout": ENV_ACTION_LAYOUT,
            "initial_robot_obs": initial[0].tolist(),
            "initial_scene_obs": initial[1].tolist(),
            "start_condition": start.condition,
            "start_variant": start.variant,
            "setup": list(start.setup),
            "success_step": int(run.success_step),
            "expert": expert_family(start.task),
        },
    )
    return episode, len(rgb), None


# --------------------------------------------------------------- instructions
def calvin_training_instructions() -> dict[str, list[str]] | None:
    """CALVIN's training instructions per task (calvin_models' ``new_playtable.yaml``), if installed."""
    try:
        import calvin_agent
    except ImportError:
        return None
    import yaml

    for root in (Path(p).resolve().parent for p in getattr(calvin_agent, "__path__", [])):
        path = root / "conf" / "annotations" / "new_playtable.yaml"
        if path.is_file():
            data = yaml.safe_load(path.read_text())
            return {str(task): [str(t) for t in texts] for task, texts in data.items()}
    return None


def pick_instruction(instructions: Mapping[str, Sequence[str]], task: str, key: int) -> str:
    texts = instructions.get(task)
    if not texts:
        raise ValueError(f"no instruction for CALVIN task {task!r} in the annotations")
    return str(texts[key % len(texts)])


# --------------------------------------------------------------- a whole task
def collect_task(
    store: Any,
    sim: Sim,
    oracle: Any,
    task: str,
    starts: Iterable[CollectionStart],
    config: CalvinCollectConfig,
    instructions: Mapping[str, Sequence[str]],
    *,
    label: str | None = None,
    progress: bool = True,
) -> TaskReport:
    """Collect ``config.demos`` demonstrations of ``task`` into ``store`` (resumable)."""
    from tqdm.auto import tqdm

    report = TaskReport(task=task)
    failure_key = f"{task}@max_steps={config.max_steps}"
    failed = {int(k) for k in store.metadata.get(FAILED_STARTS_KEY, {}).get(failure_key, {})}
    limit = config.demos * config.max_attempts_per_demo
    started = time.perf_counter()
    bar = tqdm(total=config.demos, desc=task, unit="demo", disable=not progress)
    reasons: Counter[str] = Counter()
    try:
        for start in starts:
            if report.demos >= config.demos or report.candidates >= limit:
                break
            report.candidates += 1
            if store.lookup(task=task, seed=start.key) is not None:
                report.demos += 1
                bar.update(1)
                continue
            if start.key in failed:
                report.known_failures += 1
                continue
            episode, rendered, reason = record_demo(sim, oracle, start, config,
                                                    pick_instruction(instructions, task, start.key), label=label)
            report.frames_rendered += rendered
            if episode is None:
                report.failures += 1
                reasons[str(reason)] += 1
                failed.add(start.key)
                _remember_failure(store, failure_key, start.key, str(reason))
                bar.set_postfix(failures=report.failures)
                logger.info("%s start %d (variant %d): expert failed (%s)", task, start.key, start.variant, reason)
                continue
            store.write_episode(episode)
            report.demos += 1
            report.new += 1
            report.lengths.append(episode.num_frames)
            bar.update(1)
    finally:
        bar.close()
        report.seconds = time.perf_counter() - started
        report.failure_reasons = dict(reasons)
    report.complete = report.demos >= config.demos
    if not report.complete:
        logger.warning("%s: only %d of %d demos after %d candidate starts (%d expert failures)",
                       task, report.demos, config.demos, report.candidates, report.failures + report.known_failures)
    return report


def _remember_failure(store: Any, key: str, start_key: int, reason: str) -> None:
    failures = {k: dict(v) for k, v in store.metadata.get(FAILED_STARTS_KEY, {}).items()}
    failures.setdefault(key, {})[str(start_key)] = reason
    store.update_metadata(**{FAILED_STARTS_KEY: failures})


def open_collection_store(out: str | Path, config: CalvinCollectConfig, camera: Any) -> Any:
    """Create the store, or open it and check it was collected with the same settings."""
    from patchalign.data import EpisodeStore

    settings = config.store_settings(camera)
    root = Path(out)
    metadata = {"source": "calvin_scripted", "camera_source": camera.source, "collect_settings": settings}
    if not (root.exists() and any(root.iterdir())):
        return EpisodeStore.create(root, metadata={**metadata, "tasks": {}})
    store = EpisodeStore.open(root)
    existing = store.metadata.get("collect_settings")
    if existing is None:
        if len(store):
            raise ValueError(f"{root} holds episodes that were not collected by `patchalign collect calvin`")
        store.update_metadata(**metadata, tasks={})
        return store
    different = {k: (existing.get(k), settings[k]) for k in _STORE_SETTINGS if existing.get(k) != settings[k]}
    if different:
        details = ", ".join(f"{k}: stored {a!r}, asked {b!r}" for k, (a, b) in different.items())
        raise ValueError(f"{root} was collected with other settings ({details}); use another --out folder")
    return store


def collect_calvin(
    config: CalvinCollectConfig,
    out: str | Path,
    *,
    sim: Sim,
    oracle: Any,
    starts: Callable[[str], Iterable[CollectionStart]],
    instructions: Mapping[str, Sequence[str]] | None = None,
    progress: bool = True,
) -> list[TaskReport]:
    """Collect every task of ``config`` into the store at ``out`` (created if absent).

    Args:
        sim: the simulator (:class:`~.sim.CalvinSim` around calvin_env, or a fake).
        oracle: CALVIN's task oracle (``get_task_info_for_set``).
        starts: ``task -> candidate starts`` (e.g. :func:`~.starts.collection_starts`).
        instructions: ``{task: [texts]}`` (default CALVIN's training annotations).

    Raises:
        ValueError: ``out`` holds a store collected with other settings, or no instructions.
    """
    if instructions is None:
        instructions = calvin_training_instructions()
        if instructions is None:
            raise ValueError("CALVIN's training instructions come from calvin_models (docs/calvin.md); "
                             "install it or pass instructions")
    labels = resolve_tasks(list(config.tasks))
    store = open_collection_store(out, config, sim.camera)
    store.update_metadata(tasks={**store.metadata.get("tasks", {}), **labels})
    reports = []
    for task in config.tasks:
        report = collect_task(store, sim, oracle, task, starts(task), config, instructions, label=labels[task],
                              progress=progress)
        logger.info(report.summary())
        reports.append(report)
    return reports
