"""Scripted-expert collection into an EpisodeStore: content, geometry, resuming, CLI."""

from __future__ import annotations

import argparse

import numpy as np
import pytest
import torch

from patchalign.envs.metaworld.collect import CollectConfig, gripper_keyframes, parse_cameras

TASK = "pick-place-v3"


def _config(**overrides) -> CollectConfig:
    settings = dict(tasks=(TASK,), demos=2, cameras=("corner2", "corner4"), image_size=64, steps_after_success=2,
                    action_target="next_pose")
    settings.update(overrides)
    return CollectConfig(**settings)


class Interrupt(Exception):
    pass


@pytest.fixture(scope="module")
def collected(tmp_path_factory):
    """A collection interrupted after its first episode, then resumed."""
    pytest.importorskip("metaworld")
    from patchalign.data import EpisodeStore
    from patchalign.envs.metaworld.collect import collect

    out = tmp_path_factory.mktemp("mw") / "store"

    def stop_after_first(index, episode):
        raise Interrupt

    with pytest.raises(Interrupt):
        collect(_config(), out, progress=False, on_episode=stop_after_first)
    assert len(EpisodeStore.open(out)) == 1
    reports = collect(_config(), out, progress=False)
    return out, reports


def test_keyframes_mark_gripper_switches_and_the_end():
    commands = np.array([0.0, -1.0, 0.6, 1.0, 1.0, -1.0, -1.0])
    np.testing.assert_array_equal(gripper_keyframes(commands), [2, 5, 6])
    np.testing.assert_array_equal(gripper_keyframes(np.array([0.5, 0.5])), [0, 1])  # closes at once


def test_config_and_camera_parsing_reject_bad_values():
    with pytest.raises(ValueError, match="valid v3 tasks"):
        CollectConfig(tasks=("nope",))
    with pytest.raises(ValueError, match="demos"):
        CollectConfig(tasks=(TASK,), demos=0)
    with pytest.raises(ValueError, match="action_target"):
        CollectConfig(tasks=(TASK,), action_target="delta")
    assert parse_cameras(None, None) == ("corner2_dp3",)
    assert parse_cameras(None, "corner2, topview") == ("corner2", "topview")
    with pytest.raises(ValueError, match="not both"):
        parse_cameras("corner2", "topview")


@pytest.mark.metaworld
def test_resumed_collection_has_each_seed_once(collected):
    from patchalign.data import EpisodeStore
    from patchalign.envs.metaworld.seeds import episode_seed

    out, reports = collected
    store = EpisodeStore.open(out)
    seeds = [store.episode_meta(i).seed for i in range(len(store))]
    # The first two collection seeds (the expert succeeds on both), each once.
    assert seeds == [episode_seed("collect", 0, 0), episode_seed("collect", 0, 1)]
    (report,) = reports
    assert report.complete and report.demos == 2 and report.new == 1 and report.failures == 0
    # A third run finds everything done and renders nothing.
    from patchalign.envs.metaworld.collect import collect

    (again,) = collect(_config(), out, progress=False)
    assert again.new == 0 and again.frames_rendered == 0 and len(EpisodeStore.open(out)) == 2


@pytest.mark.metaworld
def test_episode_content(collected):
    from patchalign.data import EpisodeStore
    from patchalign.envs.metaworld.tasks import DEFAULT_WORKSPACE, instruction_for

    store = EpisodeStore.open(collected[0])
    for i in range(len(store)):
        ep = store[i]
        t = ep.num_frames
        assert ep.task == TASK and ep.instruction == instruction_for(TASK) and ep.cameras == ["corner2", "corner4"]
        assert ep.rgb.shape == (t, 2, 3, 64, 64) and ep.depth.shape == (t, 2, 64, 64)
        assert ep.extrinsics.shape == (t, 2, 4, 4) and ep.intrinsics.shape == (2, 3, 3)
        assert ep.env_action.shape == (t, 4) and np.abs(ep.env_action).max() <= 1.0
        # Stopped steps_after_success=2 steps after the first success.
        assert t == ep.meta["success_step"] + 3 and t < 150
        # Dense store: the target of frame t is the pose of frame t + 1.
        np.testing.assert_array_equal(ep.action[:-1], ep.proprio[1:])
        # Keyframes: where the expert's gripper command switches, and the last frame.
        closed = ep.env_action[:, 3] > 0
        assert ep.keyframes[-1] == t - 1
        for k in ep.keyframes[:-1]:
            assert closed[k] != (closed[k - 1] if k > 0 else False)
        assert len(ep.keyframes) >= 2  # pick-place closes on the puck
        # The gripper closed on the puck: openness fell from open to a grasp.
        assert ep.proprio[0, 7] > 0.95 and ep.proprio[-1, 7] < 0.7
        finite = np.isfinite(ep.pcd).all(axis=2)
        assert finite.any(axis=(2, 3)).all()
        points = ep.pcd.transpose(0, 1, 3, 4, 2)[finite]
        assert DEFAULT_WORKSPACE.contains(points).all()


