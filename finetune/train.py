"""``hgar finetune``: DPPO fine-tuning of an H-GAR checkpoint's refiner from environment rewards.

    hgar finetune --checkpoint runs/pretrain/pusht_lowdim_tiny/checkpoint --task pusht --minutes 60

Top to bottom: setup (seed, policy, actor and critic, chunk envs, torchrl collector, GAE, replay buffer,
loss, optimisers), then per iteration: collect ``frames_per_batch`` chunks, compute advantages (GAE
over chunks, gamma per chunk; ``terminated`` ends the bootstrap, a time-limit ``truncated`` does not),
PPO epochs over minibatches (the critic alone during the warm-up iterations), log, evaluate through
``hgar eval``'s code every ``eval_every`` iterations, checkpoint. The run directory holds
``checkpoint/`` (a complete H-GAR policy, loadable by ``hgar eval``, whose config carries the stochastic
sampler it was trained with, plus the trainer state for ``--resume``), ``log.csv``, ``tb/`` and
``evals/``. A non-finite reward or loss stops the run; the last checkpoint written stays the good one.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch

STATE = "finetune_state.pt"


@dataclass
class FinetuneArgs:
    checkpoint: str = "runs/pretrain/pusht_lowdim_tiny/checkpoint"
    task: str | None = None  # default: the checkpoint's
    out: str = "runs/finetune/pusht"
    reward: str = "success"  # "success", "dense" or "progress" (see finetune.chunk_env)
    iterations: int = 100
    minutes: float | None = None  # stop early (with a checkpoint) after this long
    frames_per_batch: int = 256  # chunks per iteration, over all envs
    num_envs: int = 4  # envs per collector process
    num_collectors: int = 1  # collector processes (torchrl Collector, backend "process" when > 1)
    backend: str = "process"  # or "ray" (needs ray installed)
    epochs: int = 5
    minibatch: int = 128
    ft_steps: int | None = None  # denoising steps fine-tuned: the last K (default all)
    eta: float = 1.0
    min_std: float = 0.1
    noise_clip: float = 3.0
    explore_frozen: bool = True  # the std floor on the frozen early steps too (off: noise only where PPO learns)
    # the sampler of the saved (and evaluated) policy, always with the fine-tuned weights: "ddim", the
    # checkpoint's own deterministic DDIM; "mean", the trained chain's step means without noise (DPPO's
    # deterministic evaluation); "train", the stochastic chain itself
    eval_sampler: str = "mean"
    trainable: str = "iaar,fine_head"
    actor_lr: float = 1e-5
    critic_lr: float = 1e-3
    gamma: float = 0.999
    lmbda: float = 0.95
    clip_epsilon: float = 0.01
    grad_clip: float = 1.0
    critic_warmup: int = 2  # iterations that train only the critic
    eval_every: int = 10
    eval_episodes: int = 50
    eval_envs: int = 2
    max_episode_steps: int | None = None
    seed: int = 0
    amp: bool = True  # the networks in bf16 autocast where it pays (hgar_policy.train.autocast_dtype)
    resume: bool = False
    progress: bool = True


def make_env(checkpoint: str, task: str | None, reward: str, num_envs: int, seed: int, max_episode_steps=None):
    """A torchrl env of ``num_envs`` chunk envs (serial), seeded; ``success`` read from ``info``."""
    from torchrl.envs import GymWrapper, RewardSum, SerialEnv, TransformedEnv
    from torchrl.envs.gym_like import default_info_dict_reader

    from finetune.chunk_env import ChunkEnv
    from hgar_policy.policy import HGARPolicy

    def one():
        policy = HGARPolicy.from_pretrained(checkpoint)
        env = GymWrapper(ChunkEnv(policy, task, reward, max_episode_steps))
        env.set_info_dict_reader(default_info_dict_reader(["is_success", "executed_steps", "env_reward"]))
        return env

    env = TransformedEnv(SerialEnv(num_envs, one), RewardSum())
    env.set_seed(seed)
    return env


def train(args: FinetuneArgs) -> dict:
    from torch.utils.tensorboard import SummaryWriter
    from torchrl.collectors import Collector
    from torchrl.data import LazyTensorStorage, ReplayBuffer
    from torchrl.data.replay_buffers.samplers import SamplerWithoutReplacement
    from torchrl.objectives.value import GAE
    from tqdm import tqdm

    from finetune.dppo import ChainActor, Critic, DPPOLoss
    from hgar_policy.evaluate import evaluate
    from hgar_policy.policy import HGARPolicy, replace_dir
    from hgar_policy.provenance import git_revision
    from hgar_policy.train import autocast_dtype

    start = time.perf_counter()
    if args.eval_sampler not in ("ddim", "mean", "train"):
        raise SystemExit(f"hgar finetune: eval_sampler must be 'ddim', 'mean' or 'train', got {args.eval_sampler!r}")
    out = Path(args.out)
    device = "cuda" if torch.cuda.is_available() else "cpu"
    torch.manual_seed(args.seed)
    np.random.seed(args.seed)
    resume_dir = out / "checkpoint"
    source = resume_dir if args.resume else Path(args.checkpoint)
    if args.resume and not (resume_dir / STATE).exists():
        raise SystemExit(f"hgar finetune: nothing to resume in {out} (no {resume_dir / STATE})")
    if not (source / "config.json").exists():
        raise SystemExit(f"hgar finetune: no H-GAR checkpoint at {source}")
    policy = HGARPolicy.from_pretrained(source, device=device)
    try:
        actor = ChainActor(policy, args.ft_steps, args.eta, args.min_std, args.noise_clip,
                           tuple(s for s in args.trainable.split(",") if s), autocast_dtype(args.amp, device),
                           args.explore_frozen).to(device)
    except ValueError as err:
        raise SystemExit(f"hgar finetune: {err}") from err
    env = make_env(str(source), args.task, args.reward, args.num_envs, args.seed, args.max_episode_steps)
    state_spec = env.observation_spec.get("state", None)
    critic = Critic(actor, state_spec.shape[-1] if state_spec is not None else None).to(device)
    env.close()
    env_id = policy.cfg.env_id if args.task is None else __import__("hgar_env").env_id(args.task)

    total = args.iterations * args.frames_per_batch
    env_fns = [lambda i=i: make_env(str(source), args.task, args.reward, args.num_envs, args.seed + 1000 * (i + 1),
                                    args.max_episode_steps) for i in range(args.num_collectors)]
    collector_kw = dict(frames_per_batch=args.frames_per_batch, total_frames=total, policy_device=device,
                        env_device="cpu", storing_device=device, auto_register_policy_transforms=False)
    if args.num_collectors > 1:
        from torchrl.weight_update import SharedMemWeightSyncScheme

        # workers act with the weights of the last update_policy_weights_(), never a half-updated mix
        collector = Collector(env_fns, actor, num_collectors=args.num_collectors, sync=True, backend=args.backend,
                              weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)}, **collector_kw)
    else:
        collector = Collector(env_fns[0](), actor, **collector_kw)
    collector.set_seed(args.seed)
    gae = GAE(gamma=args.gamma, lmbda=args.lmbda, value_network=critic.module(), average_gae=False, deactivate_vmap=True)
    buffer = ReplayBuffer(storage=LazyTensorStorage(args.frames_per_batch, device=device),
                          sampler=SamplerWithoutReplacement(), batch_size=args.minibatch)
    loss_fn = DPPOLoss(actor, critic, args.clip_epsilon)
    actor_optim = torch.optim.AdamW(actor.trainable_parameters(), lr=args.actor_lr, weight_decay=0.0)
    critic_optim = torch.optim.AdamW(critic.parameters(), lr=args.critic_lr, weight_decay=0.0)
    iteration, frames = 0, 0
    if args.resume:
        state = torch.load(resume_dir / STATE, weights_only=True)
        critic.load_state_dict(state["critic"])
        actor.base_iaar.load_state_dict(state["base_iaar"])
        actor.base_head.load_state_dict(state["base_head"])
        actor_optim.load_state_dict(state["actor_optim"])
        critic_optim.load_state_dict(state["critic_optim"])
        torch.set_rng_state(state["torch_rng"])
        iteration, frames = int(state["iteration"]), int(state["frames"])

    out.mkdir(parents=True, exist_ok=True)
    (out / "run.json").write_text(json.dumps({"args": asdict(args), "source": str(source), "env_id": env_id,
                                              "git_revision": git_revision(), "device": device}, indent=1))
    log_file = (out / "log.csv").open("a", newline="")
    log = csv.writer(log_file)
    if iteration == 0:
        log.writerow(["iteration", "time/elapsed_s", "train/env_steps", "train/chunks", "train/episodes",
                      "train/success_rate", "train/return", "train/reward_per_chunk", "train/kl", "train/clip_fraction",
                      "train/value_mse", "train/value_ev", "eval/success_rate", "eval/score"])
    writer = SummaryWriter(out / "tb")

    def finetuned_policy() -> HGARPolicy:
        sampler = {"ddim": {}, "train": actor.sampler_config(),
                   "mean": {"sample_eta": actor.eta, "sample_min_std": 0.0, "sample_noise_clip": 0.0}}[args.eval_sampler]
        info = {"iterations": iteration, "env_steps": frames, "reward": args.reward, "chain": actor.sampler_config(),
                "ft_steps": actor.K, "trainable": args.trainable}
        return actor.export(sampler, {"finetune": info})

    def checkpoint():
        tmp = out / "checkpoint.tmp-finetune"
        finetuned_policy().save_pretrained(tmp)
        torch.save({"critic": critic.state_dict(), "base_iaar": actor.base_iaar.state_dict(),
                    "base_head": actor.base_head.state_dict(), "actor_optim": actor_optim.state_dict(),
                    "critic_optim": critic_optim.state_dict(), "torch_rng": torch.get_rng_state(),
                    "iteration": torch.tensor(iteration), "frames": torch.tensor(frames)}, tmp / STATE)
        replace_dir(tmp, out / "checkpoint")

    def run_eval() -> dict:
        res = evaluate(finetuned_policy(), env_id, args.eval_episodes, num_envs=args.eval_envs, videos=0,
                       progress=False, device=device, out=out / "evals" / f"iter_{iteration:04d}",
                       max_episode_steps=args.max_episode_steps)
        return res["metrics"]

    result = {"stopped": "done"}
    bar = tqdm(total=args.iterations, initial=iteration, desc="finetune", disable=not args.progress, file=sys.stderr)
    try:
        if iteration == 0:
            checkpoint()  # so that a run stopped in its first iteration still leaves a loadable checkpoint
        if iteration == 0 and args.eval_every > 0:
            m = run_eval()
            writer.add_scalar("eval/success_rate", m["success_rate"], frames)
            log.writerow([0, round(time.perf_counter() - start, 1), 0, 0, 0, "", "", "", "", "", "", "",
                          m["success_rate"], m.get("score", "")])
            log_file.flush()
        for batch in collector:
            if iteration >= args.iterations:
                break
            if not (torch.isfinite(batch["next", "reward"]).all() and torch.isfinite(batch["next", "env_reward"]).all()):
                raise FloatingPointError("the env returned a non-finite reward")
            with torch.no_grad():
                gae(batch)  # over (envs, time): advantages run along each env's chunks
                batch = batch.reshape(-1)
                if actor.autocast is not None:  # bf16 rounds the rollout's (small-batch) log-probs apart from
                    # the epochs' by more than the clip ratio: take the old ones on the update path itself
                    batch["sample_log_prob"] = torch.cat([actor.chain_log_prob(part)
                                                          for part in batch.split(args.minibatch)])
            nxt = batch["next"]
            buffer.empty()
            buffer.extend(batch)
            stats = []
            for _ in range(args.epochs):
                for _ in range(max(1, len(buffer) // args.minibatch)):
                    mb = buffer.sample()
                    losses = loss_fn(mb)
                    critic_loss, actor_loss = losses["loss_critic"], losses["loss_objective"]
                    if not (torch.isfinite(critic_loss) and torch.isfinite(actor_loss)):
                        raise FloatingPointError(f"loss diverged (actor {actor_loss.item()}, critic {critic_loss.item()})")
                    critic_optim.zero_grad(set_to_none=True)
                    actor_optim.zero_grad(set_to_none=True)
                    warm = iteration < args.critic_warmup
                    (critic_loss if warm else critic_loss + actor_loss).backward()
                    torch.nn.utils.clip_grad_norm_(critic.parameters(), args.grad_clip)
                    critic_optim.step()
                    if not warm:
                        torch.nn.utils.clip_grad_norm_(actor.trainable_parameters(), args.grad_clip)
                        actor_optim.step()
                    stats.append(losses.detach())
            collector.update_policy_weights_()
            iteration += 1
            frames += int(nxt["executed_steps"].sum())
            done = nxt["done"].reshape(-1)
            episodes = int(done.sum())
            success = float(nxt["is_success"].reshape(-1)[done].float().mean()) if episodes else float("nan")
            ret = float(nxt["episode_reward"].reshape(-1)[done].mean()) if episodes else float("nan")
            s = torch.stack(stats).mean() if stats else None
            kl, clipfrac, vmse, vev = ((float(s[k]) for k in ("kl_approx", "clip_fraction", "value_mse", "value_explained_variance"))
                                       if s is not None else ("",) * 4)
            ev = {}
            if args.eval_every > 0 and (iteration % args.eval_every == 0 or iteration == args.iterations):
                ev = run_eval()
                writer.add_scalar("eval/success_rate", ev["success_rate"], frames)
                log_file.flush()
            for key, value in (("train/success_rate", success), ("train/return", ret), ("train/kl", kl),
                               ("train/clip_fraction", clipfrac), ("train/value_mse", vmse), ("train/value_ev", vev)):
                if value != "" and not math.isnan(value):
                    writer.add_scalar(key, value, frames)
            log.writerow([iteration, round(time.perf_counter() - start, 1), frames, len(batch), episodes, success, ret,
                          float(nxt["reward"].mean()), kl, clipfrac, vmse, vev, ev.get("success_rate", ""), ev.get("score", "")])
            log_file.flush()
            if ev:
                plot_curve(out / "log.csv", out / "curve.png")
            bar.update(1)
            bar.set_postfix(steps=frames, success=f"{success:.2f}", **({"eval": f"{ev['success_rate']:.2f}"} if ev else {}))
            checkpoint()
            if args.minutes is not None and time.perf_counter() - start > 60 * args.minutes:
                result["stopped"] = "minutes"
                break
    except FloatingPointError as err:
        result["stopped"] = f"error: {err}"
        print(f"hgar finetune: stopped: {err}; the last good checkpoint is {out / 'checkpoint'}", file=sys.stderr)
    finally:
        bar.close()
        collector.shutdown()
        writer.close()
        log_file.close()
    return {**result, "iterations": iteration, "env_steps": frames,
            "minutes": round((time.perf_counter() - start) / 60, 1)}


def plot_curve(log_csv: Path, out_png: Path) -> Path:
    """Success rate against env steps from a run's log.csv: closed-loop evaluations and the training
    rollouts (a moving average over 10 iterations)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with open(log_csv, newline="") as f:
        rows = list(csv.DictReader(f))
    ev = [(int(r["train/env_steps"]), float(r["eval/success_rate"])) for r in rows if r["eval/success_rate"] != ""]
    tr = [(int(r["train/env_steps"]), float(r["train/success_rate"])) for r in rows
          if r["train/success_rate"] not in ("", "nan")]
    fig, ax = plt.subplots(figsize=(5.5, 3.2))
    if tr:
        x, y = np.array(tr).T
        k = min(10, len(y))
        ax.plot(x[k - 1:], np.convolve(y, np.ones(k) / k, mode="valid"), lw=1, alpha=0.6,
                label="training rollouts (stochastic chain, 10-iteration mean)")
    if ev:
        x, y = np.array(ev).T
        ax.plot(x, y, "o-", label="hgar eval, 50 seeds")
    ax.set_xlabel("env steps")
    ax.set_ylabel("success rate")
    ax.set_ylim(0, 1)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)
    plt.close(fig)
    return out_png


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="hgar finetune", description=__doc__.split("\n\n")[0])
    for name, value in vars(FinetuneArgs()).items():
        flag = "--" + name.replace("_", "-")
        if isinstance(value, bool):
            flag = flag if not value else "--no-" + name.replace("_", "-")
            parser.add_argument(flag, action="store_false" if value else "store_true", dest=name)
        else:
            kind = {"minutes": float, "task": str, "ft_steps": int, "max_episode_steps": int}.get(name, type(value))
            parser.add_argument(flag, type=kind, default=value, dest=name)
    args = FinetuneArgs(**vars(parser.parse_args(argv)))
    result = train(args)
    print(json.dumps(result))
    return 0 if not result["stopped"].startswith("error") else 1


if __name__ == "__main__":
    sys.exit(main())
