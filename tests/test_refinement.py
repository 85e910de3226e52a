"""A fresh head is the identity, per-mode scores permute with the modes, and the
cascade refines its own output stage by stage."""

from __future__ import annotations

import dataclasses

import pytest
import torch
from helpers import perturb, random_inputs
from hypothesis import given, settings
from hypothesis import strategies as st

from trnet import TRNet, TRNetConfig
from trnet.model import neighbours
from trnet.model.masks import tube_mask


def head(p, seed=0, **kw):
    torch.manual_seed(seed)
    kw = {"d_model": 32, "num_heads": 4, "tube_radius": 8.0, "group_distance": 6.0, **kw}
    cfg = TRNetConfig(feature_dim=p.feature_dim, num_modes=p.num_modes, horizon=p.horizon, **kw)
    return TRNet(cfg).double()


VARIANTS = [dict(), dict(use_tqsa=False), dict(use_pia=False),
            dict(use_tqsa=False, use_pia=False), dict(score_head="per_mode"),
            dict(num_stages=3, tube_radius=[10.0, 6.0, 3.0]),
            dict(num_stages=2, score_head="per_mode", max_tube_points=5)]


@pytest.mark.parametrize("kw", VARIANTS)
def test_a_fresh_head_is_the_identity(kw):
    p, s = random_inputs(seed=1)
    m = head(p, **kw).train()  # dropout on: the zero layers still give the identity
    r = m(p, s)
    assert torch.allclose(r.trajectories, p.trajectories, atol=1e-6, rtol=0)
    assert torch.allclose(r.scores, p.scores, atol=1e-6, rtol=0)
    assert len(r.stages) == m.config.num_stages
    for st_out in r.stages:
        assert torch.allclose(st_out.trajectories, p.trajectories, atol=1e-6, rtol=0)


@pytest.mark.parametrize("kw", VARIANTS[:5])
def test_gradients_at_the_identity_are_finite_and_non_zero(kw):
    p, s = random_inputs(seed=2)
    future = p.trajectories[:, :, 0] + 0.7  # off every proposal
    m = head(p, dropout=0.0, **kw)
    m.loss(m(p, s), future)["total"].backward()
    grads = {n: q.grad for n, q in m.named_parameters() if q.grad is not None}
    assert all(torch.isfinite(g).all() for g in grads.values())
    last_reg = grads["stages.0.reg_head.3.weight"]
    last_cls = grads["stages.0.cls_head.net.3.weight"]
    assert last_reg.abs().max() > 0 and last_cls.abs().max() > 0
    # ...and a step away from the identity moves the output
    with torch.no_grad():
        for q in m.parameters():
            if q.grad is not None:
                q -= 1e-2 * q.grad
    r = m(p, s)
    assert (r.trajectories - p.trajectories).abs().max() > 1e-4


def test_identity_init_off_keeps_the_fresh_softmax():
    p, s = random_inputs(seed=1)
    r = head(p, identity_init=False).eval()(p, s)
    assert (r.trajectories - p.trajectories).abs().max() > 1e-2
    assert (r.scores - p.scores).abs().max() > 1e-2


def permute_modes(p, perm):
    """Permute each agent's modes by its own ``perm [B,N,M]``."""
    def take(x):
        idx = perm.reshape(*perm.shape, *([1] * (x.dim() - 3))).expand(*perm.shape, *x.shape[3:])
        return torch.gather(x, 2, idx)
    return p.replace(trajectories=take(p.trajectories), scores=take(p.scores),
                     features=take(p.features))


@settings(max_examples=20, deadline=None)
@given(seed=st.integers(0, 10_000), stages=st.integers(1, 2))
def test_per_mode_scores_permute_with_the_modes(seed, stages):
    p, s = random_inputs(seed=seed % 7, M=4)
    m = perturb(head(p, score_head="per_mode", num_stages=stages), seed=3).eval()
    g = torch.Generator().manual_seed(seed)
    B, N, M = p.scores.shape
    perm = torch.stack([torch.randperm(M, generator=g) for _ in range(B * N)]).reshape(B, N, M)
    with torch.no_grad():
        r0, r1 = m(p, s), m(permute_modes(p, perm), s)
    want = permute_modes(p.replace(trajectories=r0.trajectories, scores=r0.scores,
                                   features=r0.scales), perm)
    assert torch.allclose(r1.trajectories, want.trajectories, atol=1e-9)
    assert torch.allclose(r1.scores, want.scores, atol=1e-9)
    assert torch.allclose(r1.scales, want.features, atol=1e-9)


def test_concat_scores_do_depend_on_the_mode_order():
    p, s = random_inputs(seed=4, M=4)
    m = perturb(head(p, score_head="concat"), seed=3).eval()
    perm = torch.tensor([1, 0, 3, 2]).expand(*p.scores.shape).contiguous()
    with torch.no_grad():
        r0, r1 = m(p, s), m(permute_modes(p, perm), s)
    want = permute_modes(p.replace(scores=r0.scores), perm).scores
    assert (r1.scores - want).abs().max() > 1e-4  # the slots matter: not order-free


def test_one_stage_equals_stage_zero_of_a_cascade():
    p, s = random_inputs(seed=5)
    one = perturb(head(p), seed=1).eval()
    two = head(p, num_stages=2).eval()
    two.stages[0].load_state_dict(one.stages[0].state_dict())
    perturb(two.stages[1], seed=9)
    with torch.no_grad():
        r1, r2 = one(p, s), two(p, s)
    assert torch.equal(r1.trajectories, r2.stages[0].trajectories)
    assert torch.equal(r1.scores, r2.stages[0].scores)
    assert (r2.trajectories - r1.trajectories).abs().max() > 1e-3  # stage 1 did something


