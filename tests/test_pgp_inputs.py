"""PGP's input builder: lane graph, successor inference, the per-agent sample, batching, and the
real ScenarioNet nuScenes scenes (skipped when ../shared/data is absent)."""

import math

import numpy as np
import pytest
import torch

from trnet import point_types as pt
from trnet.adapters.pgp import (
    PGP,
    AggregatorConfig,
    DecoderConfig,
    PGPAdapter,
    PGPConfig,
    build_pgp_batch,
    build_sample,
    collate_pgp,
    prepare_scene,
)
from trnet.adapters.pgp.lanegraph import (
    LaneGraph,
    assign_pose_to_node,
    build_lane_graph,
    infer_successors,
    lane_poses,
    proximal_edges,
    split_lane,
    successor_edges,
    visited_edges,
)
from trnet.data.scene import Scene


def line(p0, p1, step=1.0):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    n = round(np.linalg.norm(p1 - p0) / step)
    return p0 + (p1 - p0) * np.linspace(0, 1, n + 1)[:, None]


# --- lanes ------------------------------------------------------------------------------------
def test_lane_poses_yaw_resampling_and_duplicates():
    p = line((0, 0), (10, 10), step=0.5)
    p = np.concatenate([p[:3], p[2:3], p[3:]])            # a duplicate point
    poses = lane_poses(p)
    assert len(poses) == len(p) - 1
    assert np.allclose(poses[:, 2], math.pi / 4)
    sparse = np.array([[0.0, 0.0], [0.0, 10.0], [0.0, 20.5]])
    rs = lane_poses(sparse, resolution=1.0)
    assert len(rs) == math.ceil(20.5) + 1
    assert np.allclose(np.diff(rs[:, 1]), 20.5 / 21) and np.allclose(rs[:, 2], math.pi / 2)
    # an arc: the yaw at interior points is the tangent (between the two chords)
    a = np.linspace(0, math.pi / 2, 30)
    arc = lane_poses(np.stack([20 * np.cos(a), 20 * np.sin(a)], 1))
    assert np.allclose(arc[1:-1, 2], a[1:-1] + math.pi / 2, atol=1e-3)


def test_infer_successors_on_hand_made_lanes():
    A = lane_poses(line((0, 0), (10, 0)))
    B = lane_poses(line((10, 0), (20, 0)))                          # continues A
    ang = math.radians(30)
    C = lane_poses(line((10, 0), (10 + 8 * math.cos(ang), 8 * math.sin(ang))))  # gentle fork
    D = lane_poses(line((20, 0), (10, 0)))                          # reversed: starts at B's end
    E = lane_poses(line((10.8, 0), (20, 0)))                        # gap 0.8 m: too far
    F = lane_poses(line((10, 0), (10, 10)))                         # 90 degree turn: too sharp
    G = lane_poses(line((10.3, 0.2), (20, 0.2)))                    # small gap: fine
    succ = infer_successors([A, B, C, D, E, F, G], max_gap=0.5, max_yaw=math.pi / 4)
    assert succ[0] == [1, 2, 6]
    assert succ[1] == []          # D starts where B ends but runs backwards
    assert succ[3] == []          # D ends at (10, 0) heading -x; nothing starts there heading -x
    assert infer_successors([A, B], max_gap=0.5)[0] == [1]
    assert infer_successors([A, E], max_gap=1.0)[0] == [1]


def test_split_lane_follows_the_official_rule():
    for n in (1, 5, 20, 21, 39, 41, 45, 100):
        poses = np.arange(n, dtype=float)[:, None]
        parts = split_lane(poses, 20)
        pieces = math.ceil(n / 20)
        size = math.ceil(n / pieces)
        assert [len(p) for p in parts] == [min(size, n - k * size) for k in range(pieces)]
        assert np.array_equal(np.concatenate(parts), poses)


def test_successor_edges_within_and_across_lanes():
    # lane 0 -> nodes 0,1; lane 2 -> node 2; lane 1 (not in the graph) is a successor of lane 0
    assert successor_edges([0, 0, 2], [[2, 1], [], []]) == [[1], [2], []]


