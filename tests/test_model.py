"""TRNet properties: equivariance, padding/batching isolation, permutation, bad input, learning."""

import math

import pytest
import torch
from helpers import overfit, perturb, random_inputs, rigid

from trnet import Proposals, SceneContext, TRNet, TRNetConfig


def make_model(p, seed=0, fresh=False, **kw):
    """A small head; unless ``fresh``, its weights are perturbed as if trained (a fresh
    ``identity_init`` head returns its input)."""
    torch.manual_seed(seed)
    cfg = TRNetConfig(feature_dim=p.feature_dim, num_modes=p.num_modes, horizon=p.horizon,
                      d_model=32, num_heads=4, tube_radius=8.0, group_distance=6.0, **kw)
    model = TRNet(cfg).double().eval()
    return model if fresh else perturb(model, seed)


def transform(p: Proposals, s: SceneContext, angle, shift):
    return (p.replace(trajectories=rigid(p.trajectories, angle, shift),
                      origins=rigid(p.origins, angle, shift), headings=p.headings + angle),
            SceneContext(rigid(s.points, angle, shift), s.point_types, s.point_mask))


@pytest.mark.parametrize("angle,shift", [(0.7, (3.0, -40.0)), (-2.9, (1500.0, 800.0)),
                                         (math.pi, (0.0, 0.0))])
def test_rotation_translation_equivariance(angle, shift):
    p, s = random_inputs(seed=3)
    m = make_model(p)
    with torch.no_grad():
        r0 = m(p, s)
        shift_t = torch.tensor(shift)
        r1 = m(*transform(p, s, angle, shift_t))
    assert torch.allclose(rigid(r0.trajectories, angle, shift_t), r1.trajectories, atol=1e-4)
    assert torch.allclose(r0.scores, r1.scores, atol=1e-6)
    assert torch.allclose(r0.scales, r1.scales, atol=1e-6)  # scales live in the agent frame
    # the check is not vacuous: refinement moved the trajectories
    assert (r0.trajectories - p.trajectories).abs().max() > 1e-2


@pytest.mark.parametrize("max_tube_points", [None, 2])  # shared candidates, per-mode slots
def test_padding_agents_and_points_changes_nothing(max_tube_points):
    p, s = random_inputs(B=1, N=3, L=30, seed=5)
    m = make_model(p, max_tube_points=max_tube_points)
    B, N = 1, 3
    garbage = float("nan")
    pad = 2

    def padded(t, fill):
        extra = torch.full((B, pad, *t.shape[2:]), fill, dtype=t.dtype)
        return torch.cat([t, extra], 1)

    p2 = Proposals(padded(p.trajectories, garbage), padded(p.scores, garbage),
                   padded(p.features, garbage), padded(p.origins, garbage),
                   padded(p.headings, garbage),
                   agent_mask=torch.cat([p.agent_mask, torch.zeros(B, pad, dtype=torch.bool)], 1))
    s2 = SceneContext(torch.cat([s.points, torch.full((B, 7, 2), 1e4, dtype=s.points.dtype)], 1),
                      torch.cat([s.point_types, torch.zeros(B, 7, dtype=torch.long)], 1),
                      torch.cat([s.point_mask, torch.zeros(B, 7, dtype=torch.bool)], 1))
    with torch.no_grad():
        r0, r1 = m(p, s), m(p2, s2)
    assert torch.allclose(r0.trajectories, r1.trajectories[:, :N], atol=1e-10)
    assert torch.allclose(r0.scores, r1.scores[:, :N], atol=1e-10)


def test_batching_with_another_scene_changes_nothing():
    p, s = random_inputs(B=2, seed=7)
    m = make_model(p)
    with torch.no_grad():
        both = m(p, s)
        first = m(Proposals(*(getattr(p, k)[:1] for k in
                              ("trajectories", "scores", "features", "origins", "headings"))),
                  SceneContext(s.points[:1], s.point_types[:1], s.point_mask[:1]))
    assert torch.allclose(both.trajectories[:1], first.trajectories, atol=1e-10)
    assert torch.allclose(both.logits[:1], first.logits, atol=1e-10)


@pytest.mark.parametrize("max_tube_points", [None, 2])
def test_permuting_agents_and_points_permutes_output(max_tube_points):
    p, s = random_inputs(B=1, N=5, L=50, seed=11)
    m = make_model(p, max_tube_points=max_tube_points)
    perm = torch.tensor([3, 0, 4, 1, 2])
    pperm = torch.randperm(50, generator=torch.Generator().manual_seed(0))
    p2 = Proposals(p.trajectories[:, perm], p.scores[:, perm], p.features[:, perm],
                   p.origins[:, perm], p.headings[:, perm])
    s2 = SceneContext(s.points[:, pperm], s.point_types[:, pperm], s.point_mask[:, pperm])
    with torch.no_grad():
        r0, r1 = m(p, s), m(p2, s2)
    assert torch.allclose(r0.trajectories[:, perm], r1.trajectories, atol=1e-9)
    assert torch.allclose(r0.scores[:, perm], r1.scores, atol=1e-9)


def test_target_mask_limits_refinement_to_targets():
    p, s = random_inputs(B=1, N=4, seed=2)
    tm = torch.tensor([[True, False, True, False]])
    m = make_model(p)
    with torch.no_grad():
        r = m(p.replace(target_mask=tm), s)
        full = m(p, s)
    assert torch.equal(r.trajectories[0, 1], p.trajectories[0, 1])
    assert torch.equal(r.scores[0, 3], p.scores[0, 3])
    # targets are refined exactly as when every agent is a target (neighbours still inform PIA)
    assert torch.allclose(r.trajectories[0, 0], full.trajectories[0, 0], atol=1e-10)


