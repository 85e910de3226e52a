"""Build PGP's input dictionary from trnet scene records, following PGP's nuScenes preprocessing
(the official ``nuScenes_vector`` and ``nuScenes_graphs`` datasets with
``configs/pgp_gatx2_lvm_traversal.yml``).

One *PGP sample* is one agent of one scene, in that agent's frame (+y forward, see
:mod:`.frames`). Per sample (``T_h = 5`` history rows, ``P = 20`` poses per node):

* ``target_agent_representation`` ``[5,5]``: rows ``t-2.0 .. t`` s at 2 Hz, columns ``x, y``
  (agent frame), speed, acceleration, yaw rate. As in the official code the observed past poses
  are packed right before the last row (the present, ``(0, 0)``); missing rows stay 0.
* ``surrounding_agent_representation``: ``vehicles`` ``[V,5,5]`` and ``pedestrians`` ``[Q,5,5]``
  (oldest first, padding *after* the valid rows) with ``*_masks`` (1 = missing). Vehicles are the
  ``vehicle`` and ``cyclist`` agents (nuScenes' ``vehicle.*`` categories include bicycles),
  pedestrians the ``pedestrian`` ones; ``other`` agents are left out and counted. An agent is
  kept when one of its poses lies inside the map extent.
* ``map_representation``: ``lane_node_feats`` ``[N,20,6]`` (``x, y, yaw, stop_line,
  ped_crossing, no_successor``), ``lane_node_masks``, ``s_next`` and ``edge_type`` ``[N,E+1]``
  (see :mod:`.lanegraph`).
* ``agent_node_masks``: ``vehicles`` ``[N,V]``, ``pedestrians`` ``[N,Q]``: 0 where the agent's
  **last history row** lies within 10 m of a node pose, else 1. The official code reads row
  ``-1`` of the padded ``[5,5]`` array, which is ``(0, 0)`` for an agent observed for fewer than
  five steps; that is reproduced.
* ``init_node`` ``[N]``: uniform over the nodes within 3 m of the agent whose heading is within
  pi/4 (else the nearest node). ``node_seq_gt`` ``[15]`` and ``ground_truth.evf_gt``: the
  ground-truth traversal, when the future is fully observed.
* ``ground_truth.traj`` ``[12,2]``: the future at 0.5 s steps in the agent frame.

Motion states follow nuScenes' ``PredictHelper``: speed = displacement from the previous observed
keyframe / elapsed time (NaN -> 0 when there is none within 1.5 s), acceleration = speed change /
time, yaw rate = heading change / time. Keyframes before the 2 s history are used for these when
the scene has them (read windows with two extra past steps to get the official values for the
oldest rows).

What differs from the official preprocessing, because the scene records differ from the
nuScenes database: lanes come from the scene's ``LANE_CENTERLINE`` polylines (yaw from the
geometry, see :func:`.lanegraph.lane_poses`); lane successors come from the map's ``exit`` links
when the scene has them and are otherwise inferred geometrically; the ``stop_line`` flag is
always 0 (trnet maps carry no stop-line polygons) and ``ped_crossing`` uses the ``CROSSWALK``
polylines as polygons; lanes are selected by their points (not their polygons) falling inside
the 80 m box. Padding sizes are the batch maxima unless fixed sizes are given (the official
arrays are padded to dataset-wide maxima; the agent-node attention mask is *added* to the
attention logits, so the number of padded agent slots changes the output slightly — pass
``max_vehicles`` / ``max_pedestrians`` to pin it).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass, field

import numpy as np
import torch
from torch import Tensor

from trnet import point_types as pt
from trnet.data.scene import Scene

from .frames import to_agent_frame, wrap_angle
from .lanegraph import (
    LaneGraph,
    assign_pose_to_node,
    build_lane_graph,
    in_extent,
    infer_successors,
    lane_poses,
    padded_poses,
    points_in_polygon,
    visited_edges,
)

VEHICLE_TYPES = ("vehicle", "cyclist")
PEDESTRIAN_TYPES = ("pedestrian",)


@dataclass(frozen=True)
class PGPInputConfig:
    """PGP's preprocessing parameters (official values by default)."""

    history_s: float = 2.0
    future_s: float = 6.0
    rate_hz: float = 2.0
    map_extent: tuple[float, float, float, float] = (-50.0, 50.0, -20.0, 80.0)
    polyline_resolution: float = 1.0
    polyline_length: int = 20
    traversal_horizon: int = 15
    successors: str = "auto"          # "auto" | "map" | "geometry"
    succ_max_gap: float = 0.5
    succ_max_yaw: float = float(np.pi / 4)
    prox_dist: float = 4.0
    prox_yaw: float = float(np.pi / 4)
    agent_node_dist: float = 10.0
    init_dist: float = 3.0
    init_yaw: float = float(np.pi / 4)
    motion_max_gap_s: float = 1.5

    def __post_init__(self) -> None:
        if self.successors not in ("auto", "map", "geometry"):
            raise ValueError(f"PGPInputConfig.successors: expected 'auto', 'map' or 'geometry', "
                             f"got {self.successors!r}")

    @property
    def history_steps(self) -> int:
        return round(self.history_s * self.rate_hz)

    @property
    def future_steps(self) -> int:
        return round(self.future_s * self.rate_hz)

    @property
    def lane_radius(self) -> float:
        return float(max(abs(v) for v in self.map_extent))


