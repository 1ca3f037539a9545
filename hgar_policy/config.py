"""The H-GAR configuration: one frozen, validated dataclass, saved as ``config.json``; named presets.

Timeline (``To`` observation steps, ``H`` horizon, ``Ta`` executed actions, ``h'`` future frames)::

    obs frames     t-(To-1)s ... t-s, t                  (s = obs_stride)
    actions        t, t+1, ..., t+H-1                    (the first Ta are executed, then replan)
    future frames  t+H/h', t+2H/h', ..., t+H             (the last is the goal frame O_{t+h'})
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Literal

from hgar_env.errors import UserError
from hgar_policy.keypoints import WIDTH as KEYPOINT_WIDTH

OBS_MODES = ("pixels", "lowdim")
ENCODERS = ("vae", "keypoints")
BANK_STRATEGIES = ("similarity", "fifo", "random")
GOAL_STRATEGIES = ("goal", "random", "uniform")


@dataclass(frozen=True)
class HGARConfig:
    """Everything that shapes an H-GAR model and how it samples: the task's spec, the timeline (the module
    docstring), the tokens, the network's sizes, the diffusion, the sampler, the paper's ablation
    switches. Validated on construction; derived sizes are properties; saved as ``config.json`` beside
    the weights. ``diffusion_steps`` counts the diffusion's noise levels (not optimiser steps, which are
    ``hgar pretrain --steps``; checkpoints written before the rename call it ``train_steps``)."""

    type: str = "hgar"
    version: int = 1
    # the task's spec, checked when a checkpoint is loaded for an env
    env_id: str = "HGAR-PushT-v0"
    obs_mode: str = "pixels"  # "pixels": VAE latents of the image + agent_pos; "lowdim": a state vector
    image_size: int = 96
    lowdim_dim: int = 20  # keypoints (9 x 2) + agent (2) for PushT
    agent_pos_dim: int = 2
    action_dim: int = 2
    # the observation's keys: lowdim reads one array (PushT's keypoints) or, with state_keys, these keys of
    # a dict concatenated (ALOHA's agent_pos and environment_state); pixels reads each camera's image
    # (PushT's one "pixels", ALOHA's "pixels_top" and "pixels_left_wrist"), their tokens side by side
    state_keys: tuple[str, ...] = ()
    cameras: tuple[str, ...] = ("pixels",)
    # timeline
    n_obs_steps: int = 2
    obs_stride: int = 1
    horizon: int = 16
    n_action_steps: int = 8
    n_future_frames: int = 4
    # observation tokens
    vae: str = "own"  # "own" (trained in pretraining) or "diffusers:<dir>" (a pretrained AutoencoderKL)
    latent_channels: int = 4
    vae_downsample: int = 8
    patch_size: int = 3
    # what the past frames' tokens are for pixels: "vae", the VAE latents' patches (the paper's); or
    # "keypoints" (hgar_policy.keypoints), a conv net's spatial-softmax keypoints per camera, trained end to
    # end on random crop_size crops (centre crops at inference); the future frames stay VAE latents
    encoder: str = "vae"
    keypoints: int = 16
    crop_size: int = 0  # 0: no crop (the VAE encoder); the keypoint encoder's crop, a multiple of 4
    # backbone and heads
    width: int = 128
    depth: int = 4
    heads: int = 4
    mlp_ratio: float = 4.0
    dropout: float = 0.0
    head_width: int = 256
    head_depth: int = 3
    mask_ratio_min: float = 0.7  # share of future tokens masked in training, drawn in [min, 1]
    # diffusion
    diffusion_steps: int = 100  # noise levels of training; sampling respaces them to sample_steps
    sample_steps: int = 10
    # the action sampler: DDIM (eta 0, deterministic given the noise) after imitation; RL fine-tuning
    # trains a stochastic chain (eta > 0, a std floor, clipped noise) and saves it here, so that
    # evaluating a fine-tuned checkpoint runs the chain it was trained with
    sample_eta: float = 0.0
    sample_min_std: float = 0.0
    sample_noise_clip: float | None = None
    sample_floor_steps: int | None = None  # the std floor applies to the last N steps only (None: all)
    # RL fine-tuning of the last K of the sample_steps: the first sample_steps - K steps keep a frozen
    # copy of the pretrained refiner (IAAR and fine head), saved with the fine-tuned one
    frozen_refiner_steps: int = 0
    # what RL fine-tuning's qc adds (hgar_policy.critic): each sampled chunk corrected by a residual of at
    # most residual_scale (0: none); best-of-N: each call samples select_samples chunks and executes the
    # one the chunk critic (critic_members MLPs of critic_width, saved with the weights) rates highest,
    # the samples after the first moved apart by select_spread (hgar_policy.model.candidate_offsets);
    # select_pessimism k rates each by the ensemble's mean minus k of its members' spread (a lower bound)
    residual_scale: float = 0.0
    residual_width: int = 256
    select_samples: int = 1
    select_spread: float = 0.0
    select_pessimism: float = 0.0
    critic_members: int = 0
    critic_width: int = 256
    # instruction
    text_encoder: str = "learned"  # "learned" (an embedding per known instruction), "minilm", "clip:<path>"
    instructions: tuple[str, ...] = ()
    # the paper's modules and their ablations
    use_gos: bool = True
    use_iaar: bool = True
    use_bank: bool = True
    bank_size: int = 32
    bank_strategy: str = "similarity"
    bank_history: int = 40  # past chunks (of Ta actions) replayed into the bank for each training window
    # share of training windows whose bank is emptied (past-motion dropout, as ChauffeurNet's against the
    # copycat problem: a bank of the demonstrator's own past actions predicts the next ones so well that
    # the policy learns to continue its history rather than read the observation; 0: the paper's training)
    bank_dropout: float = 0.0
    goal_strategy: str = "goal"
    # share of pixel training windows whose agent_pos tokens are hidden (the mask token): a policy that
    # cannot always read its own joint history must read the image (the copycat problem, as bank_dropout)
    proprio_dropout: float = 0.0
    # pixels: the weight of an auxiliary loss that keeps the objects' state in the action latent the heads
    # read: a linear head regresses the window's current object state (aux_state_dim values, z-scored;
    # hgar_policy.data.object_state) from the coarse action latent. Training only: never an input
    aux_state: float = 0.0
    aux_state_dim: int = 0
    # what the env is made with for this policy, beside obs_type (hgar eval, fine-tuning): PushT-M's
    # frame="goal" for a policy that observes and acts in the goal's frame (hgar_env.pusht_m)
    env_kwargs: dict = field(default_factory=dict)
    extra: dict = field(default_factory=dict)

    def __post_init__(self):
        def need(ok, what):
            if not ok:
                raise UserError(f"HGARConfig: {what}")

        need(self.type == "hgar", f"type must be 'hgar', got {self.type!r}")
        need(self.obs_mode in OBS_MODES, f"obs_mode {self.obs_mode!r} is not one of {OBS_MODES}")
        need(self.bank_strategy in BANK_STRATEGIES, f"bank_strategy {self.bank_strategy!r} is not one of {BANK_STRATEGIES}")
        need(self.goal_strategy in GOAL_STRATEGIES, f"goal_strategy {self.goal_strategy!r} is not one of {GOAL_STRATEGIES}")
        need(1 <= self.n_action_steps <= self.horizon, "n_action_steps must lie in [1, horizon]")
        need(self.n_future_frames >= 2, "n_future_frames must be at least 2 (intermediate frames and a goal)")
        need(self.horizon % self.n_future_frames == 0, "horizon must be a multiple of n_future_frames")
        need(self.width % self.heads == 0, "width must be a multiple of heads")
        need(self.n_obs_steps >= 1 and self.obs_stride >= 1, "n_obs_steps and obs_stride must be positive")
        need(0.0 < self.mask_ratio_min <= 1.0, "mask_ratio_min must lie in (0, 1]")
        need(1 <= self.sample_steps <= self.diffusion_steps, "sample_steps must lie in [1, diffusion_steps]")
        need(self.bank_size >= 2, "bank_size must be at least 2")
        need(0.0 <= self.bank_dropout < 1.0, f"bank_dropout must lie in [0, 1), got {self.bank_dropout} "
             "(a bank that is always empty is the iaar-no-bank ablation)")
        need(not self.bank_dropout or (self.use_iaar and self.use_bank), "bank_dropout needs the memory bank (use_iaar, use_bank)")
        need(0 <= self.frozen_refiner_steps < self.sample_steps and (self.use_iaar or not self.frozen_refiner_steps),
             "frozen_refiner_steps must lie in [0, sample_steps) and needs the refiner (use_iaar)")
        need(self.vae == "own" or self.vae.startswith("diffusers:"), f"vae {self.vae!r} is not 'own' or 'diffusers:<dir>'")
        need(0.0 <= self.sample_eta <= 1.0 and self.sample_min_std >= 0.0, "sample_eta must lie in [0, 1], sample_min_std >= 0")
        need(self.sample_floor_steps is None or 1 <= self.sample_floor_steps <= self.sample_steps,
             "sample_floor_steps must be None or lie in [1, sample_steps]")
        need(self.select_samples >= 1 and self.critic_members >= 0 and self.critic_width >= 1,
             "select_samples must be at least 1, critic_members 0 or more, critic_width positive")
        need(0.0 <= self.residual_scale <= 1.0 and self.residual_width >= 1,
             "residual_scale must lie in [0, 1], residual_width positive")
        need(self.select_samples == 1 or self.critic_members >= 1, "select_samples > 1 needs a critic (critic_members >= 1)")
        need(0.0 <= self.select_spread <= 1.0 and (self.select_spread == 0 or self.select_samples > 1),
             "select_spread must lie in [0, 1] and needs select_samples > 1")
        need(0.0 <= self.select_pessimism <= 10.0 and (self.select_pessimism == 0 or self.select_samples > 1),
             "select_pessimism must lie in [0, 10] and needs select_samples > 1")
        need(len(self.cameras) >= 1 and len(set(self.cameras)) == len(self.cameras),
             f"cameras must name one or more distinct image keys, got {self.cameras!r}")
        need(self.encoder in ENCODERS, f"encoder {self.encoder!r} is not one of {ENCODERS}")
        need(self.encoder == "vae" or self.obs_mode == "pixels", "the keypoint encoder reads images: it needs obs_mode pixels")
        need(0.0 <= self.proprio_dropout < 1.0, f"proprio_dropout must lie in [0, 1), got {self.proprio_dropout}")
        need(not self.proprio_dropout or self.obs_mode == "pixels", "proprio_dropout hides pixel policies' agent_pos tokens: "
             "it needs obs_mode pixels (a low-dim state holds the joints in its one vector)")
        need(self.aux_state >= 0.0, f"aux_state must be 0 or more, got {self.aux_state}")
        need(not self.aux_state or (self.obs_mode == "pixels" and self.aux_state_dim >= 1),
             "aux_state regresses the objects' state a pixel policy must see: it needs obs_mode pixels and aux_state_dim >= 1")
        if self.encoder == "keypoints":
            need(self.keypoints >= 1, "keypoints must be at least 1")
            need(0 < self.crop_size <= self.image_size and self.crop_size % 4 == 0,
                 f"crop_size must be a positive multiple of 4 up to image_size {self.image_size}, got {self.crop_size}")
        if self.obs_mode == "pixels":
            need(self.image_size % self.vae_downsample == 0, "image_size must be a multiple of vae_downsample")
            need(self.latent_size % self.patch_size == 0, "the latent size must be a multiple of patch_size")

    # -- derived sizes (never stored) ---------------------------------------------------------------------
    @property
    def latent_size(self) -> int:
        return self.image_size // self.vae_downsample

    @property
    def tokens_per_frame(self) -> int:  # N
        return self.tokens_per_image * len(self.cameras) if self.obs_mode == "pixels" else 1

    @property
    def tokens_per_image(self) -> int:  # one camera's share of N
        return (self.latent_size // self.patch_size) ** 2

    @property
    def token_dim(self) -> int:  # what one observation token encodes
        return self.latent_channels * self.patch_size**2 if self.obs_mode == "pixels" else self.lowdim_dim

    @property
    def past_tokens_per_frame(self) -> int:  # a past frame's tokens: N, or each camera's keypoints
        return self.keypoints * len(self.cameras) if self.encoder == "keypoints" else self.tokens_per_frame

    @property
    def past_token_dim(self) -> int:  # what one past frame's token encodes
        return 2 + KEYPOINT_WIDTH if self.encoder == "keypoints" else self.token_dim

    @property
    def obs_offsets(self) -> list[int]:
        return [-(self.n_obs_steps - 1 - i) * self.obs_stride for i in range(self.n_obs_steps)]

    @property
    def future_offsets(self) -> list[int]:
        step = self.horizon // self.n_future_frames
        return [step * (i + 1) for i in range(self.n_future_frames)]

    # -- files --------------------------------------------------------------------------------------------
    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=2)

    @classmethod
    def from_json(cls, text: str) -> "HGARConfig":
        raw = json.loads(text)
        if raw.get("type") != "hgar":
            raise UserError(f"not an H-GAR config (type {raw.get('type')!r})")
        if raw.get("version") != 1:
            raise UserError(f"H-GAR config version {raw.get('version')} is not supported (expected 1)")
        if "train_steps" in raw:  # its name before version 1's rename; the same number
            raw["diffusion_steps"] = raw.pop("train_steps")
        known = {f.name for f in dataclasses.fields(cls)}
        unknown = set(raw) - known
        if unknown:
            raise UserError(f"unknown H-GAR config keys: {sorted(unknown)}")
        for key in ("instructions", "state_keys", "cameras"):  # JSON lists back to the frozen config's tuples
            if key in raw:
                raw[key] = tuple(raw[key])
        return cls(**raw)

    def replace(self, **changes) -> "HGARConfig":
        return dataclasses.replace(self, **changes)

    @property
    def bank(self) -> str | None:
        """The memory bank as "strategy, size" ("similarity, 32"), or None for a model without one."""
        return f"{self.bank_strategy}, {self.bank_size}" if self.use_iaar and self.use_bank else None

    def with_bank(self, strategy: str | None = None, size: int | None = None) -> "HGARConfig":
        """This config with another memory bank: ``strategy`` and ``size`` entries, each kept when None."""
        if self.bank is None:
            raise UserError(f"this policy has no memory bank to change (ablation {self.extra.get('ablation')!r}: "
                            f"use_iaar {self.use_iaar}, use_bank {self.use_bank})")
        return self.replace(bank_strategy=strategy or self.bank_strategy, bank_size=size or self.bank_size)


PRESETS = {
    # trains on a 2-core CPU in under an hour; pixels: 4 tokens per 96 x 96 frame (6 x 6 latent patches),
    # which halves the step time of 16 tokens (patch 3) at no higher held-out error per step
    "tiny": dict(width=128, depth=4, heads=4, head_width=256, head_depth=3, n_obs_steps=2, horizon=16,
                 n_action_steps=8, n_future_frames=4, diffusion_steps=100, sample_steps=10, patch_size=6),
    "small": dict(width=256, depth=6, heads=8, head_width=512, head_depth=3, n_obs_steps=4, horizon=16,
                  n_action_steps=8, n_future_frames=4, diffusion_steps=100, sample_steps=16),
    # the paper's sizes: 16 observation steps (4 frames used, as in UVA), 8 executed actions, horizon 32
    "paper": dict(width=768, depth=12, heads=12, head_width=1024, head_depth=3, n_obs_steps=4, obs_stride=4,
                  horizon=32, n_action_steps=8, n_future_frames=4, diffusion_steps=1000, sample_steps=100,
                  patch_size=1),
}

# each preset's optimiser (AdamW: peak learning rate, weight decay, warm-up steps), what hgar pretrain uses
# unless a flag says otherwise
OPTIMIZERS = {"tiny": dict(lr=3e-4, weight_decay=1e-6, warmup=500), "small": dict(lr=3e-4, weight_decay=1e-6, warmup=500),
              "paper": dict(lr=1e-4, weight_decay=0.02, warmup=1000)}

# The paper's ablations (Tables 4 to 6) as changes to a preset; "full" is H-GAR as published (GOS, IAAR
# with a 32-entry similarity bank, goal-frame conditioning), the row each table compares against.
ABLATIONS = {
    "full": {},
    # Table 4, model components
    "no-gos-no-iaar": dict(use_gos=False, use_iaar=False),
    "gos-only": dict(use_iaar=False),
    "iaar-no-bank": dict(use_bank=False),
    # Table 5, what GOS is conditioned on
    "goal-random-frame": dict(goal_strategy="random"),
    "goal-uniform-frames": dict(goal_strategy="uniform"),
    # Table 6, the memory bank
    "bank-8": dict(bank_size=8),
    "bank-16": dict(bank_size=16),
    "bank-64": dict(bank_size=64),
    "bank-fifo": dict(bank_strategy="fifo"),
    "bank-random": dict(bank_strategy="random"),
}

# the names as types, for the command line's choices
PresetName = Literal[tuple(PRESETS)]
AblationName = Literal[tuple(ABLATIONS)]


def preset(name: str, ablation: str = "full", **overrides) -> HGARConfig:
    """The named preset, changed by one of the paper's ablations, then by ``overrides``."""
    if name not in PRESETS:
        raise UserError(f"unknown preset {name!r}; valid: {', '.join(PRESETS)}")
    if ablation not in ABLATIONS:
        raise UserError(f"unknown ablation {ablation!r}; valid: {', '.join(ABLATIONS)}")
    return HGARConfig(**{**PRESETS[name], **ABLATIONS[ablation], **overrides})
