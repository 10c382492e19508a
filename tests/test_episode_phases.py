"""The phases of a Meta-World episode, read from hand-made state traces with known answers
(envs/metaworld/phases.py), and against Meta-World's own success on expert episodes."""

import math

import numpy as np
import pytest

from patchalign.envs.metaworld.phases import (
    MOVE_THRESHOLD,
    PHASE_RULES,
    PLACE_MARGIN,
    PhaseRule,
    PhaseTracker,
    StepState,
    count_endings,
    ending_phase,
    phase_rule,
    tracker_for,
)

GOAL = (0.0, 0.9, 0.0)


def state(hand, obj, *, goal=GOAL, openness=1.0, info=None, second=(0.0, 0.0, 0.0)):
    return StepState(hand=np.array(hand, float), obj=np.array(obj, float), second=np.array(second, float),
                     goal=np.array(goal, float), openness=openness, info=info or {})


def run(rule, start, steps, *, success=False, name="test"):
    tracker = PhaseTracker(rule, name=name)
    tracker.start(start)
    for i, s in enumerate(steps):
        tracker.update(i, s)
    return tracker.summary(success=success)


# ------------------------------------------------------------------ push family (soccer's rule)
SOCCER = PHASE_RULES["soccer-v3"]  # near 5 cm, success within 7 cm of the goal
BALL = (0.0, 0.70, 0.03)
PUSH_START = state((0.0, 0.6, 0.2), BALL, info={})
PUSH_STEPS = [
    state((0.0, 0.6, 0.1), BALL, info={"obj_to_target": 0.20}),                     # 0: far from the ball
    state((0.0, 0.66, 0.03), BALL, info={"obj_to_target": 0.20}),                   # 1: 4 cm: near
    state((0.0, 0.68, 0.03), (0.0, 0.715, 0.03), info={"obj_to_target": 0.185}),    # 2: moved 1.5 cm
    state((0.0, 0.77, 0.03), (0.0, 0.81, 0.03), info={"obj_to_target": 0.09}),      # 3: within 7 + 3 cm
    state((0.0, 0.80, 0.03), (0.0, 0.84, 0.03), info={"obj_to_target": 0.06}),      # 4: within 7 cm
]


@pytest.mark.parametrize("steps, expected", [(1, "approach"), (2, "grasp"), (3, "transport"), (4, "place")])
def test_a_push_episode_ends_in_the_furthest_phase_it_reached(steps, expected):
    record = run(SOCCER, PUSH_START, PUSH_STEPS[:steps])
    assert record["phase"] == expected
    firsts = [record[k] for k in ("near_step", "grasp_step", "close_step")]
    assert firsts == [1, 2, 3][: steps - 1] + [None] * (4 - steps)


def test_a_push_episode_records_its_milestones_and_distances():
    record = run(SOCCER, PUSH_START, PUSH_STEPS, success=True)
    assert record["phase"] == "success" and record["family"] == "push" and record["held_at_end"] is None
    assert (record["near_step"], record["grasp_step"], record["close_step"], record["within_tolerance_step"]) == (1, 2, 3, 4)
    assert record["min_object_to_goal"] == 0.06 and record["min_object_to_goal_step"] == 4
    assert record["final_object_to_goal"] == 0.06 and record["goal_distance"] == "info"
    assert record["final_hand_to_object"] == pytest.approx(0.04, abs=1e-4)
    assert record["min_hand_to_object"] == pytest.approx(0.035, abs=1e-4)
    assert record["final_hand"] == [0.0, 0.8, 0.03] and record["final_object"] == [0.0, 0.84, 0.03]
    assert record["final_goal"] == list(GOAL) and record["gripper_closed_step"] is None


def test_a_push_counts_the_object_moved_in_the_table_plane_only():
    """A ball that settles or bounces in z has not been pushed; one moved just under the
    threshold has not either."""
    bounce = state((0.0, 0.6, 0.1), (0.0, 0.70, 0.08), info={"obj_to_target": 0.2})
    nudge = state((0.0, 0.6, 0.1), (0.0, 0.70 + 0.9 * MOVE_THRESHOLD, 0.03), info={"obj_to_target": 0.2})
    assert run(SOCCER, PUSH_START, [bounce, nudge])["grasp_step"] is None
    pushed = state((0.0, 0.6, 0.1), (0.0, 0.70 + 1.1 * MOVE_THRESHOLD, 0.03), info={"obj_to_target": 0.2})
    record = run(SOCCER, PUSH_START, [bounce, pushed])
    # Moved without the hand near it (the arm knocked it): transport, though never near.
    assert record["grasp_step"] == 1 and record["near_step"] is None and record["phase"] == "transport"


