"""HiVT's local encoder: agent-agent attention per step, a temporal transformer, agent-lane
attention. Names and shapes follow the official ``models/local_encoder.py`` state dict.

Shapes: ``N`` agents, ``T`` historical steps, ``D`` channels, ``L`` lane vectors, ``E`` edges.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from trnet.adapters.hivt.attention import GatedAttentionBlock
from trnet.adapters.hivt.embedding import (
    MultipleInputEmbedding,
    SingleInputEmbedding,
    attention_init_,
    init_hivt_weights,
    token,
)
from trnet.adapters.hivt.graph import pair_mask, rotate


class DistanceDropEdge:
    """Keep the edges whose relative vector is shorter than ``max_distance`` (no parameters)."""

    def __init__(self, max_distance: float | None) -> None:
        self.max_distance = max_distance

    def keep(self, vectors: Tensor) -> Tensor:
        """``[E,...,2]`` -> bool ``[E,...]``."""
        if self.max_distance is None:
            return torch.ones(vectors.shape[:-1], dtype=torch.bool, device=vectors.device)
        return torch.linalg.vector_norm(vectors, dim=-1) < self.max_distance


class AAEncoder(GatedAttentionBlock):
    """Agent-agent attention at every historical step, all steps at once.

    At step ``t`` agent ``i`` attends to every agent ``j`` observed at ``t`` (with ``i``) closer
    than the local radius; inputs are rotated into ``i``'s frame.
    """

    def __init__(self, historical_steps: int, node_dim: int, edge_dim: int, embed_dim: int,
                 num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.historical_steps = historical_steps
        self.center_embed = SingleInputEmbedding(node_dim, embed_dim)
        self.nbr_embed = MultipleInputEmbedding([node_dim, edge_dim], embed_dim)
        self.lin_q = nn.Linear(embed_dim, embed_dim)
        self.lin_k = nn.Linear(embed_dim, embed_dim)
        self.lin_v = nn.Linear(embed_dim, embed_dim)
        self.apply(init_hivt_weights)
        self.bos_token = token(historical_steps, embed_dim)

    def forward(self, x: Tensor, positions: Tensor, valid: Tensor, bos_mask: Tensor,
                edge_index: Tensor, keep_edge: DistanceDropEdge,
                rotate_mat: Tensor | None) -> Tensor:
        """``x`` ``[N,T,2]`` displacements, ``positions`` ``[N,T,2]``, ``valid`` / ``bos_mask``
        ``[N,T]``, ``edge_index`` ``[2,E]``, ``rotate_mat`` ``[N,2,2]`` -> ``[T,N,D]``."""
        N, T, _ = x.shape
        # centre embeddings of every (t, i), in i's frame
        x_own = x if rotate_mat is None else torch.einsum("ntc,ncd->ntd", x, rotate_mat)
        center = self.center_embed(x_own).transpose(0, 1)  # [T,N,D]
        center = torch.where(bos_mask.t().unsqueeze(-1), self.bos_token.unsqueeze(1), center)
        # edges (e, t): both ends observed at t and closer than the radius
        src, dst = edge_index
        rel = positions.index_select(0, src) - positions.index_select(0, dst)  # [E,T,2]
        keep = pair_mask(valid, edge_index) & keep_edge.keep(rel)  # [E,T]
        t_idx, e_idx = keep.t().nonzero(as_tuple=True)
        j, i = src[e_idx], dst[e_idx]
        x_j, rel_ij = x[j, t_idx], rel[e_idx, t_idx]
        if rotate_mat is not None:
            r_i = rotate_mat[i]
            x_j, rel_ij = rotate(x_j, r_i), rotate(rel_ij, r_i)

        def key_value(sl: slice) -> tuple[Tensor, Tensor]:
            nbr = self.nbr_embed([x_j[sl], rel_ij[sl]])
            return self.heads(self.lin_k(nbr)), self.heads(self.lin_v(nbr))

        target = t_idx * N + i  # flat (t, i)
        flat = center.reshape(T * N, -1)
        h = self.norm1(flat)
        messages = self.aggregate_chunked(self.heads(self.lin_q(h)), target, key_value, T * N)
        out = self.finish(flat, self.gated_update(messages, h))
        return out.view(T, N, -1)


class TemporalSelfAttention(nn.Module):
    """Multi-head self-attention with ``nn.MultiheadAttention``'s parameter names
    (``in_proj_weight`` ``[3D,D]``, ``in_proj_bias``, ``out_proj``), sequence-first."""

    def __init__(self, embed_dim: int, num_heads: int, dropout: float) -> None:
        super().__init__()
        self.embed_dim, self.num_heads, self.dropout = embed_dim, num_heads, dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * embed_dim, embed_dim))
        self.in_proj_bias = nn.Parameter(torch.empty(3 * embed_dim))
        self.out_proj = nn.Linear(embed_dim, embed_dim)
        attention_init_(self.in_proj_weight, self.in_proj_bias, embed_dim)
        init_hivt_weights(self.out_proj)

    def forward(self, x: Tensor, attn_mask: Tensor | None, last_only: bool = False) -> Tensor:
        """``x`` ``[S,N,D]``, additive ``attn_mask`` ``[S,S]`` -> ``[S,N,D]`` (``[1,N,D]`` for
        the last query alone when ``last_only``)."""
        S, N, D = x.shape
        H = self.num_heads
        qkv = F.linear(x, self.in_proj_weight, self.in_proj_bias)
        q, k, v = qkv.view(S, N, 3, H, D // H).permute(2, 1, 3, 0, 4)  # [N,H,S,d] each
        if last_only:
            q = q[:, :, -1:]
            attn_mask = None if attn_mask is None else attn_mask[-1:]
        # explicit matmuls: with S=21 and D/H=8 they beat the fused CPU kernels
        scores = torch.matmul(q * (D // H) ** -0.5, k.transpose(-1, -2))  # [N,H,S_q,S]
        if attn_mask is not None:
            scores = scores + attn_mask
        weights = F.dropout(torch.softmax(scores, dim=-1), self.dropout, self.training)
        out = torch.matmul(weights, v)  # [N,H,S_q,d]
        out = out.permute(2, 0, 1, 3).reshape(out.shape[2], N, D)
        return self.out_proj(out)


class TemporalEncoderLayer(nn.Module):
    """A pre-norm transformer layer (``self_attn``, ``linear1/2``, ``norm1/2``)."""

    def __init__(self, embed_dim: int, num_heads: int = 8, dropout: float = 0.1) -> None:
        super().__init__()
        self.self_attn = TemporalSelfAttention(embed_dim, num_heads, dropout)
        self.linear1 = nn.Linear(embed_dim, embed_dim * 4)
        self.dropout = nn.Dropout(dropout)
        self.linear2 = nn.Linear(embed_dim * 4, embed_dim)
        self.norm1 = nn.LayerNorm(embed_dim)
        self.norm2 = nn.LayerNorm(embed_dim)
        self.dropout1 = nn.Dropout(dropout)
        self.dropout2 = nn.Dropout(dropout)

    def forward(self, x: Tensor, attn_mask: Tensor | None, last_only: bool = False) -> Tensor:
        """``[S,N,D] -> [S,N,D]``, or ``[1,N,D]`` (the last position) when ``last_only``."""
        attended = self.dropout1(self.self_attn(self.norm1(x), attn_mask, last_only))
        x = (x[-1:] if last_only else x) + attended
        ff = self.linear2(self.dropout(F.relu(self.linear1(self.norm2(x)))))
        return x + self.dropout2(ff)


class TransformerStack(nn.Module):
    """``layers`` then a final ``norm``, as in ``nn.TransformerEncoder``'s state dict."""

    def __init__(self, layer_args: tuple[int, int, float], num_layers: int) -> None:
        super().__init__()
        self.layers = nn.ModuleList(TemporalEncoderLayer(*layer_args) for _ in range(num_layers))
        self.norm = nn.LayerNorm(layer_args[0])

    def forward_last(self, x: Tensor, attn_mask: Tensor) -> Tensor:
        """``[S,N,D]`` -> the normalised last position ``[N,D]``. The last layer is evaluated for
        the last query only, which is all that the output depends on."""
        for layer in self.layers[:-1]:
            x = layer(x, attn_mask)
        x = self.layers[-1](x, attn_mask, last_only=True)
        return self.norm(x[-1])


