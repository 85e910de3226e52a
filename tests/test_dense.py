"""One neighbour path (2026-12-18): the slots of :mod:`trnet.model.neighbours`, sized by the data
in eager mode, compute exactly what the edge lists did (``tests/oracles.py``), with the same
gradients, also for tubes and groups far beyond the exported graph's caps; with fixed caps (the
exported graph) they equal eager mode when no cap is exceeded and keep the nearest members when
one is; chunking the targets changes nothing."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import perturb, random_inputs
from hypothesis import given, settings
from hypothesis import strategies as st
from oracles import edge_lists

from trnet import SceneContext, TRNet, TRNetConfig
from trnet.deploy.export import MaskDeployableHead
from trnet.model import neighbours as dense
from trnet.model.masks import group_mask, group_mask_reference, tube_mask, tube_mask_reference
from trnet.model.stage import SlotSizes, target_bytes

OLD_CAPS = {"tube_k": 64, "group_k": 48}  # the config's default caps (the exported graph's)


def head(p, seed=0, **kw):
    torch.manual_seed(seed)
    kw = {"d_model": 32, "num_heads": 4, "tube_radius": 8.0, "group_distance": 6.0, **kw}
    cfg = TRNetConfig(feature_dim=p.feature_dim, num_modes=p.num_modes, horizon=p.horizon, **kw)
    return perturb(TRNet(cfg).double(), seed=seed).eval()


def as_config(m, **kw):
    """The same weights under another config (caps, budget)."""
    other = TRNet(dataclasses.replace(m.config, **kw)).double().eval()
    other.load_state_dict(m.state_dict(), strict=True)
    return other


def crowded(seed, B=2, N=12, M=6, F=8, L=300):
    """Agents within a few metres of each other, map points all around and modes of similar
    scores (all above 0.1): tubes of a few hundred points (radius 8 m), groups of more than 48
    proposals (distance 6 m)."""
    p, s = random_inputs(B=B, N=N, M=M, F=F, L=L, seed=seed, spread=3.0)
    g = torch.Generator().manual_seed(seed)
    scores = torch.softmax(torch.randn(B, N, M, generator=g, dtype=p.scores.dtype) * 0.3, -1)
    return p.replace(scores=scores), s


def largest(p, s, radius, distance):
    """The largest tube and group (the exact masks, tested against Algorithms 1 and 2 in
    tests/test_ops.py)."""
    tube = int(tube_mask(p.trajectories, s.points[:, None], radius, s.point_mask[:, None])
               .sum(-1).max())
    group = int(group_mask(p.trajectories, p.scores, distance, 0.1, p.agent_mask)
                .flatten(3).sum(-1).max())
    return tube, group


def outputs_and_grads(m, p, s, future):
    """The refined outputs and, after ``loss.backward()``, the gradients of every parameter and
    of the proposals' trajectories, features, origins and headings."""
    inputs = {k: getattr(p, k).detach().clone().requires_grad_(True)
              for k in ("trajectories", "features", "origins", "headings")}
    m.zero_grad()
    r = m(p.replace(**inputs), s)
    m.loss(r, future)["total"].backward()
    grads = {n: q.grad.clone() for n, q in m.named_parameters() if q.grad is not None}
    grads.update({f"input.{k}": v.grad for k, v in inputs.items()})
    return (r.trajectories.detach(), r.scales.detach(), r.logits.detach()), grads


def assert_same(a, b, atol=1e-9):
    (ya, ga), (yb, gb) = a, b
    for x, y in zip(ya, yb):
        assert torch.allclose(x, y, atol=atol, rtol=0), float((x - y).abs().max())
    # the slots never use a key bias (it shifts all of a query's logits alike, and softmax
    # ignores that), so it has no gradient there and a zero one, to rounding, in the edge lists
    for k in ga.keys() | gb.keys():
        x = ga.get(k, torch.zeros_like(gb.get(k, torch.zeros(()))))
        y = gb.get(k, torch.zeros_like(x))
        assert torch.allclose(x, y, atol=atol, rtol=1e-7), (k, float((x - y).abs().max()))


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 2),
       score_head=st.sampled_from(["concat", "per_mode"]), edge_features=st.booleans(),
       max_points=st.sampled_from([None, None, 1, 7, 64, 100, 10_000]),
       modules=st.sampled_from([(True, True), (True, False), (False, True)]))
