"""SmartRefine head: identity at init, equivariance, padding, the radius rule against a brute
force, its config, learning a known correction, adaptive stopping, bad input. Its checkpoints
(the one format of every head) are tested in test_checkpoint.py."""

from __future__ import annotations

import json
import math

import pytest
import torch
from helpers import perturb, random_inputs, rigid
from test_model import transform

import trnet.heads.smartrefine as sr
from trnet import Proposals, Refined, SceneContext
from trnet.frames import rotation, to_local
from trnet.heads.smartrefine import (
    SmartRefine,
    SmartRefineConfig,
    adaptive_radius,
    anchor_frames,
    context_edges,
)


def head(p, seed=0, fresh=False, **kw):
    """A small head; unless ``fresh``, its weights are perturbed as if trained."""
    torch.manual_seed(seed)
    kw = {"d_model": 32, "num_heads": 4, "refine_num": 3, **kw}
    cfg = SmartRefineConfig(feature_dim=p.feature_dim, num_modes=p.num_modes, horizon=p.horizon,
                            **kw)
    m = SmartRefine(cfg).double()
    return m if fresh else perturb(m, seed)


VARIANTS = [dict(), dict(refine_num=5, seg_num=2), dict(seg_num=1), dict(seg_num=3),
            dict(carry_state=False), dict(max_context_points=3), dict(refine_num=1, r_lo=4.0,
                                                                      r_hi=4.0)]


# --------------------------------------------------------------------------------------------
# Identity at initialisation
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("kw", VARIANTS)
def test_a_fresh_head_is_the_identity(kw):
    p, s = random_inputs(seed=1)
    m = head(p, fresh=True, **kw).train()  # dropout on: the zero layers still give the identity
    r = m(p, s)
    assert len(r.stages) == m.config.refine_num
    for out in (r, *r.stages):
        assert torch.allclose(out.trajectories, p.trajectories, atol=1e-6, rtol=0)
        assert torch.allclose(out.scores, p.scores, atol=1e-6, rtol=0)
    assert r.quality.shape == (2, 4, m.config.refine_num + 1, 3)
    assert ((r.quality >= 0) & (r.quality <= 1)).all()
    assert (r.iterations == m.config.refine_num).all()


@pytest.mark.parametrize("kw", VARIANTS[:5])
def test_gradients_at_the_identity_are_finite_and_non_zero(kw):
    p, s = random_inputs(seed=2)
    future = p.trajectories[:, :, 0] + 0.7  # off every proposal
    m = head(p, fresh=True, dropout=0.0, **kw)
    m.loss(m(p, s), future)["total"].backward()
    grads = {n: q.grad for n, q in m.named_parameters() if q.grad is not None}
    assert all(torch.isfinite(g).all() for g in grads.values())
    for name in ("loc_head.3.weight", "cls_head.3.weight", "quality_head.3.weight",
                 "encoders.0.geometry.0.weight"):
        assert grads[name].abs().max() > 0, name
    with torch.no_grad():  # a step away from the identity moves the output
        for q in m.parameters():
            if q.grad is not None:
                q -= 1e-2 * q.grad
    assert (m(p, s).trajectories - p.trajectories).abs().max() > 1e-4


def test_identity_init_off_keeps_smartrefines_fresh_logits():
    p, s = random_inputs(seed=1)
    r = head(p, fresh=True, identity_init=False).eval()(p, s)
    assert (r.trajectories - p.trajectories).abs().max() > 1e-3
    assert (r.scores - p.scores).abs().max() > 1e-2


# --------------------------------------------------------------------------------------------
# Frames, padding, permutations
# --------------------------------------------------------------------------------------------
@pytest.mark.parametrize("angle,shift", [(0.7, (3.0, -40.0)), (-2.9, (1500.0, 800.0)),
                                         (math.pi, (0.0, 0.0))])
def test_rotation_translation_equivariance(angle, shift):
    p, s = random_inputs(seed=3)
    m = head(p, refine_num=4).eval()
    shift_t = torch.tensor(shift)
    with torch.no_grad():
        r0 = m(p, s)
        r1 = m(*transform(p, s, angle, shift_t))
    for a, c in zip((r0, *r0.stages), (r1, *r1.stages)):
        assert torch.allclose(rigid(a.trajectories, angle, shift_t), c.trajectories, atol=1e-6)
        assert torch.allclose(a.scores, c.scores, atol=1e-8)
        assert torch.allclose(a.scales, c.scales, atol=1e-8)  # scales live in the agent frame
    assert torch.allclose(r0.quality, r1.quality, atol=1e-8)
    # not vacuous: refinement moved the trajectories, and the map was used
    assert (r0.trajectories - p.trajectories).abs().max() > 1e-2
    with torch.no_grad():
        no_map = m(p, SceneContext.empty(2, "cpu"))
    assert (no_map.trajectories - r0.trajectories).abs().max() > 1e-3


