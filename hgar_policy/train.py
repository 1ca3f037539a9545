"""``hgar pretrain``: imitation pretraining of H-GAR on a demonstration dataset.

Top to bottom: set-up (seed, data split, normaliser, model, optimiser, EMA), the loop (sample a batch,
loss, step, EMA, log), periodic validation (action L2 on held-out episodes, with the EMA weights) and
atomic checkpoints. A directory that holds a run is continued with ``--resume`` (exactly: the result
equals an uninterrupted run) or replaced with ``--overwrite``; Ctrl-C saves a resumable checkpoint at the
end of the current step.
"""

from __future__ import annotations

import copy
import json
import math
import os
import shutil
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import ClassVar, Literal

import numpy as np
import torch

import hgar_env
from hgar_env.data import dataset
from hgar_env.errors import MissingInputError, UserError
from hgar_policy.config import ABLATIONS, OPTIMIZERS, AblationName, PresetName, preset
from hgar_policy.data import TrainingData, camera_images, fit_normalizer, object_state, observation_spec, required_arrays
from hgar_policy.policy import CONFIG, NORMALIZER, WEIGHTS, HGARPolicy
from hgar_policy.precision import autocast, autocast_dtype
from hgar_policy.provenance import git_revision
from hgar_policy.runs import StopAtStepEnd, logged_seconds, open_log, replace_dir, start_run
from hgar_policy.vae import DiffusersVAE

STATE = "train_state.pt"
# settings a resumed run may change: budgets, display and where the run lives (a copied run resumes), never
# what shapes the model or its data
RESUMABLE_CHANGES = {"resume", "overwrite", "out", "minutes", "stop_at", "steps", "val_every", "log_every", "progress"}
# options removed once measured to give nothing (docs/results.md), with the value that turned each off
REMOVED_OPTIONS = {"shift": 0}
# the optimiser's settings per preset: ours for the CPU presets; for "paper", those of UVA, whose code
# H-GAR's extends (AdamW, lr 1e-4, weight decay 0.02, 1000 warm-up steps; docs/reference.md, section 4)
# past-motion dropout by default on the tasks where it was measured to help (docs/policy.md and
# "ALOHA policies"; each against the same command without it, the held-out errors unchanged): the ALOHA drawer
# closed in 100 % of the episodes instead of 46 %, placement's cube reached the plate in 98 % instead of 80 %,
# PushT-M rose from 59 to 67 %; the towel fell from 66 to 52 % and PushT from 74 to 54 %, so they and the unmeasured
# mouse keep the paper's 0
BANK_DROPOUT = {"pusht-m": 0.5, "aloha-placement": 0.5, "aloha-drawer": 0.5}
LOG_COLUMNS = ["step", "time/elapsed_s", "train/loss", "train/loss_goal", "train/loss_coarse", "train/loss_inter",
               "train/loss_fine", "train/lr", "val/action_l2"]


def goal_frame_applies(task: str, obs_mode: str) -> bool:
    """Whether PushT-M's goal frame applies to ``task`` in ``obs_mode`` (it maps low-dim PushT-M only); where
    it does, it is the default."""
    return obs_mode == "lowdim" and hgar_env.env_id(task) == hgar_env.TASKS["pusht-m"]


