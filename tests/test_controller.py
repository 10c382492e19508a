"""Position controller and the receding-horizon rollout loop on Meta-World.

The rollout tests run the closed-loop ceiling (a perfect learner of the
training target, ``envs.metaworld.oracle``) through the policy interface
(``predictor(batch) -> (1, L, 8)`` poses): if seeding, batching, waypoint
indexing, the controller, the target rule or success counting were wrong,
the ceiling would not solve the task.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest
import torch

from patchalign.envs.metaworld.controller import GRIPPER_CLOSE, GRIPPER_OPEN, PositionController, gripper_command


# ---------------------------------------------------------------- pure controller
def test_proportional_step_with_per_axis_clipping():
    ctrl = PositionController(gain=1.0)
    action = ctrl(np.zeros(3), np.array([0.005, -0.5, 0.0]), 1.0)
    np.testing.assert_allclose(action, [0.5, -1.0, 0.0, GRIPPER_OPEN], atol=1e-6)
    half = PositionController(gain=0.5, max_action=0.4)(np.array([0.1, 0.2, 0.3]), np.array([0.104, 0.2, 0.2]), 0.0)
    np.testing.assert_allclose(half, [0.2, 0.0, -0.4, GRIPPER_CLOSE], atol=1e-6)
    assert half.dtype == np.float32 and half.shape == (4,)


def test_openness_maps_to_open_or_close():
    assert gripper_command(1.0) == GRIPPER_OPEN
    assert gripper_command(0.75) == GRIPPER_OPEN
    assert gripper_command(0.74) == GRIPPER_CLOSE
    assert gripper_command(0.45) == GRIPPER_CLOSE  # fingers resting on a grasped object
    assert gripper_command(-0.05) == GRIPPER_CLOSE and gripper_command(1.05) == GRIPPER_OPEN
    assert gripper_command(0.5, open_threshold=0.4) == GRIPPER_OPEN
    with pytest.raises(ValueError, match="finite"):
        gripper_command(float("nan"))


def test_linear_gripper_reproduces_a_commanded_effort():
    from patchalign.envs.metaworld.controller import controller_for_target, openness_from_gripper_command

    linear = PositionController(gripper="linear")
    for command in (-1.0, -0.3, 0.0, 0.6, 1.0):
        action = linear(np.zeros(3), np.zeros(3), openness_from_gripper_command(command))
        assert action[3] == pytest.approx(command, abs=1e-6)
    assert openness_from_gripper_command(-1.0) == 1.0 and openness_from_gripper_command(5.0) == 0.0
    assert linear(np.zeros(3), np.zeros(3), 1.3)[3] == GRIPPER_OPEN  # noisy openness is clipped
    assert controller_for_target("commanded").gripper == "linear"
    assert controller_for_target("measured").gripper == "threshold"
    with pytest.raises(ValueError, match="gripper must be one of"):
        PositionController(gripper="binary")


def test_controller_rejects_bad_input():
    ctrl = PositionController()
    with pytest.raises(ValueError, match=r"target_xyz must be a \(3,\)"):
        ctrl(np.zeros(3), np.zeros(4), 1.0)
    with pytest.raises(ValueError, match="non-finite"):
        ctrl(np.array([0.0, np.inf, 0.0]), np.zeros(3), 1.0)
    for bad in (dict(gain=0.0), dict(max_action=1.5), dict(open_threshold=0.0)):
        with pytest.raises(ValueError):
            PositionController(**bad)


# ---------------------------------------------------------------- in the simulator
@pytest.fixture(scope="module")
def mw():
    return pytest.importorskip("metaworld")


@pytest.mark.metaworld
def test_controller_reaches_a_commanded_point_and_stays(mw):
    from patchalign.envs.metaworld.env import MetaWorldEnv

    ctrl = PositionController()
    with MetaWorldEnv("reach-v3", seed=0, render=False) as env:
        env.reset(seed=0)
        start = env.tcp_position
        for offset, openness in (([0.10, 0.05, -0.08], 1.0), ([-0.12, -0.02, 0.06], 0.0)):
            target = start + np.array(offset)
            errors = []
            for _ in range(60):  # up to 1 cm per step, then settling
                obs, *_ = env.step(ctrl(env.tcp_setpoint, target, openness))
                errors.append(np.linalg.norm(env.tcp_position - target))
            # Within 1 cm once there, and no ringing around the target.
            assert max(errors[40:]) < 0.01, np.round(errors, 4)
            assert (obs["proprio"][7] > 0.95) if openness == 1.0 else (obs["proprio"][7] < 0.05)


def _expert_targets(task: str, seed: int, extra_steps: int = 5, env=None) -> np.ndarray:
    """(T, 8) next-frame poses of the expert's successful episode with this env seed."""
    import contextlib

    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.tasks import expert_policy

    expert = expert_policy(task)
    targets, success_step = [], None
    with contextlib.nullcontext(env) if env is not None else MetaWorldEnv(task, seed=seed, render=False) as env:
        env.reset(seed=seed)
        for t in range(500):
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                action = expert.get_action(env.state_observation)
            obs, _, success, _ = env.step(action)
            targets.append(obs["proprio"])
            if success and success_step is None:
                success_step = t
            if success_step is not None and t >= success_step + extra_steps:
                return np.stack(targets)
    raise AssertionError(f"the expert failed on {task} seed {seed}")


