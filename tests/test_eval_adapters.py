"""RLBench and CALVIN evaluation loops, driven by small fakes of the simulators.

The fakes implement the interfaces the adapters talk to (RLBench's
TaskEnvironment; calvin_env's PlayTableSimEnv and task oracle), so these
tests check success counting, step/keypose limits, failure handling and the
batch the predictor receives, without any simulator installed.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest
import torch

from patchalign.data.readers.calvin import (
    STANDARD_STATIC_CAMERA,
    CalvinStaticCamera,
    euler_xyz_to_quaternion,
    robot_obs_to_pose,
)
from patchalign.eval.calvin import (
    CalvinEvalConfig,
    CalvinNotInstalledError,
    InitialState,
    evaluate_calvin,
    initial_states_from_store,
    make_calvin_env,
    pose_to_calvin_action,
)
from patchalign.eval.rlbench import (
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


# ====================================================================== CALVIN
class FakeCalvinEnv:
    """PlayTableSimEnv: the tcp jumps to each absolute target; renders noise."""

    def __init__(self) -> None:
        cfg = STANDARD_STATIC_CAMERA
        cam = CalvinStaticCamera.look_at(cfg["look_from"], cfg["look_at"], cfg["up_vector"], 10.0, W, H)
        self.cameras = [SimpleNamespace(viewMatrix=tuple(cam.view_matrix.T.reshape(-1)), fov=10.0, width=W, height=H)]
        self.step_calls = 0
        self.actions: list = []
        self.resets: list[InitialState] = []
        self.closed = False

    def _obs(self):
        rng = np.random.default_rng(self.step_calls)
        self.last_obs = {
            "rgb_obs": {"rgb_static": rng.integers(0, 256, (H, W, 3), dtype=np.uint8), "rgb_gripper": np.zeros((4, 4, 3), np.uint8)},
            "depth_obs": {"depth_static": rng.uniform(3.5, 5.0, (H, W)).astype(np.float32)},
            "robot_obs": self.robot_obs.copy(),
            "scene_obs": self.scene_obs.copy(),
        }
        return self.last_obs

    def reset(self, robot_obs=None, scene_obs=None):
        self.robot_obs = np.asarray(robot_obs, dtype=np.float64).copy()
        self.scene_obs = np.asarray(scene_obs, dtype=np.float64).copy()
        self.resets.append(InitialState(self.robot_obs.copy(), self.scene_obs.copy()))
        return self._obs()

    def get_info(self):
        return {"tcp": self.robot_obs[:3].copy(), "gripper": float(self.robot_obs[14])}

    def step(self, action):
        assert isinstance(action, tuple) and len(action) == 3, "CALVIN absolute actions are ((x,y,z),(ex,ey,ez),(g,))"
        self.step_calls += 1
        self.actions.append(action)
        (x, y, z), euler, (g,) = action
        self.robot_obs[:3] = (x, y, z)
        self.robot_obs[3:6] = euler
        self.robot_obs[14] = g
        return self._obs(), 0.0, False, self.get_info()

    def close(self):
        self.closed = True


class FakeOracle:
    """Task done when the tcp is within 1 cm of the task's target with the gripper closed."""

    def __init__(self, targets: dict[str, np.ndarray]) -> None:
        self.targets = targets

    def get_task_info_for_set(self, start_info, now_info, tasks):
        return {t for t in tasks if np.linalg.norm(now_info["tcp"] - self.targets[t]) < 0.01 and now_info["gripper"] < 0}


TARGET = np.array([0.1, 0.05, 0.6])
TARGET_EULER = np.array([0.3, -0.2, 1.0])


def start_state(x: float = 0.0) -> InitialState:
    robot = np.zeros(15)
    robot[:3] = (x, -0.1, 0.7)
    robot[3:6] = (3.1, 0.0, 1.5)
    robot[14] = 1.0
    return InitialState(robot, np.zeros(24))