@dataclass
class TrainArgs:
    """The settings of one pretraining run: ``hgar pretrain``'s options, saved in the run's ``run.json``."""

    # the options --help shows first; the others are under "advanced options"
    COMMON: ClassVar[tuple[str, ...]] = ("data", "task", "out", "obs_mode", "preset", "steps", "minutes", "resume", "overwrite")

    data: str
    """the demonstration dataset, a .zarr directory written by `hgar collect`"""
    task: str | None = None
    """the dataset's task, a task name or env id (default: the one the dataset records)"""
    out: str | None = None
    """run directory for the checkpoint, log.csv and tb/ (default: runs/pretrain/<task>-<obs-mode>)"""
    preset: PresetName = "tiny"
    """model size"""
    ablation: AblationName = "full"
    """one of the paper's ablations (Tables 4 to 6); full is H-GAR as published"""
    bank_dropout: float | None = None
    """share of training windows whose memory bank is emptied (default: 0.5 for pusht-m, aloha-drawer and aloha-placement, else 0)"""
    bank_strategy: Literal["similarity", "fifo", "random"] | None = None
    """the memory bank's strategy when full, over the ablation's (default: the ablation's; full: similarity)"""
    bank_size: int | None = None
    """the memory bank's entries, over the ablation's (default: the ablation's; full: 32)"""
    obs_mode: Literal["lowdim", "pixels"] = "lowdim"
    """lowdim: the env's keypoint/state vector; pixels: VAE latents of the camera images plus agent_pos"""
    cameras: list[str] = field(default_factory=list)
    """pixels on ALOHA: the cameras the policy reads, of top and left_wrist; none named: every camera the dataset holds"""
    goal_image: bool = False
    """pixels on PushT-M: also read the goal image (the env's goal_pixels) as a second camera"""
    goal_frame: bool | None = None
    """low-dim on PushT-M: observe and act in the goal's frame (default: on for low-dim PushT-M; --no-goal-frame: the table frame)"""
    vae: str = "own"
    """pixels: own (a KL-VAE trained as stage 1) or diffusers:<dir> (a local pretrained AutoencoderKL)"""
    encoder: Literal["vae", "keypoints"] = "vae"
    """pixels: the past frames' tokens: vae (VAE latent patches, the paper's) or keypoints (a conv net's spatial-softmax keypoints, trained on random crops)"""
    keypoints: int = 16
    """pixels, --encoder keypoints: keypoints per camera"""
    crop: int = 0
    """pixels, --encoder keypoints: the random crop's side in pixels, a multiple of 4 (0: 7/8 of the image, 84 of 96)"""
    proprio_dropout: float = 0.0
    """pixels: share of training windows whose agent_pos (joint history) tokens are hidden, so the policy must read the image"""
    aux_state: float = 0.0
    """pixels: weight of an auxiliary loss reading the objects' state (from the dataset) back from the action latent"""
    mask_ratio_min: float | None = None
    """share of the future frames' tokens hidden in a training window, drawn in [this, 1] (default: the config's 0.7, MAR's); 1 hides them all, as inference does"""
    text_encoder: str = "learned"
    """instruction encoder: learned, minilm, minilm:<dir> or clip:<dir> (local directories only)"""
    init: str | None = None
    """start from this checkpoint's weights (same shapes copied, wider ones padded with zeros); the normaliser is fitted to --data"""
    steps: int = 7000
    """optimiser steps"""
    minutes: float | None = None
    """stop early, with a checkpoint, after this many minutes of wall time"""
    stop_at: int | None = None
    """stop early, with a checkpoint, at this optimiser step; the learning-rate schedule still ends at --steps (a learning curve's points)"""
    batch_size: int = 64
    """windows per optimiser step"""
    lr: float | None = None
    """peak learning rate (AdamW, linear warm-up, cosine decay to 0 at --steps) (default: the preset's: 3e-4 tiny and small, 1e-4 paper)"""
    weight_decay: float | None = None
    """AdamW weight decay (default: the preset's: 1e-6 for tiny and small, 0.02 for paper)"""
    warmup: int | None = None
    """learning-rate warm-up steps (default: the preset's: 500 for tiny and small, 1000 for paper)"""
    ema_decay: float = 0.999
    """largest decay of the weights' moving average, which the checkpoint holds (step s uses min(this, 1 - (1 + s) ** -0.75))"""
    grad_clip: float = 1.0
    """gradient norm clip"""
    patch_size: int = 0
    """pixels: latent patch per token (0: the preset's; tiny's 6 gives 4 tokens per 96 x 96 frame)"""
    vae_steps: int = 800
    """pixels: optimiser steps of the image tokeniser's own training (stage 1)"""
    vae_batch_size: int = 32
    """pixels: images per VAE step"""
    val_every: int = 500
    """steps between validations, each followed by a checkpoint"""
    log_every: int = 50
    """steps between rows of log.csv (and TensorBoard's train/loss); a validation adds its own row"""
    val_episodes: float = 0.05
    """share of the dataset's episodes held out for validation"""
    seed: int = 0
    """seed of the data split, the batches and the model's noise"""
    amp: bool = True
    """bf16 autocast on CUDA and on CPUs with bf16 units (AVX512-BF16 / AMX); float32 elsewhere"""
    resume: bool = False
    """continue the run in --out from its last checkpoint"""
    overwrite: bool = False
    """replace the run already in --out"""
    progress: bool = True
    """show a progress bar"""

    def __post_init__(self):
        if self.task is None:
            self.task = hgar_env.task_name(dataset.env_id_of(self.data))
        hgar_env.env_id(self.task)  # UserError naming the valid tasks
        if self.out is None:
            self.out = f"runs/pretrain/{self.task}-{self.obs_mode}"
        for name, value in OPTIMIZERS.get(self.preset, OPTIMIZERS["tiny"]).items():
            if getattr(self, name) is None:
                setattr(self, name, value)
        modules = {"use_iaar": True, "use_bank": True, **ABLATIONS[self.ablation]}
        keeps_bank = modules["use_iaar"] and modules["use_bank"]
        if self.bank_dropout is None:
            task_default = BANK_DROPOUT.get(hgar_env.task_name(hgar_env.env_id(self.task)), 0.0)
            self.bank_dropout = task_default if keeps_bank else 0.0
        for name, ok, valid in (
            ("steps", self.steps >= 1, "at least 1"), ("batch_size", self.batch_size >= 1, "at least 1"),
            ("lr", self.lr > 0, "positive"), ("warmup", self.warmup >= 0, "0 or more"),
            ("ema_decay", 0 <= self.ema_decay < 1, "in [0, 1)"), ("val_every", self.val_every >= 1, "at least 1"),
            ("log_every", self.log_every >= 1, "at least 1"),
            ("val_episodes", 0 < self.val_episodes < 1, "in (0, 1)"), ("vae_steps", self.vae_steps >= 0, "0 or more"),
            ("vae_batch_size", self.vae_batch_size >= 1, "at least 1"), ("patch_size", self.patch_size >= 0, "0 or more"),
            ("minutes", self.minutes is None or self.minutes > 0, "positive"),
            ("stop_at", self.stop_at is None or 1 <= self.stop_at <= self.steps, f"in [1, --steps {self.steps}]"),
            ("bank_dropout", 0 <= self.bank_dropout < 1, "in [0, 1)"),
            ("proprio_dropout", 0 <= self.proprio_dropout < 1, "in [0, 1)"), ("keypoints", self.keypoints >= 1, "at least 1"),
            ("aux_state", self.aux_state >= 0, "0 or more"),
            ("crop", self.crop >= 0 and self.crop % 4 == 0, "0 or a positive multiple of 4"),
            ("bank_size", self.bank_size is None or self.bank_size >= 2, "at least 2"),
            ("mask_ratio_min", self.mask_ratio_min is None or 0 < self.mask_ratio_min <= 1, "in (0, 1]"),
        ):
            if not ok:
                raise UserError(f"--{name.replace('_', '-')} must be {valid}, got {getattr(self, name)}")
        for name in ("bank_dropout", "bank_strategy", "bank_size"):
            if getattr(self, name) and not keeps_bank:
                raise UserError(f"--{name.replace('_', '-')} needs a memory bank, which --ablation {self.ablation} has not")
        if self.goal_image and (self.obs_mode != "pixels" or hgar_env.env_id(self.task) != hgar_env.TASKS["pusht-m"]):
            raise UserError("--goal-image is for --obs-mode pixels on pusht-m (the low-dim observation holds the goal's "
                            "keypoints already)")
        if self.goal_frame and not goal_frame_applies(self.task, self.obs_mode):
            raise UserError("--goal-frame is for --obs-mode lowdim on pusht-m (the frame maps PushT-M's low-dim "
                            "observations and actions; images stay in the table frame)")
        if self.goal_frame is None:
            self.goal_frame = goal_frame_applies(self.task, self.obs_mode)
        if self.obs_mode != "pixels" and (self.encoder != "vae" or self.proprio_dropout or self.aux_state or self.cameras):
            raise UserError("--encoder, --proprio-dropout, --aux-state and --cameras are for --obs-mode pixels (a low-dim "
                            "policy reads its state vector)")
        self.cameras = list(self.cameras)  # as run.json keeps it, so that a resumed run compares equal
        if len(set(self.cameras)) != len(self.cameras):
            raise UserError(f"--cameras names a camera twice: {' '.join(self.cameras)}")
        if self.vae != "own" and not self.vae.startswith("diffusers:"):
            raise UserError(f"--vae must be 'own' or 'diffusers:<dir>', got {self.vae!r}")
        kind, _, directory = self.text_encoder.partition(":")
        if not (self.text_encoder == "learned" or kind == "minilm" or (kind == "clip" and directory)):
            raise UserError(f"--text-encoder must be learned, minilm, minilm:<dir> or clip:<dir>, got {self.text_encoder!r}")