def test_eager_equals_the_edge_oracle_beyond_the_old_caps(seed, stages, score_head,
                                                          edge_features, max_points, modules):
    """Outputs and gradients (of every parameter and of the proposals) of the slot path equal
    the edge lists' to float64 rounding, on crowded scenes whose tubes hold hundreds of points
    and whose groups more than 48 proposals."""
    p, s = crowded(seed)
    tube, group = largest(p, s, 8.0, 6.0)
    assert tube > OLD_CAPS["tube_k"] and group > OLD_CAPS["group_k"]  # not vacuous
    kw = dict(num_stages=stages, score_head=score_head, tube_edge_features=edge_features,
              max_tube_points=max_points, use_tqsa=modules[0], use_pia=modules[1], dropout=0.0)
    if stages == 2:
        kw["tube_radius"] = [8.0, 5.0]
    m = head(p, seed=seed, **kw).train()
    future = p.trajectories[:, :, 0] + 0.4 * torch.randn(p.trajectories[:, :, 0].shape,
                                                         dtype=p.trajectories.dtype,
                                                         generator=torch.Generator()
                                                         .manual_seed(seed))
    got = outputs_and_grads(m, p, s, future)
    with edge_lists(m):
        want = outputs_and_grads(m, p, s, future)
    assert_same(got, want)
    assert (got[0][0] - p.trajectories).abs().max() > 1e-3  # the head does refine


def test_capped_tubes_get_slots_of_their_own_and_equal_the_oracle():
    """A ``max_tube_points`` far below the candidate count gives each mode its own ``K`` slots
    (``M*K < P``); a cap above every tube keeps the shared candidates; both equal the oracle."""
    p, s = crowded(1, N=6)
    b, n = p.target_mask.nonzero(as_tuple=True)
    for k, per_mode in ((3, True), (10_000, False)):
        m = head(p, seed=1, max_tube_points=k)
        nb = m.stages[0].neighbourhood(p.trajectories, p.scores, p.agent_mask, b, n,
                                       p.origins[b, n], s)
        assert (nb.tube_slot is not None) == per_mode
        sizes = nb.sizes()
        assert sizes.shared == (not per_mode) and (k == sizes.S) == per_mode
        with torch.no_grad():
            got = m(p, s)
            with edge_lists(m):
                want = m(p, s)
        assert torch.allclose(got.trajectories, want.trajectories, atol=1e-10, rtol=0)
        assert torch.allclose(got.scores, want.scores, atol=1e-10, rtol=0)


def test_max_tube_points_keeps_the_nearest_points_of_each_tube():
    p, s = random_inputs(B=1, N=2, M=3, L=80, seed=4)
    m = head(p, max_tube_points=4)
    b, n = p.target_mask.nonzero(as_tuple=True)
    o = p.origins[b, n]
    nb = m.stages[0].neighbourhood(p.trajectories, p.scores, p.agent_mask, b, n, o, s)
    inside = tube_mask_reference(p.trajectories, s.points, m.config.tube_radius)[0]  # [N,M,L]
    d = (s.points[0][None, None, :, None] - p.trajectories[0][:, :, None]).norm(dim=-1).amin(-1)
    slot = nb.tube_slot
    for t in range(2):
        for mode in range(3):
            kept = nb.tube_mask[t, mode]
            cand = nb.tube_index[t] if slot is None else nb.tube_index[t][slot[t, mode]]
            points = cand[kept]
            want = d[t, mode][inside[t, mode]].sort().values[:4]
            assert int(kept.sum()) == min(4, int(inside[t, mode].sum()))
            assert bool(inside[t, mode, points].all())
            assert torch.allclose(d[t, mode, points].sort().values, want, atol=1e-9)
    # with an unreachable cap the output equals the uncapped model's
    m_all, m_cap = head(p), head(p, max_tube_points=10_000)
    with torch.no_grad():
        assert torch.allclose(m_all(p, s).trajectories, m_cap(p, s).trajectories, atol=1e-10)