def _brute_prox(nodes, succ, dist=4.0, yaw=math.pi / 4):
    n = len(nodes)
    out = [[] for _ in range(n)]
    for i in range(n):
        for j in range(i + 1, n):
            if j in succ[i] or i in succ[j]:
                continue
            d = min(np.hypot(*(p - q)) for p in nodes[i][:, :2] for q in nodes[j][:, :2])
            yi = math.atan2(np.sin(nodes[i][:, 2]).mean(), np.cos(nodes[i][:, 2]).mean())
            yj = math.atan2(np.sin(nodes[j][:, 2]).mean(), np.cos(nodes[j][:, 2]).mean())
            dy = math.atan2(math.sin(yi - yj), math.cos(yi - yj))
            if d <= dist and abs(dy) <= yaw:
                out[i].append(j)
                out[j].append(i)
    return out


def test_proximal_edges_match_brute_force():
    rng = np.random.default_rng(0)
    nodes = []
    for _ in range(25):
        L = int(rng.integers(1, 8))
        start, yaw = rng.uniform(-15, 15, 2), rng.uniform(-math.pi, math.pi)
        xy = start + np.arange(L)[:, None] * np.array([math.cos(yaw), math.sin(yaw)])
        nodes.append(np.concatenate([xy, np.full((L, 1), yaw + rng.normal(0, 0.2))], 1))
    succ = [[i + 1] if i % 3 == 0 and i + 1 < 25 else [] for i in range(25)]
    assert proximal_edges(nodes, succ) == _brute_prox(nodes, succ)


def test_edge_tables_layout():
    g = LaneGraph([np.zeros((2, 6))] * 3, [0, 0, 1], [[1], [2], []], [[2], [], [0]])
    s_next, et = g.edge_tables(5, 3)
    assert s_next.shape == et.shape == (5, 4)
    assert s_next[0].tolist() == [1, 2, 0, 5] and et[0].tolist() == [1, 2, 0, 3]
    assert s_next[2].tolist() == [0, 0, 0, 7] and et[2].tolist() == [2, 0, 0, 3]
    assert et[3:].sum() == 0


def test_assign_pose_prefers_aligned_nodes():
    aligned = np.array([[2.0, 0.0, 0.0], [2.0, 1.0, 0.0]])
    opposite = np.array([[0.5, 0.0, math.pi], [0.5, 1.0, math.pi]])
    assert assign_pose_to_node([opposite, aligned], np.zeros(3)) == 1
    assert list(assign_pose_to_node([opposite, aligned], np.zeros(3), 3, math.pi / 4,
                                    multiple=True)) == [1]
    far = np.array([[50.0, 0.0, 0.0]])
    assert assign_pose_to_node([far, opposite], np.zeros(3)) == 1      # nearest as fallback


def test_visited_edges_on_a_straight_road():
    # three consecutive 20-pose nodes along +y (the agent's forward direction)
    ys = np.arange(-5, 55, 1.0)
    lane = np.stack([np.zeros_like(ys), ys, np.zeros_like(ys), np.zeros_like(ys),
                     np.zeros_like(ys)], 1)
    g = build_lane_graph([lane], [0], [[]])
    assert g.num_nodes == 3 and g.succ == [[1], [2], []]
    s_next, et = g.edge_tables(3, g.max_edges)
    future = np.stack([np.zeros(12), 4.0 * np.arange(1, 13)], 1)     # 48 m straight ahead
    seq, evf, goal_from = visited_edges(g, s_next, et, future)
    assert seq[:3].tolist() == [0, 1, 2] and goal_from == 3 and (seq[3:] == 2).all()
    assert evf[0, 0] == 1 and evf[1, 0] == 1 and evf[2, -1] == 1 and evf.sum() == 3


