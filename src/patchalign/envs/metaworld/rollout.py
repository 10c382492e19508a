"""Closed-loop evaluation on Meta-World: receding-horizon execution of a pose predictor.

A predictor is anything with the interface of
``PatchAlignPolicy.predict_action``: it takes a batch in the layout of
docs/contracts.md (``rgb`` float in [0, 1] ``(B, ncam, 3, H, W)``, ``pcd``
``(B, ncam, 3, H, W)``, ``instruction`` list of B str, ``gripper_history``
``(B, nhist, 8)``, ``task``) and returns ``(B, L, 8)`` absolute target
poses (xyz, quaternion xyzw, openness) as a tensor or an array.

Execution (method.md §5, trajectory mode: "predict L future poses ...
executed step by step", here in receding horizon) is the shared loop of
:mod:`patchalign.envs.runner` with a :class:`~patchalign.policy.closed_loop.ClosedLoop`:
every ``replan_every`` env steps the predictor is asked for a plan of ``horizon``
poses, and the :class:`~.controller.PositionController` tracks the plan's
positions one by one, ``steps_per_waypoint`` env steps each. Only the frames the
predictor sees are rendered (and, with videos, every frame).

An episode counts as a success at the first step where Meta-World reports
``info["success"]``; it then ends. Evaluation seeds come from
:func:`~.seeds.episode_seed` with purpose ``"eval"``, never overlapping the
demonstration seeds.

Every episode also records what it did, from the simulator's state (``"diagnostics"``, see
:mod:`.phases`: the step each phase was first reached, the phase it ended in, final and
closest distances). Videos are of the first episodes (every step rendered) or of the failed
ones (``videos_of="failures"``: the frames the policy planned from, which are rendered anyway,
kept for the episodes that fail).
"""

from __future__ import annotations

import contextlib
import logging
import multiprocessing
import os
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from patchalign.envs.metaworld.controller import PositionController
from patchalign.envs.metaworld.defaults import DEFAULT_CAMERAS, DEFAULT_IMAGE_SIZE
from patchalign.envs.metaworld.env import MAX_EPISODE_STEPS, MetaWorldEnv
from patchalign.envs.metaworld.phases import StepState, tracker_for
from patchalign.envs.metaworld.seeds import episode_seed
from patchalign.envs.metaworld.tasks import region_floor, validate_task
from patchalign.envs.runner import EpisodeResult, StepOutcome, run_closed_loop, run_closed_loop_batch
from patchalign.errors import InvalidInputError
from patchalign.policy.closed_loop import ClosedLoop, Observation, Predictor

logger = logging.getLogger(__name__)

# Which frames a video keeps: every env step (rendered for the video), or the steps the policy
# plans from (rendered anyway).
VIDEO_FRAMES = ("every_step", "planning_steps")
# Which episodes of an evaluation are filmed: the first ``videos``, or the first ``videos`` failed.
VIDEOS_OF = ("first", "failures")
# Meta-World runs at 80 Hz; a video of every step at 20 fps plays 4x slower, easier to follow.
VIDEO_FPS = 20