def test_the_last_centimetres_are_the_tolerance_plus_the_margin():
    edge = SOCCER.tolerance + PLACE_MARGIN
    just_out = state((0.0, 0.6, 0.1), BALL, info={"obj_to_target": edge + 1e-3})
    just_in = state((0.0, 0.6, 0.1), BALL, info={"obj_to_target": edge - 1e-3})
    assert run(SOCCER, PUSH_START, [just_out])["close_step"] is None
    assert run(SOCCER, PUSH_START, [just_out, just_in])["close_step"] == 1


# ------------------------------------------------------------------ grasp family (basketball's rule)
BASKETBALL = PHASE_RULES["basketball-v3"]  # near 5 cm, held = closed and lifted 3 cm
BALL_ON_TABLE = (0.1, 0.65, 0.03)


def test_held_means_near_closed_and_lifted_by_the_rules_lift():
    start = state((0.0, 0.6, 0.15), BALL_ON_TABLE)
    near_open = state((0.1, 0.65, 0.05), BALL_ON_TABLE)                         # 0: 2 cm above: near
    lifted_open = state((0.1, 0.65, 0.09), (0.1, 0.65, 0.07))                  # 1: tossed up, gripper open
    closed_low = state((0.1, 0.65, 0.05), (0.1, 0.65, 0.05), openness=0.4)      # 2: closed, lifted 2 cm < 3
    held = state((0.1, 0.65, 0.08), (0.1, 0.65, 0.07), openness=0.4)            # 3: closed, lifted 4 cm
    dropped = state((0.1, 0.65, 0.15), BALL_ON_TABLE, openness=1.0)             # 4: let go
    assert run(BASKETBALL, start, [near_open, lifted_open, closed_low])["grasp_step"] is None
    record = run(BASKETBALL, start, [near_open, lifted_open, closed_low, held])
    assert record["grasp_step"] == 3 and record["held_at_end"] is True and record["gripper_closed_step"] == 2
    assert record["phase"] == "transport"
    record = run(BASKETBALL, start, [near_open, lifted_open, closed_low, held, dropped])
    assert record["grasp_step"] == 3 and record["held_at_end"] is False and record["final_openness"] == 1.0


def test_the_lift_is_measured_from_the_height_where_the_hand_first_got_near():
    """An object that settles upwards after the reset (the hammer: 3.5 cm) before anyone
    touches it is not lifted; the reference is its height when the hand first comes near."""
    rule = PHASE_RULES["hammer-v3"]
    settled = (0.0, 0.47, 0.035)
    start = state((0.0, 0.4, 0.15), (0.0, 0.47, 0.0))
    steps = [state((0.0, 0.4, 0.15), settled),                                  # 0: settled 3.5 cm up, far
             state((0.0, 0.47, 0.06), settled, openness=0.3),                  # 1: near (2.5 cm), closed
             state((0.0, 0.47, 0.065), (0.0, 0.47, 0.05), openness=0.3)]       # 2: 1.5 cm above its rest
    assert run(rule, start, steps)["grasp_step"] is None
    steps.append(state((0.0, 0.47, 0.08), (0.0, 0.47, 0.06), openness=0.3))   # 3: 2.5 cm above it
    assert run(rule, start, steps)["grasp_step"] == 3


def test_the_hammers_goal_distance_is_the_nails():
    """hammer-v3: success is the nail driven (the second object reaches the goal); its
    info['obj_to_target'] is a constant 0 and must not be read."""
    rule = phase_rule("hammer-v3")
    nail = (0.24, 0.64, 0.11)
    goal = (0.24, 0.74, 0.11)
    start = state((0.0, 0.4, 0.15), (0.0, 0.47, 0.03), goal=goal, second=nail)
    driven = state((0.0, 0.4, 0.15), (0.0, 0.47, 0.03), goal=goal, second=(0.24, 0.735, 0.11), info={"obj_to_target": 0})
    record = run(rule, start, [driven])
    assert record["final_object_to_goal"] == pytest.approx(0.005) and record["within_tolerance_step"] == 0
    assert record["goal_distance"] == "second_object"


