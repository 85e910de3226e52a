"""``TRNetConfig``: every hyperparameter of a TRNet head, validated and stored as JSON."""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Any

from trnet.point_types import NUM_POINT_TYPES


@dataclass
class TRNetConfig:
    """Configuration of a TRNet head.

    Required:
        feature_dim: ``D``, the channel count of the first stage's per-mode proposal features.
        num_modes: ``M``.
        horizon: ``F``, future steps.

    The paper's settings (Sec. 5, implementation details):
        d_model: embedding size (128).
        num_heads: attention heads (8).
        dropout: 0.1.
        tube_radius: TQSA's ``tau`` in metres (20).
        group_distance: PIA's ``D`` in metres (10).
        group_min_score: PIA's ``T`` (0.1); neighbour proposals scoring at or below it are ignored.
        num_point_types: size of the map point-type vocabulary (:mod:`trnet.point_types`).
        use_tqsa, use_pia: switch the two modules off for the paper's ablation. A disabled module
            passes the (projected) proposal feature through in its place, so the head keeps its
            shape.

    Options beyond the paper (each can be switched off to get the paper's exact design):
        predict_residual: the regression head predicts a correction added to the proposal
            (in the target's frame) rather than an absolute trajectory. Default True: with a
            strong first stage the refinement starts from the proposal instead of from zero.
        encode_proposal: add an MLP embedding of the proposal's waypoints (in the target's frame)
            to the query feature. The paper uses the feature alone (its appendix shows features
            beat re-encoded trajectories); we add, not replace. Default True.
        relative_neighbours: PIA keys carry the neighbour proposal's waypoints expressed in the
            target's frame. Needed when features are agent-centric (HiVT), because an
            agent-centric feature says nothing about where the neighbour is. Default True.
        tube_edge_features: TQSA keys carry each map point's offset from the nearest waypoint of
            the querying proposal, so the same point looks different to different modes.
            Default True.
        max_tube_points: keep only each proposal's nearest ``max_tube_points`` map points of its
            tube (by distance to the nearest waypoint). ``None`` (default) pools every point in
            the tube, as the paper does; a cap bounds the cost on dense HD maps with many targets.
        neighbour_samples: how many waypoints of a neighbour's proposal (evenly spaced, ending at
            the last) ``relative_neighbours`` encodes.
        min_scale: lower bound added to the Laplace scale.
    """

    feature_dim: int
    num_modes: int
    horizon: int
    d_model: int = 128
    num_heads: int = 8
    dropout: float = 0.1
    tube_radius: float = 20.0
    group_distance: float = 10.0
    group_min_score: float = 0.1
    num_point_types: int = NUM_POINT_TYPES
    use_tqsa: bool = True
    use_pia: bool = True
    predict_residual: bool = True
    encode_proposal: bool = True
    relative_neighbours: bool = True
    tube_edge_features: bool = True
    neighbour_samples: int = 6
    max_tube_points: int | None = None
    min_scale: float = 1e-3

    def __post_init__(self) -> None:
        for name in ("feature_dim", "num_modes", "horizon", "d_model", "num_heads",
                     "num_point_types", "neighbour_samples"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"TRNetConfig.{name}: expected a positive int, got {v!r}")
        if self.max_tube_points is not None and (isinstance(self.max_tube_points, bool) or
                                                 not isinstance(self.max_tube_points, int) or
                                                 self.max_tube_points < 1):
            raise ValueError(f"TRNetConfig.max_tube_points: expected a positive int or None, got "
                             f"{self.max_tube_points!r}")
        if self.d_model % self.num_heads:
            raise ValueError(f"TRNetConfig.d_model: expected a multiple of num_heads="
                             f"{self.num_heads}, got {self.d_model}")
        for name in ("tube_radius", "group_distance", "group_min_score", "min_scale"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v) \
                    or v < 0:
                raise ValueError(f"TRNetConfig.{name}: expected a finite number >= 0, got {v!r}")
            setattr(self, name, float(v))
        if not 0 <= self.dropout < 1:
            raise ValueError(f"TRNetConfig.dropout: expected a value in [0, 1), got "
                             f"{self.dropout!r}")
        if self.group_min_score >= 1:
            raise ValueError(f"TRNetConfig.group_min_score: expected a probability below 1, got "
                             f"{self.group_min_score!r}")
        for name in ("use_tqsa", "use_pia", "predict_residual", "encode_proposal",
                     "relative_neighbours", "tube_edge_features"):
            if not isinstance(getattr(self, name), bool):
                raise ValueError(f"TRNetConfig.{name}: expected a bool, got "
                                 f"{getattr(self, name)!r}")

    # --- JSON --------------------------------------------------------------------------------
    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)

    def to_json(self) -> str:
        return json.dumps(self.to_dict(), indent=2, sort_keys=True)

    @classmethod
    def from_dict(cls, d: dict[str, Any], source: str = "config") -> TRNetConfig:
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - known)
        if unknown:
            raise ValueError(f"{source}: unknown TRNetConfig fields {unknown}; known fields are "
                             f"{sorted(known)}")
        missing = [f.name for f in fields(cls)
                   if f.default is dataclasses.MISSING and f.name not in d]
        if missing:
            raise ValueError(f"{source}: missing required TRNetConfig fields {missing}")
        return cls(**d)

    @classmethod
    def load(cls, path: str | Path) -> TRNetConfig:
        path = Path(path)
        try:
            d = json.loads(path.read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{path}: TRNet config file not found") from None
        except json.JSONDecodeError as e:
            raise ValueError(f"{path}: not valid JSON ({e})") from None
        if not isinstance(d, dict):
            raise ValueError(f"{path}: expected a JSON object, got {type(d).__name__}")
        return cls.from_dict(d, source=str(path))
