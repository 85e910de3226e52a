"""The gated graph attention shared by HiVT's three message-passing blocks.

Every block does, for a target node ``i`` with incoming edges ``j -> i``:
``alpha = softmax_j(q_i . k_ij / sqrt(d))``, ``m_i = sum_j alpha v_ij``, then a gated update
``m_i + sigmoid(W_ih m_i + W_hh h_i) * (W_self h_i - m_i)``, an output projection and a residual,
followed by a residual MLP. ``h_i`` is the LayerNorm-ed (``norm1``) target embedding.

Edges are processed in chunks of :data:`EDGE_CHUNK` for the per-edge MLPs: the chunk's
intermediates stay in cache, which makes the memory-bound edge work about 1.5x faster on CPU.
Chunking changes no result beyond float rounding.
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from torch import Tensor, nn

from trnet.adapters.hivt.graph import scatter_sum, segment_softmax

EDGE_CHUNK = 8192
KeyValueFn = Callable[[slice], tuple[Tensor, Tensor]]


class GatedAttentionBlock(nn.Module):
    """Holds the layers common to the three blocks (names as in the official state dict):
    ``lin_self``, ``attn_drop``, ``lin_ih``, ``lin_hh``, ``out_proj``, ``proj_drop``, ``norm1``,
    ``norm2`` and ``mlp``. Subclasses add their query/key/value projections."""

    def __init__(self, embed_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        if embed_dim % num_heads:
            raise ValueError(f"embed_dim: expected a multiple of num_heads={num_heads}, "
                             f"got {embed_dim}")
        self.embed_dim = embed_dim
        self.num_heads = num_heads
        self.head_dim = embed_dim // num_heads
        D = embed_dim
        self.lin_self = nn.Linear(D, D)
        self.attn_drop = nn.Dropout(dropout)
        self.lin_ih = nn.Linear(D, D)
        self.lin_hh = nn.Linear(D, D)
        self.out_proj = nn.Linear(D, D)
        self.proj_drop = nn.Dropout(dropout)
        self.norm1 = nn.LayerNorm(D)
        self.norm2 = nn.LayerNorm(D)
        self.mlp = nn.Sequential(
            nn.Linear(D, D * 4), nn.ReLU(inplace=True), nn.Dropout(dropout),
            nn.Linear(D * 4, D), nn.Dropout(dropout))

    def heads(self, t: Tensor) -> Tensor:
        """``[E,D] -> [E,H,D/H]``."""
        return t.view(-1, self.num_heads, self.head_dim)

    def aggregate(self, query: Tensor, key: Tensor, value: Tensor, target: Tensor,
                  num_nodes: int) -> Tensor:
        """Per-edge ``query``, ``key``, ``value`` ``[E,H,d]`` and each edge's ``target`` ``[E]``
        -> the attention-weighted sum of values per target ``[num_nodes, D]`` (zero for a
        node with no incoming edge)."""
        alpha = (query * key).sum(-1) / self.head_dim ** 0.5
        alpha = self.attn_drop(segment_softmax(alpha, target, num_nodes))
        out = scatter_sum(value * alpha.unsqueeze(-1), target, num_nodes)
        return out.view(num_nodes, self.embed_dim)

    def aggregate_chunked(self, query: Tensor, target: Tensor, key_value: KeyValueFn,
                          num_nodes: int) -> Tensor:
        """Like :meth:`aggregate`, with the per-edge keys and values made chunk by chunk.

        Args:
            query: ``[num_nodes,H,d]`` one query per target node.
            target: ``[E]`` each edge's target node.
            key_value: ``key_value(slice)`` -> keys and values ``[c,H,d]`` of those edges.
        """
        E = target.shape[0]
        H, d = self.num_heads, self.head_dim
        chunk = max(1, int(getattr(self, "edge_chunk", EDGE_CHUNK)))
        slices = [slice(s, min(s + chunk, E)) for s in range(0, E, chunk)]
        logits, values = [], []
        for sl in slices:
            k, v = key_value(sl)
            q = query.index_select(0, target[sl])
            logits.append(torch.einsum("ehd,ehd->eh", q, k) / d ** 0.5)
            values.append(v)
        out = query.new_zeros(num_nodes, H, d)
        if not slices:
            return out.view(num_nodes, self.embed_dim)
        alpha = self.attn_drop(segment_softmax(torch.cat(logits), target, num_nodes))
        for sl, v in zip(slices, values):
            out.index_add_(0, target[sl], v * alpha[sl].unsqueeze(-1))
        return out.view(num_nodes, self.embed_dim)

    def gated_update(self, messages: Tensor, center: Tensor) -> Tensor:
        """``messages`` ``[N,D]`` and the normalised ``center`` ``[N,D]`` -> ``[N,D]``, before the
        output projection."""
        gate = torch.sigmoid(self.lin_ih(messages) + self.lin_hh(center))
        return messages + gate * (self.lin_self(center) - messages)

    def finish(self, x: Tensor, updated: Tensor) -> Tensor:
        """Residual attention output then the residual MLP: ``[N,D] -> [N,D]``."""
        x = x + self.proj_drop(self.out_proj(updated))
        return x + self.mlp(self.norm2(x))
