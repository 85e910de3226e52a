"""HiVT's global interactor: attention between agents at the current step, with relative
position and heading embeddings, then a projection to one embedding per mode. Names follow the
official ``models/global_interactor.py``."""

from __future__ import annotations

import torch
from torch import Tensor, nn

from trnet.adapters.hivt.attention import GatedAttentionBlock
from trnet.adapters.hivt.embedding import (
    MultipleInputEmbedding,
    SingleInputEmbedding,
    init_hivt_weights,
)
from trnet.adapters.hivt.graph import pair_mask, rotate


class GlobalInteractorLayer(GatedAttentionBlock):
    """Node attention whose keys and values add an edge embedding: ``k = W_k x_j + W_ke e_ij``."""

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        D = embed_dim
        self.lin_q_node = nn.Linear(D, D)
        self.lin_k_node = nn.Linear(D, D)
        self.lin_k_edge = nn.Linear(D, D)
        self.lin_v_node = nn.Linear(D, D)
        self.lin_v_edge = nn.Linear(D, D)

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
        """``x`` ``[N,D]``, ``edge_index`` ``[2,E]``, ``edge_attr`` ``[E,D]`` -> ``[N,D]``."""
        src, dst = edge_index
        h = self.norm1(x)
        q = self.heads(self.lin_q_node(h)).index_select(0, dst)
        k = self.heads(self.lin_k_node(h)).index_select(0, src)
        k = k + self.heads(self.lin_k_edge(edge_attr))
        v = self.heads(self.lin_v_node(h)).index_select(0, src)
        v = v + self.heads(self.lin_v_edge(edge_attr))
        messages = self.aggregate(q, k, v, dst, x.shape[0])
        return self.finish(x, self.gated_update(messages, h))


class GlobalInteractor(nn.Module):
    """``[N,D]`` local embeddings -> ``[M,N,D]`` per-mode global embeddings."""

    def __init__(self, historical_steps: int, embed_dim: int, edge_dim: int, num_modes: int = 6,
                 num_heads: int = 8, num_layers: int = 3, dropout: float = 0.1,
                 rotate: bool = True) -> None:
        super().__init__()
        self.historical_steps = historical_steps
        self.embed_dim = embed_dim
        self.num_modes = num_modes
        if rotate:
            self.rel_embed: nn.Module = MultipleInputEmbedding([edge_dim, edge_dim], embed_dim)
        else:
            self.rel_embed = SingleInputEmbedding(edge_dim, embed_dim)
        self.global_interactor_layers = nn.ModuleList(
            GlobalInteractorLayer(embed_dim, num_heads, dropout) for _ in range(num_layers))
        self.norm = nn.LayerNorm(embed_dim)
        self.multihead_proj = nn.Linear(embed_dim, num_modes * embed_dim)
        self.apply(init_hivt_weights)

    def forward(self, inp: dict, local_embed: Tensor, rotate_mat: Tensor | None) -> Tensor:
        now = self.historical_steps - 1
        edge_index = inp["edge_index"]
        edge_index = edge_index[:, pair_mask(~inp["padding_mask"][:, now], edge_index)]
        src, dst = edge_index
        pos = inp["positions"][:, now]
        rel_pos = pos.index_select(0, src) - pos.index_select(0, dst)
        if rotate_mat is None:
            rel_embed = self.rel_embed(rel_pos)
        else:
            rel_pos = rotate(rel_pos, rotate_mat.index_select(0, dst))
            angles = inp["rotate_angles"]
            rel_theta = angles.index_select(0, src) - angles.index_select(0, dst)
            rel_dir = torch.stack((torch.cos(rel_theta), torch.sin(rel_theta)), dim=-1)
            rel_embed = self.rel_embed([rel_pos, rel_dir])
        x = local_embed
        for layer in self.global_interactor_layers:
            x = layer(x, edge_index, rel_embed)
        x = self.multihead_proj(self.norm(x)).view(-1, self.num_modes, self.embed_dim)
        return x.transpose(0, 1)  # [M,N,D]
