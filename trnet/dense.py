"""The static-shape mode (``TRNetConfig.attention = "dense"``): fixed-K neighbours and masked
attention over them.

Every tensor here has a shape fixed by the ``T`` targets, ``M`` modes, ``F`` steps, ``N`` agents,
``L`` map points and the caps ``K`` (``tube_k``), ``G`` (``group_k``) and ``P``
(``tube_candidates``); no shape depends on the data's values, so a stage built from these
functions exports (``torch.export``, ONNX) with dynamic batch, agents and map points.

Memory: no ``[T,M,F,L]`` tensor is ever built. Distances are running minima over the small static
axes (window centres, waypoints), so the largest temporaries are ``[T,L]`` and ``[T,M,P]``.

* :func:`nearest_tube_points`: each proposal's ``K`` nearest map points inside its tube (by the
  distance to the proposal's nearest waypoint, as ``max_tube_points`` ranks them). A cheap lower
  bound (window disks of all ``M`` modes) first keeps each target's ``P`` best candidates; when no
  target has more than ``P`` points with a lower bound inside the radius, and no tube more than
  ``K`` points, the result is exactly the edge-list tube.
* :func:`nearest_group_proposals`: each proposal's ``G`` nearest grouped neighbour proposals
  (Algorithm 2's condition, ranked by the same min-over-steps distance).
* :func:`dense_attention`: attention of each query over its slots, with a mask, computed without
  projecting every slot's key and value (see its docstring).
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from einops import rearrange
from torch import Tensor, nn

WINDOWS = 6  # window disks per mode in the lower bound (each of about F/6 waypoints)
MARGIN = 1e-4  # metres added to the radius in the lower-bound test (float rounding)


def _pad(x: Tensor, n: int, dim: int, value: float | bool | int) -> Tensor:
    """Append ``n`` entries equal to ``value`` along ``dim``."""
    shape = list(x.shape)
    shape[dim] = n
    return torch.cat([x, x.new_full(shape, value)], dim)


def window_disks(traj: Tensor, windows: int = WINDOWS) -> tuple[Tensor, Tensor]:
    """``traj [T,M,F,2]`` -> window centres ``[T,M*W,2]`` (windows of ``w = ceil(F/windows)``
    waypoints, ``W = ceil(F/w)``) and ``[T]``, the largest distance of any waypoint of a target
    from its window's centre."""
    T, M, F, _ = traj.shape
    w = max(1, -(-F // windows))
    W = -(-F // w)
    if W * w > F:
        traj = torch.cat([traj, traj[:, :, -1:].expand(-1, -1, W * w - F, -1)], 2)
    win = traj.reshape(T, M, W, w, 2)
    centres = win.mean(3)
    radius = (win - centres.unsqueeze(3)).norm(dim=-1).flatten(1).amax(1)
    return centres.reshape(T, M * W, 2), radius


def tube_lower_bound(traj: Tensor, points: Tensor) -> Tensor:
    """``traj [T,M,F,2]``, ``points [T,L,2]`` -> ``[T,L]``: a lower bound, over all ``M`` modes,
    of the distance from each point to the target's nearest waypoint."""
    centres, radius = window_disks(traj)
    px, py = points.unbind(-1)
    d2 = None
    for j in range(centres.shape[1]):
        dj = (px - centres[:, j, 0:1]).square() + (py - centres[:, j, 1:2]).square()
        d2 = dj if d2 is None else torch.minimum(d2, dj)
    assert d2 is not None
    return d2.sqrt() - radius[:, None]


def nearest_waypoint(traj: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """``traj [T,M,F,2]``, ``points [T,M,P,2]`` -> squared distance ``[T,M,P]`` from each point
    to its nearest waypoint of that mode, and that waypoint's index ``[T,M,P]`` (the first, on a
    tie). A running minimum over ``F``: no ``[T,M,P,F]`` tensor."""
    px, py = points.unbind(-1)
    best = arg = None
    for f in range(traj.shape[2]):
        d = (px - traj[:, :, f, 0:1]).square() + (py - traj[:, :, f, 1:2]).square()
        if best is None:
            best, arg = d, torch.zeros_like(d, dtype=torch.long)
        else:
            closer = d < best
            best = torch.where(closer, d, best)
            arg = torch.where(closer, f, arg)
    assert best is not None and arg is not None
    return best, arg


def _gather_points(points: Tensor, index: Tensor) -> Tensor:
    """``points [T,L,C]``, ``index [T,...]`` into ``L`` -> ``[T,...,C]``."""
    T, C = points.shape[0], points.shape[-1]
    flat = index.flatten(1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, C))
    return out.reshape(*index.shape, C)


def nearest_tube_points(traj: Tensor, points: Tensor, point_mask: Tensor, radius: float,
                        k: int, candidates: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Each proposal's ``k`` nearest map points inside its tube.

    Args:
        traj: ``[T,M,F,2]`` each target's proposals.
        points: ``[T,L,2]`` its scene's map points, in the same frame (any frame: distances
            only; a frame centred on the target keeps float error small).
        point_mask: ``[T,L]`` bool, valid points.
        radius: the tube radius.
        k: ``K`` slots per proposal; candidates: ``P >= K`` candidate points per target.

    Returns:
        ``index [T,M,K]`` into ``L`` (0 in an empty slot), ``valid [T,M,K]`` bool, ``dist
        [T,M,K]`` (distance to the nearest waypoint) and ``nearest [T,M,K]`` (that waypoint's
        index). Empty slots hold zeros. A point is in the tube iff its squared distance to a
        waypoint is below ``radius**2``, exactly as :func:`trnet.ops.tube_mask` decides.
    """
    T, M, F, _ = traj.shape
    # Pad L by P invalid points so that top-P always exists (also for L < P or L == 0).
    pts = _pad(points, candidates, 1, 0.0)
    ok = _pad(point_mask, candidates, 1, False)
    lb = tube_lower_bound(traj, pts)  # [T,L+P]
    lb = torch.where(ok & (lb < radius + MARGIN), lb, torch.inf)
    lb_c, cand = lb.topk(candidates, dim=1, largest=False)  # [T,P]
    cand_ok = torch.isfinite(lb_c)
    cand_pts = torch.where(cand_ok[..., None], _gather_points(pts, cand), 0.0)  # [T,P,2]
    d2, arg = nearest_waypoint(traj, cand_pts[:, None].expand(-1, M, -1, -1))  # [T,M,P]
    inside = cand_ok[:, None] & (d2 < radius * radius)
    d2_k, slot = torch.where(inside, d2, torch.inf).topk(k, dim=2, largest=False)  # [T,M,K]
    valid = torch.isfinite(d2_k)
    index = torch.gather(cand[:, None].expand(-1, M, -1), 2, slot)
    index = torch.where(valid, index, 0)
    dist = torch.where(valid, d2_k, 0.0).sqrt()
    nearest = torch.where(valid, torch.gather(arg, 2, slot), 0)
    return index, valid, dist, nearest


def nearest_group_proposals(own: Tensor, traj: Tensor, scores: Tensor, agent_mask: Tensor,
                            b_idx: Tensor, n_idx: Tensor, distance: float, min_score: float,
                            k: int) -> tuple[Tensor, Tensor, Tensor]:
    """Each proposal's ``k`` nearest grouped neighbour proposals (Algorithm 2).

    Args:
        own: ``[T,M,F,2]`` the targets' proposals; traj ``[B,N,M,F,2]``, scores ``[B,N,M]``,
            agent_mask ``[B,N]`` every agent's; ``b_idx, n_idx [T]`` the targets.

    Returns ``agent [T,M,G]``, ``mode [T,M,G]`` (0 in an empty slot) and ``valid [T,M,G]``:
    neighbour proposal ``(agent, mode)`` is grouped with the query iff it is another valid agent,
    its score is above ``min_score`` and ``min_f ||own_f - traj_f||**2 < distance**2``.
    """
    T, M, F, _ = own.shape
    N = traj.shape[1]
    other = torch.arange(N, device=own.device)[None] != n_idx[:, None]  # [T,N]
    ok = (agent_mask[b_idx] & other)[..., None] & (scores[b_idx] > min_score)  # [T,N,M]
    ok = ok.reshape(T, 1, N * M)
    best = None
    for f in range(F):
        keys = traj[:, :, :, f][b_idx].reshape(T, 1, N * M, 2)
        d = (own[:, :, f, None, 0] - keys[..., 0]).square() + (
            own[:, :, f, None, 1] - keys[..., 1]).square()  # [T,M,N*M]
        best = d if best is None else torch.minimum(best, d)
    assert best is not None
    close = torch.where(ok & (best < distance * distance), best, torch.inf)
    d_k, slot = _pad(close, k, 2, torch.inf).topk(k, dim=2, largest=False)  # [T,M,G]
    valid = torch.isfinite(d_k)
    slot = torch.where(valid, slot, 0)
    return slot // M, slot % M, valid


def dense_attention(q: Tensor, parts: Sequence[tuple[nn.Linear, nn.Linear, Tensor]],
                    mask: Tensor) -> Tensor:
    """Multi-head attention of each query over its ``K`` slots.

    Args:
        q: ``[Q,H,C]`` queries.
        parts: ``(lin_k, lin_v, u)`` with ``u [Q,K,d_i]``: the keys are ``sum_i lin_k(u_i)`` and
            the values ``sum_i lin_v(u_i)``, split into ``H`` heads of ``C`` channels.
        mask: ``[Q,K]`` bool, the slots that exist.

    Returns ``[Q,H,C]``; a query with no slot gets zero (as :func:`trnet.ops.edge_attention`).

    The same numbers as projecting every slot, reassociated: the logit is ``q_h . W_k[h] u =
    (W_k[h]^T q_h) . u`` (the key bias adds the same ``q_h . b_h`` to every slot of a query, and
    softmax ignores it), and the value is ``W_v[h] (sum_k alpha_k u_k) + b_v[h] sum_k alpha_k``.
    That costs ``Q*K*H*d`` instead of ``Q*K*d*d``.
    """
    Q, H, C = q.shape
    logits = None
    for lin_k, _, u in parts:
        qk = torch.einsum("qhc,hcd->qhd", q, lin_k.weight.reshape(H, C, -1))
        part = torch.einsum("qkd,qhd->qkh", u, qk)
        logits = part if logits is None else logits + part
    assert logits is not None
    logits = logits * C ** -0.5
    m = mask[..., None]
    logits = torch.where(m, logits, torch.finfo(logits.dtype).min)
    ex = torch.where(m, (logits - logits.amax(1, keepdim=True)).exp(), 0.0)
    alpha = ex / ex.sum(1, keepdim=True).clamp_min(torch.finfo(ex.dtype).tiny)  # [Q,K,H]
    out = None
    for _, lin_v, u in parts:
        pooled = torch.einsum("qkh,qkd->qhd", alpha, u)
        part = torch.einsum("qhd,hcd->qhc", pooled, lin_v.weight.reshape(H, C, -1))
        if lin_v.bias is not None:
            part = part + alpha.sum(1)[..., None] * lin_v.bias.reshape(H, C)
        out = part if out is None else out + part
    assert out is not None
    return out


def flatten_slots(x: Tensor) -> Tensor:
    """``[T,M,K,...]`` -> ``[T*M,K,...]`` (one row per query)."""
    return rearrange(x, "t m k ... -> (t m) k ...")
