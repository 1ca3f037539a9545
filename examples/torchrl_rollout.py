"""The H-GAR policy as a torchrl actor: roll it out in a torchrl env.

    python examples/torchrl_rollout.py runs/pretrain/pusht_lowdim_tiny/checkpoint

``as_tensordict_module`` reads ``observation`` and ``is_init`` (from the ``InitTracker`` transform), so
the policy's history and memory bank reset at every episode start inside torchrl's rollouts.
"""

import argparse

from torchrl.envs import GymEnv, InitTracker, TransformedEnv

import hgar_env  # noqa: F401
from hgar_policy import HGARPolicy
from hgar_policy.rl import as_tensordict_module


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("checkpoint")
    p.add_argument("--steps", type=int, default=300)
    args = p.parse_args(argv)
    policy = HGARPolicy.from_pretrained(args.checkpoint)
    env = TransformedEnv(GymEnv(policy.cfg.env_id, obs_type=policy.obs_type), InitTracker())
    env.set_seed(100000)
    rollout = env.rollout(args.steps, as_tensordict_module(policy), break_when_any_done=True)
    coverage = rollout["next", "reward"].max().item()
    print(f"torchrl rollout of {rollout.shape[0]} steps on {policy.cfg.env_id}: best reward {coverage:.3f}")


if __name__ == "__main__":
    main()
