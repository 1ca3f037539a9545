"""``HGARPolicy``: the H-GAR model with its instruction encoder and normaliser, checkpoints, and the
closed-loop wrapper that executes action chunks.

Timeline of one env (To = 2, Ta = 8, H = 16)::

    obs history   o[t-1] o[t]           (at an episode's start the first observation is repeated)
    predicted     a[t] ... a[t+15]      one chunk per call of the model
    executed      a[t] ... a[t+7]       then the model is called again at t+8
    memory bank   one entry per executed chunk, emptied when the episode ends

Per-env state (observation history, action queue, memory bank) lives in ``self.loop``, a
``ClosedLoop`` (``hgar_policy.executor``), the same class fine-tuning's chunk env keeps. ``select_action(obs,
episode_start=...)`` resets the envs whose episode starts; ``reset()`` clears all; SB3's ``predict``
receives ``episode_start`` from SB3 itself.
"""

from __future__ import annotations

import json
import os
import tempfile
import time
from collections import deque
from pathlib import Path

import numpy as np
import torch
import torch.nn as nn

from hgar_env.errors import MissingInputError, UserError
from hgar_policy.config import HGARConfig
from hgar_policy.critic import ChunkCritic, ChunkResidual, feature_dim
from hgar_policy.critic import features as critic_features
from hgar_policy.executor import ClosedLoop, history_frames
from hgar_policy.model import HGARModel
from hgar_policy.normalize import Normalizer
from hgar_policy.runs import replace_dir
from hgar_policy.text import make_text_encoder
from hgar_policy.keypoints import center_crop
from hgar_policy.vae import images_to_tensor, make_vae, patchify, tensor_to_images, unpatchify

CONFIG, WEIGHTS, NORMALIZER = "config.json", "model.safetensors", "normalizer.safetensors"