class TemporalEncoder(nn.Module):
    """Per agent, a causal transformer over its ``T`` step embeddings plus a trailing class
    token; the class token's output is the agent's embedding."""

    def __init__(self, historical_steps: int, embed_dim: int, num_heads: int = 8,
                 num_layers: int = 4, dropout: float = 0.1) -> None:
        super().__init__()
        self.transformer_encoder = TransformerStack((embed_dim, num_heads, dropout), num_layers)
        self.transformer_encoder.apply(init_hivt_weights)
        for layer in self.transformer_encoder.layers:
            attention_init_(layer.self_attn.in_proj_weight, layer.self_attn.in_proj_bias,
                            embed_dim)
        self.padding_token = token(historical_steps, 1, embed_dim)
        self.cls_token = token(1, 1, embed_dim)
        self.pos_embed = token(historical_steps + 1, 1, embed_dim)
        self.register_buffer("attn_mask", causal_mask(historical_steps + 1))

    def forward(self, x: Tensor, padding_mask: Tensor) -> Tensor:
        """``x`` ``[T,N,D]``, ``padding_mask`` ``[N,T]`` -> ``[N,D]``."""
        x = torch.where(padding_mask.t().unsqueeze(-1), self.padding_token, x)
        x = torch.cat((x, self.cls_token.expand(-1, x.shape[1], -1)), dim=0) + self.pos_embed
        return self.transformer_encoder.forward_last(x, self.attn_mask)


