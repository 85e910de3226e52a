"""Issue 15 §1: the dense, fixed-K mode equals the edge lists when nothing is truncated, equals
``max_tube_points`` when tubes are, and shares the edge mode's weights; issue 13 §6: chunking the
targets changes nothing."""

from __future__ import annotations

import dataclasses
import json

import pytest
import torch
from helpers import perturb, random_inputs
from hypothesis import given, settings
from hypothesis import strategies as st

from trnet import SceneContext, TRNet, TRNetConfig
from trnet.model import neighbours as dense
from trnet.model.masks import group_mask_reference, tube_mask_reference


def head(p, seed=0, **kw):
    torch.manual_seed(seed)
    kw = {"d_model": 32, "num_heads": 4, "tube_radius": 8.0, "group_distance": 6.0, **kw}
    cfg = TRNetConfig(feature_dim=p.feature_dim, num_modes=p.num_modes, horizon=p.horizon, **kw)
    return perturb(TRNet(cfg).double(), seed=seed).eval()


def as_mode(m, **kw):
    """The same weights under another config (``attention``, caps)."""
    other = TRNet(dataclasses.replace(m.config, **kw)).double().eval()
    other.load_state_dict(m.state_dict(), strict=True)
    return other


def largest_tube_and_group(p, s, m):
    radii = [m.config.stage_tube_radius(k) for k in range(m.config.num_stages)]
    # stage k > 0 pools around refined trajectories: bound them by the first stage's, padded
    tube = max(int(tube_mask_reference(p.trajectories, s.points, r + 5.0, s.point_mask)
                   .sum(-1).max()) for r in radii)
    group = int(group_mask_reference(p.trajectories, p.scores, m.config.group_distance + 5.0,
                                     0.0, p.agent_mask).flatten(3).sum(-1).max())
    return tube, group


@settings(max_examples=12, deadline=None)
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 2),
       score_head=st.sampled_from(["concat", "per_mode"]), edge_features=st.booleans())
def test_dense_equals_edges_when_nothing_is_truncated(seed, stages, score_head, edge_features):
    p, s = random_inputs(B=2, N=4, M=3, F=8, L=50, seed=seed)
    kw = dict(num_stages=stages, score_head=score_head, tube_edge_features=edge_features)
    if stages == 2:
        kw["tube_radius"] = [8.0, 5.0]
    edges = head(p, seed=seed, **kw)
    tube, group = largest_tube_and_group(p, s, edges)
    m_dense = as_mode(edges, attention="dense", tube_k=max(1, tube), group_k=max(1, group),
                      tube_candidates=s.num_points,
                      group_candidates=max(group, p.num_agents * p.num_modes))
    with torch.no_grad():
        a, b = edges(p, s), m_dense(p, s)
    for x, y in ((a.trajectories, b.trajectories), (a.scales, b.scales), (a.scores, b.scores),
                 (a.logits, b.logits)):
        assert torch.allclose(x, y, atol=1e-5, rtol=0)
    assert (a.trajectories - p.trajectories).abs().max() > 1e-3  # the heads do refine


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 6))
def test_dense_with_truncated_tubes_equals_max_tube_points(seed, k):
    p, s = random_inputs(B=2, N=3, M=3, F=8, L=60, seed=seed, spread=6.0)
    edges = head(p, seed=seed, max_tube_points=k)
    assert int(tube_mask_reference(p.trajectories, s.points, 8.0).sum(-1).max()) > k
    _, group = largest_tube_and_group(p, s, edges)
    m_dense = as_mode(edges, attention="dense", max_tube_points=None, tube_k=k,
                      group_k=max(1, group), tube_candidates=s.num_points,
                      group_candidates=max(group, p.num_agents * p.num_modes))
    with torch.no_grad():
        a, b = edges(p, s), m_dense(p, s)
    assert torch.allclose(a.trajectories, b.trajectories, atol=1e-5, rtol=0)
    assert torch.allclose(a.scores, b.scores, atol=1e-5, rtol=0)


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 8), candidates=st.integers(8, 80))
def test_tube_slots_are_the_nearest_points_inside_the_tube(seed, k, candidates):
    p, s = random_inputs(B=1, N=2, M=3, F=6, L=70, seed=seed, spread=6.0)
    own = p.trajectories[0]  # [T=N,M,F,2]
    pts = s.points.expand(2, -1, -1)
    pm = s.point_mask.clone().expand(2, -1).clone()
    pm[:, ::7] = False  # some padding
    index, valid, dist, nearest = dense.nearest_tube_points(own, pts, pm, 7.0, k, candidates)
    d = (pts[:, None, :, None] - own[:, :, None]).norm(dim=-1)  # [T,M,L,F]
    dmin, arg = d.min(-1)
    inside = (dmin < 7.0) & pm[:, None]
    lb = dense.tube_lower_bound(own, pts)
    exact = int((pm & (lb < 7.0)).sum(-1).max()) <= candidates
    for t in range(2):
        for m in range(3):
            want = dmin[t, m][inside[t, m]].sort().values[:k]
            got = dist[t, m][valid[t, m]].sort().values
            assert int(valid[t, m].sum()) <= min(k, int(inside[t, m].sum()))
            assert bool(inside[t, m, index[t, m][valid[t, m]]].all())  # only tube points
            if exact:  # every candidate fits: exactly the k nearest
                assert torch.allclose(got, want, atol=1e-9)
            sel = index[t, m][valid[t, m]]
            assert torch.equal(nearest[t, m][valid[t, m]], arg[t, m, sel])


