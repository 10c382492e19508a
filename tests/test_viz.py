"""``patchalign viz``: the colour mappings, and figures that show the fusion's own assignment."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from conftest import tiny_config
from patchalign.data import EpisodeStore, make_synthetic_store
from patchalign.apps import viz
from patchalign.apps.viz import capture, figures, inputs
from patchalign.apps.viz import colours as viz_colours
from patchalign.policy import PatchAlignPolicy

# The synthetic scenes: a table at z = 0 spanning |x| <= 0.45, |y| <= 0.5, gripper below 0.4 m.
SYNTHETIC_LOWER = (-0.6, -0.6, -0.1)
SYNTHETIC_UPPER = (0.6, 0.6, 0.6)
FIGURES = ("rgb", "regions_3d", "patch_regions", "patch_grid", "attention")


def _blocks(image: np.ndarray, stride: int) -> np.ndarray:
    """``(h*s, w*s, 3)`` -> ``(h, w, s*s, 3)`` the pixels of each patch."""
    hs, ws, _ = image.shape
    h, w = hs // stride, ws // stride
    return image.reshape(h, stride, w, stride, 3).transpose(0, 2, 1, 3, 4).reshape(h, w, stride * stride, 3)


# --------------------------------------------------------------------------- pure mappings
def test_id_colours_are_distinct_fixed_per_id_and_never_grey():
    ids = np.arange(2048)
    colours = viz_colours.id_colours(ids)
    assert colours.shape == (2048, 3) and colours.min() >= 0 and colours.max() <= 1
    assert len({tuple(c) for c in np.rint(colours * 255).astype(int)}) == 2048
    # A fixed map: an id's colour does not depend on which other ids are coloured with it.
    np.testing.assert_array_equal(viz_colours.id_colours([1000, 7]), colours[[1000, 7]])
    assert np.abs(colours - np.asarray(viz_colours.INVALID_COLOUR)).max(axis=1).min() > 0.1
    with pytest.raises(ValueError, match=">= 0"):
        viz_colours.id_colours([-1])


def test_patch_colour_image_paints_every_pixel_of_a_patch_with_its_id():
    rng = np.random.default_rng(0)
    h, w, stride = 4, 5, 8
    ids = rng.integers(0, 300, size=h * w)
    valid = rng.random(h * w) > 0.3
    image = viz_colours.patch_colour_image(ids, valid, (h, w), stride)
    assert image.shape == (h * stride, w * stride, 3)
    blocks = _blocks(image, stride)
    expected = np.where(valid[:, None], viz_colours.id_colours(ids), np.asarray(viz_colours.INVALID_COLOUR)).reshape(h, w, 1, 3)
    np.testing.assert_array_equal(blocks, np.broadcast_to(expected, blocks.shape))
    with pytest.raises(ValueError, match="h\\*w"):
        viz_colours.patch_colour_image(ids[:-1], None, (h, w), stride)


def test_patch_grid_has_one_colour_per_window():
    h, w, stride = 6, 7, 8
    valid = np.ones(h * w, dtype=bool)
    valid[3] = False
    image = viz_colours.patch_grid_colour_image((h, w), stride, valid)
    blocks = _blocks(image, stride)
    assert (blocks == blocks[:, :, :1]).all(), "a window holds more than one colour"
    window_colours = [tuple(c) for c in blocks[:, :, 0].reshape(-1, 3)[valid]]
    assert len(set(window_colours)) == h * w - 1, "two windows share a colour"
    np.testing.assert_array_equal(blocks[0, 3, 0], viz_colours.INVALID_COLOUR)
    # Window boundaries fall exactly on multiples of the stride.
    assert (image[stride - 1, stride - 1] != image[stride, stride]).any()


def _point_regions_reference(groups: np.ndarray, n: int) -> np.ndarray:
    out = np.full(n, -1)
    for p in range(n):
        memberships = [(rank, k) for k, members in enumerate(groups) for rank, q in enumerate(members) if q == p]
        if memberships:
            out[p] = min(memberships)[1]
    return out


def test_point_regions_give_each_point_the_group_it_is_nearest_the_center_of():
    rng = np.random.default_rng(1)
    n, k, m = 60, 9, 5
    groups = np.stack([rng.choice(n - 10, size=m, replace=False) for _ in range(k)])  # overlapping, last 10 in none
    region = viz_colours.point_regions(groups, n)
    np.testing.assert_array_equal(region, _point_regions_reference(groups, n))
    assert (region[n - 10:] == -1).all()
    colours = viz_colours.point_colours(groups, n)
    np.testing.assert_array_equal(colours[region < 0], np.broadcast_to(viz_colours.INVALID_COLOUR, ((region < 0).sum(), 3)))
    np.testing.assert_array_equal(colours[region >= 0], viz_colours.id_colours(region[region >= 0]))
    with pytest.raises(ValueError, match="outside"):
        viz_colours.point_regions(groups, 10)


def test_fresh_default_config_bounds_the_frame():
    rng = np.random.default_rng(2)
    pcd = rng.uniform(-0.3, 0.4, size=(1, 3, 20, 20)).astype(np.float32)
    pcd[0, :, :3] = np.nan
    gripper = np.array([[0.1, 0.2, 0.9]])
    cfg = inputs.fresh_default_config(pcd, gripper, (70, 70))
    assert cfg.image_size == 64 and cfg.backbone_weights == "random"
    lo, hi = np.array(cfg.workspace_lower), np.array(cfg.workspace_upper)
    pts = np.concatenate([pcd[0].reshape(3, -1).T, gripper])
    pts = pts[np.isfinite(pts).all(axis=1)]
    assert (pts > lo).all() and (pts < hi).all()


# ------------------------------------------------------------------ with a store and policy
@pytest.fixture(scope="module")
def store_path(tmp_path_factory):
    path = tmp_path_factory.mktemp("viz") / "store"
    make_synthetic_store(path, episodes=2, image_size=64, num_frames=10)
    return path


@pytest.fixture(scope="module")
def checkpoint(store_path):
    config = tiny_config(fusion="patchalign", workspace_lower=SYNTHETIC_LOWER, workspace_upper=SYNTHETIC_UPPER)
    folder = store_path.parent / "policy"
    PatchAlignPolicy(config).save_pretrained(folder)
    return folder


@pytest.fixture(scope="module")
def drawn(store_path, checkpoint):
    """Figures of episode 1, frame 3, with hooks of our own on the fusion and the first cross layer."""
    source = inputs.load_policy(checkpoint=checkpoint)
    assert source.description.startswith("checkpoint ") and "fusion=patchalign" in source.description
    policy = source.policy
    assert not policy.training
    frame = inputs.load_frame(EpisodeStore.open(store_path), 1, 3, cameras=["front"], image_size=64, num_history=3)
    seen = {"scenes": [], "cross": []}
    handles = [
        policy.fusion.register_forward_hook(lambda module, args, output: seen["scenes"].append(output)),
        policy.expert.cross_layers[0].register_forward_hook(
            lambda module, args, kwargs, output: seen["cross"].append(kwargs), with_kwargs=True),
    ]
    try:
        result = figures.render_figures(policy, frame, store_path.parent / "figures", attention=True)
    finally:
        for handle in handles:
            handle.remove()
    return policy, frame, result, seen


def test_every_figure_is_a_readable_non_blank_png(drawn):
    _, _, result, _ = drawn
    assert set(result.files) == set(FIGURES) and not result.skipped
    for name in FIGURES:
        path = result.files[name]
        assert path.name == f"{name}.png" and path.stat().st_size > 1000
        with Image.open(path) as png:
            pixels = np.asarray(png.convert("RGB"))
        assert pixels.shape[0] > 200 and pixels.shape[1] > 200
        codes = pixels.reshape(-1, 3).astype(np.int32) @ np.array([1 << 16, 1 << 8, 1], dtype=np.int32)
        assert len(np.unique(codes)) > 20, f"{name}.png looks blank"
    assert not list(result.files["rgb"].parent.glob(".tmp-*")), "a temporary file was left behind"


def test_patch_colouring_is_the_fusions_own_nearest_region_assignment(drawn):
    _, _, result, seen = drawn
    scene = result.capture.scene
    # Computed once: the figures read the very SceneTokens the fusion returned in its one forward.
    assert len(seen["scenes"]) == 1 and seen["scenes"][0] is scene
    assignment = scene.patch_region[0].numpy()
    valid = scene.valid[0].numpy()
    blocks = _blocks(result.patch_colours, 8).reshape(-1, 64, 3)
    for p in range(len(assignment)):
        expected = viz_colours.id_colours(assignment[p]) if valid[p] else np.asarray(viz_colours.INVALID_COLOUR)
        assert (blocks[p] == expected).all(), f"patch {p} is not coloured as region {assignment[p]}"
    assert valid.sum() > 10 and (~valid).sum() > 0  # the frame has both kinds of patches
    # ...and that assignment is the nearest region center of each patch position.
    nearest = torch.cdist(scene.xyz[0].double(), scene.regions.centers[0].double()).argmin(dim=1)
    np.testing.assert_array_equal(assignment[valid], nearest.numpy()[valid])


def test_point_cloud_colours_are_the_region_groups(drawn):
    _, _, result, _ = drawn
    regions = result.capture.scene.regions
    groups = regions.groups[0].numpy()
    np.testing.assert_array_equal(result.point_colours, viz_colours.point_colours(groups, regions.points.shape[1]))
    # Every center (rank 0 of its own group) carries its region's colour, as in patch_regions.png.
    centers = groups[:, 0]
    unique = np.flatnonzero(np.bincount(centers, minlength=regions.points.shape[1])[centers] == 1)
    np.testing.assert_array_equal(result.point_colours[centers[unique]], viz_colours.id_colours(unique))


def test_attention_weights_are_the_ones_the_layer_uses(drawn):
    policy, _, result, seen = drawn
    weights = result.capture.attention
    scene = result.capture.scene
    heads, horizon = policy.config.num_heads, policy.config.horizon
    assert weights.shape == (1, heads, horizon, scene.tokens.shape[1])
    torch.testing.assert_close(weights.sum(-1), torch.ones(1, heads, horizon))
    assert (weights[..., ~scene.valid[0]] == 0).all(), "masked scene tokens got attention"

    # Recomputed weights times the values reproduce the layer's own attention output.
    # (on the scene's keys/values of that prediction, with queries of our own).
    assert len(seen["cross"]) == policy.config.inference_steps
    kv, key_valid = seen["cross"][-1]["context_kv"], seen["cross"][-1]["key_valid"]
    g = torch.Generator().manual_seed(0)
    with torch.no_grad():
        layer = policy.expert.cross_layers[0]
        c = policy.config.embedding_dim
        x, cond = torch.randn(1, 3, c, generator=g), torch.randn(1, c, generator=g)
        rotary = policy.expert.rotary(torch.rand(1, 3, 3, generator=g) * 2 - 1)
        w = capture.attention_weights(layer, x, cond, kv, rotary, key_valid)
        mixed = layer.attn.out((w @ kv[1]).transpose(1, 2).flatten(-2))
        reference = layer.attn(layer.norm_attn(x, cond), context_kv=kv, rotary_x=rotary, key_valid=key_valid)
    torch.testing.assert_close(mixed, reference, rtol=1e-4, atol=1e-5)


def test_load_frame_scales_the_camera_with_the_image(store_path):
    frame = inputs.load_frame(EpisodeStore.open(store_path), 0, 2, cameras=["front"], image_size=32, num_history=2)
    assert frame.batch["rgb"].shape == (1, 1, 3, 32, 32) and frame.batch["gripper_history"].shape == (1, 2, 8)
    pcd = frame.batch["pcd"][0, 0].permute(1, 2, 0).reshape(-1, 3).double()
    v, u = torch.meshgrid(torch.arange(32.0), torch.arange(32.0), indexing="ij")
    ok = torch.isfinite(pcd).all(-1)
    uv = figures._project(pcd[ok].numpy(), frame.intrinsics[0], frame.extrinsics[0])
    # Nearest resizing takes each pixel's xyz from within half a new pixel of its centre.
    assert np.abs(uv - torch.stack([u.flatten()[ok], v.flatten()[ok]], -1).numpy()).max() < 0.5


def test_bad_episode_frame_or_camera_names_the_valid_choices(store_path, tmp_path):
    with pytest.raises(IndexError, match=r"episode 5 out of range.*2 episodes \(valid: 0\.\.1\)"):
        viz.run_viz(store_path, 5, 0, tmp_path)
    with pytest.raises(IndexError, match=r"frame 10 out of range.*10 frames \(valid: 0\.\.9\)"):
        viz.run_viz(store_path, 1, 10, tmp_path)
    with pytest.raises(IndexError, match=r"valid: 0\.\.9"):
        viz.run_viz(store_path, 1, -1, tmp_path)
    with pytest.raises(ValueError, match="available: \\['front'\\]"):
        inputs.frame_cameras(["front"], 1, camera="wrist", trained=None)
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_fusions_without_regions_skip_the_region_figures(store_path, tmp_path):
    config = tiny_config(fusion="baseline", workspace_lower=SYNTHETIC_LOWER, workspace_upper=SYNTHETIC_UPPER)
    policy = PatchAlignPolicy(config).eval()
    frame = inputs.load_frame(EpisodeStore.open(store_path), 0, 0, cameras=["front"], image_size=64, num_history=3)
    result = figures.render_figures(policy, frame, tmp_path)
    assert set(result.files) == {"rgb", "patch_grid"}
    assert set(result.skipped) == {"regions_3d", "patch_regions"} and "baseline" in result.skipped["regions_3d"]


@pytest.mark.slow
def test_cli_writes_the_figures_of_a_fresh_preset_policy(store_path, tmp_path):
    from patchalign.cli import main

    out = tmp_path / "figs"
    code = main(["viz", "--store", str(store_path), "--episode", "0", "--frame", "4", "--out", str(out),
                 "--preset", "smoke"])
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["patch_grid.png", "patch_regions.png", "regions_3d.png", "rgb.png"]
