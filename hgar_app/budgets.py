"""The budgets of the application's pipelines, in one place: what each stage of ``hgar quickstart`` and
each variant of ``hgar study`` is given, in steps and episodes (never minutes, so that a figure does not
depend on the machine), and the quickstart's measured rates that turn a budget into expected minutes.
"""

from __future__ import annotations

from typing import NamedTuple

import hgar_env


class QuickstartBudget(NamedTuple):
    """What each stage of ``hgar quickstart`` does."""

    demos: int
    pretrain_steps: int
    ft_iterations: int
    ft_chunks: int  # chunks per fine-tuning iteration
    ft_envs: int  # envs that collect them
    eval_episodes: int
    eval_max_steps: int | None  # None: the env's own limit


SMOKE = QuickstartBudget(3, 4, 1, 8, 2, 2, 24)  # a check that every stage runs, in under a minute; its figures mean nothing
# family ("pusht": PushT and PushT-M; "aloha": the four ALOHA tasks) -> budget name -> budget, for the tasks
# that fine-tune with DPPO. ALOHA's default (placement, the towel) is the low-dim mouse row of the README (200
# demonstrations, 6,000 steps), with fewer fine-tuning iterations: its episodes are longer and its recipe's std
# floor smaller.
QUICKSTART_BUDGETS = {
    "pusht": {"default": QuickstartBudget(200, 3000, 20, 256, 4, 50, None), "smoke": SMOKE},
    "aloha": {"default": QuickstartBudget(200, 6000, 10, 256, 4, 50, None), "smoke": SMOKE},
}
# a task whose winning method is not DPPO has its own fine-tuning budget: PushT's qc takes 180 iterations
# of 256 chunks from 16 envs, what fits the quickstart's 30 minutes beside its other stages (120 gave
# 26 % -> 46 % on 50 seeds, the intervals overlapping; the weak start's in-run evaluations rise past 120).
# The mouse's qc takes 120 iterations, what its 12-minute runs from the quickstart's own checkpoint made
# (70 % -> 81 % and 64 % on 100 seeds; DPPO's 10: 70 % -> 72 %); the drawer's the 90 its measured 30-minute
# run made (from the README's checkpoint; its quickstart's own fine-tuning is not measured)
TASK_BUDGETS = {"HGAR-PushT-v0": {"default": QuickstartBudget(200, 3000, 180, 256, 16, 50, None), "smoke": SMOKE},
                "HGAR-AlohaMouse-v0": {"default": QuickstartBudget(200, 6000, 120, 256, 16, 50, None), "smoke": SMOKE},
                "HGAR-AlohaDrawer-v0": {"default": QuickstartBudget(200, 6000, 90, 256, 16, 50, None), "smoke": SMOKE}}


class Rates(NamedTuple):
    """Seconds per unit of each stage, measured on the 2-core CPU (``quickstart.expected_minutes``)."""

    demo: float  # one expert demonstration
    step: float  # one pretraining step (tiny, low-dim)
    eval_episode: float  # one evaluation episode at the env's time limit, 2 envs
    finetune_setup: float  # the fine-tuning stage's set-up (its envs load the checkpoint)
    ft_chunk: dict[str, float]  # one collected and learned chunk, per fine-tuning method


# PushT: the default quickstart with DPPO (24.6 min in all): expert episodes 0.27 s each, 3,000 steps in
# 14.7 min, 50 evaluation episodes in 90 s (a weak policy's episodes run to the time limit), 20 DPPO
# iterations of 256 chunks in 346 s; with qc (24.6 min in all, 726a812), its 120 iterations of 256 chunks
# from 16 envs in 7.2 min, the stage's set-up and the demonstrations' replay included. ALOHA: the mouse's default quickstart
# (35.2 min in all, docs/results.md): 200 demonstrations in 4.05 min, 6,000 steps in 27.8, 50 evaluation
# episodes in 1.1 min, the fine-tuning stage (10 iterations of 256 chunks) in 1.1; qc on the drawer (alone,
# 16 envs, best-of-4): 90 iterations of 256 chunks collected in 8.4 min and learned from in 2.7.
RATES = {"pusht": Rates(0.27, 0.29, 90 / 50, 20, {"dppo": 16 / 256, "qc": (7.2 * 60 - 20) / (120 * 256)}),
         "aloha": Rates(1.2, 0.278, 1.32, 20, {"dppo": 0.018, "qc": (8.38 + 2.68) * 60 / (90 * 256)})}
# qc's replay of the demonstrations into its buffer, seconds per demonstration, where its task's is not in
# its per-chunk rate (PushT's is): 400 replayed in 744 s (drawer) and 288 s (mouse), alone
REPLAY_SECONDS = {"HGAR-AlohaDrawer-v0": 744 / 400, "HGAR-AlohaMouse-v0": 288 / 400}
# seconds per expert demonstration, where a task's differs from its family's: 200 collected in 14 min
# (placement), 18 min (drawer), 10.4 min (towel)
DEMO_SECONDS = {"HGAR-AlohaPlacement-v0": 4.2, "HGAR-AlohaDrawer-v0": 5.4, "HGAR-AlohaTowel-v0": 3.1}


def family(task: str) -> str:
    """The budget family of a task: "aloha" for the ALOHA tasks, else "pusht"."""
    return "aloha" if hgar_env.env_id(task) in hgar_env.ALOHA_IDS else "pusht"


def budget_of(task: str, budget: str) -> QuickstartBudget:
    """The quickstart budget named ``budget`` of ``task``: its own where it has one, else its family's."""
    own = TASK_BUDGETS.get(hgar_env.env_id(task), {})
    return own[budget] if budget in own else QUICKSTART_BUDGETS[family(task)][budget]


class StudyBudget(NamedTuple):
    """What ``hgar study`` gives each variant."""

    demos: int
    steps: int  # pretraining steps per variant
    episodes: int  # evaluation seeds per variant
    max_steps: int | None  # evaluation episode limit (None: the env's)
    lerobot: tuple[str, ...] = ()  # lerobot-train's options for the size of its Diffusion Policy


# LeRobot's Diffusion Policy leaves an ENV feature (observation.environment_state: the block pose in px and
# rad) unnormalised by default; so trained, its 4,200-step PushT policy ignored its inputs (0 %, score 0.162,
# about random's). Every feature is scaled to [-1, 1] here, as its state and actions are by default.
LEROBOT_NORMALIZATION = ('--policy.normalization_mapping={"VISUAL": "MEAN_STD", "STATE": "MIN_MAX", "ENV": "MIN_MAX", '
                         '"ACTION": "MIN_MAX"}')
STUDY_BUDGETS = {
    # 1,000 demonstrations and 6,600 steps: PushT's 30-minute low-dim row (70 %); 100 seeds, as the issue asks.
    # LeRobot's Diffusion Policy at a CPU's size: a 3-level U-Net of (64, 128, 256), 10 inference steps
    "default": StudyBudget(1000, 6600, 100, None, ("--policy.down_dims=[64,128,256]", "--policy.num_inference_steps=10",
                                               "--batch_size=64", LEROBOT_NORMALIZATION)),
    "smoke": StudyBudget(3, 4, 2, 24, ("--policy.down_dims=[32,64]", "--policy.diffusion_step_embed_dim=32",
                                  "--policy.num_inference_steps=4", "--batch_size=4",
                                  LEROBOT_NORMALIZATION)),  # its numbers mean nothing
}