@pytest.mark.parametrize("use_tqsa,use_pia", [(True, True), (True, False), (False, True),
                                              (False, False)])
def test_degenerate_scenes_are_finite(use_tqsa, use_pia):
    """Empty tube, empty group, zero map points, a single agent: finite outputs and grads."""
    p, s = random_inputs(B=2, N=1, L=5, seed=1, dtype=torch.float32)
    empty = SceneContext.empty(2)
    far = SceneContext(s.points + 1e4, s.point_types, s.point_mask)
    for scene in (empty, far, s, None):
        torch.manual_seed(0)
        cfg = TRNetConfig(p.feature_dim, p.num_modes, p.horizon, d_model=16, num_heads=2,
                          use_tqsa=use_tqsa, use_pia=use_pia)
        m = TRNet(cfg)
        feats = p.features.clone().requires_grad_(True)
        r = m(p.replace(features=feats), scene)
        loss = m.loss(r, p.trajectories[:, :, 0] + 0.3)
        loss["total"].backward()
        assert torch.isfinite(r.trajectories).all() and torch.isfinite(r.scores).all()
        assert torch.isfinite(feats.grad).all()
        assert all(torch.isfinite(q.grad).all() for q in m.parameters() if q.grad is not None)


def test_bad_input_errors_name_the_field():
    p, s = random_inputs(seed=0, dtype=torch.float32)
    m = TRNet(TRNetConfig(p.feature_dim, p.num_modes, p.horizon, d_model=16, num_heads=2))
    with pytest.raises(ValueError, match=r"Proposals.scores.*\[2,4,3\]"):
        m(p.replace(scores=p.scores[..., :2]), s)
    with pytest.raises(ValueError, match=r"Proposals.features.*expected 16"):
        m(p.replace(features=torch.zeros(2, 4, 3, 8)), s)
    with pytest.raises(ValueError, match=r"Proposals.trajectories.*rank 5"):
        m(p.replace(trajectories=p.trajectories[0]), s)
    with pytest.raises(ValueError, match=r"logits"):
        m(p.replace(scores=torch.randn(2, 4, 3)), s)
    bad = p.trajectories.clone()
    bad[1, 2, 0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"Proposals.trajectories.*NaN.*\(1, 2, 0, 3, 1\)"):
        m(p.replace(trajectories=bad), s)
    with pytest.raises(ValueError, match=r"SceneContext.points"):
        m(p, SceneContext(s.points[:1], s.point_types[:1], s.point_mask[:1]))
    with pytest.raises(ValueError, match=r"point_types.*num_point_types"):
        m(p, SceneContext(s.points, s.point_types + 100, s.point_mask))
    for field, value in (("tube_radius", -1.0), ("group_distance", float("nan")),
                         ("group_min_score", -0.1), ("d_model", 30)):
        with pytest.raises(ValueError, match=f"TRNetConfig.{field}"):
            TRNetConfig(16, 3, 8, **{field: value})


def synthetic_correction(S=32, N=3, M=6, F=12, seed=0):
    """Proposals = truth + a mode-specific lateral offset encoded in the features; the map has
    points along the true path. The known correction is to remove the offset."""
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(S, N, 2, generator=g) * 10
    headings = (torch.rand(S, N, generator=g) * 2 - 1) * math.pi
    speed = 1 + torch.rand(S, N, 1, generator=g)
    curv = (torch.rand(S, N, 1, generator=g) - 0.5) * 0.2
    t = torch.arange(1, F + 1).float()
    ang = curv * t
    local = torch.stack([(speed * ang.cos()).cumsum(-1), (speed * ang.sin()).cumsum(-1)], -1)
    c, s = headings.cos()[..., None], headings.sin()[..., None]
    future = torch.stack([c * local[..., 0] - s * local[..., 1],
                          s * local[..., 0] + c * local[..., 1]], -1) + origins[:, :, None]
    offsets = torch.randn(S, N, M, generator=g) * 2.0  # lateral error per mode
    left = torch.stack([-s, c], -1)[:, :, None]  # [S,N,1,1,2]
    traj = future[:, :, None] + offsets[..., None, None] * left * (t / F)[:, None]
    feats = torch.cat([offsets[..., None], torch.randn(S, N, M, 7, generator=g)], -1)
    scores = torch.full((S, N, M), 1.0 / M)
    pts = future.reshape(S, N * F, 2)
    scene = SceneContext(pts, torch.ones(S, N * F, dtype=torch.long),
                         torch.ones(S, N * F, dtype=torch.bool))
    return Proposals(traj, scores, feats, origins, headings), scene, future


@pytest.mark.parametrize("kind", ["trnet", "smartrefine"])
def test_overfits_a_known_correction(kind):
    """Both heads learn a known correction of the proposals on one fixed batch."""
    from trnet.heads.smartrefine import SmartRefine, SmartRefineConfig

    torch.manual_seed(0)
    if kind == "trnet":
        p, s, future = synthetic_correction()
        m = TRNet(TRNetConfig(8, 6, 12, d_model=32, num_heads=4, dropout=0.0, tube_radius=5.0))
    else:
        p, s, future = synthetic_correction(S=16)
        m = SmartRefine(SmartRefineConfig(8, 6, 12, d_model=32, num_heads=4, dropout=0.0,
                                          refine_num=2))
    first, final, before, after = overfit(m, p, s, future)
    assert final < -1.0, (first, final)  # Laplace NLL well below its start (~4)
    assert after < 0.5 * before, (before, after)

