"""Normalisation fitted from dataset statistics, kept outside the network and saved as its own file.

Each key maps its values to [-1, 1] per dimension with the dataset's min and max (diffusion_policy's
convention); dimensions that never vary map to 0.
"""

from __future__ import annotations

import os

import numpy as np
import torch

from hgar_env.errors import UserError


class Normalizer:
    def __init__(self, stats: dict[str, tuple[torch.Tensor, torch.Tensor]]):
        self.stats = {k: (lo.float(), hi.float()) for k, (lo, hi) in stats.items()}

    @classmethod
    def fit(cls, arrays: dict[str, np.ndarray]) -> "Normalizer":
        stats = {}
        for key, a in arrays.items():
            flat = torch.as_tensor(np.asarray(a, dtype=np.float64)).reshape(len(a), -1)
            if not torch.isfinite(flat).all():
                raise UserError(f"normaliser: {key} holds NaN or inf")
            stats[key] = (flat.min(0).values, flat.max(0).values)
        return cls(stats)

    def _bounds(self, key: str, x: torch.Tensor):
        if key not in self.stats:
            raise KeyError(f"normaliser has no statistics for {key!r}; it has {sorted(self.stats)}")
        lo, hi = (s.to(device=x.device, dtype=x.dtype) for s in self.stats[key])
        if x.shape[-1] != lo.numel():
            raise UserError(f"{key}: last dimension {x.shape[-1]} does not match the normaliser's {lo.numel()}")
        return lo, hi - lo

    def normalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        """(..., d) raw values -> (..., d) in [-1, 1] over the fitted range."""
        lo, span = self._bounds(key, x)
        return torch.where(span > 1e-6, 2 * (x - lo) / span.clamp(min=1e-6) - 1, torch.zeros_like(x))

    def unnormalize(self, key: str, x: torch.Tensor) -> torch.Tensor:
        lo, span = self._bounds(key, x)
        return (x + 1) / 2 * span + lo

    def dim(self, key: str) -> int:
        return self.stats[key][0].numel()

    def save(self, path: str | os.PathLike) -> None:
        from safetensors.torch import save_file

        tensors = {f"{k}.{which}": v.contiguous() for k, (lo, hi) in self.stats.items() for which, v in (("min", lo), ("max", hi))}
        save_file(tensors, str(path), metadata={"type": "hgar-normalizer", "version": "1"})

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Normalizer":
        from safetensors import safe_open

        try:
            with safe_open(str(path), framework="pt") as f:
                meta = f.metadata() or {}
                if meta.get("type") != "hgar-normalizer":
                    raise UserError(f"{path}: not an hgar normaliser file")
                tensors = {k: f.get_tensor(k) for k in f.keys()}
        except ValueError:
            raise
        except Exception as err:
            raise UserError(f"{path}: unreadable normaliser file ({err})") from err
        keys = {k.rsplit(".", 1)[0] for k in tensors}
        return cls({k: (tensors[f"{k}.min"], tensors[f"{k}.max"]) for k in keys})
