"""Scripted-expert demonstrations on Meta-World, written to an ``EpisodeStore``.

Meta-World ships a scripted expert per task (formats.md: 98.4% success
over 2,500 random episodes), and 3D Diffusion Policy's protocol trains on
10 expert demos per task. This module records them in the canonical
episode format (docs/contracts.md) that every patchalign reader produces:

- one episode per demo, every frame: ``rgb``, ``depth``, ``pcd`` (world
  xyz cropped to the task workspace, NaN outside), ``proprio`` (8-d, see
  :mod:`.env`), the raw 4-d action as ``env_action`` (as executed, i.e.
  clipped to [-1, 1]), intrinsics and per-frame extrinsics;
- ``action[t]``, the 8-d pose target of frame t. ``"next_pose"`` (default,
  the dense-store rule of the contracts): the proprio state after the step.
  ``"commanded"``: the expert's command itself, the TCP setpoint after the
  step (:attr:`~.env.MetaWorldEnv.tcp_setpoint`) and the commanded gripper
  effort as an openness, ``(1 - g) / 2`` for the command ``g`` in [-1, 1]
  (1 = open, 0 = closed at full effort; several experts grasp at partial
  effort). Executed by a :class:`~.controller.PositionController` with
  ``gripper="linear"``, commanded targets reproduce the expert's actions
  exactly, where the measured next pose lags the setpoint by centimetres
  (docs/experiments/metaworld-ceiling-commanded-vs-measured.md);
- ``keyframes``: the frames where the expert's gripper command switches
  between open and closed (the gripper starts open), plus the last frame;
- only successful episodes are kept, each stopped ``steps_after_success``
  steps after the first success to keep demos short. Each seed is first run
  without rendering (about 1 ms a step) and only rendered when the expert
  succeeds, so a failed seed costs no rendering.

Seeds: candidate k of a task uses ``episode_seed("collect", seed, k)``;
demos are the first ``demos`` candidates whose expert succeeds. A re-run
skips every (task, seed) already in the store and the seeds that failed
before (kept in the store metadata), so an interrupted collection resumes
where it stopped and never duplicates an episode.
"""

from __future__ import annotations

import logging
import time
import warnings
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable, Literal, Sequence

import numpy as np

from patchalign.envs.metaworld.controller import openness_from_gripper_command
from patchalign.envs.metaworld.env import MAX_EPISODE_STEPS, MetaWorldEnv
from patchalign.envs.metaworld.seeds import EPISODES_PER_SPACE, episode_seed
from patchalign.envs.metaworld.defaults import ACTION_TARGETS, DEFAULT_ACTION_TARGET, DEFAULT_CAMERAS, DEFAULT_IMAGE_SIZE
from patchalign.envs.metaworld.tasks import DEFAULT_WORKSPACE, expert_policy, region_floor, validate_task
from patchalign.errors import InvalidInputError

logger = logging.getLogger(__name__)

ActionTarget = Literal["next_pose", "commanded"]
# Store-metadata key listing, per task, the collection seeds whose expert failed.
FAILED_SEEDS_KEY = "metaworld_failed_collect_seeds"
# Collection settings that every episode of one store must share.
_STORE_SETTINGS = ("cameras", "image_size", "render_quality", "action_target", "workspace")


