"""The chunk-level MDP of RL fine-tuning: one step = one policy call = one executed chunk.

``ChunkEnv`` wraps a task env for one H-GAR checkpoint. Its action is a chunk of ``Ta`` absolute actions;
``step`` executes them, sums the rewards and stops early when the episode ends (``terminated`` and
``truncated`` kept apart, so time-limit ends are bootstrapped). Its observation holds everything the
policy conditions on, so a policy call is a pure function of it:

    observation   (To, d) float32          low-dim: the last To observations at the policy's stride
    pixels        (To, C, H, W, 3) uint8   pixel policies (C cameras), with agent_pos (To, Dp) float32
    bank_entries  (C, D) float32           the memory bank of this episode's executed chunks, encoded by
    bank_count    (1,) int64               the checkpoint's frozen chunk encoder; emptied at reset
    state         (k,) float32             the critic's: privileged state where the task exposes it
                                           (PushT: agent, block, goal; ALOHA: joints, objects, stages
                                           done), then the share of the time limit left (alone elsewhere)

Episode seeds: with ``seeds=(first, stride)`` the env plays seeds first, first + stride, ... (a reset
without a seed takes the next; one before any step replays the current), and ``info["episode_seed"]``
names each; so a fine-tuning run's envs never share an episode, and a resumed run starts each env at
the episode it stopped in.

Rewards: ``"success"`` (default) gives 1 for the chunk in which the task succeeds (the episode then
terminates), else 0. PushT's dense reward pays clip(coverage / 0.95) per step, so an episode that ends
in success earns less than one hovering just under the threshold: fine-tuning on it teaches hovering.
``"dense"`` sums the env's rewards anyway. ``"progress"`` pays the chunk's change of the task's progress
potential Phi (``potential``: PushT's ``info["reward_coverage"]`` = clip(coverage / 0.95), an ALOHA
task's share of stages done) plus 1 in the chunk that succeeds: over an episode it sums to Phi(end) - Phi(start) + success, so it is the success reward with
potential-based shaping (Ng et al., 1999) that also credits ending closer. It gives a checkpoint that
seldom succeeds a signal in every chunk, and never pays for hovering. On an ALOHA task the stages are
few (the mouse has one), so ``progress`` there is nearly the success reward; ``"shaped"`` is ``progress``
with the stage under way's dense terms (gripper to object, object to target) inside Phi (``potential``),
still potential-based, so it credits every chunk that brings the arm or the object closer. On PushT it
is ``progress``.

Time-limit ends are bootstrapped, so the critic must know the deadline: success has to come within the
episode's steps, and a critic blind to time values every state as if it had all the time in the world
(it learned V = 0.95 everywhere on PushT, leaving PPO no advantage to follow). The state therefore ends
with the share of the episode's steps left (Pardo et al., "Time limits in reinforcement learning"),
and the critic scales its value by it, so that a state with no time left is worth 0: otherwise the
bootstrap at the time limit reads a value that nothing ever trained, and it stayed at 0.93.
"""

from __future__ import annotations

import math

import gymnasium as gym
import numpy as np
import torch
from gymnasium import spaces

import hgar_env
from hgar_env.aloha.base import DENSE_MAX
from hgar_env.errors import UserError
from hgar_policy.config import HGARConfig
from hgar_policy.executor import ClosedLoop
from hgar_policy.model import chunk_encoder
from hgar_policy.normalize import Normalizer
from hgar_policy.policy import CONFIG, NORMALIZER, WEIGHTS, check_observation, encode_executed, obs_type_of

REWARDS = ("success", "dense", "progress", "shaped")
SHAPING = 0.5  # "shaped": the weight of the stage under way's dense terms in an ALOHA task's progress


def potential(info: dict, shaped: bool = False) -> float | None:
    """The task's progress Phi in [0, 1] for the ``progress`` reward: PushT's clip(coverage / 0.95)
    (``info["reward_coverage"]``), an ALOHA task's share of stages done; None for a task with neither.
    ``shaped`` (the ``shaped`` reward) adds, within an ALOHA task's stage under way, its dense terms
    (``info["reward_<term>"]``, from an env made with ``reward="dense"``) scaled to [0, ``SHAPING``]: Phi =
    (stages done + SHAPING x terms / DENSE_MAX) / stages, so finishing a stage still raises it."""
    if "reward_coverage" in info:
        return float(info["reward_coverage"])
    if "stages" not in info:
        return None
    within = 0.0
    if shaped and not info.get("is_success"):
        terms = [v for k, v in info.items() if k.startswith("reward_") and k != "reward_stage"]
        if not terms:
            raise UserError("the 'shaped' reward needs the task's dense terms in info (an env made with reward='dense')")
        within = SHAPING * min(1.0, float(sum(terms)) / DENSE_MAX)
    return (info["stage"] + within) / max(1, len(info["stages"]))


