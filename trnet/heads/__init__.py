"""Second-stage heads by head type: ``"trnet"`` (TRNet, this package's) and ``"smartrefine"``
(the peer we compare with, :mod:`trnet.heads.smartrefine`). Both subclass
:class:`trnet.heads.base.Head`: ``(proposals, scene) -> Refined``, ``loss``, and one checkpoint
format (``trnet.safetensors`` + ``trnet_config.json``, whose ``head_type`` names the head), so
every job trains either and :func:`load_head` loads either.

The heads are imported when first asked for: :mod:`trnet.config` imports
:mod:`trnet.heads.base`, and this package's ``__init__`` runs first.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from typing import Any

from torch import nn

# The modules that define the head types (each class registers its type when defined).
HEAD_MODULES = ("trnet.model.trnet", "trnet.heads.smartrefine")


def _import_heads() -> None:
    for module in HEAD_MODULES:
        importlib.import_module(module)


def build_head(config: Any) -> nn.Module:
    """A fresh head for ``config`` (a :class:`~trnet.config.TRNetConfig` or a
    :class:`~trnet.heads.smartrefine.SmartRefineConfig`: any head config, by its ``head_type``)."""
    from trnet.heads.base import HeadConfig, head_class

    _import_heads()
    if not isinstance(config, HeadConfig):
        raise TypeError(f"build_head(config): expected a head config (TRNetConfig or "
                        f"SmartRefineConfig), got {type(config).__name__}")
    return head_class(config.head_type, type(config).__name__)(config)


def load_head(directory: str | Path, map_location: str = "cpu") -> nn.Module:
    """Load the head saved in ``directory``, whichever head type its ``trnet_config.json``
    names (:func:`trnet.heads.base.load_pretrained`)."""
    from trnet.heads.base import load_pretrained

    _import_heads()
    return load_pretrained(directory, map_location)


__all__ = ["build_head", "load_head"]
