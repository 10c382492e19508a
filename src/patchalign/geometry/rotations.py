"""Rotation conversions: quaternions, rotation matrices and the 6D representation.

The policy denoises rotations in the 6D representation (method.md §1: the
first two columns of the rotation matrix, mapped back by Gram-Schmidt) and
outputs unit quaternions. Quaternions are xyzw everywhere inside patchalign,
but 3D Diffuser Actor silently mixed xyzw and wxyz, so every function that
reads or writes a quaternion takes the component order as a **required**
keyword (``order="xyzw"`` or ``order="wxyz"``); there is no default to fall
back on and any other value raises ``ValueError``.

Matrices act on column vectors (``x_world = R @ x_local``) and follow the
Hamilton convention: the quaternion (axis * sin(a/2), cos(a/2)) is the
right-handed rotation by angle a about the axis.
"""

from __future__ import annotations

import warnings
from typing import Literal

import torch
import torch.nn.functional as F

__all__ = [
    "QuaternionOrder",
    "quaternion_to_matrix",
    "matrix_to_quaternion",
    "matrix_to_rotation_6d",
    "rotation_6d_to_matrix",
    "quaternion_to_rotation_6d",
    "rotation_6d_to_quaternion",
    "check_unit_quaternion",
    "normalize_quaternion",
    "standardize_quaternion",
    "quaternion_angle_distance",
    "reorder_quaternion",
]

QuaternionOrder = Literal["xyzw", "wxyz"]
_ORDERS = ("xyzw", "wxyz")

# Below this norm a quaternion or a 6D column has no direction to normalise.
_DEGENERATE_NORM = 1e-8


def _check_order(order: str, name: str = "order") -> None:
    """Raise unless ``order`` is exactly "xyzw" or "wxyz"."""
    if order not in _ORDERS:
        raise ValueError(f"{name} must be 'xyzw' or 'wxyz' (no default is assumed), got {order!r}")


def _check_last_dim(t: torch.Tensor, size: int, name: str) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if t.dim() < 1 or t.shape[-1] != size:
        raise ValueError(f"{name} must have shape (..., {size}), got {tuple(t.shape)}")
    if not t.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {t.dtype}")


def _check_matrix(R: torch.Tensor, name: str = "R") -> None:
    if not isinstance(R, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(R).__name__}")
    if R.dim() < 2 or tuple(R.shape[-2:]) != (3, 3):
        raise ValueError(f"{name} must have shape (..., 3, 3), got {tuple(R.shape)}")
    if not R.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {R.dtype}")


def _check_finite(t: torch.Tensor, name: str) -> None:
    if not bool(torch.isfinite(t).all()):
        raise ValueError(f"{name} contains NaN or inf values")


def _to_xyzw(q: torch.Tensor, order: str) -> torch.Tensor:
    return q if order == "xyzw" else q[..., [1, 2, 3, 0]]


def _from_xyzw(q: torch.Tensor, order: str) -> torch.Tensor:
    return q if order == "xyzw" else q[..., [3, 0, 1, 2]]


def reorder_quaternion(q: torch.Tensor, *, src: QuaternionOrder, dst: QuaternionOrder) -> torch.Tensor:
    """Permute quaternion components from order ``src`` to order ``dst``.

    Args:
        q: (..., 4) quaternions in order ``src``.

    Returns:
        (..., 4) the same quaternions in order ``dst`` (a copy when they differ).
    """
    _check_order(src, "src")
    _check_order(dst, "dst")
    _check_last_dim(q, 4, "q")
    if src == dst:
        return q
    return _from_xyzw(_to_xyzw(q, src), dst)


def normalize_quaternion(q: torch.Tensor) -> torch.Tensor:
    """Scale quaternions to unit norm (order-independent).

    Args:
        q: (..., 4) quaternions in any order.

    Returns:
        (..., 4) unit quaternions, same order.

    Raises:
        ValueError: non-finite entries or a (near-)zero quaternion.
    """
    _check_last_dim(q, 4, "q")
    _check_finite(q, "q")
    norm = torch.linalg.vector_norm(q, dim=-1, keepdim=True)
    if bool((norm < _DEGENERATE_NORM).any()):
        raise ValueError("q contains a zero quaternion, which is not a rotation")
    return q / norm


