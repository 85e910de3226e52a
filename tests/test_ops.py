"""tube_mask / group_mask against the literal loops of Algorithms 1 and 2."""

import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from trnet.model.masks import (
    edge_attention,
    edge_softmax,
    group_mask,
    group_mask_reference,
    group_mask_targets,
    tube_mask,
    tube_mask_reference,
)

sizes = st.tuples(st.integers(1, 2), st.integers(1, 4), st.integers(1, 3), st.integers(1, 9),
                  st.integers(0, 30))


@settings(max_examples=40, deadline=None)
@given(sizes=sizes, seed=st.integers(0, 10_000), radius=st.floats(0.0, 15.0),
       window=st.integers(1, 7))
def test_tube_mask_equals_algorithm_1(sizes, seed, radius, window):
    B, N, M, F, L = sizes
    g = torch.Generator().manual_seed(seed)
    traj = (torch.randn(B, N, M, F, 2, generator=g) * 2).cumsum(3) + torch.randn(B, N, 1, 1, 2,
                                                                                   generator=g) * 8
    pts = torch.randn(B, L, 2, generator=g) * 12
    pmask = torch.rand(B, L, generator=g) > 0.25  # padding
    got = tube_mask(traj, pts[:, None], radius, pmask[:, None], window=window)
    assert got.shape == (B, N, M, L) and got.dtype == torch.bool
    want = tube_mask_reference(traj, pts, radius, pmask)
    assert torch.equal(got, want)


def test_tube_mask_broadcast_and_unbatched_forms_agree():
    g = torch.Generator().manual_seed(1)
    traj = torch.randn(3, 4, 6, 10, 2, generator=g).cumsum(3) * 3
    pts = torch.randn(3, 50, 2, generator=g) * 10
    shared = tube_mask(traj, pts[:, None], 4.0)
    per_agent = tube_mask(traj, pts[:, None].expand(3, 4, 50, 2).contiguous(), 4.0)
    single = torch.stack([tube_mask(traj[b, n], pts[b], 4.0) for b in range(3) for n in range(4)])
    assert torch.equal(shared, per_agent)
    assert torch.equal(shared.reshape(12, 6, 50), single)


def test_tube_mask_large_coordinates_exact():
    # Argoverse city-frame magnitudes: the float slack must keep the result exact.
    g = torch.Generator().manual_seed(2)
    traj = torch.randn(1, 2, 3, 30, 2, generator=g).cumsum(3) + torch.tensor([2500.0, 1200.0])
    pts = torch.randn(1, 400, 2, generator=g) * 25 + torch.tensor([2500.0, 1200.0])
    assert torch.equal(tube_mask(traj, pts[:, None], 5.0), tube_mask_reference(traj, pts, 5.0))


def test_tube_mask_rejects_bad_input():
    import pytest

    with pytest.raises(ValueError, match="radius"):
        tube_mask(torch.zeros(1, 2, 3, 2), torch.zeros(1, 4, 2), -1.0)
    with pytest.raises(ValueError, match="points"):
        tube_mask(torch.zeros(1, 2, 3, 2), torch.zeros(1, 4, 3), 1.0)


@settings(max_examples=40, deadline=None)
@given(sizes=sizes, seed=st.integers(0, 10_000), dist=st.floats(0.0, 10.0),
       min_score=st.floats(0.0, 0.6))
def test_group_mask_equals_algorithm_2(sizes, seed, dist, min_score):
    B, N, M, F, _ = sizes
    g = torch.Generator().manual_seed(seed)
    traj = (torch.randn(B, N, M, F, 2, generator=g)).cumsum(3) + torch.randn(B, N, 1, 1, 2,
                                                                               generator=g) * 5
    scores = torch.softmax(torch.randn(B, N, M, generator=g) * 2, -1)
    amask = torch.rand(B, N, generator=g) > 0.3
    got = group_mask(traj, scores, dist, min_score, amask)
    assert got.shape == (B, N, M, N, M)
    assert torch.equal(got, group_mask_reference(traj, scores, dist, min_score, amask))
    # the per-target form used inside TRNet picks the same rows
    b, n = amask.nonzero(as_tuple=True)
    assert torch.equal(group_mask_targets(traj, scores, b, n, dist, min_score, amask), got[b, n])


def test_group_mask_never_groups_self_or_padding():
    traj = torch.zeros(1, 3, 2, 4, 2)  # everybody at the same place
    scores = torch.full((1, 3, 2), 0.5)
    amask = torch.tensor([[True, True, False]])
    g = group_mask(traj, scores, 1.0, 0.1, amask)
    for i in range(3):
        assert not g[0, i, :, i].any()
    assert not g[0, :, :, 2].any()
    assert g[0, 0, :, 1].all() and g[0, 1, :, 0].all()


def test_edge_softmax_matches_dense_softmax_and_empty_groups_are_zero():
    g = torch.Generator().manual_seed(0)
    logits = torch.randn(7, 2, generator=g, dtype=torch.float64)
    index = torch.tensor([0, 0, 2, 2, 2, 3, 0])
    alpha = edge_softmax(logits, index, 5)
    for grp in range(5):
        sel = index == grp
        if sel.any():
            assert torch.allclose(alpha[sel], logits[sel].softmax(0))
    q = torch.randn(7, 2, 3, generator=g, dtype=torch.float64, requires_grad=True)
    out, _ = edge_attention(q, q * 2, q * 3, index, 5)
    assert torch.all(out[1] == 0) and torch.all(out[4] == 0)
    out.sum().backward()
    assert torch.isfinite(q.grad).all()
