"""hgar_policy: the H-GAR model, its policy wrapper and imitation pretraining.

    from hgar_policy import HGARPolicy
    policy = HGARPolicy.from_pretrained("runs/pretrain/pusht_lowdim_tiny/checkpoint", env_id="HGAR-PushT-v0")
"""

from hgar_policy.config import HGARConfig, preset
from hgar_policy.policy import HGARPolicy

__all__ = ["HGARConfig", "HGARPolicy", "preset"]
