"""The CALVIN evaluation (tasks and chains protocols), driven by small fakes of calvin_env.

The fakes implement the interface the adapter talks to (PlayTableSimEnv with its named cameras
and its robot's gripper command, and the task oracle), so these tests check success counting,
step limits, setup subtasks, chains, the batch the predictor receives and the input checks
without PyBullet. test_calvin_real.py runs the same code against the real simulator.
"""

from __future__ import annotations

import importlib.util
import json
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from patchalign.envs.calvin.format import (
    STANDARD_STATIC_CAMERA,
    CalvinStaticCamera,
    euler_xyz_to_quaternion,
    robot_obs_to_pose,
)
from patchalign.envs.calvin import evaluate as calvin_eval
from patchalign.envs.calvin.evaluate import (
    CalvinEvalConfig,
    CalvinNotInstalledError,
    InitialState,
    evaluate_calvin,
    evaluate_calvin_chains,
    first_instructions,
    initial_states_from_calvin,
    initial_states_from_store,
    load_instructions,
    make_calvin_env,
    pose_to_calvin_action,
)

H, W = 16, 20


def _camera_record(name: str, look_from) -> SimpleNamespace:
    cfg = STANDARD_STATIC_CAMERA
    cam = CalvinStaticCamera.look_at(look_from, cfg["look_at"], cfg["up_vector"], 10.0, W, H)
    return SimpleNamespace(name=name, viewMatrix=tuple(cam.view_matrix.T.reshape(-1)), fov=10.0, width=W, height=H)


class FakeCalvinEnv:
    """PlayTableSimEnv: the tcp jumps to each absolute target; renders noise.

    Like calvin_env, the gripper camera comes first, and ``reset`` restores the robot's joints
    but not ``robot.gripper_action`` (the last command, ``robot_obs[14]``).
    """

    def __init__(self) -> None:
        self.cameras = [_camera_record("gripper", (0.5, 0.5, 1.0)), _camera_record("static", STANDARD_STATIC_CAMERA["look_from"])]
        self.robot = SimpleNamespace(gripper_action=1)
        self.step_calls = 0
        self.actions: list = []
        self.resets: list[InitialState] = []
        self.closed = False

    def get_obs(self):
        rng = np.random.default_rng(self.step_calls)
        self.robot_obs[14] = self.robot.gripper_action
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
        return self.get_obs()

    def get_info(self):
        return {"tcp": self.robot_obs[:3].copy(), "gripper": float(self.robot_obs[14])}

    def step(self, action):
        assert isinstance(action, tuple) and len(action) == 3, "CALVIN absolute actions are ((x,y,z),(ex,ey,ez),(g,))"
        self.step_calls += 1
        self.actions.append(action)
        (x, y, z), euler, (g,) = action
        self.robot_obs[:3] = (x, y, z)
        self.robot_obs[3:6] = euler
        self.robot.gripper_action = int(g)
        return self.get_obs(), 0.0, False, self.get_info()

    def close(self):
        self.closed = True


class FakeOracle:
    """A task is done when the tcp is within 1 cm of the task's target with the gripper closed."""

    def __init__(self, targets: dict[str, np.ndarray]) -> None:
        self.targets = targets

    def get_task_info_for_set(self, start_info, now_info, tasks):
        return {t for t in tasks if np.linalg.norm(now_info["tcp"] - self.targets[t]) < 0.01 and now_info["gripper"] < 0}


TARGET = np.array([0.1, 0.05, 0.6])
TARGET_EULER = np.array([0.3, -0.2, 1.0])


def start_state(x: float = 0.0, setup: tuple[str, ...] = ()) -> InitialState:
    robot = np.zeros(15)
    robot[:3] = (x, -0.1, 0.7)
    robot[3:6] = (3.1, 0.0, 1.5)
    robot[14] = 1.0
    return InitialState(robot, np.zeros(24), setup)


class LinePredictor:
    """Predicts L poses on the straight line to a goal, reaching it at the last one.

    The goal is ``goals[instruction]`` (default TARGET for every instruction); closed gripper.
    """

    def __init__(self, horizon: int = 5, reach: bool = True, goals: dict[str, np.ndarray] | None = None) -> None:
        self.horizon, self.reach, self.goals = horizon, reach, goals or {}
        self.batches: list[dict] = []

    def __call__(self, batch):
        self.batches.append(batch)
        current = batch["gripper_history"][0, -1, :3].numpy().astype(np.float64)
        goal = self.goals.get(batch["instruction"][0], TARGET)
        goal = goal if self.reach else goal + 1.0
        frac = np.linspace(0, 1, self.horizon + 1)[1:, None]
        xyz = current + frac * (goal - current)
        quat = np.tile(euler_xyz_to_quaternion(TARGET_EULER), (self.horizon, 1))
        openness = np.zeros((self.horizon, 1))
        return torch.tensor(np.concatenate([xyz, quat, openness], axis=1)[None], dtype=torch.float32)


