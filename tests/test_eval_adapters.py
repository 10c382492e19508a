"""The RLBench evaluation loop, driven by a small fake of the simulator.

The fake implements the interface the adapter talks to (RLBench's TaskEnvironment), so these
tests check success counting, keypose limits, failure handling and the batch the predictor
receives, without CoppeliaSim. The CALVIN adapter's tests are in test_calvin_eval.py.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from patchalign.envs.rlbench.evaluate import (
    RLBenchEvalConfig,
    RLBenchNotInstalledError,
    evaluate_rlbench,
    make_rlbench_env,
)

H, W = 16, 20


# ===================================================================== RLBench
class FakePlanningError(RuntimeError):
    pass


def unit(q) -> np.ndarray:
    q = np.asarray(q, dtype=np.float64)
    return q / np.linalg.norm(q)


# xyzw with all four components distinct, so any reordering is visible.
START_QUAT = unit([0.1, 0.2, 0.3, 0.9])


class FakeTaskEnv:
    """RLBench's TaskEnvironment: the arm goes where it is told; success = gripper closed at the goal."""

    def __init__(self, goal: np.ndarray, plan_fails_on: set[int], reachable: set[int] | None) -> None:
        self.goal = goal
        self.plan_fails_on = plan_fails_on  # episode indices whose first step cannot be planned
        self.reachable = reachable  # episode indices in which success is possible (None = all)
        self.episode = -1
        self.actions: list[np.ndarray] = []
        self.step_calls = 0
        self.variations = 0

    def sample_variation(self) -> int:
        self.variations += 1
        return 0

    def _obs(self):
        rng = np.random.default_rng(self.episode * 100 + self.step_calls)
        return SimpleNamespace(
            front_rgb=rng.integers(0, 256, (H, W, 3), dtype=np.uint8),
            front_point_cloud=rng.normal(size=(H, W, 3)).astype(np.float32),
            gripper_pose=np.concatenate([self.pose[:3], self.pose[3:7]]),
            gripper_open=float(self.pose[7]),
        )

    def reset(self):
        self.episode += 1
        self.pose = np.concatenate([[0.0, 0.0, 1.0], START_QUAT, [1.0]])
        self.last_obs = self._obs()
        return ["reach the goal", "go to the goal"], self.last_obs

    def step(self, action: np.ndarray):
        self.step_calls += 1
        self.actions.append(np.asarray(action).copy())
        if self.episode in self.plan_fails_on:
            raise FakePlanningError("no path found")
        self.pose = np.asarray(action, dtype=np.float64).copy()
        at_goal = np.linalg.norm(self.pose[:3] - self.goal) < 1e-3 and self.pose[7] == 0.0
        allowed = self.reachable is None or self.episode in self.reachable
        self.last_obs = self._obs()
        return self.last_obs, float(at_goal and allowed), False


class FakeRLBench:
    def __init__(self, **task_kwargs) -> None:
        self.recoverable_errors = (FakePlanningError,)
        self.task_kwargs = task_kwargs
        self.tasks: dict[str, FakeTaskEnv] = {}
        self.shut = False

    def get_task(self, name: str) -> FakeTaskEnv:
        if name not in self.tasks:
            self.tasks[name] = FakeTaskEnv(**self.task_kwargs)
        return self.tasks[name]

    def shutdown(self) -> None:
        self.shut = True


GOAL = np.array([0.3, -0.2, 0.8])


class GoalPredictor:
    """Goes to the goal with the gripper closed; records and checks every batch."""

    def __init__(self, env: FakeRLBench, task: str, closed: float = 0.1) -> None:
        self.env, self.task, self.closed = env, task, closed
        self.batches: list[dict] = []
        self.resets = 0
        self.quat = unit([0.5, -0.1, 0.2, 0.7])

    def reset(self) -> None:
        self.resets += 1

    def __call__(self, batch):
        self.batches.append(batch)
        return torch.tensor(np.concatenate([GOAL, self.quat, [self.closed]])[None, None], dtype=torch.float32)


