"""PGPAdapter on the port and on an official-style PGP (hooks, cluster-to-feature mapping,
frames, scores, no mutation, seeding)."""

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn

from trnet.adapter import resolve_adapter
from trnet.adapters.pgp import (
    PGP,
    AggregatorConfig,
    DecoderConfig,
    PGPAdapter,
    PGPConfig,
    cluster_features,
    recover_labels,
    synthetic_inputs,
)
from trnet.adapters.pgp.batch import PGPBatch
from trnet.adapters.pgp.decoder import TrajectoryClusterer
from trnet.adapters.pgp.frames import agent_to_scene, from_agent_frame, to_agent_frame
from trnet.types import SceneContext

S = 60  # samples per agent, small for speed


def small_pgp(seed=0):
    torch.manual_seed(seed)
    cfg = PGPConfig(aggregator=AggregatorConfig(num_samples=S, horizon=5),
                    decoder=DecoderConfig(num_samples=S))
    return PGP(cfg).eval()


# --- an official-style model: its decoder clusters in a module-level function ----------------
_CLUSTERER = TrajectoryClusterer(10)


def cluster_traj(k, traj):
    """Like the official ``models.decoders.utils.cluster_traj``: modes and float64 probs only."""
    out = _CLUSTERER(traj)
    return out["traj"], out["probs"].double()


class OfficialStyleEncoder(nn.Module):
    """Wraps the port's encoder and, like the official one, writes into ``s_next``."""

    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def forward(self, inputs):
        s_next = inputs["map_representation"]["s_next"]
        etype = inputs["map_representation"]["edge_type"]
        rows = torch.arange(s_next.shape[1]).view(1, -1, 1).expand_as(s_next).float()
        s_next[etype == 0] = rows[etype == 0]          # the official build_adj_mat does this
        return self.inner(inputs)


class OfficialStyleLVM(nn.Module):
    def __init__(self, port_decoder):
        super().__init__()
        self.hidden = port_decoder.hidden
        self.op_traj = port_decoder.op_traj
        self.leaky_relu = nn.LeakyReLU()
        self.num_samples = port_decoder.num_samples
        self.num_clusters = port_decoder.num_clusters
        self.op_len = port_decoder.op_len
        self.lv_dim = port_decoder.lv_dim

    def forward(self, inputs):
        enc = inputs["agg_encoding"]
        B = enc.shape[0]
        z = torch.randn(B, self.num_samples, self.lv_dim)
        h = self.leaky_relu(self.hidden(torch.cat((enc, z), dim=2)))
        traj = self.op_traj(h).reshape(B, self.num_samples, self.op_len, 2)
        traj_clustered, probs = cluster_traj(self.num_clusters, traj)
        return {"traj": traj_clustered, "probs": probs, "pi": inputs["pi"]}


class OfficialStyleAggregator(nn.Module):
    def __init__(self, inner):
        super().__init__()
        self.inner = inner

    def compute_policy(self, *a):
        return self.inner.compute_policy(*a)

    def sample_policy(self, *a):
        return self.inner.sample_policy(*a)

    def forward(self, encodings):
        out = self.inner(encodings)
        return {"agg_encoding": out["agg_encoding"], "pi": out["pi"]}


class OfficialStyleModel(nn.Module):
    def __init__(self, port):
        super().__init__()
        self.encoder = OfficialStyleEncoder(port.encoder)
        self.aggregator = OfficialStyleAggregator(port.aggregator)
        self.decoder = OfficialStyleLVM(port.decoder)

    def forward(self, inputs):
        return self.decoder(self.aggregator(self.encoder(inputs)))