def run(predictor, config, states, targets, env=None):
    env = env or FakeCalvinEnv()
    results = evaluate_calvin(predictor, config, initial_states=states, env_factory=lambda c: env,
                              oracle_factory=lambda c: FakeOracle(targets))
    return results, env


# ------------------------------------------------------------ tasks protocol
def test_calvin_counts_success_and_sends_absolute_euler_targets():
    predictor = LinePredictor(horizon=5)
    config = CalvinEvalConfig(tasks=("open drawer",), trials_per_task=3, instructions={"open_drawer": "open the drawer"})
    results, env = run(predictor, config, {"open_drawer": [start_state(0.0), start_state(0.2)]}, {"open_drawer": TARGET})
    task = results["tasks"]["open_drawer"]
    assert task["successes"] == [1.0] and task["label"] == "open drawer" and task["steps"] == [[5, 5, 5]]
    assert task["setup_failures"] == [0]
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


def test_calvin_batch_uses_the_camera_named_static():
    env = FakeCalvinEnv()  # the gripper camera is listed first, as in calvin_env
    seen = {}

    def predictor(batch):
        obs = env.last_obs
        static = env.cameras[1]
        camera = CalvinStaticCamera.from_pybullet(static.viewMatrix, 10.0, W, H)
        seen["pcd"] = np.allclose(batch["pcd"][0, 0].numpy(), camera.point_cloud(obs["depth_obs"]["depth_static"]), atol=1e-6)
        seen["rgb"] = torch.equal(batch["rgb"][0, 0], torch.from_numpy(obs["rgb_obs"]["rgb_static"]).permute(2, 0, 1).float() / 255)
        return LinePredictor(horizon=2)(batch)

    config = CalvinEvalConfig(tasks=("open_drawer",), trials_per_task=1, instructions={"open_drawer": "x"})
    run(predictor, config, {"open_drawer": [start_state()]}, {"open_drawer": TARGET}, env=env)
    assert seen == {"pcd": True, "rgb": True}
    bad = CalvinEvalConfig(tasks=("open_drawer",), trials_per_task=1, instructions={"open_drawer": "x"}, static_camera="front")
    with pytest.raises(ValueError, match=r"no camera named 'front' \(its cameras: \['gripper', 'static'\]\)"):
        run(LinePredictor(), bad, {"open_drawer": [start_state()]}, {"open_drawer": TARGET})


def test_each_trial_starts_with_the_initial_states_gripper_command():
    # The fake reproduces calvin_env: a reset after a trial that ended closed leaves robot_obs[14] = -1.
    env = FakeCalvinEnv()
    env.reset(robot_obs=start_state().robot_obs, scene_obs=np.zeros(24))
    env.robot.gripper_action = -1
    assert env.reset(robot_obs=start_state().robot_obs, scene_obs=np.zeros(24))["robot_obs"][14] == -1
    # The adapter resets it: trial 2's first history says "open" although trial 1 ended closed.
    predictor = LinePredictor(horizon=5)
    config = CalvinEvalConfig(tasks=("open drawer",), trials_per_task=2, instructions={"open_drawer": "x"})
    run(predictor, config, {"open_drawer": [start_state()]}, {"open_drawer": TARGET}, env=env)
    assert env.actions[4][2] == (-1.0,)  # trial 1 ended closed
    first_of_trial_2 = predictor.batches[1]
    assert (first_of_trial_2["gripper_history"][0, :, 7] == 1.0).all()


def test_calvin_stops_at_the_step_budget_mid_trajectory():
    predictor = LinePredictor(horizon=50, reach=False)  # 360 is not a multiple of 50
    config = CalvinEvalConfig(tasks=("stack_block",), trials_per_task=2, instructions={"stack_block": "stack"})
    results, env = run(predictor, config, {"stack_block": [start_state()]}, {"stack_block": TARGET})
    assert results["tasks"]["stack_block"]["successes"] == [0.0]
    assert results["tasks"]["stack_block"]["steps"] == [[360, 360]]
    assert env.step_calls == 720 and len(predictor.batches) == 2 * 8  # ceil(360 / 50) predictions per trial


