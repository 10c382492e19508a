"""Point-cloud sampling: farthest point sampling, k nearest neighbours, gathers.

This module builds the local geometric regions of the geometric branch
(method.md §2b): farthest point sampling (FPS) picks the region centers and
each center takes its M nearest neighbours; ``nearest_index`` is the
patch-to-center lookup of the nearest-neighbour fusion (§2c). It only knows
about xyz tensors, never about images, CLIP or policies.

Conventions shared by every function here:

* Clouds are batched, ``(B, N, 3)``; indices are ``int64`` into the N axis.
* A point is *valid* when its ``valid`` mask entry is True (all True when no
  mask is given) **and** all three coordinates are finite. Invalid points are
  never returned, whatever the backend.
* All functions are batched tensor ops that run on CPU and CUDA. The CPU
  library backends (``fpsample`` for FPS, SciPy's k-d tree for kNN) work one
  cloud at a time because that is how those libraries are called; the torch
  backends never loop over the batch.

FPS semantics (identical for every backend):

* Start: the first valid point of each cloud (lowest index) with
  ``start="first"``; a uniformly drawn valid point with ``start="random"``.
* Step i picks the valid point farthest (Euclidean) from the i points chosen
  so far. Exact ties between distances may be broken differently by
  different backends; the coverage radius is the same.
* Fewer valid points than k: every valid point is chosen once, in FPS order,
  then the remaining slots repeat the start index. (In general: once every
  valid point is at distance zero from the chosen set, the start index
  repeats.) An invalid index is never used as filler.
* A cloud without any valid point raises ``ValueError`` naming its batch index.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import torch

__all__ = [
    "farthest_point_sample",
    "k_nearest",
    "nearest_index",
    "gather",
    "valid_point_mask",
    "random_valid_subset",
    "fpsample_available",
    "kdtree_available",
]

FpsBackend = Literal["auto", "torch", "fpsample"]
KnnBackend = Literal["auto", "torch", "kdtree"]
FpsStart = Literal["first", "random", "any"]

_FPS_BACKENDS = ("auto", "torch", "fpsample")
_KNN_BACKENDS = ("auto", "torch", "kdtree")
_FPS_STARTS = ("first", "random", "any")

# The torch kNN computes a (B, chunk, N) score block at a time. On CPU a block
# of about 2M floats (8 MiB) stays in cache and was measurably faster than one
# big block; on CUDA the cap only bounds memory.
_KNN_BLOCK_ELEMENTS_CPU = 1 << 21
_KNN_BLOCK_ELEMENTS_CUDA = 1 << 27


def fpsample_available() -> bool:
    """True when the ``fpsample`` package can be imported (CPU FPS backend)."""
    try:
        import fpsample  # noqa: F401
    except ImportError:
        return False
    return True


def kdtree_available() -> bool:
    """True when SciPy's ``cKDTree`` can be imported (CPU kNN backend)."""
    try:
        from scipy.spatial import cKDTree  # noqa: F401
    except ImportError:
        return False
    return True


# ---------------------------------------------------------------------------
# Input checks
# ---------------------------------------------------------------------------


