"""HiVTAdapter and the HiVT input builder: hooks, frames, masks, loss, no mutation, and the
builder on real Argoverse 1 files (skipped when ../shared/data is absent)."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch
from helpers import SHARED_DATA
from torch import nn

from trnet.adapter import resolve_adapter
from trnet.adapters.hivt import (
    HiVT,
    HiVTAdapter,
    build_from_batch,
    build_scene,
    build_scenes,
    hivt_training_loss,
)
from trnet.adapters.hivt.decoder import MLPDecoder
from trnet.adapters.hivt.graph import rotation_matrices
from trnet.bench.synthetic import synthetic_scene, transformed
from trnet.data.batch import collate
from trnet.point_types import ROAD_CENTERLINE
from trnet.types import Proposals

torch.set_num_threads(1)
AV1 = SHARED_DATA / "av1"
NAVMAP = SHARED_DATA / "av1-navmap"


def scenes(n: int = 3, seed: int = 10) -> list:
    return [synthetic_scene(seed + b, n_agents=5 + 2 * b, scene_id=str(b)) for b in range(n)]


@pytest.fixture(scope="module")
def port() -> HiVT:
    torch.manual_seed(0)
    return HiVT().eval()


def snapshot(obj):
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: snapshot(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, dict):
        return {k: snapshot(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [snapshot(v) for v in obj]
    if isinstance(obj, torch.Tensor):
        return obj.clone()
    if isinstance(obj, np.ndarray):
        return obj.copy()
    return obj


def same(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b))
    if isinstance(a, torch.Tensor):
        return a.dtype == b.dtype and a.shape == b.shape and torch.equal(a, b)
    if isinstance(a, np.ndarray):
        return a.dtype == b.dtype and np.array_equal(a, b)
    return a == b


def assert_same_proposals(p: Proposals, q: Proposals) -> None:
    for f in ("trajectories", "scores", "features", "origins", "headings", "agent_mask",
              "target_mask"):
        assert torch.equal(getattr(p, f), getattr(q, f)), f


class PerfectHiVT(nn.Module):
    """HiVT-shaped: predicts every mode as the ground truth in each agent's frame, and mutates
    its input like the official forward (rotates ``data.y`` in place, writes ``rotate_mat``)."""

    def __init__(self) -> None:
        super().__init__()
        self.historical_steps, self.future_steps, self.rotate = 20, 30, True
        self.local_encoder = nn.Module()
        self.global_interactor = nn.Module()
        self.decoder = MLPDecoder(8, 8, 30, 6)

    def forward(self, data):
        rot = rotation_matrices(data["rotate_angles"])
        data.y = torch.bmm(data.y, rot)  # as the official code does
        data.y.mul_(1.0)
        data["rotate_mat"] = rot
        data["positions"].add_(123.0)  # an in-place write the adapter must absorb
        N = data.y.shape[0]
        local = torch.zeros(N, 8)
        _, pi = self.decoder(local, torch.zeros(6, N, 8))
        y_hat = torch.cat((data.y.expand(6, -1, -1, -1), torch.ones(6, N, 30, 2)), -1)
        return y_hat, pi


# --- detection -----------------------------------------------------------------------------------
def test_matches_port_and_hivt_shaped_modules(port: HiVT) -> None:
    assert HiVTAdapter.matches(port)
    assert HiVTAdapter.matches(PerfectHiVT())
    assert not HiVTAdapter.matches(nn.Linear(2, 2))
    assert not HiVTAdapter.matches(object())
    assert isinstance(resolve_adapter(port), HiVTAdapter)
    assert HiVTAdapter().config_hint(HiVT(embed_dim=128)) == {"feature_dim": 128, "num_modes": 6,
                                                              "horizon": 30}


# --- a trnet Batch -------------------------------------------------------------------------------
def test_batch_path_proposals_features_and_hook_removal(port: HiVT) -> None:
    batch = collate(scenes(), 20, 30)
    adapter = HiVTAdapter()
    n_hooks = len(port.decoder.aggr_embed._forward_hooks)
    props, ctx = adapter(port, batch)
    props.validate()
    assert len(port.decoder.aggr_embed._forward_hooks) == n_hooks
    assert ctx is batch.scene
    B, N = batch.agent_mask.shape
    assert props.trajectories.shape == (B, N, 6, 30, 2) and props.features.shape == (B, N, 6, 64)
    assert torch.equal(props.agent_mask, batch.agent_mask)
    assert torch.equal(props.target_mask, batch.target_mask)
    # features are exactly decoder.aggr_embed's output, scores softmax(pi)
    inp = build_from_batch(batch)
    grabbed = []
    h = port.decoder.aggr_embed.register_forward_hook(lambda m, i, o: grabbed.append(o))
    with torch.no_grad():
        _, pi = port(inp)
    h.remove()
    b, s = inp["batch"], inp["slot"]
    assert torch.equal(props.features[b, s], grabbed[0].transpose(0, 1))
    assert torch.allclose(props.scores[b, s], torch.softmax(pi, -1))
    assert torch.allclose(props.origins[batch.agent_mask], batch.origins[batch.agent_mask])


def test_batch_path_never_mutates_and_is_repeatable(port: HiVT) -> None:
    batch = collate(scenes(), 20, 30)
    before = snapshot(batch)
    adapter = HiVTAdapter()
    p1, _ = adapter(port, batch)
    p2, _ = adapter(port, batch)
    assert_same_proposals(p1, p2)
    assert same(snapshot(batch), before)


@pytest.mark.parametrize("path", ["batch", "native"])
def test_perfect_predictor_lands_on_the_ground_truth(path: str) -> None:
    """A predictor that outputs the ground truth in HiVT's agent frames must come out of the
    adapter exactly on ``targets(batch)``: the frame changes are right."""
    sc = [transformed(s, 0.7, (50.0, 20.0)) for s in scenes()]
    batch = collate(sc, 20, 30) if path == "batch" else build_scenes(sc)
    before = snapshot(batch)
    adapter = HiVTAdapter()
    fake = PerfectHiVT().eval()
    props, _ = adapter(fake, batch)
    future, mask = adapter.targets(batch, fake)
    assert same(snapshot(batch), before)  # the fake's in-place writes hit a private copy
    m = mask & props.agent_mask[:, :, None]
    if path == "batch":  # HiVT predicts nothing (y = 0) for agents with fewer than 2 past steps
        m &= (batch.history_mask.sum(-1) >= 2)[:, :, None]
    assert int(m.sum()) > 100
    for k in range(6):
        torch.testing.assert_close(props.trajectories[:, :, k][m], future[m], atol=2e-4, rtol=0)
    assert "rotate_mat" not in (batch if isinstance(batch, dict) else {})


def test_native_path_protects_the_caller_from_in_place_writes() -> None:
    inp = build_scenes(scenes())
    before = snapshot(inp)
    adapter = HiVTAdapter()
    fake = PerfectHiVT().eval()
    p1, c1 = adapter(fake, inp)
    p2, c2 = adapter(fake, inp)
    assert same(snapshot(inp), before)
    assert "rotate_mat" not in inp
    assert_same_proposals(p1, p2)
    assert torch.equal(c1.points, c2.points)


@pytest.mark.parametrize("path", ["batch", "native"])
def test_rotating_and_translating_the_scene_moves_the_proposals(port: HiVT, path: str) -> None:
    angle = 2.1
    R = rotation_matrices(torch.tensor(angle))
    sc = scenes()
    moved = [transformed(s, angle, (-300.0, 75.0)) for s in sc]
    build = (lambda s: collate(s, 20, 30)) if path == "batch" else build_scenes
    adapter = HiVTAdapter()
    p0, c0 = adapter(port, build(sc))
    p1, c1 = adapter(port, build(moved))
    am = p0.agent_mask
    assert torch.equal(am, p1.agent_mask)
    # both scene frames are centred on the target, so only the rotation remains
    torch.testing.assert_close(p1.trajectories[am], p0.trajectories[am] @ R.T, atol=2e-3, rtol=0)
    torch.testing.assert_close(p1.origins[am], p0.origins[am] @ R.T, atol=1e-3, rtol=0)
    dh = torch.atan2(torch.sin(p1.headings - p0.headings - angle),
                     torch.cos(p1.headings - p0.headings - angle))
    assert float(dh[am].abs().max()) < 1e-3
    torch.testing.assert_close(p1.scores[am], p0.scores[am], atol=1e-4, rtol=0)
    torch.testing.assert_close(p1.features[am], p0.features[am], atol=1e-3, rtol=0)
    v0, v1 = c0.point_mask, c1.point_mask
    assert torch.equal(v0, v1) and int(v0.sum()) > 0
    torch.testing.assert_close(c1.points[v1], c0.points[v0] @ R.T, atol=1e-3, rtol=0)


def test_native_and_batch_paths_agree(port: HiVT) -> None:
    """The two builders, with the agents observed now, give the same proposals (HiVT is
    invariant to the frame; the native path is rotated by the target's heading)."""
    sc = scenes()
    a, _ = HiVTAdapter()(port, collate(sc, 20, 30))
    b, _ = HiVTAdapter()(port, build_scenes(sc, agents="current"))
    am = a.agent_mask
    assert torch.equal(am, b.agent_mask[:, : am.shape[1]])
    torch.testing.assert_close(a.trajectories[am], b.trajectories[:, : am.shape[1]][am],
                               atol=2e-3, rtol=0)
    torch.testing.assert_close(a.scores[am], b.scores[:, : am.shape[1]][am], atol=1e-4, rtol=0)


def test_first_stage_loss_in_training_mode_only() -> None:
    torch.manual_seed(1)
    m = HiVT()
    batch = collate(scenes(), 20, 30)
    adapter = HiVTAdapter()
    m.eval()
    assert adapter(m, batch)[0].first_stage_loss is None
    m.train()
    torch.manual_seed(5)
    props, _ = adapter(m, batch)
    inp = build_from_batch(batch)
    torch.manual_seed(5)
    y_hat, pi = m(inp)
    want = hivt_training_loss(inp, y_hat, pi)["total"]
    torch.testing.assert_close(props.first_stage_loss, want)
    props.first_stage_loss.backward()
    assert m.decoder.loc[3].weight.grad is not None
    assert HiVTAdapter(with_loss=False)(m, batch)[0].first_stage_loss is None


def test_native_targets_follow_agent_index_and_scene_context_has_lanes(port: HiVT) -> None:
    inp = build_scenes(scenes())
    props, ctx = HiVTAdapter()(port, inp)
    assert props.target_mask.sum(1).tolist() == [1, 1, 1]
    assert bool(props.target_mask[:, 0].all())  # the target is agent 0 of each scene
    ctx.validate(3)
    assert set(ctx.point_types[ctx.point_mask].tolist()) == {ROAD_CENTERLINE}
    every, _ = HiVTAdapter(targets="all")(port, inp)
    assert torch.equal(every.target_mask, every.agent_mask)


def test_map_points_recovered_from_edges_without_lane_positions(port: HiVT) -> None:
    inp = build_scenes(scenes())
    ctx = HiVTAdapter()(port, inp)[1]
    bare = {k: v for k, v in inp.items() if k not in ("lane_positions", "lane_types", "lane_batch")}
    ctx2 = HiVTAdapter()(port, bare)[1]
    torch.testing.assert_close(ctx2.points[ctx2.point_mask], ctx.points[ctx.point_mask],
                               atol=1e-4, rtol=0)


def test_no_map_gives_an_empty_scene_context(port: HiVT) -> None:
    sc = [synthetic_scene(3, with_map=False)]
    props, ctx = HiVTAdapter()(port, build_scenes(sc))
    assert ctx.num_points == 0 and props.batch_size == 1
    props2, ctx2 = HiVTAdapter()(port, collate(sc, 20, 30))
    assert ctx2.num_points == 0
    props2.validate()


def test_twostage_wraps_the_port() -> None:
    from trnet.model.trnet import TRNet

    two = TRNet.wrap(HiVT())
    assert isinstance(two.adapter, HiVTAdapter)
    out = two(collate(scenes(2), 20, 30))
    assert out.trajectories.shape[2:] == (6, 30, 2)


# --- the builder ---------------------------------------------------------------------------------
def test_builder_hand_computed_small_scene() -> None:
    from trnet.data.scene import Scene

    T = 50
    pos = np.zeros((3, T, 2), np.float32)
    pos[0, :, 0] = np.arange(T)            # target: +x at 1 m/step
    pos[1, :, 1] = 5 + 2 * np.arange(T)    # +y at 2 m/step
    pos[2, :, 0] = 100                     # seen at steps 3 and 4 only
    valid = np.ones((3, T), bool)
    valid[1, 10] = False
    valid[2] = False
    valid[2, 3:5] = True
    road = np.float32([[0, 10], [4, 10], [4, 14], [300, 14]])
    sc = Scene("42", pos + np.float32([1000, 2000]), np.zeros((3, T), np.float32), valid,
               ["t", "o", "gone"], ["vehicle"] * 3, np.array([0]), 19, 0.1,
               [road + np.float32([1000, 2000])], np.array([ROAD_CENTERLINE]), "PIT")
    d = build_scene(sc)
    assert d["num_nodes"] == 3 and d["seq_id"] == 42 and d["agent_index"] == 0
    torch.testing.assert_close(d["origin"], torch.tensor([[1019.0, 2000.0]]))
    assert float(d["theta"]) == 0.0
    torch.testing.assert_close(d["rotate_angles"], torch.tensor([0.0, np.pi / 2, 0.0]))
    assert torch.equal(d["x"][0, 1:], torch.tensor([[1.0, 0.0]]).expand(19, 2))
    assert torch.equal(d["x"][:, 0], torch.zeros(3, 2))
    assert torch.equal(d["x"][1, 10], torch.zeros(2)) and torch.equal(d["x"][1, 11], torch.zeros(2))
    assert bool(d["bos_mask"][1, 11]) and int(d["bos_mask"][1].sum()) == 2
    assert d["bos_mask"][2].nonzero().flatten().tolist() == [3]
    assert bool(d["padding_mask"][2, 20:].all())  # unseen now: no future
    assert torch.equal(d["y"][0, :, 0], torch.arange(1.0, 31.0))
    assert d["edge_index"].shape == (2, 6)
    # road vectors starting within 50 m of an agent seen now:
    # (0,10)->(4,10), (4,10)->(4,14), (4,14)->(300,14)
    assert d["lane_vectors"].tolist() == [[4.0, 0.0], [0.0, 4.0], [296.0, 0.0]]
    la = d["lane_actor_index"]
    assert torch.all(torch.linalg.vector_norm(d["lane_actor_vectors"], dim=-1) < 50)
    for (lane, actor), vec in zip(la.t().tolist(), d["lane_actor_vectors"]):
        torch.testing.assert_close(d["lane_positions"][lane] - d["positions"][actor, 19], vec)
    assert set(la[1].tolist()) <= {0, 1}
    assert torch.equal(d["is_intersections"], torch.zeros(3, dtype=torch.uint8))


def test_builder_agents_rule_and_report() -> None:
    s = synthetic_scene(0, n_agents=8)
    s.valid[7, :20] = False  # observed in the future only: not a HiVT agent
    d = build_scene(s)
    assert d["scene_agent_index"].tolist() == [0, 1, 2, 3, 4, 5, 6]
    assert d["report"]["agents_not_observed"] == 1
    assert d["report"]["polylines_not_lanes"] == 1
    assert d["report"]["lane_polylines_single_point"] == 1
    cur = build_scene(s, agents="current")
    assert cur["scene_agent_index"].tolist() == [0, 1, 2, 3, 4, 6]  # agent 5 unseen now
    av = build_scene(s, center="av")
    torch.testing.assert_close(av["origin"][0], torch.from_numpy(s.positions[1, 19]))
    with pytest.raises(ValueError, match="center"):
        build_scene(s, center="ego")


def _av1_files(n: int) -> list[Path]:
    if not AV1.is_dir():
        pytest.skip("../shared/data/av1 is absent")
    from trnet.data.av1 import list_av1_files

    return list_av1_files(AV1)[:n]


@pytest.mark.parametrize("with_map", [False, True])
def test_builder_on_real_av1(with_map: bool, port: HiVT) -> None:
    from trnet.data.av1 import read_av1_file

    if with_map and not NAVMAP.is_dir():
        pytest.skip("../shared/data/av1-navmap is absent")
    files = _av1_files(6)
    sc = [read_av1_file(f, map=NAVMAP if with_map else None) for f in files]
    for s in sc:
        d = build_scene(s, center="av")
        T = 20
        keep = d["scene_agent_index"].numpy()
        assert np.array_equal(keep, np.nonzero(s.valid[:, :T].any(1))[0])
        assert d["agent_index"] == 0 and d["av_index"] == 1  # the reader puts AGENT, AV first
        # positions are the rotated, centred tracks; x their displacements
        c, sn = np.cos(float(d["theta"])), np.sin(float(d["theta"]))
        R = np.array([[c, -sn], [sn, c]])
        want = (s.positions[keep].astype(np.float64) - d["origin"].numpy()[0]) @ R
        v = s.valid[keep]
        np.testing.assert_allclose(d["positions"].numpy()[v], want[v], atol=1e-3)
        both = v[:, 1:T] & v[:, : T - 1]
        dx = d["positions"][:, 1:T] - d["positions"][:, : T - 1]
        both = torch.from_numpy(both)
        torch.testing.assert_close(d["x"][:, 1:][both], dx[both])
        assert not bool(d["x"][:, 1:][~both].any())
        assert torch.equal(d["padding_mask"][:, :T], torch.from_numpy(~v[:, :T]))
        lav = torch.linalg.vector_norm(d["lane_actor_vectors"], dim=-1)
        assert bool((lav < 50).all())
        if with_map:
            assert d["lane_vectors"].shape[0] > 0 and d["lane_actor_index"].shape[1] > 0
            spacing = torch.linalg.vector_norm(d["lane_vectors"], dim=-1)
            assert bool(torch.all(spacing <= 2.0 + 1e-3))
        else:
            assert d["lane_vectors"].shape[0] == 0
    props, _ = HiVTAdapter()(port, build_scenes(sc))
    props.validate()
    assert props.target_mask.sum().item() == len(sc)
    # the trnet batch path on the same files
    batch = collate(sc, 20, 30)
    before = snapshot(batch)
    p2, c2 = HiVTAdapter()(port, batch)
    p2.validate()
    assert same(snapshot(batch), before)
    assert c2 is batch.scene


def test_current_agents_follow_the_trnet_collate_order() -> None:
    from trnet.data.av1 import read_av1_file

    sc = [read_av1_file(f) for f in _av1_files(4)]
    batch = collate(sc, 20, 30)
    for b, s in enumerate(sc):
        d = build_scene(s, agents="current")
        n = d["num_nodes"]
        assert n == int(batch.agent_mask[b].sum())
        hist = d["positions"][:, :20] @ rotation_matrices(d["theta"]).T  # back to source axes
        got = torch.where(batch.history_mask[b, :n, :, None], batch.history[b, :n], 0)
        torch.testing.assert_close(hist, got, atol=2e-3, rtol=0)


def test_batch_without_windows_takes_lanes_from_the_map_points(port: HiVT) -> None:
    batch = collate(scenes(), 20, 30)
    with_windows = build_from_batch(batch)
    bare = dataclasses.replace(batch, windows=None)
    from_points = build_from_batch(bare)
    assert from_points["report"]["lane_segments_from_points"] > 0

    def segments(d):
        R = rotation_matrices(d["theta"])[d["lane_batch"]]
        start = torch.einsum("lc,ldc->ld", d["lane_positions"], R) + d["origin"][d["lane_batch"]]
        vec = torch.einsum("lc,ldc->ld", d["lane_vectors"], R)
        return {(int(b), *torch.round(s * 100).int().tolist(), *torch.round(v * 100).int().tolist())
                for b, s, v in zip(d["lane_batch"], start, vec)}

    # every true road segment is found; the extra ones join the end of a road to the next
    assert segments(with_windows) <= segments(from_points)
    props, _ = HiVTAdapter()(port, bare)
    props.validate()


def test_first_stage_folder_round_trip(tmp_path: Path) -> None:
    from trnet.adapter import load_first_stage as load_named
    from trnet.adapters.hivt import load_first_stage, save_first_stage

    torch.manual_seed(3)
    m = HiVT().eval()
    save_first_stage(m, tmp_path / "first_stage", lane_types=[ROAD_CENTERLINE])
    first = load_named("hivt", tmp_path / "first_stage")
    assert isinstance(first.adapter, HiVTAdapter) and first.adapter.lane_types == (ROAD_CENTERLINE,)
    batch = first.make_batch(scenes(2))
    p0, _ = HiVTAdapter(lane_types=(ROAD_CENTERLINE,))(m, batch)
    p1, _ = first.adapter(first.predictor, batch)
    assert_same_proposals(p0, p1)
    with pytest.raises(ValueError, match="unknown options"):
        save_first_stage(m, tmp_path / "x", radius=3)
    with pytest.raises(FileNotFoundError, match="hivt.safetensors"):
        load_first_stage(tmp_path / "empty")


def test_first_stage_without_lanes_ignores_the_map(tmp_path: Path) -> None:
    """``lane_types=[]`` (examples/hivt/run.py --hivt-lanes none): HiVT sees no lanes, so its
    proposals are those of the same scenes with no map, while the batch keeps its map points."""
    from trnet.adapter import load_first_stage as load_named
    from trnet.adapters.hivt import save_first_stage

    torch.manual_seed(4)
    m = HiVT().eval()
    save_first_stage(m, tmp_path / "blind", lane_types=[])
    blind = load_named("hivt", tmp_path / "blind")
    with_map = [synthetic_scene(20 + b, n_agents=6, scene_id=str(b)) for b in range(2)]
    no_map = [synthetic_scene(20 + b, n_agents=6, scene_id=str(b), with_map=False)
              for b in range(2)]
    batch = blind.make_batch(with_map)
    assert bool(batch.scene.point_mask.any())  # TRNet still has the map
    p_blind, _ = blind.adapter(blind.predictor, batch)
    p_nomap, _ = HiVTAdapter()(m, blind.make_batch(no_map))
    assert_same_proposals(p_blind, p_nomap)
    p_lanes, _ = HiVTAdapter()(m, batch)  # the lanes do change this HiVT's output
    assert not torch.equal(p_lanes.trajectories, p_blind.trajectories)
