"""HiVT for trnet: a pure-PyTorch port that loads official weights, an input builder and the
adapter.

* :class:`HiVT` / :class:`HiVTConfig`: the port (no torch_geometric, no Lightning), with the
  official module and parameter names.
* :func:`load_official_checkpoint`: an official Lightning ``.ckpt`` read with
  ``torch.load(weights_only=True)``; :func:`save_safetensors` / :func:`load_safetensors` for
  the port's own weights.
* :func:`build_scene`, :func:`build_scenes`, :func:`collate_inputs`, :func:`build_from_batch`:
  HiVT's input fields from trnet scenes and batches, following HiVT's preprocessing.
* :class:`HiVTAdapter`: the trnet adapter (``TRNet.wrap(hivt)`` picks it by duck typing).
* :func:`hivt_loss`, :func:`hivt_training_loss`: HiVT's own training loss.
* :func:`load_first_stage` / :func:`save_first_stage`: a weights folder for ``--adapter hivt``;
  :mod:`trnet.adapters.hivt.bench` for ``trnet bench --hivt``.
"""

from trnet.adapters.hivt.adapter import HiVTAdapter, HiVTInputs
from trnet.adapters.hivt.builder import (
                                         build_from_batch,
                                         build_scene,
                                         build_scenes,
                                         collate_inputs,
                                         padded_layout,
                                         to_padded,
)
from trnet.adapters.hivt.checkpoint import (
                                         CheckpointError,
                                         config_from_state_dict,
                                         load_official_checkpoint,
                                         load_safetensors,
                                         save_safetensors,
)
from trnet.adapters.hivt.first_stage import load_first_stage, save_first_stage
from trnet.adapters.hivt.loss import hivt_loss, hivt_training_loss
from trnet.adapters.hivt.model import HiVT, HiVTConfig

__all__ = [
    "CheckpointError",
    "HiVT",
    "HiVTAdapter",
    "HiVTConfig",
    "HiVTInputs",
    "build_from_batch",
    "build_scene",
    "build_scenes",
    "collate_inputs",
    "config_from_state_dict",
    "hivt_loss",
    "hivt_training_loss",
    "load_first_stage",
    "load_official_checkpoint",
    "load_safetensors",
    "padded_layout",
    "save_first_stage",
    "save_safetensors",
    "to_padded",
]
