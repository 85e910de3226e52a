"""The PGP model: encoder -> aggregator -> decoder, as the official ``PredictionModel``.

``PGP(config).state_dict()`` has the official key names and shapes (77 keys, 149,466 parameters for
the default config, including the buffer ``aggregator.pos_enc.inv_freq``), so an official
checkpoint's ``model_state_dict`` loads with ``strict=True``.

Differences from the official code, none of which changes a parameter or a value given the same
random draws:

* no ``ray``, ``nuscenes-devkit``, ``positional-encodings`` or scikit-learn; no hard-coded device;
* the inputs are never modified (the official encoder writes into ``s_next``);
* ``forward`` takes an optional ``torch.Generator`` for the traversal and latent sampling and an
  optional k-means ``random_state`` (see :mod:`.kmeans`); without them it draws from the global
  torch and numpy generators in the same order as the official code;
* the output also carries ``traversals`` ``[B,S,H]``, the sampled node sequences;
* ``probs`` has the dtype of ``traj`` (the official returns float64).
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .aggregator import PGPAggregator
from .config import PGPConfig
from .decoder import LVMDecoder
from .encoder import PGPEncoder


class PGP(nn.Module):
    """Pure-PyTorch PGP (Deo et al., CoRL 2021) with the official parameter layout.

    ``forward(inputs)`` takes PGP's input dictionary (built by :func:`.inputs.build_pgp_sample`
    and :func:`.inputs.collate_pgp`) and returns ``{"traj": [B,K,T,2], "probs": [B,K], "pi":
    [B,N,E], "traversals": [B,S,H]}``, every trajectory in its target agent's frame (+y forward,
    +x to the agent's right).
    """

    def __init__(self, config: PGPConfig | None = None) -> None:
        super().__init__()
        self.config = config or PGPConfig()
        self.encoder = PGPEncoder(self.config.encoder)
        self.aggregator = PGPAggregator(self.config.aggregator)
        self.decoder = LVMDecoder(self.config.decoder, self.config.clustering)

    def forward(self, inputs: dict, generator: torch.Generator | None = None,
                random_state: np.random.RandomState | int | None = None) -> dict:
        encodings = self.encoder(inputs)
        agg = self.aggregator(encodings, generator=generator)
        if random_state is None:
            return self.decoder(agg, generator=generator)
        saved = self.decoder.clusterer.random_state
        self.decoder.clusterer.random_state = random_state
        try:
            return self.decoder(agg, generator=generator)
        finally:
            self.decoder.clusterer.random_state = saved

    @property
    def num_modes(self) -> int:
        return self.config.decoder.num_clusters

    @property
    def horizon(self) -> int:
        return self.config.decoder.op_len
