"""DSRL for H-GAR: reinforcement learning over the refiner's initial noise, the pretrained weights untouched.

Wagenmaker et al., "Steering Your Diffusion Policy with Latent Space Reinforcement Learning" (2025): a
diffusion policy's deterministic sampler (DDIM, eta 0) maps an initial noise x_T to an action chunk, so
a policy over x_T steers it without changing a weight of it. Its chunks stay on the pretrained policy's
support whatever x_T is, which is what keeps the exploration safe. Here the noise policy is SAC
(stable-baselines3) over the chunk-level MDP of ``finetune.chunk_env`` (the same envs, rewards, episode
seeds and time-limit bootstrapping as DPPO's):

    observation   the policy's normalised low-dim history (To x d), flattened (``noise_observation``)
    action        x_T (H, Da), flattened, in [-noise_bound, noise_bound] (SAC's tanh squashing)
    step          the chain from x_T (``HGARModel.predict(init_noise=...)``), its first Ta actions executed

``SteerVecEnv`` is an SB3 ``VecEnv`` that denoises all its envs' chunks in one batch. The result is the
checkpoint plus the SAC actor: ``steer(policy, model)`` sets ``HGARPolicy.initial_noise``, after which
``hgar_policy.evaluation.evaluate`` runs the steered policy like any other. ``train`` is the loop that
``experiments/dsrl_vs_dppo.py`` measures beside DPPO at equal env steps and wall time; it is not an
``hgar finetune --algo`` (the issue's rule: only if it wins on the same budget).
"""

from __future__ import annotations

import csv
import json
import math
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from gymnasium import spaces
from stable_baselines3.common.callbacks import BaseCallback
from stable_baselines3.common.vec_env import VecEnv

from finetune.chunk_env import ChunkEnv
from hgar_env.errors import UserError
from hgar_env.seeds import FINETUNE
from hgar_policy.memory import MemoryBank
from hgar_policy.policy import HGARPolicy

OBS_CLIP = 5.0  # the normalised observations lie in [-1, 1] on the demonstrations' range; beyond it, clipped
LOG_COLUMNS = ["time/elapsed_s", "train/env_steps", "train/chunks", "train/episodes", "train/success_rate",
               "train/return", "eval/success_rate", "eval/score", "time/eval_s"]


def deterministic(policy: HGARPolicy) -> HGARPolicy:
    """``policy`` with a deterministic chain (DDIM, eta 0, no std floor): the map x_T -> chunk that DSRL
    steers. A checkpoint fine-tuned by DPPO carries a stochastic sampler; the same weights, without it."""
    cfg = policy.cfg
    if not (cfg.sample_eta or cfg.sample_min_std):
        return policy
    out = HGARPolicy(cfg.replace(sample_eta=0.0, sample_min_std=0.0, sample_noise_clip=None, sample_floor_steps=None),
                     policy.normalizer)
    out.load_state_dict(policy.state_dict())
    return out.eval()


def noise_observation(tokens: torch.Tensor) -> torch.Tensor:
    """The noise policy's input: the policy's low-dim tokens (B, To, 1, d) -> (B, To d), clipped."""
    return tokens.flatten(1).float().clamp(-OBS_CLIP, OBS_CLIP)


@torch.no_grad()
def steered_chunks(policy: HGARPolicy, obs: dict[str, np.ndarray], noise: torch.Tensor) -> np.ndarray:
    """Chunk-env observations (batched) and initial noises (B, H, Da) -> the executed chunks (B, Ta, Da),
    absolute, through the checkpoint's deterministic chain and each env's own memory bank."""
    cfg = policy.cfg
    device = next(policy.parameters()).device
    tokens, agent = policy.observation_inputs(torch.as_tensor(obs["observation"], device=device))
    bank = None
    if cfg.use_bank:
        bank = MemoryBank.from_state(torch.as_tensor(obs["bank_entries"], device=device),
                                     torch.as_tensor(obs["bank_count"], device=device), cfg.bank_strategy)
    text = policy.instruction_inputs(tokens.shape[0], device)
    out = policy.net.predict(tokens, text, agent, bank=bank, init_noise=noise.to(device))
    return policy.normalizer.unnormalize("action", out["action"])[:, : cfg.n_action_steps].cpu().numpy()


