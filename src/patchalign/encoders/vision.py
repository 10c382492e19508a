"""The semantic branch: frozen CLIP ResNet-50 and one feature-pyramid level (method.md §2a).

3D Diffuser Actor feeds CLIP's stem and layers 1–4 into a feature pyramid network and uses
only the stride-8 output. A full FPN computes all five outputs; the finer ones are wasted
(the 3×3 conv at 128×128 alone is ~0.24 s per batch of 8 on this CPU). The stride-s output of
an FPN only depends on the levels at stride >= s, so :class:`SingleLevelPyramid` computes
exactly torchvision's ``FeaturePyramidNetwork`` output at that level (a test checks it) and
nothing else.

The backbone is frozen and kept in eval mode whatever ``.train()`` says (3DDA left its
BatchNorms in train mode); its forward runs without autograd. Its outputs (layers 2–4) are
what the frozen-feature cache stores.
"""

from __future__ import annotations

import copy
import functools

import torch
import torch.nn.functional as F
from torch import nn

from patchalign.encoders.clip_weights import CLIP_MEAN, CLIP_STD

# Channels and strides of open_clip's ModifiedResNet (RN50) outputs.
RN50_LEVELS = {"layer2": (512, 8), "layer3": (1024, 16), "layer4": (2048, 32)}


def fold_batchnorms(module: nn.Module, dtype: torch.dtype) -> nn.Module:
    """A copy of ``module`` in ``dtype`` with every eval-mode BatchNorm folded into the conv before it.

    In CLIP's ResNet every ``BatchNorm2d`` directly follows a ``Conv2d`` among its parent's
    children (stem, bottleneck, downsample), and the forward pass applies them in that order;
    a BatchNorm with no such conv is refused rather than silently kept. Folding is done in
    float64, so the only rounding is the final cast to ``dtype``.
    """
    folded = copy.deepcopy(module)
    for parent in folded.modules():
        children = list(parent.named_children())
        for (conv_name, conv), (bn_name, bn) in zip(children, children[1:]):
            if not isinstance(bn, nn.BatchNorm2d):
                continue
            if not isinstance(conv, nn.Conv2d) or conv.out_channels != bn.num_features:
                raise ValueError(f"BatchNorm {bn_name!r} does not follow a conv with {bn.num_features} outputs")
            scale = bn.weight.double() / torch.sqrt(bn.running_var.double() + bn.eps)
            fused = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                              conv.dilation, conv.groups, bias=True)
            bias = conv.bias.double() if conv.bias is not None else torch.zeros_like(scale)
            with torch.no_grad():
                fused.weight.copy_(conv.weight.double() * scale.view(-1, 1, 1, 1))
                fused.bias.copy_(bn.bias.double() + (bias - bn.running_mean.double()) * scale)
            parent.register_module(conv_name, fused)
            parent.register_module(bn_name, nn.Identity())
    left = [name for name, m in folded.named_modules() if isinstance(m, nn.BatchNorm2d)]
    if left:
        raise ValueError(f"BatchNorms {left} could not be folded")
    folded = folded.to(dtype).to(memory_format=torch.channels_last)
    for param in folded.parameters():
        param.requires_grad_(False)
    return folded.eval()


def levels_for_stride(stride: int) -> list[str]:
    """Backbone levels whose features the pyramid output at ``stride`` depends on (finest first)."""
    return [name for name, (_, s) in RN50_LEVELS.items() if s >= stride]


