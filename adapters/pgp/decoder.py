"""PGP's latent-variable decoder (LVM) and the clustering of its samples into modes.

``hidden`` and ``op_traj`` have the official ``LVM`` parameter names and shapes. For each of the
``S`` aggregated encodings the decoder draws a latent ``z ~ N(0, I)`` (``torch.randn(B,S,lv_dim)``,
as the official code does), computes the hidden feature ``h = leaky_relu(hidden([enc, z]))``
``[B,S,hidden]`` and a trajectory ``op_traj(h)`` ``[B,S,T,2]``. The ``S`` trajectories are then
clustered into ``K`` modes by :class:`TrajectoryClusterer`, a parameter-free submodule whose
output (including the sample-to-cluster labels) can be read with a forward hook.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor, nn

from .config import ClusteringConfig, DecoderConfig
from .kmeans import kmeans, ward_ranks


class TrajectoryClusterer(nn.Module):
    """Cluster sampled trajectories into modes, as PGP's ``cluster_traj`` does.

    k-means (:func:`.kmeans.kmeans`) runs on every ``time_stride``-th step; each mode is the mean
    of the full-resolution trajectories of its cluster; modes stay in label order; ``probs`` are
    ``(1 / rank) / sum_k(1 / k)`` with the Ward ranks of :func:`.kmeans.ward_ranks`.

    Attributes:
        random_state: where the k-means initialisation is drawn from (see :mod:`.kmeans`);
            ``None`` means numpy's global ``RandomState``, as in the official code.
    """

    def __init__(self, num_clusters: int, cfg: ClusteringConfig | None = None) -> None:
        super().__init__()
        self.num_clusters = num_clusters
        self.cfg = cfg or ClusteringConfig()
        self.random_state: np.random.RandomState | int | None = None

    def forward(self, traj: Tensor,
                random_state: np.random.RandomState | int | None = None) -> dict[str, Tensor]:
        """``traj`` ``[B,S,T,2]`` -> ``traj`` ``[B,K,T,2]``, ``probs`` ``[B,K]``, ``labels``
        ``[B,S]`` (the cluster of each sample), ``counts`` ``[B,K]``, ``ranks`` ``[B,K]``."""
        B, S, T, _ = traj.shape
        K = self.num_clusters
        rs = random_state if random_state is not None else self.random_state
        with torch.no_grad():
            x = traj[:, :, :: self.cfg.time_stride].reshape(B, S, -1).detach().float()
            result = kmeans(x, K, max_iter=self.cfg.max_iter, tol=self.cfg.tol,
                            init=self.cfg.init, random_state=rs)
        labels = result.labels
        counts = torch.zeros(B, K, dtype=torch.long, device=traj.device).scatter_add_(
            1, labels, torch.ones_like(labels))
        index = labels.view(B, S, 1, 1).expand(B, S, T, 2)
        summed = traj.new_zeros(B, K, T, 2).scatter_add(1, index, traj)
        modes = summed / counts.clamp_min(1).view(B, K, 1, 1).to(traj.dtype)
        centers = result.centers.detach().cpu().numpy()
        counts_np = counts.cpu().numpy()
        ranks = torch.as_tensor(np.stack([ward_ranks(counts_np[b], centers[b])
                                          for b in range(B)]), device=traj.device)
        inv = 1.0 / ranks
        probs = (inv / inv.sum(-1, keepdim=True)).to(traj.dtype)
        return {"traj": modes, "probs": probs, "labels": labels, "counts": counts,
                "ranks": ranks}


class LVMDecoder(nn.Module):
    def __init__(self, cfg: DecoderConfig | None = None,
                 clustering: ClusteringConfig | None = None) -> None:
        super().__init__()
        cfg = cfg or DecoderConfig()
        self.agg_type = cfg.agg_type
        self.num_samples = cfg.num_samples
        self.op_len = cfg.op_len
        self.lv_dim = cfg.lv_dim
        self.hidden = nn.Linear(cfg.encoding_size + cfg.lv_dim, cfg.hidden_size)
        self.op_traj = nn.Linear(cfg.hidden_size, cfg.op_len * 2)
        self.leaky_relu = nn.LeakyReLU()
        self.num_clusters = cfg.num_clusters
        self.clusterer = TrajectoryClusterer(cfg.num_clusters, clustering)

    def forward(self, inputs: dict | Tensor, generator: torch.Generator | None = None) -> dict:
        """Decode ``agg_encoding`` ``[B,S,enc]`` (or ``[B,enc]`` for ``agg_type="combined"``).

        Returns ``traj`` ``[B,K,T,2]`` and ``probs`` ``[B,K]``, plus every other key of
        ``inputs`` (``pi``, ``traversals``), as the official decoder does.
        """
        enc = inputs if isinstance(inputs, Tensor) else inputs["agg_encoding"]
        if self.agg_type == "combined":
            enc = enc.unsqueeze(1).expand(-1, self.num_samples, -1)
        elif enc.dim() != 3 or enc.shape[1] != self.num_samples:
            raise ValueError(f"LVMDecoder(agg_encoding): expected shape [B,{self.num_samples},*], "
                             f"got {list(enc.shape)}")
        B = enc.shape[0]
        z = torch.randn(B, self.num_samples, self.lv_dim, device=enc.device, dtype=enc.dtype,
                        generator=generator)
        h = self.leaky_relu(self.hidden(torch.cat((enc, z), dim=2)))
        traj = self.op_traj(h).reshape(B, self.num_samples, self.op_len, 2)
        clustered = self.clusterer(traj)
        out = {"traj": clustered["traj"], "probs": clustered["probs"]}
        if isinstance(inputs, dict):
            out.update({k: v for k, v in inputs.items() if k != "agg_encoding"})
        return out