def standardize_quaternion(q: torch.Tensor, *, order: QuaternionOrder) -> torch.Tensor:
    """Flip signs so that the scalar part is non-negative (q and -q are one rotation).

    Args:
        q: (..., 4) quaternions in ``order``.

    Returns:
        (..., 4) quaternions with w >= 0, same order.
    """
    _check_order(order)
    _check_last_dim(q, 4, "q")
    w = q[..., 3:4] if order == "xyzw" else q[..., 0:1]
    return torch.where(w < 0, -q, q)


def check_unit_quaternion(q: torch.Tensor, *, atol: float = 1e-3, name: str = "quaternion") -> None:
    """Raise ``ValueError`` unless every quaternion has norm 1 within ``atol``.

    Args:
        q: (..., 4) quaternions (any order).
        atol: allowed absolute deviation of the norm from 1.
        name: what to call the tensor in the error message.

    Raises:
        ValueError: wrong shape, non-finite entries, or a norm off by more
            than ``atol`` (the message gives the largest deviation and where).
    """
    if not isinstance(q, torch.Tensor) or q.dim() < 1 or q.shape[-1] != 4:
        shape = tuple(q.shape) if isinstance(q, torch.Tensor) else type(q).__name__
        raise ValueError(f"{name} must have shape (..., 4), got {shape}")
    if q.numel() == 0:
        return
    if not bool(torch.isfinite(q).all()):
        raise ValueError(f"{name} contains NaN or inf values")
    error = (torch.linalg.vector_norm(q.to(torch.float64), dim=-1) - 1.0).abs()
    worst = float(error.max())
    if worst > atol:
        where = tuple(int(i) for i in torch.unravel_index(error.argmax(), error.shape))
        raise ValueError(
            f"{name} is not a unit quaternion: max |norm - 1| = {worst:.3g} at index {where} "
            f"(allowed {atol:g})"
        )


def quaternion_to_matrix(q: torch.Tensor, *, order: QuaternionOrder) -> torch.Tensor:
    """Rotation matrices of quaternions (normalised first).

    Args:
        q: (..., 4) quaternions in ``order``; need not be exactly unit.
        order: "xyzw" or "wxyz" (required).

    Returns:
        (..., 3, 3) rotation matrices.

    Raises:
        ValueError: unknown order, bad shape, NaN/inf or zero quaternions.
    """
    _check_order(order)
    x, y, z, w = normalize_quaternion(_to_xyzw(q, order)).unbind(-1)
    xx, yy, zz = x * x, y * y, z * z
    xy, xz, yz = x * y, x * z, y * z
    wx, wy, wz = w * x, w * y, w * z
    rows = (
        1 - 2 * (yy + zz), 2 * (xy - wz), 2 * (xz + wy),
        2 * (xy + wz), 1 - 2 * (xx + zz), 2 * (yz - wx),
        2 * (xz - wy), 2 * (yz + wx), 1 - 2 * (xx + yy),
    )  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(*q.shape[:-1], 3, 3)


def _check_rotation(R: torch.Tensor, atol: float, name: str) -> None:
    """Raise unless R is orthonormal with det +1 within ``atol``."""
    _check_finite(R, name)
    if R.numel() == 0:
        return
    R64 = R.to(torch.float64)
    eye = torch.eye(3, dtype=torch.float64, device=R.device)
    ortho = float((R64.transpose(-1, -2) @ R64 - eye).abs().max())
    det = torch.linalg.det(R64)
    if ortho > atol or bool((det <= 0).any()):
        raise ValueError(
            f"{name} is not a rotation matrix: max |R^T R - I| = {ortho:.3g} (allowed {atol:g}), "
            f"min det = {float(det.min()):.3g}"
        )


