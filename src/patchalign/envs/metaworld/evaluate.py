"""Meta-World evaluation of a checkpoint or of the closed-loop ceiling, in the report format.

The rollout itself is :mod:`patchalign.envs.metaworld.rollout` (the shared loop of
:mod:`patchalign.envs.runner`); this module chooses the predictor, the controller and the
views from the checkpoint's training configuration and gathers the per-task results.
"""

from __future__ import annotations

import functools
import logging
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from patchalign.envs.predictors import CheckpointPredictor, preloaded
from patchalign.errors import InputNotFoundError, InvalidInputError
from patchalign.train.checkpoint import train_config_of

log = logging.getLogger(__name__)

# 3D Diffusion Policy's Meta-World protocol: 20 test episodes per task and seed.
METAWORLD_EPISODES = 20
# Episodes run in lockstep with their plans predicted in one batch (a checkpoint's evaluation;
# the oracle runs one at a time): on a CPU a prediction at batch 1 is op-overhead bound, and ten
# episodes cost a few times one episode's policy time (docs/experiments/speed-metaworld-eval-batching.md).
METAWORLD_BATCH_EPISODES = 10


def trained_cameras(train_config: dict[str, Any]) -> tuple[str, ...]:
    """The cameras a policy was trained on, in order: ``data.cameras``; where that is ``None``
    ("every camera of the store"), the training store's; for a policy saved without a training
    configuration (``save_pretrained``), Meta-World's default view.

    Raises:
        ValueError: ``data.cameras`` is None and the store is not on this machine (evaluating
            with a guessed view would be a silent wrong answer).
    """
    from patchalign.envs.metaworld.defaults import DEFAULT_CAMERAS

    data = train_config.get("data", {})
    if data.get("cameras"):
        return tuple(data["cameras"])
    if "cameras" not in data and "store" not in data:
        log.warning("the policy comes without a training configuration: rendering Meta-World's default "
                    "view %s", list(DEFAULT_CAMERAS))
        return DEFAULT_CAMERAS
    store = data.get("store")
    if store and Path(store).exists():
        from patchalign.data import EpisodeStore

        opened = EpisodeStore.open(store)
        if len(opened):
            return tuple(opened.episode_meta(0).cameras)
    raise InputNotFoundError(f"the policy was trained on every camera of its store ({store!r}), which is not here: "
                             "cannot tell which Meta-World views to render; set data.cameras in its config")


