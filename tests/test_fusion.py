"""Fusion: nearest-center concatenation, fixed 8×8 windows, patch positions that ignore holes."""

import pytest
import torch

from conftest import make_batch, tiny_config
from patchalign.encoders.regions import window_groups
from patchalign.fusion import SceneFusion, assign_patches_to_regions, patch_positions, window_means
from patchalign.policy.modeling import scene_geometry


def test_assignment_is_the_truly_nearest_center():
    g = torch.Generator().manual_seed(0)
    patch_xyz = torch.rand(3, 50, 3, generator=g) * 2 - 1
    centers = torch.rand(3, 17, 3, generator=g) * 2 - 1
    got = assign_patches_to_regions(patch_xyz, centers)
    brute = torch.stack([
        torch.tensor([min(range(17), key=lambda k: float(((p - centers[b, k]) ** 2).sum())) for p in patch_xyz[b]])
        for b in range(3)
    ])
    assert torch.equal(got, brute)


def test_hand_built_scene_each_patch_gets_its_nearest_region_feature():
    """Two clusters of points far apart; patches on each cluster take that cluster's feature."""
    cfg = tiny_config(fusion="patchalign", num_points=64, region_stride=32, region_size=8)  # K = 2 regions
    fusion = SceneFusion(cfg).eval()
    size = cfg.image_size
    pcd = torch.zeros(1, 1, 3, size, size)
    left = torch.arange(size) < size // 2
    pcd[0, 0, 0] = torch.where(left, -0.5, 0.5)[None, :].expand(size, size)  # x: two walls
    pcd[0, 0, 1] = torch.linspace(-0.05, 0.05, size)[:, None]
    valid = torch.ones(1, 1, size, size, dtype=torch.bool)
    patch_xyz, patch_valid = patch_positions(pcd, valid, cfg.patch_stride)
    feats = torch.randn(1, patch_xyz.shape[1], cfg.embedding_dim)
    out = fusion(feats, patch_xyz, patch_valid, pcd, valid, torch.zeros(1, 3))
    centers = out.regions.centers[0]
    assert {round(float(x), 2) for x in centers[:, 0]} == {-0.5, 0.5}
    side_of_patch = (patch_xyz[0, :, 0] > 0).long()
    side_of_region = (centers[out.patch_region[0], 0] > 0).long()
    assert torch.equal(side_of_patch, side_of_region)
    # the token really is project([F_ij || f_k*])
    matched = out.regions.features[0, out.patch_region[0]]
    expected = fusion.project(torch.cat([feats[0], matched], -1))
    assert torch.allclose(out.tokens[0], expected, atol=1e-6)


