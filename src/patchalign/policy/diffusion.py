"""Two DDPM noise schedules for a trajectory of poses (method.md §4).

Positions and 6D rotations are noised with separate schedules (position ``scaled_linear``,
rotation ``squaredcos_cap_v2`` by default) but one shared time step per sample; the model
predicts the noise (epsilon, the paper's) or the clean sample (``prediction_type``). Inference runs the full DDPM chain, or DDIM / DPM-Solver++ with
fewer steps (built from the same betas, so they sample the model the DDPM chain was trained for).
The schedulers are diffusers'.
"""

from __future__ import annotations

import warnings
from typing import Any

import torch

from patchalign.configuration import PolicyConfig


class TrajectoryDiffusion:
    """Forward noising for training and fresh samplers for inference."""

    def __init__(self, config: PolicyConfig):
        # diffusers is imported here, not with the module: its package import loads torch._dynamo
        # (seconds), which a program that only reads configs or checkpoints never needs.
        from diffusers import DDPMScheduler

        self.num_train_timesteps = config.num_train_timesteps
        self.timestep_spacing = config.timestep_spacing
        common = dict(num_train_timesteps=config.num_train_timesteps, prediction_type=config.prediction_type,
                      clip_sample=True)
        self.prediction_type = config.prediction_type
        self.position = DDPMScheduler(beta_schedule=config.position_schedule, **common)
        self.rotation = DDPMScheduler(beta_schedule=config.rotation_schedule, **common)
        for name, scheduler in (("position", self.position), ("rotation", self.rotation)):
            remaining = float(scheduler.alphas_cumprod[-1])
            if remaining > 0.5:
                # diffusers' default betas are tuned for ~1000 steps: with few steps the last
                # noisy sample still holds most of the signal, yet sampling starts from N(0, I).
                warnings.warn(
                    f"the {name} schedule {scheduler.config.beta_schedule!r} at {self.num_train_timesteps} "
                    f"steps keeps alpha_bar_T = {remaining:.2f} of the signal at the last step; sampling "
                    f"starts from pure noise. Consider 'squaredcos_cap_v2' or more steps.",
                    stacklevel=2,
                )

    def sample_timesteps(self, batch: int, device: torch.device, generator: torch.Generator | None = None) -> torch.Tensor:
        return torch.randint(0, self.num_train_timesteps, (batch,), device=device, generator=generator)

    def add_noise(
        self, position: torch.Tensor, rotation: torch.Tensor, noise_position: torch.Tensor,
        noise_rotation: torch.Tensor, timesteps: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Noisy ``(B, L, 3)`` positions and ``(B, L, 6)`` rotations at ``timesteps (B,)``."""
        return (
            self.position.add_noise(position, noise_position, timesteps),
            self.rotation.add_noise(rotation, noise_rotation, timesteps),
        )

    def regression_targets(
        self, clean: tuple[torch.Tensor, torch.Tensor], noise: tuple[torch.Tensor, torch.Tensor]
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """What the denoiser's (position, rotation) outputs are regressed onto: the noise or the
        clean sample, by ``prediction_type``."""
        return noise if self.prediction_type == "epsilon" else clean

    def samplers(self, kind: str, steps: int) -> tuple[Any, Any]:
        """A (position, rotation) pair of schedulers with ``steps`` inference steps set."""
        from diffusers import DDIMScheduler, DDPMScheduler, DPMSolverMultistepScheduler

        if kind == "ddpm":
            pair = (DDPMScheduler.from_config(self.position.config), DDPMScheduler.from_config(self.rotation.config))
        elif kind == "ddim":
            spacing = {"timestep_spacing": self.timestep_spacing}
            pair = (DDIMScheduler.from_config(self.position.config, **spacing),
                    DDIMScheduler.from_config(self.rotation.config, **spacing))
        elif kind == "dpmsolver":
            # Multistep DPM-Solver++ (2nd order) on the same betas; it keeps a history of model
            # outputs, so every prediction gets fresh instances (as for the other samplers).
            # thresholding with sample_max_value=1 is plain clipping of the x0 estimate to
            # [-1, 1], what clip_sample does for DDPM/DDIM: near t = T the squaredcos schedule
            # has alpha ~ 1e-3, and an unclipped x0 = (x - sigma*eps) / alpha explodes.
            solver = dict(algorithm_type="dpmsolver++", solver_order=2, lower_order_final=True,
                          thresholding=True, sample_max_value=1.0, timestep_spacing=self.timestep_spacing)
            pair = (DPMSolverMultistepScheduler.from_config(self.position.config, **solver),
                    DPMSolverMultistepScheduler.from_config(self.rotation.config, **solver))
        else:
            raise ValueError(f"unknown sampler {kind!r}; expected 'ddpm', 'ddim' or 'dpmsolver'")
        if not 1 <= steps <= self.num_train_timesteps:
            raise ValueError(f"inference steps must be in [1, {self.num_train_timesteps}], got {steps}")
        for scheduler in pair:
            scheduler.set_timesteps(steps)
            timesteps = scheduler.timesteps.tolist()
            if len(set(timesteps)) != len(timesteps):
                # A repeated step is a zero-length solver step (NaN in DPM-Solver).
                raise ValueError(f"{steps} {kind} steps with {self.timestep_spacing!r} spacing repeat a timestep "
                                 f"({timesteps}); use fewer steps or timestep_spacing='trailing'")
        return pair
