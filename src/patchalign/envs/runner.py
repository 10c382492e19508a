"""The one closed-loop episode loop that every benchmark runs.

A benchmark supplies only a *step function*: execute one pose (``(8,)``: xyz, quaternion
xyzw, openness) in its simulator and report what happened, as a :class:`StepOutcome`. The
policy side is :class:`~patchalign.policy.closed_loop.ClosedLoop` (or a ``PatchAlignPolicy``,
whose ``select_action`` is one): history, planning and the action queue.

* Meta-World: one pose = one env step through the position controller (the plan's waypoints
  repeated ``steps_per_waypoint`` times); images are rendered only on the steps before a plan.
* RLBench: one pose = one keypose, reached by RLBench's motion planner.
* CALVIN: one pose = one absolute env action; success decided by CALVIN's task oracle.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from patchalign.policy.closed_loop import ClosedLoop, Observation, Predictor, checked_predictions, concat_batches

__all__ = ["ClosedLoopPolicy", "EpisodeResult", "StepOutcome", "run_closed_loop", "run_closed_loop_batch"]


class ClosedLoopPolicy(Protocol):
    """What the loop needs of a policy (``ClosedLoop``, ``PatchAlignPolicy``)."""

    @property
    def needs_images(self) -> bool: ...

    def select_action(self, obs: Observation) -> np.ndarray: ...


@dataclass(frozen=True)
class StepOutcome:
    """What one executed pose led to.

    Attributes:
        observation: the observation after the step (images only when they were asked for);
            may be ``None`` when the episode ends here.
        success: the task is solved.
        done: the episode ends without success (``reason`` says why).
        reason: e.g. ``"planning_failure"``, ``"terminated"``, ``"truncated"``.
    """

    observation: Observation | None
    success: bool = False
    done: bool = False
    reason: str | None = None


@dataclass(frozen=True)
class EpisodeResult:
    """How an episode ended: ``reason`` is ``"success"``, ``"max_steps"`` or a step's reason."""

    success: bool
    steps: int
    reason: str


StepFunction = Callable[[np.ndarray, bool], StepOutcome]


def run_closed_loop(policy: ClosedLoopPolicy, step: StepFunction, first: Observation, *, max_steps: int) -> EpisodeResult:
    """Run an episode from ``first`` until success, a step ends it, or ``max_steps`` poses.

    Args:
        policy: a reset policy (its history starts with ``first``).
        step: ``step(pose, images)`` executes ``pose`` and returns the outcome; ``images`` says
            whether the policy will plan next, i.e. whether the next observation needs images.
        first: the observation after the benchmark's reset (with images).
        max_steps: the most poses executed.

    Returns:
        the outcome; ``steps`` counts the poses executed, the successful one included.
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    obs = first
    for steps in range(1, max_steps + 1):
        pose = policy.select_action(obs)
        outcome = step(pose, policy.needs_images)
        if outcome.success:
            return EpisodeResult(True, steps, "success")
        if outcome.done:
            return EpisodeResult(False, steps, outcome.reason or "done")
        if outcome.observation is None:
            raise ValueError("a step that does not end the episode must return the next observation")
        obs = outcome.observation
    return EpisodeResult(False, max_steps, "max_steps")


def run_closed_loop_batch(policies: list[ClosedLoop], steps: list[StepFunction], firsts: list[Observation],
                          predictor: Predictor, *, max_steps: int) -> list[EpisodeResult]:
    """Run several episodes in lockstep, their plans predicted together: one predictor call per
    step on which any episode plans, with those episodes' observations as one batch.

    Each episode is what :func:`run_closed_loop` runs (the same steps, the same end conditions);
    only the planning is shared, which on a CPU makes a policy's prediction several times cheaper
    per episode than alone (a denoising step at batch 1 is op-overhead bound). Episodes whose
    ClosedLoop has a sampling seed (``reset(sampling_seed=...)``, as the Meta-World rollout gives
    each its env seed) draw their noise from their own generators, so each plans what it would plan
    alone (up to float rounding of the batched arithmetic); without one, the predictor's shared
    randomness makes an episode's noise depend on its batch-mates.

    Args:
        policies: reset :class:`ClosedLoop` s, one per episode (their own predictor is not called).
        steps, firsts: each episode's step function and first observation.
        predictor: ``batch -> (B, L, 8)``, stateless across episodes (no ``bind_episode``).
        max_steps: the most poses executed per episode.

    Returns:
        one :class:`EpisodeResult` per episode, in order.
    """
    if isinstance(max_steps, bool) or not isinstance(max_steps, int) or max_steps < 1:
        raise ValueError(f"max_steps must be a positive int, got {max_steps!r}")
    if not len(policies) == len(steps) == len(firsts):
        raise ValueError(f"one policy, step function and first observation per episode, got "
                         f"{len(policies)}, {len(steps)} and {len(firsts)}")
    observations: list[Observation | None] = list(firsts)
    results: list[EpisodeResult | None] = [None] * len(policies)
    for count in range(1, max_steps + 1):
        active = [i for i, r in enumerate(results) if r is None]
        if not active:
            break
        requests = [(i, batch) for i in active if (batch := policies[i].observe(observations[i])) is not None]
        if requests:
            plans = checked_predictions(predictor, concat_batches([b for _, b in requests]), len(requests),
                                        horizon=policies[requests[0][0]].horizon)
            for (i, _), plan in zip(requests, plans):
                policies[i].accept_plan(plan)
        for i in active:
            outcome = steps[i](policies[i].next_pose(), policies[i].needs_images)
            if outcome.success:
                results[i] = EpisodeResult(True, count, "success")
            elif outcome.done:
                results[i] = EpisodeResult(False, count, outcome.reason or "done")
            elif outcome.observation is None:
                raise ValueError("a step that does not end the episode must return the next observation")
            else:
                observations[i] = outcome.observation
    return [r if r is not None else EpisodeResult(False, max_steps, "max_steps") for r in results]
