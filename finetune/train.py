"""``hgar finetune``: fine-tuning an H-GAR checkpoint from environment rewards, the loop of both methods.

    hgar finetune --checkpoint runs/pretrain/pusht-lowdim/checkpoint --minutes 60

``--algo`` picks the method (default: the task's recipe's): ``qc`` (``finetune.qc``: an off-policy chunk
critic and a residual over the frozen refiner; its run is ``finetune.qc_run.QCRun``) or ``dppo``, below.
Both run in this loop: collect with torchrl's collector, ``run.update``, log, evaluate, checkpoint.
What follows is DPPO's.

Top to bottom: set-up (seed, policy, actor and critic, chunk envs, torchrl collector, GAE, replay buffer,
loss, optimisers), then per iteration: collect ``frames_per_batch`` chunks, compute advantages (GAE
over chunks, gamma per chunk; ``terminated`` ends the bootstrap, a time-limit ``truncated`` does not),
PPO epochs over minibatches (the critic alone during the warm-up iterations), log, evaluate through
``hgar eval``'s code every ``eval_every`` iterations, checkpoint. The run directory holds
``checkpoint/`` (a complete H-GAR policy, loadable by ``hgar eval``, whose config carries the stochastic
sampler it was trained with, plus the trainer state for ``--resume``), ``log.csv``, ``tb/`` and
``evals/``, and ``best/``: the policy of the in-run evaluation with the highest success (then score, or
stage completion), the pretrained one's at iteration 0 included, chosen on the evaluations' seeds (from
100,000). A non-finite reward or loss stops the run; the last checkpoint written stays the good one.
Ctrl-C keeps the checkpoint of the last finished iteration, which ``--resume`` continues.
"""

from __future__ import annotations

import csv
import functools
import inspect
import json
import logging
import math
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch
from tqdm import tqdm

import hgar_env
from finetune.chunk_env import BankEncoder, ChunkEnv
from finetune.recipes import EVIDENCE, recipe_for
from finetune.run import LOG_COLUMNS, STATE, Run
from hgar_env.errors import MissingInputError, UserError
from hgar_policy.config import HGARConfig
from hgar_policy.evaluation.report import figure
from hgar_policy.policy import HGARPolicy
from hgar_policy.precision import autocast_dtype
from hgar_policy.provenance import git_revision
from hgar_policy.runs import logged_seconds, open_log, replace_dir, run_name, start_run
from hgar_policy.train import stream_seed

# torchrl (and finetune.dppo, built on it) and TensorBoard load when a run starts, inside the functions
# that use them, so that `hgar finetune --help` does not wait for them

# settings a resumed run may change: budgets, evaluation cadence and display
RESUMABLE_CHANGES = {"resume", "overwrite", "out", "minutes", "iterations", "eval_every", "progress"}
# options removed once measured to give nothing (docs/results.md), with the value that turned each off
REMOVED_OPTIONS = {"clip_base": None, "step_discount": 1.0, "reward_scale": False}