def privileged_state(obs, info: dict) -> np.ndarray | None:
    """The critic's view of the simulator: PushT's agent, block and goal from ``info``, scaled to ~[-1, 1];
    an ALOHA task's joints and object state (metres, radians, quaternions) and the share of stages done;
    None for a task with neither."""
    if "block_pose" in info:
        ax, ay = info["agent_pos"]
        bx, by, ba = info["block_pose"]
        gx, gy, ga = info["goal_pose"]
        s = 1 / 256.0
        return np.array([ax * s - 1, ay * s - 1, bx * s - 1, by * s - 1, math.cos(ba), math.sin(ba),
                         gx * s - 1, gy * s - 1, math.cos(ga), math.sin(ga)], dtype=np.float32)
    if isinstance(obs, dict) and "environment_state" in obs and "stages" in info:
        done = info["stage"] / max(1, len(info["stages"]))
        return np.concatenate([obs["agent_pos"], obs["environment_state"], [done]]).astype(np.float32)
    return None


class BankEncoder(torch.nn.Module):
    """What a chunk env needs of a checkpoint: its config, normaliser and frozen chunk encoder, read
    without building the rest of the policy. ``HGARPolicy`` has the same interface."""

    def __init__(self, cfg: HGARConfig, normalizer: Normalizer, encoder: torch.nn.Module | None):
        super().__init__()
        self.cfg, self.normalizer, self.chunk_encoder = cfg, normalizer, encoder

    @classmethod
    def from_pretrained(cls, directory) -> "BankEncoder":
        from pathlib import Path

        from safetensors import safe_open

        directory = Path(directory)
        cfg = HGARConfig.from_json((directory / CONFIG).read_text())
        encoder = None
        if cfg.use_iaar and cfg.use_bank:
            encoder = chunk_encoder(cfg)
            prefix = "net.chunk_encoder."
            with safe_open(str(directory / WEIGHTS), framework="pt") as f:
                encoder.load_state_dict({k[len(prefix):]: f.get_tensor(k) for k in f.keys() if k.startswith(prefix)})
        return cls(cfg, Normalizer.load(directory / NORMALIZER), encoder).eval()

    @property
    def obs_type(self) -> str:
        return obs_type_of(self.cfg)

    def bank_entries(self, chunks: torch.Tensor) -> torch.Tensor:
        return encode_executed(self.normalizer, self.chunk_encoder, chunks)


