"""HiVT's MLP decoder: per-mode Laplace trajectories and mode logits. Names follow the official
``MLPDecoder``; ``aggr_embed``'s output ``[M,N,D]`` is the per-mode feature TRNet refines."""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from trnet.adapters.hivt.embedding import init_hivt_weights


class MLPDecoder(nn.Module):
    def __init__(self, local_channels: int, global_channels: int, future_steps: int,
                 num_modes: int, uncertain: bool = True, min_scale: float = 1e-3) -> None:
        super().__init__()
        self.input_size = global_channels
        self.hidden_size = hidden = local_channels
        self.future_steps = future_steps
        self.num_modes = num_modes
        self.uncertain = uncertain
        self.min_scale = min_scale
        both = global_channels + local_channels
        self.aggr_embed = nn.Sequential(nn.Linear(both, hidden), nn.LayerNorm(hidden),
                                        nn.ReLU(inplace=True))
        self.loc = _head(hidden, future_steps * 2)
        if uncertain:
            self.scale = _head(hidden, future_steps * 2)
        self.pi = nn.Sequential(
            nn.Linear(both, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
            nn.Linear(hidden, 1))
        self.apply(init_hivt_weights)

    def forward(self, local_embed: Tensor, global_embed: Tensor) -> tuple[Tensor, Tensor]:
        """``local_embed`` ``[N,D]``, ``global_embed`` ``[M,N,D]`` -> ``y_hat`` ``[M,N,H,4]``
        (x, y, scale_x, scale_y; ``[M,N,H,2]`` when not ``uncertain``) and ``pi`` ``[N,M]``."""
        M, H = self.num_modes, self.future_steps
        local = local_embed.expand(M, *local_embed.shape)
        pi = self.pi(torch.cat((local, global_embed), dim=-1)).squeeze(-1).t()
        out = self.aggr_embed(torch.cat((global_embed, local), dim=-1))
        loc = self.loc(out).view(M, -1, H, 2)
        if not self.uncertain:
            return loc, pi
        scale = F.elu(self.scale(out)).view(M, -1, H, 2) + 1.0 + self.min_scale
        return torch.cat((loc, scale), dim=-1), pi


def _head(hidden: int, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(hidden, hidden), nn.LayerNorm(hidden), nn.ReLU(inplace=True),
                         nn.Linear(hidden, out))
