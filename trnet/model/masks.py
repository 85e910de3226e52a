"""Tube and group masks (Algorithms 1 and 2 of R-Pred) and sparse masked attention.

Both masks are exact, and both avoid materialising a ``[..., M, F, L]`` float tensor at once:

* :func:`tube_mask` pre-filters with a coarse bound: only the points inside a trajectory's
  bounding box grown by ``tau`` are candidates (found through strips of y-sorted points, so a
  trajectory never scans all ``L`` points). It then bounds each window of ``w`` consecutive
  waypoints by a disk (centre ``c``, radius at most ``r``, the trajectory's widest window); the
  triangle inequality gives, for every waypoint in the window, ``|p-c| - r <= |p-y_f| <= |p-c| +
  r``. So a candidate is surely inside the tube when its nearest window centre has ``|p-c| < tau -
  r``, surely outside when ``|p-c| >= tau + r``, and only the band in between is checked waypoint
  by waypoint. Candidates are processed in chunks.
* :func:`group_mask` works chunk by chunk over the query agents.

:func:`edge_softmax` and :func:`edge_attention` run attention over an explicit edge list (query
index, key index), so that every query attends to exactly the keys in its tube or group and never
to padding. An empty group gives a zero attention value, never a NaN. :func:`rank_within` ranks
entries within their groups.

TRNet's stages attend over slots (:mod:`trnet.model.neighbours`), which compute the same tubes and
groups; the masks here serve the neighbourhood statistics (:mod:`trnet.bench.neighbours`) and the
tests' edge-list oracle, and the edge attention the bundled baseline first stage and SmartRefine.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

# Float budget (elements) of one chunk of the coarse pass.
CHUNK_ELEMENTS = 1 << 19  # small enough for the temporaries to stay in cache


def _check_nonneg(name: str, value: float) -> None:
    if not math.isfinite(float(value)) or value < 0:
        raise ValueError(f"{name}: expected a finite value >= 0, got {value}")


# --------------------------------------------------------------------------------------------
# Algorithm 1: tubular region pooling
# --------------------------------------------------------------------------------------------
def tube_mask(trajectories: Tensor, points: Tensor, radius: float,
              point_mask: Tensor | None = None, window: int = 4) -> Tensor:
    """Which map points lie in each proposal's tube (Algorithm 1 as a mask).

    Args:
        trajectories: ``[..., M, F, 2]`` proposal waypoints.
        points: ``[..., L, 2]`` map points; its leading dims broadcast against the trajectories'
            (for example ``[B,1,L,2]`` against ``[B,N,M,F,2]``).
        radius: the tube radius ``tau`` (>= 0).
        point_mask: ``[..., L]`` bool, valid points (default all valid).
        window: waypoints per coarse bounding disk (a speed knob; the result does not depend on it).

    Returns:
        ``[..., M, L]`` bool: True iff ``min_f ||trajectories[..., m, f] - points[..., l]|| <
        radius`` and the point is valid.
    """
    _check_nonneg("tube_mask(radius)", radius)
    if trajectories.dim() < 3 or trajectories.shape[-1] != 2:
        raise ValueError(f"tube_mask(trajectories): expected shape [..., M, F, 2], got "
                         f"{list(trajectories.shape)}")
    if points.dim() < 2 or points.shape[-1] != 2:
        raise ValueError(f"tube_mask(points): expected shape [..., L, 2], got {list(points.shape)}")
    M, F = trajectories.shape[-3:-1]
    L = points.shape[-2]
    if point_mask is None:
        point_mask = torch.ones(points.shape[:-1], dtype=torch.bool, device=points.device)
    elif point_mask.shape != points.shape[:-1]:
        raise ValueError(f"tube_mask(point_mask): expected shape {list(points.shape[:-1])}, got "
                         f"{list(point_mask.shape)}")
    t_lead, p_lead = trajectories.shape[:-3], points.shape[:-2]
    lead = torch.broadcast_shapes(t_lead, p_lead)
    nd = len(lead)
    t_lead = (1,) * (nd - len(t_lead)) + tuple(t_lead)
    p_lead = (1,) * (nd - len(p_lead)) + tuple(p_lead)
    # Dims where the points are shared (size 1) move to the trajectory axis of a group.
    shared = [i for i in range(nd) if p_lead[i] == 1 and lead[i] > 1]
    own = [i for i in range(nd) if i not in shared]
    traj = trajectories.reshape(*t_lead, M, F, 2).expand(*lead, M, F, 2)
    traj = traj.permute(*own, *shared, nd, nd + 1, nd + 2)
    own_shape = [lead[i] for i in own]
    shared_shape = [lead[i] for i in shared]
    G = math.prod(own_shape)
    S = math.prod(shared_shape)
    traj = traj.reshape(G, S * M, F, 2)
    own_p = [lead[i] if p_lead[i] > 1 else 1 for i in own]
    pts = points.reshape(*p_lead, L, 2)
    pm = point_mask.reshape(*p_lead, L)
    for i in reversed(shared):
        pts, pm = pts.squeeze(i), pm.squeeze(i)
    pts = pts.reshape(*own_p, L, 2).expand(*own_shape, L, 2).reshape(G, L, 2)
    pm = pm.reshape(*own_p, L).expand(*own_shape, L).reshape(G, L)
    out = _tube_mask_grouped(traj, pts, pm, float(radius), window)  # [G, S*M, L]
    out = out.reshape(*own_shape, *shared_shape, M, L)
    inverse = [0] * nd
    for pos, i in enumerate(own + shared):
        inverse[i] = pos
    return out.permute(*inverse, nd, nd + 1)


def _tube_mask_grouped(traj: Tensor, pts: Tensor, pmask: Tensor, radius: float,
                       window: int) -> Tensor:
    """``traj [G,T,F,2]``, ``pts [G,L,2]``, ``pmask [G,L]`` -> ``[G,T,L]`` bool.

    1. Bucket the valid points into vertical strips (width ``radius``), sorted by y inside each.
    2. Each trajectory's bounding box, grown by ``radius``, covers a few strips; inside a strip its
       candidates are one contiguous run of the sorted points (two ``searchsorted`` calls).
    3. Candidates are classified with the window disks (surely in / surely out), and only the
       undecided ones are checked waypoint by waypoint.
    Work is chunked so that at most ``CHUNK_ELEMENTS`` candidates are alive at once.
    """
    G, T, F, _ = traj.shape
    L = pts.shape[1]
    dev = traj.device
    out = torch.zeros(G, T, L, dtype=torch.bool, device=dev)
    gi, li = pmask.nonzero(as_tuple=True)
    if G * T * F == 0 or gi.numel() == 0 or radius == 0:
        return out
    work = torch.promote_types(traj.dtype, torch.float32)
    # Centre every group on its points' mean so that float error stays small.
    centre = pts.to(work).mean(1, keepdim=True)
    traj = traj.to(work) - centre.unsqueeze(1)
    pts = pts.to(work) - centre
    r = float(radius)

    # 1. strips of valid points, sorted by (group, strip, y)
    px, py = pts[gi, li].unbind(-1)
    xmin, ymin = float(px.min()), float(py.min())
    yspan = float(py.max()) - ymin
    width = max(r, (float(px.max()) - xmin) / 4096, 1e-6)
    S = int((float(px.max()) - xmin) // width) + 1
    strip = ((px - xmin) / width).floor().long().clamp_(0, S - 1)
    big = yspan + 2.0
    key = (gi * S + strip).double() * big + (py - ymin).double()
    order = key.argsort()
    key = key[order]
    spts = torch.stack([px, py], -1)[order]  # [P,2]
    sl = li[order]

    # 2. (trajectory, strip) pairs and their candidate runs
    lo = traj.amin(2) - r  # [G,T,2]
    hi = traj.amax(2) + r
    s0 = ((lo[..., 0] - xmin) / width).floor().clamp(min=0)
    s1 = ((hi[..., 0] - xmin) / width).floor().clamp(max=S - 1)
    n_strips = (s1 - s0 + 1).clamp(min=0).long().flatten()  # [G*T]
    traj_of_pair = torch.arange(G * T, device=dev).repeat_interleave(n_strips)
    first = torch.cumsum(n_strips, 0) - n_strips
    strip_of_pair = s0.flatten().long()[traj_of_pair] + (
        torch.arange(traj_of_pair.numel(), device=dev) - first[traj_of_pair])
    g_of_pair = traj_of_pair // T
    bucket = (g_of_pair * S + strip_of_pair).double() * big
    ylo = (lo[..., 1].flatten()[traj_of_pair] - ymin).clamp(0, yspan + 1).double()
    yhi = (hi[..., 1].flatten()[traj_of_pair] - ymin).clamp(-1, yspan + 1).double()
    start = torch.searchsorted(key, bucket + ylo)
    stop = torch.searchsorted(key, bucket + yhi, right=True)
    length = (stop - start).clamp(min=0)

    # window disks for the coarse classification
    w = max(1, min(window, F))
    W = -(-F // w)
    pad = W * w - F
    traj_p = torch.cat([traj, traj[:, :, -1:].expand(G, T, pad, 2)], 2) if pad else traj
    win = traj_p.reshape(G * T, W, w, 2)
    centres = win.mean(2)  # [G*T,W,2]
    # the widest window of each trajectory bounds them all: [G*T]
    rad_max = (win - centres.unsqueeze(2)).norm(dim=-1).flatten(1).amax(1)
    flat_traj = traj.reshape(G * T, F, 2)
    out_lin = out.view(-1)

    # 3. candidates: each (trajectory, strip) pair is one contiguous run of sorted points, so a
    # chunk of pairs (sorted by run length, to keep padding low) is one dense [pairs, run] block.
    # x and y are kept apart (a trailing dim of 2 makes every elementwise op slow).
    r2 = r * r
    cx, cy = centres.unbind(-1)  # [G*T,W]
    inner2 = (r - rad_max).clamp(min=0).square()  # surely in below this
    outer2 = (r + rad_max).square()  # surely out at or above this
    fx, fy = flat_traj.unbind(-1)  # [G*T,F]
    sx, sy = spts[:, 0].contiguous(), spts[:, 1].contiguous()
    order_p = length.argsort(descending=True)
    length_s = length[order_p]
    n_live = int((length_s > 0).sum())
    n_pts = spts.shape[0]
    neg_len = (-length_s).contiguous()  # ascending
    k0 = 0
    while k0 < n_live:
        run = int(length_s[k0])
        # a chunk ends where runs fall below 60% of its longest (bounded padding)
        shorter = int(torch.searchsorted(neg_len, -(run * 6 // 10), right=True))
        k1 = min(n_live, k0 + max(1, CHUNK_ELEMENTS // max(1, run)), max(k0 + 1, shorter))
        sel = order_p[k0:k1]
        ar = torch.arange(run, device=dev)
        idx = (start[sel, None] + ar).clamp_(max=n_pts - 1)  # [Pc,run]
        live = ar < length[sel, None]
        tj = traj_of_pair[sel]  # [Pc]
        flat_idx = idx.view(-1)
        px = sx.index_select(0, flat_idx).view_as(idx)
        py = sy.index_select(0, flat_idx).view_as(idx)
        # distance to the nearest window centre, against the trajectory's widest window
        cxs, cys = cx[tj], cy[tj]  # [Pc,W]
        dmin = (px - cxs[:, :1]).square_().add_((py - cys[:, :1]).square_())
        for k in range(1, W):
            torch.minimum(dmin, (px - cxs[:, k, None]).square_().add_(
                (py - cys[:, k, None]).square_()), out=dmin)
        hit = ((dmin < inner2[tj, None]) & live).view(-1)
        maybe = ((dmin < outer2[tj, None]) & live).view(-1) & ~hit
        # 1-D gathers throughout: index_select is far faster than multi-index advanced indexing
        mf = maybe.nonzero().squeeze(1)  # flat [Pc*run] positions in the band
        if mf.numel():
            t = tj.index_select(0, mf // run)
            d2 = (fx.index_select(0, t) - px.view(-1).index_select(0, mf)[:, None]).square_()
            d2.add_((fy.index_select(0, t) - py.view(-1).index_select(0, mf)[:, None]).square_())
            hit.index_copy_(0, mf, d2.amin(1) < r2)
        hf = hit.nonzero().squeeze(1)
        rows = tj.index_select(0, hf // run)
        cols = sl.index_select(0, flat_idx.index_select(0, hf))
        out_lin.index_fill_(0, rows * L + cols, True)
        k0 = k1
    return out


def tube_mask_reference(trajectories: Tensor, points: Tensor, radius: float,
                        point_mask: Tensor | None = None) -> Tensor:
    """Algorithm 1 literally: a loop over proposals and waypoints, the set of points within
    ``radius`` of any waypoint. ``trajectories [B,N,M,F,2]``, ``points [B,L,2]`` ->
    ``[B,N,M,L]``. Slow; for tests and the benchmark baseline."""
    B, N, M, F, _ = trajectories.shape
    L = points.shape[1]
    if point_mask is None:
        point_mask = torch.ones(B, L, dtype=torch.bool)
    out = torch.zeros(B, N, M, L, dtype=torch.bool)
    for b in range(B):
        for n in range(N):
            for m in range(M):
                pooled: set[int] = set()
                for f in range(F):
                    dist = (points[b] - trajectories[b, n, m, f]).norm(dim=-1)
                    pooled.update((dist < radius).nonzero().flatten().tolist())
                for l in pooled:
                    if point_mask[b, l]:
                        out[b, n, m, l] = True
    return out


# --------------------------------------------------------------------------------------------
# Algorithm 2: distance-wise proposal grouping
# --------------------------------------------------------------------------------------------
def group_mask(trajectories: Tensor, scores: Tensor, distance: float, min_score: float,
               agent_mask: Tensor | None = None) -> Tensor:
    """Neighbour proposals grouped with each proposal (Algorithm 2 as a mask).

    Args:
        trajectories: ``[B,N,M,F,2]``.
        scores: ``[B,N,M]`` proposal probabilities.
        distance: ``D`` (>= 0).
        min_score: ``T`` (>= 0).
        agent_mask: ``[B,N]`` bool, valid agents (default all).

    Returns:
        ``[B,N,M,N,M]`` bool: entry ``[b,i,m,j,m']`` is True iff ``j != i``, agent ``j`` is valid,
        ``scores[b,j,m'] > min_score`` and ``min_f ||traj[b,i,m,f] - traj[b,j,m',f]|| <
        distance``.
    """
    if trajectories.dim() != 5 or trajectories.shape[-1] != 2:
        raise ValueError(f"group_mask(trajectories): expected shape [B,N,M,F,2], got "
                         f"{list(trajectories.shape)}")
    B, N, M = trajectories.shape[:3]
    b_idx = torch.arange(B, device=trajectories.device).repeat_interleave(N)
    n_idx = torch.arange(N, device=trajectories.device).repeat(B)
    out = group_mask_targets(trajectories, scores, b_idx, n_idx, distance, min_score, agent_mask)
    return out.reshape(B, N, M, N, M)


def group_mask_targets(trajectories: Tensor, scores: Tensor, b_idx: Tensor, n_idx: Tensor,
                       distance: float, min_score: float,
                       agent_mask: Tensor | None = None) -> Tensor:
    """:func:`group_mask` for a list of query agents ``(b_idx[t], n_idx[t])``, ``t < T``.

    Returns ``[T,M,N,M]``: row ``t`` is ``group_mask(...)[b_idx[t], n_idx[t]]``. Computed in
    chunks of query agents, so the ``[T,M,N,M,F]`` distances never exist at once.
    """
    _check_nonneg("group_mask(distance)", distance)
    _check_nonneg("group_mask(min_score)", min_score)
    B, N, M, F, _ = trajectories.shape
    if scores.shape != (B, N, M):
        raise ValueError(f"group_mask(scores): expected shape {[B, N, M]}, got "
                         f"{list(scores.shape)}")
    if agent_mask is None:
        agent_mask = torch.ones(B, N, dtype=torch.bool, device=trajectories.device)
    T = b_idx.shape[0]
    key_ok = agent_mask[:, :, None] & (scores > min_score)  # [B,N,M]
    out = torch.zeros(T, M, N, M, dtype=torch.bool, device=trajectories.device)
    d2 = float(distance) ** 2
    arange_n = torch.arange(N, device=trajectories.device)
    chunk = max(1, CHUNK_ELEMENTS // max(1, M * N * M * F))
    for start in range(0, T, chunk):
        b, n = b_idx[start:start + chunk], n_idx[start:start + chunk]
        q = trajectories[b, n]  # [Tc,M,F,2]
        keys = trajectories[b]  # [Tc,N,M,F,2]
        diff = q[:, :, None, None] - keys[:, None]  # [Tc,M,N,M,F,2]
        close = diff.square().sum(-1).amin(-1) < d2  # [Tc,M,N,M]
        ok = key_ok[b] & (n[:, None] != arange_n)[..., None]  # [Tc,N,M]
        out[start:start + chunk] = close & ok[:, None]
    return out


def group_mask_reference(trajectories: Tensor, scores: Tensor, distance: float,
                         min_score: float, agent_mask: Tensor | None = None) -> Tensor:
    """Algorithm 2 literally, with Python loops. For tests."""
    B, N, M, F, _ = trajectories.shape
    if agent_mask is None:
        agent_mask = torch.ones(B, N, dtype=torch.bool)
    out = torch.zeros(B, N, M, N, M, dtype=torch.bool)
    for b in range(B):
        for i in range(N):
            for m in range(M):
                for j in range(N):
                    if j == i or not agent_mask[b, j]:
                        continue
                    for mp in range(M):
                        if scores[b, j, mp] > min_score:
                            dist = min(float((trajectories[b, i, m, f]
                                              - trajectories[b, j, mp, f]).norm())
                                       for f in range(F))
                            if dist < distance:
                                out[b, i, m, j, mp] = True
    return out


# --------------------------------------------------------------------------------------------
# Attention over edge lists
# --------------------------------------------------------------------------------------------
def rank_within(group: Tensor, value: Tensor, num_groups: int) -> Tensor:
    """Rank of each entry's ``value`` among the entries of its ``group`` (0 = smallest)."""
    if group.numel() == 0:
        return group
    order = torch.argsort(group.double() * (float(value.max()) + 1.0) + value.double())
    counts = torch.bincount(group, minlength=num_groups)
    first = torch.cumsum(counts, 0) - counts
    rank = torch.empty_like(group)
    rank[order] = torch.arange(group.numel(), device=group.device) - first[group[order]]
    return rank


def edge_softmax(logits: Tensor, index: Tensor, num_groups: int) -> Tensor:
    """Softmax of ``logits [E,H]`` within groups ``index [E]`` (values in ``[0, num_groups)``)."""
    if logits.shape[0] == 0:
        return logits
    idx = index[:, None].expand_as(logits)
    gmax = logits.new_full((num_groups, logits.shape[1]), -torch.inf)
    gmax = gmax.scatter_reduce(0, idx, logits.detach(), reduce="amax", include_self=True)
    ex = (logits - gmax[index]).exp()
    denom = logits.new_zeros(num_groups, logits.shape[1]).index_add_(0, index, ex)
    return ex / denom[index]


def edge_attention(q: Tensor, k: Tensor, v: Tensor, query_index: Tensor,
                   num_queries: int) -> tuple[Tensor, Tensor]:
    """Multi-head attention over an edge list.

    Args:
        q: ``[E,H,C]`` the query of each edge's query; k, v: ``[E,H,C]`` each edge's key/value.
        query_index: ``[E]`` long, which query each edge belongs to.
        num_queries: ``Q``.

    Returns:
        ``([Q,H,C], [E,H])``: the attention value per query (zero for a query with no edge) and
        the attention weights.
    """
    scale = q.shape[-1] ** -0.5
    logits = (q * k).sum(-1) * scale  # [E,H]
    alpha = edge_softmax(logits, query_index, num_queries)
    out = v.new_zeros(num_queries, *v.shape[1:])
    out = out.index_add(0, query_index, alpha.unsqueeze(-1) * v)
    return out, alpha
