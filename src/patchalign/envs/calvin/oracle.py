"""The closed-loop ceiling on CALVIN: a perfect learner of the training target, executed for real.

:class:`CalvinExpertOracle` is a predictor (``batch -> (1, L, 8)`` absolute poses) that the
evaluation drives exactly as it drives a checkpoint (:func:`~.evaluate.run_chain`: the same
trials, the same one-env-step-per-pose execution, the same report). At every plan it branches
the simulation (:meth:`~.sim.CalvinSim.branch`), runs the subtask's scripted expert forward
from the current state as a demonstration is recorded (:func:`~.collect.run_subtask`'s
rules: until CALVIN's oracle reports the subtask, plus the frames a demonstration keeps after
it), and returns the target that the training sampler cuts from that recording at its first
frame: :func:`patchalign.data.sampler.trajectory_mode_target`, the same function, with the
training config's horizon and rule. For the ``calvin`` presets that is the path to the next
keyframe (the next gripper change, or the end of the demonstration) resampled to L poses; the
policy predicts it relative to the current position, which changes nothing once converted back
to the absolute poses every predictor returns.

The experts are stateless given the subtask's start scene (:mod:`.experts`), so rolling one
forward from wherever the policy's execution has brought the scene is the demonstration a
perfect learner would have seen from there. What this ceiling measures is the target and the
execution: that L poses of the target, each executed as one absolute env action, solve the
task from the states they lead to.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from patchalign.data.sampler import SamplerConfig, trajectory_mode_target
from patchalign.envs.calvin.experts import make_expert
from patchalign.envs.calvin.format import robot_obs_to_pose
from patchalign.envs.keyframes import discover_keyframes

__all__ = ["CalvinExpertOracle"]


class CalvinExpertOracle:
    """``batch -> (1, L, 8)``: what a perfect learner of ``sampler``'s target predicts.

    The evaluation binds it to each subtask (:meth:`bind_subtask`); it ignores the batch's
    images and instruction.

    Args:
        sampler: the training sampler's config (trajectory mode; ``horizon`` is L).
        steps_after_success: frames a demonstration keeps after the oracle's success (the
            collection's ``steps_after_success``), so a target near the end is cut the same way.
        max_steps: the most steps a branch runs (CALVIN's subtask budget).
    """

    def __init__(self, sampler: SamplerConfig, *, steps_after_success: int = 5, max_steps: int = 360) -> None:
        if sampler.mode != "trajectory":
            raise ValueError(f"the CALVIN ceiling evaluates trajectory-mode targets, got mode {sampler.mode!r}")
        self.sampler = sampler
        self.steps_after_success = int(steps_after_success)
        self.max_steps = int(max_steps)
        self._sim: Any = None
        self._oracle: Any = None
        self._task: str | None = None
        self._start_info: Any = None
        self._expert: Any = None
        self.branch_steps = 0  # environment steps run in branches (cost accounting)

    def bind_subtask(self, sim: Any, oracle: Any, task: str, start_info: Any) -> None:
        """Follow a subtask that starts now in ``sim`` (judged by ``oracle`` against ``start_info``)."""
        self._sim, self._oracle, self._task, self._start_info = sim, oracle, task, start_info
        self._expert = make_expert(task, sim.scene())

    def reset(self) -> None:
        pass

    def __call__(self, batch: dict[str, Any]) -> np.ndarray:
        if self._expert is None:
            raise RuntimeError("CalvinExpertOracle is used outside a CALVIN rollout: bind_subtask(...) first")
        history = batch["gripper_history"]
        current = np.asarray(history.detach().cpu().numpy() if hasattr(history, "detach") else history)[0, -1]
        proprio = self.expert_window(current.astype(np.float32))
        low = {"proprio": proprio, "action": np.concatenate([proprio[1:], proprio[-1:]], axis=0)}
        keyframes = discover_keyframes(proprio[:, 7])
        return trajectory_mode_target(low, keyframes, 0, self.sampler)[None]

    def expert_window(self, current: np.ndarray) -> np.ndarray:
        """``(n + 1, 8)`` poses: ``current``, then the expert's next n steps from the sim's state,
        up to and including the next gripper change with ``trajectory_to_keyframe`` (else L
        steps), or the end of the demonstration it would record."""
        sim, expert = self._sim, self._expert
        to_keyframe = self.sampler.trajectory_to_keyframe
        poses = [np.asarray(current, dtype=np.float32)]
        success_at = None
        with sim.branch():
            for t in range(self.max_steps):
                action = expert.act(sim.scene()).calvin_action()
                if expert.failure:
                    break
                obs, info = sim.step(action, render=False)
                self.branch_steps += 1
                poses.append(robot_obs_to_pose(obs["robot_obs"]))
                if success_at is None and self._task in self._oracle.get_task_info_for_set(self._start_info, info, {self._task}):
                    success_at = t
                if success_at is not None and t >= success_at + self.steps_after_success:
                    break
                if to_keyframe and poses[-1][7] != poses[-2][7]:
                    break
                if not to_keyframe and len(poses) > self.sampler.horizon:
                    break
        expert.failure = None  # a failure seen in the branch is the branch's
        return np.stack(poses).astype(np.float32)

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_sim": None, "_oracle": None, "_expert": None, "_start_info": None}