class ReplayPredictor:
    """Plays back recorded poses: call c returns poses [c * every, c * every + L).

    It also checks each batch against the contract (docs/contracts.md).
    """

    def __init__(self, targets: np.ndarray | None, horizon: int, replan_every: int, nhist: int) -> None:
        self.targets, self.horizon, self.every, self.nhist = targets, horizon, replan_every, nhist
        self.calls = 0
        self.resets = 0
        self.batches: list[dict] = []

    def reset(self) -> None:
        self.calls = 0
        self.resets += 1

    def check_batch(self, batch: dict) -> None:
        rgb, pcd, hist = batch["rgb"], batch["pcd"], batch["gripper_history"]
        assert rgb.dtype == torch.float32 and rgb.ndim == 5 and rgb.shape[:3] == (1, 1, 3)
        assert 0.0 <= float(rgb.min()) and float(rgb.max()) <= 1.0 and float(rgb.max()) > 0.1
        assert pcd.shape == rgb.shape and pcd.dtype == torch.float32
        assert hist.shape == (1, self.nhist, 8) and hist.dtype == torch.float32
        assert isinstance(batch["instruction"], list) and len(batch["instruction"]) == 1
        assert batch["task"] == ["pick-place-v3"] or len(batch["task"]) == 1
        if self.calls == 0:  # padded by repeating the first state
            assert torch.equal(hist[0], hist[0, :1].expand(self.nhist, 8))

    def __call__(self, batch: dict) -> torch.Tensor:
        self.check_batch(batch)
        self.batches.append({"gripper_history": batch["gripper_history"].clone()})
        idx = np.clip(np.arange(self.calls * self.every, self.calls * self.every + self.horizon), None, len(self.targets) - 1)
        self.calls += 1
        return torch.from_numpy(self.targets[idx]).unsqueeze(0)


class HoldPredictor:
    """Asks to stay where the gripper is (a policy that does nothing)."""

    def __init__(self, horizon: int) -> None:
        self.horizon = horizon

    def __call__(self, batch: dict) -> np.ndarray:
        current = batch["gripper_history"][:, -1:].numpy()
        return np.repeat(current, self.horizon, axis=1)


def make_hold_predictor() -> HoldPredictor:
    return HoldPredictor(horizon=4)


class ContractCheckingOracle:
    """The closed-loop ceiling (ExpertOracle) that also checks every batch against the contract."""

    def __init__(self, horizon: int, nhist: int, target: str) -> None:
        from patchalign.envs.metaworld.oracle import ExpertOracle

        self.oracle = ExpertOracle(horizon=horizon, target=target)
        self.checker = ReplayPredictor(None, horizon, 1, nhist)
        self.histories: list[torch.Tensor] = []

    def reset(self) -> None:
        self.checker.reset()

    def bind_episode(self, env, actions) -> None:
        self.oracle.bind_episode(env, actions)

    def __call__(self, batch: dict) -> np.ndarray:
        self.checker.check_batch(batch)
        self.checker.calls += 1
        self.histories.append(batch["gripper_history"].clone())
        return self.oracle(batch)