@dataclass(frozen=True)
class RolloutConfig:
    """How a predictor is executed (see the module docstring).

    Attributes:
        nhist: gripper states in ``gripper_history`` (current one last).
        horizon: poses the predictor returns per call (L).
        replan_every: env steps between predictor calls; at most
            ``horizon * steps_per_waypoint``.
        steps_per_waypoint: env steps spent tracking each planned pose.
        max_steps: episode length limit (Meta-World's is 500).
        device: torch device the batch tensors are put on.
    """

    nhist: int
    horizon: int
    replan_every: int
    steps_per_waypoint: int = 1
    max_steps: int = MAX_EPISODE_STEPS
    device: str = "cpu"

    def __post_init__(self) -> None:
        for name in ("nhist", "horizon", "replan_every", "steps_per_waypoint", "max_steps"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise InvalidInputError(f"RolloutConfig.{name} must be a positive int, got {value!r}")
        if self.replan_every > self.horizon * self.steps_per_waypoint:
            raise InvalidInputError(
                f"RolloutConfig.replan_every={self.replan_every} exceeds the plan's length "
                f"horizon * steps_per_waypoint = {self.horizon * self.steps_per_waypoint} steps"
            )
        if self.max_steps > MAX_EPISODE_STEPS:
            raise InvalidInputError(f"RolloutConfig.max_steps must be <= {MAX_EPISODE_STEPS} (Meta-World's limit), got "
                                    f"{self.max_steps}")


@dataclass(frozen=True)
class EnvConfig:
    """How the evaluation env renders (the same fields as :class:`MetaWorldEnv`)."""

    cameras: tuple[str, ...] = DEFAULT_CAMERAS
    image_size: int | tuple[int, int] = DEFAULT_IMAGE_SIZE
    render_quality: str = "fast"

    def make(self, task: str, *, max_steps: int) -> MetaWorldEnv:
        return MetaWorldEnv(
            task,
            seed=0,
            cameras=self.cameras,
            image_size=self.image_size,
            render_quality=self.render_quality,
            max_steps=max_steps,
        )


# ------------------------------------------------------------------ episodes
def run_episode(
    task: str,
    predictor: Predictor,
    *,
    seed: int,
    nhist: int,
    horizon: int,
    replan_every: int,
    max_steps: int = MAX_EPISODE_STEPS,
    record_video: bool = False,
    steps_per_waypoint: int = 1,
    controller: PositionController | None = None,
    env: MetaWorldEnv | None = None,
    env_config: EnvConfig | None = None,
    device: str = "cpu",
    video_frames: str = "every_step",
) -> dict[str, Any]:
    """Run one closed-loop episode.

    Args:
        task: Meta-World task name.
        predictor: ``predictor(batch) -> (1, L, 8)`` poses (module docstring).
            If it has a ``reset()`` method it is called before the episode; if it has
            ``bind_episode(env, actions)`` (the oracle), that is called after the env's reset
            with the list of actions executed, which grows as the episode runs.
        seed: the env seed of this episode (e.g. ``episode_seed("eval", s, i)``).
        nhist, horizon, replan_every, max_steps, steps_per_waypoint, device:
            see :class:`RolloutConfig`.
        record_video: keep frames of the first camera.
        controller: tracks the planned positions; default gains if ``None``.
        env: an env of ``task`` to reuse (its cameras are the policy's input);
            one is built from ``env_config`` (and closed) when ``None``.
        env_config: cameras, image size, render quality of a new env.
        video_frames: ``"every_step"`` (the reset's frame and every step's, each rendered) or
            ``"planning_steps"`` (the frames the predictor is given: no extra rendering).

    Returns:
        ``{"task", "seed", "success" (bool), "steps" (env steps taken),
        "success_step" (step index of the success or None), "predictions"
        (predictor calls), "diagnostics" (what the episode did, :mod:`.phases`)}``, plus
        ``"frames"`` ``(T, H, W, 3)`` uint8 when ``record_video``.
    """
    validate_task(task)
    _check_choice("video_frames", video_frames, VIDEO_FRAMES)
    config = RolloutConfig(
        nhist=nhist,
        horizon=horizon,
        replan_every=replan_every,
        steps_per_waypoint=steps_per_waypoint,
        max_steps=max_steps,
        device=device,
    )
    controller = controller or PositionController()
    own_env = env is None
    if env is None:
        env = (env_config or EnvConfig()).make(task, max_steps=max_steps)
    elif env.task != task:
        raise ValueError(f"the env given is for task {env.task!r}, not {task!r}")
    try:
        return _run(env, predictor, seed=seed, config=config, controller=controller, record_video=record_video,
                    video_frames=video_frames)
    finally:
        if own_env:
            env.close()


def _run(
    env: MetaWorldEnv,
    predictor: Predictor,
    *,
    seed: int,
    config: RolloutConfig,
    controller: PositionController,
    record_video: bool,
    video_frames: str = "every_step",
) -> dict[str, Any]:
    episode = _Episode(env, predictor, seed=seed, config=config, controller=controller, record_video=record_video,
                       video_frames=video_frames)
    return episode.result(run_closed_loop(episode.policy, episode.step, episode.first, max_steps=episode.max_steps))


def _run_batch(envs: list[MetaWorldEnv], predictor: Predictor, *, seeds: list[int], config: RolloutConfig,
               controller: PositionController, record: list[bool], video_frames: str = "every_step",
               ) -> list[dict[str, Any]]:
    """One episode per env, in lockstep, their plans predicted in one batch (run_closed_loop_batch)."""
    episodes = [_Episode(env, predictor, seed=seed, config=config, controller=controller, record_video=rec,
                         video_frames=video_frames)
                for env, seed, rec in zip(envs, seeds, record)]
    outcomes = run_closed_loop_batch([e.policy for e in episodes], [e.step for e in episodes],
                                     [e.first for e in episodes], predictor, max_steps=episodes[0].max_steps)
    return [e.result(o) for e, o in zip(episodes, outcomes)]


class _Episode:
    """One reset episode of ``env``: its closed-loop policy, step function and first observation,
    its phase tracker (:mod:`.phases`), and the result dict of its outcome (what
    :func:`run_episode` returns)."""

    def __init__(self, env: MetaWorldEnv, predictor: Predictor, *, seed: int, config: RolloutConfig,
                 controller: PositionController, record_video: bool, video_frames: str = "every_step") -> None:
        self.env, self.seed, self.record_video = env, int(seed), record_video
        self.policy = ClosedLoop(predictor, nhist=config.nhist, horizon=config.horizon,
                                 replan_every=config.replan_every, steps_per_waypoint=config.steps_per_waypoint,
                                 device=config.device)
        # Each episode samples from its own generator, seeded by its env seed: its outcome is a
        # function of the checkpoint and the seed, alone or in lockstep with others.
        self.policy.reset(sampling_seed=self.seed)
        self.max_steps = min(config.max_steps, env.max_steps)
        self.controller = controller
        obs = env.reset(seed=seed)
        self.executed: list[np.ndarray] = []
        bind = getattr(predictor, "bind_episode", None)
        if callable(bind):
            # A privileged predictor (the closed-loop ceiling, .oracle) follows the episode itself.
            bind(env, self.executed)
        self.frames = [obs["rgb"][0].transpose(1, 2, 0)] if record_video else []
        self.every_frame = record_video and video_frames == "every_step"
        self.filmed = record_video  # whether the last state is in the video
        self.tracker = tracker_for(env.task)
        self.tracker.start(StepState.from_env(env, obs["proprio"]))
        self.floor = region_floor(env.task)
        self.first = self.observation(obs)

    def observation(self, raw: dict[str, np.ndarray]) -> Observation:
        env = self.env
        return Observation(pose=raw["proprio"], instruction=env.instruction, task=env.task,
                           rgb=raw.get("rgb"), pcd=raw.get("pcd"), region_floor=self.floor)

    def step(self, pose: np.ndarray, images: bool) -> StepOutcome:
        env = self.env
        action = self.controller(env.tcp_setpoint, pose[:3], pose[7])
        # Render only what the predictor (next plan) or the video will see.
        raw, _, success, truncated = env.step(action, render=self.every_frame or images)
        self.executed.append(action)
        self.tracker.update(env.steps - 1, StepState.from_env(env, raw["proprio"]))
        self.filmed = self.every_frame or (self.record_video and images)
        if self.filmed:
            self.frames.append(raw["rgb"][0].transpose(1, 2, 0))
        return StepOutcome(self.observation(raw), success=bool(success), done=bool(truncated), reason="truncated")

    def result(self, outcome: EpisodeResult) -> dict[str, Any]:
        if self.record_video and not self.filmed:
            # The last state, which no plan looked at: one frame, so the video shows how it ended.
            self.frames.append(self.env.observe()["rgb"][0].transpose(1, 2, 0))
        result: dict[str, Any] = {
            "task": self.env.task,
            "seed": self.seed,
            "success": outcome.success,
            "steps": outcome.steps,
            "success_step": outcome.steps - 1 if outcome.success else None,
            "predictions": self.policy.predictions,
            "diagnostics": self.tracker.summary(success=outcome.success),
        }
        if self.record_video:
            result["frames"] = np.stack(self.frames)
        return result


# ------------------------------------------------------------------ evaluation
@dataclass
class TaskEvaluation:
    """Results of :func:`evaluate_task`."""

    task: str
    episodes: int
    successes: int
    success_rate: float
    seeds: list[int]
    steps: list[int]
    success_steps: list[int | None]
    videos: list[str] = field(default_factory=list)
    diagnostics: list[dict[str, Any]] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)