def test_patch_grid_groups_exactly_the_8x8_windows():
    size, stride = 32, 8
    v, u = torch.meshgrid(torch.arange(size), torch.arange(size), indexing="ij")
    pcd = torch.stack([u.float(), v.float(), torch.zeros(size, size)])[None, None]  # xyz encodes (u, v)
    valid = torch.ones(1, 1, size, size, dtype=torch.bool)
    members, mask = window_groups(pcd, valid, stride)
    assert members.shape == (1, (size // stride) ** 2, stride * stride, 3) and mask.all()
    for patch in range(members.shape[1]):
        row, col = divmod(patch, size // stride)
        us, vs = members[0, patch, :, 0], members[0, patch, :, 1]
        assert set(us.long().tolist()) == set(range(col * stride, (col + 1) * stride))
        assert set(vs.long().tolist()) == set(range(row * stride, (row + 1) * stride))


def test_patch_positions_ignore_invalid_pixels():
    size, stride = 16, 8
    pcd = torch.rand(1, 1, 3, size, size)
    valid = torch.ones(1, 1, size, size, dtype=torch.bool)
    valid[0, 0, :8, :8] = False  # patch 0: no valid pixel at all
    valid[0, 0, 0:4, 8:16] = False  # patch 1: half of it is a hole
    pcd = torch.where(valid.unsqueeze(2), pcd, torch.full_like(pcd, float("nan")))
    xyz, ok = patch_positions(torch.nan_to_num(pcd, nan=1e6), valid, stride)
    assert ok.tolist() == [[False, True, True, True]]
    assert torch.isfinite(xyz).all() and torch.equal(xyz[0, 0], torch.zeros(3))
    expected = pcd[0, 0, :, 4:8, 8:16].reshape(3, -1).mean(-1)
    assert torch.allclose(xyz[0, 1], expected, atol=1e-6)


def test_window_means_match_a_loop_over_windows():
    """Two cameras, holes everywhere (some windows empty): every window's mean is the mean of
    its valid pixels computed one window at a time, and an empty window is 0 and invalid."""
    g = torch.Generator().manual_seed(3)
    b, ncam, size, stride = 2, 2, 24, 8
    pcd = torch.randn(b, ncam, 3, size, size, generator=g)
    valid = torch.rand(b, ncam, size, size, generator=g) < 0.4
    valid[0, 1, :8, 8:16] = False
    xyz, ok = window_means(torch.where(valid.unsqueeze(2), pcd, float("nan")), valid, stride)
    n = size // stride
    for i in range(b):
        for cam in range(ncam):
            for row in range(n):
                for col in range(n):
                    token = cam * n * n + row * n + col
                    window = (slice(row * stride, (row + 1) * stride), slice(col * stride, (col + 1) * stride))
                    members = pcd[i, cam][:, window[0], window[1]][:, valid[i, cam][window]]
                    assert bool(ok[i, token]) == (members.shape[1] > 0)
                    want = members.mean(dim=1) if members.shape[1] else torch.zeros(3)
                    assert torch.allclose(xyz[i, token], want, atol=1e-6), (i, cam, row, col)
    assert not ok[0, n * n + 1] and torch.equal(xyz[0, n * n + 1], torch.zeros(3))


def test_scene_geometry_normalises_each_pixel_and_marks_what_lies_outside():
    """Each pixel's normalised xyz is (p - lo) / (hi - lo) * 2 - 1, bit for bit; NaN, inf and
    points outside the box are invalid and zero; only variants with a point branch get the
    points above region_min_z."""
    bounds = tiny_config()
    min_z = (bounds.workspace_lower[2] + bounds.workspace_upper[2]) / 2
    cfg = tiny_config(fusion="patch_grid", region_min_z=min_z)
    g = torch.Generator().manual_seed(5)
    lo, hi = torch.tensor(cfg.workspace_lower), torch.tensor(cfg.workspace_upper)
    pcd = lo.view(3, 1, 1) + (hi - lo).view(3, 1, 1) * (torch.rand(2, 1, 3, 16, 16, generator=g) * 1.4 - 0.2)
    pcd[0, 0, :, 0, 0] = float("nan")
    pcd[1, 0, 2, 3, 4] = float("inf")
    norm, valid, above = scene_geometry(pcd, cfg)
    for i in range(2):
        for r in range(16):
            for c in range(16):
                point = pcd[i, 0, :, r, c]
                expected = (point - lo) / (hi - lo) * 2 - 1
                inside = bool(torch.isfinite(expected).all() and (expected.abs() <= 1).all())
                assert bool(valid[i, 0, r, c]) == inside
                assert torch.equal(norm[i, 0, :, r, c], expected if inside else torch.zeros(3))
                assert bool(above[i, 0, r, c]) == (inside and float(point[2]) > min_z)
    assert scene_geometry(pcd, tiny_config(fusion="baseline", region_min_z=min_z))[2] is None


def test_invalid_points_cannot_leak_into_any_variant_output():
    """Whatever value sits in an invalid pixel (NaN, inf, far outside the workspace), the
    loss is bit-identical: invalid points are never sampled, grouped or averaged."""
    for fusion in ("patchalign", "patch_grid", "global_token", "global_injection", "baseline"):
        from patchalign import PatchAlignPolicy

        cfg = tiny_config(fusion=fusion)
        torch.manual_seed(0)
        policy = PatchAlignPolicy(cfg).eval()
        batch = make_batch(cfg, 2, seed=1)
        holes = ~torch.isfinite(batch["pcd"]).all(dim=2, keepdim=True).expand_as(batch["pcd"])
        losses = []
        for fill in (float("nan"), float("inf"), 1e4, -7.0):
            b = dict(batch, pcd=batch["pcd"].masked_fill(holes, fill))
            torch.manual_seed(123)
            losses.append(policy.compute_loss(b).item())
        assert len(set(losses)) == 1, (fusion, losses)


def test_region_min_z_keeps_the_table_out_of_the_regions_but_not_out_of_the_patches():
    """make_pcd's scene: a table at z = lower + 0.05 and a box on it at + 0.20. With the cut
    between the two, every region centre lies on the box, while the patches' positions and
    validity are those of the uncut scene."""
    from conftest import SCENE_LOWER
    from patchalign import PatchAlignPolicy

    cut = SCENE_LOWER[2] + 0.1
    batch = make_batch(tiny_config(), 2, seed=3)
    scenes = {}
    for min_z in (None, cut):
        torch.manual_seed(0)
        policy = PatchAlignPolicy(tiny_config(region_min_z=min_z)).eval()
        with torch.no_grad():
            scenes[min_z] = policy.encode_scene(batch)
    cut_centres = policy.denormalize_xyz(scenes[cut].regions.centers)
    all_centres = policy.denormalize_xyz(scenes[None].regions.centers)
    assert (cut_centres[..., 2] > cut).all()
    assert (all_centres[..., 2] < cut).any()  # without the cut, most centres are table
    assert torch.equal(scenes[cut].valid, scenes[None].valid)
    assert torch.equal(scenes[cut].xyz, scenes[None].xyz)


def test_region_min_z_falls_back_to_every_point_when_nothing_is_above_it():
    from conftest import SCENE_LOWER
    from patchalign import PatchAlignPolicy

    batch = make_batch(tiny_config(), 1, seed=3)
    torch.manual_seed(0)
    high = PatchAlignPolicy(tiny_config(region_min_z=SCENE_LOWER[2] + 0.4)).eval()
    torch.manual_seed(0)
    plain = PatchAlignPolicy(tiny_config()).eval()
    with torch.no_grad():
        torch.manual_seed(1)
        a = high.encode_scene(batch)
        torch.manual_seed(1)
        b = plain.encode_scene(batch)
    assert torch.equal(a.regions.centers, b.regions.centers)


def test_encoding_only_the_needed_regions_gives_their_full_features_and_gradients():
    from patchalign.encoders.regions import RegionEncoder

    torch.manual_seed(0)
    enc = RegionEncoder(num_points=128, num_regions=32, region_size=8, out_dim=16, offset_scale=5.0,
                        checkpoint_chunks=2).eval()
    xyz = torch.rand(3, 300, 3) * 2 - 1
    valid = torch.rand(3, 300) > 0.2
    cloud, centers, groups = enc.group(xyz, valid)
    needed = torch.rand(3, 32) < 0.3
    needed[2] = False
    needed[2, 5] = True  # samples needing different numbers of regions share one batch
    full = enc.encode(cloud, centers, groups)
    part = enc.encode(cloud, centers, groups, needed)
    assert part.shape == full.shape
    assert torch.allclose(part[needed], full[needed], atol=1e-6)
    grads = []
    for features in (full, part):
        enc.zero_grad()
        enc.encode(cloud, centers, groups, None if features is full else needed)[needed].square().sum().backward()
        grads.append([p.grad.clone() for p in enc.parameters()])
    for a, b in zip(*grads):
        assert torch.allclose(a, b, atol=1e-5)
    assert torch.equal(part[~needed], torch.zeros_like(part[~needed]))  # nothing else is encoded


def test_encoding_no_needed_region_gives_zeros_and_still_reaches_the_pointnet():
    """A batch that needs no region (all its patches dropped) still builds the PointNet's graph,
    as each DDP process must for the same parameters, and contributes nothing."""
    from patchalign.encoders.regions import RegionEncoder

    torch.manual_seed(0)
    enc = RegionEncoder(num_points=64, num_regions=16, region_size=8, out_dim=8, offset_scale=5.0)
    cloud, centers, groups = enc.group(torch.rand(2, 100, 3), torch.ones(2, 100, dtype=torch.bool))
    features = enc.encode(cloud, centers, groups, torch.zeros(2, 16, dtype=torch.bool))
    assert features.shape == (2, 16, 8) and torch.equal(features, torch.zeros_like(features))
    features.sum().backward()
    assert all(p.grad is not None and torch.equal(p.grad, torch.zeros_like(p.grad)) for p in enc.parameters())
    with pytest.raises(ValueError, match="needed"):
        enc.encode(cloud, centers, groups, torch.zeros(2, 15, dtype=torch.bool))


def test_patchalign_tokens_read_only_encoded_regions():
    """The fusion's tokens equal the ones built from every region's feature."""
    from patchalign import PatchAlignPolicy

    cfg = tiny_config()
    torch.manual_seed(0)
    policy = PatchAlignPolicy(cfg).eval()
    batch = make_batch(cfg, 2, seed=5)
    with torch.no_grad():
        scene = policy.encode_scene(batch)
        regions = scene.regions
        full = policy.fusion.regions.encode(regions.points, regions.centers, regions.groups)
        matched = torch.gather(full, 1, scene.patch_region.unsqueeze(-1).expand(-1, -1, full.shape[-1]))
        used = torch.zeros(regions.centers.shape[:2], dtype=torch.bool).scatter_(1, scene.patch_region, True)
        assert used.sum() < used.numel()  # the test would not see a difference otherwise
        read = torch.gather(regions.features, 1, scene.patch_region.unsqueeze(-1).expand(-1, -1, full.shape[-1]))
    assert torch.allclose(read, matched, atol=1e-6)


def test_each_observation_can_bring_its_own_table_cut():
    """With region_floor_from_observation, a sample's finite ``floor`` replaces region_min_z for
    that sample alone; NaN falls back to region_min_z (or to no cut where there is none); without
    the switch the floors are ignored. Known values against the per-pixel rule."""
    bounds = tiny_config()
    z_lo, z_hi = bounds.workspace_lower[2], bounds.workspace_upper[2]
    low, high = z_lo + 0.25 * (z_hi - z_lo), z_lo + 0.6 * (z_hi - z_lo)
    g = torch.Generator().manual_seed(7)
    lo, hi = torch.tensor(bounds.workspace_lower), torch.tensor(bounds.workspace_upper)
    pcd = lo.view(3, 1, 1) + (hi - lo).view(3, 1, 1) * torch.rand(3, 1, 3, 8, 8, generator=g)
    floor = torch.tensor([high, float("nan"), low])
    z = pcd[:, 0, 2]

    cfg = tiny_config(region_min_z=low, region_floor_from_observation=True)
    _, valid, above = scene_geometry(pcd, cfg, floor=floor)
    assert torch.equal(above[0, 0], valid[0, 0] & (z[0] > high))
    assert torch.equal(above[1, 0], valid[1, 0] & (z[1] > low))   # NaN: the config's height
    assert torch.equal(above[2, 0], valid[2, 0] & (z[2] > low))

    no_default = tiny_config(region_floor_from_observation=True)
    _, valid, above = scene_geometry(pcd, no_default, floor=floor)
    assert torch.equal(above[0, 0], valid[0, 0] & (z[0] > high))
    assert torch.equal(above[1, 0], valid[1, 0])                  # NaN and no default: no cut
    assert scene_geometry(pcd, no_default, floor=torch.full((3,), float("nan")))[2] is None

    with pytest.raises(ValueError, match="one height per sample"):
        scene_geometry(pcd, cfg, floor=floor[:2])
    with pytest.raises(ValueError, match="found inf"):
        scene_geometry(pcd, cfg, floor=torch.tensor([low, float("inf"), low]))


def test_the_policy_reads_batch_floors_only_when_its_config_says_so():
    from conftest import SCENE_LOWER
    from patchalign import PatchAlignPolicy

    batch = make_batch(tiny_config(), 2, seed=3)
    batch["region_floor"] = torch.tensor([SCENE_LOWER[2] + 0.1, float("nan")])
    on = PatchAlignPolicy(tiny_config(region_floor_from_observation=True)).eval()
    off = PatchAlignPolicy(tiny_config()).eval()
    _, valid, cut = on.scene_geometry(batch)
    assert cut is not None and not torch.equal(cut[0], valid[0]) and torch.equal(cut[1], valid[1])
    assert off.scene_geometry(batch)[2] is None