class HGARPolicy(nn.Module):
    """The H-GAR network with what turns observations into its inputs (normaliser, image tokeniser,
    instruction encoder) and the closed-loop executor over one or many envs.

    ``select_action(obs, episode_start)`` executes ``Ta`` actions of each predicted chunk (the timeline
    above); ``predict`` is stable-baselines3's interface; ``forward(batch) -> (loss, info)`` trains;
    ``save_pretrained`` / ``from_pretrained`` are the checkpoint (config.json, model.safetensors,
    normalizer.safetensors). ``observation_inputs``, ``instruction_inputs`` and ``bank_entries`` are the
    single paths from observations, instructions and executed chunks to the network, shared with RL
    fine-tuning (``finetune``).
    """

    def __init__(self, cfg: HGARConfig, normalizer: Normalizer):
        super().__init__()
        self.cfg, self.normalizer = cfg, normalizer
        self.text = make_text_encoder(cfg.text_encoder, cfg.instructions)
        self.net = HGARModel(cfg, text_dim=self.text.dim)
        # hgar finetune --algo qc's residual and best-of-N critic (hgar_policy.critic); None without them
        chunk_dim = cfg.n_action_steps * cfg.action_dim
        self.residual = (ChunkResidual(feature_dim(cfg), chunk_dim, cfg.residual_scale, cfg.residual_width)
                         if cfg.residual_scale else None)
        self.critic = ChunkCritic(feature_dim(cfg), chunk_dim, cfg.critic_members, cfg.critic_width) if cfg.critic_members else None
        # the image tokeniser, trained as the first stage of pretraining and saved with the policy
        self.vae = make_vae(cfg)
        self.loop: ClosedLoop | None = None  # the envs' closed-loop state, made by reset()
        # Closed-loop options. ``batch_invariant``: predict each env's chunk on its own, so its actions are
        # bit-identical however many envs run beside it (batched matmuls round differently per batch size).
        # ``keep_frames``: also sample the goal and intermediate frames, decoded, into ``predicted_frames``.
        self.batch_invariant = False
        self.keep_frames = False
        self.predicted_frames: dict[int, np.ndarray] = {}  # env -> (F, H, W, 3) uint8 or (F, obs_dim) floats
        self.chunk_seconds: deque[float] = deque(maxlen=100_000)  # wall time of recent chunk predictions, per env
        # ``initial_noise``: None (the chain's x_T is drawn), or a callable (obs tokens (B, To, N, Dt)) -> x_T
        # (B, H, Da): the seam through which a method acts on the chain's noise instead of its weights; not
        # part of the checkpoint
        self.initial_noise = None

    # -- training contract ----------------------------------------------------------------------------
    def forward(self, batch: dict) -> tuple[torch.Tensor, dict]:
        batch = dict(batch)
        batch["text"] = self.text(batch.pop("instruction"))
        return self.net(batch)

    # -- closed loop ----------------------------------------------------------------------------------
    @property
    def num_envs(self) -> int:
        """The envs the closed loop holds (0 before the first ``reset`` or action)."""
        return self.loop.num_envs if self.loop is not None else 0

    def reset(self, num_envs: int | None = None) -> None:
        """Forget every env's history, queued actions and memory bank."""
        self.loop = ClosedLoop(self.cfg, num_envs or max(self.num_envs, 1), next(self.parameters()).device)
        self.predicted_frames = {}

    def keep_bank(self, strategy: str | None = None, size: int | None = None) -> None:
        """Keep another memory bank at inference than the one the policy was trained with: ``strategy``
        (similarity, fifo, random) and ``size`` entries, each left as trained when None. A small FIFO
        bank holds only the last ``size`` chunks, so what an earlier stage of a task left there is gone
        by the next stage. Forgets every env's episode (as ``reset``); ``cfg`` then says what is kept."""
        self.cfg = self.cfg.with_bank(strategy, size)
        self.reset(self.num_envs)

    def keep_samples(self, samples: int, pessimism: float | None = None) -> None:
        """Best-of-N at inference with another N: a checkpoint with a chunk critic (``hgar finetune --algo
        qc --samples``) picks among ``samples`` of its refiner's chunks instead of the number it was
        fine-tuned with (1: the refiner's first sample, no pick), rating each by the critic's mean less
        ``pessimism`` times its members' spread (None: as fine-tuned; ``ChunkCritic.select``). Forgets
        every env's episode (as ``reset``)."""
        if self.critic is None:
            raise UserError("this checkpoint has no chunk critic to pick among samples: --samples needs one fine-tuned "
                            "by hgar finetune --algo qc --samples N (N > 1)")
        if samples < 1:
            raise UserError(f"--samples must be at least 1, got {samples}")
        if pessimism is not None and not 0 <= pessimism <= 10:
            raise UserError(f"--pessimism must lie in [0, 10], got {pessimism}")
        if pessimism and samples < 2:
            raise UserError("--pessimism rates best-of-N's candidates and this policy picks among 1: give --samples 2 or more")
        pessimism = self.cfg.select_pessimism if pessimism is None else pessimism
        self.cfg = self.cfg.replace(select_samples=samples, select_spread=self.cfg.select_spread if samples > 1 else 0.0,
                                    select_pessimism=pessimism if samples > 1 else 0.0)
        self.reset(self.num_envs)

    def seed(self, seeds) -> None:
        """Give each env its own random stream (sampling noise, the ``random`` bank's draws), seeded from
        ``seeds`` (one int per env; None to use torch's global RNG). An env's actions then depend only on
        its seed and its observations, not on how many envs run beside it. Call it when episodes start."""
        seeds = [seeds] if isinstance(seeds, int) or seeds is None else list(seeds)
        if self.num_envs != len(seeds):
            self.reset(len(seeds))
        for i, s in enumerate(seeds):
            self.seed_env(i, s)

    def seed_env(self, i: int, seed: int | None) -> None:
        """Reseed env ``i``'s random stream (see ``seed``)."""
        if self.loop is None:
            self.reset(i + 1)
        self.loop.seed_env(i, seed)

    def _reset_env(self, i: int) -> None:
        self.loop.reset_env(i)
        self.predicted_frames.pop(i, None)

    def _check_obs(self, obs):
        return check_observation(self.cfg, obs)

    def model_inputs(self, frames: list) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Per-env lists of To checked frames -> obs tokens (B, To, N, Dt) and agent_pos (B, To, Dp)."""
        device = next(self.parameters()).device
        if self.cfg.obs_mode == "lowdim":
            return self.observation_inputs(torch.as_tensor(np.stack([np.stack(f) for f in frames]), device=device))
        images = torch.as_tensor(np.stack([np.stack([p for p, _ in f]) for f in frames]), device=device)  # (B, To, C, H, W, 3)
        agent = torch.as_tensor(np.stack([np.stack([a for _, a in f]) for f in frames]), device=device)
        return self.observation_inputs(images, agent)

    def observation_inputs(self, obs: torch.Tensor, agent_pos: torch.Tensor | None = None):
        """Observation histories -> the network's inputs: low-dim ``obs`` (B, To, d) -> tokens (B, To, 1, d)
        and None; pixel ``obs`` (B, To, cameras, H, W, 3) uint8 (or (B, To, H, W, 3) for a one-camera
        policy) with ``agent_pos`` (B, To, Dp) -> VAE tokens (B, To, N, Dt), each camera's side by side (or
        the keypoint encoder's (B, To, cameras x K, Dk) of each camera's centre crop), and the normalised
        agent_pos."""
        if self.cfg.obs_mode == "lowdim":
            return self.normalizer.normalize("obs", obs.float())[:, :, None, :], None
        if obs.dim() == 5:
            obs = obs[:, :, None]
        B, To, n_cameras = obs.shape[:3]
        if n_cameras != len(self.cfg.cameras):
            raise UserError(f"{n_cameras} camera images per frame; this policy reads {len(self.cfg.cameras)} "
                            f"({', '.join(self.cfg.cameras)})")
        agent = self.normalizer.normalize("agent_pos", agent_pos.float())
        if self.net.obs_encoder is not None:  # keypoints of the centre crop, the view random crops centre on
            return self.net.obs_encoder(center_crop(obs, self.cfg.crop_size)), agent
        latents = self.vae.encode(images_to_tensor(obs.flatten(0, 2)))  # (B To C, c, h, w)
        tokens = patchify(latents, self.cfg.patch_size).view(B, To, self.cfg.tokens_per_frame, -1)
        return tokens, agent

    def instruction_inputs(self, batch: int, device=None) -> torch.Tensor:
        """The instruction embedding (B, Dtext) every env is conditioned on: the config's instruction, which
        is the task's (``hgar_env.task_instruction``), the one every training window had."""
        text = self.text([self.cfg.instructions[0] if self.cfg.instructions else ""] * batch)
        return text if device is None else text.to(device)

    def bank_entries(self, chunks: torch.Tensor) -> torch.Tensor:
        """Executed chunks (B, Ta, Da), absolute actions -> their memory-bank entries (B, D), through the
        (frozen in fine-tuning) chunk encoder."""
        return encode_executed(self.normalizer, self.net.chunk_encoder, chunks)

    @torch.no_grad()
    def select_action(self, obs, episode_start=None) -> np.ndarray:
        """Next action for one env (obs unbatched) or for a vector env (obs batched, one row per env).

        ``episode_start`` (bool or (num_envs,) bools): the envs whose episode starts with this obs.
        """
        if isinstance(obs, dict):  # pixels_agent_pos: batched when agent_pos is (num_envs, Dp)
            batched = np.asarray(obs["agent_pos"]).ndim == 2
            rows = [{k: v[i] for k, v in obs.items()} for i in range(len(obs["agent_pos"]))] if batched else [obs]
        else:
            batched = np.asarray(obs).ndim == 2
            rows = list(np.asarray(obs, dtype=np.float32)) if batched else [obs]
        if self.num_envs != len(rows):
            self.reset(len(rows))
        loop = self.loop
        starts = np.broadcast_to(np.asarray(False if episode_start is None else episode_start), (len(rows),))
        for i, (row, start) in enumerate(zip(rows, starts)):
            if start:
                self._reset_env(i)
            loop.observe(i, self._check_obs(row))
        need = [i for i in range(len(rows)) if loop.needs_chunk(i)]
        if need:
            for i, chunk in zip(need, self._predict_chunks(need)):
                loop.plan(i, chunk)
        actions = np.stack([loop.act(i) for i in range(len(rows))])
        return actions if batched else actions[0]

    def _predict_chunks(self, envs: list[int]) -> np.ndarray:
        if self.batch_invariant and len(envs) > 1:
            return np.concatenate([self._predict_chunks([i]) for i in envs])
        start = time.perf_counter()
        loop = self.loop
        # the chunks executed since the last call enter the bank first, in one insert for all envs
        loop.bank_executed(envs, self.bank_entries if self.net.chunk_encoder is not None else None)
        tokens, agent_pos = self.model_inputs([loop.frames(i) for i in envs])
        text = self.instruction_inputs(len(envs))
        init = self.initial_noise(tokens) if self.initial_noise is not None else None
        out = self.net.predict(tokens, text, agent_pos, bank=loop.bank_of(envs) if self.cfg.use_bank else None,
                               generator=loop.generator(envs), with_frames=self.keep_frames, init_noise=init,
                               samples=self.cfg.select_samples, spread=self.cfg.select_spread)
        chunks = out["action"]
        if self.residual is not None or self.cfg.select_samples > 1:
            chunks = self._corrected(chunks, critic_features(self.cfg, tokens, agent_pos, out["summary"]))
        actions = self.normalizer.unnormalize("action", chunks).cpu().numpy()  # (B, H, Da)
        if self.keep_frames:
            for i, frames in zip(envs, self.decode_frames(out["frames"])):
                self.predicted_frames[i] = frames
        elapsed = time.perf_counter() - start
        self.chunk_seconds.extend([elapsed / len(envs)] * len(envs))
        return actions

    def _corrected(self, chunks: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        """The chunks (B, H, Da), or (B, N, H, Da) candidates, with the residual applied to their executed
        actions and, of N, the one the critic rates highest: (B, H, Da)."""
        cfg = self.cfg
        if chunks.dim() == 3:
            chunks = chunks[:, None]
        B, N, H, Da = chunks.shape
        executed = chunks[:, :, : cfg.n_action_steps].flatten(2)
        if self.residual is not None:
            executed = self.residual(feats[:, None], executed)
        chunks = torch.cat([executed.view(B, N, -1, Da), chunks[:, :, cfg.n_action_steps :]], dim=2)
        best = self.critic.select(feats, executed, self.cfg.select_pessimism) if N > 1 else torch.zeros(B, dtype=torch.long, device=chunks.device)
        return chunks[torch.arange(B, device=chunks.device), best]

    def decode_frames(self, tokens: torch.Tensor) -> np.ndarray:
        """Predicted frame tokens (B, F, N, Dt) -> images (B, F, H, cameras x W, 3) uint8 through the VAE
        decoder, the cameras side by side, or for a low-dim policy the observation vectors (B, F, obs_dim)
        in env units."""
        B, n_frames = tokens.shape[:2]
        if self.cfg.obs_mode == "lowdim":
            return self.normalizer.unnormalize("obs", tokens[:, :, 0]).cpu().numpy()
        n_cameras = len(self.cfg.cameras)
        per_image = tokens.reshape(B * n_frames * n_cameras, self.cfg.tokens_per_image, tokens.shape[-1])
        latents = unpatchify(per_image, self.cfg.patch_size, self.cfg.latent_channels)
        images = tensor_to_images(self.vae.decode(latents))  # (B F C, H, W, 3)
        images = images.view(B, n_frames, n_cameras, *images.shape[1:])
        return torch.cat(images.unbind(2), dim=3).cpu().numpy()

    @property
    def obs_type(self) -> str:
        """The env ``obs_type`` this policy reads."""
        return obs_type_of(self.cfg)

    @torch.no_grad()
    def predict_action_chunk(self, obs) -> np.ndarray:
        """The whole predicted chunk (H, Da) for one env's current observation (history included)."""
        if self.num_envs != 1:
            self.reset(1)
        self.loop.observe(0, self._check_obs(obs))
        return self._predict_chunks([0])[0]

    def predict(self, observation, state=None, episode_start=None, deterministic=True):
        """stable-baselines3's policy interface (``evaluate_policy`` calls it). ``deterministic`` is SB3's
        and ignored: the policy samples as its config says (DDIM, deterministic given the env's seed)."""
        return self.select_action(observation, episode_start), None

    # -- checkpoints ----------------------------------------------------------------------------------
    def save_pretrained(self, directory: str | os.PathLike, card: dict | None = None) -> Path:
        """config.json + model.safetensors + normalizer.safetensors + the model card (README.md, with
        ``card``'s lines on the run that made it: ``hgar_policy.hub``), written to a temporary directory
        beside ``directory`` and renamed into place."""
        from safetensors.torch import save_file

        from hgar_policy.hub import write_card

        directory = Path(directory)
        directory.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(prefix=f".{directory.name}.tmp-", dir=directory.parent))
        (tmp / CONFIG).write_text(self.cfg.to_json())
        state = {k: v.detach().cpu().contiguous() for k, v in self.state_dict().items()}
        save_file(state, str(tmp / WEIGHTS), metadata={"type": "hgar-policy", "version": "1"})
        self.normalizer.save(tmp / NORMALIZER)
        write_card(tmp, self.cfg, card)
        replace_dir(tmp, directory)
        return directory

    def push_to_hub(self, repo_id: str, private: bool = False, token: str | None = None) -> str:
        """Upload this policy as a checkpoint (model card included) to the Hub repo ``repo_id``."""
        from hgar_policy.hub import push_to_hub

        return push_to_hub(self, repo_id, private=private, token=token)

    @classmethod
    def from_pretrained(cls, directory: str | os.PathLike, env_id: str | None = None, device="cpu") -> "HGARPolicy":
        """Load a checkpoint: a directory, or a Hub repo id (``user/name[@revision]``, from the local cache
        first: ``hgar_policy.hub``); with ``env_id``, refuse one trained for another task."""
        from safetensors.torch import load_file

        from hgar_policy.hub import resolve

        directory = resolve(directory)
        for name in (CONFIG, WEIGHTS, NORMALIZER):
            if not (directory / name).exists():
                raise MissingInputError(f"{directory}: not an H-GAR checkpoint (missing {name})")
        try:
            cfg = HGARConfig.from_json((directory / CONFIG).read_text())
        except (ValueError, TypeError, json.JSONDecodeError) as err:
            raise UserError(f"{directory / CONFIG}: {err}") from err
        if env_id is not None and env_id != cfg.env_id:
            raise UserError(f"{directory} was trained on {cfg.env_id}, not {env_id}")
        policy = cls(cfg, Normalizer.load(directory / NORMALIZER))
        try:
            state = load_file(str(directory / WEIGHTS), device=str(device))
        except Exception as err:
            raise UserError(f"{directory / WEIGHTS}: unreadable weights ({err})") from err
        try:
            missing, unexpected = policy.load_state_dict(state, strict=False)
        except RuntimeError as err:  # a tensor of another shape
            raise UserError(f"{directory / WEIGHTS}: weights do not fit {directory / CONFIG} ({err})") from err
        if missing or unexpected:
            raise UserError(f"{directory / WEIGHTS}: weights do not fit the config "
                            f"(missing {missing[:3]}, unexpected {unexpected[:3]})")
        return policy.to(device).eval()


