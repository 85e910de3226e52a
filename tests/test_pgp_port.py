"""The PGP port: official parameter layout, checkpoints, and the model's building blocks."""

import json
import math
import pickle
from pathlib import Path

import numpy as np
import pytest
import torch

from trnet.adapters.pgp import (
    PGP,
    AggregatorConfig,
    ClusteringConfig,
    DecoderConfig,
    PGPConfig,
    kmeans,
    load_official_checkpoint,
    load_pgp,
    read_official_state_dict,
    save_pgp,
    synthetic_inputs,
    ward_ranks,
)
from trnet.adapters.pgp.encoder import encode_variable_sequences, lane_graph_adjacency
from trnet.adapters.pgp.kmeans import initial_indices
from trnet.adapters.pgp.posenc import SinusoidalEncoding1D

FIXTURE = Path(__file__).parent / "fixtures" / "pgp_official_state_dict_keys.json"


def small_config(samples=64, horizon=6):
    return PGPConfig(aggregator=AggregatorConfig(num_samples=samples, horizon=horizon),
                     decoder=DecoderConfig(num_samples=samples))


def _same(a, b):
    if isinstance(a, dict):
        return a.keys() == b.keys() and all(_same(a[k], b[k]) for k in a)
    return torch.equal(a, b)


# --- parameter layout ----------------------------------------------------------------------------
def test_state_dict_matches_official_key_list():
    fixture = json.loads(FIXTURE.read_text())
    sd = PGP().state_dict()
    assert [[k, list(v.shape)] for k, v in sd.items()] == fixture["keys"]
    assert len(sd) == fixture["num_keys"] == 77
    assert sum(p.numel() for p in PGP().parameters()) == fixture["num_parameters"] == 149_466
    params = {n for n, _ in PGP().named_parameters()}
    assert set(sd) - params == set(fixture["buffers"]) == {"aggregator.pos_enc.inv_freq"}


def test_strict_round_trip_with_official_key_names():
    """A state dict with exactly the official names and shapes (random values) loads strictly
    and comes back unchanged; a missing or extra key is refused."""
    fixture = json.loads(FIXTURE.read_text())
    g = torch.Generator().manual_seed(0)
    state = {k: torch.randn(*s, generator=g) for k, s in fixture["keys"]}
    m = PGP()
    m.load_state_dict(state, strict=True)
    assert all(torch.equal(m.state_dict()[k], v) for k, v in state.items())
    bad = dict(state)
    del bad["aggregator.pos_enc.inv_freq"]
    with pytest.raises(RuntimeError, match="inv_freq"):
        PGP().load_state_dict(bad, strict=True)


def test_positional_encoding_matches_hand_formula():
    pe = SinusoidalEncoding1D(32)
    assert pe.inv_freq.shape == (16,)
    assert torch.allclose(pe.inv_freq, 10000 ** (-torch.arange(0, 32, 2).float() / 32))
    out = pe(torch.zeros(2, 15, 32))
    p, j = 7, 3
    w = 1.0 / 10000 ** (2 * j / 32)
    assert math.isclose(out[1, p, j].item(), math.sin(p * w), abs_tol=1e-6)
    assert math.isclose(out[1, p, 16 + j].item(), math.cos(p * w), abs_tol=1e-6)


# --- checkpoints ----------------------------------------------------------------------------------
def test_official_checkpoint_layout_loads_with_weights_only(tmp_path):
    torch.manual_seed(1)
    src = PGP().eval()
    opt = torch.optim.Adam(src.parameters(), lr=1e-3)
    src(synthetic_inputs(batch=1))["traj"].sum().backward()
    opt.step()
    sched = torch.optim.lr_scheduler.StepLR(opt, 10, 0.5)
    path = tmp_path / "best.tar"
    torch.save({"epoch": 3, "model_state_dict": src.state_dict(),
                "optimizer_state_dict": opt.state_dict(),
                "scheduler_state_dict": sched.state_dict(), "min_val_metric": math.inf}, path)
    m = load_official_checkpoint(path)
    assert all(torch.equal(m.state_dict()[k], v) for k, v in src.state_dict().items())
    # a bare state dict (e.g. re-saved weights) works too
    torch.save(src.state_dict(), tmp_path / "w.pt")
    assert read_official_state_dict(tmp_path / "w.pt").keys() == src.state_dict().keys()


class _Custom:  # stands for anything torch.load(weights_only=True) refuses
    pass


