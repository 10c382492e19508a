"""The policy's closed-loop face (ClosedLoop, PatchAlignPolicy.select_action) and the shared loop."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from conftest import make_batch, tiny_config
from patchalign.data.sampler import history_window
from patchalign.envs.runner import StepOutcome, run_closed_loop
from patchalign.policy.closed_loop import ClosedLoop, Observation, observation_batch


def _pose(x: float, openness: float = 1.0) -> np.ndarray:
    return np.array([x, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0, openness])


def _obs(x: float, *, images: bool = True, size: int = 4) -> Observation:
    rgb = np.full((1, 3, size, size), 255, np.uint8) if images else None
    pcd = np.zeros((1, 3, size, size), np.float32) if images else None
    return Observation(pose=_pose(x), instruction="push", task="t", rgb=rgb, pcd=pcd)


class PlanRecorder:
    """Returns plan k = poses at x = 100 k + i (i the waypoint) and records every batch."""

    def __init__(self, horizon: int) -> None:
        self.horizon, self.batches, self.resets = horizon, [], 0

    def reset(self) -> None:
        self.resets += 1

    def __call__(self, batch):
        k = len(self.batches)
        self.batches.append(batch)
        return np.stack([_pose(100.0 * k + i) for i in range(self.horizon)])[None]


def test_the_queue_hands_out_each_plan_prefix_then_replans():
    rec = PlanRecorder(horizon=4)
    loop = ClosedLoop(rec, nhist=2, horizon=4, replan_every=3, steps_per_waypoint=2)
    loop.reset()
    xs, images = [], []
    for step in range(9):
        images.append(loop.needs_images)
        xs.append(loop.select_action(_obs(float(step)))[0])
    # waypoints 0, 0, 1 of each plan (3 steps, 2 per waypoint), a new plan every 3 steps
    assert xs == [0, 0, 1, 100, 100, 101, 200, 200, 201]
    assert images == [True, False, False] * 3
    assert loop.predictions == 3 and rec.resets == 1


def test_the_history_at_each_plan_is_the_training_samplers_window():
    rec = PlanRecorder(horizon=2)
    loop = ClosedLoop(rec, nhist=3, horizon=2, replan_every=2)
    loop.reset()
    states = np.stack([_pose(0.01 * t) for t in range(7)]).astype(np.float32)
    for t in range(7):
        loop.select_action(_obs(float(states[t, 0])))
    for k, batch in enumerate(rec.batches):
        t = 2 * k  # plans happen at steps 0, 2, 4, 6
        np.testing.assert_array_equal(batch["gripper_history"][0].numpy(), history_window(states, t, 3))


def test_reset_starts_a_new_episode():
    rec = PlanRecorder(horizon=4)
    loop = ClosedLoop(rec, nhist=2, horizon=4, replan_every=4)
    loop.reset()
    loop.select_action(_obs(5.0))
    loop.reset()
    assert loop.needs_images and loop.predictions == 0 and rec.resets == 2
    loop.select_action(_obs(7.0))
    history = rec.batches[-1]["gripper_history"][0].numpy()
    assert (history[:, 0] == 7.0).all()  # nothing of the previous episode


def test_a_plan_without_images_and_bad_predictions_are_refused():
    loop = ClosedLoop(PlanRecorder(horizon=4), nhist=2, horizon=6)
    loop.reset()
    with pytest.raises(ValueError, match="no rgb/pcd"):
        loop.select_action(_obs(0.0, images=False))
    with pytest.raises(ValueError, match="returned L=4 poses, expected 6"):
        loop.select_action(_obs(0.0))
    with pytest.raises(ValueError, match="exceeds the plan's length"):
        ClosedLoop(PlanRecorder(4), nhist=2, horizon=4, replan_every=5)
    bad = ClosedLoop(lambda b: np.zeros((1, 2, 8)), nhist=2)
    bad.reset()
    with pytest.raises(ValueError, match="non-unit quaternions"):
        bad.select_action(_obs(0.0))


def test_observation_batch_scales_uint8_and_resizes():
    rgb = np.arange(2 * 3 * 4 * 4, dtype=np.uint8).reshape(2, 3, 4, 4)
    pcd = np.random.default_rng(0).normal(size=(2, 3, 4, 4)).astype(np.float32)
    obs = Observation(pose=_pose(0.0), instruction="i", task="t", rgb=rgb, pcd=pcd)
    batch = observation_batch(obs, np.zeros((3, 8), np.float32))
    assert batch["rgb"].shape == (1, 2, 3, 4, 4) and batch["rgb"].dtype == torch.float32
    np.testing.assert_allclose(batch["rgb"][0].numpy(), rgb / 255.0, rtol=1e-6)
    np.testing.assert_array_equal(batch["pcd"][0].numpy(), pcd)
    assert batch["instruction"] == ["i"] and batch["gripper_history"].shape == (1, 3, 8)
    assert batch["region_floor"].shape == (1,) and torch.isnan(batch["region_floor"]).all()
    raised = Observation(pose=_pose(0.0), instruction="i", task="t", rgb=rgb, pcd=pcd, region_floor=0.055)
    assert float(observation_batch(raised, np.zeros((3, 8), np.float32))["region_floor"][0]) == pytest.approx(0.055)
    small = observation_batch(obs, np.zeros((3, 8), np.float32), image_size=(2, 2))
    assert small["rgb"].shape == (1, 2, 3, 2, 2) and small["pcd"].shape == (1, 2, 3, 2, 2)
    with pytest.raises(ValueError, match=r"\(ncam, 3, H, W\)"):
        observation_batch(Observation(pose=_pose(0), instruction="i", task="t", rgb=rgb[0], pcd=pcd[0]),
                          np.zeros((3, 8), np.float32))


def test_the_shared_loop_stops_on_success_on_a_final_step_and_at_the_limit():
    def policy():
        loop = ClosedLoop(PlanRecorder(horizon=3), nhist=1, horizon=3)
        loop.reset()
        return loop

    def step_until(n, outcome):
        count = {"n": 0}

        def step(pose, images):
            count["n"] += 1
            return outcome if count["n"] == n else StepOutcome(_obs(float(pose[0]), images=images))
        return step

    assert run_closed_loop(policy(), step_until(4, StepOutcome(None, success=True)), _obs(0.0), max_steps=10) \
        .__dict__ == {"success": True, "steps": 4, "reason": "success"}
    result = run_closed_loop(policy(), step_until(2, StepOutcome(None, done=True, reason="terminated")), _obs(0.0),
                             max_steps=10)
    assert (result.success, result.steps, result.reason) == (False, 2, "terminated")
    result = run_closed_loop(policy(), step_until(99, None), _obs(0.0), max_steps=7)
    assert (result.success, result.steps, result.reason) == (False, 7, "max_steps")
    with pytest.raises(ValueError, match="must return the next observation"):
        run_closed_loop(policy(), lambda pose, images: StepOutcome(None), _obs(0.0), max_steps=3)


def test_patchalign_policy_select_action_is_its_plan_executed_in_receding_horizon(one_torch_thread):
    from patchalign.policy.modeling import PatchAlignPolicy

    cfg = tiny_config(horizon=4)
    torch.manual_seed(0)
    policy = PatchAlignPolicy(cfg).eval()
    batch = make_batch(cfg, 1, seed=2, with_action=False)
    # An episode's first plan sees the current pose repeated (the history is padded with it).
    batch["gripper_history"][:] = batch["gripper_history"][:, -1:]
    expected = policy.predict_action(batch, generator=torch.Generator().manual_seed(7))[0].double().numpy()
    expected[:, 3:7] /= np.linalg.norm(expected[:, 3:7], axis=1, keepdims=True)
    pose = batch["gripper_history"][0, -1].numpy()
    obs = Observation(pose=pose, instruction=batch["instruction"][0], task="t", rgb=batch["rgb"][0].numpy(),
                      pcd=batch["pcd"][0].numpy())

    policy.reset(replan_every=3, generator=torch.Generator().manual_seed(7))
    got = [policy.select_action(obs)]
    assert not policy.needs_images
    got += [policy.select_action(Observation(pose=pose, instruction=obs.instruction, task="t")) for _ in range(2)]
    assert policy.needs_images
    np.testing.assert_allclose(np.stack(got), expected[:3], atol=1e-5)
    # images of another size are resized to the policy's
    up = lambda a: a.repeat(2, axis=-1).repeat(2, axis=-2)  # noqa: E731
    big = Observation(pose=pose, instruction="x", task="t", rgb=up(obs.rgb), pcd=up(obs.pcd))
    assert policy.select_action(big).shape == (8,)
    assert "_closed_loop" not in policy.state_dict()


def test_a_checkpoint_evaluated_with_ddpm_runs_the_full_chain(tmp_path, one_torch_thread):
    from patchalign.envs.predictors import CheckpointPredictor
    from patchalign.policy.modeling import PatchAlignPolicy

    PatchAlignPolicy(tiny_config(sampler="ddim", num_inference_steps=3)).save_pretrained(tmp_path / "p")
    policy = CheckpointPredictor(str(tmp_path / "p"), sampler="ddpm").policy
    assert policy.config.sampler == "ddpm" and policy.config.inference_steps == policy.config.num_train_timesteps


class StatelessPlanner:
    """``batch -> (B, L, 8)``: each sample's plan depends on its own current pose only (x + 1, x + 2,
    ...), so a batched prediction must equal the per-episode ones; records the batch sizes."""

    def __init__(self, horizon: int) -> None:
        self.horizon, self.sizes = horizon, []

    def __call__(self, batch):
        current = batch["gripper_history"][:, -1, 0].numpy()
        self.sizes.append(len(current))
        return np.stack([np.stack([_pose(float(x) + i + 1) for i in range(self.horizon)]) for x in current])


def _episode(goal: float, end_after: int | None = None):
    """A 1-D world: the pose moves to the commanded x; success once x >= goal; 'terminated'
    after ``end_after`` steps."""
    state = {"n": 0}

    def step(pose, images):
        state["n"] += 1
        if float(pose[0]) >= goal:
            return StepOutcome(None, success=True)
        if end_after is not None and state["n"] >= end_after:
            return StepOutcome(None, done=True, reason="terminated")
        return StepOutcome(_obs(float(pose[0]), images=images))
    return step


def test_episodes_in_lockstep_give_the_sequential_outcomes_with_shared_plans():
    from patchalign.envs.runner import run_closed_loop_batch

    goals, ends, starts = [3.0, 40.0, 19.0, 1e9], [None, 5, None, None], [0.0, -30.0, 10.0, 2.0]
    sequential = []
    for goal, end, start in zip(goals, ends, starts):
        loop = ClosedLoop(StatelessPlanner(4), nhist=2, horizon=4, replan_every=2)
        loop.reset()
        sequential.append(run_closed_loop(loop, _episode(goal, end), _obs(start), max_steps=12))
    planner = StatelessPlanner(4)
    loops = [ClosedLoop(planner, nhist=2, horizon=4, replan_every=2) for _ in goals]
    for loop in loops:
        loop.reset()
    batched = run_closed_loop_batch(loops, [_episode(g, e) for g, e in zip(goals, ends)], [_obs(x) for x in starts],
                                    planner, max_steps=12)
    assert [r.__dict__ for r in batched] == [r.__dict__ for r in sequential]
    assert [r.reason for r in batched] == ["success", "terminated", "success", "max_steps"]
    # one call per planning step, for the episodes still running: 4, then fewer as they end
    assert planner.sizes[0] == 4 and planner.sizes == sorted(planner.sizes, reverse=True) and planner.sizes[-1] == 1
    assert sum(planner.sizes) == sum(loop.predictions for loop in loops)


def test_the_lockstep_runner_refuses_mismatched_inputs_and_a_wrong_batch_answer():
    from patchalign.envs.runner import run_closed_loop_batch

    loops = [ClosedLoop(StatelessPlanner(3), nhist=1, horizon=3) for _ in range(2)]
    with pytest.raises(ValueError, match="one policy, step function and first observation per episode"):
        run_closed_loop_batch(loops, [_episode(5.0)], [_obs(0.0)] * 2, StatelessPlanner(3), max_steps=5)
    one_plan = lambda batch: np.stack([_pose(1.0)] * 3)[None]  # noqa: E731 - always (1, L, 8)
    with pytest.raises(ValueError, match=r"must return \(2, L, 8\)"):
        run_closed_loop_batch(loops, [_episode(5.0), _episode(5.0)], [_obs(0.0)] * 2, one_plan, max_steps=5)


def test_observe_accept_next_is_select_action():
    a, b = ClosedLoop(PlanRecorder(4), nhist=2, horizon=4, replan_every=3), ClosedLoop(PlanRecorder(4), nhist=2,
                                                                                        horizon=4, replan_every=3)
    a.reset(), b.reset()
    for x in range(8):
        want = a.select_action(_obs(float(x)))
        batch = b.observe(_obs(float(x)))
        if batch is not None:
            from patchalign.policy.closed_loop import checked_prediction

            b.accept_plan(checked_prediction(b.predictor, batch, horizon=4))
        np.testing.assert_array_equal(b.next_pose(), want)
    with pytest.raises(RuntimeError, match="still has poses queued"):
        b.accept_plan(np.stack([_pose(0.0)] * 4))
