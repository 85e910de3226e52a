"""HiVT's small embedding MLPs and its weight initialisation.

The layer layout (``nn.Sequential`` indices) is fixed by the official state dict, so that a
checkpoint's keys such as ``center_embed.embed.3.weight`` land on the same layers here.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn


def init_hivt_weights(module: nn.Module) -> None:
    """The official initialisation: Xavier-uniform linears with zero bias, unit LayerNorms and
    uniform attention input projections. Learned tokens are initialised where they are made."""
    if isinstance(module, nn.Linear):
        nn.init.xavier_uniform_(module.weight)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.LayerNorm):
        nn.init.ones_(module.weight)
        nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)


def token(*shape: int) -> nn.Parameter:
    """A learned token, initialised like HiVT's: normal with std 0.02."""
    return nn.Parameter(torch.randn(*shape) * 0.02)


class SingleInputEmbedding(nn.Module):
    """``[..., C_in] -> [..., D]``: three linears with LayerNorms (official ``embed.0..7``)."""

    def __init__(self, in_channel: int, out_channel: int) -> None:
        super().__init__()
        self.embed = nn.Sequential(
            nn.Linear(in_channel, out_channel), nn.LayerNorm(out_channel), nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel), nn.LayerNorm(out_channel), nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel), nn.LayerNorm(out_channel))
        self.apply(init_hivt_weights)

    def forward(self, x: Tensor) -> Tensor:
        return self.embed(x)


class MultipleInputEmbedding(nn.Module):
    """Embed several continuous inputs separately, sum them with optional categorical embeddings,
    then mix: ``sum_i f_i(x_i) + sum_j c_j -> aggr_embed``.

    Inputs ``[..., C_i]`` (one per ``in_channels`` entry) and categorical ``[..., D]``; output
    ``[..., D]``. The caller's lists are not modified.
    """

    def __init__(self, in_channels: Sequence[int], out_channel: int) -> None:
        super().__init__()
        self.module_list = nn.ModuleList(
            nn.Sequential(nn.Linear(c, out_channel), nn.LayerNorm(out_channel),
                          nn.ReLU(inplace=True), nn.Linear(out_channel, out_channel))
            for c in in_channels)
        self.aggr_embed = nn.Sequential(
            nn.LayerNorm(out_channel), nn.ReLU(inplace=True),
            nn.Linear(out_channel, out_channel), nn.LayerNorm(out_channel))
        self.apply(init_hivt_weights)

    def forward(self, continuous: Sequence[Tensor],
                categorical: Sequence[Tensor] | None = None) -> Tensor:
        if len(continuous) != len(self.module_list):
            raise ValueError(f"MultipleInputEmbedding: expected {len(self.module_list)} "
                             f"continuous inputs, got {len(continuous)}")
        out = _sum([f(x) for f, x in zip(self.module_list, continuous)])
        if categorical:
            out = out + _sum(list(categorical))
        return self.aggr_embed(out)


def _sum(items: list[Tensor]) -> Tensor:
    out = items[0]
    for t in items[1:]:
        out = out + t
    return out


def attention_init_(in_proj_weight: Tensor, in_proj_bias: Tensor, embed_dim: int) -> None:
    """HiVT's init for a packed ``[3D, D]`` attention input projection."""
    bound = math.sqrt(6.0 / (embed_dim + embed_dim))
    nn.init.uniform_(in_proj_weight, -bound, bound)
    nn.init.zeros_(in_proj_bias)