def stream_seed(*keys: int) -> int:
    """A torch seed drawn from one ``SeedSequence`` of ``keys`` (a run's seed, a DDP rank or collector
    worker, the step it starts or resumes at): distinct tuples give distinct streams, where an offset such
    as ``seed + 1000 * rank + step`` gives rank 1 at step 1000 the stream of rank 2 at step 0."""
    return int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1, np.uint64)[0] >> 1)


def _lr_lambda(args: TrainArgs):
    def f(step):
        if step < args.warmup:
            return (step + 1) / args.warmup
        progress = (step - args.warmup) / max(1, args.steps - args.warmup)
        return 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return f


@torch.no_grad()
def validate(policy: HGARPolicy, data: TrainingData, n: int = 256, seed: int = 0) -> float:
    """Mean L2 between the first Ta sampled actions and the demonstrated ones, in the action's units
    (``action_units``), over held-out windows."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(data), size=min(n, len(data)), replace=False)
    batch = data.batch(idx, device=next(policy.parameters()).device)
    gen = torch.Generator().manual_seed(seed)
    text = policy.text(batch["instruction"])
    bank = policy.net.bank_from_history(batch["past_action"], batch["past_action_is_pad"]) if policy.cfg.use_bank else None
    out = policy.net.predict(policy.net.past_tokens(batch), text, batch["agent_pos"], bank=bank, generator=gen)
    Ta = policy.cfg.n_action_steps
    pred = policy.normalizer.unnormalize("action", out["action"][:, :Ta])
    true = policy.normalizer.unnormalize("action", batch["action"][:, :Ta])
    valid = ~batch["action_is_pad"][:, :Ta]
    return float(((pred - true).norm(dim=-1) * valid).sum() / valid.sum())


def action_units(env_id: str) -> str:
    """What the action error is measured in: PushT's target positions, ALOHA's joint targets."""
    return "(rad and gripper m, joint space)" if env_id in hgar_env.ALOHA_IDS else "px"


def train_vae(vae, sources: list[tuple[np.ndarray, np.ndarray]], args: TrainArgs, device) -> dict:
    """Stage 1 for pixels: fit the KL-VAE to the training images, then its latent scale; freeze it.
    ``sources``: per camera, its images and the indices of the training steps' images among them."""
    from tqdm import tqdm

    from hgar_policy.vae import images_to_tensor

    rng = np.random.default_rng(args.seed + 2)
    count = len(sources[0][1])

    def draw(n: int, replace: bool = True) -> torch.Tensor:  # n images, each of a random camera and step
        pick = rng.choice(count * len(sources), size=n, replace=replace)
        cam, idx = np.divmod(pick, count)
        return images_to_tensor(np.stack([sources[c][0][sources[c][1][i]] for c, i in zip(cam, idx)])).to(device)

    opt = torch.optim.Adam(vae.parameters(), lr=1e-3)
    vae.train()
    amp = autocast_dtype(args.amp, device)
    for _ in tqdm(range(args.vae_steps), desc="vae", disable=not args.progress, file=sys.stderr):
        with autocast(amp, device):
            loss, info = vae.loss(draw(args.vae_batch_size))
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    vae.eval()
    with torch.no_grad():
        std = vae.encode_dist(draw(min(1024, count * len(sources)), replace=False))[0].std()
        vae.latent_scale.fill_(1.0 / float(std))
    for p in vae.parameters():
        p.requires_grad_(False)
    return {"vae/rec_mse": float(info["rec"])}


