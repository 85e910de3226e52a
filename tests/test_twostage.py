"""TRNet.wrap / TwoStage: adapters, freezing, end-to-end training, config inference."""

import pytest
import torch
from torch import nn

from trnet import (
    CallableAdapter,
    HookAdapter,
    Proposals,
    SceneContext,
    TRNet,
    TRNetConfig,
    TwoStage,
)

M, F, D = 3, 6, 8


class ToyPredictor(nn.Module):
    """history [B,N,2] -> M straight-line modes; features from an inner 'decoder' module."""

    def __init__(self):
        super().__init__()
        self.decoder = nn.Sequential(nn.Linear(2, M * D), nn.Dropout(0.5))
        self.head = nn.Linear(D, F * 2)
        self.score = nn.Linear(D, 1)

    def forward(self, batch):
        x = batch["velocity"]  # [B,N,2]
        feats = self.decoder(x).unflatten(-1, (M, D))  # [B,N,M,D]
        traj = self.head(feats).unflatten(-1, (F, 2)).cumsum(-2) + batch["origin"][:, :, None, None]
        return traj, self.score(feats).squeeze(-1).softmax(-1), feats


def toy_batch(B=2, N=3, seed=0):
    g = torch.Generator().manual_seed(seed)
    return {"velocity": torch.randn(B, N, 2, generator=g),
            "origin": torch.randn(B, N, 2, generator=g) * 5,
            "future": torch.randn(B, N, F, 2, generator=g)}


def toy_adapter(predictor, batch):
    traj, scores, feats = predictor(batch)
    v = batch["velocity"]
    p = Proposals(traj, scores, feats, batch["origin"], torch.atan2(v[..., 1], v[..., 0]))
    if predictor.training:  # report a first-stage loss for end-to-end training
        err = (traj - batch["future"][:, :, None]).norm(dim=-1).mean(-1).min(-1).values.mean()
        p = p.replace(first_stage_loss=err)
    return p, SceneContext.empty(traj.shape[0])


def toy_targets(batch):
    return batch["future"], torch.ones(batch["future"].shape[:-1], dtype=torch.bool)


def cfg():
    return TRNetConfig(feature_dim=D, num_modes=M, horizon=F, d_model=16, num_heads=2)


def test_frozen_predictor_gets_no_gradient_and_stays_in_eval():
    model = TRNet.wrap(ToyPredictor(), adapter=CallableAdapter(toy_adapter, toy_targets),
                       config=cfg())
    assert isinstance(model, TwoStage) and model.frozen
    model.train()
    assert model.trnet.training and not model.predictor.training  # dropout stays off
    batch = toy_batch()
    out1, out2 = model(batch), model(batch)
    assert torch.equal(out1.proposals.trajectories, out2.proposals.trajectories)
    loss = model.loss(out1, batch)
    assert "first_stage" not in loss
    loss["total"].backward()
    assert all(p.grad is None and not p.requires_grad for p in model.predictor.parameters())
    assert any(p.grad is not None for p in model.trnet.parameters())
    names = {id(p) for p in model.trainable_parameters()}
    assert names == {id(p) for p in model.trnet.parameters()}


def test_end_to_end_trains_the_predictor_and_adds_its_loss():
    model = TRNet.wrap(ToyPredictor(), adapter=CallableAdapter(toy_adapter, toy_targets),
                       config=cfg(), freeze=False)
    model.train()
    assert model.predictor.training
    batch = toy_batch()
    out = model(batch)
    loss = model.loss(out, batch)
    head_only = model.trnet.loss(out, *toy_targets(batch))["total"]
    assert torch.allclose(loss["total"], head_only + loss["first_stage"])
    loss["total"].backward()
    assert all(p.grad is not None for p in model.predictor.head.parameters())
    n_all = sum(1 for _ in model.parameters())
    assert sum(1 for _ in model.trainable_parameters()) == n_all


def test_unwrap_restores_requires_grad():
    pred = ToyPredictor()
    pred.score.weight.requires_grad_(False)
    model = TRNet.wrap(pred, adapter=toy_adapter, config=cfg())
    back = model.unwrap()
    assert back is pred
    assert pred.head.weight.requires_grad and not pred.score.weight.requires_grad


