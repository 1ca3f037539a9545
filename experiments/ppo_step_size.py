"""How far one PPO iteration moves a checkpoint's chain at each actor learning rate: the share of ratios
outside the clip range after the iteration's optimiser steps, at the std floor fine-tuning samples with.

    python experiments/ppo_step_size.py runs/pretrain/aloha_placement_lowdim/checkpoint --min-std 0.005 --lrs 2e-5 2e-6 5e-7

An Adam step moves every weight by about the learning rate whatever the gradient's size, and a step's
log-density changes as (shift / std)^2: so the same rate moves a chain at a std floor 4 times smaller about
16 times further in ratio. Clipping does not stop it: a clipped sample gives no gradient, but Adam's
momentum keeps moving the weights. This replays one iteration of ``hgar finetune`` (``epochs`` passes over
``chunks`` chunks in minibatches, the clipped surrogate per fine-tuned denoising step, Adam at ``lr``) on
chunks sampled from the start states of seeds 300000 on, with random advantages (fixed per chunk): it
measures the step size, not learning. This is how the ALOHA recipe's actor rate was chosen
(``finetune/recipes.py``).

A diagnostic of past runs, not a use of the library; it made docs/results.md, "Choosing the ALOHA recipe"
(the ALOHA recipe's actor rate).
"""

import argparse

import numpy as np
import torch
from tensordict import TensorDict

from finetune.chunk_env import BankEncoder, ChunkEnv
from finetune.dppo import ChainActor
from hgar_policy.policy import HGARPolicy
from hgar_policy.precision import autocast_dtype


def start_states(checkpoint: str, n: int, seed: int) -> TensorDict:
    """The chunk env's first observation for ``n`` seeds, as a batch."""
    env = ChunkEnv(BankEncoder.from_pretrained(checkpoint))
    obs = [env.reset(seed=seed + i)[0] for i in range(n)]
    env.close()
    return TensorDict({k: torch.as_tensor(np.stack([o[k] for o in obs])) for k in obs[0]}, batch_size=[n])


def clipped_after_iteration(checkpoint: str, states: TensorDict, lr: float, min_std: float, ft_steps: int,
                            clip: float, epochs: int, minibatch: int, amp: bool = False) -> tuple[float, float, float]:
    """(share of ratios outside [1 - clip, 1 + clip], median |ratio - 1|, approximate KL) after one
    iteration at ``lr``; ``amp``: the networks under bf16 autocast where the CPU has bf16 units, as
    ``hgar finetune`` runs them."""
    torch.manual_seed(0)
    actor = ChainActor(HGARPolicy.from_pretrained(checkpoint), ft_steps, eta=0.0, min_std=min_std, explore_frozen=False,
                       autocast=autocast_dtype(amp, "cpu"))
    batch = actor(states.clone())
    with torch.no_grad():
        old = actor.chain_log_prob(batch)  # (B, K)
    advantage = torch.randn(len(batch), 1, generator=torch.Generator().manual_seed(1))
    optim = torch.optim.Adam(actor.trainable_parameters(), lr=lr)
    order = torch.Generator().manual_seed(2)
    for _ in range(epochs):
        for idx in torch.randperm(len(batch), generator=order).split(minibatch):
            ratio = (actor.chain_log_prob(batch[idx]) - old[idx]).exp()
            surrogate = torch.min(ratio * advantage[idx], ratio.clamp(1 - clip, 1 + clip) * advantage[idx])
            optim.zero_grad()
            (-surrogate.mean()).backward()
            optim.step()
    with torch.no_grad():
        log_ratio = actor.chain_log_prob(batch) - old
    off = log_ratio.exp() - 1
    return float((off.abs() > clip).float().mean()), float(off.abs().median()), float((off - log_ratio).mean())


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--lrs", type=float, nargs="+", default=[2e-5, 5e-6, 2e-6, 5e-7])
    parser.add_argument("--min-std", type=float, default=0.02)
    parser.add_argument("--ft-steps", type=int, default=3)
    parser.add_argument("--clip", type=float, default=0.01)
    parser.add_argument("--chunks", type=int, default=256)
    parser.add_argument("--minibatch", type=int, default=64)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--seed", type=int, default=300000)
    parser.add_argument("--amp", action="store_true", help="bf16 autocast, as hgar finetune runs on CPUs with bf16 units")
    args = parser.parse_args()
    states = start_states(args.checkpoint, args.chunks, args.seed)
    print(f"{args.checkpoint}: std floor {args.min_std}, {args.epochs} epochs x {args.chunks // args.minibatch} "
          f"minibatches of {args.minibatch}, clip {args.clip}, {'bf16' if autocast_dtype(args.amp, 'cpu') else 'float32'}")
    for lr in args.lrs:
        clipped, median, kl = clipped_after_iteration(args.checkpoint, states, lr, args.min_std, args.ft_steps,
                                                      args.clip, args.epochs, args.minibatch, args.amp)
        print(f"actor lr {lr:g}: {clipped:.0%} of the ratios outside the clip range after the iteration, "
              f"median |ratio - 1| {median:.3f}, approximate KL {kl:.2g}")


if __name__ == "__main__":
    main()
