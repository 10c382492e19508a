"""Tests of patchalign.geometry.cameras and patchalign.geometry.bounds.

Cameras: a known point at a known depth, projection of back-projected depth
lands on the source pixels, the OpenCV axis convention, invalid depth.
Bounds: normalise/denormalise round trip, containment, serialisation.
"""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from patchalign.geometry import (
    GNFACTOR_BOUNDS,
    WorkspaceBounds,
    depth_to_world,
    intrinsics_from_fovy,
    pixel_grid,
    project_to_pixels,
    quaternion_to_matrix,
)


def _pose(q_xyzw: list[float], t: list[float]) -> torch.Tensor:
    """4x4 camera-to-world transform from a quaternion and a camera position."""
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = quaternion_to_matrix(torch.tensor(q_xyzw, dtype=torch.float64), order="xyzw")
    T[:3, 3] = torch.tensor(t, dtype=torch.float64)
    return T


def _K(fx: float, fy: float, cx: float, cy: float) -> torch.Tensor:
    return torch.tensor([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]], dtype=torch.float64)


# --------------------------------------------------------------------------- cameras


def test_known_point_at_known_depth() -> None:
    K = _K(100.0, 120.0, 31.5, 23.5)  # 64 x 48 image, centred axis
    depth = torch.full((48, 64), 2.0, dtype=torch.float64)
    xyz = depth_to_world(depth, K, torch.eye(4, dtype=torch.float64))
    assert xyz.shape == (3, 48, 64)
    # Pixel (u=41, v=23) is 9.5 px right of and 0.5 px above the principal point.
    torch.testing.assert_close(xyz[:, 23, 41], torch.tensor([9.5 * 2 / 100, -0.5 * 2 / 120, 2.0], dtype=torch.float64))
    # A camera translated to (1, 2, 3) shifts every point by that much.
    moved = depth_to_world(depth, K, _pose([0, 0, 0, 1], [1.0, 2.0, 3.0]))
    shift = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64).view(3, 1, 1).expand(3, 48, 64)
    torch.testing.assert_close(moved - xyz, shift)


def test_opencv_axes_for_a_camera_looking_down() -> None:
    # Camera 1 m above the origin looking down world -z (as MuJoCo cameras do
    # after the diag(1, -1, -1) flip): camera x = world x, camera y (image
    # down) = world -y, camera z (forward) = world -z.
    T = torch.eye(4, dtype=torch.float64)
    T[:3, :3] = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=torch.float64))
    T[2, 3] = 1.0
    K = _K(50.0, 50.0, 10.0, 10.0)
    depth = torch.ones(21, 21, dtype=torch.float64)
    xyz = depth_to_world(depth, K, T)
    torch.testing.assert_close(xyz[:, 10, 10], torch.zeros(3, dtype=torch.float64))  # principal pixel -> origin
    assert xyz[0, 10, 20] > 0, "image right is world +x"
    assert xyz[1, 20, 10] < 0, "image down is world -y"
    uv, z = project_to_pixels(torch.tensor([[0.1, 0.0, 0.0]], dtype=torch.float64), K, T)
    torch.testing.assert_close(uv, torch.tensor([[15.0, 10.0]], dtype=torch.float64))
    torch.testing.assert_close(z, torch.tensor([1.0], dtype=torch.float64))


def test_project_back_projected_depth_lands_on_source_pixels() -> None:
    gen = torch.Generator().manual_seed(0)
    H, W = 24, 32
    K = intrinsics_from_fovy(60.0, W, H, dtype=torch.float64)
    T = _pose([0.3, -0.2, 0.1, 0.927], [0.4, -0.5, 1.2])  # a generic tilted pose
    depth = 0.5 + 2.0 * torch.rand(H, W, generator=gen, dtype=torch.float64)
    xyz = depth_to_world(depth, K, T)  # (3, H, W)
    uv, z = project_to_pixels(xyz.flatten(1).T, K, T)
    u, v = pixel_grid(H, W, dtype=torch.float64)
    torch.testing.assert_close(uv, torch.stack((u.flatten(), v.flatten()), dim=-1), atol=1e-9, rtol=0)
    torch.testing.assert_close(z, depth.flatten(), atol=1e-12, rtol=0)