@dataclass
class FinetuneArgs:
    """The settings of one fine-tuning run: ``hgar finetune``'s options, saved in the run's ``run.json``."""

    # the options --help shows first; the others are under "advanced options"
    COMMON: ClassVar[tuple[str, ...]] = ("checkpoint", "task", "algo", "out", "iterations", "minutes", "resume",
                                         "overwrite")

    checkpoint: str
    """the H-GAR checkpoint to fine-tune (a directory written by hgar pretrain)"""
    task: str | None = None
    """task name or env id (default: the checkpoint's)"""
    out: str | None = None
    """run directory (default: runs/finetune/<the checkpoint's run>)"""
    algo: Literal["dppo", "qc"] | None = None
    """dppo: PPO on the refiner's denoising chain; qc: an off-policy chunk critic and a residual over the frozen refiner (default: the task's recipe)"""
    reward: Literal["success", "dense", "progress", "shaped"] | None = None
    """success: 1 on success; dense: the env's reward; progress: the progress's change, +1 on success; shaped: progress with ALOHA's dense terms (default: recipe's)"""
    iterations: int | None = None
    """iterations (collect, then update) (default: the recipe's)"""
    minutes: float | None = None
    """stop early, with a checkpoint, before an iteration that would end past this many minutes of wall time"""
    frames_per_batch: int | None = None
    """chunks collected per iteration, over all envs (default: the recipe's)"""
    num_envs: int | None = None
    """chunk envs per collector process (default: the recipe's)"""
    num_collectors: int = 1
    """collector processes (torchrl Collector workers when more than 1)"""
    epochs: int | None = None
    """PPO epochs over each iteration's chunks (default: the recipe's)"""
    minibatch: int | None = None
    """chunks per PPO minibatch (default: the recipe's)"""
    ft_steps: int | None = None
    """the last K denoising steps fine-tuned; the earlier ones run a frozen copy (default: the recipe's)"""
    eta: float | None = None
    """DDIM eta of the stochastic chain (0: noise only from the std floor) (default: the recipe's)"""
    min_std: float | None = None
    """floor of each denoising step's std, in the normalised action range (default: the recipe's)"""
    noise_clip: float = 3.0
    """each step's noise clipped at this many sigma"""
    explore_frozen: bool | None = None
    """the std floor on the frozen early steps too (off: noise only where PPO learns) (default: the recipe's)"""
    eval_sampler: Literal["ddim", "mean", "train"] = "mean"
    """the saved policy's sampler: ddim, the checkpoint's own; mean, the trained chain without noise (DPPO's); train, the stochastic chain"""
    trainable: str = "iaar,fine_head"
    """comma-separated parts trained: iaar, fine_head"""
    actor_lr: float | None = None
    """actor learning rate (AdamW) (default: the recipe's)"""
    critic_lr: float | None = None
    """critic learning rate (AdamW) (default: the recipe's)"""
    gamma: float | None = None
    """discount per chunk (default: the recipe's)"""
    lmbda: float | None = None
    """GAE lambda (default: the recipe's)"""
    clip_epsilon: float | None = None
    """PPO ratio clip (default: the recipe's)"""
    target_kl: float | None = None
    """end an iteration's PPO epochs at the first minibatch whose approximate KL exceeds this (none: every epoch runs)"""
    grad_clip: float = 1.0
    """gradient norm clip of actor and critic"""
    critic_warmup: int | None = None
    """first iterations that train only the critic (default: the recipe's)"""
    eval_every: int | None = None
    """iterations between closed-loop evaluations (0: none) (default: the recipe's)"""
    eval_episodes: int = 50
    """episodes per evaluation (seeds from 100000)"""
    eval_envs: int = 2
    """envs per evaluation"""
    max_episode_steps: int | None = None
    """episode step limit (default: the env's)"""
    bank_strategy: Literal["similarity", "fifo", "random"] | None = None
    """the memory bank kept in rollouts, evaluations and the fine-tuned checkpoint (default: the checkpoint's)"""
    bank_size: int | None = None
    """that bank's entries (default: the checkpoint's)"""
    samples: int | None = None
    """qc: chunks the refiner samples per call; with more than 1 the critic picks one (default: the recipe's)"""
    candidate_spread: float | None = None
    """qc: std of the direction that moves each candidate after the first away from the refiner's sample, normalised units (default: the recipe's)"""
    utd: float | None = None
    """qc: critic updates per collected chunk (the update-to-data ratio) (default: the recipe's)"""
    demos: str | None = None
    """qc: demonstrations replayed into the critic's batches (default: the dataset the checkpoint was pretrained on)"""
    demo_episodes: int | None = None
    """qc: the first this many of those episodes (default: all)"""
    demo_share: float | None = None
    """qc: share of each critic batch drawn from the demonstrations (default: the recipe's)"""
    critic_members: int | None = None
    """qc: the critic ensemble's members (default: the recipe's)"""
    critic_width: int | None = None
    """qc: the width of each member's two hidden layers (default: the recipe's)"""
    batch_size: int | None = None
    """qc: transitions per critic update (default: the recipe's)"""
    tau: float | None = None
    """qc: Polyak rate of the target critic per update (default: the recipe's)"""
    residual_scale: float | None = None
    """qc: the largest correction of each sampled chunk's executed actions, normalised units (0: none, best-of-N only) (default: the recipe's)"""
    explore: float | None = None
    """qc: std of the residual's exploration noise in collection, in units of --residual-scale (default: the recipe's)"""
    refiner_lr: float | None = None
    """qc: rate of distilling the critic's pick of --samples chunks into the refiner (PA-RL); 0: it stays frozen (default: the recipe's)"""
    replay_size: int = 300_000
    """qc: online chunks the replay keeps (the oldest are dropped)"""
    seed: int = 0
    """seed of the networks, the chain's noise and the envs"""
    amp: bool = False
    """the networks under bf16 autocast (CUDA, CPUs with bf16 units); off: bf16 rounding moves PPO ratios past small clips"""
    resume: bool = False
    """continue the run in --out from its last checkpoint"""
    overwrite: bool = False
    """replace the run already in --out"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self):
        if self.task is not None:
            hgar_env.env_id(self.task)  # UserError naming the valid tasks
        if self.out is None:
            self.out = f"runs/finetune/{run_name(self.checkpoint)}"
        self.check()

    def check(self) -> None:
        """Each setting in its range (those left to the recipe, None, once it has filled them in)."""
        at_least_1, positive = (lambda v: v >= 1, "at least 1"), (lambda v: v > 0, "positive")
        zero_or_more, unit = (lambda v: v >= 0, "0 or more"), (lambda v: 0 <= v <= 1, "in [0, 1]")
        rules = {"iterations": at_least_1, "frames_per_batch": at_least_1, "num_envs": at_least_1,
                 "num_collectors": at_least_1, "epochs": at_least_1, "minibatch": at_least_1, "ft_steps": at_least_1,
                 "eta": zero_or_more, "min_std": zero_or_more, "noise_clip": positive, "actor_lr": positive,
                 "critic_lr": positive, "gamma": (lambda v: 0 < v <= 1, "in (0, 1]"), "lmbda": unit,
                 "clip_epsilon": positive, "target_kl": positive,
                 "critic_warmup": zero_or_more, "eval_every": zero_or_more,
                 "eval_episodes": at_least_1, "eval_envs": at_least_1, "max_episode_steps": at_least_1,
                 "minutes": positive, "bank_size": (lambda v: v >= 2, "at least 2"),
                 "samples": at_least_1, "candidate_spread": unit, "utd": positive, "demo_share": unit,
                 "demo_episodes": at_least_1, "critic_members": (lambda v: v >= 2, "at least 2"),
                 "critic_width": at_least_1, "batch_size": at_least_1, "tau": (lambda v: 0 < v <= 1, "in (0, 1]"),
                 "replay_size": at_least_1, "residual_scale": unit, "explore": zero_or_more,
                 "refiner_lr": zero_or_more}
        for name, (ok, valid) in rules.items():
            value = getattr(self, name)
            if value is not None and not ok(value):
                raise UserError(f"--{name.replace('_', '-')} must be {valid}, got {value}")

    def with_recipe(self, env_id: str):
        """These settings with those left to the recipe (None) taken from ``env_id``'s; and the recipe."""
        recipe = recipe_for(env_id, self.algo)
        filled = replace(self, **{k: v for k, v in recipe.settings.items() if getattr(self, k) is None})
        filled.check()
        return filled, recipe


