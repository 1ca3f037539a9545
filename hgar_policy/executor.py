"""The closed loop's per-env state, kept once: what ``HGARPolicy`` (any number of envs) and fine-tuning's
chunk env (one) carry between an env's steps.

Per env: the observation history (the last ``(To - 1) * obs_stride + 1`` checked frames), the queue of
predicted actions still to execute, the actions executed since the last prediction, the memory bank's
row and the random stream (a ``torch.Generator`` seeded by the episode's seed, or None). The network
itself holds no episode state: it is given the frames, a bank (``bank_of``) and the generators.
"""

from __future__ import annotations

from collections import deque
from typing import Callable

import numpy as np
import torch

from hgar_policy.config import HGARConfig
from hgar_policy.memory import MemoryBank


class ClosedLoop:
    """Observation histories, action queues, executed actions, memory banks and random streams of
    ``num_envs`` envs (the module docstring)."""

    def __init__(self, cfg: HGARConfig, num_envs: int = 1, device="cpu"):
        self.cfg, self.device, self.num_envs = cfg, device, 0
        self.reset(num_envs)

    def reset(self, num_envs: int | None = None) -> None:
        """Forget every env's episode; with ``num_envs``, hold that many envs from now on."""
        self.num_envs = num_envs or max(self.num_envs, 1)
        n, cfg = self.num_envs, self.cfg
        self.history = [deque(maxlen=(cfg.n_obs_steps - 1) * cfg.obs_stride + 1) for _ in range(n)]
        self.queue: list[deque] = [deque() for _ in range(n)]
        self.executed: list[list] = [[] for _ in range(n)]
        self.generators: list[torch.Generator | None] = [None] * n
        self.bank = MemoryBank(n, cfg.bank_size, cfg.width, cfg.bank_strategy, device=self.device)

    def reset_env(self, i: int) -> None:
        """Forget env ``i``'s episode (its stream stays: ``seed_env`` reseeds it)."""
        self.history[i].clear()
        self.queue[i].clear()
        self.executed[i] = []
        self.bank.reset(torch.arange(self.num_envs, device=self.bank.count.device) == i)

    def seed_env(self, i: int, seed: int | None) -> None:
        """Env ``i``'s random stream (sampling noise, the ``random`` bank's draws) from ``seed``; None: torch's
        global RNG."""
        self.generators[i] = None if seed is None else torch.Generator(self.device).manual_seed(int(seed))
        self.bank.generator = self.generators if all(g is not None for g in self.generators) else None

    def generator(self, envs: list[int]):
        """The streams of ``envs`` for one batched sample: None (all unseeded) or one per env."""
        gens = [self.generators[i] for i in envs]
        if all(g is None for g in gens):
            return None
        if any(g is None for g in gens):
            raise RuntimeError("some envs are seeded and some are not: seed all of them (HGARPolicy.seed)")
        return gens

    # -- observations and actions ---------------------------------------------------------------------
    def observe(self, i: int, frame) -> None:
        """Env ``i``'s newest checked frame (``check_observation``)."""
        self.history[i].append(frame)

    def frames(self, i: int) -> list:
        """Env ``i``'s ``To`` frames at the config's stride, oldest first (``history_frames``)."""
        return history_frames(self.history[i], self.cfg.n_obs_steps, self.cfg.obs_stride)

    def needs_chunk(self, i: int) -> bool:
        return not self.queue[i]

    def plan(self, i: int, chunk: np.ndarray) -> None:
        """Queue the first ``Ta`` actions of env ``i``'s predicted chunk (H, Da)."""
        self.queue[i].extend(chunk[: self.cfg.n_action_steps])

    def record(self, i: int, actions) -> None:
        """Env ``i`` executed ``actions`` (a chunk a caller stepped itself, as the chunk env does)."""
        self.executed[i].extend(actions)

    def act(self, i: int) -> np.ndarray:
        """Env ``i``'s next queued action, recorded as executed."""
        action = self.queue[i].popleft()
        self.executed[i].append(action)
        return action

    # -- the memory bank ------------------------------------------------------------------------------
    def bank_executed(self, envs: list[int], encode: Callable[[torch.Tensor], torch.Tensor] | None) -> None:
        """The chunks ``envs`` executed since their last prediction enter their banks, in one insert, each
        through ``encode`` (executed chunks (B, Ta, Da) -> entries (B, D); None: no bank); a chunk cut short
        by an episode's end never does. Their executed actions are then forgotten."""
        Ta = self.cfg.n_action_steps
        done = [i for i in envs if len(self.executed[i]) >= Ta] if encode is not None else []
        if done:
            chunks = torch.as_tensor(np.stack([np.stack(self.executed[i][-Ta:]) for i in done]), device=self.device)
            x = torch.zeros(self.num_envs, self.cfg.width, device=self.device)
            x[done] = encode(chunks)
            valid = torch.zeros(self.num_envs, dtype=torch.bool, device=self.device)
            valid[done] = True
            self.bank.insert(x, valid)
        for i in envs:
            self.executed[i] = []

    def bank_of(self, envs: list[int]) -> MemoryBank:
        """The banks of ``envs`` (rows in that order), for one batched prediction."""
        sel = torch.as_tensor(envs, device=self.bank.count.device)
        return MemoryBank.from_state(self.bank.entries[sel], self.bank.count[sel], self.cfg.bank_strategy)


def history_frames(history, n_obs_steps: int, stride: int) -> list:
    """The ``n_obs_steps`` frames of an observation history (oldest first) at ``stride``, the newest last;
    an episode's first frame stands in for the steps before it."""
    hist = list(history)
    need = (n_obs_steps - 1) * stride + 1
    hist = [hist[0]] * (need - len(hist)) + hist[-need:]
    return hist[::stride]
