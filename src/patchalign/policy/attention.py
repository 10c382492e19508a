"""Attention with relative 3D rotary position encoding, and AdaLN-conditioned blocks (method.md §3).

Rotary encoding: queries and keys are rotated by angles proportional to their 3D positions,
one third of the channels per axis, frequencies ``10000^(-2k/d)``. The dot product of a
rotated query and key then depends only on the *difference* of their positions, so attention
is invariant to translating every token by the same offset.

For that to hold exactly, every rotated channel pair must stay inside one head. 3DDA rotates
the full C channels and splits heads afterwards; with C = 120 and 8 heads (15 channels per
head) some pairs straddle two heads and the invariance breaks. Here queries/keys get their own
per-head width ``qk_head_dim`` (a multiple of 6) while values keep C / heads, and
``F.scaled_dot_product_attention`` handles the different widths.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn


class RotaryPositionEncoding3D(nn.Module):
    """xyz ``(B, N, 3)`` -> (cos, sin) ``(B, 1, N, dim)`` for per-head rotary width ``dim``."""

    def __init__(self, dim: int, scale: float = 1.0):
        super().__init__()
        if dim % 6:
            raise ValueError(f"rotary width must be a multiple of 6, got {dim}")
        per_axis = dim // 3
        freqs = torch.exp(torch.arange(0, per_axis, 2, dtype=torch.float32) * (-math.log(10000.0) / per_axis))
        self.register_buffer("freqs", freqs, persistent=False)  # (per_axis/2,)
        self.scale = scale

    def forward(self, xyz: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # Angles in at least fp32 (never bf16: positions need the precision), fp64 if given.
        dtype = torch.promote_types(xyz.dtype, torch.float32)
        angles = (xyz.to(dtype) * self.scale).unsqueeze(-1) * self.freqs.to(dtype)  # (B, N, 3, per_axis/2)
        angles = angles.repeat_interleave(2, dim=-1).flatten(-2)  # pairs (2i, 2i+1) share an angle
        return angles.cos().unsqueeze(1), angles.sin().unsqueeze(1)


def apply_rotary(x: torch.Tensor, cos: torch.Tensor, sin: torch.Tensor) -> torch.Tensor:
    """Rotate channel pairs of ``x (B, heads, N, dim)`` by the given angles."""
    pairs = x.unflatten(-1, (-1, 2))
    rotated = torch.stack([-pairs[..., 1], pairs[..., 0]], dim=-1).flatten(-2)
    dtype = torch.promote_types(x.dtype, cos.dtype)
    return (x.to(dtype) * cos + rotated.to(dtype) * sin).to(x.dtype)


def attend(q: torch.Tensor, k: torch.Tensor, v: torch.Tensor, mask: torch.Tensor | None, *, scale: float,
           dropout: float = 0.0) -> torch.Tensor:
    """Softmax attention ``(B, h, N, d_qk), (B, h, S, d_qk), (B, h, S, d_v) -> (B, h, N, d_v)``.

    ``mask`` (broadcastable to ``(B, h, N, S)``, bool) marks usable keys; a query with none
    gets zeros (as SDPA gives).
    """
    if q.device.type == "cpu" and q.dtype == torch.bfloat16:
        # SDPA's fused CPU kernel is slow in bf16 at these narrow head widths: forward + backward
        # lose to three plain ops on CPU (docs/experiments/speed-rlbench-targets.md); in fp32 it wins.
        scores = (q * scale) @ k.transpose(-1, -2)
        if mask is not None:
            scores = scores.masked_fill(~mask, float("-inf"))
        probs = scores.softmax(dim=-1)
        # Rows without a valid key are softmax of all -inf (NaN). Eager code checks first (the
        # check is cheaper than the pass); compiled code always fixes them (fused, and a
        # data-dependent branch would split the graph).
        if mask is not None and (torch.compiler.is_compiling() or not bool(mask.any(dim=-1).all())):
            probs = probs.nan_to_num(0.0)
        if dropout:
            probs = F.dropout(probs, dropout)
        return probs.to(v.dtype) @ v
    # SDPA's fused CPU kernel needs one head width for q, k and v; ours differ (q/k carry the
    # rotary code). Zero-padding the narrower side changes no dot product and no output
    # channel we keep, and is faster per prediction than the unfused path
    # (docs/experiments/speed-rlbench-targets.md).
    qk_dim, v_dim = q.shape[-1], v.shape[-1]
    width = max(qk_dim, v_dim)
    if qk_dim < width:
        q, k = F.pad(q, (0, width - qk_dim)), F.pad(k, (0, width - qk_dim))
    if v_dim < width:
        v = F.pad(v, (0, width - v_dim))
    out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask, dropout_p=dropout, scale=scale)
    return out[..., :v_dim]


class Attention(nn.Module):
    """Multi-head attention (self or cross) on SDPA with optional 3D rotary q/k.

    Self-attention uses one fused q/k/v projection; cross-attention one fused k/v projection
    of the context, which :meth:`project_context` can compute once and reuse (the scene does
    not change between denoising steps).
    """

    def __init__(self, dim: int, heads: int, qk_head_dim: int, *, cross: bool, dropout: float = 0.0):
        super().__init__()
        self.heads, self.qk_dim, self.v_dim = heads, qk_head_dim, dim // heads
        self.cross = cross
        qk_width = heads * qk_head_dim
        if cross:
            self.q = nn.Linear(dim, qk_width)
            self.kv = nn.Linear(dim, qk_width + dim)
        else:
            self.qkv = nn.Linear(dim, 2 * qk_width + dim)
        self.out = nn.Linear(dim, dim)
        self.dropout = dropout

    def _split(self, x: torch.Tensor, width: int) -> torch.Tensor:
        return x.unflatten(-1, (self.heads, width)).transpose(1, 2)  # (B, heads, N, width)

    def project_context(
        self, context: torch.Tensor, rotary: tuple[torch.Tensor, torch.Tensor] | None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Keys and values of a cross-attention context ``(B, S, C)``, rotated if positions given."""
        qk_width = self.heads * self.qk_dim
        kv = self.kv(context)
        k, v = self._split(kv[..., :qk_width], self.qk_dim), self._split(kv[..., qk_width:], self.v_dim)
        if rotary is not None:
            k = apply_rotary(k, *rotary)
        return k, v

    def forward(
        self,
        x: torch.Tensor,
        *,
        context: torch.Tensor | None = None,
        context_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
        rotary_x: tuple[torch.Tensor, torch.Tensor] | None = None,
        rotary_context: tuple[torch.Tensor, torch.Tensor] | None = None,
        key_valid: torch.Tensor | None = None,
        num_queries: int | None = None,
    ) -> torch.Tensor:
        """
        Args:
            x: ``(B, N, C)`` queries (and keys/values for self-attention).
            context / context_kv: cross-attention context ``(B, S, C)`` or its projected k, v.
            rotary_x / rotary_context: (cos, sin) from :class:`RotaryPositionEncoding3D`.
            key_valid: ``(B, S)`` bool; False keys are ignored.
            num_queries: self-attention only: only the first ``n`` tokens query (all N are
                keys/values); the output is ``(B, n, C)``, equal to the first n rows of the
                full output.
        """
        qk_width = self.heads * self.qk_dim
        if self.cross:
            q = self._split(self.q(x), self.qk_dim)
            if context_kv is None:
                if context is None:
                    raise ValueError("cross-attention needs a context")
                context_kv = self.project_context(context, rotary_context)
            k, v = context_kv
        else:
            qkv = self.qkv(x)
            q = self._split(qkv[:, :num_queries, :qk_width], self.qk_dim)
            k = self._split(qkv[..., qk_width: 2 * qk_width], self.qk_dim)
            v = self._split(qkv[..., 2 * qk_width:], self.v_dim)
            if rotary_x is not None:
                k = apply_rotary(k, *rotary_x)
                rotary_x = tuple(r[:, :, :num_queries] for r in rotary_x)
        if rotary_x is not None:
            q = apply_rotary(q, *rotary_x)
        mask = None if key_valid is None else key_valid[:, None, None, :]
        dropout = self.dropout if self.training else 0.0
        out = attend(q, k, v, mask, scale=1.0 / math.sqrt(self.qk_dim), dropout=dropout)
        return self.out(out.transpose(1, 2).flatten(-2))