# ------------------------------------------------------------------ info: what exists is kept, what is missing measured
def test_a_missing_goal_distance_is_measured_from_the_state_and_said_so():
    obj = (0.0, 0.80, 0.03)
    record = run(SOCCER, PUSH_START, [state((0.0, 0.6, 0.1), obj, info={"success": 0.0})])
    assert record["final_object_to_goal"] == pytest.approx(math.dist(obj, GOAL), abs=1e-4)
    assert record["goal_distance"] == "object"


def test_unknown_or_odd_info_values_do_not_crash_and_only_numbers_are_kept():
    info = {"success": True, "obj_to_target": float("nan"), "label": "x", "vector": [1, 2], "new_term": np.float32(0.5)}
    record = run(SOCCER, PUSH_START, [state((0.0, 0.6, 0.1), BALL, info=info)])
    assert record["info_final"] == {"success": 1.0, "new_term": 0.5}
    assert record["goal_distance"] == "object"  # NaN is no distance


def test_rules_cover_the_medium_tasks_and_default_elsewhere():
    from patchalign.envs.metaworld.tasks import MEDIUM_TASKS

    assert set(PHASE_RULES) == set(MEDIUM_TASKS)
    assert not any(rule.generic for rule in PHASE_RULES.values())
    assert phase_rule("pick-place-v3").family == "grasp" and phase_rule("pick-place-v3").generic
    assert phase_rule("push-v3").family == "push" and phase_rule("push-v3").goal_distance == "info"
    assert phase_rule("door-open-v3").goal_distance == "object"  # its obj_to_target is a constant 0
    assert tracker_for("reach-v3").name == "generic" and tracker_for("soccer-v3").name == "soccer-v3"
    with pytest.raises(ValueError, match="valid v3 tasks"):
        phase_rule("soccer-v2")


@pytest.mark.parametrize("bad, match", [(dict(family="lift"), "family"), (dict(near=0.0), "near"),
                                        (dict(tolerance=2.0), "tolerance"), (dict(goal_distance="x"), "goal_distance")])
def test_bad_rules_are_refused(bad, match):
    with pytest.raises(ValueError, match=match):
        PhaseRule(**{"family": "push", "near": 0.03, "tolerance": 0.05, **bad})


def test_the_tracker_refuses_use_before_start_and_counts_endings():
    tracker = PhaseTracker(SOCCER)
    with pytest.raises(RuntimeError, match="before start"):
        tracker.update(0, PUSH_START)
    assert ending_phase(success=True, near_step=None, grasp_step=None, close_step=None) == "success"
    counts = count_endings([{"phase": "grasp"}, {"phase": "grasp"}, {"phase": "success"}, {"other": 1}])
    assert counts == {"approach": 0, "grasp": 2, "transport": 0, "place": 0, "success": 1}


# ------------------------------------------------------------------ against Meta-World itself
@pytest.mark.metaworld
@pytest.mark.slow  # the scripted expert on each of the eleven medium tasks (render-free)
def test_within_tolerance_is_metaworlds_success_on_expert_episodes():
    """On a successful expert episode of each medium task the rule's "within the success
    tolerance" is first reached at the step where Meta-World reports success (the rule reads the
    distance that success thresholds), after the object was near and held or moved."""
    pytest.importorskip("metaworld")
    from patchalign.envs.metaworld.collect import expert_action
    from patchalign.envs.metaworld.env import MetaWorldEnv
    from patchalign.envs.metaworld.seeds import episode_seed
    from patchalign.envs.metaworld.tasks import MEDIUM_TASKS, expert_policy

    for task in MEDIUM_TASKS:
        expert = expert_policy(task)
        with MetaWorldEnv(task, render=False) as env:
            for i in range(6):  # the first seed whose expert succeeds (soccer's fails some)
                env.reset(seed=episode_seed("eval", 0, i))
                tracker = tracker_for(task)
                tracker.start(StepState.from_env(env))
                success_step = None
                for t in range(env.max_steps):
                    obs, _, success, _ = env.step(expert_action(expert, env), render=False)
                    tracker.update(t, StepState.from_env(env, obs["proprio"]))
                    if success:
                        success_step = t
                        break
                if success_step is not None:
                    break
        assert success_step is not None, task
        record = tracker.summary(success=True)
        assert record["within_tolerance_step"] == success_step, (task, record)
        assert record["near_step"] is not None and record["grasp_step"] is not None, (task, record)
        assert record["near_step"] <= record["close_step"] <= success_step, (task, record)
        if PHASE_RULES[task].family == "grasp":  # held only after it was near
            assert record["grasp_step"] > record["near_step"], (task, record)
