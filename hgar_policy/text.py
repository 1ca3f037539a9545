"""Instruction encoders. The default needs no download: a learned embedding per known instruction."""

from __future__ import annotations

import torch
import torch.nn as nn


class LearnedInstructions(nn.Module):
    """One learned vector per instruction seen in training; an unseen one gets the 'unknown' vector."""

    def __init__(self, instructions: tuple[str, ...], dim: int = 64):
        super().__init__()
        self.index = {s: i + 1 for i, s in enumerate(instructions)}
        self.embedding = nn.Embedding(len(instructions) + 1, dim)
        self.dim = dim

    def forward(self, texts: list[str]) -> torch.Tensor:
        ids = torch.tensor([self.index.get(t, 0) for t in texts], device=self.embedding.weight.device)
        return self.embedding(ids)  # (B, dim)


def make_text_encoder(spec: str, instructions: tuple[str, ...]) -> nn.Module:
    if spec == "learned":
        return LearnedInstructions(instructions)
    raise ValueError(f"text encoder {spec!r} is not available; valid: learned")