def test_hook_adapter_captures_named_submodule_and_removes_hook():
    pred = ToyPredictor()

    def build(batch, output, captured):
        traj, scores, _ = output
        feats = captured.unflatten(-1, (M, D))
        return Proposals(traj, scores, feats, batch["origin"],
                         torch.zeros(traj.shape[:2])), SceneContext.empty(traj.shape[0])

    adapter = HookAdapter("decoder.0", build)
    model = TRNet.wrap(pred, adapter=adapter, config=cfg())
    batch = toy_batch()
    out = model(batch)
    with torch.no_grad():
        want = pred.decoder[0](batch["velocity"]).unflatten(-1, (M, D))
    assert torch.allclose(out.proposals.features, want)
    assert not pred.decoder[0]._forward_hooks
    with pytest.raises(ValueError, match="decoder.9"):
        HookAdapter("decoder.9", build)(pred, batch)


def test_config_inference():
    pred = ToyPredictor()
    with pytest.raises(ValueError, match="feature_dim"):
        TRNet.wrap(pred, adapter=toy_adapter)
    model = TRNet.wrap(pred, adapter=toy_adapter, example_batch=toy_batch())
    c = model.trnet.config
    assert (c.feature_dim, c.num_modes, c.horizon) == (D, M, F)


def test_unknown_predictor_without_adapter_is_a_clear_error():
    with pytest.raises(ValueError, match="no bundled adapter recognises a ToyPredictor"):
        TRNet.wrap(ToyPredictor(), config=cfg())


def test_adapter_must_return_proposals_and_scene():
    model = TRNet.wrap(ToyPredictor(), adapter=lambda p, b: p(b), config=cfg())
    with pytest.raises(TypeError, match=r"\(Proposals, SceneContext\)"):
        model(toy_batch())


def test_twostage_from_pretrained_round_trip(tmp_path):
    model = TRNet.wrap(ToyPredictor(), adapter=toy_adapter, config=cfg()).eval()
    model.save_pretrained(tmp_path)
    again = TwoStage.from_pretrained(tmp_path, model.predictor, adapter=toy_adapter).eval()
    batch = toy_batch()
    assert torch.equal(model(batch).trajectories, again(batch).trajectories)


def test_loss_on_a_batch_without_targets_says_to_pass_targets():
    # the README's plain-function adapter: fine for inference, but the loss needs the truth
    model = TRNet.wrap(ToyPredictor(), adapter=toy_adapter, config=cfg())
    batch = toy_batch()
    out = model(batch)
    with pytest.raises(ValueError, match=r"TwoStage.loss\(refined, batch\): .*"
                       r"CallableAdapter\(fn, targets=targets\).*future \[B,N,F,2\], "
                       r"future_mask \[B,N,F\]"):
        model.loss(out, batch)
    with pytest.raises(ValueError, match="got neither"):
        model.loss(out)
    model.loss(out, future=batch["future"])  # the truth given directly needs no targets


def test_evaluate_without_targets_says_to_pass_targets_before_running():
    from trnet import evaluate

    calls = []

    def counting_adapter(predictor, batch):
        calls.append(1)
        return toy_adapter(predictor, batch)

    model = TRNet.wrap(ToyPredictor(), adapter=counting_adapter, config=cfg())
    with pytest.raises(ValueError, match=r"trnet.evaluate: expected an adapter with "
                       r"targets\(batch\).*CallableAdapter\(fn, targets=targets\)"):
        evaluate(model, [toy_batch(), toy_batch(seed=1)])
    assert not calls  # refused before any batch ran

    hook = HookAdapter("decoder.0", lambda b, o, c: toy_adapter(ToyPredictor(), b))
    model = TRNet.wrap(ToyPredictor(), adapter=hook, config=cfg())
    with pytest.raises(ValueError, match=r"HookAdapter\(\.\.\., targets=targets\)"):
        evaluate(model, [toy_batch()])

    class Mine:
        def __call__(self, predictor, batch):
            return toy_adapter(predictor, batch)

    model = TRNet.wrap(ToyPredictor(), adapter=Mine(), config=cfg())
    with pytest.raises(ValueError, match=r"give Mine a targets\(batch\) method"):
        evaluate(model, [toy_batch()])

    model = TRNet.wrap(ToyPredictor(), adapter=CallableAdapter(toy_adapter, toy_targets),
                       config=cfg())
    r = evaluate(model, [toy_batch(), toy_batch(seed=1)])
    assert r["num_samples"] == 12