# --- per-scene map ------------------------------------------------------------------------------
@dataclass
class PreparedScene:
    """What every agent of one scene shares, computed once: the lanes (``(x, y, yaw)`` poses in
    the scene frame) with their crosswalk flags, their successors, the crosswalk polygons, and the
    motion states ``[A,T,3]`` of every agent at the keyframes up to the current step."""

    lanes: list[np.ndarray]
    lane_flags: list[np.ndarray]
    lane_boxes: np.ndarray
    successors: list[list[int]]
    crosswalks: list[np.ndarray]
    successor_source: str
    motion: np.ndarray
    stride: int
    stats: dict = field(default_factory=dict)


def prepare_scene(scene: Scene, cfg: PGPInputConfig | None = None) -> PreparedScene:
    cfg = cfg or PGPInputConfig()
    types = np.asarray(scene.map_types, np.int64)
    lane_idx = np.flatnonzero(types == pt.LANE_CENTERLINE)
    lanes = [lane_poses(scene.map_polylines[i], cfg.polyline_resolution) for i in lane_idx]
    crosswalks = [np.asarray(scene.map_polylines[i], np.float64)[:, :2]
                  for i in np.flatnonzero(types == pt.CROSSWALK)
                  if len(scene.map_polylines[i]) >= 3]
    flags = []
    for lane in lanes:
        f = np.zeros((len(lane), 2))  # stop_line (never available), ped_crossing
        for poly in crosswalks:
            f[:, 1] = np.maximum(f[:, 1], points_in_polygon(lane[:, :2], poly))
        flags.append(f)
    boxes = np.array([[*l[:, :2].min(0), *l[:, :2].max(0)] if len(l) else [np.inf] * 4
                      for l in lanes]).reshape(-1, 4)
    succ, source = None, "geometry"
    if cfg.successors in ("auto", "map"):
        succ = _map_successors(scene, lane_idx)
        if succ is not None:
            source = "map"
        elif cfg.successors == "map":
            raise ValueError(f"PGPInputConfig.successors='map': scene {scene.scene_id!r} has no "
                             "lane exit links in meta['lane_graph']")
    if succ is None:
        succ = infer_successors(lanes, cfg.succ_max_gap, cfg.succ_max_yaw)
    stride = _keyframe_stride(scene, cfg)
    motion = np.zeros((scene.num_agents, scene.num_steps, 3))
    t = scene.current_index
    for s in range(t, -1, -stride):
        for a in np.flatnonzero(scene.valid[:, s]):
            motion[a, s] = motion_state(scene, int(a), s, stride, cfg)
    return PreparedScene(lanes, flags, boxes, succ, crosswalks, source, motion, stride,
                         stats={"lanes": len(lanes), "crosswalks": len(crosswalks),
                                "lanes_without_successor": sum(1 for s in succ if not s)})


