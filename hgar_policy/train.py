"""``hgar pretrain``: imitation pretraining of H-GAR on a demonstration dataset.

Top to bottom: setup (seed, data split, normaliser, model, optimiser, EMA), the loop (sample a batch,
loss, step, EMA, log), periodic validation (action L2 on held-out episodes, with the EMA weights) and
atomic checkpoints; ``--resume`` continues exactly from the last checkpoint.
"""

from __future__ import annotations

import argparse
import copy
import csv
import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

import hgar_env
from hgar_env import dataset
from hgar_policy.config import ABLATIONS, PRESETS, preset
from hgar_policy.data import TrainingData, fit_normalizer, lowdim_obs
from hgar_policy.policy import HGARPolicy, replace_dir
from hgar_policy.provenance import git_revision
from hgar_policy.vae import DiffusersVAE

STATE = "train_state.pt"


@dataclass
class TrainArgs:
    task: str = "pusht"
    data: str = "runs/demos/pusht.zarr"
    out: str = "runs/pretrain/pusht"
    preset: str = "tiny"
    ablation: str = "full"  # one of the paper's ablations (hgar_policy.config.ABLATIONS)
    obs_mode: str = "lowdim"
    vae: str = "own"  # pixels: "own" (trained as stage 1) or "diffusers:<dir>" (a local pretrained AutoencoderKL)
    text_encoder: str = "learned"  # or "minilm", "minilm:<dir>", "clip:<dir>" (hgar_policy.text)
    steps: int = 7000
    minutes: float | None = None  # stop early (with a checkpoint) after this long
    batch_size: int = 64
    lr: float = 3e-4
    weight_decay: float = 1e-6
    warmup: int = 500
    ema_decay: float = 0.999
    grad_clip: float = 1.0
    patch_size: int = 0  # pixels: latent patch per token (0: the preset's; tiny's 6 gives 4 tokens per 96 x 96 frame)
    vae_steps: int = 800  # pixels: steps of the image tokeniser's own training (stage 1)
    vae_batch_size: int = 32
    val_every: int = 500
    val_episodes: float = 0.05  # share of episodes held out
    seed: int = 0
    amp: bool = True  # bf16 autocast (no loss scaling needed) on CUDA, and on CPUs with bf16 units (AVX512-BF16/AMX)
    resume: bool = False
    progress: bool = True


def autocast_dtype(amp: bool, device: str) -> torch.dtype | None:
    """bf16 where it pays: CUDA, or a CPU with bf16 matrix units (1.6x the training steps per minute on an
    AMX CPU); elsewhere float32, since emulated bf16 is slower."""
    if not amp:
        return None
    if device.startswith("cuda"):
        return torch.bfloat16
    fast = getattr(torch.cpu, "_is_avx512_bf16_supported", lambda: False)()
    return torch.bfloat16 if fast else None


def autocast(dtype: torch.dtype | None, device) -> torch.autocast:
    """Autocast to ``dtype`` on ``device`` (a name or a ``torch.device``); a no-op for None."""
    kind = device.type if isinstance(device, torch.device) else str(device).split(":")[0]
    return torch.autocast(kind, dtype=dtype or torch.bfloat16, enabled=dtype is not None)


def _lr_lambda(args: TrainArgs):
    def f(step):
        if step < args.warmup:
            return (step + 1) / args.warmup
        progress = (step - args.warmup) / max(1, args.steps - args.warmup)
        return 0.5 * (1 + math.cos(math.pi * min(progress, 1.0)))
    return f


