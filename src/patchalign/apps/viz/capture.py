"""One forward of the policy's scene encoder, kept by hooks: the fusion's SceneTokens and the
attention of the first cross-attention layer, recomputed from that layer's own weights."""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any


if TYPE_CHECKING:  # heavy imports stay inside the functions that need them
    import torch

    from patchalign.fusion import SceneTokens
    from patchalign.policy import PatchAlignPolicy


log = logging.getLogger(__name__)

# ------------------------------------------------------------------- attention weights
def attention_weights(
    block: Any,
    x: torch.Tensor,
    cond: torch.Tensor | None,
    context_kv: tuple[torch.Tensor, torch.Tensor],
    rotary_x: tuple[torch.Tensor, torch.Tensor] | None,
    key_valid: torch.Tensor | None,
) -> torch.Tensor:
    """Softmax weights of one cross-attention :class:`~patchalign.policy.attention.AttentionBlock`.

    Recomputes what the block's SDPA call uses, with the block's own modules: AdaLN of the
    queries, the q projection, the rotary code, and the already projected (rotated) keys.

    Args:
        block: the cross-attention block (e.g. ``policy.expert.cross_layers[0]``).
        x: ``(B, L, C)`` the queries entering the block (trajectory tokens).
        cond: ``(B, C)`` the AdaLN condition (or None for an unconditioned block).
        context_kv: the block's (k ``(B, heads, S, d_qk)``, v) of the scene.
        rotary_x: (cos, sin) of the queries' positions, or None.
        key_valid: ``(B, S)`` bool, False keys get weight 0.

    Returns:
        ``(B, heads, L, S)`` float32 weights; each query's row sums to 1 over valid keys.
    """
    import torch

    from patchalign.policy.attention import apply_rotary

    attn = block.attn
    if not getattr(attn, "cross", False):
        raise ValueError("attention_weights needs a cross-attention block")
    queries = block.norm_attn(x, cond)
    q = attn.q(queries).unflatten(-1, (attn.heads, attn.qk_dim)).transpose(1, 2)  # (B, h, L, d)
    if rotary_x is not None:
        q = apply_rotary(q, *rotary_x)
    k = context_kv[0]
    # SDPA's default scale is 1/sqrt(query width): the qk head width here.
    logits = (q.float() @ k.float().transpose(-1, -2)) / math.sqrt(q.shape[-1])
    if key_valid is not None:
        logits = logits.masked_fill(~key_valid[:, None, None, :], float("-inf"))
    return torch.softmax(logits, dim=-1)


# ------------------------------------------------------------------------ the forward
@dataclass
class SceneCapture:
    """What one forward of the policy gave the figures.

    Attributes:
        scene: the :class:`SceneTokens` the fusion module returned (the very object).
        attention: ``(B, heads, L, S)`` weights of the first cross-attention layer at the last
            denoising step, or None.
        prediction: ``(B, L, 8)`` predicted poses (world), or None.
        denoising_steps: how many denoising steps the prediction ran (the attention is of the last).
    """

    scene: SceneTokens
    attention: torch.Tensor | None = None
    prediction: torch.Tensor | None = None
    denoising_steps: int = 0


def capture_scene(policy: PatchAlignPolicy, batch: dict[str, Any], *, attention: bool = False,
                  seed: int = 0) -> SceneCapture:
    """Run the policy once and keep the fusion's output (and, if asked, the attention).

    Without ``attention`` the forward is ``policy.encode_scene``; with it, a full
    ``predict_action`` (seeded sampling noise) whose first cross-attention layer is hooked.
    Either way the scene tokens are the ones the fusion module returned in that forward.
    """
    import torch

    from patchalign.policy.batch import validate_batch

    validate_batch(batch, policy.config, training=False)
    scenes: list[Any] = []
    calls: list[dict[str, Any]] = []

    def keep_scene(module, args, output):
        scenes.append(output)

    def keep_inputs(module, args, kwargs, output):
        cond = args[1] if len(args) > 1 else kwargs.get("cond")
        calls.append({"x": args[0], "cond": cond, **kwargs})

    handles = [policy.fusion.register_forward_hook(keep_scene)]
    if attention:
        if not len(policy.expert.cross_layers):
            raise ValueError("this policy has no cross-attention layer (num_cross_layers=0): no attention to show")
        handles.append(policy.expert.cross_layers[0].register_forward_hook(keep_inputs, with_kwargs=True))
    try:
        with torch.no_grad():
            if attention:
                generator = torch.Generator(device=batch["rgb"].device).manual_seed(seed)
                prediction = policy.predict_action(batch, generator=generator)
            else:
                prediction = None
                policy.encode_scene(batch)
    finally:
        for handle in handles:
            handle.remove()
    if len(scenes) != 1:
        raise RuntimeError(f"expected one fusion forward, saw {len(scenes)}")
    scene = scenes[0]
    if not attention:
        return SceneCapture(scene)
    last = calls[-1]
    layer = policy.expert.cross_layers[0]
    kv = last.get("context_kv")
    with torch.no_grad():
        if kv is None:
            kv = layer.project_context(last["context"], last.get("rotary_context"))
        weights = attention_weights(layer, last["x"], last["cond"], kv, last.get("rotary_x"), last.get("key_valid"))
        weights = _on_full_grid(weights, scene.valid)
    return SceneCapture(scene, weights, prediction, len(calls))


def _on_full_grid(weights: "torch.Tensor", valid: "torch.Tensor") -> "torch.Tensor":
    """``(B, h, L, S')`` weights over the tokens the expert kept -> ``(B, h, L, S)`` over the fusion's.

    The expert drops tokens without geometry (:func:`patchalign.policy.expert.drop_invalid`);
    they had weight 0, and get it back at their grid positions.
    """
    from patchalign.policy.expert import valid_first_index

    index = valid_first_index(valid)
    if index is None or weights.shape[-1] == valid.shape[1]:
        return weights
    full = weights.new_zeros(*weights.shape[:-1], valid.shape[1])
    return full.scatter(-1, index[:, None, None, :].expand_as(weights), weights)
