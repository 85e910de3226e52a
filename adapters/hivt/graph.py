"""Message passing on edge lists in plain torch (what HiVT gets from torch_geometric).

An edge list ``edge_index`` ``[2,E]`` holds ``(source j, target i)`` pairs; a message flows from
``j`` into ``i``, attention normalises over each target's incoming edges, and messages are summed
per target.
"""

from __future__ import annotations

import torch
from torch import Tensor


def segment_softmax(scores: Tensor, index: Tensor, num_segments: int) -> Tensor:
    """Softmax of ``scores`` ``[E,H]`` over the edges that share ``index`` ``[E]`` (their target).

    Matches ``torch_geometric.utils.softmax``: the per-segment maximum is subtracted (without
    gradient) and the denominator gets ``1e-16``.
    """
    H = scores.shape[1]
    idx = index.unsqueeze(-1).expand(-1, H)
    seg_max = scores.new_full((num_segments, H), float("-inf"))
    seg_max = seg_max.scatter_reduce(0, idx, scores.detach(), reduce="amax", include_self=True)
    ex = (scores - seg_max.index_select(0, index)).exp()
    denom = scores.new_zeros((num_segments, H)).index_add_(0, index, ex)
    return ex / (denom.index_select(0, index) + 1e-16)


def scatter_sum(values: Tensor, index: Tensor, num_segments: int) -> Tensor:
    """Sum ``values`` ``[E,...]`` into ``[num_segments,...]`` by ``index`` ``[E]``."""
    out = values.new_zeros((num_segments, *values.shape[1:]))
    return out.index_add_(0, index, values)


def rotate(vectors: Tensor, rotate_mat: Tensor) -> Tensor:
    """Row vectors ``[E,2]`` times per-row matrices ``[E,2,2]`` (``v @ R``) -> ``[E,2]``.

    Written out (``v0 R[0,:] + v1 R[1,:]``): a batched 1x2 @ 2x2 matmul is slow on CPU."""
    return vectors[:, 0:1] * rotate_mat[:, 0] + vectors[:, 1:2] * rotate_mat[:, 1]


def rotation_matrices(angles: Tensor) -> Tensor:
    """``[N]`` angles -> ``[N,2,2]`` matrices ``[[cos, -sin], [sin, cos]]``.

    A row vector in the scene frame times this matrix gives it in the frame rotated by ``angle``
    (the agent's own frame, x forward).
    """
    c, s = torch.cos(angles), torch.sin(angles)
    return torch.stack((torch.stack((c, -s), -1), torch.stack((s, c), -1)), -2)


def pair_mask(valid: Tensor, edge_index: Tensor) -> Tensor:
    """``valid`` ``[N,...]`` bool -> ``[E,...]``: both endpoints of each edge valid."""
    return valid.index_select(0, edge_index[0]) & valid.index_select(0, edge_index[1])