def test_lower_bound_never_exceeds_the_distance():
    p, s = random_inputs(B=1, N=3, M=4, F=11, L=200, seed=3)
    own, pts = p.trajectories[0], s.points.expand(3, -1, -1)
    d = (pts[:, None, :, None] - own[:, :, None]).norm(dim=-1).amin(-1).amin(1)  # [T,L]
    assert bool((dense.tube_lower_bound(own, pts) <= d + 1e-9).all())


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 10), candidates=st.integers(1, 14))
def test_group_slots_are_the_nearest_grouped_proposals(seed, k, candidates):
    p, _ = random_inputs(B=2, N=4, M=3, F=6, seed=seed, spread=4.0)
    ref = group_mask_reference(p.trajectories, p.scores, 6.0, 0.2)  # [B,N,M,N,M]
    b = torch.arange(2).repeat_interleave(4)
    n = torch.arange(4).repeat(2)
    own = p.trajectories[b, n]
    agent, mode, valid = dense.nearest_group_proposals(own, p.trajectories, p.scores,
                                                       p.agent_mask, b, n, 6.0, 0.2, k,
                                                       candidates=candidates)
    for t in range(8):
        keys = p.trajectories[b[t]]  # [N,M,F,2]
        d = (keys[None] - own[t, :, None, None]).norm(dim=-1).amin(-1)  # [M,N,M]
        grouped = ref[b[t], n[t]]  # [M,N,M]
        union = grouped.any(0)
        # the candidates: the `candidates` grouped proposals nearest to any of the modes
        by_union = torch.where(union, torch.where(grouped, d, torch.inf).amin(0), torch.inf)
        keep = torch.zeros_like(union)
        keep.view(-1)[by_union.flatten().argsort()[:candidates]] = True
        keep &= union
        for m in range(3):
            allowed = grouped[m] & keep
            want = d[m][allowed].sort().values[:k]
            assert int(valid[t, m].sum()) == min(k, int(allowed.sum()))
            sel_a, sel_m = agent[t, m][valid[t, m]], mode[t, m][valid[t, m]]
            assert bool(allowed[sel_a, sel_m].all())
            assert torch.allclose(d[m][sel_a, sel_m].sort().values, want, atol=1e-9)
            if int(union.sum()) <= candidates:  # no truncation: the whole group (Algorithm 2)
                assert int(valid[t, m].sum()) == min(k, int(grouped[m].sum()))


