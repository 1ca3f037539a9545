"""Fine-tuning recipes: the settings ``hgar finetune`` uses for a task unless a flag says otherwise.

A recipe is named, stored here with the evidence that chose it, picked from the checkpoint's task (or
``--task``) and printed when a run starts. Every setting it holds is an ``hgar finetune`` option whose
default is ``None`` ("the recipe's"); a flag given on the command line wins. A task without a measured
recipe gets ``GENERIC`` and the run says so.
"""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class Recipe:
    name: str
    settings: dict
    evidence: str
    tasks: tuple[str, ...] = field(default=())  # env ids it was measured on; () for the generic one


# The fifth of the runs that chose this recipe (docs/results.md; low-dim tiny checkpoint of 1,000 demonstrations, 70 % before): the only
# one of six recipes whose training rollouts improved. Its pieces, each measured there: a std floor of
# 0.02 on the last 3 denoising steps only (the rollouts start near the deterministic policy's success,
# 63 % against 52 % at floor 0.05 on all 10), eta 0, the progress reward (potential-based shaping of
# success), GAE lambda 0.9, 1,024 chunks per iteration over 16 envs.
PUSHT = Recipe(
    name="pusht-k3-floor0.02",
    settings=dict(reward="progress", gamma=0.99, lmbda=0.9, frames_per_batch=1024, num_envs=16, minibatch=256,
                  epochs=4, actor_lr=2e-5, clip_epsilon=0.01, eta=0.0, min_std=0.02, ft_steps=3, explore_frozen=False,
                  critic_warmup=5, eval_every=20),
    evidence=("PushT, low-dim tiny checkpoint (1,000 demos, 70 % on seeds 100000-100049): 78 % after 2.42M env steps "
              "(68.6 min), 86 % (74-93) after 3.06M (86.1 min); on a rebuilt checkpoint, 62 % -> 68 % in 30 min "
              "(docs/finetuning.md; issue 17)"),
    tasks=("HGAR-PushT-v0",),
)

# PushT-M: PushT's recipe as it is, measured there (docs/finetuning.md). From the low-dim goal-frame
# checkpoint pretrained with bank dropout (72 % (63-80), score 0.894 on 100 seeds from 200000), 105
# iterations (846k env steps, 60.3 min: 28.5 alone, then 31.8 with --resume beside another job) give 85 %
# (77-91), score 0.965, on the same seeds: the failures fall from 28 to 15. Its in-run evaluations (50 seeds
# from 100000) went 72, 78, 76, 74, 76, 80 % at iterations 0-100. From the checkpoint pretrained without
# bank dropout (63 %), 40 minutes gave 64 %: the gain came with the bank-dropout checkpoint.
PUSHT_M = Recipe(
    name="pusht-m-k3-floor0.02",
    settings=dict(PUSHT.settings),
    evidence=("PushT-M, low-dim goal-frame checkpoint trained with bank dropout (72 % (63-80), score 0.894 on seeds "
              "200000-200099): 85 % (77-91), score 0.965 after 846k env steps (60.3 min); from the one trained without "
              "it, 63 % -> 64 % in 40 min (docs/finetuning.md; issue 17)"),
    tasks=("HGAR-PushT-M-v0",),
)

# The ALOHA tasks: PushT's recipe with a std floor 4 x smaller and an actor rate 8 x smaller. Joint targets
# tolerate far less noise than PushT's agent target: on the mouse low-dim checkpoint (6,000 steps, 70 % on
# seeds 100000-100049), examples/chain_noise_floor.py gives 5/10 episodes (seeds 300000-300009) for the
# deterministic chain, 5/10 at a floor of 0.002, 6/10 at 0.005, 1/10 at 0.01 and 0/10 at PushT's 0.02; a
# 20-minute run at 0.02 collected 0 % success and no reward at all. At that floor PushT's actor rate (2e-5)
# moves the chain too far per iteration: on the drawer checkpoint of 200 clean and 200 DART demonstrations
# (52 % drawer_closed on seeds 100000-100049) it clipped 61-85 % of the ratios per iteration and the
# in-run evaluation fell to 30 % at iteration 20 (163k env steps; on seeds 200000-200049 the run's
# iteration-23 checkpoint gave 48 % against the pretrained 46 %); on placement (15 minutes) it took
# cube / toy from 52 % / 12 % to 18 % / 2 % on seeds 200000-200049. At 2.5e-6 the same drawer run clipped
# 17-43 %, its evaluations stayed at 52 % at iterations 20 and 40 (326k env steps), and its training
# rollouts closed the drawer in 47 % of the episodes of iterations 1-20 and 58 % of 21-40; after 60 minutes
# (59 iterations, 481k env steps) it closes 60 % (46-72) on seeds 200000-200049 against the pretrained
# 46 % (33-60). The mouse's 10 minutes at 2e-5 (62 % -> 66 % on seeds 200000, inside the intervals) predate it.
# On the towel (400 clean demonstrations, 78 % (65-87) folded on seeds 200000-200049) 40 minutes of it
# (35 iterations, 284k env steps) fold 96 % (87-99) on the same seeds.
ALOHA = Recipe(
    name="aloha-k3-floor0.005-lr2.5e-6",
    settings={**PUSHT.settings, "min_std": 0.005, "actor_lr": 2.5e-6},
    evidence=("PushT's recipe (" + PUSHT.name + ") with the std floor at 0.005, the largest of 0.002 / 0.005 / 0.01 / "
              "0.02 at which the mouse policy's training rollouts keep its deterministic success (5/10: 5/10, 6/10, 1/10, "
              "0/10 on seeds 300000-300009, examples/chain_noise_floor.py), and the actor rate at 2.5e-6: at PushT's 2e-5 "
              "the drawer (DART checkpoint, 52 % closed on seeds 100000-100049) fell to 30 % in 20 iterations with 61-85 % "
              "of the ratios clipped, at 2.5e-6 it stayed at 52 % through 40 (17-43 % clipped); placement at 2e-5, 15 min: "
              "cube 52 % -> 18 %, toy 12 % -> 2 % (docs/finetuning.md; issue 17)"),
    tasks=("HGAR-AlohaPlacement-v0", "HGAR-AlohaDrawer-v0", "HGAR-AlohaMouse-v0", "HGAR-AlohaTowel-v0"),
)

# What a task without its own measured recipe gets (every task has one today; a task added to hgar_env
# gets this until it is measured): PushT's, the first measured to improve a policy; its progress reward
# reads each task's progress.
GENERIC = Recipe(name="generic (PushT's, not measured on this task)", settings=dict(PUSHT.settings),
                 evidence="none on this task: PushT's recipe, " + PUSHT.evidence)

RECIPES = {task: recipe for recipe in (PUSHT, PUSHT_M, ALOHA) for task in recipe.tasks}


def recipe_for(env_id: str) -> Recipe:
    """The recipe of ``env_id``, or ``GENERIC``."""
    return RECIPES.get(env_id, GENERIC)