def test_checkpoint_that_needs_pickled_code_is_refused(tmp_path):
    path = tmp_path / "evil.tar"
    with open(path, "wb") as f:
        torch.save({"model_state_dict": PGP().state_dict(), "extra": _Custom()}, f,
                   pickle_module=pickle)
    with pytest.raises(ValueError, match="weights_only"):
        load_official_checkpoint(path)
    torch.save({"epoch": 1}, tmp_path / "none.tar")
    with pytest.raises(ValueError, match="none.tar.*model_state_dict"):  # a CheckpointError
        load_official_checkpoint(tmp_path / "none.tar")


def test_safetensors_round_trip_reproduces_outputs(tmp_path):
    cfg = small_config()
    m = PGP(cfg).eval()
    save_pgp(m, tmp_path / "pgp")
    assert sorted(p.name for p in (tmp_path / "pgp").iterdir()) == ["pgp.safetensors",
                                                                     "pgp_config.json"]
    m2 = load_pgp(tmp_path / "pgp")
    assert m2.config == cfg
    x = synthetic_inputs(batch=2, seed=3)
    with torch.no_grad():
        a = m(x, generator=torch.Generator().manual_seed(0), random_state=0)
        b = m2(x, generator=torch.Generator().manual_seed(0), random_state=0)
    assert torch.equal(a["traj"], b["traj"]) and torch.equal(a["probs"], b["probs"])


# --- forward semantics ----------------------------------------------------------------------------
def test_forward_shapes_determinism_and_no_input_mutation():
    m = PGP(small_config()).eval()
    x = synthetic_inputs(batch=3, seed=4)
    before = {k: (v.clone() if isinstance(v, torch.Tensor) else {kk: vv.clone()
                                                              for kk, vv in v.items()})
              for k, v in x.items()}
    with torch.no_grad():
        o1 = m(x, generator=torch.Generator().manual_seed(7), random_state=7)
        o2 = m(x, generator=torch.Generator().manual_seed(7), random_state=7)
        torch.manual_seed(7)
        np.random.seed(7)
        o3 = m(x)
    assert _same(x, before)
    assert o1["traj"].shape == (3, 10, 12, 2) and o1["probs"].shape == (3, 10)
    assert torch.equal(o1["traj"], o2["traj"])
    # a private generator seeded like the global one draws the same stream
    assert torch.equal(o1["traj"], o3["traj"])
    h10 = sum(1 / k for k in range(1, 11))
    expected = sorted(1 / (k * h10) for k in range(1, 11))
    assert np.allclose(sorted(o1["probs"][0].tolist()), expected, atol=1e-6)


def test_traversals_follow_lane_graph_edges():
    m = PGP(small_config(samples=200, horizon=8)).eval()
    x = synthetic_inputs(batch=3, seed=5)
    with torch.no_grad():
        out = m(x, generator=torch.Generator().manual_seed(0), random_state=0)
    tr, pi = out["traversals"], out["pi"].exp()
    s_next, etype = x["map_representation"]["s_next"], x["map_representation"]["edge_type"]
    N = s_next.shape[1]
    init = x["init_node"]
    for b in range(3):
        assert bool((init[b, tr[b, :, 0]] > 0).all())
        for s in range(tr.shape[1]):
            for a_, c_ in zip(tr[b, s, :-1].tolist(), tr[b, s, 1:].tolist()):
                if a_ >= N:                        # a goal state stays put
                    assert c_ == a_
                    continue
                ok = [(e, int(s_next[b, a_, e])) for e in range(s_next.shape[2])
                      if etype[b, a_, e] != 0 and pi[b, a_, e] > 0]
                assert any(d == c_ for _, d in ok), (b, s, a_, c_)


