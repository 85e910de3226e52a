"""The TRNet model: the cascade and its loss (:mod:`~trnet.model.trnet`), one refinement pass
(:mod:`~trnet.model.stage`), its attention blocks (:mod:`~trnet.model.attention`), the tube and
group neighbourhoods it attends over (:mod:`~trnet.model.neighbours`), Algorithms 1 and 2 as
masks (:mod:`~trnet.model.masks`); the target frames are :mod:`trnet.frames`.

Until the previous release ``trnet.model`` was one module; the names it held are all still here,
those that moved to the head contract (:mod:`trnet.head`) with a ``DeprecationWarning``.
"""

import warnings
from typing import Any

from trnet import head as _head
from trnet.frames import rotation, to_local, to_scene
from trnet.model.attention import (
    GatedCrossAttention,
    ProposalInteractionAttention,
    TubeQuerySceneAttention,
    mlp,
)
from trnet.model.masks import group_mask, tube_mask
from trnet.model.stage import ModeScorer, RefinementStage, target_bytes
from trnet.model.trnet import TRNet, num_parameters

_MOVED_TO_HEAD = ("check_future", "check_sizes", "scatter_targets", "zero_padding")


def __getattr__(name: str) -> Any:
    if name in _MOVED_TO_HEAD:
        warnings.warn(f"trnet.model.{name} moved to trnet.head.{name}; the old path goes in the "
                      "next release", DeprecationWarning, stacklevel=2)
        return getattr(_head, name)
    raise AttributeError(f"module 'trnet.model' has no attribute {name!r}")


__all__ = ["GatedCrossAttention", "ModeScorer", "ProposalInteractionAttention",
           "RefinementStage", "TRNet", "TubeQuerySceneAttention", "group_mask", "mlp",
           "num_parameters", "rotation", "target_bytes", "to_local", "to_scene", "tube_mask"]