class SteerVecEnv(VecEnv):
    """``num_envs`` chunk envs whose action is the chain's initial noise (the module docstring), as an SB3
    ``VecEnv``: one batched denoising per step, auto-reset with ``terminal_observation`` and
    ``TimeLimit.truncated`` in the infos, as SB3 expects."""

    def __init__(self, policy: HGARPolicy, task: str | None, num_envs: int, reward: str = "progress",
                 noise_bound: float = 1.5, first_seed: int = 0, max_episode_steps: int | None = None):
        if policy.cfg.obs_mode != "lowdim":
            raise UserError("DSRL here steers low-dim policies (its noise policy reads the low-dim observation); "
                            f"this checkpoint reads {policy.cfg.obs_mode}")
        if noise_bound <= 0:
            raise UserError(f"noise_bound must be positive, got {noise_bound}")
        self.policy, self.bound = policy, noise_bound
        cfg = policy.cfg
        self.envs = [ChunkEnv(policy, task, reward, max_episode_steps, seeds=(first_seed + i, num_envs))
                     for i in range(num_envs)]
        self.noise_shape = (cfg.horizon, cfg.action_dim)
        obs_dim = cfg.n_obs_steps * cfg.lowdim_dim
        super().__init__(num_envs, spaces.Box(-OBS_CLIP, OBS_CLIP, (obs_dim,), np.float32),
                         spaces.Box(-noise_bound, noise_bound, (math.prod(self.noise_shape),), np.float32))
        self._raw: list[dict] = []
        self._actions = None

    def _flat(self, raw: list[dict]) -> np.ndarray:
        obs = torch.as_tensor(np.stack([r["observation"] for r in raw]))
        tokens, _ = self.policy.observation_inputs(obs)
        return noise_observation(tokens).numpy()

    def reset(self):
        self._raw = [env.reset()[0] for env in self.envs]
        return self._flat(self._raw)

    def step_async(self, actions: np.ndarray) -> None:
        self._actions = actions

    def step_wait(self):
        raw = {k: np.stack([r[k] for r in self._raw]) for k in ("observation", "bank_entries", "bank_count")}
        noise = torch.as_tensor(self._actions, dtype=torch.float32).view(self.num_envs, *self.noise_shape)
        chunks = steered_chunks(self.policy, raw, noise)
        rewards = np.zeros(self.num_envs, np.float32)
        dones = np.zeros(self.num_envs, bool)
        infos = []
        for i, (env, chunk) in enumerate(zip(self.envs, chunks)):
            obs, reward, terminated, truncated, info = env.step(chunk)
            rewards[i], dones[i] = reward, terminated or truncated
            info = {"is_success": bool(info["is_success"]), "executed_steps": int(info["executed_steps"]),
                    "episode_seed": int(info["episode_seed"])}
            if dones[i]:
                info["terminal_observation"] = self._flat([obs])[0]
                info["TimeLimit.truncated"] = bool(truncated and not terminated)
                obs = env.reset()[0]
            self._raw[i] = obs
            infos.append(info)
        return self._flat(self._raw), rewards, dones, infos

    def close(self) -> None:
        for env in self.envs:
            env.close()

    def get_attr(self, attr_name, indices=None):
        return [getattr(self.envs[i], attr_name) for i in self._indices(indices)]

    def set_attr(self, attr_name, value, indices=None) -> None:
        for i in self._indices(indices):
            setattr(self.envs[i], attr_name, value)

    def env_method(self, method_name, *args, indices=None, **kwargs):
        return [getattr(self.envs[i], method_name)(*args, **kwargs) for i in self._indices(indices)]

    def env_is_wrapped(self, wrapper_class, indices=None):
        return [False for _ in self._indices(indices)]

    def _indices(self, indices) -> list[int]:
        if indices is None:
            return list(range(self.num_envs))
        return [indices] if isinstance(indices, int) else list(indices)


