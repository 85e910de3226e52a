"""PGP hyper-parameters, with the defaults of the official ``configs/pgp_gatx2_lvm_traversal.yml``.

The three groups mirror the official ``encoder_args``, ``aggregator_args`` and ``decoder_args``
dictionaries key for key, so a config read from the official YAML maps onto these fields directly
(:meth:`PGPConfig.from_official_args`).
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import asdict, dataclass, field
from typing import Any


@dataclass(frozen=True)
class EncoderConfig:
    target_agent_feat_size: int = 5
    target_agent_emb_size: int = 16
    target_agent_enc_size: int = 32
    node_feat_size: int = 6
    node_emb_size: int = 16
    node_enc_size: int = 32
    nbr_feat_size: int = 5
    nbr_emb_size: int = 16
    nbr_enc_size: int = 32
    num_gat_layers: int = 2


@dataclass(frozen=True)
class AggregatorConfig:
    pre_train: bool = False
    target_agent_enc_size: int = 32
    node_enc_size: int = 32
    pi_h1_size: int = 32
    pi_h2_size: int = 32
    horizon: int = 15
    num_samples: int = 1000
    emb_size: int = 128
    num_heads: int = 32


@dataclass(frozen=True)
class DecoderConfig:
    num_samples: int = 1000
    op_len: int = 12
    hidden_size: int = 128
    encoding_size: int = 160
    agg_type: str = "sample_specific"
    lv_dim: int = 5
    num_clusters: int = 10


@dataclass(frozen=True)
class ClusteringConfig:
    """The k-means that turns the sampled trajectories into modes (see :mod:`.kmeans`).

    Attributes:
        max_iter: Lloyd iterations (official: 100).
        tol: relative tolerance; the absolute one is ``tol * mean(var(X, axis=0))`` (sklearn).
        init: ``"choice"`` draws the initial centres with
            ``RandomState.choice(n, k, replace=False, p=uniform)`` (scikit-learn >= 1.3);
            ``"permutation"`` with ``RandomState.permutation(n)[:k]`` (scikit-learn < 1.3, the
            version PGP was released with).
        time_stride: cluster on every ``time_stride``-th step (official: 3, steps 0, 3, 6, 9).
    """

    max_iter: int = 100
    tol: float = 1e-4
    init: str = "choice"
    time_stride: int = 3


@dataclass(frozen=True)
class PGPConfig:
    encoder: EncoderConfig = field(default_factory=EncoderConfig)
    aggregator: AggregatorConfig = field(default_factory=AggregatorConfig)
    decoder: DecoderConfig = field(default_factory=DecoderConfig)
    clustering: ClusteringConfig = field(default_factory=ClusteringConfig)

    def __post_init__(self) -> None:
        e, a, d = self.encoder, self.aggregator, self.decoder
        checks = [
            ("aggregator.node_enc_size", a.node_enc_size, "encoder.node_enc_size", e.node_enc_size),
            ("aggregator.target_agent_enc_size", a.target_agent_enc_size,
             "encoder.target_agent_enc_size", e.target_agent_enc_size),
            ("decoder.num_samples", d.num_samples, "aggregator.num_samples", a.num_samples),
            ("decoder.encoding_size", d.encoding_size,
             "aggregator.target_agent_enc_size + aggregator.emb_size",
             a.target_agent_enc_size + a.emb_size),
        ]
        for name, got, ref_name, ref in checks:
            if got != ref:
                raise ValueError(f"PGPConfig.{name}: expected {ref} (= {ref_name}), got {got}")
        if d.agg_type not in ("sample_specific", "combined"):
            raise ValueError(f"PGPConfig.decoder.agg_type: expected 'sample_specific' or "
                             f"'combined', got {d.agg_type!r}")
        if a.emb_size % a.num_heads:
            raise ValueError(f"PGPConfig.aggregator.num_heads: expected a divisor of emb_size "
                             f"{a.emb_size}, got {a.num_heads}")
        if self.clustering.init not in ("choice", "permutation"):
            raise ValueError(f"PGPConfig.clustering.init: expected 'choice' or 'permutation', "
                             f"got {self.clustering.init!r}")

    # --- (de)serialisation ------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> PGPConfig:
        groups = {"encoder": EncoderConfig, "aggregator": AggregatorConfig,
                  "decoder": DecoderConfig, "clustering": ClusteringConfig}
        unknown = set(d) - set(groups)
        if unknown:
            raise ValueError(f"PGPConfig: expected keys {sorted(groups)}, got extra "
                             f"{sorted(unknown)}")
        kwargs = {}
        for name, kind in groups.items():
            sub = dict(d.get(name, {}))
            allowed = {f.name for f in dataclasses.fields(kind)}
            extra = set(sub) - allowed
            if extra:
                raise ValueError(f"PGPConfig.{name}: unknown keys {sorted(extra)} "
                                 f"(expected a subset of {sorted(allowed)})")
            kwargs[name] = kind(**sub)
        return cls(**kwargs)

    @classmethod
    def from_json(cls, text: str) -> PGPConfig:
        return cls.from_dict(json.loads(text))

    @classmethod
    def from_official_args(cls, encoder_args: dict, aggregator_args: dict,
                           decoder_args: dict) -> PGPConfig:
        """Build from the official YAML's ``encoder_args``/``aggregator_args``/``decoder_args``."""
        return cls.from_dict({"encoder": encoder_args, "aggregator": aggregator_args,
                              "decoder": decoder_args})