def pgp_batch(B=2, per_scene=(3, 2), seed=0):
    """A PGPBatch over synthetic PGP inputs: scene b holds per_scene[b] agents with known poses."""
    R = sum(per_scene)
    inputs = synthetic_inputs(batch=R, seed=seed)
    rows = torch.tensor([(b, n) for b in range(B) for n in range(per_scene[b])])
    N = max(per_scene)
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(B, N, 2, generator=g) * 20
    headings = (torch.rand(B, N, generator=g) * 2 - 1) * math.pi
    agent_mask = torch.zeros(B, N, dtype=torch.bool)
    agent_mask[rows[:, 0], rows[:, 1]] = True
    return PGPBatch(
        inputs=inputs, ground_truth={}, rows=rows, row_origins=origins[rows[:, 0], rows[:, 1]],
        row_yaws=headings[rows[:, 0], rows[:, 1]], origins=origins, headings=headings,
        agent_mask=agent_mask, target_mask=agent_mask.clone(),
        scene=SceneContext.empty(B), future=torch.zeros(B, N, 12, 2),
        future_mask=torch.zeros(B, N, 12, dtype=torch.bool), offsets=torch.zeros(B, 2),
        scene_ids=[f"s{b}" for b in range(B)])


def snapshot(d):
    return {k: snapshot(v) if isinstance(v, dict) else v.clone() for k, v in d.items()}


def same(a, b):
    return all(same(a[k], b[k]) if isinstance(a[k], dict) else torch.equal(a[k], b[k]) for k in a)


# --- detection --------------------------------------------------------------------------------
def test_matches_port_and_official_style_but_not_others():
    port = small_pgp()
    assert PGPAdapter.matches(port)
    assert PGPAdapter.matches(OfficialStyleModel(port))
    assert not PGPAdapter.matches(nn.Linear(3, 3))
    assert isinstance(resolve_adapter(port), PGPAdapter)
    assert isinstance(resolve_adapter(OfficialStyleModel(port)), PGPAdapter)


# --- features and assignment ------------------------------------------------------------------
def test_features_are_cluster_means_of_hidden_features_brute_force():
    port = small_pgp()
    pb = pgp_batch()
    captured = {}
    hook = port.decoder.op_traj.register_forward_hook(
        lambda m, a, o: captured.setdefault("h", []).append(a[0].detach()))
    hook2 = port.decoder.clusterer.register_forward_hook(
        lambda m, a, o: captured.setdefault("labels", []).append(o["labels"]))
    ad = PGPAdapter(seed=3, chunk_size=2, mode_order="cluster")  # mode k = label k
    with torch.no_grad():
        props, _ = ad(port, pb)
    hook.remove()
    hook2.remove()
    h = torch.cat(captured["h"])
    labels = torch.cat(captured["labels"])
    for r, (b, n) in enumerate(pb.rows.tolist()):
        for k in range(10):
            members = [s for s in range(S) if int(labels[r, s]) == k]
            ref = torch.stack([h[r, s] for s in members]).mean(0) if members else torch.zeros(128)
            assert torch.allclose(props.features[b, n, k], ref, atol=1e-5)
            assert math.isclose(float(props.scores[b, n, k]), len(members) / S, abs_tol=1e-6)
    props.validate()


def test_official_style_replace_mode_equals_port_and_recover_is_exact():
    port = small_pgp()
    off = OfficialStyleModel(port)
    pb = pgp_batch(seed=1)
    with torch.no_grad():
        a, _ = PGPAdapter(seed=9)(port, pb)
        b, _ = PGPAdapter(seed=9, official_clustering="replace")(off, pb)
        ad = PGPAdapter(seed=9, official_clustering="recover")
        c, _ = ad(off, pb)
    for f in ("trajectories", "scores", "features"):
        assert torch.allclose(getattr(a, f), getattr(b, f), atol=1e-6), f
    # the stand-in cluster_traj draws its k-means init from numpy's global state (seeded by the
    # adapter), like the official one; the recovered labels must reproduce its modes exactly
    assert ad.last_stats["labels_not_exact"] == 0
    assert torch.allclose(a.trajectories, c.trajectories, atol=1e-6)
    assert torch.allclose(a.features, c.features, atol=1e-5)


