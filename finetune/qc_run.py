"""``hgar finetune --algo qc``'s run inside ``finetune.train``'s loop: set-up, update, checkpoint, resume.

Per iteration the loop collects ``frames_per_batch`` chunks with ``finetune.qc.CandidateActor`` (the
base policy's first sample during the ``critic_warmup`` iterations, the critic's pick after), then
``update`` turns them into replay rows and runs ``utd`` x chunks critic updates on batches mixed from the
demonstrations and the online replay. The run directory adds to DPPO's:

    replay/demos.pt          the demonstrations' rows, made once when the run starts
    replay/iter_NNNN.pt      the online rows collected in iteration NNNN (each written before the
                             checkpoint that counts it; a resumed run reloads those up to its iteration)

so a resumed run restores the replay it stopped with, its critic, target critic and optimiser.
"""

from __future__ import annotations

import copy
import json
import shutil
import time
from pathlib import Path

import numpy as np
import torch

import hgar_env
from finetune.qc import (CandidateActor, MixedReplay, critic_loss, demo_transitions, distill_loss, exported, make_critic,
                         make_residual, polyak, residual_loss, transitions)
from finetune.run import LOG_COLUMNS, STATE, Run
from hgar_env.errors import MissingInputError, UserError
from hgar_policy.policy import HGARPolicy
from hgar_policy.runs import replace_dir

REPLAY = "replay"
ACTOR_EVERY = 2  # critic updates per residual update (TD3's delay)
COLUMNS = [c for c in LOG_COLUMNS if not c.startswith(("train/kl", "train/clip", "train/value"))] + [
    "train/updates", "train/q", "train/td_target", "train/td_mse", "train/greedy", "train/demo_rows", "train/distill_loss"]


