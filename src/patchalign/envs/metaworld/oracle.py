"""The closed-loop ceiling: a perfect learner of the training target, executed for real.

Before trusting a learning result on Meta-World, the target it learns must be one that, if
predicted perfectly, solves the task through the same rollout (controller, replanning) that
evaluates the policy. :class:`ExpertOracle` is that perfect learner: at every replan it
branches the simulation, runs the task's scripted expert ``horizon`` steps in the branch,
records each step exactly as demonstration collection records it
(:func:`~.collect.pose_target`), and returns the target that the training sampler would cut
from that recording (:func:`patchalign.data.sampler.trajectory_target`, the same function).

Branching replays the episode: a render-free shadow env of the task is reset with the
episode's seed and given every action executed so far. Meta-World is deterministic
(demonstration collection checks this on every episode), so the shadow reaches exactly the
state of the evaluated env, Python-side state included (the expert's observation stacks the
previous frame); the proprio states of the two are compared at every replan.
"""

from __future__ import annotations

from typing import Any, Sequence

import numpy as np

from patchalign.data.sampler import TRAJECTORY_TARGETS, trajectory_target
from patchalign.envs.metaworld.collect import expert_action, pose_target
from patchalign.envs.metaworld.env import MetaWorldEnv
from patchalign.envs.metaworld.tasks import expert_policy

# Largest proprio difference (m, or unit-less for quaternion and openness) between the shadow
# and the evaluated env that still counts as the same state (float32 storage of proprio).
_SAME_STATE_TOLERANCE = 1e-5


class ExpertOracle:
    """``batch -> (1, L, 8)`` predictor returning what a perfect learner of the target returns.

    The rollout binds it to each episode (:meth:`bind_episode`): it needs the env's task, seed
    and the actions executed so far, which no policy sees. It ignores the batch.

    Args:
        horizon: L, poses per prediction.
        target: the sampler's trajectory target rule (``"measured"`` or ``"commanded"``).
        steps_after_success: the branch stops this many steps after the expert's first success,
            as a recorded demonstration does, so a target near the end is padded the same way.
    """

    def __init__(self, *, horizon: int, target: str, steps_after_success: int = 5) -> None:
        if isinstance(horizon, bool) or not isinstance(horizon, int) or horizon < 1:
            raise ValueError(f"horizon must be a positive int, got {horizon!r}")
        if target not in TRAJECTORY_TARGETS:
            raise ValueError(f"target must be one of {TRAJECTORY_TARGETS}, got {target!r}")
        self.horizon = horizon
        self.target = target
        self.steps_after_success = int(steps_after_success)
        self._env: MetaWorldEnv | None = None
        self._actions: Sequence[np.ndarray] = ()
        self._shadow: MetaWorldEnv | None = None
        self._expert: Any = None

    def bind_episode(self, env: MetaWorldEnv, actions: Sequence[np.ndarray]) -> None:
        """Follow an episode of ``env``; ``actions`` is the rollout's live list of the actions
        it has executed since ``reset`` (it grows as the episode runs)."""
        if env.episode_seed is None:
            raise ValueError("the oracle needs an env reset with an explicit seed (it replays the episode)")
        self._env, self._actions = env, actions
        if self._shadow is None or self._shadow.task != env.task:
            self.close()
            self._shadow = MetaWorldEnv(env.task, render=False, max_steps=env.max_steps)
            self._expert = expert_policy(env.task)

    def __call__(self, batch: dict[str, Any]) -> np.ndarray:
        if self._env is None or self._shadow is None:
            raise RuntimeError("ExpertOracle is used outside a rollout: bind_episode(env, actions) first")
        window = self.expert_window()
        return trajectory_target(window, 0, self.horizon, self.target)[None]

    def expert_window(self) -> dict[str, np.ndarray]:
        """The expert's next ``horizon`` steps from the evaluated env's current state, recorded
        as a demonstration is: ``proprio (n + 1, 8)`` (the current state first) and
        ``action (n + 1, 8)`` (row i: the pose target of the step taken at row i's state; the
        last row repeats its predecessor), ``n <= horizon`` steps."""
        env, shadow = self._env, self._shadow
        assert env is not None and shadow is not None
        shadow.reset(seed=env.episode_seed)
        for action in self._actions:
            shadow.step(action, render=False)
        gap = float(np.abs(shadow.proprio() - env.proprio()).max())
        if gap > _SAME_STATE_TOLERANCE:
            raise RuntimeError(
                f"{env.task} seed {env.episode_seed}: replaying {len(self._actions)} actions gave a state "
                f"{gap:.2e} away from the evaluated env's; the simulation is not deterministic"
            )
        proprio, targets = [shadow.proprio()], []
        success_at = None
        for i in range(self.horizon):
            if shadow.steps >= shadow.max_steps or (success_at is not None and i > success_at + self.steps_after_success):
                break
            action = expert_action(self._expert, shadow)
            obs, _, success, _ = shadow.step(action, render=False)
            targets.append(pose_target(shadow, obs["proprio"], action, "commanded"))
            proprio.append(obs["proprio"])
            if success and success_at is None:
                success_at = i
        if not targets:  # at the step limit: hold still
            targets.append(proprio[0])
        targets.append(targets[-1])
        return {"proprio": np.stack(proprio).astype(np.float32), "action": np.stack(targets).astype(np.float32)}

    def close(self) -> None:
        if self._shadow is not None:
            self._shadow.close()
            self._shadow = None

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_env": None, "_actions": (), "_shadow": None, "_expert": None}
