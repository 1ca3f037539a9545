"""The keypoint observation encoder of pixel policies (``HGARConfig.encoder = "keypoints"``).

Each camera image goes through a small convolutional trunk (GroupNorm, as Diffusion Policy's ResNet
encoder); a 1 x 1 convolution makes K attention maps, and a spatial softmax turns each into the expected
(x, y) of its map (Levine et al. 2016's keypoints) and the trunk's features averaged under it. A keypoint's
token is ``[x, y, features]``: where something is, in the image's own coordinates, and what it is. Trained
end to end with the policy on random crops (the same crop over a window's frames); at inference the
centre crop. The future frames GOS predicts stay VAE latents (``HGARModel``), so goal synthesis is the
paper's; only the past frames' tokens come from here.

Sized for a 2-core CPU: about 7M multiply-adds per 84 x 84 crop (the trunk's total stride is 4, so a
keypoint's grid has a cell per 4 x 4 pixels and the softmax resolves positions between cells).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from hgar_env.errors import UserError

STRIDE = 4  # the trunk's total downsampling: a feature cell covers STRIDE x STRIDE pixels
WIDTH = 32  # the trunk's channels, and so each keypoint's feature size


def _conv(cin: int, cout: int, kernel: int, stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, kernel, stride, kernel // 2), nn.GroupNorm(8, cout), nn.ReLU())


class SpatialSoftmax(nn.Module):
    """(B, C, h, w) features -> (B, K, 2) expected pixel coordinates (x, y) of K softmax maps and (B, K, C)
    the features averaged under each map. A cell's coordinate is its centre in the input image's pixels,
    ``(i + 0.5) * stride``, so a feature map shifted by one cell moves every keypoint by ``stride`` pixels."""

    def __init__(self, channels: int, keypoints: int, stride: int):
        super().__init__()
        self.maps = nn.Conv2d(channels, keypoints, 1)
        self.log_temperature = nn.Parameter(torch.zeros(()))  # learned, as robomimic's
        self.stride = stride

    def forward(self, feats: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        B, C, h, w = feats.shape
        logits = self.maps(feats).flatten(2) / self.log_temperature.exp()  # (B, K, h w)
        attn = logits.float().softmax(-1).to(feats.dtype)
        ys, xs = torch.meshgrid((torch.arange(h, device=feats.device) + 0.5) * self.stride,
                                (torch.arange(w, device=feats.device) + 0.5) * self.stride, indexing="ij")
        grid = torch.stack([xs.flatten(), ys.flatten()], -1).to(attn.dtype)  # (h w, 2): x, y
        return attn @ grid, attn @ feats.flatten(2).transpose(1, 2)  # (B, K, 2), (B, K, C)


class KeypointEncoder(nn.Module):
    """Camera images -> keypoint tokens. ``forward`` takes (..., cameras, H, W, 3) uint8 (or float in
    [0, 255]) at the crop size and returns (..., cameras x keypoints, 2 + WIDTH): each keypoint's (x, y)
    scaled to [-1, 1] over the crop, then its features. One trunk for every camera; the tokens' positions
    in the sequence tell the cameras apart (``HGARModel``'s embeddings)."""

    def __init__(self, keypoints: int, crop: int):
        super().__init__()
        self.keypoints, self.crop = keypoints, crop
        self.trunk = nn.Sequential(_conv(3, 16, 3, 2), _conv(16, WIDTH, 3, 2), _conv(WIDTH, WIDTH, 3, 1))
        self.softmax = SpatialSoftmax(WIDTH, keypoints, STRIDE)

    @property
    def token_dim(self) -> int:
        return 2 + WIDTH

    def pixel_keypoints(self, images: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(N, H, W, 3) images -> (N, K, 2) keypoints in pixels of the image and (N, K, WIDTH) features."""
        x = images.permute(0, 3, 1, 2).float() / 127.5 - 1.0
        return self.softmax(self.trunk(x))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        lead, (H, W) = images.shape[:-4], images.shape[-3:-1]
        if (H, W) != (self.crop, self.crop):
            raise UserError(f"the keypoint encoder takes {self.crop} x {self.crop} crops, got {H} x {W} images")
        n_cameras = images.shape[-4]
        xy, feats = self.pixel_keypoints(images.reshape(-1, H, W, 3))
        xy = xy / self.crop * 2.0 - 1.0  # over the crop: -1 at its left/top edge, +1 at its right/bottom
        tokens = torch.cat([xy, feats.to(xy.dtype)], -1)  # (N, K, 2 + WIDTH)
        return tokens.reshape(*lead, n_cameras * self.keypoints, self.token_dim)


def crop_offsets(rng: np.random.Generator, n: int, size: int, crop: int) -> np.ndarray:
    """(n, 2) random top-left corners (y, x) of ``crop`` x ``crop`` windows in ``size`` x ``size`` images."""
    return rng.integers(0, size - crop + 1, (n, 2))


def center_offset(size: int, crop: int) -> int:
    return (size - crop) // 2


def crop_windows(images: np.ndarray, offsets: np.ndarray, crop: int) -> np.ndarray:
    """One camera's (B, To, H, W, 3) window images and (B, 2) corners (y, x) -> (B, To, crop, crop, 3): each
    window cropped at its own corner, the same over its frames (a crop that moved between the frames of
    one observation would read as motion)."""
    rows = offsets[:, 0, None] + np.arange(crop)  # (B, crop)
    cols = offsets[:, 1, None] + np.arange(crop)
    b, t = np.arange(len(images))[:, None, None, None], np.arange(images.shape[1])[None, :, None, None]
    return images[b, t, rows[:, None, :, None], cols[:, None, None, :]]


def center_crop(images: torch.Tensor, crop: int) -> torch.Tensor:
    """(..., H, W, 3) -> (..., crop, crop, 3), the centre window (the evaluation view of random crops)."""
    H, W = images.shape[-3:-1]
    top, left = center_offset(H, crop), center_offset(W, crop)
    return images[..., top : top + crop, left : left + crop, :]
