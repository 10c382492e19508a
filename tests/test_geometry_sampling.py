"""Tests of patchalign.geometry.sampling: FPS, kNN, gather, random subsets.

FPS is checked against its definition (each pick is the farthest valid point
from the picks before it) rather than against fixed indices, so that distance
ties cannot make a correct backend fail; kNN against a float64 brute force.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from patchalign.geometry import (
    farthest_point_sample,
    fpsample_available,
    gather,
    k_nearest,
    kdtree_available,
    nearest_index,
    random_valid_subset,
    valid_point_mask,
)

FPS_BACKENDS = [
    "torch",
    pytest.param("fpsample", marks=pytest.mark.skipif(not fpsample_available(), reason="fpsample not installed")),
]
KNN_BACKENDS = [
    "torch",
    pytest.param("kdtree", marks=pytest.mark.skipif(not kdtree_available(), reason="scipy not installed")),
]
needs_cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")


def _cloud(batch: int, n: int, seed: int, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    return torch.rand(batch, n, 3, generator=torch.Generator().manual_seed(seed), dtype=dtype)


def _assert_fps_property(xyz: torch.Tensor, mask: torch.Tensor, idx: torch.Tensor, rtol: float = 1e-5) -> None:
    """Every pick i >= 1 is (one of) the valid points farthest from picks 0..i-1."""
    pts = xyz.double().numpy()
    for b in range(xyz.shape[0]):
        members = np.flatnonzero(mask[b].numpy())
        chosen = idx[b].numpy()
        assert np.isin(chosen, members).all(), "an invalid point was chosen"
        nearest = np.full(members.size, np.inf)
        for i in range(1, len(chosen)):
            d = ((pts[b, members] - pts[b, chosen[i - 1]]) ** 2).sum(-1)
            nearest = np.minimum(nearest, d)
            picked = ((pts[b, chosen[:i]] - pts[b, chosen[i]]) ** 2).sum(-1).min()
            best = nearest.max()
            assert picked >= best * (1 - rtol) - 1e-12, f"batch {b} step {i}: picked {picked}, farthest {best}"


def _coverage_radius(xyz: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """(B,) largest distance from any point to its nearest chosen point."""
    centers = gather(xyz.double(), idx)
    return torch.cdist(xyz.double(), centers).amin(dim=-1).amax(dim=-1)


# --------------------------------------------------------------------------- FPS


@pytest.mark.parametrize("backend", FPS_BACKENDS)
def test_fps_each_pick_is_farthest(backend: str) -> None:
    xyz = _cloud(3, 200, seed=0)
    idx = farthest_point_sample(xyz, 40, backend=backend)
    assert idx.shape == (3, 40) and idx.dtype == torch.int64
    assert (idx[:, 0] == 0).all(), "deterministic start is the first valid point"
    assert all(len(set(row.tolist())) == 40 for row in idx), "picks must be distinct"
    _assert_fps_property(xyz, torch.ones(3, 200, dtype=torch.bool), idx)


@pytest.mark.parametrize("backend", FPS_BACKENDS)
def test_fps_never_picks_invalid_points(backend: str) -> None:
    xyz = _cloud(4, 300, seed=1)
    valid = torch.rand(4, 300, generator=torch.Generator().manual_seed(2)) > 0.5
    valid[:, :3] = False  # the start must skip leading invalid points
    xyz[0, 10] = float("nan")  # non-finite points are invalid even when the mask says True
    xyz[1, 20] = float("inf")
    valid[0, 10] = valid[1, 20] = True
    # Far-away invalid points would be picked at once if the mask were ignored.
    xyz[:, 5] = 100.0
    idx = farthest_point_sample(xyz, 32, valid, backend=backend)
    mask = valid_point_mask(xyz, valid)
    assert mask.gather(1, idx).all()
    first_valid = torch.stack([torch.nonzero(m)[0, 0] for m in mask])
    assert torch.equal(idx[:, 0], first_valid)
    _assert_fps_property(xyz, mask, idx)


def test_fps_start_any_is_exact_deterministic_and_masked() -> None:
    """start="any" (what the policy uses; fpsample's bucket FPS on CPU) is still exact FPS."""
    xyz = _cloud(3, 500, seed=4)
    valid = torch.rand(3, 500, generator=torch.Generator().manual_seed(5)) > 0.3
    xyz[:, 7] = 100.0
    valid[:, 7] = False  # a far invalid point would be picked at once if the mask were ignored
    a = farthest_point_sample(xyz, 60, valid, start="any")
    b = farthest_point_sample(xyz, 60, valid, start="any")
    assert torch.equal(a, b), "start='any' must be deterministic"
    assert all(len(set(row.tolist())) == 60 for row in a)
    _assert_fps_property(xyz, valid_point_mask(xyz, valid), a)


@pytest.mark.parametrize("backend", FPS_BACKENDS)
def test_fps_fewer_valid_points_than_k(backend: str) -> None:
    xyz = _cloud(2, 50, seed=3)
    valid = torch.zeros(2, 50, dtype=torch.bool)
    valid[0, [4, 9, 17, 30, 41]] = True
    valid[1] = True
    idx = farthest_point_sample(xyz, 8, valid, backend=backend)
    assert set(idx[0, :5].tolist()) == {4, 9, 17, 30, 41}, "every valid point once, first"
    assert idx[0, 5:].tolist() == [4, 4, 4], "then the start index repeats"
    assert len(set(idx[1].tolist())) == 8
    _assert_fps_property(xyz[:1], valid[:1], idx[:1, :5])
    # With a random start the filler is that start, not the lowest valid index.
    for seed in range(4):
        gen = torch.Generator().manual_seed(seed)
        idx = farthest_point_sample(xyz, 8, valid, backend=backend, start="random", generator=gen)
        assert set(idx[0, :5].tolist()) == {4, 9, 17, 30, 41}
        assert idx[0, 5:].tolist() == [int(idx[0, 0])] * 3


@pytest.mark.parametrize("backend", FPS_BACKENDS)
def test_fps_k_larger_than_cloud(backend: str) -> None:
    xyz = _cloud(1, 6, seed=4)
    idx = farthest_point_sample(xyz, 10, backend=backend)
    assert sorted(idx[0, :6].tolist()) == list(range(6))
    assert idx[0, 6:].tolist() == [0] * 4


@pytest.mark.parametrize("backend", FPS_BACKENDS)
def test_fps_zero_valid_cloud_names_batch_index(backend: str) -> None:
    xyz = _cloud(3, 20, seed=5)
    valid = torch.ones(3, 20, dtype=torch.bool)
    valid[1] = False
    with pytest.raises(ValueError, match="batch index 1"):
        farthest_point_sample(xyz, 4, valid, backend=backend)
    xyz[2] = float("nan")
    valid[1] = True
    with pytest.raises(ValueError, match="batch index 2"):
        farthest_point_sample(xyz, 4, backend=backend)


@pytest.mark.skipif(not fpsample_available(), reason="fpsample not installed")
@pytest.mark.parametrize("n, k", [(500, 64), (2048, 128)])
def test_fps_backends_agree(n: int, k: int) -> None:
    xyz = _cloud(4, n, seed=n)
    a = farthest_point_sample(xyz, k, backend="torch")
    b = farthest_point_sample(xyz, k, backend="fpsample")
    if not torch.equal(a, b):  # only a distance tie may separate them
        torch.testing.assert_close(_coverage_radius(xyz, a), _coverage_radius(xyz, b))
    # The same agreement on masked clouds (fpsample sees a compacted cloud).
    valid = torch.rand(4, n, generator=torch.Generator().manual_seed(7)) > 0.3
    a = farthest_point_sample(xyz, k, valid, backend="torch")
    b = farthest_point_sample(xyz, k, valid, backend="fpsample")
    assert torch.equal(a, b)


def test_fps_auto_matches_torch_and_random_start() -> None:
    xyz = _cloud(2, 300, seed=8)
    assert torch.equal(farthest_point_sample(xyz, 16), farthest_point_sample(xyz, 16, backend="torch"))
    valid = torch.rand(2, 300, generator=torch.Generator().manual_seed(9)) > 0.5
    runs = [
        farthest_point_sample(
            xyz, 16, valid, backend=backend, start="random", generator=torch.Generator().manual_seed(11)
        )
        for backend in ("auto", "torch", "auto")
    ]
    assert torch.equal(runs[0], runs[1]) and torch.equal(runs[0], runs[2])
    assert valid.gather(1, runs[0]).all()
    assert not (runs[0][:, 0] == torch.stack([torch.nonzero(v)[0, 0] for v in valid])).all()
    _assert_fps_property(xyz, valid, runs[0])


def test_fps_float64_and_grad_input() -> None:
    xyz = _cloud(2, 100, seed=12, dtype=torch.float64).requires_grad_(True)
    idx = farthest_point_sample(xyz, 10, backend="torch")
    _assert_fps_property(xyz.detach(), torch.ones(2, 100, dtype=torch.bool), idx)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(xyz=torch.rand(2, 10, 2), k=3), r"\(B, N, 3\)"),
        (dict(xyz=torch.rand(10, 3), k=3), r"\(B, N, 3\)"),
        (dict(xyz=torch.rand(2, 0, 3), k=3), "no points"),
        (dict(xyz=torch.rand(2, 10, 3), k=0), ">= 1"),
        (dict(xyz=torch.rand(2, 10, 3), k=3, backend="cuda"), "backend"),
        (dict(xyz=torch.rand(2, 10, 3), k=3, start="middle"), "start"),
        (dict(xyz=torch.rand(2, 10, 3), k=3, valid=torch.ones(2, 9, dtype=torch.bool)), "valid"),
        (dict(xyz=torch.rand(2, 10, 3), k=3, valid=torch.ones(2, 10)), "bool"),
    ],
)
def test_fps_rejects_bad_input(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        farthest_point_sample(**kwargs)


# --------------------------------------------------------------------------- kNN


def _brute_knn_dist(query: torch.Tensor, points: torch.Tensor, mask: torch.Tensor, k: int) -> torch.Tensor:
    d = torch.cdist(query.double(), torch.nan_to_num(points.double()))
    d = d.masked_fill(~mask.unsqueeze(1), float("inf"))
    return d.sort(dim=-1).values[..., :k]


@pytest.mark.parametrize("backend", KNN_BACKENDS)
def test_knn_matches_brute_force_with_mask(backend: str) -> None:
    points = _cloud(3, 400, seed=20)
    valid = torch.rand(3, 400, generator=torch.Generator().manual_seed(21)) > 0.4
    points[0, 7] = float("nan")
    valid[0, 7] = True
    query = _cloud(3, 50, seed=22)
    query[:, :10] = points[:, 100:110]  # queries on top of points
    idx = k_nearest(query, points, 16, valid, backend=backend)
    mask = valid_point_mask(points, valid)
    assert idx.shape == (3, 50, 16) and idx.dtype == torch.int64
    assert mask.gather(1, idx.flatten(1)).all(), "an invalid point was returned"
    got = (gather(points.double(), idx) - query.double().unsqueeze(2)).norm(dim=-1)
    torch.testing.assert_close(got, _brute_knn_dist(query, points, mask, 16), rtol=0, atol=1e-6)
    assert (got.diff(dim=-1) >= -1e-7).all(), "nearest first"
    assert all(len(set(row.tolist())) == 16 for row in idx.flatten(0, 1))


@pytest.mark.parametrize("backend", KNN_BACKENDS)
def test_knn_far_from_origin_stays_exact(backend: str) -> None:
    # A 5 cm cloud 10 m from the origin: the expanded |p|^2 - 2 q.p form would
    # lose the neighbour order without recentring.
    points = _cloud(2, 300, seed=23) * 0.05 + torch.tensor([10.0, -10.0, 10.0])
    query = points[:, :40].clone()
    idx = k_nearest(query, points, 8, backend=backend)
    got = (gather(points.double(), idx) - query.double().unsqueeze(2)).norm(dim=-1)
    torch.testing.assert_close(got, _brute_knn_dist(query, points, torch.ones(2, 300, dtype=torch.bool), 8),
                               rtol=0, atol=2e-6)
    assert (idx[..., 0] == torch.arange(40)).all(), "a point on a query is its own nearest"


def test_knn_backends_agree_and_auto() -> None:
    points, query = _cloud(2, 500, seed=24), _cloud(2, 64, seed=25)
    a = k_nearest(query, points, 12, backend="torch")
    auto = k_nearest(query, points, 12)
    if kdtree_available():
        b = k_nearest(query, points, 12, backend="kdtree")
        assert torch.equal(auto, b), "auto uses the k-d tree on CPU when SciPy is there"
        assert (a == b).float().mean() > 0.999  # random floats: ties are (almost) impossible
    else:
        assert torch.equal(auto, a)


@pytest.mark.parametrize("backend", KNN_BACKENDS)
def test_knn_too_few_valid_points(backend: str) -> None:
    points = _cloud(2, 30, seed=26)
    valid = torch.ones(2, 30, dtype=torch.bool)
    valid[1, 5:] = False
    with pytest.raises(ValueError, match="batch index 1"):
        k_nearest(points[:, :4], points, 6, valid, backend=backend)
    assert k_nearest(points[:, :4], points, 5, valid, backend=backend)[1].max() < 5


def test_knn_rejects_bad_input() -> None:
    points = _cloud(2, 30, seed=27)
    query = points[:, :5].clone()
    query[1, 3, 0] = float("nan")
    with pytest.raises(ValueError, match="non-finite"):
        k_nearest(query, points, 3)
    with pytest.raises(ValueError, match="batch"):
        k_nearest(points[:1, :5], points, 3)
    with pytest.raises(ValueError, match=r"\(B, Q, 3\)"):
        k_nearest(points[:, :5, :2], points, 3)
    with pytest.raises(ValueError, match="backend"):
        k_nearest(points[:, :5], points, 3, backend="faiss")


@pytest.mark.parametrize("backend", KNN_BACKENDS)
def test_nearest_index_is_argmin(backend: str) -> None:
    points, query = _cloud(2, 128, seed=28), _cloud(2, 256, seed=29)
    valid = torch.rand(2, 128, generator=torch.Generator().manual_seed(30)) > 0.5
    got = nearest_index(query, points, valid, backend=backend)
    d = torch.cdist(query.double(), points.double()).masked_fill(~valid.unsqueeze(1), float("inf"))
    assert got.shape == (2, 256)
    torch.testing.assert_close(d.gather(-1, got.unsqueeze(-1)).squeeze(-1), d.amin(dim=-1), rtol=0, atol=1e-9)


# --------------------------------------------------------------------------- gather / subsets


def test_gather_trailing_dims_and_grad() -> None:
    feats = torch.arange(2 * 5 * 3, dtype=torch.float32).reshape(2, 5, 3).requires_grad_(True)
    idx = torch.tensor([[[0, 4], [2, 2]], [[1, 3], [4, 0]]])
    out = gather(feats, idx)
    assert out.shape == (2, 2, 2, 3)
    assert torch.equal(out[1, 0, 1], feats[1, 3].detach())
    assert torch.equal(out[0, 1, 0], feats[0, 2].detach())
    out.sum().backward()
    assert feats.grad[0, 2].tolist() == [2.0, 2.0, 2.0] and feats.grad[0, 1].tolist() == [0.0, 0.0, 0.0]
    assert gather(feats, torch.tensor([[1], [2]])).shape == (2, 1, 3)


def test_gather_rejects_bad_indices() -> None:
    feats = torch.rand(2, 5, 4)
    with pytest.raises(ValueError, match="out of range"):
        gather(feats, torch.tensor([[0, 5], [1, 1]]))
    with pytest.raises(ValueError, match="out of range"):
        gather(feats, torch.tensor([[0, -1], [1, 1]]))
    with pytest.raises(ValueError, match="integer"):
        gather(feats, torch.zeros(2, 3))
    with pytest.raises(ValueError, match="B = 2"):
        gather(feats, torch.zeros(3, 3, dtype=torch.long))


def test_random_valid_subset() -> None:
    valid = torch.rand(3, 100, generator=torch.Generator().manual_seed(31)) > 0.5
    valid[2] = False
    valid[2, [3, 50, 77]] = True
    idx = random_valid_subset(valid, 20, generator=torch.Generator().manual_seed(32))
    assert idx.shape == (3, 20)
    assert valid.gather(1, idx).all()
    assert len(set(idx[0].tolist())) == 20, "without replacement when enough points"
    assert set(idx[2].tolist()) == {3, 50, 77}
    assert idx[2, 3:].tolist() == idx[2, :17].tolist(), "short rows cycle through one order"
    again = random_valid_subset(valid, 20, generator=torch.Generator().manual_seed(32))
    assert torch.equal(idx, again)
    valid[1] = False
    with pytest.raises(ValueError, match="batch index 1"):
        random_valid_subset(valid, 4)


# --------------------------------------------------------------------------- CUDA


@needs_cuda
def test_cuda_matches_cpu() -> None:
    xyz = _cloud(4, 1000, seed=40)
    valid = torch.rand(4, 1000, generator=torch.Generator().manual_seed(41)) > 0.2
    cpu = farthest_point_sample(xyz, 64, valid, backend="torch")
    gpu = farthest_point_sample(xyz.cuda(), 64, valid.cuda())  # auto -> torch on CUDA
    assert gpu.device.type == "cuda"
    torch.testing.assert_close(_coverage_radius(xyz, cpu), _coverage_radius(xyz, gpu.cpu()))
    q = gather(xyz, cpu)
    a = k_nearest(q, xyz, 16, valid, backend="torch")
    b = k_nearest(q.cuda(), xyz.cuda(), 16, valid.cuda()).cpu()
    da = (gather(xyz, a) - q.unsqueeze(2)).norm(dim=-1)
    db = (gather(xyz, b) - q.unsqueeze(2)).norm(dim=-1)
    torch.testing.assert_close(da, db)
