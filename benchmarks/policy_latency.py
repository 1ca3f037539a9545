"""H-GAR inference latency: one chunk for one env, and the batched throughput for 8 envs.

    python benchmarks/policy_latency.py [--checkpoint DIR] [--preset tiny] [--obs-mode lowdim|pixels]

Without a checkpoint, a freshly initialised policy of the preset is timed (latency does not depend on
the weights). Reports the median over 30 chunks after 3 warm-up calls, on CUDA when present.
"""

import argparse
import statistics
import time

import numpy as np
import torch

from hgar_policy.config import preset
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import HGARPolicy


def make_policy(args) -> HGARPolicy:
    if args.checkpoint:
        return HGARPolicy.from_pretrained(args.checkpoint)
    cfg = preset(args.preset, obs_mode=args.obs_mode, instructions=("push",))
    stats = {"action": np.array([[0.0, 0.0], [512.0, 512.0]]), "agent_pos": np.array([[0.0, 0.0], [512.0, 512.0]]),
             "obs": np.stack([np.zeros(20), np.full(20, 512.0)])}
    return HGARPolicy(cfg, Normalizer.fit(stats)).eval()


def obs_batch(policy, n, rng):
    if policy.cfg.obs_mode == "lowdim":
        return rng.uniform(50, 450, (n, 20))
    s = policy.cfg.image_size
    return {"pixels": rng.integers(0, 255, (n, s, s, 3), dtype=np.uint8), "agent_pos": rng.uniform(50, 450, (n, 2))}


def time_chunks(policy, n_envs, rng, reps=30):
    times = []
    for k in range(reps + 3):
        obs = obs_batch(policy, n_envs, rng)
        policy.reset(n_envs)
        start = time.perf_counter()
        policy.select_action(obs, episode_start=np.ones(n_envs, bool))  # a new chunk for every env
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        if k >= 3:
            times.append(time.perf_counter() - start)
    return statistics.median(times)


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint")
    parser.add_argument("--preset", default="tiny")
    parser.add_argument("--obs-mode", default="lowdim")
    args = parser.parse_args()
    policy = make_policy(args).to("cuda" if torch.cuda.is_available() else "cpu")
    rng = np.random.default_rng(0)
    cfg = policy.cfg
    one = time_chunks(policy, 1, rng)
    eight = time_chunks(policy, 8, rng)
    print(f"{cfg.obs_mode} {args.preset}, {cfg.sample_steps} denoising steps, H = {cfg.horizon}:")
    print(f"  1 env : {one * 1e3:.1f} ms per chunk (median)")
    print(f"  8 envs: {eight * 1e3:.1f} ms per batched chunk, {8 / eight:.0f} chunks/s, "
          f"{8 * cfg.n_action_steps / eight:.0f} executed actions/s")