@torch.no_grad()
def validate(policy: HGARPolicy, data: TrainingData, n: int = 256, seed: int = 0) -> float:
    """Mean L2 (px) between the first Ta sampled actions and the demonstrated ones, held-out windows."""
    rng = np.random.default_rng(seed)
    idx = rng.choice(len(data), size=min(n, len(data)), replace=False)
    batch = data.batch(idx, device=next(policy.parameters()).device)
    gen = torch.Generator().manual_seed(seed)
    text = policy.text(batch["instruction"])
    bank = policy.net.bank_from_history(batch["past_action"], batch["past_action_is_pad"]) if policy.cfg.use_bank else None
    out = policy.net.predict(batch["obs_tokens"], text, batch["agent_pos"], bank=bank, generator=gen)
    Ta = policy.cfg.n_action_steps
    pred = policy.normalizer.unnormalize("action", out["action"][:, :Ta])
    true = policy.normalizer.unnormalize("action", batch["action"][:, :Ta])
    valid = ~batch["action_is_pad"][:, :Ta]
    return float(((pred - true).norm(dim=-1) * valid).sum() / valid.sum())


def train_vae(vae, frames: np.ndarray, args: TrainArgs, device) -> dict:
    """Stage 1 for pixels: fit the KL-VAE to the training frames, then its latent scale; freeze it."""
    from tqdm import tqdm

    from hgar_policy.vae import images_to_tensor

    rng = np.random.default_rng(args.seed + 2)
    opt = torch.optim.Adam(vae.parameters(), lr=1e-3)
    vae.train()
    amp = autocast_dtype(args.amp, device)
    for _ in tqdm(range(args.vae_steps), desc="vae", disable=not args.progress, file=sys.stderr):
        x = images_to_tensor(frames[rng.integers(0, len(frames), args.vae_batch_size)]).to(device)
        with autocast(amp, device):
            loss, info = vae.loss(x)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    vae.eval()
    with torch.no_grad():
        sample = images_to_tensor(frames[rng.choice(len(frames), min(1024, len(frames)), replace=False)]).to(device)
        std = vae.encode_dist(sample)[0].std()
        vae.latent_scale.fill_(1.0 / float(std))
    for p in vae.parameters():
        p.requires_grad_(False)
    return {"vae/rec_mse": float(info["rec"])}


@torch.no_grad()
def encode_frames(vae, frames: np.ndarray, patch: int, device, batch: int = 256) -> np.ndarray:
    """All frames -> observation tokens (T, N, Dt), once, so that H-GAR training never runs the VAE."""
    from hgar_policy.vae import images_to_tensor, patchify

    out = [patchify(vae.encode(images_to_tensor(frames[i : i + batch]).to(device)), patch).cpu().numpy()
           for i in range(0, len(frames), batch)]
    return np.concatenate(out).astype(np.float32)


