"""The neighbourhoods TRNet attends over, as slots, and masked attention over them.

One implementation serves eager training, evaluation and export. Each target gets ``P``
candidate map points and ``Q`` candidate neighbour proposals; each mode attends to its tube
points and grouped proposals among them through a mask (or, for a tube capped by
``max_tube_points`` when that is cheaper, through ``K`` slots of its own). The slot counts come
from the data in eager mode and from fixed caps in an exported graph:

* eager (``caps=None`` in :meth:`trnet.model.stage.RefinementStage.forward`): ``P`` and ``Q`` are
  the largest candidate counts of the targets at hand, and every tube and group is kept whole
  (a tube at most its ``max_tube_points`` nearest points): nothing is truncated, so the result
  is exactly Algorithms 1 and 2. Shapes depend on the data (one host sync per count).
* exported (``torch.export``, ONNX; :class:`trnet.deploy.export.DeployableHead`): the caps ``K``
  (``tube_k``), ``G`` (``group_k``), ``P`` (``tube_candidates``) and ``Q``
  (``group_candidates``) fix every shape, so the graph has dynamic batch, agents, targets and map
  points and no data-dependent shape; a tube or group beyond its cap keeps its nearest members.

Memory: no ``[T,M,F,L]`` tensor is ever built. Distances are running minima over the small static
axes (window centres, waypoints), in eager mode in blocks of at most :data:`BLOCK_ELEMENTS`
entries, so the largest temporaries are ``[T,L]``, ``[T,M,P]``, ``[T,M,N*M]`` and those blocks.

* :func:`tube_candidates` / :func:`tube_slots`: each target's candidate points (a cheap lower
  bound of the distance over all ``M`` modes, six window disks per mode), then each proposal's
  tube among them (the exact distance to its nearest waypoint), or its ``K`` nearest tube points
  (as ``max_tube_points`` ranks them). :func:`nearest_tube_points` is the same selection as
  slots (for statistics and tests).
* :func:`group_distances` / :func:`group_candidates` / :func:`select_group`: each target's
  candidate neighbour proposals (those grouped with any of its modes, nearest first), and per
  mode a mask of the grouped ones (Algorithm 2's condition; with a cap, its ``G`` nearest by the
  same min-over-steps distance). Keys and values are computed once per (target, candidate),
  shared by the target's modes. :func:`nearest_group_proposals` is the same selection as slots.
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
# waypoints per block in an exported graph (the small per-target axes: blocks of [T,M,P] and
# [T,M,N*M]; the tube bound over all L map points keeps one centre per step there)
EXPORT_BLOCK = 6
BLOCK_ELEMENTS = 1 << 18  # eager running minima take blocks of up to this many entries (1 MB)
EXP_FLOOR = -80.0  # shifted attention logits are clamped here before exp (see dense_attention)


@torch.library.custom_op("trnet::materialise", mutates_args=())
def _materialise(x: Tensor) -> Tensor:
    return x.clone(memory_format=torch.contiguous_format)


@_materialise.register_fake
def _(x: Tensor) -> Tensor:
    return torch.empty_like(x, memory_format=torch.contiguous_format)


_materialise.register_autograd(lambda ctx, grad: grad)


def fusing() -> bool:
    """True while ``torch.compile`` traces (not ``torch.export``): inductor fuses elementwise
    work, so a few forms below are chosen for it; eager and exported graphs keep the plain ones."""
    return torch.compiler.is_compiling() and not torch.compiler.is_exporting()


def materialise(x: Tensor) -> Tensor:
    """``x`` as a contiguous tensor of its own. Under ``torch.compile`` (not export) through an
    opaque op: inductor otherwise fuses the copy into its consumer, which then reads the strided
    source (x and y interleaved, gathered by target) and falls back to scalar code; from a buffer
    of its own the running minima vectorise along their contiguous axis."""
    if fusing():
        return torch.ops.trnet.materialise(x)
    return x.contiguous()


SMALL = 4  # attention parts with at most this many features: multiply-adds under torch.compile


def small_einsum(eq: str, a: Tensor, b: Tensor) -> Tensor:
    """``torch.einsum(eq, a, b)`` (two operands, no repeated or ellipsis axes); under
    ``torch.compile`` as a broadcast product summed over the contracted axes. For a contraction
    over a few entries (rotating by a 2x2 matrix, the 3 edge features) the matrix product is a
    batched GEMM with ``K <= 4``, an extern call there; as multiply-adds it fuses with its
    neighbours. Eager and exported graphs keep the einsum (there the broadcast product would be
    a large temporary)."""
    if not fusing():
        return torch.einsum(eq, a, b)
    ins, out = eq.replace(" ", "").split("->")
    ia, ib = ins.split(",")
    letters = list(dict.fromkeys(ia + ib))

    def spread(x: Tensor, idx: str) -> Tensor:
        x = x.permute(*[idx.index(c) for c in letters if c in idx])
        return x.reshape([x.shape[[c for c in letters if c in idx].index(c)]
                          if c in idx else 1 for c in letters])

    prod = spread(a, ia) * spread(b, ib)
    summed = [k for k, c in enumerate(letters) if c not in out]
    if summed:
        prod = prod.sum(summed)
    kept = [c for c in letters if c in out]
    return prod.permute(*[kept.index(c) for c in out])


def small_linear(lin: nn.Linear, x: Tensor) -> Tensor:
    """``lin(x)`` for a ``Linear`` with few inputs (the 2 coordinates of a point); under
    ``torch.compile`` as multiply-adds (see :func:`small_einsum`)."""
    if not fusing():
        return lin(x)
    w = lin.weight  # [out, in]
    y = x[..., 0:1] * w[:, 0]
    for i in range(1, w.shape[1]):
        y = y + x[..., i:i + 1] * w[:, i]
    return y if lin.bias is None else y + lin.bias


def _pad(x: Tensor, n: int, dim: int, value: float) -> Tensor:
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
    return min_sq_dist(points, centres).sqrt() - radius[:, None]


def _block(rows: int, n: int, export_block: int = 1) -> int:
    """How many of ``n`` steps of a running minimum to take at once over ``rows`` entries: all
    that fit :data:`BLOCK_ELEMENTS` in eager mode (fewer, larger kernels); a fixed
    ``export_block`` under ``torch.export`` (``n`` is static there, ``rows`` is not: a size
    computed from it would specialise the graph); one under ``torch.compile``, which fuses the
    loop."""
    if torch.compiler.is_exporting():
        return min(n, export_block)
    if torch.compiler.is_compiling() or any(isinstance(x, torch.SymInt) for x in (rows, n)):
        return 1
    return max(1, min(n, BLOCK_ELEMENTS // max(rows, 1)))


def min_sq_dist(points: Tensor, centres: Tensor) -> Tensor:
    """``points [T,L,2]``, ``centres [T,C,2]`` -> ``[T,L]``: the squared distance to the nearest
    centre, as a running minimum over blocks of centres (x and y apart; no ``[T,L,C]`` tensor
    beyond :data:`BLOCK_ELEMENTS`)."""
    px, py = points[..., 0].contiguous(), points[..., 1].contiguous()  # [T,L]
    cx, cy = (rearrange(centres[..., c], "t c -> c t 1").contiguous() for c in (0, 1))
    C = centres.shape[1]
    step = _block(points.shape[0] * points.shape[1], C)
    best = None
    for j in range(0, C, step):
        if step == 1:  # one centre: no reduction (what torch.compile and export see)
            d = (px - cx[j]).square_().add_((py - cy[j]).square_())
        else:
            d = (px - cx[j:j + step]).square_().add_((py - cy[j:j + step]).square_()).amin(0)
        best = d if best is None else torch.minimum(best, d, out=best)
    assert best is not None
    return best


def nearest_waypoint(traj: Tensor, points: Tensor) -> tuple[Tensor, Tensor]:
    """``traj [T,M,F,2]``, ``points [T,M,P,2]`` -> squared distance ``[T,M,P]`` from each point
    to its nearest waypoint of that mode, and that waypoint's index ``[T,M,P]`` (the first, on a
    tie). A running minimum over blocks of ``F`` (no ``[T,M,P,F]`` tensor beyond
    :data:`BLOCK_ELEMENTS`)."""
    px, py = points[..., 0].contiguous(), points[..., 1].contiguous()  # [T,M,P]
    tx, ty = (rearrange(traj[..., c], "t m f -> f t m 1").contiguous() for c in (0, 1))
    F = traj.shape[2]
    step = _block(points.shape[0] * points.shape[1] * points.shape[2], F, EXPORT_BLOCK)
    best = arg = None
    for f in range(0, F, step):
        a: Tensor | int
        if step == 1:  # one step: no reduction (what torch.compile and export see)
            d, a = (px - tx[f]).square_().add_((py - ty[f]).square_()), f
        else:
            d = (px - tx[f:f + step]).square_().add_((py - ty[f:f + step]).square_())
            d, a = d.min(0)  # the first minimum within the block
            a = a + f
        if best is None or arg is None:
            best = d
            arg = a if isinstance(a, Tensor) else torch.full_like(d, a, dtype=torch.long)
        else:
            closer = d < best  # strict: an earlier block keeps a tie
            best = torch.where(closer, d, best)
            arg = torch.where(closer, a, arg)
    assert best is not None and arg is not None
    return best, arg


def _gather_points(points: Tensor, index: Tensor) -> Tensor:
    """``points [T,L,C]``, ``index [T,...]`` into ``L`` -> ``[T,...,C]``."""
    C = points.shape[-1]
    flat = index.flatten(1)
    out = torch.gather(points, 1, flat[..., None].expand(-1, -1, C))
    return out.reshape(*index.shape, C)


def tube_candidates(traj: Tensor, points: Tensor, point_mask: Tensor, radius: float,
                    candidates: int | None) -> tuple[Tensor, Tensor, Tensor]:
    """Each target's ``P`` candidate points: the valid points with the smallest
    :func:`tube_lower_bound`, among those whose bound is inside the radius.

    Args: ``traj [T,M,F,2]``; ``points [T,L,2]`` in the same frame (any frame: distances only; one
    centred on the target keeps float error small); ``point_mask [T,L]``; ``candidates``: ``P``,
    or ``None`` for as many as the target with the most has (at least 1; eager mode only: a
    shape taken from the data).

    Returns ``index [T,P]`` into ``L`` (0 where empty), ``ok [T,P]`` and the points ``[T,P,2]``
    (zero where empty), nearest first (so ``ok`` is a prefix of each row). Every point of every
    tube of a target is a candidate unless more than ``P`` points pass the bound."""
    lb = tube_lower_bound(traj, points)  # [T,L]
    passes = point_mask & (lb < radius + MARGIN)
    if candidates is None:
        candidates = max(1, int(passes.sum(1).max())) if passes.numel() else 1
    pts = points
    if torch.compiler.is_exporting() or candidates > points.shape[1]:
        # pad L by P invalid points so that top-P always exists (also for L < P or L == 0)
        pts, lb = _pad(points, candidates, 1, 0.0), _pad(lb, candidates, 1, torch.inf)
        passes = _pad(passes, candidates, 1, False)
    lb = torch.where(passes, lb, torch.inf)
    lb_c, cand = lb.topk(candidates, dim=1, largest=False)  # [T,P]
    cand_ok = torch.isfinite(lb_c)
    cand_pts = torch.where(cand_ok[..., None], _gather_points(pts, cand), 0.0)
    return torch.where(cand_ok, cand, 0), cand_ok, cand_pts


def tube_slots(traj: Tensor, cand_pts: Tensor, cand_ok: Tensor, radius: float, k: int | None,
               static: bool) -> tuple[Tensor, Tensor, Tensor | None]:
    """Each proposal's tube among its target's candidates, or its ``k`` nearest tube points.

    ``traj [T,M,F,2]``, ``cand_pts [T,P,2]``, ``cand_ok [T,P]`` (:func:`tube_candidates`).
    ``k``: the most points a tube keeps (``None``: all). ``static``: ``k`` is a fixed cap and
    every shape is fixed by it (an exported graph); otherwise (eager) the tubes are kept whole
    when none exceeds ``k``, and ``k`` slots are used only where one does.

    Returns ``(mask, nearest, slot)``: with ``slot = None``, ``mask [T,M,P]`` says which
    candidates are each mode's (kept) tube points and ``nearest [T,M,P]`` each candidate's
    nearest waypoint of the mode (the first on a tie); with ``slot [T,M,K]`` (into ``P``, used
    when ``M*K < P``: fewer slots than the shared candidates) the mode's own ``K`` slots, nearest
    first, ``mask [T,M,K]`` the filled ones and ``nearest [T,M,K]``. A point is in the tube iff
    its squared distance to a waypoint is below ``radius**2`` (:func:`trnet.model.masks.tube_mask`
    decides the same)."""
    M, P = traj.shape[1], cand_pts.shape[1]
    d2, nearest = nearest_waypoint(traj, cand_pts[:, None].expand(-1, M, -1, -1))  # [T,M,P]
    inside = cand_ok[:, None] & (d2 < radius * radius)
    if not static and (k is None or inside.numel() == 0 or int(inside.sum(-1).max()) <= k):
        return inside, nearest, None  # nothing to cut
    assert k is not None
    k = min(k, P)
    d2_k, slot = torch.where(inside, d2, torch.inf).topk(k, dim=2, largest=False)  # [T,M,K]
    kept = torch.isfinite(d2_k)
    if M * k < P:  # empty slots point at candidate 0 (so a prefix of the candidates holds all)
        return (kept, torch.where(kept, torch.gather(nearest, 2, slot), 0),
                torch.where(kept, slot, 0))
    return torch.zeros_like(inside).scatter(2, slot, kept), nearest, None


def select_nearest(traj: Tensor, cand_pts: Tensor, cand_ok: Tensor, radius: float, k: int
                   ) -> tuple[Tensor, Tensor, Tensor]:
    """Which candidates are each proposal's ``k`` nearest tube points.

    ``traj [T,M,F,2]``, ``cand_pts [T,P,2]``, ``cand_ok [T,P]`` -> ``selected [T,M,P]`` bool,
    ``dist [T,M,P]`` (to the nearest waypoint) and ``nearest [T,M,P]`` (that waypoint's index)."""
    M = traj.shape[1]
    d2, nearest = nearest_waypoint(traj, cand_pts[:, None].expand(-1, M, -1, -1))  # [T,M,P]
    inside = cand_ok[:, None] & (d2 < radius * radius)
    d2_k, slot = torch.where(inside, d2, torch.inf).topk(k, dim=2, largest=False)  # [T,M,K]
    selected = torch.zeros_like(inside).scatter(2, slot, torch.isfinite(d2_k))
    return selected, torch.where(inside, d2, 0.0).sqrt(), nearest


def nearest_tube_points(traj: Tensor, points: Tensor, point_mask: Tensor, radius: float,
                        k: int, candidates: int) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """Each proposal's ``k`` nearest map points inside its tube, as slots.

    Args: as :func:`tube_candidates`, and ``k``: ``K <= P`` slots per proposal.

    Returns ``index [T,M,K]`` into ``L`` (0 in an empty slot), ``valid [T,M,K]``, ``dist
    [T,M,K]`` and ``nearest [T,M,K]`` (see :func:`select_nearest`); empty slots hold zeros.
    (The model attends over the candidates with the ``selected`` mask instead; this form is for
    statistics and tests.)"""
    M = traj.shape[1]
    cand, cand_ok, cand_pts = tube_candidates(traj, points, point_mask, radius, candidates)
    selected, dist, nearest = select_nearest(traj, cand_pts, cand_ok, radius, k)
    key = torch.where(selected, dist, torch.inf)
    d_k, slot = key.topk(k, dim=2, largest=False)
    valid = torch.isfinite(d_k)
    index = torch.where(valid, torch.gather(cand[:, None].expand(-1, M, -1), 2, slot), 0)
    return (index, valid, torch.where(valid, d_k, 0.0),
            torch.where(valid, torch.gather(nearest, 2, slot), 0))


def group_distances(own: Tensor, traj: Tensor, scores: Tensor, agent_mask: Tensor,
                    b_idx: Tensor, n_idx: Tensor, distance: float, min_score: float) -> Tensor:
    """``[T,M,N*M]``: the squared distance ``min_f ||own_f - traj_f||**2`` from each of the
    targets' proposals to every proposal ``(agent, mode)`` of its scene (flattened
    ``agent * M + mode``), ``inf`` where Algorithm 2 does not group them: the same agent, an
    invalid one, a score not above ``min_score``, or not closer than ``distance``.

    Args: ``own [T,M,F,2]`` the targets' proposals; ``traj [B,N,M,F,2]``, ``scores [B,N,M]``,
    ``agent_mask [B,N]`` every agent's; ``b_idx, n_idx [T]`` the targets. A running minimum over
    ``F``, x and y apart: no ``[T,M,N*M,F]`` tensor."""
    T, M, F, _ = own.shape
    N = traj.shape[1]
    other = torch.arange(N, device=own.device)[None] != n_idx[:, None]  # [T,N]
    ok = (agent_mask[b_idx] & other)[..., None] & (scores[b_idx] > min_score)  # [T,N,M]
    ok = ok.reshape(T, 1, N * M)
    # [F,T,1,N*M] keys and [F,T,M,1] queries, in blocks of steps. The scene's proposals are
    # laid out once, planar ([2,F,B,1,N*M]), then each target's scene is taken: the inner axis
    # N*M stays contiguous (see materialise)
    keys = materialise(rearrange(traj, "b n m f c -> c f b 1 (n m)"))
    kx, ky = (keys[c][:, b_idx].contiguous() for c in (0, 1))
    qx, qy = (rearrange(own[..., c], "t m f -> f t m 1").contiguous() for c in (0, 1))
    step = _block(T * M * N * M, F)
    best = None
    for f in range(0, F, step):
        if step == 1:
            d = (qx[f] - kx[f]).square_().add_((qy[f] - ky[f]).square_())
        else:
            d = (qx[f:f + step] - kx[f:f + step]).square_().add_(
                (qy[f:f + step] - ky[f:f + step]).square_()).amin(0)
        best = d if best is None else torch.minimum(best, d, out=best)  # [T,M,N*M]
    assert best is not None
    return torch.where(ok & (best < distance * distance), best, torch.inf)


def group_candidates(d2: Tensor, candidates: int | None) -> tuple[Tensor, Tensor]:
    """Each target's ``Q`` (``candidates``) candidate neighbour proposals: those grouped with any
    of its modes, nearest first (by the distance to the nearest of its modes). ``None``: as many
    as the target with the most has (at least 1; eager mode only).

    ``d2 [T,M,N*M]`` from :func:`group_distances` -> ``index [T,Q]`` into ``N*M`` (0 where
    empty) and ``d2_c [T,M,Q]``, the candidates' distances per mode (``inf`` where a mode does not
    group it, and in every empty slot). Every grouped proposal of a target is a candidate unless
    more than ``Q`` are."""
    lb = d2.amin(1)  # [T,N*M]
    if candidates is None:  # as many as the most of any target (<= N*M: no padding needed)
        candidates = max(1, int(torch.isfinite(lb).sum(1).max())) if lb.numel() else 1
    if torch.compiler.is_exporting() or candidates > d2.shape[2]:
        d2, lb = _pad(d2, candidates, 2, torch.inf), _pad(lb, candidates, 1, torch.inf)
    lb, index = lb.topk(candidates, dim=1, largest=False)  # [T,Q]
    ok = torch.isfinite(lb)
    index = torch.where(ok, index, 0)
    d2_c = torch.gather(d2, 2, index[:, None].expand(-1, d2.shape[1], -1))
    return index, torch.where(ok[:, None], d2_c, torch.inf)


def select_group(d2_c: Tensor, k: int) -> Tensor:
    """``d2_c [T,M,Q]`` -> ``[T,M,Q]`` bool: each mode's ``k`` nearest grouped candidates."""
    d2_k, slot = _pad(d2_c, k, 2, torch.inf).topk(k, dim=2, largest=False)  # [T,M,G]
    chosen = torch.zeros(*d2_c.shape[:2], d2_c.shape[2] + k, dtype=torch.bool,
                         device=d2_c.device).scatter(2, slot, torch.isfinite(d2_k))
    return chosen[..., :d2_c.shape[2]]


def nearest_group_proposals(own: Tensor, traj: Tensor, scores: Tensor, agent_mask: Tensor,
                            b_idx: Tensor, n_idx: Tensor, distance: float, min_score: float,
                            k: int, candidates: int | None = None
                            ) -> tuple[Tensor, Tensor, Tensor]:
    """Each proposal's ``k`` nearest grouped neighbour proposals (Algorithm 2), as slots.

    Args: as :func:`group_distances`; ``candidates``: the per-target cap ``Q`` of
    :func:`group_candidates` (``None``: no cap, ``N*M``).

    Returns ``agent [T,M,G]``, ``mode [T,M,G]`` (0 in an empty slot) and ``valid [T,M,G]``:
    neighbour proposal ``(agent, mode)`` is grouped with the query iff it is another valid agent,
    its score is above ``min_score`` and ``min_f ||own_f - traj_f||**2 < distance**2``. (The model
    attends over the candidates with the :func:`select_group` mask instead; this form is for
    statistics and tests.)
    """
    M, N = own.shape[1], traj.shape[1]
    d2 = group_distances(own, traj, scores, agent_mask, b_idx, n_idx, distance, min_score)
    index, d2_c = group_candidates(d2, N * M if candidates is None else candidates)
    key = torch.where(select_group(d2_c, k), d2_c, torch.inf)
    d_k, slot = _pad(key, k, 2, torch.inf).topk(k, dim=2, largest=False)  # [T,M,G]
    valid = torch.isfinite(d_k)
    flat = torch.gather(_pad(index[:, None].expand(-1, M, -1), k, 2, 0), 2, slot)
    flat = torch.where(valid, flat, 0)
    return flat // M, flat % M, valid


def dense_attention(q: Tensor, parts: Sequence[tuple[nn.Linear, nn.Linear, Tensor]],
                    mask: Tensor) -> Tensor:
    """Multi-head attention of ``M`` queries per row over the row's ``P`` slots.

    Args:
        q: ``[T,M,H,C]`` queries (``M`` per row: a target's modes, or 1).
        parts: ``(lin_k, lin_v, u)`` with ``u`` either ``[T,P,d_i]`` (shared by the row's
            queries) or ``[T,M,P,d_i]``: the keys are ``sum_i lin_k(u_i)`` and the values
            ``sum_i lin_v(u_i)``, split into ``H`` heads of ``C`` channels.
        mask: ``[T,M,P]`` bool, the slots each query attends to.

    Returns ``[T,M,H,C]``; a query with no slot gets zero (as :func:`trnet.ops.edge_attention`).

    The same numbers as projecting every slot, reassociated: the logit is ``q_h . W_k[h] u =
    (W_k[h]^T q_h) . u`` (the key bias adds the same ``q_h . b_h`` to every slot of a query, and
    softmax ignores it), and the value is ``W_v[h] (sum_p alpha_p u_p) + b_v[h] sum_p alpha_p``.
    That costs ``T*M*P*H*d`` instead of ``T*M*P*d*d``, and a shared ``u`` is read once per row.
    """
    H, C = q.shape[2:]
    logits = None
    for lin_k, _, u in parts:
        ein = small_einsum if u.shape[-1] <= SMALL else torch.einsum  # the 3 edge features
        qk = ein("tmhc,hcd->tmhd", q, lin_k.weight.reshape(H, C, -1))
        eq = "tpd,tmhd->tpmh" if u.dim() == 3 else "tmpd,tmhd->tpmh"
        part = ein(eq, u, qk)
        logits = part if logits is None else logits + part
    assert logits is not None
    logits = logits * C ** -0.5  # [T,P,M,H]
    m = rearrange(mask, "t m p -> t p m")[..., None]
    logits = torch.where(m, logits, torch.finfo(logits.dtype).min)
    # exp below -87 underflows float32 and takes a slow path on CPU (10x): clamp the shifted
    # logits first; a slot 80 below the row's best weighs < 2e-35 either way
    shifted = (logits - logits.amax(1, keepdim=True)).clamp_min(EXP_FLOOR)
    ex = torch.where(m, shifted.exp(), 0.0)
    alpha = ex / ex.sum(1, keepdim=True).clamp_min(torch.finfo(ex.dtype).tiny)  # [T,P,M,H]
    out = None
    for _, lin_v, u in parts:
        ein = small_einsum if u.shape[-1] <= SMALL else torch.einsum
        eq = "tpmh,tpd->tmhd" if u.dim() == 3 else "tpmh,tmpd->tmhd"
        pooled = ein(eq, alpha, u)
        part = ein("tmhd,hcd->tmhc", pooled, lin_v.weight.reshape(H, C, -1))
        if lin_v.bias is not None:
            part = part + alpha.sum(1)[..., None] * lin_v.bias.reshape(H, C)
        out = part if out is None else out + part
    assert out is not None
    return out
