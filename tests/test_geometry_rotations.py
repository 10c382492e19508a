"""Tests of patchalign.geometry.rotations.

Known rotations in both quaternion orders, round trips, 180-degree matrices
(where a naive matrix-to-quaternion divides by zero), the xyzw/wxyz mix-up
that 3D Diffuser Actor shipped, and the 6D representation.
"""

from __future__ import annotations

import math

import pytest
import torch

from patchalign.geometry import (
    check_unit_quaternion,
    matrix_to_quaternion,
    matrix_to_rotation_6d,
    normalize_quaternion,
    quaternion_angle_distance,
    quaternion_to_matrix,
    quaternion_to_rotation_6d,
    reorder_quaternion,
    rotation_6d_to_matrix,
    rotation_6d_to_quaternion,
    standardize_quaternion,
)

ORDERS = ["xyzw", "wxyz"]
S = math.sqrt(0.5)
RZ90 = torch.tensor([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)


def _random_quaternions(n: int, seed: int) -> torch.Tensor:
    """(n, 4) random unit quaternions, xyzw, w >= 0."""
    q = torch.randn(n, 4, generator=torch.Generator().manual_seed(seed), dtype=torch.float64)
    return standardize_quaternion(q / q.norm(dim=-1, keepdim=True), order="xyzw")


def _axis_angle_matrix(axis: torch.Tensor, angle: float) -> torch.Tensor:
    """Rodrigues' formula, written independently of the module under test."""
    axis = axis.double() / axis.double().norm()
    k = torch.tensor(
        [[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]], dtype=torch.float64
    )
    return torch.eye(3, dtype=torch.float64) + math.sin(angle) * k + (1 - math.cos(angle)) * (k @ k)


def _is_rotation(R: torch.Tensor, atol: float = 1e-6) -> bool:
    eye = torch.eye(3, dtype=R.dtype).expand_as(R)
    return torch.allclose(R.transpose(-1, -2) @ R, eye, atol=atol) and bool(
        (torch.linalg.det(R) > 1 - atol).all()
    )


@pytest.mark.parametrize(
    "order, q",
    [("xyzw", [0.0, 0.0, S, S]), ("wxyz", [S, 0.0, 0.0, S])],
)
def test_90_degrees_about_z_in_both_orders(order: str, q: list[float]) -> None:
    q = torch.tensor(q, dtype=torch.float64)
    R = quaternion_to_matrix(q, order=order)
    torch.testing.assert_close(R, RZ90)
    torch.testing.assert_close(R @ torch.tensor([1.0, 0.0, 0.0], dtype=torch.float64),
                               torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64))  # right-handed
    torch.testing.assert_close(matrix_to_quaternion(RZ90, order=order), q)


def test_order_mixup_is_detected() -> None:
    # The numbers of a 90 deg z-rotation in xyzw, read as if they were wxyz,
    # give a different rotation (180 deg about (0, 1, 1)/sqrt 2): the bug
    # 3D Diffuser Actor shipped. The explicit order must keep them apart.
    numbers = torch.tensor([0.0, 0.0, S, S], dtype=torch.float64)
    right = quaternion_to_matrix(numbers, order="xyzw")
    wrong = quaternion_to_matrix(numbers, order="wxyz")
    assert not torch.allclose(right, wrong, atol=1e-3)
    torch.testing.assert_close(wrong, _axis_angle_matrix(torch.tensor([0.0, 1.0, 1.0]), math.pi))
    assert quaternion_angle_distance(
        numbers, reorder_quaternion(numbers, src="wxyz", dst="xyzw"), order="xyzw"
    ) > 1.0


@pytest.mark.parametrize("bad", ["XYZW", "wxzy", "", None, "quat"])
def test_order_must_be_named_exactly(bad) -> None:
    q = torch.tensor([0.0, 0.0, 0.0, 1.0])
    for call in (
        lambda: quaternion_to_matrix(q, order=bad),
        lambda: matrix_to_quaternion(torch.eye(3), order=bad),
        lambda: quaternion_to_rotation_6d(q, order=bad),
        lambda: rotation_6d_to_quaternion(torch.tensor([1.0, 0, 0, 0, 1, 0]), order=bad),
        lambda: quaternion_angle_distance(q, q, order=bad),
        lambda: reorder_quaternion(q, src=bad, dst="xyzw"),
        lambda: standardize_quaternion(q, order=bad),
    ):
        with pytest.raises(ValueError, match="xyzw"):
            call()