@pytest.mark.metaworld
def test_cloud_holds_the_gripper_and_reprojects(collected):
    from patchalign.data import EpisodeStore
    from patchalign.geometry import project_to_pixels

    ep = EpisodeStore.open(collected[0])[0]
    # A frame with the fingers closed on the puck. The TCP is then inside the puck, between
    # the pads (3.9 cm apart): the closest visible surface is ~2 cm away (measured 1.8-2.2
    # cm at 64 and 128 px); with the gripper open it is ~4.5 cm.
    frame = int(np.flatnonzero(ep.proprio[:, 7] < 0.7)[0]) + 5
    tcp = ep.proprio[frame, :3]
    for cam in range(2):
        xyz = ep.pcd[frame, cam].reshape(3, -1).T
        valid = np.isfinite(xyz).all(axis=1)
        nearest = np.linalg.norm(xyz[valid] - tcp, axis=1).min()
        # corner2 is 1.9 m away (3 cm per pixel at 64 px); corner4 (0.7 m) resolves the fingers.
        assert nearest < (0.025 if ep.cameras[cam] == "corner4" else 0.04), (ep.cameras[cam], nearest)
        uv, z = project_to_pixels(
            torch.from_numpy(xyz[valid]).double(),
            torch.from_numpy(ep.intrinsics[cam]).double(),
            torch.from_numpy(ep.extrinsics[frame, cam]).double(),
        )
        rows, cols = np.divmod(np.flatnonzero(valid), 64)
        np.testing.assert_allclose(uv.numpy(), np.stack([cols, rows], axis=1), atol=2e-3)
        np.testing.assert_allclose(z.numpy(), ep.depth[frame, cam].reshape(-1)[valid], rtol=1e-4)
    # In the air in front of the gripper there is no such point: the check above is not trivially true.
    far = tcp + np.array([0.0, 0.15, 0.15])
    all_points = ep.pcd[frame].transpose(0, 2, 3, 1).reshape(-1, 3)
    all_points = all_points[np.isfinite(all_points).all(axis=1)]
    assert np.linalg.norm(all_points - far, axis=1).min() > 0.02


@pytest.mark.metaworld
def test_expert_failures_are_reported_and_remembered(tmp_path):
    from patchalign.envs.metaworld.collect import FAILED_SEEDS_KEY, collect

    pytest.importorskip("metaworld")
    config = _config(demos=1, max_attempts_per_demo=2, max_steps=8, cameras=("corner2",), image_size=32)
    (report,) = collect(config, tmp_path / "s", progress=False)
    assert not report.complete and report.failures == 2 and report.demos == 0
    assert "INCOMPLETE" in report.summary()
    from patchalign.data import EpisodeStore

    failed = EpisodeStore.open(tmp_path / "s").metadata[FAILED_SEEDS_KEY]
    assert failed == {f"{TASK}@max_steps=8": [0, 1]}
    (again,) = collect(config, tmp_path / "s", progress=False)
    assert again.known_failures == 2 and again.failures == 0 and again.frames_rendered == 0


@pytest.mark.metaworld
def test_store_with_other_settings_is_refused(collected):
    from patchalign.envs.metaworld.collect import open_collection_store

    with pytest.raises(ValueError, match="image_size"):
        open_collection_store(collected[0], _config(image_size=96))


def test_cli_registers_collect_metaworld(tmp_path):
    from patchalign.apps import collect as cli

    parser = argparse.ArgumentParser()
    cli.register(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["collect", "metaworld", "--tasks", "medium", "--demos", "3", "--cameras", "corner2,topview",
         "--out", str(tmp_path), "--render-quality", "default"]
    )
    assert args.func is cli.run_collect and len(args.tasks) == 11 and args.demos == 3
    assert args.cameras == "corner2,topview" and args.render_quality == "default" and args.seed == 0
    with pytest.raises(SystemExit):
        parser.parse_args(["collect", "metaworld", "--tasks", "pick-place-v2", "--out", str(tmp_path)])


@pytest.mark.metaworld
@pytest.mark.slow  # a full expert episode through the top-level CLI
def test_cli_collects_one_demo(tmp_path, capsys):
    pytest.importorskip("metaworld")
    from patchalign.cli import main
    from patchalign.data import EpisodeStore

    out = tmp_path / "cli"
    code = main(["collect", "metaworld", "--tasks", "reach-v3", "--demos", "1", "--image-size", "32",
                 "--out", str(out), "--no-progress", "--report", str(tmp_path / "report.json")])
    assert code == 0
    assert "reach-v3: 1 demos (1 new), 0 expert failures" in capsys.readouterr().out
    assert len(EpisodeStore.open(out)) == 1 and (tmp_path / "report.json").exists()