# --- one scene, by hand -------------------------------------------------------------------------
def hand_scene(yaw=math.pi / 6, speed=10.0):
    """A straight road along ``yaw``; a target driving on it; a car 20 m ahead; a pedestrian 6 m
    to the target's left; a short-history car. 2 Hz, current index 6 (3 s of past)."""
    T, t = 19, 6
    u = np.array([math.cos(yaw), math.sin(yaw)])
    left = np.array([-math.sin(yaw), math.cos(yaw)])
    base = np.array([100.0, -40.0])
    times = (np.arange(T) - t) * 0.5
    tgt = base + np.outer(times * speed, u)
    ahead = base + 20 * u + np.outer(times * speed, u)
    ped = base + 6 * left + np.zeros((T, 2))
    short = base + 40 * u + np.outer(times * speed, u)
    pos = np.stack([tgt, ahead, ped, short]).astype(np.float32)
    valid = np.ones((4, T), bool)
    valid[3, :t - 1] = False                                     # observed for 2 steps only
    heads = np.full((4, T), yaw, np.float32)
    road = base + np.outer(np.arange(-60, 120, 1.0), u)
    other_road = base + 30 * left + np.outer(np.arange(0, 60, 1.0), -u)
    return Scene(scene_id="hand", positions=pos, headings=heads, valid=valid,
                 agent_ids=["t", "a", "p", "s"],
                 agent_types=["vehicle", "vehicle", "pedestrian", "cyclist"],
                 target_indices=np.array([0]), current_index=t, dt=0.5,
                 map_polylines=[road.astype(np.float32), other_road.astype(np.float32)],
                 map_types=np.array([pt.LANE_CENTERLINE, pt.LANE_CENTERLINE]))


def test_sample_in_the_agent_frame():
    scene = hand_scene()
    s = build_sample(scene, 0)
    # history: straight behind (+y forward), 5 m per 0.5 s, present at the origin
    assert np.allclose(s.target[:, 0], 0, atol=1e-4)
    assert np.allclose(s.target[:, 1], [-20, -15, -10, -5, 0], atol=1e-4)
    assert np.allclose(s.target[:, 2], 10.0, atol=1e-3) and np.allclose(s.target[:, 3:], 0,
                                                                        atol=1e-3)
    veh = sorted(s.vehicles, key=len)
    assert len(s.vehicles) == 2 and len(s.pedestrians) == 1
    assert np.allclose(veh[-1][-1, :2], [0, 20], atol=1e-4)       # the car ahead, now
    assert len(veh[0]) == 2 and np.allclose(veh[0][-1, :2], [0, 40], atol=1e-4)
    assert np.allclose(s.pedestrians[0][-1, :2], [-6, 0], atol=1e-4)  # left is -x
    assert np.allclose(s.future[:, 1], 5.0 * np.arange(1, 13), atol=1e-4)
    # lanes: the road under the agent has relative yaw 0, the other one pi
    yaws = np.concatenate([n[:, 2] for n in s.graph.nodes])
    assert np.all((np.abs(yaws) < 1e-5) | (np.abs(np.abs(yaws) - math.pi) < 1e-5))
    first = int(np.argmax(s.init_node))
    assert s.init_node.sum() == pytest.approx(1.0)
    assert abs(s.graph.nodes[first][:, 2]).max() < 1e-5
    assert np.abs(s.graph.nodes[first][:, 0]).max() < 1e-4
    assert s.init_node[s.node_seq[0]] > 0 and s.goal_from > 1


def test_builder_is_rotation_equivariant():
    a = build_sample(hand_scene(yaw=0.2), 0)
    b = build_sample(hand_scene(yaw=2.9), 0)
    assert np.allclose(a.target, b.target, atol=1e-3)
    assert np.allclose(a.future, b.future, atol=1e-3)
    assert a.graph.num_nodes == b.graph.num_nodes
    for x, y in zip(a.graph.nodes, b.graph.nodes):
        assert np.allclose(x[:, :2], y[:, :2], atol=2e-3)
        assert np.allclose(np.angle(np.exp(1j * (x[:, 2] - y[:, 2]))), 0, atol=1e-4)
    assert a.graph.succ == b.graph.succ and a.graph.prox == b.graph.prox


