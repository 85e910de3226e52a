"""PGP (Deo et al., "Multimodal trajectory prediction conditioned on lane-graph traversals",
CoRL 2021) as TRNet's first stage: a pure-PyTorch port with the official parameter layout, an
input builder from trnet scenes, and the adapter. See ``docs/pgp.md``.
"""

from .adapter import PGPAdapter, PGPRun, cluster_features, is_pgp_like, recover_labels
from .batch import PGPBatch, build_pgp_batch
from .checkpoint import load_official_checkpoint, load_pgp, read_official_state_dict, save_pgp
from .config import (AggregatorConfig, ClusteringConfig, DecoderConfig, EncoderConfig,
                     PGPConfig)
from .inputs import (PGPInputConfig, PGPSample, build_sample, collate_pgp, prepare_scene,
                     synthetic_inputs)
from .kmeans import kmeans, ward_ranks
from .model import PGP

__all__ = [
    "PGP", "PGPAdapter", "PGPBatch", "PGPConfig", "PGPInputConfig", "PGPRun", "PGPSample",
    "EncoderConfig", "AggregatorConfig", "DecoderConfig", "ClusteringConfig",
    "build_pgp_batch", "build_sample", "collate_pgp", "prepare_scene", "synthetic_inputs",
    "load_official_checkpoint", "read_official_state_dict", "save_pgp", "load_pgp",
    "kmeans", "ward_ranks", "cluster_features", "recover_labels", "is_pgp_like",
]
