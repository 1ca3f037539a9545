"""The H-GAR network (paper section 3), in dependency order.

Shapes: B batch, To past frames, F = h' future frames, N tokens per frame, D width, H horizon, Da action
dim, C bank capacity, Dt token dim (what one observation token encodes). Everything here works on
normalised tensors; the policy wrapper owns normalisation and the VAE.
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

from hgar_env.errors import UserError
from hgar_policy.config import HGARConfig
from hgar_policy.diffusion import NoiseSchedule, randint, randn
from hgar_policy.keypoints import KeypointEncoder
from hgar_policy.memory import MemoryBank


def timestep_embedding(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding of diffusion steps: (B,) -> (B, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([torch.cos(args), torch.sin(args)], dim=-1)


class Attention(nn.Module):
    """Pre-norm multi-head attention with a residual: x + Attn(LN(x), LN(kv)); self-attention unless
    ``cross``."""

    def __init__(self, dim: int, heads: int, dropout: float = 0.0, cross: bool = False):
        super().__init__()
        self.norm_q = nn.LayerNorm(dim)
        self.norm_kv = nn.LayerNorm(dim) if cross else None
        self.attn = nn.MultiheadAttention(dim, heads, dropout=dropout, batch_first=True)

    def forward(self, x, kv=None, kv_pad=None):
        q = self.norm_q(x)
        kv = q if self.norm_kv is None else self.norm_kv(kv)
        if torch.is_autocast_enabled(q.device.type):
            return x + self._attend(q, kv, kv_pad)
        out, _ = self.attn(q, kv, kv, key_padding_mask=kv_pad, need_weights=False)
        return x + out

    def _attend(self, q, kv, kv_pad):
        """Under autocast: ``nn.MultiheadAttention``'s computation on its own parameters, with the
        projections in the autocast dtype and the softmax core in float32. On the CPU, bf16 matmuls are
        about 4x faster (AMX), but the bf16 attention kernel's backward is about 6x slower than float32's."""
        a = self.attn
        h = a.num_heads
        w_q, w_k, w_v = a.in_proj_weight.chunk(3)
        b_q, b_k, b_v = a.in_proj_bias.chunk(3)
        B, L, D = q.shape
        qh, kh, vh = (F.linear(t, w, b).unflatten(-1, (h, D // h)).transpose(1, 2)  # (B, h, n, D / h)
                      for t, w, b in ((q, w_q, b_q), (kv, w_k, b_k), (kv, w_v, b_v)))
        mask = None if kv_pad is None else ~kv_pad[:, None, None, :]  # True: attend
        with torch.autocast(q.device.type, enabled=False):
            out = F.scaled_dot_product_attention(qh.float(), kh.float(), vh.float(), attn_mask=mask,
                                                 dropout_p=a.dropout if self.training else 0.0)
        return a.out_proj(out.transpose(1, 2).reshape(B, L, D))  # back in the autocast dtype, if any


class FeedForward(nn.Module):
    def __init__(self, dim: int, ratio: float, dropout: float = 0.0):
        super().__init__()
        hidden = int(dim * ratio)
        self.net = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, hidden), nn.GELU(), nn.Dropout(dropout), nn.Linear(hidden, dim))

    def forward(self, x):
        return x + self.net(x)


class Block(nn.Module):
    """Transformer encoder block: self-attention then FFN."""

    def __init__(self, dim, heads, ratio, dropout):
        super().__init__()
        self.attn, self.ff = Attention(dim, heads, dropout), FeedForward(dim, ratio, dropout)

    def forward(self, x):
        return self.ff(self.attn(x))


class ResMLPBlock(nn.Module):
    """MAR's diffusion-head block: LN, modulated by the condition (AdaLN), MLP, gated residual."""

    def __init__(self, width: int):
        super().__init__()
        self.norm = nn.LayerNorm(width, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(width, 3 * width))

    def forward(self, x, c):
        shift, scale, gate = self.ada(c).chunk(3, dim=-1)
        return x + gate * self.mlp(self.norm(x) * (1 + scale) + shift)


