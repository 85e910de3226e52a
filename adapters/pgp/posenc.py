"""Sinusoidal 1-D positional encoding with the buffer layout PGP's checkpoints carry.

The official aggregator uses ``positional_encodings.PositionalEncoding1D`` (version 5.0.0), which
registers one buffer, ``inv_freq`` ``[ceil(C/2)]``, and encodes position ``p`` as
``[sin(p * inv_freq), cos(p * inv_freq)]`` (all sines first, then all cosines, truncated to ``C``
channels). This module computes the same values without that dependency, and registers the same
buffer so that ``aggregator.pos_enc.inv_freq`` loads strictly.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor, nn


class SinusoidalEncoding1D(nn.Module):
    def __init__(self, channels: int) -> None:
        super().__init__()
        self.channels = channels
        even = 2 * math.ceil(channels / 2)
        inv_freq = 1.0 / (10000 ** (torch.arange(0, even, 2).float() / even))
        self.register_buffer("inv_freq", inv_freq)

    def forward(self, x: Tensor) -> Tensor:
        """``x`` ``[B,L,C]`` (only its shape, dtype and device are used) -> encoding ``[B,L,C]``."""
        if x.dim() != 3:
            raise ValueError(f"SinusoidalEncoding1D: expected a [B,L,C] tensor, got shape "
                             f"{list(x.shape)}")
        B, L, C = x.shape
        pos = torch.arange(L, device=x.device, dtype=self.inv_freq.dtype)
        angles = torch.outer(pos, self.inv_freq)                   # [L,C/2]
        enc = torch.cat((angles.sin(), angles.cos()), dim=-1)[:, :C].to(x.dtype)
        return enc.unsqueeze(0).expand(B, L, C)
