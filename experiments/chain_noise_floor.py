"""How much exploration noise a checkpoint's denoising chain tolerates before fine-tuning: the success of
the stochastic chain that ``hgar finetune`` collects with, at each std floor (``--min-std``).

    python experiments/chain_noise_floor.py runs/pretrain/aloha_mouse_lowdim/checkpoint --floors 0 0.002 0.005 0.01 0.02
    python experiments/chain_noise_floor.py <checkpoint> --floors 0 0.005 --seeds 2 3 8 9 --repeats 3   # chosen seeds, 3 episodes each

A floor at which the rollouts fail where the deterministic chain (floor 0) succeeds leaves PPO nothing to
learn from; this is how the ALOHA recipe's floor was chosen (``finetune/recipes.py``). The episodes run in
the fine-tuning chunk env, on seeds apart from the evaluation ranges (default 300000 on), or on the
seeds ``--seeds`` names (those a policy fails in ``hgar eval``, say: does the chain that fine-tuning
collects with ever succeed there?), each played ``--repeats`` times with fresh noise.

A diagnostic of past runs, not a use of the library; it made docs/results.md, "Choosing the ALOHA recipe"
(the std floor of the ALOHA recipe).
"""

import argparse

import torch
from tensordict import TensorDict

from finetune.chunk_env import BankEncoder, ChunkEnv
from finetune.dppo import ChainActor
from hgar_policy.policy import HGARPolicy


def success_at(checkpoint: str, floor: float, seeds, ft_steps: int) -> int:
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
    parser.add_argument("--seeds", type=int, nargs="+", help="these episode seeds instead of --seed-start/--episodes")
    parser.add_argument("--repeats", type=int, default=1, help="episodes per seed, each with fresh noise")
    args = parser.parse_args()
    if args.episodes < 1 or args.repeats < 1 or any(f < 0 for f in args.floors):
        parser.error("--episodes and --repeats must be at least 1 and every floor 0 or more")
    seeds = args.seeds or list(range(args.seed_start, args.seed_start + args.episodes))
    named = " ".join(map(str, seeds)) if args.seeds else f"{seeds[0]}-{seeds[-1]}"
    torch.manual_seed(0)
    for floor in args.floors:
        try:
            wins = success_at(args.checkpoint, floor, seeds * args.repeats, args.ft_steps)
        except (FileNotFoundError, ValueError) as err:
            parser.error(str(err))
        print(f"std floor {floor:g}: {wins}/{len(seeds) * args.repeats} episodes succeed (seeds {named}"
              + (f", {args.repeats} each)" if args.repeats > 1 else ")"), flush=True)


if __name__ == "__main__":
    main()