@pytest.mark.metaworld
@pytest.mark.parametrize("task", ["push-wall-v3", "coffee-push-v3"])
def test_the_commanded_target_executes_closed_loop_and_the_measured_one_does_not(mw, task):
    """The closed-loop ceiling: a perfect learner of the commanded target, run through the real
    rollout (controller, receding horizon, replanning), solves the task about as fast as the
    expert; a perfect learner of the measured next poses does not (the hand lags its setpoint,
    so the controller steers the setpoint backwards). The rollout, the controller, the target
    rule and the collection's pose_target all have to agree for the first half to pass."""
    from patchalign.envs.metaworld.collect import expert_success_step
    from patchalign.envs.metaworld.controller import controller_for_target
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.rollout import EnvConfig, run_episode
    from patchalign.envs.metaworld.tasks import expert_policy

    seed, horizon, every, nhist, limit = 3, 12, 6, 3, 150
    with MetaWorldEnv(task, render=False) as env:
        expert_steps = expert_success_step(env, expert_policy(task), seed)
    results = {}
    for target in ("commanded", "measured"):
        predictor = ContractCheckingOracle(horizon, nhist, target)
        results[target] = run_episode(
            task, predictor, seed=seed, nhist=nhist, horizon=horizon, replan_every=every, max_steps=limit,
            env_config=EnvConfig(cameras=("corner2_dp3",), image_size=48), record_video=target == "commanded",
            controller=controller_for_target(target),
        )
        assert results[target]["predictions"] == -(-results[target]["steps"] // every)
        assert predictor.checker.resets == 1
        # The history holds the last nhist states, current last: consecutive windows differ.
        assert not torch.equal(predictor.histories[1], predictor.histories[2])
    commanded = results["commanded"]
    assert commanded["success"] and commanded["success_step"] == commanded["steps"] - 1
    assert commanded["success_step"] <= expert_steps + 2 * every, (commanded["success_step"], expert_steps)
    assert commanded["frames"].shape == (commanded["steps"] + 1, 48, 48, 3)
    assert not results["measured"]["success"]


@pytest.mark.metaworld
def test_the_oracle_refuses_to_predict_outside_a_rollout(mw):
    from patchalign.envs.metaworld.oracle import ExpertOracle

    with pytest.raises(RuntimeError, match="bind_episode"):
        ExpertOracle(horizon=4, target="commanded")({})
    with pytest.raises(ValueError, match="target must be one of"):
        ExpertOracle(horizon=4, target="next_pose")


@pytest.mark.metaworld
def test_doing_nothing_fails_and_counts_steps(mw):
    from patchalign.envs.metaworld.rollout import EnvConfig, run_episode

    result = run_episode(
        "pick-place-v3", HoldPredictor(horizon=4), seed=3, nhist=2, horizon=4, replan_every=3, max_steps=20,
        env_config=EnvConfig(image_size=32),
    )
    diagnostics = result.pop("diagnostics")
    assert result == {"task": "pick-place-v3", "seed": 3, "success": False, "steps": 20,
                      "success_step": None, "predictions": 7}
    # Held still at the start pose, far above the puck: it never got near it.
    assert diagnostics["phase"] == "approach" and diagnostics["near_step"] is None
    assert diagnostics["final_hand_to_object"] > 0.1 and diagnostics["rule"] == "generic"


@pytest.mark.metaworld
def test_rollout_rejects_bad_predictions_and_settings(mw):
    from patchalign.envs.metaworld.rollout import EnvConfig, run_episode

    with pytest.raises(ValueError, match="replan_every"):
        run_episode("reach-v3", HoldPredictor(4), seed=0, nhist=2, horizon=4, replan_every=5)
    with pytest.raises(ValueError, match="returned L=4 poses, expected 6"):
        run_episode("reach-v3", HoldPredictor(4), seed=0, nhist=2, horizon=6, replan_every=2,
                    env_config=EnvConfig(image_size=32))
    with pytest.raises(ValueError, match="valid v3 tasks"):
        run_episode("reach-v2", HoldPredictor(4), seed=0, nhist=2, horizon=4, replan_every=2)


@pytest.mark.metaworld
def test_evaluate_task_uses_eval_seeds_and_counts_successes(mw, tmp_path):
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.rollout import EnvConfig, evaluate_task
    from patchalign.envs.metaworld.seeds import episode_seed

    horizon, every, nhist = 8, 8, 2
    expected_seeds = [episode_seed("eval", 4, i) for i in range(2)]

    class Oracle(ReplayPredictor):
        """Knows the evaluation seeds in order and replays the expert's episode of each."""

        def __init__(self) -> None:
            super().__init__(None, horizon, every, nhist)
            self.shadow = MetaWorldEnv("pick-place-v3", render=False)

        def reset(self) -> None:
            self.targets = _expert_targets("pick-place-v3", expected_seeds[self.resets], env=self.shadow)
            super().reset()

    result = evaluate_task(
        Oracle, "pick-place-v3", episodes=2, seed=4, nhist=nhist, horizon=horizon, replan_every=every,
        env_config=EnvConfig(image_size=32), videos=1, video_dir=tmp_path,
    )
    assert result["seeds"] == expected_seeds
    assert result["successes"] == 2 and result["success_rate"] == 1.0
    assert all(s is not None and s < 200 for s in result["success_steps"])
    assert len(result["videos"]) == 1 and result["videos"][0].endswith("_success.gif")
    from PIL import Image

    with Image.open(result["videos"][0]) as gif:
        assert gif.n_frames == result["steps"][0] + 1


@pytest.mark.metaworld
def test_videos_of_failures_keep_the_planning_frames_of_failed_episodes(mw, tmp_path, monkeypatch):
    """``videos_of="failures"``: every episode is filmed from the frames its policy planned from
    (plus its last state), only the failed ones are written, at most ``videos`` of them, and the
    name says where each ended."""
    import patchalign.envs.video as video
    from patchalign.envs.metaworld.rollout import EnvConfig, evaluate_task

    written = []
    save = video.save_video

    def save_and_count(frames, path, *, fps):
        written.append((len(frames), fps))
        return save(frames, path, fps=fps)

    # Counted before the GIF writer merges identical frames (a predictor holding still).
    monkeypatch.setattr(video, "save_video", save_and_count)
    result = evaluate_task(make_hold_predictor, "pick-place-v3", episodes=2, seed=0, nhist=2, horizon=4,
                           replan_every=4, max_steps=10, env_config=EnvConfig(image_size=32), videos=1,
                           video_dir=tmp_path, videos_of="failures")
    assert result["successes"] == 0 and len(result["videos"]) == 1
    assert result["videos"][0].endswith("_ep000_seed1000000_failure-approach.gif")
    assert [d["phase"] for d in result["diagnostics"]] == ["approach", "approach"]
    # Plans at steps 0, 4 and 8 (three frames: the reset's and after steps 4 and 8), then the
    # last state after step 10, which no plan saw; played at the same 4x slow motion (20 / 4 fps).
    assert written == [(4, 5.0)]
    with pytest.raises(ValueError, match="videos_of must be one of"):
        evaluate_task(make_hold_predictor, "pick-place-v3", episodes=1, seed=0, nhist=2, horizon=4,
                      replan_every=4, videos=1, video_dir=tmp_path, videos_of="all")


@pytest.mark.metaworld
@pytest.mark.slow  # starts two worker processes (each imports torch and metaworld)
def test_parallel_evaluation_matches_sequential(mw):
    from patchalign.envs.metaworld.rollout import EnvConfig, evaluate_task

    kwargs = dict(episodes=3, seed=1, nhist=2, horizon=4, replan_every=4, max_steps=10, env_config=EnvConfig(image_size=32))
    sequential = evaluate_task(make_hold_predictor, "reach-v3", workers=1, **kwargs)
    parallel = evaluate_task(make_hold_predictor, "reach-v3", workers=2, **kwargs)
    assert parallel == sequential
    assert sequential["steps"] == [10, 10, 10] and sequential["successes"] == 0


def test_seed_spaces_never_overlap():
    from patchalign.envs.metaworld.seeds import episode_seed, seed_origin

    collect = {episode_seed("collect", s, i) for s in range(4) for i in range(50)}
    evaluate = {episode_seed("eval", s, i) for s in range(4) for i in range(50)}
    assert len(collect) == 200 and len(evaluate) == 200 and not collect & evaluate
    assert seed_origin(episode_seed("eval", 3, 17)) == ("eval", 3, 17)
    with pytest.raises(ValueError):
        episode_seed("train", 0, 0)
    with pytest.raises(ValueError):
        episode_seed("eval", 0, 1_000_000)