def test_padding_agents_and_points_changes_nothing():
    p, s = random_inputs(B=1, N=3, L=30, seed=5)
    m = head(p).eval()
    pad, nan = 2, float("nan")

    def padded(t, fill):
        return torch.cat([t, torch.full((1, pad, *t.shape[2:]), fill, dtype=t.dtype)], 1)

    p2 = Proposals(padded(p.trajectories, nan), padded(p.scores, nan), padded(p.features, nan),
                   padded(p.origins, nan), padded(p.headings, nan),
                   agent_mask=torch.cat([p.agent_mask, torch.zeros(1, pad, dtype=torch.bool)], 1))
    # padded points sit right on the trajectories, where they would be picked if valid
    on_path = p.trajectories[0, :, :, ::3].reshape(1, -1, 2)
    k = on_path.shape[1]
    s2 = SceneContext(torch.cat([s.points, on_path], 1),
                      torch.cat([s.point_types, torch.zeros(1, k, dtype=torch.long)], 1),
                      torch.cat([s.point_mask, torch.zeros(1, k, dtype=torch.bool)], 1))
    with torch.no_grad():
        r0, r1 = m(p, s), m(p2, s2)
    assert torch.equal(r0.trajectories, r1.trajectories[:, :3])
    assert torch.equal(r0.scores, r1.scores[:, :3])
    assert torch.equal(r0.quality, r1.quality[:, :3])


def test_batching_with_another_scene_changes_nothing():
    p, s = random_inputs(B=2, seed=7)
    m = head(p).eval()
    with torch.no_grad():
        both = m(p, s)
        first = m(Proposals(*(getattr(p, k)[:1] for k in
                              ("trajectories", "scores", "features", "origins", "headings"))),
                  SceneContext(s.points[:1], s.point_types[:1], s.point_mask[:1]))
    assert torch.allclose(both.trajectories[:1], first.trajectories, atol=1e-12)
    assert torch.allclose(both.logits[:1], first.logits, atol=1e-12)


def test_permuting_modes_permutes_the_output():
    """Every part of the head is per mode, so it cannot depend on the mode order."""
    p, s = random_inputs(B=1, N=3, seed=9)
    m = head(p).eval()
    perm = torch.tensor([2, 0, 1])
    p2 = p.replace(trajectories=p.trajectories[:, :, perm], scores=p.scores[:, :, perm],
                   features=p.features[:, :, perm])
    with torch.no_grad():
        r0, r1 = m(p, s), m(p2, s)
    assert torch.allclose(r0.trajectories[:, :, perm], r1.trajectories, atol=1e-10)
    assert torch.allclose(r0.scores[:, :, perm], r1.scores, atol=1e-10)


def test_non_targets_pass_through():
    p, s = random_inputs(B=1, N=4, seed=2)
    tm = torch.tensor([[True, False, True, False]])
    m = head(p).eval()
    with torch.no_grad():
        r = m(p.replace(target_mask=tm), s)
        full = m(p, s)
    assert torch.equal(r.trajectories[0, 1], p.trajectories[0, 1])
    assert torch.equal(r.scores[0, 3], p.scores[0, 3])
    assert int(r.iterations[0, 1]) == 0 and (r.quality[0, 1] == 0).all()
    # targets do not interact: a target is refined as when every agent is one
    assert torch.allclose(r.trajectories[0, 0], full.trajectories[0, 0], atol=1e-12)


