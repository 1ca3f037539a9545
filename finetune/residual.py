"""A frozen H-GAR policy inside stable-baselines3: SB3 learns a residual on top of it (ResiP-style).

``ResidualEnv`` runs the task env with the H-GAR policy executing its chunks as usual; each step, SB3's
action ``r`` in [-1, 1]^Da corrects the policy's action in normalised action units::

    a = unnormalise(clip(normalise(a_hgar) + scale * r, -1, 1))        (scale 0.1 as in ResiP)

computed in env units (the normaliser is min-max per dimension), so a zero residual is exactly the
policy's action.

SB3 observes ``[normalised policy observation or privileged state, normalised a_hgar]`` (float32), so the
residual sees what the base policy is about to do. Rewards, termination and truncation are the task's.
The H-GAR policy's per-episode state is reset at every ``reset``.

    from stable_baselines3 import PPO
    env = ResidualEnv(HGARPolicy.from_pretrained("runs/pretrain/pusht_lowdim_tiny/checkpoint"))
    PPO("MlpPolicy", env).learn(4096)
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

import hgar_env
from finetune.chunk_env import privileged_state
from hgar_env.errors import UserError
from hgar_policy.policy import HGARPolicy


class ResidualEnv(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, policy: HGARPolicy, task: str | None = None, scale: float = 0.1,
                 max_episode_steps: int | None = None, seed: int = 0):
        if not 0 < scale <= 1:
            raise UserError(f"scale must lie in (0, 1], got {scale}")
        self.policy, self.scale = policy.eval(), float(scale)
        kwargs = {} if max_episode_steps is None else {"max_episode_steps": max_episode_steps}
        self.env = gym.make(hgar_env.env_id(task) if task else policy.cfg.env_id, obs_type=policy.obs_type, **kwargs)
        Da = policy.cfg.action_dim
        self.action_space = spaces.Box(-1.0, 1.0, (Da,), np.float32)
        obs, info = self.env.reset(seed=seed)
        self.observation_space = spaces.Box(-np.inf, np.inf, (self._features(obs, info).size + Da,), np.float32)
        self._base = None
        self._obs, self._info = obs, info

    def _features(self, obs, info) -> np.ndarray:
        """What the residual sees of the env: the policy's normalised low-dim observation, else the
        privileged state."""
        if self.policy.cfg.obs_mode == "lowdim":
            x = torch.as_tensor(np.asarray(obs, dtype=np.float32).reshape(1, -1))
            return self.policy.normalizer.normalize("obs", x)[0].numpy()
        state = privileged_state(info)
        if state is None:
            raise UserError("a pixel policy's residual needs a privileged state in info (PushT's poses)")
        return state

    def _observe(self, start: bool) -> np.ndarray:
        base = self.policy.select_action(self._obs, episode_start=start)
        self._base = torch.as_tensor(np.asarray(base, dtype=np.float32))
        base_norm = self.policy.normalizer.normalize("action", self._base[None])[0].numpy()
        return np.concatenate([self._features(self._obs, self._info), base_norm]).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._obs, self._info = self.env.reset(seed=seed, options=options)
        self.policy.reset(1)
        if seed is not None:
            self.policy.seed_env(0, seed)
        return self._observe(start=True), self._info

    def step(self, residual):
        r = np.asarray(residual, dtype=np.float32)
        if r.shape != self.action_space.shape or not np.isfinite(r).all():
            raise UserError(f"a residual is {self.action_space.shape} finite numbers, got {r}")
        lo, hi = (v.numpy() for v in self.policy.normalizer.stats["action"])
        base = self._base.numpy()
        action = np.clip(base + self.scale * r * (hi - lo) / 2, lo, hi).astype(np.float32)
        self._obs, reward, terminated, truncated, self._info = self.env.step(action)
        obs = self._observe(start=False) if not (terminated or truncated) else self._last_obs(torch.as_tensor(action))
        return obs, float(reward), terminated, truncated, {**self._info, "base_action": base, "action": action}

    def _last_obs(self, action) -> np.ndarray:
        """At an episode's end no new base action is planned; the executed one stands in."""
        base_norm = self.policy.normalizer.normalize("action", action[None])[0].numpy()
        return np.concatenate([self._features(self._obs, self._info), base_norm]).astype(np.float32)

    def close(self):
        self.env.close()