def test_aggregate_rows_match_their_traversals():
    """Output row j of the aggregator is the attention over the nodes of returned traversal j
    (the rows come back sorted by traversal, as in the official code)."""
    m = PGP(small_config(samples=40, horizon=5)).eval()
    agg = m.aggregator
    x = synthetic_inputs(batch=2, seed=6)
    with torch.no_grad():
        enc = m.encoder(x)
        out = agg(enc, generator=torch.Generator().manual_seed(1))
        node = enc["context_encoding"]["combined"]
        N = node.shape[1]
        for b, j in ((0, 0), (0, 17), (1, 39)):
            t = out["traversals"][b, j]
            nodes = torch.cat((node[b], torch.zeros_like(node[b])))[t].unsqueeze(0)
            nodes = nodes + agg.pos_enc(nodes)
            q = agg.query_emb(enc["target_agent_encoding"][b:b + 1]).unsqueeze(0)
            k = agg.key_emb(nodes).transpose(0, 1)
            v = agg.val_emb(nodes).transpose(0, 1)
            ref, _ = agg.mha(q, k, v, key_padding_mask=(t >= N).unsqueeze(0))
            assert torch.allclose(out["agg_encoding"][b, j, 32:], ref[0, 0], atol=1e-5)
        flat = out["traversals"].tolist()
        assert all(flat[b] == sorted(flat[b]) for b in range(2))


def test_padding_nodes_do_not_change_real_nodes():
    m = PGP(small_config()).eval()
    x = synthetic_inputs(batch=2, nodes=8, seed=8)
    mp = x["map_representation"]
    pad = 5
    N = mp["s_next"].shape[1]
    y = {**x, "map_representation": dict(mp), "init_node": torch.cat(
        (x["init_node"], torch.zeros(2, pad)), 1),
        "agent_node_masks": {k: torch.cat((v, torch.ones(2, pad, v.shape[2])), 1)
                             for k, v in x["agent_node_masks"].items()}}
    s_next = torch.cat((mp["s_next"], torch.zeros(2, pad, mp["s_next"].shape[2])), 1)
    et = torch.cat((mp["edge_type"], torch.zeros(2, pad, mp["edge_type"].shape[2],
                                                 dtype=torch.long)), 1)
    s_next[:, :N, -1] += pad                       # terminal edges point at N' + i
    y["map_representation"].update(
        s_next=s_next, edge_type=et,
        lane_node_feats=torch.cat((mp["lane_node_feats"], torch.zeros(2, pad, 20, 6)), 1),
        lane_node_masks=torch.cat((mp["lane_node_masks"], torch.ones(2, pad, 20, 6)), 1))
    with torch.no_grad():
        a, b = m.encoder(x), m.encoder(y)
        real = x["map_representation"]["lane_node_masks"][..., 0].eq(0).any(-1)
        ea, eb = a["context_encoding"]["combined"], b["context_encoding"]["combined"][:, :N]
        assert torch.allclose(ea[real], eb[real], atol=1e-5)
        pa = m.aggregator.compute_policy(a["target_agent_encoding"], ea,
                                         a["context_encoding"]["combined_masks"],
                                         mp["s_next"], mp["edge_type"])
        pb = m.aggregator.compute_policy(b["target_agent_encoding"],
                                         b["context_encoding"]["combined"],
                                         b["context_encoding"]["combined_masks"], s_next, et)
        assert torch.allclose(pa[real].exp(), pb[:, :N][real].exp(), atol=1e-5)


def test_variable_sequence_gru_matches_per_sequence_loop():
    gru = torch.nn.GRU(4, 6, batch_first=True)
    emb = torch.randn(2, 3, 5, 4)
    masks = torch.ones(2, 3, 5, 4)
    lengths = [[5, 0, 2], [1, 3, 0]]
    for b in range(2):
        for s in range(3):
            masks[b, s, :lengths[b][s]] = 0
    out = encode_variable_sequences(emb, masks, gru)
    for b in range(2):
        for s in range(3):
            n = lengths[b][s]
            if n == 0:
                assert torch.equal(out[b, s], torch.zeros(6))
            else:
                _, h = gru(emb[b, s, :n].unsqueeze(0))
                assert torch.allclose(out[b, s], h[0, 0], atol=1e-6)


def test_adjacency_is_symmetric_with_self_loops():
    s_next = torch.tensor([[[1., 0., 3.], [0., 2., 4.], [0., 0., 5.]]])
    etype = torch.tensor([[[1, 0, 3], [2, 1, 3], [0, 0, 3]]])
    adj = lane_graph_adjacency(s_next, etype)[0]
    expected = torch.tensor([[1, 1, 0], [1, 1, 1], [0, 1, 1]], dtype=torch.bool)
    assert torch.equal(adj, expected)


