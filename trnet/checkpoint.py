"""Head-only checkpoints, in the style of PEFT's ``save_pretrained``: TRNet's weights in
``trnet.safetensors`` (with string metadata) plus ``trnet_config.json``. No pickle anywhere; every
write goes to a temporary file in the same folder and is renamed into place."""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Callable
from pathlib import Path

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file
from torch import nn

WEIGHTS_NAME = "trnet.safetensors"
CONFIG_NAME = "trnet_config.json"
FORMAT = "trnet-head"


def atomic_write(path: str | Path, write: Callable[[str], None]) -> Path:
    """Call ``write(tmp_path)`` and rename the result onto ``path``; nothing half-written is
    ever visible at ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        write(tmp)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o644 & ~umask)  # mkstemp makes 0600 files
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return path


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda tmp: Path(tmp).write_text(text))


def save_tensors(path: str | Path, tensors: dict[str, torch.Tensor],
                 metadata: dict[str, str] | None = None) -> Path:
    """Atomic safetensors write (tensors made contiguous and detached)."""
    clean = {k: v.detach().contiguous().cpu() for k, v in tensors.items()}
    return atomic_write(path, lambda tmp: save_file(clean, tmp, metadata=metadata))


def load_tensors(path: str | Path, device: str = "cpu") -> dict[str, torch.Tensor]:
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: weights file not found")
    try:
        return load_file(str(path), device=device)
    except (SafetensorError, OSError, ValueError) as e:
        raise ValueError(f"{path}: not a readable safetensors file (truncated or corrupt?): {e}"
                         ) from None


def read_metadata(path: str | Path) -> dict[str, str]:
    from safetensors import safe_open

    with safe_open(str(path), framework="pt") as f:
        return dict(f.metadata() or {})


def load_strict(module: nn.Module, state: dict[str, torch.Tensor], source: str) -> None:
    """Load ``state`` into ``module``, raising one error that lists every missing, unexpected
    and mis-shaped key."""
    own = module.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    shapes = sorted(f"{k}: expected {list(own[k].shape)}, got {list(state[k].shape)}"
                    for k in set(own) & set(state) if own[k].shape != state[k].shape)
    if missing or unexpected or shapes:
        parts = []
        if missing:
            parts.append(f"missing keys {missing}")
        if unexpected:
            parts.append(f"unexpected keys {unexpected}")
        if shapes:
            parts.append(f"mis-shaped keys {shapes}")
        raise ValueError(f"{source}: weights do not match {type(module).__name__}: "
                         + "; ".join(parts))
    module.load_state_dict(state, strict=True)


def save_head(model: nn.Module, directory: str | Path) -> Path:
    """Write a :class:`~trnet.TRNet` head to ``directory``; returns the directory."""
    from trnet import __version__

    directory = Path(directory)
    cfg = model.config  # type: ignore[attr-defined]
    atomic_write_text(directory / CONFIG_NAME, cfg.to_json() + "\n")
    save_tensors(directory / WEIGHTS_NAME, model.state_dict(),
                 metadata={"format": FORMAT, "trnet_version": __version__,
                           "config": json.dumps(cfg.to_dict(), sort_keys=True)})
    return directory


def load_head(directory: str | Path, map_location: str = "cpu"):  # type: ignore[no-untyped-def]
    from trnet.config import TRNetConfig
    from trnet.model import TRNet, upgrade_state_dict

    directory = Path(directory)
    if not directory.is_dir():
        raise FileNotFoundError(f"{directory}: not a directory holding {CONFIG_NAME} and "
                                f"{WEIGHTS_NAME}")
    cfg = TRNetConfig.load(directory / CONFIG_NAME)
    weights = directory / WEIGHTS_NAME
    state = upgrade_state_dict(load_tensors(weights, device=map_location))
    model = TRNet(cfg)
    load_strict(model, state, str(weights))
    return model.to(map_location)
