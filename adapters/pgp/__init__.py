"""PGP (Deo et al., "Multimodal trajectory prediction conditioned on lane-graph traversals",
CoRL 2021) as TRNet's first stage: a pure-PyTorch port with the official parameter layout, an
input builder from trnet scenes, and the adapter. See ``docs/pgp.md``.
"""

from .adapter import PGPAdapter, PGPRun, cluster_features, is_pgp_like, recover_labels
from .batch import PGPBatch, build_pgp_batch
from .checkpoint import load_official_checkpoint, load_pgp, read_official_state_dict, save_pgp
from .config import AggregatorConfig, ClusteringConfig, DecoderConfig, EncoderConfig, PGPConfig
from .first_stage import load_first_stage, make_batcher, save_first_stage
from .inputs import (
    PGPInputConfig,
    PGPSample,
    build_sample,
    collate_pgp,
    prepare_scene,
    synthetic_inputs,
)
from .kmeans import kmeans, ward_ranks
from .model import PGP

__all__ = [
    "PGP", "AggregatorConfig", "ClusteringConfig", "DecoderConfig", "EncoderConfig",
    "PGPAdapter", "PGPBatch", "PGPConfig", "PGPInputConfig", "PGPRun", "PGPSample",
    "build_pgp_batch", "build_sample", "cluster_features", "collate_pgp", "is_pgp_like",
    "kmeans", "load_first_stage", "load_official_checkpoint", "load_pgp", "make_batcher",
    "prepare_scene", "read_official_state_dict", "recover_labels", "save_first_stage",
    "save_pgp", "synthetic_inputs", "ward_ranks",
]
