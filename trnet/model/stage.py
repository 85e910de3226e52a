"""One refinement pass (:class:`RefinementStage`): TQSA and PIA around the given trajectories,
then the Laplace regression head and the mode scorer; and its memory estimate."""

from __future__ import annotations

import torch
import torch.nn.functional as Fn
from einops import rearrange
from torch import Tensor, nn

from trnet.config import TRNetConfig
from trnet.model import neighbours as dense
from trnet.model.attention import ProposalInteractionAttention, TubeQuerySceneAttention, mlp
from trnet.model.frames import to_local
from trnet.model.masks import _tube_mask_grouped, group_mask_targets
from trnet.types import SceneContext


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