def test_calvin_execute_steps_and_resize():
    predictor = LinePredictor(horizon=60, reach=False)
    config = CalvinEvalConfig(tasks=("open_drawer",), trials_per_task=1, execute_steps=45, image_size=(8, 10), instructions={"open_drawer": "x"})
    results, env = run(predictor, config, {"open_drawer": [start_state()]}, {"open_drawer": TARGET})
    assert predictor.batches[0]["rgb"].shape == (1, 1, 3, 8, 10) and predictor.batches[0]["pcd"].shape == (1, 1, 3, 8, 10)
    # 45 of the 60 poses are executed per prediction: 8 predictions in 360 steps.
    assert env.step_calls == 360 and len(predictor.batches) == 8
    assert results["tasks"]["open_drawer"]["successes"] == [0.0]


def test_setup_subtasks_run_first_and_their_failures_are_reported():
    lift, stack = np.array([0.2, 0.0, 0.7]), np.array([0.3, 0.1, 0.65])
    instructions = {"lift_red_block_slider": "lift the red block", "stack_block": "stack the block"}
    states = {"stack_block": [start_state(0.0, setup=("lift_red_block_slider",))]}
    config = CalvinEvalConfig(tasks=("stack block",), trials_per_task=2, instructions=instructions)
    # The policy lifts, then stacks: success, and the stacking subtask began after the lift.
    good = LinePredictor(horizon=4, goals={"lift the red block": lift, "stack the block": stack})
    results, env = run(good, config, states, {"lift_red_block_slider": lift, "stack_block": stack})
    assert results["tasks"]["stack_block"]["successes"] == [1.0] and results["tasks"]["stack_block"]["setup_failures"] == [0]
    assert results["tasks"]["stack_block"]["setup"] == ["lift_red_block_slider"]
    assert [b["instruction"][0] for b in good.batches] == ["lift the red block", "stack the block"] * 2
    assert len(env.resets) == 2  # no reset between the lift and the stack
    np.testing.assert_allclose(good.batches[1]["gripper_history"][0, -1, :3].numpy(), lift, atol=1e-6)
    # A policy that never completes the lift never gets to stack: failures, counted as setup failures.
    bad = LinePredictor(horizon=4, goals={"lift the red block": lift + 1.0, "stack the block": stack})
    results, _ = run(bad, config, states, {"lift_red_block_slider": lift, "stack_block": stack})
    assert results["tasks"]["stack_block"]["successes"] == [0.0] and results["tasks"]["stack_block"]["setup_failures"] == [2]
    assert {b["instruction"][0] for b in bad.batches} == {"lift the red block"}
    # Setup subtasks need instructions too, checked before anything runs.
    with pytest.raises(ValueError, match=r"no instruction for \['lift_red_block_slider'\]"):
        run(good, CalvinEvalConfig(tasks=("stack block",), trials_per_task=1, instructions={"stack_block": "s"}), states, {})


def sequences_fixture():
    return [
        ({"id": 0}, ("open_drawer", "lift_blue_block_table", "stack_block", "turn_on_led", "close_drawer")),
        ({"id": 1}, ("lift_blue_block_table", "stack_block", "open_drawer", "turn_on_led", "close_drawer")),
        ({"id": 2}, ("lift_red_block_slider", "stack_block", "open_drawer", "turn_on_led", "close_drawer")),
        ({"id": 3}, ("open_drawer", "turn_on_led", "close_drawer", "move_slider_left", "turn_off_led")),
        ({"id": 4}, ("turn_on_led", "lift_red_block_slider", "stack_block", "open_drawer", "close_drawer")),
    ]


def fake_state_of(cond, setup):
    return start_state(float(cond["id"]), tuple(setup))


def test_initial_states_from_calvin_give_stack_block_a_lift_first():
    states = initial_states_from_calvin(["open drawer", "stack block", "lift slider"], per_task=5,
                                        sequences=sequences_fixture(), state_of=fake_state_of)
    # open_drawer starts sequences 0 and 3: no setup.
    assert [(s.robot_obs[0], s.setup) for s in states["open_drawer"]] == [(0.0, ()), (3.0, ())]
    # stack_block starts none: the earliest position is 1; a lift of the evaluated tasks comes first.
    assert [(s.robot_obs[0], s.setup) for s in states["stack_block"]] == [
        (2.0, ("lift_red_block_slider",)), (1.0, ("lift_blue_block_table",))]
    with pytest.raises(ValueError, match="initial_states_from_store"):
        initial_states_from_calvin(["unstack_block"], 5, sequences=sequences_fixture(), state_of=fake_state_of)