class TokenDenoiser(nn.Module):
    """Per-token diffusion head: predicts the noise of one observation token given its latent z_i.

    (..., Dt) noisy token, (...,) step, (..., D) condition -> (..., Dt).
    """

    def __init__(self, token_dim: int, cond_dim: int, width: int, depth: int):
        super().__init__()
        self.inp = nn.Linear(token_dim, width)
        self.cond = nn.Linear(cond_dim, width)
        self.t_embed = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.blocks = nn.ModuleList(ResMLPBlock(width) for _ in range(depth))
        self.out_norm = nn.LayerNorm(width, elementwise_affine=False)
        self.out = nn.Linear(width, token_dim)
        self.width = width

    def forward(self, x, t, cond):
        lead = x.shape[:-1]
        c = self.cond(cond.reshape(-1, cond.shape[-1])) + self.t_embed(timestep_embedding(t.reshape(-1), self.width))
        h = self.inp(x.reshape(-1, x.shape[-1]))
        for block in self.blocks:
            h = block(h, c)
        return self.out(self.out_norm(h)).reshape(*lead, -1)


class ChunkDenoiser(nn.Module):
    """Diffusion head for a whole action chunk: per-step conditions, temporal convolutions between steps.

    (B, H, Da) noisy chunk, (B,) step, (B, H, D) condition -> (B, H, Da).
    """

    def __init__(self, action_dim: int, cond_dim: int, width: int, depth: int):
        super().__init__()
        self.inp = nn.Linear(action_dim, width)
        self.cond = nn.Linear(cond_dim, width)
        self.t_embed = nn.Sequential(nn.Linear(width, width), nn.SiLU(), nn.Linear(width, width))
        self.mix = nn.ModuleList(nn.Conv1d(width, width, 3, padding=1) for _ in range(depth))
        self.blocks = nn.ModuleList(ResMLPBlock(width) for _ in range(depth))
        self.out_norm = nn.LayerNorm(width, elementwise_affine=False)
        self.out = nn.Linear(width, action_dim)
        self.width = width

    def forward(self, x, t, cond):
        c = self.cond(cond) + self.t_embed(timestep_embedding(t, self.width))[:, None]  # (B, H, W)
        h = self.inp(x)  # (B, H, W)
        for mix, block in zip(self.mix, self.blocks):
            h = h + _temporal_conv(h, mix)
            h = block(h, c)
        return self.out(self.out_norm(h))