class LinePredictor:
    """Predicts L poses on the straight line to TARGET, reaching it at the last one (or never)."""

    def __init__(self, horizon: int = 5, reach: bool = True) -> None:
        self.horizon, self.reach = horizon, reach
        self.batches: list[dict] = []

    def __call__(self, batch):
        self.batches.append(batch)
        current = batch["gripper_history"][0, -1, :3].numpy().astype(np.float64)
        goal = TARGET if self.reach else TARGET + 1.0
        frac = np.linspace(0, 1, self.horizon + 1)[1:, None]
        xyz = current + frac * (goal - current)
        quat = np.tile(euler_xyz_to_quaternion(TARGET_EULER), (self.horizon, 1))
        openness = np.zeros((self.horizon, 1))
        return torch.tensor(np.concatenate([xyz, quat, openness], axis=1)[None], dtype=torch.float32)


def test_calvin_counts_success_and_sends_absolute_euler_targets():
    env = FakeCalvinEnv()
    predictor = LinePredictor(horizon=5)
    config = CalvinEvalConfig(tasks=("open drawer",), trials_per_task=3, instructions={"open_drawer": "open the drawer"})
    states = {"open_drawer": [start_state(0.0), start_state(0.2)]}
    results = evaluate_calvin(
        predictor, config, initial_states=states, env_factory=lambda c: env, oracle_factory=lambda c: FakeOracle({"open_drawer": TARGET})
    )
    task = results["tasks"]["open_drawer"]
    assert task["successes"] == [1.0] and task["label"] == "open drawer" and task["steps"] == [[5, 5, 5]]
    assert env.step_calls == 15 and env.closed
    # Trials cycle through the initial states.
    assert [s.robot_obs[0] for s in env.resets] == [0.0, 0.2, 0.0]
    # The env gets pybullet Euler angles of the predicted quaternion, and gripper -1 (closed).
    (xyz, euler, (g,)) = env.actions[4]
    np.testing.assert_allclose(xyz, TARGET, atol=1e-6)
    np.testing.assert_allclose(euler, TARGET_EULER, atol=1e-5)
    assert g == -1.0
    # The first batch comes from the reset observation of trial 0; the history is its pose, xyzw.
    batch = predictor.batches[0]
    assert batch["rgb"].shape == (1, 1, 3, H, W) and batch["instruction"] == ["open the drawer"]
    assert batch["gripper_history"].shape == (1, 3, 8)
    np.testing.assert_allclose(batch["gripper_history"][0, -1].numpy(), robot_obs_to_pose(start_state(0.0).robot_obs), atol=1e-6)
    np.testing.assert_allclose(batch["gripper_history"][0, -1, 3:7].numpy(), euler_xyz_to_quaternion([3.1, 0.0, 1.5]), atol=1e-6)


def test_calvin_point_cloud_in_the_batch_is_the_static_camera_back_projection():
    env = FakeCalvinEnv()
    seen = {}

    def predictor(batch):
        obs = env.last_obs
        camera = CalvinStaticCamera.from_pybullet(env.cameras[0].viewMatrix, 10.0, W, H)
        seen["pcd"] = np.allclose(batch["pcd"][0, 0].numpy(), camera.point_cloud(obs["depth_obs"]["depth_static"]), atol=1e-6)
        seen["rgb"] = torch.equal(batch["rgb"][0, 0], torch.from_numpy(obs["rgb_obs"]["rgb_static"]).permute(2, 0, 1).float() / 255)
        return LinePredictor(horizon=2)(batch)

    config = CalvinEvalConfig(tasks=("open_drawer",), trials_per_task=1, instructions={"open_drawer": "x"})
    evaluate_calvin(predictor, config, initial_states={"open_drawer": [start_state()]}, env_factory=lambda c: env,
                    oracle_factory=lambda c: FakeOracle({"open_drawer": TARGET}))  # fmt: skip
    assert seen == {"pcd": True, "rgb": True}