def _per_step(tokens: np.ndarray, at: np.ndarray) -> np.ndarray:
    """One camera's tokens per step: a camera's own frames are already (no copy); the goal image's, one
    per episode, are repeated over its steps."""
    return tokens if len(tokens) == len(at) else tokens[at]


def encode_frames(vae, frames: np.ndarray, patch: int, device, batch: int = 256) -> np.ndarray:
    """All frames -> observation tokens (T, N, Dt), once, so that H-GAR training never runs the VAE."""
    from hgar_policy.vae import images_to_tensor, patchify

    out = [patchify(vae.encode(images_to_tensor(frames[i : i + batch]).to(device)), patch).cpu().numpy()
           for i in range(0, len(frames), batch)]
    return np.concatenate(out).astype(np.float32)


def train(args: TrainArgs) -> dict:
    """Pretrain as ``args`` says; returns the steps done, the minutes taken and the last validation.

    Raises ValueError for a dataset, task or run directory that does not fit (before any training), and
    KeyboardInterrupt, with what was saved as its message, on Ctrl-C.
    """
    start = time.perf_counter()  # the --minutes budget counts every stage
    out = Path(args.out)
    # torchrun sets these: one process per device (gloo on CPU), gradients averaged by DDP
    world, rank = int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("RANK", 0))
    device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
    if world > 1 and (args.minutes is not None or args.stop_at is not None):
        raise UserError("--minutes and --stop-at cannot stop several torchrun processes together; use --steps")
    if rank == 0:
        start_run(out, asdict(args), STATE, args.resume, args.overwrite, RESUMABLE_CHANGES, REMOVED_OPTIONS)
    if world > 1:
        torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    torch.manual_seed(args.seed)  # every rank builds the same model (DDP also broadcasts rank 0's)
    t = _setup(args, device)
    if rank != 0:  # the other ranks only train, each with its own noise, masks and timesteps
        torch.manual_seed(stream_seed(args.seed, rank, t.step))
        t.ema = None
        while t.step < args.steps:
            t.train_step()
        torch.distributed.destroy_process_group()
        return {"steps": t.step}
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": asdict(args), "config": json.loads(t.cfg.to_json()),
                                              "git_revision": git_revision(), "device": device,
                                              "autocast": str(t.amp)}, indent=1))
    try:
        last_val = _loop(args, t, out, start)
    finally:
        if world > 1:
            torch.distributed.destroy_process_group()
    return {"steps": t.step, "minutes": round((time.perf_counter() - start) / 60, 1), **t.stage1, **last_val}