def make_env(checkpoint: str, task: str | None, reward: str, first_seeds: list[int], stride: int,
             max_episode_steps=None, bank: tuple[str | None, int | None] = (None, None)):
    """A torchrl env of chunk envs (serial), one per first seed; env j plays first_seeds[j], then + stride
    each episode; ``success``, ``episode_seed`` and the chunk's own entries read from ``info``; ``bank``:
    (strategy, size) of the memory bank kept instead of the checkpoint's (None: as trained)."""
    from torchrl.envs import GymWrapper, RewardSum, SerialEnv, TransformedEnv
    from torchrl.envs.gym_like import default_info_dict_reader

    encoder = BankEncoder.from_pretrained(checkpoint)  # config, normaliser, chunk encoder: not the policy
    if any(bank):
        encoder.cfg = encoder.cfg.with_bank(*bank)

    def one(first: int):
        env = GymWrapper(ChunkEnv(encoder, task, reward, max_episode_steps, seeds=(first, stride)))
        env.set_info_dict_reader(default_info_dict_reader(["is_success", "executed_steps", "env_reward", "episode_seed",
                                                         "stages_done"]))
        return env

    return TransformedEnv(SerialEnv(len(first_seeds), [lambda f=f: one(f) for f in first_seeds]), RewardSum())


