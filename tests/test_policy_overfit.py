"""A small policy memorises 4 samples: the loss falls by a large factor and sampled positions
approach the targets (the whole train -> sample path works).

Measured (1 thread, busy machine): the 20-step mean loss goes 32 -> 7-8 in 900 steps and the
mean sampled position error falls from ~50 cm to 4-7 cm, fluctuating with the sampling noise;
the bound below leaves room for that fluctuation and for other thread counts.
"""

import pytest
import torch

from conftest import make_batch, tiny_config
from patchalign import PatchAlignPolicy


@pytest.mark.slow
def test_policy_overfits_four_samples():
    torch.manual_seed(0)
    cfg = tiny_config(num_train_timesteps=10)
    policy = PatchAlignPolicy(cfg)
    batch = make_batch(cfg, 4, seed=0)
    optimizer = torch.optim.Adam(policy.trainable_parameters(), lr=1e-3)
    losses = []
    for _ in range(900):
        loss = policy.compute_loss(batch)
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.trainable_parameters(), 1.0)
        optimizer.step()
        losses.append(loss.item())
    first, last = sum(losses[:20]) / 20, sum(losses[-20:]) / 20
    assert last < first / 3, (first, last)
    policy.eval()
    observation = {k: v for k, v in batch.items() if k != "action"}
    pred = policy.predict_action(observation, generator=torch.Generator().manual_seed(0))
    error_cm = (pred[..., :3] - batch["action"][..., :3]).norm(dim=-1) * 100
    assert error_cm.mean() < 15.0, error_cm.tolist()