def _check_cloud(xyz: torch.Tensor, name: str) -> None:
    """Raise unless ``xyz`` is a floating tensor of shape (B, N, 3) with N >= 1."""
    if not isinstance(xyz, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of shape (B, N, 3), got {type(xyz).__name__}")
    if xyz.dim() != 3 or xyz.shape[-1] != 3:
        raise ValueError(f"{name} must have shape (B, N, 3), got {tuple(xyz.shape)}")
    if not xyz.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {xyz.dtype}")
    if xyz.shape[1] == 0:
        raise ValueError(f"{name} has no points (shape {tuple(xyz.shape)})")


def _check_count(k: int, name: str = "k") -> None:
    """Raise unless ``k`` is a positive Python/NumPy integer (bools rejected)."""
    if isinstance(k, bool) or not isinstance(k, (int, np.integer)):
        raise TypeError(f"{name} must be an int, got {type(k).__name__}")
    if k < 1:
        raise ValueError(f"{name} must be >= 1, got {k}")


def _work_dtype(xyz: torch.Tensor) -> torch.dtype:
    """float64 stays float64; float16/bfloat16 are promoted to float32 for distances."""
    return torch.float64 if xyz.dtype == torch.float64 else torch.float32


def valid_point_mask(xyz: torch.Tensor, valid: torch.Tensor | None = None) -> torch.Tensor:
    """Combine a validity mask with finiteness of the coordinates.

    Args:
        xyz: (B, N, 3) points.
        valid: optional (B, N) bool mask; None means every point is wanted.

    Returns:
        (B, N) bool: ``valid`` and all three coordinates finite.
    """
    _check_cloud(xyz, "xyz")
    finite = torch.isfinite(xyz).all(dim=-1)
    if valid is None:
        return finite
    if not isinstance(valid, torch.Tensor):
        raise TypeError(f"valid must be a torch.Tensor of shape (B, N), got {type(valid).__name__}")
    if valid.dtype != torch.bool:
        raise ValueError(f"valid must be a bool tensor, got dtype {valid.dtype}")
    if tuple(valid.shape) != tuple(xyz.shape[:2]):
        raise ValueError(
            f"valid must have shape (B, N) = {tuple(xyz.shape[:2])} to match the points, got {tuple(valid.shape)}"
        )
    if valid.device != xyz.device:
        raise ValueError(f"valid is on {valid.device} but the points are on {xyz.device}")
    return valid & finite


def _require_valid_counts(mask: torch.Tensor, minimum: int, what: str) -> torch.Tensor:
    """Return per-cloud valid counts (B,), raising if any cloud has fewer than ``minimum``."""
    counts = mask.sum(dim=1)
    short = torch.nonzero(counts < minimum).flatten().tolist()
    if short:
        have = counts[short].tolist()
        detail = ", ".join(f"batch index {b}: {n}" for b, n in zip(short[:8], have[:8]))
        more = f" (and {len(short) - 8} more)" if len(short) > 8 else ""
        if minimum == 1:
            raise ValueError(
                f"{what}: cloud(s) without any valid point (mask False or xyz non-finite everywhere): "
                f"{detail}{more}"
            )
        raise ValueError(f"{what} needs at least {minimum} valid points per cloud; got {detail}{more}")
    return counts


# ---------------------------------------------------------------------------
# Farthest point sampling
# ---------------------------------------------------------------------------


def _start_indices(
    mask: torch.Tensor, start: FpsStart, generator: torch.Generator | None
) -> torch.Tensor:
    """(B,) int64 index of the first point of each FPS run (always a valid point)."""
    if start == "first":
        n = mask.shape[1]
        positions = torch.arange(n, device=mask.device).expand_as(mask)
        # The lowest valid index; invalid entries are pushed past the end.
        return torch.where(mask, positions, n).amin(dim=1)
    # multinomial over the valid points draws one uniformly per cloud.
    return torch.multinomial(mask.to(torch.float32), 1, generator=generator).squeeze(1)


def farthest_point_sample(
    xyz: torch.Tensor,
    k: int,
    valid: torch.Tensor | None = None,
    *,
    backend: FpsBackend = "auto",
    start: FpsStart = "first",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Exact farthest point sampling of ``k`` points per cloud.

    See the module docstring for the full semantics (start point, ties,
    fewer valid points than k).

    Args:
        xyz: (B, N, 3) points (any unit; metres in patchalign). Non-finite
            points are treated as invalid.
        k: number of samples per cloud (>= 1; may exceed the valid count).
        valid: optional (B, N) bool mask of usable points.
        backend: "torch" (pure torch, CPU or CUDA), "fpsample" (CPU library,
            exact ``fps_sampling``, float32 distances), or "auto": fpsample
            for CPU tensors when it is installed, torch otherwise (always
            torch on CUDA).
        start: "first" (deterministic: the first valid point), "random"
            (a valid point drawn with ``generator``) or "any" (deterministic,
            but the start is left to the backend: on CPU with fpsample this
            runs its bucket/k-d-tree FPS, exact FPS and faster than
            ``fps_sampling``, starting from a point of its own choosing;
            elsewhere it is "first"). The policy uses "any": it needs an
            exact, deterministic FPS, not a particular first point.
        generator: torch generator for ``start="random"``; it must live on
            the device of ``xyz``.

    Returns:
        (B, k) int64 indices into N, on the device of ``xyz``; entry 0 is the
        start point.

    Raises:
        ValueError: bad shapes/dtypes, unknown backend or start, or a cloud
            with zero valid points (the message names its batch index).
    """
    _check_cloud(xyz, "xyz")
    _check_count(k)
    if backend not in _FPS_BACKENDS:
        raise ValueError(f"backend must be one of {_FPS_BACKENDS}, got {backend!r}")
    if start not in _FPS_STARTS:
        raise ValueError(f"start must be one of {_FPS_STARTS}, got {start!r}")
    k = int(k)
    mask = valid_point_mask(xyz, valid)
    _require_valid_counts(mask, 1, "farthest_point_sample")
    if start == "any":
        if backend in ("auto", "fpsample") and xyz.device.type == "cpu" and fpsample_available():
            return _fps_bucket(xyz, k, mask)
        start = "first"
    start_idx = _start_indices(mask, start, generator)

    if backend == "auto":
        use_library = xyz.device.type == "cpu" and fpsample_available()
        backend = "fpsample" if use_library else "torch"
    if backend == "fpsample":
        return _fps_fpsample(xyz, k, mask, start_idx)
    return _fps_torch(xyz, k, mask, start_idx)


def _fps_torch(xyz: torch.Tensor, k: int, mask: torch.Tensor, start_idx: torch.Tensor) -> torch.Tensor:
    """Iterative FPS vectorised over the batch; one Python step per sample.

    Keeps, for every point, its squared distance to the nearest chosen point
    and picks the argmax. Coordinates are stored as (B, 3, N) so each
    per-axis difference is a contiguous row, and every step writes into
    preallocated buffers, which is what makes it fast on CPU (docs/experiments/speed-point-ops.md).
    """
    batch, n, _ = xyz.shape
    dtype = _work_dtype(xyz)
    device = xyz.device
    # Invalid points get zero coordinates (no NaN in the arithmetic) and a
    # distance of -inf, so the argmax never reaches them.
    planar = torch.where(mask.unsqueeze(-1), xyz.detach(), 0).to(dtype).transpose(1, 2).contiguous()
    nearest = torch.full((batch, n), math.inf, dtype=dtype, device=device)
    nearest.masked_fill_(~mask, -math.inf)

    # Row i holds the i-th pick and the distance it had when picked; writing
    # them with out= avoids a copy per step.
    picks = torch.empty((k, batch), dtype=torch.int64, device=device)
    gaps = torch.empty((k, batch), dtype=dtype, device=device)
    picks[0] = start_idx
    gaps[0] = math.inf
    diff = torch.empty((batch, 3, n), dtype=dtype, device=device)
    sq_dist = torch.empty((batch, n), dtype=dtype, device=device)
    current = start_idx
    for i in range(1, k):
        center = torch.gather(planar, 2, current.view(batch, 1, 1).expand(batch, 3, 1))
        torch.sub(planar, center, out=diff)
        diff.mul_(diff)
        torch.sum(diff, dim=1, out=sq_dist)
        torch.minimum(nearest, sq_dist, out=nearest)
        torch.max(nearest, dim=1, out=(gaps[i], picks[i]))
        current = picks[i]

    idx = picks.t()
    # A pick at distance zero means every valid point is already covered
    # (fewer valid points than k): repeat the start index, as documented.
    covered = gaps.t() <= 0
    return torch.where(covered, start_idx.unsqueeze(1), idx).contiguous()


def _fps_fpsample(xyz: torch.Tensor, k: int, mask: torch.Tensor, start_idx: torch.Tensor) -> torch.Tensor:
    """FPS with ``fpsample.fps_sampling`` (exact, float32), one cloud at a time.

    ``fpsample.bucket_fps_kdline_sampling`` is faster and also
    exact FPS, but (fpsample 1.0.2) it does not start at ``start_idx``: the
    index is taken in its internal k-d ordering, so it starts at some other
    point and cannot reproduce the documented start. It is therefore not used.
    """
    try:
        import fpsample
    except ImportError as err:
        raise ImportError("backend='fpsample' needs the fpsample package (pip install fpsample)") from err
    if xyz.device.type != "cpu":
        raise ValueError(f"backend='fpsample' runs on CPU tensors only, got a tensor on {xyz.device}")

    points = xyz.detach().to(torch.float32).numpy()
    usable = mask.numpy()
    starts = start_idx.numpy()
    batch, n, _ = points.shape
    out = np.empty((batch, k), dtype=np.int64)
    for b in range(batch):
        members = np.flatnonzero(usable[b])
        if members.size == n:
            cloud, local_start = points[b], int(starts[b])
        else:
            # Compact the cloud so that the library only sees valid points.
            cloud = points[b, members]
            local_start = int(np.searchsorted(members, starts[b]))
        take = min(k, members.size)
        local = fpsample.fps_sampling(cloud, take, start_idx=local_start).astype(np.int64)
        out[b, :take] = local if members.size == n else members[local]
        out[b, take:] = starts[b]
    return torch.from_numpy(out)


def _fps_bucket(xyz: torch.Tensor, k: int, mask: torch.Tensor) -> torch.Tensor:
    """Exact FPS with fpsample's bucket k-d tree variant (start chosen by the library).

    ``start_idx=0`` makes it deterministic: it starts at the first point of its internal
    k-d ordering, which is not point 0 of the cloud.
    """
    import fpsample

    points = xyz.detach().to(torch.float32).numpy()
    usable = mask.numpy()
    batch = points.shape[0]
    out = np.empty((batch, k), dtype=np.int64)
    for b in range(batch):
        members = np.flatnonzero(usable[b])
        take = min(k, members.size)
        cloud = points[b] if members.size == points.shape[1] else points[b, members]
        if take == members.size or take < 2:  # nothing to choose: every valid point (or one) is taken
            local = np.arange(take, dtype=np.int64)
        else:
            # bucket size 2**h must not exceed the cloud; h = 7 is fpsample's advice for ~4k points
            h = max(1, min(7, int(np.log2(members.size)) - 1))
            local = fpsample.bucket_fps_kdline_sampling(cloud, take, h=h, start_idx=0).astype(np.int64)
        chosen = local if members.size == points.shape[1] else members[local]
        out[b, :take] = chosen
        out[b, take:] = chosen[0]
    return torch.from_numpy(out)


# ---------------------------------------------------------------------------
# k nearest neighbours
# ---------------------------------------------------------------------------


def _check_query(query: torch.Tensor, points: torch.Tensor) -> None:
    """Raise unless query (B, Q, 3) matches points (B, N, 3) and is finite."""
    _check_cloud(points, "points")
    if not isinstance(query, torch.Tensor):
        raise TypeError(f"query must be a torch.Tensor of shape (B, Q, 3), got {type(query).__name__}")
    if query.dim() != 3 or query.shape[-1] != 3:
        raise ValueError(f"query must have shape (B, Q, 3), got {tuple(query.shape)}")
    if query.shape[0] != points.shape[0]:
        raise ValueError(f"query batch {query.shape[0]} does not match points batch {points.shape[0]}")
    if query.device != points.device:
        raise ValueError(f"query is on {query.device} but points are on {points.device}")
    if not query.is_floating_point():
        raise ValueError(f"query must be a floating-point tensor, got dtype {query.dtype}")
    bad = ~torch.isfinite(query).all(dim=-1)
    if bool(bad.any()):
        b, q = torch.nonzero(bad)[0].tolist()
        raise ValueError(
            f"query has {int(bad.sum())} non-finite point(s) (first at batch {b}, query {q}); "
            "drop or mask them before the neighbour search"
        )


def k_nearest(
    query: torch.Tensor,
    points: torch.Tensor,
    k: int,
    valid: torch.Tensor | None = None,
    *,
    backend: KnnBackend = "auto",
) -> torch.Tensor:
    """Indices of the ``k`` nearest valid points of every query, nearest first.

    Args:
        query: (B, Q, 3) query positions; must be finite.
        points: (B, N, 3) candidate points; non-finite ones are invalid.
        k: neighbours per query (>= 1).
        valid: optional (B, N) bool mask of usable points.
        backend: "torch" (exact brute force in blocks, CPU or CUDA), "kdtree"
            (SciPy ``cKDTree``, CPU, float64 distances), or "auto": the k-d
            tree for CPU tensors when SciPy is installed (faster than the best brute
            force on CPU, docs/experiments/speed-point-ops.md), torch otherwise.

    Returns:
        (B, Q, k) int64 indices into N, sorted by increasing distance. Only
        distance ties may be ordered differently by different backends.

    Raises:
        ValueError: bad shapes, non-finite queries, unknown backend, or a
            cloud with fewer than k valid points (names the batch index).
    """
    _check_query(query, points)
    _check_count(k)
    if backend not in _KNN_BACKENDS:
        raise ValueError(f"backend must be one of {_KNN_BACKENDS}, got {backend!r}")
    k = int(k)
    mask = valid_point_mask(points, valid)
    _require_valid_counts(mask, k, f"k_nearest with k={k}")
    if query.shape[1] == 0:
        return torch.empty((query.shape[0], 0, k), dtype=torch.int64, device=query.device)

    if backend == "auto":
        backend = "kdtree" if points.device.type == "cpu" and kdtree_available() else "torch"
    if backend == "kdtree":
        return _knn_kdtree(query, points, k, mask)
    return _knn_torch(query, points, k, mask)


def _knn_torch(query: torch.Tensor, points: torch.Tensor, k: int, mask: torch.Tensor) -> torch.Tensor:
    """Brute-force kNN: |p|^2 - 2 q.p scores by batched matmul, top-k, exact re-sort.

    Dropping |q|^2 leaves the ranking per query unchanged and saves a pass.
    Both clouds are first centred on the valid points' mean so the expanded
    form loses little precision far from the origin (a workspace at z ~ 1 m).
    The k winners are then re-sorted by directly computed distances, so the
    returned order is exact, not the order of the expanded form.
    """
    batch, n_query, _ = query.shape
    n_points = points.shape[1]
    dtype = _work_dtype(points)
    weights = mask.unsqueeze(-1).to(dtype)
    safe_points = torch.where(mask.unsqueeze(-1), points.detach(), 0).to(dtype)
    centre = (safe_points * weights).sum(dim=1, keepdim=True) / weights.sum(dim=1, keepdim=True)
    pts = (safe_points - centre) * weights  # invalid points sit at 0 ...
    qry = query.detach().to(dtype) - centre
    sq_norm = (pts * pts).sum(dim=-1)
    sq_norm.masked_fill_(~mask, math.inf)  # ... and score +inf, so top-k skips them
    sq_norm = sq_norm.unsqueeze(1)  # (B, 1, N)
    pts_t = pts.transpose(1, 2)  # (B, 3, N)

    budget = _KNN_BLOCK_ELEMENTS_CPU if points.device.type == "cpu" else _KNN_BLOCK_ELEMENTS_CUDA
    chunk = max(1, budget // max(1, batch * n_points))
    blocks = []
    for lo in range(0, n_query, chunk):
        scores = torch.baddbmm(sq_norm, qry[:, lo : lo + chunk], pts_t, alpha=-2.0)
        blocks.append(scores.topk(k, dim=-1, largest=False, sorted=False).indices)
    idx = torch.cat(blocks, dim=1)  # (B, Q, k)

    neighbours = gather(pts, idx)  # (B, Q, k, 3)
    exact = (neighbours - qry.unsqueeze(2)).square().sum(dim=-1)
    order = exact.argsort(dim=-1, stable=True)
    return idx.gather(-1, order)


def _knn_kdtree(query: torch.Tensor, points: torch.Tensor, k: int, mask: torch.Tensor) -> torch.Tensor:
    """kNN with SciPy's cKDTree, one cloud at a time (tree built per call)."""
    try:
        from scipy.spatial import cKDTree
    except ImportError as err:
        raise ImportError("backend='kdtree' needs SciPy (pip install scipy)") from err
    if points.device.type != "cpu":
        raise ValueError(f"backend='kdtree' runs on CPU tensors only, got a tensor on {points.device}")

    pts = points.detach().to(torch.float64).numpy()
    qry = query.detach().to(torch.float64).numpy()
    usable = mask.numpy()
    batch, n_query, _ = qry.shape
    n_points = pts.shape[1]
    # Follow torch's thread setting so a benchmark's set_num_threads holds.
    workers = max(1, torch.get_num_threads())
    out = np.empty((batch, n_query, k), dtype=np.int64)
    for b in range(batch):
        members = np.flatnonzero(usable[b])
        cloud = pts[b] if members.size == n_points else pts[b, members]
        _, local = cKDTree(cloud).query(qry[b], k=k, workers=workers)
        local = np.asarray(local, dtype=np.int64).reshape(n_query, k)
        out[b] = local if members.size == n_points else members[local]
    return torch.from_numpy(out)


def nearest_index(
    query: torch.Tensor,
    points: torch.Tensor,
    valid: torch.Tensor | None = None,
    *,
    backend: KnnBackend = "auto",
) -> torch.Tensor:
    """Index of the nearest valid point of every query (the fusion's k*).

    Args:
        query: (B, Q, 3) finite query positions.
        points: (B, N, 3) candidates; non-finite ones are invalid.
        valid: optional (B, N) bool mask.
        backend: as in :func:`k_nearest`.

    Returns:
        (B, Q) int64 indices into N.
    """
    return k_nearest(query, points, 1, valid, backend=backend)[..., 0]


# ---------------------------------------------------------------------------
# Gathers and subsets
# ---------------------------------------------------------------------------


def gather(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """Pick rows of a batched point set by index, keeping autograd to ``points``.

    Args:
        points: (B, N, C) per-point values (xyz, features, ...).
        idx: (B, ...) integer indices into N, any number of trailing dims.

    Returns:
        (B, ..., C): ``out[b, i, j, :] = points[b, idx[b, i, j], :]``.

    Raises:
        ValueError: mismatched batch, non-integer or out-of-range indices.
    """
    if points.dim() != 3:
        raise ValueError(f"points must have shape (B, N, C), got {tuple(points.shape)}")
    if idx.dim() < 1 or idx.shape[0] != points.shape[0]:
        raise ValueError(f"idx must have shape (B, ...) with B = {points.shape[0]}, got {tuple(idx.shape)}")
    if idx.dtype.is_floating_point or idx.dtype.is_complex or idx.dtype == torch.bool:
        raise ValueError(f"idx must be an integer tensor, got dtype {idx.dtype}")
    if idx.device != points.device:
        raise ValueError(f"idx is on {idx.device} but points are on {points.device}")
    batch, n, channels = points.shape
    flat = idx.reshape(batch, -1).to(torch.int64)
    # One reduction and one host sync. Inside torch.compile the check is left to torch.gather
    # itself (it raises on out-of-range indices too, less readably): a host sync there would
    # split the graph.
    if flat.numel() > 0 and not torch.compiler.is_compiling():
        low, high = torch.stack(torch.aminmax(flat)).tolist()
        if low < 0 or high >= n:
            raise ValueError(f"idx out of range for N = {n}: min {low}, max {high}")
    picked = torch.gather(points, 1, flat.unsqueeze(-1).expand(batch, flat.shape[1], channels))
    return picked.reshape(*idx.shape, channels)


def random_valid_subset(
    valid: torch.Tensor, n: int, *, generator: torch.Generator | None = None
) -> torch.Tensor:
    """Draw ``n`` valid indices per row, uniformly without replacement.

    This is the "downsample to N' points" step before FPS (method.md §2b):
    it turns clouds with different numbers of valid points into a fixed-size
    batch. A row with m < n valid points returns each of them once, in random
    order, then cycles through that same order again until n are filled.

    Args:
        valid: (B, N) bool mask of usable points.
        n: points per row (>= 1).
        generator: torch generator on the mask's device, for reproducibility.

    Returns:
        (B, n) int64 indices into N, all of valid points.

    Raises:
        ValueError: bad mask, or a row without any valid point.
    """
    if not isinstance(valid, torch.Tensor) or valid.dtype != torch.bool or valid.dim() != 2:
        raise ValueError("valid must be a (B, N) bool tensor")
    _check_count(n, "n")
    counts = _require_valid_counts(valid, 1, "random_valid_subset")
    keys = torch.rand(valid.shape, generator=generator, device=valid.device)
    keys.masked_fill_(~valid, 2.0)  # invalid points sort after every valid one
    # Only the first min(n, count) of the random order are ever read: a partial sort (topk)
    # gives them for much less than an argsort of all N keys.
    k = min(int(n), valid.shape[1])
    order = keys.topk(k, dim=1, largest=False, sorted=True).indices
    columns = torch.arange(int(n), device=valid.device).unsqueeze(0) % counts.unsqueeze(1)
    return order.gather(1, columns)
