"""Proposals / SceneContext: padding from per-scene tensors, validation messages, devices."""

import pytest
import torch

from trnet import Proposals, SceneContext


def scene_tensors(n, M=3, F=4, D=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    return (torch.randn(n, M, F, 2, generator=g), torch.softmax(torch.randn(n, M, generator=g), -1),
            torch.randn(n, M, D, generator=g), torch.randn(n, 2, generator=g),
            torch.randn(n, generator=g))


def test_from_list_pads_and_masks():
    a, b = scene_tensors(2, seed=1), scene_tensors(4, seed=2)
    tm = [torch.tensor([True, False]), torch.tensor([False, True, True, False])]
    p = Proposals.from_list(*zip(a, b), target_mask=tm).validate()
    assert p.trajectories.shape == (2, 4, 3, 4, 2)
    assert p.agent_mask.tolist() == [[True, True, False, False], [True] * 4]
    assert p.target_mask.tolist() == [[True, False, False, False], [False, True, True, False]]
    assert torch.equal(p.trajectories[0, :2], a[0]) and torch.equal(p.features[1], b[2])
    assert torch.allclose(p.scores[0, 2:].sum(-1), torch.ones(2))  # padding is a valid value


def test_scene_context_from_list_and_empty():
    s = SceneContext.from_list([torch.randn(3, 2), torch.randn(0, 2)],
                               [torch.tensor([1, 2, 3]), torch.zeros(0, dtype=torch.long)])
    assert s.points.shape == (2, 3, 2) and s.point_mask.tolist() == [[True] * 3, [False] * 3]
    s.validate(2, 9)
    e = SceneContext.empty(3).validate(3)
    assert e.points.shape == (3, 0, 2)


def test_defaults_and_to():
    p = Proposals(*scene_tensors(3)[:0], *[t[None] for t in scene_tensors(3)])
    assert p.agent_mask.all() and torch.equal(p.target_mask, p.agent_mask)
    q = p.to("cpu")
    assert torch.equal(q.trajectories, p.trajectories)
    assert p.num_modes == 3 and p.horizon == 4 and p.feature_dim == 5


@pytest.mark.parametrize("change,pattern", [
    (dict(scores=torch.full((1, 3, 3), 0.5)), r"Proposals.scores: expected rows summing to 1"),
    (dict(scores=torch.full((1, 3, 3), -1.0)), r"probabilities in \[0, 1\].*softmax"),
    (dict(origins=torch.zeros(1, 3, 3)), r"Proposals.origins: expected shape \[1,3,2\], got "
                                         r"shape \[1, 3, 3\]"),
    (dict(headings=torch.zeros(1, 4)), r"Proposals.headings: expected shape \[1,3\]"),
    (dict(agent_mask=torch.ones(1, 3)), r"Proposals.agent_mask: expected a bool tensor"),
    (dict(target_mask=torch.tensor([[True, True, True]]),
          agent_mask=torch.tensor([[True, True, False]])), r"target_mask.*subset"),
    (dict(features=torch.full((1, 3, 3, 5), float("inf"))), r"Proposals.features.*NaN/inf"),
])
def test_validate_names_field_expected_and_actual(change, pattern):
    p = Proposals(*[t[None] for t in scene_tensors(3)])
    with pytest.raises(ValueError, match=pattern):
        p.replace(**change).validate()


def test_padded_garbage_is_allowed():
    t = [x[None].clone() for x in scene_tensors(3)]
    t[0][0, 2] = float("nan")
    t[1][0, 2] = 7.0
    Proposals(*t, agent_mask=torch.tensor([[True, True, False]])).validate()
