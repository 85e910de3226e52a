"""TRNet: the trajectory refinement network of R-Pred (Sec. 4.2).

Data flow for the ``T`` target agents of a batch (each in its own frame: origin at its current
position, +x along its heading)::

    features [T,M,D] --proj--> x [T,M,d]  (+ embedding of the proposal in the target's frame)
    TQSA:  x attends to the map points in each proposal's tube     -> t [T,M,d]
    PIA:   x attends to neighbours' proposals grouped with it       -> p [T,M,d]
    head:  j = [t, p] -> per-mode Laplace (loc, scale) [T,M,F,2]x2, and logits over M from
           the concatenation of all M joint features ("concat") or each mode's own with an
           order-free summary ("per_mode"); with identity_init both are corrections that start
           at zero, so a fresh head returns its input
    cascade: num_stages such passes, each around the previous pass's output (detached)

Non-target agents pass through unchanged (their proposals are copied into :class:`Refined`).
Because every target works in its own frame and the masks depend only on distances, refinement is
equivariant to rotating and translating the whole scene.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as Fn
from einops import rearrange
from torch import Tensor, nn

from trnet import dense
from trnet.checkpoint import WEIGHTS_NAME, load_strict, read_head, save_head
from trnet.config import TRNetConfig
from trnet.ops import _tube_mask_grouped, edge_attention, group_mask_targets
from trnet.types import Proposals, Refined, SceneContext


# --------------------------------------------------------------------------------------------
# Frames
# --------------------------------------------------------------------------------------------
def rotation(headings: Tensor) -> Tensor:
    """``[...]`` radians -> ``[...,2,2]`` matrix whose columns are the agent's axes (forward,
    left). ``local = (p - origin) @ R`` and ``p = local @ R.mT + origin``."""
    c, s = headings.cos(), headings.sin()
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def to_local(p: Tensor, origin: Tensor, rot: Tensor) -> Tensor:
    """``p [T,...,2]`` scene frame -> target frame, with ``origin [T,2]``, ``rot [T,2,2]``."""
    extra = p.dim() - 2
    o = origin.reshape(origin.shape[0], *([1] * extra), 2)
    return torch.einsum("t...i,tij->t...j", p - o, rot)


def to_scene(p: Tensor, origin: Tensor, rot: Tensor) -> Tensor:
    extra = p.dim() - 2
    o = origin.reshape(origin.shape[0], *([1] * extra), 2)
    return torch.einsum("t...j,tij->t...i", p, rot) + o


# --------------------------------------------------------------------------------------------
# Building blocks
# --------------------------------------------------------------------------------------------
def mlp(d_in: int, d_hidden: int, d_out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, d_hidden), nn.LayerNorm(d_hidden), nn.ReLU(inplace=True),
                         nn.Linear(d_hidden, d_out))


class GatedCrossAttention(nn.Module):
    """Cross-attention from queries to an edge list of keys, with HiVT's gate (Eq. 1-7).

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
        (:func:`trnet.dense.dense_attention`) -> ``[T*M,d]``."""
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

    def forward(self, x: Tensor, pair_pos: Tensor, pair_type: Tensor, edge_pair: Tensor,
                edge_query: Tensor, edge_offset: Tensor | None) -> Tensor:
        """``x [Q,d]``; ``pair_pos [P,2]``/``pair_type [P]`` the (target, point) pairs in any tube
        of their target, in its frame; ``edge_pair``/``edge_query [E]``; ``edge_offset [E,3]``."""
        psi = self.norm_kv(self.point_proj(pair_pos) + self.type_embed(pair_type))
        k, v = self.lin_k(psi)[edge_pair], self.lin_v(psi)[edge_pair]
        if self.edge_features and edge_offset is not None:
            k = k + self.edge_k(edge_offset)
            v = v + self.edge_v(edge_offset)
        return self.attn(x, k, v, edge_query)

    def forward_dense(self, x: Tensor, pos: Tensor, types: Tensor, offset: Tensor | None,
                      mask: Tensor) -> Tensor:
        """``x [T*M,d]``; each target's ``P`` candidate points: ``pos [T,P,2]`` in its frame,
        ``types [T,P]``; per mode ``offset [T,M,P,3]`` and ``mask [T,M,P]`` (the mode's
        ``tube_k`` nearest tube points)."""
        psi = self.norm_kv(dense.small_linear(self.point_proj, pos) + self.type_embed(types))
        parts = [(self.lin_k, self.lin_v, psi)]
        if self.edge_features and offset is not None:
            parts.append((self.edge_k, self.edge_v, offset))
        return self.attn.forward_dense(x, parts, mask)


class ProposalInteractionAttention(nn.Module):
    """PIA: each proposal attends to the neighbours' proposals grouped with it."""

    def __init__(self, cfg: TRNetConfig) -> None:
        super().__init__()
        d = cfg.d_model
        self.relative = cfg.relative_neighbours
        if self.relative:  # neighbour's waypoints and heading in the target's frame
            self.rel_embed = mlp(2 * cfg.neighbour_samples + 2, d, d)
        self.norm_kv = nn.LayerNorm(d)
        self.lin_k = nn.Linear(d, d)
        self.lin_v = nn.Linear(d, d)
        self.attn = GatedCrossAttention(d, cfg.num_heads, cfg.dropout)

    def forward(self, x: Tensor, key_feat: Tensor, edge_query: Tensor,
                edge_rel: Tensor | None) -> Tensor:
        """``x [Q,d]``; ``key_feat [E,d]`` projected neighbour features; ``edge_rel [E,2S+2]``."""
        kv = key_feat
        if self.relative and edge_rel is not None:
            kv = kv + self.rel_embed(edge_rel)
        kv = self.norm_kv(kv)
        return self.attn(x, self.lin_k(kv), self.lin_v(kv), edge_query)

    def forward_dense(self, x: Tensor, key_feat: Tensor, rel: Tensor | None,
                      mask: Tensor) -> Tensor:
        """``x [T*M,d]``; each target's ``Q`` candidate neighbour proposals: ``key_feat
        [T,Q,d]``, ``rel [T,Q,2S+2]`` (both shared by the target's ``M`` modes); ``mask
        [T,M,Q]``, the candidates each mode attends to."""
        kv = key_feat
        if self.relative and rel is not None:
            kv = kv + self.rel_embed(rel)
        kv = self.norm_kv(kv)  # [T,Q,d]
        return self.attn.forward_dense(x, [(self.lin_k, self.lin_v, kv)], mask)


