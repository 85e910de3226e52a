"""K-means and Ward ranking with the semantics of PGP's clustering, in torch (plus numpy for the
random initialisation).

The official decoder clusters every sample's ``S`` trajectories (down-sampled to every third step)
with ``sklearn.cluster.KMeans(n_clusters=K, n_init=1, max_iter=100, init="random")`` and ranks the
clusters by repeatedly merging the pair with the smallest Ward distance. This module reproduces
that procedure step by step:

* **Initialisation.** scikit-learn centres the data (``X - X.mean(0)``) and picks ``K`` distinct
  samples as the initial centres. With ``init="choice"`` (scikit-learn >= 1.3) they are
  ``random_state.choice(S, K, replace=False, p=w / w.sum())`` with float32 unit weights ``w``;
  with ``init="permutation"`` (scikit-learn < 1.3, PGP's era) ``random_state.permutation(S)[:K]``.
  The same numpy call is made here on the same ``numpy.random.RandomState``, so **the initial
  centres are identical to scikit-learn's** for the same random state.
* **Lloyd iterations.** Labels are the arg-min over ``||c||^2 - 2 x.c`` (first index on ties),
  centres the label means (``sum * (1/count)``); an empty cluster is re-seeded with the point
  farthest from its centre; the loop stops on identical labels (strict convergence), on a total
  squared centre shift ``<= tol * mean(var(X, 0))``, or after ``max_iter`` iterations; without
  strict convergence a final assignment step makes the labels match the centres. This is
  scikit-learn's ``_kmeans_single_lloyd``.
* **Not bit-identical:** the float32 sums run in a different order than scikit-learn's OpenMP
  chunks and BLAS calls, so a sample lying within float rounding of a Voronoi boundary can land in
  the other cluster, which can then change later iterations. The parity record (``docs/pgp.md``)
  reports how often labels agree with scikit-learn in practice.

Which random state is used: ``random_state=None`` draws from numpy's global ``RandomState``
(``numpy.random.mtrand._rand``), exactly like scikit-learn's ``random_state=None``; an ``int``
creates ``RandomState(seed)`` once per call; a ``RandomState`` is used as given. The ``B`` problems
of a batch draw from it one after another, in batch order, as the official code does when its
clusterings run in one process. (With real ``ray`` the official clusterings run in worker
processes whose numpy state the caller cannot seed.)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


def as_random_state(random_state: np.random.RandomState | int | None) -> np.random.RandomState:
    if random_state is None:
        return np.random.mtrand._rand
    if isinstance(random_state, np.random.RandomState):
        return random_state
    if isinstance(random_state, (int, np.integer)):
        return np.random.RandomState(int(random_state))
    raise TypeError(f"random_state: expected None, an int or a numpy RandomState, got "
                    f"{type(random_state).__name__}")


def initial_indices(n: int, k: int, rs: np.random.RandomState, init: str = "choice") -> np.ndarray:
    """The ``k`` distinct sample indices scikit-learn's ``init="random"`` picks."""
    if k > n:
        raise ValueError(f"kmeans: expected at most {n} clusters for {n} samples, got {k}")
    if init == "choice":
        w = np.ones(n, dtype=np.float32)
        return rs.choice(n, size=k, replace=False, p=w / w.sum())
    if init == "permutation":
        return rs.permutation(n)[:k]
    raise ValueError(f"kmeans init: expected 'choice' or 'permutation', got {init!r}")


@dataclass
class KMeansResult:
    """``labels`` ``[B,S]`` long, ``centers`` ``[B,K,D]`` (in the input frame), ``n_iter`` ``[B]``,
    ``strict`` ``[B]`` bool (labels stopped changing)."""

    labels: Tensor
    centers: Tensor
    n_iter: Tensor
    strict: Tensor


def _assign(x: Tensor, c: Tensor) -> Tensor:
    """``x`` ``[B,S,D]``, ``c`` ``[B,K,D]`` -> arg-min over ``||c||^2 - 2 x.c`` ``[B,S]``."""
    d = (c * c).sum(-1).unsqueeze(1) - 2.0 * torch.bmm(x, c.transpose(1, 2))
    return d.argmin(-1)


def _sums(x: Tensor, labels: Tensor, k: int) -> tuple[Tensor, Tensor]:
    B, _, D = x.shape
    sums = x.new_zeros(B, k, D).scatter_add_(1, labels.unsqueeze(-1).expand(-1, -1, D), x)
    counts = x.new_zeros(B, k).scatter_add_(1, labels, torch.ones_like(labels, dtype=x.dtype))
    return sums, counts


def _relocate_empty(x: Tensor, c_old: Tensor, labels: Tensor, sums: Tensor,
                    counts: Tensor) -> None:
    """Re-seed empty clusters in place with the points farthest from their centres."""
    for b in torch.nonzero((counts == 0).any(1)).flatten().tolist():
        empty = torch.nonzero(counts[b] == 0).flatten()
        dist = ((x[b] - c_old[b][labels[b]]) ** 2).sum(-1)
        if float(dist.max()) == 0.0:
            continue  # fewer distinct points than clusters: nothing to move
        far = torch.topk(dist, int(empty.numel())).indices
        for j, i in zip(empty.tolist(), far.tolist()):
            old = int(labels[b, i])
            sums[b, old] -= x[b, i]
            sums[b, j] = x[b, i]
            counts[b, j] = 1.0
            counts[b, old] -= 1.0