def test_collate_offsets_goals_and_agent_node_quirk():
    scene = hand_scene()
    prepared = prepare_scene(scene)
    samples = [build_sample(scene, 0, prepared=prepared), build_sample(scene, 1, prepared=prepared)]
    inputs, gt = collate_pgp(samples, max_nodes=40, max_vehicles=6, max_pedestrians=3)
    mp = inputs["map_representation"]
    N = 40
    for b, s in enumerate(samples):
        n = s.graph.num_nodes
        assert torch.equal(mp["s_next"][b, :n, -1], torch.arange(n) + float(N))
        assert (mp["edge_type"][b, :n, -1] == 3).all() and (mp["edge_type"][b, n:] == 0).all()
        assert (mp["lane_node_masks"][b, n:] == 1).all()
        seq = inputs["node_seq_gt"][b]
        assert (seq[s.goal_from:] >= N).all() and (seq[:s.goal_from] < N).all()
    assert inputs["surrounding_agent_representation"]["vehicles"].shape == (2, 6, 5, 5)
    # the short-history cyclist sits 40 m ahead, but its padded row -1 is (0, 0): the official
    # mask therefore attends it from the nodes near the target itself
    veh = samples[0].vehicles
    j = min(range(len(veh)), key=lambda i: len(veh[i]))
    near_origin = [i for i, nd in enumerate(samples[0].graph.nodes)
                   if np.linalg.norm(nd[:, :2], axis=1).min() <= 10]
    assert near_origin
    assert (inputs["agent_node_masks"]["vehicles"][0, near_origin, j] == 0).all()
    with pytest.raises(ValueError, match="max_nodes"):
        collate_pgp(samples, max_nodes=1)
    assert gt["traj"].shape == (2, 12, 2) and bool(gt["traj_valid"].all())


def test_pgp_batch_from_scenes_runs_the_port():
    scene = hand_scene()
    pb = build_pgp_batch([scene])
    assert pb.num_rows == 4 and pb.agent_mask.tolist() == [[True] * 4]
    cfg = PGPConfig(aggregator=AggregatorConfig(num_samples=40, horizon=5),
                    decoder=DecoderConfig(num_samples=40))
    with torch.no_grad():
        props, _ = PGPAdapter(seed=0)(PGP(cfg).eval(), pb)
    props.validate()
    fut, mask = PGPAdapter().targets(pb)
    assert fut.shape == (1, 4, 12, 2) and bool(mask[0, 0].all())
    # batch frame = source frame - first target's current position
    assert torch.allclose(pb.origins[0, 0], torch.zeros(2), atol=1e-4)
    only_veh = build_pgp_batch([scene], agent_types=("vehicle",))
    assert only_veh.agent_mask.tolist() == [[True, True, False, False]]
    assert only_veh.stats["agents_not_predicted:pedestrian"] == 1


# --- the real ScenarioNet nuScenes scenes ---------------------------------------------------------
@pytest.fixture
def nuscenes_dir(shared_data):
    d = shared_data / "scenarionet" / "nuscenes_0"
    if not d.is_dir():
        pytest.skip(f"{d} is absent")
    return d


def test_successor_inference_on_real_lanes(shared_data):
    from trnet.data.scenarionet import read_scenarionet_dir
    root = shared_data / "scenarionet"
    folders = sorted(p for p in root.glob("nuscenes_*") if p.is_dir())
    if not folders:
        pytest.skip(f"no nuscenes_* folders under {root}")
    for folder in folders[:3]:
        scenes, _ = read_scenarionet_dir(folder, past=7, future=12, rate_hz=2, stride=100,
                                         limit=1)
        prepared = prepare_scene(scenes[0])
        assert prepared.successor_source == "geometry"      # these files carry no links
        lanes, succ = prepared.lanes, prepared.successors
        with_succ = sum(1 for s in succ if s) / len(succ)
        assert with_succ > 0.85, with_succ
        for a, ss in enumerate(succ):
            for b in ss:
                assert np.linalg.norm(lanes[a][-1, :2] - lanes[b][0, :2]) <= 0.5
        # connected lanes in these files share the joint point exactly
        gaps = [np.linalg.norm(lanes[a][-1, :2] - lanes[b][0, :2]) for a, ss in enumerate(succ)
                for b in ss]
        assert np.median(gaps) < 1e-6


