"""Second-stage heads by config type: TRNet (this package's) and SmartRefine (the peer we
compare with, :mod:`trnet.smartrefine`). Both take ``(proposals, scene) -> Refined`` and have the
same ``loss``, ``save_pretrained`` and ``from_pretrained``, so every job trains either."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from torch import nn

from trnet.config import TRNetConfig
from trnet.io.checkpoint import CONFIG_NAME
from trnet.model.trnet import TRNet


def build_head(config: Any) -> nn.Module:
    """A fresh head for ``config`` (a :class:`TRNetConfig` or a ``SmartRefineConfig``)."""
    if isinstance(config, TRNetConfig):
        return TRNet(config)
    try:
        from trnet.heads.smartrefine import SmartRefine, SmartRefineConfig
    except ImportError:  # pragma: no cover - shipped with trnet
        SmartRefine = SmartRefineConfig = None  # type: ignore[assignment,misc]
    if SmartRefineConfig is not None and isinstance(config, SmartRefineConfig):
        return SmartRefine(config)
    raise TypeError(f"build_head(config): expected a TRNetConfig or SmartRefineConfig, got "
                    f"{type(config).__name__}")


def load_head(directory: str | Path) -> nn.Module:
    """Load the head saved in ``directory``, whichever kind it is."""
    directory = Path(directory)
    if (directory / CONFIG_NAME).is_file():
        return TRNet.from_pretrained(directory)
    from trnet.heads.smartrefine import SmartRefine

    return SmartRefine.from_pretrained(directory)