def _average(sums: Tensor, counts: Tensor) -> Tensor:
    centers = sums * (1.0 / counts.clamp_min(1e-30)).unsqueeze(-1)
    empty = counts == 0
    if bool(empty.any()):  # scikit-learn parks an empty cluster on the largest one
        biggest = centers.gather(1, counts.argmax(1).view(-1, 1, 1).expand(-1, 1, sums.shape[-1]))
        centers = torch.where(empty.unsqueeze(-1), biggest.expand_as(centers), centers)
    return centers


def kmeans(x: Tensor, k: int, *, max_iter: int = 100, tol: float = 1e-4, init: str = "choice",
           random_state: np.random.RandomState | int | None = None) -> KMeansResult:
    """Batched k-means with scikit-learn's ``KMeans(n_init=1, init="random")`` semantics.

    Args:
        x: ``[B,S,D]`` float points; each of the ``B`` problems is clustered independently.
        k: number of clusters.
    """
    if x.dim() != 3:
        raise ValueError(f"kmeans(x): expected shape [B,S,D], got {list(x.shape)}")
    B, S, D = x.shape
    rs = as_random_state(random_state)
    # Centring and tolerance in numpy float32, the arithmetic scikit-learn uses (the batched
    # reductions over axis 1 add the rows in the same order as the per-problem ones over axis 0).
    x_np = x.detach().cpu().numpy()
    mean_np = x_np.mean(axis=1, keepdims=True)
    mean = torch.as_tensor(mean_np, device=x.device)
    xc = torch.as_tensor(x_np - mean_np, device=x.device)
    abs_tol = torch.as_tensor(np.var(x_np, axis=1).mean(-1) * tol, device=x.device)  # [B]
    seeds = np.stack([initial_indices(S, k, rs, init) for _ in range(B)])
    idx = torch.as_tensor(seeds, device=x.device, dtype=torch.long)
    centers = xc.gather(1, idx.unsqueeze(-1).expand(-1, -1, D)).clone()      # [B,K,D]

    labels = torch.full((B, S), -1, dtype=torch.long, device=x.device)
    active = torch.ones(B, dtype=torch.bool, device=x.device)
    strict = torch.zeros(B, dtype=torch.bool, device=x.device)
    n_iter = torch.zeros(B, dtype=torch.long, device=x.device)
    for _ in range(max_iter):
        if not bool(active.any()):
            break
        a = torch.nonzero(active).flatten()
        xa, ca = xc[a], centers[a]
        new_labels = _assign(xa, ca)
        sums, counts = _sums(xa, new_labels, k)
        _relocate_empty(xa, ca, new_labels, sums, counts)
        new_centers = _average(sums, counts)
        shift = ((new_centers - ca) ** 2).sum(-1).sqrt()
        shift_tot = (shift ** 2).sum(-1)
        same = (new_labels == labels[a]).all(-1)
        done = same | (shift_tot <= abs_tol[a])
        centers[a] = new_centers
        labels[a] = new_labels
        n_iter[a] += 1
        strict[a] = same
        active[a] = ~done
    unconverged_to_labels = torch.nonzero(~strict).flatten()
    if unconverged_to_labels.numel():
        u = unconverged_to_labels
        labels[u] = _assign(xc[u], centers[u])
    return KMeansResult(labels=labels, centers=centers + mean, n_iter=n_iter, strict=strict)


def ward_ranks(counts: np.ndarray, centers: np.ndarray) -> np.ndarray:
    """Rank ``K`` clusters by agglomerative Ward merging (PGP's ``rank_clusters``).

    At each step the pair with the smallest ``n1 n2 / (n1 + n2) * ||c1 - c2||`` is merged; the
    smaller of the two (the first on equal counts) gets the current rank, starting from ``K`` and
    ending with rank 1 for the last cluster standing.

    Args:
        counts: ``[K]`` cluster sizes.
        centers: ``[K,D]`` cluster centres (float32 as scikit-learn returns them; merged centres
            are stored back at that precision, as in the official code).
    Returns:
        ``[K]`` float64 ranks, a permutation of ``1..K``.
    """
    counts = np.asarray(counts, dtype=np.int64).copy()
    centers = np.array(centers, copy=True)
    ids = np.arange(len(counts))
    ranks = np.ones(len(counts))
    for rank in range(len(counts), 0, -1):
        c64 = centers.astype(np.float64)
        dist = np.sqrt(((c64[:, None, :] - c64[None, :, :]) ** 2).sum(-1))
        n1 = counts[None, :].astype(np.float64)
        n2 = counts[:, None].astype(np.float64)
        with np.errstate(invalid="ignore", divide="ignore"):
            w = n1 * n2 / (n1 + n2)
        d = w * dist + np.diag(np.full(len(counts), np.inf))
        c1, c2 = np.unravel_index(np.argmin(d), d.shape)
        small, big = (c1, c2) if counts[c1] <= counts[c2] else (c2, c1)
        ranks[ids[small]] = rank
        centers[big] = (counts[big] * centers[big] + counts[small] * centers[small]) / (
            counts[big] + counts[small])
        counts[big] += counts[small]
        ids = np.delete(ids, small)
        centers = np.delete(centers, small, axis=0)
        counts = np.delete(counts, small)
    return ranks