def test_broadcast_leading_dims_and_float32() -> None:
    gen = torch.Generator().manual_seed(1)
    T_steps, ncam, H, W = 3, 2, 8, 10
    K = torch.stack([intrinsics_from_fovy(45.0, W, H), intrinsics_from_fovy(70.0, W, H)])  # (ncam, 3, 3)
    poses = torch.stack([_pose([0, 0, 0, 1], [0.1 * i, 0, 0]) for i in range(T_steps * ncam)]).float()
    poses = poses.reshape(T_steps, ncam, 4, 4)
    depth = 1.0 + torch.rand(T_steps, ncam, H, W, generator=gen)
    xyz = depth_to_world(depth, K, poses)
    assert xyz.shape == (T_steps, ncam, 3, H, W) and xyz.dtype == torch.float32
    one = depth_to_world(depth[2, 1], K[1], poses[2, 1])
    torch.testing.assert_close(xyz[2, 1], one)
    uv, z = project_to_pixels(xyz.flatten(-2).transpose(-1, -2), K, poses)
    assert uv.shape == (T_steps, ncam, H * W, 2) and z.shape == (T_steps, ncam, H * W)
    u, v = pixel_grid(H, W)
    torch.testing.assert_close(uv[1, 0], torch.stack((u.flatten(), v.flatten()), -1), atol=1e-3, rtol=0)


def test_invalid_depth_gives_nan_only_there() -> None:
    depth = torch.ones(4, 5)
    bad = [(0, 0, 0.0), (1, 2, -1.0), (2, 3, float("nan")), (3, 4, float("inf"))]
    for v, u, value in bad:
        depth[v, u] = value
    xyz = depth_to_world(depth, intrinsics_from_fovy(60.0, 5, 4), torch.eye(4))
    invalid = torch.isnan(xyz)
    assert invalid.all(dim=0).sum() == 4 and invalid.any(dim=0).sum() == 4
    for v, u, _ in bad:
        assert invalid[:, v, u].all()


def test_points_behind_camera_have_no_pixel() -> None:
    K = intrinsics_from_fovy(60.0, 16, 16)
    uv, z = project_to_pixels(torch.tensor([[0.0, 0.0, -1.0], [0.0, 0.0, 1.0], [0.1, 0.1, 0.0]]), K, torch.eye(4))
    assert torch.isnan(uv[0]).all() and torch.isnan(uv[2]).all()
    torch.testing.assert_close(uv[1], torch.tensor([7.5, 7.5]))
    assert z.tolist() == [-1.0, 1.0, 0.0]


def test_intrinsics_from_fovy_pixel_convention() -> None:
    K = intrinsics_from_fovy(90.0, 120, 100, dtype=torch.float64)
    torch.testing.assert_close(K, _K(50.0, 50.0, 59.5, 49.5))
    # fovy spans the image edge to edge: the rays at +-fovy/2 hit the outer
    # edges of the first and last rows, v = -0.5 and v = H - 0.5.
    edges = torch.tensor([[0.0, -1.0, 1.0], [0.0, 1.0, 1.0]], dtype=torch.float64)  # tan(45 deg) = 1
    uv, _ = project_to_pixels(edges, K, torch.eye(4, dtype=torch.float64))
    torch.testing.assert_close(uv, torch.tensor([[59.5, -0.5], [59.5, 99.5]], dtype=torch.float64))
    for bad in (0.0, 180.0, -5.0, float("nan")):
        with pytest.raises(ValueError, match="fovy"):
            intrinsics_from_fovy(bad, 10, 10)
    with pytest.raises(ValueError, match="width"):
        intrinsics_from_fovy(60.0, 0, 10)