def matrix_to_quaternion(R: torch.Tensor, *, order: QuaternionOrder, atol: float = 1e-3) -> torch.Tensor:
    """Unit quaternions of rotation matrices, with w >= 0.

    Shepperd's method: of the four quaternion components, the one with the
    largest magnitude is computed from the diagonal by a square root (well
    away from zero) and the other three from off-diagonal sums divided by it.
    This stays accurate near 180 degrees, where the naive w-first formula
    divides by ~0. At exactly 180 degrees (w = 0) q and -q both have w >= 0;
    the sign is then the one the branch produces.

    Args:
        R: (..., 3, 3) rotation matrices.
        order: "xyzw" or "wxyz" (required).
        atol: tolerance of the orthonormality check.

    Returns:
        (..., 4) unit quaternions in ``order`` with non-negative scalar part.

    Raises:
        ValueError: unknown order, bad shape, NaN/inf, or a matrix that is not
            a proper rotation within ``atol``.
    """
    _check_order(order)
    _check_matrix(R)
    _check_rotation(R, atol, "R")
    m = R.reshape(*R.shape[:-2], 9)
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = m.unbind(-1)
    # 4 * (x^2, y^2, z^2, w^2), each from the diagonal.
    four_sq = torch.stack(
        (1 + r00 - r11 - r22, 1 - r00 + r11 - r22, 1 - r00 - r11 + r22, 1 + r00 + r11 + r22), dim=-1
    )
    # Each row is 4 * component_j * (x, y, z, w): dividing it by 4 * component_j
    # gives the whole quaternion from branch j.
    candidates = torch.stack(
        (
            torch.stack((four_sq[..., 0], r01 + r10, r02 + r20, r21 - r12), dim=-1),
            torch.stack((r01 + r10, four_sq[..., 1], r12 + r21, r02 - r20), dim=-1),
            torch.stack((r02 + r20, r12 + r21, four_sq[..., 2], r10 - r01), dim=-1),
            torch.stack((r21 - r12, r02 - r20, r10 - r01, four_sq[..., 3]), dim=-1),
        ),
        dim=-2,
    )  # (..., 4 branches, 4 components xyzw)
    scale = 2.0 * torch.sqrt(four_sq.clamp_min(0.1))  # 4 * |component_j|; the clamp only guards unused branches
    branch = four_sq.argmax(dim=-1)
    chosen = (candidates / scale.unsqueeze(-1)).gather(
        -2, branch[..., None, None].expand(*branch.shape, 1, 4)
    ).squeeze(-2)
    chosen = F.normalize(chosen, dim=-1)
    return _from_xyzw(standardize_quaternion(chosen, order="xyzw"), order)


def matrix_to_rotation_6d(R: torch.Tensor) -> torch.Tensor:
    """The 6D representation: first column then second column of R.

    Args:
        R: (..., 3, 3) rotation matrices.

    Returns:
        (..., 6) = [R[:, 0], R[:, 1]].
    """
    _check_matrix(R)
    return torch.cat((R[..., :, 0], R[..., :, 1]), dim=-1)


