"""The edge-list form of a refinement stage, kept only as a test oracle.

Before 2026-12-18 TRNet had two neighbour paths: these edge lists (``nonzero`` over the exact
tube and group masks, attention over the edges) and the slots of :mod:`trnet.model.neighbours`.
The library now runs the slots only (sized by the data in eager mode, so nothing is truncated);
this module is the old default path, written from ``RefinementStage._tube_edges`` / ``_pia`` /
``forward`` and ``TubeQuerySceneAttention.forward`` / ``ProposalInteractionAttention.forward``
of that version, on the same weights, so that tests (and ``examples/neighbour_path``) can check
that the slots compute the same function, with the same gradients.

    with edge_lists(model):   # every stage of ``model`` runs the edge lists
        refined = model(proposals, scene)
"""

from __future__ import annotations

import contextlib
import types
from collections.abc import Iterator

import torch
import torch.nn.functional as Fn
from einops import rearrange
from torch import Tensor

from trnet.frames import to_local
from trnet.model.attention import NEIGHBOUR_SAMPLES
from trnet.model.masks import _tube_mask_grouped, group_mask_targets, rank_within
from trnet.model.stage import RefinementStage, sample_steps
from trnet.types import SceneContext


def tube_edges(stage: RefinementStage, own: Tensor, o: Tensor, rot: Tensor, b_idx: Tensor,
               scene: SceneContext):
    """Edges (proposal -> map point in its tube) for the ``T`` targets.

    Returns ``pair_pos [P,2]``/``pair_type [P]`` (each (target, point) pair used, in the
    target's frame), ``edge_pair [E]``, ``edge_query [E]`` and ``edge_offset [E,3]`` (the point
    minus its nearest waypoint of the querying proposal, in the target's frame, and that
    distance). With ``max_tube_points`` each proposal keeps its nearest points only."""
    cfg = stage.config
    T, M, F, _ = own.shape
    L = scene.num_points
    radius = stage.tube_radius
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
            keep = rank_within(query, dmin.detach(), T * M) < cfg.max_tube_points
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


def tqsa_edges(stage: RefinementStage, x: Tensor, pair_pos: Tensor, pair_type: Tensor,
               edge_pair: Tensor, edge_query: Tensor, edge_offset: Tensor | None) -> Tensor:
    """TQSA over the edges: ``x [Q,d]``; ``pair_pos [P,2]``/``pair_type [P]``; ``edge_pair``,
    ``edge_query [E]``; ``edge_offset [E,3]``."""
    tqsa = stage.tqsa
    psi = tqsa.norm_kv(tqsa.point_proj(pair_pos) + tqsa.type_embed(pair_type))
    k, v = tqsa.lin_k(psi)[edge_pair], tqsa.lin_v(psi)[edge_pair]
    if tqsa.edge_features and edge_offset is not None:
        k = k + tqsa.edge_k(edge_offset)
        v = v + tqsa.edge_v(edge_offset)
    return tqsa.attn(x, k, v, edge_query)


def pia_edges(stage: RefinementStage, xq: Tensor, traj: Tensor, scores: Tensor, feats: Tensor,
              headings: Tensor, am: Tensor, b_idx: Tensor, n_idx: Tensor, o: Tensor,
              rot: Tensor) -> Tensor:
    """Edges (proposal -> grouped neighbour proposal, Algorithm 2's exact mask), then PIA."""
    cfg = stage.config
    B, N, M, F, _ = traj.shape
    group = group_mask_targets(traj.detach(), scores.detach(), b_idx, n_idx,
                               cfg.group_distance, cfg.group_min_score, am)  # [T,M,N,M]
    e_t, e_m, e_j, e_mp = group.nonzero(as_tuple=True)  # [E]
    eb = b_idx[e_t]
    key_feat = stage.key_proj(feats[eb, e_j, e_mp])  # [E,d]
    nb = traj[eb, e_j, e_mp][:, sample_steps(F, traj.device)]  # [E,S,2]
    assert nb.shape[1] == NEIGHBOUR_SAMPLES
    nb_local = to_local(nb, o[e_t], rot[e_t]) / max(cfg.group_distance, 1.0)
    dh = headings[eb, e_j] - headings[b_idx[e_t], n_idx[e_t]]
    rel = torch.cat([rearrange(nb_local, "e s c -> e (s c)"), dh.cos()[:, None],
                     dh.sin()[:, None]], -1)
    pia = stage.pia
    kv = pia.norm_kv(key_feat + pia.rel_embed(rel))
    return pia.attn(xq, pia.lin_k(kv), pia.lin_v(kv), e_t * M + e_m)


def stage_forward(stage: RefinementStage, traj: Tensor, scores: Tensor, feats: Tensor,
                  headings: Tensor, am: Tensor, b_idx: Tensor, n_idx: Tensor, o: Tensor,
                  rot: Tensor, scene: SceneContext, caps=None, nb=None
                  ) -> tuple[Tensor, Tensor, Tensor]:
    """:meth:`RefinementStage.forward` over edge lists (``caps`` and ``nb`` are ignored: the
    edge lists are exact and computed here)."""
    cfg = stage.config
    M = traj.shape[2]
    own = traj[b_idx, n_idx]
    own_local = to_local(own, o, rot)
    x = stage.feature_proj(feats[b_idx, n_idx])
    x = x + stage.proposal_embed(rearrange(own_local, "t m f c -> t m (f c)"))
    xq = rearrange(x, "t m d -> (t m) d")
    t_feat = xq
    if cfg.use_tqsa:
        t_feat = tqsa_edges(stage, xq, *tube_edges(stage, own, o, rot, b_idx, scene))
    p_feat = xq
    if cfg.use_pia:
        p_feat = pia_edges(stage, xq, traj, scores, feats, headings, am, b_idx, n_idx, o, rot)
    joint = rearrange(torch.cat([t_feat, p_feat], -1), "(t m) d -> t m d", m=M)
    reg = rearrange(stage.reg_head(joint), "t m (f c) -> t m f c", c=4)
    loc = reg[..., :2] + (own_local if cfg.predict_residual else 0.0)
    scale = Fn.elu(reg[..., 2:], alpha=1.0) + 1.0 + cfg.min_scale
    logits = stage.cls_head(joint)
    if cfg.identity_init:
        logits = logits + scores[b_idx, n_idx].clamp_min(1e-12).log()
    return loc, scale, logits


@contextlib.contextmanager
def edge_lists(model: torch.nn.Module) -> Iterator[torch.nn.Module]:
    """Within the block every :class:`RefinementStage` of ``model`` runs :func:`stage_forward`
    (the rest of ``model.forward``, the cascade and chunking included, is unchanged)."""
    stages = [m for m in model.modules() if isinstance(m, RefinementStage)]
    for s in stages:
        s.forward = types.MethodType(stage_forward, s)  # type: ignore[method-assign]
    try:
        yield model
    finally:
        for s in stages:
            del s.forward
