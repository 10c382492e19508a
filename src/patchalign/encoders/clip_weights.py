"""Loading the frozen CLIP ResNet-50 (vision and text towers) from one of three sources.

- ``"openai"``: open_clip's pretrained download of OpenAI's RN50 (needs the hub; OpenAI's
  weights were trained with QuickGELU in the text tower, so the ``RN50-quickgelu`` variant
  is built);
- a local file: OpenAI's TorchScript ``RN50.pt`` (read with ``torch.jit.load``) or a state
  dict saved from an open_clip ``RN50`` model (``.pt``/``.pth``/``.bin``/``.safetensors``);
- ``"random"``: a seeded random initialisation for tests and offline use, with a warning.

Loaded models are cached per source so that building several policies (tests, ablations)
does not pay open_clip's ~2 s initialisation each time; callers get a deep copy.
"""

from __future__ import annotations

import copy
import hashlib
import logging
import os
import warnings
import zipfile
from functools import lru_cache
from pathlib import Path

import torch
from torch import nn

from patchalign.errors import InputNotFoundError, InvalidInputError, UnavailableError

log = logging.getLogger(__name__)

OPENAI_ARCH = "RN50-quickgelu"
RANDOM_ARCH = "RN50"
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)

_HOW_TO_PASS_A_FILE = (
    "Pass a local file instead: backbone_weights='/path/to/RN50.pt' (OpenAI's TorchScript "
    "checkpoint, e.g. copied from ~/.cache/clip on a machine with internet) or a state dict saved "
    "with torch.save(open_clip.create_model('RN50-quickgelu', pretrained='openai').state_dict(), "
    "path). For tests or offline experiments without pretrained weights use "
    "backbone_weights='random'."
)


def is_random(weights: str) -> bool:
    return weights == "random"


def _looks_like_torchscript(path: Path) -> bool:
    if not zipfile.is_zipfile(path):
        return False
    with zipfile.ZipFile(path) as archive:
        return any(name.endswith("constants.pkl") for name in archive.namelist())


def _reinit_nondegenerate(model: nn.Module) -> None:
    """Undo open_clip's zero init of each residual branch's last BatchNorm scale.

    With those scales at zero every bottleneck block of a random RN50 is the identity plus its
    downsample path, so the random "features" are a few random projections of the stem output.
    Setting them to one gives a genuine random deep network (still not semantic).
    """
    for name, param in model.named_parameters():
        if name.startswith("visual.layer") and name.endswith("bn3.weight"):
            with torch.no_grad():
                param.fill_(1.0)


# The open_clip releases patchalign is tested with: both ends in CI (scripts/test_open_clip_range.sh);
# pyproject.toml declares the same range (tests/test_install_pins.py). 2.24 runs the text tower
# sequence-first; 4.x dropped the TorchScript loader, which is why that archive is read here.
OPEN_CLIP_SUPPORTED = ((2, 26), (5, 0))


def check_open_clip_version(version: str) -> None:
    """Raise ``RuntimeError`` naming ``version`` when it is outside ``OPEN_CLIP_SUPPORTED``."""
    try:
        parts = tuple(int(p) for p in version.split("+")[0].split(".")[:2])
    except ValueError:
        return  # a development build: let the loaders themselves decide
    low, high = OPEN_CLIP_SUPPORTED
    if not low <= parts < high:
        raise UnavailableError(
            f"open_clip_torch {version} is installed; patchalign's CLIP loader supports "
            f">={low[0]}.{low[1]},<{high[0]}. Install a supported release, e.g. "
            f"pip install 'open_clip_torch>={low[0]}.{low[1]},<{high[0]}'."
        )