def test_stage_k_pools_around_stage_k_minus_1_output(monkeypatch):
    p, s = random_inputs(seed=6)
    m = perturb(head(p, num_stages=3, tube_radius=[9.0, 6.0, 4.0]), seed=2).eval()
    calls = []
    real = neighbours.tube_slots

    def spy(traj, cand_pts, cand_ok, radius, k, static):
        out = real(traj, cand_pts, cand_ok, radius, k, static)
        calls.append((traj.clone(), radius, cand_pts, cand_ok, out[0]))
        return out

    monkeypatch.setattr(neighbours, "tube_slots", spy)
    with torch.no_grad():
        r = m(p, s)
    assert [c[1] for c in calls] == [9.0, 6.0, 4.0]
    b, n = p.target_mask.nonzero(as_tuple=True)
    o = p.origins[b, n]
    inputs = [p.trajectories] + [st_out.trajectories for st_out in r.stages[:-1]]
    for (traj, radius, cand, ok, mask), expected_in in zip(calls, inputs):
        # the search runs in each target's frame, centred on its current position
        assert torch.allclose(traj, expected_in[b, n] - o[:, None, None], atol=1e-12)
        ref = tube_mask(expected_in[b, n], s.points[b], radius, s.point_mask[b])  # [T,M,L]
        assert torch.equal(mask.sum(-1), ref.sum(-1))  # every tube whole, nothing else
        d = (cand[:, None, :, None] - traj[:, :, None]).norm(dim=-1).amin(-1)  # [T,M,P]
        assert bool((d[mask] < radius).all()) and bool(ok[:, None].expand_as(mask)[mask].all())
    # and the stages really differ, so the check above is not vacuous
    assert (r.stages[1].trajectories - r.stages[0].trajectories).abs().max() > 1e-3


def test_cascade_loss_has_a_term_per_stage():
    p, s = random_inputs(seed=7)
    future = p.trajectories[:, :, 0] + 0.3
    m = perturb(head(p, num_stages=2, stage_loss_weights=[0.5, 1.0], dropout=0.0), seed=1)
    out = m.loss(m(p, s), future)
    assert set(out) == {"total", "reg", "cls", "stage0", "stage1"}
    assert torch.allclose(out["total"], 0.5 * out["stage0"] + out["stage1"])
    out["total"].backward()
    # (the attention's key biases shift all of a query's logits alike, so the slots skip them)
    assert all(q.grad is not None for n, q in m.stages[1].named_parameters()
               if q.requires_grad and not n.endswith("lin_k.bias"))


def test_config_checks():
    base = dict(feature_dim=8, num_modes=3, horizon=5)
    with pytest.raises(ValueError, match="tube_radius.*one value per stage"):
        TRNetConfig(**base, num_stages=2, tube_radius=[5.0])
    with pytest.raises(ValueError, match="identity_init"):
        TRNetConfig(**base, predict_residual=False)
    with pytest.raises(ValueError, match="score_head"):
        TRNetConfig(**base, score_head="softmax")
    with pytest.raises(ValueError, match="stage_loss_weights"):
        TRNetConfig(**base, num_stages=2, stage_loss_weights=[1.0])
    with pytest.raises(ValueError, match=r"missing required TRNetConfig fields \['num_modes', "
                                         r"'horizon'\]"):
        TRNetConfig.from_dict({"feature_dim": 8})
    assert TRNetConfig(**base).identity_init  # new heads start at the identity


OPTIONAL_FIELDS = sorted(f.name for f in dataclasses.fields(TRNetConfig)
                         if f.default is not dataclasses.MISSING)


@settings(max_examples=25, deadline=None)
@given(left_out=st.sets(st.sampled_from(OPTIONAL_FIELDS)))
def test_a_config_leaving_out_optional_fields_gets_todays_defaults(left_out):
    """No per-field legacy defaults: an optional field a config leaves out takes the default of
    today's TRNetConfig (a config must state every field whose value it needs)."""
    stated = TRNetConfig(8, 3, 5, d_model=32, num_heads=4, identity_init=False,
                         score_head="per_mode", num_stages=2, tube_radius=[20.0, 5.0],
                         max_tube_points=16, memory_budget_mb=None).to_dict()
    today = TRNetConfig(8, 3, 5).to_dict()
    d = {k: v for k, v in stated.items() if k not in left_out}
    if "num_stages" in left_out and isinstance(d.get("tube_radius"), list):
        d["tube_radius"] = 20.0  # one value per stage of the default single stage
    got = TRNetConfig.from_dict(d).to_dict()
    for k in OPTIONAL_FIELDS:
        assert got[k] == (today[k] if k in left_out else d[k]), k


def test_validate_catches_the_common_frame_mistakes():
    """Degrees for radians, agent-frame trajectories, and [B,N,F,M,2] for [B,N,M,F,2] get an
    error that names the field and suggests the fix."""
    p, s = random_inputs(seed=9, M=3, F=8, spread=200.0)
    p.validate()
    with pytest.raises(ValueError, match=r"Proposals.headings.*deg2rad"):
        p.replace(headings=torch.rad2deg(p.headings) + 400.0).validate()
    local = p.trajectories - p.origins[:, :, None, None]  # relative to each agent
    far = p.origins.norm(dim=-1)[p.target_mask].max()
    assert far > 50.0  # the check below is not vacuous
    with pytest.raises(ValueError, match=r"Proposals.trajectories.*scene frame"):
        p.replace(trajectories=local).validate()
    p.replace(trajectories=local).validate(max_first_step=None)  # opted out
    swapped = random_inputs(seed=9, M=3, F=4)[0]
    with pytest.raises(ValueError, match=r"Proposals.trajectories.*transpose\(2, 3\)"):
        swapped.replace(trajectories=swapped.trajectories.transpose(2, 3)).validate()
