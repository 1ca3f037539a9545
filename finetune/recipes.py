"""Fine-tuning recipes: the settings ``hgar finetune`` uses for a task unless a flag says otherwise.

A recipe is named, picked from the checkpoint's task (or ``--task``) and the method (``--algo``; without
it, the task's measured winner) and printed when a run starts. Every setting it holds is an ``hgar
finetune`` option whose default is ``None`` ("the recipe's"), the method among them; a flag given on the
command line wins. A task without a measured recipe for the method gets the method's generic one and
the run says so. What chose each recipe, run by run: docs/results.md, "Fine-tuning recipes".
"""

from __future__ import annotations

from dataclasses import dataclass, field

EVIDENCE = "docs/results.md#fine-tuning-recipes"


@dataclass(frozen=True)
class Recipe:
    name: str
    settings: dict
    evidence: str  # one line; the runs behind it are in EVIDENCE
    tasks: tuple[str, ...] = field(default=())  # env ids it was measured on; () for the generic one


# a std floor of 0.02 on the last 3 denoising steps, eta 0, the progress reward, GAE lambda 0.9, 1,024 chunks
# per iteration over 16 envs: the one of six PushT recipes whose training rollouts improved
PUSHT = Recipe(
    name="pusht-k3-floor0.02",
    settings=dict(algo="dppo", iterations=100, reward="progress", gamma=0.99, lmbda=0.9, critic_lr=1e-3, frames_per_batch=1024, num_envs=16, minibatch=256,
                  epochs=4, actor_lr=2e-5, clip_epsilon=0.01, eta=0.0, min_std=0.02, ft_steps=3, explore_frozen=False,
                  critic_warmup=5, eval_every=20),
    evidence="PushT: 70 % -> 86 % (74-93) after 3.06M env steps (86 min); 30 minutes end inside the base's interval",
    tasks=("HGAR-PushT-v0",),
)

# PushT's recipe as it is
PUSHT_M = Recipe(
    name="pusht-m-k3-floor0.02",
    settings=dict(PUSHT.settings),
    evidence="PushT-M: 72 % -> 85 % (77-91), score 0.965, after 846k env steps (60 min), from the bank-dropout checkpoint",
    tasks=("HGAR-PushT-M-v0",),
)

# PushT's recipe with a std floor 4 x smaller (joint targets tolerate far less noise than PushT's agent
# target) and an actor rate 8 x smaller (at that floor PushT's rate moves the chain too far per iteration)
ALOHA = Recipe(
    name="aloha-k3-floor0.005-lr2.5e-6",
    settings={**PUSHT.settings, "min_std": 0.005, "actor_lr": 2.5e-6},
    evidence=("ALOHA: the largest floor at which the mouse's rollouts keep its deterministic success; towel 78 % -> 96 % "
              "in 40 min, the drawer's close inside its run-to-run spread"),
    tasks=("HGAR-AlohaPlacement-v0", "HGAR-AlohaDrawer-v0", "HGAR-AlohaMouse-v0", "HGAR-AlohaTowel-v0"),
)

# what a task without its own measured recipe gets (every task has one today; a task added to hgar_env gets
# this until it is measured): PushT's, the first measured to improve a policy; its progress reward reads
# each task's progress
GENERIC = Recipe(name="generic (PushT's, not measured on this task)", settings=dict(PUSHT.settings),
                 evidence="none on this task: PushT's recipe, " + PUSHT.evidence)

# an off-policy chunk critic and a residual over the frozen refiner (finetune.qc): ResFiT's residual,
# Q-chunking's chunk critic, RLPD's critic and replay; sized so that its updates cost no more than the
# collection they learn from
QC = Recipe(
    name="qc-residual0.1-n1-utd0.5",
    settings=dict(algo="qc", iterations=2000, reward="progress", gamma=0.99, frames_per_batch=256, num_envs=16,
                  critic_warmup=10, eval_every=40, samples=1, candidate_spread=0.0, residual_scale=0.1, explore=0.3, utd=0.5, demo_share=0.5,
                  critic_members=10, critic_width=128, batch_size=256, tau=0.005, critic_lr=3e-4, actor_lr=3e-4,
                  refiner_lr=0.0),
    evidence="PushT: 48 % -> 91 % (84-95) and 90 % (83-94), two seeds of 30 min each, from a 30-minute checkpoint",
    tasks=("HGAR-PushT-v0",),
)

# best-of-4 over the refiner's own chunks, no residual: on joint targets a residual's exploration noise of
# 0.025 x 0.3 of the range (PushT's recipe scaled as DPPO's floor is) already took the mouse to 0 %
QC_ALOHA = Recipe(
    name="aloha-qc-bo4",
    settings={**QC.settings, "samples": 4, "residual_scale": 0.0},
    evidence=("the mouse: 73 % -> 87 % (79-92) in 30 min from the README's checkpoint (rebuilt; DPPO from it: 74 %), "
              "70 % -> 81 % and 64 % in 12-15 min from its quickstart's; with a residual of 0.025 instead, 70 % -> 0 %. "
              "The drawer's DART checkpoint with a FIFO bank of 8: closed 79 % -> 99 % (95-100) in 30 min (DPPO: 74-86 % "
              "in six 60-min runs)"),
    tasks=("HGAR-AlohaPlacement-v0", "HGAR-AlohaDrawer-v0", "HGAR-AlohaMouse-v0", "HGAR-AlohaTowel-v0"),
)

RECIPES = {(recipe.settings["algo"], task): recipe for recipe in (PUSHT, PUSHT_M, ALOHA, QC, QC_ALOHA)
           for task in recipe.tasks}
# a task without a measured recipe for a method gets that method's generic one: PushT's
GENERIC_QC = Recipe(name="generic qc (PushT's, not measured on this task)", settings=dict(QC.settings),
                    evidence="none on this task: PushT's qc recipe, " + QC.evidence)
GENERIC_OF = {"dppo": GENERIC, "qc": GENERIC_QC}
# each task's method when --algo is not given: the one measured to gain most there from the same checkpoint
# (docs/finetuning.md): qc on PushT, the drawer and the mouse; DPPO on PushT-M, placement and the towel,
# where qc is not measured
WINNER = {**{task: "dppo" for (_, task) in RECIPES},
          **{task: "qc" for task in ("HGAR-PushT-v0", "HGAR-AlohaDrawer-v0", "HGAR-AlohaMouse-v0")}}
ALGOS = tuple(GENERIC_OF)


def recipe_for(env_id: str, algo: str | None = None) -> Recipe:
    """The recipe of ``env_id`` for ``algo`` (None: the task's winning method), or that method's generic one."""
    algo = algo or WINNER.get(env_id, "dppo")
    return RECIPES.get((algo, env_id), GENERIC_OF[algo])