def mask_inputs(p, s):
    """:class:`MaskDeployableHead`'s inputs, in the batch's own dtype (float64 here)."""
    return (p.trajectories, p.scores, p.features, p.origins, p.headings, p.agent_mask,
            p.target_mask, s.points, s.point_types, s.point_mask)


def counts(m, p, s):
    """The caps at which the graph cuts nothing of this batch: each stage's largest tube,
    group and candidate counts (every target at every stage; from eager mode's own search)."""
    every = p.replace(target_mask=p.agent_mask)
    b, n = every.target_mask.nonzero(as_tuple=True)
    o = p.origins[b, n]
    caps = {"tube_k": 1, "group_k": 1, "tube_candidates": 1, "group_candidates": 1}
    traj, scores = p.trajectories, p.scores
    with torch.no_grad():
        r = m(every, s)
    for k, stage in enumerate(m.stages):
        nb = stage.neighbourhood(traj, scores, p.agent_mask, b, n, o, s)
        tube = int(nb.tube_mask.sum(-1).max())
        caps = {"tube_k": max(caps["tube_k"], tube),
                "group_k": max(caps["group_k"], int(nb.group_mask.sum(-1).max())),
                "tube_candidates": max(caps["tube_candidates"], nb.sizes().P, tube),
                "group_candidates": max(caps["group_candidates"], nb.sizes().Q)}
        traj, scores = r.stages[k].trajectories, r.stages[k].scores
    caps["group_k"] = min(caps["group_k"], caps["group_candidates"])
    return caps


@settings(max_examples=8, deadline=None)
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 2),
       max_points=st.sampled_from([None, 5]))
def test_fixed_caps_equal_eager_when_no_cap_is_exceeded(seed, stages, max_points):
    """The exported graph's code (the module, run eagerly; tests/test_export.py checks the graph
    against it) with caps no tube or group of the batch exceeds equals eager mode."""
    p, s = random_inputs(B=2, N=5, M=3, F=8, L=60, seed=seed, spread=6.0)
    kw = dict(num_stages=stages, max_tube_points=max_points)
    if stages == 2:
        kw["tube_radius"] = [8.0, 5.0]
    m = head(p, seed=seed, **kw)
    caps = counts(m, p, s)
    x = mask_inputs(p, s)
    module = MaskDeployableHead(m, **caps).double()  # (its own copy of the weights)
    with torch.no_grad():
        want, got = module.head(p, s), module(*x)
    assert torch.allclose(got[0], want.trajectories, atol=1e-9, rtol=0)
    assert torch.allclose(got[3], want.scores, atol=1e-9, rtol=0)


@settings(max_examples=6, deadline=None)
@given(seed=st.integers(0, 10_000), k=st.integers(1, 6))
def test_fixed_caps_that_cut_tubes_keep_the_nearest_points(seed, k):
    """Caps below the tubes: the graph equals eager mode with ``max_tube_points = tube_k``."""
    p, s = random_inputs(B=2, N=3, M=3, F=8, L=60, seed=seed, spread=6.0)
    assert int(tube_mask_reference(p.trajectories, s.points, 8.0).sum(-1).max()) > k
    m = head(p, seed=seed)
    caps = counts(m, p, s)
    caps.update(tube_k=k, tube_candidates=max(caps["tube_candidates"], k))
    x = mask_inputs(p, s)
    module = MaskDeployableHead(m, **caps).double()
    with torch.no_grad():
        got = module(*x)
        want = as_config(module.head, max_tube_points=k)(p, s)
    assert torch.allclose(got[0], want.trajectories, atol=1e-9, rtol=0)
    assert torch.allclose(got[3], want.scores, atol=1e-9, rtol=0)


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


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), radius=st.floats(0.5, 20.0))
def test_eager_candidates_hold_every_tube_point(seed, radius):
    """Without a cap the candidates are every point whose bound is inside the radius (as many
    slots as the target with the most needs), nearest first, so each tube is whole."""
    p, s = random_inputs(B=1, N=3, M=3, F=6, L=90, seed=seed, spread=5.0)
    own = p.trajectories[0]
    pts, pm = s.points.expand(3, -1, -1), s.point_mask.expand(3, -1).clone()
    pm[:, ::5] = False
    index, ok, cand = dense.tube_candidates(own, pts, pm, radius, None)
    passes = pm & (dense.tube_lower_bound(own, pts) < radius + dense.MARGIN)
    assert index.shape[1] == max(1, int(passes.sum(1).max()))
    for t in range(3):
        assert set(index[t][ok[t]].tolist()) == set(passes[t].nonzero().flatten().tolist())
        assert bool(ok[t, : int(ok[t].sum())].all())  # a prefix
    mask, _, slot = dense.tube_slots(own, cand, ok, radius, None, static=False)
    assert slot is None
    inside = tube_mask_reference(p.trajectories, s.points, radius, pm[:1])[0]  # [T,M,L]
    for t in range(3):
        for m in range(3):
            assert set(index[t][mask[t, m]].tolist()) == set(
                inside[t, m].nonzero().flatten().tolist())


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


