"""What RL fine-tuning adds to a policy on top of its frozen refiner: a chunk residual and a chunk critic.

A checkpoint whose config has ``residual_scale > 0`` corrects each sampled chunk's executed actions by a
small learned residual (normalised units, at most ``residual_scale`` per element; its last layer starts
at zero, so an untrained one changes nothing: ResFiT's residual, Ankile et al. 2025, over a whole chunk).
One whose config has ``select_samples = N > 1`` samples N chunks from its refiner for each call (one
backbone pass, the N chains batched), corrects each, and executes the one its critic rates highest (the
ensemble's mean, less ``select_pessimism`` times its members' spread): Q-chunking's best-of-N actor (Li et al. 2025), with RLPD's critic (an ensemble with
LayerNorm; Ball et al. 2023). Both are trained off-policy by ``hgar finetune --algo qc`` (``finetune.qc``)
and are parts of the policy like any head, so ``hgar eval``, SB3 and torchrl run them as any policy.

Inputs, both computed from what the policy itself sees:

    features  (B, F)         low-dim: the normalised observation history (To x d), clipped at +-5;
                             pixels: the backbone's pooled latent (D) and the normalised agent_pos (To x Dp)
    chunk     (B, Ta x Da)   the executed actions, normalised to [-1, 1] as the policy predicts them
"""

from __future__ import annotations

import math

import torch
import torch.nn as nn
import torch.nn.functional as F

FEATURE_CLIP = 5.0  # normalised observations lie in [-1, 1] on the demonstrations' range


def feature_dim(cfg) -> int:
    """F, the width of ``features`` for a policy of ``cfg``."""
    if cfg.obs_mode == "lowdim":
        return cfg.n_obs_steps * cfg.lowdim_dim
    return cfg.width + cfg.n_obs_steps * cfg.agent_pos_dim


def features(cfg, tokens: torch.Tensor, agent_pos: torch.Tensor | None, summary: torch.Tensor) -> torch.Tensor:
    """The critic's view of an observation (the module docstring): ``tokens`` (B, To, N, Dt) and
    ``agent_pos`` (B, To, Dp) as ``HGARPolicy.observation_inputs`` gives them, ``summary`` (B, D) the
    backbone's pooled latent (``HGARModel.predict``'s ``summary``)."""
    if cfg.obs_mode == "lowdim":
        return tokens.flatten(1).float().clamp(-FEATURE_CLIP, FEATURE_CLIP)
    return torch.cat([summary.float(), agent_pos.flatten(1).float().clamp(-FEATURE_CLIP, FEATURE_CLIP)], dim=-1)


class EnsembleLinear(nn.Module):
    """E independent linear layers applied in one batched matmul: (E, B, i) -> (E, B, o)."""

    def __init__(self, members: int, inputs: int, outputs: int):
        super().__init__()
        bound = 1 / math.sqrt(inputs)  # nn.Linear's default initialisation, per member
        self.weight = nn.Parameter(torch.empty(members, inputs, outputs).uniform_(-bound, bound))
        self.bias = nn.Parameter(torch.empty(members, 1, outputs).uniform_(-bound, bound))

    def forward(self, x: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        w, b = (self.weight, self.bias) if members is None else (self.weight[members], self.bias[members])
        return torch.baddbmm(b, x, w)


class ChunkCritic(nn.Module):
    """An ensemble of ``members`` Q networks, each an MLP of two hidden layers of ``width`` with LayerNorm
    and ReLU, over [features, chunk]."""

    def __init__(self, feature_dim: int, chunk_dim: int, members: int = 10, width: int = 256):
        super().__init__()
        self.members, self.feature_dim, self.chunk_dim = members, feature_dim, chunk_dim
        self.layers = nn.ModuleList([EnsembleLinear(members, feature_dim + chunk_dim, width),
                                     EnsembleLinear(members, width, width), EnsembleLinear(members, width, 1)])
        self.norms = nn.ParameterList([nn.Parameter(torch.ones(members, 1, width)) for _ in range(2)])
        self.shifts = nn.ParameterList([nn.Parameter(torch.zeros(members, 1, width)) for _ in range(2)])

    def forward(self, feats: torch.Tensor, chunk: torch.Tensor, members: torch.Tensor | None = None) -> torch.Tensor:
        """Q of each (features, chunk) pair: feats (..., F), chunk (..., C) -> (E, ...) (E: ``members``'
        count when given, else all)."""
        lead = chunk.shape[:-1]
        x = torch.cat([feats.expand(*lead, feats.shape[-1]), chunk], dim=-1).reshape(1, -1, self.feature_dim + self.chunk_dim)
        E = self.members if members is None else len(members)
        h = x.float().expand(E, -1, -1)
        for k, layer in enumerate(self.layers[:-1]):
            g, s = (self.norms[k], self.shifts[k]) if members is None else (self.norms[k][members], self.shifts[k][members])
            z = layer(h, members)
            h = F.relu(F.layer_norm(z, z.shape[-1:]) * g + s)
        return self.layers[-1](h, members).reshape(E, *lead)

    @torch.no_grad()
    def select(self, feats: torch.Tensor, candidates: torch.Tensor, pessimism: float = 0.0) -> torch.Tensor:
        """The index (B,) of the candidate chunk (B, N, C) rated highest at ``feats`` (B, F): the members'
        mean Q, less ``pessimism`` times their standard deviation (a lower confidence bound: where the
        members disagree, on chunks unlike those they were trained on, a high mean is more often an error,
        and the more candidates, the more such errors the maximum finds)."""
        q = self(feats[:, None], candidates)
        score = q.mean(0)
        if pessimism and self.members > 1:
            score = score - pessimism * q.std(0)
        return score.argmax(-1)


class ChunkResidual(nn.Module):
    """A deterministic correction of a sampled chunk: (features (..., F), chunk (..., C)) -> the chunk plus
    at most ``scale`` per element, clipped to [-1, 1]; ``noise`` (an std, in units of ``scale``) perturbs
    the residual before its bound, for exploration. Zero at initialisation."""

    def __init__(self, feature_dim: int, chunk_dim: int, scale: float, width: int = 256):
        super().__init__()
        self.scale = float(scale)
        self.net = nn.Sequential(nn.Linear(feature_dim + chunk_dim, width), nn.LayerNorm(width), nn.ReLU(),
                                 nn.Linear(width, width), nn.LayerNorm(width), nn.ReLU(), nn.Linear(width, chunk_dim))
        nn.init.zeros_(self.net[-1].weight)
        nn.init.zeros_(self.net[-1].bias)

    def forward(self, feats: torch.Tensor, chunk: torch.Tensor, noise: float = 0.0, noise_clip: float | None = None):
        x = torch.cat([feats.expand(*chunk.shape[:-1], feats.shape[-1]), chunk], dim=-1).float()
        r = torch.tanh(self.net(x))
        if noise:
            eps = torch.randn_like(r) * noise
            r = (r + (eps.clamp(-noise_clip, noise_clip) if noise_clip is not None else eps)).clamp(-1, 1)
        return (chunk + self.scale * r).clamp(-1, 1)