class QCRun(Run):
    """The candidate actor, the critic, the residual, their targets and optimisers, and the mixed replay."""

    columns = COLUMNS

    def __init__(self, args, out, source, policy, env_id, device, stage_names=()):
        super().__init__(args, out, source, policy, env_id, device, stage_names)
        cfg = policy.cfg
        self.critic = make_critic(cfg, args.critic_members, args.critic_width).to(device)
        self.target = copy.deepcopy(self.critic).requires_grad_(False)
        self.optim = torch.optim.AdamW(self.critic.parameters(), lr=args.critic_lr, weight_decay=0.0)
        self.residual = make_residual(cfg, args.residual_scale, cfg.residual_width)
        self.target_residual = self.residual_optim = None
        if self.residual is not None:
            self.residual.to(device)
            self.target_residual = copy.deepcopy(self.residual).requires_grad_(False)
            self.residual_optim = torch.optim.AdamW(self.residual.parameters(), lr=args.actor_lr, weight_decay=0.0)
        distill = bool(args.refiner_lr)
        self.actor = CandidateActor(policy, self.critic, self.residual, args.samples, args.explore, distill,
                                    args.candidate_spread).to(device)
        self.refiner_optim = None  # with --refiner-lr: the fine head learns (finetune.qc.distill_loss)
        if distill:
            if args.samples < 2:
                raise UserError("--refiner-lr distils the critic's pick among the refiner's samples into it: give "
                                "--samples 2 or more")
            if cfg.frozen_refiner_steps:
                raise UserError(f"{source} was fine-tuned by DPPO on its last denoising steps; --refiner-lr distils "
                                "into a whole refiner: start from the checkpoint it was made from")
            head = policy.net.fine_head.requires_grad_(True)
            self.refiner_optim = torch.optim.AdamW(head.parameters(), lr=args.refiner_lr, weight_decay=0.0)
        self.replay: MixedReplay | None = None
        self.updates = 0
        self.distill_losses: list[float] = []  # this iteration's

    # -- the replay ---------------------------------------------------------------------------------------
    def prepare(self) -> None:
        """The demonstrations' rows (made once, then read back), and a resumed run's online rows."""
        folder = self.out / REPLAY
        if not self.args.resume:  # a new run's replay starts from its own demonstrations, never a stale folder's
            shutil.rmtree(folder, ignore_errors=True)
        demos_file = folder / "demos.pt"
        if demos_file.exists():
            demos = _load(demos_file)
        else:
            began, path = time.perf_counter(), self.demos_path()
            # replayed under the env's own time limit, the one they were recorded under (not --max-episode-steps)
            demos, info = demo_transitions(path, self.policy, self.actor, self.args.task, self.args.reward,
                                           episodes=self.args.demo_episodes)
            print(f"hgar finetune: {info['chunks']} demonstration chunks from {info['episodes']} episodes of "
                  f"{path} in the replay ({time.perf_counter() - began:.0f} s)", flush=True)
            _save(demos, demos_file)
        self.replay = MixedReplay(demos, self.args.replay_size, self.args.batch_size, self.args.demo_share, self.device)
        for part in sorted(folder.glob("iter_*.pt"), key=lambda p: int(p.stem.split("_")[1])):
            if int(part.stem.split("_")[1]) <= self.iteration:  # a later one was never counted: collected again
                self.replay.extend(_load(part))
        if self.iteration and len(self.replay.online) == 0:
            print(f"hgar finetune: no online replay in {folder}: it restarts empty at iteration {self.iteration}", flush=True)
        self.actor.greedy = self.iteration >= self.args.critic_warmup

    def demos_path(self) -> Path:
        """--demos, else the dataset the checkpoint was pretrained on (its model card's first word)."""
        if self.args.demos:
            path = Path(self.args.demos)
        else:
            card = self.source / "card.json"
            data = json.loads(card.read_text()).get("data", "") if card.exists() else ""
            if not data:
                raise UserError(f"{self.source} does not record the dataset it was pretrained on: give --demos")
            path = Path(data.split(" (")[0])
        if not path.exists():
            raise MissingInputError(f"no demonstrations at {path} (--demos)")
        return path

    # -- the update ---------------------------------------------------------------------------------------
    def update(self, batch) -> tuple:
        """Replay rows from the collected ``batch``, then ``utd`` x chunks critic updates: (the flat batch,
        its log columns)."""
        args = self.args
        if not torch.isfinite(batch["next", "reward"]).all():
            raise FloatingPointError("the env returned a non-finite reward")
        rows = transitions(batch, self.actor)
        _save(rows, self.out / REPLAY / f"iter_{self.iteration + 1:04d}.pt")
        self.replay.extend(rows)
        n = max(1, int(round(args.utd * len(rows))))
        self.distill_losses = []
        stats = [self._step() for _ in range(n)]
        self.actor.greedy = self.iteration + 1 >= args.critic_warmup
        mean = {k: float(np.mean([s[k] for s in stats])) for k in stats[0]}
        return batch.reshape(-1), {"train/updates": self.updates, "train/q": mean["q"], "train/td_target": mean["target"],
                                   "train/td_mse": mean["td_mse"], "train/greedy": int(self.actor.greedy),
                                   "train/demo_rows": self.replay.split()[0],
                                   "train/distill_loss": float(np.mean(self.distill_losses)) if self.distill_losses else ""}

    def _step(self) -> dict:
        """One critic update and, every ``ACTOR_EVERY`` after the warm-up, one residual update and (with
        --refiner-lr) one distillation step of the refiner."""
        args, batch = self.args, self.replay.sample()
        loss, stats = critic_loss(self.critic, self.target, self.target_residual, batch, args.gamma)
        if not torch.isfinite(loss):
            raise FloatingPointError(f"the critic's loss diverged ({loss.item()})")
        _descend(self.optim, loss, self.critic, args.grad_clip)
        polyak(self.target, self.critic, args.tau)
        self.updates += 1
        if self.residual is not None and self.actor.greedy and self.updates % ACTOR_EVERY == 0:
            self.critic.requires_grad_(False)  # the residual's gradient flows through the critic, not into it
            loss = residual_loss(self.critic, self.residual, batch)
            self.critic.requires_grad_(True)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"the residual's loss diverged ({loss.item()})")
            _descend(self.residual_optim, loss, self.residual, args.grad_clip)
            polyak(self.target_residual, self.residual, args.tau)
        if self.refiner_optim is not None and self.actor.greedy and self.updates % ACTOR_EVERY == 0:
            loss, distilled = distill_loss(self.policy, self.critic, self.residual, batch)
            if not torch.isfinite(loss):
                raise FloatingPointError(f"the refiner's distillation loss diverged ({loss.item()})")
            _descend(self.refiner_optim, loss, self.policy.net.fine_head, args.grad_clip)
            self.distill_losses.append(distilled["distill_loss"])
        return stats

    # -- the checkpoint -----------------------------------------------------------------------------------
    def finetuned_policy(self) -> HGARPolicy:
        """The pretrained policy selecting with the critic; before the first update, the pretrained one."""
        if self.updates == 0:
            return self.policy
        info = {"algo": "qc", "iterations": self.iteration, "env_steps": self.frames, "reward": self.args.reward,
                "samples": self.args.samples, "candidate_spread": self.args.candidate_spread,
                "critic_updates": self.updates, "refiner_lr": self.args.refiner_lr}
        return exported(self.policy, self.critic, self.residual, self.args.samples, {"finetune": info},
                        self.args.candidate_spread)

    def checkpoint(self) -> None:
        tmp = self.out / "checkpoint.tmp-finetune"
        self.finetuned_policy().save_pretrained(tmp, {"pretrained checkpoint": str(self.source),
                                                      "command": "hgar finetune --algo qc (run.json holds its settings)"})
        learned = {} if self.residual is None else {
            "residual": self.residual.state_dict(), "target_residual": self.target_residual.state_dict(),
            "residual_optim": self.residual_optim.state_dict()}
        if self.refiner_optim is not None:  # a resumed run starts from the pretrained policy: its distilled head
            learned |= {"fine_head": self.policy.net.fine_head.state_dict(), "refiner_optim": self.refiner_optim.state_dict()}
        torch.save({"critic": self.critic.state_dict(), "target": self.target.state_dict(),
                    "optim": self.optim.state_dict(), **learned, "torch_rng": torch.get_rng_state(),
                    "iteration": torch.tensor(self.iteration), "frames": torch.tensor(self.frames),
                    "updates": torch.tensor(self.updates), "episode_seeds": torch.as_tensor(self.seeds)}, tmp / STATE)
        replace_dir(tmp, self.out / "checkpoint")

    def load(self, state: dict) -> None:
        self.critic.load_state_dict(state["critic"])
        self.target.load_state_dict(state["target"])
        self.optim.load_state_dict(state["optim"])
        if self.residual is not None:
            self.residual.load_state_dict(state["residual"])
            self.target_residual.load_state_dict(state["target_residual"])
            self.residual_optim.load_state_dict(state["residual_optim"])
        if self.refiner_optim is not None:
            if "fine_head" not in state:
                raise UserError("this run was not distilling into the refiner: resume it without --refiner-lr")
            self.policy.net.fine_head.load_state_dict(state["fine_head"])
            self.refiner_optim.load_state_dict(state["refiner_optim"])
        torch.set_rng_state(state["torch_rng"])
        self.iteration, self.frames, self.updates = int(state["iteration"]), int(state["frames"]), int(state["updates"])


