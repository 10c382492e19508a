"""The CALVIN adapter against the real simulator (calvin_env, PyBullet with EGL).

Skipped unless calvin_env and calvin_models (calvin_agent) are importable; docs/calvin.md says
how to install them on a CPU machine. They are not part of CI: run
``python -m pytest tests/test_calvin_real.py`` from that environment. CALVIN's sequence
search runs once (minutes) and is cached (``$PATCHALIGN_CACHE``).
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

from patchalign.envs.calvin.format import PAPER_TASKS  # noqa: E402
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
        capture_output=True, text=True, timeout=900, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    results = json.loads((out / "results.json").read_text())
    tasks = results["tasks"]
    assert set(tasks) == {"open_drawer", "stack_block"}
    assert tasks["open_drawer"]["steps"] == [[20]] and tasks["open_drawer"]["successes"] == [0.0]
    # A random policy does not lift the block: the stacking trial is lost in its setup.
    assert tasks["stack_block"]["setup_failures"] == [1] and tasks["stack_block"]["setup"][0].startswith("lift_")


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
        capture_output=True, text=True, timeout=900, env={**os.environ, "OMP_NUM_THREADS": "1"},
    )
    assert proc.returncode == 0, f"exit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-4000:]}"
    results = json.loads((out / "results.json").read_text())
    assert list(results["tasks"]) == [f"{k} in a row" for k in range(1, 6)]
    assert results["meta"]["average_length"] == [0.0]  # a random policy completes nothing in 10 steps
    assert sum(v["attempts"] for v in results["meta"]["per_subtask"][0].values()) == 2