@pytest.mark.parametrize("case", ["empty", "none", "far", "no_targets", "one_step"])
def test_degenerate_inputs_are_finite(case):
    p, s = random_inputs(B=2, N=2, L=5, F=8, seed=1, dtype=torch.float32)
    scene = {"empty": SceneContext.empty(2), "none": None,
             "far": SceneContext(s.points + 1e4, s.point_types, s.point_mask)}.get(case, s)
    if case == "no_targets":
        p = p.replace(target_mask=torch.zeros(2, 2, dtype=torch.bool))
    if case == "one_step":  # a stationary proposal: anchors with no heading of their own
        p = p.replace(trajectories=p.origins[:, :, None, None].expand(-1, -1, 3, 8, -1).clone())
    torch.manual_seed(0)
    m = perturb(SmartRefine(SmartRefineConfig(p.feature_dim, p.num_modes, p.horizon,
                                              d_model=16, num_heads=2)))
    feats = p.features.clone().requires_grad_(True)
    r = m(p.replace(features=feats), scene)
    m.loss(r, p.trajectories[:, :, 0] + 0.3)["total"].backward()
    assert torch.isfinite(r.trajectories).all() and torch.isfinite(r.scores).all()
    assert feats.grad is None or torch.isfinite(feats.grad).all()
    assert all(torch.isfinite(q.grad).all() for q in m.parameters() if q.grad is not None)


# --------------------------------------------------------------------------------------------
# Anchors and the radius rule, against brute force
# --------------------------------------------------------------------------------------------
def brute_force_context(traj_local, iteration, cfg, pts_local, pmask):
    """Python loops: ``traj_local [M,F,2]`` one target's trajectories in its frame, ``pts_local
    [L,2]`` -> {(m, s, l): offset point - anchor in the anchor's frame}."""
    M, F, _ = traj_local.shape
    S = cfg.seg_num
    out = {}
    for m in range(M):
        length, prev = 0.0, torch.zeros(2, dtype=traj_local.dtype)
        for f in range(F):
            length += float((traj_local[m, f] - prev).norm())
            prev = traj_local[m, f]
        radius = min(max(length * 0.8 / 2 ** iteration, cfg.r_lo), cfg.r_hi)
        for s in range(S):
            a = (s + 1) * F // S - 1  # the segment's last step
            before = traj_local[m, a - 1] if a > 0 else torch.zeros(2, dtype=traj_local.dtype)
            h = math.atan2(float(traj_local[m, a, 1] - before[1]),
                           float(traj_local[m, a, 0] - before[0]))
            for l in range(pts_local.shape[0]):
                d = pts_local[l] - traj_local[m, a]
                if pmask[l] and float(d.norm()) < radius:
                    c, sn = math.cos(h), math.sin(h)
                    out[(m, s, l)] = torch.tensor([c * d[0] + sn * d[1], -sn * d[0] + c * d[1]],
                                                  dtype=d.dtype)
    return out


@pytest.mark.parametrize("seg_num,iteration,r_lo,r_hi", [(2, 0, 2.0, 10.0), (2, 2, 2.0, 10.0),
                                                         (3, 1, 1.0, 6.0), (1, 4, 2.0, 10.0)])
def test_context_selection_matches_a_brute_force(seg_num, iteration, r_lo, r_hi, monkeypatch):
    p, s = random_inputs(B=2, N=3, M=3, F=9, L=400, seed=4, spread=6.0)
    s = SceneContext(s.points, s.point_types, torch.rand(2, 400, generator=torch.Generator()
                                                         .manual_seed(1)) > 0.2)
    cfg = SmartRefineConfig(16, 3, 9, seg_num=seg_num, r_lo=r_lo, r_hi=r_hi)
    monkeypatch.setattr(sr, "CHUNK_ELEMENTS", 900)  # several chunks of targets and candidates
    b, n = p.target_mask.nonzero(as_tuple=True)
    o, rot = p.origins[b, n], rotation(p.headings[b, n])
    y = to_local(p.trajectories[b, n], o, rot)
    pos, frame = anchor_frames(y, cfg.segment_ends())
    e = context_edges(pos, adaptive_radius(y, iteration, cfg), b, o, rot, s)
    got = {}
    for t, m, sg, l, rel in zip(*e):
        in_anchor = rel @ frame[t, m, sg]
        got[(int(t), int(m), int(sg), int(l))] = in_anchor
    want = {}
    for t in range(b.numel()):
        pts = to_local(s.points[b[t]][None], o[t:t + 1], rot[t:t + 1])[0]
        for (m, sg, l), v in brute_force_context(y[t], iteration, cfg, pts,
                                                 s.point_mask[b[t]]).items():
            want[(t, m, sg, l)] = v
    assert len(want) > 20 and set(got) == set(want)
    for k, v in want.items():
        assert torch.allclose(got[k], v, atol=1e-9), k


