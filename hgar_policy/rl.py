"""The H-GAR policy inside RL loops: a torchrl ``TensorDictModule`` (SB3 uses ``HGARPolicy.predict``).

torchrl marks episode starts with ``is_init`` (the ``InitTracker`` transform): the module passes it on
as ``episode_start``, so the policy's per-env history and memory bank reset with each episode.

    from torchrl.envs import GymEnv, InitTracker, TransformedEnv
    env = TransformedEnv(GymEnv("HGAR-PushT-v0", obs_type="keypoints"), InitTracker())
    rollout = env.rollout(300, as_tensordict_module(policy))
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn


class _Act(nn.Module):
    def __init__(self, policy):
        super().__init__()
        self.policy = policy

    def forward(self, obs: torch.Tensor, is_init: torch.Tensor) -> torch.Tensor:
        starts = is_init.detach().cpu().numpy().reshape(-1)
        batched = obs.dim() == 2
        action = self.policy.select_action(obs.detach().cpu().numpy(), episode_start=starts if batched else bool(starts[0]))
        return torch.as_tensor(np.asarray(action), dtype=torch.float32, device=obs.device)


def as_tensordict_module(policy, obs_key: str = "observation", action_key: str = "action"):
    """A ``TensorDictModule`` reading ``obs_key`` and ``is_init``, writing ``action_key``."""
    from tensordict.nn import TensorDictModule

    return TensorDictModule(_Act(policy), in_keys=[obs_key, "is_init"], out_keys=[action_key])