def check_observation(cfg: HGARConfig, obs):
    """One env's observation, checked against what a policy of ``cfg`` was trained on: the low-dim
    vector (lowdim_dim,) float32, or (the camera images (cameras, H, W, 3), agent_pos (Dp,) float32)."""
    if cfg.obs_mode == "lowdim":
        want = cfg.lowdim_dim
        if cfg.state_keys:  # a dict of arrays, concatenated in the config's order
            if not isinstance(obs, dict) or any(k not in obs for k in cfg.state_keys):
                got = f"a dict with keys {sorted(obs)}" if isinstance(obs, dict) else type(obs).__name__
                raise UserError(f"this policy takes obs_type 'state' observations of {cfg.env_id} (a dict with "
                                f"{', '.join(cfg.state_keys)}), got {got}")
            vec = np.concatenate([np.asarray(obs[k], dtype=np.float32).reshape(-1) for k in cfg.state_keys])
        elif isinstance(obs, dict):
            raise UserError(f"this policy takes obs_type 'keypoints' observations of {cfg.env_id} (an array of "
                            f"{want} numbers), got a dict with keys {sorted(obs)}")
        else:
            vec = np.asarray(obs, dtype=np.float32).reshape(-1)
        if vec.shape != (want,):
            raise UserError(f"observation has {vec.size} numbers; this policy takes {want} "
                            f"(obs_type '{obs_type_of(cfg)}' of {cfg.env_id})")
        return vec
    keys = (*cfg.cameras, "agent_pos")
    if not isinstance(obs, dict) or any(k not in obs for k in keys):
        got = f"a dict with keys {sorted(obs)}" if isinstance(obs, dict) else type(obs).__name__
        raise UserError(f"this policy takes obs_type 'pixels_agent_pos' observations of {cfg.env_id} (a dict "
                        f"with {', '.join(keys)}), got {got}")
    images = [np.asarray(obs[c]) for c in cfg.cameras]
    agent, size = np.asarray(obs["agent_pos"], dtype=np.float32), cfg.image_size
    if any(im.shape != (size, size, 3) for im in images) or agent.shape != (cfg.agent_pos_dim,):
        raise UserError(f"observation images {[im.shape for im in images]} and agent_pos {agent.shape} do not "
                        f"match this policy's ({size}, {size}, 3) per camera and ({cfg.agent_pos_dim},)")
    return np.stack(images), agent


def observation_target(cfg: HGARConfig, obs) -> np.ndarray:
    """One env's observation in the form a policy of ``cfg`` predicts future ones (``decode_frames``): the
    low-dim vector (lowdim_dim,), or the camera images side by side (H, cameras x W, 3) uint8."""
    checked = check_observation(cfg, obs)
    if cfg.obs_mode == "lowdim":
        return checked
    return np.concatenate(list(checked[0]), axis=1)


def obs_type_of(cfg: HGARConfig) -> str:
    """The env ``obs_type`` a policy of ``cfg`` reads."""
    if cfg.obs_mode == "lowdim":
        return "state" if cfg.state_keys else "keypoints"
    return "pixels_agent_pos"


def encode_executed(normalizer: Normalizer, chunk_encoder: nn.Module, chunks: torch.Tensor) -> torch.Tensor:
    """Executed chunks (B, Ta, Da), absolute actions -> their memory-bank entries (B, D): normalised, then
    through the (frozen in fine-tuning) chunk encoder. The one path into the bank, for the closed loop
    (``HGARPolicy.bank_entries``) and the fine-tuning chunk env."""
    norm = normalizer.normalize("action", chunks.float())
    return chunk_encoder(norm.flatten(-2))
