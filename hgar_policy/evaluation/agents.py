"""The agents ``hgar eval`` drives: one adapter per kind of policy, all driven the same way.

An ``Agent`` is told when env i starts an episode and with which seed (``start``), then acts on batched
observations (``act``); ``make_agent`` picks the adapter for an H-GAR policy, the scripted expert, random
actions or any object with ``select_action`` or SB3's ``predict``. A LeRobot policy has its own adapter
(``hgar_policy.evaluation.lerobot_agent``).
"""

from __future__ import annotations

from pathlib import Path

import gymnasium as gym
import numpy as np

import hgar_env
from hgar_env.errors import UserError
from hgar_policy.policy import HGARPolicy


class Agent:
    """``start(i, seed)`` when env i begins an episode; ``act(obs, infos, active) -> (num_envs, Da)``."""

    obs_type = "state"
    env_kwargs: dict = {}  # what the env must be made with for this agent (image size, cameras)

    def start(self, i: int, seed: int) -> None: ...

    def act(self, obs, infos: list[dict], active: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def predicted(self, i: int):
        """The future observations env i's policy last predicted (H-GAR only), else None."""
        return None

    def chunk_seconds(self) -> list[float]:
        return []


class HGARAgent(Agent):
    def __init__(self, policy: HGARPolicy, batch_invariant: bool = True, keep_frames: bool = False):
        self.policy, self.obs_type = policy, policy.obs_type
        cfg = policy.cfg
        self.env_kwargs = dict(cfg.env_kwargs)  # PushT-M's goal frame, for a policy trained in it
        if cfg.obs_mode == "pixels":  # the camera images at the size the policy was trained on
            self.env_kwargs = {**hgar_env.image_kwargs(cfg.env_id, cfg.image_size), **self.env_kwargs}
        policy.batch_invariant, policy.keep_frames = batch_invariant, keep_frames
        policy.chunk_seconds.clear()
        self._starting: dict[int, int] = {}  # env -> seed of the episode it starts

    def start(self, i, seed):
        self._starting[i] = seed

    def act(self, obs, infos, active):
        n = len(infos)
        if self.policy.num_envs != n:
            self.policy.reset(n)
        for i, seed in self._starting.items():
            self.policy.seed_env(i, seed)
        starts = np.array([i in self._starting for i in range(n)])
        self._starting = {}
        return np.asarray(self.policy.select_action(obs, episode_start=starts))

    def predicted(self, i):
        return self.policy.predicted_frames.get(i)

    def chunk_seconds(self):
        return list(self.policy.chunk_seconds)


class ExpertAgent(Agent):
    """The task's scripted expert; it reads the simulator state from ``info``."""

    def __init__(self, task: str):
        self.task, self.experts = task, {}

    def start(self, i, seed):
        self.experts.setdefault(i, hgar_env.make_expert(self.task)).reset()

    def act(self, obs, infos, active):
        return np.stack([self.experts[i].act(info) for i, info in enumerate(infos)])


class RandomAgent(Agent):
    """Uniform actions in the action space, from a generator seeded per episode."""

    def __init__(self, action_space: gym.spaces.Box):
        self.space, self.rngs = action_space, {}

    def start(self, i, seed):
        self.rngs[i] = np.random.default_rng(seed)

    def act(self, obs, infos, active):
        lo, hi = self.space.low, self.space.high
        return np.stack([self.rngs[i].uniform(lo, hi).astype(self.space.dtype) for i in range(len(infos))])


class ObjectAgent(Agent):
    """Any object with ``select_action(obs, episode_start)`` or SB3's ``predict``, on batched obs."""

    def __init__(self, policy, obs_type: str):
        if not (hasattr(policy, "select_action") or hasattr(policy, "predict")):
            raise TypeError(f"{type(policy).__name__} has neither select_action() nor predict()")
        self.policy, self.obs_type, self._starts = policy, obs_type, {}

    def start(self, i, seed):
        self._starts[i] = True

    def act(self, obs, infos, active):
        starts = np.array([self._starts.pop(i, False) for i in range(len(infos))])
        if hasattr(self.policy, "select_action"):
            return np.asarray(self.policy.select_action(obs, episode_start=starts))
        return np.asarray(self.policy.predict(obs, state=None, episode_start=starts, deterministic=True)[0])


def make_agent(policy, env_id: str, obs_type: str | None = None, batch_invariant: bool = True,
               keep_frames: bool = False) -> tuple[Agent, dict]:
    """A policy ("expert", "random", an ``HGARPolicy`` or any object with ``select_action``/``predict``)
    -> (agent, description)."""
    if isinstance(policy, HGARPolicy):
        return HGARAgent(policy, batch_invariant, keep_frames), {"kind": "hgar", **_describe(policy)}
    if isinstance(policy, Agent):  # an adapter already made (a LeRobot policy)
        return policy, policy.describe()
    if isinstance(policy, (str, Path)) and str(policy) == "expert":
        return ExpertAgent(env_id), {"kind": "expert"}
    if isinstance(policy, (str, Path)) and str(policy) == "random":
        return RandomAgent(action_space(env_id)), {"kind": "random"}
    if isinstance(policy, (str, Path)):
        raise UserError(f"unknown policy {str(policy)!r}: load checkpoints with HGARPolicy.from_pretrained")
    return ObjectAgent(policy, obs_type or "state"), {"kind": type(policy).__name__}


def _describe(policy: HGARPolicy) -> dict:
    import hashlib

    text = policy.cfg.to_json()
    extra = policy.cfg.extra
    return {"config_sha256": hashlib.sha256(text.encode()).hexdigest()[:16], "obs_mode": policy.cfg.obs_mode,
            "preset": extra.get("preset"), "ablation": extra.get("ablation"), "demo_seeds": extra.get("demo_seeds"),
            "bank": policy.cfg.bank, "select_samples": policy.cfg.select_samples,
            "select_pessimism": policy.cfg.select_pessimism}


def action_space(env_id: str) -> gym.spaces.Space:
    """The action space of ``env_id`` (an env made and closed to read it)."""
    env = gym.make(env_id)
    try:
        return env.action_space
    finally:
        env.close()