def ema_decay(step: int, largest: float) -> float:
    """The EMA's decay after optimiser step ``step`` (0-based): diffusion_policy's warm-up, 1 - (1 + step) ** -3/4,
    capped at ``largest``. It is 0 at the first step (the average starts at the trained weights, not at the
    initialisation), 0.99 at step 463 and reaches 0.999 at step 9,999; a fixed 0.999 would leave 5 % of the
    random initialisation in the average after 3,000 steps."""
    return min(largest, 1.0 - (1.0 + step) ** -0.75)


class _Trainer:
    """What the set-up builds, and one optimiser step over it (the same on every rank)."""

    def __init__(self, args, cfg, policy, ema, model, train_data, val_data, device, stage1):
        self.args, self.cfg, self.policy, self.ema, self.model = args, cfg, policy, ema, model
        self.train_data, self.val_data, self.device, self.stage1 = train_data, val_data, device, stage1
        self.trainable = [p for p in policy.parameters() if p.requires_grad]
        # fused: one kernel for every weight (3x faster than the per-weight loop on a CPU); same state dict
        self.optim = torch.optim.AdamW(self.trainable, lr=args.lr, betas=(0.9, 0.95), weight_decay=args.weight_decay,
                                       fused=torch.device(device).type in ("cpu", "cuda"))
        self.sched = torch.optim.lr_scheduler.LambdaLR(self.optim, _lr_lambda(args))
        rank = int(os.environ.get("RANK", 0))
        self.rng = np.random.default_rng([args.seed + 1, rank])  # each rank draws its own batches
        self.amp = autocast_dtype(args.amp, device)
        self.step = 0
        self.best_val = math.inf  # the lowest held-out action error so far (its EMA policy is in best/)
        self.last_val = math.inf

    def train_step(self) -> tuple[torch.Tensor, dict]:
        args = self.args
        batch = self.train_data.batch(self.rng.integers(0, len(self.train_data), args.batch_size), device=self.device,
                                      rng=self.rng)
        with autocast(self.amp, self.device):
            loss, info = self.model(batch)
        self.optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(self.trainable, args.grad_clip)
        self.optim.step()
        self.sched.step()
        if self.ema is not None:
            decay = ema_decay(self.step, args.ema_decay)
            with torch.no_grad():
                for pe, p in zip(self.ema.parameters(), self.policy.parameters()):
                    if p.requires_grad:
                        pe.lerp_(p, 1 - decay)
        self.step += 1
        return loss, info

    def state(self) -> dict:
        """Everything a resumed run needs beside the checkpoint's own weights (the EMA's)."""
        return {"policy": self.policy.state_dict(), "optim": self.optim.state_dict(), "sched": self.sched.state_dict(),
                "torch_rng": torch.get_rng_state(), "numpy_rng": json.dumps(self.rng.bit_generator.state),
                "step": torch.tensor(self.step), "best_val": torch.tensor(self.best_val)}

    def load_state(self, state: dict, ema_weights: dict) -> None:
        self.ema.load_state_dict(ema_weights)
        self.optim.load_state_dict(state["optim"])
        self.sched.load_state_dict(state["sched"])
        torch.set_rng_state(state["torch_rng"])
        self.rng.bit_generator.state = json.loads(state["numpy_rng"])
        self.step = int(state["step"])
        self.best_val = float(state.get("best_val", math.inf))

    def validated(self, out: Path, val: float) -> None:
        """After a validation: the checkpoint, and when this is the best validation so far (the paper keeps
        its best checkpoint) the same policy as ``out/best``, hard-linked: it costs no space until a later
        checkpoint replaces these files."""
        best = val <= self.best_val  # a tie goes to the later, longer-trained policy
        self.last_val = val
        if best:
            self.best_val = val  # saved with the trainer state, for a resumed run
        self.checkpoint(out)
        if best:
            tmp = Path(tempfile.mkdtemp(prefix=".best.tmp-", dir=out))
            for name in (CONFIG, WEIGHTS, NORMALIZER):
                try:
                    os.link(out / "checkpoint" / name, tmp / name)
                except OSError:  # a file system without hard links
                    shutil.copy2(out / "checkpoint" / name, tmp / name)
            replace_dir(tmp, out / "best")

    def card(self) -> dict:
        """The model card's lines on this run."""
        args = self.args
        card = {"data": f"{args.data} ({len(self.train_data.episodes)} episodes trained on, "
                        f"{len(self.val_data.episodes)} held out)",
                "budget": f"{self.step} of {args.steps} optimiser steps, batch {args.batch_size}, lr {args.lr:g}"}
        if math.isfinite(self.last_val):  # a validation ran in this process (a resumed run's comes later)
            card["held-out action error (val/action_l2, EMA weights)"] = \
                f"{self.last_val:.4g} at the last validation, best {self.best_val:.4g}"
        return card

    def checkpoint(self, out: Path) -> None:
        """The EMA policy and the trainer state, into ``out/checkpoint`` in one rename."""
        tmp = out / "checkpoint.tmp-policy"
        self.ema.save_pretrained(tmp, self.card())
        torch.save(self.state(), tmp / STATE)
        replace_dir(tmp, out / "checkpoint")