# --------------------------------------------------------------------------------------------
# One refinement pass, and TRNet (a cascade of them)
# --------------------------------------------------------------------------------------------
class ModeScorer(nn.Module):
    """Mode logits ``[T,M]`` from the joint features ``[T,M,2d]``.

    ``"concat"``: the paper's MLP over the concatenation of all ``M`` modes (slot-aware).
    ``"per_mode"``: an MLP of each mode's feature with the mean and max over the modes, so the
    logits permute with the modes."""

    def __init__(self, kind: str, d_joint: int, num_modes: int, d_hidden: int) -> None:
        super().__init__()
        self.kind = kind
        if kind == "concat":
            self.net = mlp(d_joint * num_modes, d_hidden, num_modes)
        else:
            self.net = mlp(3 * d_joint, d_hidden, 1)

    def forward(self, joint: Tensor) -> Tensor:
        if self.kind == "concat":
            return self.net(rearrange(joint, "t m d -> t (m d)"))
        summary = torch.cat([joint.mean(1), joint.amax(1)], -1)  # [T,2d], order-free
        x = torch.cat([joint, summary[:, None].expand(-1, joint.shape[1], -1)], -1)
        return self.net(x).squeeze(-1)


class RefinementStage(nn.Module):
    """One pass: TQSA and PIA around the given trajectories, then the regression and
    classification heads. ``forward`` returns, for the ``T`` targets, the refined locations
    ``[T,M,F,2]`` in each target's frame, the scales ``[T,M,F,2]`` and the logits ``[T,M]``."""

    def __init__(self, cfg: TRNetConfig, tube_radius: float) -> None:
        super().__init__()
        self.config, self.tube_radius = cfg, tube_radius
        d, M, F = cfg.d_model, cfg.num_modes, cfg.horizon
        self.feature_proj = nn.Sequential(nn.Linear(cfg.feature_dim, d), nn.LayerNorm(d))
        if cfg.encode_proposal:
            self.proposal_embed = mlp(2 * F, d, d)
        if cfg.use_tqsa:
            self.tqsa = TubeQuerySceneAttention(cfg)
        if cfg.use_pia:
            self.key_proj = nn.Sequential(nn.Linear(cfg.feature_dim, d), nn.LayerNorm(d))
            self.pia = ProposalInteractionAttention(cfg)
        self.reg_head = mlp(2 * d, 2 * d, 4 * F)  # per mode: loc (2) + scale (2) per step
        self.cls_head = ModeScorer(cfg.score_head, 2 * d, M, 2 * d)
        if cfg.identity_init:  # a zero correction of locations and logits
            for last in (self.reg_head[-1], self.cls_head.net[-1]):
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)

    def forward(self, traj: Tensor, scores: Tensor, feats: Tensor, headings: Tensor,
                am: Tensor, b_idx: Tensor, n_idx: Tensor, o: Tensor, rot: Tensor,
                scene: SceneContext, attention: str | None = None
                ) -> tuple[Tensor, Tensor, Tensor]:
        """``traj [B,N,M,F,2]``, ``scores [B,N,M]``, ``feats [B,N,M,D]``, ``headings``/``am``
        ``[B,N]`` (padding zeroed); the targets ``b_idx, n_idx [T]`` with their frames ``o [T,2]``,
        ``rot [T,2,2]``. ``attention``: ``"edges"`` or ``"dense"`` (default: the config's)."""
        cfg = self.config
        dense_mode = (attention or cfg.attention) == "dense"
        M = traj.shape[2]
        own = traj[b_idx, n_idx]  # [T,M,F,2] scene frame
        own_local = to_local(own, o, rot)  # [T,M,F,2]

        x = self.feature_proj(feats[b_idx, n_idx])  # [T,M,d]
        if cfg.encode_proposal:
            x = x + self.proposal_embed(rearrange(own_local, "t m f c -> t m (f c)"))
        xq = rearrange(x, "t m d -> (t m) d")

        t_feat = xq
        if cfg.use_tqsa and dense_mode:
            t_feat = self.tqsa.forward_dense(xq, *self._tube_slots(own, o, rot, b_idx, scene))
        elif cfg.use_tqsa:
            t_feat = self.tqsa(xq, *self._tube_edges(own, o, rot, b_idx, scene))
        p_feat = xq
        if cfg.use_pia and dense_mode:
            p_feat = self._pia_dense(xq, own, traj, scores, feats, headings, am, b_idx, n_idx, o,
                                     rot)
        elif cfg.use_pia:
            p_feat = self._pia(xq, traj, scores, feats, headings, am, b_idx, n_idx, o, rot)

        joint = rearrange(torch.cat([t_feat, p_feat], -1), "(t m) d -> t m d", m=M)
        reg = rearrange(self.reg_head(joint), "t m (f c) -> t m f c", c=4)
        loc = reg[..., :2] + (own_local if cfg.predict_residual else 0.0)
        scale = Fn.elu(reg[..., 2:], alpha=1.0) + 1.0 + cfg.min_scale
        logits = self.cls_head(joint)  # [T,M]
        if cfg.identity_init:  # residual scores: start from the input's
            logits = logits + scores[b_idx, n_idx].clamp_min(1e-12).log()
        return loc, scale, logits

    def _tube_edges(self, own: Tensor, o: Tensor, rot: Tensor, b_idx: Tensor,
                    scene: SceneContext):
        """Edges (proposal -> map point in its tube) for the ``T`` targets.

        Returns ``pair_pos [P,2]``/``pair_type [P]`` (each (target, point) pair used, in the
        target's frame), ``edge_pair [E]``, ``edge_query [E]`` and ``edge_offset [E,3]`` (the
        point minus its nearest waypoint of the querying proposal, in the target's frame, and
        that distance). With ``max_tube_points`` each proposal keeps its nearest points only.
        """
        cfg = self.config
        T, M, F, _ = own.shape
        L = scene.num_points
        radius = self.tube_radius
        pts, pmask = scene.points[b_idx], scene.point_mask[b_idx]  # [T,L,2], [T,L]
        inside = _tube_mask_grouped(own.detach(), pts, pmask, radius, 5)  # [T,M,L]
        e_t, e_m, e_l = inside.nonzero(as_tuple=True)  # [E]
        query = e_t * M + e_m
        need_dist = cfg.tube_edge_features or cfg.max_tube_points is not None
        if need_dist:
            rel = pts[e_t, e_l][:, None] - own[e_t, e_m]  # [E,F,2] scene frame
            dist = rel.norm(dim=-1)
            dmin, nearest = dist.min(-1)
            if cfg.max_tube_points is not None:
                keep = _rank_within(query, dmin.detach(), T * M) < cfg.max_tube_points
                e_t, e_m, e_l, query = e_t[keep], e_m[keep], e_l[keep], query[keep]
                rel, dmin, nearest = rel[keep], dmin[keep], nearest[keep]
        pair_key, edge_pair = torch.unique(e_t * L + e_l, return_inverse=True)
        pair_t, pair_l = pair_key // max(L, 1), pair_key % max(L, 1)
        pair_pos = to_local(pts[pair_t, pair_l], o[pair_t], rot[pair_t])
        pair_type = scene.point_types[b_idx[pair_t], pair_l].long()
        offset = None
        if cfg.tube_edge_features:
            ar = torch.arange(nearest.numel(), device=own.device)
            near_local = torch.einsum("ei,eij->ej", rel[ar, nearest], rot[e_t])
            offset = torch.cat([near_local, dmin[:, None]], -1) / max(radius, 1.0)
        return pair_pos, pair_type, edge_pair, query, offset

    def _tube_slots(self, own: Tensor, o: Tensor, rot: Tensor, b_idx: Tensor,
                    scene: SceneContext) -> tuple[Tensor, Tensor, Tensor | None, Tensor]:
        """The dense mode's tube: each target's ``P`` candidate points, and per mode a mask of
        its ``K`` nearest points in its tube.

        Returns ``pos [T,P,2]`` (the candidates in the target's frame), ``types [T,P]``,
        ``offset [T,M,P,3]`` (as in :meth:`_tube_edges`) and ``mask [T,M,P]``; empty candidates
        hold zeros."""
        cfg = self.config
        radius = self.tube_radius
        # one padded point, so that an empty candidate's index 0 exists in a scene with no map
        pmask = dense._pad(scene.point_mask[b_idx], 1, 1, False)  # [T,L+1]
        # target-centred, built planar ([T,2,L+1], viewed as [T,L+1,2]) from the scene's points
        # so that the distances' inner axis L is contiguous (see dense.materialise)
        planar = dense.materialise(rearrange(scene.points.detach(), "b l c -> b c l"))
        rel_pts = dense._pad(planar[b_idx] - o.detach()[..., None], 1, 2, 0.0)
        rel_pts = torch.where(pmask[:, None], rel_pts, 0.0).transpose(1, 2)  # [T,L+1,2]
        types = dense._pad(scene.point_types[b_idx].long(), 1, 1, 0)
        rel_own = own.detach() - o[:, None, None]
        index, ok, cand = dense.tube_candidates(rel_own, rel_pts, pmask, radius,
                                                cfg.num_tube_candidates())
        mask, dist, nearest = dense.select_nearest(rel_own, cand, ok, radius, cfg.tube_k)
        pos = dense.small_einsum("tpi,tij->tpj", cand, rot)  # [T,P,2] in the target's frame
        types = torch.where(ok, torch.gather(types, 1, index), 0)
        offset = None
        if cfg.tube_edge_features:
            wp = torch.gather(rel_own, 2, nearest[..., None].expand(-1, -1, -1, 2))  # [T,M,P,2]
            near_local = dense.small_einsum("tmpi,tij->tmpj", cand[:, None] - wp, rot)
            offset = torch.cat([near_local, dist[..., None]], -1) / max(radius, 1.0)
            offset = torch.where(mask[..., None], offset, 0.0)
        return pos, types, offset, mask

    def _pia_dense(self, xq: Tensor, own: Tensor, traj: Tensor, scores: Tensor, feats: Tensor,
                   headings: Tensor, am: Tensor, b_idx: Tensor, n_idx: Tensor, o: Tensor,
                   rot: Tensor) -> Tensor:
        """The dense mode's PIA: each target's ``Q`` candidate neighbour proposals (keys and
        values once per candidate, shared by its modes), and per mode a mask of its ``G``
        nearest grouped ones. An empty candidate points at proposal 0 of agent 0 of its scene
        (finite: padding is zeroed) and is masked out."""
        cfg = self.config
        B, N, M, F, _ = traj.shape
        d2 = dense.group_distances(own.detach(), traj.detach(), scores.detach(), am, b_idx,
                                   n_idx, cfg.group_distance, cfg.group_min_score)
        index, d2_c = dense.group_candidates(d2, cfg.num_group_candidates())  # [T,Q]
        mask = dense.select_group(d2_c, cfg.group_k)  # [T,M,Q]
        agent_row = b_idx[:, None] * N + index // M  # into [B*N]
        row = (b_idx[:, None] * (N * M) + index).flatten()  # into [B*N*M]
        key_feat = self.key_proj(feats).reshape(B * N * M, -1).index_select(0, row)
        key_feat = key_feat.reshape(*index.shape, key_feat.shape[-1])  # [T,Q,d]
        rel = None
        if cfg.relative_neighbours:
            S = cfg.neighbour_samples
            steps = torch.linspace(F - 1, 0, S, device=traj.device).round().long().flip(0)
            nb = traj[:, :, :, steps].reshape(B * N * M, S, 2).index_select(0, row)
            nb_local = dense.small_einsum("tqsi,tij->tqsj", nb.reshape(*index.shape, S, 2)
                                          - o[:, None, None], rot) / max(cfg.group_distance, 1.0)
            dh = headings.reshape(-1).index_select(0, agent_row.flatten()).reshape(index.shape)
            dh = dh - headings[b_idx, n_idx][:, None]
            rel = torch.cat([rearrange(nb_local, "t q s c -> t q (s c)"), dh.cos()[..., None],
                             dh.sin()[..., None]], -1)  # [T,Q,2S+2]
        return self.pia.forward_dense(xq, key_feat, rel, mask)

    def _pia(self, xq: Tensor, traj: Tensor, scores: Tensor, feats: Tensor, headings: Tensor,
             am: Tensor, b_idx: Tensor, n_idx: Tensor, o: Tensor, rot: Tensor) -> Tensor:
        """Edges (proposal -> grouped neighbour proposal), then PIA."""
        cfg = self.config
        B, N, M, F, _ = traj.shape
        group = group_mask_targets(traj.detach(), scores.detach(), b_idx, n_idx,
                                   cfg.group_distance, cfg.group_min_score, am)  # [T,M,N,M]
        e_t, e_m, e_j, e_mp = group.nonzero(as_tuple=True)  # [E]
        eb = b_idx[e_t]
        key_feat = self.key_proj(feats[eb, e_j, e_mp])  # [E,d]
        rel = None
        if cfg.relative_neighbours:
            S = cfg.neighbour_samples
            steps = torch.linspace(F - 1, 0, S, device=traj.device).round().long().flip(0)
            nb = traj[eb, e_j, e_mp][:, steps]  # [E,S,2]
            nb_local = to_local(nb, o[e_t], rot[e_t]) / max(cfg.group_distance, 1.0)
            dh = headings[eb, e_j] - headings[b_idx[e_t], n_idx[e_t]]
            rel = torch.cat([rearrange(nb_local, "e s c -> e (s c)"), dh.cos()[:, None],
                             dh.sin()[:, None]], -1)
        return self.pia(xq, key_feat, e_t * M + e_m, rel)