# --- clustering -----------------------------------------------------------------------------------
def _reference_lloyd(x, k, init_idx, max_iter=100, tol=1e-4):
    """A plain float64 Lloyd loop with scikit-learn's stopping rules (reference)."""
    x = x.astype(np.float64)
    xc = x - x.mean(0)
    c = xc[init_idx].copy()
    labels_old = np.full(len(x), -1)
    abs_tol = np.var(x, axis=0).mean() * tol
    strict = False
    for _ in range(max_iter):
        labels = ((xc[:, None] - c[None]) ** 2).sum(-1).argmin(1)
        new = np.stack([xc[labels == j].mean(0) for j in range(k)])
        shift = ((new - c) ** 2).sum()
        c = new
        if np.array_equal(labels, labels_old):
            strict = True
            break
        if shift <= abs_tol:
            break
        labels_old = labels
    if not strict:
        labels = ((xc[:, None] - c[None]) ** 2).sum(-1).argmin(1)
    return labels


def test_kmeans_matches_reference_lloyd_and_uses_numpy_init():
    rng = np.random.default_rng(0)
    agree = 0
    for i in range(20):
        centers = rng.normal(0, 30, (6, 8))
        x = (centers[rng.integers(0, 6, 300)] + rng.normal(0, 1.0, (300, 8))).astype(np.float32)
        idx = initial_indices(300, 10, np.random.RandomState(i), "choice")
        w = np.ones(300, dtype=np.float32)
        assert np.array_equal(idx, np.random.RandomState(i).choice(300, 10, replace=False,
                                                                   p=w / w.sum()))
        res = kmeans(torch.from_numpy(x)[None], 10, random_state=np.random.RandomState(i))
        ref = _reference_lloyd(x, 10, idx)
        agree += int(np.array_equal(res.labels[0].numpy(), ref))
    assert agree == 20
    perm = initial_indices(50, 5, np.random.RandomState(3), "permutation")
    assert np.array_equal(perm, np.random.RandomState(3).permutation(50)[:5])


def test_kmeans_batch_equals_one_by_one_and_seed_semantics():
    x = torch.randn(3, 200, 8) * 5
    batched = kmeans(x, 10, random_state=11).labels
    rs = np.random.RandomState(11)
    single = torch.cat([kmeans(x[b:b + 1], 10, random_state=rs).labels for b in range(3)])
    assert torch.equal(batched, single)
    np.random.seed(5)
    a = kmeans(x, 10).labels
    np.random.seed(5)
    assert torch.equal(a, kmeans(x, 10).labels)


def test_ward_ranks_hand_example():
    # two tight pairs far apart plus a singleton near the right pair
    centers = np.array([[0.0], [1.0], [100.0], [101.0], [104.0]], dtype=np.float32)
    counts = np.array([5, 1, 4, 4, 2])
    ranks = ward_ranks(counts, centers)
    # merge order: (0,1) smallest w*d = 5/6*1 -> cluster 1 (count 1) gets rank 5;
    # then (2,3): 2*1=2 ... -> the 4-vs-4 tie goes to the first -> cluster 2 rank 4;
    # then {2,3}(8) with 4 (2): 8*2/10*~3.5=5.6 vs {0,1}: far -> cluster 4 rank 3;
    # then {0,1}(6) vs {2,3,4}(10): cluster {0,1} (smaller) rank 2; the rest rank 1.
    assert ranks.tolist() == [2.0, 5.0, 4.0, 1.0, 3.0]
    r = ward_ranks(np.random.randint(1, 50, 10), np.random.randn(10, 8).astype(np.float32))
    assert sorted(r.tolist()) == list(range(1, 11))


def test_clusterer_modes_are_label_means():
    m = PGP(small_config(samples=120))
    traj = torch.randn(2, 120, 12, 2).cumsum(2)
    out = m.decoder.clusterer(traj, random_state=0)
    for b in range(2):
        for k in range(10):
            sel = out["labels"][b] == k
            assert int(sel.sum()) == int(out["counts"][b, k])
            assert torch.allclose(out["traj"][b, k], traj[b, sel].mean(0), atol=1e-5)
        assert torch.allclose(out["probs"][b].sum(), torch.tensor(1.0))


def test_config_json_round_trip_and_errors():
    cfg = PGPConfig(clustering=ClusteringConfig(init="permutation"))
    assert PGPConfig.from_json(cfg.to_json()) == cfg
    with pytest.raises(ValueError, match="decoder.num_samples"):
        PGPConfig(decoder=DecoderConfig(num_samples=10))
    with pytest.raises(ValueError, match="unknown keys"):
        PGPConfig.from_dict({"encoder": {"nope": 1}})