def test_dense_attention_equals_projected_keys_and_values():
    g = torch.Generator().manual_seed(0)
    T, M, P, H, C, d = 4, 3, 7, 2, 3, 4
    lins = [(torch.nn.Linear(d, H * C).double(), torch.nn.Linear(d, H * C).double()),
            (torch.nn.Linear(2, H * C, bias=False).double(),
             torch.nn.Linear(2, H * C, bias=False).double())]
    q = torch.randn(T, M, H, C, generator=g, dtype=torch.float64)
    shared = torch.randn(T, P, d, generator=g, dtype=torch.float64)  # one per row
    own = torch.randn(T, M, P, 2, generator=g, dtype=torch.float64)  # one per query
    mask = torch.rand(T, M, P, generator=g) < 0.6
    mask[0, 0] = False  # a query without slots gets zero
    got = dense.dense_attention(q, [(*lins[0], shared), (*lins[1], own)], mask)
    u = (shared[:, None].expand(-1, M, -1, -1), own)
    k = sum(lk(x) for (lk, _), x in zip(lins, u)).reshape(T, M, P, H, C)
    v = sum(lv(x) for (_, lv), x in zip(lins, u)).reshape(T, M, P, H, C)
    logits = torch.einsum("tmhc,tmphc->tmph", q, k) / C ** 0.5
    alpha = logits.masked_fill(~mask[..., None], -torch.inf).softmax(2).nan_to_num(0.0)
    want = torch.einsum("tmph,tmphc->tmhc", alpha, v)
    assert torch.allclose(got, want, atol=1e-12)
    assert got[0, 0].abs().max() == 0


def test_a_head_trained_dense_runs_as_edges():
    p, s = random_inputs(B=2, N=4, M=3, F=8, L=40, seed=5)
    future = p.trajectories[:, :, 0] + 0.4
    m = head(p, attention="dense", tube_k=40, group_k=12, tube_candidates=40, dropout=0.0)
    m.train()
    opt = torch.optim.SGD(m.parameters(), lr=1e-2)
    for _ in range(3):
        opt.zero_grad()
        m.loss(m(p, s), future)["total"].backward()
        opt.step()
    m.eval()
    edges = as_mode(m, attention="edges")
    with torch.no_grad():
        assert torch.allclose(m(p, s).trajectories, edges(p, s).trajectories, atol=1e-5)


def test_no_map_no_neighbours_and_nan_padding_stay_finite():
    p, s = random_inputs(B=2, N=3, M=3, F=8, L=30, seed=6)
    m = head(p, attention="dense", tube_k=4, group_k=4)
    with torch.no_grad():
        r = m(p, SceneContext.empty(2))
        assert torch.isfinite(r.trajectories).all()
        lone = p.replace(agent_mask=torch.tensor([[True, False, False]] * 2),
                         target_mask=torch.tensor([[True, False, False]] * 2))
        assert torch.isfinite(m(lone, s).trajectories).all()
        none = m(p.replace(target_mask=torch.zeros(2, 3, dtype=torch.bool)), s)  # T = 0
        assert torch.equal(none.trajectories, p.trajectories)
        pts, pm = s.points.clone(), s.point_mask.clone()
        pts[:, -5:] = float("nan")  # padded points may hold anything
        pm[:, -5:] = False
        r1 = m(p, SceneContext(pts, s.point_types, pm))
        r2 = m(p, SceneContext(s.points[:, :-5], s.point_types[:, :-5], s.point_mask[:, :-5]))
        assert torch.allclose(r1.trajectories, r2.trajectories, atol=1e-12)


@pytest.mark.parametrize("attention", ["edges", "dense"])
def test_chunked_targets_change_nothing(attention):
    p, s = random_inputs(B=2, N=5, M=3, F=8, L=40, seed=7)
    m = head(p, attention=attention, num_stages=2, memory_budget_mb=None)
    small = as_mode(m, memory_budget_mb=1e-6)  # one target per chunk
    assert small.target_chunk(5, 40) == 1 and m.target_chunk(5, 40) is None
    with torch.no_grad():
        a, b = m(p, s), small(p, s)
    assert torch.allclose(a.trajectories, b.trajectories, atol=1e-12)
    assert torch.allclose(a.scores, b.scores, atol=1e-12)