def _env_kwargs(args: TrainArgs, env_id: str, data: dict) -> dict:
    """What the env must be made with for the trained policy (``HGARConfig.env_kwargs``): PushT-M's goal
    frame, the cameras a pixel policy reads where it reads fewer than the dataset holds, and a pixel
    policy's image size where it is not the envs' default 96."""
    kwargs = {"frame": "goal"} if args.goal_frame else {}
    if args.cameras:  # the env renders only the cameras the policy reads
        kwargs["cameras"] = list(args.cameras)
    size = data["img"].shape[1] if args.obs_mode == "pixels" else 96
    if size != 96:
        kwargs.update({"image_size": size} if env_id in hgar_env.ALOHA_IDS else
                      {"observation_width": size, "observation_height": size})
    return kwargs


def _chosen_cameras(spec: dict, chosen: tuple[str, ...]) -> dict:
    """``observation_spec``'s fields with its cameras cut to ``--cameras`` (ALOHA's names: top, left_wrist),
    kept in the dataset's order; a camera the dataset lacks is refused with the ones it holds."""
    if not chosen:
        return spec
    if not all(c.startswith("pixels_") for c in spec["cameras"]):
        raise UserError("--cameras chooses among ALOHA's cameras; a PushT or PushT-M dataset has one")
    held = [c.removeprefix("pixels_") for c in spec["cameras"]]
    unknown = [c for c in chosen if c not in held]
    if unknown:
        raise UserError(f"--cameras: {', '.join(unknown)} not among the dataset's cameras ({', '.join(held)})")
    return {**spec, "cameras": tuple(c for c in spec["cameras"] if c.removeprefix("pixels_") in chosen)}


def _encoder_fields(args: TrainArgs, demos) -> dict:
    """The config's encoder fields: a keypoint encoder's crop (7/8 of the image by default, as Diffusion
    Policy's 84 of 96, rounded down to the trunk's stride of 4), the joints' dropout and the auxiliary
    object-state loss with the state's size."""
    common = {"proprio_dropout": args.proprio_dropout,
              **({"aux_state": args.aux_state, "aux_state_dim": object_state(demos).shape[1]} if args.aux_state else {})}
    if args.encoder == "vae":
        return common
    size = demos.data["img"].shape[1]
    crop = args.crop or size * 7 // 8 // 4 * 4
    if crop > size:
        raise UserError(f"--crop {crop} is larger than the dataset's {size} x {size} images")
    return {"encoder": "keypoints", "keypoints": args.keypoints, "crop_size": crop, **common}


def init_weights(policy: HGARPolicy, checkpoint: str | Path) -> None:
    """Copy the weights of ``checkpoint`` into ``policy`` (``--init``). A weight of the same shape is copied;
    one that is as large or larger in every dimension here (an input or output layer over more observation
    dimensions: PushT-M's goal keypoints beside PushT's) gets the checkpoint's values in its leading block and
    zeros beyond, so the extra inputs start ignored and the extra outputs at zero. Any other difference (a
    weight only one side has, a smaller one, another observation mode or action size) is refused, named."""
    from safetensors.torch import load_file

    source = Path(checkpoint)
    if not (source / WEIGHTS).exists():
        raise MissingInputError(f"--init {checkpoint}: not an H-GAR checkpoint (no {WEIGHTS})")
    try:
        theirs = load_file(str(source / WEIGHTS))
    except Exception as err:
        raise UserError(f"--init {source / WEIGHTS}: unreadable weights ({err})") from err
    ours = policy.state_dict()
    only = sorted(set(ours) ^ set(theirs))
    if only:
        raise UserError(f"--init {checkpoint}: its weights do not match this model's ({len(only)} named by one side "
                        f"only, e.g. {only[:3]}); give a checkpoint of the same preset, ablation and observation mode")
    merged = {}
    for name, mine in ours.items():
        other = theirs[name]
        if other.shape == mine.shape:
            merged[name] = other.to(mine.dtype)
        elif other.dim() == mine.dim() and all(o <= m for o, m in zip(other.shape, mine.shape)):
            wide = torch.zeros_like(mine)
            wide[tuple(slice(0, o) for o in other.shape)] = other.to(mine.dtype)
            merged[name] = wide
        else:
            raise UserError(f"--init {checkpoint}: {name} is {tuple(other.shape)} there and {tuple(mine.shape)} here; "
                            "only a weight wider here (more observation dimensions) can be widened")
    policy.load_state_dict(merged)