def evaluate_metaworld(checkpoint: Path | None, *, tasks: list[str], episodes: int, seeds: list[int],
                       replan_every: int | None, workers: int, videos: int, video_dir: Path | None,
                       video_format: str, device: str, precision: str, sampler: str | None,
                       num_inference_steps: int | None, progress: bool = True,
                       max_steps: int | None = None, compile_policy: bool = False,
                       oracle_config: dict[str, Any] | None = None, videos_of: str = "first",
                       batch_episodes: int = METAWORLD_BATCH_EPISODES) -> dict[str, Any]:
    """Success of a checkpoint on Meta-World tasks; results in the report format.

    Each task's ``runs`` (one per seed, :func:`~.rollout.evaluate_task`) carry one
    ``diagnostics`` record per episode (:mod:`.phases`); ``videos_of`` says which episodes of
    the first seed are filmed (``"first"`` or ``"failures"``, up to ``videos`` per task).

    With ``checkpoint=None`` and ``oracle_config`` (a train config dict, e.g. a preset's), the
    closed-loop ceiling is evaluated instead: :class:`~patchalign.envs.metaworld.oracle.ExpertOracle`
    returning that config's training target, through the same rollout and report.

    ``batch_episodes``: a checkpoint's episodes run that many at a time in lockstep, their plans
    predicted in one batch (``rollout.evaluate_task``); the oracle and ``workers > 1`` run one
    episode at a time per process.
    """
    from patchalign.envs.metaworld.rollout import evaluate_task
    from patchalign.envs.metaworld.tasks import validate_task

    for task in tasks:
        validate_task(task)
    if (checkpoint is None) == (oracle_config is None):
        raise ValueError("evaluate_metaworld needs exactly one of checkpoint and oracle_config")
    cfg = train_config_of(checkpoint) if checkpoint is not None else oracle_config
    model = cfg["model"]
    target = _oracle_target(cfg) if oracle_config is not None else None
    settings = rollout_settings(cfg, replan_every=replan_every, target=target)
    horizon, replan, target = settings.horizon, settings.replan_every, settings.target
    meta: dict[str, Any] = {"horizon": horizon, "replan_every": replan, "cameras": list(settings.env_config.cameras),
                            "trajectory_target": target, "gripper": settings.controller.gripper}
    if oracle_config is not None or workers > 1:
        batch_episodes = 1
    meta["batch_episodes"] = batch_episodes
    if videos:
        meta["videos_of"] = videos_of
    if oracle_config is None:
        from patchalign.precision import resolve_precision

        # Resolved once ("auto": bf16 where native); the report says what ran.
        precision = resolve_precision(precision, device)
        meta.update(fusion=model["fusion"], backbone_weights=model["backbone_weights"], precision=precision)
    else:
        meta.update(predictor="oracle")
    results: dict[str, Any] = {"benchmark": "metaworld", "checkpoint": str(checkpoint) if checkpoint else "oracle",
                               "seeds": seeds, "tasks": {}, "meta": meta}
    started = time.monotonic()
    for task in tasks:
        rates, details = [], []
        for seed in seeds:
            if oracle_config is None:
                factory = functools.partial(preloaded, CheckpointPredictor(
                    str(checkpoint), device=device, precision=precision, sampler=sampler,
                    num_inference_steps=num_inference_steps, seed=seed, compile_policy=compile_policy))
            else:
                from patchalign.envs.metaworld.oracle import ExpertOracle

                factory = functools.partial(ExpertOracle, horizon=horizon, target=target)
            out = evaluate_task(
                factory, task, episodes=episodes, seed=seed,
                nhist=settings.nhist, horizon=horizon, replan_every=replan, workers=workers,
                videos=videos if seed == seeds[0] else 0, video_dir=video_dir, video_format=video_format,
                videos_of=videos_of,
                env_config=settings.env_config, device=device, progress=progress, controller=settings.controller,
                batch_episodes=batch_episodes, **({"max_steps": max_steps} if max_steps else {}),
            )
            if oracle_config is not None:
                # The ceiling cannot beat the expert it rolls forward: its own success on the
                # same episodes (render-free, cheap) says which failures are the expert's.
                out["expert_successes"] = _expert_successes(task, out["seeds"], max_steps)
            rates.append(float(out["success_rate"]))
            details.append(out)
        results["tasks"][task] = {"successes": rates, "episodes": episodes, "runs": details}
        log.info("%s: success %s", task, rates)
    results["meta"]["wall_seconds"] = round(time.monotonic() - started, 1)
    return results


@dataclass(frozen=True)
class RolloutSettings:
    """How a checkpoint trained with a given config is executed on Meta-World."""

    env_config: Any
    nhist: int
    horizon: int
    replan_every: int
    target: str
    controller: Any


def rollout_settings(cfg: dict[str, Any], *, replan_every: int | None = None, target: str | None = None
                     ) -> RolloutSettings:
    """The evaluation's views, history, horizon, replanning period and controller for a train
    config dict (``target``: the trajectory target rule, default the config's own)."""
    from patchalign.envs.metaworld.controller import controller_for_target
    from patchalign.envs.metaworld.rollout import EnvConfig

    model = cfg["model"]
    horizon = int(model["horizon"])
    target = target or cfg.get("data", {}).get("trajectory_target", "measured")
    return RolloutSettings(
        env_config=EnvConfig(cameras=trained_cameras(cfg), image_size=int(model["image_size"])),
        nhist=int(model["num_history"]), horizon=horizon, replan_every=replan_every or max(1, horizon // 2),
        target=target, controller=controller_for_target(target),
    )


def _expert_successes(task: str, seeds: list[int], max_steps: int | None) -> int:
    from patchalign.envs.metaworld.collect import expert_success_step
    from patchalign.envs.metaworld.env import MAX_EPISODE_STEPS, MetaWorldEnv
    from patchalign.envs.metaworld.tasks import expert_policy

    expert = expert_policy(task)
    with MetaWorldEnv(task, render=False, max_steps=max_steps or MAX_EPISODE_STEPS) as env:
        return sum(expert_success_step(env, expert, seed) is not None for seed in seeds)


def _oracle_target(cfg: dict[str, Any]) -> str:
    """The trajectory target rule of a train config dict (what the oracle must return)."""
    data = cfg.get("data", {})
    if data.get("mode", "keypose") != "trajectory" or data.get("trajectory_to_keyframe"):
        raise InvalidInputError("the Meta-World oracle evaluates trajectory-mode targets (data.mode='trajectory', "
                                "without trajectory_to_keyframe)")
    return data.get("trajectory_target", "measured")