def test_eager_group_is_algorithm_2():
    """Eager mode's group mask over its candidates is exactly Algorithm 2's, at any size."""
    p, s = crowded(2)
    m = head(p)
    b, n = p.target_mask.nonzero(as_tuple=True)
    nb = m.stages[0].neighbourhood(p.trajectories, p.scores, p.agent_mask, b, n,
                                   p.origins[b, n], s)
    ref = group_mask(p.trajectories, p.scores, 6.0, 0.1, p.agent_mask)[b, n]  # [T,M,N,M]
    N, M = p.num_agents, p.num_modes
    got = torch.zeros(*ref.shape[:2], N * M, dtype=torch.long)  # [T,M,N*M]
    got.scatter_add_(2, nb.group_index[:, None].expand(-1, M, -1), nb.group_mask.long())
    assert torch.equal(got.reshape(ref.shape) > 0, ref)
    assert nb.sizes().Q == int(ref.any(1).flatten(1).sum(-1).max()) > OLD_CAPS["group_k"]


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


def test_training_steps_match_the_oracle():
    """Three SGD steps through the slots and through the edge lists from the same start reach
    the same weights (the gradients agree, step after step)."""
    p, s = crowded(5, N=6)
    future = p.trajectories[:, :, 0] + 0.4
    start = head(p, seed=5, dropout=0.0, num_stages=2, tube_radius=[8.0, 5.0])
    runs = []
    for oracle in (False, True):
        m = as_config(start).train()
        opt = torch.optim.SGD(m.parameters(), lr=1e-2)
        for _ in range(3):
            opt.zero_grad()
            if oracle:
                with edge_lists(m):
                    loss = m.loss(m(p, s), future)["total"]
            else:
                loss = m.loss(m(p, s), future)["total"]
            loss.backward()
            opt.step()
        runs.append(m.state_dict())
    for k in runs[0]:
        assert torch.allclose(runs[0][k], runs[1][k], atol=1e-9, rtol=0), k


def test_no_map_no_neighbours_and_nan_padding_stay_finite():
    p, s = random_inputs(B=2, N=3, M=3, F=8, L=30, seed=6)
    m = head(p)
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


@pytest.mark.parametrize("budget_mb", [1e-6, 0.3])
def test_chunked_targets_change_nothing(budget_mb):
    """One target per chunk (1e-6 MiB), or chunks of a few targets whose slot axes are cut to
    their own largest tube and group (0.3 MiB), give the outputs of one chunk of all."""
    p, s = random_inputs(B=2, N=5, M=3, F=8, L=40, seed=7)
    m = head(p, num_stages=2, tube_radius=[8.0, 5.0], memory_budget_mb=None)
    small = as_config(m, memory_budget_mb=budget_mb)
    assert m.target_chunk(5, 40) is None
    assert (small.target_chunk(5, 40) == 1) == (budget_mb < 1e-3)
    with torch.no_grad():
        a, b = m(p, s), small(p, s)
    assert torch.allclose(a.trajectories, b.trajectories, atol=1e-12)
    assert torch.allclose(a.scores, b.scores, atol=1e-12)