def test_calvin_stops_at_the_step_budget_mid_trajectory():
    env = FakeCalvinEnv()
    predictor = LinePredictor(horizon=50, reach=False)  # 360 is not a multiple of 50
    config = CalvinEvalConfig(tasks=("stack_block",), trials_per_task=2, instructions={"stack_block": "stack"})
    results = evaluate_calvin(predictor, config, initial_states={"stack_block": [start_state()]}, env_factory=lambda c: env,
                              oracle_factory=lambda c: FakeOracle({"stack_block": TARGET}))  # fmt: skip
    assert results["tasks"]["stack_block"]["successes"] == [0.0]
    assert results["tasks"]["stack_block"]["steps"] == [[360, 360]]
    assert env.step_calls == 720 and len(predictor.batches) == 2 * 8  # ceil(360 / 50) predictions per trial


def test_calvin_execute_steps_and_resize():
    env = FakeCalvinEnv()
    predictor = LinePredictor(horizon=60, reach=False)
    config = CalvinEvalConfig(tasks=("open_drawer",), trials_per_task=1, execute_steps=45, image_size=(8, 10), instructions={"open_drawer": "x"})
    results = evaluate_calvin(predictor, config, initial_states={"open_drawer": [start_state()]}, env_factory=lambda c: env,
                              oracle_factory=lambda c: FakeOracle({"open_drawer": TARGET}))  # fmt: skip
    assert predictor.batches[0]["rgb"].shape == (1, 1, 3, 8, 10) and predictor.batches[0]["pcd"].shape == (1, 1, 3, 8, 10)
    # 45 of the 60 poses are executed per prediction: 8 predictions in 360 steps.
    assert env.step_calls == 360 and len(predictor.batches) == 8
    assert results["tasks"]["open_drawer"]["successes"] == [0.0]


def test_calvin_needs_instructions_and_known_tasks():
    with pytest.raises(ValueError, match="lift slider"):
        CalvinEvalConfig(tasks=("lift block",))
    config = CalvinEvalConfig(tasks=("open drawer",), trials_per_task=1)
    with pytest.raises(ValueError, match="no instruction for"):
        evaluate_calvin(LinePredictor(), config, initial_states={"open_drawer": [start_state()]}, env_factory=lambda c: FakeCalvinEnv(),
                        oracle_factory=lambda c: FakeOracle({}))  # fmt: skip


def test_calvin_gripper_threshold_and_action_layout():
    quat = euler_xyz_to_quaternion([0.1, 0.2, 0.3])
    (xyz, euler, (g,)) = pose_to_calvin_action(np.concatenate([[1, 2, 3], quat, [0.7]]))
    assert xyz == (1.0, 2.0, 3.0) and g == 1.0
    np.testing.assert_allclose(euler, [0.1, 0.2, 0.3], atol=1e-9)


def test_calvin_without_the_simulator_explains_the_install():
    with pytest.raises(CalvinNotInstalledError, match="calvin_env"):
        make_calvin_env(CalvinEvalConfig(instructions={}))


def test_initial_states_from_a_converted_store(tmp_path):
    from patchalign.data import Episode, EpisodeStore

    store = EpisodeStore.create(tmp_path / "store")
    pose = np.array([[0, 0, 0, 0, 0, 0, 1, 1]], dtype=np.float32)
    for task, x in (("open_drawer", 0.1), ("stack_block", 0.2), ("open_drawer", 0.3)):
        state = start_state(x)
        store.write_episode(Episode(
            rgb=np.zeros((1, 1, 3, 4, 4), np.uint8), pcd=np.zeros((1, 1, 3, 4, 4), np.float32), proprio=pose, action=pose,
            instruction="i", task=task, cameras=["static"], seed=0,
            meta={"initial_robot_obs": state.robot_obs.tolist(), "initial_scene_obs": state.scene_obs.tolist()},
        ))  # fmt: skip
    states = initial_states_from_store(store, ["open drawer", "stack block"], per_task=5)
    assert [s.robot_obs[0] for s in states["open_drawer"]] == [0.1, 0.3]
    assert [s.robot_obs[0] for s in states["stack_block"]] == [0.2]
    with pytest.raises(ValueError, match="push_red_block_left"):
        initial_states_from_store(store, ["push block"], per_task=1)
