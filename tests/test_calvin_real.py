"""The CALVIN adapter against the real simulator (calvin_env, PyBullet with EGL).

Skipped unless calvin_env and calvin_models (calvin_agent) are importable; docs/calvin.md says
how to install them on a CPU machine. They are not part of CI: run
``python -m pytest tests/test_calvin_real.py`` from that environment. CALVIN's sequence
search runs once (minutes) and is cached (``$PATCHALIGN_CACHE``).

The tests that run whole episodes are marked slow; their subprocess limits are generous
(an hour): on a 2-core machine shared with training runs a subprocess may get a fraction of a
core, and a limit is no speed check (speed is BENCHMARKS.md's).
"""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys

import numpy as np
import pytest

pytestmark = pytest.mark.skipif(
    importlib.util.find_spec("calvin_env") is None or importlib.util.find_spec("calvin_agent") is None,
    reason="needs calvin_env and calvin_models (docs/calvin.md)",
)

from patchalign.envs.calvin.format import PAPER_TASK_IDS, PAPER_TASKS  # noqa: E402
from patchalign.envs.calvin.evaluate import (  # noqa: E402
    CalvinEvalConfig,
    InitialState,
    _reset,
    initial_states_from_calvin,
    make_calvin_env,
    make_calvin_oracle,
    static_camera_of,
    write_split_config,
)


# A wall-clock limit on the subprocesses only against a hang, not a speed check (module docstring).
SUBPROCESS_LIMIT = 3600


@pytest.fixture(scope="module")
def split(tmp_path_factory):
    return write_split_config(tmp_path_factory.mktemp("calvin") / "split_D")


@pytest.fixture(scope="module")
def env(split):
    env = make_calvin_env(CalvinEvalConfig(dataset_dir=str(split)))
    yield env
    env.close()


@pytest.fixture(scope="module")
def paper_states():
    return initial_states_from_calvin(list(PAPER_TASKS), 25)


def test_the_papers_six_tasks_get_25_trial_starts_and_stack_block_a_lift_first(paper_states):
    assert set(paper_states) == {"lift_red_block_slider", "open_drawer", "move_slider_right", "stack_block",
                                 "rotate_red_block_right", "push_red_block_left"}
    for task, states in paper_states.items():
        assert len(states) == 25 if task != "lift_red_block_slider" else len(states) >= 25, (task, len(states))
        if task != "stack_block":
            assert all(s.setup == () for s in states)
    stack = paper_states["stack_block"]
    assert all(len(s.setup) == 1 and s.setup[0].startswith("lift_") for s in stack)
    # A lift the six-task policy was trained on comes first.
    assert stack[0].setup == ("lift_red_block_slider",)


def test_the_camera_model_is_pybullets_projection_to_a_tenth_of_a_pixel(env, paper_states):
    """A small visual-only sphere is rendered where our pinhole model projects its centre.

    (Ray tests against collision shapes are no reference: they differ from the visual meshes by
    millimetres.) CALVIN's own centre (W // 2) is half a pixel off on each axis.
    """
    import pybullet as p

    _reset(env, paper_states["open_drawer"][0])
    cam = env.cameras[[c.name for c in env.cameras].index("static")]
    model = static_camera_of(env, "static")
    K = model.intrinsics()
    shape = p.createVisualShape(p.GEOM_SPHERE, radius=0.02, rgbaColor=[1, 0, 0, 1], physicsClientId=env.cid)
    for centre in ([0.0, -0.1, 0.9], [-0.1, 0.0, 0.6], [0.15, -0.05, 0.75]):
        body = p.createMultiBody(baseMass=0, baseVisualShapeIndex=shape, basePosition=centre, physicsClientId=env.cid)
        _, _, _, _, seg = p.getCameraImage(cam.width, cam.height, viewMatrix=cam.viewMatrix, projectionMatrix=cam.projectionMatrix,
                                           renderer=p.ER_BULLET_HARDWARE_OPENGL, physicsClientId=env.cid)
        p.removeBody(body, physicsClientId=env.cid)
        rows, cols = np.nonzero((np.reshape(seg, (cam.height, cam.width)) & ((1 << 24) - 1)) == body)
        assert len(rows) > 30, (centre, len(rows))
        x = model.view_matrix @ np.r_[centre, 1.0]
        u, v = K[0, 0] * x[0] / -x[2] + K[0, 2], K[1, 1] * -x[1] / -x[2] + K[1, 2]
        assert abs(cols.mean() - u) < 0.2 and abs(rows.mean() - v) < 0.2, (centre, cols.mean() - u, rows.mean() - v)
        assert abs(cols.mean() - (u + 0.5)) > 0.3  # CALVIN's deproject centre


