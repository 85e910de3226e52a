"""The TRNet model: the cascade and its loss (:mod:`~trnet.model.trnet`), one refinement pass
(:mod:`~trnet.model.stage`), its attention blocks (:mod:`~trnet.model.attention`), the tube and
group neighbourhoods it attends over (:mod:`~trnet.model.neighbours`), Algorithms 1 and 2 as
masks (:mod:`~trnet.model.masks`); the target frames are :mod:`trnet.frames`."""

from trnet.frames import rotation, to_local, to_scene
from trnet.model.attention import GatedCrossAttention, mlp
from trnet.model.masks import group_mask, tube_mask
from trnet.model.stage import RefinementStage
from trnet.model.trnet import TRNet, num_parameters

__all__ = ["GatedCrossAttention", "RefinementStage", "TRNet", "group_mask", "mlp",
           "num_parameters", "rotation", "to_local", "to_scene", "tube_mask"]