def test_camera_inputs_are_validated() -> None:
    K, T = intrinsics_from_fovy(60.0, 8, 6), torch.eye(4)
    with pytest.raises(ValueError, match=r"\(\.\.\., H, W\)"):
        depth_to_world(torch.ones(6), K, T)
    with pytest.raises(ValueError, match=r"intrinsics.*\(\.\.\., 3, 3\)"):
        depth_to_world(torch.ones(6, 8), torch.eye(4), T)
    with pytest.raises(ValueError, match="last row"):
        depth_to_world(torch.ones(6, 8), K, torch.ones(4, 4))
    with pytest.raises(ValueError, match="rotation"):
        depth_to_world(torch.ones(6, 8), K, torch.diag(torch.tensor([2.0, 1.0, 1.0, 1.0])))
    with pytest.raises(ValueError, match="focal"):
        depth_to_world(torch.ones(6, 8), torch.diag(torch.tensor([-1.0, 1.0, 1.0])), T)
    with pytest.raises(ValueError, match="broadcast"):
        depth_to_world(torch.ones(3, 6, 8), K.expand(2, 3, 3), T)
    with pytest.raises(ValueError, match=r"\(\.\.\., N, 3\)"):
        project_to_pixels(torch.ones(5, 2), K, T)


# --------------------------------------------------------------------------- workspace bounds


def test_bounds_normalize_round_trip_torch_and_numpy() -> None:
    b = WorkspaceBounds(lower=(-1.0, 0.0, 2.0), upper=(1.0, 4.0, 3.0))
    corners = torch.tensor([[-1.0, 0.0, 2.0], [1.0, 4.0, 3.0], [0.0, 2.0, 2.5]])
    torch.testing.assert_close(b.normalize(corners), torch.tensor([[-1.0, -1, -1], [1.0, 1, 1], [0.0, 0, 0]]))
    pts = torch.randn(4, 7, 3, generator=torch.Generator().manual_seed(2), dtype=torch.float64) * 3
    torch.testing.assert_close(b.denormalize(b.normalize(pts)), pts)
    arr = pts.numpy().astype(np.float32)
    out = b.normalize(arr)
    assert isinstance(out, np.ndarray) and out.dtype == np.float32
    np.testing.assert_allclose(b.denormalize(out), arr, atol=1e-5)
    u = GNFACTOR_BOUNDS.normalize(GNFACTOR_BOUNDS.as_tensor())
    torch.testing.assert_close(u, torch.tensor([[-1.0, -1, -1], [1.0, 1, 1]]))


def test_bounds_contains_and_nan() -> None:
    b = GNFACTOR_BOUNDS
    pts = torch.tensor(
        [[0.0, 0.0, 1.0], [0.688, 0.558, 1.552], [-0.2, 0.0, 1.0], [0.0, 0.0, float("nan")], [0.0, 0.6, 1.0]]
    )
    assert b.contains(pts).tolist() == [True, True, False, False, False]
    assert b.contains(pts.numpy()).tolist() == [True, True, False, False, False]
    assert b.contains(pts.reshape(5, 1, 3)).shape == (5, 1)


def test_bounds_values_validation_and_serialisation() -> None:
    assert GNFACTOR_BOUNDS.lower == (-0.150, -0.596, 0.673)
    assert GNFACTOR_BOUNDS.upper == (0.688, 0.558, 1.552)
    b = WorkspaceBounds(lower=[0, 0, 0], upper=np.array([1, 2, 3]))  # coerced to float tuples
    assert b.lower == (0.0, 0.0, 0.0) and b.upper == (1.0, 2.0, 3.0) and b.size == (1.0, 2.0, 3.0)
    assert WorkspaceBounds.from_dict(json.loads(json.dumps(b.to_dict()))) == b
    t = b.as_tensor(dtype=torch.float64)
    assert t.shape == (2, 3) and t.dtype == torch.float64 and t[1].tolist() == [1.0, 2.0, 3.0]
    with pytest.raises(ValueError, match="lower must be < upper"):
        WorkspaceBounds(lower=(0, 0, 1), upper=(1, 1, 1))
    with pytest.raises(ValueError, match="3 numbers"):
        WorkspaceBounds(lower=(0, 0), upper=(1, 1))
    with pytest.raises(ValueError, match="finite"):
        WorkspaceBounds(lower=(0, 0, float("nan")), upper=(1, 1, 1))
    with pytest.raises(ValueError, match="keys"):
        WorkspaceBounds.from_dict({"lower": [0, 0, 0], "max": [1, 1, 1]})
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        b.normalize(torch.zeros(4, 2))
    with pytest.raises(Exception):
        b.lower = (1.0, 1.0, 1.0)  # type: ignore[misc]  # frozen