def _map_successors(scene: Scene, lane_idx: np.ndarray) -> list[list[int]] | None:
    ids = scene.meta.get("map_feature_ids") if scene.meta else None
    graph = scene.meta.get("lane_graph") if scene.meta else None
    if not ids or not graph or len(ids) != len(scene.map_polylines):
        return None
    lane_ids = [str(ids[i]) for i in lane_idx]
    if not any(graph.get(l, {}).get("exit") for l in lane_ids):
        return None
    where: dict[str, list[int]] = {}
    for k, l in enumerate(lane_ids):
        where.setdefault(l, []).append(k)
    return [sorted({k2 for e in graph.get(l, {}).get("exit", []) for k2 in where.get(str(e), [])
                    if k2 != k}) for k, l in enumerate(lane_ids)]


# --- motion states ------------------------------------------------------------------------------
def _keyframe_stride(scene: Scene, cfg: PGPInputConfig) -> int:
    ratio = (1.0 / cfg.rate_hz) / scene.dt
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-3:
        raise ValueError(f"Scene {scene.scene_id!r}.dt: expected a step that divides "
                         f"{1.0 / cfg.rate_hz:g} s by an integer (PGP runs at {cfg.rate_hz:g} Hz), "
                         f"got {scene.dt:g} s")
    return k


def _prev_keyframe(scene: Scene, a: int, s: int, stride: int, max_back: int) -> int | None:
    for k in range(1, max_back + 1):
        q = s - k * stride
        if q < 0:
            return None
        if scene.valid[a, q]:
            return q
    return None


def motion_state(scene: Scene, a: int, s: int, stride: int, cfg: PGPInputConfig) -> np.ndarray:
    """``[speed, acceleration, yaw_rate]`` of agent ``a`` at step ``s`` (NaN -> 0)."""
    max_back = int(np.floor(cfg.motion_max_gap_s * cfg.rate_hz + 1e-9))

    def speed(step: int) -> float:
        q = _prev_keyframe(scene, a, step, stride, max_back)
        if q is None:
            return np.nan
        dt = (step - q) * scene.dt
        return float(np.linalg.norm(scene.positions[a, step].astype(np.float64)
                                    - scene.positions[a, q]) / dt)

    q = _prev_keyframe(scene, a, s, stride, max_back)
    if q is None:
        return np.zeros(3)
    dt = (s - q) * scene.dt
    v = speed(s)
    acc = (v - speed(q)) / dt
    rate = float(wrap_angle(float(scene.headings[a, s]) - float(scene.headings[a, q]))) / dt
    return np.nan_to_num(np.array([v, acc, rate]))


def _past_keyframes(scene: Scene, a: int, t: int, stride: int, n: int) -> list[int]:
    """Observed keyframes of ``a`` in the ``n`` keyframes before ``t``, most recent first."""
    out = []
    for k in range(1, n + 1):
        q = t - k * stride
        if q < 0:
            break
        if scene.valid[a, q]:
            out.append(q)
    return out


# --- one sample ---------------------------------------------------------------------------------
@dataclass
class PGPSample:
    """One agent's unpadded PGP inputs, in its own frame (see the module docstring)."""

    target: np.ndarray                 # [T_h,5]
    vehicles: list[np.ndarray]         # [n_j,5] each, oldest first
    pedestrians: list[np.ndarray]
    graph: LaneGraph
    init_node: np.ndarray              # [n]
    future: np.ndarray                 # [F,2]
    future_valid: np.ndarray           # [F] bool
    node_seq: np.ndarray               # [H] node indices
    goal_from: int                     # node_seq[goal_from:] are goal states
    evf: np.ndarray                    # [n, E+1] (E = graph.max_edges)
    origin: np.ndarray                 # [2] scene frame
    yaw: float
    stats: Counter = field(default_factory=Counter)


