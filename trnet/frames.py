"""The frame convention: each target refines in its own frame (origin at its current position,
+x along its heading). ``local = (p - origin) @ R`` and ``p = local @ R.mT + origin``. Also
importable from :mod:`trnet.model`."""

from __future__ import annotations

import torch
from torch import Tensor


def rotation(headings: Tensor) -> Tensor:
    """``[...]`` radians -> ``[...,2,2]`` matrix whose columns are the agent's axes (forward,
    left). ``local = (p - origin) @ R`` and ``p = local @ R.mT + origin``."""
    c, s = headings.cos(), headings.sin()
    return torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)


def to_local(p: Tensor, origin: Tensor, rot: Tensor) -> Tensor:
    """``p [T,...,2]`` scene frame -> target frame, with ``origin [T,2]``, ``rot [T,2,2]``."""
    extra = p.dim() - 2
    o = origin.reshape(origin.shape[0], *([1] * extra), 2)
    return torch.einsum("t...i,tij->t...j", p - o, rot)


def to_scene(p: Tensor, origin: Tensor, rot: Tensor) -> Tensor:
    extra = p.dim() - 2
    o = origin.reshape(origin.shape[0], *([1] * extra), 2)
    return torch.einsum("t...j,tij->t...i", p, rot) + o