def test_order_has_no_default() -> None:
    with pytest.raises(TypeError):
        quaternion_to_matrix(torch.tensor([0.0, 0.0, 0.0, 1.0]))  # type: ignore[call-arg]
    with pytest.raises(TypeError):
        matrix_to_quaternion(torch.eye(3))  # type: ignore[call-arg]


@pytest.mark.parametrize("order", ORDERS)
def test_quaternion_matrix_round_trips(order: str) -> None:
    q_xyzw = _random_quaternions(500, seed=0)
    q = reorder_quaternion(q_xyzw, src="xyzw", dst=order)
    R = quaternion_to_matrix(q, order=order)
    assert R.shape == (500, 3, 3) and _is_rotation(R)
    back = matrix_to_quaternion(R, order=order)
    torch.testing.assert_close(back, q, atol=1e-10, rtol=0)  # w >= 0 on both sides
    torch.testing.assert_close(quaternion_to_matrix(back, order=order), R, atol=1e-12, rtol=0)
    # -q is the same rotation and must give the same matrix and the same w >= 0 quaternion.
    torch.testing.assert_close(quaternion_to_matrix(-q, order=order), R)
    torch.testing.assert_close(matrix_to_quaternion(quaternion_to_matrix(-q, order=order), order=order), q)


def test_matrix_matches_independent_axis_angle() -> None:
    gen = torch.Generator().manual_seed(1)
    for _ in range(20):
        axis = torch.randn(3, generator=gen, dtype=torch.float64)
        angle = float(torch.rand(1, generator=gen)) * math.pi
        axis_unit = axis / axis.norm()
        q = torch.cat((axis_unit * math.sin(angle / 2), torch.tensor([math.cos(angle / 2)], dtype=torch.float64)))
        torch.testing.assert_close(quaternion_to_matrix(q, order="xyzw"), _axis_angle_matrix(axis, angle))


@pytest.mark.parametrize("order", ORDERS)
def test_180_degree_rotations(order: str) -> None:
    axes = [torch.tensor(a) for a in ([1.0, 0, 0], [0, 1.0, 0], [0, 0, 1.0], [1.0, 1, 0], [1.0, -2, 3])]
    axes += list(torch.randn(20, 3, generator=torch.Generator().manual_seed(2)))
    for angle in (math.pi, math.pi - 1e-6, math.pi - 1e-3):
        R = torch.stack([_axis_angle_matrix(a, angle) for a in axes])
        q = matrix_to_quaternion(R, order=order)
        assert torch.isfinite(q).all()
        w = q[..., 3] if order == "xyzw" else q[..., 0]
        assert (w >= 0).all()
        torch.testing.assert_close(q.norm(dim=-1), torch.ones(len(axes), dtype=torch.float64))
        torch.testing.assert_close(quaternion_to_matrix(q, order=order), R, atol=1e-12, rtol=0)
    R32 = torch.diag(torch.tensor([1.0, -1.0, -1.0]))
    torch.testing.assert_close(matrix_to_quaternion(R32, order="xyzw").abs(), torch.tensor([1.0, 0.0, 0.0, 0.0]))


def test_identity_and_float32() -> None:
    for order, expected in (("xyzw", [0.0, 0, 0, 1]), ("wxyz", [1.0, 0, 0, 0])):
        q = matrix_to_quaternion(torch.eye(3), order=order)
        assert q.dtype == torch.float32
        torch.testing.assert_close(q, torch.tensor(expected))
    q32 = _random_quaternions(100, seed=3).float()
    torch.testing.assert_close(
        matrix_to_quaternion(quaternion_to_matrix(q32, order="xyzw"), order="xyzw"), q32, atol=2e-6, rtol=0
    )


def test_matrix_to_quaternion_rejects_non_rotations() -> None:
    with pytest.raises(ValueError, match="not a rotation"):
        matrix_to_quaternion(2.0 * torch.eye(3), order="xyzw")
    with pytest.raises(ValueError, match="det"):
        matrix_to_quaternion(torch.diag(torch.tensor([1.0, 1.0, -1.0])), order="xyzw")  # a reflection
    with pytest.raises(ValueError, match="NaN"):
        matrix_to_quaternion(torch.full((3, 3), float("nan")), order="xyzw")
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        matrix_to_quaternion(torch.eye(4), order="xyzw")