def build_sample(scene: Scene, agent: int, cfg: PGPInputConfig | None = None,
                 prepared: PreparedScene | None = None) -> PGPSample:
    """PGP inputs for agent ``agent`` of ``scene`` at ``scene.current_index``."""
    cfg = cfg or PGPInputConfig()
    if not 0 <= agent < scene.num_agents:
        raise ValueError(f"build_sample(agent): expected an index in [0, {scene.num_agents}), "
                         f"got {agent}")
    t = scene.current_index
    if not scene.valid[agent, t]:
        raise ValueError(f"build_sample: scene {scene.scene_id!r} agent {scene.agent_ids[agent]!r}"
                         f": expected a valid current step {t}, got an unobserved one")
    prepared = prepared if prepared is not None else prepare_scene(scene, cfg)
    stride = prepared.stride
    motion = prepared.motion
    stats: Counter = Counter()
    origin = scene.positions[agent, t].astype(np.float64)
    yaw = float(scene.headings[agent, t])
    Th = cfg.history_steps

    # target history
    past = _past_keyframes(scene, agent, t, stride, Th)
    target = np.zeros((Th + 1, 5))
    if past:
        xy = to_agent_frame(scene.positions[agent, past[::-1]], origin, yaw)
        target[-len(past) - 1:-1, :2] = xy
    target[-1, 2:] = motion[agent, t]
    for k, q in enumerate(past):
        target[-(k + 2), 2:] = motion[agent, q]

    # neighbours
    vehicles, pedestrians = [], []
    for j in range(scene.num_agents):
        if j == agent or not scene.valid[j, t]:
            continue
        kind = scene.agent_types[j]
        if kind not in VEHICLE_TYPES and kind not in PEDESTRIAN_TYPES:
            stats[f"neighbour_type_left_out:{kind}"] += 1
            continue
        steps = [t] + _past_keyframes(scene, j, t, stride, Th)
        xy = to_agent_frame(scene.positions[j, steps[::-1]], origin, yaw)
        if not in_extent(xy, cfg.map_extent).any():
            stats["neighbour_outside_extent"] += 1
            continue
        ms = motion[j, steps[::-1]]
        (vehicles if kind in VEHICLE_TYPES else pedestrians).append(
            np.concatenate([xy, ms], axis=1))

    # lane graph
    graph = _lane_graph(prepared, origin, yaw, cfg)
    if graph.dummy:
        stats["no_lane_in_extent"] += 1
    poses = graph.poses()
    init = np.zeros(graph.num_nodes)
    chosen = assign_pose_to_node(poses, np.zeros(3), cfg.init_dist, cfg.init_yaw, multiple=True)
    init[np.asarray(chosen)] = 1.0 / len(chosen)

    # future and ground-truth traversal
    F = cfg.future_steps
    fsteps = t + stride * np.arange(1, F + 1)
    inside = fsteps < scene.num_steps
    fvalid = np.zeros(F, dtype=bool)
    fvalid[inside] = scene.valid[agent, fsteps[inside]]
    future = np.zeros((F, 2))
    if fvalid.any():
        future[fvalid] = to_agent_frame(scene.positions[agent, fsteps[fvalid]], origin, yaw)
    E = graph.max_edges
    s_next, etype = graph.edge_tables(graph.num_nodes, E)
    if fvalid.all():
        node_seq, evf, goal_from = visited_edges(graph, s_next, etype, future,
                                                 cfg.traversal_horizon, cfg.map_extent,
                                                 cfg.polyline_length, cfg.polyline_resolution)
    else:
        node_seq = np.zeros(cfg.traversal_horizon, dtype=np.int64)
        evf = np.zeros_like(s_next)
        goal_from = cfg.traversal_horizon
        stats["future_incomplete"] += 1
    stats.update(graph.stats)
    return PGPSample(target, vehicles, pedestrians, graph, init, future, fvalid, node_seq,
                     goal_from, evf, origin, yaw, stats)