def steer(policy: HGARPolicy, sac) -> HGARPolicy:
    """Make ``policy`` sample its chains from the noise that SAC's actor gives (its mean, squashed and
    scaled to the noise bound): ``HGARPolicy.initial_noise``. Returns the policy."""
    actor = sac.policy.actor
    scale = torch.as_tensor(sac.action_space.high, dtype=torch.float32)
    cfg = policy.cfg

    def steering(tokens: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            x = noise_observation(tokens).to(sac.device)
            squashed = actor(x, deterministic=True).float().cpu()  # in [-1, 1]
        return (squashed * scale).view(tokens.shape[0], cfg.horizon, cfg.action_dim).to(tokens.device)

    policy.initial_noise = steering
    return policy


@dataclass
class DSRLArgs:
    """One DSRL run's settings, saved in its ``run.json``."""

    checkpoint: str
    """the low-dim H-GAR checkpoint to steer"""
    out: str
    """run directory"""
    task: str | None = None
    """task name or env id (default: the checkpoint's)"""
    minutes: float = 30.0
    """wall-time budget, evaluations included, as ``hgar finetune --minutes``"""
    env_steps: int | None = None
    """stop after this many env steps as well"""
    num_envs: int = 16
    """chunk envs, denoised in one batch"""
    reward: Literal["success", "dense", "progress", "shaped"] = "progress"
    """the chunk env's reward (finetune.chunk_env), as DPPO's recipe"""
    gamma: float = 0.99
    """discount per chunk"""
    noise_bound: float = 1.5
    """the noise policy's actions lie in [-bound, bound] per element"""
    learning_rate: float = 3e-4
    """SAC's, for actor, critics and temperature"""
    batch_size: int = 256
    """SAC minibatch"""
    buffer_size: int = 200_000
    """replay buffer, in chunks"""
    learning_starts: int = 2048
    """chunks played with uniform noise before the first update"""
    updates_per_chunk: float = 1.0
    """SAC gradient steps per chunk collected (its update-to-data ratio)"""
    width: int = 256
    """hidden width of SAC's two-layer actor and critics"""
    ent_coef: float = 0.01
    """SAC's initial entropy coefficient, then tuned to the target entropy (-H x Da). SB3's default 1 outweighs
    the progress reward (about 0.05 per chunk) by far: its first run pushed the noise to the bounds, and the
    rollouts fell from 83 % to 11 % success in 64k env steps"""
    eval_every: int = 20480
    """evaluate the steered policy every this many chunks (0: never; DPPO's recipe: every 20 x 1,024)"""
    eval_episodes: int = 50
    """episodes per evaluation, seeds from 100000 as hgar finetune's"""
    seed: int = 0
    """seeds SAC and the episode seeds' start (as hgar finetune's)"""
    overwrite: bool = False
    """replace a run in --out"""

    def __post_init__(self):
        if self.minutes <= 0 or (self.env_steps is not None and self.env_steps <= 0):
            raise UserError("minutes and env_steps must be positive")
        if self.num_envs < 1 or self.batch_size < 1 or self.updates_per_chunk <= 0 or self.ent_coef <= 0:
            raise UserError("num_envs, batch_size, updates_per_chunk and ent_coef must be positive")


class _Progress(BaseCallback):
    """Counts env steps and episodes, writes a log row every 1,024 chunks and an evaluation every
    ``eval_every`` chunks, and stops the run at its budget."""

    def __init__(self, args: DSRLArgs, policy: HGARPolicy, env_id: str, out: Path, start: float):
        super().__init__()
        self.a, self.target, self.env_id, self.out, self.start = args, policy, env_id, out, start
        self.env_steps = self.chunks = 0
        self.window: list[tuple[bool, float]] = []  # (success, return) of the episodes since the last row
        self.returns = np.zeros(args.num_envs)
        self.success = np.zeros(args.num_envs, bool)
        self.file = (out / "log.csv").open("w", newline="")
        self.csv = csv.writer(self.file)
        self.csv.writerow(LOG_COLUMNS)
        self.next_row, self.next_eval = 1024, args.eval_every

    def evaluate(self) -> dict:
        from hgar_policy.evaluation.evaluate import evaluate

        t = time.perf_counter()
        steer(self.target, self.model)
        try:
            m = evaluate(self.target, self.env_id, self.a.eval_episodes, videos=0, progress=False,
                         out=self.out / "evals" / f"chunks_{self.chunks:07d}")["metrics"]
        finally:
            self.target.initial_noise = None
        self.row({"eval/success_rate": m["success_rate"], "eval/score": m.get("score", ""),
                  "time/eval_s": round(time.perf_counter() - t, 1)})
        return m

    def row(self, extra: dict | None = None) -> None:
        done = len(self.window)
        values = {"time/elapsed_s": round(time.perf_counter() - self.start, 1), "train/env_steps": self.env_steps,
                  "train/chunks": self.chunks, "train/episodes": done,
                  "train/success_rate": float(np.mean([s for s, _ in self.window])) if done else "",
                  "train/return": float(np.mean([r for _, r in self.window])) if done else "", **(extra or {})}
        self.csv.writerow([values.get(k, "") for k in LOG_COLUMNS])
        self.file.flush()
        self.window = []

    def _on_step(self) -> bool:
        infos, dones, rewards = self.locals["infos"], self.locals["dones"], self.locals["rewards"]
        for i, (info, done) in enumerate(zip(infos, dones)):
            self.env_steps += info["executed_steps"]
            self.returns[i] += rewards[i]
            self.success[i] |= info["is_success"]
            if done:
                self.window.append((bool(self.success[i]), float(self.returns[i])))
                self.returns[i], self.success[i] = 0.0, False
        self.chunks += len(infos)
        if self.chunks >= self.next_row:
            self.row()
            self.next_row += 1024
        if self.a.eval_every and self.chunks >= self.next_eval:
            self.evaluate()
            self.next_eval += self.a.eval_every
        over_time = time.perf_counter() - self.start > 60 * self.a.minutes
        return not (over_time or (self.a.env_steps is not None and self.env_steps >= self.a.env_steps))


def train(args: DSRLArgs) -> dict:
    """Steer ``args.checkpoint`` with SAC over its initial noise (the module docstring); writes
    ``run.json``, ``log.csv``, ``evals/`` and ``noise_policy.zip`` (SB3's SAC) into ``args.out``.
    Returns the env steps, chunks, minutes and the last evaluation."""
    from stable_baselines3 import SAC

    import hgar_env
    from hgar_policy.provenance import git_revision
    from hgar_policy.runs import start_run

    start = time.perf_counter()
    out = Path(args.out)
    start_run(out, asdict(args), "noise_policy.zip", False, args.overwrite, set())
    (out / "noise_policy.zip").unlink(missing_ok=True)  # an old run's, which --overwrite replaces: it marks a finished run
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(args.seed)
    policy = deterministic(HGARPolicy.from_pretrained(args.checkpoint).eval())
    env_id = hgar_env.env_id(args.task) if args.task else policy.cfg.env_id
    venv = SteerVecEnv(policy, env_id, args.num_envs, args.reward, args.noise_bound,
                       first_seed=FINETUNE * (args.seed + 1))  # hgar finetune's episode seeds
    (out / "run.json").write_text(json.dumps({"args": asdict(args), "env_id": env_id, "algo": "dsrl (SAC over x_T)",
                                              "git_revision": git_revision()}, indent=1))
    gradient_steps = max(1, round(args.updates_per_chunk * args.num_envs))
    sac = SAC("MlpPolicy", venv, learning_rate=args.learning_rate, buffer_size=args.buffer_size,
              learning_starts=args.learning_starts, batch_size=args.batch_size, gamma=args.gamma, train_freq=1,
              gradient_steps=gradient_steps, policy_kwargs={"net_arch": [args.width, args.width]},
              ent_coef=f"auto_{args.ent_coef}",
              seed=args.seed, device="cpu", verbose=0)
    progress = _Progress(args, policy, env_id, out, start)
    progress.init_callback(sac)  # so that the evaluation before learning can reach SAC's actor
    last = {}
    try:
        if args.eval_every:
            last = progress.evaluate()  # the unsteered chain from x_T = SAC's initial mean, before any update
        sac.learn(total_timesteps=10**12, callback=progress)
        if args.eval_every:
            last = progress.evaluate()
        sac.save(out / "noise_policy.zip")  # last: its presence marks a finished run
    finally:
        progress.file.close()
        venv.close()
    print(f"dsrl: {progress.env_steps} env steps, {progress.chunks} chunks in "
          f"{(time.perf_counter() - start) / 60:.1f} min; wrote {out}", file=sys.stderr)
    return {"env_steps": progress.env_steps, "chunks": progress.chunks,
            "minutes": round((time.perf_counter() - start) / 60, 1), "last_eval": last}