def evaluate_task(
    predictor_factory: Callable[[], Predictor],
    task: str,
    *,
    episodes: int,
    seed: int,
    nhist: int,
    horizon: int,
    replan_every: int,
    workers: int = 1,
    max_steps: int = MAX_EPISODE_STEPS,
    steps_per_waypoint: int = 1,
    videos: int = 0,
    video_dir: str | os.PathLike | None = None,
    video_format: str = "gif",
    videos_of: str = "first",
    env_config: EnvConfig | None = None,
    controller: PositionController | None = None,
    device: str = "cpu",
    torch_threads: int | None = 1,
    progress: bool = False,
    batch_episodes: int = 1,
) -> dict[str, Any]:
    """Success rate of a predictor on ``episodes`` evaluation episodes of one task.

    Args:
        predictor_factory: builds the predictor; called once per worker
            process (must be picklable when ``workers > 1``: a module-level
            function, a ``functools.partial`` of one, or a picklable object).
        task: Meta-World task name.
        episodes: number of episodes; episode i uses
            ``episode_seed("eval", seed, i)``.
        seed: base evaluation seed.
        nhist, horizon, replan_every, max_steps, steps_per_waypoint, device:
            see :class:`RolloutConfig`.
        workers: processes running episodes in parallel (1 = in this process).
            Workers are started with "forkserver" (or "spawn"), never "fork",
            so no OpenGL or torch state is inherited.
        videos: record ``videos`` episodes into ``video_dir``.
        video_format: ``"gif"`` or ``"mp4"``.
        videos_of: ``"first"``: the first ``videos`` episodes, every step rendered;
            ``"failures"``: the first ``videos`` episodes that fail, from the frames the policy
            planned from (every ``replan_every`` steps; rendered anyway, so filming costs no
            rendering), kept only for the episodes that fail.
        env_config: cameras, image size and render quality.
        controller: position controller (default gains if ``None``).
        torch_threads: ``torch.set_num_threads`` in each worker process
            (None leaves torch's default).
        progress: show a progress bar.
        batch_episodes: run this many episodes in lockstep (one env each) with their plans
            predicted in one batch (:func:`~patchalign.envs.runner.run_closed_loop_batch`): the
            same episodes (each samples from its own generator, seeded by its env seed, so its
            plans are those it would get alone up to float rounding), less policy time per
            episode on a CPU. Needs
            ``workers == 1`` and a predictor that takes a batch (not the oracle).

    Returns:
        :meth:`TaskEvaluation.to_dict`: task, episodes, successes,
        success_rate, seeds, steps, success_steps, videos (paths), diagnostics (one record
        per episode, :mod:`.phases`).
    """
    validate_task(task)
    if isinstance(episodes, bool) or not isinstance(episodes, int) or episodes < 1:
        raise InvalidInputError(f"episodes must be a positive int, got {episodes!r}")
    if isinstance(workers, bool) or not isinstance(workers, int) or workers < 1:
        raise InvalidInputError(f"workers must be a positive int, got {workers!r}")
    if videos and video_dir is None:
        raise InvalidInputError("videos > 0 needs a video_dir")
    if isinstance(batch_episodes, bool) or not isinstance(batch_episodes, int) or batch_episodes < 1:
        raise InvalidInputError(f"batch_episodes must be a positive int, got {batch_episodes!r}")
    if batch_episodes > 1 and workers > 1:
        raise InvalidInputError("batch_episodes > 1 runs the episodes in this process: use workers=1")
    if video_format not in ("gif", "mp4"):
        raise InvalidInputError(f"video_format must be 'gif' or 'mp4', got {video_format!r}")
    _check_choice("videos_of", videos_of, VIDEOS_OF)
    # Validated once, here, rather than in every worker.
    config = RolloutConfig(nhist=nhist, horizon=horizon, replan_every=replan_every,
                           steps_per_waypoint=steps_per_waypoint, max_steps=max_steps, device=device)
    failures = videos_of == "failures"
    job = _EpisodeJob(task=task, config=config, env_config=env_config or EnvConfig(),
                      controller=controller or PositionController(),
                      video_frames="planning_steps" if failures else "every_step", failures_only=failures)
    seeds = [episode_seed("eval", seed, i) for i in range(episodes)]
    # Whether an episode fails is known at its end only: film all of them, keep the failed.
    record = [bool(videos) and (failures or i < videos) for i in range(episodes)]
    if workers == 1:
        results = _evaluate_here(predictor_factory, job, seeds, record, progress, batch_episodes)
    else:
        results = _evaluate_in_workers(predictor_factory, job, seeds, record, workers, torch_threads, progress)
    fps = VIDEO_FPS / replan_every if failures else VIDEO_FPS  # the same 4x slow motion
    paths = _save_videos(results, task, video_dir, video_format, limit=videos, fps=fps) if videos else []
    successes = sum(bool(r["success"]) for r in results)
    return TaskEvaluation(
        task=task,
        episodes=episodes,
        successes=successes,
        success_rate=successes / episodes,
        seeds=seeds,
        steps=[int(r["steps"]) for r in results],
        success_steps=[r["success_step"] for r in results],
        videos=paths,
        diagnostics=[r["diagnostics"] for r in results],
    ).to_dict()