def test_reset_restores_the_gripper_command(env, paper_states):
    state = paper_states["open_drawer"][0]
    obs = _reset(env, state)
    close = (tuple(obs["robot_obs"][:3]), tuple(obs["robot_obs"][3:6]), (-1,))
    for _ in range(10):
        obs, *_ = env.step(close)
    assert obs["robot_obs"][14] == -1 and obs["robot_obs"][6] < 0.07  # closed and closing
    assert env.reset(robot_obs=state.robot_obs, scene_obs=state.scene_obs)["robot_obs"][14] == -1  # calvin_env's own reset
    assert _reset(env, state)["robot_obs"][14] == 1


def test_the_oracle_sees_nothing_when_the_robot_holds_still(env, paper_states):
    oracle = make_calvin_oracle(CalvinEvalConfig())
    state: InitialState = paper_states["open_drawer"][0]
    obs = _reset(env, state)
    start = env.get_info()
    hold = (tuple(obs["robot_obs"][:3]), tuple(obs["robot_obs"][3:6]), (1,))
    for _ in range(5):
        _, _, _, info = env.step(hold)
    assert oracle.get_task_info_for_set(start, info, {"open_drawer"}) == set()


@pytest.mark.slow
def test_cli_end_to_end_with_a_lazily_loaded_checkpoint(split, tmp_path):
    """`patchalign eval --benchmark calvin` in a fresh process: the checkpoint loads on the first
    prediction, after PyBullet's EGL plugin (this order segfaulted before patchalign.envs.gl_order)."""
    sys.path.insert(0, os.path.dirname(__file__))
    from conftest import tiny_config

    from patchalign.policy.modeling import PatchAlignPolicy

    ckpt = PatchAlignPolicy(tiny_config(horizon=10)).save_pretrained(tmp_path / "ckpt")
    instructions = tmp_path / "instructions.json"
    instructions.write_text(json.dumps({"open_drawer": "open the drawer", "stack_block": "stack the blocks",
                                        "lift_red_block_slider": "lift the red block from the slider"}))
    out = tmp_path / "eval"
    proc = subprocess.run(
        [sys.executable, "-m", "patchalign", "eval", "--benchmark", "calvin", "--checkpoint", str(ckpt),
         "--dataset-dir", str(split), "--tasks", "open drawer,stack block", "--episodes", "1", "--max-steps", "20",
         "--instructions", str(instructions), "--out", str(out)],
        capture_output=True, text=True, timeout=SUBPROCESS_LIMIT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    results = json.loads((out / "results.json").read_text())
    tasks = results["tasks"]
    assert set(tasks) == {"open_drawer", "stack_block"}
    assert tasks["open_drawer"]["steps"] == [[20]] and tasks["open_drawer"]["successes"] == [0.0]
    # A random policy does not lift the block: the stacking trial is lost in its setup.
    assert tasks["stack_block"]["setup_failures"] == [1] and tasks["stack_block"]["setup"][0].startswith("lift_")


@pytest.mark.slow
def test_cli_chains_with_calvins_own_instructions(split, tmp_path):
    """CALVIN's chains protocol end to end; the instructions are calvin_models' validation annotations."""
    sys.path.insert(0, os.path.dirname(__file__))
    from conftest import tiny_config

    from patchalign.envs.calvin.evaluate import calvin_validation_instructions
    from patchalign.policy.modeling import PatchAlignPolicy

    assert len(calvin_validation_instructions()) == 34
    ckpt = PatchAlignPolicy(tiny_config(horizon=10)).save_pretrained(tmp_path / "ckpt")
    out = tmp_path / "chains"
    proc = subprocess.run(
        [sys.executable, "-m", "patchalign", "eval", "--benchmark", "calvin", "--checkpoint", str(ckpt),
         "--dataset-dir", str(split), "--calvin-protocol", "chains", "--episodes", "2", "--max-steps", "10",
         "--out", str(out)],
        capture_output=True, text=True, timeout=SUBPROCESS_LIMIT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    results = json.loads((out / "results.json").read_text())
    assert list(results["tasks"]) == [f"{k} in a row" for k in range(1, 6)]
    assert results["meta"]["average_length"] == [0.0]  # a random policy completes nothing in 10 steps
    assert sum(v["attempts"] for v in results["meta"]["per_subtask"][0].values()) == 2


# ------------------------------------------------------------ scripted experts
def test_the_handle_points_lie_on_the_handles(env, paper_states):
    """Rays cast at the handle points from scene.read_scene hit the handle links there."""
    import pybullet as p

    from patchalign.envs.calvin.scene import read_scene

    for state in (paper_states["open_drawer"][0], paper_states["move_slider_right"][0]):
        _reset(env, state)
        scene = read_scene(env)
        table = next(o for o in env.scene.fixed_objects if o.name == "table")
        drawer = np.asarray(scene.handles["drawer"])
        hit = p.rayTest(drawer + [0, 0, 0.1], drawer - [0, 0, 0.1], physicsClientId=env.cid)[0]
        assert hit[0] == table.uid and hit[1] == table.info_dict["links"]["drawer_link"]
        assert abs(hit[3][2] - 0.381) < 0.004  # the bar's top, 2 cm above its centre
        slider = np.asarray(scene.handles["slider"])
        hit = p.rayTest(slider + [0.1, 0, 0], slider - [0.1, 0, 0], physicsClientId=env.cid)[0]
        assert hit[0] == table.uid and hit[1] == table.info_dict["links"]["slide_link"]
        assert abs(hit[3][0] - (slider[0] + 0.022)) < 0.005  # the bar's right face, 2.2 cm off its centre
        np.testing.assert_allclose(scene.door_axes["drawer"], [0, -1, 0], atol=1e-6)
        np.testing.assert_allclose(scene.door_axes["slider"], [-1, 0, 0], atol=1e-6)


def test_a_branch_restores_the_simulation(env, paper_states):
    from patchalign.envs.calvin.experts import make_expert
    from patchalign.envs.calvin.sim import CalvinSim

    sim = CalvinSim(env)
    sim.reset(paper_states["lift_red_block_slider"][0])
    expert = make_expert("lift_red_block_slider", sim.scene())
    for _ in range(5):
        sim.step(expert.act(sim.scene()).calvin_action(), render=False)
    before = env.get_state_obs()
    with sim.branch():
        for _ in range(40):
            sim.step(expert.act(sim.scene()).calvin_action(), render=False)
        assert env.robot.gripper_action == -1  # the branch got to the grasp
    after = env.get_state_obs()
    # Joints, gripper and scene exactly; the tcp pose PyBullet reports after a step is the one
    # of the step's last sub-step start (1/240 s old), after restoreState the current one.
    np.testing.assert_allclose(after["robot_obs"][6:], before["robot_obs"][6:], atol=1e-9)
    np.testing.assert_allclose(after["scene_obs"], before["scene_obs"], atol=1e-9)
    np.testing.assert_allclose(after["robot_obs"][:3], before["robot_obs"][:3], atol=2e-3)
    # Stepping on from the restored state goes as stepping on from the original would have.
    action = expert.act(sim.scene()).calvin_action()
    with sim.branch():
        a, _ = sim.step(action, render=False)
    b, _ = sim.step(action, render=False)
    np.testing.assert_allclose(a["robot_obs"], b["robot_obs"], atol=1e-6)


def test_collection_starts_avoid_every_evaluation_trial():
    from patchalign.envs.calvin.evaluate import calvin_trial_conditions
    from patchalign.envs.calvin.starts import collection_starts, condition_key

    trials = calvin_trial_conditions(list(PAPER_TASKS), 25)
    evaluation = {condition_key(c) for pairs in trials.values() for c, _ in pairs}
    for task in PAPER_TASK_IDS.values():
        starts = list(collection_starts(task, max_variants=2))
        assert len(starts) >= 2 * 7, (task, len(starts))
        assert not {condition_key(s.condition) for s in starts} & evaluation, task
        assert len({s.key for s in starts}) == len(starts)


@pytest.mark.slow
def test_cli_collects_one_demo_per_paper_task(split, tmp_path):
    report = tmp_path / "report.json"
    proc = subprocess.run(
        [sys.executable, "-m", "patchalign", "collect", "calvin", "--tasks", "paper", "--demos", "1",
         "--dataset-dir", str(split), "--out", str(tmp_path / "store"), "--report", str(report), "--no-progress"],
        capture_output=True, text=True, timeout=SUBPROCESS_LIMIT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    tasks = {r["task"]: r for r in json.loads(report.read_text())["tasks"]}
    assert set(tasks) == set(PAPER_TASK_IDS.values()) and all(r["demos"] == 1 for r in tasks.values())
    from patchalign.data import EpisodeStore

    store = EpisodeStore.open(tmp_path / "store")
    assert sorted(store.tasks) == sorted(PAPER_TASK_IDS.values())
    for i in range(len(store)):
        ep = store[i]
        assert ep.cameras == ["static"] and ep.rgb.shape[1:] == (1, 3, 200, 200) and ep.num_frames >= 10
        assert np.isfinite(ep.pcd).any() and ep.instruction


@pytest.mark.slow
def test_cli_ceiling_on_one_trial_per_paper_task(split, tmp_path):
    out = tmp_path / "ceiling"
    proc = subprocess.run(
        [sys.executable, "-m", "patchalign", "eval", "--benchmark", "calvin", "--oracle", "--preset", "calvin_cpu",
         "--dataset-dir", str(split), "--episodes", "1", "--out", str(out)],
        capture_output=True, text=True, timeout=SUBPROCESS_LIMIT, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    results = json.loads((out / "results.json").read_text())
    assert results["checkpoint"] == "oracle" and results["meta"]["predictor"] == "oracle"
    assert set(results["tasks"]) == set(PAPER_TASK_IDS.values())
    # The first trial of each task is one the ceiling solves (the 25-trial figures: docs/calvin.md).
    assert {t: v["successes"] for t, v in results["tasks"].items()} == {t: [1.0] for t in PAPER_TASK_IDS.values()}