def setup(args, out: Path, source: Path, device: str) -> QCRun:
    """The run from the pretrained checkpoint; a resumed run's critic comes from its state (``load``), its
    policy from the pretrained checkpoint it started from (the saved one carries the critic too)."""
    from finetune.chunk_env import ChunkEnv

    if args.num_collectors != 1:
        raise UserError("--algo qc collects in one process (its critic picks every chunk): use --num-collectors 1")
    pretrained = Path(args.checkpoint) if args.resume else source
    policy = HGARPolicy.from_pretrained(pretrained, device=device)
    if policy.cfg.select_samples > 1:
        raise UserError(f"{pretrained} already selects among {policy.cfg.select_samples} chunks with a critic; "
                        "fine-tune the checkpoint it was made from")
    if args.bank_strategy or args.bank_size:
        policy.keep_bank(args.bank_strategy, args.bank_size)
    probe = ChunkEnv(policy, args.task, args.reward, args.max_episode_steps)
    stage_names = probe.stage_names
    probe.close()
    env_id = policy.cfg.env_id if args.task is None else hgar_env.env_id(args.task)
    return QCRun(args, out, pretrained, policy, env_id, device, stage_names)


def _descend(optim, loss, module, clip: float) -> None:
    optim.zero_grad(set_to_none=True)
    loss.backward()
    torch.nn.utils.clip_grad_norm_(module.parameters(), clip)
    optim.step()


def _load(path: Path):
    """Replay rows saved by ``_save``; a damaged file is named, with the way out."""
    try:
        return torch.load(path, weights_only=False)  # a TensorDict this run wrote
    except Exception as err:
        raise UserError(f"{path}: unreadable replay file ({err}); start the run again elsewhere, or delete "
                        f"{path.parent} and --resume without its replay") from err


def _save(rows, path: Path) -> None:
    """``rows`` to ``path`` through a temporary file, so a file there is always whole."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    torch.save(rows, tmp)
    tmp.replace(path)