class ChunkEnv(gym.Env):
    """One H-GAR checkpoint's chunk-level MDP over a task env (the module docstring): an action is a
    chunk of ``Ta`` absolute actions, an observation everything the policy conditions on."""

    metadata = {"render_modes": []}

    def __init__(self, policy, task: str | None = None, reward: str = "success", max_episode_steps: int | None = None,
                 seeds: tuple[int, int] | None = None):
        """``policy``: an ``HGARPolicy`` or a ``BankEncoder`` (only the config, normaliser and frozen chunk
        encoder are used); ``seeds``: (first, stride) of the episode seeds (the module docstring)."""
        if reward not in REWARDS:
            raise UserError(f"unknown reward {reward!r}; valid: {', '.join(REWARDS)}")
        cfg = policy.cfg
        self.cfg, self.reward_mode = cfg, reward
        self.policy = policy
        env_id = hgar_env.env_id(task) if task else cfg.env_id
        kwargs = {**cfg.env_kwargs, **({} if max_episode_steps is None else {"max_episode_steps": max_episode_steps})}
        if cfg.obs_mode == "pixels":  # the cameras at the policy's size, as hgar eval makes them
            kwargs = {**hgar_env.image_kwargs(env_id, cfg.image_size), **kwargs}
        if env_id in hgar_env.ALOHA_IDS and cfg.obs_mode == "pixels":
            kwargs["environment_state"] = True  # for the critic's state; the policy reads its own keys only
        if env_id in hgar_env.ALOHA_IDS and reward == "shaped":
            kwargs["reward"] = "dense"  # its terms, in info, shape the progress; the env's own reward is not used
        self.env = gym.make(env_id, obs_type=policy.obs_type, **kwargs)
        self._seeds, self._seed, self._stepped = seeds, None, False
        inner = self.env.action_space
        Ta = cfg.n_action_steps
        self.action_space = spaces.Box(np.tile(inner.low, (Ta, 1)), np.tile(inner.high, (Ta, 1)), dtype=np.float32)
        To = cfg.n_obs_steps
        obs_spaces = {}
        if cfg.obs_mode == "lowdim":
            obs_spaces["observation"] = spaces.Box(-np.inf, np.inf, (To, cfg.lowdim_dim), np.float32)
        else:
            size = cfg.image_size
            obs_spaces["pixels"] = spaces.Box(0, 255, (To, len(cfg.cameras), size, size, 3), np.uint8)
            obs_spaces["agent_pos"] = spaces.Box(-np.inf, np.inf, (To, cfg.agent_pos_dim), np.float32)
        obs_spaces["bank_entries"] = spaces.Box(-np.inf, np.inf, (cfg.bank_size, cfg.width), np.float32)
        obs_spaces["bank_count"] = spaces.Box(0, cfg.bank_size, (1,), np.int64)
        self._limit = self.env.spec.max_episode_steps if self.env.spec is not None else None
        self._t = 0
        obs, info = self.env.reset(seed=0)
        self._shaped = reward == "shaped"
        if reward in ("progress", "shaped") and potential(info, self._shaped) is None:
            raise UserError(f"reward {reward!r} needs the task's progress (PushT's coverage, ALOHA's stages), "
                            f"which {env_id} does not give")
        self._phi = 0.0
        self.stage_names = tuple(info.get("stages") or ())  # an ALOHA task's stages, in order; () elsewhere
        self.privileged = privileged_state(obs, info) is not None  # else the state is the time left alone
        # not "state": torchrl's Gym wrapper renames a "state" key to "observation" where the dict has none,
        # as a pixel policy's has not, and the critic would then find no state
        obs_spaces["critic_state"] = spaces.Box(-np.inf, np.inf, self._state(obs, info).shape, np.float32)
        self.observation_space = spaces.Dict(obs_spaces)
        # the probe above reset with seed 0: an env made without seeds would otherwise play seed 0's episode
        # first, as every other such env does; it starts from fresh entropy instead, as a Gymnasium env does
        self.env.unwrapped.np_random, _ = gym.utils.seeding.np_random()
        self.loop = ClosedLoop(cfg, 1)  # the observation history and memory bank, as HGARPolicy keeps them

    def _frame(self, obs):
        return check_observation(self.cfg, obs)

    def _obs(self, obs, info: dict) -> dict:
        frames = self.loop.frames(0)
        out = {}
        if self.cfg.obs_mode == "lowdim":
            out["observation"] = np.stack(frames)
        else:
            out["pixels"] = np.stack([p for p, _ in frames])
            out["agent_pos"] = np.stack([a for _, a in frames])
        out["bank_entries"] = self.loop.bank.entries[0].numpy().copy()
        out["bank_count"] = self.loop.bank.count.numpy().copy()
        out["critic_state"] = self._state(obs, info)
        return out

    def _state(self, obs, info: dict) -> np.ndarray:
        """The privileged state, where the task gives one, and always last the share of the time left (1
        without a time limit)."""
        state = privileged_state(obs, info)
        left = np.float32(1.0 - self._t / self._limit if self._limit else 1.0)
        return np.append(np.zeros(0, np.float32) if state is None else state, left).astype(np.float32)

    def reset(self, *, seed=None, options=None):
        if seed is not None:
            self._seed = int(seed)
        elif self._seeds is not None:  # the next of this env's episodes; the same one if it never stepped
            first, stride = self._seeds
            self._seed = first if self._seed is None else self._seed + (stride if self._stepped else 0)
        self._stepped = False
        seed = self._seed if seed is None and self._seeds is not None else seed
        super().reset(seed=seed)
        obs, info = self.env.reset(seed=seed, options=options)
        self._t = 0
        self.loop.reset_env(0)
        self.loop.observe(0, self._frame(obs))
        self._phi = potential(info, self._shaped) or 0.0
        return self._obs(obs, info), self._info(info, bool(info.get("is_success")), 0, 0.0)

    def step(self, chunk):
        chunk = np.asarray(chunk, dtype=np.float32)
        if chunk.shape != self.action_space.shape:
            raise UserError(f"a chunk has shape {self.action_space.shape}, got {chunk.shape}")
        total, success, executed = 0.0, False, 0
        self._stepped = True
        for action in chunk:
            obs, reward, terminated, truncated, info = self.env.step(action)  # a NaN is passed on: the learner stops
            self.loop.observe(0, self._frame(obs))
            total, executed, self._t = total + float(reward), executed + 1, self._t + 1
            success = success or bool(info.get("is_success"))
            if terminated or truncated:
                break
        # the executed chunk enters the bank, as in HGARPolicy (a chunk cut short by the episode's end does not)
        self.loop.record(0, chunk[:executed])
        with torch.no_grad():
            self.loop.bank_executed([0], self.policy.bank_entries if self.cfg.use_iaar and self.cfg.use_bank else None)
        if self.reward_mode == "success":
            reward = float(success)
        elif self.reward_mode == "dense":
            reward = total
        else:
            phi = potential(info, self._shaped)
            reward, self._phi = phi - self._phi + float(success), phi
        return self._obs(obs, info), reward, terminated, truncated, self._info(info, success, executed, total)

    def _info(self, info: dict, success: bool, executed: int, total: float) -> dict:
        """The inner env's info, with the chunk's own entries as NumPy scalars (torchrl reads them);
        ``stages_done`` counts the stages done so far (they are done in order; 0 for a task without stages)."""
        return {**info, "is_success": np.bool_(success), "executed_steps": np.int64(executed),
                "env_reward": np.float64(total), "episode_seed": np.int64(-1 if self._seed is None else self._seed),
                "stages_done": np.int64(info.get("stage", 0))}

    def close(self):
        self.env.close()