def test_radius_shrinks_per_iteration_and_follows_each_output(monkeypatch):
    """Iteration i retrieves around iteration i-1's output with L * 0.8 / 2**i, clamped."""
    p, s = random_inputs(B=1, N=2, M=3, F=10, seed=6)
    m = head(p, refine_num=4, r_lo=0.5, r_hi=50.0).eval()
    seen = []
    real = sr.context_edges

    def spy(anchors, radius, *args, **kw):
        seen.append((anchors.clone(), radius.clone()))
        return real(anchors, radius, *args, **kw)

    monkeypatch.setattr(sr, "context_edges", spy)
    with torch.no_grad():
        r = m(p, s)
    b, n = p.target_mask.nonzero(as_tuple=True)
    o, rot = p.origins[b, n], rotation(p.headings[b, n])
    inputs = [p.trajectories] + [st.trajectories for st in r.stages[:-1]]
    assert len(seen) == 4
    for i, (anchors, radius) in enumerate(seen):
        y = to_local(inputs[i][b, n], o, rot)
        steps = torch.cat([y[:, :, :1], y.diff(dim=2)], 2).norm(dim=-1).sum(-1)
        assert torch.allclose(radius, (steps * 0.8 / 2 ** i).clamp(0.5, 50.0), atol=1e-9)
        assert torch.allclose(anchors, y[:, :, [4, 9]], atol=1e-9)
    assert (seen[3][1] < seen[0][1]).all()


def test_max_context_points_keeps_each_anchors_nearest():
    p, s = random_inputs(B=1, N=2, M=3, F=8, L=300, seed=8, spread=4.0)
    cfg = SmartRefineConfig(16, 3, 8)
    b, n = p.target_mask.nonzero(as_tuple=True)
    o, rot = p.origins[b, n], rotation(p.headings[b, n])
    y = to_local(p.trajectories[b, n], o, rot)
    pos, _ = anchor_frames(y, cfg.segment_ends())
    radius = adaptive_radius(y, 0, cfg)
    full = context_edges(pos, radius, b, o, rot, s)
    cap = context_edges(pos, radius, b, o, rot, s, max_points=5)
    for t in range(2):
        for m in range(3):
            for sg in range(2):
                sel = (full.t == t) & (full.m == m) & (full.s == sg)
                want = full.rel[sel].norm(dim=-1).sort().values[:5]
                csel = (cap.t == t) & (cap.m == m) & (cap.s == sg)
                got = cap.rel[csel].norm(dim=-1).sort().values
                assert torch.allclose(got, want, atol=1e-12)
    assert int(cap.t.numel()) < int(full.t.numel())


def test_anchor_heading_follows_the_last_step():
    y = torch.tensor([[[[1.0, 0.0], [1.0, 2.0], [1.0, 2.0], [0.0, 3.0]]]], dtype=torch.float64)
    pos, frame = anchor_frames(y, [1, 2, 3])
    assert torch.equal(pos[0, 0], y[0, 0, 1:])
    forward = frame[0, 0, :, :, 0]  # first column: the anchor's +x, in the target's frame
    want = torch.tensor([[0.0, 1.0], [1.0, 0.0], [-1 / 2 ** 0.5, 1 / 2 ** 0.5]],
                        dtype=torch.float64)  # up; no step: the target's heading; up-left
    assert torch.allclose(forward, want, atol=1e-12)


# --------------------------------------------------------------------------------------------
# Loss, learning, adaptive stop
# --------------------------------------------------------------------------------------------
def test_loss_has_a_term_per_iteration_and_a_quality_target():
    p, s = random_inputs(seed=3)
    m = head(p, refine_num=3).eval()
    r = m(p, s)
    future = p.trajectories[:, :, 1] + 0.4
    out = m.loss(r, future)
    assert {"total", "reg", "cls", "quality", "iter0", "iter1", "iter2"} <= set(out)
    want = out["reg"] + out["cls"] + 0.01 * out["quality"]
    assert torch.allclose(out["total"], want)
    mean_iters = sum(out[f"iter{k}"] for k in range(3)) / 3
    assert torch.allclose(mean_iters, out["reg"] + out["cls"])
    with pytest.raises(ValueError, match=r"SmartRefine.loss\(refined\)"):
        m.loss(Refined(r.trajectories, r.scales, r.logits, r.scores, p), future)
    with pytest.raises(ValueError, match=r"SmartRefine.loss\(future\).*\[2, 4, 8, 2\]"):
        m.loss(r, future[:, :, :3])