class _Run(Run):
    """DPPO's run: the chain actor and the value critic, their optimisers, and its checkpoint."""

    def __init__(self, args, out, source, policy, actor, critic, env_id, device, stage_names=()):
        super().__init__(args, out, source, policy, env_id, device, stage_names)
        self.actor, self.critic = actor, critic
        self.actor_optim = torch.optim.AdamW(actor.trainable_parameters(), lr=args.actor_lr, weight_decay=0.0)
        self.critic_optim = torch.optim.AdamW(critic.parameters(), lr=args.critic_lr, weight_decay=0.0)

    def finetuned_policy(self):
        args, actor = self.args, self.actor
        sampler = {"ddim": {}, "train": actor.sampler_config(),
                   "mean": {"sample_eta": actor.eta, "sample_min_std": 0.0, "sample_noise_clip": 0.0}}[args.eval_sampler]
        info = {"iterations": self.iteration, "env_steps": self.frames, "reward": args.reward,
                "chain": actor.sampler_config(), "ft_steps": actor.ft_steps, "trainable": args.trainable}
        return actor.export(sampler, {"finetune": info})

    def checkpoint(self) -> None:
        tmp = self.out / "checkpoint.tmp-finetune"
        self.finetuned_policy().save_pretrained(tmp, {"pretrained checkpoint": str(self.source),
                                                      "command": "hgar finetune (run.json holds its settings)"})
        torch.save({"critic": self.critic.state_dict(), "base_iaar": self.actor.base_iaar.state_dict(),
                    "base_head": self.actor.base_head.state_dict(), "actor_optim": self.actor_optim.state_dict(),
                    "critic_optim": self.critic_optim.state_dict(), "torch_rng": torch.get_rng_state(),
                    "iteration": torch.tensor(self.iteration), "frames": torch.tensor(self.frames),
                    "episode_seeds": torch.as_tensor(self.seeds)}, tmp / STATE)
        replace_dir(tmp, self.out / "checkpoint")

    columns = LOG_COLUMNS

    def prepare(self) -> None:
        """After the collector and a resumed run's state: GAE, the iteration's buffer and the loss."""
        self._learner = _learner(self.args, self, self.device)

    def update(self, batch) -> tuple:
        """Advantages and PPO epochs on the collected ``batch``: (the flat batch, its log columns)."""
        batch, stats = _update(self.args, self, batch, *self._learner)
        return batch, _ppo_columns(stats)

    def load(self, state: dict) -> None:
        self.critic.load_state_dict(state["critic"])
        self.actor.base_iaar.load_state_dict(state["base_iaar"])
        self.actor.base_head.load_state_dict(state["base_head"])
        self.actor_optim.load_state_dict(state["actor_optim"])
        self.critic_optim.load_state_dict(state["critic_optim"])
        torch.set_rng_state(state["torch_rng"])
        self.iteration, self.frames = int(state["iteration"]), int(state["frames"])


def _setup(args: FinetuneArgs, out: Path, source: Path, device: str) -> _Run:
    """Policy, actor, critic and optimisers, from the checkpoint (or the resumed run's policy)."""
    from finetune.dppo import ChainActor, Critic

    policy = HGARPolicy.from_pretrained(source, device=device)
    if args.bank_strategy or args.bank_size:  # before the actor reads the config (a resumed run's has it already)
        policy.keep_bank(args.bank_strategy, args.bank_size)
    actor = ChainActor(policy, args.ft_steps, args.eta, args.min_std, args.noise_clip,
                       tuple(s for s in args.trainable.split(",") if s), autocast_dtype(args.amp, device),
                       args.explore_frozen).to(device)
    probe = ChunkEnv(policy, args.task, args.reward, args.max_episode_steps)  # one env, for the state's size
    state_dim, privileged, stage_names = probe.observation_space["critic_state"].shape[-1], probe.privileged, probe.stage_names
    probe.close()
    critic = Critic(actor, state_dim, latents=not privileged).to(device)
    env_id = policy.cfg.env_id if args.task is None else hgar_env.env_id(args.task)
    return _Run(args, out, source, policy, actor, critic, env_id, device, stage_names)


def _collector(args: FinetuneArgs, run: _Run):
    from torchrl.collectors import Collector

    source, device, n = str(run.source), run.device, args.num_envs
    seeds = [int(s) for s in run.seeds]
    bank = (args.bank_strategy, args.bank_size)
    env_fns = [lambda i=i: make_env(source, args.task, args.reward, seeds[i * n : (i + 1) * n], len(seeds),
                                    args.max_episode_steps, bank) for i in range(args.num_collectors)]
    if args.num_collectors > 1:  # each worker process draws the chain's noise from its own stream
        env_fns = [functools.partial(_seeded, stream_seed(args.seed, run.iteration, i), fn) for i, fn in enumerate(env_fns)]
    kw = dict(frames_per_batch=args.frames_per_batch, total_frames=args.iterations * args.frames_per_batch,
              policy_device=device, env_device="cpu", storing_device=device, auto_register_policy_transforms=False)
    if args.num_collectors > 1:
        from torchrl.weight_update import SharedMemWeightSyncScheme

        if not _atomic_weight_sync():
            import torchrl

            raise UserError(f"--num-collectors {args.num_collectors} needs torchrl 0.15's atomic weight sync, so that "
                            f"no worker acts with half-updated weights; this environment has torchrl {torchrl.__version__} "
                            "(LeRobot's venv: torch 2.10 gets torchrl 0.14). Use --num-collectors 1")

        # workers act with the weights of the last update_policy_weights_(), never a half-updated mix
        collector = Collector(env_fns, run.actor, num_collectors=args.num_collectors, sync=True,
                              weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)}, **kw)
    else:
        collector = Collector(env_fns[0](), run.actor, **kw)
    return collector  # not collector.set_seed: each env plays its own episode seeds (make_env)