@lru_cache(maxsize=4)
def _load_cached(weights: str, seed: int, random_init: str) -> nn.Module:
    import open_clip  # heavy: imported on first use only

    check_open_clip_version(_open_clip_version())

    if is_random(weights):
        log.warning(
            "CLIP RN50 is RANDOMLY initialised (backbone_weights='random', seed=%d, init=%s): "
            "features carry no pretrained semantics. Use backbone_weights='openai' or a local "
            "RN50.pt for real experiments.",
            seed,
            random_init,
        )
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(seed)
            model = open_clip.create_model(RANDOM_ARCH, pretrained=None)
        if random_init == "nondegenerate":
            _reinit_nondegenerate(model)
        return model.eval()

    if weights == "openai":
        try:
            model = open_clip.create_model(OPENAI_ARCH, pretrained="openai", require_pretrained=True)
        except Exception as exc:  # no network, no hub, or no cached file
            raise UnavailableError(
                f"could not load OpenAI's CLIP RN50 weights through open_clip ({exc.__class__.__name__}: "
                f"{str(exc)[:200]}). {_HOW_TO_PASS_A_FILE}"
            ) from exc
        return model.eval()

    path = Path(os.path.expanduser(weights))
    if not path.is_file():
        raise InputNotFoundError(
            f"CLIP weights file {str(path)!r} does not exist. Expected 'openai', 'random' or a path "
            f"to OpenAI's RN50.pt / an open_clip RN50 state dict."
        )
    if _looks_like_torchscript(path):
        state = _state_dict_from_torchscript(path)
    elif path.suffix == ".safetensors":
        from safetensors.torch import load_file

        state = load_file(str(path))
    else:
        state = torch.load(str(path), map_location="cpu", weights_only=True)
        if isinstance(state, dict) and "state_dict" in state:
            state = state["state_dict"]
    if not isinstance(state, dict):
        raise InvalidInputError(f"{path} does not hold a state dict (got {type(state).__name__})")
    state = {k.removeprefix("module."): v for k, v in state.items()}
    model = open_clip.create_model(OPENAI_ARCH, pretrained=None)
    try:
        missing, unexpected = model.load_state_dict(state, strict=False)
    except RuntimeError as exc:  # a key of the right name with the wrong shape
        raise InvalidInputError(
            f"{path} does not fit open_clip {_open_clip_version()}'s {OPENAI_ARCH} model: "
            f"{str(exc)[:300]}"
        ) from exc
    vision_missing = [k for k in missing if k.startswith("visual.") and "attnpool" not in k]
    if vision_missing or not any(k.startswith("visual.") for k in state):
        raise InvalidInputError(
            f"{path} is not a CLIP RN50 state dict for open_clip {_open_clip_version()}: missing "
            f"{vision_missing[:5]}... (unexpected keys: {list(unexpected)[:5]})"
        )
    return model.float().eval()


# Scalars OpenAI's archive stores beside the weights; open_clip's model has no such entries.
_TORCHSCRIPT_METADATA = ("input_resolution", "context_length", "vocab_size")


def _state_dict_from_torchscript(path: Path) -> dict[str, torch.Tensor]:
    """The fp32 weights of OpenAI's TorchScript ``RN50.pt``, keyed as open_clip's CLIP model.

    Read with torch itself rather than ``open_clip.load_openai_model``: that loader changed
    in open_clip 3 and was removed in 4, while the archive's keys have always been the CLIP
    module's own parameter names. OpenAI stores fp16 values; they are widened to fp32 exactly.
    """
    try:
        with warnings.catch_warnings():
            # torch deprecates TorchScript, but OpenAI's archive exists only in that format.
            warnings.filterwarnings("ignore", message=".*torch.jit.load.*is deprecated", category=FutureWarning)
            archive = torch.jit.load(str(path), map_location="cpu")
    except Exception as exc:
        raise InvalidInputError(
            f"{path} looks like a TorchScript archive but torch {torch.__version__} cannot read "
            f"it ({exc.__class__.__name__}: {str(exc)[:200]})"
        ) from exc
    state = {k: v for k, v in archive.state_dict().items() if k not in _TORCHSCRIPT_METADATA}
    return {k: v.float() if v.is_floating_point() else v for k, v in state.items()}


def _open_clip_version() -> str:
    import open_clip

    version = getattr(open_clip, "__version__", None)  # absent before open_clip 2.26
    if version is None:
        from importlib.metadata import PackageNotFoundError, version as dist_version

        try:
            version = dist_version("open_clip_torch")
        except PackageNotFoundError:
            version = "(unknown version)"
    return version


def load_clip(weights: str, *, seed: int = 0, random_init: str = "nondegenerate") -> nn.Module:
    """A fresh, frozen, eval-mode open_clip CLIP RN50 model (both towers).

    Args:
        weights: ``"openai"``, ``"random"`` or a path to a weights file.
        seed: seed of the random initialisation (only for ``"random"``).
        random_init: ``"nondegenerate"`` or ``"open_clip"`` (only for ``"random"``).
    """
    model = copy.deepcopy(_load_cached(weights, seed if is_random(weights) else 0,
                                       random_init if is_random(weights) else ""))
    for param in model.parameters():
        param.requires_grad_(False)
    return model.eval()


def fingerprint(module: nn.Module) -> str:
    """A short hash of a module's parameters and buffers (to check a regenerated random
    backbone is the one a checkpoint was trained with)."""
    digest = hashlib.sha256()
    for name, tensor in sorted(module.state_dict().items()):
        t = tensor.detach().double()
        digest.update(name.encode())
        digest.update(f"{t.sum().item():.6e},{t.square().sum().item():.6e}".encode())
    return digest.hexdigest()[:16]
