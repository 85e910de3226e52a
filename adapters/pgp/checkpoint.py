"""Loading official PGP checkpoints and saving/loading the port without pickle.

* :func:`load_official_checkpoint` reads a checkpoint written by the official trainer
  (``torch.save({'epoch', 'model_state_dict', 'optimizer_state_dict', 'scheduler_state_dict',
  'min_val_metric'})``) with ``torch.load(weights_only=True)``, PyTorch's restricted unpickler
  (tensors, containers and plain numbers only), and loads ``model_state_dict`` strictly.
* :func:`save_pgp` / :func:`load_pgp` store the port as ``pgp.safetensors`` plus
  ``pgp_config.json`` (atomic writes, no pickle).
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch

from trnet.errors import CheckpointError, reading
from trnet.io.checkpoint import atomic_write_text, load_strict, load_tensors, save_tensors

from .config import PGPConfig
from .model import PGP

WEIGHTS_NAME = "pgp.safetensors"
CONFIG_NAME = "pgp_config.json"
FORMAT = "trnet-pgp"


def read_official_state_dict(path: str | Path,
                             map_location: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """The ``model_state_dict`` of an official PGP checkpoint (or a bare state dict)."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: checkpoint not found")
    try:
        ckpt = torch.load(path, map_location=map_location, weights_only=True)
    except pickle.UnpicklingError as e:
        raise CheckpointError(
            f"{path}: this checkpoint needs more than torch.load(weights_only=True) allows "
            f"(tensors, containers and plain numbers): {str(e).splitlines()[0]}. trnet will not "
            "run its pickled code. If you trust the file, re-save just the weights with "
            "torch.save(torch.load(path, weights_only=False)['model_state_dict'], 'weights.pt') "
            "and load that.", path=path) from None
    except (RuntimeError, EOFError, OSError, ValueError) as e:
        raise CheckpointError(f"{path}: cannot be read as a torch checkpoint (truncated or "
                              f"corrupt?): {type(e).__name__}: {e}", path=path,
                              reason="unreadable") from None
    if isinstance(ckpt, dict) and "model_state_dict" in ckpt:
        state = ckpt["model_state_dict"]
    elif (isinstance(ckpt, dict) and ckpt
          and all(isinstance(v, torch.Tensor) for v in ckpt.values())):
        state = ckpt
    else:
        keys = sorted(map(str, ckpt))[:8] if isinstance(ckpt, dict) else type(ckpt).__name__
        raise CheckpointError(f"{path}: expected an official PGP checkpoint (a dict with "
                              f"'model_state_dict') or a state dict of tensors, got {keys}")
    if not isinstance(state, dict):
        raise CheckpointError(f"{path}: model_state_dict: expected a dict of tensors, got "
                              f"{type(state).__name__}")
    if state and all(k.startswith("module.") for k in state):  # saved from DataParallel
        state = {k[len("module."):]: v for k, v in state.items()}
    return dict(state)


def load_official_checkpoint(path: str | Path, config: PGPConfig | None = None,
                             map_location: str | torch.device = "cpu") -> PGP:
    """Build the port and load an official checkpoint's weights strictly (all 77 keys,
    including the buffer ``aggregator.pos_enc.inv_freq``)."""
    model = PGP(config)
    load_strict(model, read_official_state_dict(path, map_location), str(path))
    return model.eval()


def save_pgp(model: PGP, directory: str | Path) -> Path:
    """Write ``pgp.safetensors`` and ``pgp_config.json`` into ``directory``."""
    directory = Path(directory)
    save_tensors(directory / WEIGHTS_NAME, model.state_dict(), metadata={"format": FORMAT})
    atomic_write_text(directory / CONFIG_NAME, model.config.to_json() + "\n")
    return directory


def load_pgp(directory: str | Path, map_location: str = "cpu") -> PGP:
    """Inverse of :func:`save_pgp` (strict)."""
    directory = Path(directory)
    cfg_path = directory / CONFIG_NAME
    if not cfg_path.is_file():
        raise FileNotFoundError(f"{cfg_path}: config not found (expected {CONFIG_NAME} beside "
                                f"{WEIGHTS_NAME})")
    with reading(cfg_path, f"{CONFIG_NAME}, the JSON config of a PGP port", CheckpointError,
                 content=True):
        config = PGPConfig.from_json(cfg_path.read_bytes().decode("utf-8"))
    model = PGP(config)
    load_strict(model, load_tensors(directory / WEIGHTS_NAME, map_location),
                str(directory / WEIGHTS_NAME))
    return model.eval()