def test_adaptive_stop_keeps_each_targets_last_good_iteration():
    p, s = random_inputs(B=2, N=4, seed=10)
    m = head(p, refine_num=4, stop_threshold=1.0).eval()  # only "getting worse" stops
    with torch.no_grad():
        m.config.stop_threshold = None
        fixed = m(p, s)
        m.config.stop_threshold = 1.0
        adaptive = m(p, s)
    k = adaptive.iterations
    assert (k >= 0).all() and (k <= 4).all() and bool((k < 4).any())
    for bi in range(2):
        for ni in range(4):
            kk = int(k[bi, ni])
            src = p if kk == 0 else fixed.stages[kk - 1]
            assert torch.allclose(adaptive.trajectories[bi, ni], src.trajectories[bi, ni],
                                  atol=1e-12)
            assert torch.allclose(adaptive.scores[bi, ni], src.scores[bi, ni], atol=1e-12)
    with torch.no_grad():  # threshold 0: every input is already good enough
        m.config.stop_threshold = 0.0
        none = m(p, s)
        assert (none.iterations == 0).all()
        assert torch.allclose(none.trajectories, p.trajectories, atol=1e-12, rtol=0)
        assert (m.train()(p, s).iterations == 4).all()  # training always runs refine_num


# --------------------------------------------------------------------------------------------
# Config
# --------------------------------------------------------------------------------------------
def test_config_json_round_trip_and_errors(tmp_path):
    cfg = SmartRefineConfig(64, 6, 30, stop_threshold=0.9, max_context_points=64)
    path = tmp_path / "c.json"
    path.write_text(cfg.to_json())
    assert SmartRefineConfig.load(path) == cfg
    assert cfg.segment_ends() == [14, 29]
    assert SmartRefineConfig(64, 6, 30, seg_num=5).segment_ends() == [5, 11, 17, 23, 29]
    with pytest.raises(ValueError, match=r"unknown SmartRefineConfig fields \['tube_radius'\]"):
        SmartRefineConfig.from_dict({**cfg.to_dict(), "tube_radius": 3})
    missing = r"missing required SmartRefineConfig fields \['horizon'\]"
    with pytest.raises(ValueError, match=missing):
        SmartRefineConfig.from_dict({"feature_dim": 4, "num_modes": 2})
    path.write_text(json.dumps([1]))
    with pytest.raises(ValueError, match="expected a JSON object"):
        SmartRefineConfig.load(path)
    for fld, value in (("refine_num", 0), ("seg_num", 31), ("r_lo", -1.0), ("r_hi", 1.0),
                       ("d_model", 30), ("radius_decay", 2.0), ("cls_temperature", 0.0),
                       ("quality_weight", float("nan")), ("stop_threshold", 1.5),
                       ("max_context_points", 0), ("identity_init", 1), ("dropout", 1.0)):
        with pytest.raises(ValueError, match=f"SmartRefineConfig.{fld}: expected"):
            SmartRefineConfig(64, 6, 30, **{fld: value})
    with pytest.raises(TypeError, match="expected a SmartRefineConfig"):
        SmartRefine({"feature_dim": 64})


def test_bad_input_errors_name_the_field():
    p, s = random_inputs(seed=0, dtype=torch.float32)
    m = SmartRefine(SmartRefineConfig(p.feature_dim, p.num_modes, p.horizon, d_model=16,
                                      num_heads=2))
    with pytest.raises(ValueError, match=r"Proposals.scores.*\[2,4,3\]"):
        m(p.replace(scores=p.scores[..., :2]), s)
    with pytest.raises(ValueError, match=r"Proposals.features.*expected 16"):
        m(p.replace(features=torch.zeros(2, 4, 3, 8)), s)
    with pytest.raises(ValueError, match=r"Proposals.trajectories.shape\[3\] \(F\).*expected 8"):
        m(p.replace(trajectories=p.trajectories[:, :, :, :5]), s)
    with pytest.raises(ValueError, match=r"logits"):
        m(p.replace(scores=torch.randn(2, 4, 3)), s)
    bad = p.trajectories.clone()
    bad[1, 2, 0, 3, 1] = float("nan")
    with pytest.raises(ValueError, match=r"Proposals.trajectories.*NaN.*\(1, 2, 0, 3, 1\)"):
        m(p.replace(trajectories=bad), s)
    with pytest.raises(ValueError, match=r"SceneContext.points"):
        m(p, SceneContext(s.points[:1], s.point_types[:1], s.point_mask[:1]))
    with pytest.raises(ValueError, match=r"point_types"):
        m(p, SceneContext(s.points, s.point_types + 100, s.point_mask))