def test_recover_labels_flags_inconsistent_modes():
    traj = torch.randn(2, 50, 12, 2).cumsum(2)
    out = TrajectoryClusterer(10)(traj, random_state=0)
    labels, exact = recover_labels(traj, out["traj"])
    assert bool(exact.all()) and torch.equal(labels, out["labels"])
    wrong = out["traj"].clone()
    wrong[1, 0] += 0.5
    _, exact2 = recover_labels(traj, wrong)
    assert exact2.tolist() == [True, False]


def test_cluster_features_handles_empty_clusters():
    h = torch.arange(12.0).view(1, 4, 3)
    f, c = cluster_features(h, torch.tensor([[0, 0, 2, 2]]), 3)
    assert c.tolist() == [[2, 0, 2]]
    assert torch.equal(f[0, 1], torch.zeros(3))
    assert torch.equal(f[0, 0], h[0, :2].mean(0))


# --- scores -------------------------------------------------------------------------------------
def test_score_sources():
    port = small_pgp()
    pb = pgp_batch()
    with torch.no_grad():
        size, _ = PGPAdapter(seed=0, score_source="cluster_size", mode_order="cluster")(port, pb)
        probs, _ = PGPAdapter(seed=0, score_source="pgp_probs", mode_order="cluster")(port, pb)
    m = pb.agent_mask
    h10 = sum(1 / k for k in range(1, 11))
    ranks = sorted(probs.scores[m][0].tolist(), reverse=True)
    assert np.allclose(ranks, [1 / (k * h10) for k in range(1, 11)], atol=1e-6)
    assert (probs.scores[m] >= 0.1).sum(-1).tolist() == [3] * int(m.sum())
    assert torch.allclose(size.scores[m] * S, (size.scores[m] * S).round(), atol=1e-4)
    assert torch.equal(size.trajectories, probs.trajectories)
    with pytest.raises(ValueError, match="score_source"):
        PGPAdapter(score_source="logits")


def test_modes_come_in_score_order_whatever_the_kmeans_labels():
    port = small_pgp()
    pb = pgp_batch(seed=3)
    with torch.no_grad():
        by_score, _ = PGPAdapter(seed=1)(port, pb)
        by_label, _ = PGPAdapter(seed=1, mode_order="cluster")(port, pb)
    m = pb.agent_mask
    s = by_score.scores[m]
    assert (s[:, 1:] <= s[:, :-1]).all()  # most likely first
    # the same modes, only reordered: each (trajectory, score, feature) triple is kept
    for a, b in zip(m.nonzero().tolist(), m.nonzero().tolist()):
        x, y = tuple(a), tuple(b)
        order = torch.sort(by_label.scores[y], descending=True, stable=True).indices
        assert torch.equal(by_score.trajectories[x], by_label.trajectories[y][order])
        assert torch.equal(by_score.features[x], by_label.features[y][order])
        assert torch.equal(by_score.scores[x], by_label.scores[y][order])
    with pytest.raises(ValueError, match="mode_order"):
        PGPAdapter(mode_order="random")


# --- frames -------------------------------------------------------------------------------------
def test_agent_frame_is_y_forward_x_right():
    origin, yaw = np.array([10.0, -3.0]), 0.3
    fwd = origin + 2.0 * np.array([math.cos(yaw), math.sin(yaw)])
    left = origin + 1.0 * np.array([-math.sin(yaw), math.cos(yaw)])
    assert np.allclose(to_agent_frame(fwd, origin, yaw), [0.0, 2.0])
    assert np.allclose(to_agent_frame(left, origin, yaw), [-1.0, 0.0])
    pts = np.random.default_rng(0).normal(size=(7, 2)) * 30
    assert np.allclose(from_agent_frame(to_agent_frame(pts, origin, yaw), origin, yaw), pts)
    local = torch.tensor([[[0.0, 2.0], [-1.0, 0.0]]])
    out = agent_to_scene(local, torch.tensor(np.array([origin])), torch.tensor([yaw]))
    assert torch.allclose(out[0].double(), torch.tensor(np.stack([fwd, left])), atol=1e-5)