def rotation_6d_to_matrix(d6: torch.Tensor, *, degenerate: str = "raise") -> torch.Tensor:
    """Rotation matrices from 6D vectors by Gram-Schmidt.

    Column 1 is a1 / |a1|; column 2 is a2 with its column-1 part removed,
    normalised; column 3 is their cross product (so det = +1). Inputs need
    not be orthonormal (network outputs), but they must not be degenerate.

    Args:
        d6: (..., 6) = [a1 (3), a2 (3)].
        degenerate: what a 6D vector that defines no rotation (a1 = 0, or a2
            (nearly) parallel to a1) gets: ``"raise"`` (data, labels) or
            ``"complete"`` (a sampler's output, which must always be an action):
            a zero a1 becomes the x axis, and a2 the coordinate axis least
            aligned with a1, both with a warning.

    Returns:
        (..., 3, 3) rotation matrices.

    Raises:
        ValueError: NaN/inf, or (``degenerate="raise"``) a zero first column or a2
        parallel to a1.
    """
    if degenerate not in ("raise", "complete"):
        raise ValueError(f"degenerate must be 'raise' or 'complete', got {degenerate!r}")
    _check_last_dim(d6, 6, "d6")
    _check_finite(d6, "d6")
    complete = degenerate == "complete"
    a1, a2 = d6[..., :3], d6[..., 3:]
    n1 = torch.linalg.vector_norm(a1, dim=-1, keepdim=True)
    bad1 = n1 < _DEGENERATE_NORM
    if bool(bad1.any()):
        if not complete:
            raise ValueError("d6 has a zero first column; it does not define a rotation")
        warnings.warn(f"{int(bad1.sum())} 6D rotation(s) with a zero first column completed", stacklevel=2)
        a1 = torch.where(bad1, torch.tensor([1.0, 0.0, 0.0], dtype=d6.dtype, device=d6.device), a1)
        n1 = torch.linalg.vector_norm(a1, dim=-1, keepdim=True)
    b1 = a1 / n1
    u2 = a2 - (b1 * a2).sum(dim=-1, keepdim=True) * b1
    n2 = torch.linalg.vector_norm(u2, dim=-1, keepdim=True)
    # Relative to |a2|: a nearly parallel pair (within ~0.06 deg) is degenerate too, since its
    # Gram-Schmidt is dominated by rounding (an exactly parallel pair leaves |u2| ~ 1e-7 |a2|
    # in float32, and the "rotation" would fail a check downstream with a confusing message).
    limit = torch.clamp(1e-3 * torch.linalg.vector_norm(a2, dim=-1, keepdim=True), min=_DEGENERATE_NORM)
    bad2 = n2 < limit
    if bool(bad2.any()):
        if not complete:
            raise ValueError("d6 has its second column parallel to the first; it does not define a rotation")
        warnings.warn(f"{int(bad2.sum())} 6D rotation(s) with parallel columns completed", stacklevel=2)
        axis = torch.nn.functional.one_hot(b1.abs().argmin(dim=-1), 3).to(d6.dtype)
        other = axis - (b1 * axis).sum(dim=-1, keepdim=True) * b1
        u2 = torch.where(bad2, other, u2)
        n2 = torch.linalg.vector_norm(u2, dim=-1, keepdim=True)
    b2 = u2 / n2
    b3 = torch.linalg.cross(b1, b2, dim=-1)
    return torch.stack((b1, b2, b3), dim=-1)


def quaternion_to_rotation_6d(q: torch.Tensor, *, order: QuaternionOrder) -> torch.Tensor:
    """(..., 4) quaternions in ``order`` -> (..., 6) rotation representation."""
    return matrix_to_rotation_6d(quaternion_to_matrix(q, order=order))


def rotation_6d_to_quaternion(d6: torch.Tensor, *, order: QuaternionOrder, degenerate: str = "raise") -> torch.Tensor:
    """(..., 6) rotation representation -> (..., 4) unit quaternions in ``order``, w >= 0.

    ``degenerate``: see :func:`rotation_6d_to_matrix`."""
    _check_order(order)
    return matrix_to_quaternion(rotation_6d_to_matrix(d6, degenerate=degenerate), order=order)


def quaternion_angle_distance(
    q1: torch.Tensor, q2: torch.Tensor, *, order: QuaternionOrder
) -> torch.Tensor:
    """Geodesic angle between rotations, in radians in [0, pi].

    Sign-invariant (q and -q are the same rotation). Uses the atan2 form,
    4 * atan2(|q1 - q2|, |q1 + q2|) with q2's sign matched to q1, which stays
    accurate for tiny angles where acos(|<q1, q2>|) loses all precision.

    Args:
        q1, q2: (..., 4) quaternions in ``order`` (normalised here); they
            broadcast against each other.
        order: "xyzw" or "wxyz" (required; both inputs use it).

    Returns:
        (...) rotation angle of q1^-1 q2.
    """
    _check_order(order)
    p1, p2 = normalize_quaternion(q1), normalize_quaternion(q2)
    sign = torch.where((p1 * p2).sum(dim=-1, keepdim=True) < 0, -1.0, 1.0).to(p2.dtype)
    p2 = p2 * sign
    diff = torch.linalg.vector_norm(p1 - p2, dim=-1)
    total = torch.linalg.vector_norm(p1 + p2, dim=-1)
    return 4.0 * torch.atan2(diff, total)