def train(args: TrainArgs) -> dict:
    from tqdm import tqdm

    start = time.perf_counter()  # the --minutes budget counts every stage
    out = Path(args.out)
    # torchrun sets these: one process per device (gloo on CPU), gradients averaged by DDP
    world, rank = int(os.environ.get("WORLD_SIZE", 1)), int(os.environ.get("RANK", 0))
    device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}" if torch.cuda.is_available() else "cpu"
    if world > 1:
        if args.minutes is not None:
            raise SystemExit("hgar pretrain: --minutes cannot stop several torchrun processes together; use --steps")
        torch.distributed.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    main_rank = rank == 0
    torch.manual_seed(args.seed)
    env_id = hgar_env.env_id(args.task)
    demos = dataset.load(args.data)
    if demos.attrs.get("env_id") != env_id:
        raise SystemExit(f"hgar pretrain: {args.data} holds {demos.attrs.get('env_id')} demonstrations, not {env_id}")
    split = np.random.default_rng(args.seed).permutation(demos.n_episodes)
    n_val = max(1, int(round(args.val_episodes * demos.n_episodes)))
    val_eps, train_eps = np.sort(split[:n_val]), np.sort(split[n_val:])
    first_step = {k: v[:1] for k, v in demos.data.items()}
    seeds = demos.meta["episode_seeds"]
    try:  # a bad override (a --patch-size that does not divide the latent) gets the config's own message
        cfg = preset(args.preset, args.ablation, obs_mode=args.obs_mode, env_id=env_id, lowdim_dim=lowdim_obs(first_step).shape[1],
                     instructions=tuple(demos.attrs.get("instructions", ())), vae=args.vae, text_encoder=args.text_encoder,
                     **({"patch_size": args.patch_size} if args.patch_size else {}),
                     extra={"preset": args.preset, "ablation": args.ablation, "demo_seeds": [int(seeds.min()), int(seeds.max())]})
    except ValueError as err:
        raise SystemExit(f"hgar pretrain: {err}") from err
    pretrained_vae = None
    if cfg.obs_mode == "pixels" and cfg.vae != "own":  # its architecture goes into the config, its weights
        pretrained_vae = DiffusersVAE(cfg.vae.partition(":")[2])  # into the checkpoint: self-contained
        cfg = cfg.replace(latent_channels=pretrained_vae.latent_channels, vae_downsample=pretrained_vae.downsample,
                          extra={**cfg.extra, "vae_config": pretrained_vae.config()})
    normalizer = fit_normalizer(demos, cfg)
    policy = HGARPolicy(cfg, normalizer).to(device)
    if pretrained_vae is not None:
        policy.vae.load_state_dict(pretrained_vae.state_dict())
    state, stage1 = None, {}
    if args.resume:
        state_file = out / "checkpoint" / STATE
        if not state_file.exists():
            raise SystemExit(f"hgar pretrain: nothing to resume in {out} (no {state_file})")
        state = torch.load(state_file, weights_only=True)  # tensors and numbers only: no unpickling
        policy.load_state_dict(state["policy"])
    tokens = None
    if cfg.obs_mode == "pixels":
        ends = demos.episode_ends
        train_steps_idx = np.concatenate([np.arange(ends[e - 1] if e else 0, ends[e]) for e in train_eps])
        if state is None and cfg.vae == "own":
            stage1 = train_vae(policy.vae, demos.data["img"][train_steps_idx], args, device)
        for p in policy.vae.parameters():
            p.requires_grad_(False)
        policy.vae.eval()
        tokens = encode_frames(policy.vae, demos.data["img"], cfg.patch_size, device)
    train_data = TrainingData(demos, cfg, normalizer, train_eps, tokens)
    val_data = TrainingData(demos, cfg, normalizer, val_eps, tokens)

    ema = copy.deepcopy(policy).eval()
    for p in ema.parameters():
        p.requires_grad_(False)
    trainable = [p for p in policy.parameters() if p.requires_grad]
    model = policy
    if world > 1:
        model = torch.nn.parallel.DistributedDataParallel(policy, device_ids=[device] if device != "cpu" else None)
    optim = torch.optim.AdamW(trainable, lr=args.lr, betas=(0.9, 0.95), weight_decay=args.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(optim, _lr_lambda(args))
    rng = np.random.default_rng([args.seed + 1, rank])  # each rank draws its own batches
    step = 0
    if state is not None:
        ema.load_state_dict(state["ema"])
        optim.load_state_dict(state["optim"])
        sched.load_state_dict(state["sched"])
        torch.set_rng_state(state["torch_rng"])
        rng.bit_generator.state = json.loads(state["numpy_rng"])
        step = int(state["step"])
    if not main_rank:  # the other ranks only train
        return _train_loop_worker(args, model, policy, ema, optim, sched, trainable, train_data, rng, step, device)
    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": vars(args), "config": json.loads(cfg.to_json()),
                                              "git_revision": git_revision(), "device": device,
                                              "autocast": str(autocast_dtype(args.amp, device))}, indent=1))
    log_file = (out / "log.csv").open("a", newline="")
    log = csv.writer(log_file)
    if step == 0:
        log.writerow(["step", "time/elapsed_s", "train/loss", "train/loss_goal", "train/loss_coarse", "train/loss_inter",
                      "train/loss_fine", "train/lr", "val/action_l2_px"])
    from torch.utils.tensorboard import SummaryWriter

    writer = SummaryWriter(out / "tb")
    best = {}
    bar = tqdm(total=args.steps, initial=step, desc="pretrain", disable=not args.progress, file=sys.stderr)

    def checkpoint():
        ema.save_pretrained(out / "checkpoint.tmp-policy")
        state = {"policy": policy.state_dict(), "ema": ema.state_dict(), "optim": optim.state_dict(),
                 "sched": sched.state_dict(), "torch_rng": torch.get_rng_state(),
                 "numpy_rng": json.dumps(rng.bit_generator.state), "step": torch.tensor(step)}
        torch.save(state, out / "checkpoint.tmp-policy" / STATE)
        replace_dir(out / "checkpoint.tmp-policy", out / "checkpoint")

    policy.train()
    amp = autocast_dtype(args.amp, device)
    while step < args.steps:
        batch = train_data.batch(rng.integers(0, len(train_data), args.batch_size), device=device)
        with autocast(amp, device):
            loss, info = model(batch)
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainable, args.grad_clip)
        optim.step()
        sched.step()
        with torch.no_grad():
            for pe, p in zip(ema.parameters(), policy.parameters()):
                if p.requires_grad:
                    pe.lerp_(p, 1 - args.ema_decay)
        step += 1
        bar.update(1)
        elapsed = time.perf_counter() - start
        val = ""
        if step % args.val_every == 0 or step == args.steps:
            val = validate(ema, val_data, seed=args.seed)
            writer.add_scalar("val/action_l2_px", val, step)
            best = {"step": step, "val/action_l2_px": val}
            checkpoint()
        if step % 50 == 0 or val != "":
            row = [step, round(elapsed, 1), loss.item()] + [info.get(f"loss_{k}", torch.tensor(float("nan"))).item()
                                                          for k in ("goal", "coarse", "inter", "fine")]
            log.writerow(row + [sched.get_last_lr()[0], val])
            log_file.flush()
            writer.add_scalar("train/loss", loss.item(), step)
            bar.set_postfix(loss=f"{loss.item():.3f}", **({"val_l2": f"{val:.1f}px"} if val != "" else {}))
        if args.minutes is not None and elapsed > 60 * args.minutes:
            if val == "":
                checkpoint()
            break
    bar.close()
    writer.close()
    log_file.close()
    if world > 1:
        torch.distributed.destroy_process_group()
    return {"steps": step, "minutes": round((time.perf_counter() - start) / 60, 1), **stage1, **best}