def _temporal_conv(h: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    """``conv`` (kernel 3, padding 1) along the chunk's steps, as one matmul over each step's neighbours
    ``[h[t-1], h[t], h[t+1]]`` (zeros beyond the ends): (B, H, W) -> (B, H, W). The same map as
    ``conv(h.transpose(1, 2)).transpose(1, 2)`` with the same weights (so checkpoints are unchanged), in
    about 30 % less training time on a CPU, where a 1-d convolution's backward pass is slow."""
    padded = F.pad(h, (0, 0, 1, 1))  # a zero step before the first and after the last
    neighbours = torch.cat([padded[:, :-2], h, padded[:, 2:]], -1)
    w = conv.weight  # (W_out, W_in, 3): tap k reads step t + k - 1
    return F.linear(neighbours, w.permute(0, 2, 1).reshape(w.shape[0], -1), conv.bias)


class GOS(nn.Module):
    """Goal-conditioned observation synthesis: learnable intermediate-frame queries, self-attention with
    the goal latent, cross-attention to the coarse action latent, FFN. -> (B, F-1, N, D)."""

    def __init__(self, cfg: HGARConfig):
        super().__init__()
        n_future, N, D = cfg.n_future_frames, cfg.tokens_per_frame, cfg.width
        self.queries = nn.Parameter(torch.randn(n_future - 1, N, D) * 0.02)  # Q_inter
        self.self_attn = Attention(D, cfg.heads, cfg.dropout)
        self.cross_attn = Attention(D, cfg.heads, cfg.dropout, cross=True)
        self.ff = FeedForward(D, cfg.mlp_ratio, cfg.dropout)

    def forward(self, z_goal, a_coarse):
        B = z_goal.shape[0]
        q = self.queries.flatten(0, 1)[None].expand(B, -1, -1)  # (B, (F-1) N, D)
        n_q = q.shape[1]
        q = self.self_attn(torch.cat([q, z_goal], dim=1))[:, :n_q]  # [Q_inter; Z_goal] -> Q'_inter
        z = self.ff(self.cross_attn(q, a_coarse))  # (B, (F-1) N, D)
        return z.view(B, *self.queries.shape)


class IAAR(nn.Module):
    """Interaction-aware action refiner: history attention over the memory bank (keys/values), then
    cross-attention to the intermediate observation latents, FFN. -> (B, H, D)."""

    def __init__(self, cfg: HGARConfig):
        super().__init__()
        D = cfg.width
        self.his_inter = Attention(D, cfg.heads, cfg.dropout, cross=True)
        self.cross_attn = Attention(D, cfg.heads, cfg.dropout, cross=True)
        self.ff = FeedForward(D, cfg.mlp_ratio, cfg.dropout)

    def forward(self, a_coarse, z_inter, bank: MemoryBank | None):
        a = a_coarse
        if bank is not None:
            has = bank.count > 0  # an empty bank contributes nothing (and would make softmax undefined)
            if bool(has.any()):
                pad = ~bank.mask
                pad[~has] = False  # rows without entries attend to zeros; their result is discarded
                attended = self.his_inter(a, bank.entries, pad)
                a = torch.where(has[:, None, None], attended, a)
        return self.ff(self.cross_attn(a, z_inter.flatten(1, 2)))


def refiner_eps_fn(head, cond, base_head=None, base_cond=None, early_timesteps=()):
    """The action chain's noise predictor for the sampler: ``head`` on ``cond``, except at the chain's
    first timesteps (``early_timesteps``), which run the frozen pretrained refiner (``base_head`` on
    ``base_cond``) of a checkpoint whose last steps were RL fine-tuned. ``HGARModel.predict`` and DPPO's
    actor both sample through it."""
    early = {int(t) for t in early_timesteps}

    def eps_fn(x, t):
        return base_head(x, t, base_cond) if early and int(t[0]) in early else head(x, t, cond)

    return eps_fn


def step_floors(n_steps: int, min_std: float, floor_steps: int | None) -> list[float]:
    """Each denoising step's std floor: ``min_std`` on the last ``floor_steps`` (None: all), 0 before."""
    last = n_steps if floor_steps is None else min(floor_steps, n_steps)
    return [0.0] * (n_steps - last) + [min_std] * last


def chunk_encoder(cfg: HGARConfig) -> nn.Module:
    """The memory bank's encoder of one executed chunk: its Ta x Da normalised actions, flat -> (D,)."""
    D = cfg.width
    return nn.Sequential(nn.Linear(cfg.n_action_steps * cfg.action_dim, D), nn.SiLU(), nn.Linear(D, D))


class HGARModel(nn.Module):
    """Backbone, goal head, coarse head, GOS, IAAR and fine head; ``forward(batch) -> (loss, info)``.

    Batch keys (normalised): ``obs_tokens`` (B, To, N, Dt) or, with the keypoint encoder, ``obs_images``
    (B, To, cameras, crop, crop, 3) uint8 that it turns into (B, To, Nk, Dk), ``future_tokens`` (B, F, N, Dt),
    ``agent_pos`` (B, To, Dp) (pixels only), ``action`` (B, H, Da), ``action_is_pad`` (B, H),
    ``text`` (B, Dtext), ``past_action`` (B, P, Da) with ``past_action_is_pad`` (B, P) for the bank;
    with ``cfg.aux_state``, ``object_state`` (B, S) z-scored.
    """

    def __init__(self, cfg: HGARConfig, text_dim: int):
        super().__init__()
        self.cfg = cfg
        To, n_future, N, D = cfg.n_obs_steps, cfg.n_future_frames, cfg.tokens_per_frame, cfg.width
        self.obs_proj = nn.Linear(cfg.token_dim, D)
        # the keypoint encoder's past-frame tokens: their own projection and positions (the future frames'
        # VAE tokens keep obs_proj and token_pos)
        self.obs_encoder = KeypointEncoder(cfg.keypoints, cfg.crop_size) if cfg.encoder == "keypoints" else None
        self.past_proj = nn.Linear(cfg.past_token_dim, D) if self.obs_encoder is not None else None
        self.past_token_pos = nn.Parameter(torch.randn(1, cfg.past_tokens_per_frame, D) * 0.02) if self.obs_encoder is not None else None
        self.agent_proj = nn.Linear(cfg.agent_pos_dim, D) if cfg.obs_mode == "pixels" else None
        self.text_proj = nn.Linear(text_dim, D)
        self.mask_token = nn.Parameter(torch.zeros(D))
        self.frame_pos = nn.Parameter(torch.randn(To + n_future, 1, D) * 0.02)
        self.token_pos = nn.Parameter(torch.randn(1, N, D) * 0.02)
        self.type_emb = nn.Parameter(torch.randn(3, D) * 0.02)  # frame token, agent token, text token
        self.backbone = nn.ModuleList(Block(D, cfg.heads, cfg.mlp_ratio, cfg.dropout) for _ in range(cfg.depth))
        self.backbone_norm = nn.LayerNorm(D)
        # coarse action latent: H learned action queries aggregate the future latents Z
        self.action_queries = nn.Parameter(torch.randn(cfg.horizon, D) * 0.02)
        self.aggregate = Attention(D, cfg.heads, cfg.dropout, cross=True)
        self.aggregate_ff = FeedForward(D, cfg.mlp_ratio, cfg.dropout)
        self.obs_head = TokenDenoiser(cfg.token_dim, D, cfg.head_width, cfg.head_depth)  # goal and inter
        self.coarse_head = ChunkDenoiser(cfg.action_dim, D, cfg.head_width, cfg.head_depth)
        self.gos = GOS(cfg) if cfg.use_gos else None
        self.iaar = IAAR(cfg) if cfg.use_iaar else None
        self.fine_head = ChunkDenoiser(cfg.action_dim, D, cfg.head_width, cfg.head_depth) if cfg.use_iaar else None
        # after RL fine-tuning of the last denoising steps only: the pretrained refiner for the first ones
        self.base_iaar = IAAR(cfg) if cfg.frozen_refiner_steps else None
        self.base_fine_head = ChunkDenoiser(cfg.action_dim, D, cfg.head_width, cfg.head_depth) if cfg.frozen_refiner_steps else None
        # the bank holds one latent per executed chunk (H_t = [A_1, ..., A_{t-1}]): an encoding of its Ta actions
        self.chunk_encoder = chunk_encoder(cfg) if cfg.use_iaar and cfg.use_bank else None
        # training only: the objects' state read back from the coarse action latent (cfg.aux_state)
        self.aux_head = nn.Linear(D, cfg.aux_state_dim) if cfg.aux_state else None
        # The cosine schedule's last alpha-bar is ~2e-7, so the first x0 estimate divides the noise error
        # by ~5e-4: clip it to the tokens' range, or the sample blows up. Low-dim tokens are min-max
        # normalised to [-1, 1]; VAE latents have unit variance (|z| < 4 on PushT frames).
        self.obs_schedule = NoiseSchedule(cfg.diffusion_steps, clip_sample=1.0 if cfg.obs_mode == "lowdim" else 5.0)
        self.action_schedule = NoiseSchedule(cfg.diffusion_steps, clip_sample=1.0)  # actions live in [-1, 1]
        self.apply(self._init_weights)
        # zero-init: each diffusion head starts by predicting zero noise, each AdaLN block as identity
        for head in (self.obs_head, self.coarse_head, self.fine_head):
            if head is None:
                continue
            nn.init.zeros_(head.out.weight)
            nn.init.zeros_(head.out.bias)
            for block in head.blocks:
                nn.init.zeros_(block.ada[-1].weight)
                nn.init.zeros_(block.ada[-1].bias)

    @staticmethod
    def _init_weights(m):
        if isinstance(m, nn.Linear):
            nn.init.xavier_uniform_(m.weight)
            if m.bias is not None:
                nn.init.zeros_(m.bias)

    # -- the shared trunk ---------------------------------------------------------------------------------
    def past_tokens(self, batch: dict) -> torch.Tensor:
        """A training batch's past-frame tokens (B, To, Np, Dp): its VAE tokens, or its crops through the
        keypoint encoder (trained with the rest)."""
        return batch["obs_tokens"] if self.obs_encoder is None else self.obs_encoder(batch["obs_images"])

    def encode(self, obs_tokens, text, agent_pos=None, future_tokens=None, future_mask=None, hide_agent=None):
        """Backbone -> Z (B, F, N, D) and the coarse action latent A_c (B, H, D).

        ``obs_tokens`` (B, To, Np, Dp) are the past frames' (``past_tokens``). ``future_mask`` (B, N) True
        where future tokens are hidden (the same positions in every future frame); at inference no future
        tokens are given and all are hidden. ``hide_agent`` (B,) True: that row's agent_pos tokens are the
        mask token (proprio_dropout in training).
        """
        cfg = self.cfg
        B, To, Np, _ = obs_tokens.shape
        N, n_future = cfg.tokens_per_frame, cfg.n_future_frames
        proj, pos = (self.obs_proj, self.token_pos) if self.past_proj is None else (self.past_proj, self.past_token_pos)
        past = proj(obs_tokens) + self.frame_pos[:To] + pos + self.type_emb[0]  # (B, To, Np, D)
        mask_tok = self.mask_token.expand(B, n_future, N, -1)
        if future_tokens is None:
            fut = mask_tok
        else:
            fut = torch.where(future_mask[:, None, :, None], mask_tok, self.obs_proj(future_tokens))
        fut = fut + self.frame_pos[To:] + self.token_pos + self.type_emb[0]  # (B, F, N, D)
        parts = [past.flatten(1, 2), fut.flatten(1, 2)]
        if self.agent_proj is not None:
            agent = self.agent_proj(agent_pos)  # (B, To, D)
            if hide_agent is not None:
                agent = torch.where(hide_agent[:, None, None], self.mask_token.to(agent.dtype), agent)
            parts.append(agent + self.frame_pos[:To, 0] + self.type_emb[1])
        parts.append((self.text_proj(text) + self.type_emb[2])[:, None])  # (B, 1, D)
        x = torch.cat(parts, dim=1)
        for block in self.backbone:
            x = block(x)
        x = self.backbone_norm(x)
        z = x[:, To * Np : To * Np + n_future * N].reshape(B, n_future, N, -1)  # (B, F, N, D)
        a = self.aggregate(self.action_queries[None].expand(B, -1, -1), z.flatten(1, 2))
        return z, self.aggregate_ff(a)  # (B, F, N, D), (B, H, D)

    def goal_source(self, z, generator=None):
        """The latents GOS is conditioned on, by ``goal_strategy`` (the paper's Table 5): (B, M, D)."""
        strategy = self.cfg.goal_strategy
        if strategy == "goal":
            return z[:, -1]
        if strategy == "random":  # one random future frame per sample
            k = randint(z.shape[1], z.shape[0], generator).to(z.device)
            return z[torch.arange(z.shape[0], device=z.device), k]
        return z.flatten(1, 2)  # uniform: every future frame

    def refine(self, z, a_coarse, bank: MemoryBank | None, generator=None):
        """GOS then IAAR: (Z_inter or None, refined action latent (B, H, D) or None)."""
        z_inter = self.gos(self.goal_source(z, generator), a_coarse) if self.gos is not None else None
        if self.iaar is None:
            return z_inter, None
        context = z_inter if z_inter is not None else z
        return z_inter, self.iaar(a_coarse, context, bank if self.cfg.use_bank else None)

    def encode_chunks(self, actions) -> torch.Tensor:
        """Bank entries of executed chunks: (B, P, Ta, Da) normalised actions -> (B, P, D)."""
        return self.chunk_encoder(actions.flatten(-2))

    def bank_from_history(self, past_action, past_is_pad) -> MemoryBank | None:
        """A bank filled, oldest first, with the chunks executed BEFORE the window (never its own).

        ``past_action`` (B, P * Ta, Da) are the P * Ta actions before the window, padded (repeating the
        episode's first action) before the episode starts; a chunk counts if any of its actions is real.
        """
        if self.chunk_encoder is None:
            return None
        B, L, Da = past_action.shape
        Ta = self.cfg.n_action_steps
        chunks = past_action.view(B, L // Ta, Ta, Da)
        valid = (~past_is_pad).view(B, L // Ta, Ta).any(-1)  # (B, P)
        bank = MemoryBank(B, self.cfg.bank_size, self.cfg.width, self.cfg.bank_strategy, device=past_action.device)
        bank.extend(self.encode_chunks(chunks), valid)
        return bank

    # -- training -----------------------------------------------------------------------------------------
    def forward(self, batch) -> tuple[torch.Tensor, dict]:
        cfg = self.cfg
        obs, fut, action = self.past_tokens(batch), batch["future_tokens"], batch["action"]
        B, F, N, _ = fut.shape
        dev = obs.device
        ratio = torch.empty(B, 1, device=dev).uniform_(cfg.mask_ratio_min, 1.0)
        future_mask = torch.rand(B, N, device=dev) < ratio  # (B, N), shared across future frames
        future_mask[torch.arange(B), torch.randint(0, N, (B,), device=dev)] = True  # at least one per sample
        hide_agent = torch.rand(B, device=dev) < cfg.proprio_dropout if cfg.proprio_dropout > 0 and self.training else None
        z, a_coarse = self.encode(obs, batch["text"], batch.get("agent_pos"), fut, future_mask, hide_agent)
        act_weight = (~batch["action_is_pad"]).float()[..., None]  # (B, H, 1): no loss on padding

        losses = {}
        losses["goal"] = self._obs_loss(fut[:, -1], z[:, -1], future_mask)
        losses["coarse"] = self._action_loss(self.coarse_head, action, a_coarse, act_weight)
        if self.aux_head is not None and "object_state" in batch:
            pred = self.aux_head(a_coarse.mean(1)).float()
            losses["aux_state"] = cfg.aux_state * ((pred - batch["object_state"]) ** 2).mean()
        past_is_pad = batch["past_action_is_pad"]
        if cfg.bank_dropout > 0 and self.training:  # these windows see the empty bank of an episode's start
            past_is_pad = past_is_pad | (torch.rand(B, 1, device=dev) < cfg.bank_dropout)
        bank = self.bank_from_history(batch["past_action"], past_is_pad)
        z_inter, a_fine = self.refine(z, a_coarse, bank)
        if z_inter is not None:
            losses["inter"] = self._obs_loss(fut[:, :-1], z_inter, future_mask)
        if a_fine is not None:
            losses["fine"] = self._action_loss(self.fine_head, action, a_fine, act_weight)
        loss = sum(losses.values())
        return loss, {f"loss_{k}": v.detach() for k, v in losses.items()}

    def _obs_loss(self, target, cond, future_mask):
        """Denoising loss of observation tokens, on the hidden positions. target (B, ..., N, Dt)."""
        B = target.shape[0]
        t = torch.randint(0, self.cfg.diffusion_steps, (B,), device=target.device)
        t_tok = t.view(B, *([1] * (target.dim() - 2))).expand(target.shape[:-1])  # per token
        noise = torch.randn_like(target)
        noisy = self.obs_schedule.add_noise(target.flatten(0, -2), noise.flatten(0, -2), t_tok.flatten()).view_as(target)
        err = ((self.obs_head(noisy, t_tok, cond) - noise) ** 2).mean(-1)  # (B, ..., N)
        w = future_mask.view(B, *([1] * (err.dim() - 2)), -1).expand_as(err).float()
        return (err * w).sum() / w.sum()

    def fine_loss(self, action, cond, weight) -> torch.Tensor:
        """The fine head's denoising loss, as pretraining minimises it, toward ``action`` (B, H, Da) in
        [-1, 1] on its conditioning ``cond`` (B, H, D) (IAAR's refined latent), each step weighted by
        ``weight`` (B, H, 1): RL fine-tuning's distillation into the refiner (``finetune.qc``)."""
        return self._action_loss(self.fine_head, action, cond, weight)

    def _action_loss(self, head, action, cond, weight):
        t = torch.randint(0, self.cfg.diffusion_steps, (action.shape[0],), device=action.device)
        noise = torch.randn_like(action)
        noisy = self.action_schedule.add_noise(action, noise, t)
        err = (head(noisy, t, cond) - noise) ** 2  # (B, H, Da)
        return (err * weight).sum() / (weight.sum() * action.shape[-1]).clamp(min=1)

    # -- inference ----------------------------------------------------------------------------------------
    @torch.no_grad()
    def predict(self, obs_tokens, text, agent_pos=None, bank: MemoryBank | None = None, generator=None,
                with_frames: bool = False, init_noise: torch.Tensor | None = None, samples: int = 1,
                spread: float = 0.0):
        """Sample an action chunk (B, H, Da) in [-1, 1]; with ``with_frames`` also the goal and the
        intermediate frames' tokens (B, F, N, Dt); ``init_noise`` (B, H, Da) is the chain's x_T instead of
        a draw (``HGARPolicy.initial_noise``). With ``samples`` = n > 1, ``action`` is (B, n, H, Da): n
        chains from one pass of the backbone and refiner, each row's from its own generator in turn;
        ``spread`` > 0 moves each row's chains after its first by ``candidate_offsets``, so that they differ in
        where they go, not only by the chain's noise.
        ``summary`` (B, D) is the backbone's latent pooled over frames and tokens (the chunk critic's
        view of pixels). Returns a dict."""
        cfg = self.cfg
        n_steps = cfg.sample_steps
        z, a_coarse = self.encode(obs_tokens, text, agent_pos)
        z_inter, a_fine = self.refine(z, a_coarse, bank, generator)
        head, cond = (self.fine_head, a_fine) if a_fine is not None else (self.coarse_head, a_coarse)
        base = None
        if self.base_iaar is not None:  # the first steps from the frozen pretrained refiner
            base = self.base_iaar(a_coarse, z_inter if z_inter is not None else z, bank if cfg.use_bank else None)
        row_generator = generator  # one per row: the predicted frames' (one sample of them per row)
        if samples > 1:  # each row's conditioning n times, its n chains drawn one after another from its stream
            cond, base = (None if c is None else c.repeat_interleave(samples, 0) for c in (cond, base))
            if isinstance(generator, (list, tuple)):
                generator = [g for g in generator for _ in range(samples)]
            if init_noise is not None:
                raise UserError("init_noise gives one chain per row; it does not combine with samples > 1")
        early = self.action_schedule.timesteps(n_steps)[: cfg.frozen_refiner_steps]
        eps_fn = refiner_eps_fn(head, cond, self.base_fine_head, base, early)
        B = obs_tokens.shape[0]
        shape = (B * samples, cfg.horizon, cfg.action_dim)
        floors = step_floors(n_steps, cfg.sample_min_std, cfg.sample_floor_steps)
        action = self.action_schedule.sample(eps_fn, shape, n_steps, cfg.sample_eta, generator, obs_tokens.device,
                                             min_std=floors, noise_clip=cfg.sample_noise_clip, x_T=init_noise).clamp(-1, 1)
        if samples > 1:
            if spread > 0:
                offsets = candidate_offsets(B, samples, cfg.horizon, cfg.n_action_steps, cfg.action_dim, spread,
                                            generator, obs_tokens.device)
                action = (action + offsets).clamp(-1, 1)
            action = action.view(B, samples, cfg.horizon, cfg.action_dim)
        out = {"action": action, "action_latent": (a_fine if a_fine is not None else a_coarse),
               "summary": z.flatten(1, 2).mean(1)}
        if with_frames:
            # from copies of the random streams: looking at the predicted frames (videos, the prediction
            # picture) must not shift the noise of the next chunks, or recording would change the episode
            gen = _forked(row_generator)
            devices = [obs_tokens.device] if obs_tokens.device.type == "cuda" else []
            with torch.random.fork_rng(devices=devices, enabled=generator is None):
                goal = self._sample_tokens(z[:, -1:], n_steps, gen)
                inter = self._sample_tokens(z_inter if z_inter is not None else z[:, :-1], n_steps, gen)
            out["frames"] = torch.cat([inter, goal], dim=1)  # (B, F, N, Dt)
        return out

    def _sample_tokens(self, cond, n_steps, generator):
        """Tokens (B, F, N, Dt) denoised per token from their conditions (B, F, N, D)."""
        shape = (*cond.shape[:-1], self.cfg.token_dim)
        per_row = shape[1] * shape[2]
        flat_cond = cond.reshape(-1, cond.shape[-1])

        def eps_fn(x, t):  # the head works on single tokens; t is per batch row
            eps = self.obs_head(x.reshape(-1, shape[-1]), t.repeat_interleave(per_row), flat_cond)
            return eps.view(shape)

        return self.obs_schedule.sample(eps_fn, shape, n_steps, generator=generator, device=cond.device)


def candidate_offsets(rows: int, samples: int, horizon: int, ramp_steps: int, action_dim: int, spread: float,
                      generator=None, device=None) -> torch.Tensor:
    """Offsets (rows x samples, horizon, Da) for best-of-N's candidates: each candidate's direction
    d ~ N(0, spread^2 I), reached linearly over the first ``ramp_steps`` steps (the executed ones) and held
    after, so that a candidate starts where the refiner's sample starts and ends elsewhere; zero for each
    row's first candidate, the refiner's own sample. ``generator`` as in ``randn``, one per chain."""
    direction = randn((rows * samples, action_dim), generator, device) * spread
    direction.view(rows, samples, action_dim)[:, 0] = 0.0
    ramp = ((torch.arange(horizon, device=device, dtype=direction.dtype) + 1) / ramp_steps).clamp(max=1.0)
    return direction[:, None, :] * ramp[None, :, None]


def _forked(generator):
    """An independent copy of a generator (or of a per-row list of them) in its current state."""
    if generator is None:
        return None
    if isinstance(generator, (list, tuple)):
        return [_forked(g) for g in generator]
    copy = torch.Generator(generator.device)
    copy.set_state(generator.get_state())
    return copy
