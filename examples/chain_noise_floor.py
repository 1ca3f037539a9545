"""How much exploration noise a checkpoint's denoising chain tolerates before fine-tuning: the success of
the stochastic chain that ``hgar finetune`` collects with, at each std floor (``--min-std``).

    python examples/chain_noise_floor.py runs/pretrain/aloha_mouse_lowdim/checkpoint --floors 0 0.002 0.005 0.01 0.02

A floor at which the rollouts fail where the deterministic chain (floor 0) succeeds leaves PPO nothing to
learn from; this is how the ALOHA recipe's floor was chosen (``finetune/recipes.py``). The episodes run in
the fine-tuning chunk env, on seeds apart from the evaluation ranges (default 300000 on).
"""

import argparse

import torch
from tensordict import TensorDict

from finetune.chunk_env import BankEncoder, ChunkEnv
from finetune.dppo import ChainActor
from hgar_policy.policy import HGARPolicy


def success_at(checkpoint: str, floor: float, seeds: range, ft_steps: int) -> int:
    """Episodes of ``seeds`` that the chain, with its last ``ft_steps`` steps at std floor ``floor``, finishes."""
    actor = ChainActor(HGARPolicy.from_pretrained(checkpoint), ft_steps=ft_steps, eta=0.0, min_std=floor,
                       explore_frozen=False)
    env = ChunkEnv(BankEncoder.from_pretrained(checkpoint))
    wins = 0
    for seed in seeds:
        obs, info = env.reset(seed=seed)
        done = False
        while not done:
            chunk = actor(TensorDict({k: torch.as_tensor(v) for k, v in obs.items()}, []))["action"].numpy()
            obs, _, terminated, truncated, info = env.step(chunk)
            done = terminated or truncated
        wins += bool(info["is_success"])
    env.close()
    return wins


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint", help="an H-GAR checkpoint directory")
    parser.add_argument("--floors", type=float, nargs="+", default=[0.0, 0.002, 0.005, 0.01, 0.02],
                        help="std floors to try, in the normalised action range (0: the deterministic chain)")
    parser.add_argument("--episodes", type=int, default=10, help="episodes per floor")
    parser.add_argument("--seed-start", type=int, default=300000, help="the first episode seed")
    parser.add_argument("--ft-steps", type=int, default=3, help="denoising steps with the floor (the recipes' 3)")
    args = parser.parse_args()
    if args.episodes < 1 or any(f < 0 for f in args.floors):
        parser.error("--episodes must be at least 1 and every floor 0 or more")
    torch.manual_seed(0)
    seeds = range(args.seed_start, args.seed_start + args.episodes)
    for floor in args.floors:
        wins = success_at(args.checkpoint, floor, seeds, args.ft_steps)
        print(f"std floor {floor:g}: {wins}/{len(seeds)} episodes succeed (seeds {seeds.start}-{seeds.stop - 1})",
              flush=True)


if __name__ == "__main__":
    main()