def test_the_dataset_dir_is_checked_before_calvins_sequence_search(monkeypatch, tmp_path):
    def slow(*args, **kwargs):
        raise AssertionError("get_sequences must not run before the inputs are checked")

    monkeypatch.setattr(calvin_eval, "calvin_sequences", slow)
    config = CalvinEvalConfig(tasks=("open drawer",), instructions={"open_drawer": "x"})
    with pytest.raises(ValueError, match="data set split"):
        evaluate_calvin(LinePredictor(), config)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        evaluate_calvin(LinePredictor(), CalvinEvalConfig(tasks=("open drawer",), instructions={"open_drawer": "x"},
                                                          dataset_dir=str(tmp_path / "nowhere")))
    with pytest.raises(ValueError, match="data set split"):
        evaluate_calvin_chains(LinePredictor(), config)


def test_calvin_sequences_are_cached(monkeypatch, tmp_path):
    calls = []

    def get_sequences(n):
        calls.append(n)
        return [({"led": 0, "lightbulb": 1}, ["turn_on_led", "open_drawer"])] * n

    monkeypatch.setenv("PATCHALIGN_CACHE", str(tmp_path))
    monkeypatch.setattr(calvin_eval, "_calvin_evaluation_module", lambda: (get_sequences, None))
    first = calvin_eval.calvin_sequences(3)
    second = calvin_eval.calvin_sequences(3)
    assert calls == [3] and first == second == [({"led": 0, "lightbulb": 1}, ("turn_on_led", "open_drawer"))] * 3
    assert (tmp_path / "calvin_sequences_3.json").is_file()


# ------------------------------------------------------------ chains protocol
def test_chains_report_rates_per_length_and_the_average_length():
    goals = {t: np.array([0.1 * i, 0.0, 0.6]) for i, t in enumerate(("open_drawer", "turn_on_led", "close_drawer", "move_slider_left"), 1)}
    instructions = {t: f"do {t}" for t in goals}
    predictor = LinePredictor(horizon=3, goals={f"do {t}": g for t, g in goals.items()})
    targets = dict(goals)
    targets["close_drawer"] = np.array([9.0, 9.0, 9.0])  # never reached
    sequences = [
        (start_state(0.0), ("open_drawer", "turn_on_led", "close_drawer")),   # 2 in a row
        (start_state(0.1), ("turn_on_led", "move_slider_left", "open_drawer")),  # 3
        (start_state(0.2), ("close_drawer", "open_drawer", "turn_on_led")),   # 0
    ]
    env = FakeCalvinEnv()
    config = CalvinEvalConfig(tasks=("open drawer",), max_steps=6, instructions=instructions)
    results = evaluate_calvin_chains(predictor, config, sequences=sequences, seeds=(0, 1), env_factory=lambda c: env,
                                     oracle_factory=lambda c: FakeOracle(targets))
    rates = {k: v["successes"] for k, v in results["tasks"].items()}
    assert rates == {"1 in a row": [2 / 3] * 2, "2 in a row": [2 / 3] * 2, "3 in a row": [1 / 3] * 2}
    assert results["meta"]["average_length"] == [5 / 3, 5 / 3]
    assert results["meta"]["per_subtask"][0]["close_drawer"] == {"attempts": 2, "success_rate": 0.0}
    assert len(env.resets) == 6 and env.closed
    with pytest.raises(ValueError, match="no instruction for"):
        evaluate_calvin_chains(predictor, CalvinEvalConfig(instructions={"open_drawer": "x"}), sequences=sequences,
                               env_factory=lambda c: env, oracle_factory=lambda c: FakeOracle(targets))


# ------------------------------------------------------------ inputs
def test_calvin_needs_instructions_and_known_tasks():
    with pytest.raises(ValueError, match="lift slider"):
        CalvinEvalConfig(tasks=("lift block",))
    config = CalvinEvalConfig(tasks=("open drawer",), trials_per_task=1)
    with pytest.raises(ValueError, match="no instruction for"):
        run(LinePredictor(), config, {"open_drawer": [start_state()]}, {})


def test_instructions_must_be_one_string_per_calvin_task_at_construction():
    with pytest.raises(TypeError, match=r"instructions\['open_drawer'\] must be one instruction string, got list"):
        CalvinEvalConfig(instructions={"open_drawer": ["open the drawer", "pull the handle"]})
    with pytest.raises(ValueError, match="'open the drawer' is not a CALVIN task id"):
        CalvinEvalConfig(instructions={"open the drawer": "x"})
    with pytest.raises(ValueError, match="is empty"):
        CalvinEvalConfig(instructions={"open_drawer": "  "})
    with pytest.raises(TypeError, match="must map"):
        CalvinEvalConfig(instructions=["open_drawer"])
    assert first_instructions({"open_drawer": ["a", "b"], "turn_on_led": "c"}) == {"open_drawer": "a", "turn_on_led": "c"}