def test_quaternion_to_matrix_normalises_and_rejects_zero() -> None:
    q = torch.tensor([0.0, 0.0, S, S]) * 3.0
    torch.testing.assert_close(quaternion_to_matrix(q, order="xyzw"), RZ90.float())
    with pytest.raises(ValueError, match="zero quaternion"):
        quaternion_to_matrix(torch.zeros(2, 4), order="xyzw")
    with pytest.raises(ValueError, match="NaN"):
        quaternion_to_matrix(torch.tensor([float("nan"), 0, 0, 1]), order="xyzw")
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        quaternion_to_matrix(torch.zeros(3), order="xyzw")


def test_rotation_6d_round_trips() -> None:
    R = quaternion_to_matrix(_random_quaternions(200, seed=4), order="xyzw")
    d6 = matrix_to_rotation_6d(R)
    assert d6.shape == (200, 6)
    torch.testing.assert_close(d6[:, :3], R[:, :, 0])
    torch.testing.assert_close(d6[:, 3:], R[:, :, 1])
    torch.testing.assert_close(rotation_6d_to_matrix(d6), R, atol=1e-12, rtol=0)
    for order in ORDERS:
        q = matrix_to_quaternion(R, order=order)
        torch.testing.assert_close(quaternion_to_rotation_6d(q, order=order), d6, atol=1e-12, rtol=0)
        torch.testing.assert_close(rotation_6d_to_quaternion(d6, order=order), q, atol=1e-12, rtol=0)


