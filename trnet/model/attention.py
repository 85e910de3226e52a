"""The attention blocks of a refinement stage: HiVT's gated cross-attention, TQSA (a proposal
attends to the map points in its tube) and PIA (a proposal attends to the neighbours' proposals
grouped with it)."""

from __future__ import annotations

import torch
from einops import rearrange
from torch import Tensor, nn

from trnet.config import TRNetConfig
from trnet.model import neighbours as dense
from trnet.model.masks import edge_attention


def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU(inplace=True),
                         nn.Linear(d_hidden, d_out))


class GatedCrossAttention(nn.Module):
    """Cross-attention with HiVT's gate (Eq. 1-7): :meth:`forward_dense` over masked slots
    (TRNet's TQSA and PIA), :meth:`forward` over an edge list of keys (the bundled baseline first
    stage and SmartRefine).

    ``lambda = sigmoid(f W_input + A W_hidden)``, ``t = lambda * f W_gate + (1 - lambda) * A``,
    then an output projection with dropout and a residual, and a pre-norm FFN with residual.
    """

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.norm_q = nn.LayerNorm(d)
        self.lin_q = nn.Linear(d, d)
        self.lin_input = nn.Linear(d, d)
        self.lin_hidden = nn.Linear(d, d)
        self.lin_gate = nn.Linear(d, d)
        self.out_proj = nn.Linear(d, d)
        self.norm_ff = nn.LayerNorm(d)
        self.ff = nn.Sequential(nn.Linear(d, 4 * d), nn.ReLU(inplace=True), nn.Dropout(dropout),
                                nn.Linear(4 * d, d))
        self.drop1 = nn.Dropout(dropout)
        self.drop2 = nn.Dropout(dropout)

    def forward(self, x: Tensor, k: Tensor, v: Tensor, query_index: Tensor) -> Tensor:
        """``x [Q,d]`` queries; ``k, v [E,d]`` per edge; ``query_index [E]`` -> ``[Q,d]``."""
        h = self.heads
        f = self.norm_q(x)
        q = rearrange(self.lin_q(f)[query_index], "e (h c) -> e h c", h=h)
        attn, _ = edge_attention(q, rearrange(k, "e (h c) -> e h c", h=h),
                                 rearrange(v, "e (h c) -> e h c", h=h), query_index, x.shape[0])
        return self._update(x, f, rearrange(attn, "q h c -> q (h c)"))

    def forward_dense(self, x: Tensor, parts: list[tuple[nn.Linear, nn.Linear, Tensor]],
                      mask: Tensor) -> Tensor:
        """``x [T*M,d]`` queries, ``M`` per row; keys/values ``sum_i lin_k(u_i)``/``sum_i
        lin_v(u_i)`` of ``u_i [T,P,d_i]`` or ``[T,M,P,d_i]`` over the slots ``mask [T,M,P]``
        (:func:`trnet.model.neighbours.dense_attention`) -> ``[T*M,d]``."""
        f = self.norm_q(x)
        q = rearrange(self.lin_q(f), "(t m) (h c) -> t m h c", m=mask.shape[1], h=self.heads)
        attn = dense.dense_attention(q, parts, mask)
        return self._update(x, f, rearrange(attn, "t m h c -> (t m) (h c)"))

    def _update(self, x: Tensor, f: Tensor, attn: Tensor) -> Tensor:
        gate = torch.sigmoid(self.lin_input(f) + self.lin_hidden(attn))
        upd = gate * self.lin_gate(f) + (1 - gate) * attn
        x = x + self.drop1(self.out_proj(upd))
        return x + self.drop2(self.ff(self.norm_ff(x)))


class TubeQuerySceneAttention(nn.Module):
    """TQSA: each proposal attends to the map points inside its tube."""

    def __init__(self, cfg: TRNetConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.point_proj = nn.Linear(2, d)  # psi_l = linear_proj(xi_l), in the target's frame
        self.type_embed = nn.Embedding(cfg.num_point_types, d)
        self.norm_kv = nn.LayerNorm(d)
        self.lin_k = nn.Linear(d, d)
        self.lin_v = nn.Linear(d, d)
        self.edge_features = cfg.tube_edge_features
        if self.edge_features:  # offset of the point from the query's nearest waypoint
            self.edge_k = nn.Linear(3, d, bias=False)
            self.edge_v = nn.Linear(3, d, bias=False)
        self.attn = GatedCrossAttention(d, cfg.num_heads, cfg.dropout)

    def forward(self, x: Tensor, pos: Tensor, types: Tensor, offset: Tensor | None,
                mask: Tensor, slot: Tensor | None = None) -> Tensor:
        """``x [T*M,d]``; each target's ``P`` candidate points: ``pos [T,P,2]`` in its frame,
        ``types [T,P]``. Per mode, over ``S`` slots: ``mask [T,M,S]`` (its tube points) and
        ``offset [T,M,S,3]``; the slots are the ``P`` candidates themselves (``slot`` None) or
        the mode's own ``slot [T,M,K]`` into them."""
        psi = self.norm_kv(dense.small_linear(self.point_proj, pos) + self.type_embed(types))
        if slot is not None:  # [T,P,d] -> the mode's slots [T,M,K,d]
            T, M, K = slot.shape
            psi = torch.gather(psi, 1, slot.reshape(T, M * K, 1).expand(-1, -1, psi.shape[-1]))
            psi = psi.reshape(T, M, K, psi.shape[-1])
        parts = [(self.lin_k, self.lin_v, psi)]
        if self.edge_features and offset is not None:
            parts.append((self.edge_k, self.edge_v, offset))
        return self.attn.forward_dense(x, parts, mask)


# Waypoints of a neighbour's proposal that PIA's keys carry (evenly spaced, ending at the last).
NEIGHBOUR_SAMPLES = 6


class ProposalInteractionAttention(nn.Module):
    """PIA: each proposal attends to the neighbours' proposals grouped with it. A key is the
    neighbour proposal's feature plus an embedding of its :data:`NEIGHBOUR_SAMPLES` waypoints and
    heading in the target's frame (an agent-centric feature, as HiVT's, says nothing about where
    the neighbour is)."""

    def __init__(self, cfg: TRNetConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.rel_embed = mlp(2 * NEIGHBOUR_SAMPLES + 2, d, d)
        self.norm_kv = nn.LayerNorm(d)
        self.lin_k = nn.Linear(d, d)
        self.lin_v = nn.Linear(d, d)
        self.attn = GatedCrossAttention(d, cfg.num_heads, cfg.dropout)

    def forward(self, x: Tensor, key_feat: Tensor, rel: Tensor, mask: Tensor) -> Tensor:
        """``x [T*M,d]``; each target's ``Q`` candidate neighbour proposals: ``key_feat
        [T,Q,d]``, ``rel [T,Q,2S+2]`` (both shared by the target's ``M`` modes); ``mask
        [T,M,Q]``, the candidates each mode attends to."""
        kv = self.norm_kv(key_feat + self.rel_embed(rel))  # [T,Q,d]
        return self.attn.forward_dense(x, [(self.lin_k, self.lin_v, kv)], mask)