def test_load_instructions_reads_json_and_calvins_annotation_yaml(tmp_path):
    (tmp_path / "i.json").write_text(json.dumps({"open_drawer": "open it"}))
    (tmp_path / "i.yaml").write_text("open_drawer:\n- pull the handle to open the drawer\nturn_on_led:\n- press the button\n")
    assert load_instructions(tmp_path / "i.json") == {"open_drawer": "open it"}
    assert load_instructions(tmp_path / "i.yaml") == {"open_drawer": "pull the handle to open the drawer", "turn_on_led": "press the button"}
    (tmp_path / "bad.json").write_text(json.dumps({"open_drawer": 3}))
    with pytest.raises(ValueError, match="open_drawer"):
        load_instructions(tmp_path / "bad.json")
    with pytest.raises(FileNotFoundError):
        load_instructions(tmp_path / "missing.json")


def test_cli_checks_the_dataset_dir_first(tmp_path):
    from patchalign.apps.evaluate import main_eval_args, run_eval

    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    (ckpt / "config.json").write_text(json.dumps({"config": {"num_history": 3, "image_size": 64}}))
    (ckpt / "model.safetensors").write_bytes(b"")
    with pytest.raises(ValueError, match="data set split"):
        run_eval(main_eval_args(["--benchmark", "calvin", "--checkpoint", str(ckpt)]))
    with pytest.raises(FileNotFoundError, match="merged_config.yaml"):
        run_eval(main_eval_args(["--benchmark", "calvin", "--checkpoint", str(ckpt), "--dataset-dir", str(tmp_path)]))
    args = main_eval_args(["--benchmark", "calvin", "--checkpoint", str(ckpt)])
    assert args.episodes is None and args.calvin_protocol == "tasks"  # the protocol's 25 trials stay the default
    assert CalvinEvalConfig().trials_per_task == 25


def test_calvin_gripper_threshold_and_action_layout():
    quat = euler_xyz_to_quaternion([0.1, 0.2, 0.3])
    (xyz, euler, (g,)) = pose_to_calvin_action(np.concatenate([[1, 2, 3], quat, [0.7]]))
    assert xyz == (1.0, 2.0, 3.0) and g == 1.0
    np.testing.assert_allclose(euler, [0.1, 0.2, 0.3], atol=1e-9)


@pytest.mark.skipif(importlib.util.find_spec("calvin_env") is not None, reason="calvin_env is installed here")
def test_calvin_without_the_simulator_explains_the_install(tmp_path):
    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "merged_config.yaml").write_text("env: {}\n")
    with pytest.raises(CalvinNotInstalledError, match="calvin_env"):
        make_calvin_env(CalvinEvalConfig(dataset_dir=str(tmp_path)))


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


def test_calvin_eval_config_of_a_checkpoint_takes_the_protocol_and_the_overrides(tmp_path):
    """The policy's history and image size, the paper's protocol by default, and the CLI's
    trials, step limit and --replan-every (poses executed per plan) when given."""
    from patchalign.apps.evaluate import calvin_eval_config

    (tmp_path / ".hydra").mkdir()
    (tmp_path / ".hydra" / "merged_config.yaml").write_text("env: {}\n")
    (tmp_path / "i.json").write_text(json.dumps({t: t for t in CalvinEvalConfig().task_ids}))
    train_config = {"model": {"num_history": 2, "image_size": 96}, "data": {}}
    default = calvin_eval_config(train_config, dataset_dir=str(tmp_path), instructions_file=str(tmp_path / "i.json"))
    assert (default.trials_per_task, default.max_steps, default.execute_steps) == (25, 360, None)
    assert (default.nhist, default.image_size) == (2, (96, 96))
    given = calvin_eval_config(train_config, dataset_dir=str(tmp_path), tasks=["open_drawer"], episodes=3,
                               max_steps=50, execute_steps=10, instructions_file=str(tmp_path / "i.json"))
    assert (list(given.task_ids), given.trials_per_task, given.max_steps, given.execute_steps) == (["open_drawer"], 3, 50, 10)
    with pytest.raises(ValueError, match="data set split"):
        calvin_eval_config(train_config, dataset_dir=None)
