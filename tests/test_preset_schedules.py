"""Every preset's diffusion schedules end in noise: alpha_bar_T, the signal left at the last
training step, is ~0, since sampling starts from pure noise N(0, I).

diffusers' default betas are tuned for ~1000 steps; with 25 (the calvin preset as 3D Diffuser
Actor trains CALVIN) scaled_linear keeps alpha_bar_T = 0.83 of the signal, so the denoiser never
sees the inputs it starts from at inference. squaredcos_cap_v2 ends at ~0 for any step count.
"""

from __future__ import annotations


import pytest

from patchalign.train.config import load_preset, preset_names

PRESETS = preset_names()
# Kept as 3D Diffuser Actor's RLBench recipe (scaled_linear, 100 steps: alpha_bar_T = 0.48);
# not changed here, named so that the exception is a decision and not an oversight.
KEEPS_3DDA_SCHEDULE = {"rlbench_single_view"}


def alpha_bar_last(schedule: str, steps: int) -> float:
    from diffusers import DDPMScheduler

    return float(DDPMScheduler(num_train_timesteps=steps, beta_schedule=schedule).alphas_cumprod[-1])


def test_the_presets_are_all_here():
    assert {"calvin", "calvin_cpu", "metaworld_cpu", "smoke", "rlbench_single_view"} <= set(PRESETS)


@pytest.mark.parametrize("preset", PRESETS)
def test_each_presets_schedules_end_in_noise(preset):
    model = load_preset(preset).model
    for schedule in (model.position_schedule, model.rotation_schedule):
        remaining = alpha_bar_last(schedule, model.num_train_timesteps)
        if preset in KEEPS_3DDA_SCHEDULE and schedule == "scaled_linear":
            assert remaining == pytest.approx(0.48, abs=0.01)
            continue
        assert remaining < 1e-3, (preset, schedule, model.num_train_timesteps, remaining)


def test_the_old_calvin_schedule_kept_most_of_the_signal():
    assert alpha_bar_last("scaled_linear", 25) == pytest.approx(0.83, abs=0.01)
