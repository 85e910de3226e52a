"""HiVT's own training loss (official ``training_step``), without touching the input.

For each agent the winner-takes-all mode is the one with the smallest summed L2 error over its
observed future steps; the loss is the Laplace negative log-likelihood of that mode's
trajectory, plus a cross-entropy between ``pi`` and the soft target
``softmax(-error / steps)`` over the modes.
"""

from __future__ import annotations

from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor

from trnet.adapters.hivt.graph import rotation_matrices
from trnet.adapters.hivt.inputs import get_field


def laplace_nll(pred: Tensor, target: Tensor, eps: float = 1e-6) -> Tensor:
    """Mean Laplace NLL of ``target`` ``[...,2]`` under ``pred`` ``[...,4]`` (loc, scale).

    The scale is clamped at ``eps`` in the forward pass only (the gradient passes straight
    through), as in the official loss."""
    loc, scale = pred.chunk(2, dim=-1)
    scale = scale + (scale.clamp(min=eps) - scale).detach()
    return (torch.log(2 * scale) + (target - loc).abs() / scale).mean()


def soft_target_cross_entropy(logits: Tensor, target: Tensor) -> Tensor:
    """Mean over rows of ``sum(-target * log_softmax(logits))``."""
    return (-target * F.log_softmax(logits, dim=-1)).sum(-1).mean()


def hivt_loss(y_hat: Tensor, pi: Tensor, y_local: Tensor, reg_mask: Tensor) -> dict[str, Tensor]:
    """``y_hat`` ``[M,N,H,4]``, ``pi`` ``[N,M]``, ``y_local`` ``[N,H,2]`` (each agent's future in
    its own frame, relative to its current position), ``reg_mask`` ``[N,H]`` bool.

    Returns ``{"reg", "cls", "total"}``; zeros (with gradient) when no step is observed; and
    ``"reg_items"``, ``"cls_items"``: how many entries each mean is over (observed steps times
    2 coordinates; agents with an observed step), so that data-parallel ranks can rebuild the
    whole batch's means (:func:`trnet.train.global_mean`)."""
    valid_steps = reg_mask.sum(-1)
    cls_mask = valid_steps > 0
    counts = {"reg_items": valid_steps.sum() * 2.0, "cls_items": cls_mask.sum() * 1.0}
    if not bool(cls_mask.any()):
        zero = y_hat.sum() * 0 + pi.sum() * 0
        return {"reg": zero, "cls": zero, "total": zero, **counts}
    err = (torch.linalg.vector_norm(y_hat[..., :2] - y_local, dim=-1) * reg_mask).sum(-1)  # [M,N]
    best = err.argmin(dim=0)
    y_best = y_hat[best, torch.arange(y_hat.shape[1], device=y_hat.device)]
    reg = laplace_nll(y_best[reg_mask], y_local[reg_mask])
    soft = F.softmax(-err[:, cls_mask] / valid_steps[cls_mask], dim=0).t().detach()
    cls = soft_target_cross_entropy(pi[cls_mask], soft)
    return {"reg": reg, "cls": cls, "total": reg + cls, **counts}


def hivt_training_loss(data: Any, y_hat: Tensor, pi: Tensor, historical_steps: int = 20,
                       rotate_frames: bool = True) -> dict[str, Tensor]:
    """:func:`hivt_loss` from the input fields ``y``, ``padding_mask`` and ``rotate_angles``
    (``y`` is rotated into each agent's frame on a copy; ``data`` is left as it is)."""
    y = get_field(data, "y")
    if y is None:
        raise ValueError("hivt_training_loss: the input has no 'y' (ground-truth future)")
    reg_mask = ~get_field(data, "padding_mask")[:, historical_steps:]
    if rotate_frames:
        y = torch.bmm(y, rotation_matrices(get_field(data, "rotate_angles")))
    return hivt_loss(y_hat, pi, y, reg_mask)