def _train_loop_worker(args, model, policy, ema, optim, sched, trainable, data, rng, step, device) -> dict:
    """A non-zero rank under torchrun: the same updates as rank 0, without logging or checkpoints."""
    amp = autocast_dtype(args.amp, device)
    while step < args.steps:
        with autocast(amp, device):
            loss, _ = model(data.batch(rng.integers(0, len(data), args.batch_size), device=device))
        optim.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(trainable, args.grad_clip)
        optim.step()
        sched.step()
        step += 1
    torch.distributed.destroy_process_group()
    return {"steps": step}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hgar pretrain", description="Imitation pretraining of H-GAR.")
    defaults = TrainArgs()
    for name, value in vars(defaults).items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):  # --resume; --no-progress
            flag = flag if not value else "--no-" + name.replace("_", "-")
            parser.add_argument(flag, action="store_false" if value else "store_true", dest=name)
        else:
            kind = float if name == "minutes" else type(value)
            parser.add_argument(flag, type=kind, default=value, dest=name)
    args = TrainArgs(**vars(parser.parse_args(argv)))
    if args.preset not in PRESETS:
        parser.error(f"unknown preset {args.preset!r}; valid: {', '.join(PRESETS)}")
    if args.ablation not in ABLATIONS:
        parser.error(f"unknown ablation {args.ablation!r}; valid: {', '.join(ABLATIONS)}")
    result = train(args)
    print(json.dumps(result))
    return 0


if __name__ == "__main__":  # torchrun --nproc_per_node N -m hgar_policy.train ...
    sys.exit(main())