def test_chunk_size_shrinks_with_the_scene_and_grows_with_the_budget():
    cfg = TRNetConfig(64, 6, 30, attention="dense")
    m = TRNet(cfg)
    assert m.target_chunk(200, 20_000) < m.target_chunk(40, 3_000)
    big = TRNet(dataclasses.replace(cfg, memory_budget_mb=4096.0))
    assert big.target_chunk(200, 20_000) > m.target_chunk(200, 20_000)


def test_config_fields_validate_and_old_configs_load_as_edges(tmp_path):
    for field, value in (("attention", "sparse"), ("tube_k", 0), ("group_k", 1.5),
                         ("tube_candidates", 3), ("group_candidates", 47), ("group_candidates", True),
                         ("memory_budget_mb", 0)):
        with pytest.raises(ValueError, match=f"TRNetConfig.{field}.*expected.*got"):
            TRNetConfig(16, 3, 8, **{field: value})
    d = TRNetConfig(16, 3, 8, attention="dense").to_dict()
    for key in ("attention", "tube_k", "group_k", "tube_candidates", "group_candidates",
                "memory_budget_mb"):
        d.pop(key)
    (tmp_path / "c.json").write_text(json.dumps(d))
    old = TRNetConfig.load(tmp_path / "c.json")
    assert old.attention == "edges" and old.num_tube_candidates() == 2 * old.tube_k
    assert old.num_group_candidates() == 2 * old.group_k


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_neighbour_sizes_count_groups_and_their_union_per_target(seed):
    from trnet.bench.neighbours import neighbour_sizes

    p, s = random_inputs(B=2, N=4, M=3, F=6, L=40, seed=seed, spread=4.0)
    cfg = TRNetConfig(feature_dim=p.feature_dim, num_modes=3, horizon=6, group_distance=6.0,
                      group_min_score=0.2)
    sizes = neighbour_sizes(cfg, p, s, all_agents=True)
    ref = group_mask_reference(p.trajectories, p.scores, 6.0, 0.2, p.agent_mask)  # [B,N,M,N,M]
    b, n = p.agent_mask.nonzero(as_tuple=True)
    rows = ref[b, n]  # [T,M,N,M]
    assert torch.equal(sizes["group"], rows.flatten(2).sum(-1).flatten().float())
    assert torch.equal(sizes["group_candidates"], rows.any(1).flatten(1).sum(-1).float())
    assert bool((sizes["group_candidates"] >= rows.flatten(2).sum(-1).amax(1)).all())


@pytest.mark.parametrize("eq,sa,sb", [
    ("tpi,tij->tpj", (3, 5, 2), (3, 2, 2)),
    ("tmpi,tij->tmpj", (2, 3, 7, 2), (2, 2, 2)),
    ("tmhc,hcd->tmhd", (2, 3, 4, 6), (4, 6, 3)),
    ("tmpd,tmhd->tpmh", (2, 3, 7, 3), (2, 3, 4, 3)),
    ("tpmh,tmpd->tmhd", (2, 7, 3, 4), (2, 3, 7, 3)),
    ("tmhd,hcd->tmhc", (2, 3, 4, 3), (4, 6, 3)),
])
def test_small_einsum_matches_einsum(eq, sa, sb, monkeypatch):
    from trnet.model.neighbours import small_einsum

    monkeypatch.setattr(dense, "fusing", lambda: True)  # the form torch.compile traces
    g = torch.Generator().manual_seed(len(eq))
    a, b = torch.randn(sa, generator=g, dtype=torch.float64), torch.randn(sb, generator=g,
                                                                          dtype=torch.float64)
    got, want = small_einsum(eq, a, b), torch.einsum(eq, a, b)
    assert got.shape == want.shape
    assert torch.allclose(got, want, atol=1e-12)


def test_small_linear_matches_linear(monkeypatch):
    from trnet.model.neighbours import small_linear

    monkeypatch.setattr(dense, "fusing", lambda: True)
    lin = torch.nn.Linear(2, 5).double()
    x = torch.randn(4, 3, 2, dtype=torch.float64)
    assert torch.allclose(small_linear(lin, x), lin(x), atol=1e-12)