@dataclass(frozen=True)
class _EpisodeJob:
    """Everything a worker needs to run episodes of one task (picklable)."""

    task: str
    config: RolloutConfig
    env_config: EnvConfig
    controller: PositionController
    video_frames: str = "every_step"
    failures_only: bool = False  # drop the frames of successful episodes (in the worker: less to send)

    def run(self, env: MetaWorldEnv, predictor: Predictor, seed: int, record_video: bool) -> dict[str, Any]:
        if env.task != self.task:
            raise ValueError(f"the env given is for task {env.task!r}, not {self.task!r}")
        result = _run(env, predictor, seed=seed, config=self.config, controller=self.controller,
                      record_video=record_video, video_frames=self.video_frames)
        return self._kept(result)

    def run_batch(self, envs: list[MetaWorldEnv], predictor: Predictor, seeds: list[int],
                  record: list[bool]) -> list[dict[str, Any]]:
        """:meth:`run` for one episode per env, in lockstep (:func:`_run_batch`)."""
        if any(env.task != self.task for env in envs):
            raise ValueError(f"the envs given are not all for task {self.task!r}")
        results = _run_batch(envs, predictor, seeds=seeds, config=self.config, controller=self.controller,
                             record=record, video_frames=self.video_frames)
        return [self._kept(r) for r in results]

    def _kept(self, result: dict[str, Any]) -> dict[str, Any]:
        if self.failures_only and result["success"]:
            result.pop("frames", None)
        return result


