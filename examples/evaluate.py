"""Evaluate a pretrained H-GAR checkpoint in closed loop on PushT.

    python examples/evaluate.py runs/pretrain/pusht_lowdim_tiny/checkpoint [--episodes 50]

Seeds 100000, 100001, ... (disjoint from the demonstrations' 0, 1, ...), 300 steps at most. Prints the
PushT score (mean over episodes of the best clip(coverage / 0.95)) and the binary success rate apart.
"""

import argparse
import time

import gymnasium as gym
import numpy as np
import torch

import hgar_env  # noqa: F401
from hgar_policy import HGARPolicy


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--episodes", type=int, default=50)
    parser.add_argument("--seed-start", type=int, default=100000)
    args = parser.parse_args(argv)

    torch.manual_seed(0)
    policy = HGARPolicy.from_pretrained(args.checkpoint)
    obs_type = "keypoints" if policy.cfg.obs_mode == "lowdim" else "pixels_agent_pos"
    env = gym.make(policy.cfg.env_id, obs_type=obs_type)
    scores, successes, start = [], [], time.perf_counter()
    for seed in range(args.seed_start, args.seed_start + args.episodes):
        obs, info = env.reset(seed=seed)
        episode_start, best = True, 0.0
        while True:
            obs, reward, terminated, truncated, info = env.step(policy.select_action(obs, episode_start=episode_start))
            episode_start, best = False, max(best, reward)
            if terminated or truncated:
                break
        scores.append(best)
        successes.append(info["is_success"])
    print(f"{args.checkpoint} on {policy.cfg.env_id}, {args.episodes} seeds from {args.seed_start}: "
          f"score {np.mean(scores):.3f}, success {np.mean(successes):.0%}, {time.perf_counter() - start:.0f} s")


if __name__ == "__main__":
    main()
