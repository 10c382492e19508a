"""benchmarks/roofline.py: the FLOP count it divides by the machine's peak (no timing asserted)."""

import torch

from conftest import load_benchmark_script


def _roofline():
    return load_benchmark_script("roofline")


def test_flop_count_of_a_matmul_and_a_convolution_is_the_textbook_number():
    roofline = _roofline()
    a, b = torch.randn(6, 5), torch.randn(5, 7)
    total, _ = roofline.count_flops(lambda: a @ b)
    assert total == 2 * 6 * 5 * 7
    conv, x = torch.nn.Conv2d(3, 4, 3, padding=1, bias=False), torch.randn(2, 3, 8, 8)
    with torch.no_grad():
        total, _ = roofline.count_flops(lambda: conv(x))
    assert total == 2 * 2 * 8 * 8 * 4 * 3 * 9


def test_model_flops_split_into_parts_and_the_baseline_has_no_pointnet():
    roofline = _roofline()
    ours = roofline.model_flops("smoke", None, 2)
    base = roofline.model_flops("smoke", "baseline", 2)
    for m in (ours, base):
        assert m["train_step_flops"] > m["predict_encode_flops"] > m["predict_denoise_step_flops"] > 0
        assert all(v >= 0 for v in m["train_parts"].values())
        assert abs(sum(m["train_parts"].values()) - m["train_step_flops"]) < 1e-6 * m["train_step_flops"]
    pointnet = "region PointNet (incl. recomputation)"
    assert ours["train_parts"][pointnet] > 0 and base["train_parts"][pointnet] == 0
    # The frozen backbone is the same network in both variants.
    assert ours["train_parts"]["frozen CLIP RN50"] == base["train_parts"]["frozen CLIP RN50"] > 0
