"""The CALVIN experts, the collector and the ceiling against a kinematic stand-in of calvin_env.

The stand-in (tests/calvin_kinematic.py) only lets a drawer open when the fingertips pull from
behind its handle bar, a block lift when the fingers close across its short side at its
height, etc., so an expert with a wrong grasp point, orientation or contact fails here.
test_calvin_real.py runs the same code in the real simulator.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from calvin_kinematic import KinematicCalvin, KinematicOracle, start_state
from patchalign.envs.calvin import scene as scene_module
from patchalign.envs.calvin.collect import CalvinCollectConfig, collect_calvin, run_subtask
from patchalign.envs.calvin.experts import EXPERT_TASKS, expert_family, grasp_yaw, make_expert
from patchalign.envs.calvin.scene import BlockPose, SceneState, down_orientation, finger_axis, quat_rotate
from patchalign.envs.calvin.starts import CollectionStart, collection_starts, condition_key, vary_scene

ON_SLIDER = {"red": (-0.241, 0.092, 0.461, 1.6), "blue": (0.23, -0.12, 0.46, 1.4), "pink": (0.05, -0.12, 0.46, 1.5)}


def run(task, state, max_steps=360):
    sim, oracle = KinematicCalvin(), KinematicOracle()
    sim.reset(state)
    return run_subtask(sim, oracle, task, max_steps), sim


# ------------------------------------------------------------------- experts
@pytest.mark.parametrize("task, state", [
    ("open_drawer", start_state(drawer=0.0)),
    ("close_drawer", start_state(drawer=0.22)),
    ("move_slider_left", start_state(slider=0.0)),
    ("move_slider_right", start_state(slider=0.28)),
    ("lift_red_block_table", start_state()),
    ("lift_blue_block_table", start_state()),
    ("lift_red_block_slider", start_state(blocks=ON_SLIDER)),
    ("push_red_block_left", start_state()),
    ("push_blue_block_right", start_state()),
    ("rotate_red_block_right", start_state()),
    ("rotate_blue_block_left", start_state()),
])
def test_each_expert_family_solves_its_task_in_the_stand_in(task, state):
    outcome, sim = run(task, state)
    assert outcome.success_step is not None, (task, outcome)
    assert outcome.success_step < 200


def test_stack_after_a_lift():
    sim, oracle = KinematicCalvin(), KinematicOracle()
    sim.reset(start_state())
    assert run_subtask(sim, oracle, "lift_red_block_table", 360).success_step is not None
    stacked = run_subtask(sim, oracle, "stack_block", 360)
    assert stacked.success_step is not None
    assert sim.state.on["red"] == "blue" and sim.state.held is None
    # Without a block in the hand the stacking expert gives up, saying why.
    sim.reset(start_state())
    assert "needs a block in the hand" in run_subtask(sim, oracle, "stack_block", 50).failure


def test_a_wrong_handle_point_fails_in_the_stand_in(monkeypatch):
    """The stand-in's drawer does not open for an expert aiming at the wrong place: move the
    handle point 3 cm toward the robot (the bar's front) and the hook lands on top of the bar."""
    monkeypatch.setattr(KinematicCalvin, "scene", _shifted_handles(KinematicCalvin.scene, np.array([0.0, -0.03, 0.0])))
    outcome, sim = run("open_drawer", start_state(drawer=0.0), max_steps=200)
    assert outcome.success_step is None and sim.state.drawer < 0.01


def _shifted_handles(scene_method, shift):
    def scene(self):
        state = scene_method(self)
        return SceneState(**{**state.__dict__, "handles": {k: v + shift for k, v in state.handles.items()}})
    return scene


def test_a_grasp_along_the_long_side_fails_in_the_stand_in(monkeypatch):
    """Fingers that close along the red block's long side do not hold it in the stand-in."""
    import patchalign.envs.calvin.experts as experts

    monkeypatch.setattr(experts, "grasp_yaw", lambda scene, colour, reference=np.pi / 2: scene.blocks[colour].yaw + np.pi / 2)
    outcome, _ = run("lift_red_block_table", start_state(), max_steps=150)
    assert outcome.success_step is None


def test_grasp_yaw_closes_the_fingers_across_the_short_side():
    rng = np.random.default_rng(0)
    for _ in range(50):
        theta = rng.uniform(-np.pi, np.pi)
        block = BlockPose(np.zeros(3), np.array([0.0, 0.0, np.sin(theta / 2), np.cos(theta / 2)]))
        state = SceneState(np.zeros(3), down_orientation(np.pi / 2), 0.0, 0.08, 0.0, 1, {"red": block, "blue": block})
        for colour in ("red", "blue"):
            yaw = grasp_yaw(state, colour)
            short = quat_rotate(block.orientation, (0.0, 1.0, 0.0))
            long = quat_rotate(block.orientation, (1.0, 0.0, 0.0))
            fingers = finger_axis(down_orientation(yaw))
            across = abs(np.dot(fingers, short)) if colour == "red" else max(abs(np.dot(fingers, short)), abs(np.dot(fingers, long)))
            assert across > 1 - 1e-9
            # The nearest such yaw to CALVIN's home yaw: within a quarter turn (an eighth for the cube).
            assert abs(yaw - np.pi / 2) <= (np.pi / 2 if colour == "red" else np.pi / 4) + 1e-9


def test_every_expert_task_has_a_family_and_unknown_tasks_are_refused():
    families = {expert_family(t) for t in EXPERT_TASKS}
    assert families == {"LiftExpert", "RotateExpert", "PushExpert", "DrawerExpert", "SliderExpert", "StackExpert"}
    with pytest.raises(ValueError, match="no scripted expert for CALVIN task 'turn_on_led'"):
        make_expert("turn_on_led", KinematicCalvin().reset(start_state()) and None)


def test_handle_points_come_from_the_links_frames():
    # The drawer link is rotated 90 deg about x; at joint 0 its frame is at (0.18, 0, 0.32).
    half = np.sqrt(0.5)
    drawer = np.array([0.18, 0.0, 0.32]) + quat_rotate(np.array([half, 0, 0, half]), scene_module.HANDLE_IN_LINK["drawer"])
    np.testing.assert_allclose(drawer, [0.18, -0.25, 0.36], atol=1e-9)
    slider = np.array([-0.1, 0.075, 0.5353]) + quat_rotate(np.array([0.5, 0, 0, np.sqrt(0.75)]),
                                                           scene_module.HANDLE_IN_LINK["slider"])
    np.testing.assert_allclose(slider, [0.04, -0.02, 0.515], atol=1e-3)


# ------------------------------------------------------------------- starts
def _sequences():
    base = {"led": 0, "lightbulb": 0, "grasped": 0}
    conds = [{**base, "slider": s, "drawer": d, "red_block": "table", "blue_block": "table", "pink_block": "slider_left"}
             for s in ("left", "right") for d in ("open", "closed")]
    # Conditions 0 and 1 start evaluation sequences of open_drawer / close_drawer.
    return [(conds[0], ("close_drawer",)), (conds[1], ("open_drawer",)), (conds[2], ("turn_on_led",)),
            (conds[3], ("turn_on_led",))]


def _precondition(task, cond):
    if task == "open_drawer":
        return [()] if cond["drawer"] == "closed" else []
    return [("lift_red_block_table",)] if task == "stack_block" else []


def _state_of(cond):
    s = start_state(drawer=0.22 if cond["drawer"] == "open" else 0.0)
    return s.robot_obs, s.scene_obs


def test_collection_starts_never_use_an_evaluation_condition_and_are_deterministic():
    sequences = _sequences()
    from patchalign.envs.calvin.evaluate import calvin_trial_conditions

    trials = calvin_trial_conditions(["open_drawer"], 25, sequences=sequences)["open_drawer"]
    reserved = {condition_key(c) for c, _ in trials}
    starts = list(collection_starts("open_drawer", seed=3, sequences=sequences, reserved=reserved,
                                    precondition=_precondition, state_of=_state_of, max_variants=3))
    assert starts and not {condition_key(s.condition) for s in starts} & reserved
    assert {condition_key(s.condition) for s in starts} == {condition_key(sequences[3][0])}  # the only closed-drawer one left
    again = list(collection_starts("open_drawer", seed=3, sequences=sequences, reserved=reserved,
                                   precondition=_precondition, state_of=_state_of, max_variants=3))
    assert [s.key for s in starts] == [s.key for s in again] and len({s.key for s in starts}) == 3
    # Variant 0 is CALVIN's own state; later ones redraw the yaws in CALVIN's range only.
    np.testing.assert_array_equal(starts[0].state.scene_obs, _state_of(starts[0].condition)[1])
    for s in starts[1:]:
        diff = np.flatnonzero(~np.isclose(s.state.scene_obs, starts[0].state.scene_obs))
        assert set(diff) <= {6, 7, 12, 13, 11, 17, 23}
        assert all(np.pi / 2 - np.pi / 8 <= s.state.scene_obs[i] <= np.pi / 2 + np.pi / 8 for i in (11, 17, 23))
    with pytest.raises(ValueError, match="reserved for evaluation"):
        next(collection_starts("open_drawer", sequences=sequences[:2], reserved=reserved, precondition=_precondition,
                               state_of=_state_of))


def test_vary_scene_swaps_only_the_two_table_blocks():
    cond = {"red_block": "table", "blue_block": "table", "pink_block": "slider_left"}
    scene = start_state().scene_obs
    swapped = [vary_scene(scene, cond, np.random.default_rng(i)) for i in range(20)]
    assert any(np.allclose(s[6:8], scene[12:14]) and np.allclose(s[12:14], scene[6:8]) for s in swapped)
    assert all(np.allclose(s[18:21], scene[18:21]) for s in swapped)  # the slider block stays


# ------------------------------------------------------------------ collector
def _starts(task):
    layouts = [dict(red=(0.05, -0.12, 0.46, y1), blue=(0.23, -0.12, 0.46, y2), pink=(0.07, 0.092, 0.461, 1.5))
               for y1, y2 in ((1.7, 1.4), (1.5, 1.6), (1.3, 1.8), (1.9, 1.5))]
    for i, layout in enumerate(layouts):
        state = start_state(drawer=0.0, blocks=layout)
        setup = ("lift_red_block_table",) if task == "stack_block" else ()
        yield CollectionStart(task, {"id": i}, 0, setup, state.__class__(state.robot_obs, state.scene_obs, setup), 1000 + i)


INSTRUCTIONS = {"open_drawer": ["pull the handle to open the drawer"], "stack_block": ["stack the grasped block"],
                "push_red_block_left": ["push the red block to the left", "slide the red block left"]}


def test_collector_writes_converter_layout_episodes_and_resumes(tmp_path):
    sim, oracle = KinematicCalvin(), KinematicOracle()
    config = CalvinCollectConfig(tasks=("open drawer", "stack_block"), demos=2, max_attempts_per_demo=2)
    reports = collect_calvin(config, tmp_path / "store", sim=sim, oracle=oracle, starts=_starts,
                             instructions=INSTRUCTIONS, progress=False)
    assert [(r.task, r.demos, r.new, r.failures, r.complete) for r in reports] == [
        ("open_drawer", 2, 2, 0, True), ("stack_block", 2, 2, 0, True)]
    from patchalign.data import EpisodeStore

    store = EpisodeStore.open(tmp_path / "store")
    assert len(store) == 4 and store.metadata["tasks"] == {"open_drawer": "open drawer", "stack_block": "stack block"}
    ep = store[0]
    assert ep.cameras == ["static"] and ep.rgb.shape[1:] == (1, 3, 20, 24) and ep.rgb.dtype == np.uint8
    np.testing.assert_allclose(ep.action[:-1], ep.proprio[1:])
    closes = np.flatnonzero(np.diff(ep.proprio[:, 7]) != 0) + 1
    np.testing.assert_array_equal(ep.keyframes, np.union1d(closes, [ep.num_frames - 1]))
    assert ep.instruction == "pull the handle to open the drawer" and ep.meta["initial_scene_obs"][1] == 0.0
    # A stacking demo starts after the (unrecorded) lift: the block is in the hand at frame 0.
    stack = store[2]
    assert stack.task == "stack_block" and stack.meta["setup"] == ["lift_red_block_table"]
    assert stack.proprio[0, 7] == 0.0 and stack.meta["initial_scene_obs"][8] > 0.5
    # Re-running does nothing new.
    again = collect_calvin(config, tmp_path / "store", sim=KinematicCalvin(), oracle=oracle, starts=_starts,
                           instructions=INSTRUCTIONS, progress=False)
    assert [(r.demos, r.new) for r in again] == [(2, 0), (2, 0)] and len(EpisodeStore.open(tmp_path / "store")) == 4
    # Other settings on the same store are refused.
    with pytest.raises(ValueError, match="other settings"):
        collect_calvin(CalvinCollectConfig(tasks=("open_drawer",), max_steps=100), tmp_path / "store", sim=sim,
                       oracle=oracle, starts=_starts, instructions=INSTRUCTIONS, progress=False)


def test_an_interrupted_collection_leaves_no_half_episode_and_resumes(tmp_path):
    from patchalign.data import EpisodeStore

    config = CalvinCollectConfig(tasks=("open_drawer",), demos=3)
    _, probe = run("open_drawer", next(_starts("open_drawer")).state)
    demo_steps = probe.steps + 6  # one demo: to the success, then 5 more frames
    with pytest.raises(KeyboardInterrupt):
        # Interrupted half-way through the second demo.
        collect_calvin(config, tmp_path / "store", sim=KinematicCalvin(fail_after_steps=demo_steps * 3 // 2), oracle=KinematicOracle(),
                       starts=_starts, instructions=INSTRUCTIONS, progress=False)
    store = EpisodeStore.open(tmp_path / "store")
    assert len(store) == 1 and not list((tmp_path / "store").glob("episodes/.tmp*"))
    reports = collect_calvin(config, tmp_path / "store", sim=KinematicCalvin(), oracle=KinematicOracle(),
                             starts=_starts, instructions=INSTRUCTIONS, progress=False)
    assert (reports[0].demos, reports[0].new) == (3, 2)
    assert sorted(EpisodeStore.open(tmp_path / "store")[i].seed for i in range(3)) == [1000, 1001, 1002]


def test_expert_failures_are_counted_remembered_and_skipped(tmp_path):
    """A start whose red block stands on the shelf cannot be pushed on the table: the expert
    times out there, the report counts it, and a re-run skips it as a known failure."""
    def starts(task):
        bad = start_state(blocks={"red": (0.07, 0.092, 0.461, 1.5), "blue": (0.23, -0.12, 0.46, 1.4),
                                  "pink": (-0.24, 0.092, 0.461, 1.5)})
        yield CollectionStart(task, {"id": "bad"}, 0, (), bad, 7)
        yield from _starts(task)

    config = CalvinCollectConfig(tasks=("push_red_block_left",), demos=2, max_steps=120)
    first = collect_calvin(config, tmp_path / "store", sim=KinematicCalvin(), oracle=KinematicOracle(),
                           starts=starts, instructions=INSTRUCTIONS, progress=False)[0]
    assert (first.demos, first.failures, first.failure_reasons) == (2, 1, {"timeout": 1})
    from patchalign.data import EpisodeStore

    assert EpisodeStore.open(tmp_path / "store").metadata["calvin_failed_collect_starts"] == {
        "push_red_block_left@max_steps=120": {"7": "timeout"}}
    second = collect_calvin(config, tmp_path / "store", sim=KinematicCalvin(), oracle=KinematicOracle(),
                            starts=starts, instructions=INSTRUCTIONS, progress=False)[0]
    assert (second.failures, second.known_failures, second.new) == (0, 1, 0)
    json.dumps(second.to_dict())


def test_scripted_and_converted_episodes_have_the_same_layout(tmp_path):
    """Training cannot tell them apart: the same arrays, dtypes, per-frame shapes, cameras and
    camera model, and the same samples through the calvin_cpu preset's sampler."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parent))
    from test_calvin_readers import write_calvin_split

    from patchalign.data import EpisodeStore
    from patchalign.data.sampler import EpisodeDataset
    from patchalign.envs.calvin.format import convert_calvin
    from patchalign.train.config import load_preset
    from patchalign.train.feature_cache import sampler_config_for

    write_calvin_split(tmp_path / "raw")
    convert_calvin(tmp_path / "raw", tmp_path / "converted", tasks=["open drawer"], demos_per_task=1)
    collect_calvin(CalvinCollectConfig(tasks=("open_drawer",), demos=1), tmp_path / "scripted", sim=KinematicCalvin(),
                   oracle=KinematicOracle(), starts=_starts, instructions=INSTRUCTIONS, progress=False)
    converted, scripted = EpisodeStore.open(tmp_path / "converted")[0], EpisodeStore.open(tmp_path / "scripted")[0]
    for name in ("rgb", "pcd", "proprio", "action", "intrinsics", "extrinsics", "depth", "env_action", "keyframes"):
        a, b = getattr(converted, name), getattr(scripted, name)
        assert a.dtype == b.dtype and a.shape[1:] == b.shape[1:], name
    assert converted.cameras == scripted.cameras
    np.testing.assert_allclose(converted.intrinsics, scripted.intrinsics)
    np.testing.assert_allclose(converted.extrinsics[0], scripted.extrinsics[0])
    consumed = {"initial_robot_obs", "initial_scene_obs", "paper_label", "camera_source", "env_action_layout", "source", "split"}
    assert consumed <= set(converted.meta) and consumed <= set(scripted.meta)
    sampler = sampler_config_for(load_preset("calvin_cpu"))
    samples = [EpisodeDataset(EpisodeStore.open(tmp_path / p), sampler)[0] for p in ("converted", "scripted")]
    assert samples[0].keys() == samples[1].keys()
    for key, value in samples[0].items():
        if hasattr(value, "shape"):
            assert value.shape == samples[1][key].shape and value.dtype == samples[1][key].dtype, key


# -------------------------------------------------------------------- ceiling
def test_the_ceiling_returns_the_samplers_target_of_the_branched_expert_and_restores_the_sim():
    from patchalign.data.sampler import SamplerConfig, trajectory_mode_target
    from patchalign.envs.calvin.format import robot_obs_to_pose
    from patchalign.envs.calvin.oracle import CalvinExpertOracle
    from patchalign.envs.keyframes import discover_keyframes

    for to_keyframe in (True, False):
        sampler = SamplerConfig(mode="trajectory", horizon=6, trajectory_to_keyframe=to_keyframe)
        sim, oracle = KinematicCalvin(), KinematicOracle()
        obs = sim.reset(start_state())
        ceiling = CalvinExpertOracle(sampler)
        ceiling.bind_subtask(sim, oracle, "lift_red_block_table", sim.get_info())
        before = sim.scene()
        pose = robot_obs_to_pose(obs["robot_obs"])
        plan = ceiling({"gripper_history": pose[None, None]})
        after = sim.scene()
        np.testing.assert_array_equal(before.tcp_position, after.tcp_position)
        assert before.gripper_command == after.gripper_command
        # The same as the expert's recorded run cut by the sampler's rule.
        expert = make_expert("lift_red_block_table", before)
        poses = [pose]
        while True:
            obs, _ = sim.step(expert.act(sim.scene()).calvin_action(), render=False)
            poses.append(robot_obs_to_pose(obs["robot_obs"]))
            if (to_keyframe and poses[-1][7] != poses[-2][7]) or (not to_keyframe and len(poses) > 6):
                break
        window = np.stack(poses)
        low = {"proprio": window, "action": np.concatenate([window[1:], window[-1:]])}
        want = trajectory_mode_target(low, discover_keyframes(window[:, 7]), 0, sampler)
        np.testing.assert_allclose(plan[0], want, atol=1e-6)


@pytest.mark.parametrize("preset", ["calvin", "calvin_cpu"])
def test_the_ceiling_solves_the_stand_in_through_the_evaluation(preset):
    from patchalign.envs.calvin.evaluate import CalvinEvalConfig, evaluate_calvin
    from patchalign.envs.calvin.oracle import CalvinExpertOracle
    from patchalign.train.config import load_preset
    from patchalign.train.feature_cache import sampler_config_for

    tasks = ("open_drawer", "lift_red_block_table", "push_red_block_left", "stack_block")
    states = {t: [start_state()] for t in tasks}
    states["stack_block"] = [start_state().__class__(start_state().robot_obs, start_state().scene_obs,
                                                      ("lift_red_block_table",))]
    config = CalvinEvalConfig(tasks=tasks, trials_per_task=2, instructions={t: t for t in tasks})
    sim = KinematicCalvin()
    results = evaluate_calvin(CalvinExpertOracle(sampler_config_for(load_preset(preset))), config,
                              initial_states=states, env_factory=lambda c: sim, oracle_factory=lambda c: KinematicOracle())
    assert {t: v["successes"] for t, v in results["tasks"].items()} == {t: [1.0] for t in tasks}
    assert sim.renders < sim.steps  # images only for the observations a plan reads
    # Every trial's trace says what the oracle saw: the object held and moved past its rule.
    records = {t: v["runs"][0]["diagnostics"] for t, v in results["tasks"].items()}
    assert all(r["phase"] == "success" and r["subtask"] == t for t, rs in records.items() for r in rs)
    assert all(r["held"] for r in records["lift_red_block_table"])
    assert min(r["progress"] for r in records["open_drawer"]) >= 12.0  # cm of drawer travel
    assert min(r["progress"] for r in records["lift_red_block_table"]) >= 5.0  # cm of rise
    assert min(r["progress"] for r in records["push_red_block_left"]) >= 10.0  # cm along -x
    assert all(r["final_progress"] == 1.0 for r in records["stack_block"])  # resting on a block


def _hold_still(batch):
    """A policy that commands the gripper's current pose, again and again."""
    return batch["gripper_history"][:, -1:].repeat(1, 4, 1)


def test_failed_trials_are_traced_to_the_phase_they_stopped_in(tmp_path):
    """Holding still never reaches anything: every task's trials end in "approach" with the
    start's distance as the closest, nothing moved; stack_block's are lost in its setup lift;
    the report counts them by phase."""
    from patchalign.envs.calvin.evaluate import CalvinEvalConfig, evaluate_calvin
    from patchalign.envs.calvin.trace import PHASES
    from patchalign.envs.report import write_report

    tasks = ("open_drawer", "move_slider_left", "rotate_red_block_left", "stack_block")
    state = start_state()
    states = {t: [state] for t in tasks}
    states["stack_block"] = [state.__class__(state.robot_obs, state.scene_obs, ("lift_red_block_table",))]
    config = CalvinEvalConfig(tasks=tasks, trials_per_task=2, max_steps=30, instructions={t: t for t in (*tasks, "lift_red_block_table")})
    sim = KinematicCalvin()
    sim.reset(state)
    start = sim.scene()
    results = evaluate_calvin(_hold_still, config, initial_states=states, env_factory=lambda c: sim,
                              oracle_factory=lambda c: KinematicOracle())
    assert results["meta"]["phases"] == list(PHASES)
    records = {t: v["runs"][0]["diagnostics"] for t, v in results["tasks"].items()}
    want_distance = {"open_drawer": start.handles["drawer"], "move_slider_left": start.handles["slider"],
                     "rotate_red_block_left": start.blocks["red"].position}
    for task, target in want_distance.items():
        distance = 100 * float(np.linalg.norm(start.tcp_position - target))
        assert distance > 5.0
        for record in records[task]:
            assert (record["phase"], record["subtask"], record["held"], record["steps"]) == ("approach", task, False, 30)
            assert record["closest_cm"] == pytest.approx(distance, abs=0.05)
            assert abs(record["progress"]) < 0.01
    for record in records["stack_block"]:
        assert (record["phase"], record["subtask"], record["setup_phase"]) == ("setup", "lift_red_block_table", "approach")
    assert results["tasks"]["stack_block"]["setup_failures"] == [2]
    write_report(results, tmp_path, title="hold still")
    table = (tmp_path / "results.md").read_text().split("Failed episodes by the phase they ended in:")[1]
    assert "| task | failed | setup | approach | grasp | contact | move | release |" in table
    assert "| open_drawer | 2 | 0 | 2 | 0 | 0 | 0 | 0 |" in table
    assert "| stack_block | 2 | 2 | 0 | 0 | 0 | 0 | 0 |" in table
