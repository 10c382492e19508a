"""Predictors that the benchmark adapters execute: a checkpoint loaded lazily, once per process.

A predictor is a callable ``batch -> (1, L, 8)`` absolute poses (docs/contracts.md); the
closed-loop side (history, queue) is :class:`patchalign.policy.closed_loop.ClosedLoop`.
"""

from __future__ import annotations

from typing import Any

from patchalign.policy.closed_loop import SAMPLING_GENERATORS


class CheckpointPredictor:
    """Picklable ``batch -> (B, L, 8)`` predictor that loads a checkpoint on first use.

    Each evaluation worker process builds its own copy (the policy is never pickled).
    """

    def __init__(self, checkpoint: str, *, device: str = "cpu", sampler: str | None = None,
                 num_inference_steps: int | None = None, precision: str = "fp32", seed: int = 0,
                 compile_policy: bool = False):
        self.checkpoint = str(checkpoint)
        self.device = device
        self.compile_policy = compile_policy
        if sampler == "ddpm" and num_inference_steps is None:
            num_inference_steps = 0  # DDPM is the full chain: not the checkpoint's few DDIM steps
        self.overrides = {k: v for k, v in (("sampler", sampler), ("num_inference_steps", num_inference_steps))
                          if v is not None}
        from patchalign.precision import resolve_precision

        # "auto" resolves once, here: bf16 where the device multiplies it natively, else fp32.
        self.precision = resolve_precision(precision, device)
        self.seed = seed
        self._policy = None
        self._generator = None

    @property
    def policy(self):
        if self._policy is None:
            from patchalign.policy.modeling import PatchAlignPolicy

            self._policy = PatchAlignPolicy.from_pretrained(self.checkpoint, map_location=self.device,
                                                            **self.overrides).eval()
            if self.compile_policy:
                # Inductor's modules load with the policy; the compilation runs on the first call.
                import torch._inductor.compile_fx  # noqa: F401

                self._policy.compile_parts()
            import torch

            self._generator = torch.Generator(device=self.device).manual_seed(self.seed)
        return self._policy

    def __call__(self, batch: dict[str, Any]):
        from patchalign.precision import autocast

        policy = self.policy
        # Episodes that bring their own generators (ClosedLoop with a sampling seed) sample from
        # them; otherwise this process's one generator serves every call in turn.
        generator = batch.get(SAMPLING_GENERATORS) or self._generator
        with autocast(self.precision, self.device):
            return policy.predict_action(batch, generator=generator).float()

    def __getstate__(self) -> dict[str, Any]:
        return {**self.__dict__, "_policy": None, "_generator": None}


def preloaded(predictor: "CheckpointPredictor") -> "CheckpointPredictor":
    """A picklable factory: ``functools.partial(preloaded, predictor)()`` is the predictor, with its
    policy already loaded (each rollout worker loads its own copy once, before its episodes).
    The GL import order is the env factories' job (:mod:`patchalign.envs.gl_order`).
    """
    predictor.policy  # noqa: B018 - loads the checkpoint (and its imports) now
    return predictor