def _seeded(seed: int, make_env):
    """``make_env()``, run in a collector worker, after seeding that worker's torch RNG, which the actor
    samples the chain's noise from: workers forked from one process would otherwise share one stream, and
    spawned ones start from unseeded entropy. The seed depends on the run's seed, the iteration the
    collector starts at (a resumed run does not replay its first noise) and the worker."""
    torch.manual_seed(seed)
    return make_env()


def _atomic_weight_sync() -> bool:
    from torchrl.weight_update import SharedMemWeightSyncScheme

    return "atomic" in inspect.signature(SharedMemWeightSyncScheme.__init__).parameters


def _update(args: FinetuneArgs, run: _Run, batch, gae, buffer, loss_fn):
    """Advantages, then PPO epochs over the iteration's chunks; returns the flat batch and the mean of
    the loss terms (None when no minibatch ran)."""
    actor, critic = run.actor, run.critic
    if not (torch.isfinite(batch["next", "reward"]).all() and torch.isfinite(batch["next", "env_reward"]).all()):
        raise FloatingPointError("the env returned a non-finite reward")
    with torch.no_grad():
        gae(batch)  # over (envs, time): advantages run along each env's chunks
        batch = batch.reshape(-1)
        if actor.autocast is not None:  # bf16 rounds the rollout's (small-batch) log-probs apart from
            # the epochs' by more than the clip ratio: take the old ones on the update path itself
            batch["sample_log_prob"] = torch.cat([actor.chain_log_prob(part) for part in batch.split(args.minibatch)])
    buffer.empty()
    buffer.extend(batch)
    stats = []
    warm = run.iteration < args.critic_warmup
    for _ in range(args.epochs * max(1, len(buffer) // args.minibatch)):
        losses = loss_fn(buffer.sample())
        critic_loss, actor_loss = losses["loss_critic"], losses["loss_objective"]
        if not (torch.isfinite(critic_loss) and torch.isfinite(actor_loss)):
            raise FloatingPointError(f"loss diverged (actor {actor_loss.item()}, critic {critic_loss.item()})")
        if args.target_kl is not None and not warm and float(losses["kl_approx"]) > args.target_kl:
            stats.append(losses.detach())
            break  # DPPO's early stop: the chain has moved far enough from the one that collected
        run.critic_optim.zero_grad(set_to_none=True)
        run.actor_optim.zero_grad(set_to_none=True)
        (critic_loss if warm else critic_loss + actor_loss).backward()
        torch.nn.utils.clip_grad_norm_(critic.parameters(), args.grad_clip)
        run.critic_optim.step()
        if not warm:
            torch.nn.utils.clip_grad_norm_(actor.trainable_parameters(), args.grad_clip)
            run.actor_optim.step()
        stats.append(losses.detach())
    return batch, (torch.stack(stats).mean() if stats else None)


def _ppo_columns(stats) -> dict:
    """DPPO's log columns from the mean of an iteration's loss terms (none when no minibatch ran)."""
    if stats is None:
        return {}
    return {"train/kl": float(stats["kl_approx"]), "train/clip_fraction": float(stats["clip_fraction"]),
            "train/value_mse": float(stats["value_mse"]), "train/value_ev": float(stats["value_explained_variance"])}


class _Log:
    """The run's log.csv, TensorBoard events and progress bar, continued where a resumed run stopped."""

    def __init__(self, args: FinetuneArgs, run: Run, start: float, columns: list[str] | None = None):
        """``columns``: the method's log columns (DPPO's ``LOG_COLUMNS`` by default); each stage's follow."""
        from torch.utils.tensorboard import SummaryWriter
        self.columns = list(columns or LOG_COLUMNS)
        # the log's clock goes on from where a resumed run's kept rows stopped
        self.run, self.start = run, start - (logged_seconds(run.out / "log.csv", run.iteration) if args.resume else 0.0)
        # an ALOHA task's stages, each done in the training rollouts' finished episodes and in the evaluations
        self.stage_columns = [f"{part}/{name}" for part in ("train", "eval") for name in run.stage_names]
        self.file, self.csv = open_log(run.out / "log.csv", self.columns + self.stage_columns,
                                       run.iteration if args.resume else None)
        self.writer = SummaryWriter(run.out / "tb", purge_step=run.frames if args.resume else None)
        self.bar = tqdm(total=args.iterations, initial=run.iteration, desc="finetune", disable=not args.progress,
                        file=sys.stderr)

    def first_evaluation(self, m: dict) -> None:
        """The row of the evaluation before any update (iteration 0)."""
        self._write({"iteration": 0, "time/elapsed_s": round(time.perf_counter() - self.start, 1),
                     "train/env_steps": 0, "train/chunks": 0, "train/episodes": 0, **self._evaluation(m)})

    def _evaluation(self, m: dict) -> dict:
        """An in-run evaluation's columns: success, score and each stage's rate."""
        rates = m.get("stage_rates", {})
        return {"eval/success_rate": m.get("success_rate", ""), "eval/score": m.get("score", ""),
                **{f"eval/{name}": rates.get(name, "") for name in self.run.stage_names}}

    def iteration(self, batch, learner: dict, ev: dict, seconds: tuple[float, float, float]) -> None:
        """One iteration's row: the training rollouts' episodes, the learner's columns (``learner``), the
        evaluation if one ran, and the seconds spent collecting, updating and evaluating."""
        run = self.run
        after = batch["next"]  # the state after each chunk: its reward, flags and running episode sums
        done = after["done"].reshape(-1)
        episodes = int(done.sum())
        success = float(after["is_success"].reshape(-1)[done].float().mean()) if episodes else float("nan")
        ret = float(after["episode_reward"].reshape(-1)[done].mean()) if episodes else float("nan")
        stages = after["stages_done"].reshape(-1)[done]
        row = {"iteration": run.iteration, "time/elapsed_s": round(time.perf_counter() - self.start, 1),
               "train/env_steps": run.frames, "train/chunks": len(batch), "train/episodes": episodes,
               "train/success_rate": success, "train/return": ret, "train/reward_per_chunk": float(after["reward"].mean()),
               **dict(zip(("time/collect_s", "time/update_s", "time/eval_s"), (round(x, 2) for x in seconds))),
               # stage k+1 done: more than k stages done, as they are done in order
               **{f"train/{name}": float((stages > k).float().mean()) if episodes else float("nan")
                  for k, name in enumerate(run.stage_names)}}
        self._write({**row, **learner, **(self._evaluation(ev) if ev else {})})
        if ev:
            plot_curve(run.out / "log.csv", run.out / "curve.png")
        self.bar.update(1)
        self.bar.set_postfix(steps=run.frames, success=f"{success:.2f}",
                             **({"eval": f"{ev['success_rate']:.2f}"} if ev else {}))

    def _write(self, row: dict) -> None:
        """One row of log.csv by column name (a column left out is empty), and its curves to TensorBoard."""
        columns = self.columns + self.stage_columns
        unknown = set(row) - set(columns)
        if unknown:
            raise KeyError(f"log.csv has no column {sorted(unknown)}")
        self.csv.writerow([row.get(c, "") for c in columns])
        self.file.flush()
        for key in columns:  # the curves: every train/ and eval/ figure of the row
            value = row.get(key, "")
            if key.startswith(("train/", "eval/")) and value != "" and not math.isnan(value):
                self.writer.add_scalar(key, value, self.run.frames)

    def close(self) -> None:
        self.bar.close()
        self.writer.close()
        self.file.close()


def _learner(args: FinetuneArgs, run: _Run, device: str):
    """torchrl's GAE over the critic, the iteration's replay buffer, and the DPPO loss."""
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.objectives.value import GAE

    from finetune.dppo import DPPOLoss

    gae = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=run.critic.module(), average_gae=False,
              deactivate_vmap=True)
    buffer = ReplayBuffer(storage=LazyTensorStorage(args.frames_per_batch, device=device),
                          sampler=SamplerWithoutReplacement(), batch_size=args.minibatch)
    return gae, buffer, DPPOLoss(run.actor, run.critic, args.clip_epsilon)


# the settings only --algo qc reads (their help says "qc:"); given to DPPO they are refused, not ignored
QC_SETTINGS = ("samples", "candidate_spread", "utd", "demos", "demo_episodes", "demo_share", "critic_members",
               "critic_width", "batch_size", "tau", "residual_scale", "explore", "refiner_lr")


def _with_recipe(args: FinetuneArgs, source: Path) -> FinetuneArgs:
    """The settings left to the recipe filled from the task's (``finetune.recipes``), said in one line."""
    cfg = HGARConfig.from_json((source / "config.json").read_text())
    env_id = cfg.env_id if args.task is None else hgar_env.env_id(args.task)
    algo = recipe_for(env_id, args.algo).settings["algo"]
    given = [f"--{k.replace('_', '-')}" for k in QC_SETTINGS if getattr(args, k) is not None]
    if algo != "qc" and given:
        raise UserError(f"{', '.join(given)} {'is a setting' if len(given) == 1 else 'are settings'} of --algo qc, "
                        f"and this run is {algo}'s: give --algo qc, or leave {'it' if len(given) == 1 else 'them'} out")
    if args.ft_steps is None and cfg.frozen_refiner_steps:  # fine-tuned before: the same last steps again
        args = replace(args, ft_steps=cfg.sample_steps - cfg.frozen_refiner_steps)
    if args.ft_steps is not None and args.ft_steps > cfg.sample_steps:
        raise UserError(f"--ft-steps {args.ft_steps} exceeds the checkpoint's {cfg.sample_steps} denoising steps")
    filled, recipe = args.with_recipe(env_id)
    if recipe.settings.get("ft_steps", 0) > cfg.sample_steps and args.ft_steps is None:
        filled = replace(filled, ft_steps=cfg.sample_steps)
    taken = {k: getattr(filled, k) for k in recipe.settings if getattr(args, k) is None}
    print(f"hgar finetune: recipe {recipe.name} for {env_id} (why: {EVIDENCE}); from it: "
          + ", ".join(f"{k}={v}" for k, v in taken.items()) if taken else
          f"hgar finetune: every recipe setting given by flags (recipe {recipe.name} for {env_id})", flush=True)
    return filled


def _start(args: FinetuneArgs, out: Path, source: Path):
    """The method's run (a resumed one's state restored) and its collector; writes ``run.json``."""
    device = "cuda" if torch.cuda.is_available() else "cpu"
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    if args.algo == "qc":
        from finetune.qc_run import setup as setup_qc

        run = setup_qc(args, out, source, device)
    else:
        run = _setup(args, out, source, device)
    state = torch.load(out / "checkpoint" / STATE, weights_only=True) if args.resume else None
    if state is not None:
        run.resume_seeds(state)  # the collector's envs start where the run stopped
    collector = _collector(args, run)  # its envs draw from torch's RNG: restore a resumed run's after them
    if state is not None:
        run.load(state)
    run.prepare()
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": asdict(args), "source": str(source), "env_id": run.env_id,
                                              "git_revision": git_revision(), "device": device,
                                              "autocast": str(getattr(run.actor, "autocast", None))}, indent=1))
    return run, collector