def _lane_graph(prepared: PreparedScene, origin: np.ndarray, yaw: float,
                cfg: PGPInputConfig) -> LaneGraph:
    """Lanes with a point in the axis-aligned box of half-width ``lane_radius`` around the
    agent, in its frame, split into nodes (see :func:`.lanegraph.build_lane_graph`)."""
    r = cfg.lane_radius
    boxes = prepared.lane_boxes
    near = ((boxes[:, 0] <= origin[0] + r) & (boxes[:, 2] >= origin[0] - r)
            & (boxes[:, 1] <= origin[1] + r) & (boxes[:, 3] >= origin[1] - r))
    local, ids = [], []
    cand = np.flatnonzero(near).tolist()
    if cand:
        lanes = [prepared.lanes[i] for i in cand]
        allp = np.concatenate(lanes)
        d = np.abs(allp[:, :2] - origin)
        box = (d[:, 0] <= r) & (d[:, 1] <= r)
        xy = to_agent_frame(allp[:, :2], origin, yaw)
        d_yaw = allp[:, 2] - yaw
        rel = np.arctan2(np.sin(d_yaw), np.cos(d_yaw))   # in (-pi, pi], as the official
        start = 0
        for lid, lane in zip(cand, lanes):
            sl = slice(start, start + len(lane))
            start += len(lane)
            if not box[sl].any():
                continue
            local.append(np.concatenate([xy[sl], rel[sl, None], prepared.lane_flags[lid]],
                                        axis=1))
            ids.append(lid)
    return build_lane_graph(local, ids, prepared.successors, cfg.polyline_length,
                            cfg.map_extent, cfg.prox_dist, cfg.prox_yaw)


# --- batching -----------------------------------------------------------------------------------
def _pad_agents(agents: list[np.ndarray], n: int, rows: int) -> tuple[np.ndarray, np.ndarray]:
    feats = np.zeros((n, rows, 5))
    masks = np.ones((n, rows, 5))
    for i, a in enumerate(agents):
        feats[i, :len(a)] = a
        masks[i, :len(a)] = 0
    return feats, masks


def _agent_node_mask(graph: LaneGraph, feats: np.ndarray, masks: np.ndarray, n_nodes: int,
                     dist: float) -> np.ndarray:
    """``[n_nodes, V]``: 0 where agent ``j``'s row ``-1`` (official quirk, see the module
    docstring) lies within ``dist`` of a pose of node ``i``, else 1 (and 1 for empty slots)."""
    out = np.ones((n_nodes, len(feats)))
    present = (masks[:, :, 0] == 0).any(1)
    if not present.any():
        return out
    padded, pmask = padded_poses(graph.nodes)                     # [n,P,3], [n,P]
    loc = feats[present, -1, :2]                                  # [V',2]
    d = np.linalg.norm(padded[:, :, None, :2] - loc[None, None], axis=-1)    # [n,P,V']
    d = np.where(pmask[:, :, None], d, np.inf).min(1)                        # [n,V']
    out[:graph.num_nodes, np.flatnonzero(present)] = np.where(d <= dist, 0.0, 1.0)
    return out


def _check_size(name: str, need: int, fixed: int | None) -> int:
    if fixed is None:
        return need
    if need > fixed:
        raise ValueError(f"collate_pgp({name}): a sample needs {need}, more than the fixed "
                         f"size {fixed}")
    return fixed