class AdaLayerNorm(nn.Module):
    """LayerNorm whose scale and shift come from a conditioning vector (zero-initialised, so
    every conditioned block starts as a plain LayerNorm)."""

    def __init__(self, dim: int, cond_dim: int | None):
        super().__init__()
        self.norm = nn.LayerNorm(dim, elementwise_affine=cond_dim is None)
        self.modulation = None
        if cond_dim is not None:
            self.modulation = nn.Sequential(nn.SiLU(), nn.Linear(cond_dim, 2 * dim))
            nn.init.zeros_(self.modulation[1].weight)
            nn.init.zeros_(self.modulation[1].bias)

    def forward(self, x: torch.Tensor, cond: torch.Tensor | None = None) -> torch.Tensor:
        x = self.norm(x)
        if self.modulation is None:
            return x
        scale, shift = self.modulation(cond).unsqueeze(1).chunk(2, dim=-1)
        return x * (1 + scale) + shift


class AttentionBlock(nn.Module):
    """Pre-norm residual block: (AdaLN) attention then (AdaLN) feed-forward."""

    def __init__(self, dim: int, heads: int, qk_head_dim: int, *, cross: bool, cond_dim: int | None,
                 ffn_multiplier: int = 4, dropout: float = 0.0):
        super().__init__()
        self.norm_attn = AdaLayerNorm(dim, cond_dim)
        self.norm_context = nn.LayerNorm(dim) if cross else None
        self.attn = Attention(dim, heads, qk_head_dim, cross=cross, dropout=dropout)
        self.norm_ffn = AdaLayerNorm(dim, cond_dim)
        self.ffn = nn.Sequential(
            nn.Linear(dim, ffn_multiplier * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(ffn_multiplier * dim, dim)
        )

    def project_context(self, context: torch.Tensor, rotary_context) -> tuple[torch.Tensor, torch.Tensor]:
        return self.attn.project_context(self.norm_context(context), rotary_context)

    def forward(
        self,
        x: torch.Tensor,
        cond: torch.Tensor | None = None,
        *,
        context: torch.Tensor | None = None,
        context_kv: tuple[torch.Tensor, torch.Tensor] | None = None,
        rotary_x=None,
        rotary_context=None,
        key_valid: torch.Tensor | None = None,
        num_queries: int | None = None,
    ) -> torch.Tensor:
        """``(B, N, C)`` -> ``(B, N, C)``, or ``(B, n, C)`` with ``num_queries=n`` (self-attention
        only): the first n tokens' outputs, all N tokens as keys/values. A last layer whose other
        outputs nobody reads skips their attention rows and feed-forward (exact)."""
        if num_queries is not None and self.norm_context is not None:
            raise ValueError("num_queries applies to self-attention blocks only")
        if self.norm_context is not None and context_kv is None:
            context_kv = self.project_context(context, rotary_context)
        attn = self.attn(
            self.norm_attn(x, cond), context_kv=context_kv, rotary_x=rotary_x, key_valid=key_valid,
            num_queries=num_queries,
        )
        x = x[:, :num_queries] + attn
        return x + self.ffn(self.norm_ffn(x, cond))