class TRNet(nn.Module):
    """The refinement head. ``forward(proposals, scene) -> Refined``; see the module docstring.

    ``num_stages`` :class:`RefinementStage` s run in turn (``self.stages``); stage ``k`` takes
    stage ``k-1``'s refined trajectories and scores, detached, with the first stage's features.
    """

    def __init__(self, config: TRNetConfig) -> None:
        super().__init__()
        if not isinstance(config, TRNetConfig):
            raise TypeError(f"TRNet(config): expected a TRNetConfig, got {type(config).__name__}")
        self.config = cfg = config
        self.stages = nn.ModuleList(RefinementStage(cfg, cfg.stage_tube_radius(k))
                                    for k in range(cfg.num_stages))

    # --- public ------------------------------------------------------------------------------
    def forward(self, proposals: Proposals, scene: SceneContext | None = None) -> Refined:
        cfg = self.config
        proposals.validate(dtype=next(self.parameters()).dtype)
        self._check_sizes(proposals)
        B = proposals.trajectories.shape[0]
        if scene is None:
            scene = SceneContext.empty(B, proposals.trajectories.device)
        scene.validate(B, cfg.num_point_types)

        am = proposals.agent_mask
        assert am is not None and proposals.target_mask is not None
        traj, scores, feats, origins, headings = zero_padding(
            proposals.trajectories, proposals.scores, proposals.features, proposals.origins,
            proposals.headings, am)

        b_idx, n_idx = proposals.target_mask.nonzero(as_tuple=True)  # [T]
        o, rot = origins[b_idx, n_idx], rotation(headings[b_idx, n_idx])  # [T,2], [T,2,2]
        outputs: list[Refined] = []
        for k, stage in enumerate(self.stages):
            if k:  # the cascade: refine the previous stage's output, without its gradient
                traj, scores = outputs[-1].trajectories.detach(), outputs[-1].scores.detach()
            loc, scale, logits_t = self._refine_in_chunks(
                stage, traj, scores, feats, headings, am, b_idx, n_idx, o, rot, scene)
            outputs.append(Refined(*scatter_targets(traj, scores, b_idx, n_idx, o, rot, loc,
                                                    scale, logits_t), proposals))
        return dataclasses.replace(outputs[-1], stages=tuple(outputs))

    def loss(self, refined: Refined, future: Tensor, future_mask: Tensor | None = None
             ) -> dict[str, Tensor]:
        """Winner-takes-all Laplace NLL plus cross-entropy toward the winning mode, summed over
        the stages with ``stage_loss_weights``.

        Args:
            refined: this model's output.
            future: ``[B,N,F,2]`` ground truth in the scene frame.
            future_mask: ``[B,N,F]`` bool, valid steps (default all).

        Returns ``{"total", "reg", "cls"}`` (``reg`` and ``cls`` of the last stage; with several
        stages also ``"stage{k}"``, each stage's unweighted ``reg + cls``). The winner ``m*``
        minimises the ADE over valid steps; ``reg`` is the NLL of ``m*`` (summed over x/y,
        averaged over valid steps, then over targets), computed in each target's frame where
        the Laplace scales live. Only target agents with at least one valid future step count.
        """
        stages = refined.stages or (refined,)
        weights = ([self.config.stage_loss_weight(k) for k in range(len(stages))]
                   if refined.stages else [1.0])
        out: dict[str, Tensor] = {}
        total = None
        for k, (r, w) in enumerate(zip(stages, weights)):
            part = self._stage_loss(r, future, future_mask)
            total = part["total"] * w if total is None else total + part["total"] * w
            if len(stages) > 1:
                out[f"stage{k}"] = part["total"]
            out["reg"], out["cls"] = part["reg"], part["cls"]
        out["total"] = total  # type: ignore[assignment]
        return out

    def _stage_loss(self, refined: Refined, future: Tensor, future_mask: Tensor | None
                    ) -> dict[str, Tensor]:
        p = refined.proposals
        future_mask = check_future("TRNet.loss", refined, future, future_mask)
        assert p.target_mask is not None
        use = p.target_mask & future_mask.bool().any(-1)
        b, n = use.nonzero(as_tuple=True)
        if b.numel() == 0:
            zero = refined.trajectories.sum() * 0.0 + refined.logits.sum() * 0.0
            return {"total": zero, "reg": zero, "cls": zero}
        rot = rotation(torch.where(p.agent_mask, p.headings, 0.0)[b, n])
        o = p.origins[b, n]
        mask = future_mask[b, n].to(refined.trajectories.dtype)  # [T,F]
        gt = to_local(torch.where(future_mask[b, n, :, None], future[b, n], 0.0), o, rot)
        loc = to_local(refined.trajectories[b, n], o, rot)  # [T,M,F,2]
        scale = refined.scales[b, n]
        steps = mask.sum(-1).clamp_min(1)
        ade = ((loc - gt[:, None]).norm(dim=-1) * mask[:, None]).sum(-1) / steps[:, None]
        best = ade.argmin(-1)  # [T]
        ar = torch.arange(b.numel(), device=b.device)
        lb, sb = loc[ar, best], scale[ar, best]  # [T,F,2]
        nll = (torch.log(2 * sb) + (gt - lb).abs() / sb).sum(-1)  # [T,F]
        reg = ((nll * mask).sum(-1) / steps).mean()
        cls = Fn.cross_entropy(refined.logits[b, n], best)
        return {"total": reg + cls, "reg": reg, "cls": cls}

    # --- construction helpers ---------------------------------------------------------------
    @classmethod
    def wrap(cls, predictor: nn.Module, adapter=None, config: TRNetConfig | None = None,
             freeze: bool = True, example_batch=None):  # type: ignore[no-untyped-def]
        """Wrap a first stage into a :class:`~trnet.TwoStage` (see :mod:`trnet.twostage`)."""
        from trnet.twostage import TwoStage

        return TwoStage.build(predictor, adapter=adapter, config=config, freeze=freeze,
                              example_batch=example_batch)

    def save_pretrained(self, directory: str | Path, provenance: dict | None = None) -> Path:
        """Write ``trnet.safetensors`` and ``trnet_config.json`` into ``directory`` (see
        :mod:`trnet.checkpoint`); ``provenance`` records what the head was trained on."""
        return save_head(self, directory, provenance=provenance)

    @classmethod
    def from_pretrained(cls, directory: str | Path, map_location: str = "cpu") -> TRNet:
        """Load a head written by :meth:`save_pretrained`, strictly: its content hash, its two
        configs and its keys are checked (:func:`trnet.checkpoint.read_head`)."""
        files = read_head(directory, map_location=map_location)
        model = cls(files.config)
        load_strict(model, upgrade_state_dict(files.state), str(Path(directory) / WEIGHTS_NAME))
        return model.to(map_location)

    # --- internals ---------------------------------------------------------------------------
    def target_chunk(self, num_agents: int, num_points: int) -> int | None:
        """How many targets one chunk refines under ``memory_budget_mb`` (``None``: all)."""
        budget = self.config.memory_budget_mb
        if budget is None:
            return None
        per_target = target_bytes(self.config, num_agents, num_points)
        return max(1, int(budget * 2**20 // per_target))

    def _refine_in_chunks(self, stage: RefinementStage, traj: Tensor, scores: Tensor,
                          feats: Tensor, headings: Tensor, am: Tensor, b_idx: Tensor,
                          n_idx: Tensor, o: Tensor, rot: Tensor, scene: SceneContext
                          ) -> tuple[Tensor, Tensor, Tensor]:
        """``stage`` on the ``T`` targets, ``target_chunk`` at a time. Exact: within a stage a
        target's output depends on every agent's input, never on another target's output."""
        T = b_idx.shape[0]
        chunk = self.target_chunk(traj.shape[1], scene.num_points)
        if chunk is None or T <= chunk:
            return stage(traj, scores, feats, headings, am, b_idx, n_idx, o, rot, scene)
        parts = [stage(traj, scores, feats, headings, am, b_idx[i:i + chunk],
                       n_idx[i:i + chunk], o[i:i + chunk], rot[i:i + chunk], scene)
                 for i in range(0, T, chunk)]
        loc, scale, logits = (torch.cat(x, 0) for x in zip(*parts))
        return loc, scale, logits

    def _check_sizes(self, p: Proposals) -> None:
        check_sizes(p, self.config)


def check_sizes(p: Proposals, cfg: Any) -> None:
    """``p``'s D, M and F against a head config's ``feature_dim``, ``num_modes``, ``horizon``."""
    for name, got, want in (("features.shape[-1] (D)", p.feature_dim, cfg.feature_dim),
                            ("trajectories.shape[2] (M)", p.num_modes, cfg.num_modes),
                            ("trajectories.shape[3] (F)", p.horizon, cfg.horizon)):
        if got != want:
            raise ValueError(f"Proposals.{name}: expected {want} (from "
                             f"{type(cfg).__name__}), got {got}")


def zero_padding(trajectories: Tensor, scores: Tensor, features: Tensor, origins: Tensor,
                 headings: Tensor, agent_mask: Tensor) -> tuple[Tensor, ...]:
    """Every padded agent's entries (``agent_mask [B,N]`` false) zeroed, its scores uniform, so
    that padding can never leak into a valid output (it may hold anything, NaN included)."""
    am = agent_mask
    M = trajectories.shape[2]
    return (torch.where(am[..., None, None, None], trajectories, 0.0),
            torch.where(am[..., None], scores, 1.0 / M),
            torch.where(am[..., None, None], features, 0.0),
            torch.where(am[..., None], origins, 0.0), torch.where(am, headings, 0.0))


def scatter_targets(traj: Tensor, scores: Tensor, b: Tensor, n: Tensor, o: Tensor, rot: Tensor,
                    loc: Tensor, scale: Tensor, logits_t: Tensor
                    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """The ``T`` targets' refined ``loc`` (their own frames), ``scale`` ``[T,M,F,2]`` and
    ``logits_t`` ``[T,M]`` scattered back into ``[B,N,...]`` trajectories, scales, logits and
    scores; every other agent keeps its proposal (scale 1, ``logits = log(scores)``)."""
    out_traj = traj.clone()
    out_traj[b, n] = to_scene(loc, o, rot)
    out_scale = torch.ones_like(traj)
    out_scale[b, n] = scale
    logits = scores.clamp_min(1e-12).log()
    logits[b, n] = logits_t
    out_scores = scores.clone()
    out_scores[b, n] = logits_t.softmax(-1)
    return out_traj, out_scale, logits, out_scores


def check_future(who: str, refined: Refined, future: Tensor, future_mask: Tensor | None
                 ) -> Tensor:
    """Check ``future [B,N,F,2]`` and ``future_mask [B,N,F]`` against ``refined``; returns the
    mask (all True when ``None``)."""
    B, N, _, F, _ = refined.trajectories.shape
    if future.shape != (B, N, F, 2):
        raise ValueError(f"{who}(future): expected shape {[B, N, F, 2]}, got "
                         f"{list(future.shape)}")
    if future_mask is None:
        return torch.ones(B, N, F, dtype=torch.bool, device=future.device)
    if future_mask.shape != (B, N, F):
        raise ValueError(f"{who}(future_mask): expected shape {[B, N, F]}, got "
                         f"{list(future_mask.shape)}")
    return future_mask


def upgrade_state_dict(state: dict[str, Tensor]) -> dict[str, Tensor]:
    """Heads saved before the cascade kept the one stage's layers at the top level (and the
    concat classifier as ``cls_head.<i>``): map them to ``stages.0.`` (``cls_head.net.<i>``)."""
    if any(k.startswith("stages.") for k in state):
        return state
    out = {}
    for k, v in state.items():
        if k.startswith("cls_head.") and not k.startswith("cls_head.net."):
            k = "cls_head.net." + k[len("cls_head."):]
        out["stages.0." + k] = v
    return out


# Assumed share of the map inside one uncapped tube, and of the neighbour proposals grouped with
# one proposal, for the edge mode's memory estimate (the dense mode's caps are exact).
EDGE_FILL = 0.1


def target_bytes(cfg: TRNetConfig, num_agents: int, num_points: int) -> int:
    """Estimated working memory (bytes) of refining one target in one stage, with ``N`` agents
    and ``L`` map points in its scene: the per-target temporaries of the tube, the group and the
    attention, counted from the shapes the code builds (float32)."""
    N, L, M, F, d = num_agents, num_points, cfg.num_modes, cfg.horizon, cfg.d_model
    if cfg.attention == "dense":
        P, K, Q = cfg.num_tube_candidates(), cfg.tube_k, cfg.num_group_candidates()
        tube = 40 * (L + P) + 32 * M * P + 20 * M * K * d
        group = 24 * M * (N * M + Q) + 8 * N * M * F + 40 * Q * d
    else:
        cap = L if cfg.max_tube_points is None else min(L, cfg.max_tube_points)
        fill = EDGE_FILL if cfg.max_tube_points is None else 1.0
        tube = (M + 64) * L + int(M * cap * fill) * (28 * d + 12 * F + 64)
        group = 2 * M * N * M + int(M * N * M * EDGE_FILL) * 40 * d
    return tube + group + 64 * M * d


def _rank_within(group: Tensor, value: Tensor, num_groups: int) -> Tensor:
    """Rank of each entry's ``value`` among the entries of its ``group`` (0 = smallest)."""
    if group.numel() == 0:
        return group
    order = torch.argsort(group.double() * (float(value.max()) + 1.0) + value.double())
    counts = torch.bincount(group, minlength=num_groups)
    first = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(group)
    rank[order] = torch.arange(group.numel(), device=group.device) - first[group[order]]
    return rank


def num_parameters(module: nn.Module, trainable_only: bool = False) -> int:
    return sum(p.numel() for p in module.parameters() if p.requires_grad or not trainable_only)


__all__ = ["TRNet", "TRNetConfig", "num_parameters", "rotation", "to_local", "to_scene"]