class FrozenCLIPResNet(nn.Module):
    """CLIP's ModifiedResNet trunk without its attention pool, frozen, always in eval mode.

    Input ``(N, 3, H, W)`` float in [0, 1]; output a dict ``{level: (N, C_l, H/s_l, W/s_l)}``
    for the requested levels.

    Under low-precision autocast (bf16/fp16) the forward runs a copy with the BatchNorms folded
    into the convs, stored in that dtype (built on first use, dropped when the weights are
    reloaded or moved): autocast would otherwise cast every frozen weight on every call, and
    each BatchNorm is one more pass over the activations (bf16 prediction at batch 1: backbone
    ~1.15x faster here, docs/experiments/speed-rlbench-targets.md). The parameters and the
    state dict stay CLIP's.
    """

    def __init__(self, visual: nn.Module, levels: list[str]):
        super().__init__()
        self.levels = list(levels)
        deepest = max(int(name[-1]) for name in self.levels)
        self.stem = nn.ModuleList([
            visual.conv1, visual.bn1, visual.act1, visual.conv2, visual.bn2, visual.act2,
            visual.conv3, visual.bn3, visual.act3, visual.avgpool,
        ])
        # Layers past the deepest one needed are dropped (never part of the forward pass).
        self.layers = nn.ModuleDict({f"layer{i}": getattr(visual, f"layer{i}") for i in range(1, deepest + 1)})
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        for param in self.parameters():
            param.requires_grad_(False)
        # Derived copies (plain dicts: not parameters, not in the state dict), dropped whenever
        # the weights change: (dtype, device) -> folded trunk, (dtype or None, device) -> compiled
        # trunk. torch.compile options, or None for eager (see compile_trunk).
        self._folded: dict[tuple[torch.dtype, torch.device], nn.Module] = {}
        self._compiled: dict[tuple[torch.dtype | None, torch.device], object] = {}
        self._compile_options: dict | None = None
        self._register_load_state_dict_pre_hook(self._drop_folded)
        # channels_last sends the 1x1 convs to oneDNN instead of the slow native path on CPU:
        # RN50 alone 1.08x (fp32) / 1.2x (bf16) faster here, measured
        # (docs/experiments/speed-rlbench-targets.md).
        self.to(memory_format=torch.channels_last)
        super().train(False)

    def _drop_folded(self, *args, **kwargs) -> None:
        self._folded.clear()
        self._compiled.clear()  # compiled with the old weights as constants

    def _apply(self, fn, *args, **kwargs):
        # .to() / .cuda() / .half(): the folded copies describe the old tensors.
        self._drop_folded()
        return super()._apply(fn, *args, **kwargs)

    def compile_trunk(self, **options) -> None:
        """``torch.compile`` the forward pass with inductor's *freezing*: the frozen weights
        become constants, so convolutions get prepacked weights and fused epilogues (bf16 at
        batch 1 here: 49 -> 37 ms, docs/experiments/speed-rlbench-targets.md). Valid because
        nothing here trains; a reload or ``.to()`` recompiles. Compiles on the first call per
        dtype, device and shape.
        """
        self._compile_options = {"dynamic": False, **options}
        self._compiled.clear()

    def folded(self, dtype: torch.dtype) -> nn.Module:
        """The stem and layers with BatchNorms folded, in ``dtype`` (cached)."""
        device = self.mean.device
        key = (dtype, device)
        if key not in self._folded:
            trunk = nn.ModuleDict({"stem": nn.Sequential(*self.stem), "layers": self.layers})
            self._folded[key] = fold_batchnorms(trunk, dtype)
        return self._folded[key]

    def train(self, mode: bool = True) -> "FrozenCLIPResNet":
        # Frozen means frozen: BatchNorm statistics must never update.
        return super().train(False)

    @torch.no_grad()
    def forward(self, rgb: torch.Tensor) -> dict[str, torch.Tensor]:
        x = ((rgb - self.mean) / self.std).contiguous(memory_format=torch.channels_last)
        device_type = x.device.type
        low = torch.get_autocast_dtype(device_type) if torch.is_autocast_enabled(device_type) else None
        if low in (torch.bfloat16, torch.float16):
            trunk = self.folded(low)
            with torch.autocast(device_type, enabled=False):
                return self._call(low, trunk["stem"], trunk["layers"], x.to(low))
        return self._call(None, self.stem, self.layers, x)

    def _call(self, low: torch.dtype | None, stem: nn.Module, layers: nn.ModuleDict,
              x: torch.Tensor) -> dict[str, torch.Tensor]:
        if self._compile_options is None:
            return self._run(stem, layers, x)
        key = (low, x.device)
        if key not in self._compiled:
            self._compiled[key] = torch.compile(functools.partial(self._run, stem, layers), **self._compile_options)
        import torch._inductor.config as inductor_config

        # Freezing is read when a graph compiles (the first call per shape); it only applies
        # to graphs compiled without autograd, which this forward always is.
        with inductor_config.patch(freezing=True):
            return self._compiled[key](x)

    def _run(self, stem: nn.Module, layers: nn.ModuleDict, x: torch.Tensor) -> dict[str, torch.Tensor]:
        for module in stem:
            x = module(x)
        out = {}
        for name, layer in layers.items():
            x = layer(x)
            if name in self.levels:
                out[name] = x.contiguous()  # callers (cache, pyramid) get the ordinary layout
        return out


class SingleLevelPyramid(nn.Module):
    """The top-down feature pyramid evaluated at one output level only (trainable).

    Same parameters and result as torchvision's ``FeaturePyramidNetwork`` at that level:
    1×1 lateral convs to C, nearest-neighbour upsampling and addition from coarse to fine,
    then a 3×3 conv on the finest level.
    """

    def __init__(self, in_channels: list[int], out_channels: int):
        super().__init__()
        self.lateral = nn.ModuleList([nn.Conv2d(c, out_channels, 1) for c in in_channels])
        self.output = nn.Conv2d(out_channels, out_channels, 3, padding=1)
        for module in [*self.lateral, self.output]:
            nn.init.kaiming_uniform_(module.weight, a=1)
            nn.init.zeros_(module.bias)

    def forward(self, features: list[torch.Tensor]) -> torch.Tensor:
        """``features`` finest first; returns ``(N, C, h, w)`` at the finest one's resolution."""
        top = self.lateral[-1](features[-1])
        for lateral, feat in zip(reversed(self.lateral[:-1]), reversed(features[:-1])):
            top = lateral(feat) + F.interpolate(top, size=feat.shape[-2:], mode="nearest")
        return self.output(top)


class VisionEncoder(nn.Module):
    """RGB ``(N, 3, H, W)`` in [0, 1] -> patch features ``(N, C, H/stride, W/stride)``."""

    def __init__(self, visual: nn.Module, *, stride: int, out_channels: int):
        super().__init__()
        self.levels = levels_for_stride(stride)
        self.backbone = FrozenCLIPResNet(visual, self.levels)
        self.pyramid = SingleLevelPyramid([RN50_LEVELS[n][0] for n in self.levels], out_channels)

    def backbone_features(self, rgb: torch.Tensor) -> dict[str, torch.Tensor]:
        """The frozen part's output (what the feature cache stores)."""
        return self.backbone(rgb)

    def forward(
        self, rgb: torch.Tensor | None = None, backbone_features: dict[str, torch.Tensor] | None = None
    ) -> torch.Tensor:
        if backbone_features is None:
            if rgb is None:
                raise ValueError("VisionEncoder needs rgb or precomputed backbone_features")
            backbone_features = self.backbone(rgb)
        missing = [n for n in self.levels if n not in backbone_features]
        if missing:
            raise ValueError(f"backbone_features lacks levels {missing} (has {sorted(backbone_features)})")
        feats = [backbone_features[n].to(self.pyramid.output.weight.dtype) for n in self.levels]
        return self.pyramid(feats)