def test_builder_on_real_scenarionet_window(nuscenes_dir):
    from trnet.data.batch import collate
    from trnet.data.scenarionet import read_scenarionet_dir
    scenes, _ = read_scenarionet_dir(nuscenes_dir, past=7, future=12, rate_hz=2, stride=100,
                                     limit=1)
    batch = collate(scenes[:1], past=7, future=12, max_agents=12)
    pb = build_pgp_batch(batch)
    x = pb.inputs
    R, N = x["init_node"].shape
    assert R == int(batch.agent_mask.sum()) == pb.num_rows
    assert torch.allclose(x["init_node"].sum(1), torch.ones(R), atol=1e-5)
    et, sn = x["map_representation"]["edge_type"], x["map_representation"]["s_next"]
    real = et[:, :, :-1] > 0
    assert (sn[:, :, :-1][real] < N).all() and (sn[:, :, :-1][real] >= 0).all()
    node_real = (x["map_representation"]["lane_node_masks"][..., 0] == 0).any(-1)
    assert ((et[:, :, -1] == 3) == node_real).all()
    for v in (x["target_agent_representation"], x["map_representation"]["lane_node_feats"]):
        assert torch.isfinite(v).all()
    # rotation check on real data: moving vehicle targets go forward (+y) in their own frame
    t_rows = [r for r, (b, n) in enumerate(pb.rows.tolist()) if bool(pb.target_mask[b, n])]
    first = pb.ground_truth["traj"][t_rows, 0]           # 0.5 s ahead: along the heading
    assert (first[:, 1] > 0.3).all() and (first[:, 0].abs() < 0.3 * first[:, 1]).all()
    # ... and start on a lane heading their way
    init_yaw = []
    feats = x["map_representation"]["lane_node_feats"]
    for r in t_rows:
        i = int(x["init_node"][r].argmax())
        init_yaw.append(float(feats[r, i, 0, 2]))
    assert np.mean(np.abs(init_yaw) < math.pi / 4) > 0.8
    cfg = PGPConfig(aggregator=AggregatorConfig(num_samples=40, horizon=6),
                    decoder=DecoderConfig(num_samples=40))
    with torch.no_grad():
        props, ctx = PGPAdapter(seed=0)(PGP(cfg).eval(), batch)
    props.validate(), ctx.validate(batch_size=1)


def test_named_first_stage_round_trip(tmp_path):
    from trnet.adapter import load_first_stage
    from trnet.adapters.pgp import save_first_stage
    cfg = PGPConfig(aggregator=AggregatorConfig(num_samples=30, horizon=4),
                    decoder=DecoderConfig(num_samples=30))
    save_first_stage(PGP(cfg), tmp_path / "fs", score_source="pgp_probs", seed=3, max_agents=8)
    first = load_first_stage("pgp", tmp_path / "fs")
    assert first.adapter.score_source == "pgp_probs" and first.adapter.seed == 3
    batch = first.make_batch([hand_scene()])        # 2 Hz scene: 3 s past -> 7 steps, 12 future
    assert batch.history.shape[2] == 7 and batch.future.shape[2] == 12
    with torch.no_grad():
        props, _ = first.adapter(first.predictor, batch)
    props.validate()
    fut, mask = first.adapter.targets(batch)
    assert torch.allclose(fut[mask], batch.future[mask])
    with pytest.raises(ValueError, match="unknown options"):
        save_first_stage(PGP(cfg), tmp_path / "bad", colour="red")