def causal_mask(size: int) -> Tensor:
    """``[S,S]`` additive mask: 0 where ``key <= query``, ``-inf`` above the diagonal."""
    upper = torch.triu(torch.ones(size, size, dtype=torch.bool), diagonal=1)
    return torch.zeros(size, size).masked_fill(upper, float("-inf"))


class ALEncoder(GatedAttentionBlock):
    """Agent-lane attention: each agent attends to the lane vectors near it (at the current
    step), rotated into its frame, with the lanes' categorical attributes."""

    def __init__(self, node_dim: int, edge_dim: int, embed_dim: int, num_heads: int = 8,
                 dropout: float = 0.1) -> None:
        super().__init__(embed_dim, num_heads, dropout)
        self.lane_embed = MultipleInputEmbedding([node_dim, edge_dim], embed_dim)
        self.lin_q = nn.Linear(embed_dim, embed_dim)
        self.lin_k = nn.Linear(embed_dim, embed_dim)
        self.lin_v = nn.Linear(embed_dim, embed_dim)
        self.apply(init_hivt_weights)
        self.is_intersection_embed = token(2, embed_dim)
        self.turn_direction_embed = token(3, embed_dim)
        self.traffic_control_embed = token(2, embed_dim)

    def forward(self, lane_vectors: Tensor, actors: Tensor, edge_index: Tensor,
                edge_attr: Tensor, is_intersections: Tensor, turn_directions: Tensor,
                traffic_controls: Tensor, rotate_mat: Tensor | None) -> Tensor:
        """``lane_vectors`` ``[L,2]``, ``actors`` ``[N,D]``, ``edge_index`` ``[2,E]`` (lane,
        actor), ``edge_attr`` ``[E,2]`` lane start minus actor position, attributes ``[L]``
        -> ``[N,D]``."""
        lane, actor = edge_index
        x_j = lane_vectors.index_select(0, lane)
        if rotate_mat is not None:
            r_i = rotate_mat.index_select(0, actor)
            x_j, edge_attr = rotate(x_j, r_i), rotate(edge_attr, r_i)
        attrs = (is_intersections.long()[lane], turn_directions.long()[lane],
                 traffic_controls.long()[lane])

        def key_value(sl: slice) -> tuple[Tensor, Tensor]:
            categorical = [self.is_intersection_embed[attrs[0][sl]],
                           self.turn_direction_embed[attrs[1][sl]],
                           self.traffic_control_embed[attrs[2][sl]]]
            nbr = self.lane_embed([x_j[sl], edge_attr[sl]], categorical)
            return self.heads(self.lin_k(nbr)), self.heads(self.lin_v(nbr))

        h = self.norm1(actors)
        messages = self.aggregate_chunked(self.heads(self.lin_q(h)), actor, key_value,
                                          actors.shape[0])
        return self.finish(actors, self.gated_update(messages, h))


class LocalEncoder(nn.Module):
    """``aa_encoder`` -> ``temporal_encoder`` -> ``al_encoder``: ``[N,D]`` local embeddings."""

    def __init__(self, historical_steps: int, node_dim: int, edge_dim: int, embed_dim: int,
                 num_heads: int = 8, dropout: float = 0.1, num_temporal_layers: int = 4,
                 local_radius: float = 50) -> None:
        super().__init__()
        self.historical_steps = historical_steps
        self.drop_edge = DistanceDropEdge(local_radius)
        self.aa_encoder = AAEncoder(historical_steps, node_dim, edge_dim, embed_dim, num_heads,
                                    dropout)
        self.temporal_encoder = TemporalEncoder(historical_steps, embed_dim, num_heads,
                                                num_temporal_layers, dropout)
        self.al_encoder = ALEncoder(node_dim, edge_dim, embed_dim, num_heads, dropout)

    def forward(self, inp: dict, rotate_mat: Tensor | None) -> Tensor:
        """``inp``: checked HiVT fields (see :func:`trnet.adapters.hivt.inputs.read_inputs`)."""
        T = self.historical_steps
        padding = inp["padding_mask"][:, :T]
        out = self.aa_encoder(inp["x"], inp["positions"][:, :T], ~padding, inp["bos_mask"],
                              inp["edge_index"], self.drop_edge, rotate_mat)
        out = self.temporal_encoder(out, padding)
        keep = self.drop_edge.keep(inp["lane_actor_vectors"])
        return self.al_encoder(inp["lane_vectors"], out, inp["lane_actor_index"][:, keep],
                               inp["lane_actor_vectors"][keep], inp["is_intersections"],
                               inp["turn_directions"], inp["traffic_controls"], rotate_mat)