def _progress(total: int, task: str, enabled: bool) -> Any:
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=f"eval {task}", unit="ep", disable=not enabled)


def _evaluate_here(
    factory: Callable[[], Predictor], job: _EpisodeJob, seeds: list[int], record: list[bool], progress: bool,
    batch_episodes: int = 1,
) -> list[dict[str, Any]]:
    predictor = factory()
    if batch_episodes > 1 and callable(getattr(predictor, "bind_episode", None)):
        raise InvalidInputError("the oracle follows one episode at a time: evaluate it with batch_episodes=1")
    results: list[dict[str, Any]] = []
    size = min(batch_episodes, len(seeds))
    with contextlib.ExitStack() as stack, _progress(len(seeds), job.task, progress) as bar:
        envs = [stack.enter_context(job.env_config.make(job.task, max_steps=job.config.max_steps))
                for _ in range(size)]
        for start in range(0, len(seeds), size):
            chunk, recs = seeds[start:start + size], record[start:start + size]
            if size == 1:
                results.append(job.run(envs[0], predictor, chunk[0], recs[0]))
            else:
                results.extend(job.run_batch(envs[:len(chunk)], predictor, chunk, recs))
            bar.update(len(chunk))
            bar.set_postfix(success=sum(r["success"] for r in results))
    return results