def test_proposals_are_model_modes_rotated_into_the_scene_frame():
    port = small_pgp()
    pb = pgp_batch(seed=2)
    ad = PGPAdapter(seed=4, mode_order="cluster")
    with torch.no_grad():
        props, ctx = ad(port, pb)
        run = PGPAdapter(seed=4).run(port, pb)
    assert ctx is pb.scene
    for r, (b, n) in enumerate(pb.rows.tolist()):
        o, yaw = pb.row_origins[r].double().numpy(), float(pb.row_yaws[r])
        ref = from_agent_frame(run.traj[r].double().numpy(), o, yaw)
        assert np.allclose(props.trajectories[b, n].double().numpy(), ref, atol=1e-4)
    # a mode going straight ahead in the agent frame moves along the agent's heading
    straight = torch.zeros(1, 1, 3, 2)
    straight[..., 1] = torch.tensor([1.0, 2.0, 3.0]).view(1, 1, 3)
    out = agent_to_scene(straight, torch.zeros(1, 2), torch.tensor([math.pi / 2]))
    assert torch.allclose(out[0, 0], torch.tensor([[0.0, 1.0], [0.0, 2.0], [0.0, 3.0]]),
                          atol=1e-6)


def test_padded_slots_get_valid_placeholders():
    port = small_pgp()
    pb = pgp_batch(per_scene=(3, 1))
    with torch.no_grad():
        props, _ = PGPAdapter(seed=0)(port, pb)
    assert props.agent_mask.tolist() == [[True, True, True], [True, False, False]]
    assert torch.allclose(props.scores[1, 1], torch.full((10,), 0.1))
    props.validate()


# --- no mutation, seeding, devices -----------------------------------------------------------
def test_never_mutates_the_callers_batch_even_with_an_in_place_encoder():
    off = OfficialStyleModel(small_pgp())
    pb = pgp_batch(seed=5)
    before = snapshot(pb.inputs)
    rows, origins = pb.rows.clone(), pb.row_origins.clone()
    with torch.no_grad():
        PGPAdapter(seed=0)(off, pb)
    assert same(pb.inputs, before)
    assert torch.equal(pb.rows, rows) and torch.equal(pb.row_origins, origins)
    # the encoder does write into the tensors it is given
    x = copy.deepcopy(pb.inputs)
    off.encoder(x)
    assert not torch.equal(x["map_representation"]["s_next"],
                           before["map_representation"]["s_next"])


def test_seed_reproduces_and_leaves_global_random_state_alone():
    port = small_pgp()
    off = OfficialStyleModel(port)
    pb = pgp_batch(seed=6)
    torch.manual_seed(123)
    np.random.seed(123)
    t_state, n_state = torch.get_rng_state(), np.random.get_state()[1].copy()
    with torch.no_grad():
        a, _ = PGPAdapter(seed=1)(port, pb)
        b, _ = PGPAdapter(seed=1)(port, pb)
        c, _ = PGPAdapter(seed=1)(off, pb)
    assert torch.equal(a.trajectories, b.trajectories)
    assert torch.allclose(a.trajectories, c.trajectories, atol=1e-6)
    assert torch.equal(torch.get_rng_state(), t_state)
    assert np.array_equal(np.random.get_state()[1], n_state)


def test_rejects_non_pgp_predictor():
    with pytest.raises(TypeError, match="PGP model"):
        PGPAdapter()(nn.Linear(2, 2), pgp_batch())


def test_trnet_wrap_picks_the_pgp_adapter_and_infers_sizes():
    from trnet.model.trnet import TRNet
    port = small_pgp()
    two = TRNet.wrap(port)
    assert isinstance(two.adapter, PGPAdapter)
    cfg = two.trnet.config
    assert (cfg.feature_dim, cfg.num_modes, cfg.horizon) == (128, 10, 12)
    with torch.no_grad():
        refined = two(pgp_batch(seed=7))
    assert refined.trajectories.shape == (2, 3, 10, 12, 2)