def train(args: FinetuneArgs) -> dict:
    """Fine-tune as ``args`` says; returns how the run stopped, its iterations, env steps and minutes, and
    what ``best/`` holds (``_Run.best``).

    Raises ValueError for a checkpoint or run directory that does not fit (before any work), and
    KeyboardInterrupt, with what was kept as its message, on Ctrl-C.
    """
    import torchrl  # noqa: F401  its first import sets its logger to INFO: import it before quietening it

    logging.getLogger("torchrl").setLevel(logging.WARNING)  # its INFO lines (colour codes) would fill every log
    start = time.perf_counter()
    out = Path(args.out)
    source = out / "checkpoint" if args.resume else Path(args.checkpoint)
    if not (source / "config.json").exists():
        raise MissingInputError(f"no H-GAR checkpoint at {source} (--checkpoint)")
    args = _with_recipe(args, source)
    start_run(out, asdict(args), STATE, args.resume, args.overwrite, RESUMABLE_CHANGES, REMOVED_OPTIONS)
    run, collector = _start(args, out, source)
    log = _Log(args, run, start, run.columns)
    result, eval_s = {"stopped": "done"}, 0.0  # eval_s: the last evaluation's seconds
    try:
        if run.iteration == 0:
            run.checkpoint()  # so that a run stopped in its first iteration still leaves a loadable checkpoint
            if args.eval_every > 0:
                began = time.perf_counter()
                first = run.evaluate()
                log.first_evaluation(first)
                run.keep_if_best(first)
                eval_s = time.perf_counter() - began
        ready = time.perf_counter()
        for batch in collector:
            collected = time.perf_counter()
            if run.iteration >= args.iterations:
                break
            run.note_seeds(batch)
            batch, learner = run.update(batch)
            collector.update_policy_weights_()
            run.iteration += 1
            run.frames += int(batch["next", "executed_steps"].sum())
            updated = time.perf_counter()
            ev = run.evaluate() if _evaluates(args, run.iteration) else {}
            if ev:
                run.keep_if_best(ev)
            eval_s = time.perf_counter() - updated if ev else eval_s
            log.iteration(batch, learner, ev, (collected - ready, updated - collected, time.perf_counter() - updated))
            run.checkpoint()
            next_s = (updated - ready) + (eval_s if _evaluates(args, run.iteration + 1) else 0.0)
            ready = time.perf_counter()
            if args.minutes is not None and out_of_time(ready - start, next_s, args.minutes):
                result["stopped"] = "minutes"
                break
    except FloatingPointError as err:
        result["stopped"] = f"error: {err}"
        print(f"hgar finetune: stopped: {err}; the last good checkpoint is {out / 'checkpoint'}", file=sys.stderr)
    except KeyboardInterrupt:
        raise KeyboardInterrupt(f"kept the checkpoint after iteration {run.iteration} of {args.iterations} "
                                f"in {out / 'checkpoint'}") from None
    finally:
        log.close()
        collector.shutdown()
    return {**result, "iterations": run.iteration, "env_steps": run.frames,
            "minutes": round((time.perf_counter() - start) / 60, 1), "best": run.best()}


