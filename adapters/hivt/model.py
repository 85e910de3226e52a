"""A pure-PyTorch HiVT (Zhou et al., CVPR 2022) with the official module tree.

``HiVT(config)`` has the same submodule and parameter names and shapes as the official
``HiVT`` LightningModule (ZikangZhou/HiVT), so an official state dict loads with
``strict=True``; no torch_geometric and no Lightning. Message passing runs on edge lists with
``index_add_`` and a scatter softmax, all historical steps at once.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Any

from torch import Tensor, nn

from trnet.adapters.hivt.decoder import MLPDecoder
from trnet.adapters.hivt.global_interactor import GlobalInteractor
from trnet.adapters.hivt.graph import rotation_matrices
from trnet.adapters.hivt.inputs import read_inputs
from trnet.adapters.hivt.local_encoder import LocalEncoder


@dataclass(frozen=True)
class HiVTConfig:
    """The official hyperparameters (defaults: HiVT-64). ``parallel`` only changes how the
    official code schedules its loop; it has no effect here and is kept for round trips."""

    historical_steps: int = 20
    future_steps: int = 30
    num_modes: int = 6
    rotate: bool = True
    node_dim: int = 2
    edge_dim: int = 2
    embed_dim: int = 64
    num_heads: int = 8
    dropout: float = 0.1
    num_temporal_layers: int = 4
    num_global_layers: int = 3
    local_radius: float = 50.0
    parallel: bool = False

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HiVTConfig:
        """Pick the known keys (an official ``hyper_parameters`` dict has many more)."""
        defaults = cls()
        kw = {}
        for f in dataclasses.fields(cls):
            if f.name in d and d[f.name] is not None:
                kind = type(getattr(defaults, f.name))
                kw[f.name] = kind(d[f.name])
        return cls(**kw)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


class HiVT(nn.Module):
    """HiVT. ``forward(data) -> (y_hat [M,N,H,4], pi [N,M])``.

    ``data`` is a mapping (or any object with attribute / item access, such as a PyG
    ``TemporalData``) with the official field names; see :mod:`trnet.adapters.hivt.inputs`.
    ``y_hat`` holds each agent's future positions relative to its position at the current step,
    in its own frame (rotated by ``-rotate_angles``; x forward), and Laplace scales. The input
    is never modified.
    """

    def __init__(self, config: HiVTConfig | None = None, **overrides: Any) -> None:
        super().__init__()
        cfg = dataclasses.replace(config or HiVTConfig(), **overrides)
        self.config = cfg
        self.historical_steps = cfg.historical_steps
        self.future_steps = cfg.future_steps
        self.num_modes = cfg.num_modes
        self.rotate = cfg.rotate
        self.local_encoder = LocalEncoder(cfg.historical_steps, cfg.node_dim, cfg.edge_dim,
                                          cfg.embed_dim, cfg.num_heads, cfg.dropout,
                                          cfg.num_temporal_layers, cfg.local_radius)
        self.global_interactor = GlobalInteractor(cfg.historical_steps, cfg.embed_dim,
                                                  cfg.edge_dim, cfg.num_modes, cfg.num_heads,
                                                  cfg.num_global_layers, cfg.dropout, cfg.rotate)
        self.decoder = MLPDecoder(cfg.embed_dim, cfg.embed_dim, cfg.future_steps, cfg.num_modes,
                                  uncertain=True)

    def forward(self, data: Any) -> tuple[Tensor, Tensor]:
        inp = read_inputs(data, self.historical_steps)
        rot = rotation_matrices(inp["rotate_angles"]) if self.rotate else None
        local_embed = self.local_encoder(inp, rot)
        global_embed = self.global_interactor(inp, local_embed, rot)
        return self.decoder(local_embed, global_embed)

    def extra_repr(self) -> str:
        c = self.config
        return f"embed_dim={c.embed_dim}, num_modes={c.num_modes}, future_steps={c.future_steps}"