def collate_pgp(samples: list[PGPSample], *, max_nodes: int | None = None,
                max_edges: int | None = None, max_vehicles: int | None = None,
                max_pedestrians: int | None = None, max_poses: int = 20,
                agent_node_dist: float = 10.0,
                dtype: torch.dtype = torch.float32) -> tuple[dict, dict]:
    """Pad samples into PGP's batched ``inputs`` and ``ground_truth`` dictionaries.

    Sizes default to the batch maxima (at least 1 node, 1 vehicle and 1 pedestrian slot, so that
    every tensor is non-empty as in the official arrays); nodes are padded to ``max_poses``
    (``polyline_length``) poses as in the official arrays. Terminal edges and goal states are
    numbered against the padded node count ``N`` (node ``i``'s goal is ``N + i``).

    Returns ``(inputs, ground_truth)``: ``inputs`` as the official ``PredictionModel`` takes it,
    ``ground_truth`` with ``traj`` ``[B,F,2]``, ``traj_valid`` ``[B,F]`` and ``evf_gt``.
    """
    if not samples:
        raise ValueError("collate_pgp(samples): expected at least one sample, got none")
    B = len(samples)
    N = _check_size("max_nodes", max(s.graph.num_nodes for s in samples), max_nodes)
    E = _check_size("max_edges", max(s.graph.max_edges for s in samples), max_edges)
    V = _check_size("max_vehicles", max(1, max(len(s.vehicles) for s in samples)), max_vehicles)
    Q = _check_size("max_pedestrians", max(1, max(len(s.pedestrians) for s in samples)),
                    max_pedestrians)
    P = _check_size("max_poses", max(max(len(nd) for nd in s.graph.nodes) for s in samples),
                    max_poses)
    rows = samples[0].target.shape[0]
    H = len(samples[0].node_seq)

    node_feats = np.zeros((B, N, P, 6))
    node_masks = np.ones((B, N, P, 6))
    s_next = np.zeros((B, N, E + 1))
    etype = np.zeros((B, N, E + 1), dtype=np.int64)
    evf = np.zeros((B, N, E + 1))
    veh = np.zeros((B, V, rows, 5))
    veh_m = np.ones((B, V, rows, 5))
    ped = np.zeros((B, Q, rows, 5))
    ped_m = np.ones((B, Q, rows, 5))
    an_v = np.ones((B, N, V))
    an_p = np.ones((B, N, Q))
    init = np.zeros((B, N))
    seq = np.zeros((B, H))
    target = np.stack([s.target for s in samples])
    traj = np.stack([s.future for s in samples])
    traj_valid = np.stack([s.future_valid for s in samples])
    for b, s in enumerate(samples):
        g = s.graph
        n = g.num_nodes
        for i, nd in enumerate(g.nodes):
            node_feats[b, i, :len(nd)] = nd
            node_masks[b, i, :len(nd)] = 0
        sn, et = g.edge_tables(N, E)
        s_next[b, :n], etype[b, :n] = sn[:n], et[:n]
        e_s = s.evf.shape[1] - 1
        evf[b, :n, :e_s] = s.evf[:, :e_s]
        evf[b, :n, -1] = s.evf[:, -1]
        vf, vm = _pad_agents(s.vehicles, V, rows)
        pf, pm = _pad_agents(s.pedestrians, Q, rows)
        veh[b], veh_m[b], ped[b], ped_m[b] = vf, vm, pf, pm
        an_v[b, :n] = _agent_node_mask(g, vf, vm, n, agent_node_dist)
        an_p[b, :n] = _agent_node_mask(g, pf, pm, n, agent_node_dist)
        init[b, :n] = s.init_node
        seq[b] = np.where(np.arange(H) >= s.goal_from, s.node_seq + N, s.node_seq)

    def f(x: np.ndarray) -> Tensor:
        return torch.as_tensor(x, dtype=dtype, device="cpu")

    inputs = {
        "target_agent_representation": f(target),
        "surrounding_agent_representation": {"vehicles": f(veh), "vehicle_masks": f(veh_m),
                                             "pedestrians": f(ped),
                                             "pedestrian_masks": f(ped_m)},
        "map_representation": {"lane_node_feats": f(node_feats), "lane_node_masks": f(node_masks),
                               "s_next": f(s_next),
                               "edge_type": torch.as_tensor(etype, device="cpu")},
        "agent_node_masks": {"vehicles": f(an_v), "pedestrians": f(an_p)},
        "init_node": f(init),
        "node_seq_gt": f(seq),
    }
    ground_truth = {"traj": f(traj), "traj_valid": torch.as_tensor(traj_valid, device="cpu"),
                    "evf_gt": f(evf)}
    return inputs, ground_truth


