"""A PushT policy on PushT-M, untrained on it: PushT-M's goal frame (``frame="goal"``) maps each episode's
goal T onto PushT's fixed goal, so a PushT-M observation reads as a PushT one with the walls moved.

    python experiments/pusht_policy_on_pusht_m.py runs/pretrain/pusht_lowdim_tiny_1000demos/checkpoint --episodes 50

The policy reads the goal-frame keypoints of the block and the agent (PushT's 20 numbers; the goal's 18,
a constant in this frame, are dropped) and its targets are goal-frame targets, which the env maps back to
the table. Evaluated by ``hgar eval``'s code on seeds from 100000, written to ``--out``.

A diagnostic of past runs, not a use of the library; it made docs/results.md, "PushT and PushT-M policies"
(the PushT policy through the goal frame: 54 %).
"""

import argparse

import numpy as np
import torch

from hgar_policy.evaluation.evaluate import evaluate
from hgar_policy.policy import HGARPolicy

PUSHT_OBS = 20  # PushT's keypoints observation: 9 T keypoints and the agent


class FirstNumbers:
    """A PushT low-dim policy that reads the first 20 numbers of PushT-M's goal-frame observation."""

    def __init__(self, policy: HGARPolicy):
        if policy.cfg.env_id != "HGAR-PushT-v0" or policy.cfg.obs_mode != "lowdim":
            raise ValueError(f"this needs a low-dim PushT checkpoint; it is {policy.cfg.env_id}, {policy.cfg.obs_mode}")
        self.policy = policy

    def select_action(self, obs, episode_start=None):
        return self.policy.select_action(np.asarray(obs)[..., :PUSHT_OBS], episode_start)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="a low-dim PushT H-GAR checkpoint directory")
    parser.add_argument("--episodes", type=int, default=50, help="PushT-M episodes")
    parser.add_argument("--seed-start", type=int, default=100000, help="the first episode seed")
    parser.add_argument("--out", default="runs/eval/pusht-policy-on-pusht-m", help="the evaluation's directory")
    args = parser.parse_args()
    if args.episodes < 1:
        parser.error("--episodes must be at least 1")
    torch.manual_seed(0)  # the policy's noise, from torch's global stream (one env)
    agent = FirstNumbers(HGARPolicy.from_pretrained(args.checkpoint))
    res = evaluate(agent, "pusht-m", args.episodes, args.seed_start, obs_type="keypoints", videos=0,
                   env_kwargs={"frame": "goal"}, out=args.out)
    m = res["metrics"]
    lo, hi = m["success_ci95"]
    print(f"PushT-M, goal frame, {args.episodes} seeds from {args.seed_start}: success {m['success_rate']:.0%} "
          f"({lo:.0%}-{hi:.0%}), score {m['score']:.3f}; wrote {args.out}")


if __name__ == "__main__":
    main()