def test_chunks_follow_the_slot_counts_the_search_found(monkeypatch):
    """The attention is chunked by the actual slot counts: a scene with a few huge tubes gets
    smaller attention chunks than its map size alone would need, and the estimate grows with
    every count."""
    cfg = TRNetConfig(64, 6, 30)
    m = TRNet(cfg)
    assert m.target_chunk(200, 20_000) < m.target_chunk(40, 3_000)
    big = TRNet(dataclasses.replace(cfg, memory_budget_mb=4096.0))
    assert big.target_chunk(200, 20_000) > m.target_chunk(200, 20_000)
    base = SlotSizes(100, 100, 40, True)
    for more in (SlotSizes(400, 400, 40, True), SlotSizes(100, 100, 160, True),
                 SlotSizes(100, 64, 40, False)):
        assert target_bytes(cfg, 40, 3_000, more) > target_bytes(cfg, 40, 3_000, base)
    # the chunks a forward pass takes: searched at the scene's bound, attended at the counts
    p, s = crowded(3, B=1, N=8)
    search = target_bytes(head(p).config, 8, s.num_points)  # bytes per target
    head_ = as_config(head(p), memory_budget_mb=2 * 4.5 * search / 2**20)  # 4 per search
    seen = []
    real = type(head_.stages[0]).forward

    def spy(stage, *args, nb=None, **kw):
        seen.append((args[5].shape[0], None if nb is None else nb.sizes()))
        return real(stage, *args, nb=nb, **kw)

    monkeypatch.setattr(type(head_.stages[0]), "forward", spy)
    with torch.no_grad():
        head_(p, s)
    assert head_.target_chunk(8, s.num_points) == 4
    assert all(t <= head_.target_chunk(8, s.num_points, sizes) for t, sizes in seen)
    assert len(seen) > 2  # the attention took more, smaller chunks than the search


@pytest.mark.parametrize("searched", [1.5, 2.5, 3.5])
@pytest.mark.parametrize("scene", ["crowded", "sparse"])
def test_two_level_chunks_change_nothing(scene, searched):
    """Search chunks of 1-3 targets, attention chunks smaller (a crowded scene: many slots per
    target) or larger (a large sparse map: few) than them, and not dividing them: the outputs of
    one chunk of all."""
    if scene == "crowded":
        p, s = crowded(4, B=1, N=7)
    else:
        p, s = random_inputs(B=2, N=4, M=3, F=8, L=2_000, seed=4, spread=12.0)
    m = head(p, num_stages=2, tube_radius=[8.0, 5.0], memory_budget_mb=None)
    search = target_bytes(m.config, p.num_agents, s.num_points)
    small = as_config(m, memory_budget_mb=2 * searched * search / 2**20)
    assert small.target_chunk(p.num_agents, s.num_points) == int(searched)
    with torch.no_grad():
        a, b = m(p, s), small(p, s)
    assert torch.allclose(a.trajectories, b.trajectories, atol=1e-12)
    assert torch.allclose(a.scores, b.scores, atol=1e-12)


def test_config_fields_validate():
    for field, value in (("tube_k", 0), ("group_k", 1.5), ("tube_candidates", 3),
                         ("group_candidates", 47), ("group_candidates", True),
                         ("memory_budget_mb", 0)):
        with pytest.raises(ValueError, match=f"TRNetConfig.{field}.*expected.*got"):
            TRNetConfig(16, 3, 8, **{field: value})
    for gone in ("attention", "encode_proposal", "relative_neighbours", "neighbour_samples"):
        assert gone not in TRNetConfig(16, 3, 8).to_dict()
    cfg = TRNetConfig(16, 3, 8)
    assert cfg.num_tube_candidates() == 2 * cfg.tube_k
    assert cfg.num_group_candidates() == 2 * cfg.group_k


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
    ("tmsi,tij->tmsj", (2, 1, 7, 2), (2, 2, 2)),
    ("tqsi,tij->tqsj", (2, 5, 6, 2), (2, 2, 2)),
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

