"""The import-order rule of patchalign.envs.gl_order, checked for each benchmark in a fresh process.

Importing triton after a GL context exists segfaults (on these machines: MuJoCo's EGL context,
PyBullet's EGL plugin). Each simulator's factory must therefore import the policy stack before
it makes a context, so that a checkpoint loaded lazily on the first prediction is safe. Each
test starts a new interpreter (a process that imported the policy stack already proves nothing),
builds the simulator through our factory and then imports what a lazy checkpoint load imports.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
import textwrap

import pytest


def run_fresh(code: str) -> subprocess.CompletedProcess:
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "OMP_NUM_THREADS": "1"}
    return subprocess.run([sys.executable, "-c", textwrap.dedent(code)], capture_output=True, text=True, timeout=300, env=env)


def assert_ok(proc: subprocess.CompletedProcess) -> None:
    assert proc.returncode == 0, f"exit {proc.returncode} (-11 = segfault)\nstdout:\n{proc.stdout}\nstderr:\n{proc.stderr[-3000:]}"
    assert proc.stdout.strip().endswith("ok"), proc.stdout


@pytest.mark.skipif(importlib.util.find_spec("metaworld") is None, reason="needs the metaworld extra")
def test_metaworld_env_then_a_lazy_checkpoint_load():
    assert_ok(run_fresh("""
        import sys
        from patchalign.envs.metaworld.env import MetaWorldEnv
        from patchalign.envs.gl_order import policy_stack_imported
        assert "diffusers" not in sys.modules
        env = MetaWorldEnv("reach-v3", cameras=("corner2",), image_size=32)
        obs = env.reset(seed=0)  # renders: the GL context exists now
        assert policy_stack_imported()
        import patchalign.policy.modeling, torch._dynamo  # what CheckpointPredictor loads on first use
        import importlib.util
        if importlib.util.find_spec("triton"):
            import triton
        env.close()
        print("ok")
    """))


def test_calvin_factory_imports_the_policy_stack_before_the_env(tmp_path):
    split = tmp_path / "split"
    (split / ".hydra").mkdir(parents=True)
    (split / ".hydra" / "merged_config.yaml").write_text("env: {}\n")
    assert_ok(run_fresh(f"""
        import sys, types
        from patchalign.envs.gl_order import policy_stack_imported
        seen = []
        hydra, utils = types.ModuleType("hydra"), types.ModuleType("hydra.utils")
        utils.instantiate = lambda cfg, **kw: seen.append((policy_stack_imported(), kw)) or "env"
        hydra.utils = utils
        omegaconf = types.ModuleType("omegaconf")
        env_cfg = types.SimpleNamespace(cameras={{"static": {{}}, "gripper": {{}}}})
        omegaconf.OmegaConf = types.SimpleNamespace(load=lambda path: types.SimpleNamespace(env=env_cfg))
        sys.modules.update({{"hydra": hydra, "hydra.utils": utils, "omegaconf": omegaconf,
                            "calvin_env": types.ModuleType("calvin_env")}})
        from patchalign.envs.calvin.evaluate import CalvinEvalConfig, make_calvin_env
        assert "diffusers" not in sys.modules
        assert make_calvin_env(CalvinEvalConfig(dataset_dir={str(split)!r})) == "env"
        assert seen == [(True, {{"show_gui": False, "use_vr": False, "use_scene_info": True, "use_egl": True}})], seen
        assert list(env_cfg.cameras) == ["static"]  # only the camera the policy sees is built
        print("ok")
    """))


def test_rlbench_factory_imports_the_policy_stack_before_the_env():
    assert_ok(run_fresh("""
        import sys
        from patchalign.envs.gl_order import policy_stack_imported
        import patchalign.envs.rlbench.evaluate as rlbench
        seen = []
        rlbench._RLBenchEnvironment = lambda config: seen.append(policy_stack_imported()) or "env"
        assert "diffusers" not in sys.modules
        assert rlbench.make_rlbench_env(rlbench.RLBenchEvalConfig()) == "env" and seen == [True], seen
        print("ok")
    """))