def test_rlbench_counts_success_and_feeds_the_canonical_batch():
    env = FakeRLBench(goal=GOAL, plan_fails_on=set(), reachable={0, 2})  # 2 of 4 episodes can succeed
    predictor = GoalPredictor(env, "close_jar")
    config = RLBenchEvalConfig(tasks=("close_jar",), episodes_per_task=4, max_keyposes=3, image_size=(H, W))
    results = evaluate_rlbench(predictor, config, env_factory=lambda cfg: env, checkpoint="ck.pt")
    task = results["tasks"]["close_jar"]
    assert task["successes"] == [0.5] and task["episodes"] == 4
    assert task["outcomes"] == [{"success": 2, "planning_failure": 0, "terminated": 0, "max_keyposes": 2}]
    fake = env.tasks["close_jar"]
    # Successful episodes take one keypose, failures use all three.
    assert fake.step_calls == 1 + 3 + 1 + 3 and predictor.resets == 4 and fake.variations == 4
    assert env.shut and results["checkpoint"] == "ck.pt" and results["seeds"] == [0]
    # The action RLBench receives: xyz, the predicted quaternion in xyzw, gripper 0 (closed).
    np.testing.assert_allclose(fake.actions[0][:3], GOAL, atol=1e-6)
    np.testing.assert_allclose(fake.actions[0][3:7], predictor.quat, atol=1e-6)
    assert fake.actions[0][7] == 0.0
    # The first batch: canonical layout, RLBench's xyzw start pose as history (padded with itself).
    batch = predictor.batches[0]
    assert batch["rgb"].shape == (1, 1, 3, H, W) and batch["rgb"].dtype == torch.float32
    assert batch["pcd"].shape == (1, 1, 3, H, W)
    assert batch["instruction"][0] in ("reach the goal", "go to the goal") and batch["task"] == ["close_jar"]
    history = batch["gripper_history"]
    assert history.shape == (1, 3, 8)
    expected_start = np.concatenate([[0.0, 0.0, 1.0], START_QUAT, [1.0]])
    np.testing.assert_allclose(history[0].numpy(), np.tile(expected_start, (3, 1)), atol=1e-6)
    # Second keypose of a failing episode: the history ends with the pose just reached.
    second = predictor.batches[2]  # episode 1, keypose 2
    np.testing.assert_allclose(second["gripper_history"][0, -1, :3].numpy(), GOAL, atol=1e-6)
    np.testing.assert_allclose(second["gripper_history"][0, 0].numpy(), expected_start, atol=1e-6)


def test_rlbench_rgb_and_points_are_the_observation():
    env = FakeRLBench(goal=GOAL, plan_fails_on=set(), reachable=None)
    seen = {}

    def predictor(batch):
        obs = env.tasks["t"].last_obs
        seen["rgb"] = torch.equal(batch["rgb"][0, 0], torch.from_numpy(obs.front_rgb).permute(2, 0, 1).float() / 255)
        seen["pcd"] = torch.equal(batch["pcd"][0, 0], torch.from_numpy(obs.front_point_cloud).permute(2, 0, 1))
        return torch.tensor(np.concatenate([GOAL, START_QUAT, [0.0]])[None, None], dtype=torch.float32)

    evaluate_rlbench(predictor, RLBenchEvalConfig(tasks=("t",), episodes_per_task=1), env_factory=lambda cfg: env)
    assert seen == {"rgb": True, "pcd": True}


def test_rlbench_keypose_limit_planning_failures_and_seeds():
    env = FakeRLBench(goal=GOAL, plan_fails_on={1}, reachable=None)
    never = GoalPredictor(env, "t", closed=0.9)  # never closes the gripper: never succeeds
    config = RLBenchEvalConfig(tasks=("t", "u"), episodes_per_task=3, max_keyposes=20)
    results = evaluate_rlbench(never, config, seeds=(0, 1), env_factory=lambda cfg: env)
    for name in ("t", "u"):
        assert results["tasks"][name]["successes"] == [0.0, 0.0]
        # The fake fails planning in its second episode only (seed 0).
        assert results["tasks"][name]["outcomes"] == [
            {"success": 0, "planning_failure": 1, "terminated": 0, "max_keyposes": 2},
            {"success": 0, "planning_failure": 0, "terminated": 0, "max_keyposes": 3},
        ]
    # Seed 0: two episodes of 20 keyposes and one that failed at its first; seed 1: three of 20.
    assert env.tasks["t"].step_calls == (20 + 1 + 20) + 3 * 20
    assert results["seeds"] == [0, 1]


def test_rlbench_refuses_malformed_predictions():
    env = FakeRLBench(goal=GOAL, plan_fails_on=set(), reachable=None)
    config = RLBenchEvalConfig(tasks=("t",), episodes_per_task=1)
    with pytest.raises(ValueError, match=r"\(1, L, 8\)"):
        evaluate_rlbench(lambda b: torch.zeros(1, 8), config, env_factory=lambda cfg: env)
    with pytest.raises(ValueError, match="L=2"):
        evaluate_rlbench(lambda b: torch.tensor([[[0, 0, 0, 0, 0, 0, 1, 1.0]] * 2]), config, env_factory=lambda cfg: env)
    with pytest.raises(ValueError, match="non-unit"):
        evaluate_rlbench(lambda b: torch.tensor([[[0, 0, 0, 0, 0, 0, 2.0, 1.0]]]), config, env_factory=lambda cfg: env)
    assert env.shut  # the simulator is shut down even when the loop fails


def test_rlbench_without_the_simulator_explains_the_install():
    with pytest.raises(RLBenchNotInstalledError, match="CoppeliaSim"):
        make_rlbench_env(RLBenchEvalConfig())
