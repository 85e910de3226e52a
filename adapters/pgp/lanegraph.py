"""PGP's lane graph: lane poses, nodes of up to 20 poses, successor and proximal edges, and the
edge look-up tables, following the official ``nuScenes_vector`` / ``nuScenes_graphs`` datasets.

A *lane* is a centreline polyline; its *poses* are ``(x, y, yaw)`` at about ``resolution`` metres
apart. Each lane is split into nodes of at most ``polyline_length`` consecutive poses
(:func:`split_lane`). Node features (per pose) are ``[x, y, yaw, stop_line, ped_crossing,
no_successor]`` in the target agent's frame.

Edges (:func:`successor_edges`, :func:`proximal_edges`): node ``i`` -> ``i + 1`` when both belong to
the same lane; otherwise ``i`` -> the first kept node of each successor lane. Two nodes are proximal
when neither succeeds the other, their poses come within 4 m and their mean headings differ by at
most pi/4.

Lane successors, when the map does not give them (:func:`infer_successors`): lane ``b`` succeeds
lane ``a`` when ``b`` starts within ``max_gap`` metres of where ``a`` ends and the end heading of
``a`` and the start heading of ``b`` differ by at most ``max_yaw``. In the ScenarioNet nuScenes
files, connected lanes share their end/start point to 1e-12 m, so the default ``max_gap = 0.5`` m
is generous, and a dead end stays a dead end.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .frames import wrap_angle


# --- lane poses -------------------------------------------------------------------------------
def lane_poses(polyline: np.ndarray, resolution: float = 1.0,
               resample_above: float = 1.5) -> np.ndarray:
    """``(x, y, yaw)`` poses along a centreline ``[P,2]`` -> ``[P',3]``.

    Consecutive duplicate points are dropped. If any gap exceeds ``resample_above * resolution``
    (sparse polylines, as in Waymo or AV2 maps), the lane is re-sampled uniformly by arc length at
    ``resolution``; polylines that are already that dense (the ScenarioNet nuScenes lanes, which
    are nuScenes' own 1 m discretisation) keep their points. ``yaw`` is the direction of travel:
    the circular mean of the incoming and outgoing segment directions (one-sided at the ends); a
    single-point lane gets yaw 0.
    """
    p = np.asarray(polyline, dtype=np.float64)[:, :2]
    if len(p) == 0:
        return np.zeros((0, 3))
    keep = np.ones(len(p), dtype=bool)
    keep[1:] = np.linalg.norm(np.diff(p, axis=0), axis=1) > 1e-6
    p = p[keep]
    if len(p) == 1:
        return np.concatenate([p, np.zeros((1, 1))], axis=1)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    if seg.max() > resample_above * resolution:
        s = np.concatenate([[0.0], np.cumsum(seg)])
        n = int(np.ceil(s[-1] / resolution)) + 1
        q = np.linspace(0.0, s[-1], n)
        p = np.stack([np.interp(q, s, p[:, 0]), np.interp(q, s, p[:, 1])], axis=1)
    d = np.diff(p, axis=0)
    a = np.arctan2(d[:, 1], d[:, 0])                     # [P-1] segment directions
    yaw = np.empty(len(p))
    yaw[0], yaw[-1] = a[0], a[-1]
    if len(p) > 2:
        yaw[1:-1] = np.arctan2(np.sin(a[:-1]) + np.sin(a[1:]), np.cos(a[:-1]) + np.cos(a[1:]))
    return np.concatenate([p, yaw[:, None]], axis=1)


def infer_successors(lanes: list[np.ndarray], max_gap: float = 0.5,
                     max_yaw: float = np.pi / 4) -> list[list[int]]:
    """Successor lanes of each lane from geometry alone.

    Args:
        lanes: ``(x, y, yaw)`` poses ``[P_i,3]`` of each lane (see :func:`lane_poses`).
        max_gap: largest distance (m) from the end of a lane to the start of its successor.
        max_yaw: largest heading change (rad) between the end of a lane and the start of its
            successor.
    Returns:
        ``succ[a]``: indices of the lanes that continue lane ``a``, in increasing order.
    """
    n = len(lanes)
    if n == 0:
        return []
    ok = np.array([len(l) > 0 for l in lanes])
    ends = np.array([l[-1] if len(l) else np.full(3, np.nan) for l in lanes])
    starts = np.array([l[0] if len(l) else np.full(3, np.nan) for l in lanes])
    gap = np.linalg.norm(ends[:, None, :2] - starts[None, :, :2], axis=-1)     # [a,b]
    turn = np.abs(wrap_angle(starts[None, :, 2] - ends[:, None, 2]))
    adj = (gap <= max_gap) & (turn <= max_yaw) & ok[:, None] & ok[None, :]
    np.fill_diagonal(adj, False)
    return [np.flatnonzero(row).tolist() for row in adj]


# --- nodes --------------------------------------------------------------------------------------
def split_lane(poses: np.ndarray, max_len: int) -> list[np.ndarray]:
    """Split ``[P,F]`` into ``ceil(P / max_len)`` consecutive pieces of ``ceil(P / pieces)`` poses
    (the last one shorter), as the official ``split_lanes``."""
    if len(poses) == 0:
        return []
    pieces = int(np.ceil(len(poses) / max_len))
    size = int(np.ceil(len(poses) / pieces))
    out = [poses[k * size:(k + 1) * size] for k in range(pieces)]
    return [o for o in out if len(o)]


def in_extent(xy: np.ndarray, extent: tuple[float, float, float, float]) -> np.ndarray:
    """``[...,2]`` -> bool, inside ``[x_min, x_max] x [y_min, y_max]`` (inclusive)."""
    x0, x1, y0, y1 = extent
    return (xy[..., 0] >= x0) & (xy[..., 0] <= x1) & (xy[..., 1] >= y0) & (xy[..., 1] <= y1)


def points_in_polygon(xy: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """Even-odd rule: ``xy`` ``[P,2]`` strictly-ish inside the closed ``polygon`` ``[V,2]``."""
    px, py = xy[:, 0:1], xy[:, 1:2]
    a = polygon
    b = np.roll(polygon, -1, axis=0)
    ax, ay, bx, by = a[None, :, 0], a[None, :, 1], b[None, :, 0], b[None, :, 1]
    crosses = (ay > py) != (by > py)
    with np.errstate(divide="ignore", invalid="ignore"):
        x_at = ax + (py - ay) * (bx - ax) / (by - ay)
    return ((crosses & (px < x_at)).sum(axis=1) % 2) == 1


# --- edges ----------------------------------------------------------------------------------------
def successor_edges(node_lane: list[int], lane_succ: list[list[int]]) -> list[list[int]]:
    """Successor edges between nodes.

    Args:
        node_lane: the lane index of each node (nodes of a lane are consecutive, in lane order).
        lane_succ: ``lane_succ[lane]``, the successor lanes of each lane index.
    """
    first = {}
    for i, lane in enumerate(node_lane):
        first.setdefault(lane, i)
    out = []
    for i, lane in enumerate(node_lane):
        if i + 1 < len(node_lane) and node_lane[i + 1] == lane:
            out.append([i + 1])
        else:
            out.append([first[s] for s in lane_succ[lane] if s in first])
    return out


def _mean_yaw(poses: np.ndarray) -> float:
    return float(np.arctan2(np.mean(np.sin(poses[:, 2])), np.mean(np.cos(poses[:, 2]))))


def proximal_edges(nodes: list[np.ndarray], e_succ: list[list[int]], dist_thresh: float = 4.0,
                   yaw_thresh: float = np.pi / 4) -> list[list[int]]:
    """Symmetric proximal edges between nodes that are not successors of each other (official
    ``get_proximal_edges``: closest pose pair within ``dist_thresh`` and mean headings within
    ``yaw_thresh``); each list is in increasing node order."""
    n = len(nodes)
    out: list[list[int]] = [[] for _ in range(n)]
    if n < 2:
        return out
    padded, mask = padded_poses(nodes)
    lo = np.array([nd[:, :2].min(0) for nd in nodes])
    hi = np.array([nd[:, :2].max(0) for nd in nodes])
    # a bounding-box gap within the threshold is necessary for a pose pair within it
    gap = np.maximum(0.0, np.maximum(lo[:, None] - hi[None], lo[None] - hi[:, None]))
    cand = np.linalg.norm(gap, axis=-1) <= dist_thresh
    cand &= np.triu(np.ones((n, n), dtype=bool), 1)
    for i, succ in enumerate(e_succ):
        for j in succ:
            cand[i, j] = cand[j, i] = False
    ii, jj = np.nonzero(cand)
    if len(ii) == 0:
        return out
    d = np.linalg.norm(padded[ii, :, None, :2] - padded[jj, None, :, :2], axis=-1)
    d = np.where(mask[ii, :, None] & mask[jj, None, :], d, np.inf).reshape(len(ii), -1).min(1)
    yaws = np.array([_mean_yaw(nd) for nd in nodes])
    ok = (d <= dist_thresh) & (np.abs(wrap_angle(yaws[ii] - yaws[jj])) <= yaw_thresh)
    for i, j in zip(ii[ok].tolist(), jj[ok].tolist()):
        out[i].append(j)
        out[j].append(i)
    return [sorted(o) for o in out]


def padded_poses(node_poses: list[np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Stack ``[n_i,>=3]`` node poses into ``[N,P,3]`` (NaN padding) and a ``[N,P]`` mask."""
    P = max(len(nd) for nd in node_poses)
    out = np.full((len(node_poses), P, 3), np.nan)
    mask = np.zeros((len(node_poses), P), dtype=bool)
    for i, nd in enumerate(node_poses):
        out[i, :len(nd)] = nd[:, :3]
        mask[i, :len(nd)] = True
    return out, mask


def assign_poses_to_nodes(index: tuple[np.ndarray, np.ndarray], poses: np.ndarray,
                          dist_thresh: float = 5.0,
                          yaw_thresh: float = np.pi / 3) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised core of :func:`assign_pose_to_node` for ``poses`` ``[M,3]``.

    Returns the assigned node of each pose ``[M]`` and the qualifying-node matrix ``[M,N]``.
    """
    padded, mask = index
    d = np.linalg.norm(padded[None, :, :, :2] - poses[:, None, None, :2], axis=-1)  # [M,N,P]
    d = np.where(mask[None], d, np.inf)
    k = np.argmin(d, axis=2)                                                        # [M,N]
    dists = np.take_along_axis(d, k[..., None], axis=2)[..., 0]
    lane_yaw = padded[np.arange(padded.shape[0])[None, :], k, 2]
    ok = (dists <= dist_thresh) & (np.abs(wrap_angle(lane_yaw - poses[:, None, 2])) <= yaw_thresh)
    masked = np.where(ok, dists, np.inf)
    best_ok = np.argmin(masked, axis=1)
    nearest = np.argmin(dists, axis=1)
    return np.where(ok.any(1), best_ok, nearest), ok


def assign_pose_to_node(node_poses: list[np.ndarray] | tuple[np.ndarray, np.ndarray],
                        pose: np.ndarray, dist_thresh: float = 5.0,
                        yaw_thresh: float = np.pi / 3,
                        multiple: bool = False) -> np.ndarray | int:
    """The node closest to ``pose`` among those within ``dist_thresh`` whose heading (at its pose
    nearest to ``pose``) is within ``yaw_thresh``; the nearest node if none qualifies
    (official ``assign_pose_to_node``). With ``multiple``, all qualifying nodes (or
    ``[nearest]``). ``node_poses`` is a list of ``[n_i,>=3]`` arrays or the output of
    :func:`padded_poses`."""
    index = padded_poses(node_poses) if isinstance(node_poses, list) else node_poses
    node, ok = assign_poses_to_nodes(index, np.asarray(pose, np.float64)[None], dist_thresh,
                                     yaw_thresh)
    if multiple:
        q = np.flatnonzero(ok[0])
        return q if len(q) else np.array([int(node[0])])
    return int(node[0])


@dataclass
class LaneGraph:
    """One sample's lane graph in the agent frame (unpadded).

    Attributes:
        nodes: ``[n_i,6]`` feature arrays, ``1 <= n_i <= polyline_length``.
        node_lane: the source lane index of each node (``-1`` for the dummy node).
        succ, prox: per-node destination lists.
        dummy: True when no lane was in range and a single all-zero node stands in, as in the
            official code.
    """

    nodes: list[np.ndarray]
    node_lane: list[int]
    succ: list[list[int]]
    prox: list[list[int]]
    dummy: bool = False
    stats: dict = field(default_factory=dict)

    @property
    def num_nodes(self) -> int:
        return len(self.nodes)

    @property
    def max_edges(self) -> int:
        """Largest number of successor + proximal edges of a node."""
        return max((len(s) + len(p) for s, p in zip(self.succ, self.prox)), default=0)

    def edge_tables(self, num_nodes: int, num_edges: int) -> tuple[np.ndarray, np.ndarray]:
        """``s_next``, ``edge_type`` ``[num_nodes, num_edges + 1]``: successors first, then
        proximal edges, then the terminal edge (to goal ``N + i``) in the last column; types 1
        successor, 2 proximal, 3 terminal, 0 none (official ``get_edge_lookup``)."""
        s_next = np.zeros((num_nodes, num_edges + 1))
        etype = np.zeros((num_nodes, num_edges + 1), dtype=np.int64)
        for i, (succ, prox) in enumerate(zip(self.succ, self.prox)):
            for k, (dst, t) in enumerate([(d, 1) for d in succ] + [(d, 2) for d in prox]):
                s_next[i, k], etype[i, k] = dst, t
            s_next[i, -1], etype[i, -1] = i + num_nodes, 3
        return s_next, etype

    def poses(self) -> list[np.ndarray]:
        return [nd[:, :3] for nd in self.nodes]


def build_lane_graph(lanes_local: list[np.ndarray], lane_ids: list[int],
                     lane_succ: list[list[int]], polyline_length: int = 20,
                     extent: tuple[float, float, float, float] = (-50, 50, -20, 80),
                     prox_dist: float = 4.0, prox_yaw: float = np.pi / 4) -> LaneGraph:
    """Build a sample's lane graph from lanes already in the agent frame.

    Args:
        lanes_local: per lane ``[P,5]`` poses ``(x, y, yaw, stop_line, ped_crossing)``.
        lane_ids: the scene-level index of each of these lanes (indexes ``lane_succ``).
        lane_succ: scene-level successor lists.
    """
    nodes, node_lane = [], []
    dropped = 0
    for lane, lid in zip(lanes_local, lane_ids):
        inside = in_extent(lane[:, :2], extent)
        start = 0
        for piece in split_lane(lane, polyline_length):
            if inside[start:start + len(piece)].any():
                nodes.append(piece)
                node_lane.append(lid)
            else:
                dropped += 1
            start += len(piece)
    if not nodes:
        return LaneGraph([np.zeros((1, 6))], [-1], [[]], [[]], dummy=True,
                         stats={"nodes_outside_extent": dropped})
    e_succ = successor_edges(node_lane, lane_succ)
    e_prox = proximal_edges(nodes, e_succ, prox_dist, prox_yaw)
    feats = [np.concatenate([nd, np.full((len(nd), 1), float(len(s) == 0))], axis=1)
             for nd, s in zip(nodes, e_succ)]
    return LaneGraph(feats, node_lane, e_succ, e_prox,
                     stats={"nodes_outside_extent": dropped})


def visited_edges(graph: LaneGraph, s_next: np.ndarray, etype: np.ndarray, future: np.ndarray,
                  horizon: int = 15, extent: tuple[float, float, float, float] = (-50, 50, -20, 80),
                  polyline_length: int = 20, resolution: float = 1.0
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """Ground-truth traversal for the behaviour-cloning loss (official ``get_visited_edges``).

    The future ``[F,2]`` (agent frame) is interpolated ten-fold from the origin; each pose that
    moves at least 1.5 m away from the current node (inside the extent padded by half a node)
    is re-assigned to a node; a change of node marks the edge used (``evf``) and extends the node
    sequence; the sequence ends in the goal state of its last node.

    Args:
        s_next, etype: this sample's edge tables ``[n, E+1]`` (as :meth:`LaneGraph.edge_tables`
            with ``num_nodes = n``).
    Returns:
        ``node_seq`` ``[horizon]`` node indices, ``evf`` ``[n, E+1]`` visited-edge flags, and
        ``goal_from``: the first position of ``node_seq`` that holds the goal state (whose value
        there is the node index; the collate step adds the padded node count).
    """
    poses = graph.poses()
    index = padded_poses(poses)
    F = len(future)
    q = np.linspace(0, F, F * 10 + 1)
    g = np.linspace(0, F, F + 1)
    fx = np.interp(q, g, np.concatenate(([0.0], future[:, 0])))
    fy = np.interp(q, g, np.concatenate(([0.0], future[:, 1])))
    fut = np.stack([fx, fy], axis=1)
    yaw = np.zeros(len(fut))
    yaw[1:] = -np.arctan2(np.diff(fut[:, 0]), np.diff(fut[:, 1]))

    node_seq = np.zeros(horizon, dtype=np.int64)
    evf = np.zeros_like(s_next)
    step = 0
    assigned, _ = assign_poses_to_nodes(index, np.concatenate([fut, yaw[:, None]], axis=1))
    current = int(assigned[0])
    node_seq[0] = current
    pad = polyline_length * resolution / 2
    x0, x1, y0, y1 = extent
    padded = (x0 - pad, x1 + pad, y0 - pad, y1 + pad)
    for n in range(1, len(fut)):
        pose = np.array([fut[n, 0], fut[n, 1], yaw[n]])
        if not in_extent(pose[:2], padded):
            break
        if np.linalg.norm(poses[current][:, :2] - pose[:2], axis=1).min() < 1.5:
            continue
        new = int(assigned[n])
        if new == current:
            continue
        hit = np.flatnonzero((s_next[current] == new) & (etype[current] > 0))
        evf[current, hit] = 1
        current = new
        if step < horizon - 1:
            step += 1
            node_seq[step] = current
    node_seq[step + 1:] = current
    evf[current, -1] = 1
    return node_seq, evf, step + 1