def _say(message: str) -> None:
    """One line on stderr from rank 0, with or without progress bars: a pixel run's set-up stages take
    minutes and write nothing to the run directory, so this is how a user sees that they run."""
    if int(os.environ.get("RANK", 0)) == 0:
        print(f"hgar pretrain: {message}", file=sys.stderr, flush=True)


def _setup(args: TrainArgs, device: str) -> _Trainer:
    """Dataset, split, config, normaliser, policy (and its VAE stage for pixels), EMA, optimiser; the
    trainer state of the run being resumed."""
    env_id = hgar_env.env_id(args.task)
    needed = required_arrays(args.obs_mode, aloha=env_id in hgar_env.ALOHA_IDS, goal=env_id == hgar_env.TASKS["pusht-m"])
    demos = dataset.load(args.data, keys=needed)  # a low-dim run leaves the images on disk
    if demos.attrs.get("env_id") != env_id:
        raise UserError(f"{args.data} holds {demos.attrs.get('env_id')} demonstrations, not {env_id} (--task)")
    demos.require(needed, f"--obs-mode {args.obs_mode} training on {env_id}")
    if args.goal_image and "episode_goal_img" not in demos.meta:
        raise UserError(f"{args.data} holds no goal images (meta/episode_goal_img), which --goal-image reads")
    split = np.random.default_rng(args.seed).permutation(demos.n_episodes)
    n_val = max(1, int(round(args.val_episodes * demos.n_episodes)))
    val_eps, train_eps = np.sort(split[:n_val]), np.sort(split[n_val:])
    seeds = demos.meta["episode_seeds"]
    cfg = preset(args.preset, args.ablation, obs_mode=args.obs_mode, env_id=env_id,
                 **_chosen_cameras(observation_spec(demos.data, args.obs_mode, args.goal_image), args.cameras),
                 instructions=(hgar_env.task_instruction(env_id),), vae=args.vae, text_encoder=args.text_encoder,
                 env_kwargs=_env_kwargs(args, env_id, demos.data), bank_dropout=args.bank_dropout,
                 **{k: v for k, v in (("bank_strategy", args.bank_strategy), ("bank_size", args.bank_size)) if v},
                 **({"patch_size": args.patch_size} if args.patch_size else {}),
                 **({"mask_ratio_min": args.mask_ratio_min} if args.mask_ratio_min is not None else {}),
                 **_encoder_fields(args, demos),
                 extra={"preset": args.preset, "ablation": args.ablation, "demo_seeds": [int(seeds.min()), int(seeds.max())],
                        **({"init": str(args.init)} if args.init else {})})
    pretrained_vae = None
    if cfg.obs_mode == "pixels" and cfg.vae != "own":  # its architecture goes into the config, its weights
        pretrained_vae = DiffusersVAE(cfg.vae.partition(":")[2])  # into the checkpoint: self-contained
        cfg = cfg.replace(latent_channels=pretrained_vae.latent_channels, vae_downsample=pretrained_vae.downsample,
                          extra={**cfg.extra, "vae_config": pretrained_vae.config()})
    normalizer = fit_normalizer(demos, cfg)
    policy = HGARPolicy(cfg, normalizer).to(device)
    if pretrained_vae is not None:
        policy.vae.load_state_dict(pretrained_vae.state_dict())
    if args.init is not None and not args.resume:
        init_weights(policy, args.init)
    state, stage1 = None, {}
    resume_dir = Path(args.out) / "checkpoint"
    if args.resume:
        state = torch.load(resume_dir / STATE, weights_only=True)  # tensors and numbers only: no unpickling
        policy.load_state_dict(state["policy"])
    tokens = None
    if cfg.obs_mode == "pixels":
        ends = demos.episode_ends
        train_frames = np.concatenate([np.arange(ends[e - 1] if e else 0, ends[e]) for e in train_eps])
        cameras = [camera_images(demos, camera) for camera in cfg.cameras]  # (images, each step's image)
        if state is None and cfg.vae == "own":  # one tokeniser for every camera
            began = time.perf_counter()
            _say(f"stage 1: the VAE, {args.vae_steps} steps on {len(train_frames)} training steps' images "
                 f"x {len(cameras)} camera(s) (no checkpoint is written until H-GAR's own steps begin)")
            stage1 = train_vae(policy.vae, [(im, at[train_frames]) for im, at in cameras], args, device)
            _say(f"stage 1 done in {(time.perf_counter() - began) / 60:.1f} min, reconstruction MSE {stage1['vae/rec_mse']:.4g}")
        for p in policy.vae.parameters():
            p.requires_grad_(False)
        policy.vae.eval()
        began = time.perf_counter()
        _say(f"encoding {sum(len(im) for im, _ in cameras)} images into tokens, once")
        # each step's tokens: each camera's, side by side (T, cameras x tokens_per_image, Dt)
        tokens = np.concatenate([_per_step(encode_frames(policy.vae, im, cfg.patch_size, device), at)
                                 for im, at in cameras], axis=1)
        _say(f"encoded in {(time.perf_counter() - began) / 60:.1f} min; H-GAR's steps begin")
    images = cameras if cfg.encoder == "keypoints" else None  # cropped per batch
    train_data = TrainingData(demos, cfg, normalizer, train_eps, tokens, images)
    val_data = TrainingData(demos, cfg, normalizer, val_eps, tokens, images)
    ema = copy.deepcopy(policy).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    world = int(os.environ.get("WORLD_SIZE", 1))
    model = policy if world == 1 else torch.nn.parallel.DistributedDataParallel(
        policy, device_ids=[device] if device != "cpu" else None)
    t = _Trainer(args, cfg, policy, ema, model, train_data, val_data, device, stage1)
    if state is not None:
        from safetensors.torch import load_file

        t.load_state(state, load_file(str(resume_dir / WEIGHTS), device=device))
    return t


