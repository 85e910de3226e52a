"""Random inputs for the core tests."""

import math

import torch

from trnet import Proposals, SceneContext


def random_inputs(B=2, N=4, M=3, F=8, D=16, L=40, seed=0, dtype=torch.float64, spread=12.0):
    g = torch.Generator().manual_seed(seed)
    origins = torch.randn(B, N, 2, generator=g, dtype=dtype) * spread
    headings = (torch.rand(B, N, generator=g, dtype=dtype) * 2 - 1) * math.pi
    step = torch.randn(B, N, M, F, 2, generator=g, dtype=dtype) * 0.4
    step[..., 0] += 1.0
    local = step.cumsum(3)
    c, s = headings.cos()[..., None, None], headings.sin()[..., None, None]
    traj = torch.stack([c * local[..., 0] - s * local[..., 1],
                        s * local[..., 0] + c * local[..., 1]], -1) + origins[:, :, None, None]
    scores = torch.softmax(torch.randn(B, N, M, generator=g, dtype=dtype) * 2, -1)
    feats = torch.randn(B, N, M, D, generator=g, dtype=dtype)
    p = Proposals(traj, scores, feats, origins, headings)
    pts = torch.randn(B, L, 2, generator=g, dtype=dtype) * spread * 1.5
    types = torch.randint(0, 5, (B, L), generator=g)
    scene = SceneContext(pts, types, torch.ones(B, L, dtype=torch.bool))
    return p, scene


def rigid(x, angle, shift):
    """Rotate ``x [...,2]`` by ``angle`` and add ``shift [2]``."""
    c, s = math.cos(angle), math.sin(angle)
    R = torch.tensor([[c, -s], [s, c]], dtype=x.dtype)
    return x @ R.T + shift.to(x.dtype)


def perturb(model, seed=0, scale=0.05):
    """Stand in for training: add noise to every parameter (a fresh ``identity_init`` head is
    exactly the identity, so property tests that need a head that moves things use this)."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.parameters():
            p.add_(torch.randn(p.shape, generator=g, dtype=p.dtype) * scale)
    return model
