"""PGP's training losses, as in the official ``configs/pgp_gatx2_lvm_traversal.yml``:

    total = 1.0 * min_ade_k(k=10) + 0.5 * pi_bc

* ``min_ade_k``: the average displacement error of the best of the ``k`` top-ranked *clustered*
  trajectories (``traj`` ``[B,K,T,2]``, ranked by ``probs``), averaged over the samples. The
  modes are cluster means of the decoder's samples, so the gradient reaches every sample of the
  winning cluster (the cluster assignment itself is not differentiated).
* ``pi_bc``: behaviour cloning of the traversal policy: the negative log-likelihood, under
  ``pi`` ``[B,N,E]`` (log-probabilities over each node's outgoing edges), of the edges the ground
  truth future visits (``evf_gt`` ``[B,N,E]``, 1 on each visited edge, including the terminal edge
  of the last node), summed over the visited edges and averaged over the samples.

The ground-truth layout is the input builder's (:func:`.inputs.collate_pgp`): ``traj`` ``[B,T,2]``
in each agent's frame, ``traj_valid`` ``[B,T]`` and ``evf_gt``. Only samples with a complete
future have a ground-truth traversal, so :func:`pgp_loss` uses the rows whose future is fully
valid (and that ``rows`` selects) and reports how many it used and left out.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

MIN_ADE_WEIGHT = 1.0   # official loss_weights[0]
PI_BC_WEIGHT = 0.5     # official loss_weights[1]
MIN_ADE_K = 10         # official loss_args[0].k


def min_ade_k(traj: Tensor, probs: Tensor, gt: Tensor, k: int = MIN_ADE_K,
              valid: Tensor | None = None) -> Tensor:
    """Per-sample minimum ADE over the ``k`` highest-``probs`` modes.

    Args:
        traj: ``[B,K,T,2]`` mode trajectories; probs: ``[B,K]`` their ranking scores.
        gt: ``[B,T,2]`` ground truth; valid: optional ``[B,T]`` bool, the observed steps (the
            ADE averages over them; every row needs at least one).
    Returns:
        ``[B]`` errors (metres).
    """
    if traj.dim() != 4 or traj.shape[-1] != 2:
        raise ValueError(f"min_ade_k(traj): expected shape [B,K,T,2], got {list(traj.shape)}")
    B, K, T, _ = traj.shape
    if probs.shape != (B, K):
        raise ValueError(f"min_ade_k(probs): expected shape {[B, K]}, got {list(probs.shape)}")
    if gt.shape != (B, T, 2):
        raise ValueError(f"min_ade_k(gt): expected shape {[B, T, 2]}, got {list(gt.shape)}")
    if k < 1:
        raise ValueError(f"min_ade_k(k): expected >= 1, got {k}")
    w = (torch.ones(B, T, dtype=traj.dtype, device=traj.device) if valid is None
         else valid.to(traj.dtype))
    if w.shape != (B, T):
        raise ValueError(f"min_ade_k(valid): expected shape {[B, T]}, got {list(w.shape)}")
    n_valid = w.sum(-1)
    if bool((n_valid == 0).any()):
        raise ValueError(f"min_ade_k(valid): expected at least one valid step per row, got "
                         f"{int((n_valid == 0).sum())} rows without one")
    top = torch.topk(probs, min(k, K), dim=1).indices                      # [B,k]
    chosen = traj.gather(1, top[:, :, None, None].expand(-1, -1, T, 2))    # [B,k,T,2]
    dist = (chosen - gt.unsqueeze(1)).pow(2).sum(-1).sqrt()               # [B,k,T]
    ade = (dist * w.unsqueeze(1)).sum(-1) / n_valid.unsqueeze(1)
    return ade.min(dim=1).values


def pi_bc(pi: Tensor, evf_gt: Tensor) -> Tensor:
    """Per-sample negative log-likelihood of the visited edges, ``[B]``.

    Args:
        pi: ``[B,N,E]`` log-probabilities over each node's edges (``-inf`` where an edge does not
            exist); evf_gt: ``[B,N,E]`` 1 where the ground truth traverses the edge.
    """
    if pi.dim() != 3 or pi.shape != evf_gt.shape:
        raise ValueError(f"pi_bc: expected pi and evf_gt of one shape [B,N,E], got "
                         f"{list(pi.shape)} and {list(evf_gt.shape)}")
    visited = evf_gt > 0.5
    if bool((visited & torch.isneginf(pi)).any()):
        b, n, e = (int(i) for i in (visited & torch.isneginf(pi)).nonzero()[0])
        raise ValueError(f"pi_bc(evf_gt): the ground truth visits edge {e} of node {n} in row "
                         f"{b}, which the policy says does not exist (pi = -inf)")
    return -torch.where(visited, pi, torch.zeros_like(pi)).sum(dim=(1, 2))


@dataclass(frozen=True)
class PGPLoss:
    """``min_ade_weight * min_ade_k + pi_bc_weight * pi_bc`` (official: 1.0, 0.5, k = 10)."""

    k: int = MIN_ADE_K
    min_ade_weight: float = MIN_ADE_WEIGHT
    pi_bc_weight: float = PI_BC_WEIGHT

    def __call__(self, outputs: dict, ground_truth: dict, rows: Tensor | None = None) -> dict:
        return pgp_loss(outputs, ground_truth, rows, self)


def pgp_loss(outputs: dict, ground_truth: dict, rows: Tensor | None = None,
             config: PGPLoss | None = None) -> dict:
    """PGP's training loss on the rows with a complete future.

    Args:
        outputs: the model's ``traj`` ``[B,K,T,2]``, ``probs`` ``[B,K]`` and ``pi`` ``[B,N,E]``.
        ground_truth: ``traj`` ``[B,T,2]``, ``evf_gt`` ``[B,N,E]`` and optionally
            ``traj_valid`` ``[B,T]`` (default: all valid).
        rows: optional ``[B]`` bool, the rows to train on (e.g. the targets).
    Returns:
        ``total``, ``min_ade_k``, ``pi_bc`` (means over the used rows; zeros that keep the graph
        when no row is usable), and ``rows_used`` / ``rows_incomplete`` (counts, as tensors).
    """
    cfg = config or PGPLoss()
    for key in ("traj", "probs", "pi"):
        if key not in outputs:
            raise ValueError(f"pgp_loss(outputs): expected key {key!r}, got {sorted(outputs)}")
    for key in ("traj", "evf_gt"):
        if key not in ground_truth:
            raise ValueError(f"pgp_loss(ground_truth): expected key {key!r}, got "
                             f"{sorted(ground_truth)}")
    traj, probs, pi = outputs["traj"], outputs["probs"], outputs["pi"]
    gt = ground_truth["traj"].to(traj.device, traj.dtype)
    evf = ground_truth["evf_gt"].to(pi.device)
    B = traj.shape[0]
    valid = ground_truth.get("traj_valid")
    complete = (torch.ones(B, dtype=torch.bool, device=traj.device) if valid is None
                else valid.to(traj.device).bool().all(-1))
    use = complete if rows is None else complete & rows.to(traj.device).bool()
    considered = B if rows is None else int(rows.bool().sum())
    n = int(use.sum())
    if n == 0:
        zero = traj.sum() * 0.0 + pi.masked_fill(torch.isneginf(pi), 0).sum() * 0.0
        ade = bc = zero
    else:
        ade = min_ade_k(traj[use], probs[use].to(traj.dtype), gt[use], cfg.k).mean()
        bc = pi_bc(pi[use], evf[use]).mean()
    total = cfg.min_ade_weight * ade + cfg.pi_bc_weight * bc
    return {"total": total, "min_ade_k": ade, "pi_bc": bc,
            "rows_used": torch.tensor(n, device=traj.device),
            "rows_incomplete": torch.tensor(considered - n, device=traj.device)}