def _loop(args: TrainArgs, t: _Trainer, out: Path, start: float) -> dict:
    """Rank 0's loop: steps, logs, validations and checkpoints, until --steps or --minutes; Ctrl-C
    finishes the step, saves and raises KeyboardInterrupt."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    resumed_at = t.step if args.resume else None
    clock = start - (logged_seconds(out / "log.csv", resumed_at) if args.resume else 0.0)  # the log's time goes on
    log_file, log = open_log(out / "log.csv", LOG_COLUMNS, resumed_at)
    writer = SummaryWriter(out / "tb", purge_step=resumed_at)
    bar = tqdm(total=args.steps, initial=t.step, desc="pretrain", disable=not args.progress, file=sys.stderr)
    last_val: dict = {}
    t.policy.train()
    try:
        with StopAtStepEnd(" and saving a checkpoint") as stop:
            while t.step < min(args.steps, args.stop_at or args.steps):
                loss, info = t.train_step()
                bar.update(1)
                val = ""
                if t.step % args.val_every == 0 or t.step == args.steps:
                    val = validate(t.ema, t.val_data, seed=args.seed)
                    writer.add_scalar("val/action_l2", val, t.step)
                    last_val = {"step": t.step, "val/action_l2": val}
                    t.validated(out, val)
                out_of_time = (args.minutes is not None and time.perf_counter() - start > 60 * args.minutes) or \
                    t.step == args.stop_at
                # a row where a budget stops the run too: a resumed run's clock goes on from that step
                if t.step % args.log_every == 0 or val != "" or out_of_time:
                    losses = [info.get(f"loss_{k}", torch.tensor(float("nan"))).item()
                              for k in ("goal", "coarse", "inter", "fine")]
                    log.writerow([t.step, round(time.perf_counter() - clock, 1), loss.item(), *losses,
                                  t.sched.get_last_lr()[0], val])
                    log_file.flush()
                    writer.add_scalar("train/loss", loss.item(), t.step)
                    if "loss_aux_state" in info:
                        writer.add_scalar("train/loss_aux_state", info["loss_aux_state"].item(), t.step)
                    bar.set_postfix(loss=f"{loss.item():.3f}", **({"val_l2": f"{val:.3g}"} if val != "" else {}))
                if stop.requested or out_of_time:
                    if val == "":
                        t.checkpoint(out)
                    if stop.requested:
                        raise KeyboardInterrupt(f"saved a resumable checkpoint at step {t.step} of {args.steps} "
                                                f"in {out / 'checkpoint'}")
                    break
    finally:
        bar.close()
        writer.close()
        log_file.close()
    return last_val


def cli(args: TrainArgs) -> int:
    """``hgar pretrain``: train, then name what was written and the next command."""
    try:
        result = train(args)
    except KeyboardInterrupt as stop:
        raise KeyboardInterrupt(f"{stop}; continue with the same command and --resume" if str(stop) else "") from None
    if int(os.environ.get("RANK", 0)) != 0:  # torchrun: rank 0 speaks for all
        return 0
    ckpt = Path(args.out) / "checkpoint"
    val = result.get("val/action_l2")
    print(f"hgar pretrain: {result['steps']} steps in {result['minutes']} min"
          + (f", held-out action error {val:.3g} {action_units(hgar_env.env_id(args.task))}" if val is not None else "")
          + f"; wrote {ckpt}")
    print(f"next: hgar eval --policy {ckpt}")
    return 0