# Per-worker state: built once by the initializer, used by every episode of that worker.
_WORKER: dict[str, Any] = {}


def _init_worker(factory: Callable[[], Predictor], job: _EpisodeJob, torch_threads: int | None) -> None:
    from patchalign.envs.rendering import ensure_gl_backend

    ensure_gl_backend()
    if torch_threads is not None:
        import torch

        torch.set_num_threads(torch_threads)
    _WORKER["job"] = job
    _WORKER["predictor"] = factory()
    _WORKER["env"] = job.env_config.make(job.task, max_steps=job.config.max_steps)


def _worker_episode(env_seed: int, record_video: bool) -> dict[str, Any]:
    job: _EpisodeJob = _WORKER["job"]
    return job.run(_WORKER["env"], _WORKER["predictor"], env_seed, record_video)


def _evaluate_in_workers(
    factory: Callable[[], Predictor],
    job: _EpisodeJob,
    seeds: list[int],
    record: list[bool],
    workers: int,
    torch_threads: int | None,
    progress: bool,
) -> list[dict[str, Any]]:
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    workers = min(workers, len(seeds))
    results: list[dict[str, Any] | None] = [None] * len(seeds)
    with ProcessPoolExecutor(
        max_workers=workers, mp_context=context, initializer=_init_worker, initargs=(factory, job, torch_threads)
    ) as pool, _progress(len(seeds), job.task, progress) as bar:
        futures = {pool.submit(_worker_episode, s, rec): i for i, (s, rec) in enumerate(zip(seeds, record))}
        for future in as_completed(futures):
            results[futures[future]] = future.result()
            bar.update(1)
    return [r for r in results if r is not None]


def _save_videos(results: list[dict[str, Any]], task: str, video_dir: str | os.PathLike | None, fmt: str, *,
                 limit: int, fps: float) -> list[str]:
    """Write the frames of (at most ``limit``) episodes that have them; a failure's name says the
    phase it ended in (``..._failure-transport.gif``)."""
    from patchalign.envs.video import save_video

    assert video_dir is not None
    paths = []
    for index, result in enumerate(results):
        frames = result.pop("frames", None)
        if frames is None or len(paths) >= limit:
            continue
        outcome = "success" if result["success"] else f"failure-{result['diagnostics']['phase']}"
        name = f"{task}_ep{index:03d}_seed{result['seed']}_{outcome}.{fmt}"
        paths.append(str(save_video(frames, Path(video_dir) / name, fps=fps)))
    return paths


def _check_choice(name: str, value: str, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ValueError(f"{name} must be one of {choices}, got {value!r}")
