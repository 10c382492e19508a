"""Relative 3D rotary attention: translation invariance, and positions do matter."""

import torch

from patchalign.policy.attention import Attention, RotaryPositionEncoding3D


def _attend(attn, rotary, x, ctx, x_pos, ctx_pos):
    return attn(x, context=ctx, rotary_x=rotary(x_pos), rotary_context=rotary(ctx_pos))


def test_cross_attention_is_translation_invariant():
    torch.manual_seed(0)
    dim, heads = 120, 8  # the paper's C and heads: 15 channels per head
    attn = Attention(dim, heads, qk_head_dim=18, cross=True).double()
    rotary = RotaryPositionEncoding3D(18, scale=10.0)
    x, ctx = torch.randn(2, 5, dim).double(), torch.randn(2, 40, dim).double()
    x_pos, ctx_pos = torch.rand(2, 5, 3).double() * 2 - 1, torch.rand(2, 40, 3).double() * 2 - 1
    offset = torch.tensor([0.37, -0.81, 0.55]).double()
    a = _attend(attn, rotary, x, ctx, x_pos, ctx_pos)
    b = _attend(attn, rotary, x, ctx, x_pos + offset, ctx_pos + offset)
    assert torch.allclose(a, b, atol=1e-9)
    # control: moving only the context changes the output, so positions are really used
    c = _attend(attn, rotary, x, ctx, x_pos, ctx_pos + offset)
    assert (a - c).abs().max() > 1e-3


def test_self_attention_is_translation_invariant():
    torch.manual_seed(1)
    attn = Attention(48, 4, qk_head_dim=12, cross=False).double()
    rotary = RotaryPositionEncoding3D(12, scale=10.0)
    x, pos = torch.randn(3, 30, 48).double(), torch.rand(3, 30, 3).double()
    out = attn(x, rotary_x=rotary(pos))
    shifted = attn(x, rotary_x=rotary(pos + torch.tensor([5.0, -2.0, 1.5]).double()))
    assert torch.allclose(out, shifted, atol=1e-9)
    scaled = attn(x, rotary_x=rotary(pos * 2))
    assert (out - scaled).abs().max() > 1e-3


def test_key_mask_removes_tokens():
    torch.manual_seed(2)
    attn = Attention(48, 4, qk_head_dim=12, cross=True)
    x, ctx = torch.randn(1, 3, 48), torch.randn(1, 10, 48)
    valid = torch.ones(1, 10, dtype=torch.bool)
    valid[0, 6:] = False
    garbage = ctx.clone()
    garbage[0, 6:] = 1e3
    assert torch.allclose(attn(x, context=ctx, key_valid=valid), attn(x, context=garbage, key_valid=valid), atol=1e-5)


def test_block_with_fewer_queries_equals_the_first_rows_of_the_full_block():
    from patchalign.policy.attention import AttentionBlock

    torch.manual_seed(2)
    block = AttentionBlock(48, 4, 12, cross=False, cond_dim=48).double()
    for p in block.parameters():  # the AdaLN modulation starts at zero: make it matter
        torch.nn.init.normal_(p, std=0.2)
    rotary = RotaryPositionEncoding3D(12, scale=10.0)
    x, pos, cond = torch.randn(2, 30, 48).double(), torch.rand(2, 30, 3).double(), torch.randn(2, 48).double()
    valid = torch.rand(2, 30) > 0.2
    valid[:, :3] = True
    full = block(x, cond, rotary_x=rotary(pos), key_valid=valid)
    few = block(x, cond, rotary_x=rotary(pos), key_valid=valid, num_queries=3)
    assert few.shape == (2, 3, 48)
    assert torch.allclose(few, full[:, :3], atol=1e-10)
    # the other tokens still act as keys/values: changing one changes the queried rows
    x2 = x.clone()
    x2[:, 10] += torch.randn(48).double()  # (a constant shift would vanish in the LayerNorm)
    valid[:, 10] = True
    assert (block(x2, cond, rotary_x=rotary(pos), key_valid=valid, num_queries=3) - few).abs().max() > 1e-4


def test_bf16_cpu_attention_path_matches_sdpa_including_rows_without_keys():
    import math

    import torch.nn.functional as F

    from patchalign.policy.attention import attend

    torch.manual_seed(0)
    q, k = torch.randn(2, 3, 5, 6), torch.randn(2, 3, 7, 6)
    v = torch.randn(2, 3, 7, 4)  # narrower values than queries/keys, as in the policy
    mask = torch.rand(2, 1, 1, 7) > 0.4
    mask[1] = False  # sample 1 has no valid key: zeros, as SDPA gives
    leaves = [t.clone().requires_grad_(True) for t in (q, k, v)]
    expected = F.scaled_dot_product_attention(*[F.pad(t, (0, 2)) if t is leaves[2] else t for t in leaves],
                                              attn_mask=mask, scale=1 / math.sqrt(6))[..., :4]
    expected.square().sum().backward()
    low = [t.to(torch.bfloat16).requires_grad_(True) for t in (q, k, v)]
    out = attend(*low, mask, scale=1 / math.sqrt(6))
    out.float().square().sum().backward()
    assert out.dtype == torch.bfloat16
    assert torch.equal(out[1], torch.zeros_like(out[1]))
    assert torch.allclose(out.float(), expected, atol=0.05, rtol=0.05)
    for mine, ref in zip(low, leaves):
        assert torch.isfinite(mine.grad).all()
        assert torch.allclose(mine.grad.float(), ref.grad, atol=0.1, rtol=0.1)
    # fp32 keeps SDPA (same numbers as calling it directly)
    assert torch.allclose(attend(q, k, v, mask, scale=1 / math.sqrt(6)), expected.detach(), atol=1e-6)