@dataclass(frozen=True)
class CollectConfig:
    """Settings of a demonstration collection.

    Attributes:
        tasks: task names.
        demos: successful demos to keep per task.
        cameras: camera names, in the order of the camera axis.
        image_size: H = W in pixels.
        seed: base collection seed (see :func:`~.seeds.episode_seed`).
        max_attempts_per_demo: give up on a task after ``demos *
            max_attempts_per_demo`` candidate seeds.
        render_quality: ``"fast"`` or ``"default"``.
        steps_after_success: env steps kept after the first success.
        max_steps: episode limit; an expert that has not succeeded by then failed.
        action_target: ``"next_pose"`` or ``"commanded"`` (module docstring).
    """

    tasks: tuple[str, ...]
    demos: int = 10
    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    image_size: int = DEFAULT_IMAGE_SIZE
    seed: int = 0
    max_attempts_per_demo: int = 5
    render_quality: str = "fast"
    steps_after_success: int = 5
    max_steps: int = MAX_EPISODE_STEPS
    action_target: str = DEFAULT_ACTION_TARGET

    def __post_init__(self) -> None:
        object.__setattr__(self, "tasks", tuple(validate_task(t) for t in self.tasks))
        object.__setattr__(self, "cameras", tuple(self.cameras))
        if not self.tasks:
            raise InvalidInputError("CollectConfig.tasks is empty")
        if not self.cameras:
            raise InvalidInputError("CollectConfig.cameras is empty")
        for name in ("demos", "image_size", "max_attempts_per_demo", "max_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidInputError(f"CollectConfig.{name} must be a positive int, got {value!r}")
        if self.demos * self.max_attempts_per_demo > EPISODES_PER_SPACE:
            raise InvalidInputError("CollectConfig: demos * max_attempts_per_demo must stay below "
                                    f"{EPISODES_PER_SPACE}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int) or self.seed < 0:
            raise InvalidInputError(f"CollectConfig.seed must be a non-negative int, got {self.seed!r}")
        if isinstance(self.steps_after_success, bool) or not isinstance(self.steps_after_success, int) or self.steps_after_success < 0:
            raise InvalidInputError("CollectConfig.steps_after_success must be an int >= 0, got "
                                    f"{self.steps_after_success!r}")
        if self.max_steps > MAX_EPISODE_STEPS:
            raise InvalidInputError(f"CollectConfig.max_steps must be <= {MAX_EPISODE_STEPS}, got {self.max_steps}")
        if self.render_quality not in ("fast", "default"):
            raise InvalidInputError("CollectConfig.render_quality must be 'fast' or 'default', got "
                                    f"{self.render_quality!r}")
        if self.action_target not in ACTION_TARGETS:
            raise InvalidInputError(f"CollectConfig.action_target must be one of {ACTION_TARGETS}, got "
                                    f"{self.action_target!r}")

    def store_settings(self) -> dict[str, Any]:
        """The settings every episode of a store must share (JSON)."""
        return {
            "cameras": list(self.cameras),
            "image_size": self.image_size,
            "render_quality": self.render_quality,
            "action_target": self.action_target,
            "workspace": DEFAULT_WORKSPACE.to_dict(),
        }


@dataclass
class TaskReport:
    """What the collection of one task did."""

    task: str
    demos: int = 0  # demos of this run's seed sequence now in the store
    new: int = 0  # demos recorded by this call
    failures: int = 0  # expert failures met by this call
    known_failures: int = 0  # failed seeds skipped because an earlier run tried them
    candidates: int = 0  # candidate seeds looked at
    lengths: list[int] = field(default_factory=list)  # frames of each new demo
    frames_rendered: int = 0  # frames rendered, failed attempts included
    seconds: float = 0.0
    complete: bool = False

    @property
    def frames_per_second(self) -> float:
        return self.frames_rendered / self.seconds if self.seconds > 0 else float("nan")

    def summary(self) -> str:
        text = f"{self.task}: {self.demos} demos ({self.new} new), {self.failures} expert failures"
        if self.known_failures:
            text += f" (+{self.known_failures} known from before)"
        if self.lengths:
            text += f", lengths {min(self.lengths)}-{max(self.lengths)} (mean {np.mean(self.lengths):.0f})"
        if self.frames_rendered:
            text += f", {self.frames_per_second:.0f} frames/s"
        return text if self.complete else text + " - INCOMPLETE (raise --max-attempts-per-demo)"

    def to_dict(self) -> dict[str, Any]:
        return {**asdict(self), "frames_per_second": self.frames_per_second}


# ------------------------------------------------------------- one episode
@dataclass
class _Recording:
    """Per-frame buffers of one expert episode."""

    rgb: list[np.ndarray] = field(default_factory=list)
    depth: list[np.ndarray] = field(default_factory=list)
    pcd: list[np.ndarray] = field(default_factory=list)
    extrinsics: list[np.ndarray] = field(default_factory=list)
    proprio: list[np.ndarray] = field(default_factory=list)
    target: list[np.ndarray] = field(default_factory=list)
    env_action: list[np.ndarray] = field(default_factory=list)

    def add_frame(self, obs: dict[str, np.ndarray]) -> None:
        self.rgb.append(obs["rgb"])
        self.depth.append(obs["depth"])
        self.pcd.append(obs["pcd"])
        self.extrinsics.append(obs["extrinsics"])
        self.proprio.append(obs["proprio"])


def expert_action(expert: Any, env: MetaWorldEnv) -> np.ndarray:
    """The expert's action for the current state, as executed (clipped to [-1, 1])."""
    with warnings.catch_warnings():
        # Meta-World's experts warn whenever their gains saturate the action.
        warnings.filterwarnings("ignore", message="Constant\\(s\\) may be too high")
        action = expert.get_action(env.state_observation)
    return np.clip(np.asarray(action, dtype=np.float32), -1.0, 1.0)


def expert_success_step(env: MetaWorldEnv, expert: Any, seed: int) -> int | None:
    """Run the expert without rendering; the step of its first success, or None.

    The simulation does not depend on rendering and the experts are
    stateless, so this predicts the recorded run at ~1 ms a step and failed
    seeds never pay for 500 rendered frames.
    """
    env.reset(seed=seed)
    for t in range(env.max_steps):
        _, _, success, _ = env.step(expert_action(expert, env), render=False)
        if success:
            return t
    return None


def record_expert_episode(
    env: MetaWorldEnv,
    expert: Any,
    seed: int,
    *,
    steps_after_success: int = 5,
    action_target: str = DEFAULT_ACTION_TARGET,
) -> tuple[Any | None, int]:
    """Run the expert once and record it (only if it succeeds).

    Args:
        env: a rendering env of the task.
        expert: the task's scripted policy (``get_action(state) -> (4,)``).
        seed: the episode's env seed.
        steps_after_success: steps kept after the first success.
        action_target: ``"next_pose"`` or ``"commanded"`` (module docstring).

    Returns:
        ``(episode, frames_rendered)``: the :class:`~patchalign.data.Episode`,
        or ``None`` when the expert did not succeed within ``env.max_steps``.

    Raises:
        RuntimeError: if the rendered run does not repeat the dry run (the
            simulation would not be deterministic).
    """
    from patchalign.data import Episode
    from patchalign.data.episode import REGION_FLOOR_KEY

    if action_target not in ACTION_TARGETS:
        raise InvalidInputError(f"action_target must be one of {ACTION_TARGETS}, got {action_target!r}")
    success_step = expert_success_step(env, expert, seed)
    if success_step is None:
        return None, 0
    last_step = min(success_step + steps_after_success, env.max_steps - 1)
    rec = _Recording()
    obs = env.reset(seed=seed)
    intrinsics = obs["intrinsics"]
    first_success = None
    for t in range(last_step + 1):
        rec.add_frame(obs)
        action = expert_action(expert, env)
        # The pose after the last step is needed (as its target), its image is not.
        obs, _, success, _ = env.step(action, render=t < last_step)
        rec.env_action.append(action)
        rec.target.append(pose_target(env, obs["proprio"], action, action_target))
        if success and first_success is None:
            first_success = t
    if first_success != success_step:
        raise RuntimeError(
            f"{env.task} seed {seed}: the expert first succeeded at step {first_success} when rendered "
            f"but at step {success_step} in the dry run; the simulation is not deterministic"
        )
    episode = Episode(
        rgb=np.stack(rec.rgb),
        pcd=np.stack(rec.pcd),
        proprio=np.stack(rec.proprio).astype(np.float32),
        action=np.stack(rec.target).astype(np.float32),
        instruction=env.instruction,
        task=env.task,
        cameras=list(env.camera_names),
        seed=int(seed),
        keyframes=gripper_keyframes(np.stack(rec.env_action)[:, 3]),
        intrinsics=intrinsics.astype(np.float32),
        extrinsics=np.stack(rec.extrinsics).astype(np.float32),
        depth=np.stack(rec.depth).astype(np.float32),
        env_action=np.stack(rec.env_action).astype(np.float32),
        meta={
            "benchmark": "metaworld",
            "success_step": int(success_step),
            "action_target": action_target,
            "image_size": [env.height, env.width],
            "render_quality": env.render_quality,
            "workspace": env.workspace.to_dict() if env.workspace is not None else None,
            REGION_FLOOR_KEY: region_floor(env.task),
        },
    )
    return episode, len(rec.rgb)


def pose_target(env: MetaWorldEnv, next_proprio: np.ndarray, action: np.ndarray, rule: str) -> np.ndarray:
    """The 8-d pose target of the frame on which ``action`` was taken."""
    if rule == "next_pose":
        return next_proprio.copy()
    target = next_proprio.astype(np.float64, copy=True)
    target[:3] = env.tcp_setpoint
    target[7] = openness_from_gripper_command(float(action[3]))
    return target.astype(np.float32)


def gripper_keyframes(gripper_commands: np.ndarray) -> np.ndarray:
    """Frames where the gripper command switches open <-> closed, plus the last frame.

    Args:
        gripper_commands: ``(T,)`` 4th action components (> 0 = close). The
            gripper is open before frame 0 (Meta-World resets it open).

    Returns:
        ``(K,)`` int64 sorted frame indices.
    """
    closed = np.asarray(gripper_commands) > 0
    previous = np.concatenate([[False], closed[:-1]])
    changes = np.flatnonzero(closed != previous)
    return np.union1d(changes, [closed.shape[0] - 1]).astype(np.int64)


# ------------------------------------------------------------- a whole task
def collect_task(
    store: Any,
    task: str,
    config: CollectConfig,
    *,
    progress: bool = True,
    on_episode: Callable[[int, Any], None] | None = None,
) -> TaskReport:
    """Collect the demos of one task into ``store`` (resumable; module docstring).

    Args:
        store: an open :class:`~patchalign.data.EpisodeStore`.
        task: the task.
        config: collection settings.
        progress: show a progress bar.
        on_episode: called as ``on_episode(store_index, episode)`` after each
            episode is written (an exception raised there stops the collection
            with the written episodes kept).

    Returns:
        The :class:`TaskReport`.
    """
    from tqdm.auto import tqdm

    validate_task(task)
    report = TaskReport(task=task)
    failed = set(store.metadata.get(FAILED_SEEDS_KEY, {}).get(_failure_key(task, config), []))
    max_candidates = config.demos * config.max_attempts_per_demo
    env: MetaWorldEnv | None = None
    expert = expert_policy(task)
    started = time.perf_counter()
    bar = tqdm(total=config.demos, desc=task, unit="demo", disable=not progress)
    try:
        for index in range(max_candidates):
            if report.demos >= config.demos:
                break
            seed = episode_seed("collect", config.seed, index)
            report.candidates += 1
            if store.lookup(task=task, seed=seed) is not None:
                report.demos += 1
                bar.update(1)
                continue
            if seed in failed:
                report.known_failures += 1
                continue
            if env is None:
                env = _make_env(task, config)
            episode, rendered = record_expert_episode(
                env, expert, seed, steps_after_success=config.steps_after_success, action_target=config.action_target
            )
            report.frames_rendered += rendered
            if episode is None:
                report.failures += 1
                failed.add(seed)
                _remember_failure(store, _failure_key(task, config), seed)
                bar.set_postfix(failures=report.failures)
                continue
            stored = store.write_episode(episode)
            report.demos += 1
            report.new += 1
            report.lengths.append(episode.num_frames)
            bar.update(1)
            if on_episode is not None:
                on_episode(stored, episode)
    finally:
        bar.close()
        report.seconds = time.perf_counter() - started
        if env is not None:
            env.close()
    report.complete = report.demos >= config.demos
    if not report.complete:
        logger.warning(
            "%s: only %d of %d demos after %d candidate seeds (%d expert failures)",
            task, report.demos, config.demos, report.candidates, report.failures + report.known_failures,
        )
    return report


def collect(
    config: CollectConfig,
    out: str | Path,
    *,
    progress: bool = True,
    on_episode: Callable[[int, Any], None] | None = None,
) -> list[TaskReport]:
    """Collect every task of ``config`` into the store at ``out`` (created if absent).

    Raises:
        ValueError: when ``out`` holds a store collected with other settings
            (cameras, image size, render quality, action target, workspace).
    """
    store = open_collection_store(out, config)
    reports = []
    for task in config.tasks:
        report = collect_task(store, task, config, progress=progress, on_episode=on_episode)
        logger.info(report.summary())
        reports.append(report)
    return reports


def open_collection_store(out: str | Path, config: CollectConfig) -> Any:
    """Create the store, or open it and check it was collected with the same settings."""
    from patchalign.data import EpisodeStore

    settings = config.store_settings()
    root = Path(out)
    if not (root.exists() and any(root.iterdir())):
        return EpisodeStore.create(root, metadata={"benchmark": "metaworld", "collect_settings": settings})
    store = EpisodeStore.open(root)
    existing = store.metadata.get("collect_settings")
    if existing is None:
        if len(store):
            raise InvalidInputError(f"{root} holds episodes that were not collected by `patchalign collect metaworld`")
        store.update_metadata(benchmark="metaworld", collect_settings=settings)
        return store
    different = {k: (existing.get(k), settings[k]) for k in _STORE_SETTINGS if existing.get(k) != settings[k]}
    if different:
        details = ", ".join(f"{k}: stored {a!r}, asked {b!r}" for k, (a, b) in different.items())
        raise InvalidInputError(f"{root} was collected with other settings ({details}); use another --out folder")
    return store


def _make_env(task: str, config: CollectConfig) -> MetaWorldEnv:
    return MetaWorldEnv(
        task,
        seed=episode_seed("collect", config.seed, 0),
        cameras=config.cameras,
        image_size=config.image_size,
        render_quality=config.render_quality,
        workspace=DEFAULT_WORKSPACE,
        max_steps=config.max_steps,
    )


def _failure_key(task: str, config: CollectConfig) -> str:
    # A seed that failed within max_steps may succeed with a longer limit.
    return f"{task}@max_steps={config.max_steps}"


def _remember_failure(store: Any, key: str, seed: int) -> None:
    failures = {k: list(v) for k, v in store.metadata.get(FAILED_SEEDS_KEY, {}).items()}
    failures[key] = sorted({*failures.get(key, []), int(seed)})
    store.update_metadata(**{FAILED_SEEDS_KEY: failures})


def parse_cameras(camera: str | None, cameras: str | None) -> tuple[str, ...]:
    """The camera list from ``--camera NAME`` / ``--cameras a,b`` (not both)."""
    if camera and cameras:
        raise InvalidInputError("give --camera or --cameras, not both")
    names: Sequence[str] = [c.strip() for c in (cameras or camera or ",".join(DEFAULT_CAMERAS)).split(",") if c.strip()]
    if not names:
        raise InvalidInputError("no camera given")
    return tuple(names)