# --- synthetic inputs ---------------------------------------------------------------------------
def synthetic_inputs(batch: int = 2, nodes: int = 12, edges: int = 3, vehicles: int = 4,
                     pedestrians: int = 2, poses: int = 20, seed: int = 0,
                     dtype: torch.dtype = torch.float32) -> dict:
    """A random but well-formed PGP input dictionary (for tests and parity checks).

    Each sample gets a random number of real nodes (a chain of successors plus random proximal
    edges), variable-length node polylines and agent histories, float agent-node masks, and an
    ``init_node`` distribution over a few real nodes.
    """
    rng = np.random.default_rng(seed)
    B, N, E, V, Q, P = batch, nodes, edges, vehicles, pedestrians, poses
    feats = np.zeros((B, N, P, 6))
    masks = np.ones((B, N, P, 6))
    s_next = np.zeros((B, N, E + 1))
    etype = np.zeros((B, N, E + 1), dtype=np.int64)
    init = np.zeros((B, N))
    for b in range(B):
        n = int(rng.integers(max(2, N // 2), N + 1))
        for i in range(n):
            L = int(rng.integers(2, P + 1))
            xy = np.cumsum(rng.normal(0, 1, (L, 2)), 0) + rng.normal(0, 15, 2)
            feats[b, i, :L, :2] = xy
            feats[b, i, :L, 2] = rng.uniform(-np.pi, np.pi)
            feats[b, i, :L, 3:5] = rng.integers(0, 2, (L, 2))
            masks[b, i, :L] = 0
            k = 0
            if i + 1 < n and rng.random() < 0.8:
                s_next[b, i, k], etype[b, i, k] = i + 1, 1
                k += 1
            while k < E and rng.random() < 0.4:
                s_next[b, i, k], etype[b, i, k] = int(rng.integers(0, n)), 2
                k += 1
            feats[b, i, :L, 5] = float(etype[b, i, 0] != 1)
            s_next[b, i, -1], etype[b, i, -1] = i + N, 3
        start = rng.choice(n, size=int(rng.integers(1, min(3, n) + 1)), replace=False)
        init[b, start] = 1.0 / len(start)

    def agents(count: int) -> tuple[np.ndarray, np.ndarray]:
        x = np.zeros((B, count, 5, 5))
        m = np.ones((B, count, 5, 5))
        for b in range(B):
            for j in range(int(rng.integers(0, count + 1))):
                L = int(rng.integers(1, 6))
                x[b, j, :L] = rng.normal(0, 5, (L, 5))
                m[b, j, :L] = 0
        return x, m

    veh, veh_m = agents(V)
    ped, ped_m = agents(Q)
    target = rng.normal(0, 3, (B, 5, 5))

    def f(x: np.ndarray) -> Tensor:
        return torch.as_tensor(x, dtype=dtype, device="cpu")

    return {
        "target_agent_representation": f(target),
        "surrounding_agent_representation": {"vehicles": f(veh), "vehicle_masks": f(veh_m),
                                             "pedestrians": f(ped), "pedestrian_masks": f(ped_m)},
        "map_representation": {"lane_node_feats": f(feats), "lane_node_masks": f(masks),
                               "s_next": f(s_next),
                               "edge_type": torch.as_tensor(etype, device="cpu")},
        "agent_node_masks": {"vehicles": f(rng.integers(0, 2, (B, N, V))),
                             "pedestrians": f(rng.integers(0, 2, (B, N, Q)))},
        "init_node": f(init),
        "node_seq_gt": f(np.zeros((B, 15))),
    }
