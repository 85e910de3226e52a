"""HiVT input fields from trnet scenes and batches, following HiVT's Argoverse preprocessing.

The conventions (official ``datasets/argoverse_v1_dataset.py``):

* ``T = 20`` historical steps and ``H = 30`` future steps around the current step ``T-1``.
* Agents: every agent observed at some historical step, in the scene's agent order.
* The scene is centred and rotated: ``origin`` is the centring agent's current position and
  ``theta`` its heading (from its last displacement); ``positions = (xy - origin) @ R(theta)``,
  zero where unobserved. The official code centres on the AV; here the default is the target
  (``center="target"``), ``center="av"`` follows the official choice when the scene marks its AV.
  HiVT is invariant to this choice (every input is relative and rotated per agent), so only
  rounding differs.
* ``padding_mask`` is True where an agent is unobserved; its whole future is padding when it is
  unobserved at the current step or observed at fewer than 2 historical steps.
* ``x``: displacements ``p[t] - p[t-1]``, zero at ``t = 0`` and where either step is unobserved;
  ``bos_mask[t]``: observed at ``t`` but not at ``t-1`` (or at ``t = 0``).
* ``rotate_angles``: the direction of the last displacement between the last two observed
  historical steps (0 with fewer than 2).
* ``y``: ``p[T-1+k] - p[T-1]``, zero where padded.
* ``edge_index``: the fully connected directed agent graph (all ordered pairs).
* Lanes: one vector per pair of consecutive points of each lane polyline (``lane_types``; the
  navigation map's ``ROAD_CENTERLINE`` polylines are resampled road points), with an edge to
  every agent observed at the current step whose position lies within ``local_radius`` of the
  vector's start (``lane_actor_vectors = start - agent``). Vectors with no edge change nothing
  in HiVT's output and are left out (counted in ``report["lane_vectors_without_agent"]``).
  ``is_intersections``, ``turn_directions`` and ``traffic_controls`` are zero: trnet scenes
  (and the navigation map) carry no such attributes. A scene with no map has zero lanes.

Batching concatenates scenes into one graph, like PyG: indices are offset, ``batch`` ``[N]``
gives each agent's scene and ``ptr`` ``[B+1]`` the scene boundaries. ``slot`` ``[N]`` is each
agent's index in the padded ``[B,N_pad,...]`` layout (see :func:`to_padded`).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import Tensor

from trnet.adapters.hivt.inputs import empty_lanes, get_field
from trnet.point_types import LANE_CENTERLINE, ROAD_CENTERLINE

DEFAULT_LANE_TYPES = (LANE_CENTERLINE, ROAD_CENTERLINE)
PER_SCENE_INDEX_KEYS = ("agent_index", "av_index")


# --- the per-agent fields -----------------------------------------------------------------------
def agent_fields(positions: Tensor, valid: Tensor, historical_steps: int) -> dict[str, Tensor]:
    """HiVT's per-agent fields from tracks already in the HiVT frame.

    Args:
        positions: ``[N,T+H,2]`` float, any value where unobserved.
        valid: ``[N,T+H]`` bool.

    Returns ``x`` ``[N,T,2]``, ``positions`` ``[N,T+H,2]`` (zero where unobserved), ``y``
    ``[N,H,2]``, ``padding_mask`` ``[N,T+H]``, ``bos_mask`` ``[N,T]``, ``rotate_angles`` ``[N]``.
    """
    T = historical_steps
    N, W, _ = positions.shape
    if W < T:
        raise ValueError(f"agent_fields(positions): expected at least {T} steps, got {W}")
    pos = torch.where(valid.unsqueeze(-1), positions, torch.zeros_like(positions))
    padding = ~valid
    hist_count = valid[:, :T].sum(-1)
    no_future = padding[:, T - 1] | (hist_count < 2)
    padding[:, T:] |= no_future.unsqueeze(-1)
    # the last two observed historical steps
    steps = torch.arange(T, device=pos.device).expand(N, T)
    obs = torch.where(valid[:, :T], steps, torch.full_like(steps, -1))
    last2 = obs.topk(2, dim=-1).values if T >= 2 else obs.expand(N, 2)
    i1, i0 = last2[:, 0].clamp(min=0), last2[:, 1].clamp(min=0)
    rows = torch.arange(N, device=pos.device)
    heading_vec = pos[rows, i1] - pos[rows, i0]
    rotate_angles = torch.where(hist_count >= 2, torch.atan2(heading_vec[:, 1], heading_vec[:, 0]),
                                torch.zeros(N, device=pos.device, dtype=pos.dtype))
    bos = torch.zeros(N, T, dtype=torch.bool, device=pos.device)
    bos[:, 0] = ~padding[:, 0]
    bos[:, 1:] = padding[:, : T - 1] & ~padding[:, 1:T]
    x = torch.zeros(N, T, 2, dtype=pos.dtype, device=pos.device)
    gap = (padding[:, : T - 1] | padding[:, 1:T]).unsqueeze(-1)
    x[:, 1:] = torch.where(gap, torch.zeros_like(x[:, 1:]), pos[:, 1:T] - pos[:, : T - 1])
    fut_pad = (padding[:, T - 1: T] | padding[:, T:]).unsqueeze(-1)
    y = torch.where(fut_pad, torch.zeros_like(pos[:, T:]), pos[:, T:] - pos[:, T - 1: T])
    return {"x": x, "positions": pos, "y": y, "padding_mask": padding, "bos_mask": bos,
            "rotate_angles": rotate_angles}


def full_edge_index(n: int, device: torch.device | str = "cpu") -> Tensor:
    """``[2, n(n-1)]`` every ordered pair ``(j, i)``, ``j != i``, source-major (as
    ``itertools.permutations``)."""
    idx = torch.arange(n, device=device)
    src, dst = torch.meshgrid(idx, idx, indexing="ij")
    keep = src != dst
    return torch.stack((src[keep], dst[keep]))


# --- lanes --------------------------------------------------------------------------------------
def lane_segments(polylines: Sequence[np.ndarray], types: Sequence[int],
                  lane_types: Sequence[int], report: Counter) -> tuple[np.ndarray, np.ndarray,
                                                                       np.ndarray]:
    """Consecutive-point vectors of the polylines whose type is in ``lane_types``.

    Returns ``starts`` ``[L,2]``, ``vectors`` ``[L,2]`` (float64) and their point ``types``
    ``[L]``. Polylines of other types and single-point polylines are counted in ``report``.
    """
    starts, vecs, kinds = [], [], []
    allowed = {int(t) for t in lane_types}
    for poly, kind in zip(polylines, types):
        p = np.asarray(poly).reshape(-1, 2)
        if int(kind) not in allowed:
            report["polylines_not_lanes"] += 1
            continue
        if len(p) < 2:
            report["lane_polylines_single_point"] += 1
            continue
        starts.append(p[:-1])
        vecs.append(p[1:] - p[:-1])
        kinds.append(np.full(len(p) - 1, int(kind), np.int64))
    if not starts:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)
    return np.concatenate(starts), np.concatenate(vecs), np.concatenate(kinds)


def lane_fields(starts: Tensor, vectors: Tensor, kinds: Tensor, actor_pos: Tensor,
                actor_now: Tensor, radius: float, report: Counter) -> dict[str, Tensor]:
    """The lane fields for one scene, in the HiVT frame.

    Args:
        starts, vectors: ``[L,2]`` lane vector starts and vectors; kinds: ``[L]`` point types.
        actor_pos: ``[N,2]`` agent positions at the current step; actor_now: ``[N]`` observed.

    Edges are every (lane vector, observed agent) pair with ``|start - agent| < radius``,
    lane-major as in the official code; lane vectors without an edge are dropped and counted.
    """
    if starts.shape[0] == 0 or not bool(actor_now.any()):
        report["lane_vectors_without_agent"] += int(starts.shape[0])
        out = empty_lanes(actor_pos)
        out["lane_positions"] = actor_pos.new_zeros(0, 2)
        out["lane_types"] = torch.zeros(0, dtype=torch.long, device=actor_pos.device)
        return out
    nodes = actor_now.nonzero().flatten()
    rel = starts[:, None, :] - actor_pos[nodes][None, :, :]  # [L,n,2]
    near = torch.linalg.vector_norm(rel, dim=-1) < radius
    used = near.any(-1)
    report["lane_vectors_without_agent"] += int((~used).sum())
    near, rel = near[used], rel[used]
    lane_idx, k = near.nonzero(as_tuple=True)
    L = int(used.sum())
    zeros = torch.zeros(L, dtype=torch.uint8, device=starts.device)
    return {
        "lane_vectors": vectors[used],
        "is_intersections": zeros,
        "turn_directions": zeros.clone(),
        "traffic_controls": zeros.clone(),
        "lane_actor_index": torch.stack((lane_idx, nodes[k])),
        "lane_actor_vectors": rel[lane_idx, k],
        "lane_positions": starts[used],
        "lane_types": kinds[used],
    }


# --- one Scene ----------------------------------------------------------------------------------
def _frame_change(origin: np.ndarray, theta: float,  # type: ignore[no-untyped-def]
                  official_rounding: bool):
    """``xy [...,2]`` (source frame) -> ``(xy - origin) @ R(theta)`` as a float32 tensor."""
    if official_rounding:
        o32 = torch.from_numpy(np.asarray(origin, np.float32))
        t32 = torch.tensor(theta, dtype=torch.float32, device="cpu")
        c32, s32 = t32.cos(), t32.sin()
        r32 = torch.stack((torch.stack((c32, -s32)), torch.stack((s32, c32))))
        return lambda xy: torch.matmul(torch.as_tensor(np.asarray(xy, np.float32), device="cpu")
                                       - o32, r32)
    c, s = np.cos(theta), np.sin(theta)
    rot = np.array([[c, -s], [s, c]])
    return lambda xy: torch.from_numpy((np.asarray(xy, np.float64) - origin) @ rot).float()


def _av_index(scene: Any) -> int:
    types = (getattr(scene, "meta", None) or {}).get("object_types")
    if types and "AV" in types:
        return int(types.index("AV"))
    ids = list(getattr(scene, "agent_ids", []))
    return ids.index("AV") if "AV" in ids else -1


def build_scene(scene: Any, historical_steps: int = 20, future_steps: int = 30,
                local_radius: float = 50.0, center: str = "target", agents: str = "history",
                lane_types: Sequence[int] = DEFAULT_LANE_TYPES,
                current_index: int | None = None,
                official_rounding: bool = False) -> dict[str, Any]:
    """HiVT's input fields for one :class:`trnet.data.scene.Scene` (see the module docstring).

    Args:
        center: ``"target"`` (the scene's first target) or ``"av"``.
        agents: ``"history"`` (HiVT's rule: observed at some historical step) or ``"current"``
            (observed at the current step: the agents, in the order, of
            :func:`trnet.data.batch.collate` without ``max_agents``).
        current_index: the current step (default the scene's).
        official_rounding: centre and rotate in float32 in the official order of operations
            (bit-for-bit the official preprocessing on float32 inputs); by default the frame
            change is computed in float64 and rounded once.

    Returns a dict with the official fields (``x``, ``positions``, ``edge_index``, ``y``,
    ``num_nodes``, ``padding_mask``, ``bos_mask``, ``rotate_angles``, the lane fields,
    ``seq_id``, ``av_index``, ``agent_index``, ``city``, ``origin`` ``[1,2]``, ``theta``) plus
    ``scene_agent_index`` ``[N]`` (each node's index in ``scene``'s agent axis), ``slot``
    ``[N]`` (= node index), ``lane_positions`` ``[L,2]``, ``lane_types`` ``[L]`` and
    ``report`` (what was left out, by reason).
    """
    T, H = historical_steps, future_steps
    c = scene.current_index if current_index is None else int(current_index)
    S = scene.num_steps
    if not 0 <= c < S:
        raise ValueError(f"build_scene(scene {scene.scene_id!r}): expected current_index in "
                         f"[0, {S}), got {c}")
    if center not in ("target", "av"):
        raise ValueError(f"build_scene(center): expected 'target' or 'av', got {center!r}")
    if agents not in ("history", "current"):
        raise ValueError(f"build_scene(agents): expected 'history' or 'current', got {agents!r}")
    report: Counter = Counter()
    start = c - T + 1
    lo, hi = max(start, 0), min(c + H + 1, S)
    A = scene.num_agents
    pos = np.zeros((A, T + H, 2), np.float64)
    val = np.zeros((A, T + H), bool)
    pos[:, lo - start: hi - start] = scene.positions[:, lo:hi]
    val[:, lo - start: hi - start] = scene.valid[:, lo:hi]
    keep_rule = val[:, :T].any(-1) if agents == "history" else val[:, T - 1]
    keep = np.nonzero(keep_rule)[0]
    report["agents_not_observed"] += int(A - len(keep))
    targets = [int(t) for t in np.asarray(scene.target_indices).reshape(-1)]
    if not targets:
        raise ValueError(f"build_scene(scene {scene.scene_id!r}): expected at least one target")
    av = _av_index(scene)
    ci = targets[0] if center == "target" else av
    if ci < 0:
        raise ValueError(f"build_scene(scene {scene.scene_id!r}, center='av'): the scene marks no "
                         "AV (meta['object_types'] or an agent id 'AV')")
    if not val[ci, T - 1]:
        raise ValueError(f"build_scene(scene {scene.scene_id!r}): the centring agent "
                         f"{scene.agent_ids[ci]!r} must be observed at the current step {c}")
    origin = pos[ci, T - 1].copy()
    seen = np.nonzero(val[ci, :T])[0]
    d = pos[ci, seen[-1]] - pos[ci, seen[-2]] if len(seen) >= 2 else np.zeros(2)
    if np.hypot(*d) > 0:
        theta = float(np.arctan2(d[1], d[0]))
        if official_rounding:
            d32 = torch.from_numpy(d).float()
            theta = float(torch.atan2(d32[1], d32[0]))
    else:
        theta = float(scene.headings[ci, c]) if scene.headings.shape == scene.valid.shape else 0.0
    to_local = _frame_change(origin, theta, official_rounding)
    fields = agent_fields(to_local(pos[keep]), torch.from_numpy(val[keep]), T)
    N = len(keep)
    now = ~fields["padding_mask"][:, T - 1]
    polys = [to_local(p) for p in scene.map_polylines]
    starts, vecs, kinds = lane_segments(polys, scene.map_types, lane_types, report)
    lanes = lane_fields(torch.as_tensor(starts, device="cpu").float(),
                        torch.as_tensor(vecs, device="cpu").float(),
                        torch.from_numpy(kinds), fields["positions"][:, T - 1], now,
                        local_radius, report)
    remap = {int(a): i for i, a in enumerate(keep)}
    sid = str(scene.scene_id)
    return {
        **fields,
        "edge_index": full_edge_index(N),
        "num_nodes": N,
        **lanes,
        "seq_id": int(sid) if sid.isdigit() else sid,
        "agent_index": remap.get(targets[0], -1),
        "av_index": remap.get(av, -1),
        "city": scene.city,
        "origin": torch.tensor(origin, dtype=torch.float32, device="cpu").view(1, 2),
        "theta": torch.tensor(theta, dtype=torch.float32, device="cpu"),
        "scene_agent_index": torch.from_numpy(keep.astype(np.int64)),
        "target_nodes": torch.tensor(sorted(remap[t] for t in set(targets) if t in remap),
                                     dtype=torch.long, device="cpu"),
        "slot": torch.arange(N, device="cpu"),
        "report": dict(report),
    }


# --- batching -----------------------------------------------------------------------------------
_NODE_KEYS = ("x", "positions", "y", "padding_mask", "bos_mask", "rotate_angles",
              "scene_agent_index", "slot")
_LANE_KEYS = ("lane_vectors", "is_intersections", "turn_directions", "traffic_controls",
              "lane_positions", "lane_types")


def collate_inputs(scenes: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Concatenate per-scene field dicts (from :func:`build_scene`) into one batched graph.

    Node and lane tensors are concatenated; ``edge_index`` and ``lane_actor_index`` are offset;
    ``agent_index`` / ``av_index`` become ``[B]`` global node indices (-1 stays -1);
    ``origin`` ``[B,2]``, ``theta`` ``[B]``, ``seq_id`` and ``city`` lists; ``batch`` ``[N]``,
    ``ptr`` ``[B+1]``, ``lane_batch`` ``[L]``, ``num_graphs`` ``B`` and ``target_nodes``
    (global indices) are added; ``report`` sums the scenes' reports.
    """
    if not scenes:
        raise ValueError("collate_inputs(scenes): expected at least one scene, got none")
    out: dict[str, Any] = {}
    dev = scenes[0]["x"].device  # every index tensor made here goes where the scenes' fields are
    n_nodes = [int(s["num_nodes"]) for s in scenes]
    n_lanes = [int(s["lane_vectors"].shape[0]) for s in scenes]
    node_off = [0, *np.cumsum(n_nodes).tolist()]
    lane_off = [0, *np.cumsum(n_lanes).tolist()]
    for key in _NODE_KEYS + _LANE_KEYS:
        if all(key in s for s in scenes):
            out[key] = torch.cat([s[key] for s in scenes])
    out["edge_index"] = torch.cat([s["edge_index"] + node_off[b] for b, s in enumerate(scenes)], 1)
    out["lane_actor_index"] = torch.cat(
        [s["lane_actor_index"] + torch.tensor([[lane_off[b]], [node_off[b]]], device=dev)
         for b, s in enumerate(scenes)], 1)
    out["lane_actor_vectors"] = torch.cat([s["lane_actor_vectors"] for s in scenes])
    for key in PER_SCENE_INDEX_KEYS:
        out[key] = torch.tensor([int(s[key]) + node_off[b] if int(s[key]) >= 0 else -1
                                 for b, s in enumerate(scenes)], dtype=torch.long, device=dev)
    out["target_nodes"] = torch.cat([s["target_nodes"] + node_off[b]
                                     for b, s in enumerate(scenes)])
    out["num_nodes"] = node_off[-1]
    out["origin"] = torch.cat([s["origin"].view(1, 2) for s in scenes])
    out["theta"] = torch.stack([torch.as_tensor(s["theta"], device=dev).float().view(())
                                for s in scenes])
    out["seq_id"] = [s["seq_id"] for s in scenes]
    out["city"] = [s["city"] for s in scenes]
    scene_index = torch.arange(len(scenes), device=dev)
    out["batch"] = torch.repeat_interleave(scene_index, torch.tensor(n_nodes, device=dev))
    out["lane_batch"] = torch.repeat_interleave(scene_index, torch.tensor(n_lanes, device=dev))
    out["ptr"] = torch.tensor(node_off, device=dev)
    out["num_graphs"] = len(scenes)
    total: Counter = Counter()
    for s in scenes:
        total.update(s.get("report", {}))
    out["report"] = dict(total)
    return out


def build_scenes(scenes: Sequence[Any], **kwargs: Any) -> dict[str, Any]:
    """:func:`build_scene` on each scene, then :func:`collate_inputs`."""
    return collate_inputs([build_scene(s, **kwargs) for s in scenes])


# --- a trnet Batch ------------------------------------------------------------------------------
def build_from_batch(batch: Any, historical_steps: int = 20, future_steps: int = 30,
                     local_radius: float = 50.0,
                     lane_types: Sequence[int] = DEFAULT_LANE_TYPES,
                     max_segment: float = 10.0) -> dict[str, Any]:
    """HiVT's inputs for a padded :class:`trnet.data.scene.Batch`.

    Nodes are the batch's valid agents (``agent_mask``), scene by scene in slot order, so
    ``slot`` maps them back to ``[B,N]`` exactly. Each scene is centred on its first target and
    rotated by that target's heading (its last displacement), as :func:`build_scene` does, so
    that HiVT's arbitrary conventions (heading 0 for an agent seen once or standing still) do
    not depend on the batch frame's axes. ``origin`` ``[B,2]`` and ``theta`` ``[B]`` are given
    in the batch frame and ``scene_offset`` = ``origin``: a HiVT position ``p`` of scene ``b``
    is ``p @ R(theta_b)^T + scene_offset_b`` in the batch frame. The history is right-aligned
    to ``historical_steps`` (cut or padded at the front) and the future cut or padded to
    ``future_steps``.

    Lanes come from ``batch.windows[b].map_polylines`` (in the batch frame). A batch built by
    hand without ``windows`` has only ``batch.scene``'s points: consecutive valid points of the
    same lane type at most ``max_segment`` metres apart are taken as one polyline's segments
    (counted in ``report["lane_segments_from_points"]``).
    """
    T, H = historical_steps, future_steps
    hist, hmask = _fit_steps(batch.history, batch.history_mask, T, front=True)
    fut, fmask = _fit_steps(batch.future, batch.future_mask, H, front=False)
    B, N = batch.agent_mask.shape
    positions = torch.cat((hist, fut), dim=2).detach().cpu().double().numpy()
    valid = (torch.cat((hmask, fmask), dim=2) & batch.agent_mask[:, :, None]).cpu().numpy()
    headings = batch.headings.detach().cpu().double().numpy()
    report: Counter = Counter()
    windows = getattr(batch, "windows", None)
    per_scene = []
    for b in range(B):
        slots = batch.agent_mask[b].nonzero().flatten().cpu()
        sl = slots.numpy()
        targets = batch.target_mask[b].cpu()[slots].nonzero().flatten()
        ci = int(sl[int(targets[0])]) if len(targets) else (int(sl[0]) if len(sl) else -1)
        if ci >= 0 and valid[b, ci, T - 1]:
            origin, theta = _centre(positions[b, ci], valid[b, ci], T, float(headings[b, ci]))
        else:
            origin, theta = np.zeros(2), 0.0
        to_local = _frame_change(origin, theta, False)
        fields = agent_fields(to_local(positions[b, sl]), torch.from_numpy(valid[b, sl]), T)
        if windows is not None:
            w = windows[b]
            polys, kinds_in = [to_local(q) for q in w.map_polylines], w.map_types
            starts, vecs, kinds = lane_segments(polys, kinds_in, lane_types, report)
        else:
            starts, vecs, kinds = _segments_from_context(batch.scene, b, lane_types, max_segment,
                                                         report)
            if len(starts):
                starts = to_local(starts).numpy()
                vecs = to_local(vecs + origin).numpy()
        now = ~fields["padding_mask"][:, T - 1]
        lanes = lane_fields(torch.as_tensor(starts, device="cpu").float(),
                            torch.as_tensor(vecs, device="cpu").float(),
                            torch.as_tensor(kinds, device="cpu"), fields["positions"][:, T - 1],
                            now, local_radius, report)
        n = int(slots.numel())
        per_scene.append({
            **fields, "edge_index": full_edge_index(n), "num_nodes": n, **lanes,
            "seq_id": batch.scene_ids[b], "agent_index": int(targets[0]) if len(targets) else -1,
            "av_index": -1, "city": getattr(windows[b], "city", None) if windows else None,
            "origin": torch.tensor(origin, dtype=torch.float32, device="cpu").view(1, 2),
            "theta": torch.tensor(theta, dtype=torch.float32, device="cpu"),
            "scene_agent_index": slots, "slot": slots, "target_nodes": targets,
        })
    out = collate_inputs(per_scene)
    out["scene_offset"] = out["origin"].clone()
    out["report"] = dict(report)
    out["num_slots"] = N
    device = batch.history.device
    return {k: (v.to(device) if isinstance(v, Tensor) else v) for k, v in out.items()}


def _centre(track: np.ndarray, valid: np.ndarray, T: int, heading: float) -> tuple[np.ndarray,
                                                                                      float]:
    """``(origin [2], theta)`` of a centring agent: its position at step ``T-1`` and the
    direction of its last displacement between observed historical steps (``heading`` when it
    has none)."""
    origin = np.asarray(track[T - 1], np.float64).copy()
    seen = np.nonzero(valid[:T])[0]
    d = track[seen[-1]] - track[seen[-2]] if len(seen) >= 2 else np.zeros(2)
    if np.hypot(*d) > 0:
        return origin, float(np.arctan2(d[1], d[0]))
    return origin, float(heading)


def _fit_steps(x: Tensor, mask: Tensor, steps: int, front: bool) -> tuple[Tensor, Tensor]:
    """Cut or zero-pad the step axis (dim 2) of ``[B,N,S,2]`` / ``[B,N,S]`` to ``steps``."""
    S = x.shape[2]
    if steps <= S:
        sl = slice(S - steps, S) if front else slice(0, steps)
        return x[:, :, sl], mask[:, :, sl]
    pad_x = x.new_zeros(*x.shape[:2], steps - S, x.shape[3])
    pad_m = mask.new_zeros(*mask.shape[:2], steps - S)
    if front:
        return torch.cat((pad_x, x), 2), torch.cat((pad_m, mask), 2)
    return torch.cat((x, pad_x), 2), torch.cat((mask, pad_m), 2)


def _segments_from_context(ctx: Any, b: int, lane_types: Sequence[int], max_segment: float,
                           report: Counter) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pts = ctx.points[b].detach().cpu().double().numpy()
    types = ctx.point_types[b].cpu().numpy()
    ok = ctx.point_mask[b].cpu().numpy() & np.isin(types, list(lane_types))
    if len(pts) < 2:
        return np.zeros((0, 2)), np.zeros((0, 2)), np.zeros(0, np.int64)
    vec = pts[1:] - pts[:-1]
    seg = ok[1:] & ok[:-1] & (types[1:] == types[:-1]) & (np.hypot(*vec.T) <= max_segment)
    report["lane_segments_from_points"] += int(seg.sum())
    return pts[:-1][seg], vec[seg], types[:-1][seg].astype(np.int64)


# --- back to the padded layout ------------------------------------------------------------------
def padded_layout(inputs: Any) -> tuple[Tensor, Tensor, int, int]:
    """``(batch [N], slot [N], B, N_pad)`` for the concatenated agents of ``inputs``.

    ``batch`` defaults to all zeros (one scene); ``slot`` to each node's index within its scene
    (``node - ptr[batch]``); ``N_pad`` to ``num_slots`` or the largest slot + 1.
    """
    x = get_field(inputs, "x")
    n = int(x.shape[0])
    bidx = get_field(inputs, "batch")
    bidx = torch.zeros(n, dtype=torch.long, device=x.device) if bidx is None else bidx.long()
    num_graphs = get_field(inputs, "num_graphs")
    B = int(num_graphs) if num_graphs is not None else (int(bidx.max()) + 1 if n else 1)
    slot = get_field(inputs, "slot")
    if slot is None:
        counts = torch.bincount(bidx, minlength=B)
        start = torch.cumsum(counts, 0) - counts
        slot = torch.arange(n, device=x.device) - start[bidx]
    slot = slot.long()
    num_slots = get_field(inputs, "num_slots")
    n_pad = int(num_slots) if num_slots is not None else (int(slot.max()) + 1 if n else 0)
    return bidx, slot, B, n_pad


def to_padded(values: Tensor, batch_index: Tensor, slot: Tensor, B: int, n_pad: int,
              fill: float | bool = 0) -> Tensor:
    """Scatter per-node ``values`` ``[N,...]`` into ``[B,N_pad,...]`` at ``(batch, slot)``."""
    out = values.new_full((B, n_pad, *values.shape[1:]), fill)
    out[batch_index, slot] = values
    return out
