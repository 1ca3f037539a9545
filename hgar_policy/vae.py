"""Image tokenisers: a small KL-VAE trained on the demonstration frames (the first stage of pretraining),
or a pretrained diffusers ``AutoencoderKL`` from a local directory.

Frames are (B, 3, H, W) floats in [-1, 1]; latents are (B, C, H/8, W/8). ``latent_scale`` rescales the
latents to unit variance (fitted on the training frames, as Stable Diffusion's scaling factor).
"""

from __future__ import annotations

from pathlib import Path

import torch
import torch.nn as nn
import torch.nn.functional as F

from hgar_env.errors import MissingInputError


class ResBlock(nn.Module):
    def __init__(self, ch: int):
        super().__init__()
        self.net = nn.Sequential(nn.GroupNorm(8, ch), nn.SiLU(), nn.Conv2d(ch, ch, 3, padding=1),
                                 nn.GroupNorm(8, ch), nn.SiLU(), nn.Conv2d(ch, ch, 3, padding=1))

    def forward(self, x):
        return x + self.net(x)


class SmallKLVAE(nn.Module):
    """Three stride-2 stages (x8 down) to ``latent_channels`` channels. Residual blocks run only below
    full resolution, which keeps it trainable on a CPU in minutes."""

    def __init__(self, latent_channels: int = 4, channels: tuple[int, int, int] = (32, 64, 64)):
        super().__init__()
        c1, c2, c3 = channels
        self.encoder = nn.Sequential(
            nn.Conv2d(3, c1, 4, stride=2, padding=1), ResBlock(c1),  # H/2
            nn.Conv2d(c1, c2, 4, stride=2, padding=1), ResBlock(c2),  # H/4
            nn.Conv2d(c2, c3, 4, stride=2, padding=1), ResBlock(c3),  # H/8
            nn.GroupNorm(8, c3), nn.SiLU(), nn.Conv2d(c3, 2 * latent_channels, 3, padding=1),
        )
        self.decoder = nn.Sequential(
            nn.Conv2d(latent_channels, c3, 3, padding=1), ResBlock(c3),
            nn.ConvTranspose2d(c3, c2, 4, stride=2, padding=1), ResBlock(c2),  # H/4
            nn.ConvTranspose2d(c2, c1, 4, stride=2, padding=1), ResBlock(c1),  # H/2
            nn.GroupNorm(8, c1), nn.SiLU(), nn.ConvTranspose2d(c1, 3, 4, stride=2, padding=1),  # H
        )
        self.latent_channels = latent_channels
        self.register_buffer("latent_scale", torch.ones(()))

    def encode_dist(self, x):
        mean, logvar = self.encoder(x).chunk(2, dim=1)
        return mean, logvar.clamp(-30.0, 20.0)

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        """Scaled latent means: (B, 3, H, W) in [-1, 1] -> (B, C, H/8, W/8)."""
        return self.encode_dist(x)[0] * self.latent_scale

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.decoder(z / self.latent_scale)

    def loss(self, x: torch.Tensor, kl_weight: float = 1e-6) -> tuple[torch.Tensor, dict]:
        mean, logvar = (v.float() for v in self.encode_dist(x))  # the loss in float32 under autocast too
        z = mean + torch.randn_like(mean) * (0.5 * logvar).exp()
        recon = self.decoder(z).float()
        rec = F.mse_loss(recon, x)
        kl = 0.5 * (mean**2 + logvar.exp() - 1 - logvar).mean()
        return rec + kl_weight * kl, {"rec": rec.detach(), "kl": kl.detach()}


class DiffusersVAE(nn.Module):
    """A diffusers ``AutoencoderKL`` with ``SmallKLVAE``'s interface (scaled latent means; decode), frozen.

    Built from ``directory`` (weights included) when new, or from ``config`` (the architecture saved in
    the policy's config; the weights then come from the policy's checkpoint), so a checkpoint that uses
    one does not depend on the directory any more."""

    def __init__(self, directory: str | None = None, config: dict | None = None):
        super().__init__()
        try:
            from diffusers import AutoencoderKL
        except ImportError as err:
            raise ImportError('a diffusers VAE needs diffusers: pip install "hgar[diffusers]"') from err
        if config is not None:
            self.vae = AutoencoderKL.from_config(config)
        else:
            if directory is None or not (Path(directory) / "config.json").exists():
                raise MissingInputError(f"no diffusers AutoencoderKL at {directory} (missing config.json)")
            self.vae = AutoencoderKL.from_pretrained(directory, local_files_only=True)
        self.vae.eval().requires_grad_(False)
        self.latent_channels = self.vae.config.latent_channels
        self.downsample = 2 ** (len(self.vae.config.block_out_channels) - 1)
        self.scaling = float(self.vae.config.scaling_factor)

    def config(self) -> dict:
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in dict(self.vae.config).items() if not k.startswith("_")}

    def encode(self, x: torch.Tensor) -> torch.Tensor:
        return self.vae.encode(x).latent_dist.mean * self.scaling

    def decode(self, z: torch.Tensor) -> torch.Tensor:
        return self.vae.decode(z / self.scaling).sample


def make_vae(cfg) -> nn.Module | None:
    """The image tokeniser a config names: ``own`` (``SmallKLVAE``) or ``diffusers:<dir>``."""
    if cfg.obs_mode != "pixels":
        return None
    if cfg.vae == "own":
        return SmallKLVAE(cfg.latent_channels)
    return DiffusersVAE(cfg.vae.partition(":")[2], cfg.extra.get("vae_config"))


def images_to_tensor(images) -> torch.Tensor:
    """(..., H, W, 3) uint8 -> (..., 3, H, W) float in [-1, 1]."""
    x = torch.as_tensor(images).float() / 127.5 - 1.0
    return x.movedim(-1, -3)


def tensor_to_images(x: torch.Tensor) -> torch.Tensor:
    """(..., 3, H, W) in [-1, 1] -> (..., H, W, 3) uint8."""
    return ((x.clamp(-1, 1) + 1) * 127.5).round().to(torch.uint8).movedim(-3, -1)


def patchify(latents: torch.Tensor, p: int) -> torch.Tensor:
    """(B, C, h, w) -> (B, (h/p)(w/p), C p p) tokens, row-major."""
    B, C, h, w = latents.shape
    x = latents.view(B, C, h // p, p, w // p, p).permute(0, 2, 4, 1, 3, 5)
    return x.reshape(B, (h // p) * (w // p), C * p * p)


def unpatchify(tokens: torch.Tensor, p: int, C: int) -> torch.Tensor:
    """Inverse of ``patchify``: (B, N, C p p) -> (B, C, h, w) for a square grid."""
    B, N, _ = tokens.shape
    g = int(round(N**0.5))
    x = tokens.view(B, g, g, C, p, p).permute(0, 3, 1, 4, 2, 5)
    return x.reshape(B, C, g * p, g * p)