def _evaluates(args: FinetuneArgs, iteration: int) -> bool:
    """Whether the in-run evaluation runs after this iteration: every eval_every, and after the last."""
    return args.eval_every > 0 and (iteration % args.eval_every == 0 or iteration == args.iterations)


def out_of_time(elapsed_s: float, next_iteration_s: float, minutes: float) -> bool:
    """Whether the next iteration, taking as long as predicted, would end past the budget: a run given
    --minutes ends within it (its first iteration excepted), rather than one iteration and evaluation late."""
    return elapsed_s + next_iteration_s > 60 * minutes


def plot_curve(log_csv: Path, out_png: Path) -> Path:
    """Success rate against env steps from a run's log.csv: closed-loop evaluations and the training
    rollouts (a moving average over 10 iterations)."""
    with open(log_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    ev = [(int(r["train/env_steps"]), float(r["eval/success_rate"])) for r in rows if r["eval/success_rate"] != ""]
    tr = [(int(r["train/env_steps"]), float(r["train/success_rate"])) for r in rows
          if r["train/success_rate"] not in ("", "nan")]
    with figure(out_png) as (_, ax):
        if tr:
            x, y = np.array(tr).T
            k = min(10, len(y))
            ax.plot(x[k - 1:], np.convolve(y, np.ones(k) / k, mode="valid"), lw=1, alpha=0.6,
                    label="training rollouts (with exploration, 10-iteration mean)")
        if ev:
            x, y = np.array(ev).T
            ax.plot(x, y, "o-", label="hgar eval, 50 seeds")
        ax.set_xlabel("env steps")
        ax.set_ylabel("success rate")
        ax.set_ylim(0, 1)
        ax.legend(fontsize=7)
    return out_png


def cli(args: FinetuneArgs) -> int:
    """``hgar finetune``: fine-tune, then name what was written and the next command."""
    try:
        result = train(args)
    except KeyboardInterrupt as stop:
        raise KeyboardInterrupt(f"{stop}; continue with the same command and --resume") from None
    ckpt = Path(args.out) / "checkpoint"
    print(f"hgar finetune: {result['stopped']} after {result['iterations']} iterations, {result['env_steps']} env steps, "
          f"{result['minutes']} min; wrote {ckpt} and {Path(args.out) / 'log.csv'}")
    print(f"next: hgar eval --policy {ckpt}")
    if (b := result["best"]) is not None:
        print(f"      or {Path(args.out) / 'best'}: the in-run evaluations' best (iteration {b['iteration']}, success "
              f"{b['success_rate']:.0%} on their {b['episodes']} seeds; report it on others, --seed-start 200000)")
    return 0 if not result["stopped"].startswith("error") else 1
