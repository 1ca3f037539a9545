"""Noise schedule and samplers (DDPM training, DDIM / DDPM sampling), apart from any network.

Shapes: ``x`` is any (B, ...) tensor; ``t`` is (B,) long diffusion steps in [0, K). The networks
predict the noise ``eps``. ``step`` returns the Gaussian of one reverse step, so that RL fine-tuning can
score a sampled chain exactly (``log_prob``).
"""

from __future__ import annotations

import math

import torch

from hgar_env.errors import UserError


class NoiseSchedule:
    """A discrete diffusion of ``train_steps`` (K) steps with the squared-cosine beta schedule."""

    def __init__(self, train_steps: int = 100, clip_sample: float | None = None):
        if train_steps < 2:
            raise UserError(f"train_steps must be at least 2, got {train_steps}")
        self.train_steps = train_steps
        self.clip_sample = clip_sample
        # Nichol & Dhariwal's cosine schedule, betas capped at 0.999
        s = 0.008
        f = lambda i: math.cos((i / train_steps + s) / (1 + s) * math.pi / 2) ** 2  # noqa: E731
        betas = torch.tensor([min(1 - f(i + 1) / f(i), 0.999) for i in range(train_steps)], dtype=torch.float64)
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0)  # (K,) float64

    def _abar(self, t: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """alpha-bar at steps ``t`` (-1 means no noise), shaped to broadcast against ``like``."""
        abar = torch.where(t >= 0, self.alphas_cumprod.to(t.device)[t.clamp(min=0)], torch.ones((), dtype=torch.float64, device=t.device))
        return abar.to(like.dtype).view(-1, *([1] * (like.dim() - 1)))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
        """q(x_t | x_0): sqrt(abar) x0 + sqrt(1 - abar) noise."""
        abar = self._abar(t, x0)
        return abar.sqrt() * x0 + (1 - abar).sqrt() * noise

    def timesteps(self, n_steps: int) -> list[int]:
        """``n_steps`` steps from K-1 down to 0, evenly spaced (DDIM respacing)."""
        if not 1 <= n_steps <= self.train_steps:
            raise UserError(f"sampling steps must lie in [1, {self.train_steps}], got {n_steps}")
        return [int(round(x)) for x in torch.linspace(self.train_steps - 1, 0, n_steps).tolist()]

    def step(self, eps: torch.Tensor, x_t: torch.Tensor, t: int, t_prev: int, eta: float) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and std of x_{t_prev} given x_t and the predicted noise (DDIM; eta = 1 with t_prev = t - 1
        is DDPM). ``t_prev = -1`` is the last step, to x_0; its std is 0."""
        B = x_t.shape[0]
        abar_t = self._abar(torch.full((B,), t, dtype=torch.long, device=x_t.device), x_t)
        abar_p = self._abar(torch.full((B,), t_prev, dtype=torch.long, device=x_t.device), x_t)
        x0 = (x_t - (1 - abar_t).sqrt() * eps) / abar_t.sqrt()
        if self.clip_sample is not None:
            x0 = x0.clamp(-self.clip_sample, self.clip_sample)
            eps = (x_t - abar_t.sqrt() * x0) / (1 - abar_t).sqrt()
        sigma = eta * ((1 - abar_p) / (1 - abar_t) * (1 - abar_t / abar_p)).clamp(min=0).sqrt()
        mean = abar_p.sqrt() * x0 + (1 - abar_p - sigma**2).clamp(min=0).sqrt() * eps
        return mean, sigma.expand_as(mean)

    @torch.no_grad()
    def sample(self, eps_fn, shape, n_steps: int, eta: float = 0.0, generator=None, device=None,
               dtype=torch.float32, min_std: float | list[float] = 0.0, noise_clip: float | None = None,
               return_chain: bool = False, x_T: torch.Tensor | None = None):
        """x_0 from pure noise with ``n_steps`` respaced steps; ``eps_fn(x_t, t_tensor) -> eps``.

        ``generator``: None (torch's global RNG), one ``torch.Generator``, or one per batch row, so that a
        row's sample does not depend on the rows beside it (evaluation with any number of envs).
        ``min_std`` floors each step's std (DPPO's exploration floor; it makes the last step stochastic
        too; a list gives one floor per step) and ``noise_clip`` clips the standard-normal noise (0: no
        noise, the chain of step means). A step whose std is 0 everywhere draws no noise. With
        ``return_chain``, returns (x_0, the chain (B, n_steps + 1, ...) from x_T to x_0, each step's
        Gaussian (mean, std floored)): each chain entry was drawn from the Gaussian of the step before it,
        which is what RL fine-tuning scores (``finetune.dppo``). ``x_T`` gives the initial noise instead of
        drawing it (``HGARPolicy.initial_noise``)."""
        if x_T is not None and tuple(x_T.shape) != tuple(shape):
            raise UserError(f"x_T has shape {tuple(x_T.shape)}, the sample {tuple(shape)}")
        x = randn(shape, generator, device, dtype) if x_T is None else x_T.to(device=device, dtype=dtype)
        chain, gaussians = [x], []
        steps = self.timesteps(n_steps)
        floors = list(min_std) if isinstance(min_std, (list, tuple)) else [min_std] * n_steps
        if len(floors) != n_steps:
            raise UserError(f"min_std gives {len(floors)} floors for {n_steps} steps")
        for t, t_prev, floor in zip(steps, steps[1:] + [-1], floors):
            eps = eps_fn(x, torch.full((shape[0],), t, dtype=torch.long, device=x.device))
            mean, std = self.step(eps, x, t, t_prev, eta)
            std = std.clamp(min=floor)
            if float(std.max()) > 0 and noise_clip != 0:  # noise_clip 0: the chain of step means
                noise = randn(shape, generator, device, dtype)
                x = mean + std * (noise.clamp(-noise_clip, noise_clip) if noise_clip is not None else noise)
            else:
                x = mean
            chain.append(x)
            gaussians.append((mean, std))
        return (x, torch.stack(chain, dim=1), gaussians) if return_chain else x


def randn(shape, generator=None, device=None, dtype=torch.float32) -> torch.Tensor:
    """Standard normal noise; ``generator`` is None, a ``torch.Generator`` or a sequence of them, one per
    row of ``shape[0]`` (each row then drawn from its own)."""
    if generator is None or isinstance(generator, torch.Generator):
        return torch.randn(shape, generator=generator, device=device, dtype=dtype)
    if len(generator) != shape[0]:
        raise UserError(f"{len(generator)} generators for {shape[0]} rows")
    return torch.stack([torch.randn(tuple(shape[1:]), generator=g, device=device, dtype=dtype) for g in generator])


def log_prob_elements(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Elementwise log N(x; mean, std^2), the shape of ``x``."""
    return -((x - mean) ** 2) / (2 * std**2) - std.log() - 0.5 * math.log(2 * math.pi)


def log_prob(x: torch.Tensor, mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """Log-density of ``x`` under N(mean, std^2), summed over all but the batch dimension: (B,)."""
    return log_prob_elements(x, mean, std).flatten(1).sum(1)


def randint(high: int, rows: int, generator=None) -> torch.Tensor:
    """(rows,) integers in [0, high), on the CPU; ``generator`` as in ``randn``."""
    if generator is None:
        return torch.randint(0, high, (rows,))
    if isinstance(generator, torch.Generator):
        return torch.randint(0, high, (rows,), generator=generator, device=generator.device).cpu()
    if len(generator) != rows:
        raise UserError(f"{len(generator)} generators for {rows} rows")
    return torch.cat([torch.randint(0, high, (1,), generator=g, device=g.device).cpu() for g in generator])