def test_rotation_6d_gram_schmidt_of_raw_vectors() -> None:
    d6 = torch.randn(300, 6, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    R = rotation_6d_to_matrix(d6)
    assert _is_rotation(R, atol=1e-10)
    # Gram-Schmidt keeps the first column's direction and the plane of the first two.
    torch.testing.assert_close(R[:, :, 0], d6[:, :3] / d6[:, :3].norm(dim=-1, keepdim=True))
    assert ((R[:, :, 1] * d6[:, 3:]).sum(-1) > 0).all()
    torch.testing.assert_close(torch.linalg.cross(R[:, :, 0], R[:, :, 1]), R[:, :, 2])
    # Scaling either half does not change the rotation.
    torch.testing.assert_close(rotation_6d_to_matrix(torch.cat((3 * d6[:, :3], 0.5 * d6[:, 3:]), -1)), R)
    with pytest.raises(ValueError, match="parallel"):
        rotation_6d_to_matrix(torch.tensor([1.0, 0, 0, 2.0, 0, 0]))
    with pytest.raises(ValueError, match="zero first column"):
        rotation_6d_to_matrix(torch.tensor([0.0, 0, 0, 0, 1, 0]))


def test_check_unit_quaternion() -> None:
    check_unit_quaternion(_random_quaternions(10, seed=6))
    q = _random_quaternions(10, seed=6)
    q[7] *= 1.01
    with pytest.raises(ValueError, match=r"gripper quaternion.*0\.01.*\(7,\)"):
        check_unit_quaternion(q, name="gripper quaternion")
    check_unit_quaternion(q, atol=0.02)
    with pytest.raises(ValueError, match="NaN"):
        check_unit_quaternion(torch.tensor([float("nan"), 0.0, 0.0, 1.0]))
    with pytest.raises(ValueError, match=r"\(\.\.\., 4\)"):
        check_unit_quaternion(torch.zeros(2, 3))


def test_normalize_and_standardize() -> None:
    q = torch.tensor([[0.0, 0.0, 3.0, -4.0], [1.0, 2.0, 2.0, 4.0]])
    n = normalize_quaternion(q)
    torch.testing.assert_close(n.norm(dim=-1), torch.ones(2))
    torch.testing.assert_close(n[0], torch.tensor([0.0, 0.0, 0.6, -0.8]))
    torch.testing.assert_close(standardize_quaternion(n, order="xyzw")[0], torch.tensor([0.0, 0.0, -0.6, 0.8]))
    # In wxyz the scalar is the first entry, so row 0 (w = 0) stays as it is.
    torch.testing.assert_close(standardize_quaternion(n, order="wxyz"), n)
    with pytest.raises(ValueError, match="zero"):
        normalize_quaternion(torch.zeros(4))


def test_reorder_quaternion() -> None:
    q = torch.tensor([1.0, 2.0, 3.0, 4.0])  # x y z w
    assert reorder_quaternion(q, src="xyzw", dst="wxyz").tolist() == [4.0, 1.0, 2.0, 3.0]
    assert reorder_quaternion(q, src="wxyz", dst="xyzw").tolist() == [2.0, 3.0, 4.0, 1.0]
    assert reorder_quaternion(q, src="xyzw", dst="xyzw").tolist() == q.tolist()
    qs = torch.randn(5, 7, 4)
    torch.testing.assert_close(
        reorder_quaternion(reorder_quaternion(qs, src="xyzw", dst="wxyz"), src="wxyz", dst="xyzw"), qs
    )


@pytest.mark.parametrize("order", ORDERS)
def test_angle_distance(order: str) -> None:
    q = reorder_quaternion(_random_quaternions(100, seed=7), src="xyzw", dst=order)
    p = reorder_quaternion(_random_quaternions(100, seed=8), src="xyzw", dst=order)
    angle = quaternion_angle_distance(q, p, order=order)
    # Against the matrix form: the angle of R1^T R2 is acos((trace - 1) / 2).
    rel = quaternion_to_matrix(q, order=order).transpose(-1, -2) @ quaternion_to_matrix(p, order=order)
    expected = torch.acos(((rel.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1, 1))
    torch.testing.assert_close(angle, expected, atol=1e-6, rtol=0)
    torch.testing.assert_close(quaternion_angle_distance(q, -p, order=order), angle)  # sign-invariant
    torch.testing.assert_close(quaternion_angle_distance(q, q, order=order), torch.zeros(100, dtype=q.dtype))
    assert (angle >= 0).all() and (angle <= math.pi + 1e-9).all()


def test_angle_distance_known_values_and_small_angles() -> None:
    identity = torch.tensor([0.0, 0.0, 0.0, 1.0], dtype=torch.float64)
    for angle in (1e-7, 1e-4, 0.3, math.pi / 2, math.pi):
        q = torch.tensor([0.0, 0.0, math.sin(angle / 2), math.cos(angle / 2)], dtype=torch.float64)
        got = float(quaternion_angle_distance(identity, q, order="xyzw"))
        assert got == pytest.approx(angle, rel=1e-6)
    q32 = torch.tensor([0.0, 0.0, math.sin(5e-4), math.cos(5e-4)])
    assert float(quaternion_angle_distance(torch.tensor([0.0, 0, 0, 1]), q32, order="xyzw")) == pytest.approx(
        1e-3, rel=1e-3
    )


def test_degenerate_6d_raises_for_data_and_is_completed_for_samples() -> None:
    import warnings as _warnings

    from patchalign.geometry.rotations import rotation_6d_to_matrix

    d6 = torch.tensor([[1.0, 1.0, 1.0, 1.0, 1.0, 1.0],      # parallel columns (both clipped to a corner)
                       [1.0, 1.0, 1.0, 1.0, 1.0, 1.0001],   # nearly parallel
                       [0.0, 0.0, 0.0, 0.3, -0.2, 0.9],     # zero first column
                       [0.6, 0.0, 0.8, 0.0, 1.0, 0.0]])     # a proper one
    with pytest.raises(ValueError, match="parallel"):
        rotation_6d_to_matrix(d6[:1])
    with _warnings.catch_warnings(record=True) as caught:
        _warnings.simplefilter("always")
        r = rotation_6d_to_matrix(d6, degenerate="complete")
    assert len(caught) == 2
    eye = torch.eye(3).expand(4, 3, 3)
    assert torch.allclose(r.transpose(-1, -2) @ r, eye, atol=1e-5)
    assert torch.allclose(torch.linalg.det(r), torch.ones(4), atol=1e-5)
    # the first column still follows a1 where a1 is usable, and proper inputs are untouched
    assert torch.allclose(r[:2, :, 0], torch.full((2, 3), 3 ** -0.5), atol=1e-6)
    assert torch.allclose(r[3], rotation_6d_to_matrix(d6[3:]), atol=1e-7)
